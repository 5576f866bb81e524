"""The uncertainty band: q_lo holds under bounded errors, sigma is the gradient's, the Monte Carlo's
q05 and p_fc agree with a brute-force run, and the error model is checked field by field."""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.quality.core.lrw import GraspQuality
from services.quality.core.uncertainty import (
    Draws,
    ErrorModel,
    Grasp,
    _many,
    _values,
    deltas,
    first_order,
    grasp_of_arrays,
    monte_carlo,
    perturbed,
    perturbed_all,
    quantile_rank,
    with_lower_bounds,
)

pytestmark = pytest.mark.core  # scores grasps: needs the compiled core (conftest)

#: the property test's examples; GRASPQ_PROPERTY_EXAMPLES=5000 for a long run
EXAMPLES = int(os.environ.get("GRASPQ_PROPERTY_EXAMPLES", "200"))


def tripod(rng: np.random.Generator, spread: float = 0.2, size: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """Three contacts around an object of radius ``size`` (m) near the origin, pressing inwards."""
    a = 2 * np.pi * np.arange(3) / 3 + spread * rng.normal(size=3)
    p = np.stack([np.cos(a), np.sin(a), spread * rng.normal(size=3)], axis=1) * size
    p += 0.01 * rng.normal(size=3)
    f = -p / np.linalg.norm(p, axis=1, keepdims=True) + 0.3 * rng.normal(size=(3, 3))
    return p, f * rng.uniform(0.5, 4.0, size=(3, 1))


def cases(q: GraspQuality) -> dict[str, Any]:
    """The ``evaluate``-shaped result of a grasp with forces."""
    assert q.measured is not None
    return {"unit": q.unit.as_dict(), "measured": q.measured.as_dict()}


def values(q) -> np.ndarray:
    return np.array([[q.unit.q_lrw, q.unit.q_lrw_sum], [q.measured.q_lrw, q.measured.q_lrw_sum]])


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**32 - 1),
    scale=st.sampled_from([0.2, 1.0, 3.0]),
    push=st.sampled_from([1.0, 4.0, 50.0]),
    mu=st.sampled_from([0.2, 0.5, 1.0]),
    edges=st.integers(3, 8),
    rho=st.sampled_from([1.0, 10.0, 30.0]),
    dome_radius=st.sampled_from([0.0, 0.01]),
    two_receivers=st.booleans(),
)
def test_lower_bound_holds_under_bounded_errors(seed, scale, push, mu, edges, rho, dome_radius, two_receivers):
    """Every perturbation inside the bounds (``push`` drives most draws onto them) keeps Q and Q'
    of both cases at or above q_lo; q_lo > 0 means force closure for every such grasp."""
    rng = np.random.default_rng(seed)
    p, f = tripod(rng)
    model = ErrorModel().updated(
        {k: getattr(ErrorModel(), k) * scale for k in ("force_noise", "gain", "dome", "kinematics", "direction_deg")}
        | {"tracker_position": 0.0008 * scale, "tracker_orientation_deg": 0.15 * scale, "reference": 0.001 * scale}
        | {"dmu": 0.05 * scale}
    )
    receivers = np.array([[0.0, 0.0, 0.0], [0.05, -0.08, 0.02]]) if two_receivers else None
    grasp = grasp_of_arrays(p, f, mu, edges, rho, np.zeros(3), dome_radius=dome_radius, receivers=receivers)
    base = grasp.quality()
    result = with_lower_bounds(cases(base), grasp, model)
    lows = np.array([[result[c]["q_lrw_lo"], result[c]["q_lrw_sum_lo"]] for c in ("unit", "measured")])
    draws = Draws(seed).get(8, 3, len(receivers) if receivers is not None else 1, 1.0)
    z = {name: value * push for name, value in draws.items()}
    for i in range(8):
        q = grasp.quality(*perturbed(grasp, model, z, i))
        assert np.all(values(q) >= lows - 1e-12 * max(1.0, float(np.max(lows)))), (values(q), lows)
        if lows[0, 0] > 0.0:
            assert cases(q)["unit"]["force_closure"] and cases(q)["measured"]["force_closure"]


