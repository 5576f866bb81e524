"""``graspq report``: a recording's grasps as Table I (Markdown, CSV, JSON) and plots, offline.

The file is read once, in file order, keeping only what the report needs: a few numbers a metrics
set, a decimated force series per finger, and a handful of whole sets per segment (its middle one
is drawn). Segments come from the ``experiment/events`` hold markers, else from the fingers in
contact. docs/report.md.
"""

from __future__ import annotations

import argparse
import array
import collections
import csv
import functools
import json
import math
import re
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml
from numpy.typing import NDArray
from rich.console import Console
from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TimeRemainingColumn

from common import band
from common.errors import GraspqError
from common.keys import PREFIX, check_rig
from common.messages import FINGERS, Event, Forces, MessageError, Metrics
from services.recorder import plots
from services.recorder.mcapio import Reading, Recorded
from services.recorder.rescore import CONFIG_ATTACHMENT, attachments_at_start
from services.world.health import MAX_UNUSABLE, MIN_HELD, MIN_METRICS, STALE_GAP, UNUSABLE, largest_gap
from services.world.results import COLUMNS, cell, rich_table, validity

Array = NDArray[np.float64]
#: a contact segment: at least this many fingers in contact ...
MIN_FINGERS = 2
#: ... for at least this long, s
MIN_DURATION = 0.2
#: whole sets kept per segment, evenly spaced, to draw the one nearest its middle
KEEP_SETS = 64
#: points kept per finger for the force plot
FORCE_POINTS = 4000
#: s of receive time a closed hold still takes sets stamped inside it: a set formed just before
#: hold_end may reach the recorder after the marker (they come from other processes)
GRACE = 2.0
#: a progress update every this many messages (the bar costs more than reading a message)
PROGRESS_EVERY = 2000
MCAP_MAGIC = b"\x89MCAP0\r\n"
STATS = ("mean", "std", "min", "max")
#: the per-set columns kept for the whole recording: 8 bytes a value
SET_COLUMNS = (
    "stamp",
    *(key for key, _ in COLUMNS),
    "unit.force_closure",
    "measured.force_closure",
    "fingers",  # bit i: FINGERS[i] in contact
    *(f"state.{state}" for state in UNUSABLE),  # bit i: FINGERS[i]'s sensor in that state
    "mu",
    # the uncertainty band, case A: the set's guaranteed lower bound, its Monte Carlo block (seq,
    # q05, mean + 2 std, probability of force closure); NaN where the set carries none
    "unit.q_lrw_lo",
    *(f"mc.{name}" for name in ("seq", "q05", "upper", "p_fc")),
)
EXIT_OK, EXIT_BAD, EXIT_INVALID = 0, 2, 3


class ReportError(GraspqError, ValueError):
    """Input the report cannot take; the text names the field (RECORDING, -o, --rig, --grasp)."""


# ---------------------------------------------------------------------------- what is kept


class Decimator:
    """At most ``size`` points of a series of unknown length: the means of equal buckets, each
    bucket twice as long (pairs merged) whenever the points fill up."""

    def __init__(self, size: int = FORCE_POINTS) -> None:
        self.size = size - size % 2
        self.t = array.array("d")
        self.v = array.array("d")
        self.bucket = 1
        self._sum_t = self._sum_v = 0.0
        self._n = 0

    def add(self, t: float, v: float) -> None:
        self._sum_t += t
        self._sum_v += v
        self._n += 1
        if self._n < self.bucket:
            return
        self.t.append(self._sum_t / self._n)
        self.v.append(self._sum_v / self._n)
        self._sum_t = self._sum_v = 0.0
        self._n = 0
        if len(self.t) >= self.size:
            self.t = array.array("d", np.frombuffer(self.t).reshape(-1, 2).mean(axis=1))
            self.v = array.array("d", np.frombuffer(self.v).reshape(-1, 2).mean(axis=1))
            self.bucket *= 2

    def arrays(self) -> tuple[Array, Array]:
        t, v = list(self.t), list(self.v)
        if self._n:  # the last, partial bucket
            t.append(self._sum_t / self._n)
            v.append(self._sum_v / self._n)
        return np.array(t), np.array(v)


class Keeper:
    """Every ``stride``-th item of a sequence of unknown length, at most ``size`` of them (the
    stride doubles when full): the one nearest any position, the middle say, is at most half a
    stride away, and exact for sequences up to ``size`` long."""

    def __init__(self, size: int = KEEP_SETS) -> None:
        self.size = size
        self.stride = 1
        self.items: dict[int, Any] = {}

    def add(self, position: int, item: Any) -> None:
        if position % self.stride:
            return
        self.items[position] = item
        if len(self.items) > self.size:
            self.stride *= 2
            self.items = {p: x for p, x in self.items.items() if p % self.stride == 0}

    def nearest(self, position: int) -> Any:
        if not self.items:
            return None
        return self.items[min(self.items, key=lambda p: abs(p - position))]


