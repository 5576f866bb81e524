"""``evaluate(grasp)``: a grasp description (JSON-like dict) in, both quality measures out.

Input: {"mu": float >= 0, "edges": int >= 3, "rho": float > 0 (default 1), "reference": [x, y, z]
(default origin), "contacts": [{"position": [..], "force": [..]?, "normal": [..]?,
"tangent": [..]?}, ...], "axis": "force" | "normal"?, "measures": ["sigma_min", "volume",
"isotropy"]?, "uncertainty": {error model}?}, metres and newtons. ``axis`` (default "force"): each
friction cone's axis is the contact's force (its normal when it has no force), or with "normal" the
given inward normal of every contact (an object's known surface), the force giving only the magnitude.
Output: {"unit": case, "measured": case or None} with case = {"q_lrw", "q_lrw_sum", "force_closure",
"force_closure_sum"} (+ "volume", "volume_sum" on request; + "q_lrw_lo", "q_lrw_sum_lo" with an
error model) and "sigma_min", "isotropy" on request; "mc" (the Monte Carlo block, uncertainty.py)
with an error model.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .lrw import QualityError, grasp_quality
from .tolerances import ZERO_FORCE_REL
from .wrenches import primitive_wrenches, pyramid_forces, pyramid_frames, wrench_maps

MEASURES = ("sigma_min", "volume", "isotropy")
#: the hull's cost hardly grows with the edges, but the fallback search's grows as (2 edges)^(n-2)
MAX_EDGES = 64
#: the ``volume`` measure runs Qhull on the (edges + 1)^contacts Minkowski points (seconds a case
#: at 4 contacts, m = 8; docs/performance.md); beyond this a request would take minutes or more
MAX_VOLUME_POINTS = 20_000
_TOP_KEYS = {"mu", "edges", "rho", "reference", "contacts", "axis", "measures", "uncertainty"}
AXES = ("force", "normal")
_CONTACT_KEYS = {"position", "force", "normal", "tangent"}


class GraspInputError(QualityError):
    """A grasp description is malformed; ``field`` names the offending field (e.g. contacts[1].force)."""

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"{field}: {problem}")
        self.field = field


def _number(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise GraspInputError(field, "expected a finite number")
    return float(value)


def _vector(value: Any, field: str) -> np.ndarray:
    ok = isinstance(value, list | tuple) and len(value) == 3
    if ok:
        ok = all(not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v) for v in value)
    if not ok:
        raise GraspInputError(field, "expected 3 finite numbers")
    return np.array(value, dtype=float)


def _unknown(keys: Any, allowed: set[str], where: str) -> None:
    extra = sorted(set(keys) - allowed)
    if extra:
        raise GraspInputError(f"{where}{extra[0]}", f"unknown field (allowed: {', '.join(sorted(allowed))})")


def parse_measures(value: Any, field: str = "measures") -> list[str]:
    """Validate a list of extra measure names."""
    if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
        raise GraspInputError(field, f"expected a list of names from {', '.join(MEASURES)}")
    for v in value:
        if v not in MEASURES:
            raise GraspInputError(field, f"unknown measure {v!r} (known: {', '.join(MEASURES)})")
    return list(dict.fromkeys(value))


def evaluate(grasp: dict[str, Any], measures: list[str] | None = None) -> dict[str, Any]:
    """Q_LRW and Q'_LRW of a grasp description for both magnitude cases.

    ``measures`` adds to the grasp's own "measures" list. An "uncertainty" map (the error model,
    any of its fields; ``{}`` for the defaults) adds the band: ``q_lrw_lo``, ``q_lrw_sum_lo`` to
    each case and the ``mc`` block. Raises GraspInputError on bad input.
    """
    if not isinstance(grasp, dict):
        raise GraspInputError("grasp", "expected a JSON object")
    _unknown(grasp.keys(), _TOP_KEYS, "")
    for key in ("mu", "edges", "contacts"):
        if key not in grasp:
            raise GraspInputError(key, "missing")
    mu = _number(grasp["mu"], "mu")
    if mu < 0.0:
        raise GraspInputError("mu", "must be >= 0")
    edges = grasp["edges"]
    if isinstance(edges, bool) or not isinstance(edges, int) or not 3 <= edges <= MAX_EDGES:
        raise GraspInputError("edges", f"expected an integer from 3 to {MAX_EDGES}")
    rho = _number(grasp.get("rho", 1.0), "rho")
    if rho <= 0.0:
        raise GraspInputError("rho", "must be > 0")
    reference = _vector(grasp.get("reference", [0.0, 0.0, 0.0]), "reference")
    axis = grasp.get("axis", "force")
    if axis not in AXES:
        raise GraspInputError("axis", f"expected one of {', '.join(AXES)}, got {axis!r}")
    wanted = parse_measures(grasp.get("measures", []))
    if measures:
        wanted = list(dict.fromkeys([*wanted, *parse_measures(measures, "--measures")]))

    model = None
    if "uncertainty" in grasp:
        from .uncertainty import model_of

        try:
            model = model_of(grasp["uncertainty"])
        except ValueError as exc:
            where, _, problem = str(exc).partition(": ")
            raise GraspInputError(where, problem) from None

    contacts = grasp["contacts"]
    if not isinstance(contacts, list) or not contacts:
        raise GraspInputError("contacts", "expected a non-empty list of contacts")
    positions: list[np.ndarray] = []
    forces: list[np.ndarray] = []
    normals: list[np.ndarray | None] = []
    tangents: list[np.ndarray] = []
    for i, contact in enumerate(contacts):
        where = f"contacts[{i}]"
        if not isinstance(contact, dict):
            raise GraspInputError(where, "expected an object")
        _unknown(contact.keys(), _CONTACT_KEYS, f"{where}.")
        if "position" not in contact:
            raise GraspInputError(f"{where}.position", "missing")
        positions.append(_vector(contact["position"], f"{where}.position"))
        force = contact.get("force")
        forces.append(np.zeros(3) if force is None else _vector(force, f"{where}.force"))
        normal = contact.get("normal")
        normals.append(None if normal is None else _vector(normal, f"{where}.normal"))
        last = normals[-1]
        if last is not None and not np.linalg.norm(last) > 0.0:
            raise GraspInputError(f"{where}.normal", "must not be zero")
        tangent = contact.get("tangent")
        tangents.append(np.full(3, np.nan) if tangent is None else _vector(tangent, f"{where}.tangent"))

    magnitudes = np.array([np.linalg.norm(f) for f in forces])
    has_force = magnitudes > ZERO_FORCE_REL * float(np.max(magnitudes))
    has_force &= magnitudes > 0.0
    axes = []
    for i in range(len(contacts)):
        if axis == "normal":
            normal = normals[i]
            if normal is None:
                raise GraspInputError(f"contacts[{i}].normal", 'required with "axis": "normal"')
            axes.append(normal)
            continue
        if has_force[i]:
            axes.append(forces[i])
            continue
        given = normals[i]
        if given is None:
            raise GraspInputError(f"contacts[{i}].normal", "required when the contact has no force")
        axes.append(given)
    axes_arr = np.stack(axes)
    tang_arr = np.stack(tangents)
    for i in range(len(contacts)):
        t = tang_arr[i]
        if np.all(np.isfinite(t)):
            e1 = axes_arr[i] / np.linalg.norm(axes_arr[i])
            if np.linalg.norm(t - (t @ e1) * e1) <= 1e-9 * float(np.linalg.norm(t)):
                raise GraspInputError(f"contacts[{i}].tangent", "must not be parallel to the axis")
    pos_arr = np.stack(positions)
    measured_wanted = bool(has_force.any())
    mags = np.where(has_force, magnitudes, 0.0)
    if "volume" in wanted and (edges + 1) ** len(contacts) > MAX_VOLUME_POINTS:
        raise GraspInputError(
            "measures",
            f"volume enumerates (edges + 1)^contacts = {edges + 1}^{len(contacts)} points, more than "
            f"{MAX_VOLUME_POINTS:,}: ask for it with fewer contacts or edges",
        )
    try:
        result = grasp_quality(
            pos_arr,
            axes_arr,
            mu,
            edges,
            rho=rho,
            reference=reference,
            magnitudes=mags if measured_wanted else None,
            tangents=tang_arr,
        )
    except QualityError as exc:
        raise GraspInputError("contacts", str(exc)) from exc
    out: dict[str, Any] = {
        "unit": result.unit.as_dict(),
        "measured": result.measured.as_dict() if result.measured is not None else None,
    }
    if "volume" in wanted:
        frames = pyramid_frames(axes_arr, tang_arr)
        unit = primitive_wrenches(wrench_maps(pos_arr, reference, rho), pyramid_forces(frames, mu, edges))
        from .measures import gws_volumes  # scipy hull only when asked for

        out["unit"]["volume"], out["unit"]["volume_sum"] = gws_volumes(unit)
        if out["measured"] is not None:
            scaled = unit[has_force] * mags[has_force, None, None]
            out["measured"]["volume"], out["measured"]["volume_sum"] = gws_volumes(scaled)
    if model is not None and model.enabled:
        from .uncertainty import Draws, Grasp, band, with_lower_bounds

        g = Grasp(pos_arr, axes_arr, mags if measured_wanted else None, mu, edges, rho, reference, tangents=tang_arr)
        with_lower_bounds(out, g, model)
        out["mc"] = band(g, model, Draws(0).get(model.samples, len(contacts), 1, model.window))
    if "sigma_min" in wanted or "isotropy" in wanted:
        from .measures import isotropy, sigma_min

        if "sigma_min" in wanted:
            out["sigma_min"] = sigma_min(pos_arr, reference, rho)
        if "isotropy" in wanted:
            out["isotropy"] = isotropy(pos_arr, reference, rho)
    return out
