"""The simulated world: the three device simulators on ptys, an object in the hand, contact physics.

The services talk to these simulators exactly as to hardware (slcan on a pty for the hand, a pty
each for the OptoForce DAQ and the Fastrak). The world listens on ``graspq/<rig>/sim/scene`` for
the object to place and publishes its ground truth on ``graspq/<rig>/sim/truth``, with its pace:
how fast its clock runs against the wall's. SIGUSR1/SIGUSR2 inject hand faults (tests).
"""

from __future__ import annotations

import collections
import json
import signal
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from scipy.spatial.transform import Rotation

from common.geometry import transform_of
from common.lifecycle import Signals
from common.messages import FINGERS, MessageError, decode_payload
from common.service import Service, ServiceConfig
from services.hand.simulator import SlcanSimulator
from services.tactile.simulator import OptoForceSimulator
from services.tracker.simulator import FastrakSimulator
from services.world.physics import ContactWorld, FingerContact
from services.world.scenario import Scenario
from services.world.scenario import load as load_scenario

TRUTH_RATE = 100.0  # Hz
OBJECT_STATION = 1
#: the pace (simulated seconds per wall second) is measured over this much wall time, s
PACE_WINDOW = 0.5
#: below this pace the world is ``behind``: the host is too busy for it to keep the hand's stream
#: (one position set per 3 ms period of simulated time) within four times its period, and the
#: operator marks the grasp
PACE_MIN = 0.25
#: fault injection for tests, by signal to the world's PID: SIGUSR1 one garbled slcan line to the
#: host, SIGUSR2 the hand silent for SILENCE_S (past the hand driver's watchdog)
SILENCE_S = 0.6


def sensed(contact: FingerContact) -> bool:
    """Whether the fingertip's sensor reads this load. The simulated fingertip is a whole sphere,
    but a real OptoForce senses only through its dome: a load pushing into the back half (the nail
    side of the distal link) does not reach the sensor, so the DAQ reads nothing for it (and the
    tactile sign check never mistakes a touch from behind for a sensor mounted with the wrong sign)."""
    return bool(contact.force_sensor[2] > 0.0)


@dataclass
class WorldConfig(ServiceConfig):
    scenario: str | None = None
    ready_file: str | None = None  # JSON with the device paths, written once they exist
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


class Pace:
    """Simulated seconds per wall second over the last ``window`` s of wall time."""

    def __init__(self, window: float = PACE_WINDOW) -> None:
        self.window = window
        self._samples: collections.deque[tuple[float, float]] = collections.deque()

    def update(self, wall: float, clock: float) -> float:
        self._samples.append((wall, clock))
        while len(self._samples) > 2 and wall - self._samples[1][0] >= self.window:
            self._samples.popleft()
        (w0, c0), (w1, c1) = self._samples[0], self._samples[-1]
        return (c1 - c0) / (w1 - w0) if w1 - w0 >= self.window / 2 else 1.0


def parse_scene(payload: bytes, encoding: str, scenario: Scenario) -> tuple[str | None, np.ndarray | None]:
    """``{"object": name, "position": [..], "orientation": [w,x,y,z]}`` (object in palm), or
    ``{"object": null}`` to empty the hand."""
    try:
        data, _ = decode_payload(payload, encoding)
    except MessageError as exc:
        raise ValueError(f"scene: {exc}") from None
    if not isinstance(data, dict) or "object" not in data:
        raise ValueError("scene: expected {object, position, orientation}")
    name = data["object"]
    if name is None:
        return None, None
    if not isinstance(name, str) or name not in scenario.objects:
        raise ValueError(f"scene.object: {name!r} is not one of {sorted(scenario.objects)}")
    return name, transform_of(data, "scene")


