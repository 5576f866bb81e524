"""The operator's waits follow the world's clock, from a real truth stream through a router."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest
import zenoh

from common.keys import Keys
from common.messages import pack
from services.world import operator as op
from services.world.operator import Operator
from services.world.scenario import load as load_scenario
from tests.helpers import ROOT, client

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
