"""Exact Q_LRW (Minkowski-sum GWS, each force <= 1) and Q'_LRW (union GWS, sum of forces <= 1).

Both rest on the support function h(u) = sum_i s_i max(0, max_j u.w_ij) of P = s_1 C_1 + ... +
s_n C_n (C_i = conv(0, w_i1..w_im)): h(u) >= Q for every unit u, with equality at the normal of
the nearest facet. Two exact methods find that minimum:

* the expanding inner hull (``inner_hull.py``, the default): conv of support points inside P, grown at
  its nearest facet until that facet is one of P's; the union GWS is the same with one summand
  holding every scaled primitive;
* the facet-candidate search (``facet_search.py``, where a check of the hull fails, or with
  ``method="search"``): every facet of P is a sum of faces of the C_i whose directions span 5
  dimensions, so its normal is orthogonal to five face directions; the search generates those
  normals, keeps the ones whose faces support their pyramids there, and takes the least h. The
  face structure does not depend on the magnitudes, so one candidate set serves both cases. For
  Q'_LRW the same one dimension up: a facet (u, t) of the union hull is orthogonal to the lifted
  vertices (s_i w_ij, -1) of faces of the base polygons.

Force closure (origin strictly inside) is the same set-wise condition for both models: a rank test,
then min h > ``FORCE_CLOSURE_REL`` * scale (see ``tolerances.py`` and docs/quality.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.errors import QualityError

from . import facet_search, inner_hull
from .jit import kernel
from .pyramid_faces import assignments, minkowski_faces, union_faces
from .tolerances import CANDIDATE_REL, FORCE_CLOSURE_REL, RANK_REL, VALID_REL
from .wrenches import Array, as_rows, forces_of, frames_of, maps_of, wrenches_of

#: the fallback search grows as (2m)^(n-2): beyond this many contacts it is not attempted
SEARCH_MAX_CONTACTS = 6
#: the Minkowski value comes from the search first where (2m)^(n-2) is at most this (up to 3
#: contacts with m <= 8), where it is faster than the hull and steadier; the hull is faster from
#: 4 contacts or m = 12 on, and for the union at every size (docs/performance.md)
SEARCH_FIRST_PREFIXES = 16
#: the values asked of ``_core``, as bits: Q_LRW (Minkowski sum), Q'_LRW (union)
WANT_Q, WANT_Q_SUM = 1, 2
#: how a case's values were found, as bits of ``_core``'s ``fallbacks``: the hull was retried at
#: ``inner_hull.RETRY_EPS_REL``; the Minkowski value, the union value came from the search after the
#: hull failed (the search that gives small grasps' Minkowski values first is no fallback)
RETRIED, SEARCHED_Q, SEARCHED_Q_SUM = 1, 2, 4
VALUES = ("q_lrw", "q_lrw_sum")


@dataclass(frozen=True)
class CaseQuality:
    """Both quality values of one magnitude case."""

    q_lrw: float  # Minkowski-sum GWS (each finger force <= 1)
    q_lrw_sum: float  # union GWS (sum of finger forces <= 1)
    force_closure: bool  # origin strictly inside the GWS (same for both models)

    def as_dict(self) -> dict[str, float | bool]:
        return {
            "q_lrw": self.q_lrw,
            "q_lrw_sum": self.q_lrw_sum,
            "force_closure": self.force_closure,
            "force_closure_sum": self.force_closure,
        }


@dataclass(frozen=True)
class GraspQuality:
    """Result of :func:`grasp_quality`: case A (unit primitives) and case B (measured magnitudes)."""

    unit: CaseQuality
    measured: CaseQuality | None


# ---------------------------------------------------------------------------- compiled core


@kernel
def _run_search(faces, mode, extra, points, weights, best):
    """Every face assignment of the packed ``faces`` (pyramid_faces.py) through ``facet_search.search``;
    returns the (C, 6) minimisers it gives."""
    dirs, funcs, counts, face_points = faces
    lev_c, lev_d, lev_n = assignments(dirs.shape[0], dirs.shape[4] - 1)
    return facet_search.search(
        dirs, funcs, counts, face_points, lev_c, lev_d, lev_n, extra, mode, points, weights,
        VALID_REL, CANDIDATE_REL, facet_search.SLACK, best,
    )  # fmt: skip


@kernel
def _full_rank(wrenches: Array, scales: Array) -> bool:
    """True when the primitive wrenches of the contacts with scales > 0 span R^6: the smallest
    singular value of their (N, 6) matrix exceeds ``RANK_REL`` times the largest. The SVD decides
    unless ``_surely_spans`` shows the same at once (every usable grasp: the SVD took a twentieth
    of a 1 kHz sample)."""
    n, m = wrenches.shape[0], wrenches.shape[1]
    rows = 0
    for i in range(n):
        if scales[i] > 0.0:
            rows += m
    if rows < 6:
        return False
    stacked = np.zeros((rows, 6))
    r = 0
    for i in range(n):
        if scales[i] > 0.0:
            stacked[r : r + m] = wrenches[i]
            r += m
    if _surely_spans(stacked):
        return True
    sv = np.linalg.svd(stacked, full_matrices=False)[1]
    return bool(sv[0] > 0.0 and sv[-1] > RANK_REL * sv[0])


@kernel
def _surely_spans(a: Array) -> bool:
    """A sufficient test for sigma_min(a) > RANK_REL sigma_max(a), a (N, 6): the Cholesky factor L
    of G = a^T a gives lambda_min(G) >= 1 / |L^-1|_F^2, and sigma_max(a) <= |a|_F. The rounding of
    G and of the factorisation (at most (N + 12) eps |a|_F^2 on G, taken four times over) and of
    L^-1 (a relative 1e-6, above cond(a) eps wherever the test can pass) are subtracted, and the
    bound must clear twice RANK_REL. False only means "ask the SVD". Written out rather than with
    np.linalg.cholesky: the cost of the SVD was LAPACK's overhead per call, not its arithmetic."""
    rows = a.shape[0]
    frob = 0.0
    for r in range(rows):
        for t in range(6):
            frob += a[r, t] * a[r, t]
    if not frob > 0.0:
        return False
    g = np.zeros((6, 6))
    for p in range(6):
        for q in range(p + 1):
            c = 0.0
            for r in range(rows):
                c += a[r, p] * a[r, q]
            g[p, q] = c
    for j in range(6):  # lower Cholesky factor, in place
        d = g[j, j]
        for k in range(j):
            d -= g[j, k] * g[j, k]
        if not d > 0.0:
            return False
        g[j, j] = np.sqrt(d)
        for i in range(j + 1, 6):
            c = g[i, j]
            for k in range(j):
                c -= g[i, k] * g[j, k]
            g[i, j] = c / g[j, j]
    inv = np.zeros((6, 6))  # L^-1, lower triangular
    norm = 0.0
    for j in range(6):
        inv[j, j] = 1.0 / g[j, j]
        for i in range(j + 1, 6):
            c = 0.0
            for k in range(j, i):
                c += g[i, k] * inv[k, j]
            inv[i, j] = -c / g[i, i]
        for i in range(j, 6):
            norm += inv[i, j] * inv[i, j]
    rounding = 4.0 * (rows + 12) * 2.3e-16 * frob
    return (1.0 - 1e-6) / norm - rounding > (2.0 * RANK_REL) ** 2 * frob


