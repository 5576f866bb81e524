"""Polhemus Fastrak serial protocol: command encoding, record layouts and a byte-fed record parser.

Pure functions and classes, no transport; see ../shared/hardware/fastrak.md for the sources.
"""

from __future__ import annotations

import math
import re
import struct
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from common import errors

CR = b"\r"
CRLF = b"\r\n"
STATIONS = (1, 2, 3, 4)
CM_PER_INCH = 2.54
MAX_RECORD = 254  # FTman p.62: at most 254 bytes per record
MAX_ITEMS = 32

# Output-list items (FTman p.62, 64). Original items 0-16, extended 50-66.
SPACE, CRLF_ITEM, POSITION, EULER, XCOS, YCOS, ZCOS, QUATERNION = 0, 1, 2, 4, 5, 6, 7, 11
EXTENDED = 50


class ProtocolError(errors.ProtocolError):
    """A command or output list the protocol cannot express."""


@dataclass(frozen=True)
class ItemLayout:
    """How one output-list item is laid out: value count and ASCII field format."""

    values: int  # numeric values (0 for space / CR LF)
    ascii_format: str  # printf format of one value; "" for space / CR LF
    ascii_width: int  # characters per value in ASCII
    literal: bytes = b""  # fixed bytes for space / CR LF


_ORIGINAL_POS = ItemLayout(3, "%7.2f", 7)  # Sxxx.xx
_ORIGINAL_UNIT = ItemLayout(3, "%7.4f", 7)  # Sx.xxxx
_EXTENDED3 = ItemLayout(3, "%12.5E ", 13)  # Sx.xxxxxESxxb
ITEMS: dict[int, ItemLayout] = {
    0: ItemLayout(0, "", 0, b" "),
    1: ItemLayout(0, "", 0, CRLF),
    2: _ORIGINAL_POS,
    4: _ORIGINAL_POS,
    5: _ORIGINAL_UNIT,
    6: _ORIGINAL_UNIT,
    7: _ORIGINAL_UNIT,
    11: ItemLayout(4, "%7.4f", 7),
    50: ItemLayout(0, "", 0, b" "),
    51: ItemLayout(0, "", 0, CRLF),
    52: _EXTENDED3,
    54: _EXTENDED3,
    55: _EXTENDED3,
    56: _EXTENDED3,
    57: _EXTENDED3,
    61: ItemLayout(4, "%12.5E ", 13),
}

# Plausibility bounds on decoded values, in device units; a candidate record outside them is a
# misframe (binary floats have no other check). Position: the Fastrak range is a few metres.
POSITION_LIMIT = 10000.0
ANGLE_LIMIT = 360.01
UNIT_LIMIT = 1.001
QUAT_NORM_TOL = 0.01


def base_item(item: int) -> int:
    """Map an extended item (50-66) to its original number (0-16)."""
    return item - EXTENDED if item >= EXTENDED else item


def check_items(items: Sequence[int]) -> tuple[int, ...]:
    """Validate an output list; raise ProtocolError naming the bad item."""
    items = tuple(items)
    if not items:
        raise ProtocolError("the output list is empty")
    if len(items) > MAX_ITEMS:
        raise ProtocolError(f"the output list has {len(items)} items, more than {MAX_ITEMS}")
    for item in items:
        if item not in ITEMS:
            raise ProtocolError(f"output item {item} is not supported")
    if record_length(items, binary=False) > MAX_RECORD:
        raise ProtocolError(f"the output list {items} gives a record longer than {MAX_RECORD} bytes")
    return items


def record_length(items: Sequence[int], *, binary: bool) -> int:
    """Bytes in one data record: 3 header bytes plus each item's size (sheet section 4)."""
    total = 3
    for item in items:
        lay = ITEMS[item]
        if lay.literal:
            total += len(lay.literal)
        else:
            total += lay.values * (4 if binary else lay.ascii_width)
    return total


def station_check(station: int) -> int:
    if station not in STATIONS:
        raise ProtocolError(f"station {station} is not one of 1-4")
    return station


# ---------------------------------------------------------------------------------------------
# Commands (sheet section 3). Single-letter commands take no terminator; the rest end in CR.


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else repr(float(v))


def stop_continuous() -> bytes:
    return b"c"


def start_continuous() -> bytes:
    return b"C"


def single_record() -> bytes:
    return b"P"


def ascii_format() -> bytes:
    return b"F"


def binary_format() -> bytes:
    return b"f"


def metric_units() -> bytes:
    return b"u"


def english_units() -> bytes:
    return b"U"


def status_request() -> bytes:
    return b"S"


def reinitialise() -> bytes:
    return b"\x19"


def output_list(station: int, items: Sequence[int]) -> bytes:
    items = check_items(items)
    return f"O{station_check(station)},{','.join(str(i) for i in items)}".encode() + CR