@dataclass(frozen=True)
class SetDetail:
    """One whole metrics set, as the GWS and contacts plots need it (object frame)."""

    index: int  # among the recording's sets
    stamp: float
    fingers: list[str]
    positions: Array  # (n, 3) m
    forces: Array  # (n, 3) N
    mu: float
    edges: int
    rho: float
    unit: dict[str, Any]


@dataclass
class Hold:
    """A hold window between hold_start and hold_end markers, followed while the file is read."""

    grasp: str | None
    trial: int | None
    start: float
    end: float | None = None
    problem: str = ""  # why it has no hold_end of its own
    closed_at: int | None = None  # ns receive time of its hold_end
    count: int = 0
    keeper: Keeper = field(default_factory=Keeper)

    def takes(self, stamp: float) -> bool:
        return stamp >= self.start and (self.end is None or stamp <= self.end)


@dataclass
class Run:
    """Consecutive sets with at least MIN_FINGERS fingers in contact (a contact segment)."""

    first: int
    start: float
    last: int = 0
    end: float = 0.0
    open_at_end: bool = False
    keeper: Keeper = field(default_factory=Keeper)

    @property
    def count(self) -> int:
        return self.last - self.first + 1


class Collector:
    """What one rig's messages leave for the report; fed in file order."""

    def __init__(self) -> None:
        self.columns = {name: array.array("d") for name in SET_COLUMNS}
        self.forces: dict[str, Decimator] = {}
        self.truth = {name: array.array("d") for name in ("stamp", "fingers", "behind", "pace", "object")}
        self.objects: list[str] = []
        self.events: list[Event] = []
        self.holds: list[Hold] = []
        self.active: list[Hold] = []  # the holds that may still take sets
        self.runs: list[Run] = []
        self.run: Run | None = None
        self.broken: collections.Counter[str] = collections.Counter()  # messages that do not decode

    @property
    def sets(self) -> int:
        return len(self.columns["stamp"])

    def take(self, path: str, log_time: int, obj: dict[str, Any]) -> None:
        try:
            if path == "quality/metrics":
                self.metrics(log_time, Metrics.from_map(obj))
            elif path == "tactile/forces":
                self.force(Forces.from_map(obj))
            elif path == "experiment/events":
                self.event(log_time, Event.from_map(obj))
            elif path == "sim/truth":
                self.world(obj)
        except (MessageError, TypeError, ValueError, KeyError, AttributeError):
            self.broken[path] += 1

    def metrics(self, log_time: int, m: Metrics) -> None:
        index, stamp = self.sets, m.stamp
        unit, measured = m.data["unit"], m.data.get("measured")
        contacts = m.data.get("contacts") or []
        params = m.data.get("params") or {}
        mask = sum(1 << FINGERS.index(c["finger"]) for c in contacts if c.get("finger") in FINGERS)
        values = {"stamp": stamp, "fingers": mask, "mu": float(params.get("mu", math.nan))}
        lo, interval, closure = (
            band.lower_bound(m.data, "unit"),
            band.interval(m.data, "unit"),
            band.closure(m.data, "unit"),
        )
        seq = (m.data.get("mc") or {}).get("seq") if interval is not None and closure is not None else None
        values["unit.q_lrw_lo"] = math.nan if lo is None else lo
        values["mc.seq"] = float(seq) if isinstance(seq, int) else math.nan
        values["mc.q05"], values["mc.upper"] = interval if interval is not None and seq is not None else (math.nan,) * 2
        values["mc.p_fc"] = closure[0] if closure is not None and seq is not None else math.nan
        states = m.data.get("fingers") or {}
        for state in UNUSABLE:
            values[f"state.{state}"] = sum(1 << i for i, f in enumerate(FINGERS) if states.get(f) == state)
        for case, block in (("unit", unit), ("measured", measured)):
            for value in ("q_lrw", "q_lrw_sum"):
                values[f"{case}.{value}"] = float(block[value]) if block else math.nan
            values[f"{case}.force_closure"] = float(block["force_closure"]) if block else math.nan
        detail = detail_of(index, stamp, contacts, params, unit)  # first: a set that fails is not half kept
        for name in SET_COLUMNS:
            self.columns[name].append(values[name])
        self.follow_holds(log_time, stamp, detail)
        self.follow_contact(index, stamp, mask, detail)

    def follow_holds(self, log_time: int, stamp: float, detail: SetDetail | None) -> None:
        self.active = [h for h in self.active if h.closed_at is None or log_time - h.closed_at <= GRACE * 1e9]
        for hold in self.active:
            if hold.takes(stamp):
                if detail is not None:
                    hold.keeper.add(hold.count, detail)
                hold.count += 1

    def follow_contact(self, index: int, stamp: float, mask: int, detail: SetDetail | None) -> None:
        run, touching = self.run, mask.bit_count() >= MIN_FINGERS
        if run is not None and (not touching or stamp - run.end > STALE_GAP):
            self.end_run()
            run = None
        if not touching:
            return
        if run is None:
            run = self.run = Run(index, stamp)
        run.last, run.end = index, stamp
        if detail is not None:
            run.keeper.add(index - run.first, detail)

    def end_run(self, at_end: bool = False) -> None:
        run, self.run = self.run, None
        if run is not None and run.end - run.start >= MIN_DURATION:
            run.open_at_end = at_end
            self.runs.append(run)

    def force(self, f: Forces) -> None:
        for finger, (x, y, z) in f.fingers.items():
            self.forces.setdefault(finger, Decimator()).add(f.stamp, math.sqrt(x * x + y * y + z * z))

    def event(self, log_time: int, e: Event) -> None:
        self.events.append(e)
        open_holds = [h for h in self.holds if h.end is None and not h.problem]
        if e.event == "hold_start":
            for hold in open_holds:
                hold.end, hold.closed_at, hold.problem = e.stamp, log_time, "no hold_end before the next hold_start"
            self.holds.append(Hold(e.grasp, e.trial, e.stamp))
            self.active.append(self.holds[-1])
        elif e.event == "hold_end":
            same = [h for h in open_holds if (h.grasp, h.trial) == (e.grasp, e.trial)] or open_holds
            if same:
                same[-1].end, same[-1].closed_at = e.stamp, log_time
        elif e.event == "run_end":
            for hold in open_holds:
                hold.end, hold.closed_at, hold.problem = e.stamp, log_time, "no hold_end before run_end"

    def world(self, obj: dict[str, Any]) -> None:
        stamp = float(obj["stamp"])
        in_contact = obj.get("in_contact") or {}
        name = obj.get("object")
        if isinstance(name, str) and name not in self.objects:
            self.objects.append(name)
        pace = obj.get("pace")
        self.truth["stamp"].append(stamp)
        self.truth["fingers"].append(sum(1 << i for i, f in enumerate(FINGERS) if in_contact.get(f) is True))
        self.truth["behind"].append(1.0 if obj.get("behind") is True else 0.0)
        self.truth["pace"].append(float(pace) if isinstance(pace, int | float) else math.nan)
        self.truth["object"].append(self.objects.index(name) if isinstance(name, str) else -1.0)

    def finish(self, complete: bool) -> None:
        last = self.columns["stamp"][-1] if self.sets else -math.inf
        for hold in self.holds:
            if hold.end is None:
                hold.end = max(last, hold.start)
                ends = "the recording was cut in this hold" if not complete else "the recording ends in this hold"
                hold.problem = f"no hold_end: {ends}"
        self.end_run(at_end=True)


