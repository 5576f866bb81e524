"""The console's Table I: a valid grasp shows its values and P(FC); an invalid one shows none."""

from __future__ import annotations

from typing import Any

from rich.console import Console

from services.world.results import COLUMNS, P_FC_WIDTH, rich_table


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
    console.print(rich_table(rows, "t", width))
    lines = console.export_text().splitlines()
    out = {r["grasp"]: next(line for line in lines if line.strip().startswith(r["grasp"] + " ")) for r in rows}
    return {**out, "head": next(line for line in lines if "FC (truth)" in line)}


def test_the_console_table_shows_p_fc_of_valid_grasps_only() -> None:
    lines = rendered([row("I", True, 0.483), row("II", True, None), row("III", False, 0.97)])
    assert lines["head"].split()[-1] == "P(FC)"
    assert lines["I"].split()[-1] == "48%" and "0.00352 ± 0.00020" in lines["I"] and "51% (99%)" in lines["I"]
    assert lines["II"].split()[-1] == "-"  # no band: nothing measured, nothing shown
    assert "97%" not in lines["III"] and "0.00352" not in lines["III"] and lines["III"].split()[-1] == "—"


def test_a_narrow_console_leaves_p_fc_out_rather_than_cut_it() -> None:
    """Below P_FC_WIDTH columns rich would cut the column (100 % read as "10"): it is left out
    there, and every value that is shown is whole."""
    for width in (80, P_FC_WIDTH - 1):
        console = Console(width=width, record=True, color_system=None)
        console.print(rich_table([row("I", True, 1.0)], "t", width))
        text = console.export_text()
        assert "P(" not in text and "%" not in text.split("(99%)")[-1]  # no column, and no part of one
    lines = rendered([row("I", True, 1.0)], P_FC_WIDTH)
    assert lines["head"].split()[-1] == "P(FC)" and lines["I"].split()[-1] == "100%"
