"""Soak: the rig's services (router; hand, tactile and tracker ``--sim``; quality) on loopback for
``SOAK_S`` seconds (default 600), with a client taking the metrics, querying every service's
status, latest, history and evaluate once a second and moving the hand every 10 s.

Prints, per process (and its children, e.g. the hand's guardian and service), the resident memory,
open file descriptors and threads after a warm-up under the same load, halfway and at the end, and
says whether any grew: fds or threads by more than 2, or memory over the second half by more than 5 MiB + 5 %
(the first half is left for caches and allocator arenas to fill).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.messages import ENCODING
from services.quality.warm_up import warm_up
from tests.helpers import client, query_map
from tests.netlab import DEVICES, GRASP, LoopbackRig, MetricsLog

RIG = "soak"
WARMUP_S = 15.0
QUERIES = len(DEVICES) + 4  # a second: each status, latest, history, evaluate


def children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            continue
    return out


def usage(pid: int) -> dict[str, float]:
    """RSS (MiB), open fds and threads of ``pid`` (Linux /proc); empty when it is gone."""
    try:
        status = dict(
            line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines() if ":" in line
        )
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return {}
    return {"rss": int(status["VmRSS"].split()[0]) / 1024, "fds": fds, "threads": int(status["Threads"])}


def snapshot(pids: dict[str, int]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for name, pid in pids.items():
        out[name] = usage(pid)
        for child in children(pid):
            out[f"{name}/{child}"] = usage(child)
    return out


def exercise(session: Any, step: int) -> int:
    """One second's queries (and every tenth a hand move); how many got no reply."""
    root = f"graspq/{RIG}"
    unanswered = 0
    for name in (*DEVICES, "quality"):
        unanswered += not list(session.get(f"{root}/{name}/status", timeout=5.0))
    for selector in ("quality/latest", "quality/history?n=50"):
        unanswered += not list(session.get(f"{root}/{selector}", timeout=5.0))
    unanswered += not list(session.get(f"{root}/quality/evaluate", payload=msgpack.packb(GRASP),
                                       encoding=zenoh.Encoding(ENCODING), timeout=5.0))  # fmt: skip
    if step % 10 == 0:
        session.put(f"{root}/hand/servo", "on")
        session.put(f"{root}/hand/target", msgpack.packb({"pose": "pinch" if step % 20 else "open"}))
    return unanswered


def exercise_for(session: Any, seconds: float, tick: Callable[[float], None] | None = None) -> tuple[int, int]:
    """Run ``exercise`` once a second for ``seconds``; (steps, queries without a reply)."""
    t0, step, unanswered = time.monotonic(), 0, 0
    while (elapsed := time.monotonic() - t0) < seconds:
        if tick is not None:
            tick(elapsed)
        step += 1
        unanswered += exercise(session, step)
        time.sleep(max(0.0, t0 + step - time.monotonic()))
    return step, unanswered


def main() -> int:
    seconds = float(os.environ.get("SOAK_S", "600"))
    warm_up()
    with tempfile.TemporaryDirectory() as state:
        rig = LoopbackRig(RIG, state, quality_args=("--log-level", "WARNING"))
        try:
            return soak(rig, seconds)
        finally:
            rig.close()


def soak(rig: LoopbackRig, seconds: float) -> int:
    pids = {"router": rig.router.pid, **{name: proc.pid for name, proc in rig.procs.items()}}
    with client(rig.endpoint) as session:
        for name in (*DEVICES, "quality"):
            deadline = time.monotonic() + 90
            while not _answers(session, name) and time.monotonic() < deadline:
                time.sleep(0.5)
        metrics = MetricsLog(session, RIG)
        exercise_for(session, WARMUP_S)  # the same load before the first snapshot: one-time growth is not counted
        start, count0 = snapshot(pids), metrics.count()
        mid: dict[str, dict[str, float]] = {}

        def halfway(elapsed: float) -> None:
            if not mid and elapsed >= seconds / 2:
                mid.update(snapshot(pids))

        steps, unanswered = exercise_for(session, seconds, halfway)
        end = snapshot(pids)
        got = metrics.count() - count0
        status = query_map(session, f"graspq/{RIG}/quality/status")[0]
    mid = mid or start
    print(f"soak: {seconds:.0f} s after a {WARMUP_S:.0f} s warm-up; {got} metrics ({got / seconds:.1f} Hz), "
          f"{steps * QUERIES} queries of which {unanswered} got no reply; quality {status['state']}")  # fmt: skip
    print("soak: process | RSS MiB start / half / end | fds start / end | threads start / end | verdict")
    grew = 0
    for name in start:
        a, m, b = start[name], mid.get(name, {}), end.get(name, {})
        if not a or not b:
            print(f"soak: {name} | gone before the end")
            grew += 1
            continue
        m = m or a
        growth = []
        if b["fds"] - a["fds"] > 2:
            growth.append("fds")
        if b["threads"] - a["threads"] > 2:
            growth.append("threads")
        if b["rss"] - m["rss"] > 5 + 0.05 * m["rss"]:
            growth.append("memory")
        grew += bool(growth)
        print(
            f"soak: {name} | {a['rss']:.1f} / {m['rss']:.1f} / {b['rss']:.1f} | {a['fds']:.0f} / {b['fds']:.0f} "
            f"| {a['threads']:.0f} / {b['threads']:.0f} | {'GROWS: ' + ', '.join(growth) if growth else 'no growth'}"
        )
    print(f"soak: {'no process grew' if not grew else f'{grew} process(es) grew or died'}; dropped by quality "
          f"{status['counters']['dropped']}")  # fmt: skip
    return 0


def _answers(session: Any, name: str) -> bool:
    try:
        return bool(query_map(session, f"graspq/{RIG}/{name}/status", timeout=1.0))
    except RuntimeError:
        return False


if __name__ == "__main__":
    sys.exit(main())