def detail_of(
    index: int, stamp: float, contacts: list[dict[str, Any]], params: dict[str, Any], unit: dict[str, Any]
) -> SetDetail | None:
    """The set as the plots need it; None without contacts or params (nothing to draw)."""
    if not contacts or not all(k in params for k in ("mu", "edges", "rho")):
        return None
    return SetDetail(
        index,
        stamp,
        [str(c["finger"]) for c in contacts],
        np.array([c["position"] for c in contacts], dtype=np.float64),
        np.array([c["force"] for c in contacts], dtype=np.float64),
        float(params["mu"]),
        int(params["edges"]),
        float(params["rho"]),
        dict(unit),
    )


# ---------------------------------------------------------------------------- reading


@dataclass
class Recording:
    """One rig's part of a recording, as the report keeps it."""

    path: Path
    rig: str
    rigs: list[str]
    complete: bool
    error: str
    sets: dict[str, Array]
    forces: dict[str, tuple[Array, Array]]
    truth: dict[str, Array]
    objects: list[str]
    events: list[Event]
    holds: list[Hold]
    runs: list[Run]
    reference: Array
    broken: dict[str, int]

    @functools.cached_property
    def rate(self) -> float | None:
        """Sets per second as recorded: the median spacing, which gaps and bursts barely move."""
        stamps = np.sort(self.sets["stamp"])
        steps = np.diff(stamps)
        steps = steps[steps > 0]
        return float(1.0 / np.median(steps)) if steps.size else None

    @functools.cached_property
    def t0(self) -> float:
        """The time origin of the plots and the table: the first stamp kept."""
        firsts = [float(self.sets["stamp"].min())]
        firsts += [float(t[0]) for t, _ in self.forces.values() if t.size]
        firsts += [e.stamp for e in self.events]
        return min(firsts)


def check_recording(path: str | Path) -> Path:
    source = Path(path)
    if not source.is_file():
        raise ReportError(f"RECORDING: {path} is not a file")
    with source.open("rb") as stream:
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise ReportError(f"RECORDING: {path} is not an MCAP file")
    return source