@kernel
def _union_case(union, wrenches: Array, scales: Array, direction: Array) -> float:
    """Q'_LRW search for one case: the contacts with s_i > 0, lifted directions (s_i w_ij, -1);
    its minimiser in ``direction`` (6,)."""
    dirs, funcs, counts, face_points = union
    n = wrenches.shape[0]
    k = 0
    for i in range(n):
        k += scales[i] > 0.0
    shape = dirs.shape
    scaled = np.zeros((k, shape[1], shape[2], shape[3], shape[4]))
    tests = np.zeros((k, shape[1], shape[2], shape[3], shape[4]))
    kept = np.zeros((k, 3), np.int64)
    a = 0
    for i in range(n):
        s = scales[i]
        if s <= 0.0:
            continue
        scaled[a] = dirs[i]
        scaled[a, :, :, :, :6] *= s
        tests[a] = funcs[i]
        kept[a] = counts[i]
        a += 1
    points = _union_points(wrenches, scales)
    extra = np.zeros((1, 7))
    extra[0, 6] = 1.0  # t >= 0: the facet lies on the far side of the origin
    best = np.full(1, np.inf)
    faces = (scaled, tests, kept, face_points[:k])
    direction[:] = _run_search(faces, facet_search.UNION, extra, points, np.ones((1, k)), best)[0]
    return best[0]


