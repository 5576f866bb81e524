"""``graspq foxglove``: the scene as Foxglove decodes it, and a live server a WebSocket client reads."""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from foxglove.messages import FrameTransforms, SceneUpdate
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.json_format import MessageToDict
from websockets.sync.client import connect

from common.geometry import pose_matrix
from common.kinematics import HandModel, adapter_mounts
from common.messages import ENCODING, Forces, Joints, Pose, pack
from services.foxglove import scene
from tests.helpers import Proc, client, query_map, wait_for

pytestmark = pytest.mark.timeout(90)

RIG = "fox"


def decoder(schema_type: Any) -> Any:
    """A protobuf class for one of Foxglove's schemas, from the schema the SDK advertises."""
    schema = schema_type.get_schema()
    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def decoded(message: Any, schema_type: Any) -> dict[str, Any]:
    return MessageToDict(decoder(schema_type).FromString(message.encode()), preserving_proto_field_name=True)


def translation(t: dict[str, Any]) -> np.ndarray:
    v = t.get("translation", {})
    return np.array([v.get(axis, 0.0) for axis in "xyz"])


def test_hand_frames_are_the_forward_kinematics_and_the_palm_the_configured_one() -> None:
    hand = HandModel.right()
    mounts = adapter_mounts(0.010)
    rng = np.random.default_rng(4)
    q = rng.uniform(0.0, 0.8, 16)
    palm = pose_matrix([0.35, -0.1, 0.2], [0.9238795, 0.0, 0.0, 0.3826834])
    frames = decoded(scene.hand_transforms(12.25, q, hand, mounts, palm), FrameTransforms)["transforms"]
    by_child = {t["child_frame_id"]: t for t in frames}
    assert len(frames) == 1 + 4 * 6 and by_child["palm"]["parent_frame_id"] == "tracker"
    assert translation(by_child["palm"]) == pytest.approx(palm[:3, 3], abs=1e-9)
    tips, sensors = hand.fingertip_positions(q), hand.sensor_frames(q, mounts)[:, :3, 3]
    for i, finger in enumerate(("index", "middle", "ring", "thumb")):
        assert by_child[f"{finger}/tip"]["parent_frame_id"] == "palm"
        assert translation(by_child[f"{finger}/tip"]) == pytest.approx(tips[i], abs=1e-9)
        assert translation(by_child[f"{finger}/sensor"]) == pytest.approx(sensors[i], abs=1e-9)
    assert by_child["palm"]["timestamp"] == "1970-01-01T00:00:12.250Z"  # a protobuf Timestamp, as JSON


def test_contacts_are_points_force_arrows_and_friction_pyramids_in_the_object_frame() -> None:
    force = np.array([0.3, -0.2, 1.5])
    metrics = {
        "stamp": 3.0,
        "params": {"mu": 0.4, "edges": 8},
        "contacts": [{"finger": "thumb", "position": [0.01, 0.02, 0.03], "force": force.tolist(), "angle": 0.1}],
    }
    entities = {e["id"]: e for e in decoded(scene.contacts_scene(metrics), SceneUpdate)["entities"]}
    assert set(entities) == {f"contact/{f}" for f in ("index", "middle", "ring", "thumb")}
    assert all(e["frame_id"] == "object" for e in entities.values())
    assert not any(k in entities["contact/index"] for k in ("spheres", "arrows", "lines"))  # let go: drawn empty
    thumb = entities["contact/thumb"]
    position = thumb["spheres"][0]["pose"]["position"]
    assert [position[a] for a in "xyz"] == pytest.approx([0.01, 0.02, 0.03])
    arrow = thumb["arrows"][0]
    length = arrow["shaft_length"] + arrow["head_length"]
    assert length == pytest.approx(np.linalg.norm(force) * scene.ARROW_M_PER_N)
    points = np.array([[p.get(a, 0.0) for a in "xyz"] for p in thumb["lines"][0]["points"]]).reshape(-1, 2, 3)
    assert len(points) == 8  # one segment per pyramid edge
    edges = points[:, 1] - points[:, 0]
    angles = np.arccos(edges @ force / (np.linalg.norm(edges, axis=1) * np.linalg.norm(force)))
    assert angles == pytest.approx(np.arctan(0.4), abs=1e-6)  # each edge at the friction angle from the force


def test_with_the_objects_shape_the_pyramid_is_about_the_surface_normal() -> None:
    normal, force = np.array([0.0, 0.0, -1.0]), [0.3, -0.2, -1.5]
    contact = {"finger": "index", "position": [0.0, 0.0, 0.02], "force": force, "angle": 0.1, "normal": normal.tolist()}
    metrics = {"stamp": 3.0, "params": {"mu": 0.5, "edges": 6}, "contacts": [contact], "shape": "box"}
    index = {e["id"]: e for e in decoded(scene.contacts_scene(metrics), SceneUpdate)["entities"]}["contact/index"]
    points = np.array([[p.get(a, 0.0) for a in "xyz"] for p in index["lines"][0]["points"]]).reshape(-1, 2, 3)
    edges = points[:, 1] - points[:, 0]
    angles = np.arccos(edges @ normal / np.linalg.norm(edges, axis=1))
    assert angles == pytest.approx(np.arctan(0.5), abs=1e-6)


