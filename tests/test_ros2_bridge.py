"""``graspq ros2`` against a real router: the keys, tokens and attachments a ROS 2 node using
rmw_zenoh would see, and a round trip graspq -> ROS topics (out) -> graspq (in)."""

from __future__ import annotations

import contextlib
import itertools
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
import zenoh.ext

from common.messages import Forces, Joints, Pose, pack
from common.session import ZenohOptions
from services.ros2 import codec
from services.ros2.bridge import Frames, HandGeometry, InMap, Ros2Config, main
from services.ros2.format import Attachment, Qos, gid
from tests.helpers import Proc, client, query_map, wait_for
from tests.test_ros2_format import independent, metrics

pytestmark = pytest.mark.core  # scores grasps: needs the compiled core (conftest)

JOINT_STATE_HASH = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
DDS = {
    codec.JOINT_STATE: "sensor_msgs::msg::dds_::JointState_",
    codec.WRENCH_STAMPED: "geometry_msgs::msg::dds_::WrenchStamped_",
    codec.POSE_STAMPED: "geometry_msgs::msg::dds_::PoseStamped_",
    codec.TF_MESSAGE: "tf2_msgs::msg::dds_::TFMessage_",
    codec.GRASP_QUALITY: "graspq_msgs::msg::dds_::GraspQuality_",
}


@contextlib.contextmanager
def bridge(config: Ros2Config, endpoint: str) -> Iterator[dict[str, Any]]:
    """Run the bridge in a thread until the block ends; yield its first status reply."""
    stop = threading.Event()
    config.zenoh = ZenohOptions(connect=[endpoint], config_file=config.zenoh.config_file)
    config.stop = stop
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(main(config)), daemon=True)
    thread.start()
    try:
        with client(endpoint) as session:
            key = f"graspq/{config.rig}/ros2/status"
            status = wait_for(lambda: [r for r in query_map(session, key, timeout=1.0) if "ros2" in r], 20)[0]
        yield status
    finally:
        stop.set()
        thread.join(15)
    assert not thread.is_alive() and result == [0]


