"""The quality service as a separate process, fed by fake publishers whose true contacts are known."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import yaml
import zenoh

from common.client import Client, QueryError
from common.geometry import invert, pose_matrix
from common.kinematics import HandModel
from common.messages import ENCODING, FINGERS, Forces, Joints, Pose
from common.service import Service
from common.session import ZenohOptions
from services.quality import evaluate
from services.quality.params import QualityParams
from services.quality.service import CHANNEL, FAIL_RUN, QualityConfig, QualityPipeline
from tests.helpers import Proc, client, query_map, service_status, status_when_up, wait_for

pytestmark = [pytest.mark.core, pytest.mark.timeout(90)]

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


def settings_file(tmp_path: Path, **overrides: Any) -> Path:
    """The test rig's quality settings with ``overrides``; the state file under ``tmp_path``."""
    settings = {
        "mu": MU,
        "max_age": 0.05,
        "max_rate": 200,
        "state_file": str(tmp_path / "state" / "quality.json"),
        "contact": {
            "dome_radius": RADIUS,
            "threshold": 0.2,
            "palm_in_tracker": {"position": PALM_POS, "orientation": PALM_QUAT},
        },
        **overrides,
    }
    config = tmp_path / "quality.yaml"
    config.write_text(yaml.safe_dump(settings))
    return config


@contextlib.contextmanager
def run_quality(router: str, tmp_path: Path, **overrides: Any) -> Iterator[Proc]:
    config = settings_file(tmp_path, **overrides)
    with Proc("-m", "services.quality", "--connect", router, "--rig", RIG, "--config", str(config)) as proc:
        with client(router) as session:
            try:
                wait_for(lambda: status_when_up(session, RIG, "quality"), timeout=60)
            except TimeoutError:
                raise TimeoutError(f"the quality service did not come up: {proc.output()}") from None
        yield proc


@pytest.fixture
def quality(router: str, tmp_path: Path) -> Iterator[Proc]:
    with run_quality(router, tmp_path) as proc:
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


def test_a_batch_of_grasps_in_one_query_each_scored_or_refused_alone(router: str, quality: Proc) -> None:
    base = {"mu": MU, "edges": 6, "rho": 1.0, "reference": [0, 0, 0], "contacts": true_contacts()}
    grasps = [{**base, "mu": mu} for mu in np.linspace(0.2, 0.9, 150)]
    grasps[7] = {**base, "edges": 2}  # one bad grasp among them
    with Client(RIG, [router]) as c:
        results = c.evaluate_batch(grasps, per_query=100)  # two queries
        assert len(results) == len(grasps)
        assert "edges" in results[7]["error"] and results[7]["error"].startswith("grasps[7]:")
        for k, (grasp, result) in enumerate(zip(grasps, results, strict=True)):
            if grasp is not grasps[7]:
                assert result == evaluate(grasp), (k, result)
        with pytest.raises(QueryError, match="at most 256"):
            c._one(c.keys.of("quality", "evaluate"), {"grasps": [{}] * 257}, 10.0)
        with pytest.raises(QueryError, match="unknown field 'mu'"):
            c._one(c.keys.of("quality", "evaluate"), {"grasps": [base], "mu": 0.3}, 10.0)
        with pytest.raises(ValueError, match="per_query"):
            c.evaluate_batch(grasps, per_query=0)
        status = c.status("quality")
    counters = status["counters"]
    assert counters["evaluated_grasps"] == 150 and counters["dropped"]["bad_evaluate_grasp"] == 1, counters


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
    settings = {"mu": MU, "max_rate": 0.2, "measures": ["volume"], "contact": {"threshold": 0.2}, "state_file": ""}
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
        assert "q_lrw" in screen  # the live view, or one plain line per update without a terminal


def status_of(session: zenoh.Session) -> dict[str, Any]:
    return query_map(session, f"graspq/{RIG}/quality/status", 2.0)[0]


