"""How sure a Q is: the error model, a guaranteed lower bound, a first-order sigma, a Monte Carlo block.

Every error of the model is an RMS (one standard deviation; for a vector, of its length); its
bound is ``k`` (default 3) times that RMS. The formulas are in docs/quality.md, "Uncertainty".

* ``lower_bounds``: moving every primitive wrench of finger i by at most delta_i changes the union
  GWS's Q' by at most max_i delta_i and the Minkowski sum's Q by at most sum_i delta_i (both are
  minima over unit u of support functions, and each finger's term of h(u) moves by at most
  delta_i). ``deltas`` bounds delta_i from the position, direction, magnitude, friction and
  reference errors, so q_lo = max(0, Q - sum delta) (or Q' - max delta) holds for every error
  inside the bounds. Cheap (numpy on n rows), for every set.
* ``first_order``: sigma from the gradient of Q, from the facet of Q's minimiser
  (``sensitivity.py``: one core call, two more per value to see a facet that nearly ties), or,
  where that does not settle it, by finite differences of the core, one step each way per input,
  each input's slope the steeper of the two, so a kink (facets that nearly tie) counts its larger
  side (12 n + 2 core calls). For the decimated rate, not every set.
* ``monte_carlo``: N perturbed grasps (Gaussian errors clipped to their bounds, so every sample
  lies inside them and above q_lo): mean, std, a distribution-free q05 (the sample minimum for
  N = 59) and the probability of force closure with its Wilson interval. ``Draws`` keeps the
  standard normal draws for a window of time so the band does not flicker.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import binom, binomtest

from . import inner_hull
from .batch import _run
from .jit import kernel
from .lrw import VALUES, GraspQuality, QualityError, grasp_quality, wanted_bits
from .sensitivity import Slopes, slopes, steeper
from .wrenches import Array, as_rows

CASES = ("unit", "measured")
MODELS = ("q_lrw", "q_lrw_sum")
#: the nice value of the Monte Carlo block's thread (``Decimated``) and process (services/quality/band.py)
BAND_NICE = 10
#: a value's change one step either way along its gradient may differ from its facet's slopes by
#: this much (relative) before another facet is taken to take over within the step (``_kinked``)
KINK_REL = 1e-3
#: the default-rule pyramid basis switches its helper axis at |e1_x| = 0.9 (wrenches.py)
_SWITCH = 0.9


@dataclass(frozen=True)
class ErrorModel:
    """One rig's measurement errors (RMS) and the Monte Carlo settings; docs/quality.md has the sources."""

    force_noise: float = 0.02  # N per axis: the simulated rig's OptoForce noise (scenario noise.force)
    gain: float = 0.05  # relative gain error per sensor (calibration; an assumption, no data sheet figure)
    dome: float = 0.002  # m: contact position on the dome (the paper: "precise only close to the tip")
    kinematics: float = 0.001  # m: fingertip position from the forward kinematics (joint offsets)
    direction_deg: float = 3.0  # deg: force direction (sensor axes, mount and joint orientation)
    tracker_position: float = 0.0008  # m: Fastrak static accuracy, 0.8 mm RMS (Polhemus spec)
    tracker_orientation_deg: float = 0.15  # deg: Fastrak static accuracy, 0.15 deg RMS
    reference: float = 0.0  # m: the torque reference point (0: a fixed point of the object frame)
    dmu: float = 0.05  # friction coefficient: mu +- dmu
    k: float = 3.0  # bounds (q_lo, and the clipping of the Monte Carlo draws) are k times the RMS
    rate: float = 20.0  # Hz: Monte Carlo blocks (0: none)
    samples: int = 59  # perturbed grasps per block (59: min is a 95 % lower bound on the 5 % quantile)
    window: float = 1.0  # s the same perturbations are reused
    enabled: bool = True  # q_lo on every set, and the Monte Carlo blocks

    def to_map(self) -> dict[str, Any]:
        return asdict(self)

    def updated(self, changes: Any, where: str = "uncertainty") -> ErrorModel:
        """A copy with ``changes`` (a map) applied; ValueError names the bad field."""
        if not isinstance(changes, Mapping):
            raise ValueError(f'{where}: expected a map such as {{"force_noise": 0.03}}')
        known = [f.name for f in fields(self)]
        unknown = sorted(set(changes) - set(known))
        if unknown:
            raise ValueError(f"{where}.{unknown[0]}: unknown field (known: {', '.join(known)})")
        out: dict[str, Any] = {}
        for name, value in changes.items():
            field_name = f"{where}.{name}"
            if name == "enabled":
                if not isinstance(value, bool):
                    raise ValueError(f"{field_name}: expected true or false, got {value!r}")
            elif name == "samples":
                if isinstance(value, bool) or not isinstance(value, int) or not 2 <= value <= 10_000:
                    raise ValueError(f"{field_name}: expected an integer from 2 to 10000, got {value!r}")
            else:
                ok = not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)
                low_ok = ok and (value > 0 if name in ("k", "window") else value >= 0)
                if not low_ok or (name == "rate" and value > 1000):
                    limit = "> 0" if name in ("k", "window") else ">= 0"
                    top = " and <= 1000" if name == "rate" else ""
                    raise ValueError(f"{field_name}: expected a finite number {limit}{top}, got {value!r}")
                value = float(value)
            out[name] = value
        return replace(self, **out)


