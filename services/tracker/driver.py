"""Fastrak driver: configures the tracker over a serial port and yields receiver poses in metres.

The port is any ``serial.serial_for_url`` URL (a device, a pty path, ``socket://``); a lost port or
a silent tracker is reported and reopened with backoff, then reconfigured.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import serial
from scipy.spatial.transform import Rotation

from common.errors import DeviceError
from common.lifecycle import Backoff, Closeable, Deadline
from services.tracker import protocol as proto

log = logging.getLogger(__name__)

FORMATS = ("ascii", "binary")
ORIENTATIONS = ("quaternion", "euler")
#: s: the tracker's cycle (120 Hz, shared/hardware/fastrak.md). A record read behind newer ones of
#: its station waited in the port; it is back-dated by a cycle per newer record
CYCLE = 1.0 / 120.0


class TrackerError(DeviceError):
    """Base of the tracker driver's errors."""


class PortError(TrackerError, ConnectionError):
    """The serial port could not be opened or was lost."""


class NoResponse(TrackerError, TimeoutError):
    """The tracker sent no valid record after configuration."""


# Calls into pyserial catch Exception, not only SerialException and OSError: a port can fail in
# other ways (termios.error from tcflush on a hung-up pty, TypeError from a port closed under a
# read, ValueError), and none of it may end the service: it is an outage, reopened with backoff.


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def output_items(fmt: str, orientation: str) -> tuple[int, ...]:
    """The ``O`` list the driver uses.

    Binary: extended items (float32 either way) and a trailing space, as gt and csiro do: 32 bytes
    with a quaternion, 28 with Euler angles. ASCII: original items and CR LF (54 / 47 bytes), so one
    record fits well inside a 120 Hz cycle at 115200 baud (extended ASCII would take 96 bytes).
    """
    if fmt not in FORMATS:
        raise ValueError(f"format: {fmt!r} is not one of {', '.join(FORMATS)}")
    if orientation not in ORIENTATIONS:
        raise ValueError(f"orientation: {orientation!r} is not one of {', '.join(ORIENTATIONS)}")
    if fmt == "binary":
        return (52, 61, 50) if orientation == "quaternion" else (52, 54, 50)
    return (2, 11, 1) if orientation == "quaternion" else (2, 4, 1)


