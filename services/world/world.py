"""The simulated world: the three device simulators on ptys, an object in the hand, contact physics.

The services talk to these simulators exactly as to hardware (slcan on a pty for the hand, a pty
each for the OptoForce DAQ and the Fastrak). The world listens on ``graspq/<rig>/sim/scene`` for
the object to place and publishes its ground truth on ``graspq/<rig>/sim/truth``.
"""

from __future__ import annotations

import json
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from scipy.spatial.transform import Rotation

from common.messages import FINGERS, MessageError, unpack_map
from common.pty import Pty
from common.service import Service, ServiceConfig
from services.hand.simulator import AllegroSimulator
from services.hand.slcan import SlcanDevice
from services.quality.config import transform_of
from services.tactile.simulator import OptoForceSimulator
from services.tracker.simulator import FastrakSimulator
from services.world.physics import ContactWorld
from services.world.scenario import Scenario
from services.world.scenario import load as load_scenario

TRUTH_RATE = 100.0  # Hz
OBJECT_STATION = 1


@dataclass
class WorldConfig(ServiceConfig):
    scenario: str | None = None
    ready_file: str | None = None  # JSON with the device paths, written once they exist
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


def parse_scene(payload: bytes, encoding: str, scenario: Scenario) -> tuple[str | None, np.ndarray | None]:
    """``{"object": name, "position": [..], "orientation": [w,x,y,z]}`` (object in palm), or
    ``{"object": null}`` to empty the hand."""
    try:
        data = unpack_map(payload) if encoding.startswith("application/msgpack") else json.loads(payload)
    except (MessageError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"scene: not a msgpack or JSON map ({exc})") from None
    if not isinstance(data, dict) or "object" not in data:
        raise ValueError("scene: expected {object, position, orientation}")
    name = data["object"]
    if name is None:
        return None, None
    if name not in scenario.objects:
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
        )
        self._stack = ExitStack()
        self._rng = np.random.default_rng(seed)
        hand_pty = self._stack.enter_context(Pty())
        slcan = self._stack.enter_context(SlcanDevice(hand_pty.master))
        self.hand = self._stack.enter_context(AllegroSimulator(slcan, left=scenario.hand == "left"))
        self.tactile = self._stack.enter_context(
            OptoForceSimulator(4, speed=1000, noise=scenario.force_noise, seed=seed)
        )
        self.tracker = self._stack.enter_context(FastrakSimulator())
        self.devices = {"hand": hand_pty.path, "tactile": self.tactile.url, "tracker": self.tracker.path}
        self.hand.set_joint_blocker(self._contact_step)
        self._tracker_pose(np.eye(4))

    def _contact_step(self, q_old: np.ndarray, q_new: np.ndarray) -> np.ndarray:
        """Called by the hand simulator every physics step: contact torques and fingertip loads."""
        tau = self.physics.step(q_new, self.hand.velocities())
        self.hand.set_external_torque(tau)
        loads: dict[str | int, list[float]] = {finger: [0.0, 0.0, 0.0] for finger in FINGERS}
        for contact in self.physics.contacts():
            loads[contact.finger] = [float(x) for x in contact.force_sensor]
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
            if config.ready_file:
                Path(config.ready_file).write_text(json.dumps(world.devices))

            def on_scene(sample: zenoh.Sample) -> None:
                try:
                    name, pose = parse_scene(sample.payload.to_bytes(), str(sample.encoding), scenario)
                except ValueError as exc:
                    svc.counters.drop("bad_scene", str(exc), svc.log)
                    return
                svc.counters.inc("received")
                world.place(name, pose)
                svc.log.info("scene: %s", name or "empty")

            svc.declare(svc.session.declare_subscriber(svc.keys.of("sim", "scene"), on_scene))
            truth_pub = svc.publisher(svc.keys.of("sim", "truth"))
            svc.set_state("running")
            seq = 0
            while not svc.wait(1.0 / TRUTH_RATE):
                seq += 1
                svc.publish(truth_pub, {"v": 1, "stamp": time.time(), "seq": seq, **world.truth()})
    finally:
        world.close()
    return 0
