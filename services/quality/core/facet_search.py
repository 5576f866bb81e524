"""Compiled depth-first search over face combinations: the facet candidates of ``lrw.py``, pruned.

One kernel serves both GWS models. A candidate normal u is orthogonal to one face per contact
whose directions add up to D - 1 dimensions (D = 6 for the Minkowski sum, 7 for the lifted union);
it counts only when every chosen face supports its contact in direction u (the face tests, unit
functionals phi with u.phi >= -valid_rel). The search goes contact by contact, keeping an
orthonormal basis of the directions chosen so far (Gram-Schmidt), so each level costs a few dot
products instead of a determinant per candidate. The prunings are all exact:

* When D - 2 directions are chosen and the last contact adds one edge, u lies on a circle of the
  2-D complement; the tests chosen so far cut it to one arc, an empty arc drops every last edge at
  once, and each last edge is then a single perpendicular tested against the arc. When the last
  two levels are edges (or the last is a 2-face), everything is first projected into the 3-D
  complement of the others, so each plane (or normal) costs a few flops.
* Before the last two edges, the tests chosen so far must leave some direction in that 3-D
  complement: a non-empty cone there has a boundary point on one of its test planes, so the cone
  is empty when every test plane's circle is cut away by the other tests (arcs as above). For the
  union this test measured slower than none, so it runs for the Minkowski sum only.
* Two contacts' wrench spaces always share a line (pure forces along the line through both
  points), so together they span 5 dimensions only. The direction nu normal to both is orthogonal
  to their chosen faces and passes all their tests with equality, and both whole pyramids support
  it: a facet with normal nu is also a candidate with a 3-face. So where the tests of two contacts
  leave nothing but +-nu, nothing is left to search: on a circle their tests are then exactly
  opposite, and ``_clip`` empties such a half circle (rounding-level tolerance ``_TIGHT``), which
  also lets the cone test above drop the two-contact prefixes whose cone is only +-nu.
* Value bound: for any points x_i of the C_i, h(u) >= u.(sum_i w_i x_i) for every unit u (each
  support term is at least its value at one point, the others at least 0). With x_i a point of
  each chosen face, a whole arc is dropped when that linear function stays at or above every
  case's running minimum on it. For the union u = (u6, t) with t = u6.x for a chosen lifted
  vertex, so the value h'(u6) / |u6| >= t, linear in u as well.
* Minkowski, last two edges: both pyramids' normal fans in the 3-D complement (their faces'
  outward normals; an edge supports u exactly on its arc, between the normals of its two faces).
  The first edge's arc is taken from the fan instead of clipping its circle with its tests; a
  second edge can support u only if its arc meets the first edge's circle, on the side of u.
  Every facet normal lies on these exact arcs (the candidates are then checked against the arcs
  with the angular slack, and in full), so the fan only skips directions that are no facets.

Everything else is the plain definition, so the minimum equals that of the full candidate set.
"""

from __future__ import annotations

import numpy as np

from .jit import kernel, leaf

MINKOWSKI = 0
UNION = 1
#: projected tests shorter than this are not used for the arc (only by the full tests); the arc's
#: angular slack must then be at least valid_rel / _WEAK so that a clipped arc never drops a
#: candidate that the full tests would keep (a fan's arc, see the module doc, has exact ends)
_WEAK = 1e-3
#: angular slack of the arc (rad), >= VALID_REL / _WEAK with a margin
SLACK = 2e-4
_FULL, _ARC, _EMPTY = 0, 1, 2
#: a half circle cut by the exactly opposite half-plane (both ends within this of its boundary,
#: relative; rounding only) keeps nothing but its two ends, and no facet needs those (see _clip)
_TIGHT = 1e-12
#: a projected pyramid with |det(a_0, a_1, a_2)| at most this times the three edge lengths is
#: treated as flat: its normal fan is not used (see _fan_normals)
_FLAT = 1e-6


