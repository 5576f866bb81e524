"""First-order slopes of Q_LRW and Q'_LRW from the facet that gives them (docs/quality.md, "Uncertainty").

Q = min over unit u of h(u), h the support function of the GWS. At the minimiser u* (the normal of
the facet nearest to the origin, which the core returns) the foot point Q u* is a convex
combination of the facet's support points: for the Minkowski sum, sum_i s_i sum_j lam_ij w_ij with
each finger's weights on its primitives at the top of u*.w_ij (and on the origin, where that top
is 0); for the union, sum lam_ij s_i w_ij over the primitives at the top. By the envelope theorem
the slope of Q along any input is then sum lam_ij u*.d(s_i w_ij), the facet held. That takes one
core call and a few small solves, where finite differences of the core take 12 n + 2 calls.

Where several weights give the foot point, the slopes are the same for all of them when they differ
only within a finger, and linear along a segment when they differ across two fingers along one
line (``_weights``): the slope one way is then the greatest over the segment, the other way the
least. Where they differ in more ways, the solve fails, or the core gave no minimiser, ``slopes``
returns None and the caller takes finite differences of the core, whose steeper side counts a
tie's larger slope. A facet that nearly ties with another is the caller's to see
(``uncertainty._kinked``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import nnls

from . import inner_hull
from .lrw import WANT_Q, WANT_Q_SUM, _core
from .wrenches import Array, as_rows, forces_of, frames_of

#: support points within TIE_REL * scale of the top at u* are on the facet (the facet's own
#: points tie to rounding, about 1e-15 of the scale)
TIE_REL = 1e-9
#: the simplex method's tolerance (relative to its largest number) and its cap on pivots
PIVOT_TOL = 1e-12
MAX_PIVOTS = 200
#: the facet's weights are taken when the solve is exact to FIT_REL * scale and none is below
#: -FIT_REL (a negative weight: the points found do not hold the foot point); singular values
#: below FIT_REL of the largest count as 0
FIT_REL = 1e-7


class Sides(NamedTuple):
    """One value's slopes at each end of its facet's weights (L = 1 or 2 ends): on the positions
    (L, n, 3), the forces one step up (L, n, 3) and down (L, n, 3), and mu up (L,) and down (L,)."""

    pos: Array
    force_up: Array
    force_down: Array
    mu_up: Array
    mu_down: Array

    def along(self, v_pos: Array, v_force: Array, v_mu: float) -> tuple[float, float]:
        """The slope along an input direction, one way (the greatest over the ends) and the other
        (the least)."""
        on_pos = np.einsum("lit,it->l", self.pos, v_pos)
        up = on_pos + np.einsum("lit,it->l", self.force_up, v_force) + self.mu_up * v_mu
        down = on_pos + np.einsum("lit,it->l", self.force_down, v_force) + self.mu_down * v_mu
        return float(up.max()), float(down.min())


class Slopes(NamedTuple):
    """d(case, model) / d input: g_pos (n, 3, 2, 2), g_force (n, 3, 2, 2), g_mu (2, 2), each the
    steeper side; base (2, 2): the values; sides: each scored value's ``Sides``."""

    g_pos: Array
    g_force: Array
    g_mu: Array
    base: Array
    sides: dict[tuple[int, int], Sides]


