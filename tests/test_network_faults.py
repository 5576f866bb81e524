"""Faults a lab's network and clocks make (issue 16), on the whole rig on loopback: the router killed
and restarted with a grasp held, a sample stamped an hour ahead on each stream, and params the
quality service cannot serve."""

from __future__ import annotations

import functools
import math
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from common.messages import ENCODING, FINGERS, Forces, Joints, Pose, pack, unpack_map
from services.hand.control import load_settings
from tests.helpers import client, port_open, query_map, service_status, wait_for
from tests.netlab import DEVICES, LoopbackRig, MetricsLog, answers

pytestmark = [pytest.mark.core, pytest.mark.timeout(240)]

RIG = "faults"
POSE = "pinch"
#: the issue's bound: metrics again this soon after the router is back
RESUME_S = 3.0
OUTAGE_S = 2.5  # longer than the hand's old 2 s router-loss cut-off, well inside a 10 s grace


def all_up(rig: LoopbackRig) -> None:
    with client(rig.endpoint) as session:
        for name in (*DEVICES, "quality"):
            wait_for(functools.partial(answers, session, rig.rig, name), timeout=90, step=0.5)


def at_pose(session: zenoh.Session, rig: str, target: np.ndarray, timeout: float) -> dict[str, Any]:
    """Wait for a hand/joints sample at ``target`` (within 0.03 rad); return its status map."""
    found: list[dict[str, Any]] = []
    last: list[tuple[float, dict[str, Any]]] = []  # the newest sample's distance from the target, status

    def on(sample: zenoh.Sample) -> None:
        msg = Joints.decode(sample.payload.to_bytes())
        off = float(np.max(np.abs(np.asarray(msg.position) - target)))
        last[:] = [(off, dict(msg.status or {}))]
        if off < 0.03:
            found.append(dict(msg.status or {}))

    sub = session.declare_subscriber(f"graspq/{rig}/hand/joints", on)
    try:
        wait_for(lambda: found, timeout=timeout)
    except TimeoutError:
        hand = query_map(session, f"graspq/{rig}/hand/status")[0]
        raise AssertionError(
            f"the hand was not at the pose within {timeout} s: newest joints (max error rad, status) {last}; "
            f"hand state {hand.get('state')} ({hand.get('detail')}), control {hand.get('control')}"
        ) from None
    finally:
        sub.undeclare()
    return found[-1]


@pytest.fixture
def state_dir(tmp_path: Path) -> str:
    path = tmp_path / "state"
    path.mkdir()
    return str(path)


def test_a_router_restart_keeps_the_grasp_and_the_metrics_resume(state_dir: str) -> None:
    # the simulated hand's 30 ms watchdog trips on a host this busy (a fault the test is not
    # about: it would turn the servo off too); 50 periods keep it for CPU stalls of 150 ms
    rig = LoopbackRig("faultsr", state_dir, hand_args=("--watchdog-periods", "50"))
    try:
        all_up(rig)
        target = np.asarray(load_settings().poses[POSE])
        with client(rig.endpoint) as session:
            metrics = MetricsLog(session, rig.rig)
            wait_for(lambda: metrics.count() > 10, timeout=60)
            session.put(f"graspq/{rig.rig}/hand/servo", "on")
            session.put(f"graspq/{rig.rig}/hand/target", msgpack.packb({"pose": POSE}))
            held = at_pose(session, rig.rig, target, timeout=30)
            assert held.get("servo") is True, held
        os.kill(rig.router.pid, signal.SIGKILL)  # the router dies; the services' sessions lose it
        rig.router.popen.wait(10)
        rig.router.__exit__(None, None, None)
        time.sleep(OUTAGE_S)
        assert not port_open(rig.port)
        rig.restart_router()
        back = time.monotonic()
        with client(rig.endpoint) as session:
            metrics = MetricsLog(session, rig.rig)
            wait_for(lambda: metrics.count() > 0, timeout=60)
            resumed = metrics.times[0] - back
            # the grasp was kept: the servo never went off (only a put turns it on again)
            status = at_pose(session, rig.rig, target, timeout=10)
            hand = query_map(session, f"graspq/{rig.rig}/hand/status")[0]
            why = {k: hand["control"].get(k) for k in ("servo", "servo_reason", "fault")}
            assert status.get("servo") is True, f"servo went off during a {OUTAGE_S} s outage: {why}"
            assert hand["control"]["servo"] is True, why
        assert resumed <= RESUME_S, f"metrics resumed {resumed:.2f} s after the router came back"
    finally:
        logs = rig.logs()
        rig.close()
    assert "Traceback" not in logs, logs


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LoopbackRig]:
    state = tmp_path_factory.mktemp("state")
    running = LoopbackRig(RIG, str(state))
    try:
        all_up(running)
        yield running
    finally:
        running.close()


def quality_status(rig: LoopbackRig) -> dict[str, Any]:
    return service_status(rig.endpoint, rig.rig, "quality", timeout=15)


def newest_seq(session: zenoh.Session, key: str) -> int:
    """The seq of the next sample the real publisher of ``key`` sends."""
    seqs: list[int] = []
    sub = session.declare_subscriber(key, lambda s: seqs.append(int(unpack_map(s.payload.to_bytes())["seq"])))
    try:
        wait_for(lambda: seqs, timeout=10)
    finally:
        sub.undeclare()
    return seqs[-1] + 1


