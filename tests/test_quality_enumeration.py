"""The fast quality core against brute-force enumeration of the Minkowski sum (Qhull)."""

from __future__ import annotations

import numpy as np
import pytest

from services.quality import grasp_quality
from services.quality.core.reference_enumeration import enumerated_quality
from services.quality.core.wrenches import (
    primitive_wrenches,
    pyramid_forces,
    pyramid_frames,
    wrench_maps,
)

pytestmark = pytest.mark.core  # scores grasps: needs the compiled core (conftest)


def random_grasp(rng: np.random.Generator, n: int, spread: float):
    """Contacts on a unit sphere around a random reference, axes roughly inward."""
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    axes = -p + spread * rng.normal(size=(n, 3))
    reference = 0.2 * rng.normal(size=3)
    return p, axes, reference, rng.uniform(0.2, 4.0, size=n)


def enumerated(p, axes, reference, mu, m, rho, scales):
    frames = pyramid_frames(axes)
    w = primitive_wrenches(wrench_maps(p, reference, rho), pyramid_forces(frames, mu, m))
    return enumerated_quality(w * scales[:, None, None])


CASES = (
    [(3, m, seed) for m in (4, 5, 6, 7, 8) for seed in range(3)]
    + [(4, m, seed) for m in (4, 5) for seed in range(3)]
    + [(4, 6, 0), (4, 7, 0), (4, 8, 0)]  # 2,401 to 6,561 enumerated points: seconds each
    + [(5, 3, seed) for seed in range(2)]
)


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("n", "m", "seed"), CASES)
def test_matches_enumeration(n, m, seed):
    rng = np.random.default_rng(1000 * n + 10 * m + seed)
    p, axes, reference, mags = random_grasp(rng, n, spread=0.4)
    mu = float(rng.uniform(0.2, 1.0))
    rho = float(rng.uniform(0.5, 2.0))
    fast = grasp_quality(p, axes, mu, m, rho=rho, reference=reference, magnitudes=mags)
    for case, scales in ((fast.unit, np.ones(n)), (fast.measured, mags)):
        assert case is not None
        q, q_sum = enumerated(p, axes, reference, mu, m, rho, scales)
        assert case.force_closure == (q > 0.0)
        assert case.q_lrw == pytest.approx(q, rel=1e-9, abs=1e-12)
        assert case.q_lrw_sum == pytest.approx(q_sum, rel=1e-9, abs=1e-12)


def test_enumeration_cases_include_both_outcomes():
    closures = []
    for n, m, seed in CASES:
        rng = np.random.default_rng(1000 * n + 10 * m + seed)
        p, axes, reference, _ = random_grasp(rng, n, spread=0.4)
        closures.append(grasp_quality(p, axes, 0.5, m, reference=reference).unit.force_closure)
    assert any(closures) and not all(closures)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("seed", range(4))
def test_symmetric_grasps_match_enumeration(seed):
    # exact symmetry makes many faces coplanar: the hard case for facet enumeration
    n = 3 + seed % 2
    m = (6, 4, 8, 5)[seed]
    a = 2 * np.pi * np.arange(n) / n
    p = np.stack([np.cos(a), np.sin(a), np.zeros(n)], axis=1)
    mu = (0.3, 0.5, 1.0, 0.577)[seed]
    fast = grasp_quality(p, -p, mu, m)
    q, q_sum = enumerated(p, -p, np.zeros(3), mu, m, 1.0, np.ones(n))
    assert fast.unit.q_lrw == pytest.approx(q, rel=1e-9, abs=1e-12)
    assert fast.unit.q_lrw_sum == pytest.approx(q_sum, rel=1e-9, abs=1e-12)
