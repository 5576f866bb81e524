"""rmw_zenoh's wire format, byte for byte: keys, type hashes, liveliness tokens, GIDs, the attachment
and CDR payloads read back by an independent decoder (mcap_ros2's, not rosbags'). No router needed.

Expected strings are rmw_zenoh's own examples (ros2/rmw_zenoh docs/design.md) or follow from its
code as cited in docs/ros2.md.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import xxhash
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory

from common.messages import Joints, Metrics, Pose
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
    mangle,
    node_token,
    ros_token,
    topic_key,
)

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"  # design.md
JOINT_STATE_HASH = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"  # issue 21

# RIHS01 of the standard types the bridge sends, as rosidl generates them for Jazzy (the same values
# appear in several independent ROS 2 client libraries' tables; docs/ros2.md)
STANDARD_HASHES = {
    "std_msgs/msg/String": STRING_HASH,
    "sensor_msgs/msg/JointState": JOINT_STATE_HASH,
    "geometry_msgs/msg/WrenchStamped": "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77",
    "geometry_msgs/msg/PoseStamped": "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "std_msgs/msg/Header": "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01",
    "geometry_msgs/msg/Pose": "RIHS01_d501954e9476cea2996984e812054b68026ae0bfae789d9a10b23daf35cc90fa",
    "geometry_msgs/msg/TransformStamped": "RIHS01_0a241f87d04668d94099cbb5ba11691d5ad32c2f29682e4eb5653424bd275206",
    "geometry_msgs/msg/Vector3": "RIHS01_cc12fe83e4c02719f1ce8070bfd14aecd40f75a96696a67a2a1f37f7dbb0765d",
}


# keys and names ------------------------------------------------------------------------
def test_topic_keys_are_rmw_zenohs_examples() -> None:
    assert (
        topic_key(0, "/chatter", "std_msgs/msg/String", STRING_HASH)
        == "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    )
    assert (
        topic_key(0, "/robot1/chatter", "std_msgs/msg/String", STRING_HASH)
        == "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    )
    assert dds_type("sensor_msgs/msg/JointState") == "sensor_msgs::msg::dds_::JointState_"
    assert dds_type("graspq_msgs/msg/GraspQuality") == "graspq_msgs::msg::dds_::GraspQuality_"
    with pytest.raises(FormatError):
        dds_type("JointState")


@pytest.mark.parametrize("typename", sorted(STANDARD_HASHES))
def test_type_hashes(typename: str) -> None:
    assert codec.type_hash(typename) == STANDARD_HASHES[typename]


def test_graspq_msgs_hash_is_the_documented_one() -> None:
    """The hash docs/ros2.md gives a ROS user is the one of the .msg the bridge ships."""
    value = codec.type_hash(codec.GRASP_QUALITY)
    assert value.startswith("RIHS01_") and len(value) == 7 + 64
    assert value not in STANDARD_HASHES.values()
    docs = (Path(__file__).resolve().parents[1] / "docs" / "ros2.md").read_text()
    assert f"`{value}`" in docs


def test_rig_names_become_ros_tokens() -> None:
    assert ros_token("sim") == "sim"
    assert ros_token("lab-2") == "lab_2"
    assert ros_token("a--b__c-") == "a_b_c"
    assert ros_token("7") == "r7"
    for rig in ("sim", "lab-2", "a--b__c-", "7", "x_-y"):
        check_name(f"/graspq/{ros_token(rig)}/hand/joints", "topic")
    with pytest.raises(FormatError):
        ros_token("---")
    for bad in ("graspq", "/graspq/", "/a//b", "/a__b", "/a_", "/1a", "/a-b"):
        with pytest.raises(FormatError):
            check_name(bad, "topic")
    assert mangle("/graspq/sim/hand/joints") == "%graspq%sim%hand%joints"


# liveliness tokens and QoS -------------------------------------------------------------
def test_tokens_are_rmw_zenohs_examples() -> None:
    zid = "aac3178e146ba6f1fc6e6a4085e77f21"
    assert node_token(2, zid, 0, "/", "listener") == f"@ros2_lv/2/{zid}/0/0/NN/%/%/listener"
    sub = entity_token(SUBSCRIPTION, 2, zid, 0, 10, "/", "listener", "/chatter", "std_msgs/msg/String",
                       STRING_HASH, Qos(depth=10))  # fmt: skip
    assert (
        sub == f"@ros2_lv/2/{zid}/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/{STRING_HASH}/::,10:,:,:,,"
    )
    talker = "8b20917502ee955ac4476e0266340d5c"
    pub = entity_token(PUBLISHER, 2, talker, 0, 10, "/", "talker", "/chatter", "std_msgs/msg/String",
                       STRING_HASH, Qos(depth=7))  # fmt: skip
    assert (
        pub == f"@ros2_lv/2/{talker}/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,"
    )


def test_qos_written_only_where_it_differs_from_rmw_zenohs_default() -> None:
    assert Qos(depth=42).keyexpr() == "::,:,:,:,,"  # rmw_zenoh's defaults: nothing written
    assert Qos(depth=0).keyexpr() == "::,:,:,:,,"  # depth 0 is taken as 42
    assert Qos(reliability="best_effort", depth=5).keyexpr() == "2::,5:,:,:,,"
    assert Qos(durability="transient_local", depth=1).keyexpr() == ":1:,1:,:,:,,"  # a /tf_static latch
    assert Qos(history="keep_all").keyexpr() == "::2,10:,:,:,,"
    for bad in ({"reliability": "sometimes"}, {"durability": "forever"}, {"history": "x"}, {"depth": -1}):
        with pytest.raises(FormatError):
            Qos(**bad)


def test_token_names_the_bridges_namespace_and_topic() -> None:
    token = entity_token(PUBLISHER, 0, "ab" * 16, 0, 1, "/graspq/sim", "graspq_bridge", "/graspq/sim/hand/joints",
                         codec.JOINT_STATE, JOINT_STATE_HASH, Qos())  # fmt: skip
    assert token == (
        f"@ros2_lv/0/{'ab' * 16}/0/1/MP/%/%graspq%sim/graspq_bridge/%graspq%sim%hand%joints/"
        f"sensor_msgs::msg::dds_::JointState_/{JOINT_STATE_HASH}/::,10:,:,:,,"
    )
    assert "//" not in token and len(token.split("/")) == 13


# GID and attachment --------------------------------------------------------------------
def test_gid_is_xxh3_128_of_the_token_low_half_first() -> None:
    assert xxhash.xxh3_128_hexdigest(b"") == "99aa06d3014798d86001c324468d497f"  # XXH3-128 of nothing
    token = "@ros2_lv/0/ab/0/1/MP/%/%/n/%t/std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,10:,:,:,,"
    digest = xxhash.xxh3_128_digest(token.encode())  # canonical: high 64 bits, then low, big-endian
    high, low = digest[:8], digest[8:]
    assert gid(token) == low[::-1] + high[::-1]
    assert len(gid(token)) == 16 and gid(token) != gid(token + "x")


def test_attachment_layout() -> None:
    g = bytes(range(16))
    raw = Attachment(7, 1_700_000_000_123_456_789, g).encode()
    assert len(raw) == 33
    assert raw[:8] == (7).to_bytes(8, "little")
    assert raw[8:16] == (1_700_000_000_123_456_789).to_bytes(8, "little")
    assert raw[16] == 16 and raw[17:] == g
    assert Attachment.decode(raw) == Attachment(7, 1_700_000_000_123_456_789, g)
    for bad in (raw[:-1], raw + b"\0", raw[:16] + b"\x18" + raw[17:]):
        with pytest.raises(FormatError):
            Attachment.decode(bad)
    with pytest.raises(FormatError):
        Attachment(1, 1, b"short").encode()


# CDR, read back by another library -----------------------------------------------------
def independent(typename: str, payload: bytes) -> Any:
    """Decode with mcap_ros2's own CDR reader and .msg parser (the definition text from rosbags)."""
    definition, _ = codec.TYPESTORE.generate_msgdef(typename, ros_version=2)
    schema = Schema(id=1, name=typename, encoding="ros2msg", data=definition.encode())
    decoder = DecoderFactory().decoder_for("cdr", schema)
    assert decoder is not None
    return decoder(payload)


