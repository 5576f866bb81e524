"""``graspq calibrate STEP``: first day on real hardware, one command per check (docs/hardware.md).

Steps: ``sign`` (press each dome straight on: is compression +z?), ``tare`` (no load: zero and
noise), ``mounts`` (touch the tracked probe from several sides with each fingertip: contact error
per finger, then the fitted mounts), ``tracker`` (boresight and the palm-to-tracker transform),
``all`` (the four in that order). Each step prints what it measured and writes the resulting
configuration to ``--out``; nothing is changed on the rig but the tare.

On a real rig a person holds the probe when asked; with ``--sim`` (a simulated rig from
``graspq world`` or ``graspq up --keep-running``) the probe is placed through ``sim/scene``.
Exit codes: 0 every check passed, 2 bad input, 3 a check failed (the output says the fix),
4 the rig did not answer.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from common.kinematics import SensorMount
from common.messages import FINGERS
from common.session import add_zenoh_args, zenoh_options
from common.settings import load_yaml, rig_name
from services.calibrate import fit
from services.calibrate.link import RigError, RigLink
from services.quality.core.contacts import ContactModel

ROOT = Path(__file__).resolve().parents[2]
EXIT_OK, EXIT_USAGE, EXIT_FAILED, EXIT_RIG = 0, 2, 3, 4
STEPS = ("sign", "tare", "mounts", "tracker", "all")
#: probe approach directions in the (assumed) sensor frame: straight on, then 40 deg off to each side
TILT = math.radians(40.0)
DIRECTIONS = [(0.0, 0.0, 1.0)] + [
    (math.sin(TILT) * c, math.sin(TILT) * s, math.cos(TILT)) for c, s in ((1, 0), (-1, 0), (0, 1), (0, -1))
]
SETTLE = 0.4  # s a press is held before it is measured (the DAQ's 15 Hz filter, the friction relaxing)
MEASURE = 0.25  # s of forces averaged per press
TARE_ATTEMPTS = 3  # tare queries before the rig counts as not answering
TARE_RESIDUAL = 0.05  # N: after a tare with no load, a finger reading more than this fails
BORESIGHT_TOL = 1.0  # deg
MOUNT_RMS_TOL = 0.001  # m: touches of one finger that disagree by more than this fail the fit
MANUAL_TIMEOUT = 60.0  # s a person has for each press
TOUCH = 0.1  # N: the simulated probe touches (five times the sensor noise)
SIM_ATTEMPTS = 5  # tries per simulated press
APPROACH = 0.008  # m: the simulated probe starts this far outside the dome the config expects ...
AIMED_APPROACH = 0.003  # ... or a fitted mount expects (the second round of presses)
REFINE_MM, REFINE_DEG = 0.5, 5.0  # a first fit this far from the aim is pressed again around it
PRESS_STEP = 0.0003  # m the simulated probe moves in per step once it touches (first step) ...
MIN_PRESS_STEP, MAX_PRESS_STEP = 0.00005, 0.0006  # m, the bounds of the later steps ...
PRESS_SETTLE = 0.2  # s ... and the time each step is given
STEADY = 0.003  # rad: joints that moved less than this in 0.25 s have settled
FRESH = 0.5  # s: joints older than this are not the hand's current posture
STEADY_TIMEOUT = 10.0  # s a press may take to come to rest
PRESS_TIMEOUT = 30.0  # s the simulated probe may take to reach a press
SERVO_LOST = 2.0  # s after a servo put the hand may still report the servo off (it is polled each 1 s)
#: m the probe may move during a press's window: placed by the world, or held by a person
PROBE_STILL = {True: 0.0001, False: 0.0005}
HELD = 0.15  # rad: a finger that moved more than this during a press was let go (servo off)


@dataclass
class Setup:
    link: RigLink
    contact: ContactModel
    quality: dict[str, Any]  # the quality config file as read, updated by the steps
    out: Path
    sim: bool
    probe_radius: float
    press: float
    fingers: list[str]
    report: dict[str, Any] = field(default_factory=dict)
    touches: list[fit.Touch] = field(default_factory=list)
    aim: dict[str, SensorMount] = field(default_factory=dict)  # simulated presses aim here, not the config
    servo_lost: int = 0  # times a press found the servo off (a hand fault): such a press is tried again
    failed_tries: int = 0  # presses cut by the hand (servo off, finger let go, never at rest)
    unsettled: int = 0  # presses skipped as the forces never agreed with the world's press (a lagging stream)

    @property
    def reach(self) -> float:
        return self.contact.dome_radius + self.probe_radius

    def mounts(self) -> dict[str, SensorMount]:
        return dict(self.contact.mounts)


# ---------------------------------------------------------------- pressing


def _hold_open(setup: Setup) -> None:
    setup.link.hand("open")
    setup.link.wait(1.5)


def press(setup: Setup, finger: str, direction: tuple[float, float, float], what: str) -> fit.Touch | None:
    """One steady press of ``finger``'s dome on the probe from ``direction`` (sensor frame, as the
    configured mount has it); None when no press came."""
    return _press_sim(setup, finger, direction, what) if setup.sim else _press_by_hand(setup, finger, what)


def _press_sim(setup: Setup, finger: str, direction: tuple[float, float, float], what: str) -> fit.Touch | None:
    """The probe walked onto the dome by ``sim/scene``. Tried again when the hand faulted meanwhile
    (the servo went off, the finger let go); a path that never touched the dome or on which the
    press did not hold (the probe slid off its edge) is the same on every try."""
    for attempt in range(1, SIM_ATTEMPTS + 1):
        q = _steady_hand(setup)
        if q is None:
            print(f"  {finger} {what}: try {attempt}: the hand did not come to rest with the servo on", flush=True)
            setup.failed_tries += 1
            continue
        faults, unsettled = setup.servo_lost, setup.unsettled
        touch, touched = _walk_probe(setup, finger, direction, q)
        moved = float(np.max(np.abs(setup.link.current_joints() - q)))
        if touch is not None and moved < HELD:
            return touch
        setup.link.place_probe(None)
        if setup.unsettled != unsettled and attempt < SIM_ATTEMPTS:
            # the tactile stream lagged the world's press on a busy host: the same path again
            print(f"  {finger} {what}: try {attempt}: the forces did not settle, trying again", flush=True)
            time.sleep(0.3)
            continue
        if setup.servo_lost == faults and moved < HELD:
            why = "the press did not hold" if touched else "the probe never touched the dome"
            print(f"  {finger} {what}: {why} on that path", flush=True)
            return None
        why = "the finger let go" if moved >= HELD else "the servo went off"
        print(f"  {finger} {what}: try {attempt}: {why}, trying again", flush=True)
        setup.failed_tries += 1
        time.sleep(0.3)
    return None


def _servo_on(setup: Setup) -> bool:
    """Servo on by fresh joints: after a hand fault the finger is limp until a servo put, and no
    joints come while the hand's bus reopens. Read from the joint stream, not hand/status: a
    status query can time out on a busy host. Hand status only where the joints do not say."""
    link = setup.link
    if link.servo is None:
        control = link.status("hand").get("control", {})
        return bool(control.get("servo", True)) if isinstance(control, dict) else True
    return link.servo and link.servo_reported is not False and link.joints_age() < FRESH


def _keep_servo(setup: Setup) -> bool:
    """True while the servo is on; else asks for it again (the open pose, as every press holds)
    and returns False. A simulated hand on a busy host faults every few seconds (a torque write
    to the world's pty times out while the world is starved) and the hand service then holds
    the servo off until a servo put; the press goes on once the finger is back."""
    link = setup.link
    if _servo_on(setup):
        return True
    setup.servo_lost += 1
    if link.servo and time.monotonic() - link.servo_put_at > SERVO_LOST:
        # the hand service has its servo on but the hand reports it off (the servo frame was lost
        # in a fault): a servo-on put alone changes nothing there, off and then on sends it again
        link.put_json(link.keys.of("hand", "servo"), "off")
        time.sleep(0.1)  # apart, or the hand service serves only the newer of the two puts
    if not link.servo or time.monotonic() - link.servo_put_at > SERVO_LOST:
        link.hand("open")
    return False


def _steady_hand(setup: Setup) -> np.ndarray | None:
    """Servo on, the open pose, and joints that have stopped moving (None after 10 s). The servo
    is asked for again whenever it is found off: a fault meanwhile latches it off."""
    setup.link.hand("open")
    deadline = time.monotonic() + 10.0
    last = setup.link.current_joints()
    while time.monotonic() < deadline:
        setup.link.wait(0.25)
        q = setup.link.current_joints()
        if _keep_servo(setup) and float(np.max(np.abs(q - last))) < STEADY and setup.link.joints_age() < FRESH:
            return q
        last = q
    return None


def _walk_probe(
    setup: Setup, finger: str, direction: tuple[float, float, float], q: np.ndarray
) -> tuple[fit.Touch | None, bool]:
    """Bring the ball in along ``direction`` towards the dome centre the config expects: quickly
    until it touches, then in small steps, each given time to settle (the finger's position loop
    yields to the press), until the press holds above ``press``. While the servo is off (a
    hand fault) the probe waits where it is: a limp finger only gives way. Returns the touch
    (None when no steady press came) and whether the probe touched the dome."""
    link, i = setup.link, FINGERS.index(finger)
    aimed = finger in setup.aim
    mounts = {**setup.mounts(), **setup.aim}
    sensor = setup.contact.hand.sensor_frames(q, mounts)[i]
    along = sensor[:3, :3] @ np.asarray(direction)
    distance = setup.reach + (AIMED_APPROACH if aimed else APPROACH)
    stop = setup.probe_radius + 0.0005  # never past the dome centre
    deadline = time.monotonic() + PRESS_TIMEOUT
    while distance > stop:  # approach, each step seen before the next
        link.place_probe(sensor[:3, 3] + distance * along)
        pressed = _touching(link, finger)
        if not _keep_servo(setup):  # a limp finger gives way: counted, and the press tried again
            if time.monotonic() > deadline:
                break
            continue  # the probe waits where it is
        if pressed > TOUCH:
            break
        distance -= 0.0004
    else:
        link.place_probe(None)
        return None, False
    if time.monotonic() > deadline:
        link.place_probe(None)
        return None, False
    deadline = time.monotonic() + PRESS_TIMEOUT
    last: tuple[float, float] | None = None  # (distance, force) of the step before
    while distance > stop and time.monotonic() < deadline:  # press
        held = _touching(link, finger, PRESS_SETTLE)
        if not _keep_servo(setup):
            continue
        if held > setup.press:
            return _measure(setup, finger, lambda: link.place_probe(None)), True
        step = _press_step(setup.press, held, distance, last)
        last = (distance, held)
        distance -= step
        link.place_probe(sensor[:3, 3] + distance * along)
    link.place_probe(None)
    return None, True


def _touching(link: RigLink, finger: str, settle: float = 0.03) -> float:
    """How hard ``finger`` presses the probe (N) after ``settle`` s: the world's own contact force
    where the world publishes it (the probe is placed there only), else the newest forces. The
    forces still give every measured press (``_measure``)."""
    true = link.true_press(finger, settle)
    if true is not None:
        return true
    f = link.force_after(finger, time.monotonic())
    return 0.0 if f is None else float(np.linalg.norm(f))


def _press_step(press: float, held: float, distance: float, last: tuple[float, float] | None) -> float:
    """How far the probe moves in next: the secant through the step before aims at 1.5 x the press
    (the finger's own give makes the effective stiffness unknown), within 0.05-0.6 mm per step."""
    step = PRESS_STEP
    if last is not None and held > last[1] and last[0] > distance:
        stiffness = (held - last[1]) / (last[0] - distance)  # N/m over the step before
        step = (1.5 * press - held) / stiffness
    return min(max(step, MIN_PRESS_STEP), MAX_PRESS_STEP)


def _press_by_hand(setup: Setup, finger: str, what: str) -> fit.Touch | None:
    link = setup.link
    print(f"  press the probe on the {finger} dome {what}, hold it still ...", flush=True)
    deadline = time.monotonic() + MANUAL_TIMEOUT
    while time.monotonic() < deadline:
        f = link.newest_force(finger)
        if f is not None and float(np.linalg.norm(f)) > setup.press:
            break
        time.sleep(0.05)
    else:
        return None

    def release() -> None:
        print("  release", flush=True)
        while (f := link.newest_force(finger)) is not None and float(np.linalg.norm(f)) > setup.press:
            time.sleep(0.05)

    return _measure(setup, finger, release)


def _measure(setup: Setup, finger: str, release: Any) -> fit.Touch | None:
    """The press once the hand holds still: mean force over ``MEASURE`` s with the joints and the
    probe pose of that window (a finger still yielding would pair a force with the wrong pose)."""
    link, i = setup.link, FINGERS.index(finger)
    deadline = time.monotonic() + STEADY_TIMEOUT
    found: tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]] | None = None
    why = "the hand did not hold still"
    while found is None and time.monotonic() < deadline:
        link.wait(SETTLE)
        if setup.sim and not _keep_servo(setup):
            why = "the servo was off"
            continue  # servo on again and the window once the finger is back: no put comes between
        before, probe = link.current_joints(), link.current_pose()[0]
        forces = link.mean_forces(MEASURE)
        after, probe_after = link.current_joints(), link.current_pose()[0]
        true = link.true_press(finger, 0.0)  # a lagging tactile stream still shows the press before
        moved = float(np.max(np.abs(after - before)))
        if moved >= STEADY or link.joints_age() >= FRESH:
            why = f"the hand did not hold still (joints moved {moved:.4f} rad, {link.joints_age():.2f} s old)"
        elif setup.sim and not _servo_on(setup):
            why = "the servo was off"
        elif finger not in forces:
            why = "no forces"
        elif true is not None and abs(float(np.linalg.norm(forces[finger])) - true) > 0.25 * max(true, setup.press):
            read = float(np.linalg.norm(forces[finger]))
            why = f"the forces did not settle to the press ({read:.2f} N read, {true:.2f} N pressed)"
        elif float(np.linalg.norm(probe_after - probe)) >= PROBE_STILL[setup.sim]:  # a lagging tracker too
            why = f"the probe moved {np.linalg.norm(probe_after - probe) * 1000:.2f} mm"
        else:
            found = ((before + after) / 2.0, (probe + probe_after) / 2.0, forces)
    release()
    time.sleep(0.15)
    if found is None:
        print(f"  {finger}: skipped, {why}", flush=True)
        if why.startswith("the forces did not settle"):
            setup.unsettled += 1
        return None
    q, position, forces = found
    if float(np.linalg.norm(forces[finger])) < setup.press / 2:
        return None
    others = [f for f, v in forces.items() if f != finger and float(np.linalg.norm(v)) > setup.press]
    if others:
        print(f"  {finger}: skipped, {', '.join(others)} pressed as well", flush=True)
        return None
    distal = setup.contact.hand.distal_frames(q)[i]
    return fit.Touch(finger, distal, position, forces[finger])


