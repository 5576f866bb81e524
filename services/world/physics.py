"""Fingertip-object contact: normal stiffness and friction within the cone.

Friction is a tangential spring to an anchor on the surface, limited to the cone (slip moves the
anchor) and relaxing towards zero while the finger rests (``creep`` per step): with the object held
by a fixture the static tangential force is otherwise undetermined, and a resting grasp then
settles to forces along the contact normals.

Runs inside the hand simulator's physics step (``AllegroSimulator.set_joint_blocker``), so the
contact torques act on the very next step and the joint dynamics stay stable.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from common.geometry import cross, invert
from common.kinematics import HandModel, SensorMount, mount_matrices
from common.messages import FINGERS
from services.world.scenario import SceneObject


@dataclass(frozen=True)
class FingerContact:
    """One finger's contact, object frame: true point on the surface, force on the object (N) and
    the surface's inward unit normal there."""

    finger: str
    position: np.ndarray
    force: np.ndarray
    force_sensor: np.ndarray  # the same force in the sensor frame, before noise
    normal: np.ndarray


class ContactWorld:
    """The object in the hand and the contact forces it exchanges with the fingertip domes."""

    def __init__(
        self,
        hand: HandModel,
        stiffness: float,
        tangential_stiffness: float,
        dome_radius: float,
        creep: float = 0.02,
        damping: float = 20.0,
        mounts: Mapping[str, SensorMount] | None = None,
    ) -> None:
        self.hand = hand
        self.k = stiffness
        self.kt = tangential_stiffness
        self.radius = dome_radius
        self.creep = creep
        self.damping = damping  # N s/m along the normal: the pad's losses, and what keeps the
        # hand's PD loop (closed over CAN, a few ms late) stable against a stiff contact
        self._mounts = mount_matrices(mounts)  # (4, 4, 4), the sensors' true mounts (default: the defaults)
        self._axes = np.array([[joint.axis for joint in finger.joints] for finger in hand.fingers])  # (4, 4, 3)
        self._lock = threading.Lock()
        self._object: SceneObject | None = None
        self._palm_obj = np.eye(4)
        self._obj_palm = np.eye(4)
        self._anchors: dict[str, np.ndarray] = {}
        self._contacts: list[FingerContact] = []

    def place(self, obj: SceneObject | None, object_in_palm: np.ndarray | None = None) -> None:
        """Put ``obj`` at ``object_in_palm`` (4x4, receiver frame in palm), or remove it (None)."""
        with self._lock:
            self._object = obj
            if object_in_palm is not None:
                self._palm_obj = np.asarray(object_in_palm, dtype=np.float64)
                self._obj_palm = invert(self._palm_obj)
            self._anchors.clear()
            self._contacts = []

    @property
    def object(self) -> SceneObject | None:
        return self._object

    @property
    def object_in_palm(self) -> np.ndarray:
        with self._lock:
            return self._palm_obj.copy()

    def contacts(self) -> list[FingerContact]:
        with self._lock:
            return list(self._contacts)

    def step(self, q: np.ndarray, qd: np.ndarray | None = None) -> np.ndarray:
        """Contact forces at joint angles ``q`` and rates ``qd`` (16,); returns joint torques (16,), Nm."""
        with self._lock:
            obj = self._object
            if obj is None:
                self._contacts = []
                return np.zeros(16)
            links = self.hand.link_frames(q)  # (4, 5, 4, 4), palm frame; one FK per step
            sensors = links[:, 3] @ self._mounts  # (4, 4, 4) sensor frames
            tau = np.zeros(16)
            found: list[FingerContact] = []
            rates = np.zeros(16) if qd is None else np.asarray(qd, dtype=np.float64)
            for i, finger in enumerate(FINGERS):
                centre_palm = sensors[i, :3, 3]
                centre = self._obj_palm[:3, :3] @ centre_palm + self._obj_palm[:3, 3]
                distance, normal = obj.shape.signed_distance(centre + obj.receiver)
                depth = self.radius - distance
                if depth <= 0:
                    self._anchors.pop(finger, None)
                    continue
                surface = centre - distance * normal  # nearest surface point (object frame)
                jac = self._jacobian(links[i], i, centre_palm)  # (6, 4) about the dome centre
                velocity = self._obj_palm[:3, :3] @ (jac[:3] @ rates[4 * i : 4 * i + 4])
                f_normal = self.k * depth - self.damping * float(normal @ velocity)
                if f_normal <= 0.0:  # touching while moving away: no force
                    continue
                anchor = self._anchors.setdefault(finger, surface.copy())
                anchor += self.creep * (surface - anchor)
                slip = surface - anchor
                slip -= normal * float(normal @ slip)
                tangential = self.kt * slip  # the finger drags the object along its motion
                limit = obj.mu * f_normal
                norm_t = float(np.linalg.norm(tangential))
                if norm_t > limit and norm_t > 0:
                    tangential *= limit / norm_t
                    self._anchors[finger] = surface - slip * (limit / norm_t)  # slide the anchor
                force = -f_normal * normal + tangential  # on the object, object frame
                rot_palm_obj = self._palm_obj[:3, :3]
                force_palm = rot_palm_obj @ force
                force_sensor = sensors[i, :3, :3].T @ force_palm
                found.append(FingerContact(finger, surface, force, force_sensor, -normal))
                point_palm = self._palm_obj[:3, :3] @ surface + self._palm_obj[:3, 3]
                reaction = -force_palm  # the object pushes back on the finger
                moment = cross(point_palm - centre_palm, reaction)
                tau[4 * i : 4 * i + 4] = jac[:3].T @ reaction + jac[3:].T @ moment
            self._contacts = found
            return tau

    def _jacobian(self, links: np.ndarray, finger: int, point: np.ndarray) -> np.ndarray:
        """Geometric Jacobian (6, 4) of ``point`` on one finger; links: (5, 4, 4) of that finger."""
        axes = np.einsum("jab,jb->ja", links[:4, :3, :3], self._axes[finger])  # (4, 3) palm frame
        linear = cross(axes, point - links[:4, :3, 3])
        return np.vstack([linear.T, axes.T])
