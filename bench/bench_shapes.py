"""Contacts refined by the object's shape (issue 19): the pipeline against the simulated rig's truth,
without and with the objects' shapes.

Runs ``graspq up --headless`` over the nine paper grasps (or ``--grasps``) twice: as the paper
estimates contacts (on the dome, cones about the measured forces; the truth scored on the world's
true contacts and forces), and with ``--shapes`` (each contact the surface point nearest the dome,
cones about the surface normals; the truth scored the same way on the true contacts and normals).
Prints per grasp the mean unit Q_LRW of the pipeline and of the truth over the hold, the relative
error, and the share of sets in force closure of both; then whether the issue's target holds with
shapes: unit Q_LRW within 5 % of the truth for every grasp whose truth has force closure (in at
least 95 % of its truth samples), and force closure as the truth (shares within 5 points) in every
grasp. Run: ``.venv/bin/python bench/bench_shapes.py [--grasps I,II]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchlib import free_port  # noqa: E402

#: the issue's target: the relative error of the unit Q_LRW, and how far the force-closure shares may differ
Q_TOLERANCE = 0.05
FC_TOLERANCE = 0.05
#: a grasp "has force closure" when its truth is force closure in at least this share of samples
HAS_FC = 0.95


def run(grasps: str | None, shapes: bool) -> tuple[dict[str, dict[str, Any]], str]:
    """Rows of ``graspq up``'s results.json by grasp, and the tail of its output."""
    with tempfile.TemporaryDirectory(prefix="graspq-shapes-") as tmp:
        out = Path(tmp)
        rig = "shapes" if shapes else "dome"
        up = ["-m", "services.world.up", "--headless", "--rig", rig, "--port", str(free_port()), "--out", str(out)]
        up += (["--grasps", grasps] if grasps else []) + (["--shapes"] if shapes else [])
        done = subprocess.run(
            [sys.executable, *up], cwd=ROOT, capture_output=True, text=True, timeout=1800, check=False
        )
        results = out / "results.json"
        rows = {r["grasp"]: r for r in json.loads(results.read_text())} if results.is_file() else {}
        return rows, (done.stdout[-1500:] + done.stderr[-1500:])


def figures(row: dict[str, Any] | None) -> dict[str, Any]:
    """Unit Q_LRW of the pipeline and the truth, their relative error, the force-closure shares."""
    if row is None or not row.get("valid"):
        return {"valid": False}
    q, truth = row["unit.q_lrw"]["mean"], row["truth.unit.q_lrw"]["mean"]
    error = (q - truth) / truth if q is not None and truth else None
    return {"valid": True, "q": q, "truth": truth, "error": error,
            "fc": row.get("force_closure"), "truth_fc": row.get("truth.force_closure")}  # fmt: skip


def cells(f: dict[str, Any]) -> str:
    if not f["valid"]:
        return f"{'invalid':>44}"
    error = f"{f['error']:+.1%}" if f["error"] is not None else "-"
    fc = "-" if f["fc"] is None else f"{f['fc']:.0%}"
    truth_fc = "-" if f["truth_fc"] is None else f"{f['truth_fc']:.0%}"
    return f"{f['q']:>9.5f} {f['truth']:>9.5f} {error:>7} {fc:>6} ({truth_fc:>4})"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--grasps", help="comma-separated grasps (default: all nine)")
    args = p.parse_args()
    runs = {}
    for shapes in (False, True):
        rows, tail = run(args.grasps, shapes)
        if not rows:
            print(f"graspq up{' --shapes' if shapes else ''} wrote no results:\n{tail}")
            return 1
        again = [name for name, row in rows.items() if not row.get("valid")]
        for name in again:  # a busy host makes a grasp invalid (the world fell behind): once more
            print(f"{name}{' with shapes' if shapes else ''} invalid ({rows[name].get('reason')}): run again")
        if again:
            rows.update(run(",".join(again), shapes)[0])
        runs[shapes] = rows
    names = list(runs[True]) or list(runs[False])
    head = f"{'Q_LRW':>9} {'truth':>9} {'error':>7} {'FC':>6} {'(truth)':>6}"
    print(f"{'':6} {'dome estimate (the paper)':<44}   {'with the objects shapes':<44}")
    print(f"{'grasp':<6} {head}   {head}")
    fc_ok = q_ok = with_fc = 0
    misses = []
    for name in names:
        dome, shaped = figures(runs[False].get(name)), figures(runs[True].get(name))
        print(f"{name:<6} {cells(dome)}   {cells(shaped)}")
        if not shaped["valid"]:
            misses.append(f"{name}: invalid with shapes ({(runs[True].get(name) or {}).get('reason')})")
            continue
        same_fc = shaped["fc"] is not None and shaped["truth_fc"] is not None
        same_fc = same_fc and abs(shaped["fc"] - shaped["truth_fc"]) <= FC_TOLERANCE
        fc_ok += same_fc
        if not same_fc:
            misses.append(f"{name}: FC {shaped['fc']:.0%} against the truth's {shaped['truth_fc']:.0%}")
        if shaped["truth_fc"] is not None and shaped["truth_fc"] >= HAS_FC:
            with_fc += 1
            close = shaped["error"] is not None and abs(shaped["error"]) <= Q_TOLERANCE
            q_ok += close
            if not close:
                misses.append(f"{name}: Q_LRW {shaped['error']:+.1%} off the truth" if shaped["error"] is not None
                              else f"{name}: no Q_LRW")  # fmt: skip
    met = fc_ok == len(names) and q_ok == with_fc
    print(
        f"with shapes: Q_LRW within {Q_TOLERANCE:.0%} of the truth in {q_ok} of {with_fc} grasps with force closure "
        f"(truth FC >= {HAS_FC:.0%}); FC as the truth (within {FC_TOLERANCE:.0%}) in {fc_ok} of {len(names)}: "
        f"target {'met' if met else 'missed'}"
    )
    for miss in misses:
        print(f"  {miss}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