def messages(stream: IO[bytes], reading: Reading, total: int, progress: bool) -> Iterator[Recorded]:
    """The reading's messages, with a progress bar over the file's bytes on stderr when asked."""
    if not progress:
        yield from reading
        return
    columns = (TextColumn("report"), BarColumn(), DownloadColumn(), TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task("read", total=total)
        for n, rec in enumerate(reading):
            if n % PROGRESS_EVERY == 0:
                bar.update(task, completed=stream.tell())
            yield rec


def read(path: str | Path, rig: str | None = None, progress: bool = False) -> Recording:
    """Stream the recording once; ReportError when it is not an MCAP file, holds no message of
    ``rig`` or no metrics."""
    source = check_recording(path)
    try:
        wanted = check_rig(rig) if rig else None
    except ValueError as exc:
        raise ReportError(str(exc)) from None
    collectors: dict[str, Collector] = {}
    seen: list[str] = []
    with source.open("rb") as stream:
        reading = Reading(stream)
        for rec in messages(stream, reading, source.stat().st_size, progress):
            parts = rec.topic.split("/", 2)
            if len(parts) < 3 or parts[0] != PREFIX:
                continue
            if parts[1] not in seen:
                seen.append(parts[1])
            if wanted is not None and parts[1] != wanted:
                continue
            collector = collectors.get(parts[1])
            if collector is None:
                collector = collectors[parts[1]] = Collector()
            try:
                obj = json.loads(rec.data)
            except ValueError:
                collector.broken[parts[2]] += 1
                continue
            if isinstance(obj, dict):
                collector.take(parts[2], rec.log_time, obj)
    chosen = choose_rig(collectors, seen, wanted, source, reading)
    collector = collectors[chosen]
    collector.finish(reading.complete)
    return Recording(
        path=source,
        rig=chosen,
        rigs=seen,
        complete=reading.complete,
        error=reading.error,
        sets={name: np.frombuffer(column, dtype=np.float64).copy() for name, column in collector.columns.items()},
        forces={finger: d.arrays() for finger, d in sorted(collector.forces.items())},
        truth={name: np.frombuffer(column, dtype=np.float64).copy() for name, column in collector.truth.items()},
        objects=collector.objects,
        events=collector.events,
        holds=collector.holds,
        runs=collector.runs,
        reference=reference_of(source),
        broken=dict(collector.broken),
    )


def choose_rig(
    collectors: dict[str, Collector], seen: list[str], wanted: str | None, source: Path, reading: Reading
) -> str:
    """``wanted``, else the first rig with metrics in the file."""
    ends = f" (the file ends early: {reading.error})" if not reading.complete else ""
    if wanted is not None and wanted not in collectors:
        rigs = ", ".join(seen) or "none"
        raise ReportError(f"--rig: no message of rig {wanted} in {source} (its rigs: {rigs}){ends}")
    with_sets = [r for r in seen if r in collectors and collectors[r].sets]
    chosen = wanted or (with_sets[0] if with_sets else None)
    if chosen is None or not collectors[chosen].sets:
        rig = f" of rig {chosen}" if chosen else ""
        raise ReportError(
            f"RECORDING: {source} holds no quality/metrics{rig}{ends}; graspq rescore --rate HZ scores a recording "
            "without them"
        )
    return chosen


def reference_of(source: Path) -> Array:
    """The torque reference of the quality config attached to the recording (the origin of the
    object frame without one): the GWS is drawn about the point the service took torques about."""
    text = attachments_at_start(str(source)).get(CONFIG_ATTACHMENT)
    try:
        data = yaml.safe_load(text) if text else None
        ref = np.array(data.get("reference", [0.0, 0.0, 0.0]) if isinstance(data, dict) else [0, 0, 0], dtype=float)
    except (yaml.YAMLError, ValueError, TypeError):
        return np.zeros(3)
    return ref if ref.shape == (3,) and np.isfinite(ref).all() else np.zeros(3)


# ---------------------------------------------------------------------------- segments


@dataclass
class Segment:
    label: str
    grasp: str | None
    trial: int | None
    source: str  # "markers" or "contact"
    start: float  # s, stamps
    end: float
    members: NDArray[np.intp]  # indexes of its sets
    problems: list[str]  # known before its sets are judged
    middle: SetDetail | None  # the set drawn

    @property
    def slug(self) -> str:
        """The label as a file name."""
        return re.sub(r"[^A-Za-z0-9._-]+", "_", self.label).strip("_") or "segment"


def segments(rec: Recording) -> list[Segment]:
    """The hold windows of the markers; without any, the runs of sets in contact."""
    stamps = rec.sets["stamp"]
    if rec.holds:
        names = collections.Counter(h.grasp for h in rec.holds)
        out = []
        for i, hold in enumerate(rec.holds):
            assert hold.end is not None  # Collector.finish ends every hold
            label = hold.grasp or f"hold {i + 1}"
            if hold.grasp and names[hold.grasp] > 1:
                label = f"{hold.grasp} trial {hold.trial if hold.trial is not None else i}"
            members = np.flatnonzero((stamps >= hold.start) & (stamps <= hold.end))
            problems = [hold.problem] if hold.problem else []
            middle = hold.keeper.nearest((hold.count - 1) // 2)
            out.append(Segment(label, hold.grasp, hold.trial, "markers", hold.start, hold.end, members, problems,
                               middle))  # fmt: skip
        return unique(out)
    out = []
    for i, run in enumerate(rec.runs):
        problems = ["the recording ends in this segment"] if run.open_at_end else []
        members = np.arange(run.first, run.last + 1)
        middle = run.keeper.nearest((run.count - 1) // 2)
        out.append(Segment(f"segment {i + 1}", None, None, "contact", run.start, run.end, members, problems, middle))
    return out


def unique(found: list[Segment]) -> list[Segment]:
    """Labels made unique (a grasp held twice with the same trial number)."""
    seen: collections.Counter[str] = collections.Counter()
    for seg in found:
        seen[seg.label] += 1
        if seen[seg.label] > 1:
            seg.label = f"{seg.label} ({seen[seg.label]})"
    return found


def problems_of(seg: Segment, rec: Recording) -> list[str]:
    """Why a segment is not a measurement (empty: valid). docs/report.md lists the rules."""
    problems = list(seg.problems)
    n = len(seg.members)
    if n == 0:
        return [*problems, "no metrics in the segment"]
    rate = rec.rate
    if rate is None:
        problems.append("the recorded metrics rate is unknown (a single set in the recording)")
    else:
        expected = rate * (seg.end - seg.start)
        if n < MIN_METRICS * expected:
            problems.append(f"{n} sets of the {expected:.0f} expected at the recorded {rate:.1f} Hz")
    gap = largest_gap(rec.sets["stamp"][seg.members].tolist(), seg.start, seg.end)
    if gap > STALE_GAP:
        problems.append(f"no metrics for {gap:.1f} s")
    return problems + sensor_problems(seg, rec) + truth_problems(seg, rec)


def grasp_fingers(seg: Segment, rec: Recording) -> list[int]:
    """The fingers the grasp uses: those the ground truth has touching in most of the segment's
    samples, else those in contact or with an unusable sensor in most of its sets."""
    inside = (rec.truth["stamp"] >= seg.start) & (rec.truth["stamp"] <= seg.end)
    if inside.any():
        masks = rec.truth["fingers"][inside].astype(np.int64)
    else:
        masks = rec.sets["fingers"][seg.members].astype(np.int64)
        for state in UNUSABLE:
            masks = masks | rec.sets[f"state.{state}"][seg.members].astype(np.int64)
    return [i for i in range(len(FINGERS)) if ((masks >> i) & 1).mean() >= 0.5]


def sensor_problems(seg: Segment, rec: Recording) -> list[str]:
    """A grasp finger whose sensor the pipeline could not use in most sets (the rule and the
    words of ``graspq up``: services/world/health.py)."""
    n, problems = len(seg.members), []
    for i in grasp_fingers(seg, rec):
        counts = {s: int(((rec.sets[f"state.{s}"][seg.members].astype(np.int64) >> i) & 1).sum()) for s in UNUSABLE}
        bad = sum(counts.values())
        if bad > MAX_UNUSABLE * n:
            worst = max(counts, key=lambda s: counts[s])
            problems.append(f"the {FINGERS[i]} sensor was {worst.replace('_', ' ')} in {bad} of {n} sets")
    return problems


def truth_problems(seg: Segment, rec: Recording) -> list[str]:
    """What the simulated world's ground truth in the segment says (nothing without one)."""
    truth = rec.truth
    inside = (truth["stamp"] >= seg.start) & (truth["stamp"] <= seg.end)
    if not inside.any():
        return []
    problems = []
    if truth["behind"][inside].any():
        pace = float(np.nanmin(truth["pace"][inside])) if np.isfinite(truth["pace"][inside]).any() else math.nan
        problems.append(f"the simulated world fell behind (its clock ran at {pace:.2f} of the wall's)")
    masks = rec.sets["fingers"][seg.members].astype(np.int64)
    # the grasp's fingers: those in contact in most of its sets
    grasp = sum(1 << i for i in range(len(FINGERS)) if ((masks >> i) & 1).mean() >= 0.5)
    held_by = truth["fingers"][inside].astype(np.int64)
    held = ((held_by & grasp) == grasp) & (count_fingers(held_by) >= MIN_FINGERS)
    if held.sum() < MIN_HELD * held.size:
        problems.append(
            f"the simulated hand did not hold the object (sim/truth: its fingers in contact in {held.sum()} of "
            f"{held.size} samples)"
        )
    return problems


def count_fingers(masks: NDArray[np.int64]) -> NDArray[np.int64]:
    return sum(((masks >> i) & 1 for i in range(len(FINGERS))), start=np.zeros_like(masks))


def stats(values: Array) -> dict[str, float | None]:
    values = values[np.isfinite(values)]
    if not values.size:
        return dict.fromkeys(STATS)
    return {"mean": float(values.mean()), "std": float(values.std()), "min": float(values.min()),
            "max": float(values.max())}  # fmt: skip


def most_common(values: Array) -> float | None:
    values = values[np.isfinite(values)]
    if not values.size:
        return None
    found, counts = np.unique(values, return_counts=True)
    return float(found[np.argmax(counts)])


def object_of(seg: Segment, rec: Recording) -> str | None:
    """The simulated object held, from the ground truth in the segment."""
    inside = (rec.truth["stamp"] >= seg.start) & (rec.truth["stamp"] <= seg.end) & (rec.truth["object"] >= 0)
    found = most_common(rec.truth["object"][inside])
    return None if found is None else rec.objects[int(found)]


def row_of(seg: Segment, rec: Recording) -> dict[str, Any]:
    """The segment's line of Table I; an invalid segment's values are None, never zeros."""
    problems = problems_of(seg, rec)
    valid = not problems
    sets, idx, t0, rate = rec.sets, seg.members, rec.t0, rec.rate
    row: dict[str, Any] = {
        "grasp": seg.label,
        "trial": seg.trial,
        "source": seg.source,
        "object": object_of(seg, rec),
        "mu": most_common(sets["mu"][idx]),
        "samples": len(idx),
        "expected": None if rate is None else round(rate * (seg.end - seg.start), 1),
        "start_s": seg.start - t0,
        "end_s": seg.end - t0,
        "duration_s": seg.end - seg.start,
        "valid": valid,
        "reason": "; ".join(problems),
    }
    for key, _ in COLUMNS:
        row[key] = stats(sets[key][idx]) if valid else dict.fromkeys(STATS)
    row["force_closure"] = float(sets["unit.force_closure"][idx].mean()) if valid and len(idx) else None
    row.update(band_of(sets, idx, valid))
    masks = np.bitwise_or.reduce(sets["fingers"][idx].astype(np.int64)) if len(idx) else 0
    row["fingers_in_contact"] = [f for i, f in enumerate(FINGERS) if (int(masks) >> i) & 1]
    return row


def band_of(sets: dict[str, Array], idx: NDArray[np.int64], valid: bool) -> dict[str, Any]:
    """The segment's band, case A, as ``graspq up`` gives it (services/world/operator.py): the
    mean lower bound over its sets; over its distinct Monte Carlo blocks, the mean q05 and
    mean + 2 std and the mean probability of force closure. None where it carries none."""
    seqs = sets["mc.seq"][idx]
    known = np.isfinite(seqs)
    _, first = np.unique(seqs[known], return_index=True)
    blocks = idx[known][first]
    has = valid and blocks.size > 0
    return {
        "unit.q_lrw_lo": stats(sets["unit.q_lrw_lo"][idx]) if valid else dict.fromkeys(STATS),
        "band.unit.q_lrw": {"q05": float(sets["mc.q05"][blocks].mean()),
                            "upper": float(sets["mc.upper"][blocks].mean()), "blocks": int(blocks.size)}
        if has else None,
        "p_fc.unit": float(sets["mc.p_fc"][blocks].mean()) if has else None,
    }  # fmt: skip


# ---------------------------------------------------------------------------- the table


def spread(found: dict[str, Any] | None) -> str:
    if not found or found.get("mean") is None:
        return ""
    return f"{cell(found)} ({found['min']:.5f} to {found['max']:.5f})"


def markdown(rows: list[dict[str, Any]], title: str, notes: list[str]) -> str:
    head = ["Segment", "Object", "mu", "t (s)", "n", *(label for _, label in COLUMNS), "FC", "P(FC)", "Valid"]
    lines = [
        f"# {title}",
        "",
        "Mean ± standard deviation (min to max) over each segment's sets, N.",
        "Case A: unit primitive forces; case B: primitives of the measured force magnitude.",
        "Q_LRW: each finger force bounded; Q'_LRW: the sum of finger forces bounded; FC: sets in force closure.",
        "[q05, mean + 2 sd]: the uncertainty band of A: Q_LRW (Monte Carlo over the error model, mean over the",
        "segment's blocks); P(FC): the share of perturbed grasps in force closure (docs/quality.md, Uncertainty).",
        "An invalid segment's values are left empty; its Valid cell says why (docs/report.md).",
        *notes,
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for row in rows:
        fc = "" if row["force_closure"] is None else f"{row['force_closure']:.0%}"
        cells = [
            row["grasp"],
            row["object"] or "",
            "" if row["mu"] is None else f"{row['mu']:g}",
            f"{row['start_s']:.2f} to {row['end_s']:.2f}",
            str(row["samples"]),
            *(spread(row[key]) + band_text(row, key) for key, _ in COLUMNS),
            fc,
            "" if row.get("p_fc.unit") is None else f"{row['p_fc.unit']:.0%}",
            validity(row).replace("|", "/"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def band_text(row: dict[str, Any], key: str) -> str:
    found = row.get("band.unit.q_lrw") if key == "unit.q_lrw" else None
    return f" [{found['q05']:.5f}, {found['upper']:.5f}]" if found else ""


#: the band's CSV columns, after the others
BAND_CSV = ("unit.q_lrw_lo.mean", "band.unit.q_lrw.q05", "band.unit.q_lrw.upper", "p_fc.unit")


def band_csv(row: dict[str, Any]) -> list[float | None]:
    found = row.get("band.unit.q_lrw") or {}
    return [row["unit.q_lrw_lo"]["mean"], found.get("q05"), found.get("upper"), row.get("p_fc.unit")]


CSV_HEAD = ["grasp", "trial", "source", "object", "mu", "samples", "expected", "start_s", "end_s", "valid", "reason",
            "force_closure"]  # fmt: skip


def write_table(rows: list[dict[str, Any]], out: Path, title: str, notes: list[str]) -> list[Path]:
    md, csv_path, js = out / "table.md", out / "table.csv", out / "table.json"
    md.write_text(markdown(rows, title, notes))
    with csv_path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow([*CSV_HEAD, *(f"{key}.{s}" for key, _ in COLUMNS for s in STATS), *BAND_CSV])
        for row in rows:
            values = [row[key][s] for key, _ in COLUMNS for s in STATS]
            writer.writerow([*(row[k] for k in CSV_HEAD), *values, *band_csv(row)])
    js.write_text(json.dumps(rows, indent=2))
    return [md, csv_path, js]


# ---------------------------------------------------------------------------- plots


def pick(segs: list[Segment], rows: list[dict[str, Any]], grasp: str | None) -> Segment | None:
    """The segment whose set is drawn: ``grasp`` (a label, its file name or a marker's grasp name;
    a valid one first), else the first valid one, else the first with a set to draw."""
    order = sorted(range(len(segs)), key=lambda i: not rows[i]["valid"])
    if grasp is not None:
        named = [i for i in order if grasp in (segs[i].label, segs[i].slug, segs[i].grasp)]
        if not named:
            known = ", ".join(s.label for s in segs) or "none"
            raise ReportError(f"--grasp: no segment named {grasp!r} (segments: {known})")
        return segs[named[0]]
    drawable = [i for i in order if segs[i].middle is not None]
    return segs[drawable[0]] if drawable else None


def shades_of(rec: Recording, segs: list[Segment], rows: list[dict[str, Any]]) -> list[plots.Shade]:
    t0 = rec.t0
    return [plots.Shade(s.label, s.start - t0, s.end - t0, r["valid"]) for s, r in zip(segs, rows, strict=True)]


def write_plots(rec: Recording, segs: list[Segment], rows: list[dict[str, Any]], chosen: Segment | None, out: Path,
                log: Callable[[str], None]) -> list[Path]:  # fmt: skip
    t0 = rec.t0
    shades = shades_of(rec, segs, rows)
    marks = [e.stamp - t0 for e in rec.events if e.event in ("run_start", "run_end")]
    name = f"{rec.path.name} (rig {rec.rig})"
    figures = {
        "quality.png": plots.quality_figure(rec.sets["stamp"] - t0, rec.sets, shades, marks, f"Grasp quality, {name}"),
        "forces.png": plots.forces_figure(
            {f: (t - t0, v) for f, (t, v) in rec.forces.items()}, shades, f"Fingertip forces, {name}"
        ),
    }
    if chosen is not None and chosen.middle is None:
        log(f"segment {chosen.label} has no set with contacts: no GWS or contacts plot")
    elif chosen is not None:
        figures.update(set_figures(chosen, rec, log))
    written = []
    for file, figure in figures.items():
        figure.savefig(out / file, dpi=110)
        written.append(out / file)
    return written


def set_figures(seg: Segment, rec: Recording, log: Callable[[str], None]) -> dict[str, Any]:
    """The GWS and the contacts of the segment's middle set."""
    from services.quality import grasp_quality

    s = seg.middle
    assert s is not None
    when = f"{seg.label}, set at t = {s.stamp - rec.t0:.3f} s"
    w = plots.wrenches(s.positions, s.forces, s.mu, s.edges, s.rho, rec.reference)
    q, q_sum = float(s.unit["q_lrw"]), float(s.unit["q_lrw_sum"])
    again = grasp_quality(s.positions, s.forces, s.mu, s.edges, s.rho, rec.reference).unit
    if not math.isclose(again.q_lrw, q, rel_tol=1e-6, abs_tol=1e-12):
        # the drawing is of these wrenches: a ball that does not fit them would mislead
        log(f"the recorded Q_LRW {q:.6g} of {when} is {again.q_lrw:.6g} from its contacts here (another torque "
            "reference than the live service's?)")  # fmt: skip
    out = {}
    try:
        title = f"Grasp wrench space (case A, mu = {s.mu:g}, {s.edges} edges, rho = {s.rho:g}): {when}"
        out[f"gws_{seg.slug}.png"] = plots.gws_figure(w, q, q_sum, title)
    except ValueError as exc:
        log(f"no GWS plot for {seg.label}: {exc}")
    title = f"Contacts and friction pyramids (object frame): {when}"
    out[f"contacts_{seg.slug}.png"] = plots.contacts_figure(
        s.fingers, s.positions, s.forces, s.mu, s.edges, rec.reference, title
    )
    return out


# ---------------------------------------------------------------------------- the command


def check_output(out_dir: str | Path, overwrite: bool) -> Path:
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ReportError(f"-o: {out_dir} is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ReportError(f"-o: {out_dir} exists and is not empty (pass --overwrite to write into it)")
    return out


def notes_of(rec: Recording, segs: list[Segment]) -> list[str]:
    notes = []
    if segs:
        notes.append(
            "Segments: the hold markers (experiment/events)."
            if segs[0].source == "markers"
            else f"Segments: no hold markers; runs of sets with {MIN_FINGERS} or more fingers in contact for "
            f"{MIN_DURATION} s or more."
        )
    else:
        notes.append("No segments: no hold markers and no run of sets in contact.")
    if not rec.complete:
        notes.append(f"The recording ends early ({rec.error}): reported up to its last whole chunk.")
    if rec.broken:
        counts = ", ".join(f"{n} {path}" for path, n in sorted(rec.broken.items()))
        notes.append(f"Messages that did not decode, left out: {counts}.")
    return notes


def report(
    path: str | Path,
    out_dir: str | Path,
    rig: str | None = None,
    grasp: str | None = None,
    overwrite: bool = False,
    progress: bool = False,
    log: Callable[[str], None] = print,
) -> list[dict[str, Any]]:
    """Read the recording, write table.md, table.csv, table.json and the plots into ``out_dir``
    and return the table's rows (the layout of ``services.world.results``). ``log`` gets one line
    per file written and per note (a cut file, a set that cannot be drawn). ``out_dir`` must be
    absent or empty unless ``overwrite`` (``graspq up`` passes a folder of its own, say
    ``<out>/report``). ReportError (one sentence naming the field) for bad input, before anything
    is written."""
    out = check_output(out_dir, overwrite)
    rec = read(path, rig, progress)
    segs = segments(rec)
    rows = [row_of(seg, rec) for seg in segs]
    chosen = pick(segs, rows, grasp)
    out.mkdir(parents=True, exist_ok=True)
    if not rec.complete:
        log(f"graspq report: the recording ends early ({rec.error}); reported up to its last whole chunk")
    if len(rec.rigs) > 1 and rig is None:
        log(f"graspq report: the recording holds rigs {', '.join(rec.rigs)}; reported {rec.rig} (--rig picks)")
    written = write_table(rows, out, f"graspq report: {rec.path.name} (rig {rec.rig})", notes_of(rec, segs))
    written += write_plots(rec, segs, rows, chosen, out, log)
    for file in written:
        log(f"wrote {file}")
    return rows


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="graspq report",
        description="A recording's grasps, offline: segments (hold markers, else contact), Table I as Markdown, CSV "
        "and JSON, and plots (quality and forces over time, one set's grasp wrench space and contacts).",
    )
    p.add_argument("recording", metavar="RECORDING", help="an MCAP file from graspq record, up --record or rescore")
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="the folder for the table and the plots")
    p.add_argument("--rig", help="the rig reported (default: the first with metrics in the file)")
    p.add_argument("--grasp", metavar="NAME", help="the segment whose middle set is drawn (default: the first valid)")
    p.add_argument("--overwrite", action="store_true", help="write into a folder that is not empty")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        rows = report(args.recording, args.output, args.rig, args.grasp, args.overwrite, sys.stderr.isatty())
    except ReportError as exc:
        print(f"graspq report: {exc}", file=sys.stderr)
        return EXIT_BAD
    except OSError as exc:
        print(f"graspq report: {exc.filename or args.output}: {exc.strerror}", file=sys.stderr)
        return EXIT_BAD
    console = Console() if sys.stdout.isatty() else Console(width=200)
    if rows:
        shown = [{**row, "object": row["object"] or "", "mu": math.nan if row["mu"] is None else row["mu"]}
                 for row in rows]  # fmt: skip
        console.print(rich_table(shown, f"graspq report: {Path(args.recording).name}"))
    invalid = [row for row in rows if not row["valid"]]
    for row in invalid:
        print(f"segment {row['grasp']} is invalid: {row['reason']}")
    if not rows:
        print(f"no segments: no hold markers and no run of sets in contact (exit code {EXIT_INVALID})")
        return EXIT_INVALID
    if invalid:
        print(f"{len(invalid)} of {len(rows)} segments invalid (exit code {EXIT_INVALID})")
        return EXIT_INVALID
    print(f"all {len(rows)} segments valid")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
