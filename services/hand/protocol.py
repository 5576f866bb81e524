"""Allegro Hand v4 CAN frames: pure encode/decode to typed records (no bus), plus v3 detection.

Every layout and scale comes from shared/hardware/allegro.md (sections 2-4, 10).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import can
import numpy as np

from common import errors

# Message IDs (9 bits); wire id = (msg_id << 2) | device_id.
SERVO_ON = 0x40
SERVO_OFF = 0x41
TORQUE = 0x60  # + finger 0..3
POSITION_CMD = 0xE0  # + finger; documented as not implemented, never sent
SET_PERIOD = 0x81
CONFIG = 0x68  # writes flash: never sent by this package
INFO = 0x80
SERIAL = 0x88
POSITION = 0x20  # + finger
IMU = 0x30
TEMPERATURE = 0x38  # + finger
STATUS = 0x10

N_FINGERS = 4
N_JOINTS = 16
#: degrees per position count (the manual's formula is wrong, every working driver uses this)
DEG_PER_COUNT = 333.3 / 65536.0
RAD_PER_COUNT = float(np.deg2rad(DEG_PER_COUNT))
#: torque counts at normalised torque 1.0 (v4)
TORQUE_FULL_SCALE = 1200
#: per-joint torque clamps in counts (Wonik AllegroHandDrv.cpp, sheet section 8), joints 0..15
TORQUE_CLAMPS = np.array([375, 675, 450, 285] * 3 + [525, 405, 270, 270], dtype=np.int64)

_INT16x4 = struct.Struct("<4h")


class ProtocolError(errors.ProtocolError):
    """A CAN frame that cannot be decoded as Allegro v4."""

    reason = "garbled"


class UnknownId(ProtocolError):
    """An arbitration id that is not in the v4 message table."""

    reason = "unknown_id"


class Garbled(ProtocolError):
    """A known id with a wrong length or an impossible payload."""

    reason = "garbled"


# ---------------------------------------------------------------- records


@dataclass(frozen=True)
class StatusBits:
    """Status byte (info byte 6 or message 0x10), sheet section 4.4."""

    raw: int

    @property
    def servo_on(self) -> bool:
        return bool(self.raw & 0x01)

    @property
    def temperature_fault(self) -> bool:
        return bool(self.raw & 0x02)

    @property
    def throttling(self) -> bool:
        return bool(self.raw & 0x04)

    @property
    def comm_timeout(self) -> bool:
        return bool(self.raw & 0x08)

    @property
    def palm_fault(self) -> bool:
        return bool(self.raw & 0x10)

    def as_dict(self) -> dict[str, bool]:
        return {
            "servo_on": self.servo_on,
            "temperature_fault": self.temperature_fault,
            "throttling": self.throttling,
            "comm_timeout": self.comm_timeout,
            "palm_fault": self.palm_fault,
        }


@dataclass(frozen=True)
class Position:
    """Position report of one finger: 4 raw counts, proximal to distal."""

    finger: int
    raw: tuple[int, int, int, int]

    @property
    def radians(self) -> np.ndarray:
        return np.asarray(self.raw, dtype=np.float64) * RAD_PER_COUNT

    @property
    def degrees(self) -> np.ndarray:
        return np.asarray(self.raw, dtype=np.float64) * DEG_PER_COUNT


@dataclass(frozen=True)
class Temperature:
    """Temperatures of one finger's 4 joints, signed degrees C."""

    finger: int
    celsius: tuple[int, int, int, int]


@dataclass(frozen=True)
class Info:
    """Information reply (0x80)."""

    hw_version: int
    fw_version: int
    left: bool
    palm_temperature: int
    status: StatusBits

    @property
    def generation(self) -> int:
        """Hand generation from the HW version high byte (4 on v4)."""
        return self.hw_version >> 8


@dataclass(frozen=True)
class Serial:
    """Serial number reply (0x88), trailing NULs stripped."""

    text: str


@dataclass(frozen=True)
class Status:
    """Status message (0x10)."""

    status: StatusBits


@dataclass(frozen=True)
class Imu:
    """IMU quaternion W, X, Y, Z as raw int16 (no published scale)."""

    raw: tuple[int, int, int, int]


@dataclass(frozen=True)
class Torque:
    """Host torque command for one finger, counts."""

    finger: int
    counts: tuple[int, int, int, int]


@dataclass(frozen=True)
class Servo:
    """Host servo on/off command."""

    on: bool


