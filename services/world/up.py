"""``graspq up``: run a whole simulated rig and the paper's experiment, then print Table I.

Starts the router, the world simulator (Allegro on slcan over a pty, OptoForce DAQ and Fastrak on
ptys) and the four services as separate processes; the operator runs each grasp; the table is
printed and written to ``runs/<timestamp>/``. Ctrl-C stops every process and prints what was
measured so far.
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
from types import FrameType
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from common.client import Client
from common.keys import check_rig
from common.watch import render
from services.world.operator import Operator, summarise
from services.world.results import rich_table, write
from services.world.rig import ROOT, SERVICES, Rig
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
    args = p.parse_args(argv)
    try:
        check_rig(args.rig)
        if args.duration is not None and not args.duration > 0:
            raise ValueError(f"--duration: expected seconds > 0, got {args.duration}")
        if not 0 < args.port < 65536:
            raise ValueError(f"--port: {args.port} is not a TCP port")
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


def wait_alive(client: Client, rig: Rig, stop: threading.Event, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not stop.is_set():
        rig.check()
        up = set(client.alive(timeout=1.0))
        if up >= set(SERVICES):
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"services not up within {timeout} s: missing {sorted(set(SERVICES) - up)}")
        stop.wait(0.2)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    console = Console()
    scenario = args.scenario_obj
    out = Path(args.out) if args.out else ROOT / "runs" / datetime.now().strftime("%Y%m%d-%H%M%S")
    stop = threading.Event()
    interrupted = {"flag": False}

    def on_signal(signum: int, frame: FrameType | None) -> None:
        interrupted["flag"] = True
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)

    from services.quality import evaluate

    rows: list[dict[str, Any]] = []
    operator: Operator | None = None
    console.print(
        f"[bold]graspq up[/]: scenario {scenario.name!r}, {len(args.selected)} grasps; logs in {out / 'logs'}"
    )
    try:
        with Rig(args.scenario, scenario, args.rig, args.port, out / "logs") as rig:
            rig.start()
            console.print(f"router at {rig.endpoint}  (watch: graspq watch --rig {args.rig} --connect {rig.endpoint})")
            with Client(args.rig, [rig.endpoint]) as client:
                wait_alive(client, rig, stop)
                if stop.is_set():
                    raise KeyboardInterrupt
                operator = Operator(client._session, client.keys, scenario, args.duration)
                run_operator(operator, args, stop, console, rig)
                if args.keep_running and not stop.is_set():
                    console.print(f"rig running at {rig.endpoint}; Ctrl-C to stop")
                    while not stop.wait(0.5):
                        rig.check()
                operator.collector.close()
    except (RuntimeError, TimeoutError) as exc:
        console.print(f"[red]graspq up: {exc}[/]")
        return 1
    except KeyboardInterrupt:
        interrupted["flag"] = True
    finally:
        if operator is not None:
            rows = [
                summarise(r, evaluate, scenario.edges, scenario.rho)
                for r in operator.records
                if r.metrics or r.complete
            ]
            if rows:
                title = f"graspq: grasp quality, scenario {scenario.name}" + (
                    " (interrupted)" if interrupted["flag"] else ""
                )
                console.print(rich_table(rows, title))
                for path in write(rows, out, title):
                    console.print(f"wrote {path}")
    if interrupted["flag"]:
        console.print("[yellow]interrupted: every process was stopped[/]")
        return 130
    return 0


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
            rig.check()
            if live is not None:
                live.update(Group(progress, render(operator.collector.latest)))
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

    live: Live | None = None
    if args.headless:
        operator.run(wait, on_grasp, grasps)
    else:
        with Live(Group(progress, render(None)), console=console, refresh_per_second=8) as live:
            operator.run(wait, on_grasp, grasps)
            progress.update(task, completed=len(operator.records))


if __name__ == "__main__":
    sys.exit(main())
