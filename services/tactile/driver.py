"""OptoForce DAQ driver: one reader thread per serial port, samples in newtons per finger.

Ports are opened with ``serial.serial_for_url`` (device path, pty, ``socket://``), configured
on open (ack checked), re-opened with backoff after an unplug.

The DAQ reports the force acting *on* the sensor (compression reads Fz < 0, docs/hardware.md);
samples carry the force the fingertip applies to what it touches, in the sensor frame
(compression +z), converted per sensor by ``axes @ ((counts - offset) / scale)`` where ``axes`` is
``sign`` times an optional 3x3 axis map, both from the configuration (default sign -1).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import serial

from common.errors import DeviceError
from common.lifecycle import Backoff, Closeable, Deadline, Drops
from common.messages import FINGERS
from services.tactile import protocol as p

log = logging.getLogger(__name__)

PLACEHOLDER_SCALE = (400.9, 400.9, 400.9)  # OMD-20-SE-40N "40 N @ 16037 counts"; not per axis
BAUDRATE = 1_000_000
READ_TIMEOUT = 0.05  # s; bounds how long a reader waits for bytes (and notices a stop)
SATURATED = 32767
#: DAQ force -> published force: the reaction (Newton's third law), so every axis is negated.
#: Sources (docs/hardware.md): ARQ-CRISP/optoforce_publisher ``invert`` (default false; "If true,
#: the force vectors will point outwards in RViz visualization"), the OMD-45 capture in
#: alknemeyer/optoforce tests/test-data.bin (loads down to Fz = -3,316 counts, about -1,100 N),
#: Stanford SAI2's driver (``if(optoPackage.Fz < 0) // compression``).
DAQ_SIGN = -1.0
ORTHONORMAL_TOL = 1e-3

Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]

DropHook = Callable[[str, str], None]  # (reason, detail), once per dropped frame or burst
StateHook = Callable[[int, str, str], None]  # (port index, state, detail)


class TactileError(DeviceError):
    """Base of the tactile driver's errors."""


class AckTimeout(TactileError, TimeoutError):
    """The DAQ did not acknowledge a config packet in time."""


class NotConnected(TactileError, ConnectionError):
    """The port is not open (unplugged, or not yet up)."""


@dataclass(frozen=True)
class PortSpec:
    """One DAQ: its URL and the finger of each channel (1-based channel -> finger)."""

    url: str
    channels: Mapping[int, str] = field(default_factory=lambda: dict(enumerate(FINGERS, 1)))


@dataclass(frozen=True)
class Sample:
    """One DAQ sample converted to newtons.

    ``stamp`` is the estimated capture time (``time.time()`` clock): the receive time minus one
    sample period per newer frame read in the same chunk.
    """

    stamp: float
    port: int
    counter: int
    forces: dict[str, tuple[float, float, float]]
    overload: dict[str, bool]
    errors: dict[str, str]  # finger -> "" or the DAQ/sensor error name
    counts: tuple[int, ...]
    status: int
    lost: int = 0  # frames missing just before this one (counter gap)
    raw: dict[str, tuple[int, int, int]] = field(default_factory=dict)  # finger -> counts, untared


