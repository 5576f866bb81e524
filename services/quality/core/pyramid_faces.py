"""Faces of the friction pyramids in wrench space, with their supporting tests, packed for ``search``.

Each contact's C_i = conv(0, w_i0..w_i{m-1}) is the linear image (maps_i) of a pyramid in force
space. A face option gives its direction vectors and unit linear functionals phi such that the
face is the supporting face of C_i in direction u exactly when u.phi >= 0 for all of them (zero
rows are padding). The tests are the local optimality conditions of the face of
conv(0, F_0..F_{m-1}) in f-space, with v = maps_i^T u, so phi = maps_i x:

* Minkowski sum (D = 6): apex edge j: v.F_{j-1} <= 0, v.F_{j+1} <= 0; base edge (j, j+1):
  v.F_j >= 0, v.(F_{j-1} - F_j) <= 0, v.(F_{j+2} - F_{j+1}) <= 0; side triangle (0, F_j, F_{j+1}):
  v.e1 <= 0; base polygon: v.e1 >= 0; the whole pyramid supports itself in every direction.
* Union (D = 7): a hyperplane u.x = t supports face F of s_i C_i iff (u, t) is orthogonal to the
  lifted vertices (s_i w_ij, -1) of F; base vertices, base edges and the base polygon give 1, 2
  and 3 lifted directions. Tests: vertex j: v.(F_j - F_{j+-1}) >= 0 and v.F_j >= 0; edge: the
  same at its two ends; polygon: v.e1 >= 0.

Packed layout (see ``facet_search.search``): dirs (n, 3, K, 3, D) by contact, face dimension - 1 and
option; funcs (n, 3, K, 3, D); counts (n, 3); points (n, 3, K, D), a point of each face, for the
search's value bound (Minkowski only: the union's bound needs none).
"""

from __future__ import annotations

import numpy as np

from .jit import kernel, leaf
from .wrenches import Array


@leaf
def _put(out: Array, maps: Array, i: int, x0: float, x1: float, x2: float, unit: bool) -> None:
    """out[:6] = maps[i] @ x, scaled to unit length when ``unit`` (zero stays zero)."""
    norm = 0.0
    for d in range(6):
        out[d] = maps[i, d, 0] * x0 + maps[i, d, 1] * x1 + maps[i, d, 2] * x2
        norm += out[d] * out[d]
    if unit and norm > 0.0:
        norm = np.sqrt(norm)
        for d in range(6):
            out[d] /= norm


@leaf
def _put_diff(out: Array, maps: Array, i: int, a: Array, b: Array, unit: bool) -> None:
    _put(out, maps, i, a[0] - b[0], a[1] - b[1], a[2] - b[2], unit)


@kernel
def minkowski_faces(maps: Array, forces: Array, frames: Array):
    """Edges (2m: apex edges, then base edges), two-faces (m side triangles, then the base) and the
    whole pyramid of every contact, packed."""
    n, m = forces.shape[0], forces.shape[1]
    width = 2 * m
    dirs = np.zeros((n, 3, width, 3, 6))
    funcs = np.zeros((n, 3, width, 3, 6))
    counts = np.zeros((n, 3), np.int64)
    points = np.zeros((n, 3, width, 6))  # the apex for every face that contains it
    for i in range(n):
        counts[i, 0], counts[i, 1], counts[i, 2] = 2 * m, m + 1, 1
        f = forces[i]
        e1 = frames[i, 0]
        for j in range(m):
            prev, nxt, nxt2 = f[(j - 1) % m], f[(j + 1) % m], f[(j + 2) % m]
            fj = f[j]
            # apex edge j
            _put(dirs[i, 0, j, 0], maps, i, fj[0], fj[1], fj[2], False)
            _put(funcs[i, 0, j, 0], maps, i, -prev[0], -prev[1], -prev[2], True)
            _put(funcs[i, 0, j, 1], maps, i, -nxt[0], -nxt[1], -nxt[2], True)
            # base edge (j, j + 1)
            b = m + j
            _put_diff(dirs[i, 0, b, 0], maps, i, nxt, fj, False)
            _put(funcs[i, 0, b, 0], maps, i, fj[0], fj[1], fj[2], True)
            _put_diff(funcs[i, 0, b, 1], maps, i, fj, prev, True)
            _put_diff(funcs[i, 0, b, 2], maps, i, nxt, nxt2, True)
            _put(points[i, 0, b], maps, i, fj[0], fj[1], fj[2], False)
            # side triangle (0, F_j, F_{j+1})
            _put(dirs[i, 1, j, 0], maps, i, fj[0], fj[1], fj[2], False)
            _put(dirs[i, 1, j, 1], maps, i, nxt[0], nxt[1], nxt[2], False)
            _put(funcs[i, 1, j, 0], maps, i, -e1[0], -e1[1], -e1[2], True)
        # the base polygon, spanned by its first two edges
        dirs[i, 1, m, 0] = dirs[i, 0, m, 0]
        dirs[i, 1, m, 1] = dirs[i, 0, m + 1, 0]
        _put(funcs[i, 1, m, 0], maps, i, e1[0], e1[1], e1[2], True)
        _put(points[i, 1, m], maps, i, f[0, 0], f[0, 1], f[0, 2], False)
        # the whole pyramid: the three columns of maps_i
        for r in range(3):
            for d in range(6):
                dirs[i, 2, 0, r, d] = maps[i, d, r]
    return dirs, funcs, counts, points


