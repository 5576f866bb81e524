"""An emulated Allegro Hand v4 on a python-can bus: same frames, own 333 Hz clock, simple joints.

In-process on a python-can ``virtual`` bus, or from another process as an slcan adapter on a pty:
``python -m services.hand.simulator --slcan`` prints the pty path and runs until SIGTERM.
"""

from __future__ import annotations

import argparse
import collections
import logging
import random
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from common.kinematics import LOWER, SAFETY_MARGIN, UPPER
from common.lifecycle import Closeable, Signals, serve_until_signalled

from . import protocol as p

log = logging.getLogger(__name__)

#: spec-sheet maximum joint torque (Nm) at full scale (1200 counts); approximate
NM_AT_FULL_SCALE = 0.7
#: joint model: reflected inertia (kg m^2) and viscous damping (Nm s/rad), same for every joint
INERTIA = 1.0e-3
DAMPING = 0.05
#: mechanical stops: URDF limits widened by the xacro safety margin
HARD_LOWER = LOWER - SAFETY_MARGIN
HARD_UPPER = UPPER + SAFETY_MARGIN
AMBIENT_C = 35.0
#: longest joint integration step (s)
PHYSICS_DT = 0.003
#: host frames taken in between two steps at most (a set of torques is 4)
MAX_FRAMES_PER_STEP = 256
HEAT_C_AT_FULL_SCALE = 40.0  # steady-state rise of a joint held at full torque
THERMAL_TAU_S = 60.0
THROTTLE_C = 70.0
FAULT_C = 80.0

Blocker = Callable[[np.ndarray, np.ndarray], np.ndarray]


