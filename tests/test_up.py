"""End to end: `graspq up` on a short scenario, through every real part, against the world's truth."""

from __future__ import annotations

import glob
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from services.world.rig import NICE, ROOT, Rig, quality_settings
from services.world.scenario import load as load_scenario
from services.world.scenario import parse as parse_scenario
from services.world.up import EXIT_INTERRUPTED, EXIT_INVALID, EXIT_OK
from tests.helpers import Proc, free_port, wait_for

pytestmark = [pytest.mark.core, pytest.mark.timeout(180)]


def leftovers(rig: str) -> list[str]:
    """Command lines of processes still running for this rig."""
    out = subprocess.run(["pgrep", "-af", "--", f"--rig {rig}"], capture_output=True, text=True, check=False).stdout
    return [line for line in out.splitlines() if "pgrep" not in line]


def ptys() -> set[str]:
    return set(glob.glob("/dev/pts/[0-9]*"))


def test_short_run_agrees_with_ground_truth(tmp_path: Path) -> None:
    rig = f"up{os.getpid()}"
    before = ptys()
    args = ["-m", "services.world.up", "--headless", "--grasps", "I,VIII", "--duration", "0.6"]
    args += ["--rig", rig, "--port", str(free_port()), "--out", str(tmp_path)]
    with Proc(*args) as up:
        code = up.popen.wait(150)
        stdout = up.popen.stdout.read().decode() if up.popen.stdout else ""
    assert code == EXIT_OK, stdout + up.output()
    assert "Q_LRW" in stdout and (tmp_path / "results.md").is_file() and (tmp_path / "results.csv").is_file()
    assert f"graspq query quality/latest --rig {rig} --connect" in stdout  # the rig's name, not the default's
    assert "all 2 grasps valid" in stdout and "invalid" not in stdout
    rows = {row["grasp"]: row for row in json.loads((tmp_path / "results.json").read_text())}
    assert set(rows) == {"I", "VIII"}
    for row in rows.values():
        assert row["valid"] is True and row["reason"] == "", row
        assert row["complete"] and row["samples"] >= 20
        assert row["fingers_in_contact"] == ["index", "middle", "thumb"]
        # force closure as the truth says, on (nearly) every synchronised set
        assert row["truth.force_closure"] == 1.0
        assert row["force_closure"] >= 0.9
        for case in ("unit", "measured"):
            for value in ("q_lrw", "q_lrw_sum"):
                measured, truth = row[f"{case}.{value}"]["mean"], row[f"truth.{case}.{value}"]["mean"]
                # the scenario's 0.02 N force noise and the dome contact model bound the agreement
                assert measured == pytest.approx(truth, rel=0.15), (row["grasp"], case, value)
    assert not leftovers(rig)
    assert ptys() <= before


def test_shapes_put_the_contacts_on_the_surface_and_agree_with_the_truth(tmp_path: Path) -> None:
    """``--shapes``: the operator gives the quality service the object's shape, every metrics
    contact then carries its normal and slipping flag, and the truth is scored the same way (cones
    about the true normals), so the two agree far closer than the dome estimate's 15 %. Grasp I: in
    one run VIII, as a run's first grasp, had index and middle touching in the world while their
    sensors read nothing (a simulated dome, like a real one, does not feel a touch from behind)."""
    rig = f"ups{os.getpid()}"
    args = ["-m", "services.world.up", "--headless", "--grasps", "I", "--duration", "0.6", "--shapes"]
    args += ["--rig", rig, "--port", str(free_port()), "--out", str(tmp_path)]
    with Proc(*args) as up:
        code = up.popen.wait(150)
        stdout = up.popen.stdout.read().decode() if up.popen.stdout else ""
    assert code == EXIT_OK, stdout + up.output()
    assert "contacts refined by the objects' shapes" in stdout
    (row,) = json.loads((tmp_path / "results.json").read_text())
    assert row["valid"] and row["shapes"] is True, row
    assert row["slipping"] is not None  # every contact of the hold's metrics had a normal and a slipping flag
    assert row["truth.force_closure"] == 1.0 and row["force_closure"] >= 0.9
    measured, truth = row["unit.q_lrw"]["mean"], row["truth.unit.q_lrw"]["mean"]
    assert measured == pytest.approx(truth, rel=0.05)
    assert "shapes" in (tmp_path / "results.csv").read_text().splitlines()[0]
    assert not leftovers(rig)


