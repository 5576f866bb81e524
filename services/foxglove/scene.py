"""graspq's messages as Foxglove's: the frame tree (FrameTransforms) and the contacts with their
force arrows and friction pyramids (SceneUpdate). Pure functions: no server, no Zenoh.

Frames: ``tracker`` is the root; ``object`` is the tracked receiver's pose in it, ``palm`` the
configured palm-to-tracker transform; each finger's joint links ``<finger>/link_0..3``, its tip
``<finger>/tip`` and its sensor ``<finger>/sensor`` hang off the palm (forward kinematics).
Contacts are drawn in ``object``, where the quality service computes them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)
from scipy.spatial.transform import Rotation

from common.kinematics import HandModel, SensorMount, mount_matrices
from common.messages import FINGERS
from services.quality.core.wrenches import pyramid_forces, pyramid_frames

ROOT, OBJECT, PALM = "tracker", "object", "palm"
#: m of arrow per newton of contact force
ARROW_M_PER_N = 0.02
#: m: the length of a drawn friction pyramid edge, and a contact point's diameter
EDGE_M, POINT_M = 0.02, 0.004
CONTACT_COLOR = Color(r=0.9, g=0.2, b=0.1, a=1.0)
FORCE_COLOR = Color(r=0.1, g=0.4, b=0.9, a=1.0)
CONE_COLOR = Color(r=0.2, g=0.7, b=0.3, a=0.8)


def timestamp(stamp: float) -> Timestamp:
    sec = int(stamp)
    return Timestamp(sec, round((stamp - sec) * 1e9) % 1_000_000_000)


def _transform(stamp: Timestamp, parent: str, child: str, matrix: np.ndarray) -> FrameTransform:
    x, y, z, w = Rotation.from_matrix(matrix[:3, :3]).as_quat()
    t = matrix[:3, 3]
    return FrameTransform(
        timestamp=stamp,
        parent_frame_id=parent,
        child_frame_id=child,
        translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
        rotation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)),
    )


def pose_matrix(position: Sequence[float], orientation: Sequence[float]) -> np.ndarray:
    """4x4 from graspq's position [m] and quaternion [w, x, y, z]."""
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(np.asarray(orientation, dtype=np.float64), scalar_first=True).as_matrix()
    m[:3, 3] = position
    return m


def pose_transforms(stamp: float, position: Sequence[float], orientation: Sequence[float]) -> FrameTransforms:
    """tracker -> object, from a ``tracker/pose`` message."""
    return FrameTransforms(transforms=[_transform(timestamp(stamp), ROOT, OBJECT, pose_matrix(position, orientation))])


def hand_transforms(
    stamp: float,
    q: Sequence[float] | np.ndarray,
    hand: HandModel,
    mounts: Mapping[str, SensorMount],
    palm_in_tracker: np.ndarray,
) -> FrameTransforms:
    """tracker -> palm, and palm -> every link, tip and sensor frame at joint angles ``q``."""
    at = timestamp(stamp)
    links = hand.link_frames(np.asarray(q, dtype=np.float64))  # (4, 5, 4, 4)
    sensors = links[:, 3] @ mount_matrices(mounts)
    out = [_transform(at, ROOT, PALM, palm_in_tracker)]
    for i, finger in enumerate(FINGERS):
        out += [_transform(at, PALM, f"{finger}/link_{j}", links[i, j]) for j in range(4)]
        out.append(_transform(at, PALM, f"{finger}/tip", links[i, 4]))
        out.append(_transform(at, PALM, f"{finger}/sensor", sensors[i]))
    return FrameTransforms(transforms=out)


def _point(p: np.ndarray) -> Point3:
    return Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _vector(p: np.ndarray) -> Vector3:
    return Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _arrow(position: np.ndarray, force: np.ndarray) -> ArrowPrimitive | None:
    """An arrow from the contact along the force, ARROW_M_PER_N long per newton."""
    magnitude = float(np.linalg.norm(force))
    if magnitude == 0.0:
        return None
    length = magnitude * ARROW_M_PER_N
    # Foxglove draws an arrow along its pose's +x: rotate +x onto the force
    rotation, _ = Rotation.align_vectors([force / magnitude], [[1.0, 0.0, 0.0]])
    x, y, z, w = rotation.as_quat()
    pose = Pose(position=_vector(position), orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)))
    return ArrowPrimitive(
        pose=pose,
        shaft_length=0.8 * length,
        shaft_diameter=0.002,
        head_length=0.2 * length,
        head_diameter=0.004,
        color=FORCE_COLOR,
    )


def pyramid_edges(position: np.ndarray, axis: np.ndarray, mu: float, edges: int) -> np.ndarray:
    """(edges, 2, 3): segments from the contact along each friction pyramid edge (the pyramid
    about ``axis``, the force or the surface normal, as the quality core builds it), EDGE_M long."""
    frames = pyramid_frames(axis.reshape(1, 3))
    directions = pyramid_forces(frames, mu, edges)[0]  # unit edges (edges, 3)
    ends = position + EDGE_M * directions
    return np.stack([np.broadcast_to(position, ends.shape), ends], axis=1)


def contacts_scene(metrics: Mapping[str, Any]) -> SceneUpdate:
    """One entity per finger in ``object``: its contact point, force arrow and friction pyramid,
    from a ``quality/metrics`` message; fingers without a contact get an empty entity, so a
    finger that lets go disappears from the scene."""
    stamp = timestamp(float(metrics["stamp"]))
    params = metrics.get("params") or {}
    mu, edges = float(params.get("mu", 0.5)), int(params.get("edges", 6))
    found = {c["finger"]: c for c in metrics.get("contacts") or []}
    entities = []
    for finger in FINGERS:
        entity = SceneEntity(timestamp=stamp, frame_id=OBJECT, id=f"contact/{finger}")
        contact = found.get(finger)
        if contact is not None:
            position = np.asarray(contact["position"], dtype=np.float64)
            force = np.asarray(contact["force"], dtype=np.float64)
            size = Vector3(x=POINT_M, y=POINT_M, z=POINT_M)
            spheres = [SpherePrimitive(pose=Pose(position=_vector(position)), size=size, color=CONTACT_COLOR)]
            arrow = _arrow(position, force)
            # with the object's shape the cone is about the surface normal (metrics' "normal")
            axis = np.asarray(contact["normal"], dtype=np.float64) if contact.get("normal") is not None else force
            points = [_point(p) for p in pyramid_edges(position, axis, mu, edges).reshape(-1, 3)]
            cone = LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=0.001, points=points, color=CONE_COLOR)
            entity = SceneEntity(
                timestamp=stamp,
                frame_id=OBJECT,
                id=f"contact/{finger}",
                spheres=spheres,
                arrows=[arrow] if arrow is not None else [],
                lines=[cone],
            )
        entities.append(entity)
    return SceneUpdate(entities=entities)
