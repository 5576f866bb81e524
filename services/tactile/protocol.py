"""OptoForce General DAQ serial protocol (header ``AA 07 08``): framing, decoding, config packets.

Pure functions and parsers over bytes; no port. See ../shared/hardware/optoforce.md.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass

from common import errors

HEADER_DATA = b"\xaa\x07\x08"
HEADER_ACK = b"\xaa\x00\x50\x01"
HEADER_SERIAL = b"\xaa\x00\x12\x08"
HEADER_CONFIG = b"\xaa\x00\x32\x03"
SERIAL_QUERY = b"\xab\x00\x12\x08\x00\xc5"

ACK_LENGTH = 7
SERIAL_LENGTH = 14
CONFIG_LENGTH = 9
# n (header byte 3) -> (force words, channels, axes per channel)
DATA_LAYOUTS: dict[int, tuple[int, int, int]] = {
    0x0A: (3, 1, 3),  # single-channel 3-axis, 16 bytes
    0x1C: (12, 4, 3),  # 4-channel 3-axis, 34 bytes
    0x10: (6, 1, 6),  # single-channel 6-axis, 22 bytes
}

# Speed in Hz -> speed code (= sample period in ms); 0 stops the stream.
SPEED_CODES: dict[int, int] = {0: 0, 1000: 1, 333: 3, 100: 10, 30: 33, 10: 100}
# Low-pass cut-off in Hz -> filter code; 0 means no filter.
FILTER_CODES: dict[float, int] = {0: 0, 500: 1, 150: 2, 50: 3, 15: 4, 5: 5, 1.5: 6}
ZERO_SET = 255
ZERO_CLEAR = 0

# Status word (bits 15..0), layout from blmc / alk status.py (untested on hardware).
STATUS_DAQ_ERROR_SHIFT = 13
STATUS_SENSOR_ERROR_SHIFT = 10
STATUS_INVALID_MASK = 0xFC00
STATUS_OVERLOAD_MASK = 0x03F0
STATUS_MULTIPLE = 0x0008
STATUS_SENSOR_MASK = 0x0007
OVERLOAD_BITS = {"fx": 9, "fy": 8, "fz": 7, "tx": 6, "ty": 5, "tz": 4}
DAQ_ERRORS = {0: "", 1: "daq_error", 2: "communication_error"}
SENSOR_ERRORS = {0: "", 1: "sensor_not_detected", 2: "sensor_failure", 4: "temperature_error"}

COUNTER_MODULO = 1 << 16


class ProtocolError(errors.ProtocolError):
    """A value cannot be encoded in the OptoForce protocol."""


def checksum(data: bytes) -> int:
    """16-bit byte sum, the checksum of every OptoForce frame and packet."""
    return sum(data) & 0xFFFF


def with_checksum(body: bytes) -> bytes:
    """``body`` followed by its checksum, high byte first."""
    return body + struct.pack(">H", checksum(body))


# ---------------------------------------------------------------- records


@dataclass(frozen=True)
class DataFrame:
    """One DAQ sample: counter, status word and raw counts (Fx Fy Fz per channel)."""

    counter: int
    status: int
    counts: tuple[int, ...]
    channels: int = 1
    axes: int = 3

    def channel(self, k: int) -> tuple[int, ...]:
        """Counts of channel ``k`` (0-based), ``axes`` values."""
        return self.counts[k * self.axes : (k + 1) * self.axes]

    @property
    def valid(self) -> bool:
        """False when the DAQ reports a DAQ or sensor error (status bits 15-10)."""
        return not self.status & STATUS_INVALID_MASK


@dataclass(frozen=True)
class Ack:
    """Acknowledgement of a config packet (``AA 00 50 01 <status>``)."""

    status: int


@dataclass(frozen=True)
class SerialNumber:
    """Reply to the serial-number query."""

    serial: str


@dataclass(frozen=True)
class Skipped:
    """A run of bytes that was not a valid frame; one record per burst.

    ``reason`` is what started the burst: ``checksum`` (a header with a bad checksum),
    ``unknown_frame`` (an ``AA 01``-style frame nobody decodes) or ``resync`` (garbage).
    """

    reason: str
    nbytes: int


Record = DataFrame | Ack | SerialNumber | Skipped


def encode_data(counter: int, status: int, counts: tuple[int, ...] | list[int]) -> bytes:
    """A data frame as the DAQ sends it; ``counts`` has 3, 12 or 6 int16 values."""
    n = 4 + 2 * len(counts)
    if n not in DATA_LAYOUTS:
        raise ProtocolError(f"no data frame layout holds {len(counts)} force words")
    clipped = [max(-32768, min(32767, int(c))) for c in counts]
    body = (
        HEADER_DATA
        + bytes([n])
        + struct.pack(f">HH{len(counts)}h", counter % COUNTER_MODULO, status & 0xFFFF, *clipped)
    )
    return with_checksum(body)


def decode_data(frame: bytes) -> DataFrame:
    """Decode a complete data frame whose header and checksum were already checked."""
    words, channels, axes = DATA_LAYOUTS[frame[3]]
    counter, status, *counts = struct.unpack_from(f">HH{words}h", frame, 4)
    return DataFrame(counter, status, tuple(counts), channels, axes)


def encode_ack(status: int = 0) -> bytes:
    return with_checksum(HEADER_ACK + bytes([status & 0xFF]))


def encode_serial(serial: str) -> bytes:
    text = serial.encode("ascii", "replace")[:8].ljust(8, b" ")
    return with_checksum(HEADER_SERIAL + text)


# ---------------------------------------------------------------- config packets


@dataclass(frozen=True)
class Config:
    """Sampling speed (Hz), low-pass filter (Hz, 0 = none) and zero flag of one DAQ."""

    speed: int = 100
    filter: float = 15
    zero: bool = False


def speed_code(speed_hz: int) -> int:
    try:
        return SPEED_CODES[int(speed_hz)]
    except (KeyError, ValueError, TypeError):
        raise ProtocolError(f"speed must be one of {sorted(SPEED_CODES)} Hz, got {speed_hz!r}") from None


def filter_code(filter_hz: float) -> int:
    for hz, code in FILTER_CODES.items():
        if float(filter_hz) == float(hz):
            return code
    raise ProtocolError(f"filter must be one of {sorted(FILTER_CODES)} Hz, got {filter_hz!r}")


def encode_config(config: Config) -> bytes:
    """The 9-byte config packet ``AA 00 32 03 speed filter zero chk``."""
    zero = ZERO_SET if config.zero else ZERO_CLEAR
    body = HEADER_CONFIG + bytes([speed_code(config.speed), filter_code(config.filter), zero])
    return with_checksum(body)


def decode_config(packet: bytes) -> Config:
    """Inverse of :func:`encode_config`; unknown codes raise ProtocolError."""
    if len(packet) != CONFIG_LENGTH or packet[:4] != HEADER_CONFIG:
        raise ProtocolError("not a config packet")
    if checksum(packet[:7]) != struct.unpack_from(">H", packet, 7)[0]:
        raise ProtocolError("config packet checksum mismatch")
    speeds = {code: hz for hz, code in SPEED_CODES.items()}
    filters = {code: hz for hz, code in FILTER_CODES.items()}
    if packet[4] not in speeds or packet[5] not in filters:
        raise ProtocolError(f"unknown speed/filter code {packet[4]}/{packet[5]}")
    return Config(speeds[packet[4]], filters[packet[5]], packet[6] == ZERO_SET)


# ---------------------------------------------------------------- status word


def status_flags(status: int) -> dict[str, object]:
    """The status word spelled out: errors, overloaded axes, sensor the error refers to."""
    return {
        "daq_error": DAQ_ERRORS.get(status >> STATUS_DAQ_ERROR_SHIFT & 7, "daq_error_other"),
        "sensor_error": SENSOR_ERRORS.get(status >> STATUS_SENSOR_ERROR_SHIFT & 7, "sensor_error_other"),
        "overload": [axis for axis, bit in OVERLOAD_BITS.items() if status >> bit & 1],
        "multiple": bool(status & STATUS_MULTIPLE),
        "sensor": status & STATUS_SENSOR_MASK,
    }


def status_channels(status: int, channels: int) -> set[int]:
    """0-based channels an error/overload status refers to.

    Single-channel DAQs: that channel. 4-channel DAQs: the sensor number in bits 2-0; when
    bit 3 ("multiple") is set or no number is given, every channel (the layout is not
    confirmed on hardware, so this errs on the side of flagging).
    """
    if channels == 1:
        return {0}
    number = status & STATUS_SENSOR_MASK
    if status & STATUS_MULTIPLE or not 1 <= number <= channels:
        return set(range(channels))
    return {number - 1}


def encode_status(
    overload: dict[int, list[str]] | None = None,
    sensor_error: dict[int, int] | None = None,
    daq_error: int = 0,
) -> int:
    """Status word for per-channel overloads (axis names) and sensor error codes (simulator)."""
    overload = {k: v for k, v in (overload or {}).items() if v}
    sensor_error = {k: v for k, v in (sensor_error or {}).items() if v}
    status = (daq_error & 7) << STATUS_DAQ_ERROR_SHIFT
    for axes in overload.values():
        for axis in axes:
            status |= 1 << OVERLOAD_BITS[axis]
    for code in sensor_error.values():
        status |= (code & 7) << STATUS_SENSOR_ERROR_SHIFT
    flagged = sorted(set(overload) | set(sensor_error))
    if flagged:
        status |= (flagged[0] + 1) & STATUS_SENSOR_MASK
        if len(flagged) > 1:
            status |= STATUS_MULTIPLE
    return status


# ---------------------------------------------------------------- stream parser


class FrameParser:
    """Incremental DAQ -> host framing: feed bytes, get records.

    Scans for a known header, takes the length from it, checks the checksum and on any
    mismatch advances one byte. Bytes that are not part of a valid frame are reported as
    one :class:`Skipped` record per burst, emitted when the next valid frame is found.
    """

    MAX_BUFFER = 1 << 16

    def __init__(self) -> None:
        self._buf = bytearray()
        self._skip_reason = ""
        self._skip_bytes = 0

    def feed(self, data: bytes) -> list[Record]:
        """Append ``data`` and return every record completed by it."""
        self._buf += data
        return list(self._parse())

    def _skip(self, n: int, reason: str) -> None:
        if not self._skip_bytes:
            self._skip_reason = reason
        self._skip_bytes += n
        del self._buf[:n]

    def _flush_skip(self) -> Iterator[Skipped]:
        if self._skip_bytes:
            yield Skipped(self._skip_reason, self._skip_bytes)
            self._skip_bytes = 0

    def _parse(self) -> Iterator[Record]:
        buf = self._buf
        while buf:
            start = buf.find(0xAA)
            if start < 0:
                self._skip(len(buf), "resync")
                break
            if start:
                self._skip(start, "resync")
            if len(buf) < 4:
                break
            length, kind = self._classify(bytes(buf[:4]))
            if kind == "unknown":
                self._skip(1, "unknown_frame" if buf[1] == 0x01 else "resync")
                continue
            if len(buf) < length:
                break
            frame = bytes(buf[:length])
            if checksum(frame[:-2]) != struct.unpack_from(">H", frame, length - 2)[0]:
                self._skip(1, "checksum")
                continue
            yield from self._flush_skip()
            del buf[:length]
            if kind == "data":
                yield decode_data(frame)
            elif kind == "ack":
                yield Ack(frame[4])
            else:
                yield SerialNumber(frame[4:12].decode("ascii", "replace").strip())
        if len(buf) > self.MAX_BUFFER:  # cannot happen with known lengths; keeps memory bounded
            self._skip(len(buf), "resync")

    @staticmethod
    def _classify(head: bytes) -> tuple[int, str]:
        if head[:3] == HEADER_DATA and head[3] in DATA_LAYOUTS:
            return head[3] + 6, "data"
        if head == HEADER_ACK:
            return ACK_LENGTH, "ack"
        if head == HEADER_SERIAL:
            return SERIAL_LENGTH, "serial"
        return 0, "unknown"

    def pending(self) -> int:
        """Bytes buffered but not yet framed."""
        return len(self._buf)


class CommandParser:
    """Host -> DAQ framing for the simulator: config packets and the serial-number query."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.rejected = 0

    def feed(self, data: bytes) -> list[Config | str]:
        """Return decoded :class:`Config` packets and ``"serial"`` for serial queries."""
        buf = self._buf
        buf += data
        out: list[Config | str] = []
        while buf:
            start = next((i for i, b in enumerate(buf) if b in (0xAA, 0xAB)), len(buf))
            if start:
                self.rejected += start
                del buf[:start]
                continue
            packet = SERIAL_QUERY if buf[0] == 0xAB else HEADER_CONFIG
            length = len(SERIAL_QUERY) if buf[0] == 0xAB else CONFIG_LENGTH
            head = bytes(buf[: min(len(buf), len(packet) if buf[0] == 0xAB else 4)])
            if not packet.startswith(head):
                self.rejected += 1
                del buf[:1]
                continue
            if len(buf) < length:
                break
            if buf[0] == 0xAB:
                out.append("serial")
                del buf[:length]
                continue
            try:
                out.append(decode_config(bytes(buf[:length])))
                del buf[:length]
            except ProtocolError:
                self.rejected += 1
                del buf[:1]
        return out


# ---------------------------------------------------------------- counter


class CounterTracker:
    """Counts frames lost between consecutive sample counters (free-running u16, wraps).

    The counter step per frame is not documented (1 in one capture, 10 in another), so it is
    learnt as the smallest positive step seen; a step of k times that means k - 1 lost frames.
    """

    def __init__(self, step: int | None = None) -> None:
        self.step = step
        self._fixed = step is not None
        self.last: int | None = None

    def reset(self) -> None:
        """Forget the last counter (after a reconnect or a skip)."""
        self.last = None

    def update(self, counter: int) -> int:
        """Record ``counter``; return how many frames were lost before it."""
        last, self.last = self.last, counter
        if last is None:
            return 0
        delta = (counter - last) % COUNTER_MODULO
        if delta == 0:
            return 0
        if self.step is None or (not self._fixed and delta < self.step):
            self.step = delta
            return 0
        return max(0, delta // self.step - 1)
