"""Tracker speed: parser throughput, driver rate over a pty, and the service's Zenoh publish rate."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchlib import free_port, percentile, spawn, stop  # noqa: E402

from common.messages import Pose  # noqa: E402
from common.session import ZenohOptions, open_session  # noqa: E402
from services.tracker import protocol as proto  # noqa: E402
from services.tracker.driver import FastrakDriver, output_items  # noqa: E402
from services.tracker.simulator import FastrakSimulator, demo_trajectory  # noqa: E402


def bench_parser() -> None:
    for fmt in ("ascii", "binary"):
        items = output_items(fmt, "quaternion")
        binary = fmt == "binary"
        rec = proto.encode_record(1, items, {2: (12.3, -4.5, 6.7), 11: (0.5, 0.5, 0.5, 0.5)}, binary=binary)
        data = rec * 20000
        parser = proto.RecordParser(items, binary=binary)
        t = time.perf_counter()
        n = 0
        for i in range(0, len(data), 4096):
            n += len(parser.feed(data[i : i + 4096]))
        dt = time.perf_counter() - t
        print(f"parser {fmt:6s}: {n / dt:10.0f} records/s ({len(rec)}-byte records)")


def bench_driver(seconds: float = 3.0) -> None:
    for fmt in ("ascii", "binary"):
        with FastrakSimulator() as sim:
            sim.set_trajectory(1, demo_trajectory)
            t = time.perf_counter()
            with FastrakDriver(sim.path, fmt=fmt) as drv:
                opened = time.perf_counter() - t
                n, t0 = 0, time.monotonic()
                while time.monotonic() - t0 < seconds:
                    n += len(drv.read(0.1))
                rate = n / (time.monotonic() - t0)
            print(f"driver {fmt:6s}: open {opened * 1000:.0f} ms, {rate:.1f} poses/s over {seconds:.0f} s")


def bench_service(seconds: float = 5.0) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    devnull = subprocess.DEVNULL
    router = spawn("-m", "common.router", "--listen", endpoint, "--no-auth", stdout=devnull, env=env)
    svc = None
    try:
        time.sleep(1.0)
        svc = spawn("-m", "services.tracker", "--sim", "--connect", endpoint, "--rig", "bench", stdout=devnull, env=env)
        got: list[tuple[float, Pose]] = []
        lock = threading.Lock()

        def cb(sample: object) -> None:
            msg = Pose.decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
            with lock:
                got.append((time.time(), msg))

        with open_session(ZenohOptions(mode="client", connect=[endpoint])) as session:
            sub = session.declare_subscriber("graspq/bench/tracker/pose", cb)
            deadline = time.monotonic() + 20
            while not got and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(seconds)
            sub.undeclare()
        with lock:
            samples = list(got)
        if len(samples) < 2:
            print("service: no poses received")
            return
        span = samples[-1][0] - samples[0][0]
        lat = [rx - msg.stamp for rx, msg in samples]
        gaps = sum(b.seq - a.seq - 1 for (_, a), (_, b) in itertools.pairwise(samples))
        print(
            f"service binary: {(len(samples) - 1) / span:.1f} poses/s over {span:.1f} s, "
            f"seq gaps {gaps}, read->subscriber latency median {percentile(lat, 0.5) * 1000:.2f} ms, "
            f"p99 {percentile(lat, 0.99) * 1000:.2f} ms"
        )
    finally:
        stop(svc)
        stop(router)


if __name__ == "__main__":
    bench_parser()
    bench_driver()
    bench_service()
