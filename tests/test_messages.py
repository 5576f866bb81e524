"""The message contract: round trips and one error class for every malformed payload."""

from __future__ import annotations

import contextlib
import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.keys import Keys
from common.messages import Forces, Joints, Message, MessageError, Metrics, Pose, pack

JOINTS = Joints(1.5, 7, [0.01 * i for i in range(16)], [30.0] * 4, {"temperature_fault": False})
FORCES = Forces(2.0, 8, {"index": [0.1, 0.2, 3.0], "thumb": [-0.5, 0.0, 4.0]}, {"index": False, "thumb": True})
POSE = Pose(3.0, 9, [0.1, -0.2, 0.3], [math.cos(0.3), 0.0, math.sin(0.3), 0.0], station=1)


@pytest.mark.parametrize("msg", [JOINTS, FORCES, POSE], ids=lambda m: m.KIND)
def test_round_trip(msg: Message) -> None:
    assert type(msg).decode(msg.encode()) == msg


def test_payload_has_header_fields() -> None:
    obj = msgpack.unpackb(JOINTS.encode())
    assert obj["v"] == 1 and obj["stamp"] == 1.5 and obj["seq"] == 7
    assert len(obj["position"]) == 16


def test_keys() -> None:
    keys = Keys("lab2")
    assert keys.joints == "graspq/lab2/hand/joints"
    assert keys.forces == "graspq/lab2/tactile/forces"
    assert keys.pose == "graspq/lab2/tracker/pose"
    assert keys.metrics == "graspq/lab2/quality/metrics"
    assert keys.status("hand") == "graspq/lab2/hand/status"
    assert keys.alive("quality") == "graspq/lab2/@alive/quality"
    with pytest.raises(ValueError, match="--rig"):
        Keys("a/b")


def good_joints() -> dict:
    return JOINTS.to_map()


BAD_JOINTS = [
    ("v", {"v": 2}),
    ("v", {"v": None}),
    ("stamp", {"stamp": "now"}),
    ("stamp", {"stamp": float("nan")}),
    ("seq", {"seq": 1.5}),
    ("seq", {"seq": -1}),
    ("seq", {"seq": True}),
    ("position", {"position": [0.0] * 15}),
    ("position", {"position": "zeros"}),
    ("position[3]", {"position": [0.0, 0.0, 0.0, float("inf")] + [0.0] * 12}),
    ("position[0]", {"position": ["x"] + [0.0] * 15}),
    ("position[1]", {"position": [0.0, True] + [0.0] * 14}),  # bool is not a number here
    ("temperature", {"temperature": 5}),
    ("status", {"status": [1, 2]}),
]


@pytest.mark.parametrize(("field", "change"), BAD_JOINTS)
def test_bad_joints_name_the_field(field: str, change: dict) -> None:
    obj = {**good_joints(), **change}
    with pytest.raises(MessageError) as err:
        Joints.decode(pack(obj))
    assert str(err.value).startswith(field)


@pytest.mark.parametrize("missing", ["v", "stamp", "seq", "position"])
def test_missing_field(missing: str) -> None:
    obj = good_joints()
    del obj[missing]
    with pytest.raises(MessageError, match=f"^{missing}: missing"):
        Joints.decode(pack(obj))


def test_bad_forces() -> None:
    base = FORCES.to_map()
    cases = [
        ("fingers", {"fingers": {}}),
        ("fingers", {"fingers": {"pinky": [0, 0, 1]}}),
        ("fingers.index", {"fingers": {"index": [0, 1]}}),
        ("fingers.index[2]", {"fingers": {"index": [0, 1, float("nan")]}}),
        ("fingers.index[0]", {"fingers": {"index": [False, 1, 2]}}),
        ("overload.index", {"overload": {"index": 1}}),
    ]
    for field, change in cases:
        with pytest.raises(MessageError) as err:
            Forces.decode(pack({**base, **change}))
        assert str(err.value).startswith(field), (field, str(err.value))


def test_bad_pose() -> None:
    base = POSE.to_map()
    for field, change in [
        ("orientation", {"orientation": [1.0, 1.0, 0.0, 0.0]}),
        ("orientation", {"orientation": [1.0, 0.0, 0.0]}),
        ("position", {"position": [0.0, 0.0]}),
        ("station", {"station": 0}),
    ]:
        with pytest.raises(MessageError) as err:
            Pose.decode(pack({**base, **change}))
        assert str(err.value).startswith(field)


def test_metrics_needs_unit() -> None:
    ok = Metrics(1.0, 1, {"unit": {"q_lrw": 0.1, "q_lrw_sum": 0.05, "force_closure": True}})
    assert Metrics.decode(ok.encode()).data["unit"]["q_lrw"] == 0.1
    with pytest.raises(MessageError, match="unit"):
        Metrics.decode(pack({"v": 1, "stamp": 1.0, "seq": 1}))


def test_non_map_payloads() -> None:
    for payload in [b"", b"\xc1", msgpack.packb([1, 2, 3]), msgpack.packb(7), b"\x81\x01\x02"]:
        with pytest.raises(MessageError):
            Pose.decode(payload)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_garbage_bytes_raise_only_message_error(payload: bytes) -> None:
    for cls in (Joints, Forces, Pose, Metrics):
        with contextlib.suppress(MessageError):
            cls.decode(payload)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=16, max_size=16),
    st.integers(min_value=0, max_value=2**63 - 1),
)
def test_joints_round_trip_any_values(position: list[float], seq: int) -> None:
    msg = Joints(0.25, seq, position)
    assert Joints.decode(msg.encode()) == msg