class _PortReader:
    """Owns one port: connect + configure with backoff, read, parse, convert, deliver."""

    def __init__(self, driver: OptoForceDriver, index: int, spec: PortSpec) -> None:
        self.driver = driver
        self.index = index
        self.spec = spec
        self.serial_number = ""
        self.channels = 0  # learnt from the first data frame (1 or 4)
        self.state = "closed"
        self.detail = ""
        self.connects = 0
        self.losses = 0
        self._ser: serial.Serial | None = None
        self._write_lock = threading.Lock()
        self._acks = 0
        self._ack_cond = threading.Condition()
        self._parser = p.FrameParser()
        self._counter = p.CounterTracker()
        self._last_stamp = 0.0
        self._thread = threading.Thread(target=self._run, name=f"optoforce-{index}", daemon=True)
        self._connected = threading.Event()

    # ---------------------------------------------------------------- control

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout)

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout: float) -> bool:
        return self._connected.wait(timeout)

    def send_config(self, config: p.Config, timeout: float) -> None:
        """Write a config packet and wait for its ack (raises AckTimeout / NotConnected)."""
        ser = self._ser
        if ser is None or not self.connected:
            raise NotConnected(f"{self.spec.url}: not connected")
        with self._ack_cond:
            before = self._acks
        try:
            with self._write_lock:
                ser.write(p.encode_config(config))
                ser.flush()
        except (serial.SerialException, OSError) as exc:
            raise NotConnected(f"{self.spec.url}: write failed: {exc}") from exc
        deadline = Deadline(timeout)
        with self._ack_cond:
            while self._acks == before:
                left = deadline.left()
                if left <= 0:
                    raise AckTimeout(f"{self.spec.url}: no ack to the config packet in {timeout} s")
                self._ack_cond.wait(left)

    def _set_state(self, state: str, detail: str = "") -> None:
        if (state, detail) == (self.state, self.detail):
            return
        self.state, self.detail = state, detail
        self.driver._on_state(self.index, state, detail)

    # ---------------------------------------------------------------- thread

    def _run(self) -> None:
        drv = self.driver
        retry = Backoff(*drv.backoff)
        while not drv._stop.is_set():
            try:
                self._ser = serial.serial_for_url(
                    self.spec.url, baudrate=BAUDRATE, timeout=READ_TIMEOUT, write_timeout=1.0
                )
            except Exception as exc:  # SerialException, OSError, termios.error, ...: all mean "not yet"
                self._set_state("waiting", f"cannot open {self.spec.url}: {exc}")
                drv._stop.wait(retry.failed())
                continue
            try:
                self._configure()
                retry.reset()
                self._read_loop()
            except AckTimeout as exc:  # a TimeoutError, so an OSError: before the port errors
                self._set_state("waiting", str(exc))
                drv._stop.wait(retry.failed())
            except (serial.SerialException, OSError) as exc:
                self.losses += 1
                self._set_state("lost", f"{self.spec.url}: {exc}")
            except Exception:  # a bug must not end the reader: log it, reopen the port
                log.exception("port %d: reader failed, reopening %s", self.index, self.spec.url)
                self._set_state("lost", "reader error")
                drv._stop.wait(retry.failed())
            finally:
                self._connected.clear()
                ser, self._ser = self._ser, None
                with contextlib.suppress(Exception):
                    if ser is not None:
                        ser.close()
        self._set_state("closed")

    def _configure(self) -> None:
        """Flush stale bytes, send the config until acked (frames before the ack are old)."""
        drv = self.driver
        ser = self._ser
        assert ser is not None
        with contextlib.suppress(serial.SerialException, OSError, AttributeError):
            ser.reset_input_buffer()
        self._parser = p.FrameParser()
        self._counter.reset()
        config = p.Config(drv.speed, drv.filter, drv.zero_on_open)
        for _attempt in range(drv.ack_retries):
            with self._write_lock:
                ser.write(p.encode_config(config))
                ser.flush()
            deadline = Deadline(drv.ack_timeout)
            while not deadline.expired() and not drv._stop.is_set():
                data = ser.read(ser.in_waiting or 1)
                if any(isinstance(r, p.Ack) for r in self._parser.feed(data)):
                    if drv.query_serial:
                        self._query_serial(ser)
                    self.connects += 1
                    self._connected.set()
                    self._set_state("connected", self.spec.url)
                    return
            if drv._stop.is_set():
                return
        raise AckTimeout(f"{self.spec.url}: no ack to the config packet after {drv.ack_retries} tries")

    def _query_serial(self, ser: serial.Serial) -> None:
        """Ask for the serial number (scales may be keyed by it); frames meanwhile are dropped."""
        with self._write_lock:
            ser.write(p.SERIAL_QUERY)
        deadline = Deadline(self.driver.serial_timeout)
        while not deadline.expired():
            for record in self._parser.feed(ser.read(ser.in_waiting or 1)):
                if isinstance(record, p.SerialNumber):
                    self.serial_number = record.serial
                    return
        log.info("%s: no reply to the serial-number query", self.spec.url)

    def _read_loop(self) -> None:
        drv = self.driver
        ser = self._ser
        assert ser is not None
        while not drv._stop.is_set():
            data = ser.read(ser.in_waiting or 1)
            if not data:
                continue
            now = time.time()
            frames: list[p.DataFrame] = []
            for record in self._parser.feed(data):
                if isinstance(record, p.DataFrame):
                    frames.append(record)
                elif isinstance(record, p.Skipped):
                    drv._drop(record.reason, f"port {self.index}: {record.nbytes} bytes skipped")
                elif isinstance(record, p.Ack):
                    with self._ack_cond:
                        self._acks += 1
                        self._ack_cond.notify_all()
                elif isinstance(record, p.SerialNumber):
                    self.serial_number = record.serial
            if frames:
                self._deliver(frames, now)

    def _deliver(self, frames: list[p.DataFrame], now: float) -> None:
        drv = self.driver
        lost = [self._counter.update(f.counter) for f in frames]
        for n in lost:
            for _ in range(min(n, 1000)):
                drv._drop("counter_gap", f"port {self.index}: {n} frame(s) missing")
        keep = range(len(frames))
        if len(frames) > drv.behind_frames:
            # More than behind_frames samples waited in one read: we were behind the port.
            for _ in range(len(frames) - 1):
                drv._drop("behind", f"port {self.index}: {len(frames)} frames queued, skipping")
            keep = range(len(frames) - 1, len(frames))
        period = 1.0 / drv.speed if drv.speed else 0.0
        for i in keep:
            # Back-dated by the sample period from the read time, but never before the previous
            # sample: a late read must not make stamps run backwards (consumers drop those).
            stamp = max(now - (len(frames) - 1 - i) * period, self._last_stamp + 1e-6)
            self._last_stamp = stamp
            drv._put(self._convert(frames[i], stamp, lost[i]))

    def _convert(self, frame: p.DataFrame, stamp: float, lost: int) -> Sample:
        if not self.channels:
            self.channels = frame.channels
        flagged = p.status_channels(frame.status, frame.channels) if frame.status else set()
        flags = p.status_flags(frame.status) if frame.status else {}
        error = str(flags.get("daq_error") or flags.get("sensor_error") or "")
        forces: dict[str, tuple[float, float, float]] = {}
        overload: dict[str, bool] = {}
        errors: dict[str, str] = {}
        raw: dict[str, tuple[int, int, int]] = {}
        for channel, finger in self.spec.channels.items():
            k = channel - 1
            if k >= frame.channels:
                continue
            counts = frame.channel(k)[:3]
            raw[finger] = (counts[0], counts[1], counts[2])
            forces[finger] = self.driver.convert(finger, self.serial_number, counts)
            overload[finger] = bool((k in flagged and flags.get("overload")) or max(map(abs, counts)) >= SATURATED)
            errors[finger] = error if k in flagged else ""
        return Sample(stamp, self.index, frame.counter, forces, overload, errors,
                      frame.counts, frame.status, lost, raw)  # fmt: skip


