"""Q of a GWS by an expanding inner hull (route 1 of ../shared/algorithms.md), without enumeration.

The GWS P is known only through its support function h(u) = sum_i s_i max(0, max_j u.w_ij) and
the points that attain it (``_support``; the union GWS is the same with one summand that holds
every scaled primitive). We keep a set S of points of P and the convex hull of S, updated point
by point (beneath-beyond: the facets that see the new point are replaced by the cone from it over
their horizon ridges). conv(S) lies inside P, so its facet nearest to the origin, at distance d,
gives d <= Q, and h at that facet's normal n gives Q <= h(n). When h(n) - d is within rounding,
that facet is one of P's and Q = h(n); otherwise the support point for n lies beyond the facet
and is added. While the origin lies outside conv(S) the nearest facet has d < 0 and the same step
pushes the hull towards it; an h(n) at or below the force-closure threshold shows that the origin
is not strictly inside P.

A new facet's plane is the seen facet's plane turned about the horizon ridge until it meets the
point: with a the point's height above the seen facet (> 0) and b its height above the hidden
neighbour (<= 0 up to ``EPS_REL``), a (n_g, d_g) - b (n_f, d_f) contains the ridge and the point
and faces outwards. Each new facet is checked against its six vertices (``FIT_REL``), the horizon
must close (each new 4-face shared by exactly two new facets), and points, facets and repairs are
capped. When a check fails the result is FAILED; the caller retries once with a coarser
visibility tolerance (``RETRY_EPS_REL``) and only then uses the facet-candidate search
(``facet_search.py``), which is exact in every case but grows as (2m)^(n-2).

Near the answer many points of S lie on one facet of P (a facet of a Minkowski sum is a sum of
faces, with many vertices), so they are coplanar to rounding. Heights within ``EPS_REL`` count as
"on the plane", and the facets triangulating such a flat patch can end up tilted by a few 1e-12
against each other: an earlier point of S then lies slightly above a later facet (conv(S) is not
quite convex). The support point at that facet's normal is then that earlier point. It is not new,
but it does see the facet, so it is inserted again (a repair): the facets that see it are replaced
by the cone from it, as for a new point. The bounds hold throughout: the region bounded by the
facets lies inside conv(S), so the least facet offset d is still <= Q, and every value returned is
h at a unit vector.
"""

from __future__ import annotations

import numpy as np

from . import facet_search
from .jit import kernel, leaf

DONE, OPEN, FAILED = 0, 1, 2  # Q found; the origin is not strictly inside; a check failed
#: heights above a facet within EPS_REL * scale count as on it (scale: the largest support point
#: norm, sum_i s_i max_j |w_ij|); a few dozen roundings of the terms of a height
EPS_REL = 1e-14
#: the expansion stops when h(n) - d <= max(STOP_REL * h(n), EPS_REL * scale)
STOP_REL = 1e-13
#: every vertex of a new facet lies within FIT_REL * scale of the facet's plane, or FAILED
FIT_REL = 1e-10
#: each vertex of the initial simplex lies this far (times scale) off the span of the earlier ones
SIMPLEX_REL = 1e-7
#: the visibility tolerance of the one retry after a FAILED expansion (near-coplanar points that
#: EPS_REL tells apart can make a horizon that does not close; seen about once in 60,000 cases)
RETRY_EPS_REL = 1e-12
#: caps on the points and the facets of the inner hull (5 contacts, m = 8 use about 70 and 4,000)
MAX_POINTS = 1000
MAX_FACETS = 1 << 18
#: cap on the re-insertions of known points (repairs, see the module docstring) in one expansion
MAX_REPAIRS = 100
#: point indices (< MAX_POINTS + 7) are packed four to an int64 key in ``_link``
_KEY_BITS = 15


