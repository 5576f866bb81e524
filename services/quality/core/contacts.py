"""Contact points and forces in the object frame, from joints, fingertip forces and the object pose.

Conventions (docs/quality.md, docs/hardware.md): each ``tactile/forces`` reading is the force the
fingertip applies to the object, in that sensor's frame (+z out of the dome, compression positive;
the tactile driver turns the DAQ's force-on-the-sensor around with its ``sign``). The contact lies
on the dome sphere where the force direction leaves it: p = c + r * f / |f| (the paper's estimate); when
the object's shape is known, it is the surface point nearest to the dome centre c instead, with the
surface's inward normal as the cone axis (docs/quality.md). The object frame is the frame
of the tracker receiver fixed to the object; the palm sits at a static, configured pose in the
tracker frame (or is tracked by a second receiver).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from common.geometry import invert, pose_matrix
from common.kinematics import HandModel, SensorMount, default_mounts, mount_matrices
from common.messages import FINGERS

from .jit import kernel


def _latest(cache: dict[bytes, np.ndarray], key: bytes, compute: Callable[[], np.ndarray]) -> np.ndarray:
    """A one-entry cache: the value for ``key``, computed only when the key changed."""
    value = cache.get(key)
    if value is None:
        value = compute()
        cache.clear()
        cache[key] = value
    return value


@kernel
def _sensor_frames(
    q: np.ndarray, origins: np.ndarray, kx: np.ndarray, kx2: np.ndarray, mounts: np.ndarray, base: np.ndarray
) -> np.ndarray:
    """``base @ HandModel.distal_frames(q) @ mounts`` for one joint vector (16,), compiled: the numpy
    version, written for batches, is slow for one vector (docs/performance.md), and the joints
    change at every force sample that falls between two joint samples. Same formulas: each joint's
    origin times its Rodrigues rotation, I + sin(a) K + (1 - cos(a)) K^2, chained finger by finger
    (products written out: numba's ``@`` calls BLAS, slow on 4x4)."""
    out = np.empty((4, 4, 4))
    rot = np.empty((3, 3))
    local = np.zeros((4, 4))
    chain = np.empty((4, 4))
    for f in range(4):
        chain[:, :] = base
        for j in range(4):
            s, c = np.sin(q[4 * f + j]), np.cos(q[4 * f + j])
            for r in range(3):
                for k in range(3):
                    rot[r, k] = (1.0 if r == k else 0.0) + s * kx[f, j, r, k] + (1.0 - c) * kx2[f, j, r, k]
            for r in range(3):
                for k in range(3):
                    local[r, k] = (
                        origins[f, j, r, 0] * rot[0, k]
                        + origins[f, j, r, 1] * rot[1, k]
                        + origins[f, j, r, 2] * rot[2, k]
                    )
                local[r, 3] = origins[f, j, r, 3]
            local[3, 3] = 1.0
            _times(chain, local)
        _times(chain, mounts[f])
        out[f] = chain
    return out


@kernel
def _times(a: np.ndarray, b: np.ndarray) -> None:
    """a = a @ b for 4x4 homogeneous transforms (last rows 0, 0, 0, 1)."""
    for r in range(3):
        x, y, z, w = a[r, 0], a[r, 1], a[r, 2], a[r, 3]
        for k in range(4):
            a[r, k] = x * b[0, k] + y * b[1, k] + z * b[2, k] + w * b[3, k]


@dataclass
class ContactModel:
    """Sensor geometry and the frames needed to express contacts on the object.

    ``palm_in_tracker``: 4x4 pose of the palm frame in the tracker (transmitter) frame.
    ``threshold``: |f| (N) above which a finger is in contact (below it is sensor noise).
    ``max_angle``: largest angle (rad) between the force and the sensor's +z for which the dome
    reading is trusted (the paper: the sensor is precise only close to the tip).
    """

    hand: HandModel = field(default_factory=HandModel.right)
    mounts: Mapping[str, SensorMount] = field(default_factory=default_mounts)
    dome_radius: float = 0.010  # OptoForce OMD-20 dome (docs/hardware.md); the stock Allegro tip is 0.012
    threshold: float = 0.2
    max_angle: float = np.deg2rad(75.0)
    palm_in_tracker: np.ndarray = field(default_factory=lambda: np.eye(4))
    _cache: dict[bytes, np.ndarray] = field(default_factory=dict, repr=False, compare=False)
    _placed: dict[bytes, np.ndarray] = field(default_factory=dict, repr=False, compare=False)
    _mounted: np.ndarray | None = field(default=None, repr=False, compare=False)  # mount_matrices(mounts)

    def sensor_frames(self, q: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
        """(4, 4, 4) sensor frames in the palm, or in the frame that ``base`` (4x4) takes the palm
        to; the last result is reused while the joints and base hold."""
        q = np.ascontiguousarray(q, dtype=np.float64)
        base = np.eye(4) if base is None else np.ascontiguousarray(base, dtype=np.float64)
        key = q.tobytes() + base.tobytes()
        if self._mounted is None:
            self._mounted = mount_matrices(self.mounts)
        origins, kx, kx2, _ = self.hand.chain
        mounted = self._mounted
        return _latest(self._cache, key, lambda: _sensor_frames(q, origins, kx, kx2, mounted, base))


class Surface(Protocol):
    """An object's surface in the object frame (``common.shapes.Shape``; the core imports no shape)."""

    def nearest(self, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The surface point nearest to ``point`` (3,) and the outward unit normal there."""
        ...


@dataclass(frozen=True)
class Contact:
    """One fingertip contact in the object frame (metres, newtons); ``normal``: the surface's
    inward unit normal there when the object's shape is known, else None."""

    finger: str
    position: np.ndarray
    force: np.ndarray
    angle: float
    normal: np.ndarray | None = None


def slipping(contact: Contact, mu: float) -> bool | None:
    """Whether the measured force lies outside the friction cone about the inward normal (its
    angle from the normal over atan(mu)); None without a normal."""
    if contact.normal is None:
        return None
    size = float(np.linalg.norm(contact.force))
    if not size > 0.0:
        return False
    cosine = max(-1.0, min(1.0, float(contact.force @ contact.normal) / size))
    return math.acos(cosine) > math.atan(mu)


def object_from_palm(model: ContactModel, pose: np.ndarray, palm_in_tracker: np.ndarray | None = None) -> np.ndarray:
    """4x4 transform taking palm coordinates to object coordinates.

    pose: (7,) object receiver [x, y, z, qw, qx, qy, qz] in the tracker frame. The last result is
    reused while the pose (and palm) hold: forces come at 1 kHz, poses at 120 Hz.
    """
    palm = model.palm_in_tracker if palm_in_tracker is None else palm_in_tracker
    key = np.asarray(pose, dtype=np.float64).tobytes() + np.asarray(palm, dtype=np.float64).tobytes()
    return _latest(model._placed, key, lambda: invert(pose_matrix(pose[:3], pose[3:])) @ palm)


def contacts(
    model: ContactModel,
    q: np.ndarray,
    forces: Mapping[str, Sequence[float]],
    pose: np.ndarray,
    palm_in_tracker: np.ndarray | None = None,
    shape: Surface | None = None,
) -> tuple[list[Contact], dict[str, str]]:
    """Contacts in the object frame and each finger's state.

    q: (16,) joint angles; forces: finger -> (3,) sensor-frame force; pose: (7,) object pose;
    shape: the object's surface in the object frame, or None. Without a shape each contact is where
    the force leaves the dome; with one, the surface point nearest to the dome centre, with the
    inward normal there (the dome's own reading then only decides which fingers touch).
    States: ``contact``, ``no_contact`` (below threshold), ``outside_valid_region``, ``no_data``.
    The states come from plain floats, and the fingers in contact are turned into the object
    frame as one batch of arrays (a loop of small numpy calls per finger took a sixth of a 1 kHz
    sample's budget).
    """
    states: dict[str, str] = {}
    used: list[tuple[int, float, float, list[float]]] = []  # (finger index, |f|, angle, f) of the contacts
    for i, finger in enumerate(FINGERS):
        value = forces.get(finger)
        if value is None:
            states[finger] = "no_data"
            continue
        x, y, z = (float(c) for c in value)
        size = math.sqrt(x * x + y * y + z * z)
        if size <= model.threshold:
            states[finger] = "no_contact"
            continue
        angle = math.acos(max(-1.0, min(1.0, z / size)))  # from the sensor's +z
        if angle > model.max_angle:
            states[finger] = "outside_valid_region"
        else:
            states[finger] = "contact"
            used.append((i, size, angle, [x, y, z]))
    if not used:
        return [], states
    index = [i for i, _, _, _ in used]
    frames = model.sensor_frames(q, object_from_palm(model, pose, palm_in_tracker))[index]  # (k, 4, 4)
    vectors = np.array([(f, [c / size for c in f]) for _, size, _, f in used])  # (k, 2, 3): f, f / |f|
    turned = vectors @ frames[:, :3, :3].transpose(0, 2, 1)  # (k, 2, 3), both in the object frame
    if shape is not None:
        nearest = [shape.nearest(centre) for centre in frames[:, :3, 3]]
        return [
            Contact(FINGERS[i], nearest[k][0], turned[k, 0], angle, -nearest[k][1])
            for k, (i, _, angle, _) in enumerate(used)
        ], states
    points = frames[:, :3, 3] + model.dome_radius * turned[:, 1]
    found = [Contact(FINGERS[i], points[k], turned[k, 0], angle) for k, (i, _, angle, _) in enumerate(used)]
    return found, states


def refusals(model: ContactModel, forces: Mapping[str, Sequence[float]], states: Mapping[str, str]) -> dict[str, str]:
    """Why each finger classed ``outside_valid_region`` was refused, in one sentence.

    A force within ``max_angle`` of -z is a press read with the wrong sign (a dome pushes, it
    cannot pull): the sentence names the tactile ``sign`` setting to check.
    """
    out: dict[str, str] = {}
    limit = math.degrees(model.max_angle)
    for finger, state in states.items():
        value = forces.get(finger)
        if state != "outside_valid_region" or value is None:
            continue
        x, y, z = (float(c) for c in value)
        size = math.sqrt(x * x + y * y + z * z)
        angle = math.degrees(math.acos(max(-1.0, min(1.0, z / size)))) if size > 0 else 0.0
        if angle >= 180.0 - limit:
            out[finger] = (
                f"{angle:.0f} deg from the sensor's +z: the force points into the dome, a press read with"
                f" the wrong sign; check the tactile sign (sign.{finger} in config/tactile.yaml; the DAQ"
                " reports compression as Fz < 0, so the default is -1)"
            )
        else:
            out[finger] = (
                f"{angle:.0f} deg from the sensor's +z, over max_angle_deg {limit:.0f}: the dome reading is not trusted"
            )
    return out
