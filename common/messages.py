"""The message contract: typed messages, msgpack encode/decode and validation (docs/protocol.md)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack

from common.errors import ProtocolError

VERSION = 1
ENCODING = "application/msgpack"
FINGERS = ("index", "middle", "ring", "thumb")
N_JOINTS = 16
#: nesting levels accepted in a payload a person or script sends (a grasp needs 3)
MAX_DEPTH = 32
_SEQUENCES = (list, tuple)
_NUMBERS = {int, float}  # exact types: bool, a subclass of int, is refused
_UNIT_QUAT_TOL = 1e-3  # |q| may differ from 1 by this much (float32 wire formats, rounding)


class MessageError(ProtocolError):
    """A payload that is not a valid graspq message; the text names the field."""


def pack(obj: Mapping[str, Any]) -> bytes:
    """msgpack bytes of a map (floats as float64)."""
    return msgpack.packb(obj, use_bin_type=True)


def _unpack(payload: bytes | bytearray | memoryview) -> Any:
    try:
        return msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise MessageError(f"payload: not msgpack ({exc.__class__.__name__})") from exc


def unpack_map(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """Decode msgpack bytes to a map, raising MessageError for garbage or a non-map."""
    obj = _unpack(payload)
    if not isinstance(obj, dict):
        raise MessageError(f"payload: expected a msgpack map, got {type(obj).__name__}")
    return obj


def decode_payload(raw: bytes, encoding: str, cap: int | None = None, *, map_only: bool = True) -> tuple[Any, bool]:
    """JSON or msgpack (by ``encoding``: ``application/msgpack``, else JSON) of at most ``cap``
    bytes, nested at most MAX_DEPTH deep, maps keyed by text; and whether it was JSON. msgpack must
    be a map unless ``map_only`` is off. The one decoder of every payload a person or script sends;
    MessageError (a ValueError) gives the reason."""
    if cap is not None and len(raw) > cap:
        raise MessageError(f"payload: {len(raw)} bytes is over the {cap}-byte limit")
    if encoding.startswith("application/msgpack"):
        obj, as_json = (unpack_map(raw) if map_only else _unpack(raw)), False
    else:
        try:
            obj, as_json = json.loads(raw), True
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise MessageError(f"payload: not JSON ({exc})") from None
        except RecursionError:
            raise MessageError(f"payload: nested too deep (more than {MAX_DEPTH} levels)") from None
    check_plain(obj)
    return obj, as_json


def check_plain(obj: Any) -> None:
    """MessageError unless ``obj`` nests at most MAX_DEPTH levels and every map key is text (msgpack
    also allows bytes keys, which the field checks would compare with text). Iterative: a deep
    payload must not reach the recursion limit here either."""
    stack: list[tuple[Any, int]] = [(obj, 0)]
    while stack:
        item, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise MessageError(f"payload: nested too deep (more than {MAX_DEPTH} levels)")
        if isinstance(item, dict):
            for key, value in item.items():
                if not isinstance(key, str):
                    raise MessageError(f"payload: map keys must be text, got {type(key).__name__}")
                stack.append((value, depth + 1))
        elif isinstance(item, list | tuple):
            stack.extend((value, depth + 1) for value in item)


def number(value: Any, name: str) -> float:
    """A finite real number (bool is refused)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MessageError(f"{name}: expected a number, got {type(value).__name__}")
    out = float(value)
    if not math.isfinite(out):
        raise MessageError(f"{name}: expected a finite number, got {out}")
    return out


def vector(value: Any, name: str, length: int) -> list[float]:
    """A list of ``length`` finite numbers."""
    # the common case, checked with whole-list builtins (a thousand force samples a second);
    # anything else goes through the checks below, which name the bad element
    simple = type(value) in _SEQUENCES and len(value) == length and set(map(type, value)) <= _NUMBERS
    if simple and all(map(math.isfinite, value)):
        return list(map(float, value))
    if not isinstance(value, list | tuple):
        raise MessageError(f"{name}: expected a list of {length} numbers, got {type(value).__name__}")
    if len(value) != length:
        raise MessageError(f"{name}: expected {length} numbers, got {len(value)}")
    return [number(x, f"{name}[{i}]") for i, x in enumerate(value)]