@kernel
def _union_points(wrenches: Array, scales: Array) -> Array:
    """The union GWS as a single summand for ``inner_hull.expand``: s_i w_ij of every contact with
    s_i > 0, shape (1, k m, 6)."""
    n, m = wrenches.shape[0], wrenches.shape[1]
    k = 0
    for i in range(n):
        k += scales[i] > 0.0
    out = np.zeros((1, k * m, 6))
    a = 0
    for i in range(n):
        if scales[i] > 0.0:
            for j in range(m):
                for d in range(6):
                    out[0, a, d] = scales[i] * wrenches[i, j, d]
                a += 1
    return out


@kernel
def _hull(work, w, s, threshold, max_points, fallbacks, c, direction):
    """``inner_hull.expand_in`` in the workspace ``work``, retried once at ``inner_hull.RETRY_EPS_REL``
    when it fails (marking ``RETRIED`` in fallbacks[c]): the retry costs what the first try did,
    the search it spares up to (2m)^(n-2) times more. max_points 0: FAILED at once (the search
    alone). Returns the status, the value and the workspace (grown, for the next expansion); the
    value's minimiser in ``direction`` (6,)."""
    if max_points <= 0:
        return inner_hull.FAILED, 0.0, work
    status, value, _, work = inner_hull.expand_in(work, w, s, threshold, max_points, inner_hull.EPS_REL, direction)
    if status == inner_hull.FAILED:
        fallbacks[c] |= RETRIED
        status, value, _, work = inner_hull.expand_in(
            work, w, s, threshold, max_points, inner_hull.RETRY_EPS_REL, direction
        )
    return status, value, work


@kernel
def _core(positions, axes, tangents, mu, m, rho, reference, weights, max_points, wanted):
    """``_core_in`` in a workspace of its own: the same values, without the workspace, and the
    minimisers (C, 2, 6)."""
    directions = np.full((weights.shape[0], 2, 6), np.nan)
    q, q_sum, closed, unresolved, fallbacks, _ = _core_in(
        inner_hull.workspace(max(max_points, 0)), positions, axes, tangents, mu, m, rho, reference, weights,
        max_points, wanted, directions,
    )  # fmt: skip
    return q, q_sum, closed, unresolved, fallbacks, directions