@leaf
def _orthogonalise(basis: np.ndarray, k: int, rel: float) -> bool:
    """Orthogonalise basis[k] against basis[:k] and normalise it; False when it is (numerically)
    in their span. Classical Gram-Schmidt, twice for accuracy: the k projections of a pass are
    independent, so they overlap in the pipeline. Row ``dim`` of basis holds the coefficients."""
    dim = basis.shape[1]
    norm0 = 0.0
    for t in range(dim):
        norm0 += basis[k, t] * basis[k, t]
    if norm0 == 0.0:
        return False
    for _ in range(2):
        for s in range(k):
            c = 0.0
            for t in range(dim):
                c += basis[s, t] * basis[k, t]
            basis[dim, s] = c
        for s in range(k):
            c = basis[dim, s]
            for t in range(dim):
                basis[k, t] -= c * basis[s, t]
    norm = 0.0
    for t in range(dim):
        norm += basis[k, t] * basis[k, t]
    if norm <= rel * rel * norm0:
        return False
    norm = np.sqrt(norm)
    for t in range(dim):
        basis[k, t] /= norm
    return True


@leaf
def _complete(basis: np.ndarray, k: int) -> None:
    """basis[k] = a unit vector orthogonal to basis[:k] (from the best conditioned unit axis)."""
    dim = basis.shape[1]
    best, pick = -1.0, 0
    for axis in range(dim):
        res = 1.0
        for s in range(k):
            res -= basis[s, axis] * basis[s, axis]
        if res > best:
            best, pick = res, axis
    for t in range(dim):
        basis[k, t] = 0.0
    basis[k, pick] = 1.0
    _orthogonalise(basis, k, 0.0)


@leaf
def _passes(u: np.ndarray, funcs: np.ndarray, count: int, tol: float) -> bool:
    for r in range(count):
        c = 0.0
        for t in range(u.shape[0]):
            c += funcs[r, t] * u[t]
        if c < -tol:
            return False
    return True


@leaf
def _face_passes(u: np.ndarray, funcs: np.ndarray, c: int, dm1: int, j: int, tol: float) -> bool:
    """u passes the tests of face option j of dimension dm1 + 1 of contact c (indexed in place,
    no views in the hot loop)."""
    for r in range(funcs.shape[3]):
        g = 0.0
        for t in range(u.shape[0]):
            g += funcs[c, dm1, j, r, t] * u[t]
        if g < -tol:
            return False
    return True


@leaf
def _offer(
    u: np.ndarray, mode: int, points: np.ndarray, weights: np.ndarray, best: np.ndarray, vals: np.ndarray
) -> None:
    """Lower the running minima ``best`` to the support value(s) of unit candidate u, and keep the
    unit direction that gave each new minimum in ``vals[C + 6 c : C + 6 c + 6]`` (the first C
    entries are scratch).

    Minkowski: points (n, m, 6) unit primitives, weights (C, n): sum_i w_ci max(0, max_j u.p_ij).
    Union: points (1, N, 6) scaled primitives, u = (u6, t): max(0, max_j u6.p_j) / |u6| (unusable
    when u6 = 0). The terms only grow, so the sums stop as soon as no case can improve.
    """
    n, m = points.shape[0], points.shape[1]
    if mode == UNION:
        norm = 0.0
        for t in range(6):
            norm += u[t] * u[t]
        norm = np.sqrt(norm)
        if norm <= 1e-300:
            return
        top = 0.0
        limit = best[0] * norm
        for j in range(m):
            c = 0.0
            for t in range(6):
                c += u[t] * points[0, j, t]
            top = max(top, c)
            if top >= limit:
                return
        if top / norm < best[0]:
            best[0] = top / norm
            for t in range(6):
                vals[1 + t] = u[t] / norm
        return
    ncase = weights.shape[0]
    for c in range(ncase):
        vals[c] = 0.0
    for i in range(n):
        top = 0.0
        for j in range(m):
            c = 0.0
            for t in range(6):
                c += u[t] * points[i, j, t]
            top = max(top, c)
        done = True
        for c in range(ncase):
            vals[c] += weights[c, i] * top
            done &= vals[c] >= best[c]
        if done:
            return
    for c in range(ncase):
        if vals[c] < best[c]:
            best[c] = vals[c]
            for t in range(6):
                vals[ncase + 6 * c + t] = u[t]