def station_state(station: int, on: bool) -> bytes:
    return f"l{station_check(station)},{1 if on else 0}".encode() + CR


def hemisphere(station: int, direction: Sequence[float]) -> bytes:
    if len(direction) != 3:
        raise ProtocolError("the hemisphere needs 3 direction-cosine values")
    return f"H{station_check(station)},{','.join(_num(v) for v in direction)}".encode() + CR


def boresight(station: int) -> bytes:
    return f"B{station_check(station)}".encode() + CR


def unboresight(station: int) -> bytes:
    return f"b{station_check(station)}".encode() + CR


# ---------------------------------------------------------------------------------------------
# Records


@dataclass(frozen=True)
class DataRecord:
    """One data record ('0' type), values in device units (inches or cm, degrees)."""

    station: int
    bit_error: str | None  # None when the header's error byte is a space
    values: dict[int, tuple[float, ...]] = field(default_factory=dict)  # base item -> values
    raw: bytes = b""

    @property
    def position(self) -> tuple[float, ...] | None:
        return self.values.get(POSITION)

    @property
    def euler(self) -> tuple[float, ...] | None:
        """Azimuth, elevation, roll in degrees."""
        return self.values.get(EULER)

    @property
    def quaternion(self) -> tuple[float, ...] | None:
        """Q0 (scalar), Q1, Q2, Q3."""
        return self.values.get(QUATERNION)


@dataclass(frozen=True)
class ErrorRecord:
    """A '2 E' error record (FTman p.94): the device refused a command."""

    code: int | None  # -1 missing field, -2 non-numeric, -3 out of range, -99 unknown command...
    echo: str
    position: int | None
    field_number: int | None
    station: int | None  # 1-4 (the record carries station - 1)
    raw: bytes

    @property
    def reason(self) -> str:
        return ERROR_CODES.get(self.code if self.code is not None else 0, "unknown error")


ERROR_CODES = {
    -1: "required field missing",
    -2: "non-numeric data",
    -3: "value out of range",
    -4: "frequency not configured",
    -5: "buffer limits exceeded",
    -99: "undefined command",
}


@dataclass(frozen=True)
class StatusRecord:
    """A '2 S' system status record, 55 bytes (FTman p.73-74)."""

    station: int
    flags: int
    bit_error: str
    id_tag: str
    firmware: str
    ident: str
    raw: bytes

    @property
    def binary(self) -> bool:
        return bool(self.flags & 1)

    @property
    def metric(self) -> bool:
        return bool(self.flags & 2)

    @property
    def continuous(self) -> bool:
        return bool(self.flags & 8)


@dataclass(frozen=True)
class Reply:
    """Another '2'-type reply record (alignment 'A', boresight angles 'G'): kept as raw text."""

    kind: str
    station: int | None
    raw: bytes


Record = DataRecord | ErrorRecord | StatusRecord | Reply

STATUS_LENGTH = 55
REPLY_LENGTHS = {ord("A"): 68, ord("G"): 26}  # derived: header + 9 or 3 x Sxxx.xx + CR LF
_ERROR_RE = re.compile(
    rb"\*ERROR\*\s?(?P<echo>.*?)\s*\*ERROR\*\s*EC\s*(?P<code>-?\d+)"
    rb"(?:\s*\*PS\s*(?P<ps>\d+))?(?:\s*\*FL\s*(?P<fl>\d+))?(?:\s*\*ST\s*(?P<st>\d+))?",
    re.S,
)


def _int(m: re.Match[bytes], name: str) -> int | None:
    v = m.group(name)
    return int(v) if v is not None else None


def parse_error(raw: bytes) -> ErrorRecord:
    m = _ERROR_RE.search(raw)
    if m is None:
        return ErrorRecord(None, raw[3:].strip().decode("ascii", "replace"), None, None, None, raw)
    st = _int(m, "st")
    return ErrorRecord(
        code=_int(m, "code"),
        echo=m.group("echo").decode("ascii", "replace"),
        position=_int(m, "ps"),
        field_number=_int(m, "fl"),
        station=st + 1 if st is not None else None,
        raw=raw,
    )


def parse_status(raw: bytes) -> StatusRecord:
    text = raw.decode("ascii", "replace")
    return StatusRecord(
        station=int(text[1]) if text[1].isdigit() else 0,
        flags=int(text[3:6], 16),
        bit_error=text[6:9],
        id_tag=text[10:12],
        firmware=text[15:21].strip(),
        ident=text[21:53].rstrip(),
        raw=raw,
    )


# ---------------------------------------------------------------------------------------------
# Encoding data records (used by the simulator; also pins the layout for the parser's tests)


