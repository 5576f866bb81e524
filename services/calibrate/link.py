"""What ``graspq calibrate`` reads and commands on a rig: forces, joints and probe pose in; hand
targets, the tare and (simulated rigs) the probe's placement out. Real Zenoh, no device access."""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from common.client import QueryError, get
from common.errors import LinkError
from common.keys import Keys
from common.lifecycle import Closeable
from common.messages import FINGERS, Forces, Joints, MessageError, Pose, unpack_map
from common.session import ZenohOptions, open_session

#: force samples kept for averaging (at 1 kHz: 0.5 s)
KEEP = 500
#: s a stalled force stream is waited for before the rig counts as silent (a busy host stalls
#: the tactile service for a second or two)
STALL = 5.0


class RigError(LinkError):
    """The rig did not answer or did not deliver what a step needs; the text says what to check."""


def pressed_of(truth: dict[str, Any]) -> dict[str, float]:
    """Each finger's press on the probe (N) in a ``sim/truth`` map: its last sensed contact, as
    the world's DAQ reads it. A load the dome does not sense (``sensed: false``, on the back of the
    fingertip) is no press: the probe goes on towards the dome, and a press that lands there is not
    waited for as a lagging tactile stream."""
    contacts = truth.get("contacts")
    pressed: dict[str, float] = {}
    for c in contacts if isinstance(contacts, list) else []:
        if not isinstance(c, dict) or c.get("sensed", True) is False:
            continue
        if isinstance(c.get("finger"), str) and isinstance(c.get("force"), list):
            pressed[c["finger"]] = float(np.linalg.norm(np.asarray(c["force"], dtype=np.float64)))
    return pressed


