"""The rig under load: `graspq up --headless` (all nine grasps) beside CPU-bound processes.

For each load it prints how many grasps are valid, how many valid ones agree with the truth
columns (force closure as the truth says; unit Q_LRW within 35 % of the truth's), and how many
valid ones are wrong. Targets (issue 15): with 2 hogs at least 8 of 9 valid and agreeing; with 4,
none wrong (what cannot be measured is marked invalid). `--hogs 0,2,4` chooses the loads.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

from benchlib import free_port

ROOT = Path(__file__).resolve().parent.parent
#: a valid grasp agrees when its unit Q_LRW is within this fraction of the truth's
TOLERANCE = 0.35
#: one experiment may take this long under load, s (nine grasps take about a minute on a quiet host)
TIMEOUT = 1200.0
HOG = "while True: pass"


def agrees(row: dict[str, Any]) -> bool:
    """Force closure on most sets exactly when the truth has it, and unit Q_LRW within TOLERANCE."""
    fc, truth_fc = row.get("force_closure"), row.get("truth.force_closure")
    measured, truth = row["unit.q_lrw"]["mean"], row["truth.unit.q_lrw"]["mean"]
    if fc is None or truth_fc is None or measured is None or truth is None:
        return False
    return (fc >= 0.5) == (truth_fc >= 0.5) and abs(measured - truth) <= TOLERANCE * abs(truth)


def run(hogs: int, out: Path) -> dict[str, Any]:
    """One experiment beside ``hogs`` CPU-bound processes (each started and ended by PID)."""
    load_before = os.getloadavg()[0]
    procs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(hogs)]
    started = time.monotonic()
    try:
        args = ["-m", "services.world.up", "--headless", "--rig", f"load{hogs}", "--port", str(free_port())]
        up = subprocess.run(
            [sys.executable, *args, "--out", str(out)],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=TIMEOUT,
            check=False,
        )
    finally:
        for proc in procs:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
    wall = time.monotonic() - started
    results = out / "results.json"
    rows = json.loads(results.read_text()) if results.is_file() else []
    valid = [row for row in rows if row["valid"]]
    right = [row for row in valid if agrees(row)]
    reasons = Counter(row["reason"].split("; ")[0].split(" (")[0] for row in rows if not row["valid"])
    return {
        "hogs": hogs,
        "grasps": len(rows),
        "valid": len(valid),
        "agree": len(right),
        "wrong": [row["grasp"] for row in valid if not agrees(row)],
        "code": up.returncode,
        "wall": wall,
        "load": (load_before, os.getloadavg()[0]),
        "reasons": reasons,
        "tail": "" if rows else (up.stdout + up.stderr)[-2000:],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--hogs", default="2,4", help="comma-separated numbers of CPU-bound processes (2,4)")
    p.add_argument("--out", help="keep each run's results here (default: a temporary folder)")
    args = p.parse_args(argv)
    loads = [int(n) for n in args.hogs.split(",")]
    print(f"rig under load on {os.cpu_count()} CPUs: graspq up --headless, 9 grasps, beside N CPU-bound processes")
    with tempfile.TemporaryDirectory(prefix="graspq-bench-") as tmp:
        base = Path(args.out) if args.out else Path(tmp)
        for hogs in loads:
            r = run(hogs, base / f"hogs{hogs}")
            wrong = ", ".join(r["wrong"]) or "none"
            print(
                f"{hogs} hogs: {r['valid']}/{r['grasps']} valid, {r['agree']} agree with the truth, "
                f"wrong: {wrong}; exit code {r['code']}; {r['wall']:.0f} s; "
                f"load average {r['load'][0]:.1f} before, {r['load'][1]:.1f} after"
            )
            for reason, n in r["reasons"].most_common():
                print(f"    invalid x{n}: {reason}")
            if r["tail"]:
                print(r["tail"])
            if hogs == 2:
                met = r["agree"] >= 8 and not r["wrong"]
                print(f"    target (>= 8 of 9 valid and agreeing, none wrong): {'met' if met else 'NOT met'}")
            elif hogs > 2:
                print(f"    target (none wrong): {'met' if not r['wrong'] else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
