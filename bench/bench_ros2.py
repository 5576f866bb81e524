"""ROS 2 bridge at the full force rate: added latency, drops and CPU of ``graspq ros2``.

Starts a router and ``python -m services.ros2`` (out side), publishes ``tactile/forces`` (four
fingers) at 1 kHz for ~5 s and subscribes both to the graspq key and to the four ROS topics
(rmw_zenoh keys). The added latency of a sample is its arrival on a ROS key minus its arrival on
the graspq key, in the same process: what the bridge adds (decode, CDR, attachment, one more hop).
Prints p50/p99 for the first and last finger sent, lost samples, and the bridge's CPU, for two
layouts run back to back: the bridge as a client of ``graspq router``, and the bridge as the router
itself (``graspq ros2 --router``), where a sample reaches the ROS keys without a second hop.
Run: ``.venv/bin/python bench/bench_ros2.py [seconds] [client|router]``.
"""

from __future__ import annotations

import os
import struct
import sys
import threading
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchlib import cpu_seconds, free_port, percentile, spawn, stop  # noqa: E402

from common.messages import FINGERS, Forces, unpack_map  # noqa: E402
from common.session import ZenohOptions, open_session  # noqa: E402
from services.ros2 import codec  # noqa: E402

RATE = 1000.0


LAYOUTS = {
    "client": "the bridge a client of graspq router",
    "router": "the bridge as the router (--router)",
}


def main() -> int:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 5.0
    layouts = sys.argv[2:] or list(LAYOUTS)
    unknown = [x for x in layouts if x not in LAYOUTS]
    if unknown:
        print(f"bench_ros2: layout {unknown[0]!r} is not one of {', '.join(LAYOUTS)}", file=sys.stderr)
        return 2
    p50s: dict[str, float] = {}
    for layout in layouts:
        p50 = run(seconds, layout)
        if p50 is None:
            return 1
        p50s[layout] = p50
    if len(p50s) == 2:
        print(f"added p50 of the last finger, router / client layout: {p50s['router'] / p50s['client']:.2f}")
    return 0


def run(seconds: float, layout: str) -> float | None:
    """One layout's run; returns the last finger's added p50 (ms), None when the bridge never published."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = None
    if layout == "router":
        bridge = spawn("-m", "services.ros2", "--rig", "bench", "--router", "--listen", endpoint, "--no-auth")
    else:
        router = spawn("-m", "common.router", "--listen", endpoint, "--no-auth")
        bridge = spawn("-m", "services.ros2", "--rig", "bench", "--connect", endpoint)
    lock = threading.Lock()
    direct: dict[tuple[int, int], float] = {}  # ROS stamp -> arrival on the graspq key
    ros: dict[str, dict[tuple[int, int], float]] = {f: {} for f in FINGERS}
    topic_of = {f"0/graspq/bench/tactile/{f}/wrench": f for f in FINGERS}
    try:
        with open_session(ZenohOptions(mode="client", connect=[endpoint]), retry=True) as session:

            def on_direct(sample: zenoh.Sample) -> None:
                now = time.perf_counter()
                t = codec.ros_time(unpack_map(sample.payload.to_bytes())["stamp"])
                with lock:
                    direct[(t.sec, t.nanosec)] = now

            def on_ros(sample: zenoh.Sample) -> None:
                now = time.perf_counter()
                finger = topic_of[str(sample.key_expr).rsplit("/", 2)[0]]
                stamp = struct.unpack_from("<iI", sample.payload.to_bytes(), 4)
                with lock:
                    ros[finger][stamp] = now

            subs = [
                session.declare_subscriber("graspq/bench/tactile/forces", on_direct),
                session.declare_subscriber("0/graspq/bench/tactile/*/wrench/**", on_ros),
            ]
            pub = session.declare_publisher(
                "graspq/bench/tactile/forces", congestion_control=zenoh.CongestionControl.BLOCK, express=True
            )
            fingers = {f: [0.1, 0.2, 1.5] for f in FINGERS}
            deadline = time.monotonic() + 30
            seq = 0
            while not ros["index"] and time.monotonic() < deadline:  # until the bridge is up and matched
                pub.put(Forces(time.time(), seq, fingers).encode())
                seq += 1
                time.sleep(0.01)
            if not ros["index"]:
                print("bench_ros2: the bridge never published", file=sys.stderr)
                return None
            time.sleep(0.5)
            with lock:
                direct.clear()
                for d in ros.values():
                    d.clear()
            sent: list[tuple[int, int]] = []
            cpu0, wall0 = cpu_seconds(bridge.pid), time.monotonic()
            start = time.perf_counter()
            n = int(seconds * RATE)
            for i in range(n):
                target = start + i / RATE
                while (delay := target - time.perf_counter()) > 0:
                    time.sleep(min(delay, 0.0005))
                stamp = time.time()
                t = codec.ros_time(stamp)
                sent.append((t.sec, t.nanosec))
                pub.put(Forces(stamp, seq, fingers).encode())
                seq += 1
            rate = n / (time.perf_counter() - start)
            sent_for = time.monotonic() - wall0
            drained = time.monotonic() + 30.0  # a bridge that fell behind still delivers: wait for it
            last = -1
            while time.monotonic() < drained:
                time.sleep(1.0)
                with lock:
                    count = sum(len(d) for d in ros.values())
                if count == last:
                    break
                last = count
            behind = time.monotonic() - wall0 - sent_for
            cpu = (cpu_seconds(bridge.pid) - cpu0) / (time.monotonic() - wall0)
            del subs
    finally:
        stop(bridge)
        stop(router)
    with lock:
        lost = {f: sum(1 for s in sent if s not in ros[f]) for f in FINGERS}
        lost_direct = sum(1 for s in sent if s not in direct)
        added = {
            f: [1e3 * (ros[f][s] - direct[s]) for s in sent if s in ros[f] and s in direct] for f in ("index", "thumb")
        }
    print(f"ros2 bridge, {LAYOUTS[layout]}: {n} force samples at {rate:.0f} Hz, 4 fingers each, over {seconds:.1f} s")
    for finger, values in added.items():
        print(
            f"  added latency, {finger:<5} (sent {'first' if finger == 'index' else 'last'}): "
            f"p50 {percentile(values, 0.5):.3f} ms, p99 {percentile(values, 0.99):.3f} ms"
        )
    print(f"  lost on the ROS keys: {sum(lost.values())} of {4 * n} ({lost}); on the graspq key: {lost_direct}")
    print(f"  bridge CPU: {100 * cpu:.0f} % of one core, from the first sample until the ROS keys went quiet")
    print(f"  the last ROS samples came within {behind:.1f} s after the last was sent (1 s of it is the quiet check)")
    print(f"  load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    return percentile(added["thumb"], 0.5)


if __name__ == "__main__":
    sys.exit(main())