def _ascii_value(fmt: str, width: int, v: float) -> bytes:
    if fmt.startswith("%12") and abs(v) < 1e-30:
        v = 0.0  # keep a 2-digit exponent
    if width == 7:
        limit = 999.99 if fmt == "%7.2f" else 9.9999
        v = min(max(v, -limit), limit)
    out = (fmt % v).encode("ascii")
    if len(out) != width:
        raise ProtocolError(f"value {v} does not fit the {width}-character field")
    return out


def encode_record(
    station: int,
    items: Sequence[int],
    values: Mapping[int, npt.ArrayLike],
    *,
    binary: bool,
    bit_error: str | None = None,
) -> bytes:
    """Build one data record; ``values`` maps base item (2, 4, 5, 6, 7, 11) to its numbers."""
    err = (bit_error or " ").encode("ascii")[:1]
    out = bytearray(b"0" + str(station_check(station)).encode() + err)
    for item in items:
        lay = ITEMS[item]
        if lay.literal:
            out += lay.literal
            continue
        vals = np.asarray(values[base_item(item)], dtype=float).ravel()
        if len(vals) != lay.values:
            raise ProtocolError(f"item {item} needs {lay.values} values")
        if binary:
            out += struct.pack(f"<{lay.values}f", *vals)
        else:
            for v in vals:
                out += _ascii_value(lay.ascii_format, lay.ascii_width, float(v))
    return bytes(out)


def encode_error(code: int, echo: bytes, position: int = 1, field_number: int = 0, station: int = 1) -> bytes:
    """Build an error record; the sheet gives the order of its parts, the spacing is ours."""
    echo = echo.replace(b"\r", b"").replace(b"\n", b"")
    return (
        b"2 E*ERROR* "
        + echo
        + f" *ERROR* EC {code} *PS {position} *FL {field_number} *ST {station - 1}".encode()
        + CRLF
    )


def encode_status(station: int, flags: int, firmware: str = "4.03", ident: str = "GRASPQ FASTRAK SIM") -> bytes:
    rec = f"2{station}S{flags:03X}    F31  {firmware:>6.6}{ident:<32.32}".encode("ascii") + CRLF
    assert len(rec) == STATUS_LENGTH
    return rec


# ---------------------------------------------------------------------------------------------
# Decoding


def _plausible(base: int, vals: tuple[float, ...]) -> bool:
    if not all(math.isfinite(v) for v in vals):
        return False
    if base == POSITION:
        return all(abs(v) < POSITION_LIMIT for v in vals)
    if base == EULER:
        return all(abs(v) < ANGLE_LIMIT for v in vals)
    if base in (XCOS, YCOS, ZCOS):
        return all(abs(v) < UNIT_LIMIT for v in vals)
    if base == QUATERNION:
        return abs(math.sqrt(sum(v * v for v in vals)) - 1.0) < QUAT_NORM_TOL
    return True


def decode_record(raw: bytes, items: Sequence[int], *, binary: bool) -> DataRecord | None:
    """Decode one framed data record; None when the header, a literal or a field is wrong."""
    if len(raw) != record_length(items, binary=binary):
        return None
    if raw[0] != 0x30 or raw[1] not in b"1234" or not 0x20 <= raw[2] < 0x7F:
        return None
    pos = 3
    values: dict[int, tuple[float, ...]] = {}
    for item in items:
        lay = ITEMS[item]
        if lay.literal:
            if raw[pos : pos + len(lay.literal)] != lay.literal:
                return None
            pos += len(lay.literal)
            continue
        if binary:
            n = 4 * lay.values
            vals = struct.unpack_from(f"<{lay.values}f", raw, pos)
        else:
            n = lay.ascii_width * lay.values
            try:
                vals = tuple(
                    float(raw[pos + i * lay.ascii_width : pos + (i + 1) * lay.ascii_width]) for i in range(lay.values)
                )
            except ValueError:
                return None
        pos += n
        base = base_item(item)
        if not _plausible(base, vals):
            return None
        values[base] = vals
    err = chr(raw[2])
    return DataRecord(int(chr(raw[1])), None if err == " " else err, values, bytes(raw))


