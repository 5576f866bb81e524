"""The uncertainty band against the simulated rig's truth (issue 19): does the truth's Q lie in it?

Runs ``graspq up --record --headless`` (the nine paper grasps, or ``--grasps``), then reads the
recording: for each Monte Carlo block of a valid grasp's hold, the world's true contacts at the
stamp of the set the block was drawn for are scored (``evaluate``, the set's own mu, edges, rho);
for each set, the truth at its stamp. Prints per grasp and case A: the share of blocks whose
[q05, mean + 2 std] holds the true Q_LRW (goal >= 90 %), and the share of sets whose guaranteed
lower bound q_lrw_lo is at or below it (goal: all, where the world's errors are inside the error
model's bounds: the scenario's force noise and mounts are, its dome contact model is not modelled
as a bounded error). Run: ``.venv/bin/python bench/bench_coverage.py [--grasps I,II]``.
"""

from __future__ import annotations

import argparse
import bisect
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchlib import free_port  # noqa: E402

from services.quality import evaluate  # noqa: E402
from services.recorder.mcapio import Reading  # noqa: E402

#: a truth sample counts for a set when it is this close in stamp, s
NEAR = 0.02


def read(path: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]], list[dict[str, Any]]]:
    metrics, truth, events = [], [], []
    with path.open("rb") as stream:
        for rec in Reading(stream):
            name = rec.topic.split("/", 2)[2]
            if name == "quality/metrics":
                metrics.append(json.loads(rec.data))
            elif name == "sim/truth":
                truth.append(json.loads(rec.data))
            elif name == "experiment/events":
                events.append(json.loads(rec.data))
    truth.sort(key=lambda t: t["stamp"])
    return metrics, truth, events


def holds(events: list[dict[str, Any]]) -> dict[str, tuple[float, float]]:
    out, opened = {}, {}
    for e in events:
        if e["event"] == "hold_start":
            opened[e["grasp"]] = e["stamp"]
        elif e["event"] == "hold_end" and e.get("grasp") in opened:
            out[e["grasp"]] = (opened.pop(e["grasp"]), e["stamp"])
    return out


class Truth:
    """The world's true Q_LRW (case A) at a stamp, scored once per truth sample."""

    def __init__(self, samples: list[dict[str, Any]]) -> None:
        self.samples = samples
        self.stamps = [t["stamp"] for t in samples]
        self._scored: dict[tuple[int, float, int, float], float | None] = {}

    def q(self, stamp: float, params: dict[str, Any]) -> float | None:
        i = bisect.bisect_left(self.stamps, stamp)
        near = [j for j in (i - 1, i) if 0 <= j < len(self.stamps) and abs(self.stamps[j] - stamp) <= NEAR]
        if not near:
            return None
        j = min(near, key=lambda k: abs(self.stamps[k] - stamp))
        key = (j, float(params["mu"]), int(params["edges"]), float(params["rho"]))
        if key not in self._scored:
            contacts = self.samples[j].get("contacts") or []
            grasp = {"mu": key[1], "edges": key[2], "rho": key[3], "reference": [0.0, 0.0, 0.0],
                     "contacts": [{"position": c["position"], "force": c["force"]} for c in contacts]}  # fmt: skip
            self._scored[key] = float(evaluate(grasp)["unit"]["q_lrw"]) if contacts else 0.0
        return self._scored[key]


def coverage(folder: Path) -> list[dict[str, Any]]:
    metrics, samples, events = read(folder / "run.mcap")
    valid = {r["grasp"]: r["valid"] for r in json.loads((folder / "results.json").read_text())}
    truth = Truth(samples)
    rows = []
    for grasp, (start, end) in holds(events).items():
        inside = [m for m in metrics if start <= m["stamp"] <= end]
        blocks = {m["mc"]["seq"]: m for m in inside if m.get("mc") and m["mc"].get("unit")}
        covered = total = 0
        widths, zero = [], 0
        for m in blocks.values():
            stats = m["mc"]["unit"]["q_lrw"]
            q = truth.q(m["mc"]["stamp"], m["params"])
            if q is None:
                continue
            total += 1
            covered += stats["q05"] - 1e-12 <= q <= stats["mean"] + 2 * stats["std"] + 1e-12
            if q > 0:
                widths.append((stats["mean"] + 2 * stats["std"] - stats["q05"]) / q)
            else:
                zero += 1
        above = counted = 0
        for m in inside:
            lo = m["unit"].get("q_lrw_lo")
            q = truth.q(m["stamp"], m["params"])
            if lo is None or q is None:
                continue
            counted += 1
            above += q >= lo - 1e-12
        rows.append({"grasp": grasp, "valid": valid.get(grasp), "blocks": total, "covered": covered,
                     "sets": counted, "above_lo": above,
                     "width": sum(widths) / len(widths) if widths else None, "zero": zero})  # fmt: skip
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--grasps", help="comma-separated grasps (default: all nine)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="graspq-coverage-") as tmp:
        out = Path(tmp)
        up = ["-m", "services.world.up", "--headless", "--record", "--rig", "coverage", "--port", str(free_port())]
        up += ["--out", str(out)] + (["--grasps", args.grasps] if args.grasps else [])
        done = subprocess.run(
            [sys.executable, *up], cwd=ROOT, capture_output=True, text=True, timeout=1800, check=False
        )
        if not (out / "run.mcap").is_file():
            print(f"graspq up wrote no recording (exit {done.returncode}):\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
            return 1
        rows = coverage(out)
    print("grasp  valid  MC blocks (true Q 0)  truth in [q05, mean+2sd]  band width / true Q  sets  truth >= q_lrw_lo")
    blocks = covered = sets = above = 0
    for r in rows:
        share = f"{r['covered'] / r['blocks']:.0%}" if r["blocks"] else "-"
        lo = f"{r['above_lo'] / r['sets']:.0%}" if r["sets"] else "-"
        width = f"{r['width']:.2f}" if r["width"] is not None else "-"
        counts = f"{r['blocks']} ({r['zero']})"
        print(f"{r['grasp']:<6} {r['valid']!s:<6} {counts:>18}  {share:>24}  {width:>19}  {r['sets']:>4}  {lo:>17}")
        if r["valid"]:
            blocks, covered, sets, above = (
                blocks + r["blocks"],
                covered + r["covered"],
                sets + r["sets"],
                above + r["above_lo"],
            )
    if blocks and sets:
        print(f"valid grasps: {covered / blocks:.1%} of {blocks} blocks covered (goal >= 90 %), "
              f"{above / sets:.1%} of {sets} sets at or above q_lrw_lo (goal 100 %)")  # fmt: skip
    print(f"graspq up exit code {done.returncode}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
