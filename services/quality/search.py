"""Compiled depth-first search over face combinations: the facet candidates of ``lrw.py``, pruned.

One kernel serves both GWS models. A candidate normal u is orthogonal to one face per contact
whose directions add up to D - 1 dimensions (D = 6 for the Minkowski sum, 7 for the lifted union);
it counts only when every chosen face supports its contact in direction u (the face tests, unit
functionals phi with u.phi >= -valid_rel). The search goes contact by contact, keeping an
orthonormal basis of the directions chosen so far (Gram-Schmidt), so each level costs a few dot
products instead of a determinant per candidate. Two prunings, both exact:

* When D - 2 directions are chosen and the last contact adds one edge, u lies on a circle of the
  2-D complement; the tests chosen so far cut it to one arc, an empty arc drops every last edge at
  once, and each last edge is then a single perpendicular tested against the arc. When the last
  two levels are edges (or the last is a 2-face), everything is first projected into the 3-D
  complement of the others, so each plane (or normal) costs a few flops.
* Bound (Minkowski sum only): on that arc h(u) >= u.P, P the weighted sum of one point of each
  chosen face (h_i(u) >= u.p for every p in C_i, h_i >= 0). If min over the arc of u.P is not
  below the best value found so far, for every case, no last edge can improve it.

Everything else is the plain definition, so the minimum equals that of the full candidate set.
"""

from __future__ import annotations

import numpy as np
from numba import njit

MINKOWSKI = 0
UNION = 1
#: projected tests shorter than this are not used for the arc (only by the full tests); the arc's
#: angular slack must then be at least valid_rel / _WEAK so that the arc never drops a candidate
#: that the full tests would keep
_WEAK = 1e-3
#: angular slack of the arc (rad), >= VALID_REL / _WEAK with a margin
SLACK = 2e-4
#: relative margin of the bound: a plane is skipped only when its bound is clearly not below the best
_MARGIN = 1e-12
_FULL, _ARC, _EMPTY = 0, 1, 2

# Small helpers are inlined (no call overhead, no reference counting of array arguments); no
# fastmath, so every result is IEEE arithmetic in the order written; the GIL is released, so the
# quality service's Zenoh callbacks keep running while a grasp is scored. Compiled code is cached
# next to this file (__pycache__) on first use.
_kernel = njit(cache=True, error_model="numpy", nogil=True)
_inline = njit(cache=True, error_model="numpy", inline="always", nogil=True)


@_inline
def _orthogonalise(basis: np.ndarray, k: int, rel: float) -> bool:
    """Orthogonalise basis[k] against basis[:k] (twice, for accuracy) and normalise it; False when
    it is (numerically) in their span."""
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


@_inline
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


@_inline
def _passes(u: np.ndarray, funcs: np.ndarray, count: int, tol: float) -> bool:
    for r in range(count):
        c = 0.0
        for t in range(u.shape[0]):
            c += funcs[r, t] * u[t]
        if c < -tol:
            return False
    return True


@_inline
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


@_inline
def _value(u: np.ndarray, mode: int, points: np.ndarray, weights: np.ndarray, out: np.ndarray) -> bool:
    """Support value(s) of unit candidate u into out; False if u is unusable (union: no wrench part).

    Minkowski: points (n, m, 6) unit primitives, weights (C, n): out[c] = sum_i w_ci max(0, max_j u.p_ij).
    Union: points (1, N, 6) scaled primitives, u = (u6, t): out[0] = max(0, max_j u6.p_j) / |u6|.
    """
    n, m = points.shape[0], points.shape[1]
    if mode == UNION:
        norm = np.sqrt(np.sum(u[:6] * u[:6]))
        if norm <= 1e-300:
            return False
        top = 0.0
        for j in range(m):
            c = 0.0
            for t in range(6):
                c += u[t] * points[0, j, t]
            top = max(top, c)
        out[0] = top / norm
        return True
    for c in range(weights.shape[0]):
        out[c] = 0.0
    for i in range(n):
        top = 0.0
        for j in range(m):
            c = 0.0
            for t in range(6):
                c += u[t] * points[i, j, t]
            top = max(top, c)
        for c in range(weights.shape[0]):
            out[c] += weights[c, i] * top
    return True


