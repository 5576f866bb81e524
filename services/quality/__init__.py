"""Grasp quality core: exact largest resisted wrench (Q_LRW, Q'_LRW) and extra measures."""

from .batch import batch_quality
from .evaluate import MEASURES, GraspInputError, evaluate
from .lrw import CaseQuality, GraspQuality, grasp_quality

__all__ = ["MEASURES", "CaseQuality", "GraspInputError", "GraspQuality", "batch_quality", "evaluate", "grasp_quality"]
