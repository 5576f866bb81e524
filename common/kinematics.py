"""Forward kinematics of the Allegro Hand v4 (right and left) and its fingertip-sensor mounts.

Numbers from shared/hardware/allegro.md section 11 (ROS4 URDF). All functions take a batch of
joint vectors ``q`` of shape (..., 16) in radians, joints ordered index 0-3, middle 4-7, ring 8-11,
thumb 12-15, and return frames in ``palm_link`` (metres).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from common.geometry import transform
from common.messages import FINGERS, N_JOINTS

_SPLAY = 0.08726646255  # 5 degrees
#: URDF joint limits (rad), right and left hand alike
LOWER = np.array([-0.47, -0.196, -0.174, -0.227] * 3 + [0.263, -0.105, -0.189, -0.162], dtype=np.float64)
UPPER = np.array([0.47, 1.61, 1.709, 1.618] * 3 + [1.396, 1.163, 1.644, 1.719], dtype=np.float64)
#: the xacro joint_safety_margin between the URDF limits and the mechanical stops
SAFETY_MARGIN = 0.1


@dataclass(frozen=True)
class Joint:
    """One revolute joint: fixed origin (parent to joint frame) then rotation about ``axis``."""

    origin: np.ndarray  # (4, 4)
    axis: np.ndarray  # (3,), in the joint (child) frame


@dataclass(frozen=True)
class Finger:
    """Four revolute joints from the palm, then a fixed tip offset along the distal link's +z."""

    joints: tuple[Joint, Joint, Joint, Joint]
    tip: np.ndarray  # (4, 4), distal link to tip frame


@dataclass(frozen=True)
class SensorMount:
    """Distal link to fingertip sensor frame: the dome centre and the sensor axes.

    ``xyz`` is the dome centre in the distal link frame (``link_3.0``, ``link_7.0``,
    ``link_11.0``, ``link_15.0``: origin on the last joint, +z out along the phalanx) and ``rpy``
    the sensor axes (URDF convention; the sensor's +z points out of the dome). Default: the dome
    centre on the URDF tip frame (centre of the tip hemisphere) with the sensor axes equal to the
    distal link axes, a placeholder; a lab measures its own (``graspq calibrate mounts``,
    docs/hardware.md). :func:`adapter_mounts` is the one public Allegro + OptoForce build.
    """

    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def matrix(self) -> np.ndarray:
        return transform(self.xyz, self.rpy)


FINGER_TIP_Z = 0.0267
THUMB_TIP_Z = 0.0423


def default_mounts() -> dict[str, SensorMount]:
    """The documented default mounts (dome centre on the URDF tip frames, axes of the distal link)."""
    return {
        "index": SensorMount((0.0, 0.0, FINGER_TIP_Z)),
        "middle": SensorMount((0.0, 0.0, FINGER_TIP_Z)),
        "ring": SensorMount((0.0, 0.0, FINGER_TIP_Z)),
        "thumb": SensorMount((0.0, 0.0, THUMB_TIP_Z)),
    }


#: The ARQ-CRISP adapter build (ARQ-CRISP/ur5_allegro_moveit ``models/allegro_optoforce_right.xacro``
#: with ARQ-CRISP/optoforce_publisher ``model/optoforce-omd.xacro``): distal link -> adapter at
#: z = 0.0157 m (thumb x 0.001, z 0.0313), rpy (0, 0, 3.14); adapter -> OMD at (0.00265, 0, 0.0083),
#: rpy (0, -0.79, 0); OMD -> ``link_N_tip`` 0.016 m along its +z. The dome centre is one dome
#: radius below that tip point; docs/hardware.md shows the chain.
ADAPTER_CHAIN = {
    "finger": ((0.0, 0.0, 0.0157), (0.0, 0.0, 3.14)),
    "thumb": ((0.001, 0.0, 0.0313), (0.0, 0.0, 3.14)),
}
ADAPTER_TO_OMD = ((0.00265, 0.0, 0.0083), (0.0, -0.79, 0.0))
OMD_TIP = 0.016


def adapter_mounts(dome_radius: float = 0.010) -> dict[str, SensorMount]:
    """Mounts of the ARQ-CRISP adapter build (see :data:`ADAPTER_CHAIN`): about (1.6, 0, 28.2) mm,
    thumb (2.6, 0, 43.8) mm, rpy (0, -0.79, 3.14) for a 10 mm dome."""
    out = {}
    for name in FINGERS:
        xyz, rpy = ADAPTER_CHAIN["thumb" if name == "thumb" else "finger"]
        chain = transform(xyz, rpy) @ transform(*ADAPTER_TO_OMD) @ transform((0.0, 0.0, OMD_TIP - dome_radius))
        centre = tuple(float(v) for v in chain[:3, 3])
        out[name] = SensorMount((centre[0], centre[1], centre[2]), (0.0, -0.79, 3.14))
    return out


