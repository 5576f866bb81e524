"""Hand service rates: joints published over Zenoh by ``graspq hand --sim`` and driver sets over slcan, 5 s each."""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from common.messages import Joints  # noqa: E402
from services.hand.driver import AllegroDriver  # noqa: E402
from tests.helpers import Proc, client, service_status, start_router  # noqa: E402

SECONDS = 5.0


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_service() -> None:
    proc, endpoint = start_router()
    with proc, Proc("-m", "services.hand", "--sim", "--connect", endpoint, "--rig", "bench") as hand:
        service_status(endpoint, "bench", "hand")
        stamps: list[float] = []
        lock = threading.Lock()

        def on(sample: object) -> None:
            msg = Joints.decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
            with lock:
                stamps.append(msg.stamp)

        with client(endpoint) as session:
            session.declare_subscriber("graspq/bench/hand/joints", on)
            time.sleep(1.0)
            with lock:
                stamps.clear()
            c0, t0 = cpu_seconds(hand.pid), time.monotonic()
            time.sleep(SECONDS)
            c1, t1 = cpu_seconds(hand.pid), time.monotonic()
            with lock:
                n = len(stamps)
                span = stamps[-1] - stamps[0] if n > 1 else 0.0
        print(
            f"hand --sim over zenoh: {n / (t1 - t0):.1f} joints msgs/s received (hand clock {n / span:.1f} Hz), "
            f"service CPU {100 * (c1 - c0) / (t1 - t0):.0f} % of a core (simulator included)"
        )


def bench_slcan() -> None:
    with Proc("-m", "services.hand.simulator", "--slcan") as sim:
        path = sim.readline()
        with AllegroDriver("slcan", path, bus_kwargs={"sleep_after_open": 0}) as drv:
            c0, w0 = time.process_time(), time.monotonic()
            n = 0
            while time.monotonic() - w0 < SECONDS:
                if drv.read_set(0.1) is not None:
                    n += 1
            dt = time.monotonic() - w0
            print(
                f"driver over slcan pty (separate simulator process): {n / dt:.1f} sets/s, "
                f"driver CPU {100 * (time.process_time() - c0) / dt:.0f} % of a core, "
                f"incomplete sets {drv.counts['incomplete_set']}"
            )


if __name__ == "__main__":
    bench_service()
    bench_slcan()