@kernel
def _clip(
    arc: tuple[int, float, float, float, float], a: float, b: float, slack: float
) -> tuple[int, float, float, float, float]:
    """Intersect the arc (state _FULL; _ARC from (lo0, lo1) to (hi0, hi1) counter-clockwise; or
    _EMPTY) with the half-plane {z : (a, b).z >= 0}.

    Starting from a half-plane, every arc has width <= pi, so it is the cone of its two end rays:
    both ends inside keeps it, both outside empties it, one outside moves that end to the
    half-plane's boundary. Ends within ``slack`` (angle) of the boundary count as inside.
    """
    state, lo0, lo1, hi0, hi1 = arc
    g2 = a * a + b * b
    if state == _EMPTY or g2 <= _WEAK * _WEAK:
        return arc  # a test nearly orthogonal to the plane is left to the full tests
    if state == _FULL:
        gn = np.sqrt(g2)
        return _ARC, b / gn, -a / gn, -b / gn, a / gn
    # an end is inside when (a, b).end >= -slack |(a, b)|, compared squared: most clips keep the
    # arc, and then need no square root
    tol2 = slack * slack * g2
    lo = a * lo0 + b * lo1
    hi = a * hi0 + b * hi1
    lo_in = lo >= 0.0 or lo * lo <= tol2
    hi_in = hi >= 0.0 or hi * hi <= tol2
    if lo_in and hi_in:
        tight2 = _TIGHT * _TIGHT * g2
        half = lo0 * hi0 + lo1 * hi1 < 0.0 and lo * lo <= tight2 and hi * hi <= tight2
        if half and b * lo0 - a * lo1 < 0.0:  # the exact opposite of the half-plane that made it
            return _EMPTY, lo0, lo1, hi0, hi1
        return arc
    if not lo_in and not hi_in:
        return _EMPTY, lo0, lo1, hi0, hi1
    gn = np.sqrt(g2)
    if lo_in:
        return _ARC, lo0, lo1, -b / gn, a / gn
    return _ARC, b / gn, -a / gn, hi0, hi1


@kernel
def _perpendicular(
    arc: tuple[int, float, float, float, float], y1: float, y2: float, limit: float, slack: float
) -> tuple[bool, bool, float, float]:
    """The unit perpendicular z of an edge projected to (y1, y2) in the arc's plane, and whether z
    and -z lie on the arc; neither when |y| <= ``limit`` (the edge lies in the span already
    chosen). The square root is taken only for the few that reach the arc."""
    yy = y1 * y1 + y2 * y2
    if yy <= limit * limit:
        return False, False, 0.0, 0.0
    plus, minus = _arc_sides(arc, -y2, y1, slack * slack * yy)
    if not (plus or minus):
        return False, False, 0.0, 0.0
    yn = np.sqrt(yy)
    return plus, minus, -y2 / yn, y1 / yn


@kernel
def _arc_sides(arc: tuple[int, float, float, float, float], z0: float, z1: float, tol2: float) -> tuple[bool, bool]:
    """Whether z/|z| and -z/|z| lie on the arc, within the angular slack (tol2 = slack^2 |z|^2),
    for an unnormalised z: no square root for the many perpendiculars that miss it."""
    state, lo0, lo1, hi0, hi1 = arc
    if state == _FULL:
        return True, True
    a = lo0 * z1 - lo1 * z0
    b = z0 * hi1 - z1 * hi0
    a_near, b_near = a * a <= tol2, b * b <= tol2
    return (a >= 0.0 or a_near) and (b >= 0.0 or b_near), (a <= 0.0 or a_near) and (b <= 0.0 or b_near)


@kernel
def _arc_min(arc: tuple[int, float, float, float, float], a: float, b: float, slack: float) -> float:
    """A lower bound of (a, b).z over the unit z on the arc, widened by twice its angular slack."""
    state, lo0, lo1, hi0, hi1 = arc
    gn = np.sqrt(a * a + b * b)
    if state == _FULL or _arc_sides(arc, -a, -b, slack * slack * gn * gn)[0]:
        return -gn  # the minimiser -(a, b)/|(a, b)| is on the arc
    return min(a * lo0 + b * lo1, a * hi0 + b * hi1) - 2.0 * slack * gn


@leaf
def _cone_empty(pre: np.ndarray, f1: int, slack: float) -> bool:
    """No unit z in R^3 passes z.pre[r] >= 0 for r < f1 (with the arcs' slack): every test
    plane's circle is cut away by the other tests. Tests shorter than ``_WEAK`` are left out."""
    strong = False
    for r in range(f1):
        g0, g1, g2 = pre[r, 0], pre[r, 1], pre[r, 2]
        gn = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        if gn <= _WEAK:
            continue
        strong = True
        q0, q1, q2, p0, p1, p2 = _plane(g0 / gn, g1 / gn, g2 / gn)
        arc = (_FULL, 0.0, 0.0, 0.0, 0.0)
        s = 0
        while s < f1 and arc[0] != _EMPTY:
            if s != r:
                h0, h1, h2 = pre[s, 0], pre[s, 1], pre[s, 2]
                arc = _clip(arc, h0 * q0 + h1 * q1 + h2 * q2, h0 * p0 + h1 * p1 + h2 * p2, slack)
            s += 1
        if arc[0] != _EMPTY:
            return False
    return strong


