"""Exact Q_LRW (Minkowski-sum GWS, each force <= 1) and Q'_LRW (union GWS, sum of forces <= 1).

Q_LRW: every facet of P = C_1 + ... + C_n (C_i = conv(0, w_i1..w_im)) is a sum of faces of the C_i
whose direction spaces add up to 5 dimensions, so its normal is orthogonal to five face directions.
We generate those normals ("facet candidates"), keep the ones whose faces really support their
pyramids in that direction, and take the minimum of the support function
h(u) = sum_i max(0, max_j u.w_ij): h(u) >= Q for every unit u, with equality at the nearest facet,
so the value is exact. The face structure does not depend on the force magnitudes, so one candidate
set serves both cases.
Q'_LRW: the same construction one dimension up: a facet (u, t) of the union hull is orthogonal to the
lifted vertices (s_i w_ij, -1) of faces of the base polygons; Q' = min of max(0, max_ij s_i u.w_ij).
Force closure (origin strictly inside) is the same set-wise condition for both models: a rank test,
then min h > ``FORCE_CLOSURE_REL`` * scale (see ``tolerances.py`` and docs/quality.md).
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from .tolerances import CANDIDATE_REL, FORCE_CLOSURE_REL, RANK_REL, VALID_REL
from .wrenches import Array, primitive_wrenches, pyramid_forces, pyramid_frames, wrench_maps

#: candidates evaluated per block, bounds memory to a few tens of MB
_BLOCK = 40_000
#: angular slack (rad) of the arc pre-filter in :func:`_pair_normals`; it only prunes, the exact
#: tests (``VALID_REL``) follow, so it is generous
_ARC_SLACK = 1e-6
#: two-edge suffixes with at most this many (prefix, edge, edge) combinations skip the staged
#: pruning (cheaper in calls than in arithmetic for small grasps)
_DIRECT = 6_000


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


# ---------------------------------------------------------------------------- face directions


@dataclass(frozen=True)
class _Faces:
    """Face options of one dimension for every contact, mapped to wrench space.

    ``dirs`` (n, k, d, D): d direction vectors of each of the k faces; ``funcs`` (n, k, f, D): unit
    linear functionals phi such that the face is the supporting face of C_i in direction u exactly
    when u.phi >= 0 for all f of them (zero rows are padding, always satisfied).
    """

    dirs: Array
    funcs: Array


def _unit_rows(x: Array) -> Array:
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.divide(x, norm, out=np.zeros_like(x), where=norm > 0.0)


def _face_options(maps: Array, forces: Array, frames: Array) -> tuple[_Faces, _Faces, _Faces]:
    """Edges (2m per contact), two-faces (m+1) and whole pyramids (1) with their cone tests.

    The tests are the local optimality conditions of a face of conv(0, F_0..F_{m-1}) in f-space:
    apex edge j: v.F_{j-1} <= 0, v.F_{j+1} <= 0; base edge (j, j+1): v.F_j >= 0,
    v.(F_{j-1} - F_j) <= 0, v.(F_{j+2} - F_{j+1}) <= 0; side triangle: v.e1 <= 0; base: v.e1 >= 0.
    With v = maps_i^T u they become functionals of u: phi = maps_i x.
    """
    n, m, _ = forces.shape
    prev = np.roll(forces, 1, axis=1)
    nxt = np.roll(forces, -1, axis=1)
    nxt2 = np.roll(forces, -2, axis=1)
    e1 = np.broadcast_to(frames[:, None, 0, :], (n, m, 3))
    zero = np.zeros((n, m, 3))
    base_dirs = nxt - forces
    edge_dirs = np.concatenate([forces, base_dirs], axis=1)[:, :, None, :]  # (n, 2m, 1, 3)
    apex_f = np.stack([-prev, -nxt, zero], axis=2)
    base_f = np.stack([forces, forces - prev, nxt - nxt2], axis=2)
    edge_f = np.concatenate([apex_f, base_f], axis=1)  # (n, 2m, 3, 3)
    side_dirs = np.stack([forces, nxt], axis=2)  # (n, m, 2, 3)
    base_face = np.stack([base_dirs[:, 0], base_dirs[:, 1]], axis=1)[:, None]  # (n, 1, 2, 3)
    face_dirs = np.concatenate([side_dirs, base_face], axis=1)  # (n, m+1, 2, 3)
    side_f = -e1[:, :, None, :]
    base_ff = frames[:, None, None, 0, :]
    face_f = np.concatenate([side_f, base_ff], axis=1)  # (n, m+1, 1, 3)
    full_dirs = maps.transpose(0, 2, 1)[:, None]  # (n, 1, 3, 6)
    full_f = np.zeros((n, 1, 1, 6))  # the whole pyramid supports itself in every direction

    def lift(x: Array) -> Array:
        return np.einsum("idk,iabk->iabd", maps, x)

    return (
        _Faces(lift(edge_dirs), _unit_rows(lift(edge_f))),
        _Faces(lift(face_dirs), _unit_rows(lift(face_f))),
        _Faces(full_dirs, full_f),
    )


def _complement(rows: Array) -> Array:
    """Orthonormal bases of the orthogonal complements, (N, k, D) -> (N, D-k, D) (LAPACK QR)."""
    k = rows.shape[1]
    q = np.linalg.qr(np.swapaxes(rows, 1, 2), mode="complete")[0]
    return np.swapaxes(q[:, :, k:], 1, 2)


_Set = tuple[Array, Array]  # (dirs (N, k, D), funcs (N, f, D)) of one contact's face options


def _pair_up(x: Array, y: Array) -> Array:
    """All pairs of rows: (A, P, k, D) and (A, N, k', D) -> (A, P*N, k+k', D)."""
    na, p, n = x.shape[0], x.shape[1], y.shape[1]
    left = np.broadcast_to(x[:, :, None], (na, p, n, *x.shape[2:]))
    right = np.broadcast_to(y[:, None], (na, p, n, *y.shape[2:]))
    return np.concatenate([left, right], axis=3).reshape(na, p * n, -1, x.shape[-1])


def _product(sets: list[_Set]) -> _Set:
    """Cartesian product of stacked option sets (A, N_i, k_i, D) -> (A, prod N_i, sum k_i, D),
    concatenating directions and tests; A is the assignment axis."""
    dirs, funcs = sets[0]
    for d, f in sets[1:]:
        dirs, funcs = _pair_up(dirs, d), _pair_up(funcs, f)
    return dirs, funcs


@functools.lru_cache(maxsize=64)
def _assignments(n: int, total: int) -> dict[tuple[int, ...], np.ndarray]:
    """Face dimensions per contact (each 0..3) adding up to ``total``, grouped by their sorted
    pattern: pattern -> (A, len(pattern)) contact indices, listed by decreasing dimension."""
    groups: dict[tuple[int, ...], list[list[int]]] = {}
    for dims in itertools.product(range(4), repeat=n):
        if sum(dims) == total:
            order = sorted((i for i in range(n) if dims[i]), key=lambda i: -dims[i])
            groups.setdefault(tuple(dims[i] for i in order), []).append(order)
    return {key: np.array(rows, dtype=np.intp) for key, rows in groups.items()}


def _t(x: Array) -> Array:
    return np.swapaxes(x, -1, -2)


def _grouped(options: list[_Faces], n: int, total: int) -> dict[tuple[int, ...], list[_Set]]:
    """Stacked face options of every assignment, per sorted pattern (see :func:`_assignments`).

    All assignments of a pattern split into prefix and suffix the same way, so each pattern is one
    batch: position j holds (dirs (A, N, k, D), funcs (A, N, f, D)).
    """
    out: dict[tuple[int, ...], list[_Set]] = {}
    for key, contacts in _assignments(n, total).items():
        out[key] = [
            (options[d - 1].dirs[contacts[:, j]], options[d - 1].funcs[contacts[:, j]]) for j, d in enumerate(key)
        ]
    return out


def _normals(group: list[_Set], extra: Array | None) -> Iterator[tuple[Array, Array]]:
    """Unit normals orthogonal to one face option per set (directions adding up to D - 1) that pass
    every set's supporting-face tests (and the ``extra`` tests (f, D)), in blocks.

    The sets are split into a prefix of D - 3 directions, whose 3-D orthogonal complement is built
    once per combination (QR), and a suffix of two directions (one 2-D face or two edges) whose
    normal inside that complement is a cross product of 3-vectors. ``group`` is stacked over
    assignments of one pattern (see :func:`_grouped`). Yields (normals (K, D), assignment (K,)).
    Inside, 3-vectors are stored component-first, (3, ...), and tests functional-first, (f, ...),
    so that every reduction runs over a short leading axis of contiguous arrays.
    """
    dims = [s[0].shape[2] for s in group]
    ones = [i for i, d in enumerate(dims) if d == 1]
    twos = [i for i, d in enumerate(dims) if d == 2]
    if len(ones) >= 2:
        tail = ones[-2:]
    elif twos:
        tail = twos[-1:]
    else:  # only 3-D faces: the normal is the complement of everything
        tail = []
    hd, hf = _product([s for i, s in enumerate(group) if i not in tail])
    count, per = hd.shape[:2]
    pdirs = hd.reshape(count * per, *hd.shape[2:])
    pfuncs = hf.reshape(count * per, *hf.shape[2:])
    assign = np.repeat(np.arange(count), per)
    if extra is not None:
        pfuncs = np.concatenate([pfuncs, np.broadcast_to(extra, (pfuncs.shape[0], *extra.shape))], 1)
    if not tail:
        basis = _complement(pdirs)[:, 0]  # (N, D)
        tests = np.einsum("nd,nfd->nf", basis, pfuncs)
        pos = np.all(tests >= -VALID_REL, axis=1)
        neg = np.all(tests <= VALID_REL, axis=1)
        yield np.concatenate([basis[pos], -basis[neg]]), np.concatenate([assign[pos], assign[neg]])
        return
    suffix = [group[i] for i in tail]
    if len(suffix) == 2 and pdirs.shape[0] * suffix[0][0].shape[1] * suffix[1][0].shape[1] <= _DIRECT:
        suffix = [_product(suffix)]  # small: test every edge pair directly, no staged pruning
    per_block = max(1, _BLOCK // int(np.prod([s[0].shape[1] for s in suffix])))
    for start in range(0, pdirs.shape[0], per_block):
        block = slice(start, start + per_block)
        basis = _complement(pdirs[block])  # (Np, 3, D)
        pre = _project(basis, pfuncs[block])[..., None]  # (fp, 3, Np, 1) prefix tests
        rows = assign[block]
        if len(suffix) == 1:
            normals, which = _face_normals(basis, pre, suffix[0][0][rows], suffix[0][1][rows])
        else:
            (cd, cf), (dd, df) = suffix
            normals, which = _pair_normals(basis, pre, (cd[rows], cf[rows]), (dd[rows], df[rows]))
        yield normals, rows[which]


def _project(basis: Array, vectors: Array) -> Array:
    """Coordinates of per-prefix vectors (Np, [Ns,] f, D) in the prefix bases (Np, 3, D), laid out
    as (f, 3, Np[, Ns])."""
    np_, d = basis.shape[0], basis.shape[2]
    flat = vectors.reshape(np_, -1, d)
    coords = (basis @ _t(flat)).reshape(np_, 3, *vectors.shape[1:-1])  # (Np, 3, [Ns,] f)
    return np.ascontiguousarray(np.moveaxis(coords, (-1, 1), (0, 1)))


def _dot3(funcs: Array, y: Array) -> Array:
    """funcs (f, 3, ...) . y (3, ...) -> (f, ...)."""
    return funcs[:, 0] * y[0] + funcs[:, 1] * y[1] + funcs[:, 2] * y[2]


def _cross3(a: Array, b: Array) -> Array:
    """Cross product of component-first arrays (3, ...)."""
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _norm3(a: Array) -> Array:
    return np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def _face_normals(basis: Array, pre: Array, sdirs: Array, sfuncs: Array) -> tuple[Array, Array]:
    """Normals for a suffix of one 2-D face; sdirs (Np, Ns, 2, D), sfuncs (Np, Ns, f, D)."""
    c = _project(basis, sdirs)  # (2, 3, Np, Ns)
    y = _cross3(c[0], c[1])  # (3, Np, Ns)
    tmin, tmax = _bounds([_dot3(pre, y), _dot3(_project(basis, sfuncs), y)])
    scale = _norm3(c[0]) * _norm3(c[1])
    rows = np.broadcast_to(np.arange(basis.shape[0])[:, None], y.shape[1:])
    return _keep_valid(y, tmin, tmax, scale, basis, rows)


def _bounds(tests: list[Array]) -> tuple[Array, Array]:
    """Smallest and largest test value over the leading (functional) axes."""
    tmin = tests[0].min(axis=0)
    tmax = tests[0].max(axis=0)
    for t in tests[1:]:
        np.minimum(tmin, t.min(axis=0), out=tmin)
        np.maximum(tmax, t.max(axis=0), out=tmax)
    return tmin, tmax


def _keep_valid(
    y: Array, tmin: Array, tmax: Array, scale: Array, basis: Array, rows: np.ndarray
) -> tuple[Array, Array]:
    """Unit normals (K, D) of the y (3, ...) whose tests all hold for +y or for -y, and the prefix
    row of each; rows has y's trailing shape."""
    ynorm = _norm3(y)
    ok = ynorm > CANDIDATE_REL * scale
    tol = VALID_REL * ynorm
    pos = ok & (tmin >= -tol)
    neg = ok & (tmax <= tol)
    yk = np.concatenate([(y[:, pos] / ynorm[pos]).T, (-y[:, neg] / ynorm[neg]).T])
    which = np.concatenate([rows[pos], rows[neg]])
    return (yk[:, None, :] @ basis[which])[:, 0], which


