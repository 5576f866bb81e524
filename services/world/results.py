"""The experiment's table in the paper's Table I layout, printed and written as Markdown, CSV, JSON.

An invalid grasp (``valid`` false, ``reason`` says why) shows ``invalid`` where its values would be:
nothing it read is shown as measured.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

from rich import box
from rich.console import Console
from rich.table import Table

COLUMNS = [
    ("unit.q_lrw", "A: Q_LRW"),
    ("unit.q_lrw_sum", "A: Q'_LRW"),
    ("measured.q_lrw", "B: Q_LRW"),
    ("measured.q_lrw_sum", "B: Q'_LRW"),
]


def cell(stats: dict[str, float | None] | None) -> str:
    if not stats or stats.get("mean") is None:
        return "-"
    return f"{stats['mean']:.5f} ± {stats['std']:.5f}"


def measured_cell(row: dict[str, Any], key: str, mark: str = "invalid") -> str:
    return cell(row.get(key)) if row.get("valid", True) else mark


def band_cell(row: dict[str, Any], key: str) -> str:
    """A Q_LRW cell with its Monte Carlo band: ``0.00317 ± 0.00020 [0.00281, 0.00349]``."""
    text = measured_cell(row, key)
    found = row.get(f"band.{key.replace('.q_lrw', '')}.q_lrw") if key.endswith(".q_lrw") else None
    if row.get("valid", True) and found:
        text += f" [{found['q05']:.5f}, {found['upper']:.5f}]"
    return text


def p_fc_cell(row: dict[str, Any]) -> str:
    """Case A's P(FC) of a valid grasp, else empty (no band, or not measured)."""
    p = row.get("p_fc.unit")
    return "" if p is None or not row.get("valid", True) else f"{p:.0%}"


def validity(row: dict[str, Any], why: bool = True) -> str:
    """``yes``, or ``no`` and the reason (``why``; the console prints the reasons below the table)."""
    if row.get("valid", True):
        return "yes"
    return f"no: {row.get('reason') or 'unknown'}" if why else "NO"


def rich_table(rows: list[dict[str, Any]], title: str, console: Console | None = None) -> Table:
    """Table I for the console; ``valid`` comes second so that a narrow terminal never hides it,
    and an invalid grasp's values are a dash there (its row is red; the reasons follow the table).
    P(FC) is shown where it fits whole on ``console`` (rich would cut its numbers: 100 % as "10");
    without a console, always; the written tables always have it."""
    table = _table(rows, title, True)
    if console is not None:
        # rich gives a column one width for its head and cells: a whole head is a whole column
        probe = Console(width=console.width, file=io.StringIO(), record=True, color_system=None)
        probe.print(table)
        if "P(FC)" not in probe.export_text():
            table = _table(rows, title, False)
    return table


def _table(rows: list[dict[str, Any]], title: str, with_p: bool) -> Table:
    table = Table(title=title, box=box.SIMPLE_HEAD, collapse_padding=True, pad_edge=False)  # fits 80 columns
    for name in ("grasp", "valid", "object", "mu", "n"):
        table.add_column(name)
    for _, label in COLUMNS:
        table.add_column(label, justify="right", min_width=7)  # a value wraps at its ±, never cut
    table.add_column("FC (truth)")
    if with_p:
        table.add_column("P(FC)", min_width=5)  # the share of perturbed grasps in force closure
    for row in rows:
        table.add_row(
            row["grasp"],
            validity(row, why=False),
            row["object"],
            f"{row['mu']:.1f}",
            str(row["samples"]),
            *(measured_cell(row, key, "—") for key, _ in COLUMNS),
            _closure(row, "—"),
            *([p_fc_cell(row) or ("-" if row.get("valid", True) else "—")] if with_p else []),
            style=None if row.get("valid", True) else "red",
        )
    return table


def _closure(row: dict[str, Any], mark: str = "invalid") -> str:
    def frac(x: float | None) -> str:
        return "-" if x is None else f"{x:.0%}"

    measured = frac(row.get("force_closure")) if row.get("valid", True) else mark
    return f"{measured} ({frac(row.get('truth.force_closure'))})"