@kernel
def _plane(x0: float, x1: float, x2: float) -> tuple[float, float, float, float, float, float]:
    """(q, p): an orthonormal basis of the plane of R^3 orthogonal to the unit vector x."""
    if abs(x0) <= abs(x1) and abs(x0) <= abs(x2):
        q0, q1, q2 = 1.0 - x0 * x0, -x0 * x1, -x0 * x2
    elif abs(x1) <= abs(x2):
        q0, q1, q2 = -x1 * x0, 1.0 - x1 * x1, -x1 * x2
    else:
        q0, q1, q2 = -x2 * x0, -x2 * x1, 1.0 - x2 * x2
    qn = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
    q0, q1, q2 = q0 / qn, q1 / qn, q2 / qn
    return q0, q1, q2, x1 * q2 - x2 * q1, x2 * q0 - x0 * q2, x0 * q1 - x1 * q0


@kernel
def search(
    dirs,  # (n, 3, K, 3, D) face directions by contact, dimension - 1, option
    funcs,  # (n, 3, K, F, D) face tests (unit rows, zero rows are padding)
    counts,  # (n, 3) options per contact and dimension
    face_points,  # (n, 3, K, D) a point of each face (Minkowski; unused for the union)
    lev_c,  # (A, L) contacts of each assignment, by decreasing face dimension
    lev_d,  # (A, L) their face dimensions (0 after the last level)
    lev_n,  # (A,) levels of each assignment
    extra,  # (E, D) tests every candidate must pass
    mode,  # MINKOWSKI or UNION
    points,  # see _offer
    weights,  # see _offer
    valid_rel,
    cand_rel,
    slack,
    best,  # (C,) in/out: running minima
):
    """Minimum support value over the facet candidates of every assignment (see the module doc);
    returns (C, 6) the unit direction of each case's minimum (NaN where no candidate lowered it)."""
    n, _, width, _, dim = dirs.shape
    total = dim - 1
    nf = funcs.shape[3]
    n_assign, max_lev = lev_c.shape
    ncase = best.shape[0]
    basis = np.zeros((dim + 1, dim))  # the chosen directions, orthonormal; the last row is scratch
    fstack = np.zeros((extra.shape[0] + max_lev * nf, dim))
    fstack[: extra.shape[0]] = extra
    lengths = np.zeros((n, 3, width, 3))  # of every face direction, for the dependence tests
    for c in range(n):
        for d in range(3):
            for j in range(counts[c, d]):
                for r in range(3):
                    acc = 0.0
                    for t in range(dim):
                        acc += dirs[c, d, j, r, t] ** 2
                    lengths[c, d, j, r] = np.sqrt(acc)
    pre = np.zeros((fstack.shape[0] + ncase, 3))  # scratch of _two_edges: tests and bounds projected
    edges = np.zeros((2, width, 3))  # scratch of _two_edges: both pyramids' edges and normal fans
    plane = np.zeros((2, dim))
    normals = np.zeros((2, width + 1, 3))
    cosines = np.zeros(width + 1)
    kbase = np.zeros(max_lev + 1, np.int64)
    fbase = np.zeros(max_lev + 1, np.int64)
    idx = np.zeros(max_lev + 1, np.int64)
    u = np.zeros(dim)
    vals = np.full(7 * ncase, np.nan)  # scratch (C), then the minimisers (C, 6), see _offer
    # value bound: a lower bound of every candidate's value is linear in u on each level's
    # directions, u.bounds[level, case] (see the module doc)
    bounds = np.zeros((max_lev + 1, ncase, dim))
    if mode == UNION:
        bounds[:, :, dim - 1] = 1.0
    for a in range(n_assign):
        nlev = lev_n[a]
        kbase[0] = 0
        fbase[0] = extra.shape[0]
        idx[0] = -1
        level = 0
        while level >= 0:
            idx[level] += 1
            c, d = lev_c[a, level], lev_d[a, level]
            j = idx[level]
            if j >= counts[c, d - 1]:
                level -= 1
                continue
            k0 = kbase[level]
            ok = True
            for r in range(d):
                for t in range(dim):
                    basis[k0 + r, t] = dirs[c, d - 1, j, r, t]
                if not _orthogonalise(basis, k0 + r, cand_rel):
                    ok = False
                    break
            if not ok:
                continue
            if mode == MINKOWSKI:
                for cc in range(ncase):
                    wgt = weights[cc, c]
                    for t in range(dim):
                        bounds[level + 1, cc, t] = bounds[level, cc, t] + wgt * face_points[c, d - 1, j, t]
            k1 = k0 + d
            f1 = fbase[level]
            for r in range(nf):
                if _nonzero(funcs, c, d - 1, j, r):
                    for t in range(dim):
                        fstack[f1, t] = funcs[c, d - 1, j, r, t]
                    f1 += 1
            if k1 == total:  # a leaf: u is the complement
                _complete(basis, k1)
                for sign in (1.0, -1.0):
                    for t in range(dim):
                        u[t] = sign * basis[k1, t]
                    if _passes(u, fstack, f1, valid_rel):
                        _offer(u, mode, points, weights, best, vals)
                continue
            rest = nlev - level - 1
            if rest == 2 and lev_d[a, level + 1] == 1 and lev_d[a, level + 2] == 1:
                _two_edges(
                    basis, k1, fstack, f1, dirs, funcs, counts, lengths, lev_c[a, level + 1], lev_c[a, level + 2],
                    pre, edges, plane, normals, cosines, u, vals, mode, points, weights, valid_rel, cand_rel,
                    slack, best, bounds, level + 1, face_points,
                )  # fmt: skip
                continue
            if rest == 1 and lev_d[a, level + 1] == 2 and k1 == total - 2:
                _last_face(
                    basis, k1, fstack, f1, dirs, funcs, counts, lengths, lev_c[a, level + 1], u, vals,
                    mode, points, weights, valid_rel, cand_rel, best,
                )  # fmt: skip
                continue
            if rest == 1 and lev_d[a, level + 1] == 1:
                _last_edge(
                    basis, k1, fstack, f1, dirs, funcs, counts, lengths, lev_c[a, level + 1], u, vals,
                    mode, points, weights, valid_rel, cand_rel, slack, best, bounds, level + 1,
                )  # fmt: skip
                continue
            kbase[level + 1] = k1
            fbase[level + 1] = f1
            idx[level + 1] = -1
            level += 1
    out = np.empty((ncase, 6))
    for cc in range(ncase):
        for t in range(6):
            out[cc, t] = vals[ncase + 6 * cc + t]
    return out