def _plane_cones(g1: Array, g2: Array) -> tuple[np.ndarray, Array, Array]:
    """The cone {z in R^2 : g_k . z >= 0 for all k}, g_k = (g1[k], g2[k]) functional-first (f, ...).

    Returns (nonempty (...), start angle, width): the cone has a non-zero point iff all the g_k fit
    in a closed half-plane, i.e. the largest circular gap G between their angles is at least pi
    (``VALID_REL`` slack); it is then the arc of directions from ``start`` over ``width`` = G - pi.
    Zero functionals constrain nothing.
    """
    norm = np.hypot(g1, g2)
    ang = np.arctan2(g2, g1)
    strongest = np.take_along_axis(ang, norm.argmax(axis=0)[None], axis=0)
    ang = np.sort(np.where(norm > 0.0, ang, strongest), axis=0)
    gaps = np.concatenate([np.diff(ang, axis=0), (ang[0] + 2.0 * np.pi - ang[-1])[None]])
    at = gaps.argmax(axis=0)[None]
    gap = np.take_along_axis(gaps, at, axis=0)[0]
    last = np.take_along_axis(ang, at, axis=0)[0]  # the occupied arc ends here, then the gap
    return gap >= np.pi - VALID_REL, last - 0.5 * np.pi, gap - np.pi


