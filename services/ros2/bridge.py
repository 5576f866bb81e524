"""``graspq ros2``: graspq's streams as ROS 2 topics in rmw_zenoh's format (out), and ROS 2 topics as
graspq's inputs (in, ``--in MAP.yaml``). One ROS node with its liveliness tokens; docs/ros2.md.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh
import zenoh.ext
from rosbags.serde import SerdeError

from common.kinematics import HandModel, SensorMount
from common.messages import FINGERS, Forces, Joints, MessageError, Metrics, Pose
from common.service import Service, ServiceConfig
from services.ros2 import codec
from services.ros2.format import (
    PUBLISHER,
    SUBSCRIPTION,
    Attachment,
    FormatError,
    Qos,
    check_name,
    dds_type,
    entity_token,
    gid,
    join,
    node_token,
    ros_token,
    topic_key,
)

log = logging.getLogger("graspq.ros2")

#: bytes accepted from one ROS sample (a 16-joint JointState is about 0.4 KiB, a TFMessage of a
#: few frames under 1 KiB)
MAX_ROS_BYTES = 64 * 1024
#: what transient_local needs (zenoh's advanced publisher cache orders samples by timestamp)
TIMESTAMPING = "needs timestamping: give --zenoh-config FILE holding `timestamping: { enabled: true }`"
#: force stamps awaiting their other fingers (``forces.mode: together``) before the oldest goes
MAX_PENDING = 64


@dataclass(frozen=True)
class HandGeometry:
    """What places the sensors: the hand, its sensor mounts and the palm in the tracker frame (the
    quality config's ``contact`` section)."""

    hand: HandModel
    mounts: Mapping[str, SensorMount]
    palm_in_tracker: np.ndarray


@dataclass(frozen=True)
class Frames:
    """Frame ids the bridge writes; a lab sets them to its URDF's names."""

    sensors: Mapping[str, str] = field(default_factory=lambda: {f: f"{f}_sensor" for f in FINGERS})
    tracker: str = "fastrak"
    object: str = "object"
    contact_prefix: str = "contact_"
    palm: str = "palm"


@dataclass(frozen=True)
class InMap:
    """Which ROS topics feed which graspq key (``--in`` file; docs/ros2.md)."""

    joints: str | None = None
    joint_names: tuple[str, ...] = codec.ALLEGRO_JOINTS
    forces: Mapping[str, str] = field(default_factory=dict)  # finger -> WrenchStamped topic
    forces_mode: str = "together"
    pose: str | None = None  # PoseStamped topic
    pose_tf: tuple[str, str] | None = None  # (parent, child) taken from /tf
    station: int = 1

    def topics(self) -> list[str]:
        out = [t for t in (self.joints, self.pose) if t]
        out += list(self.forces.values())
        return out + (["/tf"] if self.pose_tf else [])


@dataclass
class Ros2Config(ServiceConfig):
    domain: int = 0
    namespace: str = ""  # default /graspq/<rig>
    node: str = "graspq_bridge"
    qos: Qos = field(default_factory=Qos)
    out: bool = True
    inbound: InMap | None = None
    joint_names: tuple[str, ...] = codec.ALLEGRO_JOINTS
    frames: Frames = field(default_factory=Frames)
    pose_tf: bool = True  # also send tracker -> object on /tf, so RViz places the contact frames
    #: the hand model, sensor mounts and palm-to-tracker transform for tracker -> palm -> sensor
    #: frames on /tf (None: not sent)
    geometry: HandGeometry | None = None
    sensor_tf_rate: float = 50.0  # Hz: most sensor-frame updates a second (joints come at ~333 Hz)

    def validate(self) -> Ros2Config:
        if not 0 <= self.domain <= 232:  # the DDS domain range ROS documents
            raise ValueError(f"--domain: {self.domain} must be 0-232")
        if not self.namespace:
            self.namespace = f"/graspq/{ros_token(self.rig)}"
        try:
            check_name(self.namespace, "--namespace")
            check_name(f"/{self.node}", "--node-name")
            for topic in self.inbound.topics() if self.inbound else []:
                check_name(topic, "--in topic")
        except FormatError as exc:
            raise ValueError(str(exc)) from None
        if len(self.joint_names) != len(codec.ALLEGRO_JOINTS):
            raise ValueError(f"joint_names: expected 16 names, got {len(self.joint_names)}")
        if not self.out and self.inbound is None:
            raise ValueError("--no-out without --in: the bridge would have nothing to do")
        if self.out and self.inbound is not None:
            loop = set(self.inbound.topics()) & set(out_topics(self.namespace)) - {"/tf"}
            if loop:
                raise ValueError(f"--in: {sorted(loop)[0]} is a topic this bridge publishes (use --no-out)")
        return self


def out_topics(namespace: str) -> dict[str, str]:
    """Topic -> type of everything the bridge publishes."""
    topics = {join(namespace, "hand", "joints"): codec.JOINT_STATE}
    topics.update({join(namespace, "tactile", f, "wrench"): codec.WRENCH_STAMPED for f in FINGERS})
    topics[join(namespace, "tracker", "pose")] = codec.POSE_STAMPED
    topics[join(namespace, "quality", "metrics")] = codec.GRASP_QUALITY
    topics["/tf"] = codec.TF_MESSAGE
    return topics


class RosPublisher:
    """One ROS publisher: a Zenoh publisher on the topic's key, its ``MP`` token and its GID."""

    def __init__(self, node: RosNode, topic: str, typename: str) -> None:
        self.topic, self.typename = topic, typename
        self.type_hash = codec.type_hash(typename)
        self.key = topic_key(node.domain, topic, typename, self.type_hash)
        self.token = node.entity(PUBLISHER, topic, typename, self.type_hash)
        self.gid = gid(self.token)
        self._seq = itertools.count(1)  # rmw_zenoh starts at 1
        # numbering and sending under one lock: callbacks on two Zenoh threads (pose and metrics
        # both feed /tf) could otherwise send sequence 2 before 1, which a ROS subscriber reads as loss
        self._send = threading.Lock()
        qos = node.qos
        reliable = qos.reliability == "reliable"
        options: dict[str, Any] = {
            "reliability": zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT,
            # rmw_zenoh_cpp/src/detail/rmw_publisher_data.cpp blocks only for reliable + keep_all and
            # drops otherwise; a sender-side choice, invisible on the wire. The bridge blocks for every
            # reliable profile, like graspq's own publishers: with DROP a busy 2-core host lost samples
            # in the round-trip test (docs/ros2.md)
            "congestion_control": zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP,
            # batched by Zenoh (only while its link is busy): a force sample's four WrenchStamped then
            # leave in one write; express cost the thumb's sample 0.1-0.7 ms more at p50 and 4-6 % of
            # a core in the bench's alternating runs (docs/ros2.md)
            "express": False,
        }
        session = node.service.session
        if qos.durability == "transient_local":  # late joiners get the last `depth` samples
            try:
                self._pub: Any = zenoh.ext.declare_advanced_publisher(
                    session,
                    self.key,
                    cache=zenoh.ext.CacheConfig(max_samples=max(1, qos.depth)),
                    publisher_detection=True,
                    **options,
                )
            except zenoh.ZError as exc:
                raise ValueError(f"--durability transient_local: {TIMESTAMPING} ({exc})") from exc
        else:
            self._pub = session.declare_publisher(self.key, **options)
        node.service.declare(self._pub)
        node.service.declare(session.liveliness().declare_token(self.token))

    def put(self, payload: bytes) -> None:
        with self._send:
            attachment = Attachment(next(self._seq), time.time_ns(), self.gid).encode()
            self._pub.put(payload, attachment=attachment)


class RosNode:
    """The bridge as one ROS node: its ``NN`` token, and entity ids counted from 1 like rmw_zenoh's
    context (the node takes id 0)."""

    NODE_ID = 0

    def __init__(self, service: Service, domain: int, namespace: str, name: str, qos: Qos) -> None:
        self.service, self.domain, self.namespace, self.name, self.qos = service, domain, namespace, name, qos
        self.zid = str(service.session.info.zid())
        self._ids = itertools.count(1)
        self.token = node_token(domain, self.zid, self.NODE_ID, namespace, name)
        service.declare(service.session.liveliness().declare_token(self.token))

    def entity(self, kind: str, topic: str, typename: str, type_hash: str) -> str:
        return entity_token(
            kind, self.domain, self.zid, self.NODE_ID, next(self._ids), self.namespace, self.name, topic,
            typename, type_hash, self.qos,
        )  # fmt: skip

    def publisher(self, topic: str, typename: str) -> RosPublisher:
        return RosPublisher(self, topic, typename)

    def subscribe(self, topic: str, typename: str, handler: Callable[[bytes, Attachment], None], *, name: str) -> None:
        """Samples of ``topic`` whatever their type hash (``*``: a Humble node sends
        ``TypeHashNotSupported``), with an ``MS`` token carrying this build's hash."""
        type_hash = codec.type_hash(typename)
        self.service.declare(
            self.service.session.liveliness().declare_token(self.entity(SUBSCRIPTION, topic, typename, type_hash))
        )
        key = f"{self.domain}/{topic.strip('/')}/{dds_type(typename)}/*"
        counters = self.service.counters

        def on_sample(sample: zenoh.Sample) -> None:
            raw = sample.attachment
            try:
                attachment = Attachment.decode(raw.to_bytes() if raw is not None else b"")
            except FormatError as exc:  # rmw_zenoh drops such a sample too
                counters.drop(f"bad_attachment_{name}", f"{topic}: {exc}", log)
                return
            counters.inc("received")
            try:
                handler(sample.payload.to_bytes(), attachment)
            except (ValueError, SerdeError) as exc:  # not CDR of that type, or not a graspq message
                counters.drop(f"bad_{name}", f"{topic}: {exc}"[:200], log)

        self.service.subscribe(key, on_sample, name=name, max_bytes=MAX_ROS_BYTES)


# out ------------------------------------------------------------------------------------
class Outbound:
    """graspq keys -> ROS topics."""

    def __init__(self, service: Service, node: RosNode, config: Ros2Config) -> None:
        self.service, self.config = service, config
        ns, frames = config.namespace, config.frames
        self.frames = frames
        self.joints = node.publisher(join(ns, "hand", "joints"), codec.JOINT_STATE)
        self.wrench = {f: node.publisher(join(ns, "tactile", f, "wrench"), codec.WRENCH_STAMPED) for f in FINGERS}
        self._wrench_of = {f: codec.WrenchTemplate(frames.sensors[f]) for f in FINGERS}
        self.pose = node.publisher(join(ns, "tracker", "pose"), codec.POSE_STAMPED)
        self.metrics = node.publisher(join(ns, "quality", "metrics"), codec.GRASP_QUALITY)
        self.tf = node.publisher("/tf", codec.TF_MESSAGE)
        self._last_sensor_tf = -1e9
        keys = service.keys
        service.subscribe(keys.joints, self._on_joints, name="joints", max_bytes=8 * 1024)
        service.subscribe(keys.forces, self._on_forces, name="forces", max_bytes=8 * 1024)
        service.subscribe(keys.pose, self._on_pose, name="pose", max_bytes=8 * 1024)
        service.subscribe(keys.metrics, self._on_metrics, name="metrics")

    def publishers(self) -> list[RosPublisher]:
        return [self.joints, *self.wrench.values(), self.pose, self.metrics, self.tf]

    def _decode(self, cls: Any, sample: zenoh.Sample, name: str) -> Any:
        try:
            return cls.decode(sample.payload.to_bytes())
        except MessageError as exc:
            self.service.counters.drop(f"bad_{name}", str(exc), log)
            return None

    def _on_joints(self, sample: zenoh.Sample) -> None:
        msg = self._decode(Joints, sample, "joints")
        if msg is not None:
            self.service.counters.inc("received")
            self.joints.put(codec.joint_state(msg, self.config.joint_names))
            self.service.counters.inc("published")
            self._sensor_frames(msg)

    def _sensor_frames(self, msg: Joints) -> None:
        """tracker -> palm -> each fingertip sensor on /tf, so that RViz draws each finger's
        WrenchStamped (frame ``<finger>_sensor``) where the sensor is; at most sensor_tf_rate."""
        geometry = self.config.geometry
        now = time.monotonic()
        if geometry is None or now - self._last_sensor_tf < 1.0 / self.config.sensor_tf_rate:
            return
        self._last_sensor_tf = now
        sensors = geometry.hand.sensor_frames(np.asarray(msg.position, dtype=np.float64), geometry.mounts)
        frames = [codec.frame_of(msg.stamp, self.frames.tracker, self.frames.palm, geometry.palm_in_tracker)]
        palm = self.frames.palm
        frames += [codec.frame_of(msg.stamp, palm, self.frames.sensors[f], sensors[i]) for i, f in enumerate(FINGERS)]
        self.tf.put(codec.tf_message(frames))

    def _on_forces(self, sample: zenoh.Sample) -> None:
        msg = self._decode(Forces, sample, "forces")
        if msg is None:
            return
        self.service.counters.inc("received")
        for finger, force in msg.fingers.items():
            self.wrench[finger].put(self._wrench_of[finger](msg.stamp, force))
        self.service.counters.inc("published", len(msg.fingers))

    def _on_pose(self, sample: zenoh.Sample) -> None:
        msg = self._decode(Pose, sample, "pose")
        if msg is None:
            return
        self.service.counters.inc("received")
        self.pose.put(codec.pose_stamped(msg, self.frames.tracker))
        if self.config.pose_tf:
            frame = codec.Frame(
                msg.stamp,
                self.frames.tracker,
                self.frames.object,
                tuple(msg.position),
                tuple(msg.orientation),
            )
            self.tf.put(codec.tf_message([frame]))
        self.service.counters.inc("published")

    def _on_metrics(self, sample: zenoh.Sample) -> None:
        msg = self._decode(Metrics, sample, "metrics")
        if msg is None:
            return
        self.service.counters.inc("received")
        self.metrics.put(codec.grasp_quality(msg, self.frames.object))
        frames = codec.contact_frames(msg, self.frames.object, self.frames.contact_prefix)
        if frames:
            self.tf.put(codec.tf_message(frames))
        self.service.counters.inc("published")


# in -------------------------------------------------------------------------------------
class ForceGroups:
    """Per-finger WrenchStamped samples -> one graspq Forces message.

    ``together``: a message when every mapped finger has a sample of the same stamp (what this
    bridge's out side and a driver that reads all sensors at once send); a stamp left incomplete
    when a newer one completes is dropped as ``incomplete_forces``. ``latest``: a message on every
    sample, with the newest force of each finger seen so far, stamped with that sample's stamp.
    """

    def __init__(self, fingers: list[str], mode: str, emit: Callable[[float, dict[str, list[float]]], None],
                 drop: Callable[[int], None]) -> None:  # fmt: skip
        self.fingers, self.mode, self.emit, self.drop = set(fingers), mode, emit, drop
        self._pending: dict[float, dict[str, list[float]]] = {}
        self._latest: dict[str, list[float]] = {}
        self._lock = threading.Lock()

    def add(self, finger: str, stamp: float, force: list[float]) -> None:
        with self._lock:
            if self.mode == "latest":
                self._latest[finger] = force
                ready: tuple[float, dict[str, list[float]]] | None = (stamp, dict(self._latest))
            else:
                group = self._pending.setdefault(stamp, {})
                group[finger] = force
                ready = None
                if set(group) == self.fingers:
                    older = [s for s in self._pending if s <= stamp]
                    for s in older:
                        del self._pending[s]
                    if len(older) > 1:
                        self.drop(len(older) - 1)
                    ready = (stamp, group)
                elif len(self._pending) > MAX_PENDING:
                    del self._pending[min(self._pending)]
                    self.drop(1)
        if ready is not None:
            self.emit(*ready)


class Inbound:
    """ROS topics -> graspq keys (joints, forces, pose), with this bridge as their publisher."""

    def __init__(self, service: Service, node: RosNode, inmap: InMap, own_tf: bytes | None) -> None:
        self.service, self.inmap, self.own_tf = service, inmap, own_tf
        self._seq = {name: itertools.count() for name in ("joints", "forces", "pose")}
        keys = service.keys
        if inmap.joints:
            self._joints_pub = service.publisher(keys.joints)
            node.subscribe(inmap.joints, codec.JOINT_STATE, self._on_joints, name="ros_joints")
        if inmap.forces:
            self._forces_pub = service.publisher(keys.forces)
            self.groups = ForceGroups(
                list(inmap.forces), inmap.forces_mode, self._emit_forces,
                lambda n: service.counters.drop("incomplete_forces", "a force stamp lacked a finger", log, n),
            )  # fmt: skip
            for finger, topic in inmap.forces.items():
                node.subscribe(topic, codec.WRENCH_STAMPED, self._wrench_handler(finger), name=f"ros_{finger}")
        if inmap.pose or inmap.pose_tf:
            self._pose_pub = service.publisher(keys.pose)
        if inmap.pose:
            node.subscribe(inmap.pose, codec.POSE_STAMPED, self._on_pose, name="ros_pose")
        if inmap.pose_tf:
            node.subscribe("/tf", codec.TF_MESSAGE, self._on_tf, name="ros_tf")

    def _on_joints(self, payload: bytes, attachment: Attachment) -> None:
        stamp, position = codec.joints_from(payload, self.inmap.joint_names)
        msg = Joints(stamp, next(self._seq["joints"]), position)
        self.service.publish(self._joints_pub, Joints.from_map(msg.to_map()))  # validated like any sample

    def _wrench_handler(self, finger: str) -> Callable[[bytes, Attachment], None]:
        def handle(payload: bytes, attachment: Attachment) -> None:
            stamp, _frame, force = codec.wrench_from(payload)
            if not all(map(math.isfinite, force)):
                raise ValueError(f"{finger}: force is not finite")
            self.groups.add(finger, stamp, force)

        return handle

    def _emit_forces(self, stamp: float, fingers: dict[str, list[float]]) -> None:
        ordered = {f: fingers[f] for f in FINGERS if f in fingers}
        self.service.publish(self._forces_pub, Forces(stamp, next(self._seq["forces"]), ordered))

    def _publish_pose(self, stamp: float, position: list[float], orientation: list[float]) -> None:
        msg = Pose(stamp, next(self._seq["pose"]), position, orientation, self.inmap.station)
        self.service.publish(self._pose_pub, Pose.from_map(msg.to_map()))  # refuses a non-unit quaternion

    def _on_pose(self, payload: bytes, attachment: Attachment) -> None:
        stamp, _frame, position, orientation = codec.pose_from(payload)
        self._publish_pose(stamp, position, orientation)

    def _on_tf(self, payload: bytes, attachment: Attachment) -> None:
        if attachment.gid == self.own_tf:  # this bridge's own /tf (out side): never feed it back
            return
        assert self.inmap.pose_tf is not None
        parent, child = self.inmap.pose_tf
        for frame in codec.transforms_from(payload):
            if frame.child == child and (not parent or frame.parent == parent):
                self._publish_pose(frame.stamp, list(frame.translation), list(frame.rotation))


def main(config: Ros2Config) -> int:
    """Run the bridge until stopped."""
    config.validate()
    with Service("ros2", config) as service:
        node = RosNode(service, config.domain, config.namespace, config.node, config.qos)
        outbound = Outbound(service, node, config) if config.out else None
        if config.inbound is not None:
            Inbound(service, node, config.inbound, outbound.tf.gid if outbound else None)
        topics = {p.topic: p.key for p in outbound.publishers()} if outbound else {}
        service.add_status(
            "ros2",
            lambda: {"domain": config.domain, "namespace": config.namespace, "node": config.node,
                     "zid": node.zid, "publishes": topics,
                     "subscribes": config.inbound.topics() if config.inbound else []},
        )  # fmt: skip
        service.set_state("running", f"ROS domain {config.domain}, node {join(config.namespace, config.node)}")
        while not service.wait(0.5):
            pass
    return 0
