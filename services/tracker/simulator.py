"""A byte-exact Polhemus Fastrak on a pty: answers the driver's commands and streams records at 120 Hz.

Usable in-process (``FastrakSimulator``) or as a process: ``python -m services.tracker.simulator``.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import fcntl
import logging
import math
import os
import select
import sys
import threading
import time
import warnings
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from common.lifecycle import Closeable, serve_until_signalled
from common.pty import Pty
from services.tracker import protocol as proto

log = logging.getLogger(__name__)

CYCLE_HZ = 120.0
CYCLES = ("all", "shared")
DEFAULT_ITEMS = (2, 4, 1)  # FTman p.38: position + Euler + CR LF, 47 bytes in ASCII
DEFAULT_POSITION_M = (0.3, 0.0, 0.0)  # in the default +X hemisphere
SINGLE = frozenset(b"PCcFfuUS\x19\x0b\x17\x11")
WITH_ARGS = frozenset(b"OlHBbG")
MAX_LINE = 256

PoseFn = Callable[[float], tuple[npt.ArrayLike, npt.ArrayLike]]


@dataclass
class _Station:
    items: tuple[int, ...] = DEFAULT_ITEMS
    enabled: bool = True
    hemisphere: tuple[float, float, float] = (1.0, 0.0, 0.0)
    reference: tuple[float, float, float] = (0.0, 0.0, 0.0)  # boresight reference angles (G)
    mount: Rotation = field(default_factory=Rotation.identity)  # boresight: output = R * mount


@dataclass
class _Device:
    binary: bool
    metric: bool = False
    continuous: bool = False
    stations: dict[int, _Station] = field(default_factory=dict)


class FastrakSimulator(Closeable):
    """A simulated Fastrak behind a pty master.

    Poses are set in the tracker (transmitter) frame, in metres, orientation [w, x, y, z]
    receiver -> transmitter; the simulator converts them to the device's units and format.

    ``cycle`` says how the 120 Hz cycle is shared among enabled stations (not confirmed for the
    real device): ``"all"`` sends every enabled station each cycle (120 Hz per station),
    ``"shared"`` sends one station per cycle in turn (120 / n Hz each).
    ``binary`` is the power-on output format (as if saved to EEPROM); the rest powers on at the
    manual's defaults: inches, ASCII items 2,4,1, continuous output off.
    """

    def __init__(
        self,
        pty: Pty | None = None,
        *,
        binary: bool = False,
        receivers: Sequence[int] = (1,),
        cycle: str = "all",
        rate_hz: float = CYCLE_HZ,
        continuous: bool = False,
    ) -> None:
        if cycle not in CYCLES:
            raise ValueError(f"cycle: {cycle!r} is not one of {', '.join(CYCLES)}")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz: {rate_hz} must be positive")
        for st in receivers:
            proto.station_check(st)
        self._own_pty = pty is None
        self.pty = pty if pty is not None else Pty()
        self.path = self.pty.path
        self._fd = self.pty.master
        fcntl.fcntl(self._fd, fcntl.F_SETFL, fcntl.fcntl(self._fd, fcntl.F_GETFL) | os.O_NONBLOCK)
        self.receivers = tuple(sorted(set(receivers)))
        self.cycle = cycle
        self.period = 1.0 / rate_hz
        self._power_on_binary = binary
        self._power_on_continuous = continuous
        self._lock = threading.Lock()
        self._dev = self._fresh_device()
        self._poses: dict[int, tuple[np.ndarray, np.ndarray]] = {
            st: (np.array(DEFAULT_POSITION_M), np.array([1.0, 0.0, 0.0, 0.0])) for st in proto.STATIONS
        }
        self._trajectories: dict[int, PoseFn] = {}
        self._pending: list[bytes] = []  # injected bytes, sent before the next cycle's records
        self._partial: int | None = None  # truncate the next record to this many bytes (0 = half)
        self._silent_until = 0.0
        self._bit_error: str | None = None
        self._turn = 0
        self._inbuf = bytearray()
        self.counters: Counter[str] = Counter()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self._closed = False

    def _fresh_device(self) -> _Device:
        dev = _Device(binary=self._power_on_binary, continuous=self._power_on_continuous)
        dev.stations = {st: _Station(enabled=st in self.receivers) for st in proto.STATIONS}
        return dev

    # lifecycle ---------------------------------------------------------------------------
    def start(self) -> FastrakSimulator:
        if self._closed:
            raise RuntimeError("the simulator is closed")
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="fastrak-sim", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the device thread; idempotent. The pty stays open."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=2.0)

    def close(self) -> None:
        """Stop and close the pty if this simulator created it; idempotent."""
        self.stop()
        self._closed = True
        if self._own_pty:
            self.pty.close()

    def __enter__(self) -> FastrakSimulator:
        return self.start()

    # scripting API (thread-safe) ---------------------------------------------------------
    def set_pose(self, station: int, position_m: npt.ArrayLike, quat_wxyz: npt.ArrayLike) -> None:
        """Set a receiver's pose in the tracker frame: position in metres, unit quaternion w, x, y, z."""
        proto.station_check(station)
        p = np.asarray(position_m, dtype=float).reshape(3)
        q = proto.canonical(np.asarray(quat_wxyz, dtype=float).reshape(4))
        with self._lock:
            self._poses[station] = (p, q)
            self._trajectories.pop(station, None)

    def set_trajectory(self, station: int, fn: PoseFn | None) -> None:
        """Follow ``fn(t) -> (position_m, quat_wxyz)``, t in seconds since the simulator was made."""
        proto.station_check(station)
        with self._lock:
            if fn is None:
                self._trajectories.pop(station, None)
            else:
                self._trajectories[station] = fn

    def inject_partial(self, nbytes: int = 0) -> None:
        """Cut the next data record after ``nbytes`` bytes (0: half of it)."""
        with self._lock:
            self._partial = max(0, int(nbytes))

    def inject_error(self, code: int = -99, echo: bytes = b"?") -> None:
        """Send an error record before the next cycle's records."""
        with self._lock:
            self._pending.append(proto.encode_error(code, echo))

    def inject_bytes(self, data: bytes) -> None:
        """Send raw bytes before the next cycle's records."""
        with self._lock:
            self._pending.append(bytes(data))

    def silence(self, seconds: float) -> None:
        """Send nothing at all (records or replies) for ``seconds``; 0 ends a silence."""
        with self._lock:
            self._silent_until = time.monotonic() + max(0.0, seconds) if seconds > 0 else 0.0

    def set_bit_error(self, code: str | None) -> None:
        """Put a BIT error character in the header's third byte (None: a space, no error)."""
        if code is not None and (len(code) != 1 or code == " " or not 0x20 < ord(code) < 0x7F):
            raise ValueError(f"bit error code {code!r} must be one printable non-space character")
        with self._lock:
            self._bit_error = code

    def power_cycle(self) -> None:
        """Reset to the power-on state (format, units, lists, boresight, continuous off)."""
        with self._lock:
            self._dev = self._fresh_device()
            self._inbuf.clear()
            self.counters["power_cycles"] += 1

    def state(self) -> dict[str, object]:
        """A snapshot of the device settings, for tests and diagnostics."""
        with self._lock:
            dev = self._dev
            return {
                "binary": dev.binary,
                "metric": dev.metric,
                "continuous": dev.continuous,
                "enabled": [st for st, s in dev.stations.items() if s.enabled],
                "items": {st: s.items for st, s in dev.stations.items()},
                "hemisphere": {st: s.hemisphere for st, s in dev.stations.items()},
                "boresighted": [
                    st for st, s in dev.stations.items() if not np.allclose(s.mount.as_quat(), [0, 0, 0, 1])
                ],
            }

    # device loop -------------------------------------------------------------------------
    def _run(self) -> None:
        next_tick = time.monotonic() + self.period
        while not self._stop.is_set():
            wait = max(0.0, next_tick - time.monotonic())
            try:
                readable, _, _ = select.select([self._fd], [], [], min(wait, 0.05))
                if readable:
                    data = os.read(self._fd, 4096)
                    if data:
                        self._commands(data)
            except BlockingIOError:
                pass
            except OSError as exc:
                if exc.errno not in (errno.EBADF, errno.EIO):  # else the pty went away
                    log.warning("simulator stopped: %s", exc)
                break
            now = time.monotonic()
            if now >= next_tick:
                self._tick(now)
                next_tick += self.period
                if now - next_tick > self.period:  # fell behind (a loaded machine): skip cycles
                    self.counters["missed_cycles"] += 1
                    next_tick = now + self.period

    def _write(self, data: bytes) -> None:
        if not data or time.monotonic() < self._silent_until:
            return
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            n = 0
        except OSError:
            return
        self.counters["bytes_sent"] += n
        if n < len(data):
            self.counters["write_overflow"] += 1  # nobody reading: the tracker discards output

    def _tick(self, now: float) -> None:
        with self._lock:
            out = b"".join(self._pending)
            self._pending.clear()
            dev = self._dev
            if dev.continuous:
                self.counters["cycles"] += 1
                enabled = [st for st, s in dev.stations.items() if s.enabled]
                if enabled:
                    if self.cycle == "shared":
                        self._turn = (self._turn + 1) % len(enabled)
                        enabled = [enabled[self._turn]]
                    self.counters["streamed"] += len(enabled)
                    out += self._records(enabled, now)
        self._write(out)

    def _records(self, stations: Sequence[int], now: float) -> bytes:
        """Data records for ``stations``; call with the lock held."""
        out = bytearray()
        for st in stations:
            rec = self._record(st, now)
            if self._partial is not None:
                cut = self._partial or len(rec) // 2
                rec = rec[: min(cut, len(rec) - 1)]
                self._partial = None
                self.counters["partial_records"] += 1
            out += rec
            self.counters["records"] += 1
        return bytes(out)

    def _record(self, st: int, now: float) -> bytes:
        dev, s = self._dev, self._dev.stations[st]
        fn = self._trajectories.get(st)
        if fn is not None:
            p_raw, q_raw = fn(now - self._t0)
            pos, quat = np.asarray(p_raw, dtype=float), proto.canonical(q_raw)
        else:
            pos, quat = self._poses[st]
        h = np.asarray(s.hemisphere)
        if np.any(h) and float(np.dot(pos, h)) < 0.0:
            pos = -pos  # outside the configured hemisphere the Fastrak flips X, Y, Z
        rot = Rotation.from_quat(quat, scalar_first=True) * s.mount
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # gimbal lock at elevation +-90 is fine here
            euler = rot.as_euler("ZYX", degrees=True)
        matrix = rot.as_matrix()
        values = {
            proto.POSITION: proto.from_metres(pos, metric=dev.metric),
            proto.EULER: euler,
            proto.XCOS: matrix[0],
            proto.YCOS: matrix[1],
            proto.ZCOS: matrix[2],
            proto.QUATERNION: proto.canonical(rot.as_quat(scalar_first=True)),
        }
        return proto.encode_record(st, s.items, values, binary=dev.binary, bit_error=self._bit_error)

    # commands ----------------------------------------------------------------------------
    def _commands(self, data: bytes) -> None:
        replies = bytearray()
        with self._lock:
            buf = self._inbuf
            buf += data
            while buf:
                c = buf[0]
                if c in b"\r\n ":
                    del buf[0]
                elif c in SINGLE:
                    del buf[0]
                    replies += self._single(c)
                    self.counters["commands"] += 1
                else:
                    ends = [i for i in (buf.find(b"\r"), buf.find(b"\n")) if i >= 0]
                    if not ends:
                        if len(buf) > MAX_LINE:
                            replies += proto.encode_error(-5, bytes(buf[:16]))
                            buf.clear()
                        elif c not in WITH_ARGS:
                            replies += proto.encode_error(-99, bytes(buf))
                            buf.clear()
                        break
                    line = bytes(buf[: min(ends)])
                    del buf[: min(ends) + 1]
                    replies += self._with_args(line) if c in WITH_ARGS else proto.encode_error(-99, line)
                    self.counters["commands"] += 1
        self._write(bytes(replies))

    def _single(self, c: int) -> bytes:
        dev = self._dev
        if c == ord("P"):
            return self._records([st for st, s in dev.stations.items() if s.enabled], time.monotonic())
        if c == ord("C"):
            dev.continuous = True
        elif c == ord("c"):
            dev.continuous = False
        elif c == ord("F"):
            dev.binary = False
        elif c == ord("f"):
            dev.binary = True
        elif c == ord("u"):
            dev.metric = True
        elif c == ord("U"):
            dev.metric = False
        elif c == ord("S"):
            flags = 0x3F0 | dev.binary | dev.metric << 1 | dev.continuous << 3
            first = next((st for st, s in dev.stations.items() if s.enabled), 1)
            return proto.encode_status(first, flags)
        elif c == 0x19:
            self._dev = self._fresh_device()
        # ^K (save), 0x17 / 0x11 (suspend / resume, not confirmed) are accepted and ignored
        return b""

    def _with_args(self, line: bytes) -> bytes:
        cmd, text = chr(line[0]), line[1:].decode("ascii", "replace")
        fields = [f.strip() for f in text.split(",")] if text.strip() else []
        if not fields or not fields[0]:
            return proto.encode_error(-1, line, 2, 1)
        try:
            st = int(float(fields[0].replace(" ", "")))
        except ValueError:
            return proto.encode_error(-2, line, 2, 1)
        if st not in proto.STATIONS:
            return proto.encode_error(-3, line, 2, 1)
        nums: list[float] = []
        for i, f in enumerate(fields[1:], start=2):
            try:
                nums.append(float(f.replace(" ", "")))
            except ValueError:
                return proto.encode_error(-2, line, 0, i, st)
        s = self._dev.stations[st]
        if cmd == "O":
            try:
                if any(not v.is_integer() for v in nums):
                    raise proto.ProtocolError("item numbers are integers")
                s.items = proto.check_items([int(v) for v in nums])
            except proto.ProtocolError:
                return proto.encode_error(-3, line, 0, 2, st)
        elif cmd == "l":
            if nums:  # l st<> reads the state back: its reply format is not documented
                if nums[0] not in (0.0, 1.0):
                    return proto.encode_error(-3, line, 0, 2, st)
                s.enabled = bool(nums[0]) and st in self.receivers
        elif cmd == "H":
            if len(nums) != 3:
                return proto.encode_error(-1, line, 0, len(nums) + 2, st)
            s.hemisphere = (nums[0], nums[1], nums[2])
        elif cmd == "B":
            self._boresight(st)
        elif cmd == "b":
            s.mount = Rotation.identity()
        elif cmd == "G":
            if not nums:
                return f"2{st}G".encode() + b"".join(b"%7.2f" % v for v in s.reference) + proto.CRLF
            if len(nums) != 3 or any(abs(v) > 180.0 for v in nums):
                return proto.encode_error(-3, line, 0, 2, st)
            s.reference = (nums[0], nums[1], nums[2])
        return b""

    def _boresight(self, st: int) -> None:
        """Make the current orientation read as the reference angles (receiver-side offset)."""
        s = self._dev.stations[st]
        fn = self._trajectories.get(st)
        quat = proto.canonical(fn(time.monotonic() - self._t0)[1]) if fn else self._poses[st][1]
        current = Rotation.from_quat(quat, scalar_first=True)
        reference = Rotation.from_euler("ZYX", s.reference, degrees=True)
        s.mount = current.inv() * reference


