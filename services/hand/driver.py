"""Allegro Hand v4 driver over any python-can bus: start-up, complete position sets, watchdog, shutdown.

Frame layouts live in :mod:`services.hand.protocol`; this module owns the bus. The documented
start-up and shutdown are in shared/hardware/allegro.md section 7; the Config (0x68) frame that
writes the hand's flash is never sent.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from common.errors import DeviceError
from common.lifecycle import Backoff, Closeable, Deadline, Drops

from . import protocol as p
from .bus import open_bus

log = logging.getLogger(__name__)

#: s a frame may take to go out before the send is a bus fault. Not shorter: pyserial (python-can's
#: slcan) raises "Write timeout" after a complete write once its deadline has passed, so a host that
#: preempts this process for longer than the timeout faults a healthy hand (docs/hand.md)
SEND_TIMEOUT = 0.25
#: ... and for the frames that make the hand safe, each tried even when one fails: short
STOP_TIMEOUT = 0.05
#: frames read past a watchdog expiry (already queued) before the missing set counts as a fault
_GRACE_FRAMES = 64
#: periods this driver still listens past a watchdog expiry before the missing set counts as a fault
_GRACE_PERIODS = 2
#: at most this many queued position sets are read for the newest before one is returned
_DRAIN_SETS = 64


class DriverError(DeviceError):
    """Base of the hand driver errors."""


class HandNotFound(DriverError, TimeoutError):
    """No information reply from the hand at this device id."""


class AnotherDriver(DriverError, RuntimeError):
    """Frames sent from this host by another program: something else is driving the hand."""


class UnsupportedHand(DriverError, ValueError):
    """The hand on the bus is not a v4 (e.g. a v3, which uses another id scheme)."""


class BusFault(DriverError, OSError):
    """Error frames, bus-off or a failing interface."""


@dataclass(frozen=True)
class HandInfo:
    """What the hand said about itself at start-up."""

    hw_version: int
    fw_version: int
    left: bool
    serial: str
    palm_temperature: int
    status: p.StatusBits

    @property
    def side(self) -> str:
        return "left" if self.left else "right"

    def as_dict(self) -> dict[str, Any]:
        return {
            "hw_version": f"0x{self.hw_version:04X}",
            "fw_version": f"0x{self.fw_version:04X}",
            "side": self.side,
            "serial": self.serial,
            "palm_temperature": self.palm_temperature,
        }


@dataclass(frozen=True)
class JointSet:
    """One complete set of the 4 finger position frames."""

    stamp: float  # host time.time() when the set completed
    seq: int
    raw: np.ndarray  # (16,) int counts
    position: np.ndarray  # (16,) rad
    temperature: np.ndarray | None  # (16,) degC, latest known
    palm_temperature: int | None
    status: p.StatusBits | None  # latest known


@dataclass
class _Assembly:
    """The set being read: the hand streams fingers 0, 1, 2, 3 back to back every period."""

    next: int = 0  # the finger due next; 0 when no set is partly read
    skipping: bool = True  # after a break: frames are skipped until the next finger-0 frame
    raw: np.ndarray = field(default_factory=lambda: np.zeros(16, dtype=np.int64))


class AllegroDriver(Closeable):
    """Context manager driving one Allegro v4 hand at ``device_id`` on a python-can bus.

    ``read(timeout)`` returns complete position sets (paced by the hand's clock) and runs
    the watchdog; ``send_torques`` sends the 4 torque frames of one control step. On a fault
    (no complete set for ``watchdog_periods`` periods, an error frame, bus-off, any exception
    from the CAN library) the driver zeroes the torques, turns the servo off, stops the stream,
    closes the bus and reopens it with exponential backoff, leaving the servo off; ``faults``
    counts these.

    A set is the 4 finger frames in the order the hand sends them (0, 1, 2, 3): CAN keeps one
    sender's frame order, so a set read in that order is one cycle of the hand however late or
    far apart this host parsed its frames. A frame out of that order, or a garbled position
    frame, ends the partial set (``incomplete_set``) and frames are skipped until the next
    finger 0, so frames of two cycles are never combined.
    """

    def __init__(
        self,
        interface: str = "socketcan",
        channel: str = "can0",
        bitrate: int = 1_000_000,
        device_id: int = 0,
        *,
        period_ms: int = 3,
        watchdog_periods: int = 5,
        reply_timeout: float = 0.2,
        poll_interval: float = 1.0,
        backoff: tuple[float, float] = (0.2, 5.0),
        bus_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if not 0 <= device_id <= 3:
            raise ValueError(f"device_id must be 0..3, got {device_id}")
        if not 1 <= period_ms <= 255:
            raise ValueError(f"period_ms must be 1..255, got {period_ms}")
        self.interface, self.channel, self.bitrate = interface, channel, bitrate
        self.device_id = device_id
        self.period_ms = period_ms
        self.watchdog_s = watchdog_periods * period_ms / 1000.0
        self.reply_timeout = reply_timeout
        self.poll_interval = poll_interval
        self._retry = Backoff(*backoff)
        self.bus_kwargs = dict(bus_kwargs or {})
        self._bus: can.BusABC | None = None
        self.state = "closed"
        self.detail = ""
        self.info: HandInfo | None = None
        self.servo_on = False
        self.faults = 0
        self._drops = Drops(log, every=5.0)
        self.counters = self._drops.counts  # read by the service; written by this driver's thread
        self._asm = _Assembly()
        self._seq = 0
        self._temps: np.ndarray | None = None
        self._palm: int | None = None
        self._status: p.StatusBits | None = None
        self._last_set = 0.0
        self._grace = 0
        self._grace_end = 0.0
        self._next_poll = 0.0
        # time.monotonic() of the info requests not yet answered, and of the one the newest status
        # answers (replies come in order; a lost reply pairs later ones with older requests, which
        # only delays the servo check below)
        self._polls: deque[float] = deque(maxlen=8)
        self._status_asked_at = 0.0
        self._servo_sent_at = float("inf")  # the newest servo-on frame
        self._closed = True

    # ------------------------------------------------------------ lifecycle

    def open(self, *, strict: bool = True) -> AllegroDriver:
        """Open the bus and run the start-up.

        With ``strict`` a failure raises a :class:`DriverError`; otherwise the driver stays
        degraded and :meth:`read` keeps retrying with backoff (what a service wants).
        """
        self._closed = False
        try:
            self._open_bus()
            self._startup()
        except DriverError as exc:
            self._safe_stop()
            if strict:
                self._closed = True
                self.state = "closed"
                raise
            self.state, self.detail = "degraded", str(exc)
            self._drops.warn("open_failed", f"hand start-up failed: {exc}; retrying")
            self._retry.schedule()
        except BaseException:
            self._safe_stop()
            self._closed = True
            self.state = "closed"
            raise
        return self

    def close(self) -> None:
        """Zero torques, servo off, zero periods, close the bus; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._safe_stop()
        self.state = "closed"

    def __enter__(self) -> AllegroDriver:
        return self.open() if self._closed else self

    @property
    def is_open(self) -> bool:
        return self._bus is not None

    # Every call into the CAN library catches Exception: besides CanError and OSError, interfaces
    # raise what their parsers hit (python-can's slcan: ValueError or IndexError on a garbled
    # line), and none of it may end the service: it is a bus fault, handled by a reopen.

    def _open_bus(self) -> None:
        try:
            self._bus = open_bus(self.interface, self.channel, self.bitrate, **self.bus_kwargs)
        except Exception as exc:
            raise BusFault(f"cannot open {self.interface} {self.channel}: {_describe(exc)}") from exc

    def _send(self, msg: can.Message) -> None:
        if self._bus is None:
            raise BusFault("bus is closed")
        try:
            self._bus.send(msg, timeout=SEND_TIMEOUT)
        except Exception as exc:
            raise BusFault(f"send failed: {_describe(exc)}") from exc

    def _recv(self, timeout: float) -> can.Message | None:
        if self._bus is None:
            raise BusFault("bus is closed")
        try:
            return self._bus.recv(timeout=max(0.0, timeout))
        except Exception as exc:
            raise BusFault(f"receive failed: {_describe(exc)}") from exc

    def _safe_stop(self) -> None:
        """The shutdown sequence, best effort: every step is tried even if one fails."""
        bus, self.servo_on = self._bus, False
        if bus is None:
            return
        d = self.device_id
        for msg in [*p.torque_frames(np.zeros(16), d), p.servo(False, d), p.set_period(0, 0, 0, 0, d)]:
            try:
                bus.send(msg, timeout=STOP_TIMEOUT)
            except Exception as exc:
                self.counters["shutdown_send_failed"] += 1
                log.debug("shutdown frame not sent: %s", _describe(exc))
        self._bus = None
        try:
            bus.shutdown()
        except Exception as exc:
            log.debug("bus shutdown: %s", _describe(exc))

    def _startup(self) -> None:
        self.state = "starting"
        self._polls.clear()
        d = self.device_id
        self._send(p.set_period(0, 0, 0, 0, d))  # stop a stream left by a process that died
        self._drain()
        self._send(p.servo(False, d))
        self.servo_on = False
        info = self._ask(p.INFO, p.Info)
        if not isinstance(info, p.Info):
            if self.counters["v3"]:
                raise UnsupportedHand("frames with Allegro v3 ids on the bus; only v4 is supported")
            raise HandNotFound(f"no information reply from device {d} on {self.interface} {self.channel}")
        if info.generation == 3:
            raise UnsupportedHand(f"hand reports HW version 0x{info.hw_version:04X} (v3)")
        if info.generation != 4:
            log.warning("hand reports HW version 0x%04X, expected 0x04xx (v4)", info.hw_version)
        ser = self._ask(p.SERIAL, p.Serial)
        serial = ser.text if isinstance(ser, p.Serial) else ""
        self.info = HandInfo(info.hw_version, info.fw_version, info.left, serial, info.palm_temperature, info.status)
        self._palm, self._status = info.palm_temperature, info.status
        log.info(
            "Allegro hand: HW 0x%04X FW 0x%04X %s serial %r palm %d C",
            info.hw_version, info.fw_version, self.info.side, serial, info.palm_temperature,
        )  # fmt: skip
        for f in range(4):
            self._send(p.request(p.TEMPERATURE + f, d))
        self._asm = _Assembly()
        self._send(p.set_period(self.period_ms, 0, 0, 0, d))
        now = time.monotonic()
        self._last_set = now
        self._grace = 0
        self._next_poll = now + self.poll_interval
        self.state, self.detail = "running", ""

    def _drain(self, quiet: float = 0.005, limit: float = 0.5) -> None:
        end = time.monotonic() + limit
        while time.monotonic() < end:
            msg = self._recv(quiet)
            if msg is None:
                return
            if msg.is_error_frame:
                raise BusFault("error frame on the bus during start-up")
            if not msg.is_rx:
                raise AnotherDriver("frames sent from this host by another program: another driver running")
            self.counters["drained"] += 1
            self._classify(msg)
        log.warning("bus did not go quiet within %.1f s of stopping the stream", limit)

    def _ask(self, msg_id: int, kind: type) -> p.Record | None:
        """Send an RTR for ``msg_id`` and wait for the reply of type ``kind``."""
        self._send(p.request(msg_id, self.device_id))
        end = time.monotonic() + self.reply_timeout
        while (left := end - time.monotonic()) > 0:
            msg = self._recv(left)
            if msg is None:
                break
            if msg.is_error_frame:
                raise BusFault("error frame on the bus during start-up")
            rec = self._classify(msg)
            if isinstance(rec, kind):
                return rec
        return None

    # ------------------------------------------------------------ decoding

    def _classify(self, msg: can.Message) -> p.Record | None:
        """Decode one received frame, counting and dropping what is not for us."""
        self.counters["received"] += 1
        try:
            rec = p.decode_message(msg)
        except p.UnknownId as exc:
            if p.looks_like_v3(msg.arbitration_id):
                self._drops.drop("v3", f"frame with a v3 id 0x{msg.arbitration_id:03X}")
            else:
                self._drops.drop("unknown_id", str(exc))
            return None
        except p.Garbled as exc:
            self._drops.drop("garbled", str(exc))
            msg_id, device = p.split_id(msg.arbitration_id)
            if p.POSITION <= msg_id < p.POSITION + 4 and device == self.device_id:
                self._break_set("a garbled position frame")
            return None
        if msg.arbitration_id & 0x3 != self.device_id:
            self.counters["other_device"] += 1
            return None
        if isinstance(rec, p.Request):
            self.counters["remote"] += 1
            return None
        if isinstance(rec, p.HOST_RECORDS) or not msg.is_rx:
            self._drops.drop("foreign", f"host command 0x{msg.arbitration_id:03X} from another program")
            return None
        if isinstance(rec, p.Temperature):
            if self._temps is None:
                self._temps = np.full(16, np.nan)
            self._temps[4 * rec.finger : 4 * rec.finger + 4] = rec.celsius
        elif isinstance(rec, p.Info):
            self._palm, self._status = rec.palm_temperature, rec.status
            self._status_asked_at = self._polls.popleft() if self._polls else 0.0
            self._check_servo()
        elif isinstance(rec, p.Status):  # unasked: it may predate a servo frame just sent, so not checked
            self._status = rec.status
        return rec

    def _check_servo(self) -> None:
        """The hand reports its servo off while this driver commands torque: the servo frame was
        lost, or the hand turned it off itself (its own communication timeout after this host
        stalled, a temperature fault). The torques go nowhere; latched like a fault, so a new
        servo-on put is needed (and sends the servo frame again)."""
        status = self._status
        if not self.servo_on or status is None or status.servo_on or self._status_asked_at <= self._servo_sent_at:
            return
        self.counters["servo_lost"] += 1
        self.faults += 1
        self.detail = f"the hand reports its servo off (status 0x{status.raw:02X})"  # the bus itself is fine
        self._drops.warn("servo_lost", f"hand fault: {self.detail}; servo off until a new servo-on request")
        self.servo_on = False
        try:
            self._send(p.servo(False, self.device_id))  # the hand and the driver agree again
        except BusFault as exc:
            self._fault("bus_error", str(exc))

    def _break_set(self, why: str) -> None:
        """End the partial set: a frame of it was lost. Frames up to the next finger 0 are skipped."""
        asm = self._asm
        if not asm.skipping:
            self._drops.drop("incomplete_set", f"position set incomplete ({why})")
        asm.next, asm.skipping = 0, True

    def _assemble(self, rec: p.Position) -> JointSet | None:
        asm = self._asm
        if rec.finger != asm.next:
            self._break_set(f"finger {rec.finger} frame where finger {asm.next} was due")
            if rec.finger != 0:
                return None
        asm.skipping = False
        asm.raw[4 * rec.finger : 4 * rec.finger + 4] = rec.raw
        asm.next = rec.finger + 1
        if asm.next < 4:
            return None
        asm.next = 0
        self._seq += 1
        raw = asm.raw.copy()
        self.counters["sets"] += 1
        return JointSet(
            stamp=time.time(),
            seq=self._seq,
            raw=raw,
            position=raw * p.RAD_PER_COUNT,
            temperature=None if self._temps is None else self._temps.copy(),
            palm_temperature=self._palm,
            status=self._status,
        )

    # ------------------------------------------------------------ running

    def read(self, timeout: float) -> JointSet | None:
        """The next complete position set, or None after ``timeout`` s. Never raises on bus
        trouble: faults are handled here (degraded, zero torque, reopen with backoff).

        Sets already queued behind a complete one waited while this host was busy: the newest of
        them is returned and the older ones are skipped (counted as ``behind``), so neither the
        control loop nor the joints stream takes an old set for a fresh one, and a hand that
        falls silent is seen as soon as the queue is read."""
        if self._closed:
            raise DriverError("driver is closed")
        deadline = Deadline(timeout)
        newest: JointSet | None = None
        drained = 0
        while True:
            now = time.monotonic()
            if self._bus is None:
                if now >= self._retry.next_attempt:
                    self._reopen()
                    continue
                wait = min(deadline.at, self._retry.next_attempt) - now
                if wait > 0:
                    time.sleep(wait)
                if deadline.expired():
                    return None
                continue
            try:
                if now >= self._next_poll:
                    self._next_poll = now + self.poll_interval
                    self._send(p.request(p.INFO, self.device_id))
                    self._polls.append(now)
                    for f in range(4):
                        self._send(p.request(p.TEMPERATURE + f, self.device_id))
                wd_left = self._last_set + self.watchdog_s - now
                if wd_left <= 0:
                    # Frames queued while this host was busy are not a fault, nor frames sent as
                    # soon as it runs again (a stall of this process stalls an in-process simulator
                    # too); but only so many and so long: other traffic must not hide a dead hand.
                    if self._grace == 0:
                        self._grace_end = now + _GRACE_PERIODS * self.period_ms / 1000.0
                    self._grace += 1
                    msg = self._recv(self._grace_end - now) if self._grace <= _GRACE_FRAMES else None
                    if msg is None:
                        self._fault("watchdog", f"no complete position set for {self.watchdog_s * 1000:.0f} ms")
                        continue
                elif newest is not None:
                    msg = self._recv(0.0)
                    if msg is None:
                        return newest
                else:
                    left = deadline.at - now
                    if left <= 0:
                        return None
                    msg = self._recv(min(left, wd_left))
            except BusFault as exc:
                newest = None
                self._fault("bus_error", str(exc))
                continue
            if msg is None:
                continue
            if msg.is_error_frame:
                newest = None
                self._fault("error_frame", f"error frame 0x{msg.arbitration_id:X}")
                continue
            rec = self._classify(msg)
            if isinstance(rec, p.Position):
                js = self._assemble(rec)
                if js is not None:
                    self._last_set = time.monotonic()
                    self._grace = 0
                    self._retry.reset()
                    if newest is not None:
                        self._drops.drop("behind", "position sets were queued: skipped to the newest")
                    newest, drained = js, drained + 1
                    if drained >= _DRAIN_SETS:  # a host that cannot keep up still runs its control loop
                        return newest

    def send_torques(self, counts: np.ndarray) -> np.ndarray | None:
        """Clamp 16 torque set-points (counts) to the per-joint limits and send the 4 frames.

        Returns the counts sent, or None when nothing was sent (bus down or servo off).
        """
        if self._bus is None or not self.servo_on:
            return None
        c = p.clamp_torques(counts)
        try:
            for msg in p.torque_frames(c, self.device_id):
                self._send(msg)
        except BusFault as exc:
            self._fault("bus_error", str(exc))
            return None
        return c

    def set_servo(self, on: bool) -> bool:
        """Servo on (after zero torques) or off. Returns False if the bus is down."""
        if self._bus is None:
            self.servo_on = False
            return not on
        d = self.device_id
        try:
            if on:
                for msg in p.torque_frames(np.zeros(16), d):
                    self._send(msg)
            self._send(p.servo(on, d))
        except BusFault as exc:
            self._fault("bus_error", str(exc))
            return not on
        self.servo_on = on
        self._servo_sent_at = time.monotonic() if on else float("inf")
        if on and self.state == "running":
            self.detail = ""
        return True

    def _fault(self, reason: str, text: str) -> None:
        self.counters[reason] += 1
        self.faults += 1
        self.state, self.detail = "degraded", text
        self._drops.warn(reason, f"hand fault: {text}; torque zeroed, servo off, reopening")
        self._safe_stop()
        self._retry.schedule()

    def _reopen(self) -> None:
        self.counters["reopen"] += 1
        try:
            self._open_bus()
            self._startup()
        except Exception as exc:
            self.state, self.detail = "degraded", f"reopen failed: {_describe(exc)}"
            self._drops.warn("reopen_failed", f"hand reopen failed: {exc}")
            self.counters["reopen_failed"] += 1
            self._safe_stop()
            self._retry.schedule()
            return
        log.info("hand bus reopened")


def _describe(exc: BaseException) -> str:
    """``ValueError: invalid literal...``: the type says more than the message for library errors;
    with the cause a library wrapped (python-can's slcan wraps pyserial's write timeout)."""
    cause = exc.__cause__ or exc.__context__
    text = f"{type(exc).__name__}: {exc}"
    return f"{text} ({type(cause).__name__}: {cause})" if cause is not None else text