class OptoForceDriver(Closeable):
    """All configured DAQs; a context manager yielding :class:`Sample` objects via :meth:`read`.

    ``scales`` maps a finger name or a sensor serial to counts per newton (Fx, Fy, Fz); fingers
    without an entry use the 400.9 placeholder (logged once). ``signs`` (+1 or -1) and ``axes``
    (3x3 orthonormal, DAQ axes -> published axes) are keyed the same way, with ``"default"`` for
    the rest; the default sign is :data:`DAQ_SIGN`. ``offsets`` (counts, per finger) is the host
    tare, subtracted before scaling (see :meth:`set_offsets`). ``open_timeout``: on enter, wait
    that long for every port to be up and raise :class:`AckTimeout` if one is not (None: do not
    wait; readers keep retrying in the background either way).
    """

    def __init__(
        self,
        ports: Sequence[PortSpec | str],
        *,
        speed: int = 1000,
        filter: float = 15,
        zero_on_open: bool = True,
        scales: Mapping[str, Sequence[float]] | None = None,
        signs: Mapping[str, float] | None = None,
        axes: Mapping[str, Sequence[Sequence[float]]] | None = None,
        offsets: Mapping[str, Sequence[float]] | None = None,
        open_timeout: float | None = 5.0,
        ack_timeout: float = 0.3,
        ack_retries: int = 3,
        backoff: tuple[float, float] = (0.1, 2.0),
        behind_frames: int = 50,
        queue_size: int = 4096,
        query_serial: bool = True,
        serial_timeout: float = 0.2,
        on_drop: DropHook | None = None,
        on_state: StateHook | None = None,
    ) -> None:
        if not ports:
            raise ValueError("ports: at least one port is needed")
        p.encode_config(p.Config(speed, filter))  # ProtocolError (ValueError) names a bad value
        self.specs = [PortSpec(s) if isinstance(s, str) else s for s in ports]
        self.speed = speed
        self.filter = filter
        self.zero_on_open = zero_on_open
        self.scales = {k: _scale(k, v) for k, v in (scales or {}).items()}
        self.signs = {k: check_sign(k, v) for k, v in (signs or {}).items()}
        self.axes = {k: check_axes(k, v) for k, v in (axes or {}).items()}
        self._offsets: dict[str, tuple[float, float, float]] = {}
        self.set_offsets(offsets or {})
        self._maps: dict[tuple[str, str], tuple[Matrix3, tuple[float, float, float]]] = {}
        self.open_timeout = open_timeout
        self.ack_timeout = ack_timeout
        self.ack_retries = ack_retries
        self.backoff = backoff
        self.behind_frames = behind_frames
        self.query_serial = query_serial
        self.serial_timeout = serial_timeout
        self._on_drop = on_drop
        self._on_state_hook = on_state
        self.counters = Drops(log)
        self._placeholder_warned: set[str] = set()
        self._stop = threading.Event()
        self._queue: collections.deque[Sample] = collections.deque()
        self._queue_size = queue_size
        self._cond = threading.Condition()
        self._readers = [_PortReader(self, i, spec) for i, spec in enumerate(self.specs)]
        self._started = False
        self._closed = False

    # ---------------------------------------------------------------- lifecycle

    def open(self) -> OptoForceDriver:
        """Start the readers (idempotent); see ``open_timeout``."""
        if self._closed:
            raise TactileError("driver is closed")
        if not self._started:
            self._started = True
            for reader in self._readers:
                reader.start()
            if self.open_timeout is not None and not self.wait_connected(self.open_timeout):
                down = [r.spec.url for r in self._readers if not r.connected]
                self.close()
                raise AckTimeout(f"ports not up after {self.open_timeout} s: {', '.join(down)}")
        return self

    def close(self) -> None:
        """Stop the readers and close the ports (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for reader in self._readers:
            reader.join(timeout=2.0)
        with self._cond:
            self._cond.notify_all()

    def __enter__(self) -> OptoForceDriver:
        return self.open()

    # ---------------------------------------------------------------- data

    def read(self, timeout: float = 0.1) -> Sample | None:
        """The oldest undelivered sample, or None after ``timeout`` s."""
        with self._cond:
            if not self._queue:
                self._cond.wait(timeout)
            return self._queue.popleft() if self._queue else None

    def read_all(self, timeout: float = 0.1) -> list[Sample]:
        """Every undelivered sample (waits up to ``timeout`` s for the first)."""
        with self._cond:
            if not self._queue:
                self._cond.wait(timeout)
            out = list(self._queue)
            self._queue.clear()
            return out

    def wait_connected(self, timeout: float) -> bool:
        """True once every port is open and acknowledged its config."""
        deadline = Deadline(timeout)
        return all(r.wait_connected(deadline.left()) for r in self._readers)

    def connected(self, port: int) -> bool:
        return self._readers[port].connected

    # ---------------------------------------------------------------- commands

    def zero(self, timeout: float = 1.0) -> None:
        """Tare every connected DAQ: the full current config with zero = 255, ack checked."""
        self._send_all(p.Config(self.speed, self.filter, True), timeout)

    def unzero(self, timeout: float = 1.0) -> None:
        """Remove the tare: the full current config with zero = 0."""
        self._send_all(p.Config(self.speed, self.filter, False), timeout)

    def _send_all(self, config: p.Config, timeout: float) -> None:
        up = [r for r in self._readers if r.connected]
        if not up:
            raise NotConnected("no DAQ is connected")
        for reader in up:
            reader.send_config(config, timeout)

    # ---------------------------------------------------------------- status

    def status(self) -> list[dict[str, Any]]:
        """Per port: url, state, serial, channels, connects, losses."""
        return [
            {
                "url": r.spec.url,
                "state": r.state,
                "detail": r.detail,
                "serial": r.serial_number,
                "channels": r.channels,
                "fingers": {str(k): v for k, v in r.spec.channels.items()},
                "connects": r.connects,
                "losses": r.losses,
            }
            for r in self._readers
        ]

    def scale_for(self, finger: str, serial_number: str = "") -> tuple[float, float, float]:
        """Counts per newton of ``finger``: by finger name, then by sensor serial, else default."""
        scale = self.scales.get(finger) or self.scales.get(serial_number)
        if scale is None:
            scale = self.scales.get("default", PLACEHOLDER_SCALE)
            if not self._placeholder_warned:
                log.warning(
                    "no scale configured for %s (maybe others): using %s counts/N, a placeholder;"
                    " configure the sensitivity report's values",
                    finger,
                    scale[0] if len(set(scale)) == 1 else scale,
                )
            self._placeholder_warned.add(finger)
        return scale

    def frame_for(self, finger: str, serial_number: str = "") -> Matrix3:
        """DAQ axes -> published axes for ``finger``: sign times the axis map (finger, serial, default)."""
        sign = self.signs.get(finger) or self.signs.get(serial_number) or self.signs.get("default", DAQ_SIGN)
        axes = self.axes.get(finger) or self.axes.get(serial_number) or self.axes.get("default")
        if axes is None:
            axes = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
        r0, r1, r2 = ((sign * a, sign * b, sign * c) for a, b, c in axes)
        return (r0, r1, r2)

    def convert(self, finger: str, serial_number: str, counts: Sequence[int]) -> tuple[float, float, float]:
        """Counts of one sensor -> the force the fingertip applies (N, sensor frame, press = +z)."""
        key = (finger, serial_number)
        cached = self._maps.get(key)
        if cached is None:
            cached = (self.frame_for(finger, serial_number), self.scale_for(finger, serial_number))
            self._maps[key] = cached
        (r0, r1, r2), scale = cached
        off = self._offsets.get(finger, (0.0, 0.0, 0.0))
        x, y, z = ((counts[i] - off[i]) / scale[i] for i in range(3))
        return (
            r0[0] * x + r0[1] * y + r0[2] * z,
            r1[0] * x + r1[1] * y + r1[2] * z,
            r2[0] * x + r2[1] * y + r2[2] * z,
        )

    @property
    def offsets(self) -> dict[str, tuple[float, float, float]]:
        """The host tare: counts subtracted per finger before scaling."""
        return dict(self._offsets)

    def set_offsets(self, offsets: Mapping[str, Sequence[float]]) -> None:
        """Replace the host tare (finger -> three counts); fingers not named get none."""
        checked: dict[str, tuple[float, float, float]] = {}
        for finger, value in offsets.items():
            vals = [float(v) for v in value]
            if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
                raise ValueError(f"offsets.{finger}: expected three finite counts")
            checked[finger] = (vals[0], vals[1], vals[2])
        self._offsets = checked  # one assignment: readers see the old or the new map, never half

    # ---------------------------------------------------------------- internals

    def _put(self, sample: Sample) -> None:
        with self._cond:
            if len(self._queue) >= self._queue_size:
                self._queue.popleft()
                self._drop("behind", "consumer not reading: oldest sample dropped")
            self._queue.append(sample)
            self._cond.notify()

    def _drop(self, reason: str, detail: str) -> None:
        if self._on_drop is None:
            self.counters.drop(reason, detail)
            return
        self.counters.count(reason)  # the consumer's hook counts and logs it in its own words
        try:
            self._on_drop(reason, detail)
        except Exception:  # a consumer's hook must not end a reader thread
            log.exception("drop hook failed")

    def _on_state(self, index: int, state: str, detail: str) -> None:
        level = logging.WARNING if state in ("lost", "waiting") else logging.INFO
        log.log(level, "port %d %s%s", index, state, f": {detail}" if detail else "")
        if self._on_state_hook is not None:
            try:
                self._on_state_hook(index, state, detail)
            except Exception:  # a consumer's hook must not end a reader thread
                log.exception("state hook failed")


def check_sign(key: str, value: float) -> float:
    if isinstance(value, bool) or value not in (1, -1):
        raise ValueError(f"sign {key!r}: expected +1 or -1, got {value!r}")
    return float(value)


def check_axes(key: str, value: Sequence[Sequence[float]]) -> Matrix3:
    try:
        rows = [[float(v) for v in row] for row in value]
    except (TypeError, ValueError):
        raise ValueError(f"axes {key!r}: expected a 3x3 matrix of numbers") from None
    if len(rows) != 3 or any(len(r) != 3 for r in rows):
        raise ValueError(f"axes {key!r}: expected a 3x3 matrix of numbers")
    for i in range(3):
        for j in range(3):
            dot = sum(rows[i][k] * rows[j][k] for k in range(3))
            if abs(dot - (1.0 if i == j else 0.0)) > ORTHONORMAL_TOL:
                raise ValueError(f"axes {key!r}: rows must be orthonormal (a rotation, or one with a mirror)")
    r0, r1, r2 = ((r[0], r[1], r[2]) for r in rows)
    return (r0, r1, r2)


def _scale(key: str, value: Sequence[float] | float) -> tuple[float, float, float]:
    values = [float(value)] * 3 if isinstance(value, int | float) else [float(v) for v in value]
    if len(values) != 3 or not all(v > 0 for v in values):
        raise ValueError(f"scale {key!r}: expected three positive counts-per-newton values")
    return (values[0], values[1], values[2])
