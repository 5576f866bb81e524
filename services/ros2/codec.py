"""graspq messages to and from ROS 2 CDR, written and read by rosbags' typestore (Jazzy definitions,
plus ``graspq_msgs/msg/GraspQuality`` from ros2/graspq_msgs/msg/). Type hashes (RIHS01, REP-2011)
come from the same typestore. No I/O here: bytes in, bytes out.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from common.messages import FINGERS, N_JOINTS, Joints, Metrics, Pose

MSG_DIR = Path(__file__).resolve().parents[2] / "ros2" / "graspq_msgs" / "msg"

JOINT_STATE = "sensor_msgs/msg/JointState"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
GRASP_QUALITY = "graspq_msgs/msg/GraspQuality"

#: the Allegro Hand URDF's joint names in graspq's order (index 0-3, middle 4-7, ring 8-11, thumb
#: 12-15; shared/hardware/allegro.md section 11, ROS4 ``allegro_hand_description_right.urdf``)
ALLEGRO_JOINTS = tuple(f"joint_{i}.0" for i in range(N_JOINTS))


def _typestore() -> Any:
    store = get_typestore(Stores.ROS2_JAZZY)
    for path in sorted(MSG_DIR.glob("*.msg")):
        store.register(get_types_from_msg(path.read_text(), f"graspq_msgs/msg/{path.stem}"))
    return store


TYPESTORE = _typestore()
_T = TYPESTORE.types
Time, Header = _T["builtin_interfaces/msg/Time"], _T["std_msgs/msg/Header"]
Vector3, Quaternion, Point = (
    _T["geometry_msgs/msg/Vector3"],
    _T["geometry_msgs/msg/Quaternion"],
    _T["geometry_msgs/msg/Point"],
)
_Wrench, _Pose, _Transform = (
    _T["geometry_msgs/msg/Wrench"],
    _T["geometry_msgs/msg/Pose"],
    _T["geometry_msgs/msg/Transform"],
)
_TransformStamped = _T["geometry_msgs/msg/TransformStamped"]
_EMPTY = np.zeros(0, dtype=np.float64)
_ZERO3 = Vector3(x=0.0, y=0.0, z=0.0)


def type_hash(typename: str) -> str:
    """``RIHS01_<sha256 of the type description>`` (REP-2011), as rmw_zenoh puts it in the key."""
    return str(TYPESTORE.hash_rihs01(typename))


def serialize(message: object, typename: str) -> bytes:
    """CDR with its 4-byte encapsulation header, little-endian (``00 01 00 00``), as rmw_zenoh sends.

    The typestore's generated serialiser called directly (what ``Typestore.serialize_cdr`` does,
    less its per-call look-ups: a third of the time of a WrenchStamped, sent 4000 times a second).
    """
    msgdef = TYPESTORE.get_msgdef(typename)
    buffer = bytearray(4 + msgdef.getsize_cdr(0, message, TYPESTORE))
    buffer[1] = 1  # encapsulation CDR_LE, options 0
    msgdef.serialize_cdr_le(memoryview(buffer)[4:], 0, message, TYPESTORE)
    return bytes(buffer)


def deserialize(payload: bytes, typename: str) -> Any:
    return TYPESTORE.deserialize_cdr(payload, typename)


# time -----------------------------------------------------------------------------------
def ros_time(stamp: float) -> Any:
    """graspq's float seconds as builtin_interfaces/Time (sec, nanosec)."""
    sec, nanosec = _sec_nanosec(stamp)
    return Time(sec=sec, nanosec=nanosec)


def _sec_nanosec(stamp: float) -> tuple[int, int]:
    sec = math.floor(stamp)
    nanosec = round((stamp - sec) * 1e9)
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return int(sec), int(nanosec)


def seconds(time: Any) -> float:
    return float(time.sec) + float(time.nanosec) * 1e-9


def header(stamp: float, frame_id: str = "") -> Any:
    return Header(stamp=ros_time(stamp), frame_id=frame_id)


# out: graspq -> ROS ---------------------------------------------------------------------
def joint_state(joints: Joints, names: Sequence[str] = ALLEGRO_JOINTS) -> bytes:
    """sensor_msgs/JointState: positions only (the hand reports no velocity or effort)."""
    msg = _T[JOINT_STATE](
        header=header(joints.stamp),
        name=list(names),
        position=np.asarray(joints.position, dtype=np.float64),
        velocity=_EMPTY,
        effort=_EMPTY,
    )
    return serialize(msg, JOINT_STATE)


def wrench_stamped(stamp: float, frame_id: str, force: Sequence[float]) -> bytes:
    """geometry_msgs/WrenchStamped of one 3-axis fingertip sensor; torque 0: the sensor measures none."""
    return _wrench_stamped(ros_time(stamp), frame_id, force)