def test_ctrl_c_stops_everything_and_prints_what_was_measured(tmp_path: Path) -> None:
    rig = f"upc{os.getpid()}"
    before = ptys()
    args = ["-m", "services.world.up", "--headless", "--rig", rig, "--port", str(free_port()), "--out", str(tmp_path)]
    with Proc(*args) as up:
        deadline = time.monotonic() + 90
        lines = []
        while time.monotonic() < deadline:
            line = up.readline(timeout=60)
            lines.append(line)
            if "): opening" in line:  # the first grasp was measured
                break
        assert leftovers(rig), "the rig should be running"
        os.kill(up.pid, signal.SIGINT)
        code = up.popen.wait(60)
        rest = up.popen.stdout.read().decode() if up.popen.stdout else ""
    assert code == EXIT_INTERRUPTED, "\n".join(lines) + rest + up.output()
    assert "interrupted" in rest and "Q_LRW" in rest
    rows = json.loads((tmp_path / "results.json").read_text())
    assert rows and rows[0]["grasp"] == "I" and rows[0]["complete"]
    assert not leftovers(rig)
    assert ptys() <= before


def test_keep_running_prints_the_table_when_the_experiment_ends(tmp_path: Path) -> None:
    """The table comes when the grasps are done, with the rig left up; Ctrl-C then ends a
    finished run with its own exit code, not as an interrupted one."""
    rig = f"upk{os.getpid()}"
    args = ["-m", "services.world.up", "--headless", "--grasps", "I", "--duration", "0.6", "--keep-running"]
    args += ["--rig", rig, "--port", str(free_port()), "--out", str(tmp_path)]
    with Proc(*args) as up:
        wait_for(lambda: (tmp_path / "results.json").is_file() or up.popen.poll() is not None, timeout=150)
        assert up.popen.poll() is None and leftovers(rig), "results written while the rig stays up"
        time.sleep(1.0)  # the table and the commands follow the results files
        os.kill(up.pid, signal.SIGINT)
        code = up.popen.wait(60)
        text = up.popen.stdout.read().decode() if up.popen.stdout else ""
    assert "Q_LRW" in text and "Ctrl-C to stop" in text, text + up.output()
    assert text.index("Q_LRW") < text.index("Ctrl-C to stop")  # the table came before the Ctrl-C
    row = json.loads((tmp_path / "results.json").read_text())[0]
    assert code == (EXIT_OK if row["valid"] else EXIT_INVALID), text + up.output()
    assert "interrupted" not in text
    assert not leftovers(rig)


def test_bad_flags_name_the_field() -> None:
    for flags, field in (
        (["--grasps", "XI"], "--grasps"),
        (["--duration", "-1"], "--duration"),
        (["--inject", "kill:nobody"], "--inject"),
    ):
        with Proc("-m", "services.world.up", *flags) as up:
            code = up.popen.wait(30)
        assert code == 2 and field in up.output()


@pytest.mark.skipif(os.geteuid() != 0, reason="raising a priority needs root")
def test_the_control_loop_runs_at_a_raised_priority(tmp_path: Path) -> None:
    """The world (the hand's stand-in) and the hand service get the CPU before the others."""
    scenario = load_scenario(str(ROOT / "config/scenarios/paper.yaml"))
    rig = Rig(None, scenario, f"nice{os.getpid()}", free_port(), tmp_path)
    try:
        wait = ("-c", "import time; time.sleep(30)")
        hand, quality = rig._spawn("hand", *wait), rig._spawn("quality", *wait)
        own = os.getpriority(os.PRIO_PROCESS, 0)
        assert os.getpriority(os.PRIO_PROCESS, hand.pid) == own + NICE["hand"] < own
        assert os.getpriority(os.PRIO_PROCESS, quality.pid) == own
    finally:
        rig.close()
    assert hand.poll() is not None and quality.poll() is not None


def test_the_rigs_quality_config_holds_the_simulated_sensors_mounts() -> None:
    """The world simulates the sensors where the scenario mounts them; the quality service the rig
    starts must compute contacts with the same mounts (as a calibrated rig's config does)."""
    from common.settings import load_yaml
    from services.quality.config import build_config
    from services.world.scenario import DEFAULT_SCENARIO

    data = load_yaml(DEFAULT_SCENARIO)
    data.setdefault("contact", {})["mounts"] = {"thumb": {"xyz": [0.003, 0.0, 0.0443], "rpy": [0, -0.79, 3.14]}}
    scenario = parse_scenario(data)
    settings = quality_settings(scenario)
    contact = build_config(settings, {}).contact
    for finger, mount in scenario.mounts.items():
        assert contact.mounts[finger] == mount, finger
    assert contact.mounts["thumb"].xyz == (0.003, 0.0, 0.0443)