def _pair_normals(basis: Array, pre: Array, first: _Set, second: _Set) -> tuple[Array, Array]:
    """Normals for a suffix of two edges, pruning in three steps.

    1. Inside the prefix complement the normal lies on the plane orthogonal to the first edge; a
       (prefix, first edge) pair whose tests leave no ray of that plane is dropped, the others
       keep the arc of allowed rays (see :func:`_plane_cones`).
    2. Each second edge cuts that plane along one line; only lines that meet the arc go on.
    3. Those candidates are tested in full (prefix, both edges).
    """
    (cd, cf), (dd, df) = first, second  # (Np, Nc, 1, D), (Np, Nc, f, D), ...
    c1 = _project(basis, cd)[0]  # (3, Np, Nc)
    c2 = _project(basis, dd)[0]  # (3, Np, Nd)
    cfun = _project(basis, cf)  # (fc, 3, Np, Nc)
    # an orthonormal right-handed basis (c1/|c1|, q1, q2): (q1, q2) spans the plane
    helper = np.zeros_like(c1)
    np.put_along_axis(helper, np.abs(c1).argmin(axis=0)[None], 1.0, axis=0)
    q1 = _cross3(c1, helper)
    q1 /= _norm3(q1)
    q2 = _cross3(c1 / _norm3(c1), q1)
    shape = (pre.shape[0], *c1.shape[1:])
    g1 = np.concatenate([np.broadcast_to(_dot3(pre, q1), shape), _dot3(cfun, q1)])
    g2 = np.concatenate([np.broadcast_to(_dot3(pre, q2), shape), _dot3(cfun, q2)])
    alive, start, width = _plane_cones(g1, g2)
    p_idx, c_idx = np.nonzero(alive)  # surviving (prefix, first edge)
    if p_idx.size == 0:
        return np.zeros((0, basis.shape[2])), np.zeros(0, dtype=np.intp)
    b = c2[:, p_idx]  # (3, S, Nd)
    # direction of c1 x c2 in (q1, q2) coordinates is (-c2.q2, c2.q1), up to |c1| > 0
    bq1 = (b * q1[:, p_idx, c_idx][:, :, None]).sum(axis=0)
    bq2 = (b * q2[:, p_idx, c_idx][:, :, None]).sum(axis=0)
    beta = np.arctan2(bq1, -bq2)
    lo, span = start[p_idx, c_idx][:, None], width[p_idx, c_idx][:, None] + _ARC_SLACK
    d1 = np.mod(beta - lo, 2.0 * np.pi)
    d2 = np.mod(beta + np.pi - lo, 2.0 * np.pi)
    near = (d1 <= span) | (d2 <= span) | (np.minimum(d1, d2) >= 2.0 * np.pi - _ARC_SLACK)
    near |= np.hypot(bq1, bq2) <= CANDIDATE_REL * _norm3(b)  # degenerate: let step 3 decide
    s_idx, d_idx = np.nonzero(near)
    if s_idx.size == 0:
        return np.zeros((0, basis.shape[2])), np.zeros(0, dtype=np.intp)
    pp, cc = p_idx[s_idx], c_idx[s_idx]
    a = c1[:, pp, cc]  # (3, K)
    bb = c2[:, pp, d_idx]
    y = _cross3(a, bb)  # (3, K)
    first_f = np.concatenate([pre[:, :, pp, 0], cfun[:, :, pp, cc]])  # (fp + fc, 3, K)
    dfun = _project(basis, df)[:, :, pp, d_idx]  # (fd, 3, K)
    tmin, tmax = _bounds([_dot3(first_f, y), _dot3(dfun, y)])
    return _keep_valid(y, tmin, tmax, _norm3(a) * _norm3(bb), basis, pp)