# ---------------------------------------------------------------- steps


def step_sign(setup: Setup) -> bool:
    """Press each dome straight on: the published force must point along the sensor's +z."""
    print("== sign: press each dome straight on", flush=True)
    _hold_open(setup)
    device = setup.link.status("tactile").get("device", {})
    signs = {str(k): float(v) for k, v in (device.get("sign") or {"default": -1.0}).items()}
    fixed: dict[str, float] = {}
    ok = True
    results = {}
    for finger in setup.fingers:
        touch = press(setup, finger, DIRECTIONS[0], "straight on its tip")
        current = signs.get(finger, signs.get("default", -1.0))
        if touch is None:
            print(f"FAIL {finger}: no press above {setup.press} N: is the sensor on channel {finger}?", flush=True)
            ok = False
            continue
        angle = fit.angle_from_z(touch.force)
        verdict = fit.sign_verdict(touch.force)
        results[finger] = {"force": touch.force.tolist(), "angle_deg": angle, "verdict": verdict, "sign": current}
        f = touch.force
        line = f"{finger}: a straight press reads [{f[0]:+.2f}, {f[1]:+.2f}, {f[2]:+.2f}] N, {angle:.0f} deg from +z"
        fixed[finger] = current
        if verdict == "sign":
            fixed[finger] = -current
            ok = False
            print(
                f"FAIL {line}: the tactile sign is wrong (a press reads as a pull). Fix: set sign.{finger}:"
                f" {-current:+.0f} in the tactile config (written to {setup.out / 'tactile.yaml'}), restart"
                " graspq tactile with it and run graspq calibrate sign again.",
                flush=True,
            )
        elif verdict == "axis":
            print(f"WARN {line}: over {fit.AXIS_OFF_DEG:.0f} deg: the mount's rotation (or the tactile axes)"
                  " is off; graspq calibrate mounts measures it", flush=True)  # fmt: skip
        else:
            print(f"ok   {line}", flush=True)
    setup.report["sign"] = results
    _write(setup.out / "tactile.yaml", {"tactile": {"sign": {k: int(v) for k, v in fixed.items()}}})
    return ok


