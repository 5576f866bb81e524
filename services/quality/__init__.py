"""The quality service and, in ``core``, the grasp-quality library it runs (Q_LRW, Q'_LRW, measures)."""

from . import core
from .core import *  # noqa: F403  (the core's public names, as they are there)

__all__ = core.__all__