@dataclass(frozen=True)
class Period:
    """Host set-period command, milliseconds (0 = off). ``status`` is None for the 6-byte form."""

    position: int
    imu: int
    temperature: int
    status: int | None


@dataclass(frozen=True)
class Config:
    """Host config command (writes flash on a real hand); decoded only to recognise it."""

    data: bytes


@dataclass(frozen=True)
class PositionCommand:
    """Host set-position command (documented as not implemented in firmware)."""

    finger: int
    data: bytes


@dataclass(frozen=True)
class Request:
    """An RTR (remote) frame: a request for ``msg_id``."""

    msg_id: int


Record = (
    Position | Temperature | Info | Serial | Status | Imu | Torque | Servo | Period | Config | PositionCommand | Request
)

# Records that only a host sends; seeing one on the host side means another program drives the hand.
HOST_RECORDS = (Torque, Servo, Period, Config, PositionCommand)


# ---------------------------------------------------------------- ids


def arbitration_id(msg_id: int, device: int = 0) -> int:
    """11-bit wire id for a message id and device id 0..3."""
    if not 0 <= device <= 3:
        raise ValueError(f"device id must be 0..3, got {device}")
    return (msg_id << 2) | device


def split_id(arb_id: int) -> tuple[int, int]:
    """(msg_id, device) of an 11-bit wire id."""
    return (arb_id & 0x7FC) >> 2, arb_id & 0x3


_KNOWN = {SERVO_ON, SERVO_OFF, SET_PERIOD, CONFIG, INFO, SERIAL, STATUS, IMU}
_KNOWN |= {TORQUE + f for f in range(4)} | {POSITION + f for f in range(4)}
_KNOWN |= {TEMPERATURE + f for f in range(4)} | {POSITION_CMD + f for f in range(4)}


def is_known(msg_id: int) -> bool:
    return msg_id in _KNOWN


def looks_like_v3(arb_id: int) -> bool:
    """True if ``arb_id`` fits the v3 scheme (cmd << 6 | dest << 3 | src) and is no v4 id.

    v3 nodes are 1..6 and commands 0x01..0x15 (sheet section 10); v3 hands stream positions as
    QUERY_CONTROL_DATA (0x0F) from sources 3..6.
    """
    if arb_id > 0x7FF or is_known(split_id(arb_id)[0]):
        return False
    cmd, dest, src = arb_id >> 6, (arb_id >> 3) & 7, arb_id & 7
    return 0x01 <= cmd <= 0x15 and 1 <= dest <= 6 and 1 <= src <= 6 and dest != src


# ---------------------------------------------------------------- decode


def decode(arb_id: int, data: bytes | bytearray, *, remote: bool = False, extended: bool = False) -> Record:
    """Decode one frame (either direction) into a record.

    Raises :class:`UnknownId` for ids outside the v4 table (and extended ids) and
    :class:`Garbled` for a known id with a wrong length.
    """
    if extended or arb_id > 0x7FF:
        raise UnknownId(f"extended or out-of-range id 0x{arb_id:X}")
    msg_id, _ = split_id(arb_id)
    if not is_known(msg_id):
        raise UnknownId(f"unknown id 0x{arb_id:03X} (msg 0x{msg_id:02X})")
    if remote:
        return Request(msg_id)
    data = bytes(data)
    n = len(data)

    def need(*lengths: int) -> None:
        if n not in lengths:
            raise Garbled(f"id 0x{arb_id:03X}: length {n}, expected {lengths}")

    if POSITION <= msg_id < POSITION + 4:
        need(8)
        return Position(msg_id & 0x07, _INT16x4.unpack(data))
    if TEMPERATURE <= msg_id < TEMPERATURE + 4:
        need(4)
        return Temperature(msg_id & 0x07, struct.unpack("<4b", data))
    if msg_id == INFO:
        need(7)
        hw, fw = struct.unpack_from("<HH", data)
        return Info(hw, fw, data[4] != 0, struct.unpack_from("<b", data, 5)[0], StatusBits(data[6]))
    if msg_id == SERIAL:
        need(*range(1, 9))
        try:
            text = data.rstrip(b"\x00").decode("ascii")
        except UnicodeDecodeError as exc:
            raise Garbled(f"serial not ASCII: {data.hex()}") from exc
        return Serial(text)
    if msg_id == STATUS:
        need(1)
        return Status(StatusBits(data[0]))
    if msg_id == IMU:
        need(8)
        return Imu(_INT16x4.unpack(data))
    if TORQUE <= msg_id < TORQUE + 4:
        need(8)
        return Torque(msg_id & 0x07, _INT16x4.unpack(data))
    if msg_id in (SERVO_ON, SERVO_OFF):
        need(0)
        return Servo(msg_id == SERVO_ON)
    if msg_id == SET_PERIOD:
        need(6, 8)
        if n == 6:
            p, i, t = struct.unpack("<3H", data)
            return Period(p, i, t, None)
        p, i, t, s = struct.unpack("<4H", data)
        return Period(p, i, t, s)
    if msg_id == CONFIG:
        return Config(data)
    return PositionCommand(msg_id & 0x07, data)


