"""``graspq up``: run a whole simulated rig and the paper's experiment, then print Table I.

Starts the router, the world simulator (Allegro on slcan over a pty, OptoForce DAQ and Fastrak on
ptys) and the four services as separate processes; the operator runs each grasp while a monitor
watches every process and service; the table, with each grasp's validity, is printed and written
to ``runs/<timestamp>/``. Ctrl-C stops every process and prints what was measured so far.

Exit codes: 0 every grasp valid; 1 the rig did not start or the world's clock stalled; 2 a bad
flag; 3 a grasp is invalid (every service stayed up); 4 a service died or restarted; 130 Ctrl-C
during the experiment.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from common.client import Client
from common.keys import check_rig
from common.lifecycle import STOP_SIGNALS, Deadline, Signals
from common.watch import Snapshot, render
from services.ros2.format import ros_token
from services.world.health import Monitor, ServiceDied
from services.world.operator import Operator, not_run, summarise
from services.world.results import rich_table, write
from services.world.rig import METRICS_RATE, ROOT, SERVICES, Rig
from services.world.scenario import ScenarioError
from services.world.scenario import load as load_scenario

log = logging.getLogger("graspq.up")


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="graspq up", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--scenario", help="scenario YAML (default config/scenarios/paper.yaml)")
    p.add_argument("--duration", type=float, help="hold window per grasp, s (default: the scenario's)")
    p.add_argument("--grasps", help="comma-separated grasp names to run (default: all)")
    p.add_argument("--headless", action="store_true", help="no live view: log lines only")
    p.add_argument("--keep-running", action="store_true", help="keep the rig up after the experiment (Ctrl-C ends)")
    p.add_argument("--rig", default="sim", help="rig name for the keys (default sim)")
    p.add_argument("--port", type=int, default=7447, help="router port on 127.0.0.1 (a free one if taken)")
    p.add_argument("--out", help="results folder (default runs/<timestamp>)")
    p.add_argument("--log-level", default="WARNING")
    p.add_argument(
        "--record",
        action="store_true",
        help="record every stream of the run to <out>/run.mcap (graspq rescore and replay read it)",
    )
    p.add_argument(
        "--foxglove",
        nargs="?",
        const=8765,
        type=int,
        metavar="PORT",
        help="serve the rig live to Foxglove on ws://127.0.0.1:PORT (default 8765; docs/foxglove.md)",
    )
    p.add_argument(
        "--ros2",
        action="store_true",
        help="bridge the rig to ROS 2 (graspq ros2 --router, as the rig's router: topics /graspq/<rig>/... over "
        "rmw_zenoh, domain 0; docs/ros2.md)",
    )
    p.add_argument(
        "--shapes",
        action="store_true",
        help="give the quality service each object's shape: contacts on the surface, cones about its normals "
        "(docs/quality.md); the truth is scored the same way",
    )
    p.add_argument(
        "--inject", choices=INJECT, metavar="FAULT", help="put a fault into the first grasp's hold (tests; docs/rig.md)"
    )
    args = p.parse_args(argv)
    try:
        check_rig(args.rig)
        if args.duration is not None and not args.duration > 0:
            raise ValueError(f"--duration: expected seconds > 0, got {args.duration}")
        if not 0 < args.port < 65536:
            raise ValueError(f"--port: {args.port} is not a TCP port")
        if args.foxglove is not None and not 0 < args.foxglove < 65536:
            raise ValueError(f"--foxglove: {args.foxglove} is not a TCP port")
        args.scenario_obj = load_scenario(args.scenario)
        if args.grasps:
            names = [n.strip() for n in args.grasps.split(",") if n.strip()]
            known = {g.name: g for g in args.scenario_obj.grasps}
            missing = [n for n in names if n not in known]
            if missing:
                raise ValueError(f"--grasps: no grasp {missing[0]!r} in the scenario (known: {', '.join(known)})")
            args.selected = [known[n] for n in names]
        else:
            args.selected = list(args.scenario_obj.grasps)
    except (ValueError, ScenarioError) as exc:
        p.exit(2, f"graspq up: error: {exc}\n")
    return args


EXIT_OK = 0
EXIT_STALLED = 1  # the rig did not come up, or the world's clock stalled
EXIT_USAGE = 2
EXIT_INVALID = 3  # every service stayed up, but at least one grasp is invalid
EXIT_DIED = 4  # a service died or restarted during the run
EXIT_INTERRUPTED = 130
#: faults ``--inject`` can put into the first grasp's hold window (for tests; docs/rig.md)
INJECT = ("hand-fault", "garbled-slcan", *(f"{kind}:{name}" for kind in ("kill", "stall") for name in SERVICES))
#: an injected fault starts this far into the hold window (of its wall time at the nominal pace)
INJECT_AT = 0.3
#: how long ``stall:SERVICE`` keeps the process stopped, s
STALL_S = 1.0


def wait_alive(client: Client, rig: Rig, stop: threading.Event, timeout: float = 300.0) -> None:
    """Until every service is up; the quality service first compiles its core when the cache is
    stale (about 40 s on a quiet host, minutes on a busy one)."""
    deadline = Deadline(timeout)
    while not stop.is_set():
        died(rig)
        up = set(client.alive(timeout=1.0))
        if up >= set(rig.services):
            return
        if deadline.expired():
            raise TimeoutError(f"services not up within {timeout} s: missing {sorted(set(rig.services) - up)}")
        stop.wait(0.2)


def died(rig: Rig) -> None:
    """Raise ServiceDied, naming the log to read, when a process of the rig has exited."""
    for name, code in rig.exited():
        raise ServiceDied(f"the {name} process exited (code {code}); read {rig.log_of(name)}")


def commands(rig: str, endpoint: str, login: str | None = None) -> str:
    """What a user types next, with this rig's name and router (the default rig is another) and,
    for the secured router, a viewer's login (docs/security.md)."""
    where = f"--rig {rig} --connect {endpoint}" + (f" --zenoh-config {login}" if login else "")
    env = f"GRASPQ_RIG={rig} GRASPQ_CONNECT={endpoint}" + (f" GRASPQ_ZENOH_CONFIG={login}" if login else "")
    return f"  graspq watch {where}\n  graspq query quality/latest {where}\n  (or {env} graspq query quality/latest)"