@kernel
def union_faces(maps: Array, forces: Array, frames: Array, wrenches: Array):
    """Base vertices, base edges and base polygons lifted to R^7 at unit scale, packed: scale the
    first six components of contact i's directions by s_i for a case (the tests do not change)."""
    n, m = forces.shape[0], forces.shape[1]
    dirs = np.zeros((n, 3, m, 3, 7))
    funcs = np.zeros((n, 3, m, 3, 7))
    counts = np.zeros((n, 3), np.int64)
    for i in range(n):
        counts[i, 0], counts[i, 1], counts[i, 2] = m, m, 1
        f = forces[i]
        e1 = frames[i, 0]
        for j in range(m):
            prev, nxt, nxt2 = f[(j - 1) % m], f[(j + 1) % m], f[(j + 2) % m]
            fj = f[j]
            for d in range(6):
                dirs[i, 0, j, 0, d] = wrenches[i, j, d]
                dirs[i, 1, j, 0, d] = wrenches[i, j, d]
                dirs[i, 1, j, 1, d] = wrenches[i, (j + 1) % m, d]
            dirs[i, 0, j, 0, 6] = dirs[i, 1, j, 0, 6] = dirs[i, 1, j, 1, 6] = -1.0
            _put_diff(funcs[i, 0, j, 0], maps, i, fj, prev, True)
            _put_diff(funcs[i, 0, j, 1], maps, i, fj, nxt, True)
            _put(funcs[i, 0, j, 2], maps, i, fj[0], fj[1], fj[2], True)
            _put_diff(funcs[i, 1, j, 0], maps, i, fj, prev, True)
            _put_diff(funcs[i, 1, j, 1], maps, i, nxt, nxt2, True)
            _put(funcs[i, 1, j, 2], maps, i, fj[0], fj[1], fj[2], True)
        for r in range(3):  # three base vertices span the lifted polygon
            dirs[i, 2, 0, r] = dirs[i, 0, r, 0]
        _put(funcs[i, 2, 0, 0], maps, i, e1[0], e1[1], e1[2], True)
    return dirs, funcs, counts, np.zeros((n, 3, m, 7))


@kernel
def assignments(n: int, total: int):
    """Face dimensions per contact (each 0..3) adding up to ``total``, as search levels: for each
    assignment the contacts with a non-zero dimension, by decreasing dimension (ties by index),
    so the last level is an edge whenever one is used. Returns (contacts (A, L), dimensions (A, L),
    levels (A,))."""
    digits = np.zeros(n, np.int64)
    rows = 0
    for code in range(4**n):
        s, c = 0, code
        for _ in range(n):
            s += c % 4
            c //= 4
        if s == total:
            rows += 1
    width = max(1, min(n, total))
    contacts = np.zeros((rows, width), np.int64)
    dims = np.zeros((rows, width), np.int64)
    levels = np.zeros(rows, np.int64)
    a = 0
    for code in range(4**n):  # digits[0] most significant, as itertools.product
        s, c = 0, code
        for i in range(n - 1, -1, -1):
            digits[i] = c % 4
            s += digits[i]
            c //= 4
        if s != total:
            continue
        k = 0
        for d in range(3, 0, -1):
            for i in range(n):
                if digits[i] == d:
                    contacts[a, k], dims[a, k] = i, d
                    k += 1
        levels[a] = k
        a += 1
    return contacts, dims, levels
