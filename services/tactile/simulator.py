"""Byte-exact OptoForce USB DAQ simulator on a pty or a TCP socket, driven by forces per finger.

Usable in-process (``OptoForceSimulator``) or as a process:
``python -m services.tactile.simulator [--channels 4] [--speed 1000]`` prints one port per line.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import random
import select
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence

from common.errors import DeviceError
from common.lifecycle import Closeable, serve_until_signalled
from common.messages import FINGERS
from common.pty import Pty
from services.tactile import protocol as p

log = logging.getLogger(__name__)

DEFAULT_SCALE = 400.9  # counts per newton, OMD-20-SE-40N (blmc), all axes
DEFAULT_CAPACITY = 40.0  # N per axis beyond which the simulated DAQ raises the overload bit
OUT_LIMIT = 8192  # bytes queued when the host does not read; further frames are dropped
UNKNOWN_FRAME = b"\xaa\x01\x10\x00\x00\x21\x7f\x01\x02"

ForceMap = Mapping[str | int, Sequence[float]]


class SimulatorError(DeviceError, RuntimeError):
    """The simulator cannot do what was asked (e.g. disconnect an fd it does not own)."""


class OptoForceSimulator(Closeable):
    """One simulated DAQ (1 or 4 channels of 3-axis sensors).

    Transport: ``transport="pty"`` (own pty; ``path``/``url`` is a stable symlink that survives
    :meth:`disconnect`), ``transport="socket"`` (``url`` is ``socket://127.0.0.1:<port>``) or
    ``fd=<pty master fd>`` (not owned; no disconnect). All public methods are thread-safe.

    Forces are what a real DAQ measures: the force acting *on* each sensor, newtons in the sensor
    frame, so pressing on a dome is Fz < 0 (docs/hardware.md gives the sources); counts =
    round(force * scale) + offset - tare. The driver's sign turns them into the force the
    fingertip applies.
    The counter advances by ``counter_step`` per frame (default: the speed code, i.e. the
    sample period in ms, which fits both public captures; not confirmed).
    """

    def __init__(
        self,
        channels: int = 4,
        *,
        fingers: Sequence[str] | None = None,
        speed: int = 100,
        filter: float = 15,
        serial: str = "ISE0A129",
        scale: float | Sequence[float] = DEFAULT_SCALE,
        offset: Sequence[int] | None = None,
        capacity: float = DEFAULT_CAPACITY,
        noise: float = 0.0,
        seed: int | None = None,
        counter_start: int = 0,
        counter_step: int | None = None,
        transport: str = "pty",
        fd: int | None = None,
        port: int = 0,
    ) -> None:
        if channels not in (1, 4):
            raise ValueError(f"channels must be 1 or 4, got {channels!r}")
        if transport not in ("pty", "socket"):
            raise ValueError(f"transport must be 'pty' or 'socket', got {transport!r}")
        self.channels = channels
        self.fingers = tuple(fingers) if fingers is not None else FINGERS[:channels]
        if len(self.fingers) != channels:
            raise ValueError(f"fingers must name {channels} channel(s), got {self.fingers!r}")
        self.power_on = p.Config(speed, filter, False)
        p.encode_config(self.power_on)  # validates speed and filter
        self.serial = serial
        self.scale = [float(scale)] * 3 if isinstance(scale, int | float) else list(scale)
        self.offset = list(offset) if offset is not None else [0] * (3 * channels)
        self.capacity = capacity
        self.noise = noise
        self.counter_step = counter_step
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._forces = [[0.0, 0.0, 0.0] for _ in range(channels)]
        self._sensor_error = [0] * channels
        self._tare = [0] * (3 * channels)
        self._config = self.power_on
        self._counter = counter_start % p.COUNTER_MODULO
        self._inject: list[bytes] = []
        self._bad_checksums = 0
        self._lose = 0
        self._backlog = 0
        self._commands = p.CommandParser()
        self._out = bytearray()
        self.frames_sent = 0
        self.frames_dropped = 0
        self.configs: list[p.Config] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._unplugged = False
        self._replug_at: float | None = None
        self._wake_r, self._wake_w = os.pipe()
        # transport
        self._transport = "fd" if fd is not None else transport
        self._fd = fd
        self._pty: Pty | None = None
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._linkdir: str | None = None
        self.path = ""
        if self._transport == "pty":
            self._linkdir = tempfile.mkdtemp(prefix="optoforce-")
            self.path = os.path.join(self._linkdir, f"optoforce_{serial}")
            self._plug_pty()
        elif self._transport == "socket":
            self._port = port
            self._listen()
            self.path = f"socket://127.0.0.1:{self._port}"
        else:
            assert fd is not None
            os.set_blocking(fd, False)
            self.path = ""

    # ---------------------------------------------------------------- public API

    @property
    def url(self) -> str:
        """What a driver passes to ``serial.serial_for_url``."""
        return self.path

    @property
    def config(self) -> p.Config:
        with self._lock:
            return self._config

    @property
    def counter(self) -> int:
        with self._lock:
            return self._counter

    def set_forces(self, forces: ForceMap) -> None:
        """Set the load per finger name (or 0-based channel): ``{"index": [fx, fy, fz]}`` in N, the
        force acting on the sensor (a press is ``[0, 0, -f]``, as the real DAQ reports it).

        Fingers not named keep their current load; unknown names raise ValueError.
        """
        with self._lock:
            self._set_forces_locked(forces)

    def forces(self) -> dict[str, list[float]]:
        """The load set on each finger (N, as ``set_forces`` takes it), before noise."""
        with self._lock:
            return {finger: list(self._forces[i]) for i, finger in enumerate(self.fingers)}

    def set_sensor_error(self, finger: str | int, code: int) -> None:
        """Raise sensor-error code (1 not detected, 2 failure, 4 temperature; 0 clears)."""
        with self._lock:
            self._sensor_error[self._channel(finger)] = code

    def inject_garbage(self, data: bytes | int) -> None:
        """Send ``data`` (or that many random bytes) between two frames."""
        if isinstance(data, int):
            data = bytes(self._rng.randrange(256) for _ in range(data))
        self._queue(data)

    def inject_bad_checksums(self, n: int = 1) -> None:
        """Corrupt the checksum of the next ``n`` data frames."""
        with self._lock:
            self._bad_checksums += n

    def inject_frame_loss(self, n: int = 1) -> None:
        """Lose the next ``n`` frames: their counters pass but nothing is sent (a counter gap)."""
        with self._lock:
            self._lose += n

    def inject_backlog(self, n: int) -> None:
        """Send ``n`` extra frames in one write, as a USB backlog reaching the host at once."""
        with self._lock:
            self._backlog += n

    def inject_unknown(self, frame: bytes = UNKNOWN_FRAME) -> None:
        """Send a frame no driver decodes (default an ``AA 01 ...`` frame)."""
        self._queue(frame)

    def inject_serial_reply(self) -> None:
        """Send an unsolicited serial-number reply (a valid non-data frame)."""
        self._queue(p.encode_serial(self.serial))

    def disconnect(self, duration: float | None = None) -> None:
        """Unplug: the port goes away (the driver sees an I/O error); replug after ``duration``
        seconds, or on :meth:`reconnect` when None. Replugging power-cycles the DAQ: power-on
        config, no tare, counter from 0, same ``url``."""
        if self._transport == "fd":
            raise SimulatorError("cannot disconnect a pty fd the simulator does not own")
        with self._lock:
            self._unplug_locked()
            self._replug_at = None if duration is None else time.monotonic() + duration
        self._wake()

    def reconnect(self) -> None:
        """Replug now (no-op when plugged)."""
        with self._lock:
            if self._unplugged:
                self._replug_at = time.monotonic()
        self._wake()

    @property
    def connected(self) -> bool:
        with self._lock:
            return not self._unplugged

    def start(self) -> OptoForceSimulator:
        """Start streaming in a background thread (idempotent)."""
        if self._closed:
            raise SimulatorError("simulator is closed")
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="optoforce-sim", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the streaming thread; the port stays open."""
        self._stop.set()
        self._wake()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5)
        self._thread = None
        self._stop.clear()

    def close(self) -> None:
        """Stop and release the port (idempotent)."""
        if self._closed:
            return
        self.stop()
        self._closed = True
        with self._lock:
            self._unplug_locked()
        if self._linkdir is not None:
            with contextlib.suppress(OSError):
                os.rmdir(self._linkdir)
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> OptoForceSimulator:
        return self.start()

    # ---------------------------------------------------------------- internals

    def _channel(self, key: str | int) -> int:
        if isinstance(key, int) and 0 <= key < self.channels:
            return key
        if key in self.fingers:
            return self.fingers.index(str(key))
        raise ValueError(f"unknown finger or channel {key!r}; this DAQ has {self.fingers}")

    def _set_forces_locked(self, forces: ForceMap) -> None:
        for key, value in forces.items():
            vec = [float(v) for v in value]
            if len(vec) != 3:
                raise ValueError(f"force for {key!r} must have 3 components, got {len(vec)}")
            self._forces[self._channel(key)] = vec

    def _queue(self, data: bytes) -> None:
        with self._lock:
            self._inject.append(bytes(data))

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def _plug_pty(self) -> None:
        self._pty = Pty()
        os.set_blocking(self._pty.master, False)
        self._fd = self._pty.master
        tmp = self.path + ".new"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(self._pty.path, tmp)
        os.replace(tmp, self.path)

    def _listen(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", self._port))
        sock.listen(1)
        sock.setblocking(False)
        self._port = sock.getsockname()[1]
        self._listener = sock

    def _unplug_locked(self) -> None:
        self._unplugged = True
        self._out.clear()
        if self._pty is not None:
            with contextlib.suppress(OSError):
                os.unlink(self.path)
            self._pty.close()
            self._pty = None
            self._fd = None
        for sock in (self._client, self._listener):
            if sock is not None:
                sock.close()
        self._client = self._listener = None

    def _replug_locked(self) -> None:
        self._unplugged = False
        self._replug_at = None
        self._config = self.power_on
        self._tare = [0] * (3 * self.channels)
        self._counter = 0
        self._commands = p.CommandParser()
        if self._transport == "pty":
            self._plug_pty()
        elif self._transport == "socket":
            self._listen()

    def _readable(self) -> list[int]:
        fds = [self._wake_r]
        if self._fd is not None:
            fds.append(self._fd)
        if self._listener is not None:
            fds.append(self._listener.fileno())
        if self._client is not None:
            fds.append(self._client.fileno())
        return fds

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                replug = self._replug_at
                if self._unplugged and replug is not None and time.monotonic() >= replug:
                    self._replug_locked()
                    next_t = time.monotonic()
                speed = self._config.speed if not self._unplugged else 0
            now = time.monotonic()
            period = 1.0 / speed if speed else 0.0
            timeout = max(0.0, next_t - now) if period else 0.02
            if self._out:
                timeout = min(timeout, 0.002)
            try:
                ready, _, _ = select.select(self._readable(), [], [], timeout)
            except (OSError, ValueError):  # fd closed under us by disconnect()
                continue
            for fd in ready:
                self._on_readable(fd)
            now = time.monotonic()
            if period and now >= next_t:
                due = int((now - next_t) / period) + 1
                if due > speed:  # starved for over a second: restart the schedule
                    due, next_t = 1, now
                self._emit(due)
                next_t += due * period
            elif not period:
                next_t = now
            with self._lock:
                self._flush_locked()

    def _on_readable(self, fd: int) -> None:
        if fd == self._wake_r:
            with contextlib.suppress(OSError):
                os.read(self._wake_r, 512)
            return
        with self._lock:
            if self._listener is not None and fd == self._listener.fileno():
                try:
                    client, _ = self._listener.accept()
                except OSError:
                    return
                if self._client is not None:
                    self._client.close()
                client.setblocking(False)
                client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._client = client
                self._out.clear()
                return
            data = b""
            try:
                if self._client is not None and fd == self._client.fileno():
                    data = self._client.recv(4096)
                    if not data:  # host closed: wait for the next one
                        self._client.close()
                        self._client = None
                        return
                elif fd == self._fd:
                    data = os.read(fd, 4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            for command in self._commands.feed(data):
                if command == "serial":
                    self._out += p.encode_serial(self.serial)
                elif isinstance(command, p.Config):
                    self._apply_config_locked(command)

    def _apply_config_locked(self, config: p.Config) -> None:
        self.configs.append(config)
        if config.zero:
            self._tare = self._raw_counts_locked(noise=False)
        else:
            self._tare = [0] * (3 * self.channels)
        self._config = config
        self._out += p.encode_ack(0)

    def _raw_counts_locked(self, noise: bool) -> list[int]:
        counts = []
        for k in range(self.channels):
            for axis in range(3):
                force = self._forces[k][axis]
                if noise and self.noise:
                    force += self._rng.gauss(0.0, self.noise)
                counts.append(round(force * self.scale[axis]) + self.offset[3 * k + axis])
        return counts

    def _status_locked(self) -> int:
        overload: dict[int, list[str]] = {}
        for k, vec in enumerate(self._forces):
            axes = [a for a, f in zip(("fx", "fy", "fz"), vec, strict=True) if abs(f) > self.capacity]
            overload[k] = axes
        errors = dict(enumerate(self._sensor_error))
        return p.encode_status(overload, errors)

    def _emit(self, n: int) -> None:
        with self._lock:
            if self._unplugged or (self._fd is None and self._client is None):
                return
            step = self.counter_step or p.speed_code(self._config.speed)
            status = self._status_locked()
            n, self._backlog = n + self._backlog, 0
            chunk = bytearray()
            for _ in range(n):
                raw = self._raw_counts_locked(noise=True)
                counts = [c - t for c, t in zip(raw, self._tare, strict=True)]
                frame = p.encode_data(self._counter, status, counts)
                self._counter = (self._counter + step) % p.COUNTER_MODULO
                if self._lose:
                    self._lose -= 1
                    continue
                if self._bad_checksums:
                    self._bad_checksums -= 1
                    frame = frame[:-1] + bytes([(frame[-1] + 1) & 0xFF])
                if self._inject:
                    chunk += b"".join(self._inject)
                    self._inject.clear()
                if len(self._out) + len(chunk) + len(frame) > OUT_LIMIT:
                    self.frames_dropped += 1  # host not reading: the DAQ's buffer overflows
                    continue
                chunk += frame
                self.frames_sent += 1
            self._out += chunk

    def _flush_locked(self) -> None:
        if not self._out:
            return
        try:
            if self._client is not None:
                sent = self._client.send(self._out)
            elif self._fd is not None:
                sent = os.write(self._fd, self._out)
            else:
                self._out.clear()
                return
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._out.clear()
            return
        del self._out[:sent]


# ---------------------------------------------------------------- process entry


def _parse_force(text: str) -> tuple[str, list[float]]:
    name, _, values = text.partition("=")
    vec = [float(v) for v in values.split(",")]
    if not name or len(vec) != 3:
        raise ValueError
    return name, vec


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.tactile.simulator", description=__doc__)
    parser.add_argument("--channels", type=int, choices=(1, 4), default=4)
    parser.add_argument("--count", type=int, default=1, help="number of DAQs (one port each)")
    parser.add_argument("--speed", type=int, default=1000, choices=sorted(p.SPEED_CODES))
    parser.add_argument("--socket", action="store_true", help="serve socket:// instead of a pty")
    parser.add_argument("--noise", type=float, default=0.0, help="force noise std (N)")
    parser.add_argument(
        "--force",
        action="append",
        default=[],
        metavar="FINGER=FX,FY,FZ",
        help="constant load on the sensor (N; a press is FZ < 0, as a real DAQ reports it)",
    )
    args = parser.parse_args(argv)
    forces: dict[str, list[float]] = {}
    try:
        for text in args.force:
            name, vec = _parse_force(text)
            forces[name] = vec
    except ValueError:
        parser.error("--force must look like index=0,0,1.5")
    if not 1 <= args.count <= (1 if args.channels == 4 else 4):
        parser.error("--count must be 1 with --channels 4, and 1-4 with --channels 1")
    sims: list[OptoForceSimulator] = []
    try:
        for i in range(args.count):
            fingers = FINGERS if args.channels == 4 else (FINGERS[i],)
            sim = OptoForceSimulator(
                args.channels,
                fingers=fingers,
                speed=args.speed,
                serial=f"SIM{i:05d}",
                noise=args.noise,
                transport="socket" if args.socket else "pty",
            )
            sims.append(sim)
            sim.set_forces({k: v for k, v in forces.items() if k in sim.fingers})
            sim.start()
        serve_until_signalled([sim.url for sim in sims])
    finally:
        for sim in sims:
            sim.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