@leaf
def _last_edge(
    basis, k1, fstack, f1, dirs, funcs, counts, lengths, c, u, vals,
    mode, points, weights, valid_rel, cand_rel, slack, best, bounds, lb,
):  # fmt: skip
    """The last level (one edge of contact c) on the circle of the 2-D complement of basis[:k1]."""
    dim = basis.shape[1]
    _complete(basis, k1)
    _complete(basis, k1 + 1)
    arc = (_FULL, 0.0, 0.0, 0.0, 0.0)
    for r in range(f1):
        a = b = 0.0
        for t in range(dim):
            a += fstack[r, t] * basis[k1, t]
            b += fstack[r, t] * basis[k1 + 1, t]
        arc = _clip(arc, a, b, slack)
        if arc[0] == _EMPTY:
            return
    prunes = True
    for cc in range(best.shape[0]):
        a = b = 0.0
        for t in range(dim):
            a += bounds[lb, cc, t] * basis[k1, t]
            b += bounds[lb, cc, t] * basis[k1 + 1, t]
        if _arc_min(arc, a, b, slack) < best[cc]:
            prunes = False
            break
    if prunes:
        return
    for j in range(counts[c, 0]):
        y1 = y2 = 0.0
        for t in range(dim):
            e = dirs[c, 0, j, 0, t]
            y1 += e * basis[k1, t]
            y2 += e * basis[k1 + 1, t]
        plus, minus, z0, z1 = _perpendicular(arc, y1, y2, cand_rel * lengths[c, 0, j, 0], slack)
        for sign in (1.0, -1.0):
            if not (plus if sign > 0.0 else minus):
                continue
            s0, s1 = sign * z0, sign * z1
            for t in range(dim):
                u[t] = s0 * basis[k1, t] + s1 * basis[k1 + 1, t]
            if _passes(u, fstack, f1, valid_rel) and _face_passes(u, funcs, c, 0, j, valid_rel):
                _offer(u, mode, points, weights, best, vals)


