"""The console's Table I: a valid grasp shows its values and P(FC); an invalid one shows none."""

from __future__ import annotations

from typing import Any

from rich.console import Console

from services.world.results import COLUMNS, rich_table


def row(grasp: str, valid: bool, p_fc: float | None) -> dict[str, Any]:
    stats = {"mean": 0.00352, "std": 0.0002}
    return {
        "grasp": grasp, "valid": valid, "reason": "" if valid else "servo off after hand fault", "object": "carton",
        "mu": 0.4, "samples": 131, "force_closure": 0.51, "truth.force_closure": 0.99, "p_fc.unit": p_fc,
        **{key: stats for key, _ in COLUMNS},
    }  # fmt: skip


def rendered(rows: list[dict[str, Any]], width: int = 200) -> dict[str, str]:
    """Each grasp's line of the table printed ``width`` columns wide, and its head under "head"."""
    console = Console(width=width, record=True, color_system=None)
    console.print(rich_table(rows, "t", console))
    lines = console.export_text().splitlines()
    out = {r["grasp"]: next(line for line in lines if line.strip().startswith(r["grasp"] + " ")) for r in rows}
    return {**out, "head": next(line for line in lines if line.split()[:1] == ["grasp"])}


def test_the_console_table_shows_p_fc_of_valid_grasps_only() -> None:
    lines = rendered([row("I", True, 0.483), row("II", True, None), row("III", False, 0.97)])
    assert lines["head"].split()[-1] == "P(FC)"
    assert lines["I"].split()[-1] == "48%" and "0.00352 ± 0.00020" in lines["I"] and "51% (99%)" in lines["I"]
    assert lines["II"].split()[-1] == "-"  # no band: nothing measured, nothing shown
    assert "97%" not in lines["III"] and "0.00352" not in lines["III"] and lines["III"].split()[-1] == "—"


def test_p_fc_is_shown_whole_or_not_at_all() -> None:
    """Where the table with P(FC) does not fit, rich would cut the column (100 % read as "10"): it
    is left out there; at every width it is either whole or absent, and a wide console has it."""
    long = {**row("I", True, 1.0), "object": "styrofoam"}
    shown = {}
    for width in range(80, 131, 5):
        lines = rendered([long], width)
        text = "\n".join(lines.values())
        shown[width] = "P(FC)" in lines["head"]
        if shown[width]:
            assert lines["head"].split()[-1] == "P(FC)" and lines["I"].split()[-1] == "100%", width
        else:
            assert "P(" not in text and "%" not in lines["I"].split("(99%)")[-1], width  # no part of it
    assert not shown[80] and shown[130]
