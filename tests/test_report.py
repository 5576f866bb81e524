"""``graspq report``: segments, Table I and plots from a recording scored by the real pipeline."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
import yaml
from matplotlib.collections import PathCollection
from matplotlib.patches import Circle, Polygon
from mpl_toolkits.mplot3d import Axes3D
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from common.messages import FINGERS, Event, Forces, Joints, Pose, pack
from common.service import Counters
from services.quality.core.contacts import ContactModel
from services.recorder import plots
from services.recorder.mcapio import Reading
from services.recorder.reading import Decimator, Keeper, read
from services.recorder.record import McapSink, RecordConfig
from services.recorder.report import main, report, shades_of
from services.recorder.rescore import main as rescore_main
from services.recorder.segments import problems_of, row_of, segments
from tests.helpers import Proc

pytestmark = [pytest.mark.core, pytest.mark.timeout(180)]

ROOT = Path(__file__).resolve().parent.parent
RIG = "rep"
KEY = f"graspq/{RIG}"
RATE = 100  # Hz of the synthetic streams
GRASP_FINGERS = ("index", "middle", "thumb")
STATS = ("mean", "std", "min", "max")
VALUES = ("unit.q_lrw", "unit.q_lrw_sum", "measured.q_lrw", "measured.q_lrw_sum")


@dataclass
class Plan:
    """A synthetic run: the hand presses in ``contact`` windows (s from the start), the operator
    marks ``holds`` (name, start, end), no forces in ``gaps``, ground truth when ``truth`` maps a
    hold to whether the simulated hand held the object."""

    seconds: float = 4.0
    contact: list[tuple[float, float]] = field(default_factory=lambda: [(0.5, 1.5), (2.2, 3.4), (3.6, 3.7)])
    holds: list[tuple[str, float, float]] = field(default_factory=lambda: [("I", 0.6, 1.4), ("II", 2.3, 3.3)])
    gaps: list[tuple[float, float]] = field(default_factory=list)
    truth: dict[str, bool] = field(default_factory=dict)
    flipped: list[tuple[float, float]] = field(default_factory=list)  # the middle force read with the wrong sign


def tripod() -> np.ndarray:
    poses = yaml.safe_load((ROOT / "config/hand.yaml").read_text())["poses"]
    return np.radians(poses["tripod"])


def pressing() -> dict[str, np.ndarray]:
    """Per finger, a sensor-frame unit force that presses towards the middle of the three
    fingertips (object frame = palm: the pose is the identity), so the sets close."""
    frames = ContactModel().sensor_frames(tripod())
    tips = {f: frames[FINGERS.index(f)] for f in GRASP_FINGERS}
    middle = np.mean([m[:3, 3] for m in tips.values()], axis=0)
    out = {}
    for finger, m in tips.items():
        inward = middle - m[:3, 3]
        direction = 0.8 * inward / np.linalg.norm(inward) + 0.2 * m[:3, 2]
        out[finger] = m[:3, :3].T @ (direction / np.linalg.norm(direction))
    return out


def inside(t: float, windows: list[tuple[float, float]]) -> bool:
    return any(a <= t < b for a, b in windows)


def write_raw(path: Path, plan: Plan) -> None:
    """Joints, forces and pose at RATE Hz, the markers and the truth, as graspq record writes them."""
    q, press = list(tripod()), pressing()
    events: list[tuple[float, str, str | None, int | None]] = [(0.05, "run_start", None, None)]
    for name, a, b in plan.holds:
        events += [(a, "hold_start", name, 0), (b, "hold_end", name, 0)]
    events.append((plan.seconds - 0.05, "run_end", None, None))
    events.sort()
    with open(path, "wb") as stream:
        sink = McapSink(stream, RecordConfig(rig=RIG, output=str(path)), Counters())
        start = 1.8e9
        for i in range(int(plan.seconds * RATE)):
            t = i / RATE
            stamp, log_time = start + t, int((start + t + 0.001) * 1e9)
            while events and events[0][0] <= t:
                at, kind, grasp, trial = events.pop(0)
                sink.write(log_time, f"{KEY}/experiment/events", Event(start + at, i, kind, grasp, trial).encode())
            sink.write(log_time, f"{KEY}/hand/joints", Joints(stamp, i, q).encode())
            sink.write(log_time, f"{KEY}/tracker/pose", Pose(stamp, i, [0.0, 0.0, 0.0], [1.0, 0, 0, 0]).encode())
            if not inside(t, plan.gaps):
                sink.write(log_time, f"{KEY}/tactile/forces", Forces(stamp, i, forces(t, i, plan, press)).encode())
            if plan.truth and i % 2 == 0:
                sink.write(log_time, f"{KEY}/sim/truth", pack(truth(stamp, i, t, plan)))
        sink.finish({})


def forces(t: float, i: int, plan: Plan, press: dict[str, np.ndarray]) -> dict[str, list[float]]:
    out = {f: [0.0, 0.0, 0.01] for f in FINGERS}  # below the contact threshold
    if inside(t, plan.contact):
        sizes = {"index": 1.5 + 0.3 * math.sin(i / 6), "middle": 1.2, "thumb": 2.5 + 0.5 * math.sin(i / 7)}
        tilt = np.array([0.05 * math.sin(i / 5), 0.0, 0.0])  # the directions wander a little: Q varies
        for finger in GRASP_FINGERS:
            d = press[finger] + tilt
            sign = -1.0 if finger == "middle" and inside(t, plan.flipped) else 1.0
            out[finger] = [float(x) for x in sign * sizes[finger] * d / np.linalg.norm(d)]
    return out


def truth(stamp: float, i: int, t: float, plan: Plan) -> dict[str, Any]:
    held = next((plan.truth.get(name, True) for name, a, b in plan.holds if a <= t <= b), inside(t, plan.contact))
    touching = {f: held and f in GRASP_FINGERS for f in FINGERS}
    return {"v": 1, "stamp": stamp, "seq": i, "object": "carton", "mu": 0.5, "contacts": [], "in_contact": touching,
            "clock": t, "pace": 1.0, "behind": False}  # fmt: skip


def scored(folder: Path, plan: Plan, name: str = "run") -> Path:
    """The plan's recording with metrics from the real quality pipeline (graspq rescore --rate)."""
    raw, out = folder / f"{name}-raw.mcap", folder / f"{name}.mcap"
    write_raw(raw, plan)
    config = str(ROOT / "config/quality.yaml")
    assert rescore_main([str(raw), "-o", str(out), "--quality-config", config, "--rate", "20"]) == 0
    return out