@_inline
def _offer(u, mode, points, weights, best, vals) -> None:
    if _value(u, mode, points, weights, vals):
        for c in range(best.shape[0]):
            best[c] = min(best[c], vals[c])


@_inline
def _arc_lower_bound(arc: tuple[int, float, float, float, float], p1: float, p2: float) -> float:
    """min of (p1, p2).z over unit z on the arc (see :func:`_clip`)."""
    state, lo0, lo1, hi0, hi1 = arc
    pn = np.sqrt(p1 * p1 + p2 * p2)
    if state == _FULL:
        return -pn
    low = min(lo0 * p1 + lo1 * p2, hi0 * p1 + hi1 * p2)
    if pn > 0.0:  # the minimiser -p/|p| inside the arc
        z0, z1 = -p1 / pn, -p2 / pn
        if lo0 * z1 - lo1 * z0 >= 0.0 and z0 * hi1 - z1 * hi0 >= 0.0:
            low = -pn
    return low


@_inline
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
    gn = np.sqrt(a * a + b * b)
    if state == _EMPTY or gn <= _WEAK:
        return arc  # a test nearly orthogonal to the plane is left to the full tests
    if state == _FULL:
        return _ARC, b / gn, -a / gn, -b / gn, a / gn
    lo_in = a * lo0 + b * lo1 >= -slack * gn
    hi_in = a * hi0 + b * hi1 >= -slack * gn
    if lo_in and hi_in:
        return arc
    if not lo_in and not hi_in:
        return _EMPTY, lo0, lo1, hi0, hi1
    if lo_in:
        return _ARC, lo0, lo1, -b / gn, a / gn
    return _ARC, b / gn, -a / gn, hi0, hi1


@_inline
def _on_arc(arc: tuple[int, float, float, float, float], z0: float, z1: float, slack: float) -> bool:
    state, lo0, lo1, hi0, hi1 = arc
    if state == _FULL:
        return True
    return lo0 * z1 - lo1 * z0 >= -slack and z0 * hi1 - z1 * hi0 >= -slack


@_kernel
def search(
    dirs,  # (n, 3, K, 3, D) face directions by contact, dimension - 1, option
    funcs,  # (n, 3, K, F, D) face tests (unit rows, zero rows are padding)
    counts,  # (n, 3) options per contact and dimension
    anchors,  # (n, 3, K, D) one point of each face (unit primitives), for the bound
    lev_c,  # (A, L) contacts of each assignment, by decreasing face dimension
    lev_d,  # (A, L) their face dimensions (0 after the last level)
    lev_n,  # (A,) levels of each assignment
    extra,  # (E, D) tests every candidate must pass
    mode,  # MINKOWSKI or UNION
    points,  # see _value
    weights,  # see _value
    valid_rel,
    cand_rel,
    slack,
    best,  # (C,) in/out: running minima
):
    """Minimum support value over the facet candidates of every assignment (see the module doc)."""
    dim = dirs.shape[4]
    total = dim - 1
    nf = funcs.shape[3]
    n_assign, max_lev = lev_c.shape
    ncase = best.shape[0]
    basis = np.zeros((dim + 1, dim))
    fstack = np.zeros((extra.shape[0] + max_lev * nf, dim))
    fstack[: extra.shape[0]] = extra
    kbase = np.zeros(max_lev + 1, np.int64)
    fbase = np.zeros(max_lev + 1, np.int64)
    idx = np.zeros(max_lev + 1, np.int64)
    bound = np.zeros((max_lev + 1, ncase, dim))
    u = np.zeros(dim)
    vals = np.zeros(ncase)
    use_bound = mode == MINKOWSKI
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
            k1 = k0 + d
            f1 = fbase[level]
            for r in range(nf):
                nonzero = False
                for t in range(dim):
                    if funcs[c, d - 1, j, r, t] != 0.0:
                        nonzero = True
                        break
                if nonzero:
                    for t in range(dim):
                        fstack[f1, t] = funcs[c, d - 1, j, r, t]
                    f1 += 1
            if use_bound:
                for cc in range(ncase):
                    w = weights[cc, c]
                    for t in range(dim):
                        bound[level + 1, cc, t] = bound[level, cc, t] + w * anchors[c, d - 1, j, t]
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
                    basis, k1, fstack, f1, bound[level + 1], use_bound, dirs, funcs, counts, anchors,
                    lev_c[a, level + 1], lev_c[a, level + 2], u, vals,
                    mode, points, weights, valid_rel, cand_rel, slack, best,
                )  # fmt: skip
                continue
            if rest == 1 and lev_d[a, level + 1] == 2 and k1 == total - 2:
                _last_face(
                    basis, k1, fstack, f1, dirs, funcs, counts, lev_c[a, level + 1], u, vals,
                    mode, points, weights, valid_rel, cand_rel, best,
                )  # fmt: skip
                continue
            if rest == 1 and lev_d[a, level + 1] == 1:
                _last_edge(
                    basis, k1, fstack, f1, bound[level + 1], use_bound, dirs, funcs, counts,
                    lev_c[a, level + 1], u, vals,
                    mode, points, weights, valid_rel, cand_rel, slack, best,
                )  # fmt: skip
                continue
            kbase[level + 1] = k1
            fbase[level + 1] = f1
            idx[level + 1] = -1
            level += 1