def facet_candidates(maps: Array, forces: Array, frames: Array) -> Iterator[Array]:
    """Unit candidate facet normals of the Minkowski-sum GWS, in blocks of shape (K, 6).

    Parameters
    ----------
    maps : (n, 6, 3) wrench maps of :func:`wrenches.wrench_maps`.
    forces : (n, m, 3) primitive force directions; frames : (n, 3, 3) pyramid bases.

    Every outward facet normal of sum_i conv(0, maps_i forces_ij) is among them: it is orthogonal to
    faces of the summands with directions adding up to 5 dimensions, and each of those faces
    supports its pyramid in that direction (tested up to ``VALID_REL``; this drops most of the
    combinations before the support function is evaluated).
    """
    options = list(_face_options(maps, forces, frames))
    for group in _grouped(options, maps.shape[0], 5).values():
        for normals, _ in _normals(group, None):
            yield normals


def minkowski_min_support(maps: Array, forces: Array, frames: Array, wrenches: Array, weights: Array) -> Array:
    """min over the facet candidates u of sum_i weights[c, i] * max(0, max_j u.wrenches[i, j]).

    Parameters
    ----------
    maps, forces, frames : geometry for the candidates (see :func:`facet_candidates`).
    wrenches : (n, m, 6) unit-magnitude primitive wrenches.
    weights : (c, n) non-negative per-contact magnitudes, one row per case.

    Returns
    -------
    (c,) the minima (inf if there is no candidate); equal to Q_LRW of each force-closure case,
    about 0 for a full-rank case that is not force closure.
    """
    n, m, _ = wrenches.shape
    flat = wrenches.reshape(n * m, 6).T
    best = np.full(weights.shape[0], np.inf)
    for u in facet_candidates(maps, forces, frames):
        if u.shape[0] == 0:
            continue
        support = np.maximum((u @ flat).reshape(-1, n, m).max(axis=2), 0.0)  # (K, n)
        best = np.minimum(best, (support @ weights.T).min(axis=0))
    return best


