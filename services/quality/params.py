"""Run-time quality parameters (mu, edges, rho, measures, the error model, the object's shape),
validated the same way from every source."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from common.errors import ConfigError
from common.messages import FINGERS
from common.shapes import Shape, shape_of
from services.quality.core.evaluate import MAX_VOLUME_POINTS, MEASURES
from services.quality.core.uncertainty import ErrorModel

#: Hz: the volume measure takes seconds a set (Qhull over (edges + 1)^contacts points; measured in
#: docs/quality-service.md), so a service serves it only at this rate or below
VOLUME_MAX_RATE = 0.2


class Unservable(ConfigError):
    """Params that are valid but that the service cannot serve (every set would fail, or not at
    its rate); the text names the field and the reason."""


@dataclass(frozen=True)
class QualityParams:
    """Friction coefficient, pyramid edges, torque scale rho (1/m), extra measures and the error
    model of the uncertainty band (``uncertainty``, services/quality/uncertainty.py) and the
    object's shape in its receiver frame (``shape``: None for the paper's dome estimate;
    docs/quality.md, "Contacts refined by the object's shape")."""

    mu: float = 0.5
    edges: int = 6
    rho: float = 1.0
    measures: tuple[str, ...] = field(default_factory=tuple)
    uncertainty: ErrorModel = field(default_factory=ErrorModel)
    shape: Shape | None = None

    def to_map(self) -> dict[str, Any]:
        out = asdict(replace(self, shape=None))  # a mesh's triangles stay out of the map
        out["measures"] = list(self.measures)
        out["shape"] = self.shape.to_map() if self.shape is not None else None
        return out

    def updated(self, changes: dict[str, Any]) -> QualityParams:
        """A copy with ``changes`` applied; ValueError names the bad field."""
        if not isinstance(changes, dict):
            raise ValueError('params: expected a map such as {"mu": 0.4}')
        unknown = set(changes) - {"mu", "edges", "rho", "measures", "uncertainty", "shape"}
        if unknown:
            known = "mu, edges, rho, measures, uncertainty, shape"
            raise ValueError(f"params: unknown field {sorted(unknown)[0]!r} (known: {known})")
        mu = changes.get("mu", self.mu)
        edges = changes.get("edges", self.edges)
        rho = changes.get("rho", self.rho)
        measures = changes.get("measures", list(self.measures))
        if isinstance(mu, bool) or not isinstance(mu, int | float) or not math.isfinite(mu) or mu < 0:
            raise ValueError(f"mu: expected a finite number >= 0, got {mu!r}")
        if isinstance(edges, bool) or not isinstance(edges, int) or not 3 <= edges <= 64:
            raise ValueError(f"edges: expected an integer from 3 to 64, got {edges!r}")
        if isinstance(rho, bool) or not isinstance(rho, int | float) or not math.isfinite(rho) or rho <= 0:
            raise ValueError(f"rho: expected a finite number > 0, got {rho!r}")
        if isinstance(measures, str):
            measures = [m for m in measures.split(",") if m]
        if not isinstance(measures, list | tuple) or any(m not in MEASURES for m in measures):
            raise ValueError(f"measures: expected a list from {MEASURES}, got {measures!r}")
        uncertainty = self.uncertainty.updated(changes.get("uncertainty", {}))  # a partial map changes those fields
        shape = shape_of(changes["shape"]) if "shape" in changes else self.shape  # a whole shape, or null
        return QualityParams(float(mu), int(edges), float(rho), tuple(measures), uncertainty, shape)

    def check_servable(self, max_rate: float, contacts: int = len(FINGERS)) -> None:
        """Unservable (naming the field) when these params would fail every set with ``contacts``
        contacts, or cannot be served at ``max_rate`` Hz; the service refuses such params rather
        than publish nothing while it says it runs."""
        if "volume" not in self.measures:
            return
        points = (self.edges + 1) ** contacts
        if points > MAX_VOLUME_POINTS:
            most = next(e for e in range(64, 2, -1) if (e + 1) ** contacts <= MAX_VOLUME_POINTS)
            raise Unservable(
                f"measures: volume with {self.edges} edges enumerates {self.edges + 1}^{contacts} = {points:,} "
                f"points for {contacts} contacts, more than {MAX_VOLUME_POINTS:,}, so every such set would fail "
                f"(use edges <= {most} with volume)"
            )
        if max_rate > VOLUME_MAX_RATE:
            raise Unservable(
                f"measures: volume takes seconds a set, so it cannot be served at max_rate {max_rate:g} Hz "
                f"(at most {VOLUME_MAX_RATE:g} Hz; ask quality/evaluate for it, or run a service with "
                f"max_rate <= {VOLUME_MAX_RATE:g})"
            )