def demo_trajectory(t: float) -> tuple[list[float], list[float]]:
    """A slow circle in the +X hemisphere with a gentle yaw, for running without a world simulator."""
    w = 2.0 * math.pi * 0.1
    pos = [0.4 + 0.05 * math.cos(w * t), 0.05 * math.sin(w * t), 0.1]
    quat = Rotation.from_euler("ZYX", [20.0 * math.sin(w * t), 0.0, 0.0], degrees=True)
    return pos, list(quat.as_quat(scalar_first=True))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m services.tracker.simulator",
        description="A simulated Fastrak on a pty; prints the pty path, runs until SIGTERM.",
    )
    parser.add_argument("--binary", action="store_true", help="power on in binary output format")
    parser.add_argument("--cycle", choices=CYCLES, default="all", help="how stations share the cycle")
    parser.add_argument("--receivers", default="1", help="plugged-in receivers, e.g. 1,2 (default 1)")
    parser.add_argument("--still", action="store_true", help="hold a fixed pose instead of moving")
    args = parser.parse_args(argv)
    try:
        receivers = [int(v) for v in args.receivers.split(",")]
        for st in receivers:
            proto.station_check(st)
    except (ValueError, proto.ProtocolError):
        parser.exit(2, f"{parser.prog}: error: --receivers: {args.receivers!r} must list stations 1-4\n")
    with FastrakSimulator(binary=args.binary, receivers=receivers, cycle=args.cycle) as sim:
        if not args.still:
            for st in receivers:
                sim.set_trajectory(st, demo_trajectory)
        serve_until_signalled([sim.path])
    return 0


if __name__ == "__main__":
    with contextlib.suppress(BrokenPipeError):
        sys.exit(main())