def model_of(value: Any, where: str = "uncertainty") -> ErrorModel:
    """The defaults updated with a map (None: the defaults)."""
    return ErrorModel() if value is None else ErrorModel().updated(value, where)


# ---------------------------------------------------------------------------- the bound


def _unit_rows(x: Array) -> Array:
    return x / np.linalg.norm(x, axis=1)[:, None]


def deltas(
    positions: Array,
    axes: Array,
    magnitudes: Array | None,
    mu: float,
    edges: int,
    rho: float,
    reference: Array,
    model: ErrorModel,
    dome_radius: float = 0.0,
    receivers: Array | None = None,
    tangents: Array | None = None,
) -> tuple[list[float], list[float] | None]:
    """delta_i of the unit case and (with ``magnitudes``) of the measured case, n values each.

    positions (n, 3), axes (n, 3) (the force or the inward normal), magnitudes (n,) |f_i| (0: the
    contact has no force: only its direction error applies); ``dome_radius``: a direction error
    also moves the contact over the dome (0 when the positions are given, as for ``evaluate``);
    ``receivers`` (r, 3): origins of the tracked receivers in the object frame (default one, at
    the origin), each one's errors moving the hand as a rigid body about it; tangents as for
    ``grasp_quality`` (NaN rows: the default rule). Formulas: docs/quality.md, "Uncertainty".
    The per-contact part is compiled (``_deltas``): in plain Python it was most of the band's
    cost on a 1 kHz set.
    """
    points = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1, 3)
    n = points.shape[0]
    rcv = _ORIGIN if receivers is None else np.ascontiguousarray(receivers, dtype=np.float64).reshape(-1, 3)
    settings = _settings(model, float(mu), int(edges), float(rho), float(dome_radius), rcv.shape[0])
    sizes = np.zeros(n) if magnitudes is None else np.ascontiguousarray(magnitudes, dtype=np.float64).reshape(n)
    ts = _NO_TANGENTS if tangents is None else np.ascontiguousarray(tangents, dtype=np.float64).reshape(n, 3)
    out = _deltas(
        points, np.ascontiguousarray(axes, dtype=np.float64).reshape(n, 3), sizes, ts, rcv,
        np.ascontiguousarray(reference, dtype=np.float64).reshape(3), settings,
    )  # fmt: skip
    return out[:, 0].tolist(), (None if magnitudes is None else out[:, 1].tolist())


# shared, never written (a read-only array would be one more type for numba to compile for)
_ORIGIN = np.zeros((1, 3))  # the one receiver's origin by default
_NO_TANGENTS = np.zeros((0, 3))  # every contact on the default rule


@functools.lru_cache(maxsize=64)
def _settings(model: ErrorModel, mu: float, edges: int, rho: float, dome_radius: float, receivers: int) -> Array:
    """The per-grasp constants of ``_deltas`` (the same for every set while the params hold)."""
    k = model.k
    # friction: the cone half-angle theta = atan(mu) moves by at most d_theta
    theta, top = math.atan(mu), math.atan(mu + k * model.dmu)
    d_theta = max(top - theta, theta - math.atan(max(0.0, mu - k * model.dmu)))
    sin_top = math.sin(top)
    return np.array(
        [
            k * math.radians(model.tracker_orientation_deg),  # turn
            k * (model.dome + model.kinematics + model.reference + receivers * model.tracker_position),  # position
            sin_top,
            2.0 * sin_top * math.sin(math.pi / (2.0 * edges)),  # spin
            2.0 * math.sin(d_theta / 2.0),  # tilt
            k,
            math.sqrt(3.0) * model.force_noise,
            model.gain,
            k * math.radians(model.direction_deg),
            dome_radius,
            rho,
        ]
    )