def _wrench_stamped(time: Any, frame_id: str, force: Sequence[float]) -> bytes:
    wrench = _Wrench(force=Vector3(x=float(force[0]), y=float(force[1]), z=float(force[2])), torque=_ZERO3)
    stamped = _T[WRENCH_STAMPED](header=Header(stamp=time, frame_id=frame_id), wrench=wrench)
    return serialize(stamped, WRENCH_STAMPED)


STAMP, FORCE = struct.Struct("<iI"), struct.Struct("<3d")  # builtin_interfaces/Time; a Vector3


class WrenchTemplate:
    """``wrench_stamped`` for one frame_id at a fraction of its cost: the typestore serialises the
    message once, and each call copies those bytes and writes the stamp and the force where the
    typestore put them (found by serialising marker values, and checked by reading a patched copy
    back). 4,000 WrenchStamped a second are the bridge's hottest path (docs/ros2.md)."""

    _STAMP, _FORCE = (0x1234567, 0x2345678), (1.25, -2.5, 3.75)

    def __init__(self, frame_id: str) -> None:
        self.frame_id = frame_id
        marked = _wrench_stamped(Time(sec=self._STAMP[0], nanosec=self._STAMP[1]), frame_id, self._FORCE)
        self._bytes = marked
        self._stamp_at = _offset(marked, STAMP.pack(*self._STAMP))
        self._force_at = _offset(marked, FORCE.pack(*self._FORCE))
        probe = (12.5, (0.5, -0.25, 2.0))
        back = deserialize(self(*probe), WRENCH_STAMPED)
        force = back.wrench.force
        if (back.header.frame_id, seconds(back.header.stamp), (force.x, force.y, force.z)) != (frame_id, *probe):
            raise ValueError(f"WrenchStamped of {frame_id!r}: the typestore's layout was not understood")

    def __call__(self, stamp: float, force: Sequence[float]) -> bytes:
        out = bytearray(self._bytes)
        STAMP.pack_into(out, self._stamp_at, *_sec_nanosec(stamp))
        FORCE.pack_into(out, self._force_at, float(force[0]), float(force[1]), float(force[2]))
        return bytes(out)


def _offset(data: bytes, marker: bytes) -> int:
    """Where ``marker`` stands in ``data``, found exactly once."""
    at = data.find(marker)
    if at < 0 or data.find(marker, at + 1) >= 0:
        raise ValueError("WrenchStamped: a marker value was not found exactly once")
    return at


def _quaternion_wxyz(q: Sequence[float]) -> Any:
    """graspq's [w, x, y, z] in ROS's field order x, y, z, w."""
    return Quaternion(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0]))


def pose_stamped(pose: Pose, frame_id: str) -> bytes:
    p = pose.position
    ros_pose = _Pose(position=Point(x=p[0], y=p[1], z=p[2]), orientation=_quaternion_wxyz(pose.orientation))
    return serialize(_T[POSE_STAMPED](header=header(pose.stamp, frame_id), pose=ros_pose), POSE_STAMPED)


@dataclass(frozen=True)
class Frame:
    """One transform for /tf: ``child`` in ``parent`` at ``stamp``; rotation [w, x, y, z]."""

    stamp: float
    parent: str
    child: str
    translation: tuple[float, ...]
    rotation: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)


def frame_of(stamp: float, parent: str, child: str, matrix: np.ndarray) -> Frame:
    """A Frame from a 4x4 transform (child in parent)."""
    from scipy.spatial.transform import Rotation

    w, x, y, z = Rotation.from_matrix(matrix[:3, :3]).as_quat(scalar_first=True)
    t = [float(v) for v in matrix[:3, 3]]
    return Frame(stamp, parent, child, tuple(t), (float(w), float(x), float(y), float(z)))


def tf_message(frames: Sequence[Frame]) -> bytes:
    transforms = [
        _TransformStamped(
            header=header(f.stamp, f.parent),
            child_frame_id=f.child,
            transform=_Transform(
                translation=Vector3(x=f.translation[0], y=f.translation[1], z=f.translation[2]),
                rotation=_quaternion_wxyz(f.rotation),
            ),
        )
        for f in frames
    ]
    return serialize(_T[TF_MESSAGE](transforms=transforms), TF_MESSAGE)


def z_to(direction: Sequence[float]) -> tuple[float, float, float, float]:
    """The shortest rotation [w, x, y, z] taking +z to ``direction`` (identity for a zero vector),
    so a contact frame's +z is its force and RViz's axes show where the finger pushes."""
    d = np.asarray(direction, dtype=np.float64)
    norm = float(np.linalg.norm(d))
    if norm == 0.0 or not math.isfinite(norm):
        return (1.0, 0.0, 0.0, 0.0)
    x, y, z = d / norm
    if z < -1.0 + 1e-12:  # opposite of +z: any half turn about a horizontal axis
        return (0.0, 1.0, 0.0, 0.0)
    w = math.sqrt((1.0 + z) / 2.0)
    return (w, -y / (2.0 * w), x / (2.0 * w), 0.0)