def _weights(
    columns: list[Array], groups: list[int], ngroups: int, foot: Array, scale: float, owners: list[int], forces: Array
) -> list[Array] | None:
    """Convex weights of ``columns`` (6-vectors) whose weighted sum is ``foot``, the weights of each
    group (``groups``: its index per column) summing to 1: one solution where the slopes do not
    depend on which, the two ends of the segment they run over where they do, None otherwise.

    A slope depends on the weights only through each finger's weighted force sum_j lam_ij f_ij
    (``owners``: the finger of each column, ``forces``: its unit force, 0 for the origin): every
    input of the error model moves a finger's primitives by one linear map (its wrench map, the
    cone's turn, mu, its magnitude). Other solutions that differ only within a finger (a pyramid's
    edges are affinely dependent: m = 4, a parallelogram) give the same slopes. Where they differ
    across fingers along one line (two contacts whose forces along the line between them make the
    same wrench, a facet holding both whole), the slopes are linear along a segment of solutions,
    whose ends (two small linear programs) give the least and the greatest."""
    a = np.zeros((6 + ngroups, len(columns)))
    for k, (col, g) in enumerate(zip(columns, groups, strict=True)):
        a[:6, k] = col
        a[6 + g, k] = 1.0
    b = np.concatenate([foot, np.ones(ngroups)])
    # rows in units of the scale, so the sums-to-one rows and the wrench rows weigh alike
    a[:6] /= scale
    b[:6] /= scale
    _, sv, vt = np.linalg.svd(a)
    rank = int(np.sum(sv > FIT_REL * sv[0]))
    lam = np.linalg.lstsq(a, b, rcond=FIT_REL)[0]
    if np.max(np.abs(a @ lam - b)) > FIT_REL:
        return None
    if rank == len(columns):
        return [lam] if lam.min() >= -FIT_REL else None
    null = vt[rank:]  # (k, K): the changes of the weights that keep the foot point
    sums = np.zeros((3 * (max(owners) + 1), len(columns)))  # each finger's weighted force
    for k, (i, f) in enumerate(zip(owners, forces, strict=True)):
        sums[3 * i : 3 * i + 3, k] = f
    _, cv, ct = np.linalg.svd(sums @ null.T)
    crossing = int(np.sum(cv > FIT_REL))
    if crossing == 0:
        return [lam]
    if crossing > 1:
        return None
    # a solution with no negative weight (nnls: exact where one exists), then the segment's ends
    # from it: the least and the greatest of the crossing coordinate ct[0] . x over x with
    # lam + null.T x >= 0
    start, residual = nnls(a, b)
    if residual > FIT_REL:
        return None
    shift = null @ (start - lam)
    room = np.maximum(lam + null.T @ shift, 0.0)
    ends = []
    for sign in (1.0, -1.0):
        x = _extreme(-null.T, room, sign * ct[0])
        if x is None:
            return None
        ends.append(lam + null.T @ (shift + x))
    return ends


def _extreme(g: Array, h: Array, w: Array) -> Array | None:
    """x maximising w . x subject to g x <= h, for h >= 0 (x = 0 is feasible): the simplex method on
    x = x+ - x- with a slack per row, Bland's rule (the smallest index enters and leaves, so
    degenerate pivots cannot cycle). None when unbounded or not done in ``MAX_PIVOTS``. For the few
    dozen numbers here scipy's ``linprog`` spent several times as long in its set-up
    (docs/performance.md); a test compares the two."""
    rows, k = g.shape
    t = np.zeros((rows + 1, 2 * k + rows + 1))
    t[:rows, :k], t[:rows, k : 2 * k], t[:rows, 2 * k : -1] = g, -g, np.eye(rows)
    t[:rows, -1] = h
    t[rows, :k], t[rows, k : 2 * k] = -w, w
    basis = np.arange(2 * k, 2 * k + rows)
    tol = PIVOT_TOL * max(1.0, float(np.max(np.abs(t))))
    for _ in range(MAX_PIVOTS):
        entering = np.flatnonzero(t[rows, :-1] < -tol)
        if len(entering) == 0:
            x = np.zeros(2 * k + rows)
            x[basis] = t[:rows, -1]
            return x[:k] - x[k : 2 * k]
        j = entering[0]
        column = t[:rows, j]
        able = np.flatnonzero(column > tol)
        if len(able) == 0:
            return None
        ratios = t[able, -1] / column[able]
        tied = able[ratios <= ratios.min() + tol]
        i = tied[np.argmin(basis[tied])]
        t[i] /= t[i, j]
        others = np.arange(rows + 1) != i
        t[others] -= np.outer(t[others, j], t[i])
        basis[i] = j
    return None