def markdown(rows: list[dict[str, Any]], title: str) -> str:
    head = ["Grasp", "Object", "mu", "n", *(label for _, label in COLUMNS), "FC (truth)", "P(FC)", "Valid"]
    lines = [
        f"# {title}",
        "",
        "Mean ± standard deviation over each grasp's hold window (N; rho = 1).",
        "Case A: unit primitive forces; case B: primitives of the measured force magnitude.",
        "Q_LRW: each finger force bounded; Q'_LRW: the sum of finger forces bounded.",
        "[q05, mean + 2 sd]: the uncertainty band (Monte Carlo over the error model, mean over the hold);",
        "P(FC): the share of perturbed grasps in force closure, case A (docs/quality.md, Uncertainty).",
        "An invalid grasp was not measured (a fault, a dead service, a stale stream, too few metrics);",
        "its Valid cell says why.",
        *(
            [
                "Contacts refined by the objects' shapes (graspq up --shapes): each contact is the surface point",
                "nearest the dome, the cones are about the surface normals, and the truth is scored the same way.",
            ]
            if any(row.get("shapes") for row in rows)
            else []
        ),
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for row in rows:
        cells = [
            row["grasp"],
            row["object"],
            f"{row['mu']:.1f}",
            str(row["samples"]),
            *(band_cell(row, key) for key, _ in COLUMNS),
            _closure(row),
            p_fc_cell(row),
            validity(row).replace("|", "/"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Ground truth (the world simulator's true contacts, same measures):",
        "",
        "| Grasp | " + " | ".join(label for _, label in COLUMNS) + " |",
        "|---|" + "---|" * len(COLUMNS),
    ]
    for row in rows:
        lines.append("| " + row["grasp"] + " | " + " | ".join(cell(row.get(f"truth.{k}")) for k, _ in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


#: the band's CSV columns per case (appended after the others)
BAND_FIELDS = ("q_lrw_lo.mean", "q_lrw_band.q05", "q_lrw_band.upper", "p_fc")


def band_value(row: dict[str, Any], case: str, name: str) -> float | None:
    if not row.get("valid", True):
        return None
    if name == "q_lrw_lo.mean":
        return (row.get(f"{case}.q_lrw_lo") or {}).get("mean")
    if name == "p_fc":
        return row.get(f"p_fc.{case}")
    return (row.get(f"band.{case}.q_lrw") or {}).get(name.split(".")[1])


def write(rows: list[dict[str, Any]], folder: Path, title: str) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    md = folder / "results.md"
    md.write_text(markdown(rows, title))
    csv_path = folder / "results.csv"
    with csv_path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        keys = [k for k, _ in COLUMNS]
        writer.writerow(
            [
                "grasp",
                "object",
                "mu",
                "samples",
                "valid",
                "reason",
                "force_closure",
                "truth_force_closure",
                *(f"{k}.{s}" for k in keys for s in ("mean", "std")),
                *(f"truth.{k}.{s}" for k in keys for s in ("mean", "std")),
                *(f"{c}.{f}" for c in ("unit", "measured") for f in BAND_FIELDS),
                "shapes",
            ]
        )
        for row in rows:
            writer.writerow(
                [
                    row["grasp"],
                    row["object"],
                    row["mu"],
                    row["samples"],
                    row.get("valid", True),
                    row.get("reason", ""),
                    row.get("force_closure"),
                    row.get("truth.force_closure"),
                    *(row[k][s] for k in keys for s in ("mean", "std")),
                    *(row[f"truth.{k}"][s] for k in keys for s in ("mean", "std")),
                    *(band_value(row, c, f) for c in ("unit", "measured") for f in BAND_FIELDS),
                    row.get("shapes", False),
                ]
            )
    js = folder / "results.json"
    js.write_text(json.dumps(rows, indent=2))
    return [md, csv_path, js]