def _union_options(maps: Array, forces: Array, frames: Array, scales: Array) -> list[_Faces]:
    """Faces of the base polygons lifted to R^7 for the union GWS.

    A hyperplane u.x = t supports face F of s_i * base_i iff (u, t) is orthogonal to the lifted
    vertices (s_i w_ij, -1) of F; vertices, edges and the polygon give 1, 2 and 3 lifted
    directions. Tests: the face supports conv(0, F_i) in direction v = maps_i^T u (vertex j:
    v.(F_j+-1 - F_j) <= 0 and v.F_j >= 0; edge: the same at its two ends; polygon: v.e1 >= 0).
    """
    n, m, _ = forces.shape
    prev = np.roll(forces, 1, axis=1)
    nxt = np.roll(forces, -1, axis=1)
    nxt2 = np.roll(forces, -2, axis=1)
    w = np.einsum("idk,ijk->ijd", maps, forces) * scales[:, None, None]
    lifted = np.concatenate([w, -np.ones((n, m, 1))], axis=2)  # (n, m, 7)

    def lift(x: Array) -> Array:
        y = np.einsum("idk,iabk->iabd", maps, x)
        return _unit_rows(np.concatenate([y, np.zeros((*y.shape[:3], 1))], axis=3))

    vert_f = lift(np.stack([prev - forces, nxt - forces, -forces], axis=2) * -1.0)
    vert = _Faces(lifted[:, :, None, :], vert_f)
    edge_dirs = np.stack([lifted, np.roll(lifted, -1, axis=1)], axis=2)
    edge_f = lift(np.stack([forces - prev, nxt - nxt2, forces], axis=2))
    edge = _Faces(edge_dirs, edge_f)
    poly_dirs = lifted[:, None, :3, :]  # three base vertices span the lifted polygon
    poly_f = lift(frames[:, None, None, 0, :])
    return [vert, edge, _Faces(poly_dirs, poly_f)]