class World:
    """Owns the simulators and the contact physics; ``devices`` gives the paths services open."""

    def __init__(self, scenario: Scenario, seed: int = 0) -> None:
        self.scenario = scenario
        self.physics = ContactWorld(
            scenario.model(),
            scenario.stiffness,
            scenario.tangential_stiffness,
            scenario.dome_radius,
            damping=scenario.damping,
            mounts=scenario.mounts,
        )
        self._stack = ExitStack()
        self._rng = np.random.default_rng(seed)
        self.slcan = self._stack.enter_context(SlcanSimulator(left=scenario.hand == "left"))
        self.hand = self.slcan.sim
        self.tactile = self._stack.enter_context(
            OptoForceSimulator(4, speed=1000, noise=scenario.force_noise, seed=seed)
        )
        self.tracker = self._stack.enter_context(FastrakSimulator())
        self.devices = {"hand": self.slcan.path, "tactile": self.tactile.url, "tracker": self.tracker.path}
        self.hand.set_joint_blocker(self._contact_step)
        self._tracker_pose(np.eye(4))

    def _contact_step(self, q_old: np.ndarray, q_new: np.ndarray) -> np.ndarray:
        """Called by the hand simulator every physics step: contact torques and fingertip loads."""
        tau = self.physics.step(q_new, self.hand.velocities())
        self.hand.set_external_torque(tau)
        loads: dict[str | int, list[float]] = {finger: [0.0, 0.0, 0.0] for finger in FINGERS}
        for contact in self.physics.contacts():
            if not sensed(contact):
                continue
            # The DAQ measures the force on the sensor, the reaction to the force on the object
            # (a press reads Fz < 0, as the real DAQ reports it); the tactile driver's sign undoes it.
            loads[contact.finger] = [-float(x) for x in contact.force_sensor]
        self.tactile.set_forces(loads)
        return q_new

    def _tracker_pose(self, object_in_palm: np.ndarray) -> None:
        tracker_obj = self.scenario.palm_in_tracker @ object_in_palm
        position = tracker_obj[:3, 3]
        if self.scenario.position_noise > 0:
            position = position + self._rng.normal(0.0, self.scenario.position_noise, 3)
        quat = Rotation.from_matrix(tracker_obj[:3, :3]).as_quat(scalar_first=True)
        self.tracker.set_pose(OBJECT_STATION, position, quat)

    def place(self, name: str | None, object_in_palm: np.ndarray | None) -> None:
        obj = self.scenario.objects[name] if name is not None else None
        self.physics.place(obj, object_in_palm)
        if object_in_palm is not None:
            self._tracker_pose(object_in_palm)

    def silence(self, seconds: float = SILENCE_S) -> None:
        """The hand sends nothing for ``seconds`` (a fault for tests), then streams again."""
        self.hand.silent = True
        timer = threading.Timer(seconds, setattr, (self.hand, "silent", False))
        timer.daemon = True
        timer.start()

    def truth(self) -> dict[str, Any]:
        obj = self.physics.object
        contacts = self.physics.contacts()
        touching = {c.finger for c in contacts}
        return {
            "object": obj.name if obj else None,
            "mu": obj.mu if obj else None,
            "contacts": [
                {
                    "finger": c.finger,
                    "position": [float(x) for x in c.position],
                    "force": [float(x) for x in c.force],
                    "normal": [float(x) for x in c.normal],
                    "sensed": sensed(c),
                }
                for c in contacts
            ],
            "in_contact": {f: f in touching for f in FINGERS},
            "clock": self.hand.clock,
        }

    def close(self) -> None:
        self.hand.set_joint_blocker(None)
        self._stack.close()


def main(config: WorldConfig) -> int:
    """Run the world until SIGINT/SIGTERM: simulators up, scene commands in, truth out."""
    scenario = load_scenario(config.scenario)
    world = World(scenario, config.seed)
    try:
        with Service("world", config) as svc:
            svc.set_device(**world.devices, scenario=scenario.name)
            if config.ready_file:  # whole or not at all: the reader polls for the file
                part = Path(config.ready_file + ".part")
                part.write_text(json.dumps(world.devices))
                part.replace(config.ready_file)

            def on_scene(sample: zenoh.Sample) -> None:
                try:
                    name, pose = parse_scene(sample.payload.to_bytes(), str(sample.encoding), scenario)
                except ValueError as exc:
                    svc.counters.drop("bad_scene", str(exc), svc.log)
                    return
                svc.counters.inc("received")
                world.place(name, pose)
                svc.log.info("scene: %s", name or "empty")

            def on_fault(signum: int) -> None:
                svc.counters.inc("injected")
                if signum == signal.SIGUSR1:
                    svc.log.warning("fault injected: one garbled slcan line to the hand service")
                    world.slcan.garble()
                else:
                    svc.log.warning("fault injected: the hand silent for %.1f s", SILENCE_S)
                    world.silence()

            with Signals((signal.SIGUSR1, signal.SIGUSR2), on_fault, name="world-faults"):
                svc.subscribe(svc.keys.of("sim", "scene"), on_scene, name="scene", max_bytes=4096)
                truth_pub = svc.publisher(svc.keys.of("sim", "truth"))
                svc.set_state("running")
                seq = 0
                pace = Pace()
                logged_behind = False
                while not svc.wait(1.0 / TRUTH_RATE):
                    seq += 1
                    truth = world.truth()
                    rate = pace.update(time.monotonic(), truth["clock"])
                    behind = rate < PACE_MIN
                    if behind and not logged_behind:
                        svc.log.warning("behind: simulated time runs at %.2f of the wall clock's (host too busy)", rate)
                        logged_behind = True
                    elif logged_behind and rate >= 2 * PACE_MIN:  # logged again only once well clear
                        svc.log.info("keeping up again: simulated time runs at %.2f of the wall clock's", rate)
                        logged_behind = False
                    message = {"v": 1, "stamp": time.time(), "seq": seq, **truth, "pace": rate, "behind": behind}
                    svc.publish(truth_pub, message)
    finally:
        world.close()
    return 0