class RecordParser:
    """Frame records out of a byte stream by length and header check, never by newlines.

    Feed it any chunks; it yields complete records and keeps the rest. On a bad header or a
    candidate that fails validation it drops one byte and rescans. ``dropped`` counts reasons:
    ``garbage`` (one per run of skipped bytes), ``bad_record`` (a candidate that failed: usually a
    partial record cut by the next one), ``bytes`` (total skipped).
    """

    def __init__(self, items: Sequence[int], *, binary: bool) -> None:
        self.items = check_items(items)
        self.binary = binary
        self.length = record_length(self.items, binary=binary)
        self.dropped: Counter[str] = Counter()
        self._buf = bytearray()
        self._skipping = False

    def reset(self) -> None:
        self._buf.clear()
        self._skipping = False

    @property
    def pending(self) -> int:
        return len(self._buf)

    def _skip(self, n: int) -> None:
        del self._buf[:n]
        self.dropped["bytes"] += n
        if not self._skipping:
            self._skipping = True
            self.dropped["garbage"] += 1

    def feed(self, data: bytes) -> list[Record]:
        self._buf += data
        out: list[Record] = []
        buf = self._buf
        while buf:
            lead = buf[0]
            if lead == 0x30:  # '0' data record
                if len(buf) < 2:
                    break
                if buf[1] not in b"1234":
                    self._skip(1)
                    continue
                if len(buf) < self.length:
                    break
                rec = decode_record(bytes(buf[: self.length]), self.items, binary=self.binary)
                if rec is None:
                    self.dropped["bad_record"] += 1
                    self._skip(1)
                    continue
                del buf[: self.length]
                self._skipping = False
                out.append(rec)
            elif lead == 0x32:  # '2' reply record
                got = self._reply(out)
                if got is None:
                    break
                if not got:
                    self._skip(1)
            else:
                nxt = [i for i in (buf.find(b"0"), buf.find(b"2")) if i > 0]
                self._skip(min(nxt) if nxt else len(buf))
        return out

    def _reply(self, out: list[Record]) -> bool | None:
        """Try a '2' record at the buffer start: True consumed, False not one, None need more."""
        buf = self._buf
        if len(buf) < 3:
            return None
        kind = buf[2]
        head = bytes(buf[1:16])
        if b"*ERROR*" in head or (len(buf) < 16 and head[:2] == b" E"):
            end = buf.find(CRLF, 3)
            if end < 0:
                return False if len(buf) > MAX_RECORD else None
            if b"*ERROR*" not in head:
                return False
            raw = bytes(buf[: end + 2])
            del buf[: end + 2]
            self._skipping = False
            out.append(parse_error(raw))
            return True
        if kind == ord("S") and buf[1] in b"01234":
            if len(buf) < STATUS_LENGTH:
                return None
            raw = bytes(buf[:STATUS_LENGTH])
            if raw[-2:] != CRLF:
                return False
            try:
                rec: Record = parse_status(raw)
            except ValueError:
                return False
            del buf[:STATUS_LENGTH]
            self._skipping = False
            out.append(rec)
            return True
        if kind in REPLY_LENGTHS and buf[1] in b"01234":
            n = REPLY_LENGTHS[kind]
            if len(buf) < n:
                return None
            raw = bytes(buf[:n])
            if raw[-2:] != CRLF:
                return False
            del buf[:n]
            self._skipping = False
            out.append(Reply(chr(kind), int(chr(raw[1])) or None, raw))
            return True
        return False


# ---------------------------------------------------------------------------------------------
# Units and orientation


def to_metres(position: Iterable[float], *, metric: bool) -> np.ndarray:
    """Device position (cm after ``u``, inches after ``U``) to metres, shape (3,)."""
    p = np.asarray(tuple(position), dtype=float)
    return p / 100.0 if metric else p * (CM_PER_INCH / 100.0)


def from_metres(position_m: Iterable[float], *, metric: bool) -> np.ndarray:
    p = np.asarray(tuple(position_m), dtype=float)
    return p * 100.0 if metric else p * (100.0 / CM_PER_INCH)


def euler_to_quat(az: float, el: float, roll: float) -> np.ndarray:
    """Fastrak azimuth, elevation, roll (degrees) to a unit quaternion [w, x, y, z], w >= 0.

    R = Rz(az) Ry(el) Rx(roll), intrinsic Z-Y'-X'' (FTman p.99), receiver to reference frame.
    """
    q = Rotation.from_euler("ZYX", [az, el, roll], degrees=True).as_quat(scalar_first=True)
    return canonical(q)


def quat_to_euler(q_wxyz: npt.ArrayLike) -> np.ndarray:
    """Unit quaternion [w, x, y, z] to Fastrak azimuth, elevation, roll in degrees, shape (3,)."""
    return Rotation.from_quat(np.asarray(q_wxyz, dtype=float), scalar_first=True).as_euler("ZYX", degrees=True)


def quat_to_cosines(q_wxyz: npt.ArrayLike) -> np.ndarray:
    """Attitude matrix (3, 3): columns are the receiver axes in the reference frame."""
    return Rotation.from_quat(np.asarray(q_wxyz, dtype=float), scalar_first=True).as_matrix()


def canonical(q_wxyz: npt.ArrayLike) -> np.ndarray:
    """Normalise a quaternion and pick the sign with w >= 0, shape (4,)."""
    q = np.asarray(q_wxyz, dtype=float)
    n = float(np.linalg.norm(q))
    if not n > 0.0:
        raise ValueError("a zero quaternion has no orientation")
    q = q / n
    return -q if q[0] < 0 else q