def inject(fault: str, rig: Rig, operator: Operator) -> None:
    """Put ``fault`` into the rig now, through its real processes, by PID (the world's hand
    faults by signal: services/world/world.py)."""
    log.warning("injecting %s", fault)
    if fault == "hand-fault":  # the world's hand falls silent past the driver's watchdog
        rig.signal("world", signal.SIGUSR2)
    elif fault == "garbled-slcan":  # the world's slcan adapter writes one malformed line
        rig.signal("world", signal.SIGUSR1)
    else:
        kind, name = fault.split(":")
        if kind == "kill":
            rig.signal(name, signal.SIGKILL)
        else:
            rig.signal(name, signal.SIGSTOP)
            resume = threading.Timer(STALL_S, rig.signal, (name, signal.SIGCONT))
            resume.daemon = True
            resume.start()


def report(
    operator: Operator, args: argparse.Namespace, console: Console, out: Path, rig: Rig, stopped: str | None,
    interrupted: bool,
) -> tuple[list[dict[str, Any]], int]:  # fmt: skip
    """Print and write the table; one sentence per invalid grasp naming its log; the exit code."""
    from services.quality.core import evaluate

    scenario = operator.scenario
    records = [r for r in operator.records if r.metrics or r.complete or r.problems or not interrupted]
    if stopped and not interrupted:
        done = {r.grasp.name for r in operator.records}
        mu = {g.name: scenario.objects[g.object].mu for g in args.selected}
        records += [not_run(g, mu[g.name], stopped) for g in args.selected if g.name not in done]
    rows = [summarise(r, evaluate, scenario.edges, scenario.rho, METRICS_RATE, args.shapes) for r in records]
    if rows:
        title = f"graspq: grasp quality, scenario {scenario.name}"
        title += (", contacts refined by the objects' shapes" if args.shapes else "") + (
            " (interrupted)" if interrupted else ""
        )
        console.print(rich_table(rows, title, console))
        for path in write(rows, out, title):
            console.print(f"wrote {path}")
    invalid = [row for row in rows if not row["valid"]]
    for row in invalid:
        first = row["reason"].split("; ")[0]
        where = " and ".join(str(rig.log_of(name)) for name in row["logs"]) or str(rig.logs)
        sentence = f"grasp {row['grasp']} is invalid: {first}; read {where}"
        console.print(sentence, style="red", markup=False, soft_wrap=True)
    lost = dict(operator.monitor.died) if operator.monitor is not None else {}
    for name, text in lost.items():
        console.print(f"graspq up: {text}; read {rig.log_of(name)}", style="red", markup=False, soft_wrap=True)
    if lost:
        console.print(f"a service died or restarted (exit code {EXIT_DIED})")
        return rows, EXIT_DIED
    if invalid:
        console.print(f"{len(invalid)} of {len(rows)} grasps invalid (exit code {EXIT_INVALID})")
        return rows, EXIT_INVALID
    if rows:
        console.print(f"all {len(rows)} grasps valid")
    return rows, EXIT_OK


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    # a log or a pipe gets the whole table, not one cut to 80 columns
    console = Console() if sys.stdout.isatty() else Console(width=200)
    scenario = args.scenario_obj
    out = Path(args.out).resolve() if args.out else ROOT / "runs" / datetime.now().strftime("%Y%m%d-%H%M%S")
    recording = out / "run.mcap" if args.record else None
    stop = threading.Event()
    Signals(STOP_SIGNALS, lambda signum: stop.set())  # for the process's life: a late Ctrl-C stops too

    console.print(
        f"[bold]graspq up[/]: scenario {scenario.name!r}, {len(args.selected)} grasps; logs in {out / 'logs'}"
    )
    code = EXIT_OK
    try:
        tools = {"record": recording, "foxglove": args.foxglove, "ros2": args.ros2}
        with Rig(args.scenario, scenario, args.rig, args.port, out / "logs", **tools) as rig:
            out.mkdir(parents=True, exist_ok=True)
            rig.start()
            if recording is not None:
                console.print(f"recording every stream to {recording}", soft_wrap=True, highlight=False)
            console.print(f"router at {rig.endpoint}, rig {args.rig!r}; from another terminal:", soft_wrap=True)
            viewer = str(rig.credentials.config("viewer"))
            console.print(commands(args.rig, rig.endpoint, viewer), soft_wrap=True, highlight=False)
            with Client(args.rig, [rig.endpoint], zenoh_config=str(rig.credentials.config("operator"))) as client:
                wait_alive(client, rig, stop)
                if stop.is_set():
                    console.print("[yellow]interrupted: every process was stopped[/]")
                    return EXIT_INTERRUPTED
                if rig.ros2:
                    console.print(
                        f"ROS 2: a node using rmw_zenoh (domain 0) on the router {rig.endpoint} sees "
                        f"/graspq/{ros_token(args.rig)}/... and /tf (login: {rig.credentials.config('ros2')})",
                        soft_wrap=True,
                        highlight=False,
                    )
                if rig.foxglove is not None:  # its server listens once it is alive
                    url = f"ws://127.0.0.1:{rig.foxglove}"
                    console.print(f"Foxglove: open a connection to {url}", soft_wrap=True, highlight=False)
                monitor = Monitor(client._session, client.keys, SERVICES, rig.exited)
                operator = Operator(client._session, client.keys, scenario, args.duration, monitor, args.shapes)
                try:
                    code = experiment(operator, args, stop, console, rig, out)
                    if code == EXIT_INTERRUPTED or not args.keep_running:
                        return code
                    console.print(f"rig running at {rig.endpoint}, rig {args.rig!r}; Ctrl-C to stop", soft_wrap=True)
                    console.print(commands(args.rig, rig.endpoint, viewer), soft_wrap=True, highlight=False)
                    while not stop.wait(0.5):
                        try:
                            died(rig)
                        except ServiceDied as exc:
                            console.print(f"graspq up: {exc}", style="red", markup=False, soft_wrap=True)
                            return EXIT_DIED
                    return code
                finally:
                    monitor.close()
                    operator.collector.close()
    except ServiceDied as exc:  # while the rig came up
        console.print(f"graspq up: {exc}", style="red", markup=False, soft_wrap=True)
        return EXIT_DIED
    except (RuntimeError, TimeoutError) as exc:
        console.print(f"graspq up: {exc}", style="red", markup=False, soft_wrap=True)
        return EXIT_STALLED
    finally:  # the recorder finishes its file when the rig stops
        if recording is not None and recording.is_file():
            console.print(f"wrote {recording} (graspq rescore, replay and record's docs: docs/recording.md)")
            report_recording(recording, out / "report", console)


