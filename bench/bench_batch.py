"""Batched scoring (``services.quality.batch_quality``) against graspq's own per-call loop, and the tail.

Rows of issue 20, each on the same random grasps in the same process: grasps/s of one batch call
against a loop of ``grasp_quality`` calls (one core), with the values compared exactly; then
``workers=2`` against ``workers=1`` (both cores); then the tail: over a random sweep of
force-closure grasps (3-6 contacts, m 4-16, mu 0.1-1.0, both cases) the slowest call as a
ratio to the median of its size (n, m), with the fallbacks the batch reported.
Run: .venv/bin/python bench/bench_batch.py [--scale X]; GRASPQ_TAIL_SWEEP=100000 for the full sweep.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from services.quality import batch_quality, grasp_quality
from services.quality.core.lrw import RETRIED, SEARCHED_Q, SEARCHED_Q_SUM

#: (label, contacts, edges, values, cases, target grasps/s, batch size)
ROWS = [
    ("Q' only, case A, 3 contacts m = 6", 3, 6, ("q_lrw_sum",), ("unit",), 100_000, 4000),
    ("Q and Q', both cases, 3 contacts m = 6", 3, 6, ("q_lrw", "q_lrw_sum"), ("unit", "measured"), 10_000, 1000),
    ("Q and Q', both cases, 4 contacts m = 8", 4, 8, ("q_lrw", "q_lrw_sum"), ("unit", "measured"), 3_000, 300),
    ("Q and Q', both cases, 6 contacts m = 8", 6, 8, ("q_lrw", "q_lrw_sum"), ("unit", "measured"), 1_000, 100),
]


def grasps(rng: np.random.Generator, size: int, n: int):
    """Contacts around a 5 cm sphere, forces roughly inwards (0.5-8 N), mu 0.3-1.0: mostly force closure."""
    a = 2 * np.pi * np.arange(n) / n
    z = np.array([0.6 * (-1) ** i for i in range(n)]) if n > 3 else np.zeros(n)
    p = np.stack([np.cos(a), np.sin(a), z], axis=1) + 0.3 * rng.normal(size=(size, n, 3))
    p = 0.05 * p / np.linalg.norm(p, axis=2, keepdims=True)
    forces = (-p / 0.05 + 0.2 * rng.normal(size=(size, n, 3))) * rng.uniform(0.5, 8.0, size=(size, n, 1))
    return p, forces, rng.uniform(0.3, 1.0, size=size)


def loop(p, forces, mu, m, values, cases):
    """The per-call baseline: one ``grasp_quality`` per grasp, the same values out."""
    out = np.full((len(p), 2, 2), np.nan)
    for b in range(len(p)):
        mags = np.linalg.norm(forces[b], axis=1)
        q = grasp_quality(p[b], forces[b], mu[b], m, magnitudes=mags if "measured" in cases else None, values=values)
        for c, case in enumerate((q.unit, q.measured)):
            if case is not None and ("unit", "measured")[c] in cases:
                out[b, c] = case.q_lrw, case.q_lrw_sum
    return out


def table(out) -> np.ndarray:
    return np.stack([np.stack([out[c]["q_lrw"], out[c]["q_lrw_sum"]], axis=1) for c in ("unit", "measured")], axis=1)


def timed(fn, reps: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(reps):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return min(times), result


def tail(rng: np.random.Generator, size: int) -> None:
    """Per-call times over a random sweep, grouped by (n, m), force-closure grasps only."""
    shapes = [(int(rng.integers(3, 7)), int(rng.integers(4, 17))) for _ in range(size)]
    by_size: dict[tuple[int, int], list[float]] = defaultdict(list)  # CPU time of this thread
    slowest_wall = 0.0  # wall time, for comparison: on a shared machine it also holds preemption
    flags: dict[int, int] = defaultdict(int)
    worst: tuple[float, tuple[int, int], int] = (0.0, (0, 0), -1)
    for k, (n, m) in enumerate(shapes):
        p = rng.normal(size=(1, n, 3))
        p = 0.05 * p / np.linalg.norm(p, axis=2, keepdims=True)
        forces = (-p + 0.02 * rng.normal(size=(1, n, 3))) * rng.uniform(0.2, 8.0, size=(1, n, 1)) * 20
        mu = rng.uniform(0.1, 1.0)
        mags = np.linalg.norm(forces[0], axis=1)
        t0, c0 = time.perf_counter(), time.thread_time()
        q = grasp_quality(p[0], forces[0], mu, m, rho=10.0, magnitudes=mags)
        took, wall = time.thread_time() - c0, time.perf_counter() - t0
        if not q.unit.force_closure:
            continue
        by_size[(n, m)].append(took)
        slowest_wall = max(slowest_wall, wall)
        out = batch_quality(p, forces, mu, m, rho=10.0)
        for bit in (RETRIED, SEARCHED_Q, SEARCHED_Q_SUM):
            flags[bit] += bool(out["fallback"][0] & bit)
        if took > worst[0]:
            worst = (took, (n, m), k)
    ratios = []
    for key, times in by_size.items():
        if len(times) >= 5:
            ratios.append((max(times) / statistics.median(times), key, max(times), statistics.median(times)))
    ratios.sort(reverse=True)
    calls = sum(len(t) for t in by_size.values())
    print(f"tail (thread CPU time per call): {calls} force-closure grasps of {size} "
          "(GRASPQ_TAIL_SWEEP sets the sweep; the issue's is 100,000)")  # fmt: skip
    for ratio, (n, m), top, med in ratios[:3]:
        print(f"  worst/median {ratio:5.1f}x at {n} contacts m = {m} ({1e3 * top:.2f} ms against {1e3 * med:.2f} ms)")
    print(f"  slowest call {1e3 * worst[0]:.2f} ms CPU ({worst[1][0]} contacts, m = {worst[1][1]}); target: <= 20x; "
          f"slowest wall time {1e3 * slowest_wall:.2f} ms")  # fmt: skip
    print(f"  fallbacks: hull retried {flags[RETRIED]}, Minkowski searched {flags[SEARCHED_Q]}, "
          f"union searched {flags[SEARCHED_Q_SUM]}")  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=1.0, help="multiply every batch size")
    parser.add_argument("--reps", type=int, default=3)
    args = parser.parse_args()
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    rng = np.random.default_rng(2026)
    print("batched scoring vs graspq's own per-call loop (one core; best of --reps; a shared machine moves these)")
    batch_quality(*grasps(rng, 2, 3)[:2], 0.5, 6)  # compile
    for label, n, m, values, cases, target, size in ROWS:
        size = max(4, int(size * args.scale))
        p, forces, mu = grasps(rng, size, n)
        if cores:
            os.sched_setaffinity(0, {cores[0]})
        t_batch, out = timed(lambda: batch_quality(p, forces, mu, m, values=values, cases=cases), args.reps)  # noqa: B023
        t_loop, want = timed(lambda: loop(p, forces, mu, m, values, cases), 1)  # noqa: B023
        got = table(out)
        same = np.array_equal(got, want, equal_nan=True)
        rate = size / t_batch
        print(f"{label}: {rate:,.0f} grasps/s batched (target {target:,}), {size / t_loop:,.0f}/s per call, "
              f"ratio {t_loop / t_batch:.1f}x; values equal: {same}; "
              f"force closure {out['unit']['force_closure'].mean():.0%}")  # fmt: skip
        if cores:
            os.sched_setaffinity(0, set(cores))
    if len(cores) >= 2:
        p, forces, mu = grasps(rng, max(8, int(400 * args.scale)), 4)
        one, a = timed(lambda: batch_quality(p, forces, mu, 8, workers=1), args.reps)
        two, b = timed(lambda: batch_quality(p, forces, mu, 8, workers=2), args.reps)
        print(f"workers=2 against workers=1 (4 contacts, m = 8, both): {one / two:.2f}x (target >= 1.7x); "
              f"equal: {a.tobytes() == b.tobytes()}")  # fmt: skip
    if cores:
        os.sched_setaffinity(0, {cores[0]})
    tail(np.random.default_rng(7), int(os.environ.get("GRASPQ_TAIL_SWEEP", 0)) or max(50, int(1500 * args.scale)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
