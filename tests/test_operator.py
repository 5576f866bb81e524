"""The operator's waits follow the world's clock, from a real truth stream through a router; the
monitor and the judge of a hold window; the world's pace."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh

from common.keys import Keys
from common.messages import Metrics, pack
from common.service import Service, ServiceConfig
from common.session import ZenohOptions
from services.world import operator as op
from services.world.health import Monitor, judge
from services.world.operator import GraspRecord, Operator
from services.world.scenario import load as load_scenario
from services.world.world import Pace
from tests.helpers import ROOT, client, wait_for

pytestmark = pytest.mark.timeout(60)
RIG = "optest"


class Truth:
    """Publishes ``sim/truth`` every 10 ms with a clock that runs ``rate`` times the wall's."""

    def __init__(self, session: zenoh.Session, rate: float) -> None:
        self.pub = session.declare_publisher(Keys(RIG).of("sim", "truth"))
        self.rate = rate
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        clock, seq = 0.0, 0
        while not self.stop.wait(0.01) and seq < 10_000:
            seq += 1
            clock += self.rate * 0.01
            self.pub.put(pack({"v": 1, "stamp": time.time(), "seq": seq, "contacts": [], "clock": clock}))


@pytest.fixture
def world(router: str) -> Iterator[tuple[zenoh.Session, Operator]]:
    with client(router) as session:
        operator = Operator(session, Keys(RIG), load_scenario(ROOT / "config/scenarios/paper.yaml"))
        yield session, operator
        operator.collector.close()


def sleep(seconds: float) -> bool:
    time.sleep(seconds)
    return False


def run_truth(session: zenoh.Session, operator: Operator, rate: float) -> Truth:
    truth = Truth(session, rate)
    truth.thread.start()
    deadline = time.monotonic() + 10
    while operator.collector.clock is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert operator.collector.clock is not None
    return truth


def test_a_slow_world_clock_lengthens_the_wait(world: tuple[zenoh.Session, Operator]) -> None:
    session, operator = world
    truth = run_truth(session, operator, rate=0.4)
    try:
        start, began = operator.collector.clock, time.monotonic()
        assert operator.wait_world(sleep, 0.4) is False
        waited = time.monotonic() - began
        assert operator.collector.clock is not None and start is not None
        assert operator.collector.clock - start >= 0.4
        assert waited >= 0.9  # 0.4 s of a clock at 0.4 of the wall's rate is a second of wall time
    finally:
        truth.stop.set()
        truth.thread.join(5)


