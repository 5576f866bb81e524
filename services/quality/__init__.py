"""Grasp quality core: exact largest resisted wrench (Q_LRW, Q'_LRW) and extra measures."""

from .evaluate import MEASURES, GraspInputError, evaluate
from .lrw import CaseQuality, GraspQuality, grasp_quality

__all__ = ["MEASURES", "CaseQuality", "GraspInputError", "GraspQuality", "evaluate", "grasp_quality"]
