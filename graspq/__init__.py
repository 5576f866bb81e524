"""graspq: live grasp quality (the largest resisted wrench) from a hand, fingertip sensors and a tracker.

The public face for scripts and other labs' code; everything here keeps its name and meaning:

- ``evaluate(grasp) -> dict``: contacts, forces and mu in, Q_LRW and Q'_LRW (unit and measured
  cases) and extra measures out, as ``graspq evaluate`` and the ``quality/evaluate`` query
  (docs/protocol.md).
- ``grasp_quality(...)`` and ``batch_quality(...)``: the same core on arrays, one grasp or many.
- ``Client``: a Zenoh session to a running rig: latest metrics, history, status, params.
- ``GraspqError`` and its branches: every error graspq raises on purpose.
"""

from common.client import Client, QueryError
from common.errors import ConfigError, DeviceError, GraspqError, LinkError, ProtocolError
from services.quality import core
from services.quality.core import *  # noqa: F403  (evaluate, grasp_quality, batch_quality, their types)

__all__ = [
    "Client",
    "ConfigError",
    "DeviceError",
    "GraspqError",
    "LinkError",
    "ProtocolError",
    "QueryError",
    *core.__all__,
]