def _facet(s: Array, wrenches: Array, unit: Array, u: Array, value: float, minkowski: bool) -> list[Array] | None:
    """(n, m) weights lam_ij of the facet at ``u`` (0 off it): one, the ends of a segment, or None
    (``_weights``).

    s (n,) the case's weights, wrenches (n, m, 6) unit primitives of the unit forces ``unit``
    (n, m, 3), value the case's Q or Q'."""
    n, m = wrenches.shape[0], wrenches.shape[1]
    scaled = s[:, None, None] * wrenches
    dots = scaled @ u  # (n, m)
    scale = (
        float(np.sum(s * np.max(np.linalg.norm(wrenches, axis=2), axis=1)))
        if minkowski
        else float(np.max(np.linalg.norm(scaled, axis=2)))
    )
    tol = TIE_REL * scale
    columns: list[Array] = []
    groups: list[int] = []
    where: list[tuple[int, int]] = []
    ngroups = 0
    if minkowski:
        for i in range(n):
            if s[i] <= 0.0:
                continue  # no force: the finger adds nothing
            top = max(0.0, float(dots[i].max()))
            for j in range(m):
                if dots[i, j] >= top - tol:
                    columns.append(scaled[i, j])
                    groups.append(ngroups)
                    where.append((i, j))
            if top <= tol:  # the finger's origin is on the facet too
                columns.append(np.zeros(6))
                groups.append(ngroups)
                where.append((i, -1))
            ngroups += 1
    else:
        top = float(dots.max())
        for i in range(n):
            for j in range(m):
                if s[i] > 0.0 and dots[i, j] >= top - tol:
                    columns.append(scaled[i, j])
                    groups.append(0)
                    where.append((i, j))
        ngroups = 1
    owners = [i for i, _ in where]
    forces = np.array([unit[i, j] if j >= 0 else np.zeros(3) for i, j in where])
    found = _weights(columns, groups, ngroups, value * u, scale, owners, forces)
    if found is None:
        return None
    out = np.zeros((len(found), n, m))
    for e, lam in enumerate(found):
        for (i, j), x in zip(where, lam, strict=True):
            if j >= 0:
                out[e, i, j] = x
    return list(out)


