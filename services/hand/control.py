"""Grasp commands for the Allegro hand: targets and named poses, servo gating, the joint PD loop.

The hand has no position command in firmware, so one PD step runs per complete position set
(the hand's 333 Hz clock) and sends one set of torque frames within the per-joint clamps.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ConfigError, ProtocolError
from common.kinematics import LOWER, UPPER, SensorMount, default_mounts, mounts_from_config
from common.messages import ENCODING, MessageError, decode_payload
from common.settings import load_yaml

from . import protocol as p
from .driver import AllegroDriver, JointSet

log = logging.getLogger(__name__)

DEFAULT_POSES_FILE = Path(__file__).resolve().parents[2] / "config" / "hand.yaml"
#: default PD gains: counts per rad, counts per rad/s (see docs/hand.md for the tuning)
DEFAULT_KP = 3000.0
DEFAULT_KD = 50.0
#: default speed at which the set-point moves towards a new target (rad/s)
DEFAULT_MAX_SPEED = 2.0
#: largest target or servo payload (bytes): a 16-angle JSON target is about 300 bytes
MAX_PAYLOAD = 4096


class TargetError(ProtocolError):
    """A target or servo payload that cannot be used; the message is the reason."""


@dataclass
class HandSettings:
    """What config/hand.yaml holds: poses (rad), gains, clamps, set-point speed, mounts."""

    poses: dict[str, np.ndarray]
    kp: np.ndarray
    kd: np.ndarray
    torque_clamps: np.ndarray
    max_speed: float = DEFAULT_MAX_SPEED
    mounts: dict[str, SensorMount] = field(default_factory=default_mounts)


def _vec16(value: Any, name: str) -> np.ndarray:
    """A scalar, 4 per-finger-joint values (repeated for each finger) or 16 values."""
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name}: must be a number or a list of numbers") from exc
    if arr.size == 1:
        arr = np.full(16, arr[0])
    elif arr.size == 4:
        arr = np.tile(arr, 4)
    if arr.size != 16 or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name}: needs 1, 4 or 16 finite numbers, got {arr.size}")
    return arr


def load_settings(path: str | Path | None = None) -> HandSettings:
    """Read the hand settings YAML (default config/hand.yaml). Poses are in degrees there."""
    path = Path(path) if path is not None else DEFAULT_POSES_FILE
    doc = load_yaml(path, "poses file")
    poses_doc = doc.get("poses", {})
    if not isinstance(poses_doc, dict) or not poses_doc:
        raise ConfigError(f"poses file {path}: 'poses' must be a non-empty mapping")
    poses = {}
    for name, deg in poses_doc.items():
        arr = _vec16(deg, f"poses.{name}")
        poses[str(name)] = np.deg2rad(arr)
    gains = doc.get("gains", {}) or {}
    kp = _vec16(gains.get("kp", DEFAULT_KP), "gains.kp")
    kd = _vec16(gains.get("kd", DEFAULT_KD), "gains.kd")
    if np.any(kp < 0) or np.any(kd < 0):
        raise ConfigError("gains: kp and kd must not be negative")
    clamps = p.TORQUE_CLAMPS.astype(np.float64)
    if "torque_clamps" in doc:
        clamps = _vec16(doc["torque_clamps"], "torque_clamps")
        if np.any(clamps < 0) or np.any(clamps > p.TORQUE_CLAMPS):
            raise ConfigError("torque_clamps: must lie within 0 and the sheet's per-joint clamps")
    max_speed = float(doc.get("max_speed", DEFAULT_MAX_SPEED))
    if not max_speed > 0:
        raise ConfigError("max_speed: must be positive (rad/s)")
    try:
        mounts = mounts_from_config(doc.get("mounts", {}) or {})
    except (ValueError, AttributeError) as exc:
        raise ConfigError(str(exc) if isinstance(exc, ValueError) else "mounts: must be a mapping") from None
    return HandSettings(poses, kp, kd, clamps, max_speed, mounts)


# ------------------------------------------------------------ payloads


def _decode_payload(payload: bytes | str) -> Any:
    """Printable UTF-8 text is JSON or a plain word; anything else is msgpack.

    (Text first, because a one-character text such as ``1`` is also a valid msgpack integer.)
    A payload over :data:`MAX_PAYLOAD` bytes is refused before any decoding, so no command can
    hold the GIL for long; nesting too deep for either decoder is a refusal, not an exception.
    """
    if isinstance(payload, str):
        payload = payload.encode()
    if len(payload) > MAX_PAYLOAD:
        raise TargetError(f"payload: {len(payload)} bytes is over the {MAX_PAYLOAD}-byte limit")
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError:
        text = None
    # str.split and str.isprintable run in C: whitespace is allowed, other control characters not
    if text is not None and text.strip() and "".join(text.split()).isprintable():
        text = text.strip()
        try:
            return decode_payload(text.encode(), "application/json")[0]
        except MessageError as exc:
            if text[0] in "[{":  # meant as JSON: say what is wrong with it
                raise TargetError(str(exc)) from None
            return text  # a word such as a pose name
    try:
        return decode_payload(payload, ENCODING, map_only=False)[0]
    except MessageError as exc:
        raise TargetError("payload is neither msgpack, JSON nor UTF-8 text") from exc


@dataclass(frozen=True)
class Target:
    """A parsed target: 16 angles (rad) and the pose name it came from, if any."""

    position: np.ndarray
    pose: str | None = None


def parse_target(payload: bytes | str, poses: Mapping[str, np.ndarray]) -> Target:
    """Parse a put on ``hand/target``.

    Accepted (msgpack or JSON): a list of 16 angles in rad; ``{"position": [16], "unit":
    "rad"|"deg"}``; ``{"pose": "<name>"}``; or a plain pose name (``open``). Raises
    :class:`TargetError` with the reason otherwise.
    """
    obj = _decode_payload(payload)
    unit = "rad"
    if isinstance(obj, dict):
        if "pose" in obj:
            obj = obj["pose"]
            if not isinstance(obj, str):
                raise TargetError("'pose' must be a pose name")
        elif "position" in obj:
            unit = obj.get("unit", "rad")
            if unit not in ("rad", "deg"):
                raise TargetError(f"unit must be 'rad' or 'deg', got {unit!r}")
            obj = obj["position"]
        else:
            raise TargetError("a target mapping needs 'pose' or 'position'")
    if isinstance(obj, str):
        if obj not in poses:
            raise TargetError(f"unknown pose {obj!r} (known: {', '.join(sorted(poses))})")
        return Target(poses[obj].copy(), obj)
    if not isinstance(obj, list | tuple):
        raise TargetError("a target is 16 angles, a pose name or a mapping")
    if len(obj) != 16:
        raise TargetError(f"a target needs 16 angles, got {len(obj)}")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in obj):
        raise TargetError("target angles must be numbers")
    arr = np.asarray(obj, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise TargetError("target angles must be finite")
    return Target(np.deg2rad(arr) if unit == "deg" else arr)


def parse_servo(payload: bytes | str) -> bool:
    """Parse a put on ``hand/servo``: true/false, 1/0, "on"/"off" (msgpack, JSON or text),
    or ``{"on": bool}``."""
    obj = _decode_payload(payload)
    if isinstance(obj, dict):
        obj = obj.get("on")
    if isinstance(obj, bool):
        return obj
    if isinstance(obj, int) and obj in (0, 1):
        return bool(obj)
    if isinstance(obj, str) and obj.lower() in ("on", "off", "true", "false", "1", "0"):
        return obj.lower() in ("on", "true", "1")
    raise TargetError("servo payload must be on/off, true/false or 1/0")


# ------------------------------------------------------------ controller


@dataclass(frozen=True)
class TargetResult:
    """Outcome of a target request, reported in status."""

    accepted: bool
    reason: str = ""
    pose: str | None = None
    clamped: tuple[int, ...] = ()  # joints whose requested angle lay outside the limits
    position: tuple[float, ...] | None = None  # the target actually used (rad)

    def as_dict(self) -> dict[str, Any]:
        return {
            "accepted": self.accepted,
            "reason": self.reason,
            "pose": self.pose,
            "clamped": list(self.clamped),
            "position": None if self.position is None else [round(v, 5) for v in self.position],
        }


class JointPD:
    """Joint PD on the hand's clock with a rate-limited set-point.

    ``step(q)`` is called once per complete position set and returns torque counts (16,)
    clamped to ``torque_clamps``.
    """

    def __init__(
        self,
        kp: np.ndarray,
        kd: np.ndarray,
        *,
        period_s: float = 0.003,
        max_speed: float = DEFAULT_MAX_SPEED,
        torque_clamps: np.ndarray = p.TORQUE_CLAMPS,
        lower: np.ndarray = LOWER,
        upper: np.ndarray = UPPER,
        velocity_filter: float = 0.5,
    ) -> None:
        self.kp, self.kd = np.asarray(kp, float), np.asarray(kd, float)
        self.dt = period_s
        self.max_speed = max_speed
        self.clamps = np.asarray(torque_clamps, float)
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.alpha = velocity_filter
        self.target: np.ndarray | None = None
        self.setpoint: np.ndarray | None = None
        self._q_prev: np.ndarray | None = None
        self._qd = np.zeros(16)

    def reset(self, q: np.ndarray) -> None:
        """Start from rest at ``q``: the set-point begins where the hand is."""
        self.setpoint = np.clip(q, self.lower, self.upper)
        self._q_prev = q.copy()
        self._qd[:] = 0.0

    def step(self, q: np.ndarray) -> np.ndarray:
        if self._q_prev is None or self.setpoint is None:
            self.reset(q)
        assert self._q_prev is not None and self.setpoint is not None
        raw_qd = (q - self._q_prev) / self.dt
        self._qd = self.alpha * raw_qd + (1.0 - self.alpha) * self._qd
        self._q_prev = q.copy()
        if self.target is not None:
            move = np.clip(self.target - self.setpoint, -self.max_speed * self.dt, self.max_speed * self.dt)
            self.setpoint = self.setpoint + move
        tau = self.kp * (self.setpoint - q) - self.kd * self._qd
        return np.clip(tau, -self.clamps, self.clamps)


class HandControl:
    """Targets, servo gating and the PD loop over an :class:`AllegroDriver`.

    Thread-safe requests (``request_target``, ``request_servo``) come from Zenoh callbacks; the
    loop thread calls :meth:`run_once`. No torque frame is sent while the servo is off. A driver
    fault (watchdog, bus error) or :meth:`go_safe` latches the servo off until a new servo
    request; :attr:`fault` names why while it is latched.
    """

    def __init__(self, driver: AllegroDriver, settings: HandSettings, *, period_s: float = 0.003) -> None:
        self.driver = driver
        self.settings = settings
        self.pd = JointPD(
            settings.kp,
            settings.kd,
            period_s=period_s,
            max_speed=settings.max_speed,
            torque_clamps=settings.torque_clamps,
        )
        self._lock = threading.Lock()
        self._pending_servo: tuple[bool, str] | None = None
        self._pending_target: Target | None = None
        self.servo_requested = False
        self.last_result: TargetResult | None = None
        self.last_torque: np.ndarray | None = None
        self.servo_reason = "start-up"
        #: why the servo was turned off by a fault or a safety stop; None once a servo put came
        self.fault: str | None = None
        self._faults_seen = driver.faults

    # ------------------------------------------------------------ requests (any thread)

    def request_target(self, payload: bytes | str | Target) -> TargetResult:
        """Validate and clamp a target; it is applied on the next control step."""
        try:
            tgt = payload if isinstance(payload, Target) else parse_target(payload, self.settings.poses)
        except TargetError as exc:
            res = TargetResult(False, str(exc))
            self.last_result = res
            return res
        clamped_q = np.clip(tgt.position, self.pd.lower, self.pd.upper)
        out = tuple(int(i) for i in np.flatnonzero(np.abs(clamped_q - tgt.position) > 1e-12))
        reason = f"clamped joints {list(out)} to the joint limits" if out else ""
        with self._lock:
            self._pending_target = Target(clamped_q, tgt.pose)
            servo = self.servo_requested
        if not servo:
            reason = (reason + "; " if reason else "") + "servo is off: target held until servo on"
        res = TargetResult(True, reason, tgt.pose, out, tuple(float(v) for v in clamped_q))
        self.last_result = res
        if out:
            log.warning("hand target %s", reason)
        return res

    def request_servo(self, on: bool, reason: str = "request") -> None:
        """A servo put: applied on the next control step; it also clears a latched fault."""
        with self._lock:
            self._pending_servo = (on, reason)
            self.servo_requested = on

    def go_safe(self, reason: str) -> None:
        """Zero torques and servo off on the next control step, latched as :attr:`fault` until a
        new servo put (a lost router or command stream must not resume motion unattended)."""
        with self._lock:
            self._pending_servo = (False, reason)
            self.servo_requested = False
            self.fault = reason

    # ------------------------------------------------------------ loop (one thread)

    def _apply_requests(self, js: JointSet | None) -> None:
        with self._lock:
            servo, self._pending_servo = self._pending_servo, None
            target, self._pending_target = self._pending_target, None
        if target is not None:
            self.pd.target = target.position
        if self.driver.faults != self._faults_seen:
            self._faults_seen = self.driver.faults
            with self._lock:
                was_on = self.servo_requested or (servo is not None and servo[0])
                self.servo_requested = False
                if was_on:  # a fault with the servo off stops nothing: no latch to clear
                    self.fault = f"hand fault ({self.driver.detail or 'driver fault'})"
            if was_on:
                log.warning("hand fault: servo off until a new servo-on request")
            self.servo_reason = "fault"
            servo = None
        if servo is not None:
            on, why = servo
            if on and js is None:
                with self._lock:  # wait for a position set so the PD starts from rest there
                    self._pending_servo = servo
                return
            if on and not self.driver.servo_on:
                assert js is not None
                self.pd.reset(js.position)
                if self.pd.target is None:
                    self.pd.target = self.pd.setpoint  # nothing asked yet: hold where it is
            if not on and self.driver.servo_on:
                self.driver.send_torques(np.zeros(16))  # the sheet's order: zero torques, then servo off
            if on != self.driver.servo_on or not on:
                self.driver.set_servo(on)
            self.servo_reason = why
            if why == "request":
                with self._lock:
                    if self._pending_servo is None:  # no safety stop came in the meantime
                        self.fault = None

    def run_once(self, timeout: float) -> JointSet | None:
        """Read one complete set; if servo is on, send one PD torque set. Returns the set."""
        js = self.driver.read(timeout)
        self._apply_requests(js)
        if js is None:
            return None
        if self.driver.servo_on:
            self.last_torque = self.driver.send_torques(self.pd.step(js.position))
        else:
            self.pd.reset(js.position)
            self.last_torque = None
        return js

    def status(self) -> dict[str, Any]:
        return {
            "servo": self.driver.servo_on,
            "servo_reason": self.servo_reason,
            "fault": self.fault,
            "target": None if self.last_result is None else self.last_result.as_dict(),
        }
