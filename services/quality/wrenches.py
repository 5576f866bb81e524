"""Friction pyramids and primitive wrenches (paper eqs. 4-8) with a pinned pyramid rotation.

Conventions: r = position - reference, wrench = [f; rho * (r x f)] (the paper's v = -r flips the
torque sign, an isometry of wrench space that leaves every Q unchanged). The pyramid basis is
e1 along the contact axis; e2 = normalize(t - (t.e1) e1) for a given tangent t, otherwise
e2 = normalize(e1 x a) with a = x-axis unless |e1_x| >= 0.9 (then the y-axis); e3 = e1 x e2;
edge j (j = 0..m-1) is cos(theta) e1 + sin(theta) (cos(2 pi j/m) e2 + sin(2 pi j/m) e3),
theta = atan(mu), so every primitive force has unit length.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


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
    axes = np.asarray(axes, dtype=float)
    e1 = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    helper = np.zeros_like(e1)
    use_y = np.abs(e1[:, 0]) >= 0.9
    helper[~use_y, 0] = 1.0
    helper[use_y, 1] = 1.0
    e2 = np.cross(e1, helper)
    if tangents is not None:
        t = np.asarray(tangents, dtype=float)
        given = np.all(np.isfinite(t), axis=1)
        proj = t - np.sum(t * e1, axis=1, keepdims=True) * e1
        e2 = np.where(given[:, None], proj, e2)
    e2 = e2 / np.linalg.norm(e2, axis=1, keepdims=True)
    e3 = np.cross(e1, e2)
    return np.stack([e1, e2, e3], axis=1)


def pyramid_forces(frames: Array, mu: float, m: int) -> Array:
    """Unit primitive forces, shape (n, m, 3), from (n, 3, 3) frames (eq. 6)."""
    theta = np.arctan(mu)
    angles = 2.0 * np.pi * np.arange(m) / m
    coef = np.stack(
        [
            np.full(m, np.cos(theta)),
            np.sin(theta) * np.cos(angles),
            np.sin(theta) * np.sin(angles),
        ],
        axis=1,
    )  # (m, 3)
    return np.einsum("jk,ikd->ijd", coef, frames)


def wrench_maps(positions: Array, reference: Array, rho: float) -> Array:
    """Linear maps f -> [f; rho r x f], shape (n, 6, 3), r = position - reference."""
    r = np.asarray(positions, dtype=float) - np.asarray(reference, dtype=float)
    n = r.shape[0]
    maps = np.zeros((n, 6, 3))
    maps[:, :3, :] = np.eye(3)
    # column k is rho * (r x e_k)
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    maps[:, 3:, :] = rho * np.cross(r[:, None, :], eye).transpose(0, 2, 1)
    return maps


def primitive_wrenches(maps: Array, forces: Array) -> Array:
    """Primitive wrenches, shape (n, m, 6), from maps (n, 6, 3) and forces (n, m, 3) (eqs. 7-8)."""
    return np.einsum("idk,ijk->ijd", maps, forces)
