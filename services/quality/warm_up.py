"""Compile the quality core ahead of use (under a minute in a fresh checkout, then cached in
``services/quality/core/__pycache__``): ``python -m services.quality.warm_up``. ``make run`` runs it before
the rig starts, the quality service before it announces itself, the tests before the first test."""

from __future__ import annotations

import sys
import time

import numpy as np

from .core.contacts import ContactModel
from .core.evaluate import evaluate
from .core.lrw import grasp_quality
from .core.uncertainty import Draws, ErrorModel, band, grasp_of_arrays, with_lower_bounds


def warm_up() -> float:
    """Run every compiled path the quality service takes once: score one small grasp (both cases,
    and through ``evaluate`` with the extra measures), a small block of the uncertainty band (its
    batch kernel) and the bound of every set, and place the fingertip sensors; returns the seconds
    it took. A path left out would be compiled in the middle of the first sets (a pipeline bench
    run showed a second with no metrics, twice, when the sensor frames were)."""
    start = time.monotonic()
    positions = np.array([[0.05, 0.0, 0.0], [-0.025, 0.043, 0.0], [-0.025, -0.043, 0.0]])
    grasp_quality(positions, -positions, 0.5, 6, magnitudes=np.ones(3))
    contacts = [{"position": list(p), "force": list(-p)} for p in positions]
    evaluate({"mu": 0.5, "edges": 6, "contacts": contacts, "measures": ["sigma_min", "isotropy"]})
    grasp = grasp_of_arrays(positions, -positions, 0.5, 6, 1.0, np.zeros(3))
    band(grasp, ErrorModel(), Draws().get(4, 3, 1, 1.0))
    scored = grasp_quality(positions, -positions, 0.5, 6, magnitudes=np.ones(3))
    assert scored.measured is not None
    with_lower_bounds({"unit": scored.unit.as_dict(), "measured": scored.measured.as_dict()}, grasp, ErrorModel())
    ContactModel().sensor_frames(np.zeros(16), np.eye(4))
    return time.monotonic() - start


if __name__ == "__main__":
    print(f"quality core ready ({warm_up():.1f} s)")
    sys.exit(0)