def test_a_stalled_world_clock_stops_the_run(
    world: tuple[zenoh.Session, Operator], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(op, "STALL_SLACK", 0.5)
    session, operator = world
    truth = run_truth(session, operator, rate=0.0)
    try:
        with pytest.raises(RuntimeError, match=r"clock advanced 0\.00 s"):
            operator.wait_world(sleep, 0.1)
    finally:
        truth.stop.set()
        truth.thread.join(5)


def test_without_a_world_clock_the_wall_clock_counts(world: tuple[zenoh.Session, Operator]) -> None:
    _, operator = world
    began = time.monotonic()
    assert operator.wait_world(sleep, 0.2) is False
    assert time.monotonic() - began < 5.0  # no truth stream: no wait for a clock that never comes
    aborted: list[float] = []
    assert operator.wait_world(lambda s: aborted.append(s) or True, 0.2) is True
    assert aborted == [0.2]


def test_a_window_keeps_the_metrics_stamped_inside_it_late_ones_too(world: tuple[zenoh.Session, Operator]) -> None:
    """Counted by stamp, as graspq report counts the recording: a set stamped before the window
    is not the hold's though it arrives inside it; one stamped inside that arrives just after the
    close is, and one that arrives later than ``LATE_SETS_S`` is not."""
    session, operator = world
    pub = session.declare_publisher(Keys(RIG).metrics)
    seq = iter(range(1, 100))

    def put(stamp: float) -> None:
        message = Metrics(stamp, next(seq), {"unit": {"q_lrw": stamp, "q_lrw_sum": 0.0, "force_closure": True}})
        pub.put(message.encode())

    def arrived(n: int) -> None:
        wait_for(lambda: (operator.collector.latest or {}).get("seq") == n, timeout=10)

    record = GraspRecord(load_scenario(ROOT / "config/scenarios/paper.yaml").grasps[0], 0.4)
    before = time.time()
    operator.collector.open(record)
    assert record.opened_at is not None and before <= record.opened_at <= time.time()
    put(record.opened_at - 0.05)  # measured before the hold, delivered inside it
    put(time.time())
    arrived(2)
    operator.collector.open(None)
    assert record.closed_at is not None
    put(record.closed_at - 0.01)  # measured inside, delivered after the close
    put(record.closed_at + 0.01)  # measured after the close
    arrived(4)
    assert record.closed is not None
    time.sleep(max(0.0, record.closed + op.LATE_SETS_S + 0.1 - time.monotonic()))
    put(record.closed_at - 0.02)  # inside, but delivered after the grace
    arrived(5)
    assert [m["seq"] for m in record.metrics] == [2, 3]
    pub.undeclare()


def record_of(stamps: list[float], truth: list[dict[str, Any]] | None = None) -> GraspRecord:
    """A hold window from 0 to 1 s with metrics stamped ``stamps`` and the grasp's fingers held."""
    scenario = load_scenario(ROOT / "config/scenarios/paper.yaml")
    grasp = scenario.grasps[0]
    held = {"in_contact": dict.fromkeys(grasp.fingers, True), "pace": 1.0, "behind": False}
    record = GraspRecord(grasp, 0.4, complete=True, opened=0.0, closed=1.0, opened_at=0.0, closed_at=1.0)
    record.metrics = [{"stamp": t} for t in stamps]
    record.truth = truth if truth is not None else [held] * 100
    record.truth_times = [i / 100 for i in range(len(record.truth))]
    return record


def test_a_full_window_is_valid_and_each_gap_shortfall_or_lag_is_not() -> None:
    steady = [i / 100 for i in range(100)]
    assert judge(record_of(steady), expected_rate=100.0) == []
    gap = [t for t in steady if not 0.2 < t < 0.9]
    record = record_of(gap)
    record.stale_details = ["pose stale (0.4 s old)", "pose stale (0.6 s old)", "joints stale (0.01 s old)"]
    problems = judge(record, expected_rate=100.0)
    expected = [("stale", "tracker"), ("stale", "hand"), ("few", "quality")]  # the most named stream first
    assert [(p.kind, p.service) for p in problems] == expected
    assert problems[0].text.startswith("no metrics for 0.7 s (quality: pose stale (0.6 s old))")
    behind = [{**t, "pace": 0.2, "behind": True} for t in record_of(steady).truth]
    assert [p.kind for p in judge(record_of(steady, behind), 100.0)] == ["behind"]
    loose = [{**t, "in_contact": {}} for t in record_of(steady).truth]
    assert [p.kind for p in judge(record_of(steady, loose), 100.0)] == ["held"]
    refused = record_of(steady)
    refused.metrics = [{"stamp": t, "fingers": {"index": "contact", "middle": "outside_valid_region"}} for t in steady]
    problems = judge(refused, 100.0)
    assert [(p.kind, p.service) for p in problems] == [("sensor", "tactile")]
    assert problems[0].text == "the middle sensor was outside valid region in 100 of 100 sets"


def test_the_pace_is_simulated_seconds_per_wall_second() -> None:
    pace = Pace(window=0.5)
    assert pace.update(0.0, 0.0) == 1.0  # too little history to say
    rates = [pace.update(0.01 * i, 0.003 * i) for i in range(1, 200)]
    assert rates[-1] == pytest.approx(0.3)


def test_the_monitor_sees_a_degraded_service_a_restart_and_a_servo_off(router: str) -> None:
    """Real services' status queryables through the router; the monitor polls them."""
    config = ServiceConfig(rig=RIG, zenoh=ZenohOptions(connect=[router]), log_level="WARNING")
    record = record_of([])
    with client(router) as session:
        monitor = Monitor(session, Keys(RIG), ("tactile", "hand"))
        try:
            with Service("tactile", config) as tactile:
                tactile.set_state("running")
                wait_for(lambda: "tactile" in monitor.status, timeout=20)
                monitor.open(record)
                tactile.set_state("degraded", "port 0 lost")
                wait_for(lambda: any(p.kind == "fault" for p in record.problems), timeout=20)
            with Service("tactile", config) as again:  # same name, new uptime: a restart
                again.set_state("running")
                wait_for(lambda: any(p.kind == "restarted" for p in record.problems), timeout=20)
            with Service("hand", config) as hand:
                hand.set_state("running")
                hand.add_status("control", lambda: {"servo": False, "servo_reason": "fault"})
                wait_for(lambda: any(p.service == "hand" for p in record.problems), timeout=20)
            monitor.open(None)
        finally:
            monitor.close()
    texts = [p.text for p in record.problems]
    assert "tactile degraded: port 0 lost" in texts
    assert "the hand's servo was off (fault)" in texts
    assert "tactile" in monitor.died  # a restart counts as a death for the exit code


def test_a_holds_band_is_the_mean_over_its_distinct_monte_carlo_blocks() -> None:
    from services.world.operator import band_summary
    from services.world.results import band_cell, markdown, p_fc_cell

    def block(seq: int, q05: float, mean: float, std: float, p: float) -> dict[str, Any]:
        stats = {"n": 59, "mean": mean, "std": std, "q05": q05, "p_fc": p, "p_fc_low": p - 0.1, "p_fc_high": 1.0}
        return {"n": 59, "seq": seq, "unit": {"q_lrw": stats, "q_lrw_sum": stats}, "measured": None}

    first, second = block(1, 0.08, 0.1, 0.01, 0.9), block(2, 0.06, 0.09, 0.02, 1.0)
    sets = [
        {"unit": {"q_lrw": 0.1, "q_lrw_lo": lo}, "mc": b} for lo, b in ((0.05, first), (0.07, first), (0.06, second))
    ]
    out = band_summary(sets)
    assert out["unit.q_lrw_lo"]["mean"] == pytest.approx(0.06)
    band = out["band.unit.q_lrw"]
    assert band["blocks"] == 2  # the first block came with two sets: counted once
    assert band["q05"] == pytest.approx(0.07) and band["upper"] == pytest.approx((0.12 + 0.13) / 2)
    assert out["p_fc.unit"] == pytest.approx(0.95)
    assert out["band.measured.q_lrw"] is None and out["p_fc.measured"] is None  # not carried: none
    row = {"valid": True, "unit.q_lrw": {"mean": 0.1, "std": 0.01}, **out}
    assert band_cell(row, "unit.q_lrw").endswith("[0.07000, 0.12500]") and p_fc_cell(row) == "95%"
    assert band_summary([{"unit": {"q_lrw": 0.1}}])["band.unit.q_lrw"] is None
    invalid = {**row, "valid": False}
    assert band_cell(invalid, "unit.q_lrw") == "invalid" and p_fc_cell(invalid) == ""
    assert "[0.07000, 0.12500]" in markdown([{**row, "grasp": "I", "object": "o", "mu": 0.5, "samples": 3,
                                              "truth.force_closure": None, "force_closure": 1.0, "reason": "",
                                              **{f"truth.{k}": None for k in ("unit.q_lrw", "unit.q_lrw_sum",
                                                 "measured.q_lrw", "measured.q_lrw_sum")},
                                              "unit.q_lrw_sum": None, "measured.q_lrw": None,
                                              "measured.q_lrw_sum": None}], "t")  # fmt: skip
