"""How sure a metric is, from its metrics message: the Monte Carlo block's band [q05, mean + 2 std]
and probability of force closure (with its 95 % Wilson interval), and the guaranteed lower bound
``q_lrw_lo``. docs/quality.md, "Uncertainty". Each is None when the message does not carry it (the
band is off, or no recent block), and is then shown as nothing, never as a zero.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def _stats(metrics: Mapping[str, Any], case: str, value: str) -> Mapping[str, Any] | None:
    block = (metrics.get("mc") or {}).get(case) or {}
    found = block.get(value)
    return found if isinstance(found, Mapping) and found.get("n") else None


def interval(metrics: Mapping[str, Any], case: str, value: str = "q_lrw") -> tuple[float, float] | None:
    """``(q05, mean + 2 std)`` of ``case``'s ``value`` in the newest Monte Carlo block."""
    s = _stats(metrics, case, value)
    return None if s is None else (float(s["q05"]), float(s["mean"]) + 2.0 * float(s["std"]))


def closure(metrics: Mapping[str, Any], case: str) -> tuple[float, float, float] | None:
    """``(p_fc, low, high)``: the share of perturbed grasps in force closure and its interval."""
    s = _stats(metrics, case, "q_lrw")
    return None if s is None else (float(s["p_fc"]), float(s["p_fc_low"]), float(s["p_fc_high"]))


def lower_bound(metrics: Mapping[str, Any], case: str, value: str = "q_lrw") -> float | None:
    """The guaranteed lower bound under the error model's bounds (``q_lrw_lo``, ``q_lrw_sum_lo``)."""
    found = (metrics.get(case) or {}).get(f"{value}_lo")
    return float(found) if isinstance(found, int | float) and not isinstance(found, bool) else None


def interval_text(band: tuple[float, float] | None, digits: int = 6) -> str:
    return "" if band is None else f"[{band[0]:.{digits}f}, {band[1]:.{digits}f}]"


def closure_text(p: tuple[float, float, float] | None) -> str:
    """``98 % (95-100)``."""
    return "" if p is None else f"{p[0]:.0%} ({p[1] * 100:.0f}-{p[2] * 100:.0f})"
