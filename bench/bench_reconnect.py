"""How soon a service publishes again after its router restarts: Zenoh's retry defaults vs graspq's.

Runs a router and ``graspq tactile --sim`` on free loopback ports, restarts the router after
outages of 0.3-2.3 s, and times from the moment the new router accepts TCP until a fresh client
receives the service's next force sample. ``zenoh defaults`` gives the service a config file
with Zenoh's own ``connect/retry`` (1 s doubling to 4 s); ``graspq default`` uses none.

    .venv/bin/python bench/bench_reconnect.py [--trials 6]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchlib import free_port, spawn, stop  # noqa: E402

from common.session import DEFAULT_RECONNECT, ZenohOptions, open_session  # noqa: E402

ZENOH_RETRY = {"connect": {"retry": {"period_init_ms": 1000, "period_max_ms": 4000, "period_increase_factor": 2}}}


def wait_port(port: int, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), 0.1).close()
            return
        except OSError:
            time.sleep(0.003)
    raise TimeoutError(f"router on port {port} did not open")


def first_sample(endpoint: str, key: str, timeout: float = 30.0) -> float:
    """Monotonic time of the first sample on ``key`` seen by a fresh client."""
    got = threading.Event()
    stamp: list[float] = []

    def on_sample(_sample: object) -> None:
        if not got.is_set():
            stamp.append(time.monotonic())
            got.set()

    with open_session(ZenohOptions(connect=[endpoint])) as session:
        session.declare_subscriber(key, on_sample)
        if not got.wait(timeout):
            raise TimeoutError(f"no sample on {key} within {timeout} s")
    return stamp[0]


def trial_set(label: str, config_file: str | None, trials: int) -> list[float]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router_cmd = ("-m", "common.router", "--no-auth", "--listen", endpoint)
    router = spawn(*router_cmd, stdout=subprocess.DEVNULL)
    wait_port(port)
    service_args = ["-m", "services.tactile", "--sim", "--rig", "rc", "--connect", endpoint, "--log-level", "ERROR"]
    if config_file:
        service_args += ["--zenoh-config", config_file]
    service = spawn(*service_args, stdout=subprocess.DEVNULL)
    key = "graspq/rc/tactile/forces"
    out: list[float] = []
    try:
        first_sample(endpoint, key, timeout=60.0)
        for i in range(trials):
            router.send_signal(signal.SIGTERM)
            router.wait(10)
            time.sleep(0.3 + 2.0 * i / max(1, trials - 1))  # outages of several lengths
            router = spawn(*router_cmd, stdout=subprocess.DEVNULL)
            wait_port(port)
            up = time.monotonic()
            out.append(first_sample(endpoint, key) - up)
            time.sleep(0.5)
    finally:
        stop(service)
        stop(router)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=6)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        zenoh_file = os.path.join(tmp, "zenoh-retry.json5")
        Path(zenoh_file).write_text(json.dumps(ZENOH_RETRY))
        rows = [
            ("zenoh defaults (1 s doubling to 4 s)", zenoh_file),
            (f"graspq default (0.1 s doubling to {DEFAULT_RECONNECT:g} s)", None),
        ]
        print("router restart -> next force sample at a fresh client, s")
        for label, config_file in rows:
            times = trial_set(label, config_file, args.trials)
            print(
                f"  {label:42s} median {statistics.median(times):5.2f}  max {max(times):5.2f}   "
                + " ".join(f"{t:.2f}" for t in times)
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