@leaf
def _two_edges(
    basis, k, fstack, f1, dirs, funcs, counts, lengths, c1, c2, pre, edges, plane, normals, cosines, u, vals,
    mode, points, weights, valid_rel, cand_rel, slack, best, bounds, lb, face_points,
):  # fmt: skip
    """The last two levels (an edge of c1, then one of c2) in the 3-D complement R of basis[:k].

    The tests so far are projected into R once (``pre``); an empty cone there ends the call.
    Each first edge then leaves a plane of R (its circle and arc as in :func:`_last_edge`, cut by
    the edge's own tests first, then by ``pre``), the value bound may drop the arc, and each
    second edge gives a perpendicular on it, after the normal fan's filter (Minkowski). Tests on
    u = R^T u3 equal the projected tests on u3; the edges' own tests are checked on u itself,
    only for the few perpendiculars that reach them.
    """
    dim = basis.shape[1]
    nf = funcs.shape[3]
    for s in range(3):
        _complete(basis, k + s)
    for r in range(f1):
        for s in range(3):
            pre[r, s] = _dot_rows(fstack, r, basis, k + s)
    if mode == MINKOWSKI and _cone_empty(pre, f1, slack):  # (for the union it costs more than it saves)
        return
    ncase = best.shape[0]
    g = pre[f1:]  # the value bound in R, per case, after the projected tests
    for cc in range(ncase):
        for s in range(3):
            acc = 0.0
            for t in range(dim):
                acc += bounds[lb, cc, t] * basis[k + s, t]
            g[cc, s] = acc
    n1, n2 = counts[c1, 0], counts[c2, 0]
    for side in range(2):
        for j in range(n2 if side else n1):
            for s in range(3):
                acc = 0.0
                for t in range(dim):
                    acc += dirs[c2 if side else c1, 0, j, 0, t] * basis[k + s, t]
                edges[side, j, s] = acc
    m1, m2 = n1 // 2, n2 // 2
    fan1 = mode == MINKOWSKI and _fan_normals(edges[0], m1, normals[0])
    fan = mode == MINKOWSKI and _fan_normals(edges[1], m2, normals[1])
    for j1 in range(n1):
        x0, x1, x2 = edges[0, j1, 0], edges[0, j1, 1], edges[0, j1, 2]
        xn = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        if xn <= cand_rel * lengths[c1, 0, j1, 0]:
            continue  # the first edge lies in the span already chosen
        q0, q1, q2, p0, p1, p2 = _plane(x0 / xn, x1 / xn, x2 / xn)
        # the first edge's own tests before the prefix's: they empty the arc far more often (a
        # two-contact prefix never does: its cone holds +-nu, module doc). With the normal fan
        # they are its arc, between the normals of the edge's two faces.
        arc = (_FULL, 0.0, 0.0, 0.0, 0.0)
        if fan1:
            arc = _fan_arc(normals[0], j1, m1, q0, q1, q2, p0, p1, p2)
        if arc[0] == _FULL:
            for t in range(dim):
                plane[0, t] = q0 * basis[k, t] + q1 * basis[k + 1, t] + q2 * basis[k + 2, t]
                plane[1, t] = p0 * basis[k, t] + p1 * basis[k + 1, t] + p2 * basis[k + 2, t]
            r = 0
            while r < nf and arc[0] != _EMPTY:
                g0 = g1 = 0.0
                for t in range(dim):
                    g0 += funcs[c1, 0, j1, r, t] * plane[0, t]
                    g1 += funcs[c1, 0, j1, r, t] * plane[1, t]
                arc = _clip(arc, g0, g1, slack)
                r += 1
        r = 0
        while r < f1 and arc[0] != _EMPTY:
            g0, g1, g2 = pre[r, 0], pre[r, 1], pre[r, 2]
            arc = _clip(arc, g0 * q0 + g1 * q1 + g2 * q2, g0 * p0 + g1 * p1 + g2 * p2, slack)
            r += 1
        if arc[0] == _EMPTY:
            continue
        prunes = True
        for cc in range(ncase):
            wgt = weights[cc, c1]
            g0, g1, g2 = g[cc, 0], g[cc, 1], g[cc, 2]
            if mode == MINKOWSKI and wgt != 0.0:
                for t in range(dim):
                    e = wgt * face_points[c1, 0, j1, t]
                    g0 += e * basis[k, t]
                    g1 += e * basis[k + 1, t]
                    g2 += e * basis[k + 2, t]
            if _arc_min(arc, g0 * q0 + g1 * q1 + g2 * q2, g0 * p0 + g1 * p1 + g2 * p2, slack) < best[cc]:
                prunes = False
                break
        if prunes:
            continue
        if fan:
            for f in range(m2 + 1):
                cosines[f] = (normals[1, f, 0] * x0 + normals[1, f, 1] * x1 + normals[1, f, 2] * x2) / xn
        w0 = w1 = w2 = wn = 0.0
        for j2 in range(n2):
            if fan:  # the second edge's arc must cross the first edge's circle, at w
                ga, gb = _arc_faces(j2, m2)
                b0, b1 = cosines[ga], cosines[gb]
                if not _crosses(b0, b1, slack):
                    continue
                b0, b1 = abs(b0), abs(b1)
                w0 = b1 * normals[1, ga, 0] + b0 * normals[1, gb, 0]
                w1 = b1 * normals[1, ga, 1] + b0 * normals[1, gb, 1]
                w2 = b1 * normals[1, ga, 2] + b0 * normals[1, gb, 2]
                wn = b0 + b1
            y0, y1, y2 = edges[1, j2, 0], edges[1, j2, 1], edges[1, j2, 2]
            ya, yb = y0 * q0 + y1 * q1 + y2 * q2, y0 * p0 + y1 * p1 + y2 * p2
            plus, minus, z0, z1 = _perpendicular(arc, ya, yb, cand_rel * lengths[c2, 0, j2, 0], slack)
            for sign in (1.0, -1.0):
                if not (plus if sign > 0.0 else minus):
                    continue
                s0, s1 = sign * z0, sign * z1
                u0, u1, u2 = s0 * q0 + s1 * p0, s0 * q1 + s1 * p1, s0 * q2 + s1 * p2
                if fan and u0 * w0 + u1 * w1 + u2 * w2 < -slack * wn:
                    continue  # the crossing is at -u
                ok = True
                for r in range(f1):
                    if pre[r, 0] * u0 + pre[r, 1] * u1 + pre[r, 2] * u2 < -valid_rel:
                        ok = False
                        break
                if not ok:
                    continue
                for t in range(dim):
                    u[t] = u0 * basis[k, t] + u1 * basis[k + 1, t] + u2 * basis[k + 2, t]
                if _face_passes(u, funcs, c1, 0, j1, valid_rel) and _face_passes(u, funcs, c2, 0, j2, valid_rel):
                    _offer(u, mode, points, weights, best, vals)


