"""The quality service and, in ``core``, the grasp-quality library it runs (Q_LRW, Q'_LRW, measures)."""

from .core import (
    MEASURES,
    CaseQuality,
    GraspInputError,
    GraspQuality,
    QualityError,
    batch_quality,
    evaluate,
    grasp_quality,
)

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