@leaf
def _support(u: np.ndarray, w: np.ndarray, s: np.ndarray, out: np.ndarray) -> float:
    """h(u), and out = a support point: sum_i s_i times contact i's best primitive (if > 0)."""
    n, m = w.shape[0], w.shape[1]
    for t in range(6):
        out[t] = 0.0
    h = 0.0
    for i in range(n):
        if s[i] <= 0.0:
            continue
        top, pick = 0.0, -1
        for j in range(m):
            c = 0.0
            for t in range(6):
                c += u[t] * w[i, j, t]
            if c > top:
                top, pick = c, j
        if pick >= 0:
            h += s[i] * top
            for t in range(6):
                out[t] += s[i] * w[i, pick, t]
    return h


@leaf
def _height(pl: np.ndarray, f: int, x: np.ndarray) -> float:
    """Signed distance of x above the plane of facet f."""
    c = -pl[f, 6]
    for t in range(6):
        c += pl[f, t] * x[t]
    return c


@leaf
def _fits(pl: np.ndarray, f: int, fv: np.ndarray, pts: np.ndarray, tol: float) -> bool:
    """Whether the six vertices of facet f lie within tol of its plane."""
    for k in range(6):  # noqa: SIM110 (no generators in compiled code)
        if abs(_height(pl, f, pts[fv[f, k]])) > tol:
            return False
    return True


@leaf
def _orthogonalise(basis: np.ndarray, k: int, v: np.ndarray) -> float:
    """basis[k] = v minus its projection on the orthonormal basis[:k] (twice), normalised; returns
    the norm of that residual."""
    for t in range(6):
        basis[k, t] = v[t]
    for _ in range(2):
        for r in range(k):
            c = 0.0
            for t in range(6):
                c += basis[r, t] * basis[k, t]
            for t in range(6):
                basis[k, t] -= c * basis[r, t]
    norm = 0.0
    for t in range(6):
        norm += basis[k, t] * basis[k, t]
    norm = np.sqrt(norm)
    if norm > 0.0:
        for t in range(6):
            basis[k, t] /= norm
    return norm


