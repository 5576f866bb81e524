"""Reference values and degenerate grasps of ../shared/validation.md for the quality core."""

from __future__ import annotations

import numpy as np
import pytest

from services.quality import GraspInputError, evaluate, grasp_quality

pytestmark = pytest.mark.core  # scores grasps: needs the compiled core (conftest)


def equator() -> np.ndarray:
    a = np.radians([0.0, 120.0, 240.0])
    return np.stack([np.cos(a), np.sin(a), np.zeros(3)], axis=1)


def tetrahedron() -> np.ndarray:
    return np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float) / np.sqrt(3)


REFERENCE = [
    (equator, 0.3, 0.3855176, 0.1553694),
    (equator, 0.5, 0.6000000, 0.2467950),
    (equator, 1.0, 0.9486833, 0.3922282),
    (tetrahedron, 0.3, 0.6741896, 0.1982665),
    (tetrahedron, 0.5, 0.9976039, 0.3068131),
    (tetrahedron, 1.0, 1.5604540, 0.4873279),
]


@pytest.mark.parametrize(("points", "mu", "q", "q_sum"), REFERENCE)
def test_reference_values(points, mu, q, q_sum):
    p = points()
    result = grasp_quality(p, -p, mu, 8)
    assert result.unit.force_closure
    assert result.unit.q_lrw == pytest.approx(q, abs=5e-8)
    assert result.unit.q_lrw_sum == pytest.approx(q_sum, abs=5e-8)
    assert result.measured is None


def test_reference_through_evaluate_with_forces_of_two_newtons():
    p = equator()
    grasp = {
        "mu": 0.5,
        "edges": 8,
        "contacts": [{"position": list(x), "force": list(-2.0 * x)} for x in p],
    }
    out = evaluate(grasp)
    assert out["unit"]["q_lrw"] == pytest.approx(0.6, abs=5e-8)
    assert out["measured"]["q_lrw"] == pytest.approx(1.2, abs=1e-7)
    assert out["measured"]["q_lrw_sum"] == pytest.approx(2 * 0.2467950, abs=1e-7)