def step_tare(setup: Setup) -> bool:
    """No load on any finger: tare, then measure what is left and the noise."""
    print("== tare: no load on any fingertip", flush=True)
    if setup.sim:
        setup.link.place_probe(None)
    else:
        print("  take every load off the fingertips (3 s) ...", flush=True)
        time.sleep(3.0)
    _hold_open(setup)
    for attempt in range(1, TARE_ATTEMPTS + 1):
        try:
            reply = setup.link.query("tactile", "zero")
            break
        except RigError as exc:  # "no recent samples": a busy host stalls the tactile stream
            if attempt == TARE_ATTEMPTS:
                raise
            print(f"  tare: try {attempt}: {exc}; trying again", flush=True)
            time.sleep(1.0)
    noise = setup.link.force_noise(0.5)
    means = setup.link.mean_forces(0.5)
    ok = True
    results = {}
    for finger in setup.fingers:
        mean, std = means.get(finger), noise.get(finger)
        if mean is None or std is None:
            print(f"FAIL {finger}: no forces after the tare", flush=True)
            ok = False
            continue
        size = float(np.linalg.norm(mean))
        results[finger] = {"residual": mean.tolist(), "noise": std.tolist()}
        line = f"{finger}: {size:.3f} N left after the tare, noise {np.max(std):.3f} N (std, worst axis)"
        if size > TARE_RESIDUAL:
            ok = False
            print(f"FAIL {line}: over {TARE_RESIDUAL} N: a load was on the sensor, or it drifts", flush=True)
        else:
            print(f"ok   {line}", flush=True)
    tare = setup.link.status("tactile").get("tare", {})
    results["offsets"] = tare.get("offsets")
    results["state_file"] = tare.get("state_file")
    setup.report["tare"] = {"reply": reply, **results}
    print(f"  offsets kept by the tactile service in {tare.get('state_file')}", flush=True)
    return ok


