"""``graspq foxglove``: command-line entry of the live Foxglove server (docs/foxglove.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.service import add_common_args, common_config, parse_or_exit, run
from common.settings import load_yaml
from services.foxglove.service import FoxgloveConfig
from services.foxglove.service import main as serve


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="graspq foxglove",
        description="A live Foxglove WebSocket server: the hand's and the object's frames (/tf), contacts with "
        "force arrows and friction pyramids (/contacts), and the metrics, forces, joints and pose as "
        "plottable JSON channels. Connect Foxglove to ws://HOST:PORT.",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0: any free port)")
    p.add_argument("--rate", type=float, default=50.0, help="Hz, most updates a second per channel (default 50)")
    p.add_argument(
        "--quality-config",
        metavar="FILE",
        help="the quality service's YAML: hand, sensor mounts and palm_in_tracker for the frames "
        "(default config/quality.yaml)",
    )
    p.add_argument("--ready-file", type=Path, help="write the port here once the server listens (scripts, tests)")
    add_common_args(p)
    return p


def build(args: argparse.Namespace) -> FoxgloveConfig:
    from services.quality.config import build_config

    if not 0 <= args.port < 65536:
        raise ValueError(f"--port: {args.port} is not a TCP port")
    if not 0 < args.rate <= 1000:
        raise ValueError(f"--rate: {args.rate!r} must be more than 0 and at most 1000 Hz")
    path = args.quality_config or str(Path(__file__).resolve().parents[2] / "config" / "quality.yaml")
    data = load_yaml(path, "--quality-config")
    data["state_file"] = None
    contact = build_config(data, {}).contact
    flags = {"host": args.host, "port": args.port, "rate": args.rate, "ready_file": args.ready_file}
    return FoxgloveConfig(**common_config(args), **flags, contact=contact)


def main(argv: list[str] | None = None) -> int:
    config = parse_or_exit(parser(), build, argv)
    return run(serve, config)


if __name__ == "__main__":
    sys.exit(main())
