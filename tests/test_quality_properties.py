"""Property tests of the quality core: invariances, homogeneity, monotonicity, Q' <= Q <= n Q'."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from services.quality import grasp_quality

pytestmark = pytest.mark.core  # scores grasps: needs the compiled core (conftest)

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True)


@st.composite
def grasps(draw, n_min: int = 3, n_max: int = 3):
    """A random grasp with explicit tangents (so the pyramids rotate with the grasp)."""
    n = draw(st.integers(n_min, n_max))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    # spread around the sphere (mostly force closure), perturbed, in a random orientation
    a = 2 * np.pi * np.arange(n) / n
    z = np.zeros(n) if n == 3 else np.array([1.0, -1.0] * (n // 2) + [0.0] * (n % 2))
    p = np.stack([np.cos(a), np.sin(a), 0.7 * z], axis=1) + 0.35 * rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    p = p @ Rotation.random(random_state=rng.integers(2**32)).as_matrix().T
    axes = -p + 0.3 * rng.normal(size=(n, 3))
    tangents = rng.normal(size=(n, 3))
    mags = rng.uniform(0.2, 5.0, size=n)
    mu = draw(st.sampled_from([0.3, 0.5, 0.8]))
    m = draw(st.integers(3, 6))
    return {"positions": p, "axes": axes, "tangents": tangents, "mags": mags, "mu": mu, "m": m}


def quality(g, **over):
    args = {**g, **over}
    return grasp_quality(
        args["positions"],
        args["axes"],
        args["mu"],
        args["m"],
        reference=args.get("reference"),
        magnitudes=args["mags"],
        tangents=args["tangents"],
    )


def close(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-9 * max(abs(a), abs(b)) + 1e-12


@SETTINGS
@given(grasps(), st.integers(0, 2**32 - 1))
def test_rotation_invariance(g, seed):
    rot = Rotation.random(random_state=seed).as_matrix()
    ref = np.array([0.1, -0.2, 0.05])
    base = quality(g, reference=ref)
    turned = quality(
        g,
        positions=g["positions"] @ rot.T,
        axes=g["axes"] @ rot.T,
        tangents=g["tangents"] @ rot.T,
        reference=ref @ rot.T,
    )
    for a, b in ((base.unit, turned.unit), (base.measured, turned.measured)):
        assert a.force_closure == b.force_closure
        assert close(a.q_lrw, b.q_lrw) and close(a.q_lrw_sum, b.q_lrw_sum)


@SETTINGS
@given(grasps(), st.floats(0.1, 10.0))
def test_case_b_is_homogeneous_in_the_forces(g, k):
    base = quality(g).measured
    scaled = quality(g, mags=k * g["mags"]).measured
    assert close(scaled.q_lrw, k * base.q_lrw)
    assert close(scaled.q_lrw_sum, k * base.q_lrw_sum)


@SETTINGS
@given(grasps(), st.integers(0, 2**32 - 1))
def test_permutation_invariance(g, seed):
    order = np.random.default_rng(seed).permutation(len(g["positions"]))
    base = quality(g)
    perm = quality(g, **{k: g[k][order] for k in ("positions", "axes", "tangents", "mags")})
    assert close(base.unit.q_lrw, perm.unit.q_lrw)
    assert close(base.measured.q_lrw_sum, perm.measured.q_lrw_sum)


@SETTINGS
@given(grasps(n_min=3, n_max=4))
def test_bounds_between_the_models(g):
    n = len(g["positions"])
    for case in (quality(g).unit, quality(g).measured):
        assert case.q_lrw_sum <= case.q_lrw * (1 + 1e-12) + 1e-15
        assert case.q_lrw <= n * case.q_lrw_sum * (1 + 1e-12) + 1e-15


@SETTINGS
@given(grasps(), st.integers(0, 2**32 - 1))
def test_adding_a_contact_never_lowers_q(g, seed):
    rng = np.random.default_rng(seed)
    extra = rng.normal(size=(1, 3))
    extra /= np.linalg.norm(extra)
    bigger = {
        "positions": np.vstack([g["positions"], extra]),
        "axes": np.vstack([g["axes"], -extra]),
        "tangents": np.vstack([g["tangents"], rng.normal(size=(1, 3))]),
        "mags": np.append(g["mags"], 1.0),
    }
    base, more = quality(g), quality(g, **bigger)
    for a, b in ((base.unit, more.unit), (base.measured, more.measured)):
        assert b.q_lrw >= a.q_lrw * (1 - 1e-9)
        assert b.q_lrw_sum >= a.q_lrw_sum * (1 - 1e-9)
        assert b.force_closure or not a.force_closure


@SETTINGS
@given(grasps())
def test_refining_the_pyramid_never_lowers_q(g):
    base, fine = quality(g), quality(g, m=2 * g["m"])
    for a, b in ((base.unit, fine.unit), (base.measured, fine.measured)):
        assert b.q_lrw >= a.q_lrw * (1 - 1e-9)
        assert b.q_lrw_sum >= a.q_lrw_sum * (1 - 1e-9)


def test_properties_see_force_closure_grasps():
    # guard against a strategy that only produces trivial (Q = 0) grasps
    examples = []

    @settings(max_examples=30, deadline=None, derandomize=True)
    @given(grasps(n_min=3, n_max=4))
    def collect(g):
        examples.append(quality(g).unit.force_closure)

    collect()
    assert 0.5 * len(examples) < sum(examples) < len(examples)


@pytest.mark.parametrize("mu", [0.3, 1.0])
def test_reference_point_moves_only_the_torques(mu):
    # translating the grasp and the reference together changes nothing
    a = np.radians([0.0, 120.0, 240.0])
    p = np.stack([np.cos(a), np.sin(a), np.zeros(3)], axis=1)
    shift = np.array([0.3, -1.0, 2.0])
    base = grasp_quality(p, -p, mu, 6)
    moved = grasp_quality(p + shift, -p, mu, 6, reference=shift)
    assert close(base.unit.q_lrw, moved.unit.q_lrw)
    assert close(base.unit.q_lrw_sum, moved.unit.q_lrw_sum)


def test_the_quick_span_test_never_disagrees_with_the_svd():
    """``_surely_spans`` may only say yes where the SVD's rank test does: random (N, 6) matrices
    whose singular values fall from 1 to a ratio of 1e-12..1e-2, around RANK_REL among them, and
    magnitudes over 12 orders. It spares the SVD wherever the ratio is above 1e-6 (below, the
    Gram matrix cannot resolve it)."""
    from services.quality.core.lrw import _surely_spans
    from services.quality.core.tolerances import RANK_REL

    rng = np.random.default_rng(7)
    clear = 0
    for k in range(600):
        rows = int(rng.integers(6, 40))
        u, _ = np.linalg.qr(rng.normal(size=(rows, 6)))
        v, _ = np.linalg.qr(rng.normal(size=(6, 6)))
        ratio = 10.0 ** rng.uniform(-12, -2)
        sv = np.sort(np.concatenate([[1.0, ratio], 10.0 ** rng.uniform(np.log10(ratio), 0, 4)]))[::-1]
        a = 10.0 ** rng.uniform(-6, 6) * (u * sv) @ v.T
        truth = np.linalg.svd(a, compute_uv=False)
        full = truth[-1] > RANK_REL * truth[0]
        quick = _surely_spans(np.ascontiguousarray(a))
        assert full or not quick, (k, truth[-1] / truth[0])
        if truth[-1] > 1e-6 * truth[0]:
            assert quick, (k, truth[-1] / truth[0])
            clear += 1
    assert clear > 200