def mount_matrices(mounts: Mapping[str, SensorMount] | None = None) -> np.ndarray:
    """(4, 4, 4): each finger's distal link to sensor frame, the default where ``mounts`` has none."""
    m = default_mounts() if mounts is None else {**default_mounts(), **mounts}
    return np.stack([m[name].matrix for name in FINGERS])


def mounts_from_config(cfg: Mapping[str, Mapping[str, Sequence[float]]]) -> dict[str, SensorMount]:
    """Mounts from a mapping such as ``{"index": {"xyz": [...], "rpy": [...]}}``; missing fingers
    keep their default. Raises ValueError naming the field on a bad entry."""
    out = default_mounts()
    for name, entry in cfg.items():
        if name not in FINGERS:
            raise ValueError(f"mounts.{name}: unknown finger (expected one of {FINGERS})")
        try:
            xyz = tuple(float(v) for v in entry.get("xyz", out[name].xyz))
            rpy = tuple(float(v) for v in entry.get("rpy", (0.0, 0.0, 0.0)))
        except (TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"mounts.{name}: xyz and rpy must be lists of 3 numbers") from exc
        if len(xyz) != 3 or len(rpy) != 3 or not np.all(np.isfinite(xyz + rpy)):
            raise ValueError(f"mounts.{name}: xyz and rpy must be lists of 3 finite numbers")
        out[name] = SensorMount(xyz, rpy)
    return out


def _long_finger(base_xyz: Sequence[float], base_rpy: Sequence[float], tip_z: float) -> Finger:
    y_axis = np.array([0.0, 1.0, 0.0])
    return Finger(
        (
            Joint(transform(base_xyz, base_rpy), np.array([0.0, 0.0, 1.0])),
            Joint(transform((0, 0, 0.0164)), y_axis),
            Joint(transform((0, 0, 0.054)), y_axis),
            Joint(transform((0, 0, 0.0384)), y_axis),
        ),
        transform((0, 0, tip_z)),
    )


def _thumb(side: float, tip_z: float) -> Finger:
    y_axis = np.array([0.0, 1.0, 0.0])
    return Finger(
        (
            Joint(
                transform((-0.0182, side * 0.019333, -0.045987), (0, -1.65806278845, -side * 1.5707963259)),
                np.array([-side, 0.0, 0.0]),
            ),
            Joint(transform((-0.027, side * 0.005, 0.0399)), np.array([0.0, 0.0, side])),
            Joint(transform((0, 0, 0.0177)), y_axis),
            Joint(transform((0, 0, 0.0514)), y_axis),
        ),
        transform((0, 0, tip_z)),
    )