@leaf
def _fan_normals(edges: np.ndarray, m: int, normals: np.ndarray) -> bool:
    """normals[f] = the unit outward normals, in R, of the faces of a projected pyramid whose 2m
    edges (apex edges a_j, then base edges) are the rows of ``edges``: side triangle
    (0, a_f, a_f+1) for f < m, the base for f = m. False when the projection is (nearly) flat.

    In force space the outward normals are F_f+1 x F_f and (F_1 - F_0) x (F_2 - F_0), and
    det(F_0, F_1, F_2) > 0; a linear map M turns a normal n into M^-T n, which is
    (M a) x (M b) / det M for n = a x b. So the normals here are the same cross products of the
    projected edges, times the sign of det(a_0, a_1, a_2).
    """
    det = (
        edges[0, 0] * (edges[1, 1] * edges[2, 2] - edges[1, 2] * edges[2, 1])
        - edges[0, 1] * (edges[1, 0] * edges[2, 2] - edges[1, 2] * edges[2, 0])
        + edges[0, 2] * (edges[1, 0] * edges[2, 1] - edges[1, 1] * edges[2, 0])
    )
    size = 1.0
    for j in range(3):
        size *= np.sqrt(edges[j, 0] ** 2 + edges[j, 1] ** 2 + edges[j, 2] ** 2)
    if not abs(det) > _FLAT * size:
        return False
    orient = 1.0 if det > 0.0 else -1.0
    for f in range(m + 1):
        if f < m:
            g = (f + 1) % m
            x0, x1, x2 = edges[g, 0], edges[g, 1], edges[g, 2]
            y0, y1, y2 = edges[f, 0], edges[f, 1], edges[f, 2]
        else:
            x0, x1, x2 = edges[1, 0] - edges[0, 0], edges[1, 1] - edges[0, 1], edges[1, 2] - edges[0, 2]
            y0, y1, y2 = edges[2, 0] - edges[0, 0], edges[2, 1] - edges[0, 1], edges[2, 2] - edges[0, 2]
        n0, n1, n2 = x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0
        nn = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        if not nn > 0.0:
            return False
        scale = orient / nn
        normals[f, 0], normals[f, 1], normals[f, 2] = n0 * scale, n1 * scale, n2 * scale
    return True