def slopes(
    positions: Array,
    forces: Array,
    has: NDArray[np.bool_],
    measured: bool,
    mu: float,
    edges: int,
    rho: float,
    reference: Array,
    tangents: Array | None,
    steps: tuple[Array, float],
) -> Slopes | None:
    """Slopes of (case, model) of ``uncertainty.first_order``'s inputs, or None (module doc).

    forces (n, 3): each contact's force (``has``), or its unit axis (no force); measured: case B is
    scored (weights |f_i| where ``has``, else 0). steps: (h_force (n,), h_mu), the finite-difference
    steps of the pyramid (its basis and edges are not linear in the force and mu); each slope there
    is the steeper of its two sides, as for the core. The measured row is NaN when not scored."""
    n = positions.shape[0]
    sizes = np.linalg.norm(forces, axis=1)
    weights = np.ones((2 if measured else 1, n))
    if measured:
        weights[1] = np.where(has, sizes, 0.0)
    ts = as_rows(tangents, n)
    ref = np.ascontiguousarray(reference, dtype=np.float64).reshape(3)
    q, q_sum, closed, unresolved, _, found = _core(
        positions, forces, ts, float(mu), int(edges), float(rho), ref, weights, inner_hull.MAX_POINTS,
        WANT_Q | WANT_Q_SUM,
    )  # fmt: skip
    if unresolved.any():
        return None
    h_force, h_mu = steps
    unit = forces_of(frames_of(forces, ts), mu, edges)  # (n, m, 3)
    arms = positions - ref
    torques = rho * np.cross(arms[:, None, :], unit)
    wrenches = np.concatenate([unit, torques], axis=2)  # (n, m, 6)
    # the pyramid one step either way along each force axis (rows 2 (3 i + d) up, + 1 down), and in mu
    moved = np.repeat(forces, 6, axis=0).reshape(n, 3, 2, 3)
    for d in range(3):
        moved[:, d, 0, d] += h_force
        moved[:, d, 1, d] -= h_force
    moved = np.ascontiguousarray(moved.reshape(6 * n, 3))
    turned = forces_of(frames_of(moved, np.repeat(ts, 6, axis=0)), mu, edges).reshape(n, 3, 2, -1, 3)
    resized = np.linalg.norm(moved, axis=1).reshape(n, 3, 2)
    frames = frames_of(forces, ts)
    by_mu = np.stack([forces_of(frames, mu + h_mu, edges), forces_of(frames, mu - h_mu, edges)])  # (2, n, m, 3)
    g_pos = np.full((n, 3, 2, 2), np.nan)
    g_force = np.full((n, 3, 2, 2), np.nan)
    g_mu = np.full((2, 2), np.nan)
    base = np.full((2, 2), np.nan)
    sides: dict[tuple[int, int], Sides] = {}
    for c in range(weights.shape[0]):
        base[c] = q[c], q_sum[c]
        s = weights[c]
        if not closed[c]:
            g_pos[:, :, c], g_force[:, :, c], g_mu[c] = 0.0, 0.0, 0.0
            continue
        for k, value in enumerate((q[c], q_sum[c])):
            u = found[c, k]
            if not np.isfinite(u).all():
                return None
            ends = _facet(s, wrenches, unit, u, float(value), minkowski=k == 0)
            if ends is None:
                return None
            lam = np.stack(ends)  # (L, n, m)
            # u.(s_i w_ij) = s_i f_ij . g_i with g_i = u_f + rho u_t x r_i
            g = u[:3] + rho * np.cross(u[3:], arms)  # (n, 3)
            here = np.einsum("lij,ij->li", lam, s[:, None] * np.einsum("ijt,it->ij", unit, g))  # (L, n)
            # the slope one way is the greatest over the weights, the other way the least
            # (``_weights``), and of the two the steeper is taken, as for finite differences
            # a contact moved by dp turns each torque by rho dp x f: the slope rho sum_j lam s f x u_t
            pos = rho * np.einsum("lij,i,ijt->lit", lam, s, np.cross(unit, u[3:]))
            g_pos[:, :, c, k] = steeper(pos.max(axis=0), pos.min(axis=0))
            sized = resized if c == 1 else np.ones_like(resized)
            sized = np.where(np.logical_or(has[:, None, None], c == 0), sized, 0.0)
            there = sized[..., None] * np.einsum("idsjt,it->idsj", turned, g)  # (n, 3, 2, m)
            change = np.einsum("lij,idsj->lids", lam, there) - here[:, :, None, None]
            forward, backward = change[..., 0] / h_force[:, None], -change[..., 1] / h_force[:, None]
            g_force[:, :, c, k] = steeper(forward.max(axis=0), backward.min(axis=0))
            along = np.einsum("lij,i,aijt,it->la", lam, s, by_mu, g) - here.sum(axis=1)[:, None]
            g_mu[c, k] = steeper((along[:, 0] / h_mu).max(), (-along[:, 1] / h_mu).min())
            sides[c, k] = Sides(pos, forward, backward, along[:, 0] / h_mu, -along[:, 1] / h_mu)
    return Slopes(g_pos, g_force, g_mu, base, sides)


def steeper(forward: Array, backward: Array) -> Array:
    """Of each slope's two sides, the steeper (the conservative slope where the sides differ)."""
    return np.where(np.abs(forward) >= np.abs(backward), forward, backward)