@kernel
def _pool(w: np.ndarray, s: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, float]:
    """Points of P to start from, (up to 12 + n m, 6): the support points on the 12 signed axes,
    then every primitive times its weight (the other summands hold the origin); and the least h
    seen, with its axis in ``direction``.

    With one summand (the union) an axis's support point is one of the primitives (times s_0), so
    each point is kept only where it first appears: an axis's point when an earlier axis had the
    same, a primitive when an axis holds it. ``_simplex`` picks the first of equal candidates, so
    it picks the same points from fewer."""
    n, m = w.shape[0], w.shape[1]
    pool = np.empty((12 + n * m, 6))
    u = np.zeros(6)
    least = np.inf
    single = n == 1 and s[0] > 0.0
    held = np.zeros(m, np.bool_)  # with one summand: the primitives an axis's point holds
    rows = 0
    for q in range(12):
        u[:] = 0.0
        u[q // 2] = 1.0 if q % 2 == 0 else -1.0
        h = _support(u, w, s, pool[rows])
        if h < least:
            least = h
            direction[:] = u
        if single:  # the primitive _support took: u.w_0j is exactly +-w_0j[q // 2]
            top, pick = 0.0, -1
            for j in range(m):
                c = w[0, j, q // 2] if q % 2 == 0 else -w[0, j, q // 2]
                if c > top:
                    top, pick = c, j
            if pick >= 0:
                if held[pick]:
                    continue
                held[pick] = True
        rows += 1
    for i in range(n):
        for j in range(m):
            if single and held[j]:
                continue
            for t in range(6):
                pool[rows, t] = max(s[i], 0.0) * w[i, j, t]
            rows += 1
    return pool[:rows], least


@kernel
def _simplex(pool: np.ndarray, pts: np.ndarray, scale: float) -> bool:
    """pts[:7] = seven pool points spanning R^6 affinely, greedily: the longest, then each time the
    one farthest from the affine span of those taken. False when the pool is (nearly) flat.

    A candidate's distance is the norm ``_orthogonalise`` would give it, in the same operations and
    order, so the picks are its own; but its first pass over the basis only grows by one row a
    round, so that pass is kept per pool point (``part``) rather than redone, and the candidates
    are neither stored nor normalised (only the pick is)."""
    npool = pool.shape[0]
    basis = np.zeros((6, 6))
    part = np.empty((npool, 6))  # each point minus pts[0], after the first pass over basis[:k - 1]
    x = np.empty(6)
    far, pick = -1.0, 0
    for q in range(npool):
        c = 0.0
        for t in range(6):
            c += pool[q, t] * pool[q, t]
        if c > far:
            far, pick = c, q
    pts[0] = pool[pick]
    for q in range(npool):
        for t in range(6):
            part[q, t] = pool[q, t] - pts[0, t]
    for k in range(1, 7):
        far, pick = -1.0, 0
        last = k - 2  # the basis row new to this round's first pass (none in the first round)
        for q in range(npool):
            if last >= 0:
                c = 0.0
                for t in range(6):
                    c += basis[last, t] * part[q, t]
                for t in range(6):
                    part[q, t] -= c * basis[last, t]
            for t in range(6):
                x[t] = part[q, t]
            for r in range(k - 1):  # the second pass
                c = 0.0
                for t in range(6):
                    c += basis[r, t] * x[t]
                for t in range(6):
                    x[t] -= c * basis[r, t]
            norm = 0.0
            for t in range(6):
                norm += x[t] * x[t]
            res = np.sqrt(norm)
            if res > far:
                far, pick = res, q
        if not far > SIMPLEX_REL * scale:
            return False
        for t in range(6):
            x[t] = pool[pick, t] - pts[0, t]
        _orthogonalise(basis, k - 1, x)
        pts[k] = pool[pick]
    return True


@leaf
def _simplex_plane(
    pts: np.ndarray, verts: np.ndarray, other: int, out: np.ndarray, basis: np.ndarray, v: np.ndarray, first: int
) -> None:
    """out = (n, d): the plane through the six points ``verts``, n pointing away from point other.
    basis (7, 6) and v (6,) are scratch (the last row of basis is the search's); basis[r] comes
    from verts[r + 1] - verts[0] orthogonalised, and rows below ``first`` are taken as they are
    (the caller's, from the same points)."""
    for k in range(first + 1, 6):
        for t in range(6):
            v[t] = pts[verts[k], t] - pts[verts[0], t]
        _orthogonalise(basis, k - 1, v)
    facet_search._complete(basis, 5)
    d = side = 0.0
    for t in range(6):
        d += basis[5, t] * pts[verts[0], t]
        side += basis[5, t] * (pts[other, t] - pts[verts[0], t])
    sign = -1.0 if side > 0.0 else 1.0
    for t in range(6):
        out[t] = sign * basis[5, t]
    out[6] = sign * d


@kernel
def _hull_arrays(cap: int):
    """Room for a hull of ``cap`` facets (uninitialised; ``_start`` sets what is read). The hull
    is a tuple of arrays by facet: vertices fv (cap, 6); neighbours fn, fn[f, k] across the ridge
    opposite fv[f, k]; planes pl (cap, 7), outward unit normal and offset d (n.x <= d inside);
    alive; the stamp and the verdict of the last visit (mark, seen); then scratch: the free slots,
    the search stack, the visible facets, the horizon ridges (facet, k) (6 cap, 2), and the height
    of the point being inserted above each facet of its visit (``_horizon`` computes it, ``_cone``
    uses it); last, each facet's offset d again, +inf for a dead facet (``_nearest`` scans these
    8 bytes a facet, not the planes). Only slots below the top are ever read, and each is set
    when it is first used, so the arrays can serve one expansion after another without being
    cleared."""
    fv = np.empty((cap, 6), np.int64)
    fn = np.empty((cap, 6), np.int64)
    pl = np.empty((cap, 7))
    alive = np.empty(cap, np.bool_)
    mark = np.empty(cap, np.int64)
    seen = np.empty(cap, np.bool_)
    free, stack, visible = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.int64)
    hor, heights, offsets = np.empty((6 * cap, 2), np.int64), np.empty(cap), np.empty(cap)
    return (fv, fn, pl, alive, mark, seen, free, stack, visible, hor, heights, offsets)


@kernel
def _start(hull, pts: np.ndarray, fit: float) -> bool:
    """Make ``hull`` (room for at least 7 facets) the hull of the simplex pts[:7], its top 7 and
    none free; returns whether its planes fit.

    Facet f holds every point but f, in order, and its plane's basis comes from its points less
    its first. For f >= 1 the first f - 1 of those are points 1..f-1 whatever f is, so going
    from f = 6 down to 1 each facet keeps the rows of the one before up to there (Gram-Schmidt
    makes a row from the rows before it alone) and orthogonalises the rest."""
    fv, fn, pl, alive, mark, offsets = hull[0], hull[1], hull[2], hull[3], hull[4], hull[11]
    for f in range(7):
        k = 0
        for v in range(7):
            if v != f:
                fv[f, k] = v
                fn[f, k] = v  # the facet opposite vertex v
                k += 1
        alive[f] = True
        mark[f] = 0
    basis = np.empty((7, 6))
    scratch = np.empty(6)
    ok = True
    for f in range(6, -1, -1):
        _simplex_plane(pts, fv[f], f, pl[f], basis, scratch, 0 if f == 6 or f == 0 else f - 1)
        offsets[f] = pl[f, 6]
        ok &= _fits(pl, f, fv, pts, fit)
    return ok


@kernel
def _new_hull(pts: np.ndarray, fit: float, cap: int):
    """The hull of the simplex pts[:7] in new arrays of ``cap`` facets (``_hull_arrays``), and
    whether its planes fit."""
    hull = _hull_arrays(cap)
    return hull, _start(hull, pts, fit)


@kernel
def workspace(max_points: int):
    """The arrays ``expand_in`` works in: room for max_points + 7 points, and a hull of 256 facets
    (it grows as needed). Reusing them from one expansion to the next (the grasps of a batch, the
    cases and GWS of one grasp) spares the allocations and, once grown, the growing."""
    return np.empty((max_points + 7, 6)), _hull_arrays(256)


@kernel
def _grown(hull, size: int):
    """The hull's arrays with room for ``size`` facets."""
    fv, fn, pl, alive, mark, seen, free, stack, visible, hor, heights, offsets = hull
    cap = fv.shape[0]
    alive, mark = _grow(alive, size), _grow(mark, size)
    alive[cap:] = False
    mark[cap:] = 0
    return (
        _grow(fv, size), _grow(fn, size), _grow(pl, size), alive, mark, _grow(seen, size),
        _grow(free, size), _grow(stack, size), _grow(visible, size), _grow(hor, 6 * size), _grow(heights, size),
        _grow(offsets, size),
    )  # fmt: skip


@kernel
def _grow(a: np.ndarray, size: int) -> np.ndarray:
    out = np.empty((size,) + a.shape[1:], a.dtype)  # noqa: RUF005 (numba builds no starred tuples)
    out[: a.shape[0]] = a
    return out


@leaf
def _nearest(offsets: np.ndarray, top: int) -> int:
    """The live facet with the least offset (nearest to the origin, or farthest beyond it), the
    first of equals; -1 when none is below +inf (dead facets are)."""
    f, d = -1, np.inf
    for g in range(top):
        if offsets[g] < d:
            f, d = g, offsets[g]
    return f


@leaf
def _horizon(hull, f: int, x: np.ndarray, stamp: int, eps: float) -> tuple[int, int]:
    """Mark the facets that see x, from f (which does) over neighbours, into ``visible``, and the
    ridges between them and the rest into ``hor``, and x's height above each facet visited into
    ``heights``; returns how many of each."""
    _fv, fn, pl, _alive, mark, seen, _free, stack, visible, hor, heights, _offsets = hull
    stack[0] = f
    mark[f] = stamp
    seen[f] = True
    heights[f] = _height(pl, f, x)
    x0, x1, x2, x3, x4, x5 = x[0], x[1], x[2], x[3], x[4], x[5]  # (kept in registers)
    sp, nv, nh = 1, 0, 0
    while sp > 0:
        sp -= 1
        g = stack[sp]
        visible[nv] = g
        nv += 1
        for k in range(6):
            nb = fn[g, k]
            if mark[nb] != stamp:
                mark[nb] = stamp
                c = -pl[nb, 6]  # _height(pl, nb, x), term by term
                c += pl[nb, 0] * x0
                c += pl[nb, 1] * x1
                c += pl[nb, 2] * x2
                c += pl[nb, 3] * x3
                c += pl[nb, 4] * x4
                c += pl[nb, 5] * x5
                heights[nb] = c
                seen[nb] = c > eps
                if seen[nb]:
                    stack[sp] = nb
                    sp += 1
                    continue
            if not seen[nb]:
                hor[nh, 0], hor[nh, 1] = g, k
                nh += 1
    return nv, nh


@kernel
def _cone(hull, counts: np.ndarray, nv: int, nh: int, new: int, pts: np.ndarray, fit: float) -> bool:
    """Replace the visible facets by the cone from point ``new`` over the horizon ridges.
    counts = (top, free slots) of the facet arrays, updated. False when a check fails. The
    heights of pts[new] are those ``_horizon`` left for the same point."""
    fv, fn, pl, alive, mark, _seen, free, _stack, visible, hor, heights, offsets = hull
    slots = np.empty(nh, np.int64)
    for e in range(nh):
        g, k = hor[e, 0], hor[e, 1]
        nb = fn[g, k]
        if counts[1] > 0:
            counts[1] -= 1
            slot = free[counts[1]]
        else:
            slot = counts[0]
            counts[0] += 1
        slots[e] = slot
        fv[slot] = fv[g]
        fv[slot, k] = new
        fn[slot, k] = nb
        back = -1
        for r in range(6):
            if fn[nb, r] == g:
                back = r
        if back < 0:
            return False
        fn[nb, back] = slot
        a, b = heights[g], heights[nb]
        norm = 0.0
        for t in range(7):
            pl[slot, t] = a * pl[nb, t] - b * pl[g, t]
        for t in range(6):
            norm += pl[slot, t] * pl[slot, t]
        norm = np.sqrt(norm)
        if not norm > 0.0:
            return False
        for t in range(7):
            pl[slot, t] /= norm
        if not _fits(pl, slot, fv, pts, fit):
            return False
        alive[slot] = True
        mark[slot] = 0
        offsets[slot] = pl[slot, 6]
    if not _link(fv, fn, hor, slots, nh):
        return False
    for e in range(nv):
        alive[visible[e]] = False
        offsets[visible[e]] = np.inf
        free[counts[1]] = visible[e]
        counts[1] += 1
    return True


@leaf
def _sort5(a: int, b: int, c: int, d: int, e: int) -> tuple[int, int, int, int, int]:
    """Five ints in increasing order (a sorting network of nine compare-exchanges)."""
    a, b = min(a, b), max(a, b)
    d, e = min(d, e), max(d, e)
    c, e = min(c, e), max(c, e)
    c, d = min(c, d), max(c, d)
    a, d = min(a, d), max(a, d)
    a, c = min(a, c), max(a, c)
    b, e = min(b, e), max(b, e)
    b, d = min(b, d), max(b, d)
    b, c = min(b, c), max(b, c)
    return a, b, c, d, e


@kernel
def _link(fv: np.ndarray, fn: np.ndarray, hor: np.ndarray, slots: np.ndarray, nh: int) -> bool:
    """Connect the new facets among themselves: the ridge of new facet e opposite its vertex j
    (other than the new point) is shared with the one new facet that holds the same four horizon
    vertices, found in a hash table. False when the horizon does not close (a 4-face not shared
    by exactly two new facets).

    A 4-face's key stands for its four vertex indices: while every new facet's five horizon
    vertices are distinct and below 64, a bit mask (those five, less one); otherwise the four in
    increasing order, packed, plus 1 (the five sorted once, each carrying its place j as
    vertex * 8 + j). Neither is ever 0, which marks an empty entry; an entry holds its key and
    6 e + j beside it (one load for both), or -1 once matched. The table is kept at most a third
    full, so probes are short."""
    size, bits = 16, 4
    while size < 8 * nh:
        size, bits = 2 * size, bits + 1
    table = np.zeros((size, 2), np.int64)
    five = np.empty(5, np.int64)
    quads = np.empty(5, np.int64)  # the keys of one new facet's five 4-faces
    places = np.empty(5, np.int64)  # and the places j of the vertices they leave out
    ridges = np.empty(nh, np.int64)  # the bit masks of the horizon vertices
    narrow = True
    for e in range(nh):
        slot, k = slots[e], hor[e, 1]
        ridge = 0
        for j in range(6):
            if j != k:
                v = fv[slot, j]
                narrow &= v < 64 and (ridge >> (v & 63)) & 1 == 0
                ridge |= 1 << (v & 63)
        ridges[e] = ridge
    pending = 0
    for e in range(nh):
        slot, k = slots[e], hor[e, 1]
        c = 0
        if narrow:
            ridge = ridges[e]
            for j in range(6):
                if j != k:
                    quads[c], places[c] = ridge ^ (1 << fv[slot, j]), j
                    c += 1
        else:
            for j in range(6):
                if j != k:
                    five[c] = fv[slot, j] * 8 + j
                    c += 1
            five[0], five[1], five[2], five[3], five[4] = _sort5(five[0], five[1], five[2], five[3], five[4])
            for drop in range(5):
                key = 0
                for r in range(5):
                    if r != drop:
                        key = (key << _KEY_BITS) + (five[r] >> 3)
                quads[drop], places[drop] = key + 1, five[drop] & 7
        for q in range(5):
            key, j = quads[q], places[q]
            h = (np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(64 - bits)  # Fibonacci hashing
            while table[h, 0] != key and table[h, 0] != 0:
                h = (h + np.uint64(1)) & np.uint64(size - 1)
            if table[h, 0] == 0:
                table[h, 0], table[h, 1] = key, 6 * e + j
                pending += 1
            elif table[h, 1] < 0:
                return False  # a third facet on the same four vertices
            else:
                eo, jo = table[h, 1] // 6, table[h, 1] % 6
                fn[slot, j] = slots[eo]
                fn[slots[eo], jo] = slot
                table[h, 1] = -1
                pending -= 1
    return pending == 0


@leaf
def _find(pts: np.ndarray, npts: int, x: np.ndarray, eps: float) -> int:
    """The index of a point of pts[:npts] within eps of x in every coordinate, or -1."""
    for p in range(npts):
        near = True
        for t in range(6):
            near &= abs(pts[p, t] - x[t]) <= eps
        if near:
            return p
    return -1


@kernel
def _scale(w: np.ndarray, s: np.ndarray) -> float:
    """sum_i s_i max_j |w_ij|: no support point is longer."""
    scale = 0.0
    for i in range(w.shape[0]):
        big = 0.0
        for j in range(w.shape[1]):
            c = 0.0
            for t in range(6):
                c += w[i, j, t] * w[i, j, t]
            big = max(big, np.sqrt(c))
        scale += max(s[i], 0.0) * big
    return scale


@kernel
def expand(
    w: np.ndarray, s: np.ndarray, threshold: float, max_points: int, eps_rel: float = EPS_REL
) -> tuple[int, float, int]:
    """``expand_in`` in a workspace of its own."""
    status, value, npts, _ = expand_in(workspace(max_points), w, s, threshold, max_points, eps_rel, np.empty(6))
    return status, value, npts


@kernel
def expand_in(work, w: np.ndarray, s: np.ndarray, threshold: float, max_points: int, eps_rel: float, direction):
    """Q of the GWS whose support function is sum_i s_i max(0, max_j u.w_ij).

    Parameters
    ----------
    work : a ``workspace``; its arrays are overwritten (each expansion starts afresh).
    w : (n, m, 6) primitive wrenches (for the union GWS: (1, N, 6), the scaled primitives).
    s : (n,) weights >= 0.
    threshold : force closure needs Q above this.
    max_points : cap on the points of the inner hull.
    eps_rel : heights within eps_rel * scale count as "on the plane" (``EPS_REL``, or
        ``RETRY_EPS_REL`` for the retry).
    direction : (6,) out: the unit vector u of the h(u) returned (NaN when there is none).

    Returns
    -------
    (status, value, points, work): DONE and value = Q (> threshold); OPEN and value = an h(u) <=
    threshold (the origin is not strictly inside); FAILED (use the search). points: those used;
    work: the workspace, with the hull's arrays as grown (pass it to the next expansion).
    """
    pts, hull = work
    direction[:] = np.nan
    if pts.shape[0] < max_points + 7:
        pts = np.empty((max_points + 7, 6))
    scale = _scale(w, s)
    if not scale > 0.0:
        return OPEN, 0.0, 0, (pts, hull)
    eps = eps_rel * scale
    fit = FIT_REL * scale
    pool, best = _pool(w, s, direction)
    if best <= threshold:
        return OPEN, best, 0, (pts, hull)
    if not _simplex(pool, pts, scale):
        return FAILED, best, 0, (pts, hull)
    if not _start(hull, pts, fit):
        return FAILED, best, 0, (pts, hull)
    npts = 7
    counts = np.array([7, 0])  # facet slots used, free slots
    stamp = 7  # of the visits in _horizon, one per step
    repairs = 0
    u = np.empty(6)
    x = np.empty(6)
    while True:
        f = _nearest(hull[11], counts[0])
        if f < 0:
            return FAILED, best, npts, (pts, hull)
        d = hull[2][f, 6]
        u[:] = hull[2][f, :6]
        h = _support(u, w, s, x)
        if h < best:
            best = h
            direction[:] = u
        if best <= threshold:
            return OPEN, best, npts, (pts, hull)
        if h - d <= max(STOP_REL * h, eps):
            return DONE, best, npts, (pts, hull)
        if not _height(hull[2], f, x) > eps:
            return FAILED, best, npts, (pts, hull)  # no progress: h and the height disagree beyond rounding
        new = _find(pts, npts, x, eps)
        if new < 0:
            if npts == max_points + 7:
                return FAILED, best, npts, (pts, hull)
            pts[npts] = x
            new = npts
            npts += 1
        else:  # a point of S above a facet: repair (module docstring)
            repairs += 1
            if repairs > MAX_REPAIRS:
                return FAILED, best, npts, (pts, hull)
        stamp += 1
        nv, nh = _horizon(hull, f, pts[new], stamp, eps)
        cap = hull[0].shape[0]
        if counts[1] + cap - counts[0] < nh:
            if counts[0] + nh > MAX_FACETS:
                return FAILED, best, npts, (pts, hull)
            hull = _grown(hull, max(2 * cap, counts[0] + nh))
        if not _cone(hull, counts, nv, nh, new, pts, fit):
            return FAILED, best, npts, (pts, hull)
