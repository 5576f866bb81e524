"""``graspq quality``: the grasp quality service (flags override the YAML file)."""

from __future__ import annotations

import argparse
import sys

from common.service import add_common_args, common_config, parse_or_exit, run
from common.settings import load_yaml
from services.quality.config import build_config
from services.quality.service import QualityConfig
from services.quality.service import main as service_main

# flag -> (settings key, type)
FLAGS = {
    "mu": float,
    "edges": int,
    "rho": float,
    "max_age": float,
    "max_hold": float,
    "max_future": float,
    "max_past": float,
    "state_file": str,
    "max_rate": float,
    "history": int,
    "smoothing": str,
    "smoothing_window": int,
}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="graspq quality", description=__doc__)
    p.add_argument("--config", metavar="FILE", help="YAML settings (see config/quality.yaml)")
    p.add_argument("--mu", type=float, help="friction coefficient (default 0.5)")
    p.add_argument("--edges", type=int, help="friction pyramid edges (default 6)")
    p.add_argument("--rho", type=float, help="torque scale, 1/m (default 1)")
    p.add_argument("--measures", help="extra measures: sigma_min,volume,isotropy")
    p.add_argument("--max-age", type=float, help="s a joints/pose sample may be from the force stamp (0.05)")
    p.add_argument("--max-hold", type=float, help="s a late stream's newest sample may be held (0.15)")
    p.add_argument("--max-future", type=float, help="s a stamp may be ahead of this machine's clock (0.5)")
    p.add_argument("--max-past", type=float, help="s a stamp may be behind this machine's clock (30)")
    p.add_argument(
        "--state-file",
        metavar="FILE",
        help="run-time params kept here across restarts ('' for none; default $GRASPQ_STATE_DIR/quality-RIG.json)",
    )
    p.add_argument("--max-rate", type=float, help="Hz, most metrics published per second (100)")
    p.add_argument("--history", type=int, help="metrics kept for history queries (1000)")
    p.add_argument("--smoothing", choices=("none", "mean", "median"), help="force smoothing (none)")
    p.add_argument("--smoothing-window", type=int, help="samples in the smoothing window (5)")
    p.add_argument("--threshold", type=float, help="N above which a finger is in contact (0.2)")
    p.add_argument("--hand", choices=("right", "left"), help="which Allegro hand (right)")
    add_common_args(p)
    return p


def build(args: argparse.Namespace) -> QualityConfig:
    data = load_yaml(args.config) if args.config else {}
    for name in FLAGS:
        value = getattr(args, name)
        if value is not None:
            data[name] = value
    if args.measures is not None:
        data["measures"] = [m for m in args.measures.split(",") if m]
    contact = dict(data.get("contact") or {})
    if args.threshold is not None:
        contact["threshold"] = args.threshold
    if args.hand is not None:
        contact["hand"] = args.hand
    data["contact"] = contact
    return build_config(data, common_config(args))


def main(argv: list[str] | None = None) -> int:
    config = parse_or_exit(parser(), build, argv)
    return run(service_main, config)


if __name__ == "__main__":
    sys.exit(main())