def test_lower_bound_is_tight_without_errors_and_zero_without_closure():
    known = unique_grasp()  # force closure
    p, f = known.positions, known.axes
    grasp = grasp_of_arrays(p, f, 0.5, 6, 1.0, np.zeros(3))
    zero = ErrorModel().updated(
        dict.fromkeys(("force_noise", "gain", "dome", "kinematics", "direction_deg", "dmu"), 0.0)
        | {"tracker_position": 0.0, "tracker_orientation_deg": 0.0}
    )
    unit, measured = deltas(p, f, np.linalg.norm(f, axis=1), 0.5, 6, 1.0, np.zeros(3), zero)
    assert measured is not None and unit == [0.0] * 3 and measured == [0.0] * 3
    base = grasp.quality()
    assert base.unit.force_closure
    out = with_lower_bounds(cases(base), grasp, zero)
    assert out["unit"]["q_lrw_lo"] == base.unit.q_lrw
    assert out["measured"]["q_lrw_sum_lo"] == cases(base)["measured"]["q_lrw_sum"]
    # one-sided: no force closure, so nothing is guaranteed
    flat = grasp_of_arrays(p, np.tile([0.0, 0.0, -1.0], (3, 1)), 0.5, 6, 1.0, np.zeros(3))
    q = flat.quality()
    out = with_lower_bounds(cases(q), flat, ErrorModel())
    assert out["unit"]["q_lrw_lo"] == 0.0 and out["measured"]["q_lrw_sum_lo"] == 0.0


def test_deltas_grow_with_each_error():
    rng = np.random.default_rng(5)
    p, f = tripod(rng)
    base = ErrorModel()
    ref = deltas(p, f, np.linalg.norm(f, axis=1), 0.5, 6, 1.0, np.zeros(3), base)
    for name in ("force_noise", "gain", "dome", "kinematics", "direction_deg", "tracker_position", "dmu", "reference"):
        bigger = base.updated({name: 2.0 * getattr(base, name) + 0.001})
        unit, measured = deltas(p, f, np.linalg.norm(f, axis=1), 0.5, 6, 1.0, np.zeros(3), bigger)
        assert measured is not None and ref[1] is not None
        assert np.all(measured >= ref[1]) and np.any(measured > ref[1]), name
        assert np.all(unit >= ref[0]), name


def only(name: str, value: float) -> ErrorModel:
    """An error model with every error 0 but ``name``."""
    zero = {f: 0.0 for f in ("force_noise", "gain", "dome", "kinematics", "direction_deg", "dmu")}
    zero |= {"tracker_position": 0.0, "tracker_orientation_deg": 0.0, "reference": 0.0}
    return ErrorModel().updated(zero | {name: value})


def unique_grasp() -> Grasp:
    """A grasp whose Q values are smooth in their inputs here (checked by the test)."""
    rng = np.random.default_rng(11)
    p, f = tripod(rng)
    return grasp_of_arrays(p, f, 0.5, 6, 1.0, np.zeros(3))


def central(grasp: Grasp, move, h: float) -> np.ndarray:
    return (values(move(h)) - values(move(-h))) / (2 * h)