def contact_frames(metrics: Metrics, parent: str, prefix: str) -> list[Frame]:
    """One frame per contact of a metrics set, in the object frame: origin at the contact point,
    +z along the force the finger applies."""
    out = []
    for contact in metrics.data.get("contacts") or []:
        position = tuple(float(v) for v in contact["position"])
        out.append(Frame(metrics.stamp, parent, f"{prefix}{contact['finger']}", position, z_to(contact["force"])))
    return out


def _case_value(case: Mapping[str, Any] | None, name: str) -> float:
    if not case or case.get(name) is None:
        return math.nan
    return float(case[name])


def grasp_quality(metrics: Metrics, frame_id: str) -> bytes:
    """graspq_msgs/GraspQuality: a metrics set under named fields; unmeasured values are NaN."""
    data = metrics.data
    unit, measured = data.get("unit") or {}, data.get("measured")
    fingers = data.get("fingers") or {}
    age = data.get("age") or {}
    params = data.get("params") or {}
    names = [f for f in FINGERS if f in fingers]

    def number(block: Mapping[str, Any], name: str) -> float:
        value = block.get(name)
        return math.nan if value is None else float(value)

    msg = _T[GRASP_QUALITY](
        header=header(metrics.stamp, frame_id),
        q_lrw=_case_value(unit, "q_lrw"),
        q_lrw_sum=_case_value(unit, "q_lrw_sum"),
        force_closure=bool(unit.get("force_closure", False)),
        measured_valid=measured is not None,
        measured_q_lrw=_case_value(measured, "q_lrw"),
        measured_q_lrw_sum=_case_value(measured, "q_lrw_sum"),
        measured_force_closure=bool(measured.get("force_closure", False)) if measured else False,
        finger_names=names,
        finger_states=[str(fingers[f]) for f in names],
        contacts=min(255, len(data.get("contacts") or [])),
        age_joints=number(age, "joints"),
        age_pose=number(age, "pose"),
        age_set=number(age, "set"),
        held=[str(s) for s in data.get("held") or []],
        compute_time=number(data, "compute_time"),
        mu=number(params, "mu"),
        edges=int(params.get("edges") or 0),
    )
    return serialize(msg, GRASP_QUALITY)


# in: ROS -> graspq ----------------------------------------------------------------------
def joints_from(payload: bytes, names: Sequence[str] = ALLEGRO_JOINTS) -> tuple[float, list[float]]:
    """(stamp, 16 positions in graspq's order) of a JointState; by joint name when the message
    names its joints, by position when it sends 16 unnamed ones. ValueError names what is missing."""
    msg = deserialize(payload, JOINT_STATE)
    positions = [float(v) for v in msg.position]
    if msg.name:
        index = {name: i for i, name in enumerate(msg.name)}
        missing = [n for n in names if n not in index]
        if missing or len(positions) != len(msg.name):
            raise ValueError(f"JointState: joints {missing[:3]} missing, or names and positions differ in length")
        positions = [positions[index[n]] for n in names]
    elif len(positions) != N_JOINTS:
        raise ValueError(f"JointState: {len(positions)} unnamed positions, expected {N_JOINTS}")
    return seconds(msg.header.stamp), positions


def wrench_from(payload: bytes) -> tuple[float, str, list[float]]:
    """(stamp, frame_id, [fx, fy, fz]) of a WrenchStamped."""
    msg = deserialize(payload, WRENCH_STAMPED)
    f = msg.wrench.force
    return seconds(msg.header.stamp), str(msg.header.frame_id), [float(f.x), float(f.y), float(f.z)]


def _wxyz(q: Any) -> list[float]:
    return [float(q.w), float(q.x), float(q.y), float(q.z)]


def pose_from(payload: bytes) -> tuple[float, str, list[float], list[float]]:
    """(stamp, frame_id, position, orientation [w, x, y, z]) of a PoseStamped."""
    msg = deserialize(payload, POSE_STAMPED)
    p = msg.pose.position
    return (
        seconds(msg.header.stamp),
        str(msg.header.frame_id),
        [float(p.x), float(p.y), float(p.z)],
        _wxyz(msg.pose.orientation),
    )


def transforms_from(payload: bytes) -> list[Frame]:
    """Every transform of a TFMessage as a Frame (rotation [w, x, y, z])."""
    msg = deserialize(payload, TF_MESSAGE)
    out = []
    for t in msg.transforms:
        v = t.transform.translation
        out.append(
            Frame(
                seconds(t.header.stamp),
                str(t.header.frame_id),
                str(t.child_frame_id),
                (float(v.x), float(v.y), float(v.z)),
                tuple(_wxyz(t.transform.rotation)),
            )
        )
    return out