@pytest.fixture(scope="module")
def marked(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return scored(tmp_path_factory.mktemp("marked"), Plan())


# ------------------------------------------------------------------- read back independently


def recorded(path: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, list[float]], Reading]:
    """The metrics and events of a recording in file order, the force magnitudes per finger."""
    metrics: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    magnitudes: dict[str, list[float]] = {}
    with open(path, "rb") as stream:
        reading = Reading(stream)
        for rec in reading:
            data = json.loads(rec.data)
            if rec.topic.endswith("/quality/metrics"):
                metrics.append(data)
            elif rec.topic.endswith("/experiment/events"):
                events.append(data)
            elif rec.topic.endswith("/tactile/forces"):
                for finger, f in data["fingers"].items():
                    magnitudes.setdefault(finger, []).append(float(np.linalg.norm(f)))
    return metrics, events, magnitudes, reading


def windows(events: list[dict[str, Any]]) -> dict[str, tuple[float, float | None]]:
    found: dict[str, tuple[float, float | None]] = {}
    for e in events:
        if e["event"] == "hold_start":
            found[e["grasp"]] = (e["stamp"], None)
        elif e["event"] == "hold_end":
            found[e["grasp"]] = (found[e["grasp"]][0], e["stamp"])
    return found


def value(m: dict[str, Any], key: str) -> float | None:
    case, name = key.split(".")
    return None if m[case] is None else float(m[case][name])


