"""Compile the quality core ahead of use (about 30 s in a fresh checkout, then cached in
``services/quality/__pycache__``): ``python -m services.quality.warm_up``. ``make run`` runs it before
the rig starts, the quality service before it announces itself, the tests before the first test."""

from __future__ import annotations

import sys
import time

import numpy as np

from .lrw import grasp_quality


def warm_up() -> float:
    """Score one small grasp (both cases); returns the seconds it took."""
    start = time.monotonic()
    positions = np.array([[0.05, 0.0, 0.0], [-0.025, 0.043, 0.0], [-0.025, -0.043, 0.0]])
    grasp_quality(positions, -positions, 0.5, 6, magnitudes=np.ones(3))
    return time.monotonic() - start


if __name__ == "__main__":
    print(f"quality core ready ({warm_up():.1f} s)")
    sys.exit(0)