def union_min_support(maps: Array, forces: Array, frames: Array, cases: list[Array]) -> list[float]:
    """min over the union-GWS facet candidates of h'(u) = max(0, max_ij s_i u.w_ij) for each case.

    ``cases`` holds one (n,) array of primitive magnitudes s_i >= 0 per case (0 drops a contact);
    all cases run as one batch. Exact Q'_LRW of every case that is force closure.
    """
    extra = np.zeros((1, 7))
    extra[0, 6] = 1.0  # t >= 0: the facet lies on the far side of the origin
    merged: dict[tuple[int, ...], list[list[_Set]]] = {}
    tags: dict[tuple[int, ...], list[Array]] = {}
    points = []
    for c, scales in enumerate(cases):
        act = scales > 0.0
        options = _union_options(maps[act], forces[act], frames[act], scales[act])
        w = np.einsum("idk,ijk->ijd", maps[act], forces[act]) * scales[act, None, None]
        points.append(w.reshape(-1, 6).T)
        for key, group in _grouped(options, int(act.sum()), 6).items():
            merged.setdefault(key, []).append(group)
            tags.setdefault(key, []).append(np.full(group[0][0].shape[0], c))
    best = [np.inf] * len(cases)
    for key, groups in merged.items():
        tag = np.concatenate(tags[key])
        group = [
            (np.concatenate([g[j][0] for g in groups]), np.concatenate([g[j][1] for g in groups]))
            for j in range(len(key))
        ]
        for u7, which in _normals(group, extra):
            u = u7[:, :6]
            norm = np.linalg.norm(u, axis=1)
            keep = norm > 0.0
            u, case = u[keep] / norm[keep, None], tag[which[keep]]
            for c in range(len(cases)):
                uc = u[case == c]
                if uc.shape[0]:
                    value = float(np.maximum((uc @ points[c]).max(axis=1), 0.0).min())
                    best[c] = min(best[c], value)
    return best


