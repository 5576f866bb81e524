"""The first-order sigma from the minimiser's facet: the core returns each value's minimising
direction, the facet's slopes equal the core's finite differences (unique, within-finger and
across-finger weights), a facet that nearly ties is caught, and the small linear programs agree
with scipy's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog

from services.quality.core import inner_hull, lrw
from services.quality.core import uncertainty as unc
from services.quality.core.sensitivity import _extreme, slopes
from services.quality.core.wrenches import forces_of, frames_of, maps_of, wrenches_of

pytestmark = pytest.mark.core  # scores grasps: needs the compiled core (conftest)


def grasp(rng: np.random.Generator, n: int) -> unc.Grasp:
    """n contacts around a 3-6 cm object, pressing inwards with 0.5-3 N, random m, mu and rho."""
    a = 2 * np.pi * np.arange(n) / n + 0.3 * rng.normal(size=n)
    p = np.stack([np.cos(a), np.sin(a), 0.4 * rng.normal(size=n)], axis=1) * rng.uniform(0.015, 0.03)
    f = (-p / np.linalg.norm(p, axis=1, keepdims=True) + 0.3 * rng.normal(size=(n, 3))) * rng.uniform(0.5, 3, (n, 1))
    return unc.grasp_of_arrays(
        p, f, float(rng.uniform(0.3, 0.8)), int(rng.choice([4, 6, 8])), float(rng.uniform(0.5, 20)),
        rng.normal(size=3) * 0.005, dome_radius=0.01,
    )  # fmt: skip


def closed(rng: np.random.Generator, n: int) -> unc.Grasp:
    for _ in range(50):
        g = grasp(rng, n)
        q = g.quality()
        if q.unit.force_closure and q.measured is not None and q.measured.force_closure:
            return g
    raise AssertionError("no force-closure grasp in 50 draws")


def steps(g: unc.Grasp) -> tuple[float, np.ndarray, float]:
    """The finite-difference steps ``first_order`` takes."""
    return 1e-6 * max(1.0, float(np.max(np.abs(g.positions)))), 1e-6 * np.linalg.norm(g.axes, axis=1), 1e-6 * g.mu


@pytest.mark.parametrize("search", [False, True])
def test_the_core_returns_each_values_minimiser(search: bool) -> None:
    """h(u) at the returned unit u is the value, for both models and cases, from the hull and
    from the search."""
    rng = np.random.default_rng(5)
    for _ in range(60):
        n = int(rng.integers(3, 6))
        g = grasp(rng, n)
        nan = np.full((n, 3), np.nan)
        weights = np.stack([np.ones(n), g.magnitudes])
        q, q_sum, shut, _, _, found = lrw._core(
            g.positions, g.axes, nan, g.mu, g.edges, g.rho, g.reference, weights,
            0 if search else inner_hull.MAX_POINTS, lrw.WANT_Q | lrw.WANT_Q_SUM,
        )  # fmt: skip
        w = wrenches_of(maps_of(g.positions, g.reference, g.rho), forces_of(frames_of(g.axes, nan), g.mu, g.edges))
        for c in range(2):
            if not shut[c]:
                continue
            for k, value in enumerate((q[c], q_sum[c])):
                u = found[c, k]
                assert abs(np.linalg.norm(u) - 1.0) < 1e-9
                dots = weights[c][:, None] * (w @ u)
                h = np.sum(np.maximum(dots.max(axis=1), 0.0)) if k == 0 else dots.max()
                assert h == pytest.approx(value, rel=1e-9)


def test_sigma_from_the_facet_equals_the_finite_differences() -> None:
    """On random grasps of 3 and 4 contacts (m 4-8: affinely dependent edges; opposed pairs: weights
    that differ across fingers), sigma from the facet is the finite differences' to 1e-3, and the
    facet's slopes were used in nearly all of them (a near tie falls back)."""
    rng = np.random.default_rng(11)
    used = 0
    tried = 0
    for n in (3, 3, 4):
        for _ in range(25):
            g = closed(rng, n)
            has = np.ones(n, bool)
            found = slopes(g.positions, g.axes, has, True, g.mu, g.edges, g.rho, g.reference, None, steps(g)[1:])
            assert found is not None
            tried += 1
            model = unc.ErrorModel()
            by_differences = unc._sigma(g, model, g.axes, has, *unc._differences(g, None, g.axes, has, steps(g)))
            if not unc._kinked(g, g.axes, has, found, steps(g)):
                used += 1
                mine = unc._sigma(g, model, g.axes, has, found.g_pos, found.g_force, found.g_mu)
                np.testing.assert_allclose(mine, by_differences, rtol=1e-3)
            np.testing.assert_allclose(unc.first_order(g, model), by_differences, rtol=1e-3)
    assert used >= 0.9 * tried, (used, tried)


def test_a_facet_that_nearly_ties_falls_back_to_the_steeper_side() -> None:
    """A contact 1e-7 m from where another facet of the union takes over (found by a search over
    random grasps, case 61 of seed 11): the facet alone gives a slope of -0.90 on one input, the
    other facet -1.20; first_order sees the tie and gives the finite differences' sigma."""
    rng = np.random.default_rng(11)
    picked = None
    for t in range(62):
        g = grasp(rng, int(rng.integers(3, 5)))
        if t == 61:
            picked = g
    assert picked is not None and picked.quality().unit.force_closure
    g = picked
    n = g.positions.shape[0]
    has = np.ones(n, bool)
    found = slopes(g.positions, g.axes, has, True, g.mu, g.edges, g.rho, g.reference, None, steps(g)[1:])
    assert found is not None
    assert unc._kinked(g, g.axes, has, found, steps(g))
    model = unc.ErrorModel()
    fd = unc._sigma(g, model, g.axes, has, *unc._differences(g, None, g.axes, has, steps(g)))
    facet = unc._sigma(g, model, g.axes, has, found.g_pos, found.g_force, found.g_mu)
    assert facet[0, 1] < 0.99 * fd[0, 1]  # the facet alone misses the steeper side
    np.testing.assert_allclose(unc.first_order(g, model), fd, rtol=1e-9)


def test_the_small_linear_programs_agree_with_scipy() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        k, rows = int(rng.integers(1, 8)), int(rng.integers(8, 20))
        g = rng.normal(size=(rows, k))
        h = rng.uniform(0.0, 1.0, rows) * (rng.random(rows) > 0.3)  # some rows tight at x = 0
        w = rng.normal(size=k)
        x = _extreme(g, h, w)
        best = linprog(-w, A_ub=g, b_ub=h, bounds=(None, None), method="highs")
        if best.status == 3:  # unbounded
            assert x is None
            continue
        assert best.status == 0 and x is not None
        assert np.all(g @ x <= h + 1e-9)
        assert w @ x == pytest.approx(-best.fun, rel=1e-9, abs=1e-12)
