"""``graspq report``: a recording's grasps as Table I (Markdown, CSV, JSON) and plots, offline.

The file is read once, in file order, keeping only what the report needs: a few numbers a metrics
set, a decimated force series per finger, and a handful of whole sets per segment (its middle one
is drawn). Segments come from the ``experiment/events`` hold markers, else from the fingers in
contact. Reading is in ``reading.py``, segments and their judgement in ``segments.py``; this
module writes the table and the plots. docs/report.md.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rich.console import Console

from services.recorder import plots
from services.recorder.reading import MIN_DURATION, MIN_FINGERS, STATS, Recording, ReportError, read
from services.recorder.segments import Segment, row_of, segments
from services.world.results import COLUMNS, cell, rich_table, validity

EXIT_OK, EXIT_BAD, EXIT_INVALID = 0, 2, 3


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
        console.print(rich_table(shown, f"graspq report: {Path(args.recording).name}", console))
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