def expect_stats(rows: dict[str, Any], sets: list[dict[str, Any]]) -> None:
    """The row's numbers are the mean, std, min and max of the sets' own values."""
    assert rows["samples"] == len(sets)
    for key in VALUES:
        values = np.array([v for m in sets if (v := value(m, key)) is not None])
        got = rows[key]
        assert got["mean"] == pytest.approx(values.mean(), rel=1e-12, abs=1e-15), key
        assert got["std"] == pytest.approx(values.std(), rel=1e-9, abs=1e-15), key
        assert (got["min"], got["max"]) == (values.min(), values.max()), key
    closed = [m["unit"]["force_closure"] for m in sets]
    assert rows["force_closure"] == pytest.approx(sum(closed) / len(closed))
    lows = [m["unit"]["q_lrw_lo"] for m in sets]  # the guaranteed lower bound the pipeline gives each set
    assert rows["unit.q_lrw_lo"]["mean"] == pytest.approx(np.mean(lows), rel=1e-12, abs=1e-15)
    # graspq rescore runs no Monte Carlo thread: no block, so no band and no P(FC), never a zero
    assert rows["band.unit.q_lrw"] is None and rows["p_fc.unit"] is None


# ----------------------------------------------------------------------------------- tests


def test_markers_give_the_named_segments_and_the_table_has_their_statistics(
    marked: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "report"
    assert main([str(marked), "-o", str(out)]) == 0
    printed = capsys.readouterr()
    assert "all 2 segments valid" in printed.out and printed.err == ""  # no progress bar off a terminal
    rows = json.loads((out / "table.json").read_text())
    metrics, events, _, _ = recorded(marked)
    holds = windows(events)
    assert [r["grasp"] for r in rows] == list(holds) == ["I", "II"]
    for row in rows:
        start, end = holds[row["grasp"]]
        assert end is not None
        sets = [m for m in metrics if start <= m["stamp"] <= end]
        assert row["valid"] and row["reason"] == "" and row["source"] == "markers"
        assert row["duration_s"] == pytest.approx(end - start)
        assert sorted(row["fingers_in_contact"]) == sorted(GRASP_FINGERS)
        expect_stats(row, sets)
        assert any(m["unit"]["q_lrw"] != sets[0]["unit"]["q_lrw"] for m in sets)  # a spread to get right
    with (out / "table.csv").open() as handle:
        lines = list(csv.DictReader(handle))
    assert [line["grasp"] for line in lines] == ["I", "II"]
    for line, row in zip(lines, rows, strict=True):
        for key in VALUES:
            for s in STATS:
                assert float(line[f"{key}.{s}"]) == row[key][s]
    table = (out / "table.md").read_text()
    assert "| I |" in table and "| II |" in table and "hold markers" in table


def test_without_markers_the_segments_are_the_runs_of_contact(tmp_path: Path) -> None:
    path = scored(tmp_path, Plan(holds=[]))
    rows = report(path, tmp_path / "report", log=lambda line: None)
    metrics, events, _, _ = recorded(path)
    assert not [e for e in events if e["event"].startswith("hold")]
    # independently: the runs of sets with two or more contacts, kept when 0.2 s or longer
    runs: list[list[dict[str, Any]]] = []
    for before, m in zip([None, *metrics], metrics, strict=False):
        if len(m["contacts"]) >= 2:
            if before is None or len(before["contacts"]) < 2:
                runs.append([])
            runs[-1].append(m)
    long = [r for r in runs if r[-1]["stamp"] - r[0]["stamp"] >= 0.2]
    assert len(runs) == 3 and len(long) == 2  # the short blip is no segment
    assert [r["grasp"] for r in rows] == ["segment 1", "segment 2"]
    t0 = read(path).t0
    for row, run in zip(rows, long, strict=True):
        assert row["source"] == "contact" and row["valid"], row["reason"]
        assert row["start_s"] == pytest.approx(run[0]["stamp"] - t0)
        assert row["end_s"] == pytest.approx(run[-1]["stamp"] - t0)
        expect_stats(row, run)


def test_the_plots_show_what_they_claim(marked: Path, tmp_path: Path) -> None:
    out = tmp_path / "report"
    said: list[str] = []
    report(marked, out, log=said.append)
    assert not [line for line in said if "from its contacts" in line]  # the drawn wrenches give its Q_LRW again
    for name in ("quality.png", "forces.png", "gws_I.png", "contacts_I.png"):  # I: the first valid segment
        data = (out / name).read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 10_000, name
    metrics, _, magnitudes, _ = recorded(marked)
    rec = read(marked)
    segs = segments(rec)
    rows = [row_of(s, rec) for s in segs]
    shades = shades_of(rec, segs, rows)

    quality = plots.quality_figure(rec.sets["stamp"] - rec.t0, rec.sets, shades, [], "Grasp quality, run.mcap")
    assert quality.get_suptitle() == "Grasp quality, run.mcap"
    top, bottom = quality.axes
    assert bottom.get_xlabel() == "time (s)" and top.get_ylabel() == "case A: quality (N)"
    for ax, case in ((top, "unit"), (bottom, "measured")):
        spans = [p.get_gid() for p in ax.patches if str(p.get_gid()).startswith("segment:")]
        assert spans == ["segment:I", "segment:II"]
        line = next(line for line in ax.lines if line.get_gid() == f"{case}.q_lrw")
        assert np.asarray(line.get_ydata()).tolist() == [m[case]["q_lrw"] for m in metrics]
        crosses = next(c for c in ax.collections if c.get_gid() == f"{case}.not_force_closure")
        assert isinstance(crosses, PathCollection)
        assert len(np.asarray(crosses.get_offsets())) == sum(not m[case]["force_closure"] for m in metrics) > 0

    forces = plots.forces_figure(rec.forces, shades, "forces")
    ax = forces.axes[0]
    assert ax.get_xlabel() == "time (s)" and "(N)" in ax.get_ylabel()
    assert sorted(str(line.get_label()) for line in ax.lines) == sorted(magnitudes)
    for line in ax.lines:
        y = np.asarray(line.get_ydata())
        true = magnitudes[str(line.get_label())]
        assert len(y) <= 4000 and min(true) - 1e-12 <= y.min() and y.max() <= max(true) + 1e-12

    first = segs[0]
    s = first.middle
    assert s is not None
    stamps = sorted(rec.sets["stamp"][first.members])
    assert s.stamp == stamps[(len(stamps) - 1) // 2]  # the middle set
    drawn = next(m for m in metrics if m["stamp"] == s.stamp)
    w = plots.wrenches(s.positions, s.forces, s.mu, s.edges, s.rho, rec.reference)
    gws = plots.gws_figure(w, s.unit["q_lrw"], s.unit["q_lrw_sum"], "GWS")
    assert len(gws.axes) == 6
    for ax in gws.axes:
        assert ax.get_xlabel().endswith("(N)") and ax.get_title().endswith("subspace")
        ball = next(p for p in ax.patches if p.get_gid() == "ball:q_lrw")
        hull = next(p for p in ax.patches if p.get_gid() == "gws:minkowski")
        assert isinstance(ball, Circle) and isinstance(hull, Polygon)
        assert ball.get_radius() == drawn["unit"]["q_lrw"] > 0
        # the ball lies inside the projected hull: every edge at least its radius from the origin
        corners = hull.get_xy()
        edges = np.diff(corners, axis=0)
        cross = edges[:, 0] * corners[:-1, 1] - edges[:, 1] * corners[:-1, 0]
        distance = np.abs(cross) / np.linalg.norm(edges, axis=1)
        assert distance.min() >= ball.get_radius()

    contacts = plots.contacts_figure(s.fingers, s.positions, s.forces, s.mu, s.edges, rec.reference, "contacts")
    ax3 = cast(Axes3D, contacts.axes[0])
    assert (ax3.get_xlabel(), ax3.get_ylabel(), ax3.get_zlabel()) == ("x (m)", "y (m)", "z (m)")
    pyramids = [c for c in ax3.collections if isinstance(c, Poly3DCollection)]
    assert sorted(str(c.get_gid()) for c in pyramids) == sorted(f"pyramid:{c['finger']}" for c in drawn["contacts"])
    contacts.canvas.draw()
    assert all(len(c.get_paths()) == drawn["params"]["edges"] for c in pyramids)


def test_grasp_picks_the_segment_drawn(marked: Path, tmp_path: Path) -> None:
    out = tmp_path / "report"
    report(marked, out, grasp="II", log=lambda line: None)
    drawn = sorted(p.name for p in out.glob("*_*.png"))
    assert drawn == ["contacts_II.png", "gws_II.png"]


def test_an_invalid_segment_has_empty_values_and_a_reason(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plan = Plan(
        seconds=5.5,
        contact=[(0.5, 1.5), (2.0, 3.2), (3.7, 5.0)],
        holds=[("I", 0.6, 1.4), ("II", 2.1, 3.1), ("III", 3.8, 4.9)],
        gaps=[(2.3, 3.2)],  # hold II: the forces stop, so do the metrics
        truth={"III": False},  # hold III: the simulated hand let go
    )
    path = scored(tmp_path, plan)
    out = tmp_path / "report"
    assert main([str(path), "-o", str(out)]) == 3
    printed = capsys.readouterr().out
    rows = {r["grasp"]: r for r in json.loads((out / "table.json").read_text())}
    assert rows["I"]["valid"] and rows["I"]["object"] == "carton"
    assert "expected" in rows["II"]["reason"] and "no metrics for" in rows["II"]["reason"]
    assert "did not hold the object" in rows["III"]["reason"]
    for name in ("II", "III"):
        row = rows[name]
        assert not row["valid"] and row["samples"] > 0
        assert all(row[key][s] is None for key in VALUES for s in STATS) and row["force_closure"] is None
        assert f"segment {name} is invalid" in printed
    with (out / "table.csv").open() as handle:
        lines = {line["grasp"]: line for line in csv.DictReader(handle)}
    assert all(lines["II"][f"{key}.{s}"] == "" for key in VALUES for s in STATS)
    assert lines["I"]["unit.q_lrw.mean"] != ""
    table = (out / "table.md").read_text().splitlines()
    row_ii = next(line for line in table if line.startswith("| II |")).split(" | ")
    assert row_ii[5:9] == ["", "", "", ""]  # the four values: empty, never 0
    assert "2 of 3 segments invalid" in printed


def test_bursts_never_raise_the_expected_rate_above_the_attached_max_rate(marked: Path) -> None:
    """A busy host delivers sets in bursts: their median step is the burst's, and the recorded
    rate alone would expect ten times the sets a hold has. The attached config's max_rate caps it,
    as graspq up expects its rig's max_rate."""
    rec = read(marked)
    assert rec.max_rate == yaml.safe_load((ROOT / "config/quality.yaml").read_text())["max_rate"]
    stamps = rec.sets["stamp"]
    order = np.argsort(stamps)
    bursty = stamps.copy()
    for k in range(0, len(order) - 2, 3):  # three sets 1 ms apart, at the first one's time
        bursty[order[k + 1]] = stamps[order[k]] + 0.001
        bursty[order[k + 2]] = stamps[order[k]] + 0.002
    uncapped = dataclasses.replace(rec, sets={**rec.sets, "stamp": bursty}, max_rate=None)
    assert uncapped.expected_rate is not None and rec.rate is not None
    assert uncapped.expected_rate > 10 * rec.rate
    capped = dataclasses.replace(uncapped, max_rate=rec.rate)
    assert capped.expected_rate == rec.rate
    for seg in segments(uncapped):
        assert any("expected at" in p for p in problems_of(seg, uncapped)), seg.label
    assert [problems_of(seg, capped) for seg in segments(capped)] == [[], []]


def test_a_finger_whose_sensor_is_refused_makes_its_segment_invalid(tmp_path: Path) -> None:
    """The rule of graspq up (services/world/health.py): a grasp finger unusable in most sets."""
    plan = Plan(seconds=3.0, contact=[(0.5, 2.5)], holds=[("I", 0.6, 1.4), ("II", 1.6, 2.4)], flipped=[(1.5, 2.5)])
    path = scored(tmp_path, plan)
    out = tmp_path / "report"
    assert main([str(path), "-o", str(out)]) == 3
    rows = {r["grasp"]: r for r in json.loads((out / "table.json").read_text())}
    assert rows["I"]["valid"], rows["I"]["reason"]
    assert not rows["II"]["valid"] and "the middle sensor was outside valid region in" in rows["II"]["reason"]


def test_bad_input_is_one_sentence_and_exit_2(marked: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    raw = tmp_path / "raw.mcap"
    write_raw(raw, Plan(seconds=0.5))
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    a_file = tmp_path / "file"
    a_file.write_text("")
    out = tmp_path / "out"
    cases = [
        ([str(tmp_path / "none.mcap"), "-o", str(out)], "RECORDING"),
        ([str(text), "-o", str(out)], "not an MCAP file"),
        ([str(marked), "-o", str(full)], "--overwrite"),
        ([str(marked), "-o", str(a_file)], "-o"),
        ([str(raw), "-o", str(out)], "no quality/metrics"),
        ([str(marked), "-o", str(out), "--grasp", "IX"], "--grasp"),
        ([str(marked), "-o", str(out), "--rig", "other"], "--rig"),
    ]
    for args, words in cases:
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1, (args, err)
        assert not out.exists(), args  # nothing written
    assert [p.name for p in full.iterdir()] == ["keep.txt"]
    with Proc("-m", "common.cli", "report", str(tmp_path / "none.mcap"), "-o", str(out)) as proc:
        assert proc.popen.wait(60) == 2
    output = proc.output()
    assert "RECORDING" in output and "Traceback" not in output and len(output.strip().splitlines()) == 1


def copy_in_small_chunks(source: Path, target: Path) -> None:
    """The recording again with 4 KiB chunks, so that a cut leaves most of it readable."""
    with open(source, "rb") as stream, open(target, "wb") as out:
        sink = McapSink(out, RecordConfig(rig=RIG, output=str(target), chunk_size=4096), Counters())
        for rec in Reading(stream):
            sink.write_json(rec.log_time, rec.topic, rec.data, rec.publish_time, rec.sequence)
        sink.finish({})


def test_a_cut_recording_is_reported_up_to_where_it_ends(
    marked: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    whole, cut = tmp_path / "whole.mcap", tmp_path / "cut.mcap"
    copy_in_small_chunks(marked, whole)
    data = whole.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])  # inside hold II (2.3 to 3.3 s of 4)
    metrics, events, _, reading = recorded(cut)
    assert not reading.complete
    holds = windows(events)
    assert holds["II"][1] is None, holds  # the cut is in the hold, as meant
    out = tmp_path / "report"
    assert main([str(cut), "-o", str(out)]) == 3
    lines = [line for line in capsys.readouterr().out.splitlines() if "ends early" in line]
    assert len(lines) == 1
    rows = {r["grasp"]: r for r in json.loads((out / "table.json").read_text())}
    assert rows["I"]["valid"]
    start, end = holds["I"]
    assert end is not None
    expect_stats(rows["I"], [m for m in metrics if start <= m["stamp"] <= end])
    assert not rows["II"]["valid"] and "cut" in rows["II"]["reason"]
    assert "ends early" in (out / "table.md").read_text()


def test_the_decimated_series_and_the_kept_sets_stay_small() -> None:
    """Memory: a long series keeps at most its points, means of equal buckets; the sets kept of
    a long segment are evenly spaced and the one nearest the middle is at most half a stride off."""
    decimator = Decimator(size=100)
    t = np.arange(10_001, dtype=float)
    for x in t:
        decimator.add(x, 2.0 * x)
    times, values = decimator.arrays()
    assert len(times) <= 100 and np.all(np.diff(times) > 0)
    assert values == pytest.approx(2.0 * times)  # each point the mean of its own bucket
    assert times[0] < 100 and times[-1] > 9_900  # the whole span is covered

    for n in (50, 10_000):
        keeper = Keeper(size=64)
        for i in range(n):
            keeper.add(i, i)
        middle = (n - 1) // 2
        assert len(keeper.items) <= 64
        assert abs(keeper.nearest(middle) - middle) <= keeper.stride / 2
    assert keeper.stride > 1 and keeper.stride <= 10_000 / 32  # the long one: spaced, over its whole length
    short = Keeper(size=64)
    for i in range(50):
        short.add(i, i)
    assert short.nearest(24) == 24 and len(short.items) == 50  # a short one is kept whole: its middle exactly