@dataclass(frozen=True)
class Alignment:
    """A fixed transform from the tracker frame to a lab frame: p_lab = R p + t, q_lab = q_R q."""

    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    @classmethod
    def from_mapping(cls, obj: Mapping[str, Any], name: str = "alignment") -> Alignment:
        """From ``{translation_m: [x, y, z], rotation_wxyz: [w, x, y, z]}``; ValueError names the field."""
        unknown = set(obj) - {"translation_m", "rotation_wxyz"}
        if unknown:
            raise ValueError(f"{name}: unknown field {sorted(unknown)[0]!r}")
        t = _floats(obj.get("translation_m", (0.0, 0.0, 0.0)), f"{name}.translation_m", 3)
        q = _floats(obj.get("rotation_wxyz", (1.0, 0.0, 0.0, 0.0)), f"{name}.rotation_wxyz", 4)
        if abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
            raise ValueError(f"{name}.rotation_wxyz: {list(q)} is not a unit quaternion")
        qn = proto.canonical(q)
        return cls((t[0], t[1], t[2]), (qn[0], qn[1], qn[2], qn[3]))

    def apply(self, position: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map a position (3,) and quaternion (4,) [w, x, y, z] from the tracker frame to the lab frame."""
        r = Rotation.from_quat(self.rotation_wxyz, scalar_first=True)
        p = r.apply(position) + np.asarray(self.translation_m)
        q = (r * Rotation.from_quat(quat, scalar_first=True)).as_quat(scalar_first=True)
        return p, proto.canonical(q)

    def invert(self, position: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The inverse of ``apply``: a lab-frame pose back to the tracker frame (for simulators)."""
        r = Rotation.from_quat(self.rotation_wxyz, scalar_first=True).inv()
        p = r.apply(np.asarray(position, dtype=float) - np.asarray(self.translation_m))
        q = (r * Rotation.from_quat(quat, scalar_first=True)).as_quat(scalar_first=True)
        return p, proto.canonical(q)


def _floats(value: Any, name: str, n: int) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: {value!r} must be a list of {n} numbers") from None
    if len(out) != n or not all(np.isfinite(out)):
        raise ValueError(f"{name}: {value!r} must be a list of {n} finite numbers")
    return out


@dataclass(frozen=True)
class TrackerPose:
    """One receiver's pose: position in metres, orientation a unit quaternion [w, x, y, z] (w >= 0)."""

    station: int
    stamp: float  # time.time() when the record was read (back-dated when newer ones came with it)
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    bit_error: str | None = None  # the header's BIT error character, None when clear


class FastrakDriver(Closeable):
    """A Fastrak on a serial port: a context manager; ``read``/``poses`` give ``TrackerPose``s.

    ``stations`` are enabled (the others disabled) and read; ``hemisphere`` is sent to each.
    ``on_error`` gets each device error record, ``on_drop(reason, detail)`` each framing drop,
    ``on_state(state, detail)`` each change between "running" and "degraded".
    """

    def __init__(
        self,
        port: str,
        *,
        baud: int = 115200,
        stations: Sequence[int] = (1,),
        fmt: str = "binary",
        orientation: str = "quaternion",
        hemisphere: Sequence[float] = (1.0, 0.0, 0.0),
        alignment: Alignment | None = None,
        silence_timeout: float = 0.5,
        retry_initial: float = 0.1,
        retry_max: float = 2.0,
        command_gap: float = 0.005,
        on_error: Callable[[proto.ErrorRecord], None] | None = None,
        on_drop: Callable[[str, str], None] | None = None,
        on_state: Callable[[str, str], None] | None = None,
    ) -> None:
        if not stations:
            raise ValueError("stations: at least one station is needed")
        for st in stations:
            if st not in proto.STATIONS:
                raise ValueError(f"stations: {st} is not one of 1-4")
        if len(hemisphere) != 3:
            raise ValueError("hemisphere: needs 3 numbers")
        self.port = port
        self.baud = int(baud)
        self.stations = tuple(sorted(set(stations)))
        self.binary = fmt == "binary"
        self.orientation = orientation
        self.items = output_items(fmt, orientation)
        self.hemisphere = tuple(float(v) for v in hemisphere)
        self.alignment = alignment
        self.silence_timeout = silence_timeout
        self.retry_initial = retry_initial
        self.retry_max = retry_max
        self.command_gap = command_gap
        self.on_error = on_error
        self.on_drop = on_drop
        self.on_state = on_state
        self.parser = proto.RecordParser(self.items, binary=self.binary)
        self.counters: Counter[str] = Counter()
        self.last_error: proto.ErrorRecord | None = None
        self._ser: serial.Serial | None = None
        self._io = threading.Lock()  # writes, open and close
        self._last_record = 0.0
        self._last_stamp: dict[int, float] = {}  # per station
        self._retry = Backoff(retry_initial, retry_max)
        self._outage: str | None = None
        self._closed = False

    # lifecycle ---------------------------------------------------------------------------
    def __enter__(self) -> FastrakDriver:
        self.open()
        return self

    @property
    def connected(self) -> bool:
        return self._ser is not None

    def open(self, *, required: bool = True) -> None:
        """Open and configure; on failure raise (``required``) or schedule a retry from ``read``."""
        self._closed = False
        try:
            self._connect()
        except (PortError, NoResponse) as exc:
            if required:
                raise
            self._lost(str(exc))

    def close(self) -> None:
        """Stop continuous output and release the port; idempotent."""
        self._closed = True
        with self._io:
            ser, self._ser = self._ser, None
            if ser is None:
                return
            try:
                ser.write(proto.stop_continuous())
                ser.flush()
            except Exception as exc:
                log.debug("tracker stop on close: %s", _describe(exc))
            finally:
                with contextlib.suppress(Exception):
                    ser.close()

    def _connect(self) -> None:
        try:
            ser: serial.Serial = serial.serial_for_url(
                self.port,
                baudrate=self.baud,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                timeout=0.02,
                write_timeout=1.0,
            )
        except Exception as exc:
            raise PortError(f"cannot open {self.port}: {exc}") from exc
        try:
            self._configure(ser)
        except NoResponse:  # before OSError: a TimeoutError is an OSError
            ser.close()
            raise
        except Exception as exc:
            with contextlib.suppress(Exception):
                ser.close()
            raise PortError(f"{self.port} failed during configuration: {_describe(exc)}") from exc
        with self._io:
            self._ser = ser
        self._last_record = time.monotonic()
        self._retry.reset()
        if self._outage is not None:
            log.info("tracker on %s resumed", self.port)
            self.counters["resumed"] += 1
        self._outage = None
        if self.on_state:
            self.on_state("running", "")

    def _send(self, ser: serial.Serial, cmd: bytes) -> None:
        with self._io:
            ser.write(cmd)
        if self.command_gap:
            time.sleep(self.command_gap)

    def _configure(self, ser: serial.Serial) -> None:
        """Stop output, drain, set units, lists, format, stations and hemisphere; check; go continuous."""
        self._send(ser, proto.stop_continuous())
        deadline = Deadline(1.0)
        quiet_since = time.monotonic()
        while not deadline.expired() and time.monotonic() - quiet_since < 0.05:
            if ser.read(4096):
                quiet_since = time.monotonic()
        ser.reset_input_buffer()
        self.parser.reset()
        self._send(ser, proto.metric_units())
        for st in proto.STATIONS:
            self._send(ser, proto.station_state(st, st in self.stations))
        for st in self.stations:
            self._send(ser, proto.output_list(st, self.items))
            self._send(ser, proto.hemisphere(st, self.hemisphere))
        self._send(ser, proto.binary_format() if self.binary else proto.ascii_format())
        self._send(ser, proto.single_record())
        seen: set[int] = set()
        deadline = Deadline(0.5)
        while not deadline.expired() and seen != set(self.stations):
            for rec in self.parser.feed(ser.read(max(1, ser.in_waiting))):
                if isinstance(rec, proto.DataRecord):
                    seen.add(rec.station)
                else:
                    self._reply(rec)
        if not seen:
            raise NoResponse(f"no valid record from the tracker on {self.port} after configuration")
        missing = set(self.stations) - seen
        if missing:
            log.warning("stations %s sent no record; is a receiver plugged in?", sorted(missing))
        self._send(ser, proto.start_continuous())
        log.info(
            "tracker on %s: stations %s, %s, %s, items %s",
            self.port,
            list(self.stations),
            "binary" if self.binary else "ascii",
            self.orientation,
            self.items,
        )

    def _lost(self, why: str) -> None:
        """Drop the port and schedule a reopen with backoff; report once per outage."""
        with self._io:
            ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()
        if self._outage is None:
            self._outage = why
            self.counters["outages"] += 1
            log.warning("tracker on %s lost: %s; retrying", self.port, why)
            if self.on_state:
                self.on_state("degraded", why)
        else:
            log.debug("tracker on %s still down: %s", self.port, why)
        self._retry.schedule()

    # reading -----------------------------------------------------------------------------
    def read(self, timeout: float = 0.1) -> list[TrackerPose]:
        """Poses that arrived within ``timeout`` s (returns as soon as there is at least one).

        While the port is down this tries to reopen it when the backoff allows; an attempt may
        take longer than ``timeout`` (drain plus a check record, under a second).
        """
        if self._closed:
            raise PortError("the driver is closed")
        deadline = Deadline(timeout)
        if self._ser is None:
            if self._retry.due():
                self.counters["reconnect_attempts"] += 1
                try:
                    self._connect()
                except (PortError, NoResponse) as exc:
                    self._lost(str(exc))
            if self._ser is None:
                time.sleep(max(0.0, min(deadline.at, self._retry.next_attempt) - time.monotonic()))
                return []
        ser = self._ser
        assert ser is not None
        out: list[TrackerPose] = []
        while True:
            try:
                data = ser.read(max(1, ser.in_waiting))
            except Exception as exc:
                self._lost(f"port error: {_describe(exc)}")
                return out
            now = time.monotonic()
            if data:
                self._feed(data, out)
                if out:
                    self._last_record = now
            if out or now >= deadline.at:
                break
        if now - self._last_record > self.silence_timeout:
            self.counters["silences"] += 1
            self._lost(f"no record for {now - self._last_record:.2f} s")
        return out

    def poses(self, stop: threading.Event | None = None, timeout: float = 0.1) -> Iterator[TrackerPose]:
        """Yield poses until ``stop`` is set (or forever), reconnecting as needed."""
        while stop is None or not stop.is_set():
            yield from self.read(timeout)

    def _feed(self, data: bytes, out: list[TrackerPose]) -> None:
        before = dict(self.parser.dropped)
        try:
            records = self.parser.feed(data)
        except Exception as exc:  # bytes the parser did not expect: a drop, never the end
            self.parser.reset()
            self.counters["dropped_undecodable"] += 1
            log.warning("tracker bytes not decodable, parser reset: %s", _describe(exc))
            if self.on_drop:
                self.on_drop("undecodable", f"{len(data)}-byte chunk from {self.port}: {_describe(exc)}")
            return
        for reason, n in self.parser.dropped.items():
            grew = n - before.get(reason, 0)
            if grew and reason != "bytes":
                self.counters[f"dropped_{reason}"] += grew
                if self.on_drop:
                    for _ in range(grew):
                        self.on_drop(reason, f"{len(data)}-byte chunk from {self.port}")
            elif grew:
                self.counters["dropped_bytes"] += grew
        now = time.time()
        newer = Counter(rec.station for rec in records if isinstance(rec, proto.DataRecord))
        for rec in records:
            if isinstance(rec, proto.DataRecord):
                # Several records of a station in one read (a busy host read late) would share the
                # read time, and consumers drop a repeated stamp: each is back-dated by a cycle per
                # newer record, never to or before the station's previous stamp.
                newer[rec.station] -= 1
                stamp = max(now - newer[rec.station] * CYCLE, self._last_stamp.get(rec.station, 0.0) + 1e-6)
                self._last_stamp[rec.station] = stamp
                try:
                    pose = self._pose(rec, stamp)
                except ValueError as exc:  # e.g. an orientation with no rotation
                    self.counters["dropped_implausible"] += 1
                    if self.on_drop:
                        self.on_drop("implausible", str(exc))
                    continue
                if pose is not None:
                    out.append(pose)
            else:
                self._reply(rec)

    def _reply(self, rec: proto.Record) -> None:
        if isinstance(rec, proto.ErrorRecord):
            self.counters["device_errors"] += 1
            self.last_error = rec
            log.warning("tracker error %s (%s) for %r", rec.code, rec.reason, rec.echo)
            if self.on_error:
                self.on_error(rec)
        else:
            self.counters["replies"] += 1

    def _pose(self, rec: proto.DataRecord, stamp: float) -> TrackerPose | None:
        if rec.station not in self.stations or rec.position is None:
            self.counters["unexpected_records"] += 1
            return None
        self.counters["records"] += 1
        if rec.bit_error is not None:
            self.counters["bit_errors"] += 1
        pos = proto.to_metres(rec.position, metric=True)
        if rec.quaternion is not None:
            quat = proto.canonical(rec.quaternion)
        elif rec.euler is not None:
            quat = proto.euler_to_quat(*rec.euler)
        else:
            return None
        if self.alignment is not None:
            pos, quat = self.alignment.apply(pos, quat)
        return TrackerPose(
            rec.station,
            stamp,
            (float(pos[0]), float(pos[1]), float(pos[2])),
            (float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])),
            rec.bit_error,
        )

    # commands while streaming ------------------------------------------------------------
    def boresight(self, station: int | None = None) -> None:
        """Make the receiver's current orientation the reference (the device's ``B``; not kept
        across a tracker power cycle)."""
        self._command(proto.boresight(self._station(station)))

    def unboresight(self, station: int | None = None) -> None:
        self._command(proto.unboresight(self._station(station)))

    def _station(self, station: int | None) -> int:
        st = self.stations[0] if station is None else station
        if st not in self.stations:
            raise ValueError(f"station: {st} is not one of the configured stations {list(self.stations)}")
        return st

    def _command(self, cmd: bytes) -> None:
        with self._io:
            ser = self._ser
            if ser is None:
                raise PortError(f"the tracker on {self.port} is not connected")
            try:
                ser.write(cmd)
            except Exception as exc:
                raise PortError(f"write to {self.port} failed: {_describe(exc)}") from exc
        self.counters["commands"] += 1
