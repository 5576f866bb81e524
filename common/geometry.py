"""Rigid transforms and rotations shared by the quality core, the world simulator and the drivers.

4x4 homogeneous transforms (metres), quaternions [w, x, y, z], URDF roll-pitch-yaw.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np


def rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw to a 3x3 rotation, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def transform(xyz: Sequence[float] = (0, 0, 0), rpy: Sequence[float] = (0, 0, 0)) -> np.ndarray:
    """4x4 homogeneous transform from a URDF origin."""
    t = np.eye(4)
    t[:3, :3] = rpy_matrix(rpy)
    t[:3, 3] = np.asarray(xyz, dtype=np.float64)
    return t


def pose_matrix(position: Sequence[float] | np.ndarray, orientation_wxyz: Sequence[float] | np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a position and a [w, x, y, z] quaternion (normalised here).

    The rotation matrix is written out: scipy's ``Rotation.from_quat(...).as_matrix()`` gives the
    same (a test compares them) at several times the cost, on a path that runs for each new pose
    at 1 kHz (docs/performance.md).
    ValueError for a zero or non-finite quaternion, as scipy raises.
    """
    q = np.asarray(orientation_wxyz, dtype=np.float64)
    norm = float(np.sqrt(q @ q))
    if not (np.isfinite(norm) and norm > 0.0):
        raise ValueError(f"orientation: expected a non-zero finite quaternion, got {q.tolist()}")
    w, x, y, z = (q / norm).tolist()
    out = np.eye(4)
    out[:3, :3] = (
        (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)),
        (2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)),
        (2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)),
    )
    out[:3, 3] = position
    return out


def invert(transform: np.ndarray) -> np.ndarray:
    """The inverse of a rigid 4x4 transform (rotation transposed, no general inverse)."""
    out = np.eye(4)
    rot = transform[:3, :3].T
    out[:3, :3] = rot
    out[:3, 3] = -rot @ transform[:3, 3]
    return out


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of (..., 3) arrays, written out: ``np.cross`` normalises its axes on every
    call, and the simulated world takes six of them a physics step (docs/performance.md)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


def transform_of(entry: Any, name: str) -> np.ndarray:
    """``{position: [x,y,z], orientation: [w,x,y,z]}`` -> 4x4."""
    if not isinstance(entry, dict):
        raise ValueError(f"{name}: expected {{position: [x, y, z], orientation: [w, x, y, z]}}")
    position = entry.get("position", [0.0, 0.0, 0.0])
    orientation = entry.get("orientation", [1.0, 0.0, 0.0, 0.0])
    try:
        p = np.asarray(position, dtype=np.float64)
        q = np.asarray(orientation, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: position and orientation must be lists of numbers") from None
    if p.shape != (3,) or q.shape != (4,) or not np.all(np.isfinite(p)) or not np.all(np.isfinite(q)):
        raise ValueError(f"{name}: position needs 3 and orientation 4 finite numbers")
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise ValueError(f"{name}.orientation: expected a unit quaternion [w, x, y, z]")
    return pose_matrix(p, q)


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """The unit quaternion [w, x, y, z] a fraction s of the way from q0 to q1 along the shorter arc.

    The same rotation as scipy's ``Slerp`` (a test compares them), which costs a large part of a
    1 kHz sample's budget (docs/performance.md); written with floats,
    as numpy's calls on 4-vectors also cost more than the arithmetic. With phi the angle between
    the 4-vectors, q = (sin((1 - s) phi) q0 + sin(s phi) q1) / sin(phi), written with
    sin(x) / x so that nearly equal rotations lose nothing.
    """
    a0, a1, a2, a3 = _unit(q0)
    b0, b1, b2, b3 = _unit(q1)
    if a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3 < 0.0:
        b0, b1, b2, b3 = -b0, -b1, -b2, -b3  # the same rotation, on the shorter arc
    d = math.sqrt((a0 - b0) ** 2 + (a1 - b1) ** 2 + (a2 - b2) ** 2 + (a3 - b3) ** 2)
    e = math.sqrt((a0 + b0) ** 2 + (a1 + b1) ** 2 + (a2 + b2) ** 2 + (a3 + b3) ** 2)
    phi = 2.0 * math.atan2(d, e)
    base = _sin_over(phi)
    wa, wb = (1.0 - s) * _sin_over((1.0 - s) * phi) / base, s * _sin_over(s * phi) / base
    return np.array(_unit((wa * a0 + wb * b0, wa * a1 + wb * b1, wa * a2 + wb * b2, wa * a3 + wb * b3)))


def _unit(q: Sequence[float] | np.ndarray) -> tuple[float, float, float, float]:
    w, x, y, z = (float(c) for c in q)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    return w / norm, x / norm, y / norm, z / norm


def _sin_over(x: float) -> float:
    """sin(x) / x, 1 at 0."""
    return math.sin(x) / x if x != 0.0 else 1.0
