"""A recording's grasps for ``graspq report``: the segments (hold markers, else runs of contact),
whether each is a measurement (the rules of ``graspq up``), and its line of Table I. docs/report.md.
"""

from __future__ import annotations

import collections
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.messages import FINGERS
from services.recorder.reading import MIN_FINGERS, STATS, Recording, SetDetail
from services.world.health import MAX_UNUSABLE, MIN_HELD, MIN_METRICS, STALE_GAP, UNUSABLE, largest_gap
from services.world.results import COLUMNS

Array = NDArray[np.float64]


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
    rate = rec.expected_rate
    if rate is None:
        problems.append("the recorded metrics rate is unknown (a single set in the recording)")
    else:
        expected = rate * (seg.end - seg.start)
        if n < MIN_METRICS * expected:
            problems.append(f"{n} sets of the {expected:.0f} expected at {rate:.1f} Hz")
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
    sets, idx, t0, rate = rec.sets, seg.members, rec.t0, rec.expected_rate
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