def flowing(fake: Fake, got: list[dict[str, Any]], after: float, timeout: float = 20.0) -> list[dict[str, Any]]:
    """Send sets until metrics stamped after ``after`` (this clock) arrive; return them."""

    def newer() -> list[dict[str, Any]]:
        fake.send(time.time())
        time.sleep(0.005)
        return [m for m in got if m["stamp"] > after]

    return list(wait_for(newer, timeout=timeout, step=0.005))


@pytest.mark.parametrize("stream", ["joints", "forces", "pose"])
def test_a_stamp_an_hour_off_is_dropped_and_metrics_continue(router: str, quality: Proc, stream: str) -> None:
    """One sample stamped an hour ahead used to stop the metrics for good (forces: every later
    sample dropped as late; joints or pose: every set stale); now it is dropped on arrival."""
    only = {"joints": stream == "joints", "pose": stream == "pose", "forces": stream == "forces"}
    with client(router) as session, Client(RIG, [router]) as c:
        fake = Fake(session)
        got: list[dict[str, Any]] = []
        c.subscribe(got.append)
        flowing(fake, got, 0.0)
        for offset in (3600.0, -3600.0):
            fake.send(time.time() + offset, **only)
            flowing(fake, got, time.time() + 0.1)
        status = status_of(session)
    dropped = status["counters"]["dropped"]
    assert dropped.get(f"future_{stream}") == 1 and dropped.get(f"past_{stream}") == 1, dropped
    assert all(abs(m["stamp"] - time.time()) < 600 for m in got)  # no metrics at the bad stamps
    assert status["state"] == "running", status


def test_a_sender_clock_stepped_back_resumes_the_metrics(router: str, quality: Proc) -> None:
    """The sender's clock steps back 10 s (an NTP step): its samples are older than the ones held,
    so they were all refused as late until the clock caught up. A run of them restarts each
    stream instead, within a few samples."""
    with client(router) as session, Client(RIG, [router]) as c:
        fake = Fake(session)
        got: list[dict[str, Any]] = []
        c.subscribe(got.append)
        flowing(fake, got, 0.0)
        seq_at_step, started = fake.seq, time.monotonic()

        def resumed() -> list[dict[str, Any]]:
            fake.send(time.time() - 10.0)
            time.sleep(0.005)
            return [m for m in got if m["stamp"] < time.time() - 5.0]

        wait_for(resumed, timeout=30, step=0.005)
        took, sent = time.monotonic() - started, fake.seq - seq_at_step
        status = status_of(session)
    print(f"metrics resumed {took:.3f} s ({sent} sets sent) after the 10 s step back")
    assert sent < 800, (sent, took)  # waiting for the clock to catch up would take ~1,600 sets (10 s)
    counters = status["counters"]
    assert all(counters.get(f"clock_step_{s}", 0) >= 1 for s in ("joints", "forces", "pose")), counters
    assert counters["dropped"].get("late_forces", 0) < 20, counters["dropped"]


@pytest.mark.timeout(180)
@pytest.mark.parametrize("max_hold", [0.15, 0.05])
def test_a_late_stream_is_held_within_max_hold_and_the_set_says_so(
    router: str, tmp_path: Path, max_hold: float
) -> None:
    """Joints held for about 100 ms now and then (as a TCP retransmission holds a stream while the
    forces come on another link): within ``max_hold`` the newest joints are used and the set lists
    them in ``held``; beyond it the set is skipped as stale (``max_hold`` = ``max_age`` is the old
    behaviour: every set of the hold lost)."""
    with run_quality(router, tmp_path, max_hold=max_hold), client(router) as session, Client(RIG, [router]) as c:
        fake = Fake(session)
        got: list[dict[str, Any]] = []
        c.subscribe(got.append)
        flowing(fake, got, 0.0)
        start = len(got)
        for _ in range(5):
            held: list[tuple[float, int]] = []
            for k in range(40):
                t = time.time()
                if k == 20:  # the retransmission: the held joints arrive in a burst
                    for stamp, seq in held:
                        fake.pubs["joints"].put(Joints(stamp, seq, list(Q)).encode())
                hold = 10 <= k < 20
                fake.send(t, joints=not hold)
                if hold:
                    held.append((t, fake.seq))
                time.sleep(0.01)
        time.sleep(0.3)
        status = status_of(session)
    during = got[start:]
    with_held = [m for m in during if "joints" in m["held"]]
    for m in during:
        assert m["age"]["joints"] <= max_hold + 1e-9, m["age"]
        assert ("joints" in m["held"]) == (m["age"]["joints"] > 0.05), m["age"]
    print(f"max_hold {max_hold}: {len(during)} sets, {len(with_held)} with held joints")
    if max_hold > 0.1:
        assert with_held, "no set used the held joints"
    else:
        assert not with_held and status["counters"]["sets_skipped_stale"] > 0


