"""Friction pyramids and primitive wrenches (paper eqs. 4-8) with a pinned pyramid rotation.

Conventions: r = position - reference, wrench = [f; rho * (r x f)] (the paper's v = -r flips the
torque sign, an isometry of wrench space that leaves every Q unchanged). The pyramid basis is
e1 along the contact axis; e2 = normalize(t - (t.e1) e1) for a given tangent t, otherwise
e2 = normalize(e1 x a) with a = x-axis unless |e1_x| >= 0.9 (then the y-axis); e3 = e1 x e2;
edge j (j = 0..m-1) is cos(theta) e1 + sin(theta) (cos(2 pi j/m) e2 + sin(2 pi j/m) e3),
theta = atan(mu), so every primitive force has unit length.

The ``*_of`` kernels are compiled, so the quality core (``lrw.py``) builds a grasp without leaving
compiled code; the plain functions are their array-in, array-out front ends.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .jit import kernel, leaf

Array = NDArray[np.float64]


@leaf
def _cross(a: Array, b: Array, out: Array) -> None:
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@leaf
def _normalise(x: Array) -> None:
    x /= np.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])


@kernel
def frames_of(axes: Array, tangents: Array) -> Array:
    """(n, 3, 3) bases [e1, e2, e3] from (n, 3) axes and (n, 3) tangents (NaN row: default rule)."""
    n = axes.shape[0]
    frames = np.zeros((n, 3, 3))
    helper = np.zeros(3)
    for i in range(n):
        e1, e2 = frames[i, 0], frames[i, 1]
        e1[:] = axes[i]
        _normalise(e1)
        t = tangents[i]
        if np.isfinite(t[0]) and np.isfinite(t[1]) and np.isfinite(t[2]):
            e2[:] = t - (t[0] * e1[0] + t[1] * e1[1] + t[2] * e1[2]) * e1
        else:
            helper[:] = 0.0
            helper[1 if abs(e1[0]) >= 0.9 else 0] = 1.0
            _cross(e1, helper, e2)
        _normalise(e2)
        _cross(e1, e2, frames[i, 2])
    return frames


@kernel
def forces_of(frames: Array, mu: float, m: int) -> Array:
    """(n, m, 3) unit primitive forces (eq. 6) from (n, 3, 3) frames."""
    n = frames.shape[0]
    theta = np.arctan(mu)
    forces = np.zeros((n, m, 3))
    for j in range(m):
        angle = 2.0 * np.pi * j / m
        c1, c2, c3 = np.cos(theta), np.sin(theta) * np.cos(angle), np.sin(theta) * np.sin(angle)
        for i in range(n):
            for d in range(3):
                forces[i, j, d] = c1 * frames[i, 0, d] + c2 * frames[i, 1, d] + c3 * frames[i, 2, d]
    return forces


@kernel
def maps_of(positions: Array, reference: Array, rho: float) -> Array:
    """(n, 6, 3) linear maps f -> [f; rho r x f], r = position - reference."""
    n = positions.shape[0]
    maps = np.zeros((n, 6, 3))
    for i in range(n):
        rx = rho * (positions[i, 0] - reference[0])
        ry = rho * (positions[i, 1] - reference[1])
        rz = rho * (positions[i, 2] - reference[2])
        for d in range(3):
            maps[i, d, d] = 1.0
        # rho r x f = [[0, -rz, ry], [rz, 0, -rx], [-ry, rx, 0]] f
        maps[i, 3, 1], maps[i, 3, 2] = -rz, ry
        maps[i, 4, 0], maps[i, 4, 2] = rz, -rx
        maps[i, 5, 0], maps[i, 5, 1] = -ry, rx
    return maps


@kernel
def wrenches_of(maps: Array, forces: Array) -> Array:
    """(n, m, 6) primitive wrenches (eqs. 7-8) from maps (n, 6, 3) and forces (n, m, 3)."""
    n, m = forces.shape[0], forces.shape[1]
    out = np.zeros((n, m, 6))
    for i in range(n):
        for j in range(m):
            f0, f1, f2 = forces[i, j, 0], forces[i, j, 1], forces[i, j, 2]
            for d in range(6):
                out[i, j, d] = maps[i, d, 0] * f0 + maps[i, d, 1] * f1 + maps[i, d, 2] * f2
    return out


def as_rows(x: Array | None, n: int) -> Array:
    """``x`` as a contiguous float (n, 3) array (n = -1: as many rows as it has); None gives n rows
    of NaN (for tangents: "use the default rule")."""
    if x is None:
        return np.full((n, 3), np.nan)
    return np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(n, 3))


def pyramid_frames(axes: Array, tangents: Array | None = None) -> Array:
    """Orthonormal pyramid bases.

    Parameters
    ----------
    axes : (n, 3) contact axes (need not be unit length, must be non-zero).
    tangents : (n, 3) or None; a row of NaN means "use the default rule" for that contact.

    Returns
    -------
    (n, 3, 3) array, ``frames[i] = [e1, e2, e3]`` as rows.
    """
    a = as_rows(axes, -1)
    return frames_of(a, as_rows(tangents, a.shape[0]))


def pyramid_forces(frames: Array, mu: float, m: int) -> Array:
    """Unit primitive forces, shape (n, m, 3), from (n, 3, 3) frames (eq. 6)."""
    return forces_of(np.ascontiguousarray(frames, dtype=np.float64), float(mu), int(m))


def wrench_maps(positions: Array, reference: Array, rho: float) -> Array:
    """Linear maps f -> [f; rho r x f], shape (n, 6, 3), r = position - reference."""
    p = as_rows(positions, -1)
    return maps_of(p, np.ascontiguousarray(np.asarray(reference, dtype=np.float64).reshape(3)), float(rho))


def primitive_wrenches(maps: Array, forces: Array) -> Array:
    """Primitive wrenches, shape (n, m, 6), from maps (n, 6, 3) and forces (n, m, 3) (eqs. 7-8)."""
    f = np.ascontiguousarray(forces, dtype=np.float64)
    return wrenches_of(np.ascontiguousarray(maps, dtype=np.float64), f)
