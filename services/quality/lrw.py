"""Exact Q_LRW (Minkowski-sum GWS, each force <= 1) and Q'_LRW (union GWS, sum of forces <= 1).

Q_LRW: every facet of P = C_1 + ... + C_n (C_i = conv(0, w_i1..w_im)) is a sum of faces of the C_i
whose direction spaces add up to 5 dimensions, so its normal is orthogonal to five face directions.
We generate those normals ("facet candidates", by a compiled pruned search in ``search.py``),
keep the ones whose faces really support their pyramids in that direction, and take the minimum
of the support function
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
from dataclasses import dataclass

import numpy as np

from . import search
from .tolerances import CANDIDATE_REL, FORCE_CLOSURE_REL, RANK_REL, VALID_REL
from .wrenches import Array, primitive_wrenches, pyramid_forces, pyramid_frames, wrench_maps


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


@functools.lru_cache(maxsize=64)
def _assignments(n: int, total: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Face dimensions per contact (each 0..3) adding up to ``total``, as search levels: for each
    assignment the contacts with a non-zero dimension, by decreasing dimension (so the last level
    is an edge whenever one is used). Returns (contacts (A, L), dimensions (A, L), levels (A,))."""
    rows = []
    for dims in itertools.product(range(4), repeat=n):
        if sum(dims) == total:
            order = sorted((i for i in range(n) if dims[i]), key=lambda i: -dims[i])
            rows.append((order, [dims[i] for i in order]))
    width = max((len(order) for order, _ in rows), default=1)
    contacts = np.zeros((len(rows), width), dtype=np.int64)
    levels_dim = np.zeros((len(rows), width), dtype=np.int64)
    levels = np.zeros(len(rows), dtype=np.int64)
    for a, (order, chosen) in enumerate(rows):
        contacts[a, : len(order)] = order
        levels_dim[a, : len(chosen)] = chosen
        levels[a] = len(order)
    return contacts, levels_dim, levels


def _pack(options: list[_Faces], anchors: list[Array] | None) -> tuple[Array, Array, np.ndarray, Array]:
    """Face options of dimensions 1..3 padded into the search kernel's arrays (see search.py)."""
    n, dim = options[0].dirs.shape[0], options[0].dirs.shape[-1]
    width = max(o.dirs.shape[1] for o in options)
    nfunc = max(o.funcs.shape[2] for o in options)
    dirs = np.zeros((n, 3, width, 3, dim))
    funcs = np.zeros((n, 3, width, nfunc, dim))
    points = np.zeros((n, 3, width, dim))
    counts = np.zeros((n, 3), dtype=np.int64)
    for d, o in enumerate(options):
        k, nd, nf = o.dirs.shape[1], o.dirs.shape[2], o.funcs.shape[2]
        dirs[:, d, :k, :nd] = o.dirs
        funcs[:, d, :k, :nf] = o.funcs
        counts[:, d] = k
        if anchors is not None:
            points[:, d, :k] = anchors[d]
    return dirs, funcs, counts, points


def _minkowski_anchors(wrenches: Array) -> list[Array]:
    """One point of each face of :func:`_face_options`, in the same order: apex edges and side
    triangles hold the apex 0, base edge j holds w_j and the base w_0."""
    n, m, dim = wrenches.shape
    zero = np.zeros((n, m, dim))
    edges = np.concatenate([zero, wrenches], axis=1)
    faces = np.concatenate([zero, wrenches[:, :1]], axis=1)
    return [edges, faces, np.zeros((n, 1, dim))]


def _search(
    packed: tuple[Array, Array, np.ndarray, Array], extra: Array, mode: int, points: Array, weights: Array
) -> Array:
    """Run the compiled search (search.py) over every face assignment of the :func:`_pack`-ed
    options; returns the minima (C,)."""
    dirs, funcs, counts, face_points = packed
    n, dim = dirs.shape[0], dirs.shape[-1]
    lev_c, lev_d, lev_n = _assignments(n, dim - 1)
    best = np.full(weights.shape[0], np.inf)
    search.search(
        dirs, funcs, counts, face_points, lev_c, lev_d, lev_n, np.ascontiguousarray(extra, dtype=np.float64),
        mode, np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(weights, dtype=np.float64),
        VALID_REL, CANDIDATE_REL, search.SLACK, best,
    )  # fmt: skip
    return best


def minkowski_min_support(maps: Array, forces: Array, frames: Array, wrenches: Array, weights: Array) -> Array:
    """min over the facet candidates u of sum_i weights[c, i] * max(0, max_j u.wrenches[i, j]).

    Parameters
    ----------
    maps : (n, 6, 3) wrench maps of :func:`wrenches.wrench_maps`.
    forces : (n, m, 3) primitive force directions; frames : (n, 3, 3) pyramid bases.
    wrenches : (n, m, 6) unit-magnitude primitive wrenches.
    weights : (c, n) non-negative per-contact magnitudes, one row per case.

    Every outward facet normal of sum_i conv(0, w_ij) is orthogonal to faces of the summands with
    directions adding up to 5 dimensions, each supporting its pyramid in that direction (tested up
    to ``VALID_REL``); the face structure does not depend on the magnitudes, so one search serves
    every case.

    Returns
    -------
    (c,) the minima (inf if there is no candidate); equal to Q_LRW of each force-closure case,
    about 0 for a full-rank case that is not force closure.
    """
    options = list(_face_options(maps, forces, frames))
    packed = _pack(options, _minkowski_anchors(wrenches))
    best = _search(packed, np.zeros((0, 6)), search.MINKOWSKI, wrenches, weights)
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

    ``cases`` holds one (n,) array of primitive magnitudes s_i >= 0 per case (0 drops a contact).
    Exact Q'_LRW of every case that is force closure.
    """
    extra = np.zeros((1, 7))
    extra[0, 6] = 1.0  # t >= 0: the facet lies on the far side of the origin
    # the tests do not depend on the magnitudes: build the faces once at unit scale, then scale
    # the lifted directions (s_i w_ij, -1) of each case
    dirs, funcs, counts, face_points = _pack(_union_options(maps, forces, frames, np.ones(forces.shape[0])), None)
    unit = np.einsum("idk,ijk->ijd", maps, forces)
    best = []
    for scales in cases:
        act = np.flatnonzero(scales > 0.0)
        if act.size == 0:
            best.append(np.inf)
            continue
        scaled = dirs[act]
        scaled[..., :6] *= scales[act, None, None, None, None]
        packed = (scaled, funcs[act], counts[act], face_points[act])
        w = unit[act] * scales[act, None, None]
        value = _search(packed, extra, search.UNION, w.reshape(1, -1, 6), np.ones((1, 1)))
        best.append(float(value[0]))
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