def test_sigma_matches_finite_differences():
    """Where the minimiser is unique (forward and backward slopes agree), sigma of one error is
    its RMS times the central difference of Q along that error."""
    g = unique_grasp()
    h = 1e-5
    slope_mu = central(g, lambda d: g.quality(mu=g.mu + d), h)
    np.testing.assert_allclose(first_order(g, only("dmu", 0.05)), 0.05 * np.abs(slope_mu), rtol=1e-3, atol=1e-12)

    # the dome error moves each contact on its own: per axis RMS / sqrt(3)
    def moved(d, i, a):
        p = g.positions.copy()
        p[i, a] += d
        return g.quality(positions=p)

    grad = np.stack([central(g, lambda d, i=i, a=a: moved(d, i, a), h) for i in range(3) for a in range(3)])
    want = 0.002 / math.sqrt(3) * np.sqrt(np.sum(grad**2, axis=0))
    np.testing.assert_allclose(first_order(g, only("dome", 0.002)), want, rtol=1e-3, atol=1e-12)
    # gain: the force of every contact scaled by (1 + g_i), independently
    forces = g.axes

    def scaled(d, i):
        f = forces.copy()
        f[i] *= 1.0 + d
        return g.quality(axes=f, magnitudes=np.linalg.norm(f, axis=1))

    grad = np.stack([central(g, lambda d, i=i: scaled(d, i), h) for i in range(3)])
    want = 0.05 * np.sqrt(np.sum(grad**2, axis=0))
    np.testing.assert_allclose(first_order(g, only("gain", 0.05)), want, rtol=1e-3, atol=1e-8)  # unit: 0


def test_sigma_matches_the_spread_of_small_errors():
    """With every error small (the linear regime), sigma is the std of Q over random errors."""
    g = unique_grasp()
    small = ErrorModel().updated({"k": 100.0})  # no clipping: plain Gaussian errors
    for name in ("force_noise", "dome", "kinematics", "tracker_position", "reference", "dmu"):
        small = small.updated({name: getattr(ErrorModel(), name) * 0.01 + (1e-5 if name == "reference" else 0.0)})
    small = small.updated({"direction_deg": 0.03, "gain": 0.0005, "tracker_orientation_deg": 0.0015})
    g.dome_radius = 0.01
    z = Draws(1).get(800, 3, 1, 1.0)
    base = values(g.quality())
    spread = np.std([values(g.quality(*perturbed(g, small, z, i))) - base for i in range(800)], axis=0, ddof=1)
    sigma = first_order(g, small)
    # the std of 800 draws is within ~5 % of the true one (two sided, about 4 sigma: 10 %)
    np.testing.assert_allclose(spread, sigma, rtol=0.12)


def test_monte_carlo_agrees_with_a_brute_force_run():
    """Over many 59-sample blocks of a grasp with force closure in some of its perturbations, the
    block's q05 is at or below the 5 % quantile of a 10,000-sample run in about 95 % of blocks,
    and its Wilson interval holds the 10,000-sample probability of force closure as often."""
    rng = np.random.default_rng(2)
    p, f = tripod(rng, spread=0.05)
    model = ErrorModel().updated({"direction_deg": 6.0, "dmu": 0.1})
    grasp = grasp_of_arrays(p, f, 0.25, 4, 1.0, np.zeros(3))
    brute = Draws(7).get(10_000, 3, 1, 1.0)
    all_q = np.array([values(grasp.quality(*perturbed(grasp, model, brute, i)))[0, 0] for i in range(10_000)])
    p_true = float(np.mean(all_q > 0.0))
    assert 0.2 < p_true < 0.95, p_true  # force closure in some perturbations only: p_fc is tested
    q05_true = float(np.quantile(all_q, 0.05))
    blocks, below, covered = 40, 0, 0
    draws = Draws(8)
    for b in range(blocks):
        mc = monte_carlo(grasp, model, draws.get(59, 3, 1, 1.0, now=float(b)))
        unit = mc["unit"]["q_lrw"]
        assert unit["n"] == 59 and 0.0 <= unit["p_fc_low"] <= unit["p_fc"] <= unit["p_fc_high"] <= 1.0
        below += unit["q05"] <= q05_true + 1e-15
        covered += unit["p_fc_low"] <= p_true <= unit["p_fc_high"]
        assert mc["unit"]["q_lrw_sum"]["p_fc"] == unit["p_fc"]  # one force-closure decision
    # 95 % each in theory: at least 34 of 40 (a binomial 95 % rate falls below that 1 time in 100)
    assert below >= 34 and covered >= 34, (below, covered)


