"""Brute-force enumeration of the (m+1)^n Minkowski points with Qhull, as the paper does: the reference
that the exact routes are tested against, and the points behind the GWS volumes (``measures``)."""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .tolerances import FORCE_CLOSURE_REL, RANK_REL
from .wrenches import Array


def hull_distance(points: Array) -> float:
    """Signed distance from the origin to the nearest facet of conv(points ∪ {0}), (N, 6) input.

    Positive when the origin is strictly inside; 0 or less when it is on the boundary; 0 for a flat
    point set (which Qhull refuses with QH6154). Uniformly rescaled for Qhull, never joggled.
    """
    if points.shape[0] < 6:
        return 0.0
    scale = float(np.abs(points).max())
    if scale == 0.0:
        return 0.0
    pts = points / scale
    sv = np.linalg.svd(pts, compute_uv=False)
    if sv[-1] <= RANK_REL * sv[0]:
        return 0.0
    try:
        hull = ConvexHull(np.vstack([np.zeros((1, 6)), pts]))
    except QhullError:
        return 0.0
    return float(-hull.equations[:, -1].max()) * scale


def minkowski_points(wrenches: Array) -> Array:
    """All sums of one primitive (or nothing) per finger: (n, m, 6) -> ((m+1)^n, 6) (eq. 9)."""
    n, m, _ = wrenches.shape
    options = np.concatenate([np.zeros((n, 1, 6)), wrenches], axis=1)
    idx = np.array(list(itertools.product(range(m + 1), repeat=n)))
    return sum((options[i][idx[:, i]] for i in range(n)), start=np.zeros((idx.shape[0], 6)))


def enumerated_quality(wrenches: Array) -> tuple[float, float]:
    """(Q_LRW, Q'_LRW) by enumeration; 0 when the origin is not strictly inside."""
    flat = wrenches.reshape(-1, 6)
    flat = flat[np.linalg.norm(flat, axis=1) > 0.0]
    if flat.shape[0] == 0:
        return 0.0, 0.0
    tol = FORCE_CLOSURE_REL * float(np.linalg.norm(flat, axis=1).max())
    q_sum = hull_distance(flat)
    q = hull_distance(minkowski_points(wrenches))
    return (q if q > tol else 0.0), (q_sum if q_sum > tol else 0.0)