def decode_message(msg: can.Message) -> Record:
    """:func:`decode` for a python-can message."""
    return decode(msg.arbitration_id, msg.data, remote=msg.is_remote_frame, extended=msg.is_extended_id)


# ---------------------------------------------------------------- encode


def _msg(msg_id: int, device: int, data: bytes = b"", *, remote: bool = False, dlc: int = 0) -> can.Message:
    return can.Message(
        arbitration_id=arbitration_id(msg_id, device),
        is_extended_id=False,
        is_remote_frame=remote,
        data=None if remote else data,
        dlc=dlc if remote else len(data),
    )


def servo(on: bool, device: int = 0) -> can.Message:
    return _msg(SERVO_ON if on else SERVO_OFF, device)


def set_period(
    position_ms: int,
    imu_ms: int = 0,
    temperature_ms: int = 0,
    status_ms: int | None = 0,
    device: int = 0,
) -> can.Message:
    """Set-period frame; 8 bytes per MAN4, or the Wonik 6-byte form when ``status_ms`` is None."""
    if status_ms is None:
        return _msg(SET_PERIOD, device, struct.pack("<3H", position_ms, imu_ms, temperature_ms))
    return _msg(SET_PERIOD, device, struct.pack("<4H", position_ms, imu_ms, temperature_ms, status_ms))


def clamp_torques(counts: np.ndarray, clamps: np.ndarray = TORQUE_CLAMPS) -> np.ndarray:
    """Round and clip 16 torque set-points to the per-joint clamps (counts)."""
    c = np.asarray(counts, dtype=np.float64).reshape(N_JOINTS)
    c = np.nan_to_num(c, nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.rint(c), -clamps, clamps).astype(np.int64)


def torque_frames(counts: np.ndarray, device: int = 0) -> list[can.Message]:
    """4 torque frames for 16 int16 counts (not clamped here: see :func:`clamp_torques`)."""
    c = np.asarray(counts).reshape(N_JOINTS)
    c = np.clip(c, -32768, 32767).astype(np.int64)
    return [_msg(TORQUE + f, device, _INT16x4.pack(*(int(x) for x in c[4 * f : 4 * f + 4]))) for f in range(N_FINGERS)]


def request(msg_id: int, device: int = 0, dlc: int = 0) -> can.Message:
    """An RTR frame asking for ``msg_id`` (info 0x80, serial 0x88, positions, temperatures...)."""
    return _msg(msg_id, device, remote=True, dlc=dlc)


def position_frame(finger: int, raw: tuple[int, ...] | np.ndarray, device: int = 0) -> can.Message:
    return _msg(POSITION + finger, device, _INT16x4.pack(*(int(x) for x in raw)))


def radians_to_raw(q: np.ndarray) -> np.ndarray:
    """Angles (rad) to int16 position counts, saturated."""
    raw = np.rint(np.asarray(q, dtype=np.float64) / RAD_PER_COUNT)
    return np.clip(raw, -32768, 32767).astype(np.int64)


def temperature_frame(finger: int, celsius: tuple[int, ...] | np.ndarray, device: int = 0) -> can.Message:
    vals = [int(np.clip(round(float(x)), -128, 127)) for x in celsius]
    return _msg(TEMPERATURE + finger, device, struct.pack("<4b", *vals))


def info_frame(info: Info, device: int = 0) -> can.Message:
    data = struct.pack(
        "<HHBbB",
        info.hw_version,
        info.fw_version,
        1 if info.left else 0,
        int(np.clip(info.palm_temperature, -128, 127)),
        info.status.raw & 0xFF,
    )
    return _msg(INFO, device, data)


def serial_frame(text: str, device: int = 0) -> can.Message:
    raw = text.encode("ascii")[:8]
    return _msg(SERIAL, device, raw.ljust(8, b"\x00"))


def status_frame(status: StatusBits, device: int = 0) -> can.Message:
    return _msg(STATUS, device, bytes([status.raw & 0xFF]))