@kernel
def _core_in(work, positions, axes, tangents, mu, m, rho, reference, weights, max_points, wanted, directions):
    """Q_LRW, Q'_LRW, force closure, "unresolved" and the fallbacks used of every case (rows of
    weights (C, n), s_i >= 0), for the values in ``wanted`` (bits ``WANT_Q``, ``WANT_Q_SUM``; a
    value not asked for is NaN).

    Force closure (origin strictly inside) is the same set-wise condition for both models: the
    primitives of the contacts in the case span R^6 and min h > ``FORCE_CLOSURE_REL`` * scale, the
    scale being the largest weight times the largest primitive wrench norm. A case that is not
    force closure gets 0 for both values. The union values, and the Minkowski values where
    (2m)^(n-2) > ``SEARCH_FIRST_PREFIXES``, come from the expanding hull (``inner_hull.py``, at most
    ``max_points`` points; 0: not used) unless one of its checks fails twice (``_hull``); the
    facet-candidate search gives the rest, for up to ``SEARCH_MAX_CONTACTS`` contacts. A case
    whose value needed the search beyond that is unresolved (its values are left 0).

    Without ``WANT_Q`` the union decides force closure (its Q' > the same threshold) and the
    Minkowski sum is not touched unless the union's hull fails. Q' >= Q / n, so the decisions
    differ only where Q is within n times the threshold (1e-9 of the scale).

    ``work`` is an ``inner_hull.workspace`` that every expansion here uses in turn; it is returned
    last (grown, for the next grasp), after the values. ``directions`` (C, 2, 6) out: for each
    case the unit vector u at which h(u) gave Q_LRW ([c, 0]) and Q'_LRW ([c, 1]): the normal of
    the facet nearest to the origin, for the first-order sigma (``sensitivity.py``); NaN where
    none was found, and of no use for a case without force closure.
    """
    frames = frames_of(axes, tangents)
    forces = forces_of(frames, mu, m)
    maps = maps_of(positions, reference, rho)
    wrenches = wrenches_of(maps, forces)
    n, ncase = wrenches.shape[0], weights.shape[0]
    largest = 0.0
    for i in range(n):
        for j in range(m):
            norm = 0.0
            for d in range(6):
                norm += wrenches[i, j, d] * wrenches[i, j, d]
            largest = max(largest, np.sqrt(norm))
    q = np.zeros(ncase)
    q_sum = np.zeros(ncase)
    closed = np.zeros(ncase, np.bool_)
    threshold = np.zeros(ncase)
    unresolved = np.zeros(ncase, np.bool_)
    fallbacks = np.zeros(ncase, np.int64)
    union = np.zeros(ncase, np.int64)  # the union's hull: 0 to be tried, 1 done, 2 failed
    searched = []  # the cases the Minkowski value is still to be searched for
    # the hull for the Minkowski sum except where the search has few prefixes, (2m)^(n-2)
    hull_first = max_points > 0 and (2.0 * m) ** (n - 2) > SEARCH_FIRST_PREFIXES
    for c in range(ncase):
        if not _full_rank(wrenches, weights[c]):
            continue
        top = 0.0
        for i in range(n):
            top = max(top, weights[c, i])
        threshold[c] = FORCE_CLOSURE_REL * top * largest
        if not wanted & WANT_Q:  # Q' only: the union decides force closure (see above)
            status, value, work = _hull(
                work, _union_points(wrenches, weights[c]), np.ones(1), threshold[c], max_points, fallbacks, c,
                directions[c, 1],
            )  # fmt: skip
            union[c] = 1 if status == inner_hull.DONE else 2
            if status == inner_hull.DONE:
                closed[c], q_sum[c] = True, value
                continue
            if status == inner_hull.OPEN:
                continue
        if hull_first:
            status, value, work = _hull(
                work, wrenches, weights[c], threshold[c], max_points, fallbacks, c, directions[c, 0]
            )
            if status == inner_hull.DONE:
                closed[c], q[c] = True, value
                continue
            if status == inner_hull.OPEN:
                continue
        if n > SEARCH_MAX_CONTACTS:
            unresolved[c] = True
        else:
            searched.append(c)
    if len(searched) > 0:
        # one candidate set serves every case: scaling a summand keeps its faces and normal fan
        cases = np.array(searched)
        best = np.full(len(searched), np.inf)
        faces = minkowski_faces(maps, forces, frames)
        found = _run_search(faces, facet_search.MINKOWSKI, np.zeros((0, 6)), wrenches, weights[cases], best)
        for a in range(len(searched)):
            c = cases[a]
            directions[c, 0] = found[a]
            if hull_first:
                fallbacks[c] |= SEARCHED_Q
            if best[a] > threshold[c]:
                closed[c], q[c] = True, best[a]
    search_sum = np.zeros(ncase, np.bool_)  # the union values still to be searched
    for c in range(ncase):
        if not closed[c] or not wanted & WANT_Q_SUM or union[c] == 1:
            continue
        status, value = inner_hull.FAILED, 0.0
        if union[c] == 0:  # the hull is the faster for the union at every size measured
            status, value, work = _hull(
                work, _union_points(wrenches, weights[c]), np.ones(1), 0.0, max_points, fallbacks, c,
                directions[c, 1],
            )  # fmt: skip
        if status == inner_hull.DONE:
            q_sum[c] = value
        elif n > SEARCH_MAX_CONTACTS:
            unresolved[c], closed[c], q[c], q_sum[c] = True, False, 0.0, 0.0
        else:
            search_sum[c] = True
    if search_sum.any():
        lifted = union_faces(maps, forces, frames, wrenches)  # the tests do not depend on the scales
        for c in range(ncase):
            if search_sum[c]:
                fallbacks[c] |= SEARCHED_Q_SUM
                q_sum[c] = _union_case(lifted, wrenches, weights[c], directions[c, 1])
    if not wanted & WANT_Q:
        q[:] = np.nan
    if not wanted & WANT_Q_SUM:
        q_sum[:] = np.nan
    return q, q_sum, closed, unresolved, fallbacks, work