def integer(value: Any, name: str, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise MessageError(f"{name}: expected an integer, got {type(value).__name__}")
    if value < minimum:
        raise MessageError(f"{name}: expected an integer >= {minimum}, got {value}")
    return value


def optional_map(value: Any, name: str) -> dict[str, Any] | None:
    if value is None:
        return None
    if not isinstance(value, dict):
        raise MessageError(f"{name}: expected a map, got {type(value).__name__}")
    return value


def header(obj: Mapping[str, Any]) -> tuple[float, int]:
    """Check ``v`` and return ``(stamp, seq)``."""
    if "v" not in obj:
        raise MessageError("v: missing")
    if obj["v"] != VERSION:
        raise MessageError(f"v: unsupported version {obj['v']!r} (this build reads {VERSION})")
    for name in ("stamp", "seq"):
        if name not in obj:
            raise MessageError(f"{name}: missing")
    return number(obj["stamp"], "stamp"), integer(obj["seq"], "seq")


def required(obj: Mapping[str, Any], name: str) -> Any:
    if name not in obj:
        raise MessageError(f"{name}: missing")
    return obj[name]


M = TypeVar("M", bound="Message")


@dataclass
class Message:
    """Common header: ``stamp`` (s, source clock at capture) and ``seq``."""

    KIND: ClassVar[str] = ""
    stamp: float
    seq: int

    def body(self) -> dict[str, Any]:
        raise NotImplementedError

    def to_map(self) -> dict[str, Any]:
        return {"v": VERSION, "stamp": float(self.stamp), "seq": int(self.seq), **self.body()}

    def encode(self) -> bytes:
        return pack(self.to_map())

    @classmethod
    def from_map(cls: type[M], obj: Mapping[str, Any]) -> M:
        raise NotImplementedError

    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        """Parse and validate; raise MessageError naming the first bad field."""
        return cls.from_map(unpack_map(payload))


@dataclass
class Joints(Message):
    """``graspq/<rig>/hand/joints``: 16 joint angles (rad), index 0-3, middle 4-7, ring 8-11, thumb 12-15."""

    KIND: ClassVar[str] = "joints"
    position: list[float] = field(default_factory=list)
    temperature: list[float] | None = None
    status: dict[str, Any] | None = None

    def body(self) -> dict[str, Any]:
        out: dict[str, Any] = {"position": [float(x) for x in self.position]}
        if self.temperature is not None:
            out["temperature"] = [float(x) for x in self.temperature]
        if self.status is not None:
            out["status"] = self.status
        return out

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> Joints:
        stamp, seq = header(obj)
        position = vector(required(obj, "position"), "position", N_JOINTS)
        temperature = obj.get("temperature")
        if temperature is not None:
            if not isinstance(temperature, list | tuple) or not temperature:
                raise MessageError("temperature: expected a non-empty list of numbers")
            temperature = vector(temperature, "temperature", len(temperature))
        return cls(stamp, seq, position, temperature, optional_map(obj.get("status"), "status"))


@dataclass
class Forces(Message):
    """``graspq/<rig>/tactile/forces``: per-finger [fx, fy, fz] (N) in that finger's sensor frame."""

    KIND: ClassVar[str] = "forces"
    fingers: dict[str, list[float]] = field(default_factory=dict)
    overload: dict[str, bool] | None = None
    status: dict[str, Any] | None = None

    def body(self) -> dict[str, Any]:
        out: dict[str, Any] = {"fingers": {k: [float(x) for x in v] for k, v in self.fingers.items()}}
        if self.overload is not None:
            out["overload"] = {k: bool(v) for k, v in self.overload.items()}
        if self.status is not None:
            out["status"] = self.status
        return out

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> Forces:
        stamp, seq = header(obj)
        raw = required(obj, "fingers")
        if not isinstance(raw, dict) or not raw:
            raise MessageError("fingers: expected a non-empty map of finger name to [fx, fy, fz]")
        fingers: dict[str, list[float]] = {}
        for name, value in raw.items():
            if name not in FINGERS:
                raise MessageError(f"fingers: unknown finger {name!r} (expected one of {FINGERS})")
            fingers[name] = vector(value, f"fingers.{name}", 3)
        overload = optional_map(obj.get("overload"), "overload")
        if overload is not None:
            for name, flag in overload.items():
                if not isinstance(flag, bool):
                    raise MessageError(f"overload.{name}: expected true or false")
        return cls(stamp, seq, fingers, overload, optional_map(obj.get("status"), "status"))


@dataclass
class Pose(Message):
    """``graspq/<rig>/tracker/pose``: receiver position (m) and unit quaternion [w, x, y, z]."""

    KIND: ClassVar[str] = "pose"
    position: list[float] = field(default_factory=list)
    orientation: list[float] = field(default_factory=list)
    station: int = 1

    def body(self) -> dict[str, Any]:
        return {
            "position": [float(x) for x in self.position],
            "orientation": [float(x) for x in self.orientation],
            "station": int(self.station),
        }

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> Pose:
        stamp, seq = header(obj)
        position = vector(required(obj, "position"), "position", 3)
        orientation = vector(required(obj, "orientation"), "orientation", 4)
        norm = math.sqrt(sum(x * x for x in orientation))
        if abs(norm - 1.0) > _UNIT_QUAT_TOL:
            raise MessageError(f"orientation: expected a unit quaternion, norm is {norm:.6g}")
        station = integer(obj.get("station", 1), "station", minimum=1)
        return cls(stamp, seq, position, orientation, station)


CONTACT_STATES = ("contact", "no_contact", "outside_valid_region", "no_data")


def _case(value: Any, name: str) -> dict[str, Any]:
    """A ``unit``/``measured`` block: ``q_lrw`` and ``q_lrw_sum`` numbers, ``force_closure`` a bool;
    any further field (``volume``, ``force_closure_sum``, added later) a number or a bool."""
    if not isinstance(value, dict):
        raise MessageError(f"{name}: expected a map of q_lrw, q_lrw_sum, force_closure, got {type(value).__name__}")
    for key in ("q_lrw", "q_lrw_sum"):
        number(required_in(value, key, name), f"{name}.{key}")
    if not isinstance(required_in(value, "force_closure", name), bool):
        raise MessageError(f"{name}.force_closure: expected true or false")
    for key, item in value.items():
        if not isinstance(key, str):
            raise MessageError(f"{name}: field names must be text")
        if not isinstance(item, bool):
            number(item, f"{name}.{key}")
    for key in ("q_lrw", "q_lrw_sum"):  # the band's guaranteed lower bound is never above the value
        low = value.get(f"{key}_lo")
        if low is not None and not 0.0 <= low <= value[key]:
            raise MessageError(f"{name}.{key}_lo: expected a number from 0 to {key}, got {low!r}")
    return value


MC_STATS = ("n", "mean", "std", "q05", "p_fc", "p_fc_low", "p_fc_high")


def _mc(value: Any) -> None:
    """The Monte Carlo block: ``unit`` (and ``measured``, a map or null) of ``q_lrw`` and
    ``q_lrw_sum`` maps of MC_STATS numbers (plus ``sigma``), 0 <= p_fc_low <= p_fc <= p_fc_high <= 1;
    ``n``, ``seq`` integers and ``age``, ``stamp``, ``compute_time`` numbers where given."""
    if not isinstance(value, dict):
        raise MessageError(f"mc: expected a map, got {type(value).__name__}")
    for name in ("n", "seq"):
        if name in value:
            integer(value[name], f"mc.{name}")
    for name in ("age", "stamp", "compute_time"):
        if value.get(name) is not None:
            number(value[name], f"mc.{name}")
    for case in ("unit", "measured"):
        block = required_in(value, "unit", "mc") if case == "unit" else value.get(case)
        if block is None:
            continue
        if not isinstance(block, dict):
            raise MessageError(f"mc.{case}: expected a map of q_lrw, q_lrw_sum")
        for model in ("q_lrw", "q_lrw_sum"):
            where = f"mc.{case}.{model}"
            stats = required_in(block, model, f"mc.{case}")
            if not isinstance(stats, dict):
                raise MessageError(f"{where}: expected a map of {', '.join(MC_STATS)}")
            for key in MC_STATS:
                number(required_in(stats, key, where), f"{where}.{key}")
            for key, item in stats.items():
                number(item, f"{where}.{key}")
            if not 0.0 <= stats["p_fc_low"] <= stats["p_fc"] <= stats["p_fc_high"] <= 1.0:
                raise MessageError(f"{where}: expected 0 <= p_fc_low <= p_fc <= p_fc_high <= 1")


def required_in(obj: Mapping[str, Any], name: str, where: str) -> Any:
    if name not in obj:
        raise MessageError(f"{where}.{name}: missing")
    return obj[name]


def _contacts(value: Any) -> None:
    if not isinstance(value, list):
        raise MessageError(f"contacts: expected a list, got {type(value).__name__}")
    for i, contact in enumerate(value):
        where = f"contacts[{i}]"
        if not isinstance(contact, dict):
            raise MessageError(f"{where}: expected a map of finger, position, force, angle")
        if required_in(contact, "finger", where) not in FINGERS:
            raise MessageError(f"{where}.finger: expected one of {FINGERS}")
        vector(required_in(contact, "position", where), f"{where}.position", 3)
        vector(required_in(contact, "force", where), f"{where}.force", 3)
        if contact.get("angle") is not None:
            number(contact["angle"], f"{where}.angle")
        if contact.get("normal") is not None:  # with the object's shape (docs/quality.md)
            vector(contact["normal"], f"{where}.normal", 3)
        if contact.get("slipping") is not None and not isinstance(contact["slipping"], bool):
            raise MessageError(f"{where}.slipping: expected true or false")


def _fingers(value: Any) -> None:
    if not isinstance(value, dict):
        raise MessageError(f"fingers: expected a map of finger to state, got {type(value).__name__}")
    for finger, state in value.items():
        if finger not in FINGERS:
            raise MessageError(f"fingers: unknown finger {finger!r} (expected one of {FINGERS})")
        if state not in CONTACT_STATES:
            raise MessageError(f"fingers.{finger}: expected one of {CONTACT_STATES}, got {state!r}")


def _refused(value: Any) -> None:
    if not isinstance(value, dict) or any(f not in FINGERS or not isinstance(t, str) for f, t in value.items()):
        raise MessageError("refused: expected a map of finger to a sentence")


def _numbers_map(value: Any, name: str) -> None:
    """A map of text to a number or null (``age``)."""
    if not isinstance(value, dict):
        raise MessageError(f"{name}: expected a map, got {type(value).__name__}")
    for key, item in value.items():
        if not isinstance(key, str):
            raise MessageError(f"{name}: field names must be text")
        if item is not None:
            number(item, f"{name}.{key}")


#: the markers of ``experiment/events`` (docs/protocol.md)
EVENTS = ("run_start", "run_end", "hold_start", "hold_end", "mark")


@dataclass
class Event(Message):
    """``graspq/<rig>/experiment/events``: a marker that segments a recorded run into grasps."""

    KIND: ClassVar[str] = "event"
    event: str = "mark"
    grasp: str | None = None
    trial: int | None = None
    note: str | None = None

    def body(self) -> dict[str, Any]:
        out: dict[str, Any] = {"event": self.event}
        for name in ("grasp", "trial", "note"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return out

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> Event:
        stamp, seq = header(obj)
        event = required(obj, "event")
        if event not in EVENTS:
            raise MessageError(f"event: expected one of {', '.join(EVENTS)}, got {event!r}")
        for name in ("grasp", "note"):
            if obj.get(name) is not None and not isinstance(obj[name], str):
                raise MessageError(f"{name}: expected text")
        trial = obj.get("trial")
        if trial is not None and (isinstance(trial, bool) or not isinstance(trial, int) or trial < 0):
            raise MessageError("trial: expected an integer >= 0")
        return cls(stamp, seq, event, obj.get("grasp"), trial, obj.get("note"))


@dataclass
class Metrics(Message):
    """``graspq/<rig>/quality/metrics``: see docs/protocol.md. The documented fields are checked
    (``unit``, ``measured``, ``contacts``, ``fingers``, ``age``, ...); fields added by a later
    version pass as they are."""

    KIND: ClassVar[str] = "metrics"
    data: dict[str, Any] = field(default_factory=dict)

    def body(self) -> dict[str, Any]:
        return dict(self.data)

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> Metrics:
        stamp, seq = header(obj)
        data = {k: v for k, v in obj.items() if k not in ("v", "stamp", "seq")}
        _case(required(data, "unit"), "unit")
        if data.get("measured") is not None:
            _case(data["measured"], "measured")
        if "contacts" in data:
            _contacts(data["contacts"])
        if "fingers" in data:
            _fingers(data["fingers"])
        if "refused" in data:
            _refused(data["refused"])
        for name in ("overload", "params"):
            optional_map(data.get(name), name)
        if data.get("shape") is not None and not isinstance(data["shape"], str):
            raise MessageError("shape: expected the shape's kind or null")
        if "age" in data:
            _numbers_map(data["age"], "age")
        held = data.get("held")
        if held is not None and (not isinstance(held, list) or any(not isinstance(s, str) for s in held)):
            raise MessageError("held: expected a list of stream names")
        for name in ("compute_time", "sigma_min", "isotropy"):
            if data.get(name) is not None:
                number(data[name], name)
        if data.get("mc") is not None:
            _mc(data["mc"])
        return cls(stamp, seq, data)
