"""The expanding inner hull (inner_hull.py): its beneath-beyond steps against Qhull, its values against
the facet-candidate search, and the fallback to the search when a check fails."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from services.quality import grasp_quality
from services.quality.core import inner_hull, lrw
from services.quality.core.wrenches import primitive_wrenches, pyramid_forces, pyramid_frames, wrench_maps

pytestmark = pytest.mark.core  # scores grasps: needs the compiled core (conftest)


def insert_all(points: np.ndarray):
    """The hull of ``points`` (general position) built by the module's own steps: the simplex of
    the first seven, then every point that some facet sees, from the facet that sees it most."""
    scale = float(np.linalg.norm(points, axis=1).max())
    eps, fit = inner_hull.EPS_REL * scale, inner_hull.FIT_REL * scale
    pts = np.empty_like(points)
    pts[:7] = points[:7]
    state, ok = inner_hull._new_hull(pts, fit, 8)
    assert ok
    counts = np.array([7, 0])
    npts = 7
    for x in points[7:]:
        pl, alive = state[2], state[3]
        heights = pl[: counts[0], :6] @ x - pl[: counts[0], 6]
        heights[~alive[: counts[0]]] = -np.inf
        if heights.max() <= eps:
            continue
        pts[npts] = x
        npts += 1
        nv, nh = inner_hull._horizon(state, int(heights.argmax()), x, npts, eps)
        cap = state[0].shape[0]
        if counts[1] + cap - counts[0] < nh:
            state = inner_hull._grown(state, max(2 * cap, counts[0] + nh))
        assert inner_hull._cone(state, counts, nv, nh, npts - 1, pts, fit)
    return state, counts, pts[:npts]


def test_beneath_beyond_builds_the_same_hull_as_qhull():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(40, 6))
    (fv, fn, pl, alive, *_), counts, _ = insert_all(points)
    live = np.flatnonzero(alive[: counts[0]])
    ours = pl[live]
    theirs = ConvexHull(points).equations  # (n, d) with n.x + d <= 0 inside
    assert len(ours) == len(theirs)
    ours = ours[np.lexsort(ours[:, ::-1].T)]
    theirs = np.column_stack([theirs[:, :6], -theirs[:, 6]])
    theirs = theirs[np.lexsort(theirs[:, ::-1].T)]
    np.testing.assert_allclose(ours, theirs, atol=1e-9)
    for f in live:  # neighbours are mutual, live, and share all but one vertex
        for k in range(6):
            g = fn[f, k]
            assert alive[g] and f in fn[g]
            assert len(set(fv[f]) & set(fv[g])) == 5 and fv[f, k] not in fv[g]


def test_an_open_horizon_is_refused():
    fv = np.array([[0, 1, 2, 3, 4, 9]])
    fn = np.zeros((1, 6), np.int64)
    hor = np.array([[0, 5]])
    assert not inner_hull._link(fv, fn, hor, np.array([0]), 1)  # its five 4-faces have no partner


def wrenches(p, axes, reference, mu, m, rho):
    return primitive_wrenches(wrench_maps(p, reference, rho), pyramid_forces(pyramid_frames(axes), mu, m))


def random_grasp(rng: np.random.Generator, n: int):
    p = rng.normal(size=(n, 3))
    p = 0.05 * p / np.linalg.norm(p, axis=1, keepdims=True)
    return p, -p + 0.02 * rng.normal(size=(n, 3)), 0.01 * rng.normal(size=3), rng.uniform(0.2, 8.0, size=n)


CASES = [(n, m, mu, seed) for n in (3, 4, 5) for m in (4, 6, 8) for mu in (0.2, 0.5, 1.0) for seed in range(2)]


@pytest.mark.timeout(300)
@pytest.mark.parametrize(("n", "m", "mu", "seed"), CASES)
def test_hull_values_equal_the_search(n, m, mu, seed):
    rng = np.random.default_rng(100 * n + 10 * m + seed + int(10 * mu))
    p, axes, reference, mags = random_grasp(rng, n)
    fast = grasp_quality(p, axes, mu, m, rho=10.0, reference=reference, magnitudes=mags)
    slow = grasp_quality(p, axes, mu, m, rho=10.0, reference=reference, magnitudes=mags, method="search")
    for a, b in ((fast.unit, slow.unit), (fast.measured, slow.measured)):
        assert a is not None and b is not None
        assert a.force_closure == b.force_closure
        assert a.q_lrw == pytest.approx(b.q_lrw, rel=1e-11, abs=1e-15)
        assert a.q_lrw_sum == pytest.approx(b.q_lrw_sum, rel=1e-11, abs=1e-15)


def test_hull_cases_include_both_outcomes():
    closed = []
    for n, m, mu, seed in CASES:
        rng = np.random.default_rng(100 * n + 10 * m + seed + int(10 * mu))
        p, axes, reference, _ = random_grasp(rng, n)
        closed.append(grasp_quality(p, axes, mu, m, rho=10.0, reference=reference).unit.force_closure)
    assert any(closed) and not all(closed)


def test_a_one_sided_grasp_is_open():
    rng = np.random.default_rng(5)
    p = 0.05 * rng.normal(size=(4, 3))
    w = wrenches(p, np.tile([0.0, 0.0, 1.0], (4, 1)), np.zeros(3), 0.5, 6, 10.0)  # all push up
    status, value, _ = inner_hull.expand(w, np.ones(4), 1e-9, inner_hull.MAX_POINTS)
    assert status == inner_hull.OPEN and value <= 1e-9


def test_a_capped_hull_fails_and_the_search_gives_the_values():
    rng = np.random.default_rng(8)
    p, axes, reference, mags = random_grasp(rng, 4)
    w = wrenches(p, axes, reference, 0.5, 8, 10.0)
    assert inner_hull.expand(w, np.ones(4), 1e-9, 1)[0] == inner_hull.FAILED  # needs more than one point
    assert inner_hull.expand(w, np.ones(4), 1e-9, inner_hull.MAX_POINTS)[0] == inner_hull.DONE
    weights = np.stack([np.ones(4), mags])
    nan = np.full((4, 3), np.nan)
    args = (p, axes, nan, 0.5, 8, 10.0, reference, weights)
    both = lrw.WANT_Q | lrw.WANT_Q_SUM
    capped = lrw._core(*args, 1, both)
    full = lrw._core(*args, inner_hull.MAX_POINTS, both)
    searched = lrw._core(*args, 0, both)
    for a, b, c in zip(capped[:4], full[:4], searched[:4], strict=True):
        np.testing.assert_array_equal(a, c)  # every value came from the search
        np.testing.assert_allclose(b, c, rtol=1e-11)
    assert not capped[3].any()  # nothing unresolved
    tried = lrw.RETRIED | lrw.SEARCHED_Q  # the hull failed twice, then the search
    assert ((capped[4] & tried) == tried).all() and not full[4].any()


def test_the_search_is_not_attempted_beyond_its_contact_limit():
    rng = np.random.default_rng(9)
    n = lrw.SEARCH_MAX_CONTACTS + 1
    p, axes, reference, mags = random_grasp(rng, n)
    args = (p, axes, np.full((n, 3), np.nan), 0.5, 6, 10.0, reference, np.stack([np.ones(n), mags]))
    both = lrw.WANT_Q | lrw.WANT_Q_SUM
    assert lrw._core(*args, inner_hull.MAX_POINTS, both)[0].all()  # the hull alone scores this grasp
    q, q_sum, closed, unresolved, _, _ = lrw._core(*args, 1, both)  # a hull that fails at once
    assert unresolved.all() and not closed.any() and not q.any() and not q_sum.any()
    with pytest.raises(lrw.QualityError, match=f"at most {lrw.SEARCH_MAX_CONTACTS} contacts, got {n}"):
        grasp_quality(p, axes, 0.5, 6, rho=10.0, reference=reference, method="search")


def test_hull_value_never_falls_below_the_search():
    """Every hull value is h at a unit vector, so it is >= Q; the stop rule bounds it from above."""
    rng = np.random.default_rng(11)
    for _ in range(10):
        p, axes, reference, _ = random_grasp(rng, 4)
        w = wrenches(p, axes, reference, 0.4, 6, 10.0)
        status, value, _ = inner_hull.expand(w, np.ones(4), 1e-9, inner_hull.MAX_POINTS)
        q = grasp_quality(p, axes, 0.4, 6, rho=10.0, reference=reference, method="search").unit
        if status == inner_hull.DONE:
            assert q.force_closure
            assert q.q_lrw * (1 - 1e-13) <= value <= q.q_lrw * (1 + inner_hull.STOP_REL) + inner_hull.EPS_REL * 40
        else:
            assert status == inner_hull.OPEN and not q.force_closure


def fallback_case():
    """The grasp on which the hull used to stop without progress (case A: after 55 points, h within
    8.5e-12 of Q, the support point already in S) and the search took 0.2-1.2 s."""
    case = json.loads((Path(__file__).parent / "data" / "fallback_6x12.json").read_text())
    args = (np.array(case["positions"]), np.array(case["axes"]), case["mu"], case["m"])
    return args, {
        "rho": case["rho"],
        "reference": np.array(case["reference"]),
        "magnitudes": np.array(case["magnitudes"]),
    }


@pytest.mark.timeout(600)
def test_the_near_coplanar_grasp_is_repaired_not_searched():
    args, kw = fallback_case()
    p, axes, mu, m = args
    weights = np.stack([np.ones(len(p)), kw["magnitudes"]])
    both = lrw.WANT_Q | lrw.WANT_Q_SUM
    q, q_sum, closed, unresolved, fallbacks, _ = lrw._core(
        p, axes, np.full(p.shape, np.nan), mu, m, kw["rho"], kw["reference"], weights, inner_hull.MAX_POINTS, both
    )
    assert closed.all() and not unresolved.any()
    assert not fallbacks.any()  # no retry and no search: the hull finished on its own
    w = wrenches(p, axes, kw["reference"], mu, m, kw["rho"])
    assert inner_hull.expand(w, np.ones(len(p)), 1e-9, inner_hull.MAX_POINTS)[0] == inner_hull.DONE
    searched = grasp_quality(*args, **kw, method="search")
    assert searched.measured is not None
    want = [searched.unit.q_lrw, searched.unit.q_lrw_sum, searched.measured.q_lrw, searched.measured.q_lrw_sum]
    np.testing.assert_allclose([q[0], q_sum[0], q[1], q_sum[1]], want, rtol=1e-12)


def test_a_retry_at_the_coarser_tolerance_spares_the_search():
    """A case B on which beneath-beyond's horizon did not close at EPS_REL (a point 3.7e-13 above
    one facet and 6.6e-13 below its neighbour): the retry at RETRY_EPS_REL scores it."""
    rng = np.random.default_rng(7)
    for _ in range(2476):  # the 2,476th grasp of a sweep (3-6 contacts, m 4-16, mu 0.1-1)
        n, m, mu = rng.integers(3, 7), int(rng.integers(4, 17)), rng.uniform(0.1, 1.0)
        p = rng.normal(size=(n, 3))
        p = 0.05 * p / np.linalg.norm(p, axis=1, keepdims=True)
        axes, reference, mags = (
            -p + 0.02 * rng.normal(size=(n, 3)),
            0.01 * rng.normal(size=3),
            rng.uniform(0.2, 8.0, size=n),
        )
    w = wrenches(p, axes, reference, mu, m, 10.0)
    threshold = 1e-9 * mags.max() * np.linalg.norm(w, axis=2).max()
    assert inner_hull.expand(w, mags, threshold, inner_hull.MAX_POINTS)[0] == inner_hull.FAILED
    status, value, _ = inner_hull.expand(w, mags, threshold, inner_hull.MAX_POINTS, inner_hull.RETRY_EPS_REL)
    assert status == inner_hull.DONE
    searched = grasp_quality(p, axes, mu, m, rho=10.0, reference=reference, magnitudes=mags, method="search")
    assert searched.measured is not None
    assert value == pytest.approx(searched.measured.q_lrw, rel=1e-12)
    both = lrw.WANT_Q | lrw.WANT_Q_SUM
    args = (p, axes, np.full((n, 3), np.nan), mu, m, 10.0, reference, np.stack([np.ones(n), mags]))
    fallbacks = lrw._core(*args, inner_hull.MAX_POINTS, both)[4]
    assert fallbacks[1] == lrw.RETRIED


def test_only_the_values_asked_for_are_computed():
    args, kw = fallback_case()
    full = grasp_quality(*args, **kw)
    only_sum = grasp_quality(*args, **kw, values=("q_lrw_sum",))
    only_q = grasp_quality(*args, **kw, values=("q_lrw",))
    for a, b, c in ((full.unit, only_sum.unit, only_q.unit), (full.measured, only_sum.measured, only_q.measured)):
        assert a is not None and b is not None and c is not None
        assert np.isnan(b.q_lrw) and b.q_lrw_sum == a.q_lrw_sum and b.force_closure == a.force_closure
        assert np.isnan(c.q_lrw_sum) and c.q_lrw == a.q_lrw and c.force_closure == a.force_closure
    for bad in ((), ("q",), "q_lrw"):
        with pytest.raises(ValueError, match="values: expected a non-empty selection"):
            grasp_quality(*args, **kw, values=bad)