def test_params_that_cannot_be_served_are_refused(router: str, quality: Proc) -> None:
    with Client(RIG, [router]) as c, client(router) as session:
        with pytest.raises(QueryError, match="volume with 64 edges"):
            c.params(edges=64, measures=["volume"])
        with pytest.raises(QueryError, match="max_rate 200"):
            c.params(measures=["volume"])
        session.put(f"graspq/{RIG}/quality/params", json.dumps({"edges": 64, "measures": ["volume"]}))

        def refused() -> dict[str, Any] | None:
            status = status_of(session)
            return status if status["counters"]["dropped"].get("refused_params", 0) >= 3 else None

        status = wait_for(refused, timeout=10)
        params = {k: v for k, v in c.params().items() if k != "uncertainty"}
        assert params == {"mu": MU, "edges": 6, "rho": 1.0, "measures": [], "shape": None}
    assert status["params"]["measures"] == [] and status["state"] != "error"


def test_sets_that_all_fail_make_the_state_say_why(router: str) -> None:
    """Params that fail every set (here given past the check that refuses them) must not leave
    the status saying ``running`` while no metrics come."""
    palm = pose_matrix(PALM_POS, PALM_QUAT)
    config = QualityConfig(
        rig=RIG,
        zenoh=ZenohOptions(mode="client", connect=[router]),
        params=QualityParams(edges=64, measures=("volume",)),
    )
    config.contact.palm_in_tracker = palm
    with Service("quality", config) as svc:
        pipeline = QualityPipeline(svc, config)
        pipeline._metrics_pub = svc.publisher(svc.keys.metrics)
        t = time.time()
        pipeline.joints.add(t, 1, np.asarray(Q))
        pipeline.pose.add(t, 1, np.asarray(OBJ_POS + OBJ_QUAT))
        svc.set_state("running")
        for k in range(FAIL_RUN):
            pipeline._score(Forces(t + 0.001 * (k + 1), k + 1, FORCES))
        status = svc.status()
        assert status["state"] == "error" and "every set fails" in status["detail"], status
        assert "volume" in status["detail"] and status["counters"]["dropped"]["quality_error"] == FAIL_RUN
        pipeline.params = QualityParams()
        pipeline._score(Forces(t + 0.02, FAIL_RUN + 1, FORCES))
        assert svc.state == "running" and svc.counters.get("published") == 1


def params_when_up(c: Client) -> dict[str, Any]:
    """The params, once the queryable is declared (status answers a moment before it)."""

    def answered() -> dict[str, Any] | None:
        try:
            return c.params(timeout=2.0)
        except QueryError as exc:
            if "no reply" not in str(exc):
                raise
            return None

    return dict(wait_for(answered, timeout=20))


SHAPE = {"kind": "box", "size": [0.045, 0.04, 0.03], "origin": [0.0, 0.0, -0.015]}