def ahead(stream: str, stamp: float, seq: int) -> bytes:
    """A well-formed sample of ``stream`` stamped ``stamp`` (an hour ahead)."""
    if stream == "forces":
        return Forces(stamp, seq, {f: [0.0, 0.0, 0.0] for f in FINGERS}).encode()
    if stream == "joints":
        return Joints(stamp, seq, [0.0] * 16).encode()
    return Pose(stamp, seq, [0.0, 0.0, 0.3], [1.0, 0.0, 0.0, 0.0]).encode()


@pytest.mark.parametrize(
    ("stream", "key"), [("forces", "tactile/forces"), ("joints", "hand/joints"), ("pose", "tracker/pose")]
)
def test_a_stamp_an_hour_ahead_does_not_stop_the_metrics(rig: LoopbackRig, stream: str, key: str) -> None:
    full = f"graspq/{rig.rig}/{key}"
    with client(rig.endpoint) as session:
        metrics = MetricsLog(session, rig.rig)
        wait_for(lambda: metrics.count() > 10, timeout=60)
        before = metrics.rate(3.0)
        assert before > 10, f"the rig publishes {before:.1f} Hz of metrics before the fault"
        dropped_before = quality_status(rig)["counters"]["dropped"]
        pub = session.declare_publisher(full, encoding=zenoh.Encoding(ENCODING))
        pub.put(ahead(stream, time.time() + 3600.0, newest_seq(session, full)))
        time.sleep(1.0)
        after = metrics.rate(3.0)
        during = quality_status(rig)  # says which stream held the metrics up, if any
        # running again within seconds (a busy host can make a stream stale for a moment: that
        # passes; the bug was a state that never came back, with ages an hour off)
        states: list[dict[str, Any]] = []

        def running() -> bool:
            states.append(quality_status(rig))
            return states[-1]["state"] == "running"

        try:
            wait_for(running, timeout=15, step=0.2)
        except TimeoutError:
            pytest.fail(f"quality not running 15 s after the sample: {states[-1]['state']}: {states[-1]['detail']}")
        status = states[-1]
    assert after >= 0.5 * before, (
        f"metrics {before:.1f} Hz before, {after:.1f} Hz after one {stream} sample an hour ahead; quality then"
        f" {during['state']}: {during['detail']}; dropped {during['counters']['dropped']}"
    )
    dropped = status["counters"]["dropped"]
    grown = {r: n - dropped_before.get(r, 0) for r, n in dropped.items() if n > dropped_before.get(r, 0)}
    assert any("future" in r for r in grown), (
        f"the sample from the future was not counted under its own reason: {grown}"
    )
    for age in (status.get("streams") or {}).values():  # no age "-3599 s old" in the status
        value = (age or {}).get("age_at_last_set")
        assert value is None or abs(value) < 60, status["streams"]


def test_params_that_stop_the_metrics_are_refused_or_named(rig: LoopbackRig) -> None:
    key = f"graspq/{rig.rig}/quality/params"
    bad = {"edges": 64, "measures": ["volume"]}
    with client(rig.endpoint) as session:
        metrics = MetricsLog(session, rig.rig)
        wait_for(lambda: metrics.count() > 10, timeout=60)
        before = metrics.rate(2.0)
        original = query_map(session, key)[0]
        replies = list(session.get(key, payload=pack(bad), encoding=zenoh.Encoding(ENCODING), timeout=10))
        assert replies, "quality/params got no reply"
        try:
            if replies[0].ok is None:  # refused, with a reason
                reason = replies[0].err.payload.to_string() if replies[0].err else ""
                assert reason.strip(), "an empty error reply"
                assert query_map(session, key)[0] == original  # and not applied
                return
            # accepted: metrics at the rate, or a status that is not running and says why
            time.sleep(1.0)
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                rate = metrics.rate(2.0)
                status = quality_status(rig)
                if status["state"] != "running":
                    assert status["detail"], status
                    return
                if rate >= 0.5 * before:
                    return  # served at the rate after all
            pytest.fail(f"params {bad} accepted: status still 'running' with metrics at {rate:.1f} Hz")
        finally:  # the rig goes on with the params it had
            session.get(key, payload=pack({k: original[k] for k in ("mu", "edges", "rho", "measures")}),
                        encoding=zenoh.Encoding(ENCODING), timeout=10)  # fmt: skip


def test_the_rig_recovers_after_the_faults(rig: LoopbackRig) -> None:
    """After every fault above: each service up and metrics at the rate again."""
    with client(rig.endpoint) as session:
        metrics = MetricsLog(session, rig.rig)
        wait_for(lambda: metrics.count() > 10, timeout=60)
        rate = metrics.rate(3.0)
        last = metrics.last
    assert rate > 10 and last is not None and math.isfinite(float(last["stamp"]))
    for name, proc in rig.procs.items():
        assert proc.popen.poll() is None, f"{name} exited: {proc.output()[-2000:]}"
        assert service_status(rig.endpoint, rig.rig, name)["state"] != "error", name