@leaf
def _fan_arc(normals, j, m, q0, q1, q2, p0, p1, p2) -> tuple[int, float, float, float, float]:
    """The arc of pyramid edge j in its normal fan, on the plane with basis (q, p) orthogonal to
    the edge: from the normal of one of its faces to the other, counter-clockwise. _FULL (the
    caller clips with the edge's tests instead) when the two normals are (nearly) parallel."""
    fa, fb = _arc_faces(j, m)
    a0 = normals[fa, 0] * q0 + normals[fa, 1] * q1 + normals[fa, 2] * q2
    a1 = normals[fa, 0] * p0 + normals[fa, 1] * p1 + normals[fa, 2] * p2
    b0 = normals[fb, 0] * q0 + normals[fb, 1] * q1 + normals[fb, 2] * q2
    b1 = normals[fb, 0] * p0 + normals[fb, 1] * p1 + normals[fb, 2] * p2
    turn = a0 * b1 - a1 * b0
    if abs(turn) <= _WEAK:
        return _FULL, 0.0, 0.0, 0.0, 0.0
    if turn > 0.0:
        return _ARC, a0, a1, b0, b1
    return _ARC, b0, b1, a0, a1


@kernel
def _arc_faces(j: int, m: int) -> tuple[int, int]:
    """The two faces of pyramid edge j (apex edges j < m, then base edges) in ``_fan_normals``
    order: the ends of the edge's arc in the normal fan."""
    if j < m:
        return (j - 1) % m, j
    return j - m, m


@kernel
def _crosses(a0: float, a1: float, tol: float) -> bool:
    """Whether the arc between two unit normals meets a great circle, from their cosines to its
    pole: opposite signs, or either within ``tol`` of 0."""
    return (a0 >= -tol and a1 <= tol) or (a0 <= tol and a1 >= -tol)


@leaf
def _nonzero(funcs: np.ndarray, c: int, dm1: int, j: int, r: int) -> bool:
    """Whether test r of face option j (dimension dm1 + 1) of contact c is not padding."""
    nonzero = False
    for t in range(funcs.shape[4]):
        nonzero |= funcs[c, dm1, j, r, t] != 0.0
    return nonzero


@leaf
def _dot_rows(x: np.ndarray, i: int, y: np.ndarray, j: int) -> float:
    c = 0.0
    for t in range(x.shape[1]):
        c += x[i, t] * y[j, t]
    return c


@leaf
def _last_face(
    basis, k, fstack, f1, dirs, funcs, counts, lengths, c, u, vals,
    mode, points, weights, valid_rel, cand_rel, best,
):  # fmt: skip
    """The last level (a 2-D face of contact c) in the 3-D complement R of basis[:k]: the normal
    is the cross product of the face's two projected directions."""
    dim = basis.shape[1]
    for s in range(3):
        _complete(basis, k + s)
    for j in range(counts[c, 1]):
        a0 = a1 = a2 = b0 = b1 = b2 = 0.0
        for t in range(dim):
            da, db = dirs[c, 1, j, 0, t], dirs[c, 1, j, 1, t]
            a0 += da * basis[k, t]
            a1 += da * basis[k + 1, t]
            a2 += da * basis[k + 2, t]
            b0 += db * basis[k, t]
            b1 += db * basis[k + 1, t]
            b2 += db * basis[k + 2, t]
        y0, y1, y2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
        yn = np.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
        if yn <= cand_rel * lengths[c, 1, j, 0] * lengths[c, 1, j, 1]:
            continue  # the face's directions are dependent on those already chosen
        for sign in (1.0, -1.0):
            for t in range(dim):
                u[t] = sign * (y0 * basis[k, t] + y1 * basis[k + 1, t] + y2 * basis[k + 2, t]) / yn
            if _passes(u, fstack, f1, valid_rel) and _face_passes(u, funcs, c, 1, j, valid_rel):
                _offer(u, mode, points, weights, best, vals)
