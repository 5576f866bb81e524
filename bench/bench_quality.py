"""Quality core speed: the default method vs the facet-candidate search alone vs the paper's enumeration.

Both models (Q_LRW, Q'_LRW) and both cases (unit, measured) per call, medians over repetitions, one
core. The search (``method="search"``, the exact method the hull falls back to) runs in the same
process as a second baseline. Enumeration of 5 contacts with m = 8 means Qhull on 59,049 points in
6-D (minutes): by default the 5-contact row checks agreement with enumeration on m = 4 (and with the
search on m = 8) and times enumeration only with --full.
Run: .venv/bin/python bench/bench_quality.py [--full] [--reps N]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from services.quality import grasp_quality
from services.quality.core.reference_enumeration import enumerated_quality
from services.quality.core.wrenches import (
    primitive_wrenches,
    pyramid_forces,
    pyramid_frames,
    wrench_maps,
)

TARGET_MS = {3: 1.0, 4: 5.0, 5: 20.0}


def grasp(rng: np.random.Generator, n: int):
    """A force-closure grasp (both cases) with contacts around a sphere."""
    while True:
        a = 2 * np.pi * np.arange(n) / n
        z = np.array([0.6 * (-1) ** i for i in range(n)]) if n > 3 else np.zeros(n)
        p = np.stack([np.cos(a), np.sin(a), z], axis=1) + 0.3 * rng.normal(size=(n, 3))
        p = 0.05 * p / np.linalg.norm(p, axis=1, keepdims=True)  # a 5 cm object, metres
        axes = -p + 0.01 * rng.normal(size=(n, 3))
        mags = rng.uniform(0.5, 8.0, size=n)  # newtons
        ref = 0.01 * rng.normal(size=3)
        out = grasp_quality(p, axes, 0.5, 8, reference=ref, magnitudes=mags)
        if out.unit.force_closure and out.measured is not None and out.measured.force_closure:
            return p, axes, mags, ref


def fast(p, axes, mags, ref, m, method="hull"):
    out = grasp_quality(p, axes, 0.5, m, rho=10.0, reference=ref, magnitudes=mags, method=method)
    assert out.measured is not None
    return [out.unit.q_lrw, out.unit.q_lrw_sum, out.measured.q_lrw, out.measured.q_lrw_sum]


def slow(p, axes, mags, ref, m):
    w = primitive_wrenches(wrench_maps(p, ref, 10.0), pyramid_forces(pyramid_frames(axes), 0.5, m))
    return [*enumerated_quality(w), *enumerated_quality(w * mags[:, None, None])]


def relative_diffs(got, want):
    return [abs(a - b) / max(abs(b), 1e-300) for a, b in zip(got, want, strict=True)]


def median_ms(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--full", action="store_true", help="time 5-contact enumeration at m = 8")
    parser.add_argument("--reps", type=int, default=21)
    parser.add_argument("--grasps", type=int, default=3)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    rng = np.random.default_rng(2024)
    print("quality core: default (hull, the search for small Minkowski sums) vs the search alone vs enumeration")
    print("(both models, both cases per call; rho = 10/m, mu = 0.5)")
    header = (
        f"{'case':<22}{'core ms':>9}{'target':>8}{'search ms':>11}{'ratio':>7}{'enum ms':>11}{'ratio':>9}"
        f"{'max rel diff':>14}"
    )
    print(header)
    worst = 0.0
    ok = True
    for n, m in ((3, 6), (4, 8), (5, 8)):
        fast_ms, search_ms, enum_ms, diffs = [], [], [], []
        for _ in range(args.grasps):
            p, axes, mags, ref = grasp(rng, n)
            searched = fast(p, axes, mags, ref, m, "search")  # (also the warm-up)
            diffs += relative_diffs(fast(p, axes, mags, ref, m), searched)
            fast_ms.append(median_ms(lambda: fast(p, axes, mags, ref, m), args.reps))  # noqa: B023
            search_ms.append(median_ms(lambda: fast(p, axes, mags, ref, m, "search"), max(3, args.reps // 4)))  # noqa: B023
            check_m = m if (n < 5 or args.full) else 4
            t0 = time.perf_counter()
            ref_vals = slow(p, axes, mags, ref, check_m)
            if check_m == m:
                enum_ms.append(1e3 * (time.perf_counter() - t0))
            got = fast(p, axes, mags, ref, check_m)
            diffs += relative_diffs(got, ref_vals)
        f = statistics.median(fast_ms)
        sr = statistics.median(search_ms)
        d = max(diffs)
        worst = max(worst, d)
        target = TARGET_MS[n]
        ok &= f <= target
        if enum_ms:
            e = statistics.median(enum_ms)
            enum_col, ratio_col = f"{e:11.1f}", f"{e / f:8.0f}x"
        else:
            enum_col, ratio_col = f"{'(m=4 chk)':>11}", f"{'-':>9}"
        name = f"{n} contacts, m = {m}"
        print(f"{name:<22}{f:9.2f}{target:8.1f}{sr:11.2f}{sr / f:6.1f}x{enum_col}{ratio_col}{d:14.1e}")
    print(f"max relative difference {worst:.1e} (required <= 1e-9, to enumeration and to the search): ", end="")
    print("ok" if worst <= 1e-9 else "FAIL")
    print(f"speed targets: {'met' if ok else 'NOT met'}")
    return 0 if worst <= 1e-9 else 1


if __name__ == "__main__":
    sys.exit(main())
