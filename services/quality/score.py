"""Score a set of measured contacts with the quality core: both models, unit and measured cases.

When the contacts carry the object's surface normals (a shape is set), the friction cones are about
those normals and the forces give only the magnitudes (``evaluate``'s ``"axis": "normal"``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from services.quality.core.contacts import Contact
from services.quality.params import QualityParams

NOT_CLOSURE = {"q_lrw": 0.0, "q_lrw_sum": 0.0, "force_closure": False}


def grasp_of(contacts: Sequence[Contact], params: QualityParams, reference: Sequence[float]) -> dict[str, Any]:
    """The ``evaluate`` input for these contacts (object frame)."""
    grasp: dict[str, Any] = {
        "mu": params.mu,
        "edges": params.edges,
        "rho": params.rho,
        "reference": [float(x) for x in reference],
        "contacts": [
            {"position": [float(x) for x in c.position], "force": [float(x) for x in c.force]} for c in contacts
        ],
    }
    if contacts and all(c.normal is not None for c in contacts):
        grasp["axis"] = "normal"
        for out, c in zip(grasp["contacts"], contacts, strict=True):
            out["normal"] = [float(x) for x in c.normal]  # type: ignore[union-attr]
    if params.measures:
        grasp["measures"] = list(params.measures)
    return grasp


def score(contacts: Sequence[Contact], params: QualityParams, reference: Sequence[float]) -> dict[str, Any]:
    """``{"unit": {...}, "measured": {...}, ...}`` as ``evaluate`` returns; zeros with no contact.

    Without extra measures this calls the array API directly: the contacts come from the pipeline
    and need none of ``evaluate``'s input checks.
    """
    from services.quality import evaluate, grasp_quality

    if not contacts:
        return {"unit": dict(NOT_CLOSURE), "measured": dict(NOT_CLOSURE)}
    if params.measures:
        return evaluate(grasp_of(contacts, params, reference))
    forces = np.array([c.force for c in contacts])
    result = grasp_quality(
        np.array([c.position for c in contacts]),
        axes_of(contacts),
        params.mu,
        params.edges,
        params.rho,
        np.asarray(reference, dtype=np.float64),
        np.linalg.norm(forces, axis=1),
    )
    measured = result.measured.as_dict() if result.measured is not None else None
    return {"unit": result.unit.as_dict(), "measured": measured}


def axes_of(contacts: Sequence[Contact]) -> np.ndarray:
    """(n, 3) cone axes: the inward surface normals when every contact has one (a shape is set),
    else the measured forces (the paper's)."""
    if all(c.normal is not None for c in contacts):
        return np.array([c.normal for c in contacts])
    return np.array([c.force for c in contacts])
