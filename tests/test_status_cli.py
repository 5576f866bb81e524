"""``graspq status`` and ``graspq watch``: measured rates, drops, servo, stale and missing streams."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh
from rich.console import Console

from common.messages import ENCODING, pack
from common.status_cli import device_text, plain, rates, row, servo_text
from common.watch import Snapshot, plain_line, render
from tests.helpers import ROOT, Proc, client, start_router


def status(pid: int, uptime: float, published: int, dropped: dict[str, int] | None = None) -> dict[str, Any]:
    return {
        "service": "tactile",
        "state": "running",
        "detail": "",
        "pid": pid,
        "uptime": uptime,
        "device": {"model": "OptoForce DAQ", "ports": ["/dev/ttyACM0"]},
        "counters": {"received": published, "published": published, "dropped": dropped or {}},
    }


def test_rates_are_counter_changes_over_uptime() -> None:
    got = rates(status(7, 10.0, 1000), status(7, 12.0, 3000, {"behind": 5}))
    assert got == {"received": 1000.0, "published": 1000.0}
    assert rates(status(7, 10.0, 1000), status(8, 1.0, 30)) == {}  # restarted: not a rate


def test_a_row_shows_device_drops_and_the_hand_servo() -> None:
    tactile = status(7, 12.0, 3000, {"behind": 5, "counter_gap": 2})
    r = row("tactile", tactile, {"published": 1000.0})
    assert r["dropped"] == {"behind": 5, "counter_gap": 2}
    assert device_text(tactile) == "OptoForce DAQ /dev/ttyACM0"
    assert "dropped=7" in plain(r) and "rate.published=1000.0" in plain(r)
    hand = {"control": {"servo": False, "servo_reason": "fault", "fault": "no complete position set"}}
    assert servo_text(hand) == "off (fault), fault: no complete position set"
    assert servo_text({"control": {"servo": True}}) == "on"
    assert servo_text(tactile) == ""
    assert row("tracker", None, {})["state"] == "no reply"


METRICS = {
    "seq": 4,
    "stamp": 100.0,
    "unit": {"q_lrw": 0.12, "q_lrw_sum": 0.05, "force_closure": True},
    "measured": {"q_lrw": 0.2, "q_lrw_sum": 0.1, "force_closure": True},
    "fingers": {"index": "contact", "thumb": "contact", "ring": "no_contact"},
    "age": {"joints": 0.001, "pose": 0.12, "set": 0.003},
    "held": ["pose"],
}
RUNNING = {
    "state": "running",
    "streams": {
        "forces": {"last_accepted_s_ago": 0.01, "refused": None},
        "joints": {"last_accepted_s_ago": 0.02, "refused": None},
        "pose": {"last_accepted_s_ago": None, "refused": None},
    },
}


def test_watch_marks_old_metrics_stale_and_names_missing_streams() -> None:
    fresh = Snapshot("graspq/r/quality/metrics", METRICS, 0.05, RUNNING, stale_after=1.0)
    line = plain_line(fresh)
    assert line.startswith("seq=4 ") and "unit.q_lrw=0.120000" in line and "contacts=2/3" in line
    assert "missing streams: pose (never received)" in line and "held: pose 0.120 s" in line
    assert "STALE" not in line
    old = Snapshot("graspq/r/quality/metrics", METRICS, 3.5, RUNNING, stale_after=1.0)
    assert "STALE: no metrics for 3.5 s" in plain_line(old)
    waiting = Snapshot("graspq/r/quality/metrics", None, None, None)
    assert plain_line(waiting) == "waiting for metrics on graspq/r/quality/metrics (quality status: no reply)"


def test_watch_shows_the_band_and_the_probability_of_force_closure() -> None:
    stats = {"n": 59, "mean": 0.1, "std": 0.01, "q05": 0.085, "p_fc": 0.98, "p_fc_low": 0.91, "p_fc_high": 0.996}
    with_band = {
        **METRICS,
        "unit": {**METRICS["unit"], "q_lrw_lo": 0.07, "q_lrw_sum_lo": 0.03},
        "mc": {"n": 59, "unit": {"q_lrw": stats, "q_lrw_sum": {**stats, "mean": 0.05, "q05": 0.04}}, "measured": None},
    }
    line = plain_line(Snapshot("graspq/r/quality/metrics", with_band, 0.05, RUNNING, stale_after=1.0))
    assert "unit.q_lrw_lo=0.070000" in line and "unit.q_lrw_band=0.085000..0.120000" in line
    assert "unit.p_fc=0.980(0.910-0.996)" in line
    assert "measured.q_lrw_band" not in line and "measured.q_lrw_lo" not in line  # not carried: not shown
    console = Console(width=200, record=True)
    console.print(render(Snapshot("graspq/r/quality/metrics", with_band, 0.05, RUNNING, stale_after=1.0)))
    text = console.export_text()
    assert "[0.085000, 0.120000]" in text and "98% (91-100)" in text and "0.070000" in text
    console = Console(width=200, record=True)
    console.print(render(Snapshot("graspq/r/quality/metrics", METRICS, 0.05, RUNNING, stale_after=1.0)))
    assert "[" not in console.export_text().split("contacts")[0].split("force closure")[1]  # no band: none shown


@pytest.fixture
def router_endpoint() -> Iterator[str]:
    proc, endpoint = start_router()
    with proc:
        yield endpoint


def graspq(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("GRASPQ_")}
    cmd = [sys.executable, "-m", "common.cli", *args]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def test_status_and_query_name_the_key_and_the_rigs_that_are_up(router_endpoint: str) -> None:
    """The rig trap: asking rig ``empty`` while a service runs on rig ``other`` says so."""
    out = graspq("status", "--rig", "empty", "--connect", router_endpoint, "--timeout", "1")
    assert out.returncode == 1
    assert "graspq/empty/*/status" in out.stderr and "rigs that do" not in out.stderr
    with client(router_endpoint) as session:
        token = session.liveliness().declare_token("graspq/other/@alive/quality")
        out = graspq("status", "--rig", "empty", "--connect", router_endpoint, "--timeout", "1")
        query = graspq("query", "quality/latest", "--rig", "empty", "--connect", router_endpoint, "--timeout", "1")
        token.undeclare()
    assert out.returncode == 1 and "rigs that do: other" in out.stderr, out.stderr
    assert query.returncode == 1 and "graspq/empty/quality/latest" in query.stderr
    assert "rigs that do: other" in query.stderr, query.stderr


def test_status_and_watch_show_a_service_that_answers(router_endpoint: str) -> None:
    """A stand-in quality service (a real queryable and publisher): status lists it with its
    measured rate, watch prints plain lines of its metrics and marks them stale once they stop."""
    published = [0]
    started = time.monotonic()

    def answer(query: zenoh.Query) -> None:
        reply = {
            **RUNNING,
            "service": "quality",
            "pid": 1,
            "uptime": time.monotonic() - started,
            "device": {},
            "counters": {"received": published[0], "published": published[0], "dropped": {"late": 3}},
        }
        query.reply(query.key_expr, pack(reply), encoding=zenoh.Encoding(ENCODING))

    publishing = threading.Event()
    publishing.set()
    with client(router_endpoint) as session:
        session.declare_queryable("graspq/fake/quality/status", answer)
        pub = session.declare_publisher("graspq/fake/quality/metrics", encoding=zenoh.Encoding(ENCODING))

        def publish() -> None:  # metrics at 50 Hz until the test has seen them, then silence
            while publishing.is_set():
                published[0] += 1
                pub.put(pack({"v": 1, **METRICS, "seq": published[0], "stamp": time.time()}))
                time.sleep(0.02)

        publisher = threading.Thread(target=publish)
        publisher.start()
        flags = ["--rig", "fake", "--connect", router_endpoint, "--stale", "0.5", "--refresh", "20"]
        env = {k: v for k, v in os.environ.items() if not k.startswith("GRASPQ_")}
        lines: list[str] = []
        try:
            out = graspq("status", "--rig", "fake", "--connect", router_endpoint, "--json", "--window", "1")
            with Proc("-m", "common.cli", "watch", *flags, env=env) as watch:
                lines.append(watch.readline(timeout=60))
                while not lines[-1].startswith("seq="):  # a "waiting" line may come first
                    lines.append(watch.readline(timeout=30))
                publishing.clear()
                while "STALE" not in lines[-1]:
                    lines.append(watch.readline(timeout=30))
                    assert len(lines) < 2000, lines[-5:]
        finally:
            publishing.clear()
            publisher.join()
    assert out.returncode == 0, out.stderr
    (quality,) = json.loads(out.stdout)
    assert quality["service"] == "quality" and quality["dropped"] == {"late": 3}
    assert quality["rates"]["published"] > 0  # the stand-in published all the while
    assert all("\x1b[" not in line for line in lines)  # plain text without a terminal


def test_the_terminal_view_marks_stale_values_and_says_what_it_waits_for() -> None:
    def text(snap: Snapshot) -> str:
        console = Console(file=io.StringIO(), width=140, color_system=None)
        console.print(render(snap))
        return console.file.getvalue()  # type: ignore[attr-defined]

    fresh = text(Snapshot("graspq/r/quality/metrics", METRICS, 0.05, RUNNING))
    assert "0.120000" in fresh and "STALE" not in fresh and "missing streams: pose" in fresh
    assert "[STALE]" in text(Snapshot("graspq/r/quality/metrics", METRICS, 2.0, RUNNING))
    assert "waiting for metrics on graspq/r/quality/metrics" in text(Snapshot("graspq/r/quality/metrics"))
