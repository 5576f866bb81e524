"""The uncertainty band: its cost per metrics set, the Monte Carlo block's cost, and its coverage.

1. Cost: the pipeline's scoring of a set (``score``) with and without the band's per-set part (the
   ``Grasp`` the service builds and ``with_lower_bounds``), interleaved, medians, one core.
2. The decimated block (``band``: 59 perturbed grasps and the first-order sigma), median.
3. Coverage against synthetic truth: for each true grasp, ``--sets`` measured grasps drawn from the
   error model (every error inside its bound); on each, q_lo and the Monte Carlo block are
   computed as the service does, and the table gives how often the truth's Q lies in
   [q05, mean + 2 std] and at or above q_lo. (Not the simulated rig's truth: see docs/quality.md.)
Run: .venv/bin/python bench/bench_uncertainty.py [--reps N] [--sets N] [--grasps N]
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

from common.messages import FINGERS
from services.quality.core.contacts import Contact
from services.quality.core.uncertainty import Draws, ErrorModel, Grasp, band, monte_carlo, perturbed, with_lower_bounds
from services.quality.params import QualityParams
from services.quality.score import score


def true_grasp(rng: np.random.Generator, n: int) -> Grasp:
    """Contacts on a 3-5 cm object around the origin, pressing inwards with 0.5-4 N, force closure."""
    while True:
        a = 2 * np.pi * np.arange(n) / n + 0.2 * rng.normal(size=n)
        z = 0.3 * rng.normal(size=n)
        p = np.stack([np.cos(a), np.sin(a), z], axis=1) * rng.uniform(0.015, 0.025)
        f = -p / np.linalg.norm(p, axis=1, keepdims=True) + 0.2 * rng.normal(size=(n, 3))
        f *= rng.uniform(0.5, 4.0, size=(n, 1))
        g = Grasp(p, f, np.linalg.norm(f, axis=1), 0.5, 6, 1.0, np.zeros(3), dome_radius=0.010)
        g.slots = np.arange(n, dtype=np.intp)
        q = g.quality()
        if q.unit.force_closure and q.measured is not None and q.measured.force_closure:
            return g


def service_band(found: list[Contact], params: QualityParams, result: dict) -> None:
    """The band's per-set part as QualityPipeline._band does it."""
    forces = np.array([c.force for c in found])
    grasp = Grasp(
        np.array([c.position for c in found]), forces, np.linalg.norm(forces, axis=1), params.mu, params.edges,
        params.rho, np.zeros(3), dome_radius=0.010, slots=np.array([FINGERS.index(c.finger) for c in found]),
    )  # fmt: skip
    with_lower_bounds(result, grasp, params.uncertainty)


def cost(rng: np.random.Generator, reps: int) -> None:
    params = QualityParams()
    print("per set (3 and 4 contacts, medians of interleaved runs):")
    for n in (3, 4):
        g = true_grasp(rng, n)
        found = [Contact(FINGERS[i], g.positions[i], g.axes[i], 0.1) for i in range(n)]
        plain, extra = [], []
        for _ in range(reps):
            t0 = time.perf_counter()
            result = score(found, params, (0.0, 0.0, 0.0))
            t1 = time.perf_counter()
            service_band(found, params, result)
            t2 = time.perf_counter()
            plain.append(t1 - t0)
            extra.append(t2 - t1)
        s, b = statistics.median(plain), statistics.median(extra)
        print(f"  {n} contacts: score {s * 1e3:.3f} ms, band {b * 1e3:.3f} ms, ratio {b / s:.3f}")
    g = true_grasp(rng, 3)
    model = ErrorModel()
    z = Draws(0).get(model.samples, 4, 1, model.window)
    times = []
    for _ in range(max(3, reps // 200)):
        t0 = time.perf_counter()
        band(g, model, z)
        times.append(time.perf_counter() - t0)
    print(f"  Monte Carlo block (59 grasps + first-order sigma, 3 contacts): {statistics.median(times) * 1e3:.1f} ms")


def coverage(rng: np.random.Generator, grasps: int, sets: int) -> None:
    model = ErrorModel()
    print(f"\ncoverage against synthetic truth ({sets} measured sets per grasp, default error model):")
    print("  grasp  n  true Q_LRW  in [q05, mean+2std]  >= q_lo  q_lo > 0  mean p_fc")
    errors = Draws(12345)
    mc_draws = Draws(0)
    total_in = total_lo = total = 0
    for k in range(grasps):
        n = 3 if k % 3 else 4
        truth = true_grasp(rng, n)
        q_true = truth.quality().unit.q_lrw
        z_err = errors.get(sets, n, 1, 0.0)  # fresh draws each grasp (window 0)
        inside = above = positive = 0
        p_fc = 0.0
        for i in range(sets):
            positions, axes, mags, mu, reference = perturbed(truth, model, z_err, i)
            measured = Grasp(positions, axes, mags, mu, truth.edges, truth.rho, reference, dome_radius=0.010)
            measured.slots = np.arange(n, dtype=np.intp)
            q = measured.quality()
            assert q.measured is not None
            result = with_lower_bounds({"unit": q.unit.as_dict(), "measured": q.measured.as_dict()}, measured, model)
            mc = monte_carlo(measured, model, mc_draws.get(model.samples, 4, 1, model.window))["unit"]["q_lrw"]
            inside += mc["q05"] <= q_true <= mc["mean"] + 2 * mc["std"]
            above += q_true >= result["unit"]["q_lrw_lo"]
            positive += result["unit"]["q_lrw_lo"] > 0.0
            p_fc += mc["p_fc"] / sets
        total_in, total_lo, total = total_in + inside, total_lo + above, total + sets
        print(
            f"  {k + 1:5d}  {n}  {q_true:10.5f}  {inside / sets:19.0%}  {above / sets:6.0%}"
            f"  {positive / sets:8.0%}  {p_fc:9.0%}"
        )
    print(f"  all: in [q05, mean+2std] {total_in / total:.0%}, >= q_lo {total_lo / total:.0%}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=2000, help="timed sets per size (2000)")
    parser.add_argument("--sets", type=int, default=20, help="measured sets per true grasp (20)")
    parser.add_argument("--grasps", type=int, default=9, help="true grasps (9)")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    rng = np.random.default_rng(0)
    cost(rng, args.reps)
    coverage(rng, args.grasps, args.sets)


if __name__ == "__main__":
    main()
