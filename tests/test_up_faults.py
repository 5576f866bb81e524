"""Faults reach the results: `graspq up --inject FAULT` puts one fault into grasp I's hold window
through the rig's real processes; the grasp must come out invalid, the console must name the log
to read, and the exit code must be the documented one (docs/rig.md)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

from services.world.up import EXIT_DIED, EXIT_INVALID
from tests.helpers import Proc, free_port
from tests.test_up import leftovers

pytestmark = [pytest.mark.core, pytest.mark.timeout(240)]


def run_with(fault: str, tmp_path: Path, duration: float = 1.0) -> tuple[int, str, dict[str, Any]]:
    """Run grasp I with ``fault``; its exit code, its stdout, and grasp I's row of results.json."""
    rig = f"flt{os.getpid()}{fault.replace(':', '').replace('-', '')}"[:40]
    args = ["-m", "services.world.up", "--headless", "--grasps", "I", "--duration", str(duration)]
    args += ["--inject", fault, "--rig", rig, "--port", str(free_port()), "--out", str(tmp_path)]
    with Proc(*args) as up:
        code = up.popen.wait(200)
        stdout = up.popen.stdout.read().decode() if up.popen.stdout else ""
    rows = {row["grasp"]: row for row in json.loads((tmp_path / "results.json").read_text())}
    assert not leftovers(rig), "every process of the rig must be gone"
    return code, stdout + up.output(), rows["I"]


def assert_invalid(row: dict[str, Any], stdout: str, tmp_path: Path, service: str) -> None:
    assert row["valid"] is False and row["reason"], row
    assert service in row["logs"], row  # (another fault in the same window may rank first)
    # nothing read in a faulty window is shown as measured
    assert row["unit.q_lrw"]["mean"] is None and row["force_closure"] is None
    assert f"grasp I is invalid: {row['reason'].split('; ')[0]}" in stdout, stdout
    assert str(tmp_path / "logs" / f"{service}.log") in stdout, stdout
    csv_head, csv_row = (tmp_path / "results.csv").read_text().splitlines()[:2]
    assert csv_head.split(",")[4:6] == ["valid", "reason"] and csv_row.split(",")[4] == "False"


def test_a_hand_fault_makes_the_grasp_invalid(tmp_path: Path) -> None:
    code, stdout, row = run_with("hand-fault", tmp_path, duration=2.5)
    assert code == EXIT_INVALID, stdout
    assert_invalid(row, stdout, tmp_path, "hand")


def test_a_garbled_slcan_line_makes_the_grasp_invalid_and_the_hand_service_survives(tmp_path: Path) -> None:
    # a busy host may read the line a second or two late: a hold long enough to see the fault
    code, stdout, row = run_with("garbled-slcan", tmp_path, duration=2.5)
    assert code == EXIT_INVALID, stdout  # a bus fault with a reconnect, never the end of the service
    assert_invalid(row, stdout, tmp_path, "hand")


def test_a_service_killed_mid_hold_makes_the_grasp_invalid(tmp_path: Path) -> None:
    code, stdout, row = run_with("kill:tracker", tmp_path)
    assert code == EXIT_DIED, stdout
    assert_invalid(row, stdout, tmp_path, "tracker")
    assert "tracker process exited (code -9)" in row["reason"]


def test_a_stale_stream_makes_the_grasp_invalid(tmp_path: Path) -> None:
    """The tracker service stopped (SIGSTOP) for 1 s of a 2 s hold, then resumed (SIGCONT)."""
    code, stdout, row = run_with("stall:tracker", tmp_path, duration=2.0)
    assert code == EXIT_INVALID, stdout
    assert_invalid(row, stdout, tmp_path, "tracker")