def test_joint_state_cdr() -> None:
    joints = Joints(1_765_000_000.25, 3, [0.01 * i - 0.05 for i in range(16)])
    payload = codec.joint_state(joints)
    assert payload[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation, options 0
    msg = independent(codec.JOINT_STATE, payload)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_765_000_000, 250_000_000)
    assert list(msg.name) == [f"joint_{i}.0" for i in range(16)]
    assert np.allclose(list(msg.position), joints.position, atol=0, rtol=0)
    assert list(msg.velocity) == [] and list(msg.effort) == []


def test_wrench_stamped_cdr_by_hand() -> None:
    payload = codec.wrench_stamped(12.5, "index_sensor", [1.5, -2.0, 3.25])
    # encapsulation, sec, nanosec, frame_id (uint32 length with its NUL), then 8-aligned float64s
    # (alignment counted from after the 4-byte encapsulation)
    sec, nanosec, length = struct.unpack_from("<iII", payload, 4)
    assert (sec, nanosec) == (12, 500_000_000)
    assert payload[16 : 16 + length] == b"index_sensor\0"
    start = 4 + -(-(12 + length) // 8) * 8
    assert struct.unpack_from("<6d", payload, start) == (1.5, -2.0, 3.25, 0.0, 0.0, 0.0)
    assert len(payload) == start + 48
    msg = independent(codec.WRENCH_STAMPED, payload)
    assert msg.header.frame_id == "index_sensor"
    assert (msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z) == (1.5, -2.0, 3.25)


def test_pose_quaternion_in_ros_order() -> None:
    w, x, y, z = 0.5, -0.5, 0.5, 0.5
    payload = codec.pose_stamped(Pose(3.0, 1, [0.1, 0.2, 0.3], [w, x, y, z]), "fastrak")
    msg = independent(codec.POSE_STAMPED, payload)
    q = msg.pose.orientation
    assert (q.x, q.y, q.z, q.w) == (x, y, z, w)
    assert (msg.pose.position.x, msg.pose.position.y, msg.pose.position.z) == (0.1, 0.2, 0.3)
    assert msg.header.frame_id == "fastrak"
    # rosbags reads the same bytes to the same values
    stamp, frame, position, orientation = codec.pose_from(payload)
    assert (stamp, frame, position, orientation) == (3.0, "fastrak", [0.1, 0.2, 0.3], [w, x, y, z])


def rotate(q: tuple[float, ...], v: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return r @ v


def metrics(measured: bool = True) -> Metrics:
    return Metrics(
        100.125,
        9,
        {
            "unit": {"q_lrw": 0.12, "q_lrw_sum": 0.04, "force_closure": True},
            "measured": {"q_lrw": 0.3, "q_lrw_sum": 0.1, "force_closure": True} if measured else None,
            "contacts": [
                {"finger": "index", "position": [0.01, 0.02, 0.03], "force": [0.0, 0.0, -2.0], "angle": 0.1},
                {"finger": "thumb", "position": [-0.01, 0.0, 0.05], "force": [1.0, 1.0, 0.0], "angle": 0.2},
            ],
            "fingers": {"index": "contact", "middle": "no_contact", "ring": "no_data", "thumb": "contact"},
            "age": {"joints": 0.001, "pose": 0.004, "set": 0.002},
            "held": ["pose"],
            "params": {"mu": 0.5, "edges": 8, "rho": 1.0, "measures": []},
            "compute_time": 0.0007,
        },
    )


def test_contact_frames_on_tf() -> None:
    payload = codec.tf_message(codec.contact_frames(metrics(), "object", "contact_"))
    msg = independent(codec.TF_MESSAGE, payload)
    assert [t.child_frame_id for t in msg.transforms] == ["contact_index", "contact_thumb"]
    for t, force in zip(msg.transforms, ([0.0, 0.0, -2.0], [1.0, 1.0, 0.0]), strict=True):
        assert t.header.frame_id == "object"
        r = t.transform.rotation
        z_axis = rotate((r.w, r.x, r.y, r.z), np.array([0.0, 0.0, 1.0]))
        assert np.allclose(z_axis, np.array(force) / np.linalg.norm(force), atol=1e-12)
    assert (msg.transforms[1].transform.translation.x, msg.transforms[1].transform.translation.z) == (-0.01, 0.05)


def test_grasp_quality_cdr() -> None:
    msg = independent(codec.GRASP_QUALITY, codec.grasp_quality(metrics(), "object"))
    assert (msg.q_lrw, msg.q_lrw_sum, msg.force_closure) == (0.12, 0.04, True)
    assert (msg.measured_valid, msg.measured_q_lrw, msg.measured_q_lrw_sum) == (True, 0.3, 0.1)
    assert list(msg.finger_names) == ["index", "middle", "ring", "thumb"]
    assert list(msg.finger_states) == ["contact", "no_contact", "no_data", "contact"]
    assert (msg.contacts, msg.age_pose, list(msg.held), msg.mu, msg.edges) == (2, 0.004, ["pose"], 0.5, 8)
    unmeasured = independent(codec.GRASP_QUALITY, codec.grasp_quality(metrics(measured=False), "object"))
    assert unmeasured.measured_valid is False
    assert math.isnan(unmeasured.measured_q_lrw) and math.isnan(unmeasured.measured_q_lrw_sum)


def test_joint_state_in_by_name_and_refused_when_incomplete() -> None:
    names = [f"joint_{i}.0" for i in range(16)]
    order = list(reversed(range(16)))
    msg = codec.TYPESTORE.types[codec.JOINT_STATE](
        header=codec.header(5.5),
        name=[names[i] for i in order],
        position=np.array([float(i) for i in order]),
        velocity=np.zeros(0),
        effort=np.zeros(0),
    )
    stamp, position = codec.joints_from(codec.serialize(msg, codec.JOINT_STATE))
    assert (stamp, position) == (5.5, [float(i) for i in range(16)])
    msg.name = msg.name[:-1]
    msg.position = msg.position[:-1]
    with pytest.raises(ValueError, match="missing"):
        codec.joints_from(codec.serialize(msg, codec.JOINT_STATE))


@settings(max_examples=300, deadline=None)
@given(
    frame=st.text(st.characters(min_codepoint=48, max_codepoint=122), min_size=1, max_size=40),
    stamp=st.floats(0.0, 2.0**31 - 1.0),  # builtin_interfaces/Time.sec is an int32
    force=st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=3, max_size=3),
)
def test_the_wrench_template_writes_the_typestores_bytes(frame: str, stamp: float, force: list[float]) -> None:
    """The bridge's fast WrenchStamped (the typestore's bytes with the stamp and force patched in)
    is byte for byte what the typestore writes for the same message."""
    assert codec.WrenchTemplate(frame)(stamp, force) == codec.wrench_stamped(stamp, frame, force)