# ---------------------------------------------------------------------------- fast entry point


def _full_rank(points: Array) -> bool:
    """True when the (N, 6) primitive wrenches span R^6 (``RANK_REL``)."""
    if points.shape[0] < 6:
        return False
    sv = np.linalg.svd(points, compute_uv=False)
    return bool(sv[0] > 0.0 and sv[-1] > RANK_REL * sv[0])


def grasp_quality(
    positions: Array,
    axes: Array,
    mu: float,
    m: int,
    rho: float = 1.0,
    reference: Array | None = None,
    magnitudes: Array | None = None,
    tangents: Array | None = None,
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

    Returns
    -------
    GraspQuality; a case that is not force closure has both values 0.
    """
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    n = positions.shape[0]
    ref = np.zeros(3) if reference is None else np.asarray(reference, dtype=float).reshape(3)
    frames = pyramid_frames(np.asarray(axes, dtype=float).reshape(n, 3), tangents)
    forces = pyramid_forces(frames, mu, m)
    maps = wrench_maps(positions, ref, rho)
    wrenches = primitive_wrenches(maps, forces)

    cases = [np.ones(n)]
    if magnitudes is not None:
        cases.append(np.asarray(magnitudes, dtype=float).reshape(n))
    weights = np.stack(cases)
    ranked = [_full_rank(wrenches[w > 0.0].reshape(-1, 6)) for w in weights]
    mink = np.zeros(len(cases))
    if any(ranked):
        # one candidate set serves every case: scaling a summand keeps its faces and normal fan
        mink = minkowski_min_support(maps, forces, frames, wrenches, weights)
    closed = []
    for w, full, q in zip(weights, ranked, mink, strict=True):
        threshold = FORCE_CLOSURE_REL * float(np.abs(w).max(initial=0.0)) * _largest(wrenches)
        closed.append(bool(full and q > threshold))
    union = [0.0] * len(cases)
    if any(closed):
        wanted = [w if c else np.zeros(n) for w, c in zip(weights, closed, strict=True)]
        union = union_min_support(maps, forces, frames, wanted)
    results = [
        CaseQuality(q_lrw=float(q), q_lrw_sum=float(u), force_closure=True)
        if c
        else CaseQuality(q_lrw=0.0, q_lrw_sum=0.0, force_closure=False)
        for q, u, c in zip(mink, union, closed, strict=True)
    ]
    return GraspQuality(unit=results[0], measured=results[1] if magnitudes is not None else None)


def _largest(wrenches: Array) -> float:
    return float(np.linalg.norm(wrenches, axis=-1).max(initial=0.0))