class Collector:
    """Every sample on a key expression, with its attachment."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.samples: list[tuple[str, bytes, bytes | None]] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        raw = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(), raw))

    def on(self, key: str) -> list[tuple[bytes, bytes | None]]:
        with self._lock:
            return [(p, a) for k, p, a in self.samples if k == key]


def tokens(session: zenoh.Session, domain: int = 0) -> list[str]:
    return [str(r.ok.key_expr) for r in session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=2.0) if r.ok]


def put(session: zenoh.Session, key: str, message: Any) -> None:
    payload = message.encode() if hasattr(message, "encode") else pack(message)
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def test_out_keys_tokens_attachments_and_payloads(router: str) -> None:
    config = Ros2Config(rig="lab-2", domain=7).validate()
    assert config.namespace == "/graspq/lab_2"
    with client(router) as session, bridge(config, router) as status:
        zid = status["ros2"]["zid"]
        ns = "graspq/lab_2"
        keys = {
            "joints": f"7/{ns}/hand/joints/{DDS[codec.JOINT_STATE]}/{JOINT_STATE_HASH}",
            "index": f"7/{ns}/tactile/index/wrench/{DDS[codec.WRENCH_STAMPED]}/{codec.type_hash(codec.WRENCH_STAMPED)}",
            "pose": f"7/{ns}/tracker/pose/{DDS[codec.POSE_STAMPED]}/{codec.type_hash(codec.POSE_STAMPED)}",
            "metrics": f"7/{ns}/quality/metrics/{DDS[codec.GRASP_QUALITY]}/{codec.type_hash(codec.GRASP_QUALITY)}",
            "tf": f"7/tf/{DDS[codec.TF_MESSAGE]}/{codec.type_hash(codec.TF_MESSAGE)}",
        }
        assert set(status["ros2"]["publishes"].values()) >= set(keys.values())

        # the graph a ROS node builds from liveliness: the node, then one MP token per topic
        live = wait_for(lambda: [t for t in tokens(session, 7) if zid in t] or None, 10)
        node = f"@ros2_lv/7/{zid}/0/0/NN/%/%graspq%lab_2/graspq_bridge"
        assert node in live
        joints_token = next(t for t in live if "%hand%joints" in t)
        assert joints_token.startswith(f"@ros2_lv/7/{zid}/0/")
        assert joints_token.endswith(
            f"/MP/%/%graspq%lab_2/graspq_bridge/%graspq%lab_2%hand%joints/{DDS[codec.JOINT_STATE]}/{JOINT_STATE_HASH}/::,10:,:,:,,"
        )
        assert len([t for t in live if "/MP/" in t]) == 8  # joints, 4 wrenches, pose, metrics, /tf
        assert not tokens(session, 0)  # another domain sees nothing

        got = Collector(session, "7/**")
        joints = Joints(1000.5, 0, [0.1 * i for i in range(16)])
        forces = Forces(1000.75, 0, {"index": [0.0, 0.1, 2.0], "thumb": [0.5, 0.0, 1.5]})
        pose = Pose(1001.0, 0, [0.1, 0.2, 0.3], [0.5, 0.5, -0.5, 0.5])
        for _ in range(200):  # until the subscriber's declaration has reached the bridge
            put(session, "graspq/lab-2/hand/joints", joints)
            if got.on(keys["joints"]):
                break
            time.sleep(0.05)
        put(session, "graspq/lab-2/tactile/forces", forces)
        put(session, "graspq/lab-2/tracker/pose", pose)
        put(session, "graspq/lab-2/quality/metrics", metrics())
        put(session, "graspq/lab-2/tactile/forces", b"garbage")
        # every output read below, not only those of the last puts: in one CI run the index wrench
        # had not come when the metrics and /tf had
        wanted = ("index", "pose", "metrics")
        wait_for(lambda: all(got.on(keys[k]) for k in wanted) and len(got.on(keys["tf"])) >= 2, 10)

        payload, raw = got.on(keys["joints"])[0]
        assert raw is not None
        att = Attachment.decode(raw)
        assert att.gid == gid(joints_token) and att.sequence_number == 1
        assert abs(att.source_timestamp - time.time_ns()) < 60e9
        js = independent(codec.JOINT_STATE, payload)
        assert list(js.position) == joints.position and js.name[15] == "joint_15.0"

        wrench = independent(codec.WRENCH_STAMPED, got.on(keys["index"])[0][0])
        assert wrench.header.frame_id == "index_sensor" and wrench.wrench.force.z == 2.0
        ring = keys["index"].replace("/index/", "/ring/")
        assert not got.on(ring)  # a finger the sample did not carry is not sent as a zero
        ps = independent(codec.POSE_STAMPED, got.on(keys["pose"])[0][0])
        o = ps.pose.orientation
        assert (o.x, o.y, o.z, o.w) == (0.5, -0.5, 0.5, 0.5)
        gq = independent(codec.GRASP_QUALITY, got.on(keys["metrics"])[0][0])
        assert gq.q_lrw == 0.12 and gq.header.frame_id == "object"
        children = {
            t.child_frame_id for p, _ in got.on(keys["tf"]) for t in independent(codec.TF_MESSAGE, p).transforms
        }
        assert children == {"object", "contact_index", "contact_thumb"}
        tf_seqs = [Attachment.decode(a).sequence_number for _, a in got.on(keys["tf"]) if a]
        assert tf_seqs == sorted(tf_seqs) and tf_seqs[0] == 1

        status_key = "graspq/lab-2/ros2/status"
        assert wait_for(lambda: query_map(session, status_key)[0]["counters"]["dropped"].get("bad_forces"), 10) == 1


def test_sensor_frames_on_tf_follow_the_kinematics(router: str) -> None:
    """tracker -> palm -> <finger>_sensor on /tf from each joints sample, so that RViz draws each
    WrenchStamped where its sensor is; and the CLI reads them from the quality config."""
    from common.geometry import pose_matrix
    from common.kinematics import HandModel, adapter_mounts
    from services.ros2.__main__ import build_config, build_parser

    palm = pose_matrix([0.35, -0.1, 0.2], [0.9238795, 0.0, 0.0, 0.3826834])
    geometry = HandGeometry(HandModel.right(), adapter_mounts(0.010), palm)
    config = Ros2Config(rig="tfs", geometry=geometry).validate()
    q = [0.05 * i for i in range(16)]
    with client(router) as session, bridge(config, router):
        got = Collector(session, "0/tf/**")
        for _ in range(200):
            put(session, "graspq/tfs/hand/joints", Joints(time.time(), 0, q))
            if got.samples:
                break
            time.sleep(0.05)
        wait_for(lambda: got.samples, 10)
    frames = {t.child_frame_id: t for t in independent(codec.TF_MESSAGE, got.samples[0][1]).transforms}
    assert set(frames) == {"palm", "index_sensor", "middle_sensor", "ring_sensor", "thumb_sensor"}
    assert frames["palm"].header.frame_id == "fastrak" and frames["index_sensor"].header.frame_id == "palm"
    expected = geometry.hand.sensor_frames(np.asarray(q), geometry.mounts)[:, :3, 3]
    for i, finger in enumerate(("index", "middle", "ring", "thumb")):
        v = frames[f"{finger}_sensor"].transform.translation
        assert [v.x, v.y, v.z] == pytest.approx(expected[i], abs=1e-12)
    r = frames["palm"].transform.rotation
    assert [r.w, r.x, r.y, r.z] == pytest.approx([0.9238795, 0.0, 0.0, 0.3826834], abs=1e-6)
    assert build_config(build_parser().parse_args([])).geometry is not None  # config/quality.yaml by default
    assert build_config(build_parser().parse_args(["--no-sensor-tf"])).geometry is None


def in_config(rig: str, src: str) -> InMap:
    return InMap(
        joints=f"/graspq/{src}/hand/joints",
        forces={f: f"/graspq/{src}/tactile/{f}/wrench" for f in ("index", "middle", "ring", "thumb")},
        pose=f"/graspq/{src}/tracker/pose",
        station=2,
    )


def stream(n: int) -> tuple[list[Joints], list[Forces], list[Pose]]:
    rng = np.random.default_rng(4)
    t0 = time.time()
    joints = [Joints(t0 + i * 0.01, i, list(rng.uniform(-0.4, 1.2, 16))) for i in range(n)]
    forces = [
        Forces(t0 + i * 0.01 + 0.001, i, {f: list(rng.normal(0, 2, 3)) for f in ("index", "middle", "ring", "thumb")})
        for i in range(n)
    ]
    poses = []
    for i in range(n):
        q = rng.normal(size=4)
        poses.append(Pose(t0 + i * 0.01 + 0.002, i, list(rng.normal(0, 0.2, 3)), list(q / np.linalg.norm(q)), 2))
    return joints, forces, poses


@pytest.mark.parametrize("pose_from", ["topic", "tf"])
def test_round_trip_out_then_in(router: str, pose_from: str) -> None:
    out = Ros2Config(rig="src").validate()
    inmap = in_config("dst", "src")
    if pose_from == "tf":
        inmap = InMap(joints=inmap.joints, forces=inmap.forces, pose_tf=("fastrak", "object"), station=2)
    back = Ros2Config(rig="dst", node="graspq_in", out=False, inbound=inmap).validate()
    with client(router) as session, bridge(out, router), bridge(back, router):
        received: dict[str, list[bytes]] = {"joints": [], "forces": [], "pose": []}
        lock = threading.Lock()

        def keep(name: str) -> Callable[[zenoh.Sample], None]:
            def on(sample: zenoh.Sample) -> None:
                with lock:
                    received[name].append(sample.payload.to_bytes())

            return on

        streams = (("joints", "hand/joints"), ("forces", "tactile/forces"), ("pose", "tracker/pose"))
        subs = [session.declare_subscriber(f"graspq/dst/{k}", keep(n)) for n, k in streams]
        probe = Joints(time.time(), 0, [0.0] * 16)

        def probed() -> bool:
            put(session, "graspq/src/hand/joints", probe)
            return bool(received["joints"])

        wait_for(probed, 20, step=0.1)
        time.sleep(0.3)
        with lock:
            for v in received.values():
                v.clear()

        joints, forces, poses = stream(30)
        for j, f, p in zip(joints, forces, poses, strict=True):
            put(session, "graspq/src/hand/joints", j)
            put(session, "graspq/src/tactile/forces", f)
            put(session, "graspq/src/tracker/pose", p)
            time.sleep(0.005)
        with contextlib.suppress(TimeoutError):
            wait_for(lambda: all(len(v) >= 30 for v in received.values()), 15)
        assert {k: len(v) for k, v in received.items()} == {"joints": 30, "forces": 30, "pose": 30}
        del subs

        got_j = [Joints.decode(b) for b in received["joints"]]
        got_f = [Forces.decode(b) for b in received["forces"]]
        got_p = [Pose.decode(b) for b in received["pose"]]
        for sent, came in zip(joints, got_j, strict=True):
            assert came.stamp == pytest.approx(sent.stamp, abs=1e-6)
            assert came.position == pytest.approx(sent.position, abs=1e-12)
        for sent_f, came_f in zip(forces, got_f, strict=True):
            assert came_f.stamp == pytest.approx(sent_f.stamp, abs=1e-6)
            assert list(came_f.fingers) == list(sent_f.fingers)
            for finger, value in sent_f.fingers.items():
                assert came_f.fingers[finger] == pytest.approx(value, abs=1e-12)
        for sent_p, came_p in zip(poses, got_p, strict=True):
            assert came_p.stamp == pytest.approx(sent_p.stamp, abs=1e-6)
            assert came_p.position == pytest.approx(sent_p.position, abs=1e-12)
            assert came_p.orientation == pytest.approx(sent_p.orientation, abs=1e-12)
            assert came_p.station == 2
        for got in (got_j, got_f, got_p):  # the in bridge counts its own samples
            assert [m.seq for m in got] == list(range(got[0].seq, got[0].seq + 30))

        status = query_map(session, "graspq/dst/ros2/status")[0]
        assert status["counters"]["dropped"] == {}


def test_in_drops_samples_a_ros_subscriber_would_drop(router: str) -> None:
    inmap = InMap(joints="/robot/joint_states")
    config = Ros2Config(rig="inx", out=False, inbound=inmap).validate()
    key = f"0/robot/joint_states/{DDS[codec.JOINT_STATE]}/{JOINT_STATE_HASH}"
    humble = f"0/robot/joint_states/{DDS[codec.JOINT_STATE]}/TypeHashNotSupported"
    good = codec.joint_state(Joints(50.0, 0, [0.2] * 16))
    att = Attachment(1, time.time_ns(), bytes(16)).encode()
    with client(router) as session, bridge(config, router):
        got: list[Joints] = []
        session.declare_subscriber("graspq/inx/hand/joints", lambda s: got.append(Joints.decode(s.payload.to_bytes())))
        wait_for(lambda: session.put(key, good, attachment=att) or got, 20, step=0.1)
        session.put(key, good)  # no attachment
        session.put(key, good, attachment=att[:-1])  # 32 bytes
        session.put(key, b"\x00\x01\x00\x00garbage", attachment=att)
        session.put(humble, good, attachment=att)  # a Humble publisher's key: taken
        wait_for(lambda: len(got) >= 2, 10)

        def dropped() -> dict[str, int]:
            return dict(query_map(session, "graspq/inx/ros2/status")[0]["counters"]["dropped"])

        counts = wait_for(lambda: (d := dropped()).get("bad_attachment_ros_joints") == 2 and d, 10)
        assert counts.get("bad_ros_joints") == 1
        assert got[0].position == [0.2] * 16 and got[0].stamp == 50.0


def test_cli_refuses_a_bad_map_in_one_sentence(tmp_path: Path) -> None:
    bad = tmp_path / "in.yaml"
    bad.write_text("forces:\n  topics:\n    pinky: /x\n")
    with Proc("-m", "services.ros2", "--in", str(bad), "--no-out") as proc:
        assert proc.popen.wait(30) == 2
        assert "--in.forces.topics.pinky: unknown finger" in proc.output()
    bad.write_text("joints:\n  topic: /graspq/default/hand/joints\n")
    with Proc("-m", "services.ros2", "--in", str(bad)) as proc:
        assert proc.popen.wait(30) == 2
        assert "is a topic this bridge publishes" in proc.output()


def test_frames_and_names_from_config() -> None:
    from services.ros2.__main__ import build_config, build_parser

    args = build_parser().parse_args(["--rig", "7lab", "--domain", "3", "--reliability", "best_effort"])
    config = build_config(args)
    assert (config.namespace, config.domain, config.qos.keyexpr()) == ("/graspq/r7lab", 3, "2::,10:,:,:,,")
    assert Frames().sensors["thumb"] == "thumb_sensor"


@pytest.mark.timeout(240)
def test_quality_metrics_through_ros_equal_those_from_graspqs_keys(router: str, tmp_path: Path) -> None:
    """graspq keys (rig feed) -> ROS topics -> graspq keys (rig qrt) -> the quality service: its
    metrics equal the evaluation of the true contacts, as they do when it reads graspq's own keys
    (tests/test_quality_service.py::test_metrics_equal_evaluate_on_true_contacts)."""
    from common.client import Client
    from services.quality import evaluate
    from tests import test_quality_service as tq

    out = Ros2Config(rig="feed").validate()
    back = Ros2Config(rig="qrt", node="graspq_in", out=False, inbound=in_config("qrt", "feed")).validate()
    settings = tq.settings_file(tmp_path)
    with (
        client(router) as session,
        bridge(out, router),
        bridge(back, router),
        Proc("-m", "services.quality", "--connect", router, "--rig", "qrt", "--config", str(settings)) as quality,
    ):
        got: list[dict[str, Any]] = []
        seq = itertools.count()

        def send() -> None:
            stamp, n = time.time(), next(seq)
            put(session, "graspq/feed/hand/joints", Joints(stamp, n, list(tq.Q)))
            put(session, "graspq/feed/tracker/pose", Pose(stamp, n, tq.OBJ_POS, tq.OBJ_QUAT))
            put(session, "graspq/feed/tactile/forces", Forces(stamp + 0.001, n, tq.FORCES))

        with Client("qrt", [router]) as c:
            c.subscribe(got.append)

            def published() -> bool:
                send()
                return len(got) >= 3

            try:
                wait_for(published, timeout=120, step=0.02)
            except TimeoutError:
                raise TimeoutError(f"no metrics through the bridges: {quality.output()}") from None
        latest = got[-1]
    expected = evaluate({"mu": tq.MU, "edges": 6, "rho": 1.0, "reference": [0, 0, 0], "contacts": tq.true_contacts()})
    assert expected["unit"]["force_closure"] and expected["measured"]["q_lrw"] > 0
    assert latest["fingers"] == {"index": "contact", "middle": "contact", "ring": "no_contact", "thumb": "contact"}
    for case in ("unit", "measured"):
        for value in ("q_lrw", "q_lrw_sum"):
            assert latest[case][value] == pytest.approx(expected[case][value], rel=1e-6, abs=1e-12)
        assert latest[case]["force_closure"] == expected[case]["force_closure"]
    by_finger = {c["finger"]: c for c in latest["contacts"]}
    for truth, finger in zip(tq.true_contacts(), ("index", "middle", "thumb"), strict=True):
        np.testing.assert_allclose(by_finger[finger]["position"], truth["position"], atol=1e-9)
        np.testing.assert_allclose(by_finger[finger]["force"], truth["force"], atol=1e-9)


def test_own_tf_is_not_fed_back(router: str) -> None:
    """Out and in in one bridge, the pose taken from /tf: the bridge's own /tf (its GID) is skipped,
    else each pose would come back as a new pose, forever."""
    inmap = InMap(pose_tf=("fastrak", "object"))
    config = Ros2Config(rig="loop", inbound=inmap).validate()
    with client(router) as session, bridge(config, router):
        poses: list[bytes] = []
        session.declare_subscriber("graspq/loop/tracker/pose", lambda s: poses.append(s.payload.to_bytes()))
        tf = Collector(session, "0/tf/**")
        pose = Pose(time.time(), 0, [0.0, 0.1, 0.2], [1.0, 0.0, 0.0, 0.0])
        wait_for(lambda: put(session, "graspq/loop/tracker/pose", pose) or tf.samples, 20, step=0.1)  # type: ignore[func-returns-value]
        time.sleep(0.5)
        before = len(poses)
        for _ in range(3):
            put(session, "graspq/loop/tracker/pose", pose)
        time.sleep(1.0)
        assert len(poses) == before + 3  # each pose once: none came back from /tf
        status = query_map(session, "graspq/loop/ros2/status")[0]
        assert status["counters"]["published"] == len(poses)  # the out side's, one per pose


def test_transient_local_serves_a_late_joiner(router: str, tmp_path: Path) -> None:
    """``--durability transient_local``: a subscriber that comes after the sample still gets it
    (zenoh's advanced publisher cache, as rmw_zenoh does), with its attachment."""
    zconf = tmp_path / "zenoh.json5"
    zconf.write_text("{ timestamping: { enabled: true } }")
    config = Ros2Config(rig="tl", qos=Qos(durability="transient_local", depth=1))
    config.zenoh = ZenohOptions(config_file=str(zconf))
    key = f"0/graspq/tl/hand/joints/{DDS[codec.JOINT_STATE]}/{JOINT_STATE_HASH}"
    with client(router) as session, bridge(config.validate(), router) as status:
        assert status["ros2"]["publishes"]["/graspq/tl/hand/joints"] == key
        live = wait_for(lambda: [t for t in tokens(session) if "%hand%joints" in t], 10)
        assert live[0].endswith("/:1:,1:,:,:,,")
        first = Collector(session, key)
        wait_for(
            lambda: put(session, "graspq/tl/hand/joints", Joints(1.0, 0, [0.3] * 16)) or first.samples, 20, step=0.1
        )  # type: ignore[func-returns-value]
        late: list[tuple[bytes, bytes | None]] = []
        history = zenoh.ext.HistoryConfig(detect_late_publishers=True)
        sub = zenoh.ext.declare_advanced_subscriber(
            session,
            key,
            lambda s: late.append((s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment else None)),
            history=history,
        )
        wait_for(lambda: late, 10)
        payload, raw = late[0]
        assert raw is not None and len(raw) == 33
        assert list(independent(codec.JOINT_STATE, payload).position) == [0.3] * 16
        del sub


def test_transient_local_needs_timestamping() -> None:
    from services.ros2.__main__ import build_config, build_parser

    with pytest.raises(ValueError, match="timestamping"):
        build_config(build_parser().parse_args(["--durability", "transient_local"]))


def test_up_ros2_serves_the_run_to_a_ros_node(tmp_path: Path) -> None:
    """``graspq up --ros2``: a session logged in as the printed ROS 2 role on the printed router
    receives the run's GraspQuality messages, as a ROS 2 node using rmw_zenoh would."""
    import os

    from common.session import open_session
    from tests.helpers import free_port

    rig = f"upros{os.getpid()}"
    # a hold long enough for force closure on a busy host (with 0.6 s one valid run had none in it)
    args = ["-m", "services.world.up", "--headless", "--grasps", "I", "--duration", "2.0", "--ros2"]
    args += ["--rig", rig, "--port", str(free_port()), "--out", str(tmp_path)]
    got: list[Any] = []

    def on_sample(sample: zenoh.Sample) -> None:
        got.append(independent(codec.GRASP_QUALITY, sample.payload.to_bytes()))

    with Proc(*args) as up:
        lines: list[str] = []
        while not lines or not lines[-1].startswith("ROS 2:"):
            assert len(lines) < 50, lines
            lines.append(up.readline(timeout=180))  # after the services are up (a stale core compiles first)
        words = lines[-1].split()
        endpoint, login = words[words.index("router") + 1], lines[-1].rsplit("(login: ", 1)[1].rstrip(")")
        assert f"/graspq/{rig}/" in lines[-1]
        with open_session(ZenohOptions(connect=[endpoint], config_file=login)) as session:
            sub = session.declare_subscriber(f"0/graspq/{rig}/quality/metrics/**", on_sample)
            code = up.popen.wait(200)
            sub.undeclare()
    assert code in (0, 3), up.output()  # 3: a grasp invalid on a busy host
    assert got and all(q.header.frame_id == "object" for q in got), len(got)
    if code == 0:
        assert any(q.force_closure for q in got), (len(got), up.output()[-2000:])