def test_quantile_rank():
    assert quantile_rank(59) == 1  # 1 - 0.95^59 = 0.952
    assert quantile_rank(30) == 1
    assert quantile_rank(200) == 5  # P(Bin(200, 0.05) >= 5) >= 0.95 > P(... >= 6)


def test_draws_are_kept_for_the_window():
    d = Draws(0)
    first = d.get(59, 4, 1, 1.0, now=10.0)["noise"]
    assert d.get(59, 4, 1, 1.0, now=10.9)["noise"] is first
    assert d.get(59, 4, 1, 1.0, now=11.0)["noise"] is not first
    again = d.get(59, 4, 1, 1.0, now=11.5)["noise"]
    assert d.get(59, 4, 2, 1.0, now=11.6)["noise"] is not again  # another receiver: new shape


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"force_noise": -1}, "uncertainty.force_noise"),
        ({"samples": 1}, "uncertainty.samples"),
        ({"samples": 5.0}, "uncertainty.samples"),
        ({"rate": 2000}, "uncertainty.rate"),
        ({"k": 0}, "uncertainty.k"),
        ({"enabled": 1}, "uncertainty.enabled"),
        ({"gain": float("nan")}, "uncertainty.gain"),
        ({"gian": 0.1}, "uncertainty.gian"),
        ({"dmu": True}, "uncertainty.dmu"),
    ],
)
def test_error_model_names_the_bad_field(changes, field):
    with pytest.raises(ValueError, match=rf"^{field}: "):
        ErrorModel().updated(changes)


def test_error_model_round_trip():
    model = ErrorModel().updated({"force_noise": 0.05, "samples": 100, "enabled": False})
    assert ErrorModel().updated(model.to_map()) == model
    with pytest.raises(ValueError, match="uncertainty: expected a map"):
        ErrorModel().updated([1, 2])


def test_evaluate_takes_the_error_model_and_returns_the_band():
    from services.quality import GraspInputError, evaluate

    g = unique_grasp()
    grasp = {
        "mu": 0.5,
        "edges": 6,
        "contacts": [{"position": p.tolist(), "force": f.tolist()} for p, f in zip(g.positions, g.axes, strict=True)],
    }
    plain = evaluate(grasp)
    assert "mc" not in plain and "q_lrw_lo" not in plain["unit"]
    out = evaluate({**grasp, "uncertainty": {"samples": 30, "dome": 0.0005}})
    for case in ("unit", "measured"):
        assert 0.0 <= out[case]["q_lrw_lo"] <= out[case]["q_lrw"] == plain[case]["q_lrw"]
        assert out["mc"][case]["q_lrw_sum"]["n"] == 30 and out["mc"][case]["q_lrw"]["sigma"] > 0.0
    assert evaluate({**grasp, "uncertainty": {"samples": 30, "dome": 0.0005}}) == out  # the same draws
    with pytest.raises(GraspInputError, match=r"^uncertainty\.dome: ") as err:
        evaluate({**grasp, "uncertainty": {"dome": -1}})
    assert err.value.field == "uncertainty.dome"
    assert "mc" not in evaluate({**grasp, "uncertainty": {"enabled": False}})