@pytest.mark.timeout(240)
def test_run_time_params_survive_a_restart(router: str, tmp_path: Path) -> None:
    state = tmp_path / "state" / "quality.json"
    with run_quality(router, tmp_path) as proc:
        with Client(RIG, [router]) as c:
            params_when_up(c)
            assert c.params(mu=0.3, edges=8, shape=SHAPE)["mu"] == 0.3
            with pytest.raises(QueryError, match=r"params: shape\.size: a box needs 3 positive numbers"):
                c.params(shape={**SHAPE, "size": [0.04, 0.03]})  # refused, the service keeps the last
        assert proc.stop() == 0, proc.output()
    saved = json.loads(state.read_text())
    assert saved["params"]["mu"] == 0.3 and saved["params"]["edges"] == 8
    assert [p.name for p in state.parent.iterdir()] == [state.name]  # no temporary file left
    with run_quality(router, tmp_path) as proc, Client(RIG, [router]) as c:
        params = {k: v for k, v in params_when_up(c).items() if k != "uncertainty"}
        assert params == {"mu": 0.3, "edges": 8, "rho": 1.0, "measures": [], "shape": SHAPE}
        assert c.status("quality")["params_source"] == f"state file {state}"
        assert "resumed the run-time params" in proc.output()
    state.write_text("{not json")  # a file this service did not write: named, and the config's used
    with run_quality(router, tmp_path) as proc, Client(RIG, [router]) as c:
        assert params_when_up(c)["mu"] == MU
        assert "saved params not used" in proc.output() and str(state) in proc.output()


