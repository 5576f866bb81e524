"""The quality service's configuration: YAML file < flags, every field checked with its name."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from common.geometry import transform_of
from common.kinematics import HandModel, mounts_from_config
from services.quality.core.contacts import ContactModel
from services.quality.params import QualityParams
from services.quality.service import QualityConfig
from services.quality.state import default_state_file

SMOOTHING = ("none", "mean", "median")


def _number(data: dict[str, Any], name: str, default: float, low: float, prefix: str = "") -> float:
    value = data.get(name, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < low:
        raise ValueError(f"{prefix}{name}: expected a number >= {low}, got {value!r}")
    return float(value)


def state_file_of(data: dict[str, Any], rig: str) -> Path | None:
    """``state_file``: absent gives the default under the state directory, "" or null none."""
    if "state_file" not in data:
        return default_state_file(rig)
    value = data["state_file"]
    if value is None or value == "":
        return None
    if not isinstance(value, str):
        raise ValueError(f"state_file: expected a path, got {value!r}")
    return Path(value).expanduser()


def build_config(data: dict[str, Any], common: dict[str, Any]) -> QualityConfig:
    """A QualityConfig from merged settings (file values overridden by flags)."""
    params = QualityParams().updated(
        {
            k: data[k]
            for k in ("mu", "edges", "rho", "measures", "uncertainty", "shape")
            if k in data and data[k] is not None
        }
    )
    contact_data = data.get("contact", {}) or {}
    if not isinstance(contact_data, dict):
        raise ValueError("contact: expected a mapping")
    side = contact_data.get("hand", "right")
    if side not in ("right", "left"):
        raise ValueError(f"contact.hand: expected right or left, got {side!r}")
    contact = ContactModel(
        hand=HandModel.right() if side == "right" else HandModel.left(),
        mounts=mounts_from_config(contact_data.get("mounts", {}) or {}),
        dome_radius=_number(contact_data, "dome_radius", 0.010, 0.0, "contact."),  # OMD-20 (docs/hardware.md)
        threshold=_number(contact_data, "threshold", 0.2, 0.0, "contact."),
        max_angle=math.radians(_number(contact_data, "max_angle_deg", 75.0, 0.0, "contact.")),
        palm_in_tracker=transform_of(contact_data.get("palm_in_tracker", {}), "contact.palm_in_tracker"),
    )
    smoothing = data.get("smoothing", "none")
    if smoothing not in SMOOTHING:
        raise ValueError(f"smoothing: expected one of {', '.join(SMOOTHING)}, got {smoothing!r}")
    window = data.get("smoothing_window", 5)
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"smoothing_window: expected an integer >= 1, got {window!r}")
    history = data.get("history", 1000)
    if isinstance(history, bool) or not isinstance(history, int) or history < 1:
        raise ValueError(f"history: expected an integer >= 1, got {history!r}")
    reference = data.get("reference", [0.0, 0.0, 0.0])
    try:
        ref = tuple(float(x) for x in reference)
    except (TypeError, ValueError):
        raise ValueError("reference: expected [x, y, z] in metres") from None
    if len(ref) != 3 or not all(math.isfinite(x) for x in ref):
        raise ValueError("reference: expected [x, y, z] in metres")
    max_rate = min(_number(data, "max_rate", 100.0, 0.1), 10000.0)
    params.check_servable(max_rate)
    max_age = _number(data, "max_age", 0.05, 0.0)
    queue = data.get("queue", 4)
    if isinstance(queue, bool) or not isinstance(queue, int) or not 1 <= queue <= 1000:
        raise ValueError(f"queue: expected an integer from 1 to 1000, got {queue!r}")
    hand_receiver = data.get("hand_receiver") or {}
    if not isinstance(hand_receiver, dict):
        raise ValueError("hand_receiver: expected {key: ..., palm_in_receiver: {...}}")
    return QualityConfig(
        **common,
        params=params,
        contact=contact,
        max_age=max_age,
        max_hold=max(max_age, _number(data, "max_hold", 0.15, 0.0)),
        max_future=_number(data, "max_future", 0.5, 0.0),
        max_past=_number(data, "max_past", 30.0, 0.0),
        state_file=state_file_of(data, common.get("rig", "default")),
        max_rate=max_rate,
        queue=queue,
        history=history,
        smoothing=smoothing,
        smoothing_window=window,
        reference=(ref[0], ref[1], ref[2]),
        hand_pose_key=hand_receiver.get("key"),
        palm_in_hand_receiver=transform_of(hand_receiver.get("palm_in_receiver", {}), "hand_receiver.palm_in_receiver"),
        max_request=int(_number(data, "max_request", 65536, 1)),
        max_sample=int(_number(data, "max_sample", 8192, 64)),
        max_params=int(_number(data, "max_params", 4096, 64)),
    )