def report_recording(recording: Path, folder: Path, console: Console) -> None:
    """``graspq report`` of the run's recording into ``folder``: the same grasps from the file,
    with the plots. It never changes the run's exit code: the table above is the run's verdict."""
    from services.recorder.reading import ReportError
    from services.recorder.report import report

    try:
        report(recording, folder, overwrite=True, log=lambda line: console.print(line, highlight=False))
    except (ReportError, OSError) as exc:
        console.print(f"graspq up: no report of {recording}: {exc}", style="red", markup=False, soft_wrap=True)


def experiment(
    operator: Operator, args: argparse.Namespace, stop: threading.Event, console: Console, rig: Rig, out: Path
) -> int:
    """Run the grasps, then report them; the exit code (130 when Ctrl-C cut the experiment)."""
    stopped: str | None = None
    code = EXIT_OK
    try:
        run_operator(operator, args, stop, console, rig)
    except ServiceDied as exc:
        stopped = str(exc)
        console.print(f"graspq up: {exc}; the experiment stopped", style="red", markup=False, soft_wrap=True)
        code = EXIT_DIED
    except RuntimeError as exc:  # the world's clock stalled
        stopped = str(exc)
        code = EXIT_STALLED
        console.print(f"graspq up: {exc}", style="red", markup=False, soft_wrap=True)
    interrupted = stop.is_set()
    _, verdict = report(operator, args, console, out, rig, stopped, interrupted)
    if interrupted:
        console.print("[yellow]interrupted: every process was stopped[/]")
        return EXIT_INTERRUPTED
    return code if code != EXIT_OK else verdict


