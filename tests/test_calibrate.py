"""``graspq calibrate``: the fits against the world's own contact physics, and the whole bring-up
as a user runs it, against a simulated rig whose sensors sit where the defaults do not put them
(the ARQ-CRISP adapter build), so a calibration that only echoed its starting point would fail."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from common.geometry import transform
from common.kinematics import LOWER, UPPER, HandModel, SensorMount, adapter_mounts, default_mounts
from common.messages import FINGERS
from common.shapes import Shape
from services.calibrate import fit
from services.calibrate.link import pressed_of
from services.world.physics import ContactWorld
from services.world.rig import NICE
from services.world.scenario import PROBE, PROBE_RADIUS, SceneObject
from services.world.scenario import load as load_scenario
from services.world.world import World
from tests.helpers import ROOT, Proc, free_port, service_status, start_router, wait_for

pytestmark = pytest.mark.core  # scores grasps: needs the compiled core (conftest)

RADIUS = 0.010
REACH = RADIUS + PROBE_RADIUS
PALM = transform((0.35, -0.10, 0.20), (0.1, -0.2, 0.7))
TRUE = adapter_mounts(RADIUS)


def _touches(finger: str, rng: np.random.Generator, n: int = 5) -> list[fit.Touch]:
    """Presses of ``finger`` on the probe, made by the world's contact physics at a few postures:
    the probe is put just inside the true dome from spread directions; the touch keeps only what
    a rig measures (joints, probe pose in the tracker, the force in the sensor frame)."""
    hand = HandModel.right()
    world = ContactWorld(hand, 3000.0, 150.0, RADIUS, mounts=TRUE)
    probe = SceneObject("probe", Shape("sphere", (PROBE_RADIUS,)), 0.1, np.zeros(3))
    i = FINGERS.index(finger)
    out = []
    for k in range(n):
        q = rng.uniform(LOWER, UPPER) * 0.5
        sensor = hand.sensor_frames(q, TRUE)[i]
        tilt, turn = np.radians(40.0) * (k > 0), k * np.pi / 2
        direction = [np.sin(tilt) * np.cos(turn), np.sin(tilt) * np.sin(turn), np.cos(tilt)]
        pose = np.eye(4)
        pose[:3, 3] = sensor[:3, 3] + (REACH - 0.0002) * (sensor[:3, :3] @ direction)
        world.place(probe, pose)
        world.step(q)
        (contact,) = world.contacts()
        force = contact.force_sensor + rng.normal(0.0, 0.002, 3)  # averaged sensor noise
        out.append(fit.Touch(finger, hand.distal_frames(q)[i], (PALM @ pose)[:3, 3], force))
    return out


def test_sign_verdicts() -> None:
    assert fit.sign_verdict([0.0, 0.1, 1.0]) == "ok"
    assert fit.sign_verdict([1.0, 0.0, 0.2]) == "axis"
    assert fit.sign_verdict([0.0, 0.1, -1.0]) == "sign"  # a press read with the wrong sign


@pytest.mark.parametrize("finger", FINGERS)
def test_mount_fit_recovers_the_true_mount_from_the_default(finger: str) -> None:
    touches = _touches(finger, np.random.default_rng(FINGERS.index(finger)))
    guess = default_mounts()[finger]
    before = fit.contact_errors(touches, guess, PALM, RADIUS, PROBE_RADIUS)
    result = fit.fit_mount(touches, guess, PALM, REACH)
    moved, turned = fit.mount_difference(result.mount, TRUE[finger])
    assert moved < 0.0005 and turned < 2.0, (moved, turned)
    after = fit.contact_errors(touches, result.mount, PALM, RADIUS, PROBE_RADIUS)
    assert np.max(after) < 0.0005 < 0.005 < np.mean(before)  # the defaults are far off: the test can fail
    assert result.rms < 0.0005


def test_a_press_that_disagrees_is_left_out_of_the_mount_fit() -> None:
    """One press paired with the wrong posture (the finger still moved) must not move the mount."""
    rng = np.random.default_rng(11)
    touches = _touches("index", rng, 5) + _touches("index", rng, 4)
    bad = touches[3]
    moved_joints = HandModel.right().distal_frames(np.full(16, 0.1))[0] @ np.linalg.inv(bad.distal) @ bad.distal
    touches[3] = fit.Touch("index", moved_joints, bad.probe, bad.force)
    plain = fit.fit_mount(touches, default_mounts()["index"], PALM, REACH)
    robust = fit.fit_mount_robust(touches, default_mounts()["index"], PALM, REACH, 0.001)
    assert plain.rms > 0.001  # the bad press spoils the plain fit: the test can fail
    assert robust.dropped == (3,) and robust.rms < 0.0005 and robust.touches == 8
    moved, turned = fit.mount_difference(robust.mount, TRUE["index"])
    assert moved < 0.0005 and turned < 2.0
    clean = fit.fit_mount_robust(touches[:3] + touches[4:], default_mounts()["index"], PALM, REACH, 0.001)
    assert clean.dropped == ()  # nothing is left out of presses that agree


def test_palm_fit_and_its_input_checks() -> None:
    rng = np.random.default_rng(7)
    touches = [t for f in FINGERS for t in _touches(f, rng, 2)]
    result = fit.fit_palm(touches, TRUE, REACH)
    assert np.linalg.norm(result.palm_in_tracker[:3, 3] - PALM[:3, 3]) < 0.0005
    assert Rotation.from_matrix(PALM[:3, :3].T @ result.palm_in_tracker[:3, :3]).magnitude() < np.radians(0.5)
    with pytest.raises(ValueError, match="at least 3"):
        fit.fit_palm(touches[:2], TRUE, REACH)
    with pytest.raises(ValueError, match="at least"):
        fit.fit_mount(touches[:2], default_mounts()["index"], PALM, REACH)


def test_adapter_mounts_follow_the_published_xacro_chain() -> None:
    """The example build's numbers come from the xacro's joints, composed here independently."""
    chain = transform((0, 0, 0.0157), (0, 0, 3.14)) @ transform((0.00265, 0, 0.0083), (0, -0.79, 0))
    tip = chain @ transform((0, 0, 0.016))
    mount = adapter_mounts(RADIUS)["index"]
    np.testing.assert_allclose(mount.xyz, tip[:3, 3] - RADIUS * tip[:3, 2], atol=1e-12)
    np.testing.assert_allclose(mount.matrix[:3, :3], tip[:3, :3], atol=1e-12)
    thumb = adapter_mounts(RADIUS)["thumb"]
    assert thumb.xyz == pytest.approx((0.0026, 0.0, 0.0438), abs=5e-5)
    assert isinstance(thumb, SensorMount)


def test_a_press_on_the_back_of_a_fingertip_is_no_press() -> None:
    """The world's DAQ reads nothing for a load on the back of a fingertip (outside the dome); its
    truth lists that contact as not sensed, and calibrate's link counts it as no press, so a
    simulated press that lands there fails at once rather than being waited for as a lag."""
    scenario = load_scenario(None)
    world = World(scenario)
    try:
        q = np.zeros(16)
        world.hand.set_positions(q)
        # the joints held where they are, the world's own contact step on each physics step
        world.hand.set_joint_blocker(lambda old, new: (world._contact_step(old, old), old)[1])
        sensor = world.physics.hand.sensor_frames(q, scenario.mounts)[FINGERS.index("index")]
        reach = scenario.dome_radius + PROBE_RADIUS - 0.0003
        seen = {}
        for side, z in (("front", 1.0), ("back", -1.0)):
            pose = np.eye(4)
            pose[:3, 3] = sensor[:3, 3] + reach * (sensor[:3, :3] @ np.array([0.0, 0.0, z]))
            world.place(PROBE, pose)
            wait_for(lambda: any(c["finger"] == "index" for c in world.truth()["contacts"]), timeout=5)
            seen[side] = next(c for c in world.truth()["contacts"] if c["finger"] == "index")
            assert np.linalg.norm(seen[side]["force"]) > 0.1, side  # the world presses either way
            loads = world.tactile.forces()["index"]
            assert (np.linalg.norm(loads) > 0.1) == (side == "front"), (side, loads)
            world.place(None, None)
        assert seen["front"]["sensed"] and not seen["back"]["sensed"]
        assert pressed_of({"contacts": [seen["front"]]})["index"] > 0.1
        assert pressed_of({"contacts": [seen["back"]]}) == {}
        assert pressed_of({"contacts": [{k: v for k, v in seen["back"].items() if k != "sensed"}]})  # older worlds
    finally:
        world.close()


# ---------------------------------------------------------------- end to end, as a user runs it


@pytest.fixture
def adapter_rig(tmp_path: Path) -> Iterator[tuple[str, Path, Path]]:
    """Router, world (adapter mounts, 10 mm domes), hand, tactile and tracker as processes."""
    scenario = yaml.safe_load((ROOT / "config/scenarios/paper.yaml").read_text())
    scenario["contact"]["dome_radius"] = RADIUS
    scenario["contact"]["mounts"] = {f: {"xyz": list(m.xyz), "rpy": list(m.rpy)} for f, m in TRUE.items()}
    scenario["noise"]["force"] = 0.01
    (tmp_path / "scenario.yaml").write_text(yaml.safe_dump(scenario))
    palm = load_scenario(tmp_path / "scenario.yaml").palm_in_tracker
    quat = Rotation.from_matrix(palm[:3, :3]).as_quat(scalar_first=True)
    quality = {"contact": {"dome_radius": RADIUS, "palm_in_tracker": {"position": palm[:3, 3].tolist(),
               "orientation": quat.tolist()}}}  # fmt: skip
    (tmp_path / "quality.yaml").write_text(yaml.safe_dump(quality))
    router, endpoint = start_router(free_port())
    common = ["--connect", endpoint, "--rig", "cal"]
    procs = [router]
    try:
        ready = tmp_path / "devices.json"
        # the world and the hand at the priority graspq up gives them (services/world/rig.py), as a
        # user's `graspq up --keep-running` rig runs: a starved world stops reading the hand's pty
        raised = ("nice", "-n", str(NICE["world"])) if os.geteuid() == 0 else ()
        procs.append(Proc("-m", "services.world", *common, "--scenario", str(tmp_path / "scenario.yaml"),
                          "--ready-file", str(ready), prefix=raised))  # fmt: skip
        wait_for(ready.exists, timeout=60)
        devices = json.loads(ready.read_text())
        # a busy host stalls the hand service's loop for seconds: its guardian would kill it
        procs.append(Proc("-m", "services.hand", *common, "--interface", "slcan", "--channel", devices["hand"],
                          "--watchdog-periods", "50", "--hang-timeout", "10", prefix=raised))  # fmt: skip
        procs.append(Proc("-m", "services.tactile", *common, "--port", devices["tactile"],
                          "--state-file", str(tmp_path / "tare.json")))  # fmt: skip
        procs.append(Proc("-m", "services.tracker", *common, "--port", devices["tracker"]))
        for service in ("hand", "tactile", "tracker"):  # up, as a user's rig is before calibrating
            service_status(endpoint, "cal", service, timeout=60)
        yield endpoint, tmp_path / "quality.yaml", tmp_path
    finally:
        for proc in reversed(procs):
            proc.stop()


#: the end-to-end run presses two fingers, one of each kinematic chain (a long finger and the
#: thumb): every finger's fit is checked above against the world's contact physics, and a press
#: takes the rig seconds (all four took four minutes of the suite)
PRESSED = ("index", "thumb")


@pytest.mark.timeout(900)
def test_calibrate_all_writes_the_simulators_true_mounts(adapter_rig: tuple[str, Path, Path]) -> None:
    """``calibrate all --sim --fingers index,thumb``: the pressed fingers get the simulator's true
    mounts and their signs; the others keep the mounts they had."""
    endpoint, quality, tmp = adapter_rig
    out = tmp / "out"
    run = subprocess.run(
        [sys.executable, "-m", "common.cli", "calibrate", "all", "--sim", "--rig", "cal", "--connect", endpoint,
         "--quality-config", str(quality), "--out", str(out), "--fingers", ",".join(PRESSED)],
        cwd=ROOT, capture_output=True, text=True, timeout=840,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr
    assert "palm_in_tracker" in run.stdout and "contact error" in run.stdout
    written = yaml.safe_load((out / "quality.yaml").read_text())["contact"]
    for finger in FINGERS:
        got = SensorMount(tuple(written["mounts"][finger]["xyz"]), tuple(written["mounts"][finger]["rpy"]))
        if finger in PRESSED:
            moved, turned = fit.mount_difference(got, TRUE[finger])
            assert moved < 0.001, (finger, moved)
            assert turned < 5.0, (finger, turned)
        else:
            moved, turned = fit.mount_difference(got, default_mounts()[finger])
            assert moved < 1e-5 and turned < 1e-2, (finger, moved, turned)  # as configured (rounded)
    assert yaml.safe_load((out / "tactile.yaml").read_text())["tactile"]["sign"] == {f: -1 for f in PRESSED}
