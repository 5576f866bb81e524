"""The experiment's table in the paper's Table I layout, printed and written as Markdown, CSV, JSON."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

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


def rich_table(rows: list[dict[str, Any]], title: str) -> Table:
    table = Table(title=title)
    for name in ("grasp", "object", "mu", "n"):
        table.add_column(name)
    for _, label in COLUMNS:
        table.add_column(label, justify="right")
    table.add_column("FC (truth)")
    for row in rows:
        table.add_row(
            row["grasp"],
            row["object"],
            f"{row['mu']:.1f}",
            str(row["samples"]),
            *(cell(row.get(key)) for key, _ in COLUMNS),
            _closure(row),
        )
    return table


def _closure(row: dict[str, Any]) -> str:
    def frac(x: float | None) -> str:
        return "-" if x is None else f"{x:.0%}"

    return f"{frac(row.get('force_closure'))} ({frac(row.get('truth.force_closure'))})"


def markdown(rows: list[dict[str, Any]], title: str) -> str:
    head = ["Grasp", "Object", "mu", "n", *(label for _, label in COLUMNS), "FC (truth)"]
    lines = [
        f"# {title}",
        "",
        "Mean ± standard deviation over each grasp's hold window (N; rho = 1).",
        "Case A: unit primitive forces; case B: primitives of the measured force magnitude.",
        "Q_LRW: each finger force bounded; Q'_LRW: the sum of finger forces bounded.",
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
            *(cell(row.get(key)) for key, _ in COLUMNS),
            _closure(row),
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
                "force_closure",
                "truth_force_closure",
                *(f"{k}.{s}" for k in keys for s in ("mean", "std")),
                *(f"truth.{k}.{s}" for k in keys for s in ("mean", "std")),
            ]
        )
        for row in rows:
            writer.writerow(
                [
                    row["grasp"],
                    row["object"],
                    row["mu"],
                    row["samples"],
                    row.get("force_closure"),
                    row.get("truth.force_closure"),
                    *(row[k][s] for k in keys for s in ("mean", "std")),
                    *(row[f"truth.{k}"][s] for k in keys for s in ("mean", "std")),
                ]
            )
    js = folder / "results.json"
    js.write_text(json.dumps(rows, indent=2))
    return [md, csv_path, js]