def step_mounts(setup: Setup) -> bool:
    """Touch the probe from five sides with each fingertip; contact error with the configured
    mounts, then the fitted mounts and their error."""
    print(f"== mounts: touch the probe (a {setup.probe_radius * 1000:.1f} mm ball) from 5 sides", flush=True)
    _hold_open(setup)
    mounts = setup.mounts()
    palm = setup.contact.palm_in_tracker
    ok = True
    results = {}
    fitted: dict[str, SensorMount] = {}
    names = ("straight on", "from +x", "from -x", "from +y", "from -y")
    for finger in setup.fingers:
        cut, lagged = setup.failed_tries, setup.unsettled
        touches = [t for d, n in zip(DIRECTIONS, names, strict=True) if (t := press(setup, finger, d, n))]
        if len(touches) < fit.MIN_TOUCHES:
            cut, lagged = setup.failed_tries - cut, setup.unsettled - lagged
            if cut:
                why = (
                    f"the hand cut {cut} tries (servo off, finger let go): a simulated hand on a busy host, "
                    "or the hand's bus (docs/hand.md); run it again"
                )
            elif lagged:
                why = f"the forces did not settle in {lagged} tries (a lagging tactile stream, a busy host); run again"
            else:
                why = "is the probe tracked and in reach?"
            print(f"FAIL {finger}: {len(touches)} press(es) of 5: {why}", flush=True)
            ok = False
            continue
        before = fit.contact_errors(touches, mounts[finger], palm, setup.contact.dome_radius, setup.probe_radius)
        result = fit.fit_mount_robust(touches, mounts[finger], palm, setup.reach, MOUNT_RMS_TOL)
        moved, turned = fit.mount_difference(mounts[finger], result.mount)
        if setup.sim and (moved * 1000 > REFINE_MM or turned > REFINE_DEG):
            # presses aimed by a wrong mount land on one side of the real dome, and a centre fitted
            # from them is poorly pinned: press again from the five sides of the fitted dome
            print(f"  {finger}: the dome is {moved * 1000:.1f} mm and {turned:.0f} deg from where the presses"
                  " aimed: pressing again around the fitted dome", flush=True)  # fmt: skip
            setup.aim[finger] = result.mount
            touches += [t for d, n in zip(DIRECTIONS, names, strict=True) if (t := press(setup, finger, d, n))]
            result = fit.fit_mount_robust(touches, result.mount, palm, setup.reach, MOUNT_RMS_TOL)
        for i in result.dropped:
            print(f"  {finger}: left out press {i + 1} of {len(touches)}: it disagrees with the others (the finger"
                  " or the probe still moved)", flush=True)  # fmt: skip
        touches = [t for i, t in enumerate(touches) if i not in result.dropped]
        setup.touches += touches
        after = fit.contact_errors(touches, result.mount, palm, setup.contact.dome_radius, setup.probe_radius)
        moved, turned = fit.mount_difference(mounts[finger], result.mount)
        fitted[finger] = result.mount
        x, y, z = (v * 1000 for v in result.mount.xyz)
        r, p, w = result.mount.rpy
        print(
            f"{'ok  ' if result.rms <= MOUNT_RMS_TOL else 'FAIL'} {finger}: contact error with the config"
            f" {np.mean(before) * 1000:.1f} mm (max {np.max(before) * 1000:.1f}); fitted dome centre"
            f" ({x:.1f}, {y:.1f}, {z:.1f}) mm, rpy ({r:.3f}, {p:.3f}, {w:.3f}) rad, {moved * 1000:.1f} mm and"
            f" {turned:.1f} deg from the config; error after {np.mean(after) * 1000:.2f} mm, fit rms"
            f" {result.rms * 1000:.2f} mm over {result.touches} presses",
            flush=True,
        )
        if result.rms > MOUNT_RMS_TOL:
            ok = False
            print(f"  the presses disagree by {result.rms * 1000:.1f} mm: hold the probe still, check --probe-radius"
                  " and palm_in_tracker (graspq calibrate tracker)", flush=True)  # fmt: skip
        results[finger] = {
            "before_mm": (before * 1000).tolist(),
            "after_mm": (after * 1000).tolist(),
            "xyz": list(result.mount.xyz),
            "rpy": list(result.mount.rpy),
            "rms_mm": result.rms * 1000,
        }
    setup.report["mounts"] = results
    if fitted:
        merged = {**mounts, **fitted}
        setup.contact.mounts = merged
        setup.contact._mounted = None  # the model caches its mount matrices
        contact = setup.quality.setdefault("contact", {})
        contact["dome_radius"] = setup.contact.dome_radius
        contact["mounts"] = {
            f: {"xyz": [round(v, 5) for v in m.xyz], "rpy": [round(v, 4) for v in m.rpy]} for f, m in merged.items()
        }
        _write(setup.out / "quality.yaml", setup.quality)
    return ok