def publish(session: zenoh.Session, stamp: float, seq: int) -> None:
    enc = zenoh.Encoding(ENCODING)
    q = [0.2] * 16
    session.put(f"graspq/{RIG}/hand/joints", Joints(stamp, seq, q).encode(), encoding=enc)
    session.put(
        f"graspq/{RIG}/tracker/pose", Pose(stamp, seq, [0.36, -0.05, 0.24], [1.0, 0, 0, 0]).encode(), encoding=enc
    )
    session.put(f"graspq/{RIG}/tactile/forces", Forces(stamp, seq, {"thumb": [0.0, 0.1, 1.0]}).encode(), encoding=enc)
    metrics = {
        "v": 1,
        "stamp": stamp,
        "seq": seq,
        "unit": {"q_lrw": 0.125, "q_lrw_sum": 0.05, "force_closure": True},
        "measured": None,
        "contacts": [{"finger": "thumb", "position": [0.0, 0.0, 0.03], "force": [0.0, 0.0, -1.0], "angle": 0.0}],
        "params": {"mu": 0.5, "edges": 6},
    }
    session.put(f"graspq/{RIG}/quality/metrics", pack(metrics), encoding=enc)


def test_a_websocket_client_receives_every_channel(router: str, tmp_path: Path) -> None:
    ready = tmp_path / "port"
    args = [
        "-m",
        "common.cli",
        "foxglove",
        "--rig",
        RIG,
        "--connect",
        router,
        "--port",
        "0",
        "--ready-file",
        str(ready),
    ]
    with Proc(*args) as server, client(router) as session:
        wait_for(ready.exists, timeout=40)
        port = int(ready.read_text())
        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:  # type: ignore[list-item]
            channels: dict[int, dict[str, Any]] = {}
            deadline = time.monotonic() + 10
            while len(channels) < 6 and time.monotonic() < deadline:
                message = ws.recv(timeout=5)
                if isinstance(message, str) and json.loads(message).get("op") == "advertise":
                    channels.update({c["id"]: c for c in json.loads(message)["channels"]})
            topics = {c["topic"]: c for c in channels.values()}
            plotted = {
                f"/graspq/{RIG}/{p}" for p in ("quality/metrics", "tactile/forces", "hand/joints", "tracker/pose")
            }
            assert set(topics) == {"/tf", "/contacts", *plotted}, set(topics)
            assert topics["/tf"]["schemaName"] == "foxglove.FrameTransforms"
            assert topics[f"/graspq/{RIG}/quality/metrics"]["encoding"] == "json"
            subscriptions = [{"id": i, "channelId": cid} for i, cid in enumerate(channels)]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
            topic_of = {s["id"]: channels[s["channelId"]]["topic"] for s in subscriptions}
            got: dict[str, bytes] = {}
            deadline, seq = time.monotonic() + 20, 0
            while len(got) < len(topic_of) and time.monotonic() < deadline:
                seq += 1
                publish(session, time.time(), seq)
                try:
                    message = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(message, bytes) and message[0] == 1:  # Message Data: op, subscription, log time
                    sub, _log_time = struct.unpack_from("<IQ", message, 1)
                    got[topic_of[sub]] = message[13:]
            assert set(got) == set(topic_of.values()), (set(topic_of.values()) - set(got), server.output())
        metrics = json.loads(got[f"/graspq/{RIG}/quality/metrics"])
        assert metrics["unit"]["q_lrw"] == 0.125 and metrics["contacts"][0]["finger"] == "thumb"
        assert json.loads(got[f"/graspq/{RIG}/tactile/forces"])["fingers"]["thumb"] == [0.0, 0.1, 1.0]
        tf = MessageToDict(decoder(FrameTransforms).FromString(got["/tf"]), preserving_proto_field_name=True)
        assert {t["child_frame_id"] for t in tf["transforms"]} & {"object", "palm"}
        update = MessageToDict(decoder(SceneUpdate).FromString(got["/contacts"]), preserving_proto_field_name=True)
        assert "spheres" in {e["id"]: e for e in update["entities"]}["contact/thumb"]
        bad = pack({"v": 1, "stamp": time.time(), "seq": 1})  # a map, but no joint angles
        session.put(f"graspq/{RIG}/hand/joints", bad, encoding=zenoh.Encoding(ENCODING))

        def dropped() -> dict[str, Any] | None:
            status = query_map(session, f"graspq/{RIG}/foxglove/status")[0]
            return status if status["counters"]["dropped"].get("malformed_hand_joints") else None

        status = wait_for(dropped, timeout=10)
        assert status["state"] == "running" and status["device"]["port"] == port, status


def test_bad_flags_are_one_sentence_and_exit_2(tmp_path: Path) -> None:
    for flags, text in (
        (("--port", "70000"), "--port"),
        (("--rate", "0"), "--rate"),
        (("--quality-config", str(tmp_path / "none.yaml")), "--quality-config"),
    ):
        with Proc("-m", "common.cli", "foxglove", *flags) as proc:
            assert proc.popen.wait(30) == 2, proc.output()
        assert text in proc.output() and "Traceback" not in proc.output(), proc.output()
