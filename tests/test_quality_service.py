"""The quality service as a separate process, fed by fake publishers whose true contacts are known."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh

from common.client import Client, QueryError
from common.kinematics import HandModel
from common.messages import ENCODING, FINGERS, Forces, Joints, Pose
from services.quality import evaluate
from services.quality.contacts import invert, pose_matrix
from services.quality.service import CHANNEL
from tests.helpers import Proc, client, query_map, service_status, wait_for

pytestmark = pytest.mark.timeout(90)

RIG = "qtest"
Q = np.deg2rad([-5, 26, 58, 51, 5, 27, 59, 51, 0, 0, 10, 10, 77, 10, 68, 11])
# forces in each sensor frame (the fingertip pushing on the object); ring not touching
# (index, middle and thumb squeeze towards their centroid, as in a grasp)
FORCES = {
    "index": [1.0, -1.5, 0.75],
    "middle": [0.9, 1.6, 0.65],
    "ring": [0.01, 0.0, 0.02],
    "thumb": [-0.2, 0.0, 2.0],
}
PALM_POS, PALM_QUAT = [0.3, -0.1, 0.2], [0.9238795, 0.0, 0.0, 0.3826834]
OBJ_POS, OBJ_QUAT = [0.36, -0.05, 0.24], [0.9659258, 0.0, 0.258819, 0.0]
RADIUS = 0.012
MU = 0.4


def true_contacts() -> list[dict[str, list[float]]]:
    """Contacts in the object frame computed independently of services/quality/contacts.py."""
    frames = HandModel.right().sensor_frames(Q)
    obj_palm = invert(pose_matrix(OBJ_POS, OBJ_QUAT)) @ pose_matrix(PALM_POS, PALM_QUAT)
    out = []
    for i, finger in enumerate(FINGERS):
        f = np.asarray(FORCES[finger])
        if np.linalg.norm(f) < 0.2:
            continue
        rot, centre = frames[i, :3, :3], frames[i, :3, 3]
        point_palm = centre + RADIUS * rot @ (f / np.linalg.norm(f))
        point = obj_palm[:3, :3] @ point_palm + obj_palm[:3, 3]
        out.append({"position": list(point), "force": list(obj_palm[:3, :3] @ rot @ f)})
    return out


@pytest.fixture
def quality(router: str, tmp_path: Path) -> Iterator[Proc]:
    settings = {
        "mu": MU,
        "max_age": 0.05,
        "max_rate": 200,
        "contact": {
            "dome_radius": RADIUS,
            "threshold": 0.2,
            "palm_in_tracker": {"position": PALM_POS, "orientation": PALM_QUAT},
        },
    }
    config = tmp_path / "quality.yaml"
    config.write_text(yaml.safe_dump(settings))
    with Proc("-m", "services.quality", "--connect", router, "--rig", RIG, "--config", str(config)) as proc:
        service_status(router, RIG, "quality")
        yield proc


class Fake:
    """Publishes joints, forces and pose like the three device services."""

    def __init__(self, session: zenoh.Session) -> None:
        enc = zenoh.Encoding(ENCODING)
        self.pubs = {
            name: session.declare_publisher(f"graspq/{RIG}/{key}", encoding=enc)
            for name, key in (
                ("joints", "hand/joints"),
                ("forces", "tactile/forces"),
                ("pose", "tracker/pose"),
            )
        }
        self.seq = 0

    def send(self, stamp: float, joints: bool = True, pose: bool = True, forces: bool = True) -> None:
        self.seq += 1
        if joints:
            self.pubs["joints"].put(Joints(stamp, self.seq, list(Q)).encode())
        if pose:
            self.pubs["pose"].put(Pose(stamp, self.seq, OBJ_POS, OBJ_QUAT).encode())
        if forces:
            self.pubs["forces"].put(Forces(stamp + 0.001, self.seq, FORCES).encode())

    def start(self, sets: int, step: float) -> float:
        """Send ``sets`` full sets ``step`` s apart (stamps from now, 10 ms between sends), so
        the service has formed sets; returns the first stamp."""
        t0 = time.time()
        for k in range(sets):
            self.send(t0 + step * k)
            time.sleep(0.01)
        return t0

    def raw(self, stream: str, payload: bytes) -> None:
        self.pubs[stream].put(payload)


def test_metrics_equal_evaluate_on_true_contacts(router: str, quality: Proc) -> None:
    with client(router) as session:
        fake = Fake(session)
        got: list[dict] = []
        with Client(RIG, [router]) as c:
            c.subscribe(got.append)

            def published() -> bool:
                fake.send(time.time())
                return len(got) >= 3

            wait_for(published, timeout=20, step=0.02)
        latest = got[-1]
    expected = evaluate({"mu": MU, "edges": 6, "rho": 1.0, "reference": [0, 0, 0], "contacts": true_contacts()})
    assert expected["unit"]["force_closure"] and expected["measured"]["q_lrw"] > 0  # a grasp worth comparing
    assert latest["fingers"] == {
        "index": "contact",
        "middle": "contact",
        "ring": "no_contact",
        "thumb": "contact",
    }
    for case in ("unit", "measured"):
        for value in ("q_lrw", "q_lrw_sum"):
            assert latest[case][value] == pytest.approx(expected[case][value], rel=1e-6, abs=1e-12)
        assert latest[case]["force_closure"] == expected[case]["force_closure"]
    by_finger = {c["finger"]: c for c in latest["contacts"]}
    for truth, finger in zip(true_contacts(), ("index", "middle", "thumb"), strict=True):
        np.testing.assert_allclose(by_finger[finger]["position"], truth["position"], atol=1e-9)
        np.testing.assert_allclose(by_finger[finger]["force"], truth["force"], atol=1e-9)
    assert latest["age"]["joints"] <= 0.05 and latest["compute_time"] > 0


def test_stale_pose_stops_metrics_and_status_names_it(router: str, quality: Proc) -> None:
    with client(router) as session:
        fake = Fake(session)
        t0 = fake.start(5, 0.005)
        # then pose stops: forces and joints go on for 0.3 s
        for k in range(30):
            fake.send(t0 + 0.03 + 0.01 * k, pose=False)
            time.sleep(0.01)

        def stale() -> dict | None:
            status = query_map(session, f"graspq/{RIG}/quality/status", 1.0)[0]
            return status if status["state"] == "stale" else None

        status = wait_for(stale, timeout=10)
    assert "pose" in status["detail"] and "joints" not in status["detail"]
    assert status["counters"]["sets_skipped_stale"] > 0


def test_malformed_reordered_and_duplicate_inputs_are_counted(router: str, quality: Proc) -> None:
    with client(router) as session:
        fake = Fake(session)
        fake.raw("forces", b"\x00garbage")
        fake.raw("joints", Joints(1.0, 1, [0.0] * 16).encode()[:-3])  # truncated
        t0 = time.time()
        fake.send(t0 + 0.02, forces=False)
        fake.send(t0 + 0.01, forces=False)  # late: inserted in order
        fake.send(t0 + 0.01, forces=False)  # duplicate stamp

        def counted() -> dict | None:
            status = query_map(session, f"graspq/{RIG}/quality/status", 1.0)[0]
            dropped = status["counters"]["dropped"]
            ok = dropped.get("malformed_forces") and dropped.get("malformed_joints") and dropped.get("duplicate_joints")
            return status if ok else None

        status = wait_for(counted, timeout=10)
        assert status["counters"].get("reordered_joints", 0) >= 1
        # still alive and computing
        got = []
        with Client(RIG, [router]) as c:
            c.subscribe(got.append)
            wait_for(lambda: fake.send(time.time()) or got, timeout=10)


def test_queries_from_a_separate_process(router: str, quality: Proc) -> None:
    grasp = {"mu": MU, "edges": 6, "rho": 1.0, "reference": [0, 0, 0], "contacts": true_contacts()}
    with Client(RIG, [router]) as c:
        with pytest.raises(QueryError, match="no metrics yet"):
            c.latest()
        remote = c.evaluate(grasp)
        assert remote["unit"]["q_lrw"] == pytest.approx(evaluate(grasp)["unit"]["q_lrw"], rel=1e-12)
        with pytest.raises(QueryError, match="mu"):
            c.evaluate({**grasp, "mu": -1})
        assert c.params(mu=0.3)["mu"] == 0.3
        with pytest.raises(QueryError, match="edges"):
            c.params(edges=2)
        with client(router) as session:
            fake = Fake(session)
            got: list[dict] = []
            c.subscribe(got.append)
            wait_for(lambda: fake.send(time.time()) or len(got) >= 5, timeout=20)
        latest = c.latest()
        assert latest["params"]["mu"] == 0.3
        history = c.history(n=3)
        assert len(history) == 3 and history[-1]["seq"] >= history[0]["seq"]
        since = history[0]["stamp"]
        assert all(m["stamp"] > since for m in c.history(n=100, since=since))
    # the same through the CLI, as a script would
    with Proc("-m", "common", "query", "quality/latest", "--rig", RIG, "--connect", router) as cli:
        cli.popen.wait(30)
        assert cli.popen.returncode == 0, cli.output()
        assert json.loads(cli.popen.stdout.read())["unit"]["q_lrw"] > 0  # type: ignore[union-attr]
    with Proc("-m", "common", "query", "quality/history?n=abc", "--rig", RIG, "--connect", router) as cli:
        cli.popen.wait(30)
        assert cli.popen.returncode == 1 and "n: expected an integer" in cli.output()


def test_joints_and_pose_are_taken_while_the_forces_are_silent(router: str, quality: Proc) -> None:
    """The worker waits in the forces channel; the other streams still reach status, status names
    the silent forces, and the service still stops at once."""
    with client(router) as session:
        fake = Fake(session)
        fake.start(5, 0.005)

        def forces_silent() -> dict | None:
            fake.send(time.time(), forces=False)
            status = query_map(session, f"graspq/{RIG}/quality/status", 1.0)[0]
            return status if "no data on forces" in status["detail"] else None

        status = wait_for(forces_silent, timeout=10)
        streams = status["streams"]
        assert streams["forces"]["last_received_s_ago"] > 1.0
        assert streams["joints"]["last_received_s_ago"] < 0.5
        assert streams["pose"]["last_received_s_ago"] < 0.5
        assert "joints" not in status["detail"] and "pose" not in status["detail"]
    started = time.monotonic()
    assert quality.stop() == 0, quality.output()
    assert time.monotonic() - started < 5.0


def test_queries_are_answered_while_a_set_takes_seconds(router: str, tmp_path: Path) -> None:
    """With the volume measure on four contacts a set takes seconds: a burst of force samples
    sent meanwhile overflows their channel, and the service must still answer queries (a FIFO
    channel would block Zenoh's receive thread until the set ends), then count what it missed."""
    config = tmp_path / "slow.yaml"
    settings = {"mu": MU, "max_rate": 1000, "measures": ["volume"], "contact": {"threshold": 0.2}}
    config.write_text(yaml.safe_dump(settings))
    four = {**FORCES, "ring": [1.0, 1.2, 0.8]}
    burst = 3 * CHANNEL  # force samples sent while the slow set runs: the channel keeps the newest
    with Proc("-m", "services.quality", "--connect", router, "--rig", RIG, "--config", str(config)) as proc:
        service_status(router, RIG, "quality")
        with client(router) as session, Client(RIG, [router]) as c:
            got: list[dict] = []
            c.subscribe(got.append)
            fake = Fake(session)
            fake.start(3, 0.003)
            t0 = time.time()
            fake.pubs["joints"].put(Joints(t0, fake.seq + 1, list(Q)).encode())
            fake.pubs["pose"].put(Pose(t0, fake.seq + 1, OBJ_POS, OBJ_QUAT).encode())
            fake.pubs["forces"].put(Forces(t0 + 0.001, fake.seq + 1, four).encode())
            time.sleep(0.3)  # the four-contact set has started
            seq = fake.seq + 1  # forces go on from the last one sent: any gap is a loss
            slowest = 0.0
            for k in range(burst):
                stamp = t0 + 0.3 + 1e-5 * k
                if k % 3 == 0:
                    fake.pubs["joints"].put(Joints(stamp, seq + 1, list(Q)).encode())
                    fake.pubs["pose"].put(Pose(stamp, seq + 1, OBJ_POS, OBJ_QUAT).encode())
                seq += 1
                fake.pubs["forces"].put(Forces(stamp + 0.001, seq, four).encode())
                if k % 500 == 499:
                    started = time.monotonic()
                    query_map(session, f"graspq/{RIG}/quality/status", 5.0)
                    slowest = max(slowest, time.monotonic() - started)

            def missed() -> dict | None:
                status = query_map(session, f"graspq/{RIG}/quality/status", 5.0)[0]
                return status if status["counters"]["dropped"].get("missing_forces", 0) > CHANNEL else None

            status = wait_for(missed, timeout=60)
            slow = wait_for(lambda: [m for m in got if len(m["contacts"]) == 4], timeout=60)[0]
        assert slow["compute_time"] > 1.0, slow["compute_time"]  # the test's premise
        assert slowest < min(1.0, slow["compute_time"] / 3), (slowest, slow["compute_time"])  # FIFO: the whole set
        assert status["counters"]["dropped"]["missing_forces"] <= burst
        assert proc.stop() == 0, proc.output()


def test_sigterm_ends_the_service_cleanly(router: str, quality: Proc) -> None:
    code = quality.stop()
    assert code == 0, quality.output()
    assert "quality stopped" in quality.output()
    with client(router) as session:
        assert wait_for(lambda: not list(session.liveliness().get(f"graspq/{RIG}/@alive/*", timeout=1.0)), 10)


def test_example_and_watch_run_against_a_live_service(router: str, quality: Proc) -> None:
    with client(router) as session:
        fake = Fake(session)
        with Client(RIG, [router]) as c:
            got: list[dict] = []
            c.subscribe(got.append)
            wait_for(lambda: fake.send(time.time()) or got, timeout=20)
        with Proc("examples/score_grasp.py", "--connect", router, "--rig", RIG) as example:
            for _ in range(100):  # keep the streams alive while the example runs (bounded)
                if example.popen.poll() is not None:
                    break
                fake.send(time.time())
                time.sleep(0.05)
            example.popen.wait(30)
            text = example.popen.stdout.read().decode() if example.popen.stdout else ""
        assert example.popen.returncode == 0, example.output()
        assert "equator grasp mu=0.5: Q_LRW=0.6000000" in text  # validation.md's reference value
        assert "live: Q_LRW=" in text
        with Proc("-m", "common", "watch", "--rig", RIG, "--connect", router, "--duration", "1.5") as watch:
            for _ in range(60):
                if watch.popen.poll() is not None:
                    break
                fake.send(time.time())
                time.sleep(0.05)
            watch.popen.wait(30)
            screen = watch.popen.stdout.read().decode() if watch.popen.stdout else ""
        assert watch.popen.returncode == 0, watch.output()
        assert "grasp quality" in screen and "index" in screen
