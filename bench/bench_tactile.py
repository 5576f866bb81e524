"""Tactile service at 1 kHz: sustained publish rate and sample-to-publish latency over Zenoh.

Starts a router and ``python -m services.tactile --sim`` (4-channel simulated DAQ at 1000 Hz),
subscribes for ~5 s and prints the rate, lost messages and latency (receive time - stamp).
Run: ``.venv/bin/python bench/bench_tactile.py [seconds]``.
"""

from __future__ import annotations

import statistics
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchlib import free_port, percentile, spawn, stop  # noqa: E402

from common.messages import Forces, unpack_map  # noqa: E402
from common.session import ZenohOptions, open_session  # noqa: E402


def main() -> int:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 5.0
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = spawn("-m", "common.router", "--listen", endpoint, "--no-auth")
    service = spawn("-m", "services.tactile", "--sim", "--connect", endpoint, "--rig", "bench", "--state-file", "")
    lock = threading.Lock()
    received: list[tuple[float, float, int]] = []
    try:
        with open_session(ZenohOptions(mode="client", connect=[endpoint]), retry=True) as session:

            def on_sample(sample: object) -> None:
                now = time.time()
                msg = Forces.decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
                with lock:
                    received.append((now, msg.stamp, msg.seq))

            sub = session.declare_subscriber("graspq/bench/tactile/forces", on_sample)
            deadline = time.monotonic() + 30
            while not received and time.monotonic() < deadline:
                time.sleep(0.05)
            if not received:
                print("no forces received within 30 s")
                return 1
            time.sleep(1.0)  # warm-up
            with lock:
                received.clear()
            time.sleep(seconds)
            with lock:
                window = list(received)
            status = {}
            for reply in session.get("graspq/bench/tactile/status", timeout=3):
                if reply.ok is not None:
                    status = unpack_map(reply.ok.payload.to_bytes())
            sub.undeclare()
    finally:
        stop(service)
        stop(router)
    span = window[-1][0] - window[0][0]
    seqs = [s for _, _, s in window]
    lost = (seqs[-1] - seqs[0] + 1) - len(seqs)
    latency_ms = [(now - stamp) * 1e3 for now, stamp, _ in window]
    print(f"tactile --sim 1 kHz over {span:.2f} s: {len(window) / span:.1f} msg/s")
    print(f"  messages {len(window)}, lost (seq gaps) {lost}")
    print(
        f"  latency stamp->receive: p50 {percentile(latency_ms, 0.5):.3f} ms, "
        f"p99 {percentile(latency_ms, 0.99):.3f} ms, max {max(latency_ms):.3f} ms, "
        f"mean {statistics.fmean(latency_ms):.3f} ms"
    )
    if status:
        print(f"  service counters: {status.get('counters')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
