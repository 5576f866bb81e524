"""Score candidate grasps remotely and read the live metrics of a running graspq rig.

python examples/score_grasp.py --connect tcp/127.0.0.1:7447 --rig sim
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from graspq import Client, QueryError


def equator_grasp(mu: float) -> dict:
    """Three contacts on a unit sphere's equator, pushing to the centre (validation.md's first row)."""
    contacts = []
    for k in range(3):
        a = 2 * math.pi * k / 3
        p = [math.cos(a), math.sin(a), 0.0]
        contacts.append({"position": p, "normal": [-x for x in p]})
    return {"mu": mu, "edges": 8, "rho": 1.0, "reference": [0, 0, 0], "contacts": contacts}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--connect", help="router endpoint (GRASPQ_CONNECT; default tcp/127.0.0.1:7447)")
    p.add_argument("--rig", help="rig name (GRASPQ_RIG; default default)")
    args = p.parse_args()
    # unset flags fall back to the environment and defaults, as for every graspq command
    with Client(args.rig, [args.connect] if args.connect else None) as client:
        for mu in (0.3, 0.5, 1.0):
            result = client.evaluate(equator_grasp(mu))
            print(
                f"equator grasp mu={mu}: Q_LRW={result['unit']['q_lrw']:.7f}  Q'_LRW={result['unit']['q_lrw_sum']:.7f}"
            )
        try:
            latest = client.latest()
            print(f"live: Q_LRW={latest['unit']['q_lrw']:.6f}, contacts={[c['finger'] for c in latest['contacts']]}")
        except QueryError as exc:
            print(f"live: {exc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