def test_pyramid_rotation_changes_the_value():
    p = equator()
    base = grasp_quality(p, -p, 0.5, 8)
    # default e2 for these axes is e1 x x-axis (or y): rotate every pyramid by pi/8 about e1
    frames_e1 = -p
    helper = np.where(np.abs(frames_e1[:, :1]) >= 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    e2 = np.cross(frames_e1, helper)
    e2 /= np.linalg.norm(e2, axis=1, keepdims=True)
    e3 = np.cross(frames_e1, e2)
    rotated = np.cos(np.pi / 8) * e2 + np.sin(np.pi / 8) * e3
    turned = grasp_quality(p, -p, 0.5, 8, tangents=rotated)
    same = grasp_quality(p, -p, 0.5, 8, tangents=e2)
    assert same.unit == base.unit
    assert turned.unit.q_lrw < base.unit.q_lrw - 1e-6
    assert turned.unit.q_lrw_sum < base.unit.q_lrw_sum - 1e-6


def _not_closure(result):
    for case in (result.unit, result.measured):
        if case is None:
            continue
        assert case.force_closure is False
        assert case.q_lrw == 0.0
        assert case.q_lrw_sum == 0.0


def test_two_antipodal_contacts_are_not_force_closure():
    p = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    _not_closure(grasp_quality(p, -p, 0.5, 8, magnitudes=np.array([1.0, 3.0])))


@pytest.mark.parametrize("points", [equator, tetrahedron])
def test_frictionless_sphere_grasps_are_not_force_closure(points):
    p = points()
    _not_closure(grasp_quality(p, -p, 0.0, 8))


def test_fewer_than_seven_primitives():
    p = np.array([[1.0, 0, 0], [-1.0, 0.2, 0]])
    _not_closure(grasp_quality(p, -p, 0.8, 3))


def test_one_sided_grasp_is_zero_for_both_models():
    # three contacts on the upper hemisphere, all pushing down: the origin is on the boundary
    a = np.radians([0.0, 120.0, 240.0])
    p = np.stack([0.5 * np.cos(a), 0.5 * np.sin(a), np.full(3, np.sqrt(0.75))], axis=1)
    axes = np.tile([0.0, 0.0, -1.0], (3, 1))
    _not_closure(grasp_quality(p, axes, 0.5, 8, magnitudes=np.array([1.0, 2.0, 3.0])))


def test_single_contact():
    _not_closure(grasp_quality(np.array([[1.0, 0, 0]]), np.array([[-1.0, 0, 0]]), 0.5, 6))


def test_zero_force_drops_the_contact_from_case_b_only():
    p = tetrahedron()
    out = grasp_quality(p, -p, 0.5, 8, magnitudes=np.array([1.0, 1.0, 1.0, 0.0]))
    assert out.unit.force_closure
    three = grasp_quality(p[:3], -p[:3], 0.5, 8)
    assert out.measured is not None
    assert out.measured.q_lrw == pytest.approx(three.unit.q_lrw, rel=1e-12)
    assert out.measured.q_lrw_sum == pytest.approx(three.unit.q_lrw_sum, rel=1e-12)
    assert out.measured.force_closure == three.unit.force_closure


def test_planning_grasp_without_forces_has_no_measured_case():
    p = equator()
    grasp = {"mu": 0.5, "edges": 8, "contacts": [{"position": list(x), "normal": list(-x)} for x in p]}
    out = evaluate(grasp)
    assert out["measured"] is None
    assert out["unit"]["force_closure_sum"] is True


def test_extra_measures():
    p = equator()
    grasp = {
        "mu": 0.5,
        "edges": 6,
        "contacts": [{"position": list(x), "force": list(-x)} for x in p],
        "measures": ["sigma_min", "isotropy", "volume"],
    }
    out = evaluate(grasp)
    # G G^T = [[3 I, 0], [0, sum (|r|^2 I - r r^T)]] -> singular values sqrt(3) and sqrt(1.5), sqrt(3)
    assert out["sigma_min"] == pytest.approx(np.sqrt(1.5), rel=1e-12)
    assert out["isotropy"] == pytest.approx(np.sqrt(1.5) / np.sqrt(3.0), rel=1e-12)
    assert out["unit"]["volume"] > out["unit"]["volume_sum"] > 0.0
    assert out["measured"]["volume"] == pytest.approx(out["unit"]["volume"], rel=1e-9)
    assert "sigma_min" not in evaluate({k: v for k, v in grasp.items() if k != "measures"})


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"mu": -0.1}, "mu"),
        ({"mu": float("nan")}, "mu"),
        ({"edges": 2}, "edges"),
        ({"edges": 6.0}, "edges"),
        ({"edges": 65}, "edges"),
        ({"rho": 0}, "rho"),
        ({"reference": [0, 0]}, "reference"),
        ({"contacts": []}, "contacts"),
        ({"measures": ["speed"]}, "measures"),
        ({"measures": ["volume"], "edges": 64}, "measures"),  # 65^4 points: refused, not run for hours
        ({"colour": "red"}, "colour"),
    ],
)
def test_bad_top_level_fields(change, field):
    contacts = [{"position": [np.cos(a), np.sin(a), 0], "force": [-np.cos(a), -np.sin(a), 0]} for a in (0, 2, 4, 5)]
    grasp = {"mu": 0.5, "edges": 6, "contacts": contacts}
    grasp.update(change)
    with pytest.raises(GraspInputError) as err:
        evaluate(grasp)
    assert err.value.field == field
    assert str(err.value).startswith(f"{field}: ")
    assert isinstance(err.value, ValueError)


@pytest.mark.parametrize(
    ("contact", "field"),
    [
        ({"force": [-1, 0, 0]}, "contacts[1].position"),
        ({"position": [1, 0], "force": [-1, 0, 0]}, "contacts[1].position"),
        ({"position": [1, 0, 0], "force": [-1, 0, float("inf")]}, "contacts[1].force"),
        ({"position": [1, 0, 0], "force": [0, 0, 0]}, "contacts[1].normal"),
        ({"position": [1, 0, 0]}, "contacts[1].normal"),
        ({"position": [1, 0, 0], "normal": [0, 0, 0]}, "contacts[1].normal"),
        ({"position": [1, 0, 0], "force": [-1, 0, 0], "tangent": [2, 0, 0]}, "contacts[1].tangent"),
        ({"position": [1, 0, 0], "force": [-1, 0, 0], "pressure": 1}, "contacts[1].pressure"),
    ],
)
def test_bad_contact_fields(contact, field):
    grasp = {"mu": 0.5, "edges": 6, "contacts": [{"position": [0, 1, 0], "force": [0, -1, 0]}, contact]}
    with pytest.raises(GraspInputError) as err:
        evaluate(grasp)
    assert err.value.field == field
