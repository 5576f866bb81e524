"""Replay of DAQ bytes in the recorded format, as the real device sends them (a press reads Fz < 0),
through the real driver and services to contacts.

The byte stream follows the public capture alknemeyer/optoforce ``tests/test-data.bin``: it
starts mid-frame, then the 7-byte config ack, then 16-byte (here 34-byte, 4-channel) data frames
with a free-running counter. Its first data frame is that capture's first frame, byte for byte
(``../shared/hardware/optoforce.md`` section 3). A player on a pty answers the driver's config
packet with the ack and then plays the recording at the DAQ's 1 kHz.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
import zenoh
from scipy.spatial.transform import Rotation

from common.client import Client
from common.geometry import invert, pose_matrix
from common.kinematics import HandModel
from common.messages import ENCODING, FINGERS, Joints, Pose
from common.pty import Pty
from services.quality.core.contacts import ContactModel, contacts, refusals
from services.tactile import protocol as p
from services.tactile.driver import OptoForceDriver, PortSpec
from services.tactile.simulator import OptoForceSimulator
from tests.helpers import Proc, client, service_status, wait_for

pytestmark = [pytest.mark.core, pytest.mark.timeout(120)]

#: the first bytes of the real capture: the tail of a frame cut by the port opening, the config
#: ack, and the first data frame (counter 11626, Fx -9, Fy -5, Fz +7 counts: no load)
CAPTURE_HEAD = bytes.fromhex("0b 03 69") + bytes.fromhex("aa 00 50 01 00 00 fb")
CAPTURE_FIRST = bytes.fromhex("aa 07 08 0a 2d 6a 00 00 ff f7 ff fb 00 07 05 51")
SCALE = 400.9  # counts per newton, OMD-20-SE-40N
RIG = "replay"
Q = np.deg2rad([-5, 26, 58, 51, 5, 27, 59, 51, 0, 0, 10, 10, 77, 10, 68, 11])
# what each fingertip applies to the object (sensor frame); the DAQ reads the opposite
PRESS = {"index": [1.0, -1.5, 0.75], "middle": [0.9, 1.6, 0.65], "ring": [0.0, 0.0, 0.0], "thumb": [-0.2, 0.0, 2.0]}
PALM_POS, PALM_QUAT = [0.3, -0.1, 0.2], [0.9238795, 0.0, 0.0, 0.3826834]
OBJ_POS, OBJ_QUAT = [0.36, -0.05, 0.24], [0.9659258, 0.0, 0.258819, 0.0]
RADIUS = 0.010
#: metrics sets averaged for the contacts a press gives
SETS = 20


def recording(unloaded: int = 300, pressed: int = 300) -> tuple[bytes, list[bytes]]:
    """(head, frames): the capture's head, then 4-channel frames at no load (the capture's own
    no-load counts on every channel, then a press whose Fz counts are negative."""
    frames = []
    counter = 11626
    still = [-9, -5, 7]
    for _ in range(unloaded):
        frames.append(p.encode_data(counter, 0, still * 4))
        counter += 1
    for _ in range(pressed):
        counts = []
        for finger in FINGERS:
            counts += [s + round(-f * SCALE) for s, f in zip(still, PRESS[finger], strict=True)]
        frames.append(p.encode_data(counter, 0, counts))
        counter += 1
    return CAPTURE_HEAD, frames


def test_the_recording_starts_as_the_real_capture() -> None:
    assert p.encode_data(11626, 0, [-9, -5, 7]) == CAPTURE_FIRST
    head, frames = recording(1, 1)
    records = p.FrameParser().feed(head + b"".join(frames))
    assert [type(r).__name__ for r in records] == ["Skipped", "Ack", "DataFrame", "DataFrame"]
    press = records[-1]
    assert isinstance(press, p.DataFrame)
    assert press.channel(3)[2] == 7 - round(2.0 * SCALE) < 0  # the thumb's press: Fz < 0 counts


class Player:
    """A DAQ on a pty that plays a recording: the ack once the config packet arrives, then the
    frames at 1 kHz in 10 ms chunks, the pressed part repeated (counter advancing) until closed;
    a later config packet gets an ack too."""

    def __init__(self, head: bytes, frames: list[bytes], loop_from: int) -> None:
        self.pty = Pty()
        self.path = self.pty.path
        self._head, self._frames, self._loop_from = head, frames, loop_from
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        fd = self.pty.master
        # a DAQ's bytes are lost when nobody reads them: a full pty must not block the player,
        # which then could not see its stop
        os.set_blocking(fd, False)
        commands = p.CommandParser()
        while not self._stop.is_set():  # wait for the driver's config packet
            ready, _, _ = select.select([fd], [], [], 0.05)
            if ready and any(isinstance(c, p.Config) for c in commands.feed(os.read(fd, 256))):
                break
        os.write(fd, self._head)
        i, counter = 0, 0
        while not self._stop.wait(0.01):
            chunk = []
            for _ in range(10):
                frame = self._frames[i]
                if i >= self._loop_from and counter:  # the repeated press: the counter runs on
                    body = bytearray(frame[:-2])
                    body[4:6] = ((int.from_bytes(frame[4:6], "big") + counter) % 65536).to_bytes(2, "big")
                    frame = p.with_checksum(bytes(body))
                chunk.append(frame)
                i += 1
                if i == len(self._frames):
                    i, counter = self._loop_from, counter + len(self._frames) - self._loop_from
            with contextlib.suppress(OSError):
                os.write(fd, b"".join(chunk))
            with contextlib.suppress(OSError):  # a new config packet (a driver reopening): ack it
                while select.select([fd], [], [], 0)[0]:
                    if any(isinstance(c, p.Config) for c in commands.feed(os.read(fd, 256))):
                        os.write(fd, p.encode_ack(0))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.pty.close()


@pytest.fixture
def player() -> Iterator[Player]:
    head, frames = recording()
    play = Player(head, frames, loop_from=300)
    try:
        yield play
    finally:
        play.close()


def test_driver_turns_the_recorded_press_into_positive_z(player: Player) -> None:
    with OptoForceDriver([PortSpec(player.path)], speed=1000, zero_on_open=False, offsets={
        f: [-9, -5, 7] for f in FINGERS
    }) as driver:  # fmt: skip
        deadline = time.monotonic() + 10
        sample = None
        while time.monotonic() < deadline:
            sample = driver.read(0.1)
            if sample is not None and sample.forces["thumb"][2] > 1.0:
                break
        assert sample is not None and sample.raw["thumb"][2] < 0
        for finger in FINGERS:
            assert sample.forces[finger] == pytest.approx(PRESS[finger], abs=1.5 / SCALE)
        model = ContactModel(dome_radius=RADIUS)
        found, states = contacts(model, Q, sample.forces, np.array([0, 0, 0, 1.0, 0, 0, 0]))
        assert states == {"index": "contact", "middle": "contact", "ring": "no_contact", "thumb": "contact"}
        frames = HandModel.right().sensor_frames(Q)
        for c in found:
            i = FINGERS.index(c.finger)
            f = np.asarray(PRESS[c.finger])
            expected = frames[i, :3, 3] + RADIUS * frames[i, :3, :3] @ (f / np.linalg.norm(f))
            np.testing.assert_allclose(c.position, expected, atol=1e-5)
    with OptoForceDriver([PortSpec(player.path)], speed=1000, zero_on_open=False, signs={"default": 1}) as flipped:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            sample = flipped.read(0.1)
            if sample is not None and sample.forces["thumb"][2] < -1.0:
                break
        assert sample is not None
        found, states = contacts(ContactModel(dome_radius=RADIUS), Q, sample.forces, np.array([0, 0, 0, 1.0, 0, 0, 0]))
        assert not found and states["thumb"] == "outside_valid_region"
        why = refusals(ContactModel(dome_radius=RADIUS), sample.forces, states)
        assert set(why) == {"index", "middle", "thumb"} and "sign.thumb" in why["thumb"]


def _quality_config(tmp_path: Path) -> Path:
    settings: dict[str, Any] = {
        "mu": 0.4,
        "max_age": 0.05,
        "max_rate": 100,
        "state_file": "",
        "contact": {"dome_radius": RADIUS, "palm_in_tracker": {"position": PALM_POS, "orientation": PALM_QUAT}},
    }
    path = tmp_path / "quality.yaml"
    path.write_text(yaml.safe_dump(settings))
    return path


@pytest.fixture(params=["recording", "simulator"])
def daq(request: pytest.FixtureRequest) -> Iterator[str]:
    """A DAQ pressed by PRESS: the recording played back, or the simulated DAQ (which reports the
    same convention) loaded after a moment at no load; its port."""
    if request.param == "recording":
        head, frames = recording()
        play = Player(head, frames, loop_from=300)
        try:
            yield play.path
        finally:
            play.close()
        return
    with OptoForceSimulator(4, speed=1000, noise=0.005, seed=1) as sim:
        stop = threading.Event()

        def press_once_configured() -> None:  # no load while the service tares on open
            while not sim.configs and not stop.wait(0.05):
                pass
            if not stop.wait(0.5):
                sim.set_forces({f: [-x for x in v] for f, v in PRESS.items()})  # the reaction, as a DAQ reads it

        presser = threading.Thread(target=press_once_configured, daemon=True)
        presser.start()
        try:
            yield sim.url
        finally:
            stop.set()
            presser.join(5)


@contextlib.contextmanager
def still_hand_and_object(session: zenoh.Session) -> Iterator[None]:
    """Publish the hand's joints ``Q`` and the object's pose at 200 Hz, as a still rig would."""
    enc = zenoh.Encoding(ENCODING)
    joints = session.declare_publisher(f"graspq/{RIG}/hand/joints", encoding=enc)
    pose = session.declare_publisher(f"graspq/{RIG}/tracker/pose", encoding=enc)
    stop = threading.Event()

    def feed() -> None:
        seq = 0
        while not stop.wait(0.005):
            seq += 1
            joints.put(Joints(time.time(), seq, list(Q)).encode())
            pose.put(Pose(time.time(), seq, OBJ_POS, OBJ_QUAT).encode())

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        yield
    finally:
        stop.set()
        feeder.join(5)
        joints.undeclare()
        pose.undeclare()


def test_daq_bytes_through_tactile_and_quality_give_the_contacts(router: str, daq: str, tmp_path: Path) -> None:
    """DAQ bytes through the tactile service (host tare on the no-load samples, default sign) and
    the quality service: contacts where the press puts them, in the object frame."""
    tactile = ["-m", "services.tactile", "--connect", router, "--rig", RIG, "--port", daq,
               "--state-file", str(tmp_path / "tare.json")]  # fmt: skip
    quality = ["-m", "services.quality", "--connect", router, "--rig", RIG, "--config", str(_quality_config(tmp_path))]
    with Proc(*tactile) as tactile_proc, Proc(*quality) as quality_proc, client(router) as session:
        got: list[dict[str, Any]] = []
        with still_hand_and_object(session), Client(RIG, [router]) as c:
            c.subscribe(got.append)
            wait_for(lambda: any(m["fingers"].get("thumb") == "contact" for m in got), timeout=60)
            time.sleep(0.3)
            latest = got[-1]
            pressed = [m for m in got if m["fingers"] == latest["fingers"]][-SETS:]
            status = service_status(router, RIG, "tactile")
        assert status["tare"]["state"] == "tared" and not status["sign_check"]
        assert latest["fingers"] == {"index": "contact", "middle": "contact", "ring": "no_contact", "thumb": "contact"}
        assert len(pressed) == SETS, f"{len(pressed)} sets with the press on"
        frames = HandModel.right().sensor_frames(Q)
        obj_palm = invert(pose_matrix(OBJ_POS, OBJ_QUAT)) @ pose_matrix(PALM_POS, PALM_QUAT)
        for finger in ("index", "middle", "thumb"):
            i = FINGERS.index(finger)
            f = np.asarray(PRESS[finger])
            # the mean of the last SETS sets: one sample's noise (0.005 N an axis, and the tare's)
            # reached the 0.02 N tolerance once in many runs
            mine = [next(c for c in m["contacts"] if c["finger"] == finger) for m in pressed]
            point = frames[i, :3, 3] + RADIUS * frames[i, :3, :3] @ (f / np.linalg.norm(f))
            np.testing.assert_allclose(np.mean([c["position"] for c in mine], axis=0),
                                       obj_palm[:3, :3] @ point + obj_palm[:3, 3], atol=1e-4)  # fmt: skip
            np.testing.assert_allclose(np.mean([c["force"] for c in mine], axis=0),
                                       obj_palm[:3, :3] @ frames[i, :3, :3] @ f, atol=0.02)  # fmt: skip
        assert latest["unit"]["force_closure"]
        assert tactile_proc.stop() == 0 and quality_proc.stop() == 0


def test_the_simulated_world_reports_a_press_as_a_daq_does() -> None:
    """The world's DAQ reports the reaction (a press is Fz < 0 in counts); with the default sign
    the driver and the quality service's contacts then agree with the world's truth: the point
    (within the dome's compression) and the force, in the object frame."""
    from services.world.scenario import load as load_scenario
    from services.world.world import World

    scenario = load_scenario(None)
    grasp = scenario.grasps[0]
    world = World(scenario)
    try:
        q = grasp.target
        world.hand.set_positions(q)
        # hold the fingers at the grasp's target: the world's own contact step, joints frozen
        world.hand.set_joint_blocker(lambda old, new: (world._contact_step(old, old), old)[1])
        world.place(grasp.object, scenario.object_in_palm(grasp))
        with OptoForceDriver([PortSpec(world.tactile.url)], speed=1000, zero_on_open=False) as driver:
            deadline = time.monotonic() + 10
            sample = None
            while time.monotonic() < deadline:
                sample = driver.read(0.1)
                if sample is not None and all(np.linalg.norm(sample.forces[f]) > 1.0 for f in grasp.fingers):
                    break
            assert sample is not None
            truth = {c.finger: c for c in world.physics.contacts()}
        assert set(truth) == set(grasp.fingers)
        for finger in grasp.fingers:
            # the counts are the reaction (the force on the sensor), the published force the press
            np.testing.assert_allclose(sample.raw[finger], -truth[finger].force_sensor * SCALE, atol=0.1 * SCALE)
            np.testing.assert_allclose(sample.forces[finger], truth[finger].force_sensor, atol=0.1)
        model = ContactModel(dome_radius=scenario.dome_radius)
        object_in_tracker = scenario.palm_in_tracker @ scenario.object_in_palm(grasp)
        pose = np.concatenate([object_in_tracker[:3, 3], Rotation.from_matrix(object_in_tracker[:3, :3]).as_quat(
            scalar_first=True)])  # fmt: skip
        found, states = contacts(model, q, sample.forces, pose, scenario.palm_in_tracker)
        for finger in grasp.fingers:  # contact where the dome reading is trusted (75 deg from +z)
            f = truth[finger].force_sensor
            trusted = np.degrees(np.arccos(f[2] / np.linalg.norm(f))) <= 75.0
            assert states[finger] == ("contact" if trusted else "outside_valid_region")
        assert found
        for c in found:
            t = truth[c.finger]
            depth = float(np.linalg.norm(t.force)) / scenario.stiffness  # the dome's compression
            assert np.linalg.norm(c.position - t.position) < depth + 0.001
            np.testing.assert_allclose(c.force, t.force, atol=0.1)
    finally:
        world.close()


def test_a_flipped_sign_is_refused_in_the_metrics_naming_the_setting(router: str, daq: str, tmp_path: Path) -> None:
    """The same DAQ bytes with the tactile sign flipped (+1): every press points into its dome;
    the metrics refuse those fingers and say which setting to check."""
    tactile = ["-m", "services.tactile", "--connect", router, "--rig", RIG, "--port", daq, "--sign", "+1",
               "--state-file", str(tmp_path / "tare.json")]  # fmt: skip
    quality = ["-m", "services.quality", "--connect", router, "--rig", RIG, "--config", str(_quality_config(tmp_path))]
    with Proc(*tactile), Proc(*quality), client(router) as session:
        got: list[dict[str, Any]] = []
        with still_hand_and_object(session), Client(RIG, [router]) as c:
            c.subscribe(got.append)
            wait_for(lambda: any(m["fingers"].get("thumb") == "outside_valid_region" for m in got), timeout=60)
        latest = next(m for m in reversed(got) if m["fingers"].get("thumb") == "outside_valid_region")
    assert not latest["contacts"] and not latest["unit"]["force_closure"]
    assert "thumb" in latest["refused"] and "sign.thumb" in latest["refused"]["thumb"]
    assert set(latest["refused"]) == {f for f, s in latest["fingers"].items() if s == "outside_valid_region"}
