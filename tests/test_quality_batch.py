"""The batched API (batch.py): every grasp of a batch gets exactly what ``grasp_quality`` gives it,
bad grasps get a status instead of an exception, and bad arrays a clear ValueError."""

from __future__ import annotations

import numpy as np
import pytest

from services.quality import batch_quality, grasp_quality
from services.quality.core.batch import CASES, INVALID, OK
from services.quality.core.tolerances import ZERO_FORCE_REL

pytestmark = pytest.mark.core  # scores grasps: needs the compiled core (conftest)

N = 5  # contacts per row of the batch


def random_batch(rng: np.random.Generator, size: int):
    """Grasps of 2 to N contacts (mask), contacts around a 5 cm sphere with forces roughly inwards;
    some contacts have no force (normal given), some grasps are spoiled on purpose."""
    p = rng.normal(size=(size, N, 3))
    p = 0.05 * p / np.linalg.norm(p, axis=2, keepdims=True)
    normals = -p + 0.02 * rng.normal(size=(size, N, 3))
    forces = (-p + 0.02 * rng.normal(size=(size, N, 3))) * rng.uniform(0.2, 8.0, size=(size, N, 1)) * 20
    forces[rng.random((size, N)) < 0.15] = 0.0  # no force: the normal gives the axis
    counts = rng.integers(2, N + 1, size=size)
    mask = np.zeros((size, N), bool)
    for b in range(size):
        mask[b, rng.permutation(N)[: counts[b]]] = True
    p[~mask] = np.nan  # never read
    mu = rng.uniform(0.2, 1.0, size=size)
    bad = {0: "nan position", 1: "negative mu", 2: "no contacts", 3: "no force, no normal"}
    first = int(np.flatnonzero(mask[0])[0])
    p[0, first, 1] = np.nan
    mu[1] = -0.1
    mask[2] = False
    forces[3, mask[3]] = 0.0
    normals[3, int(np.flatnonzero(mask[3])[0])] = np.nan
    return p, forces, normals, mask, mu, bad


def expected(p, forces, normals, mask, mu, m, reference, values=("q_lrw", "q_lrw_sum")):
    """grasp_quality on one grasp's contacts, with the axis and magnitude rule of ``evaluate``."""
    keep = np.flatnonzero(mask)
    mags = np.linalg.norm(forces[keep], axis=1)
    has = (mags > 0.0) & (mags > ZERO_FORCE_REL * mags.max())
    axes = np.where(has[:, None], forces[keep], normals[keep])
    out = grasp_quality(
        p[keep], axes, mu, m, rho=10.0, reference=reference, magnitudes=np.where(has, mags, 0.0) if has.any() else None,
        values=values,
    )  # fmt: skip
    return out


def same(a: float, b: float) -> bool:
    return (np.isnan(a) and np.isnan(b)) or a == b


@pytest.mark.timeout(600)
@pytest.mark.parametrize("workers", [1, 2])
def test_every_grasp_of_a_batch_equals_its_own_call(workers):
    rng = np.random.default_rng(20 + workers)
    p, forces, normals, mask, mu, bad = random_batch(rng, 40)
    reference = 0.01 * rng.normal(size=3)
    out = batch_quality(p, forces, mu, 6, normals=normals, mask=mask, rho=10.0, reference=reference, workers=workers)
    assert out.shape == (40,)
    closed = 0
    for b in range(40):
        if b in bad:
            assert out["status"][b] == INVALID, bad[b]
            for case in CASES:
                assert np.isnan(out[case]["q_lrw"][b]) and not out[case]["force_closure"][b]
            continue
        assert out["status"][b] == OK
        want = expected(p[b], forces[b], normals[b], mask[b], mu[b], 6, reference)
        for case, w in (("unit", want.unit), ("measured", want.measured)):
            got = out[case][b]
            if w is None:
                assert np.isnan(got["q_lrw"]) and np.isnan(got["q_lrw_sum"]) and not got["force_closure"]
                continue
            assert got["force_closure"] == w.force_closure
            assert same(got["q_lrw"], w.q_lrw) and same(got["q_lrw_sum"], w.q_lrw_sum), (b, case, got, w)
            closed += w.force_closure
    assert 10 < closed < 2 * (40 - len(bad))  # both outcomes occur


@pytest.mark.timeout(600)
def test_a_q_sum_only_batch_of_one_case_equals_its_own_calls():
    rng = np.random.default_rng(5)
    p, forces, normals, mask, mu, bad = random_batch(rng, 30)
    out = batch_quality(p, forces, mu, 6, normals=normals, mask=mask, rho=10.0, values=("q_lrw_sum",), cases=("unit",))
    assert np.isnan(out["measured"]["q_lrw_sum"]).all() and np.isnan(out["unit"]["q_lrw"]).all()
    for b in range(30):
        if b in bad:
            continue
        want = expected(p[b], forces[b], normals[b], mask[b], mu[b], 6, None, values=("q_lrw_sum",)).unit
        assert out["unit"]["q_lrw_sum"][b] == want.q_lrw_sum
        assert out["unit"]["force_closure"][b] == want.force_closure


def test_no_mask_and_a_scalar_mu_give_the_same_as_a_full_mask():
    rng = np.random.default_rng(6)
    p, forces, normals, *_ = random_batch(rng, 8)
    p = np.nan_to_num(p, nan=0.03)
    a = batch_quality(p[4:], forces[4:], 0.5, 5, normals=normals[4:])
    b = batch_quality(p[4:], forces[4:], np.full(4, 0.5), 5, normals=normals[4:], mask=np.ones((4, N), bool))
    assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"positions": np.zeros((4, 3))}, r"positions: expected shape \(_, _, 3\), got \(4, 3\)"),
        ({"forces": np.zeros((2, 4, 3))}, r"forces: expected shape \(3, 4, 3\), got \(2, 4, 3\)"),
        ({"forces": np.zeros((3, 4, 3), complex)}, "forces: expected real numbers, got dtype complex128"),
        ({"normals": np.zeros((3, 4))}, r"normals: expected shape \(3, 4, 3\)"),
        ({"mu": np.ones(4)}, r"mu: expected shape \(3\), got \(4,\)"),
        ({"mask": np.ones((3, 4))}, r"mask: expected a bool array of shape \(3, 4\), got float64"),
        ({"m": 2}, "m: expected an integer from 3 to 64, got 2"),
        ({"rho": 0.0}, "rho: expected a finite number > 0"),
        ({"reference": np.zeros(2)}, r"reference: expected shape \(3, 3\)"),
        ({"values": ("q",)}, "values: expected a non-empty selection of q_lrw, q_lrw_sum"),
        ({"cases": ()}, "cases: expected a non-empty selection of unit, measured"),
        ({"workers": 0}, "workers: expected an integer >= 1"),
    ],
)
def test_bad_arrays_are_refused_with_the_field_named(change, message):
    args = {"positions": np.zeros((3, 4, 3)), "forces": np.ones((3, 4, 3)), "mu": 0.5, "m": 6}
    args.update(change)
    with pytest.raises(ValueError, match=message):
        batch_quality(**args)