class AllegroSimulator(Closeable):
    """Emulated v4 hand speaking on ``bus`` (or on a fresh ``virtual`` bus at ``channel``).

    Answers RTR requests (info, serial, positions, temperatures, status, IMU), streams the
    reports at the periods set by 0x81, applies torque frames while servo is on, and keeps the
    joints inside their mechanical stops. Fault injection: :attr:`silent` (sends nothing but
    still obeys frames, like a hand whose transmitter died), :attr:`drop_rate`, :meth:`drop_next`,
    :meth:`drop_frames`, :meth:`reorder_next`, :meth:`inject`, :meth:`heat`. :attr:`sent_sets`
    keeps the raw counts (16,) of the last ``record_sets`` position sets streamed (dropped frames
    included), so a test can check that each set a driver returns is one the hand sent.
    """

    def __init__(
        self,
        bus: can.BusABC | None = None,
        *,
        channel: str | None = None,
        device_id: int = 0,
        left: bool = False,
        serial: str = "A0SIM01R",
        hw_version: int = 0x0402,
        fw_version: int = 0x0406,
        q0: np.ndarray | None = None,
        seed: int = 0,
        record_sets: int = 0,
    ) -> None:
        if not 0 <= device_id <= 3:
            raise ValueError(f"device_id must be 0..3, got {device_id}")
        self.channel = channel or f"allegro-sim-{uuid.uuid4().hex[:8]}"
        self._own_bus = bus is None
        self.bus: can.BusABC = bus if bus is not None else can.Bus(interface="virtual", channel=self.channel)
        self.device_id = device_id
        self.left = left
        self.serial = serial
        self.hw_version, self.fw_version = hw_version, fw_version
        self._lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._q = np.zeros(16) if q0 is None else np.asarray(q0, dtype=np.float64).copy()
        self._qd = np.zeros(16)
        self._tau = np.zeros(16)  # counts, as last commanded
        self._ext = np.zeros(16)  # Nm
        self._blocker: Blocker | None = None
        self._temp = np.full(16, AMBIENT_C)
        self._extra_heat = np.zeros(16)
        self.servo_on = False
        self.clock = 0.0  # s of simulated time: the sum of every physics step
        self.periods = (0, 0, 0, 0)  # ms: position, imu, temperature, status
        self.silent = False
        self.drop_rate = 0.0
        self._drop_next = 0
        self._drop_plan: collections.deque[bool] = collections.deque()
        self._reorder_next = 0
        self.sent_sets: collections.deque[tuple[int, ...]] = collections.deque(maxlen=record_sets)
        self._rng = random.Random(seed)
        self.counts: collections.Counter[str] = collections.Counter()
        self.torque_log: collections.deque[tuple[int, tuple[int, ...]]] = collections.deque(maxlen=64)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False

    # ------------------------------------------------------------ lifecycle

    def start(self) -> AllegroSimulator:
        if self._closed:
            raise RuntimeError("simulator is closed")
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="allegro-sim", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def close(self) -> None:
        """Stop and release the bus if this simulator created it; idempotent."""
        if self._closed:
            return
        self.stop()
        self._closed = True
        if self._own_bus:
            self.bus.shutdown()

    def __enter__(self) -> AllegroSimulator:
        return self.start()

    # ------------------------------------------------------------ world-simulator hooks

    def positions(self) -> np.ndarray:
        """Current joint angles (16,) in rad."""
        with self._lock:
            return self._q.copy()

    def velocities(self) -> np.ndarray:
        with self._lock:
            return self._qd.copy()

    def torques(self) -> np.ndarray:
        """Torque counts currently applied (16,); zero while servo is off."""
        with self._lock:
            return self._tau.copy() if self.servo_on else np.zeros(16)

    def set_positions(self, q: np.ndarray) -> None:
        with self._lock:
            self._q = np.clip(np.asarray(q, dtype=np.float64).reshape(16), HARD_LOWER, HARD_UPPER)
            self._qd[:] = 0.0

    def set_external_torque(self, tau: np.ndarray | None) -> None:
        """External joint torques (16,) in Nm (e.g. contact forces mapped through J^T); None clears."""
        with self._lock:
            self._ext = np.zeros(16) if tau is None else np.asarray(tau, dtype=np.float64).reshape(16)

    def set_joint_blocker(self, fn: Blocker | None) -> None:
        """``fn(q_old, q_new) -> q_allowed`` (each (16,)) is called every physics step; a joint
        whose allowed angle differs from the proposed one stops (velocity zeroed). None clears."""
        with self._lock:
            self._blocker = fn

    def step(self, dt: float) -> None:
        """Advance the joint dynamics by ``dt`` seconds (called by the simulator's own clock)."""
        with self._lock:
            tau_nm = (self._tau if self.servo_on else np.zeros(16)) * (NM_AT_FULL_SCALE / p.TORQUE_FULL_SCALE)
            acc = (tau_nm + self._ext - DAMPING * self._qd) / INERTIA
            qd = self._qd + dt * acc
            q_new = self._q + dt * qd
            hit = (q_new < HARD_LOWER) | (q_new > HARD_UPPER)
            q_new = np.clip(q_new, HARD_LOWER, HARD_UPPER)
            if self._blocker is not None:
                allowed = np.asarray(self._blocker(self._q.copy(), q_new.copy()), dtype=np.float64)
                hit |= ~np.isclose(allowed, q_new, rtol=0.0, atol=1e-12)
                q_new = allowed
            qd[hit] = 0.0
            self._q, self._qd = q_new, qd
            self.clock += dt
            load = np.abs(tau_nm) / NM_AT_FULL_SCALE
            target = AMBIENT_C + HEAT_C_AT_FULL_SCALE * load + self._extra_heat
            self._temp += (target - self._temp) * min(1.0, dt / THERMAL_TAU_S)

    # ------------------------------------------------------------ fault injection

    def drop_next(self, n: int) -> None:
        """Drop the next ``n`` streamed position frames."""
        with self._lock:
            self._drop_next += n

    def drop_frames(self, plan: list[bool]) -> None:
        """Drop the next streamed position frames where ``plan`` is True (one entry per frame)."""
        with self._lock:
            self._drop_plan.extend(plan)

    def reorder_next(self, n: int) -> None:
        """Stream the next ``n`` position sets with their 4 frames in a shuffled order (never 0-3).

        One sender's frames never change order on CAN; this is for checking a driver anyway."""
        with self._lock:
            self._reorder_next += n

    def heat(self, joint: int, celsius: float) -> None:
        """Raise one joint's temperature by ``celsius`` (to trigger the throttle/fault bits)."""
        with self._lock:
            self._extra_heat[joint] += celsius
            self._temp[joint] += celsius

    def inject(self, msg: can.Message) -> None:
        """Put an arbitrary frame on the bus (garbled, unknown id, error frame...), even if silent."""
        self._send(msg, force=True)

    def status_bits(self) -> p.StatusBits:
        with self._lock:
            bits = 0x01 if self.servo_on else 0
            if np.any(self._temp >= FAULT_C):
                bits |= 0x02
            if np.any(self._temp >= THROTTLE_C):
                bits |= 0x04
            return p.StatusBits(bits)

    # ------------------------------------------------------------ wire

    def _send(self, msg: can.Message, *, force: bool = False) -> None:
        if self.silent and not force:
            self.counts["silenced"] += 1
            return
        with self._send_lock:
            try:
                self.bus.send(msg)
                self.counts["sent"] += 1
            except can.CanError as exc:
                self.counts["send_error"] += 1
                log.debug("simulator send failed: %s", exc)

    def _raw_positions(self) -> np.ndarray:
        with self._lock:
            return p.radians_to_raw(self._q)

    def _temperatures(self) -> np.ndarray:
        with self._lock:
            return np.rint(self._temp).astype(np.int64)

    def _reply(self, msg_id: int) -> None:
        d = self.device_id
        if p.POSITION <= msg_id < p.POSITION + 4:
            f = msg_id - p.POSITION
            self._send(p.position_frame(f, self._raw_positions()[4 * f : 4 * f + 4], d))
        elif p.TEMPERATURE <= msg_id < p.TEMPERATURE + 4:
            f = msg_id - p.TEMPERATURE
            self._send(p.temperature_frame(f, self._temperatures()[4 * f : 4 * f + 4], d))
        elif msg_id == p.INFO:
            palm = round(float(np.mean(self._temperatures())))
            info = p.Info(self.hw_version, self.fw_version, self.left, palm, self.status_bits())
            self._send(p.info_frame(info, d))
        elif msg_id == p.SERIAL:
            self._send(p.serial_frame(self.serial, d))
        elif msg_id == p.STATUS:
            self._send(p.status_frame(self.status_bits(), d))
        elif msg_id == p.IMU:
            self._send(can.Message(arbitration_id=p.arbitration_id(p.IMU, d), data=bytes(8), is_extended_id=False))
        else:
            self.counts["request_ignored"] += 1

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            return
        try:
            rec = p.decode_message(msg)
        except p.ProtocolError:
            self.counts["ignored"] += 1
            return
        if msg.arbitration_id & 0x3 != self.device_id:
            return
        if isinstance(rec, p.Request):
            self._reply(rec.msg_id)
        elif isinstance(rec, p.Servo):
            with self._lock:
                self.servo_on = rec.on
                if not rec.on:
                    self._tau[:] = 0.0
        elif isinstance(rec, p.Torque):
            with self._lock:
                self.torque_log.append((rec.finger, rec.counts))
                self.counts["torque_frames"] += 1
                if self.servo_on:
                    self._tau[4 * rec.finger : 4 * rec.finger + 4] = rec.counts
        elif isinstance(rec, p.Period):
            self.periods = (rec.position, rec.imu, rec.temperature, rec.status or 0)
            self.counts["period"] += 1
        elif isinstance(rec, p.Config):
            self.counts["config"] += 1
            log.warning("simulator: config (flash write) frame received and ignored")
        else:
            self.counts["ignored"] += 1

    def _stream(self, kind: int) -> None:
        d = self.device_id
        if kind == 0:
            raw = self._raw_positions()
            self.sent_sets.append(tuple(int(v) for v in raw))
            order = [0, 1, 2, 3]
            with self._lock:
                if self._reorder_next > 0:
                    self._reorder_next -= 1
                    while order == [0, 1, 2, 3]:
                        self._rng.shuffle(order)
            for f in order:
                with self._lock:
                    if self._drop_plan:
                        drop = self._drop_plan.popleft()
                    else:
                        drop = self._drop_next > 0
                        if drop:
                            self._drop_next -= 1
                if drop or (self.drop_rate > 0 and self._rng.random() < self.drop_rate):
                    self.counts["dropped"] += 1
                    continue
                self._send(p.position_frame(f, raw[4 * f : 4 * f + 4], d))
        elif kind == 1:
            self._reply(p.IMU)
        elif kind == 2:
            for f in range(4):
                self._reply(p.TEMPERATURE + f)
        elif kind == 3:
            self._reply(p.STATUS)

    def _run(self) -> None:
        """The hand's clock. While positions stream, the joints advance by exactly one stream
        period per position set (in steps of at most PHYSICS_DT), so every set is one period of
        simulated time; a host too busy to keep up slows simulated time down instead of sending
        bursts of sets that the PD loop would see late. Without a position stream the joints
        follow the wall clock."""
        now = time.monotonic()
        last_step = now
        due = [now, now, now, now]
        while not self._stop.is_set():
            periods = self.periods
            next_event = last_step + PHYSICS_DT
            for k, ms in enumerate(periods):
                if ms > 0:
                    next_event = min(next_event, due[k])
            try:
                msg = self.bus.recv(timeout=max(0.0, next_event - time.monotonic()))
            except can.CanError as exc:
                self.counts["recv_error"] += 1
                log.debug("simulator recv failed: %s", exc)
                time.sleep(0.01)
                continue
            # everything the host has sent, before the next step: one frame per step would fall
            # behind a host sending 4 torque frames a period once the steps slow down (a busy
            # host), and the host's writes would then block on a full line
            handled = 0
            while msg is not None:
                self._handle(msg)
                handled += 1
                if handled >= MAX_FRAMES_PER_STEP:
                    break  # the rest stays queued for the next turn
                try:
                    msg = self.bus.recv(timeout=0.0)
                except can.CanError:
                    break
            now = time.monotonic()
            if periods[0] <= 0:
                elapsed = now - last_step
                if elapsed >= PHYSICS_DT:
                    n = min(10, int(np.ceil(elapsed / PHYSICS_DT)))
                    for _ in range(n):
                        self.step(min(elapsed, 0.03) / n)
                    last_step = now
            else:
                last_step = now
            for k, ms in enumerate(periods):
                if ms <= 0:
                    due[k] = now
                    continue
                if now >= due[k]:
                    if k == 0:
                        n = max(1, int(np.ceil(ms / 1000.0 / PHYSICS_DT)))
                        for _ in range(n):
                            self.step(ms / 1000.0 / n)
                    self._stream(k)
                    due[k] += ms / 1000.0
                    # positions a whole tick late, or other reports far behind: resync, never burst
                    if (k == 0 and due[k] < now) or now - due[k] > 5 * ms / 1000.0:
                        due[k] = now + ms / 1000.0


