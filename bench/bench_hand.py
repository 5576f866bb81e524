"""Hand service rates: joints published over Zenoh by ``graspq hand --sim`` and driver sets over slcan, 5 s each.

The service is then asked its status ten times a second for 30 s (the latency and the watchdog
trips of the 30 ms position watchdog), idle and beside CPU-bound processes (``--load N``, default 2).
The slcan run is repeated beside the same load, as on a busy lab PC,
each time beside the same driver on python-can's own slcan bus (one byte per read call: the
baseline of ``services/hand/bus.py``). ``--compare-head`` also runs the driver of the last commit
(``git show HEAD:...``) the same way.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchlib import percentile, tree_cpu_seconds  # noqa: E402

from common.messages import Joints  # noqa: E402
from services.hand.driver import AllegroDriver, BusFault  # noqa: E402
from services.hand.service import HandConfig  # noqa: E402
from tests.helpers import Proc, client, query_map, service_status, start_router  # noqa: E402

SECONDS = 5.0
STATUS_SECONDS = 30.0


def bench_service(load: int = 0) -> dict[str, float]:
    """Joints over Zenoh, then status queries 10 a second for STATUS_SECONDS (the fuzz rig's
    check); returns the status latency's p99 and worst (s). A query that times out counts as
    unanswered, its wait as the timeout."""
    proc, endpoint = start_router()
    with proc, Proc("-m", "services.hand", "--sim", "--connect", endpoint, "--rig", "bench") as hand:
        service_status(endpoint, "bench", "hand")
        stamps: list[float] = []
        lock = threading.Lock()

        def on(sample: object) -> None:
            msg = Joints.decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
            with lock:
                stamps.append(msg.stamp)

        with client(endpoint) as session, cpu_hogs(load):
            session.declare_subscriber("graspq/bench/hand/joints", on)
            time.sleep(1.0)
            with lock:
                stamps.clear()
            c0, t0 = tree_cpu_seconds(hand.pid), time.monotonic()
            time.sleep(SECONDS)
            c1, t1 = tree_cpu_seconds(hand.pid), time.monotonic()
            with lock:
                n = len(stamps)
                span = stamps[-1] - stamps[0] if n > 1 else 0.0
            before = query_map(session, "graspq/bench/hand/status", timeout=10)[0]["counters"]
            waits, unanswered, end = [], 0, time.monotonic() + STATUS_SECONDS
            while time.monotonic() < end:
                q0 = time.monotonic()
                try:
                    unanswered += not query_map(session, "graspq/bench/hand/status", timeout=10)
                except RuntimeError:  # Zenoh's timeout reply: the service did not answer in 10 s
                    unanswered += 1
                waits.append(time.monotonic() - q0)
                time.sleep(0.1)
            after = query_map(session, "graspq/bench/hand/status", timeout=10)[0]["counters"]
    where = f"beside {load} CPU-bound processes" if load else "idle host"
    print(
        f"hand --sim over zenoh ({where}): {n / (t1 - t0):.1f} joints msgs/s received (hand clock "
        f"{n / span:.1f} Hz), service CPU {100 * (c1 - c0) / (t1 - t0):.0f} % of a core (its guardian and "
        "the simulator included)"
    )
    p50, p99, worst = percentile(waits, 0.5), percentile(waits, 0.99), max(waits)
    trips = after.get("can_watchdog", 0) - before.get("can_watchdog", 0)
    print(
        f"hand status ({where}, {len(waits)} queries in {STATUS_SECONDS:.0f} s): p50 {1e3 * p50:.1f} ms, "
        f"p99 {1e3 * p99:.1f} ms, worst {1e3 * worst:.0f} ms, {unanswered} unanswered; watchdog trips {trips}"
    )
    return {"p99": p99, "worst": worst}


@contextlib.contextmanager
def cpu_hogs(n: int) -> Iterator[None]:
    """``n`` busy-looping processes for the duration, ended by PID."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for h in hogs:
            h.kill()
            h.wait()


def head_driver() -> Any:
    """The AllegroDriver class of the last commit, loaded beside the working tree's."""
    src = subprocess.run(
        ["git", "show", "HEAD:services/hand/driver.py"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    tmp = Path(tempfile.mkdtemp()) / "driver_head.py"
    tmp.write_text(src)
    spec = importlib.util.spec_from_file_location("services.hand.driver_head", tmp)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the class is made
    spec.loader.exec_module(mod)
    return mod.AllegroDriver


class StockSlcanDriver(AllegroDriver):
    """The driver on python-can's own slcan bus, for the baseline."""

    def _open_bus(self) -> None:
        try:
            self._bus = can.Bus(interface="slcan", channel=self.channel, bitrate=self.bitrate, **self.bus_kwargs)
        except Exception as exc:
            raise BusFault(f"cannot open slcan {self.channel}: {exc}") from exc


def bench_slcan(driver_cls: Any = AllegroDriver, label: str = "", load: int = 0) -> None:
    with Proc("-m", "services.hand.simulator", "--slcan") as sim, cpu_hogs(load):
        path = sim.readline(timeout=60)
        periods = HandConfig().watchdog_periods  # as the service runs it
        with driver_cls("slcan", path, watchdog_periods=periods, bus_kwargs={"sleep_after_open": 0}) as drv:
            c0, w0 = time.process_time(), time.monotonic()
            n = 0
            while time.monotonic() - w0 < SECONDS:
                if drv.read(0.1) is not None:
                    n += 1
            dt = time.monotonic() - w0
            where = f"beside {load} CPU-bound processes" if load else "idle host"
            print(
                f"driver{label} over slcan pty (separate simulator process, {where}): {n / dt:.1f} sets/s, "
                f"driver CPU {100 * (time.process_time() - c0) / dt:.0f} % of a core, "
                f"incomplete sets {drv.counters['incomplete_set']}, "
                f"watchdog faults {drv.counters['watchdog']} ({periods} periods), "
                f"bus faults {drv.counters['bus_error']}, sets skipped for a newer one {drv.counters['behind']}"
            )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--load", type=int, default=2, help="CPU-bound processes beside the loaded run")
    parser.add_argument("--compare-head", action="store_true", help="also run the last commit's driver")
    args = parser.parse_args()
    idle, loaded = bench_service(), bench_service(args.load)
    print(
        f"hand status beside {args.load} CPU-bound processes against idle, same run: p99 "
        f"{loaded['p99'] / idle['p99']:.1f}x, worst {loaded['worst'] / idle['worst']:.1f}x"
    )
    old = head_driver() if args.compare_head else None
    for load in (0, args.load):  # each run beside the last commit's, so both see the same host
        bench_slcan(load=load)
        bench_slcan(StockSlcanDriver, " (python-can's slcan read)", load=load)
        if old is not None:
            bench_slcan(old, " (HEAD)", load=load)
