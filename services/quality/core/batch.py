"""Score many grasps in one call: arrays in, a structured array out (``batch_quality``).

For grasp planners that score thousands of candidates: the compiled core runs the whole batch
without returning to Python per grasp, releases the GIL, and ``workers`` threads share a batch.
Each grasp gets exactly the values ``grasp_quality`` gives it (the same compiled code); a grasp
that cannot be scored gets a status and NaN values, never an exception.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import inner_hull
from .jit import kernel
from .lrw import RETRIED, SEARCHED_Q, SEARCHED_Q_SUM, VALUES, _core_in, wanted_bits
from .tolerances import ZERO_FORCE_REL

#: per-grasp status: scored; the input of this grasp is unusable (non-finite numbers, mu < 0 or
#: not finite, no contacts, a contact with neither force nor normal, a tangent along the axis);
#: the hull failed and the search is out of reach (more than ``SEARCH_MAX_CONTACTS`` contacts)
OK, INVALID, UNRESOLVED = 0, 1, 2
CASES = ("unit", "measured")
#: the values of one magnitude case: NaN when not asked for or not computed
CASE_DTYPE = np.dtype([("q_lrw", np.float64), ("q_lrw_sum", np.float64), ("force_closure", np.bool_)])
#: one record per grasp; ``fallback`` holds the bits ``lrw.RETRIED``, ``lrw.SEARCHED_Q`` and
#: ``lrw.SEARCHED_Q_SUM`` of either case (how the values were found, for benchmarks and tests)
DTYPE = np.dtype([("status", np.int8), ("unit", CASE_DTYPE), ("measured", CASE_DTYPE), ("fallback", np.uint8)])
MAX_EDGES = 64

__all__ = [
    "CASES", "CASE_DTYPE", "DTYPE", "INVALID", "OK", "RETRIED", "SEARCHED_Q", "SEARCHED_Q_SUM", "UNRESOLVED",
    "batch_quality",
]  # fmt: skip


@kernel
def _run(positions, axes, tangents, weights, counts, rows, mu, m, rho, reference, wanted, max_points, lo, hi, out):
    """Score grasps lo..hi-1 into ``out`` (B, 2, 4): q, q_sum, closed, fallbacks per case, and
    ``counts`` becomes -1 for an unresolved grasp. rows[b, c]: case c is scored for grasp b. One
    hull workspace serves every grasp of the range (``inner_hull.workspace``)."""
    work = inner_hull.workspace(max(max_points, 0))
    directions = np.empty((2, 2, 6))  # the minimisers, not kept here: one scratch for every grasp
    for b in range(lo, hi):
        k = counts[b]
        if k <= 0:
            continue
        ncase = 0
        for c in range(2):
            ncase += rows[b, c]
        if ncase == 0:
            continue
        w = np.empty((ncase, k))
        a = 0
        for c in range(2):
            if rows[b, c]:
                w[a] = weights[b, c, :k]
                a += 1
        q, q_sum, closed, unresolved, fallbacks, work = _core_in(
            work, np.ascontiguousarray(positions[b, :k]), np.ascontiguousarray(axes[b, :k]),
            np.ascontiguousarray(tangents[b, :k]), mu[b], m, rho, np.ascontiguousarray(reference[b]), w,
            max_points, wanted, directions[:ncase],
        )  # fmt: skip
        a = 0
        for c in range(2):
            if rows[b, c]:
                if unresolved[a]:
                    counts[b] = -1
                out[b, c, 0], out[b, c, 1] = q[a], q_sum[a]
                out[b, c, 2], out[b, c, 3] = 1.0 if closed[a] else 0.0, float(fallbacks[a])
                a += 1


def _real(x: ArrayLike, name: str, shape: tuple[int, ...]) -> NDArray[np.float64]:
    """``x`` as a C-contiguous float64 array of ``shape`` (-1: any size), or a ValueError naming it."""
    a = np.asarray(x)
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{name}: expected real numbers, got dtype {a.dtype}")
    if a.ndim != len(shape) or any(want not in (-1, got) for want, got in zip(shape, a.shape, strict=True)):
        want = ", ".join("_" if s < 0 else str(s) for s in shape)
        raise ValueError(f"{name}: expected shape ({want}), got {a.shape}")
    return np.ascontiguousarray(a, dtype=np.float64)


def _per_grasp(x: ArrayLike, name: str, size: int) -> NDArray[np.float64]:
    """A scalar or (B,) array as (B,) floats."""
    a = np.asarray(x)
    if a.ndim == 0:
        a = np.full(size, a)
    return _real(a, name, (size,))


def batch_quality(
    positions: ArrayLike,
    forces: ArrayLike,
    mu: ArrayLike,
    m: int,
    *,
    normals: ArrayLike | None = None,
    tangents: ArrayLike | None = None,
    mask: ArrayLike | None = None,
    rho: float = 1.0,
    reference: ArrayLike | None = None,
    values: tuple[str, ...] = VALUES,
    cases: tuple[str, ...] = CASES,
    workers: int = 1,
) -> NDArray[np.void]:
    """Q_LRW and Q'_LRW of B grasps of up to n contacts each, for case A (unit primitives) and
    case B (measured magnitudes), in one call.

    Parameters
    ----------
    positions : (B, n, 3) contact points (m).
    forces : (B, n, 3) contact forces (N). The pyramid axis is the force; a contact whose force is
        zero (at most ``ZERO_FORCE_REL`` times the grasp's largest) takes its axis from ``normals``
        and drops out of case B, as in ``evaluate``.
    mu : friction coefficient >= 0, a scalar or (B,) per grasp.
    m : pyramid edges, 3 to 64.
    normals : (B, n, 3) inward contact normals, or None; needed (non-zero, finite) only where a
        contact has no force.
    tangents : (B, n, 3) or None: e2 before orthogonalisation; a row with a NaN uses the default
        rule (docs/quality.md, Conventions).
    mask : (B, n) bool or None: True for the contacts a grasp has (grasps with fewer than n
        contacts); None: every contact. Masked rows may hold anything, NaN included.
    rho : torque scale (1/m), > 0.
    reference : (3,) or (B, 3) torque reference point (m), default the origin.
    values : which of "q_lrw", "q_lrw_sum" to compute; ("q_lrw_sum",) alone skips the Minkowski
        sum (force closure is then decided on the union; ``lrw._core``).
    cases : which of "unit", "measured" to compute.
    workers : threads sharing the batch (the compiled core releases the GIL).

    Returns
    -------
    (B,) structured array of ``DTYPE``: ``status`` (``OK``, ``INVALID``, ``UNRESOLVED``),
    ``unit`` and ``measured``, each with ``q_lrw``, ``q_lrw_sum`` (N, torque rows scaled by rho)
    and ``force_closure``, and ``fallback``. A value not asked for, of a grasp that is not
    ``OK``, or of case B where no contact has a force, is NaN with ``force_closure`` False; a
    case that is not force closure has the values 0. ``out["unit"]["q_lrw"]`` is a (B,) view.

    Raises
    ------
    ValueError for arrays of the wrong shape or dtype, m out of range, rho not > 0, an unknown
    value or case name, or workers < 1; never for one grasp's numbers.
    """
    pos = _real(positions, "positions", (-1, -1, 3))
    size, n = pos.shape[0], pos.shape[1]
    f = _real(forces, "forces", (size, n, 3))
    nrm = np.full((size, n, 3), np.nan) if normals is None else _real(normals, "normals", (size, n, 3))
    tan = np.full((size, n, 3), np.nan) if tangents is None else _real(tangents, "tangents", (size, n, 3))
    mus = _per_grasp(mu, "mu", size)
    if isinstance(m, bool) or not isinstance(m, int | np.integer) or not 3 <= m <= MAX_EDGES:
        raise ValueError(f"m: expected an integer from 3 to {MAX_EDGES}, got {m!r}")
    if isinstance(rho, bool) or not isinstance(rho, int | float) or not np.isfinite(rho) or not rho > 0:
        raise ValueError(f"rho: expected a finite number > 0, got {rho!r}")
    ref = np.zeros((size, 3)) if reference is None else np.asarray(reference)
    ref = _real(np.broadcast_to(ref, (size, 3)) if ref.shape == (3,) else ref, "reference", (size, 3))
    if mask is None:
        have = np.ones((size, n), np.bool_)
    else:
        have = np.asarray(mask)
        if have.dtype != np.bool_ or have.shape != (size, n):
            raise ValueError(f"mask: expected a bool array of shape ({size}, {n}), got {have.dtype} {have.shape}")
    wanted = wanted_bits(values)
    if isinstance(cases, str) or not cases or any(c not in CASES for c in cases):
        raise ValueError(f"cases: expected a non-empty selection of {', '.join(CASES)}, got {cases!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")

    if mask is not None:  # the contacts each grasp has, first and in their order
        order = np.argsort(~have, axis=1, kind="stable")
        have = np.take_along_axis(have, order, axis=1)
        pos, f, nrm, tan = (np.take_along_axis(a, order[:, :, None], axis=1) for a in (pos, f, nrm, tan))
    counts = have.sum(axis=1).astype(np.int64)
    with np.errstate(invalid="ignore", over="ignore"):
        mags = np.where(have, np.linalg.norm(f, axis=2), 0.0)
        has_force = have & (mags > 0.0) & (mags > ZERO_FORCE_REL * mags.max(axis=1, initial=0.0)[:, None])
        axes = np.where(has_force[:, :, None], f, nrm)
        axis_len = np.linalg.norm(axes, axis=2)
        e1 = axes / np.where(axis_len > 0.0, axis_len, 1.0)[:, :, None]
        tan_ok = cast("NDArray[np.bool_]", np.isfinite(tan).all(axis=2))
        across = tan - np.sum(tan * e1, axis=2, keepdims=True) * e1
        parallel = tan_ok & ~(np.linalg.norm(across, axis=2) > 1e-9 * np.linalg.norm(tan, axis=2))
    bad = ~np.isfinite(pos).all(axis=2) | ~np.isfinite(f).all(axis=2) | ~np.isfinite(axes).all(axis=2)
    bad |= ~(axis_len > 0.0) | parallel
    invalid = (
        (counts == 0) | ~np.isfinite(mus) | ~(mus >= 0.0) | ~np.isfinite(ref).all(axis=1) | (bad & have).any(axis=1)
    )
    counts[invalid] = 0
    tan = np.where(tan_ok[:, :, None], tan, np.nan)
    weights = np.ascontiguousarray(np.stack([np.ones((size, n)), np.where(has_force, mags, 0.0)], axis=1))
    rows = np.zeros((size, 2), np.bool_)
    rows[:, 0] = "unit" in cases
    rows[:, 1] = ("measured" in cases) & has_force.any(axis=1)
    axes = np.ascontiguousarray(np.where(have[:, :, None], axes, 1.0))
    pos = np.ascontiguousarray(np.where(have[:, :, None], pos, 0.0))
    tan = np.ascontiguousarray(tan)

    raw = np.full((size, 2, 4), np.nan)
    args = (pos, axes, tan, weights, counts, rows, mus, int(m), float(rho), ref, wanted, inner_hull.MAX_POINTS)
    if workers == 1 or size < 2:
        _run(*args, 0, size, raw)
    else:  # chunks small enough that a slow grasp does not leave a worker idle
        step = max(1, min(256, size // (8 * workers)))
        with ThreadPoolExecutor(max_workers=workers) as pool:
            for done in [pool.submit(_run, *args, lo, min(lo + step, size), raw) for lo in range(0, size, step)]:
                done.result()

    out = np.zeros(size, DTYPE)
    out["status"] = np.where(invalid, INVALID, np.where(counts < 0, UNRESOLVED, OK))
    scored = (out["status"] == OK)[:, None] & rows
    fallback = np.zeros(size, np.uint8)
    for c, name in enumerate(CASES):
        ok = scored[:, c]
        out[name]["q_lrw"] = np.where(ok, raw[:, c, 0], np.nan)
        out[name]["q_lrw_sum"] = np.where(ok, raw[:, c, 1], np.nan)
        out[name]["force_closure"] = ok & (raw[:, c, 2] == 1.0)
        fallback |= np.where(ok, np.nan_to_num(raw[:, c, 3]), 0).astype(np.uint8)
    out["fallback"] = fallback
    return out
