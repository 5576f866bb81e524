"""``graspq hand --sim`` as a user runs it: a subprocess on a real Zenoh router."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest
import zenoh

from common.messages import Joints, unpack_map
from services.hand.control import MAX_PAYLOAD, TargetError, load_settings, parse_servo, parse_target
from tests.helpers import ROOT, Proc, client, query_map, service_status, start_router, wait_for

pytestmark = pytest.mark.timeout(90)

RIG = "handtest"
POSES = load_settings().poses


class Joiner:
    """Collects hand/joints and hand/target/result samples."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.joints: list[Joints] = []
        self.results: list[dict] = []
        session.declare_subscriber(f"graspq/{RIG}/hand/joints", self._joint)
        session.declare_subscriber(f"graspq/{RIG}/hand/target/result", self._result)

    def _joint(self, sample: zenoh.Sample) -> None:
        msg = Joints.decode(sample.payload.to_bytes())
        with self.lock:
            self.joints.append(msg)

    def _result(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.results.append(unpack_map(sample.payload.to_bytes()))

    def latest(self) -> Joints | None:
        with self.lock:
            return self.joints[-1] if self.joints else None


@pytest.fixture
def hand(router: str) -> Iterator[Proc]:
    with Proc("-m", "services.hand", "--sim", "--connect", router, "--rig", RIG) as proc:
        service_status(router, RIG, "hand")
        yield proc


def test_publishes_joints_on_the_hand_clock(router: str, hand: Proc) -> None:
    with client(router) as session:
        j = Joiner(session)
        wait_for(lambda: len(j.joints) >= 300, timeout=20)
        with j.lock:
            msgs = list(j.joints[:300])
    seqs = np.array([m.seq for m in msgs])
    assert np.all(np.diff(seqs) >= 1)
    assert np.count_nonzero(np.diff(seqs) == 1) >= 0.9 * (len(seqs) - 1)
    # one message per complete set: stamps step by the 3 ms period of the hand's own clock
    steps = np.diff([m.stamp for m in msgs])
    assert 0.002 < float(np.median(steps)) < 0.0045
    assert len(msgs[-1].position) == 16 and msgs[-1].temperature is not None
    assert msgs[-1].status is not None and "throttling" in msgs[-1].status
    status = service_status(router, RIG, "hand")
    assert status["state"] == "running"
    assert status["device"]["side"] == "right" and status["device"]["sim"] is True
    assert status["counters"]["published"] > 0


def test_follows_targets_and_refuses_malformed_ones(router: str, hand: Proc) -> None:
    with client(router) as session:
        j = Joiner(session)
        wait_for(j.latest, timeout=10)
        session.put(f"graspq/{RIG}/hand/servo", "on")
        session.put(f"graspq/{RIG}/hand/target", msgpack.packb({"pose": "pinch"}))
        target = POSES["pinch"]

        def arrived() -> bool:
            last = j.latest()
            return last is not None and float(np.max(np.abs(np.array(last.position) - target))) < 0.02

        wait_for(arrived, timeout=20)
        session.put(f"graspq/{RIG}/hand/target", msgpack.packb([0.1] * 15))
        wait_for(lambda: any(not r["accepted"] for r in j.results), timeout=10)
        refused = next(r for r in j.results if not r["accepted"])
        assert "16 angles" in refused["reason"]
        session.put(f"graspq/{RIG}/hand/target", b"[9, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.5, 0, 0, 0]")
        wait_for(lambda: any(r["clamped"] for r in j.results), timeout=10)
        clamped = next(r for r in j.results if r["clamped"])
        assert clamped["accepted"] and clamped["clamped"] == [0] and clamped["position"][0] == 0.47
    status = service_status(router, RIG, "hand")
    assert status["counters"]["dropped"]["bad_target"] == 1
    assert status["control"]["servo"] is True


def servo_on_in_joints(j: Joiner) -> bool:
    return bool((m := j.latest()) is not None and m.status and m.status.get("servo"))


def test_losing_the_router_past_the_grace_turns_the_servo_off() -> None:
    proc, endpoint = start_router()
    with (
        proc,
        Proc("-m", "services.hand", "--sim", "--connect", endpoint, "--rig", RIG, "--router-loss", "0.5") as hand,
    ):
        service_status(endpoint, RIG, "hand")
        with client(endpoint) as session:
            j = Joiner(session)
            wait_for(j.latest, timeout=10)  # the session knows the routes before it puts
            session.put(f"graspq/{RIG}/hand/servo", "on")
            wait_for(lambda: servo_on_in_joints(j), timeout=10)
        proc.stop()
        wait_for(lambda: "servo off" in hand.output() and "no Zenoh router for" in hand.output(), timeout=15)
        assert hand.popen.poll() is None  # the service lives on
        again, _ = start_router(int(endpoint.rsplit(":", 1)[1]))
        with again:  # the client reconnects: the servo stayed off, and status says why
            status = service_status(endpoint, RIG, "hand", timeout=30)
            assert status["control"]["servo"] is False
            assert status["control"]["servo_reason"].startswith("router lost")
            assert status["counters"]["servo_off_router_lost"] == 1
            assert status["state"] == "degraded" and "servo off after router lost" in status["detail"]
            with client(endpoint) as session:  # a servo put clears the fault
                session.put(f"graspq/{RIG}/hand/servo", "on")
                wait_for(lambda: service_status(endpoint, RIG, "hand")["state"] == "running", timeout=15)


def test_a_router_restart_within_the_grace_keeps_the_grasp() -> None:
    proc, endpoint = start_router()
    port = int(endpoint.rsplit(":", 1)[1])
    with Proc("-m", "services.hand", "--sim", "--connect", endpoint, "--rig", RIG) as hand:  # default grace
        with proc:
            wait_for(lambda: service_status(endpoint, RIG, "hand")["state"] == "running", timeout=30)
            assert service_status(endpoint, RIG, "hand")["liveness"]["router_grace_s"] == 10.0
            with client(endpoint) as session:
                j = Joiner(session)
                wait_for(j.latest, timeout=10)
                session.put(f"graspq/{RIG}/hand/servo", "on")
                session.put(f"graspq/{RIG}/hand/target", "pinch")
                wait_for(lambda: servo_on_in_joints(j), timeout=10)
        wait_for(lambda: "holding the target" in hand.output(), timeout=15)
        again, _ = start_router(port)
        with again:
            status = wait_for(lambda: (s := service_status(endpoint, RIG, "hand", 30))["liveness"]["router"] and s, 30)
            assert status["counters"]["router_lost"] == 1
            assert "servo_off_router_lost" not in status["counters"]
            assert status["control"]["servo"] is True and status["control"]["fault"] is None
            assert 0 < status["liveness"]["last_outage_s"] < 10.0
            wait_for(lambda: service_status(endpoint, RIG, "hand")["state"] == "running", timeout=15)
            with client(endpoint) as session:  # the grasp goes on to where the target put it
                j = Joiner(session)
                wait_for(j.latest, timeout=10)

                def at_pinch() -> bool:
                    last = j.latest()
                    assert last is not None and last.status is not None and last.status["servo"] is True
                    return float(np.max(np.abs(np.array(last.position) - POSES["pinch"]))) < 0.05

                # on a quiet host the router is back before the set-point ramp reaches the pose
                wait_for(at_pinch, timeout=15)


def test_a_flood_and_an_oversized_payload_leave_the_hand_holding(router: str) -> None:
    args = ["--sim", "--connect", router, "--rig", RIG, "--watchdog-periods", "50"]
    with Proc("-m", "services.hand", *args), client(router) as session:
        service_status(router, RIG, "hand")
        j = Joiner(session)
        wait_for(j.latest, timeout=10)
        session.put(f"graspq/{RIG}/hand/servo", "on")
        wait_for(lambda: servo_on_in_joints(j), timeout=10)
        block = zenoh.CongestionControl.BLOCK  # a put that big is otherwise dropped on the way
        session.put(f"graspq/{RIG}/hand/target", b"[" + b"0, " * (4 << 20) + b"0]", congestion_control=block)
        session.put(f"graspq/{RIG}/hand/servo", b"x" * (1 << 20), congestion_control=block)  # 12 MiB, 1 MiB
        pub = session.declare_publisher(f"graspq/{RIG}/hand/target")
        with j.lock:
            before = len(j.joints)
        sent, answered, end = 0, 0, time.monotonic() + 3.0
        while time.monotonic() < end:
            pub.put(json.dumps([0.001 * (sent % 100)] * 12 + [0.4, 0.0, 0.0, 0.0]))
            sent += 1
            if sent % 5000 == 0:  # status answers during the flood
                answered += len(query_map(session, f"graspq/{RIG}/hand/status", timeout=10))
        pub.put("pinch")  # the latest target wins
        target = POSES["pinch"]
        wait_for(lambda: (m := j.latest()) is not None and np.max(np.abs(np.array(m.position) - target)) < 0.02, 20)
        with j.lock:
            during = len(j.joints) - before
        status = service_status(router, RIG, "hand")
    counters = status["counters"]
    assert answered == sent // 5000
    assert during > 0  # the joints kept coming
    assert status["control"]["servo"] is True and status["state"] == "running"
    assert "can_watchdog" not in counters
    assert counters["dropped"]["oversized_target"] == 1 and counters["dropped"]["oversized_servo"] == 1
    assert counters["dropped"]["rate_limited_target"] > 0
    assert counters["targets"] + counters["dropped"]["rate_limited_target"] <= sent + 1  # zenoh may drop some too
    print(f"flood: {sent} targets in 3 s, {counters['targets']} served, {during} joint sets published")


def test_runs_unchanged_against_the_slcan_simulator_process(router: str) -> None:
    with Proc("-m", "services.hand.simulator", "--slcan", "--left") as sim:
        path = sim.readline(timeout=15)
        args = ["--interface", "slcan", "--channel", path, "--connect", router, "--rig", RIG]
        with Proc("-m", "services.hand", *args) as hand, client(router) as session:
            j = Joiner(session)
            wait_for(lambda: len(j.joints) >= 50, timeout=20)
            status = service_status(router, RIG, "hand")
            assert status["state"] == "running" and status["device"]["side"] == "left"
            assert status["device"]["interface"] == "slcan"
            assert hand.stop() == 0


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"[" * 2000 + b"]" * 2000, "nested too deep"),
        (b"\x81\x91\x01\x02", "neither msgpack"),  # a msgpack map keyed by a list
        (b"0" * (MAX_PAYLOAD + 1), f"over the {MAX_PAYLOAD}-byte limit"),
        (b"\x00" * (10 << 20), f"over the {MAX_PAYLOAD}-byte limit"),
    ],
)
def test_payloads_that_cannot_be_decoded_are_refused_with_a_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(TargetError, match=reason):
        parse_target(payload, POSES)
    with pytest.raises(TargetError):
        parse_servo(payload)


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--poses", "/nonexistent/hand.yaml"], "--poses"),
        (["--interface", "bogus"], "--interface"),
        (["--bitrate", "500000"], "--bitrate"),
        (["--device-id", "4"], "--device-id"),
        (["--command-rate", "0"], "--command-rate"),
        (["--router-loss", "0"], "--router-loss"),
    ],
)
def test_bad_flags_exit_2_with_one_sentence(args: list[str], field: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "services.hand", *args], cwd=ROOT, capture_output=True, text=True, timeout=30
    )
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0]


def test_the_can_backends_offered_are_python_cans() -> None:
    """Every ``--interface`` graspq accepts is one python-can has, and its IP-multicast one is not."""
    import can

    from services.hand.service import INTERFACES

    assert "slcan" in INTERFACES and "socketcan" in INTERFACES and "virtual" in INTERFACES
    assert set(INTERFACES) <= can.interfaces.VALID_INTERFACES
    assert not any("multicast" in name for name in INTERFACES)
    # what is left out of python-can's list is its IP-multicast backend and nothing else
    assert all("multicast" in name for name in can.interfaces.VALID_INTERFACES - set(INTERFACES))