def test_metrics_decode_checks_the_band():
    from common.messages import MessageError, Metrics, pack

    stats = {"n": 59, "mean": 0.01, "std": 0.002, "q05": 0.006, "p_fc": 1.0, "p_fc_low": 0.94, "p_fc_high": 1.0}
    case = {"q_lrw": 0.01, "q_lrw_sum": 0.005, "force_closure": True, "q_lrw_lo": 0.0, "q_lrw_sum_lo": 0.001}
    mc = {"n": 59, "seq": 3, "age": 0.02, "stamp": 1.0, "unit": {"q_lrw": stats, "q_lrw_sum": {**stats, "sigma": 0.1}}}
    good = {"v": 1, "stamp": 1.0, "seq": 4, "unit": case, "measured": case, "mc": {**mc, "measured": None}}
    assert Metrics.decode(pack(good)).data["mc"]["unit"]["q_lrw"]["q05"] == 0.006
    bad = [
        ({**good, "unit": {**case, "q_lrw_lo": 0.02}}, "unit.q_lrw_lo"),
        ({**good, "mc": {**mc, "unit": {"q_lrw": stats}}}, "mc.unit.q_lrw_sum"),
        ({**good, "mc": {**mc, "unit": {"q_lrw": {**stats, "p_fc_low": 1.5}, "q_lrw_sum": stats}}}, "mc.unit.q_lrw"),
        ({**good, "mc": {**mc, "unit": {"q_lrw": {**stats, "mean": "x"}, "q_lrw_sum": stats}}}, "mc.unit.q_lrw.mean"),
        ({**good, "mc": [1]}, "mc"),
        ({**good, "mc": {**mc, "n": -1}}, "mc.n"),
    ]
    for message, field in bad:
        with pytest.raises(MessageError, match=rf"^{field}"):
            Metrics.decode(pack(message))


def test_params_carry_the_error_model():
    from services.quality.config import build_config
    from services.quality.params import QualityParams

    params = QualityParams().updated({"uncertainty": {"gain": 0.03}})
    assert params.uncertainty.gain == 0.03 and params.uncertainty.dome == ErrorModel().dome
    assert QualityParams().updated(params.to_map()) == params  # what the state file keeps comes back
    assert params.updated({"mu": 0.4}).uncertainty.gain == 0.03  # other changes keep it
    with pytest.raises(ValueError, match=r"^uncertainty\.rate: "):
        params.updated({"uncertainty": {"rate": -1}})
    config = build_config({"uncertainty": {"samples": 100, "rate": 5}, "state_file": None}, {"rig": "t"})
    assert config.params.uncertainty.samples == 100 and config.params.uncertainty.rate == 5.0
    with pytest.raises(ValueError, match=r"^uncertainty\.samples: "):
        build_config({"uncertainty": {"samples": 0}}, {"rig": "t"})


def test_decimated_thread_attaches_the_newest_block_with_its_age():
    import threading
    import time

    from services.quality.core.uncertainty import Decimated

    g = unique_grasp()
    g.slots = np.array([0, 1, 3])
    model = ErrorModel().updated({"samples": 10, "rate": 50.0})
    band = Decimated()
    stop = threading.Event()
    band.start(stop)
    try:
        assert band.latest(time.time(), 1.0) is None
        stamp = time.time()
        band.submit(g, model, 7, stamp)
        deadline = time.monotonic() + 60.0
        while band.blocks < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        block = band.latest(stamp + 0.5, 1.0)
        assert block is not None and block["seq"] == 7 and block["age"] == pytest.approx(0.5)
        assert block["unit"]["q_lrw"]["n"] == 10
        assert band.latest(stamp + 2.0, 1.0) is None  # too old: not shown as current
    finally:
        stop.set()
        band.join(30.0)


@pytest.mark.parametrize("with_forces", [True, False])
def test_a_block_scores_each_perturbed_grasp_as_one_call_would(with_forces: bool) -> None:
    """The block's batch (one compiled call for all its grasps) gives each perturbed grasp exactly
    the values ``grasp.quality`` gives it, and the rows of ``perturbed_all`` are ``perturbed``'s."""
    rng = np.random.default_rng(11)
    p, f = tripod(rng, spread=0.1)
    grasp = grasp_of_arrays(p, f, 0.3, 5, 1.0, np.zeros(3), dome_radius=0.01)
    if not with_forces:
        grasp.magnitudes = None
    model = ErrorModel().updated({"direction_deg": 5.0, "reference": 0.001})
    z = Draws(3).get(40, 3, 1, 1.0)
    batch = _many(grasp, *perturbed_all(grasp, model, z))
    for i in range(40):
        one = perturbed(grasp, model, z, i)
        np.testing.assert_array_equal(batch[i], _values(grasp.quality(*one)))
    assert (batch[:, 1, 0] > 0).any() == with_forces  # case B only with forces