class RigLink(Closeable):
    """One Zenoh session on a rig; keeps the newest joints and probe pose and recent forces."""

    def __init__(self, options: ZenohOptions, rig: str) -> None:
        self.keys = Keys(rig)
        self.session = open_session(options)
        self._lock = threading.Lock()
        self.forces: deque[tuple[float, dict[str, np.ndarray]]] = deque(maxlen=KEEP)
        self.joints: np.ndarray | None = None
        self.joints_at = 0.0  # time.monotonic() of the newest joints
        self.servo: bool | None = None  # the servo as the newest joints report it (None: not reported)
        self.servo_reported: bool | None = None  # ... and as the hand itself last reported it (polled)
        self.servo_put_at = 0.0  # time.monotonic() of the newest servo-on put
        self.pose: tuple[np.ndarray, np.ndarray] | None = None  # position, quaternion wxyz
        self.clock: float | None = None  # the simulated world's clock (sim/truth), simulated rigs only
        self.pressed: dict[str, float] = {}  # ... and its contact force per finger, N (sim/truth)
        self._subs = [
            self.session.declare_subscriber(self.keys.forces, self._guard(self._on_forces)),
            self.session.declare_subscriber(self.keys.joints, self._guard(self._on_joints)),
            self.session.declare_subscriber(self.keys.pose, self._guard(self._on_pose)),
            self.session.declare_subscriber(self.keys.of("sim", "truth"), self._guard(self._on_truth)),
        ]

    @staticmethod
    def _guard(handler: Callable[[zenoh.Sample], None]) -> Callable[[zenoh.Sample], None]:
        def guarded(sample: zenoh.Sample) -> None:
            with contextlib.suppress(MessageError, ValueError):  # skipped, as the services do
                handler(sample)

        return guarded

    def _on_forces(self, sample: zenoh.Sample) -> None:
        msg = Forces.decode(sample.payload.to_bytes())
        with self._lock:
            self.forces.append((time.monotonic(), {k: np.asarray(v) for k, v in msg.fingers.items()}))

    def _on_joints(self, sample: zenoh.Sample) -> None:
        msg = Joints.decode(sample.payload.to_bytes())
        status = msg.status or {}
        servo, reported = status.get("servo"), status.get("servo_on_reported")
        with self._lock:
            self.joints = np.asarray(msg.position)
            self.joints_at = time.monotonic()
            self.servo = servo if isinstance(servo, bool) else None
            self.servo_reported = reported if isinstance(reported, bool) else None

    def _on_pose(self, sample: zenoh.Sample) -> None:
        msg = Pose.decode(sample.payload.to_bytes())
        with self._lock:
            self.pose = (np.asarray(msg.position), np.asarray(msg.orientation))

    def _on_truth(self, sample: zenoh.Sample) -> None:
        truth = unpack_map(sample.payload.to_bytes())
        clock = truth.get("clock")
        pressed = pressed_of(truth)
        with self._lock:
            if isinstance(clock, int | float):
                self.clock = float(clock)
            self.pressed = pressed

    def wait(self, seconds: float) -> None:
        """``seconds`` of the simulated world's time where there is one (a busy host slows it
        down, and the hand's dynamics with it), else of the wall clock; at most 10x on the wall."""
        start = self.clock
        began = time.monotonic()
        time.sleep(seconds)
        if start is None:
            return
        while (self.clock or start) - start < seconds and time.monotonic() - began < 10 * seconds:
            time.sleep(0.02)

    # ---------------------------------------------------------------- reading

    def wait_streams(self, timeout: float = 10.0) -> None:
        """Until forces, joints and a pose have arrived; RigError naming what is missing."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                have = {"tactile/forces": bool(self.forces), "hand/joints": self.joints is not None,
                        "tracker/pose": self.pose is not None}  # fmt: skip
            missing = [name for name, ok in have.items() if not ok]
            if not missing:
                return
            time.sleep(0.05)
        raise RigError(
            f"no {', '.join(missing)} within {timeout:.0f} s: are those services up on rig {self.keys.rig!r}?"
        )

    def true_press(self, finger: str, seconds: float = 0.03) -> float | None:
        """Simulated rigs: the world's own contact force on ``finger`` (N) after ``seconds`` of its
        time, None without a world. A busy host delays the tactile stream by up to seconds, so a
        probe walked in by the forces alone passes the dome before they show the touch."""
        self.wait(seconds)
        with self._lock:
            return None if self.clock is None else self.pressed.get(finger, 0.0)

    def force_after(self, finger: str, since: float, timeout: float = STALL) -> np.ndarray | None:
        """The first force of ``finger`` received after ``since`` (time.monotonic()); waits for it
        up to ``timeout`` s (a busy host delays the stream: an older sample shows an older press)."""
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                if self.forces and self.forces[-1][0] > since:
                    return self.forces[-1][1].get(finger)
            if time.monotonic() > deadline:
                return None
            time.sleep(0.005)

    def newest_force(self, finger: str) -> np.ndarray | None:
        with self._lock:
            return self.forces[-1][1].get(finger) if self.forces else None

    def mean_forces(self, seconds: float) -> dict[str, np.ndarray]:
        """Mean per finger over the last ``seconds`` (waits that long first; on a stalled stream
        up to ``STALL`` s more for a sample). RigError when none came."""
        time.sleep(seconds)
        deadline = time.monotonic() + STALL
        while True:
            now = time.monotonic()
            with self._lock:
                recent = [f for t, f in self.forces if now - t <= max(seconds, 0.02)]
                if not recent and self.forces and now > deadline:
                    recent = [self.forces[-1][1]] if now - self.forces[-1][0] < STALL + 1.0 else []
            if recent or now > deadline:
                break
            time.sleep(0.02)
        if not recent:
            raise RigError(f"no tactile/forces for {seconds + STALL:.1f} s: is the tactile service up?")
        return {finger: np.mean([f[finger] for f in recent if finger in f], axis=0)
                for finger in FINGERS if any(finger in f for f in recent)}  # fmt: skip

    def force_noise(self, seconds: float) -> dict[str, np.ndarray]:
        """Standard deviation per finger and axis over the last ``seconds`` (waits first)."""
        time.sleep(seconds)
        now = time.monotonic()
        with self._lock:
            recent = [f for t, f in self.forces if now - t <= seconds]
        return {finger: np.std([f[finger] for f in recent if finger in f], axis=0)
                for finger in FINGERS if any(finger in f for f in recent)}  # fmt: skip

    def joints_age(self) -> float:
        """Seconds since the newest hand/joints (a stalled hand stream makes old joints look steady)."""
        with self._lock:
            return time.monotonic() - self.joints_at if self.joints is not None else float("inf")

    def current_joints(self) -> np.ndarray:
        with self._lock:
            if self.joints is None:
                raise RigError("no hand/joints")
            return self.joints.copy()

    def current_pose(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            if self.pose is None:
                raise RigError("no tracker/pose")
            return self.pose[0].copy(), self.pose[1].copy()

    # ---------------------------------------------------------------- commands

    def put_json(self, key: str, value: Any) -> None:
        self.session.put(key, json.dumps(value), encoding=zenoh.Encoding("application/json"),
                         congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip

    def hand(self, pose: str | list[float]) -> None:
        """Servo on and a target (a named pose or 16 angles in rad)."""
        self.put_json(self.keys.of("hand", "servo"), "on")
        self.servo_put_at = time.monotonic()
        self.put_json(self.keys.of("hand", "target"), {"pose": pose} if isinstance(pose, str) else pose)

    def place_probe(self, position_palm: np.ndarray | None, orientation: np.ndarray | None = None) -> None:
        """Simulated rigs: put the probe (ball centre) at ``position_palm``; None takes it away."""
        key = self.keys.of("sim", "scene")
        if position_palm is None:
            self.put_json(key, {"object": None})
            return
        quat = [1.0, 0.0, 0.0, 0.0] if orientation is None else [float(v) for v in orientation]
        self.put_json(key, {"object": "probe", "position": [float(v) for v in position_palm], "orientation": quat})

    def query(self, service: str, *parts: str, parameters: str = "", timeout: float = 5.0) -> dict[str, Any]:
        selector = self.keys.of(service, *parts) + (f"?{parameters}" if parameters else "")
        try:
            replies = get(self.session, selector, timeout=timeout)
        except QueryError as exc:
            raise RigError(str(exc)) from None
        if not replies:
            raise RigError(f"{selector}: no reply (is the {service} service up?)")
        reply = replies[0]
        if not isinstance(reply, dict):
            raise RigError(f"{selector}: unexpected reply {reply!r}")
        return reply

    def status(self, service: str) -> dict[str, Any]:
        return self.query(service, "status")

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.session.close()
