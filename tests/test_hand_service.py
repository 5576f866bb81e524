"""``graspq hand --sim`` as a user runs it: a subprocess on a real Zenoh router."""

from __future__ import annotations

import subprocess
import sys
import threading
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest
import zenoh

from common.messages import Joints, unpack_map
from services.hand.control import load_settings
from tests.helpers import ROOT, Proc, client, service_status, start_router, wait_for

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


def test_losing_the_router_turns_the_servo_off() -> None:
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
            wait_for(lambda: (m := j.latest()) is not None and m.status and m.status.get("servo"), timeout=10)
        proc.stop()
        wait_for(lambda: "no Zenoh router" in hand.output(), timeout=15)
        assert hand.popen.poll() is None  # the service lives on
        again, _ = start_router(int(endpoint.rsplit(":", 1)[1]))
        with again:  # the client reconnects: the servo stayed off
            status = service_status(endpoint, RIG, "hand", timeout=30)
            assert status["control"]["servo"] is False
            assert status["control"]["servo_reason"] == "router lost"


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
    ("args", "field"),
    [
        (["--poses", "/nonexistent/hand.yaml"], "--poses"),
        (["--interface", "bogus"], "--interface"),
        (["--bitrate", "500000"], "--bitrate"),
        (["--device-id", "4"], "--device-id"),
    ],
)
def test_bad_flags_exit_2_with_one_sentence(args: list[str], field: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "services.hand", *args], cwd=ROOT, capture_output=True, text=True, timeout=30
    )
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0]
