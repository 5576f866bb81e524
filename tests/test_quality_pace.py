"""The quality service says when its metrics fall short of the rate their forces allow."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from common.client import Client
from services.quality.pace import LATE_S, MIN_SHARE, NOTE_PERIOD, WINDOW, Pace
from tests.helpers import client, wait_for
from tests.test_quality_service import Fake, run_quality, status_of

pytestmark = [pytest.mark.core, pytest.mark.timeout(120)]


def fed(pace: Pace, seconds: float, forces_hz: float, metrics_hz: float, age: float = 0.01) -> float:
    """Feed ``pace`` evenly for ``seconds`` of its own clock from 0; returns the end time."""
    t, end = 0.0, seconds
    next_metric = 0.0
    while t < end:
        pace.forces(t)
        if t >= next_metric:
            pace.metric(t, age)
            next_metric += 1.0 / metrics_hz
        t += 1.0 / forces_hz
    return t


def test_metrics_at_the_rate_the_forces_allow_are_not_short() -> None:
    pace = Pace(max_rate=100.0)
    end = fed(pace, 2 * WINDOW, forces_hz=1000.0, metrics_hz=100.0)
    assert pace.short(end) is None


def test_too_few_metrics_are_named_with_their_rate_and_lateness() -> None:
    pace = Pace(max_rate=100.0)
    assert pace.short(fed(pace, 0.5 * WINDOW, 1000.0, 10.0)) is None  # not a whole window yet
    pace = Pace(max_rate=100.0)
    end = fed(pace, 2 * WINDOW, forces_hz=1000.0, metrics_hz=30.0, age=3 * LATE_S)
    why = pace.short(end)
    assert why is not None and "metrics at 30 Hz" in why and "of the 100 Hz the forces allow" in why, why
    assert f"{1000 * 3 * LATE_S:.0f} ms after their force samples" in why, why


def test_a_short_rate_sorts_the_ages_at_most_every_note_period() -> None:
    """A slow service asks short() at every set: the window's ages are sorted again only after
    NOTE_PERIOD, and the verdict follows them then."""
    pace = Pace(max_rate=100.0)
    end = fed(pace, 2 * WINDOW, forces_hz=1000.0, metrics_hz=30.0, age=3 * LATE_S)
    assert "ms after their force samples" in (pace.short(end) or "")
    for k in range(int(2 * WINDOW * 30)):  # the window refilled with metrics on time, still 30 Hz
        t = end + k / 30.0
        for j in range(33):
            pace.forces(t + j / 1000.0)
        pace.metric(t, 0.5 * LATE_S)
    later = end + 2 * WINDOW
    sorts = []
    pace.late = lambda: sorts.append(1) or None  # type: ignore[method-assign]
    first = pace.short(later)
    assert first is not None and "ms after" not in first and len(sorts) == 1, first
    for k in range(1, 20):
        assert pace.short(later + k * NOTE_PERIOD / 40) is not None
    assert len(sorts) == 1
    pace.short(later + NOTE_PERIOD)
    assert len(sorts) == 2


def test_late_metrics_at_their_rate_are_noted_not_short() -> None:
    """The rate kept but every metric 0.3 s after its forces: a note for a running status."""
    pace = Pace(max_rate=100.0)
    end = fed(pace, 2 * WINDOW, forces_hz=1000.0, metrics_hz=100.0, age=2 * LATE_S)
    assert pace.short(end) is None
    note = pace.lateness(end)
    assert note is not None and f"metrics {1000 * 2 * LATE_S:.0f} ms after their force samples" in note, note
    on_time = Pace(max_rate=100.0)
    assert on_time.lateness(fed(on_time, 2 * WINDOW, 1000.0, 100.0, age=0.5 * LATE_S)) is None


def test_slow_forces_lower_what_is_allowed() -> None:
    """Forces at 40 Hz allow only 40 Hz of metrics: 25 Hz is short of it, 30 Hz is not."""
    pace = Pace(max_rate=100.0)
    why = pace.short(fed(pace, 2 * WINDOW, forces_hz=40.0, metrics_hz=MIN_SHARE * 40.0 - 5.0))
    assert why is not None and "of the 40 Hz the forces allow" in why and "ms after" not in why, why
    pace = Pace(max_rate=100.0)
    assert pace.short(fed(pace, 2 * WINDOW, forces_hz=40.0, metrics_hz=30.0)) is None


def send_in_bursts(fake: Fake, seconds: float, period: float = 0.3) -> None:
    """What a lossy TCP link delivers: nothing for ``period``, then every sample of it at once
    (joints, pose and forces, stamped 1 ms apart as they were taken)."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        time.sleep(period)
        now = time.time()
        for k in range(int(period * 1000), 0, -1):
            fake.send(now - 0.001 * k)


def test_bursty_forces_make_the_state_degraded_and_say_why(router: str, tmp_path: Path) -> None:
    with run_quality(router, tmp_path) as _, client(router) as session, Client("qtest", [router]) as c:
        fake = Fake(session)
        got: list[dict[str, Any]] = []
        c.subscribe(got.append)
        fake.start(50, 0.005)
        send_in_bursts(fake, WINDOW + 2.0)
        status = status_of(session)
        assert status["state"] == "degraded", (status["state"], status["detail"])
        assert "the forces allow" in status["detail"] and "over the last" in status["detail"], status
        assert got, "no metrics at all: the bursts were not scored"

        def recovered() -> dict[str, Any] | None:
            for _ in range(40):  # 0.2 s of sets, 5 ms apart
                fake.send(time.time())
                time.sleep(0.005)
            now = status_of(session)
            return now if now["state"] == "running" else None

        wait_for(recovered, timeout=4 * WINDOW + 10, step=0.0)


def test_a_steady_stream_stays_running(router: str, tmp_path: Path) -> None:
    with run_quality(router, tmp_path) as _, client(router) as session:
        fake = Fake(session)
        fake.start(50, 0.005)
        deadline = time.monotonic() + WINDOW + 1.5
        while time.monotonic() < deadline:
            fake.send(time.time())
            time.sleep(0.005)
        status = status_of(session)
        assert status["state"] == "running", status
