"""Allegro v4 forward kinematics: the sheet's zero/home poses, mirror symmetry, Jacobians by finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from common.geometry import cross
from common.kinematics import (
    LOWER,
    UPPER,
    HandModel,
    SensorMount,
    default_mounts,
    mounts_from_config,
)

# the sheet's derived tip positions are given to 1e-5 m
TIP_TOL = 2e-5
# central differences with this step have an error ~ h^2 * |d3p| << FD_TOL
FD_STEP = 1e-6
FD_TOL = 1e-7

q_strategy = arrays(np.float64, 16, elements=st.floats(-1.0, 1.0))


def test_zero_pose_tips_right() -> None:
    tips = HandModel.right().fingertip_positions(np.zeros(16))
    expected = [(0, 0.05531, 0.13344), (0, 0, 0.1362), (0, -0.05531, 0.13344), (-0.0132, 0.1677, -0.08607)]
    np.testing.assert_allclose(tips, expected, atol=TIP_TOL)


def test_zero_pose_tips_left() -> None:
    tips = HandModel.left().fingertip_positions(np.zeros(16))
    expected = [(0, -0.05531, 0.13344), (0, 0, 0.1362), (0, 0.05531, 0.13344), (-0.0132, -0.1677, -0.08607)]
    np.testing.assert_allclose(tips, expected, atol=TIP_TOL)


def test_home_pose_tips() -> None:
    q = np.zeros(16)
    q[0:4] = np.deg2rad([0, -10, 45, 45])
    q[12:16] = np.deg2rad([60, 25, 15, 45])
    tips = HandModel.right().fingertip_positions(q)
    np.testing.assert_allclose(tips[0], (0.03894, 0.05271, 0.10373), atol=TIP_TOL)
    np.testing.assert_allclose(tips[3], (0.10605, 0.06236, -0.03142), atol=TIP_TOL)


def test_batches_match_single_evaluation() -> None:
    rng = np.random.default_rng(1)
    q = rng.uniform(LOWER, UPPER, size=(2, 3, 16))
    model = HandModel.right()
    frames = model.fingertip_frames(q)
    assert frames.shape == (2, 3, 4, 4, 4)
    np.testing.assert_allclose(frames[1, 2], model.fingertip_frames(q[1, 2]), atol=1e-15)
    rot = frames[..., :3, :3]
    np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(q_strategy)
def test_left_is_the_mirror_of_right(q: np.ndarray) -> None:
    # reflecting y turns a rotation about z (finger abduction) into one by -q; thumb axes are mirrored
    mirrored = q.copy()
    mirrored[[0, 4, 8]] *= -1
    m = np.diag([1.0, -1.0, 1.0])
    right = HandModel.right().fingertip_positions(mirrored)
    left = HandModel.left().fingertip_positions(q)
    np.testing.assert_allclose(left, right @ m, atol=1e-12)


def _fd_jacobian(model: HandModel, q: np.ndarray, mounts: dict[str, SensorMount] | None) -> np.ndarray:
    def frames(x: np.ndarray) -> np.ndarray:
        return model.fingertip_frames(x) if mounts is None else model.sensor_frames(x, mounts)

    out = np.zeros((4, 6, 4))
    base = frames(q)
    for f in range(4):
        for j in range(4):
            dq = np.zeros(16)
            dq[4 * f + j] = FD_STEP
            plus, minus = frames(q + dq)[f], frames(q - dq)[f]
            out[f, :3, j] = (plus[:3, 3] - minus[:3, 3]) / (2 * FD_STEP)
            # angular velocity from dR/dq R^T (skew-symmetric)
            w = ((plus[:3, :3] - minus[:3, :3]) / (2 * FD_STEP)) @ base[f, :3, :3].T
            out[f, 3:, j] = (w[2, 1], w[0, 2], w[1, 0])
    return out


@settings(max_examples=20, deadline=None)
@given(q_strategy, st.sampled_from(["right", "left"]))
def test_jacobians_match_finite_differences(q: np.ndarray, side: str) -> None:
    model = HandModel.for_side(side)
    np.testing.assert_allclose(model.jacobians(q), _fd_jacobian(model, q, None), atol=FD_TOL)
    mounts = {
        "index": SensorMount((0.003, -0.002, 0.03), (0.1, 0.2, -0.3)),
        "thumb": SensorMount((0, 0.004, 0.05)),
    }
    np.testing.assert_allclose(model.jacobians(q, mounts), _fd_jacobian(model, q, mounts), atol=FD_TOL)


def test_default_sensor_frames_are_the_tip_frames() -> None:
    q = np.random.default_rng(2).uniform(LOWER, UPPER)
    model = HandModel.right()
    np.testing.assert_allclose(model.sensor_frames(q), model.fingertip_frames(q), atol=1e-15)
    np.testing.assert_allclose(model.sensor_frames(q, default_mounts()), model.fingertip_frames(q), atol=1e-15)


def test_sensor_mount_offsets_along_the_distal_link() -> None:
    model = HandModel.right()
    q = np.zeros(16)
    mounts = {"middle": SensorMount((0.0, 0.0, 0.0387))}  # dome at the outermost tip point
    frames = model.sensor_frames(q, mounts)
    assert frames[1, 2, 3] == pytest.approx(0.1362 + 0.012, abs=1e-9)


def test_mounts_from_config() -> None:
    mounts = mounts_from_config({"thumb": {"xyz": [0, 0, 0.05], "rpy": [0, 0, 1.0]}})
    assert mounts["thumb"].xyz == (0.0, 0.0, 0.05) and mounts["index"] == default_mounts()["index"]
    with pytest.raises(ValueError, match=r"mounts\.pinky"):
        mounts_from_config({"pinky": {"xyz": [0, 0, 0]}})
    with pytest.raises(ValueError, match=r"mounts\.index"):
        mounts_from_config({"index": {"xyz": [0, 0]}})


def test_bad_shape_and_side_are_refused() -> None:
    with pytest.raises(ValueError, match="16 joint angles"):
        HandModel.right().fingertip_frames(np.zeros(15))
    with pytest.raises(ValueError, match="'right' or 'left'"):
        HandModel.for_side("both")


def test_clamp_to_limits() -> None:
    q = HandModel.right().clamp(np.full(16, 10.0))
    np.testing.assert_array_equal(q, UPPER)


def test_adapter_build_mounts_tilt_the_dome_45_degrees_and_load_from_config() -> None:
    from common.kinematics import adapter_mounts

    mounts = adapter_mounts()
    z = mounts["index"].matrix[:3, 2]  # the sensor's +z in the distal link
    assert np.degrees(np.arccos(z[2])) == pytest.approx(45.3, abs=0.1)  # 0.79 rad off the phalanx
    assert mounts["index"].xyz == pytest.approx((0.0016, 0.0, 0.0282), abs=5e-5)
    assert mounts["thumb"].xyz[2] - mounts["index"].xyz[2] == pytest.approx(0.0313 - 0.0157, abs=1e-9)
    entry = {f: {"xyz": list(m.xyz), "rpy": list(m.rpy)} for f, m in mounts.items()}
    assert mounts_from_config(entry) == mounts  # the config form round-trips


@settings(max_examples=200, deadline=None)
@given(
    a=arrays(np.float64, (4, 3), elements=st.floats(-10, 10)),
    b=arrays(np.float64, (4, 3), elements=st.floats(-10, 10)),
)
def test_cross_is_numpys(a: np.ndarray, b: np.ndarray) -> None:
    """The world's written-out cross product gives np.cross's values, for rows and single vectors."""
    np.testing.assert_allclose(cross(a, b), np.cross(a, b), rtol=0, atol=1e-12)
    np.testing.assert_allclose(cross(a[0], b[1]), np.cross(a[0], b[1]), rtol=0, atol=1e-12)
    assert cross(a[0], b[1]).shape == (3,)