@kernel
def _deltas(
    positions: Array, axes: Array, sizes: Array, tangents: Array, receivers: Array, ref: Array, settings: Array
) -> Array:
    """(n, 2): delta_i of the unit and of the measured case (``deltas``; settings as it packs them)."""
    turn, position, sin_top, spin, tilt, k, noise, gain, direction, dome_radius, rho = settings
    n, r = positions.shape[0], receivers.shape[0]
    out = np.zeros((n, 2))
    for i in range(n):
        s = sizes[i]
        # force error |dF| <= k (sqrt(3) noise + gain |F|), and the direction error it adds
        d_force = k * (noise + gain * s) if s > 0.0 else 0.0
        induced = (math.asin(d_force / s) if d_force < s else math.pi) if s > 0.0 else 0.0
        phi_sensor = min(direction + induced, math.pi)
        phi = min(phi_sensor + r * turn, math.pi)
        d1 = 2.0 * math.sin(phi / 2.0)  # how far the unit axis e1 can move
        # position: dome, kinematics, reference, the dome point moved by the sensor's direction
        # error, each receiver's translation and its rotation about the receiver
        lever = 0.0
        for c in range(r):
            lever += _dist(positions[i], receivers[c])
        d_pos = position + 2.0 * dome_radius * math.sin(phi_sensor / 2.0) + turn * lever
        # primitive forces: a rotation of the pyramid by <= phi plus a spin about the new axis,
        # which the m-fold symmetry keeps within pi/m (always valid), or, where the basis rule
        # cannot switch within the cone, the rule's own sensitivity: e2 = normalise(v) with
        # |dv| <= c d1 moves by <= 2 c d1 / |v| (c = 1 for e1 x a, 2 for a given tangent)
        a = axes[i]
        norm = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        e0, e1, e2 = a[0] / norm, a[1] / norm, a[2] / norm
        t = tangents[i] if tangents.shape[0] > 0 else axes[i]
        if tangents.shape[0] == 0 or not (math.isfinite(t[0]) and math.isfinite(t[1]) and math.isfinite(t[2])):
            switch = abs(abs(e0) - _SWITCH) <= d1
            v_len, factor = math.sqrt(max(0.0, 1.0 - (e1 if abs(e0) >= _SWITCH else e0) ** 2)), 1.0
        else:
            switch, factor = False, 2.0
            x, y, z = e1 * t[2] - e2 * t[1], e2 * t[0] - e0 * t[2], e0 * t[1] - e1 * t[0]
            v_len = math.sqrt(x * x + y * y + z * z) / math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
        d_f = d1 + spin
        if not switch and v_len > 0.0:
            d2 = min(2.0, 2.0 * factor * d1 / v_len)
            d_f = min(d_f, d1 + sin_top * math.sqrt(d2 * d2 + (d1 + d2) ** 2))
        d_f = min(d_f + tilt, 2.0)
        # wrench w = [f; rho r x f]: |dw| <= sqrt(df^2 + rho^2 (dr + |r| df)^2) for a unit f
        arm = _dist(positions[i], ref)
        du = math.sqrt(d_f * d_f + (rho * (d_pos + arm * d_f)) ** 2)
        out[i, 0] = du
        reach = math.sqrt(1.0 + (rho * (arm + d_pos)) ** 2)
        out[i, 1] = d_force * reach + s * du if s > 0.0 else 0.0
    return out


