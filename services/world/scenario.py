"""Scenario files (config/scenarios/*.yaml): objects, grasps, contact model, noise and timing."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from common.errors import ConfigError
from common.geometry import transform_of
from common.kinematics import HandModel, SensorMount, default_mounts, mounts_from_config
from common.messages import FINGERS
from common.settings import load_yaml
from common.shapes import Shape, ShapeError

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_SCENARIO = ROOT / "config" / "scenarios" / "paper.yaml"
HAND_POSES = ROOT / "config" / "hand.yaml"


#: the calibration probe every scenario has: a smooth ball (little friction, so a press on it is
#: close to the line of centres) on a tracker receiver whose origin is the ball's centre
PROBE = "probe"
PROBE_RADIUS = 0.002  # m
PROBE_MU = 0.1


class ScenarioError(ConfigError):
    """A scenario file that cannot be used; the text names the field."""


@dataclass(frozen=True)
class SceneObject:
    """A rigid object: its shape and the Fastrak receiver fixed on it (the object frame)."""

    name: str
    shape: Shape
    mu: float
    receiver: np.ndarray  # (3,) receiver position in the shape's frame (axes shared)


@dataclass(frozen=True)
class Grasp:
    name: str
    object: str
    target: np.ndarray  # (16,) rad
    fingers: tuple[str, ...]
    offset: np.ndarray  # (3,) m, palm frame
    rotation: np.ndarray  # (3,) rad, rpy of the object in the palm frame


@dataclass
class Scenario:
    name: str
    objects: dict[str, SceneObject]
    grasps: list[Grasp]
    palm_in_tracker: np.ndarray
    hand: str = "right"
    edges: int = 6
    rho: float = 1.0
    stiffness: float = 3000.0  # N/m, normal
    tangential_stiffness: float = 150.0  # N/m
    damping: float = 20.0  # N s/m, normal
    dome_radius: float = 0.012
    # the simulated sensors' true mounts (distal link -> dome centre and axes), ``contact.mounts``
    mounts: dict[str, SensorMount] = field(default_factory=default_mounts)
    force_noise: float = 0.02  # N, std per axis
    position_noise: float = 0.0  # m, std of the tracker position
    settle: float = 1.5
    hold: float = 1.0
    open_time: float = 0.8
    open_pose: str = "open"
    extra: dict[str, Any] = field(default_factory=dict)

    def model(self) -> HandModel:
        return HandModel.right() if self.hand == "right" else HandModel.left()

    def object_in_palm(self, grasp: Grasp) -> np.ndarray:
        """4x4 pose of the object (receiver) frame in the palm frame for ``grasp``.

        The shape is centred between the thumb's dome and the other fingers' domes at the target
        posture (plus ``offset``), so closing towards the target presses on it.
        """
        obj = self.objects[grasp.object]
        centres = self.model().sensor_frames(grasp.target, self.mounts)[:, :3, 3]
        chosen = [FINGERS.index(f) for f in grasp.fingers]
        thumb = [i for i in chosen if FINGERS[i] == "thumb"]
        others = [i for i in chosen if FINGERS[i] != "thumb"]
        if thumb and others:
            centre = (centres[others].mean(axis=0) + centres[thumb].mean(axis=0)) / 2.0
        else:
            centre = centres[chosen].mean(axis=0)
        palm_shape = np.eye(4)
        palm_shape[:3, :3] = Rotation.from_euler("xyz", grasp.rotation).as_matrix()
        palm_shape[:3, 3] = centre + grasp.offset
        shape_receiver = np.eye(4)
        shape_receiver[:3, 3] = obj.receiver
        return palm_shape @ shape_receiver


def _num(data: dict[str, Any], key: str, default: float, where: str, low: float = 0.0) -> float:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < low:
        raise ScenarioError(f"{where}{key}: expected a number >= {low}, got {value!r}")
    return float(value)


def _vec(value: Any, n: int, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ScenarioError(f"{where}: expected {n} numbers") from None
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ScenarioError(f"{where}: expected {n} finite numbers")
    return arr


def _poses() -> dict[str, list[float]]:
    return dict(load_yaml(HAND_POSES, "hand poses").get("poses", {}))


def load(path: str | Path | None = None) -> Scenario:
    """Read and check a scenario file (default config/scenarios/paper.yaml)."""
    file = Path(path) if path else DEFAULT_SCENARIO
    try:
        data = load_yaml(file, "--scenario")
    except ConfigError as exc:
        raise ScenarioError(str(exc)) from None
    return parse(data, name=file.stem)


def parse(data: dict[str, Any], name: str = "scenario") -> Scenario:
    objects: dict[str, SceneObject] = {}
    raw_objects = data.get("objects")
    if not isinstance(raw_objects, dict) or not raw_objects:
        raise ScenarioError("objects: expected a mapping of object name to {shape, size, mu}")
    for obj_name, spec in raw_objects.items():
        where = f"objects.{obj_name}."
        if not isinstance(spec, dict):
            raise ScenarioError(f"objects.{obj_name}: expected {{shape, size, mu}}")
        size = spec.get("size")
        size_list = [size] if isinstance(size, int | float) else size
        try:
            shape = Shape(str(spec.get("shape")), tuple(float(s) for s in size_list or ()))
        except ShapeError as exc:  # the scenario names the kind ``shape``
            raise ScenarioError(f"{where}{'shape' if exc.field == 'kind' else exc.field}: {exc.problem}") from None
        except (TypeError, ValueError) as exc:
            raise ScenarioError(f"{where}size: expected numbers ({exc})") from None
        objects[obj_name] = SceneObject(
            obj_name,
            shape,
            _num(spec, "mu", 0.5, where),
            _vec(spec.get("receiver", [0.0, 0.0, 0.0]), 3, f"{where}receiver"),
        )
    # the calibration probe of `graspq calibrate` (docs/hardware.md), unless the scenario has its own
    objects.setdefault(PROBE, SceneObject(PROBE, Shape("sphere", (PROBE_RADIUS,)), PROBE_MU, np.zeros(3)))
    poses = _poses()
    grasps = []
    raw_grasps = data.get("grasps")
    if not isinstance(raw_grasps, list) or not raw_grasps:
        raise ScenarioError("grasps: expected a list of {name, object, target}")
    for i, spec in enumerate(raw_grasps):
        where = f"grasps[{i}]."
        if not isinstance(spec, dict):
            raise ScenarioError(f"grasps[{i}]: expected {{name, object, target}}")
        obj = spec.get("object")
        if obj not in objects:
            raise ScenarioError(f"{where}object: {obj!r} is not one of the objects {sorted(objects)}")
        target = spec.get("target")
        if isinstance(target, str):
            if target not in poses:
                raise ScenarioError(f"{where}target: no pose {target!r} in config/hand.yaml")
            target = poses[target]
        q = np.deg2rad(_vec(target, 16, f"{where}target (degrees)"))
        fingers = tuple(spec.get("fingers", ("index", "middle", "thumb")))
        if not fingers or any(f not in FINGERS for f in fingers):
            raise ScenarioError(f"{where}fingers: expected names from {FINGERS}")
        grasps.append(
            Grasp(
                str(spec.get("name", f"G{i + 1}")),
                obj,
                q,
                fingers,
                _vec(spec.get("offset", [0.0, 0.0, 0.0]), 3, f"{where}offset"),
                np.deg2rad(_vec(spec.get("rotation", [0.0, 0.0, 0.0]), 3, f"{where}rotation")),
            )
        )
    contact = data.get("contact", {}) or {}
    noise = data.get("noise", {}) or {}
    timing = data.get("timing", {}) or {}
    hand = data.get("hand", "right")
    if hand not in ("right", "left"):
        raise ScenarioError(f"hand: expected right or left, got {hand!r}")
    edges = data.get("edges", 6)
    if isinstance(edges, bool) or not isinstance(edges, int) or edges < 3:
        raise ScenarioError(f"edges: expected an integer >= 3, got {edges!r}")
    try:
        palm = transform_of(data.get("palm_in_tracker", {}), "palm_in_tracker")
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    try:
        mounts = mounts_from_config(contact.get("mounts", {}) or {})
    except AttributeError:
        raise ScenarioError("contact.mounts: expected a mapping of finger to {xyz, rpy}") from None
    except ValueError as exc:
        raise ScenarioError(f"contact.{exc}") from None
    return Scenario(
        name=str(data.get("name", name)),
        objects=objects,
        grasps=grasps,
        palm_in_tracker=palm,
        hand=hand,
        edges=edges,
        rho=_num(data, "rho", 1.0, "", 1e-9),
        stiffness=_num(contact, "stiffness", 3000.0, "contact.", 1.0),
        tangential_stiffness=_num(contact, "tangential_stiffness", 150.0, "contact."),
        damping=_num(contact, "damping", 20.0, "contact."),
        dome_radius=_num(contact, "dome_radius", 0.012, "contact.", 1e-4),
        mounts=mounts,
        force_noise=_num(noise, "force", 0.02, "noise."),
        position_noise=_num(noise, "position", 0.0, "noise."),
        settle=_num(timing, "settle", 1.5, "timing."),
        hold=_num(timing, "hold", 1.0, "timing.", 0.05),
        open_time=_num(timing, "open", 0.8, "timing."),
        open_pose=str(data.get("open_pose", "open")),
    )