def step_tracker(setup: Setup, boresight: bool) -> bool:
    """The probe receiver held in the transmitter's orientation reads no rotation (boresight), and
    the palm-to-tracker transform that maps the presses onto the probe positions."""
    print("== tracker: boresight and the palm-to-tracker transform", flush=True)
    link = setup.link
    palm = setup.contact.palm_in_tracker
    ok = True
    if setup.sim:
        aligned = Rotation.from_matrix(palm[:3, :3].T).as_quat(scalar_first=True)
        link.place_probe(np.array([0.0, 0.0, -0.08]), aligned)  # behind the palm, clear of the fingers
        time.sleep(0.3)
    else:
        print("  hold the probe receiver in its fixture, axes along the transmitter's (3 s) ...", flush=True)
        time.sleep(3.0)
    _, quat = link.current_pose()
    angle = float(np.degrees(Rotation.from_quat(quat, scalar_first=True).magnitude()))
    line = f"boresight: the probe receiver reads {angle:.2f} deg from the transmitter's axes"
    if angle > BORESIGHT_TOL and boresight:
        link.query("tracker", "boresight", parameters="station=1")
        print(f"fixed {line}: boresight done (tracker/boresight)", flush=True)
    elif angle > BORESIGHT_TOL:
        ok = False
        print(f"FAIL {line}: over {BORESIGHT_TOL} deg; hold it aligned and run with --boresight", flush=True)
    else:
        print(f"ok   {line}", flush=True)
    if setup.sim:
        link.place_probe(None)
    setup.report["boresight_deg"] = angle
    if not setup.touches:
        _hold_open(setup)
        for finger in setup.fingers:
            touch = press(setup, finger, DIRECTIONS[0], "straight on its tip")
            if touch is not None:
                setup.touches.append(touch)
    try:
        result = fit.fit_palm(setup.touches, setup.mounts(), setup.reach)
    except ValueError as exc:
        print(f"FAIL palm_in_tracker: {exc}", flush=True)
        return False
    moved = float(np.linalg.norm(result.palm_in_tracker[:3, 3] - palm[:3, 3]))
    turned = float(np.degrees(Rotation.from_matrix(palm[:3, :3].T @ result.palm_in_tracker[:3, :3]).magnitude()))
    position = [round(float(v), 5) for v in result.palm_in_tracker[:3, 3]]
    quat = Rotation.from_matrix(result.palm_in_tracker[:3, :3]).as_quat(scalar_first=True)
    orientation = [round(float(v), 6) for v in quat]
    good = result.rms <= MOUNT_RMS_TOL
    ok = ok and good
    print(
        f"{'ok  ' if good else 'FAIL'} palm_in_tracker: position {position} m, orientation {orientation};"
        f" {moved * 1000:.1f} mm and {turned:.2f} deg from the config; fit rms {result.rms * 1000:.2f} mm"
        f" over {result.touches} presses",
        flush=True,
    )
    setup.report["palm_in_tracker"] = {"position": position, "orientation": orientation, "rms_mm": result.rms * 1000}
    setup.quality.setdefault("contact", {})["palm_in_tracker"] = {"position": position, "orientation": orientation}
    _write(setup.out / "quality.yaml", setup.quality)
    return ok