def test_oversized_deep_and_odd_inputs_are_answered_and_counted(router: str, quality: Proc) -> None:
    """Nothing a client sends raises out of a callback: each bad input gets an error reply (a
    query) or is dropped (a put), and is counted under its own reason."""
    json_enc, msgpack_enc = zenoh.Encoding("application/json"), zenoh.Encoding(ENCODING)
    cases = [
        ("evaluate", "[" * 20_000 + "]" * 20_000, json_enc, "nested"),  # 40 KB, under the 64 KiB cap
        ("evaluate", b"\x81\x91\x01\x02", msgpack_enc, "not msgpack"),  # a map keyed by a list
        ("evaluate", b"x" * 70_000, json_enc, "limit"),
        ("params", msgpack.packb({b"mu": 0.3}, use_bin_type=True), msgpack_enc, "keys must be text"),
        ("params", '{"mu": ' + "[" * 1500 + "]" * 1500 + "}", json_enc, "nested"),
        ("params", b"x" * 5000, json_enc, "limit"),
    ]
    with client(router) as session:
        for name, payload, encoding, reason in cases:
            replies = list(session.get(f"graspq/{RIG}/quality/{name}", payload=payload, encoding=encoding, timeout=10))
            assert len(replies) == 1 and replies[0].err is not None, (name, reason)
            assert reason in replies[0].err.payload.to_string(), replies[0].err.payload.to_string()
        session.put(f"graspq/{RIG}/quality/params", "[" * 1500 + "]" * 1500, encoding=json_enc)
        fake = Fake(session)
        fake.raw("forces", Forces(time.time(), 1, FORCES, status={"x": "y" * 10_000}).encode())
        got: list[dict[str, Any]] = []
        with Client(RIG, [router]) as c:
            c.subscribe(got.append)
            flowing(fake, got, 0.0)

        def counted() -> dict[str, Any] | None:
            dropped = status_of(session)["counters"]["dropped"]
            return dropped if dropped.get("bad_params", 0) >= 3 and dropped.get("oversized_forces") else None

        dropped = wait_for(counted, timeout=10)
    assert dropped["bad_evaluate_request"] == 2 and dropped["oversized_evaluate"] == 1, dropped
    assert dropped["oversized_params_query"] == 1, dropped
    assert not [reason for reason in dropped if reason.startswith("callback_error")], dropped


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie counts as ended)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1][0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def test_the_band_comes_from_a_process_of_its_own_restarted_when_it_dies(router: str, quality: Proc) -> None:
    """The Monte Carlo blocks are computed in a child process (so they never hold the metrics'
    GIL): its pid is in the status, a killed child is started again and the blocks resume, and
    stopping the service ends it."""
    with client(router) as session:
        fake = Fake(session)
        got: list[dict[str, Any]] = []
        with Client(RIG, [router]) as c:
            c.subscribe(got.append)

            def block_after(t: float) -> dict[str, Any] | None:
                fake.send(time.time())
                time.sleep(0.005)
                return next((m for m in reversed(got) if "mc" in m and m["mc"]["stamp"] > t), None)

            first = wait_for(lambda: block_after(0.0), timeout=60)
            assert first["mc"]["n"] == 59 and first["mc"]["unit"]["q_lrw"]["q05"] <= first["unit"]["q_lrw"]
            band = status_of(session)["band"]
            assert band["pid"] is not None and band["pid"] != quality.pid and _alive(band["pid"])
            assert band["restarts"] == 0 and band["blocks"] >= 1
            os.kill(band["pid"], signal.SIGKILL)
            killed = time.time()
            try:
                wait_for(lambda: block_after(killed), timeout=60)
            except TimeoutError:
                now = status_of(session)
                raise AssertionError(
                    f"no block after the kill: {now['band']}, dropped {now['counters']['dropped']}"
                ) from None
            again = status_of(session)["band"]
            assert again["restarts"] == 1 and again["pid"] not in (None, band["pid"]) and _alive(again["pid"])
    assert quality.stop() == 0, quality.output()
    assert not _alive(again["pid"])


def test_a_killed_service_leaves_no_band_process(router: str, tmp_path: Path) -> None:
    with run_quality(router, tmp_path) as proc, client(router) as session:
        fake = Fake(session)
        pid = wait_for(lambda: fake.send(time.time()) or status_of(session)["band"]["pid"], timeout=30)
        os.kill(proc.pid, signal.SIGKILL)
        proc.popen.wait(10)
        assert wait_for(lambda: not _alive(pid), timeout=10)


def test_a_flood_of_evaluate_queries_stops_neither_the_metrics_nor_the_status(router: str, quality: Proc) -> None:
    """400 band-heavy evaluate queries at once (several seconds of work) used to fill the
    evaluate callback's queue, which blocked Zenoh's receive path: no metrics and no status for
    12 s. Now only the evaluate queries wait."""
    heavy = {
        "mu": 0.5,
        "edges": 6,
        "contacts": [
            {"position": [0.03, 0, 0], "force": [-1, 0, 0]},
            {"position": [-0.015, 0.026, 0], "force": [0.5, -0.866, 0]},
            {"position": [-0.015, -0.026, 0], "force": [0.5, 0.866, 0.1]},
        ],
        "uncertainty": {"samples": 300},
    }
    with client(router) as session:
        fake = Fake(session)
        got: list[float] = []
        stop = threading.Event()

        def feed() -> None:
            for _ in range(3000):  # at most 30 s
                if stop.wait(0.01):
                    return
                fake.send(time.time())

        with Client(RIG, [router]) as c:
            c.subscribe(lambda m: got.append(time.monotonic()))
            feeder = threading.Thread(target=feed, daemon=True)
            feeder.start()
            try:
                wait_for(lambda: len(got) > 10, timeout=20)
                payload = json.dumps(heavy).encode()
                pending = [
                    session.get(f"graspq/{RIG}/quality/evaluate", payload=payload, timeout=60) for _ in range(400)
                ]
                flood = time.monotonic()
                waits = []
                for _ in range(8):
                    asked = time.monotonic()
                    replies = list(session.get(f"graspq/{RIG}/quality/status", timeout=5.0))
                    waits.append((time.monotonic() - asked, len(replies)))
                    time.sleep(0.5)
                during = [t for t in got if t > flood]
                end = time.monotonic()
            finally:
                stop.set()
                feeder.join(5)
        del pending
    gaps = np.diff([flood, *during, end])
    assert len(during) > 0 and gaps.max() < 2.0, f"the metrics stopped for {gaps.max():.1f} s during the flood"
    assert all(n == 1 and took < 2.0 for took, n in waits), f"status (s, replies) during the flood: {waits}"