@kernel
def _dist(p: Array, q: Array) -> float:
    return math.sqrt((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 + (p[2] - q[2]) ** 2)


def lower_bounds(case: Mapping[str, Any], delta: Sequence[float]) -> dict[str, float]:
    """``{"q_lrw_lo", "q_lrw_sum_lo"}`` of one case (a ``CaseQuality.as_dict()``) and its deltas;
    0 where the case is not force closure (nothing is guaranteed)."""
    if not case["force_closure"] or len(delta) == 0:
        return {"q_lrw_lo": 0.0, "q_lrw_sum_lo": 0.0}
    return {
        "q_lrw_lo": max(0.0, float(case["q_lrw"]) - math.fsum(delta)),
        "q_lrw_sum_lo": max(0.0, float(case["q_lrw_sum"]) - max(delta)),
    }


# ---------------------------------------------------------------------------- perturbations


@dataclass
class Grasp:
    """What the perturbations act on: contacts in the object frame and the core's settings."""

    positions: Array  # (n, 3) m
    axes: Array  # (n, 3) force or inward normal
    magnitudes: Array | None  # (n,) |f_i|, None: unit case only
    mu: float
    edges: int
    rho: float
    reference: Array  # (3,)
    dome_radius: float = 0.0
    receivers: Array | None = None  # (r, 3), default one at the origin
    tangents: Array | None = None
    slots: NDArray[np.intp] | None = None  # (n,) which row of the draws each contact uses (a finger's index)

    def quality(
        self,
        positions: Array | None = None,
        axes: Array | None = None,
        magnitudes: Array | None = None,
        mu: float | None = None,
        reference: Array | None = None,
    ) -> GraspQuality:
        """The core's values for this grasp with any of its inputs replaced."""
        return grasp_quality(
            self.positions if positions is None else positions,
            self.axes if axes is None else axes,
            self.mu if mu is None else mu,
            self.edges,
            self.rho,
            self.reference if reference is None else reference,
            self.magnitudes if magnitudes is None else magnitudes,
            self.tangents,
        )


def _values(q: GraspQuality) -> Array:
    """(2, 3): per case, q_lrw, q_lrw_sum, force closure (the measured row NaN without it)."""
    out = np.full((2, 3), np.nan)
    for c, case in enumerate((q.unit, q.measured)):
        if case is not None:
            out[c] = (case.q_lrw, case.q_lrw_sum, float(case.force_closure))
    return out


def _many(
    grasp: Grasp, positions: Array, axes: Array, magnitudes: Array | None, mu: Array, reference: Array,
    cases: NDArray[np.bool_] | None = None, values: tuple[str, ...] = VALUES,
) -> Array:  # fmt: skip
    """(N, 2, 3) ``_values`` of N variants of ``grasp`` (positions, axes (N, n, 3), magnitudes (N, n)
    or None, mu (N,), reference (N, 3)): what ``grasp.quality`` gives each, from the same compiled
    code in one call that releases the GIL, so the Monte Carlo thread does not hold up the metrics.
    ``cases`` (N, 2): which cases to score of each (default: unit, and measured with magnitudes),
    ``values``: which values (as for ``grasp_quality``); those not scored are NaN."""
    size, n = positions.shape[0], positions.shape[1]
    weights = np.ones((size, 2, n))
    rows = np.zeros((size, 2), np.bool_)
    rows[:, 0] = True
    if magnitudes is not None:
        weights[:, 1] = magnitudes
        rows[:, 1] = True
    if cases is not None:
        rows &= cases
    tangents = np.ascontiguousarray(np.broadcast_to(as_rows(grasp.tangents, n), (size, n, 3)))
    counts = np.full(size, n, np.int64)
    raw = np.full((size, 2, 4), np.nan)
    _run(
        np.ascontiguousarray(positions, dtype=np.float64), np.ascontiguousarray(axes, dtype=np.float64), tangents,
        weights, counts, rows, np.ascontiguousarray(mu, dtype=np.float64), int(grasp.edges), float(grasp.rho),
        np.ascontiguousarray(reference, dtype=np.float64), wanted_bits(values), inner_hull.MAX_POINTS, 0, size, raw,
    )  # fmt: skip
    if (counts < 0).any():
        raise QualityError(f"the expanding hull failed for a perturbed grasp of {n} contacts")
    return raw[:, :, :3]


class Draws:
    """Standard normal draws for N perturbed grasps, kept for ``window`` s (and while the shape
    holds), so successive blocks see the same perturbations and the band does not flicker."""

    def __init__(self, seed: int = 0) -> None:
        self._rng = np.random.default_rng(seed)
        self._made = -math.inf
        self._key: tuple[int, int, int] = (0, 0, 0)
        self.z: dict[str, Array] = {}

    def get(
        self, samples: int, slots: int, receivers: int, window: float, now: float | None = None
    ) -> dict[str, Array]:
        now = time.monotonic() if now is None else now
        key = (samples, slots, receivers)
        if key != self._key or now - self._made >= window:
            g = self._rng.standard_normal
            self.z = {
                "dome": g((samples, slots, 3)),
                "kinematics": g((samples, slots, 3)),
                "noise": g((samples, slots, 3)),
                "gain": g((samples, slots)),
                "direction": g((samples, slots, 3)),
                "angle": g((samples, slots)),
                "shift": g((samples, receivers, 3)),
                "turn": g((samples, receivers, 3)),
                "reference": g((samples, 3)),
                "mu": g(samples),
            }
            self._key, self._made = key, now
        return self.z


def _clip(x: Array, rms: float, per_axis: float, k: float, vector: bool = True) -> Array:
    """``x`` standard normal scaled by ``per_axis`` and clipped to ``k rms``: each element, or
    with ``vector`` the length of each row of its last axis."""
    v = x * per_axis
    if not vector:
        return np.clip(v, -k * rms, k * rms)
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    bound = k * rms
    return np.where(length > bound, v * (bound / np.maximum(length, 1e-300)), v)


def _rotate(v: Array, w: Array) -> Array:
    """Each sample's rows of ``v`` (N, n, 3) turned by its rotation vector, a row of ``w`` (N, 3) (Rodrigues)."""
    angle = np.linalg.norm(w, axis=1)
    a = w / np.where(angle > 0.0, angle, 1.0)[:, None]  # a zero turn: a = 0, and v comes back as it was
    c, s = np.cos(angle)[:, None, None], np.sin(angle)[:, None, None]
    along = np.einsum("snk,sk->sn", v, a)[:, :, None] * a[:, None, :]
    return v * c + np.cross(a[:, None, :], v) * s + along * (1.0 - c)


def perturbed_all(
    grasp: Grasp, model: ErrorModel, z: Mapping[str, Array]
) -> tuple[Array, Array, Array | None, Array, Array]:
    """Every sample of the draws ``z`` applied to ``grasp``: positions, axes (N, n, 3), magnitudes
    (N, n) or None, mu (N,), reference (N, 3).

    In order: force noise and gain (on contacts with a force), a turn of the direction about an
    axis across it, the contact moved over the dome by that turn, dome and kinematics position
    errors, then each receiver's rigid error about its origin (rotation, translation); every
    error clipped to k times its RMS, as ``deltas`` assumes."""
    k, sq3 = model.k, math.sqrt(3.0)
    n = grasp.positions.shape[0]
    rows = np.arange(n) if grasp.slots is None else np.asarray(grasp.slots)
    e = _unit_rows(grasp.axes)
    s = np.zeros(n) if grasp.magnitudes is None else np.asarray(grasp.magnitudes, dtype=np.float64)
    has = s > 0.0
    force = (e * s[:, None])[None]
    noise = _clip(z["noise"][:, rows], sq3 * model.force_noise, model.force_noise, k)
    gain = _clip(z["gain"][:, rows], model.gain, model.gain, k, vector=False)
    force = np.where(has[None, :, None], force * (1.0 + gain)[:, :, None] + noise, force)
    size = np.linalg.norm(force, axis=2)
    axis = np.where((has & (size > 0.0))[:, :, None], force / np.maximum(size, 1e-300)[:, :, None], e)
    # a turn about a random axis across the direction, of an angle with the direction's RMS
    across = np.cross(axis, z["direction"][:, rows])
    across /= np.maximum(np.linalg.norm(across, axis=2), 1e-300)[:, :, None]
    rms = math.radians(model.direction_deg)
    angle = np.clip(np.abs(z["angle"][:, rows]) * rms, 0.0, k * rms)
    # turned by angle about ``across`` (a unit vector orthogonal to it): cos(angle) axis + sin(angle) (across x axis)
    new_axis = axis * np.cos(angle)[:, :, None] + np.cross(across, axis) * np.sin(angle)[:, :, None]
    moved = grasp.positions + grasp.dome_radius * (new_axis - e)
    moved = moved + _clip(z["dome"][:, rows], model.dome, model.dome / sq3, k)
    moved = moved + _clip(z["kinematics"][:, rows], model.kinematics, model.kinematics / sq3, k)
    forces = new_axis * np.where(has, size, 0.0)[:, :, None]
    receivers = np.zeros((1, 3)) if grasp.receivers is None else np.asarray(grasp.receivers).reshape(-1, 3)
    turn_rms = math.radians(model.tracker_orientation_deg)
    for c, origin in enumerate(receivers):
        w = _clip(z["turn"][:, c], turn_rms, turn_rms / sq3, k)
        t = _clip(z["shift"][:, c], model.tracker_position, model.tracker_position / sq3, k)
        moved = origin + _rotate(moved - origin, w) + t[:, None, :]
        new_axis = _rotate(new_axis, w)
        forces = _rotate(forces, w)
    reference = grasp.reference + _clip(z["reference"], model.reference, model.reference / sq3, k)
    mu = np.maximum(0.0, grasp.mu + _clip(z["mu"], model.dmu, model.dmu, k, vector=False))
    mags = None if grasp.magnitudes is None else np.where(has, size, 0.0)
    axes = np.where(has[None, :, None], forces, new_axis) if grasp.magnitudes is not None else new_axis
    return moved, axes, mags, mu, reference


def perturbed(
    grasp: Grasp, model: ErrorModel, z: Mapping[str, Array], i: int
) -> tuple[Array, Array, Array | None, float, Array]:
    """Sample ``i`` of the draws ``z`` applied to ``grasp`` (``perturbed_all``'s row i):
    (positions, axes, magnitudes, mu, reference)."""
    positions, axes, mags, mu, reference = perturbed_all(grasp, model, {key: v[i : i + 1] for key, v in z.items()})
    return positions[0], axes[0], None if mags is None else mags[0], float(mu[0]), reference[0]


# ---------------------------------------------------------------------------- Monte Carlo


@functools.lru_cache(maxsize=64)
def quantile_rank(samples: int, q: float = 0.05, confidence: float = 0.95) -> int:
    """The largest r such that the r-th smallest of ``samples`` draws is at most the q quantile with
    ``confidence`` (P(Bin(samples, q) >= r) >= confidence); at least 1 (then, for fewer than 59
    draws at q = 0.05, the sample minimum carries less than that confidence)."""
    r = 1
    while r < samples and binom.sf(r, samples, q) >= confidence:  # sf(r) = P(X >= r + 1)
        r += 1
    return r


@functools.lru_cache(maxsize=1024)
def wilson(successes: int, trials: int) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion (kept: scipy takes about 0.5 ms, and a
    block asks for the same few intervals again and again)."""
    ci = binomtest(successes, trials).proportion_ci(confidence_level=0.95, method="wilson")
    return float(ci.low), float(ci.high)


def summary(values: Array, closed: NDArray[np.bool_]) -> dict[str, float | int]:
    """``{n, mean, std, q05, p_fc, p_fc_low, p_fc_high}`` of one model and case."""
    n = len(values)
    low, high = wilson(int(np.sum(closed)), n)
    return {
        "n": n,
        "mean": float(np.mean(values)),
        "std": float(np.std(values, ddof=1)) if n > 1 else 0.0,
        "q05": float(np.sort(values)[quantile_rank(n) - 1]),
        "p_fc": float(np.mean(closed)),
        "p_fc_low": low,
        "p_fc_high": high,
    }


def monte_carlo(grasp: Grasp, model: ErrorModel, z: Mapping[str, Array]) -> dict[str, Any]:
    """``{"unit": {"q_lrw": summary, "q_lrw_sum": summary}, "measured": ... | None}`` over the
    ``model.samples`` perturbed grasps of the draws ``z`` (``Draws.get``)."""
    values = _many(grasp, *perturbed_all(grasp, model, z))
    out: dict[str, Any] = {}
    for c, case in enumerate(CASES):
        if c == 1 and grasp.magnitudes is None:
            out[case] = None
            continue
        closed = values[:, c, 2] > 0.5
        out[case] = {name: summary(values[:, c, j], closed) for j, name in enumerate(MODELS)}
    return out


# ---------------------------------------------------------------------------- first order


def _slopes(base: Array, up: Array, down: Array, step: Array | float) -> Array:
    """Slopes of (case, model) from values one step up and one step down (each (..., 2, 2), step
    broadcast over the leading axes); of each, the steeper side."""
    step = np.asarray(step, dtype=np.float64)[..., None, None]
    return steeper((up - base) / step, (base - down) / step)


def first_order(grasp: Grasp, model: ErrorModel, base: GraspQuality | None = None) -> Array:
    """(2, 2) first-order standard deviations of (unit, measured) x (q_lrw, q_lrw_sum).

    Gradients on each contact's position and force (or axis) and on mu from the facet that gives
    each value (``sensitivity.slopes``: one core call), or, where that facet's weights are not
    unique, by finite differences of the core, each one step either way (``_slopes``; ``base``:
    the grasp's values, when known). The other inputs follow by the chain rule: the dome point
    moves with the force direction, a receiver's rigid error moves every contact and force, the
    reference moves against the contacts. Each error's variance is its RMS squared (spread over
    its axes); independent errors add."""
    n = grasp.positions.shape[0]
    has = np.zeros(n, bool) if grasp.magnitudes is None else np.asarray(grasp.magnitudes) > 0.0
    force = _unit_rows(grasp.axes) * (np.asarray(grasp.magnitudes)[:, None] if grasp.magnitudes is not None else 1.0)
    force = np.where(has[:, None], force, _unit_rows(grasp.axes))  # no force: vary the unit axis
    h_pos = 1e-6 * max(1.0, float(np.max(np.abs(grasp.positions))))
    h_force = 1e-6 * np.linalg.norm(force, axis=1)
    h_mu = 1e-6 * max(grasp.mu, 1e-3)
    found = slopes(
        np.ascontiguousarray(grasp.positions, dtype=np.float64), np.ascontiguousarray(force), has,
        grasp.magnitudes is not None, grasp.mu, grasp.edges, grasp.rho, grasp.reference, grasp.tangents,
        (h_force, h_mu),
    )  # fmt: skip
    if found is None or _kinked(grasp, force, has, found, (h_pos, h_force, h_mu)):
        g_pos, g_force, g_mu = _differences(grasp, base, force, has, (h_pos, h_force, h_mu))
    else:
        g_pos, g_force, g_mu = found.g_pos, found.g_force, found.g_mu
    return _sigma(grasp, model, force, has, g_pos, g_force, g_mu)


def _variants(grasp: Grasp, force: Array, count: int) -> tuple[Array, Array, Array | None, Array]:
    """``count`` copies of the grasp's positions, forces (as the axes), magnitudes and mu, to move."""
    positions = np.repeat(np.asarray(grasp.positions, dtype=np.float64)[None], count, axis=0)
    axes = np.repeat(force[None], count, axis=0)
    mags = None if grasp.magnitudes is None else np.repeat(np.asarray(grasp.magnitudes, np.float64)[None], count, 0)
    return positions, axes, mags, np.full(count, float(grasp.mu))


def _kinked(
    grasp: Grasp, force: Array, has: NDArray[np.bool_], found: Slopes, steps: tuple[float, Array, float]
) -> bool:
    """Whether another facet takes over within a step of any value's minimiser: the core's values
    one step each way along the value's own gradient (steps in units of ``steps``) against the
    slopes of its facet there (``Sides.along``). Two core calls per value, in one batch; a facet
    that nearly ties is then seen as the finite differences would see it."""
    h_pos, h_force, h_mu = steps
    keys: list[tuple[int, int]] = []
    moves: list[tuple[Array, Array, float]] = []
    for c, k in found.sides:
        # the gradient in units of the steps, made a unit vector, then back in the inputs' units
        a_pos, a_force = found.g_pos[:, :, c, k] * h_pos, found.g_force[:, :, c, k] * h_force[:, None]
        a_mu = float(found.g_mu[c, k]) * h_mu
        size = math.sqrt(float(np.sum(a_pos**2) + np.sum(a_force**2)) + a_mu**2)
        if size > 0.0:
            keys.append((c, k))
            moves.append((a_pos / size * h_pos, a_force / size * h_force[:, None], a_mu / size * h_mu))
    if not keys:
        return False
    positions, axes, mags, mus = _variants(grasp, force, 2 * len(keys))
    for r, (d_pos, d_force, d_mu) in enumerate(moves):
        for row, sign in ((2 * r, 1.0), (2 * r + 1, -1.0)):
            positions[row] += sign * d_pos
            axes[row] += sign * d_force
            mus[row] += sign * d_mu
            if mags is not None:
                mags[row] = np.where(has, np.linalg.norm(axes[row], axis=1), 0.0)
    reference = np.repeat(np.asarray(grasp.reference, dtype=np.float64).reshape(1, 3), len(mus), axis=0)
    # each variant scores only its own case and value: one batch per value
    values = np.full((len(mus), 2, 3), np.nan)
    for k, name in enumerate(MODELS):
        mine = np.repeat([key[1] == k for key in keys], 2)
        if mine.any():
            cases = np.zeros((int(mine.sum()), 2), np.bool_)
            cases[np.arange(len(cases)), np.repeat([c for c, kk in keys if kk == k], 2)] = True
            values[mine] = _many(
                grasp, positions[mine], axes[mine], None if mags is None else mags[mine], mus[mine], reference[mine],
                cases, (name,),
            )  # fmt: skip
    for r, ((c, k), move) in enumerate(zip(keys, moves, strict=True)):
        up, down = found.sides[c, k].along(*move)
        at = found.base[c, k]
        seen_up, seen_down = values[2 * r, c, k] - at, at - values[2 * r + 1, c, k]
        tol = KINK_REL * max(abs(up), abs(down)) + 1e-12 * abs(at)
        if abs(seen_up - up) > tol or abs(seen_down - down) > tol:
            return True
    return False


def _differences(
    grasp: Grasp, base: GraspQuality | None, force: Array, has: NDArray[np.bool_], steps: tuple[float, Array, float]
) -> tuple[Array, Array, Array]:
    """g_pos (n, 3, 2, 2), g_force (n, 3, 2, 2), g_mu (2, 2) by finite differences of the core:
    12 n + 2 variants in one batch, each slope the steeper of its sides (``_slopes``)."""
    h_pos, h_force, h_mu = steps
    b = _values(grasp.quality() if base is None else base)[:, :2]
    n = grasp.positions.shape[0]
    # every variant in one batch: per (contact, axis) its position up, down, its force up, down;
    # then mu up, down
    count = 12 * n + 2
    positions, axes, mags, mus = _variants(grasp, force, count)
    for i in range(n):
        for d in range(3):
            v = 4 * (3 * i + d)
            positions[v, i, d] += h_pos
            positions[v + 1, i, d] += -h_pos
            for r, h in ((v + 2, h_force[i]), (v + 3, -h_force[i])):
                axes[r, i, d] += h
                if mags is not None:
                    mags[r] = np.where(has, np.linalg.norm(axes[r], axis=1), 0.0)
    mus[-2] += h_mu
    mus[-1] += -h_mu
    reference = np.repeat(np.asarray(grasp.reference, dtype=np.float64).reshape(1, 3), count, axis=0)
    values = _many(grasp, positions, axes, mags, mus, reference)[:, :, :2]
    by_input = values[:-2].reshape(n, 3, 4, 2, 2)
    g_pos = _slopes(b, by_input[:, :, 0], by_input[:, :, 1], h_pos)
    g_force = _slopes(b, by_input[:, :, 2], by_input[:, :, 3], h_force[:, None])
    g_mu = _slopes(b, values[-2], values[-1], h_mu)
    return g_pos, g_force, g_mu


def _sigma(
    grasp: Grasp, model: ErrorModel, force: Array, has: NDArray[np.bool_], g_pos: Array, g_force: Array, g_mu: Array
) -> Array:
    """``first_order``'s standard deviations from its slopes."""
    size = np.linalg.norm(force, axis=1)
    var = np.zeros((2, 2))
    e = force / size[:, None]
    across = np.eye(3)[None] - e[:, :, None] * e[:, None, :]  # (n, 3, 3) projection across e_i
    # the dome point follows the force direction: p = c + R F/|F|
    g_eff = g_force + np.einsum("iab,ib...->ia...", across, g_pos) * (grasp.dome_radius / size)[:, None, None, None]
    pos_rms2 = model.dome**2 + model.kinematics**2
    var += pos_rms2 / 3.0 * np.sum(g_pos**2, axis=(0, 1))
    var += model.force_noise**2 * np.sum((g_eff**2)[has], axis=(0, 1))
    var += model.gain**2 * np.sum(np.einsum("ia,ia...->i...", force, g_eff)[has] ** 2, axis=0)
    g_across = np.einsum("iab,ib...->ia...", across, g_eff) * size[:, None, None, None]
    var += math.radians(model.direction_deg) ** 2 / 2.0 * np.sum(g_across**2, axis=(0, 1))
    total = np.sum(g_pos, axis=0)  # (3, 2, 2): a common shift of every contact
    var += model.reference**2 / 3.0 * np.sum(total**2, axis=0)
    receivers = np.zeros((1, 3)) if grasp.receivers is None else np.asarray(grasp.receivers).reshape(-1, 3)
    turn_rms = math.radians(model.tracker_orientation_deg)
    for origin in receivers:
        var += model.tracker_position**2 / 3.0 * np.sum(total**2, axis=0)
        lever = grasp.positions - origin
        torque = np.cross(lever[:, :, None, None], g_pos, axis=1) + np.cross(force[:, :, None, None], g_force, axis=1)
        var += turn_rms**2 / 3.0 * np.sum(np.sum(torque, axis=0) ** 2, axis=0)
    var += model.dmu**2 * g_mu**2
    return np.sqrt(var)


def band(grasp: Grasp, model: ErrorModel, z: Mapping[str, Array], base: GraspQuality | None = None) -> dict[str, Any]:
    """The Monte Carlo block with each model's first-order ``sigma`` added:
    ``{"n", "unit": {"q_lrw": {...}, "q_lrw_sum": {...}}, "measured": {...} | None}``."""
    out: dict[str, Any] = {"n": int(z["mu"].shape[0]), **monte_carlo(grasp, model, z)}
    sigma = first_order(grasp, model, base)
    for c, case in enumerate(CASES):
        if out[case] is not None:
            for j, name in enumerate(MODELS):
                out[case][name]["sigma"] = float(sigma[c, j])
    return out


def with_lower_bounds(result: dict[str, Any], grasp: Grasp, model: ErrorModel) -> dict[str, Any]:
    """``result`` (``{"unit": case, "measured": case | None}``) with ``q_lrw_lo``, ``q_lrw_sum_lo``
    added to each case; in place, and returned."""
    unit, measured = deltas(
        grasp.positions, grasp.axes, grasp.magnitudes, grasp.mu, grasp.edges, grasp.rho, grasp.reference,
        model, grasp.dome_radius, grasp.receivers, grasp.tangents,
    )  # fmt: skip
    result["unit"].update(lower_bounds(result["unit"], unit))
    if result.get("measured") is not None and measured is not None:
        kept = [d for d, s in zip(measured, np.asarray(grasp.magnitudes).tolist(), strict=True) if s > 0.0]
        result["measured"].update(lower_bounds(result["measured"], kept))
    return result


def grasp_of_arrays(
    positions: Sequence[Sequence[float]] | Array,
    forces: Sequence[Sequence[float]] | Array,
    mu: float,
    edges: int,
    rho: float,
    reference: Sequence[float] | Array,
    **extra: Any,
) -> Grasp:
    """A ``Grasp`` from contact positions and forces (every contact with a force, as in the pipeline)."""
    f = np.asarray(forces, dtype=np.float64).reshape(-1, 3)
    return Grasp(
        np.asarray(positions, dtype=np.float64).reshape(-1, 3), f, np.linalg.norm(f, axis=1), float(mu),
        int(edges), float(rho), np.asarray(reference, dtype=np.float64).reshape(3), **extra,
    )  # fmt: skip


# ---------------------------------------------------------------------------- the decimated thread


class Decimated:
    """The Monte Carlo block and sigma off the metrics path: the pipeline ``submit``s each set's
    grasp (a reference swap, never a wait), a thread of its own scores the newest one at
    ``model.rate`` (and never more than half the time: the next block waits at least as long as
    the last one took), and ``latest`` gives the newest block with its age."""

    def __init__(self, on_error: Any = None, seed: int = 0, compute: Any = None) -> None:
        self._job: tuple[Grasp, ErrorModel, int, float] | None = None
        self._block: dict[str, Any] | None = None
        self._draws = Draws(seed)
        self._on_error = on_error
        #: ``compute(grasp, model) -> block``: ``self.block`` on this thread unless given (the
        #: quality service gives a process of its own, services/quality/band.py)
        self._compute = self.block if compute is None else compute
        self._thread: Any = None
        self.blocks = 0

    def block(self, grasp: Grasp, model: ErrorModel) -> dict[str, Any]:
        """One block for ``grasp``: ``band`` over this object's draws."""
        # a finger keeps its row of the draws (4 rows: the hand's fingers) as others come and go
        slots = grasp.positions.shape[0] if grasp.slots is None else max(4, int(np.max(grasp.slots)) + 1)
        rcv = 1 if grasp.receivers is None else len(grasp.receivers)
        return band(grasp, model, self._draws.get(model.samples, slots, rcv, model.window))

    def submit(self, grasp: Grasp | None, model: ErrorModel, seq: int, stamp: float) -> None:
        """The newest set's grasp (None: no contact, the blocks stop and the last one ages)."""
        self._job = None if grasp is None else (grasp, model, seq, stamp)

    def latest(self, now: float, max_age: float) -> dict[str, Any] | None:
        """The newest block with ``age`` (s from its set's stamp to ``now``), or None when there is
        none or it is older than ``max_age``."""
        block = self._block
        if block is None or now - block["stamp"] > max_age:
            return None
        return {**block, "age": now - block["stamp"]}

    def start(self, stop: Any) -> None:
        self._thread = threading.Thread(target=self._run, args=(stop,), name="quality-band", daemon=True)
        self._thread.start()

    def join(self, timeout: float) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    def _run(self, stop: Any) -> None:
        # Linux gives each thread its own nice value: on a busy host the blocks come later, the
        # metrics' worker and the streams' threads keep their share of the CPU
        with contextlib.suppress(OSError, AttributeError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), BAND_NICE)
        done: tuple[Grasp, ErrorModel, int, float] | None = None
        while not stop.is_set():
            job = self._job
            if job is None or job is done or not job[1].enabled or job[1].rate <= 0.0:
                stop.wait(0.01)
                continue
            grasp, model, seq, stamp = job
            started = time.perf_counter()
            block: dict[str, Any] | None = None
            try:
                block = self._compute(grasp, model)
            except Exception as exc:  # this block is lost, counted by on_error; the next one is due as usual
                if self._on_error is not None:
                    self._on_error(exc)
            spent = time.perf_counter() - started
            if block is not None:
                self._block = {**block, "seq": seq, "stamp": stamp, "compute_time": spent}
                self.blocks += 1
            done = job
            stop.wait(max(1.0 / model.rate - spent, spent))