# ---------------------------------------------------------------------------- entry point


def wanted_bits(values: tuple[str, ...] | list[str]) -> int:
    """The ``_core`` bits for a non-empty selection of ``VALUES``; ValueError otherwise."""
    if isinstance(values, str) or not values or any(v not in VALUES for v in values):
        raise ValueError(f"values: expected a non-empty selection of {', '.join(VALUES)}, got {values!r}")
    return (WANT_Q if "q_lrw" in values else 0) | (WANT_Q_SUM if "q_lrw_sum" in values else 0)


def grasp_quality(
    positions: Array,
    axes: Array,
    mu: float,
    m: int,
    rho: float = 1.0,
    reference: Array | None = None,
    magnitudes: Array | None = None,
    tangents: Array | None = None,
    method: str = "hull",
    values: tuple[str, ...] = VALUES,
) -> GraspQuality:
    """Q_LRW and Q'_LRW for case A (unit primitives) and, if ``magnitudes`` is given, case B.

    Parameters
    ----------
    positions : (n, 3) contact points (m).
    axes : (n, 3) pyramid axes e1 (the measured force, or the inward normal), non-zero.
    mu : friction coefficient >= 0.
    m : pyramid edges >= 3.
    rho : torque scale (1/m).
    reference : (3,) torque reference point, default the origin.
    magnitudes : (n,) |f_i| >= 0 for case B (0 drops the contact from case B), None: no case B.
    tangents : (n, 3) or None; e2 before orthogonalisation, NaN rows use the default rule.
    method : "hull" (the expanding hull, with the search where its checks fail) or "search" (the
        facet-candidate search only; an independent exact method, for cross-checks).
    values : which of "q_lrw", "q_lrw_sum" to compute (default both); one not asked for is NaN.
        ("q_lrw_sum",) alone decides force closure on the union and never builds the Minkowski
        sum unless the union's hull fails (then it does as the full call, ``_core``).

    Returns
    -------
    GraspQuality; a case that is not force closure has both values 0.

    Raises
    ------
    QualityError when a value needs the search (the hull's checks failed, or ``method="search"``)
    for more than ``SEARCH_MAX_CONTACTS`` contacts.
    """
    if method not in ("hull", "search"):
        raise ValueError(f"method: expected 'hull' or 'search', got {method!r}")
    wanted = wanted_bits(values)
    points = as_rows(positions, -1)
    n = points.shape[0]
    ref = np.zeros(3) if reference is None else np.asarray(reference, dtype=np.float64).reshape(3)
    weights = np.ones((1 if magnitudes is None else 2, n))  # case A, and case B
    if magnitudes is not None:
        weights[1] = np.asarray(magnitudes, dtype=np.float64).reshape(n)
    q, q_sum, closed, unresolved, _, _ = _core(
        points, as_rows(axes, n), as_rows(tangents, n), float(mu), int(m), float(rho), np.ascontiguousarray(ref),
        weights, inner_hull.MAX_POINTS if method == "hull" else 0, wanted,
    )  # fmt: skip
    if unresolved.any():
        what = "the expanding hull failed for this grasp and the" if method == "hull" else "the"
        raise QualityError(f"{what} facet-candidate search takes at most {SEARCH_MAX_CONTACTS} contacts, got {n}")
    results = [
        CaseQuality(q_lrw=float(q[c]), q_lrw_sum=float(q_sum[c]), force_closure=bool(closed[c]))
        for c in range(len(weights))
    ]
    return GraspQuality(unit=results[0], measured=results[1] if magnitudes is not None else None)