class SlcanSimulator(Closeable):
    """An :class:`AllegroSimulator` behind an slcan adapter on a new pty: the driver opens ``path``
    with ``interface="slcan"``. Context manager; ``close()`` is idempotent and frees the pty."""

    def __init__(self, **sim_kwargs: Any) -> None:
        from common.pty import Pty

        from .slcan import SlcanDevice

        self.pty = Pty()
        self.path = self.pty.path
        self.device = SlcanDevice(self.pty.master)
        self.sim = AllegroSimulator(self.device, **sim_kwargs)
        self._closed = False

    def start(self) -> SlcanSimulator:
        self.sim.start()
        return self

    def garble(self, line: bytes = b"t\r") -> None:
        """Write a malformed slcan line to the host, as a noisy serial link would (the default makes
        python-can's parser raise ``ValueError: invalid literal for int() with base 16: '\\r'``)."""
        self.device._reply(line)  # the device's locked writer keeps the line between whole frames
        self.sim.counts["garbled_lines"] += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.sim.close()
        self.device.shutdown()
        self.pty.close()

    def __enter__(self) -> SlcanSimulator:
        return self.start()


def _serve_slcan(args: argparse.Namespace) -> int:
    with SlcanSimulator(device_id=args.device_id, left=args.left, serial=args.serial) as hand:
        hand.sim.drop_rate = args.drop_rate
        # SIGUSR1: one garbled slcan line, for fault tests on a separate process
        with Signals((signal.SIGUSR1,), lambda signum: hand.garble(), name="hand-faults"):
            serve_until_signalled([hand.path])
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.hand.simulator", description="Emulated Allegro Hand v4.")
    parser.add_argument("--slcan", action="store_true", help="serve as an slcan adapter on a new pty")
    parser.add_argument("--device-id", type=int, default=0, choices=range(4))
    parser.add_argument("--left", action="store_true", help="report a left hand")
    parser.add_argument("--serial", default="A0SIM01R", help="serial number (8 ASCII chars)")
    parser.add_argument("--drop-rate", type=float, default=0.0, help="fraction of position frames dropped")
    parser.add_argument("--log-level", default="WARNING")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper())
    if not args.slcan:
        parser.error("only --slcan is available from the command line (the virtual bus is per process)")
    if not 0.0 <= args.drop_rate < 1.0:
        parser.error("--drop-rate must be in [0, 1)")
    return _serve_slcan(args)


if __name__ == "__main__":
    sys.exit(main())
