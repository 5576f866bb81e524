"""Extra grasp measures computed on request: sigma_min(G), isotropy index and GWS volumes.

Formulas (r_i = p_i - reference, [r]x the cross-product matrix):
- grasp matrix G = [G_1 ... G_n] (6 x 3n), G_i = [[I_3], [rho [r_i]x]], which maps the stacked
  contact forces to the object wrench [f; rho * tau] (point contacts with friction);
- sigma_min = smallest singular value sigma_6 of G (0 when rank G < 6), distance of the grasp
  from a singular configuration (Li and Sastry);
- isotropy = sigma_min(G) / sigma_max(G) in [0, 1] (grasp isotropy index; 1 when every wrench
  direction is equally easy to produce);
- volume = 6-D volume of the Minkowski-sum GWS, volume_sum = that of the union GWS, in the same
  units as Q^6. The Minkowski volume needs the hull of the (m+1)^n enumerated points, so it costs as
  much as the paper's method (fine for 3-4 contacts, slow for 5); a flat GWS has volume 0.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .reference_enumeration import minkowski_points
from .tolerances import RANK_REL
from .wrenches import Array, wrench_maps


def grasp_matrix(positions: Array, reference: Array, rho: float) -> Array:
    """G, shape (6, 3n), for (n, 3) contact positions."""
    maps = wrench_maps(np.asarray(positions, dtype=float), np.asarray(reference, dtype=float), rho)
    return np.concatenate(list(maps), axis=1)


def singular_values(positions: Array, reference: Array, rho: float) -> Array:
    """The six singular values of G in decreasing order (zeros padded for fewer than 2 contacts)."""
    sv = np.linalg.svd(grasp_matrix(positions, reference, rho), compute_uv=False)
    return np.concatenate([sv, np.zeros(6 - sv.size)])


def sigma_min(positions: Array, reference: Array, rho: float) -> float:
    """Smallest singular value of the grasp matrix (0 below rank 6)."""
    sv = singular_values(positions, reference, rho)
    return float(sv[5]) if sv[5] > RANK_REL * sv[0] else 0.0


def isotropy(positions: Array, reference: Array, rho: float) -> float:
    """sigma_min(G) / sigma_max(G)."""
    sv = singular_values(positions, reference, rho)
    return float(sv[5] / sv[0]) if sv[0] > 0.0 and sv[5] > RANK_REL * sv[0] else 0.0


def hull_volume(points: Array) -> float:
    """6-D volume of conv(points ∪ {0}); 0 for a flat set. points: (N, 6)."""
    pts = np.vstack([np.zeros((1, 6)), np.asarray(points, dtype=float)])
    scale = float(np.abs(pts).max())
    if pts.shape[0] < 7 or scale == 0.0:
        return 0.0
    sv = np.linalg.svd(pts / scale, compute_uv=False)
    if sv[-1] <= RANK_REL * sv[0]:
        return 0.0
    try:
        return float(ConvexHull(pts / scale).volume) * scale**6
    except QhullError:
        return 0.0


def gws_volumes(wrenches: Array) -> tuple[float, float]:
    """(Minkowski-sum volume, union volume) for scaled primitive wrenches (n, m, 6)."""
    return hull_volume(minkowski_points(wrenches)), hull_volume(wrenches.reshape(-1, 6))
