"""The numbers behind ``graspq calibrate``: sign check, contact error, mount and palm fits.

Free functions over arrays, no I/O. A *touch* is one steady press of a fingertip dome on the
probe: a small ball of radius ``probe_radius`` whose centre the tracker gives (a receiver fixed on
the probe, its origin at the ball's centre). At a steady press the force on the ball points from
the dome centre to the ball centre (the friction relaxes), so the ball centre lies at
``dome_centre + (dome_radius + probe_radius) * f / |f|`` with ``f`` the force the fingertip applies.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from common.kinematics import SensorMount

#: angle (deg) from the sensor's +z beyond which a straight press reads as a wrong sign ...
SIGN_WRONG_DEG = 135.0
#: ... and beyond which (but under SIGN_WRONG_DEG) it reads as a wrong axis or mount rotation
AXIS_OFF_DEG = 45.0
#: fewest touches per finger for a mount fit (six unknowns, three residuals each)
MIN_TOUCHES = 3


@dataclass(frozen=True)
class Touch:
    """One steady press: distal link frame in the palm (4, 4), probe centre in the tracker (3,),
    the mean force the fingertip applies (3,) in its sensor frame."""

    finger: str
    distal: np.ndarray
    probe: np.ndarray
    force: np.ndarray


def angle_from_z(force: Sequence[float] | np.ndarray) -> float:
    """Degrees between ``force`` and +z."""
    f = np.asarray(force, dtype=np.float64)
    size = float(np.linalg.norm(f))
    return math.degrees(math.acos(max(-1.0, min(1.0, f[2] / size)))) if size > 0 else float("nan")


def sign_verdict(force: Sequence[float] | np.ndarray) -> str:
    """``ok``, ``axis`` (a straight press reads more than 45 deg off +z) or ``sign`` (over 135)."""
    angle = angle_from_z(force)
    if angle > SIGN_WRONG_DEG:
        return "sign"
    return "axis" if angle > AXIS_OFF_DEG else "ok"


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def contact_errors(
    touches: Sequence[Touch],
    mount: SensorMount,
    palm_in_tracker: np.ndarray,
    dome_radius: float,
    probe_radius: float,
) -> np.ndarray:
    """Per touch, metres between the contact point graspq computes (dome centre + r f/|f|, the
    quality service's formula, with ``mount``) and the probe's surface point the measured force
    points at (probe centre - R f/|f|): (n,)."""
    out = []
    tracker_palm = np.linalg.inv(palm_in_tracker)
    for t in touches:
        sensor = t.distal @ mount.matrix
        direction = sensor[:3, :3] @ _unit(t.force)
        computed = sensor[:3, 3] + dome_radius * direction
        probe = tracker_palm[:3, :3] @ t.probe + tracker_palm[:3, 3]
        out.append(float(np.linalg.norm(computed - (probe - probe_radius * direction))))
    return np.array(out)


@dataclass(frozen=True)
class MountFit:
    mount: SensorMount
    rms: float  # m, residual of the probe centres
    touches: int
    residuals: tuple[float, ...] = ()  # m, per touch
    dropped: tuple[int, ...] = ()  # indices of the touches left out (fit_mount_robust)


def fit_mount(
    touches: Sequence[Touch],
    guess: SensorMount,
    palm_in_tracker: np.ndarray,
    reach: float,
) -> MountFit:
    """The mount (dome centre and axes in the distal link) from touches of one finger.

    The dome centre is the point ``reach`` (dome radius + probe radius) from every probe centre,
    by least squares from ``guess``: geometry only, so friction at the probe does not bias it.
    The axes then turn the measured force directions onto the directions from that centre to the
    probe centres (Wahba's problem; friction at the probe adds its angle here). Needs touches
    from at least three directions on the dome.
    """
    if len(touches) < MIN_TOUCHES:
        raise ValueError(f"{len(touches)} touch(es): a mount fit needs at least {MIN_TOUCHES}")
    tracker_palm = np.linalg.inv(palm_in_tracker)
    probes = []  # probe centres in each touch's distal frame
    for t in touches:
        palm = tracker_palm[:3, :3] @ t.probe + tracker_palm[:3, 3]
        inv = np.linalg.inv(t.distal)
        probes.append(inv[:3, :3] @ palm + inv[:3, 3])
    centres = np.array(probes)  # (n, 3)

    def residual(x: np.ndarray) -> np.ndarray:
        return np.asarray(np.linalg.norm(centres - x, axis=1) - reach)

    result = least_squares(residual, np.asarray(guess.xyz, dtype=np.float64))
    centre = result.x
    towards = _unit(centres - centre)  # (n, 3), distal frame
    rot, _ = Rotation.align_vectors(towards, _unit(np.array([t.force for t in touches])))
    rpy = rot.as_euler("xyz")  # extrinsic x-y-z: URDF rpy, R = Rz Ry Rx
    mount = SensorMount(
        (float(centre[0]), float(centre[1]), float(centre[2])), (float(rpy[0]), float(rpy[1]), float(rpy[2]))
    )
    predicted = centre + reach * _unit(np.array([t.force for t in touches])) @ rot.as_matrix().T
    residuals = np.linalg.norm(centres - predicted, axis=1)
    rms = float(np.sqrt(np.mean(residuals**2)))
    return MountFit(mount, rms, len(touches), tuple(float(r) for r in residuals))


def fit_mount_robust(
    touches: Sequence[Touch],
    guess: SensorMount,
    palm_in_tracker: np.ndarray,
    reach: float,
    tolerance: float,
    max_dropped: int = 2,
) -> MountFit:
    """:func:`fit_mount`, leaving out the worst touch while the rms is over ``tolerance`` (at most
    ``max_dropped``, and never below ``MIN_TOUCHES + 1``): one press taken while the finger still
    moved must not move a mount fitted from the others. ``dropped`` names what was left out."""
    kept = list(range(len(touches)))
    result = fit_mount(touches, guess, palm_in_tracker, reach)
    while result.rms > tolerance and len(touches) - len(kept) < max_dropped and len(kept) > MIN_TOUCHES + 1:
        worst = kept[int(np.argmax(result.residuals))]
        trial = [i for i in kept if i != worst]
        again = fit_mount([touches[i] for i in trial], guess, palm_in_tracker, reach)
        if again.rms >= result.rms:
            break
        kept, result = trial, again
    dropped = tuple(i for i in range(len(touches)) if i not in kept)
    return MountFit(result.mount, result.rms, result.touches, result.residuals, dropped)


def probe_in_palm(touch: Touch, mount: SensorMount, reach: float) -> np.ndarray:
    """Where the probe centre is in the palm frame by the hand's own account (FK, mount, force): (3,)."""
    sensor = touch.distal @ mount.matrix
    return sensor[:3, 3] + reach * (sensor[:3, :3] @ _unit(touch.force))


@dataclass(frozen=True)
class PalmFit:
    palm_in_tracker: np.ndarray  # (4, 4)
    rms: float  # m
    touches: int


def fit_palm(touches: Sequence[Touch], mounts: Mapping[str, SensorMount], reach: float) -> PalmFit:
    """The palm's pose in the tracker frame that best maps the probe centres the hand computes onto
    the ones the tracker reports (Kabsch; needs three touches not on one line)."""
    if len(touches) < 3:
        raise ValueError(f"{len(touches)} touch(es): the palm pose needs at least 3")
    palm = np.array([probe_in_palm(t, mounts[t.finger], reach) for t in touches])
    tracker = np.array([t.probe for t in touches])
    pc, tc = palm.mean(axis=0), tracker.mean(axis=0)
    if np.linalg.matrix_rank(palm - pc, tol=1e-4) < 2:
        raise ValueError("the touches lie on one line: touch with fingers apart, or from more postures")
    rot, _ = Rotation.align_vectors(tracker - tc, palm - pc)
    out = np.eye(4)
    out[:3, :3] = rot.as_matrix()
    out[:3, 3] = tc - out[:3, :3] @ pc
    moved = palm @ out[:3, :3].T + out[:3, 3]
    rms = float(np.sqrt(np.mean(np.sum((moved - tracker) ** 2, axis=1))))
    return PalmFit(out, rms, len(touches))


def mount_difference(a: SensorMount, b: SensorMount) -> tuple[float, float]:
    """(metres between the dome centres, degrees between the sensor axes)."""
    dist = float(np.linalg.norm(np.subtract(a.xyz, b.xyz)))
    rel = Rotation.from_matrix(a.matrix[:3, :3].T @ b.matrix[:3, :3])
    return dist, float(np.degrees(rel.magnitude()))
