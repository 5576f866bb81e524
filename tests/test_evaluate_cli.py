"""``python -m services.quality.evaluate_cli`` as a user runs it: files, stdin, lists, errors."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.core  # scores grasps: needs the compiled core (conftest)

ROOT = Path(__file__).resolve().parent.parent

EQUATOR = {
    "mu": 0.5,
    "edges": 8,
    "contacts": [
        {"position": [1.0, 0.0, 0.0], "force": [-2.0, 0.0, 0.0]},
        {"position": [-0.5, math.sqrt(0.75), 0.0], "force": [1.0, -2 * math.sqrt(0.75), 0.0]},
        {"position": [-0.5, -math.sqrt(0.75), 0.0], "force": [1.0, 2 * math.sqrt(0.75), 0.0]},
    ],
}


def run(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.quality.evaluate_cli", *args],
        input=stdin,
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )


@pytest.mark.timeout(90)
def test_file_in_json_out(tmp_path):
    path = tmp_path / "grasp.json"
    path.write_text(json.dumps(EQUATOR))
    done = run(str(path))
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert out["unit"]["q_lrw"] == pytest.approx(0.6, abs=5e-8)
    assert out["unit"]["q_lrw_sum"] == pytest.approx(0.2467950, abs=5e-8)
    assert out["unit"]["force_closure"] is True
    assert out["measured"]["q_lrw"] == pytest.approx(1.2, abs=1e-7)
    assert "sigma_min" not in out


@pytest.mark.timeout(90)
def test_stdin_list_in_list_out_with_measures():
    planning = {**EQUATOR, "contacts": [{"position": c["position"], "normal": c["force"]} for c in EQUATOR["contacts"]]}
    done = run("-", "--measures", "sigma_min,isotropy", "--indent", "0", stdin=json.dumps([EQUATOR, planning]))
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert isinstance(out, list) and len(out) == 2
    assert out[1]["measured"] is None
    assert out[0]["unit"] == out[1]["unit"]
    assert out[0]["sigma_min"] == pytest.approx(math.sqrt(1.5), rel=1e-12)
    assert "volume" not in out[0]["unit"]


@pytest.mark.timeout(90)
@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (json.dumps({**EQUATOR, "mu": -1}), "mu: must be >= 0"),
        (json.dumps({k: v for k, v in EQUATOR.items() if k != "mu"}), "mu: missing"),
        (json.dumps({**EQUATOR, "edges": 2}), "edges: expected an integer from 3 to 64"),
        (
            json.dumps({**EQUATOR, "contacts": [EQUATOR["contacts"][0], {"position": [0, 1, 0], "force": [0, 1]}]}),
            "contacts[1].force: expected 3 finite numbers",
        ),
        (
            '{"mu": 0.5, "edges": 6, "contacts": [{"position": [NaN, 0, 0], "force": [1, 0, 0]}]}',
            "contacts[0].position: expected 3 finite numbers",
        ),
        (
            json.dumps({**EQUATOR, "contacts": [{"position": [0, 1, 0], "force": [0, 0, 0]}]}),
            "contacts[0].normal: required when the contact has no force",
        ),
        (json.dumps([EQUATOR, {**EQUATOR, "rho": -1}]), "[1].rho: must be > 0"),
        ("{not json", "not valid JSON"),
    ],
)
def test_bad_input_one_sentence_exit_2(text, needle):
    done = run("-", stdin=text)
    assert done.returncode == 2
    assert done.stdout == ""
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1
    assert needle in lines[0]


@pytest.mark.timeout(90)
def test_bad_flags_and_missing_file(tmp_path):
    missing = run(str(tmp_path / "nope.json"))
    assert missing.returncode == 2 and "nope.json: cannot read" in missing.stderr
    bad = run("-", "--measures", "speed", stdin=json.dumps(EQUATOR))
    assert bad.returncode == 2 and "--measures: unknown measure 'speed'" in bad.stderr


@pytest.mark.timeout(90)
def test_json_lines_stream_one_result_per_line_bad_lines_named(tmp_path):
    planning = {**EQUATOR, "contacts": [{"position": c["position"], "normal": c["force"]} for c in EQUATOR["contacts"]]}
    lines = [json.dumps(EQUATOR), "", "{not json", json.dumps({**EQUATOR, "mu": -1}), json.dumps(planning)]
    path = tmp_path / "grasps.jsonl"
    path.write_text("\n".join(lines) + "\n")
    done = run(str(path))  # the .jsonl name selects JSON Lines
    assert done.returncode == 1, done.stderr
    out = [json.loads(line) for line in done.stdout.splitlines()]
    assert len(out) == 4  # the blank line is skipped, every other line answered in order
    assert out[0]["unit"]["q_lrw"] == pytest.approx(0.6, abs=5e-8)
    assert out[1]["line"] == 3 and "not valid JSON" in out[1]["error"]
    assert out[2]["line"] == 4 and "mu" in out[2]["error"]
    assert out[3]["unit"]["q_lrw"] == pytest.approx(out[0]["unit"]["q_lrw"], abs=1e-12)
    assert done.stderr.count("graspq evaluate: line") == 2
    piped = run("-", "--jsonl", stdin=lines[0] + "\n" + lines[4] + "\n")
    assert piped.returncode == 0, piped.stderr
    assert [json.loads(x)["unit"]["force_closure"] for x in piped.stdout.splitlines()] == [True, True]
