"""msgpack <-> JSON for recorded messages, and reading an MCAP file even when it was cut short."""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import IO, Any

import zstandard
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader

from common.errors import ProtocolError
from common.messages import MessageError, pack, unpack_map

#: MCAP's ``sequence`` is a uint32; a larger ``seq`` is stored modulo 2**32 (the JSON keeps it whole)
SEQUENCE_MASK = 0xFFFFFFFF


class NotRecordable(ProtocolError):
    """A payload that cannot be stored as a JSON message; ``reason`` is the drop counter's name."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


@dataclass(frozen=True)
class Converted:
    data: bytes  # the JSON message
    publish_time: int | None  # ns, from ``stamp``; None when the map has no usable stamp
    sequence: int  # ``seq`` (mod 2**32), 0 when the map has none


def to_json(payload: bytes) -> Converted:
    """A msgpack map as compact JSON with its stamp (ns) and seq; NotRecordable for anything else
    (not msgpack, not a map, bytes values, NaN or infinity, which JSON cannot carry)."""
    try:
        obj = unpack_map(payload)
    except MessageError as exc:
        raise NotRecordable("not_msgpack", str(exc)) from None
    try:
        data = json.dumps(obj, allow_nan=False, ensure_ascii=False, separators=(",", ":")).encode()
    except (TypeError, ValueError) as exc:
        raise NotRecordable("not_json", f"payload: {exc}") from None
    stamp, seq = obj.get("stamp"), obj.get("seq")
    publish = None
    if isinstance(stamp, int | float) and not isinstance(stamp, bool) and math.isfinite(stamp) and stamp >= 0:
        publish = round(stamp * 1e9)
    sequence = seq & SEQUENCE_MASK if type(seq) is int and seq >= 0 else 0
    return Converted(data, publish, sequence)


def from_json(data: bytes, stamp_offset: float = 0.0, stamp_scale: float = 1.0, origin: float = 0.0) -> bytes:
    """The msgpack payload of a recorded JSON message, as graspq publishes it. A numeric ``stamp``
    becomes ``origin + (stamp - origin) * stamp_scale + stamp_offset`` (replay's re-stamping)."""
    obj: dict[str, Any] = json.loads(data)
    stamp = obj.get("stamp")
    if isinstance(stamp, int | float) and not isinstance(stamp, bool) and (stamp_offset or stamp_scale != 1.0):
        obj["stamp"] = origin + (float(stamp) - origin) * stamp_scale + stamp_offset
    return pack(obj)


@dataclass(frozen=True)
class Recorded:
    topic: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


#: what reading a file that ends mid-record raises: mcap's own errors, a short read inside a
#: record (struct), a cut zstd frame
TRUNCATED = (McapError, struct.error, zstandard.ZstdError, EOFError, ValueError)


class Reading:
    """Messages of an MCAP file in file order (the recorder writes them in receive order), one
    chunk in memory at a time. A file without its summary and footer (a killed recorder) reads up
    to its last whole chunk; ``complete`` then says False and ``error`` why it stopped."""

    def __init__(self, stream: IO[bytes]) -> None:
        self._reader = NonSeekingReader(stream)
        self.complete = True
        self.error = ""

    def __iter__(self) -> Iterator[Recorded]:
        try:
            for _schema, channel, message in self._reader.iter_messages(log_time_order=False):
                yield Recorded(channel.topic, message.log_time, message.publish_time, message.sequence, message.data)
        except TRUNCATED as exc:
            self.complete = False
            self.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
