"""Rigid object shapes with signed distance and outward normal, for the simulated world.

Each shape is centred at its own origin, axes aligned with its frame; ``size`` is the full size
(box: [x, y, z]; cylinder: radius, height along z; sphere: radius).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SHAPES = ("box", "cylinder", "sphere")


@dataclass(frozen=True)
class Shape:
    kind: str
    size: tuple[float, ...]

    def __post_init__(self) -> None:
        expected = {"box": 3, "cylinder": 2, "sphere": 1}
        if self.kind not in expected:
            raise ValueError(f"shape: {self.kind!r} is not one of {', '.join(SHAPES)}")
        if len(self.size) != expected[self.kind] or not all(s > 0 for s in self.size):
            raise ValueError(f"size: a {self.kind} needs {expected[self.kind]} positive numbers")

    def signed_distance(self, point: np.ndarray) -> tuple[float, np.ndarray]:
        """Distance from ``point`` (3,) to the surface (negative inside) and the outward normal there."""
        if self.kind == "sphere":
            norm = float(np.linalg.norm(point))
            normal = point / norm if norm > 1e-12 else np.array([0.0, 0.0, 1.0])
            return norm - self.size[0], normal
        if self.kind == "box":
            return _box(point, np.asarray(self.size) / 2.0)
        radius, height = self.size
        radial = float(np.hypot(point[0], point[1]))
        d2, n2 = _box(np.array([radial, point[2]]), np.array([radius, height / 2.0]))
        axis = point[:2] / radial if radial > 1e-12 else np.array([1.0, 0.0])
        return d2, np.array([n2[0] * axis[0], n2[0] * axis[1], n2[1]])


def _box(point: np.ndarray, half: np.ndarray) -> tuple[float, np.ndarray]:
    """Signed distance and normal of an axis-aligned box of half extents ``half`` (any dimension)."""
    q = np.abs(point) - half
    sign = np.where(point < 0, -1.0, 1.0)
    outside = np.maximum(q, 0.0)
    out_norm = float(np.linalg.norm(outside))
    if out_norm > 0:
        return out_norm, sign * outside / out_norm
    axis = int(np.argmax(q))
    normal = np.zeros_like(point, dtype=np.float64)
    normal[axis] = sign[axis]
    return float(q[axis]), normal
