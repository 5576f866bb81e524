"""A recording read once for ``graspq report``: what each metrics set, force sample, marker and
truth sample leaves behind, in bounded memory (a few numbers a set, a decimated force series per
finger, a handful of whole sets per hold or contact run). docs/report.md.
"""

from __future__ import annotations

import array
import collections
import functools
import json
import math
from collections.abc import Iterator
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
from services.recorder.mcapio import Reading, Recorded
from services.recorder.rescore import CONFIG_ATTACHMENT, attachments_at_start
from services.world.health import STALE_GAP, UNUSABLE
from services.world.results import COLUMNS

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
    max_rate: float | None = None  # the quality config's max_rate, when the recording attaches it

    @functools.cached_property
    def rate(self) -> float | None:
        """Sets per second as recorded: the median spacing, which gaps and bursts barely move."""
        stamps = np.sort(self.sets["stamp"])
        steps = np.diff(stamps)
        steps = steps[steps > 0]
        return float(1.0 / np.median(steps)) if steps.size else None

    @functools.cached_property
    def expected_rate(self) -> float | None:
        """Sets per second a hold should have: the recorded rate, never above the attached config's
        ``max_rate`` (a busy host's bursts shorten the median step; ``graspq up`` expects that cap)."""
        rate = self.rate
        if rate is None or self.max_rate is None:
            return rate
        return min(rate, self.max_rate)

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
    config = attached_config(source)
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
        reference=reference_of(config),
        broken=dict(collector.broken),
        max_rate=max_rate_of(config),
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


def attached_config(source: Path) -> dict[str, Any]:
    """The quality config attached to the recording ({} without one, or one that is not a map)."""
    text = attachments_at_start(str(source)).get(CONFIG_ATTACHMENT)
    try:
        data = yaml.safe_load(text) if text else None
    except yaml.YAMLError:
        return {}
    return data if isinstance(data, dict) else {}


def reference_of(config: dict[str, Any]) -> Array:
    """The torque reference of the attached quality config (the origin of the object frame without
    one): the GWS is drawn about the point the service took torques about."""
    try:
        ref = np.array(config.get("reference", [0.0, 0.0, 0.0]), dtype=float)
    except (ValueError, TypeError):
        return np.zeros(3)
    return ref if ref.shape == (3,) and np.isfinite(ref).all() else np.zeros(3)


def max_rate_of(config: dict[str, Any]) -> float | None:
    """The attached config's ``max_rate`` (None when absent or not a positive number)."""
    rate = config.get("max_rate")
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate) or rate <= 0:
        return None
    return float(rate)
