"""``graspq tracker``: command-line entry of the Fastrak pose service."""

from __future__ import annotations

import argparse
import os
import sys

from common.service import add_common_args, common_config, parse_or_exit, run
from common.settings import file_path, load_yaml, whole_number
from services.tracker.service import TrackerConfig, fields_from_mapping
from services.tracker.service import main as run_service


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="graspq tracker", description="Publish Polhemus Fastrak receiver poses over Zenoh."
    )
    parser.add_argument("--config", metavar="FILE", help="YAML settings (GRASPQ_TRACKER_CONFIG)")
    parser.add_argument("--port", help="serial port or pyserial URL (GRASPQ_TRACKER_PORT; /dev/ttyUSB0)")
    parser.add_argument("--baud", help="baud rate (default 115200)")
    parser.add_argument("--station", help="the object's receiver station, 1-4 (default 1)")
    parser.add_argument(
        "--receiver",
        action="append",
        metavar="NAME=STATION",
        help="an extra receiver published on graspq/<rig>/tracker/NAME, repeatable",
    )
    parser.add_argument("--format", help="ascii or binary records (default binary)")
    parser.add_argument("--orientation", help="quaternion or euler output (default quaternion)")
    parser.add_argument("--sim", action="store_true", help="run a simulated Fastrak on a pty")
    add_common_args(parser)
    return parser


def build_config(args: argparse.Namespace) -> TrackerConfig:
    """Flags over environment over file over defaults; ValueError names the bad field."""
    settings: dict[str, object] = {}
    path, source = file_path(args.config, "GRASPQ_TRACKER_CONFIG")
    if path:
        settings.update(fields_from_mapping(load_yaml(path, source, section="tracker")))
    if os.environ.get("GRASPQ_TRACKER_PORT"):
        settings["port"] = os.environ["GRASPQ_TRACKER_PORT"]
    flags: dict[str, object] = {}
    if args.port is not None:
        flags["port"] = args.port
    if args.baud is not None:
        flags["baud"] = whole_number(args.baud, "--baud")
    if args.station is not None:
        flags["station"] = whole_number(args.station, "--station")
    if args.format is not None:
        flags["format"] = args.format
    if args.orientation is not None:
        flags["orientation"] = args.orientation
    if args.receiver:
        receivers: dict[str, int] = {}
        for item in args.receiver:
            name, sep, st = item.partition("=")
            if not sep:
                raise ValueError(f"--receiver: {item!r} must look like NAME=STATION, e.g. hand=2")
            receivers[name] = whole_number(st, f"--receiver {name}")
        flags["receivers"] = receivers
    settings.update(fields_from_mapping(flags))
    config = TrackerConfig(**common_config(args), sim=bool(args.sim), **settings)  # type: ignore[arg-type]
    return config.validate()


def main(argv: list[str] | None = None) -> int:
    config = parse_or_exit(build_parser(), build_config, argv)
    return run(run_service, config)


if __name__ == "__main__":
    sys.exit(main())