@_kernel
def _last_edge(
    basis, k1, fstack, f1, bound, use_bound, dirs, funcs, counts, c, u, vals,
    mode, points, weights, valid_rel, cand_rel, slack, best,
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
    if use_bound:
        improvable = False
        for cc in range(best.shape[0]):
            p1 = p2 = 0.0
            for t in range(dim):
                p1 += bound[cc, t] * basis[k1, t]
                p2 += bound[cc, t] * basis[k1 + 1, t]
            if _arc_lower_bound(arc, p1, p2) < best[cc] + _MARGIN * (abs(best[cc]) + abs(p1) + abs(p2)):
                improvable = True
                break
        if not improvable:
            return
    for j in range(counts[c, 0]):
        y1 = y2 = en = 0.0
        for t in range(dim):
            e = dirs[c, 0, j, 0, t]
            y1 += e * basis[k1, t]
            y2 += e * basis[k1 + 1, t]
            en += e * e
        yn = np.sqrt(y1 * y1 + y2 * y2)
        if yn <= cand_rel * np.sqrt(en):
            continue  # the edge lies in the span already chosen
        for sign in (1.0, -1.0):
            s0, s1 = -sign * y2 / yn, sign * y1 / yn
            if not _on_arc(arc, s0, s1, slack):
                continue
            for t in range(dim):
                u[t] = s0 * basis[k1, t] + s1 * basis[k1 + 1, t]
            if _passes(u, fstack, f1, valid_rel) and _face_passes(u, funcs, c, 0, j, valid_rel):
                _offer(u, mode, points, weights, best, vals)


@_kernel
def _two_edges(
    basis, k, fstack, f1, bound, use_bound, dirs, funcs, counts, anchors, c1, c2, u, vals,
    mode, points, weights, valid_rel, cand_rel, slack, best,
):  # fmt: skip
    """The last two levels (an edge of c1, then one of c2) in the 3-D complement R of basis[:k].

    Everything is projected into R once: each first edge then leaves a plane of R (its circle and
    arc as in :func:`_last_edge`) and each second edge a perpendicular on it, a few flops each.
    Tests on u = R^T u3 equal the projected tests on u3.
    """
    dim = basis.shape[1]
    nf = funcs.shape[3]
    ncase = best.shape[0]
    for s in range(3):
        _complete(basis, k + s)
    n1, n2 = counts[c1, 0], counts[c2, 0]
    # projections into R (rows basis[k + s]): tests so far, both edge sets, their tests, bounds
    pre = np.zeros((f1, 3))
    e1 = np.zeros((n1, 4))  # projected edge, then its length before projection
    t1 = np.zeros((n1, nf, 3))
    a1 = np.zeros((n1, 3))
    e2 = np.zeros((n2, 4))
    t2 = np.zeros((n2, nf, 3))
    base3 = np.zeros((ncase, 3))
    for s in range(3):
        row = k + s
        for r in range(f1):
            pre[r, s] = _dot_rows(fstack, r, basis, row)
        for j in range(n1):
            acc = acc_a = 0.0
            for t in range(dim):
                acc += dirs[c1, 0, j, 0, t] * basis[row, t]
                acc_a += anchors[c1, 0, j, t] * basis[row, t]
            e1[j, s], a1[j, s] = acc, acc_a
            for r in range(nf):
                acc = 0.0
                for t in range(dim):
                    acc += funcs[c1, 0, j, r, t] * basis[row, t]
                t1[j, r, s] = acc
        for j in range(n2):
            acc = 0.0
            for t in range(dim):
                acc += dirs[c2, 0, j, 0, t] * basis[row, t]
            e2[j, s] = acc
            for r in range(nf):
                acc = 0.0
                for t in range(dim):
                    acc += funcs[c2, 0, j, r, t] * basis[row, t]
                t2[j, r, s] = acc
        if use_bound:
            for cc in range(ncase):
                acc = 0.0
                for t in range(dim):
                    acc += bound[cc, t] * basis[row, t]
                base3[cc, s] = acc
    for j in range(n1):
        acc = 0.0
        for t in range(dim):
            acc += dirs[c1, 0, j, 0, t] ** 2
        e1[j, 3] = np.sqrt(acc)
    for j in range(n2):
        acc = 0.0
        for t in range(dim):
            acc += dirs[c2, 0, j, 0, t] ** 2
        e2[j, 3] = np.sqrt(acc)
    for j1 in range(n1):
        x0, x1, x2 = e1[j1, 0], e1[j1, 1], e1[j1, 2]
        xn = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        if xn <= cand_rel * e1[j1, 3]:
            continue  # the first edge lies in the span already chosen
        x0, x1, x2 = x0 / xn, x1 / xn, x2 / xn
        # (q, p): an orthonormal basis of the plane of R orthogonal to the first edge
        if abs(x0) <= abs(x1) and abs(x0) <= abs(x2):
            q0, q1, q2 = 1.0 - x0 * x0, -x0 * x1, -x0 * x2
        elif abs(x1) <= abs(x2):
            q0, q1, q2 = -x1 * x0, 1.0 - x1 * x1, -x1 * x2
        else:
            q0, q1, q2 = -x2 * x0, -x2 * x1, 1.0 - x2 * x2
        qn = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
        q0, q1, q2 = q0 / qn, q1 / qn, q2 / qn
        p0, p1, p2 = x1 * q2 - x2 * q1, x2 * q0 - x0 * q2, x0 * q1 - x1 * q0
        arc = (_FULL, 0.0, 0.0, 0.0, 0.0)
        for r in range(nf):
            g0, g1, g2 = t1[j1, r, 0], t1[j1, r, 1], t1[j1, r, 2]
            arc = _clip(arc, g0 * q0 + g1 * q1 + g2 * q2, g0 * p0 + g1 * p1 + g2 * p2, slack)
        r = 0
        while r < f1 and arc[0] != _EMPTY:
            g0, g1, g2 = pre[r, 0], pre[r, 1], pre[r, 2]
            arc = _clip(arc, g0 * q0 + g1 * q1 + g2 * q2, g0 * p0 + g1 * p1 + g2 * p2, slack)
            r += 1
        if arc[0] == _EMPTY:
            continue
        if use_bound:
            improvable = False
            for cc in range(ncase):
                w = weights[cc, c1]
                b0, b1, b2 = base3[cc, 0] + w * a1[j1, 0], base3[cc, 1] + w * a1[j1, 1], base3[cc, 2] + w * a1[j1, 2]
                m1, m2 = b0 * q0 + b1 * q1 + b2 * q2, b0 * p0 + b1 * p1 + b2 * p2
                if _arc_lower_bound(arc, m1, m2) < best[cc] + _MARGIN * (abs(best[cc]) + abs(m1) + abs(m2)):
                    improvable = True
                    break
            if not improvable:
                continue
        for j2 in range(n2):
            y0, y1_, y2_ = e2[j2, 0], e2[j2, 1], e2[j2, 2]
            ya, yb = y0 * q0 + y1_ * q1 + y2_ * q2, y0 * p0 + y1_ * p1 + y2_ * p2
            yn = np.sqrt(ya * ya + yb * yb)
            if yn <= cand_rel * e2[j2, 3]:
                continue  # the second edge lies in the span already chosen
            for sign in (1.0, -1.0):
                s0, s1 = -sign * yb / yn, sign * ya / yn
                if not _on_arc(arc, s0, s1, slack):
                    continue
                u0, u1, u2 = s0 * q0 + s1 * p0, s0 * q1 + s1 * p1, s0 * q2 + s1 * p2
                ok = True
                for r in range(f1):
                    if pre[r, 0] * u0 + pre[r, 1] * u1 + pre[r, 2] * u2 < -valid_rel:
                        ok = False
                        break
                r = 0
                while ok and r < nf:
                    ok = (
                        t1[j1, r, 0] * u0 + t1[j1, r, 1] * u1 + t1[j1, r, 2] * u2 >= -valid_rel
                        and t2[j2, r, 0] * u0 + t2[j2, r, 1] * u1 + t2[j2, r, 2] * u2 >= -valid_rel
                    )
                    r += 1
                if ok:
                    for t in range(dim):
                        u[t] = u0 * basis[k, t] + u1 * basis[k + 1, t] + u2 * basis[k + 2, t]
                    _offer(u, mode, points, weights, best, vals)


@_inline
def _dot_rows(x: np.ndarray, i: int, y: np.ndarray, j: int) -> float:
    c = 0.0
    for t in range(x.shape[1]):
        c += x[i, t] * y[j, t]
    return c


@_kernel
def _last_face(
    basis, k, fstack, f1, dirs, funcs, counts, c, u, vals,
    mode, points, weights, valid_rel, cand_rel, best,
):  # fmt: skip
    """The last level (a 2-D face of contact c) in the 3-D complement R of basis[:k]: the normal
    is the cross product of the face's two projected directions."""
    dim = basis.shape[1]
    for s in range(3):
        _complete(basis, k + s)
    d = np.zeros((2, 4))  # projected directions and their lengths before projection
    for j in range(counts[c, 1]):
        for r in range(2):
            acc = 0.0
            for t in range(dim):
                acc += dirs[c, 1, j, r, t] ** 2
            d[r, 3] = np.sqrt(acc)
            for s in range(3):
                acc = 0.0
                for t in range(dim):
                    acc += dirs[c, 1, j, r, t] * basis[k + s, t]
                d[r, s] = acc
        y0 = d[0, 1] * d[1, 2] - d[0, 2] * d[1, 1]
        y1 = d[0, 2] * d[1, 0] - d[0, 0] * d[1, 2]
        y2 = d[0, 0] * d[1, 1] - d[0, 1] * d[1, 0]
        yn = np.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
        if yn <= cand_rel * d[0, 3] * d[1, 3]:
            continue  # the face's directions are dependent on those already chosen
        for sign in (1.0, -1.0):
            for t in range(dim):
                u[t] = sign * (y0 * basis[k, t] + y1 * basis[k + 1, t] + y2 * basis[k + 2, t]) / yn
            if _passes(u, fstack, f1, valid_rel) and _face_passes(u, funcs, c, 1, j, valid_rel):
                _offer(u, mode, points, weights, best, vals)
