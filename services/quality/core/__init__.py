"""The quality core: contacts, friction pyramids, Q_LRW and Q'_LRW, extra measures, batches, uncertainty.

A library of its own: it imports numpy, scipy, numba and the geometry and kinematics of ``common``,
never zenoh or the live service (``services.quality.service``). docs/architecture.md maps the files.
"""

from .batch import batch_quality
from .evaluate import MEASURES, GraspInputError, evaluate
from .lrw import CaseQuality, GraspQuality, QualityError, grasp_quality

__all__ = [
    "MEASURES",
    "CaseQuality",
    "GraspInputError",
    "GraspQuality",
    "QualityError",
    "batch_quality",
    "evaluate",
    "grasp_quality",
]