# ---------------------------------------------------------------- plumbing


def _write(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    print(f"  wrote {path}", flush=True)


def _contact_model(data: dict[str, Any]) -> ContactModel:
    from services.quality.config import build_config

    return build_config(data, {}).contact


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="graspq calibrate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("step", choices=STEPS, help="which check to run")
    p.add_argument("--sim", action="store_true", help="a simulated rig: place the probe through sim/scene")
    p.add_argument("--rig", help="rig name (GRASPQ_RIG; default default)")
    p.add_argument("--quality-config", help="the quality config with the current contact section (config/quality.yaml)")
    p.add_argument("--out", help="folder for the written config (default calibration/<timestamp>)")
    p.add_argument("--probe-radius", type=float, default=0.002, help="probe ball radius, m (0.002)")
    p.add_argument("--press", type=float, default=0.3, help="N: a press starts above this force (0.3)")
    p.add_argument("--fingers", default=",".join(FINGERS), help="comma-separated fingers (all four)")
    p.add_argument("--boresight", action="store_true", help="boresight the probe receiver when it reads off")
    add_zenoh_args(p)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    try:
        rig = rig_name(args.rig)
        options = zenoh_options(args)
        fingers = [f.strip() for f in args.fingers.split(",") if f.strip()]
        if not fingers or any(f not in FINGERS for f in fingers):
            raise ValueError(f"--fingers: expected names from {', '.join(FINGERS)}, got {args.fingers!r}")
        if not 0 < args.probe_radius < 0.05:
            raise ValueError(f"--probe-radius: expected metres in (0, 0.05), got {args.probe_radius}")
        if not args.press > 0:
            raise ValueError(f"--press: expected newtons > 0, got {args.press}")
        path = Path(args.quality_config) if args.quality_config else ROOT / "config" / "quality.yaml"
        quality = load_yaml(path, "--quality-config")
        contact = _contact_model(quality)
    except ValueError as exc:
        print(f"graspq calibrate: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    out = Path(args.out) if args.out else Path("calibration") / time.strftime("%Y%m%d-%H%M%S")
    try:
        with RigLink(options, rig) as link:
            setup = Setup(link, contact, quality, out, args.sim, args.probe_radius, args.press, fingers)
            link.wait_streams()
            steps = STEPS[:-1] if args.step == "all" else (args.step,)
            ok = True
            for step in steps:
                if step == "sign":
                    passed = step_sign(setup)
                elif step == "tare":
                    passed = step_tare(setup)
                elif step == "mounts":
                    passed = step_mounts(setup)
                else:
                    passed = step_tracker(setup, args.boresight)
                ok = ok and passed
                if step == "sign" and not passed and args.step == "all":
                    print("stopping: fix the sign first, the other steps depend on it", flush=True)
                    break
            if args.sim:
                link.place_probe(None)
            out.mkdir(parents=True, exist_ok=True)
            setup.report["presses"] = [  # the raw presses: a fit can be run again offline
                {"finger": t.finger, "distal": t.distal.tolist(), "probe": t.probe.tolist(), "force": t.force.tolist()}
                for t in setup.touches
            ]
            (out / "calibration.json").write_text(json.dumps(setup.report, indent=1, default=float))
            print(f"{'all checks passed' if ok else 'some checks FAILED'}; measurements in {out / 'calibration.json'}")
            return EXIT_OK if ok else EXIT_FAILED
    except RigError as exc:
        print(f"graspq calibrate: {exc}", file=sys.stderr)
        return EXIT_RIG


if __name__ == "__main__":
    sys.exit(main())