def run_operator(
    operator: Operator, args: argparse.Namespace, stop: threading.Event, console: Console, rig: Rig
) -> None:
    grasps = args.selected
    progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    task = progress.add_task("grasps", total=len(grasps))

    def wait(seconds: float) -> bool:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if stop.wait(min(0.1, max(0.0, end - time.monotonic()))):
                return True
            if operator.monitor is not None:
                operator.monitor.check_exits()
            if live is not None:
                live.update(Group(progress, render(Snapshot(operator.keys.metrics, operator.collector.latest))))
        return stop.is_set()

    def on_grasp(i: int, grasp: Any, phase: str) -> None:
        progress.update(
            task,
            completed=i + (1 if phase == "opening" else 0),
            description=f"grasp {grasp.name} ({grasp.object}): {phase}",
        )
        if args.headless:
            console.print(
                f"grasp {grasp.name} ({grasp.object}, mu {operator.scenario.objects[grasp.object].mu}): {phase}"
            )
        if phase == "holding" and args.inject and i == 0:
            timer = threading.Timer(INJECT_AT * operator.hold, inject, (args.inject, rig, operator))
            timer.daemon = True
            timer.start()

    live: Live | None = None
    if args.headless:
        operator.run(wait, on_grasp, grasps)
    else:
        waiting = render(Snapshot(operator.keys.metrics))
        with Live(Group(progress, waiting), console=console, refresh_per_second=8) as live:
            operator.run(wait, on_grasp, grasps)
            progress.update(task, completed=len(operator.records))


if __name__ == "__main__":
    sys.exit(main())