@dataclass(frozen=True)
class HandModel:
    """Kinematic model of one hand. Build with :meth:`right` or :meth:`left`."""

    side: str
    fingers: tuple[Finger, Finger, Finger, Finger]
    lower: np.ndarray = field(default_factory=lambda: LOWER.copy())
    upper: np.ndarray = field(default_factory=lambda: UPPER.copy())

    @classmethod
    def right(
        cls,
        *,
        finger_base_z: tuple[float, float, float] = (-0.001542, 0.0007, -0.001542),
        thumb_tip_z: float = THUMB_TIP_Z,
        finger_tip_z: float = FINGER_TIP_Z,
    ) -> HandModel:
        """Right hand (ROS4 URDF). The base z offsets and tip lengths are configurable (sheet 11)."""
        return cls._build(1.0, finger_base_z, thumb_tip_z, finger_tip_z)

    @classmethod
    def left(
        cls,
        *,
        finger_base_z: tuple[float, float, float] = (-0.001542, 0.0007, -0.001542),
        thumb_tip_z: float = THUMB_TIP_Z,
        finger_tip_z: float = FINGER_TIP_Z,
    ) -> HandModel:
        """Left hand: index/ring y and splay signs switched, thumb mirrored (sheet 11)."""
        return cls._build(-1.0, finger_base_z, thumb_tip_z, finger_tip_z)

    @classmethod
    def for_side(cls, side: str) -> HandModel:
        if side not in ("right", "left"):
            raise ValueError(f"hand must be 'right' or 'left', got {side!r}")
        return cls.right() if side == "right" else cls.left()

    @classmethod
    def _build(cls, s: float, base_z: Sequence[float], thumb_tip: float, finger_tip: float) -> HandModel:
        fingers = (
            _long_finger((0, s * 0.0435, base_z[0]), (-s * _SPLAY, 0, 0), finger_tip),
            _long_finger((0, 0, base_z[1]), (0, 0, 0), finger_tip),
            _long_finger((0, -s * 0.0435, base_z[2]), (s * _SPLAY, 0, 0), finger_tip),
            _thumb(s, thumb_tip),
        )
        return cls("right" if s > 0 else "left", fingers)

    # ------------------------------------------------------------ FK

    @functools.cached_property
    def chain(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Constant parts of the FK: joint origins (4, 4, 4, 4), cross-product matrices of the unit
        axes and their squares (4, 4, 3, 3), and the tip offsets (4, 4, 4)."""
        origins = np.array([[joint.origin for joint in finger.joints] for finger in self.fingers])
        axes = np.array([[joint.axis for joint in finger.joints] for finger in self.fingers], dtype=np.float64)
        axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
        kx = np.zeros((4, 4, 3, 3))
        kx[..., 0, 1], kx[..., 0, 2], kx[..., 1, 2] = -axes[..., 2], axes[..., 1], -axes[..., 0]
        kx -= np.swapaxes(kx, -1, -2)
        tips = np.array([finger.tip for finger in self.fingers])
        return origins, kx, kx @ kx, tips

    def link_frames(self, q: np.ndarray) -> np.ndarray:
        """Joint-link frames ``link_{f}.{0..3}`` and the tip frame.

        q: (..., 16) -> (..., 4 fingers, 5 frames, 4, 4); frame 4 is the tip.
        All 16 joint transforms are built at once (Rodrigues), then chained finger by finger.
        """
        q = np.asarray(q, dtype=np.float64)
        if q.shape[-1] != N_JOINTS:
            raise ValueError(f"q must have 16 joint angles in its last axis, got shape {q.shape}")
        origins, kx, kx2, tips = self.chain
        angles = q.reshape(*q.shape[:-1], 4, 4)
        s, c = np.sin(angles)[..., None, None], np.cos(angles)[..., None, None]
        local = np.zeros((*angles.shape, 4, 4))
        local[..., :3, :3] = origins[..., :3, :3] @ (np.eye(3) + s * kx + (1.0 - c) * kx2)
        local[..., :3, 3] = origins[..., :3, 3]
        local[..., 3, 3] = 1.0
        out = np.empty((*angles.shape[:-1], 5, 4, 4))
        t = local[..., 0, :, :]
        out[..., 0, :, :] = t
        for j in range(1, 4):
            t = t @ local[..., j, :, :]
            out[..., j, :, :] = t
        out[..., 4, :, :] = t @ tips
        return out

    def distal_frames(self, q: np.ndarray) -> np.ndarray:
        """Distal link frames (link_3.0, 7.0, 11.0, 15.0): (..., 16) -> (..., 4, 4, 4)."""
        return self.link_frames(q)[..., 3, :, :]

    def fingertip_frames(self, q: np.ndarray) -> np.ndarray:
        """URDF tip frames (centre of the tip hemisphere): (..., 16) -> (..., 4, 4, 4)."""
        return self.link_frames(q)[..., 4, :, :]

    def fingertip_positions(self, q: np.ndarray) -> np.ndarray:
        """Tip frame origins: (..., 16) -> (..., 4, 3)."""
        return self.fingertip_frames(q)[..., :3, 3]

    def sensor_frames(self, q: np.ndarray, mounts: Mapping[str, SensorMount] | None = None) -> np.ndarray:
        """Fingertip sensor frames (dome centre, sensor axes): (..., 16) -> (..., 4, 4, 4)."""
        return self.distal_frames(q) @ mount_matrices(mounts)

    def jacobians(self, q: np.ndarray, mounts: Mapping[str, SensorMount] | None = None) -> np.ndarray:
        """Geometric Jacobians of each sensor frame (or tip frame when ``mounts`` is None).

        q: (..., 16) -> (..., 4 fingers, 6, 4): rows 0-2 linear velocity of the frame origin,
        rows 3-5 angular velocity, both in the palm frame, per joint of that finger.
        """
        links = self.link_frames(q)
        ends = self.fingertip_frames(q) if mounts is None else self.sensor_frames(q, mounts)
        out = np.zeros((*links.shape[:-4], 4, 6, 4))
        for f, finger in enumerate(self.fingers):
            p_end = ends[..., f, :3, 3]
            for j, joint in enumerate(finger.joints):
                frame = links[..., f, j, :, :]
                z = frame[..., :3, :3] @ joint.axis
                out[..., f, :3, j] = np.cross(z, p_end - frame[..., :3, 3])
                out[..., f, 3:, j] = z
        return out

    def clamp(self, q: np.ndarray) -> np.ndarray:
        """Joint angles clipped to the URDF limits."""
        return np.clip(np.asarray(q, dtype=np.float64), self.lower, self.upper)
