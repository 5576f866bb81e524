"""``graspq hand``: flags -> HandConfig -> the dead-man guardian, which runs the hand service as its child."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from common.service import add_common_args, common_config, parse_or_exit, run
from common.settings import file_path, load_yaml
from services.hand import guardian
from services.hand.service import HandConfig, check_config
from services.hand.service import main as service_main


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="graspq hand",
        description="Allegro Hand v4 over CAN: publishes graspq/<rig>/hand/joints, "
        "takes graspq/<rig>/hand/target and graspq/<rig>/hand/servo.",
    )
    ap.add_argument("--interface", help="python-can interface: socketcan, pcan, kvaser, slcan, virtual")
    ap.add_argument("--channel", help="CAN channel: can0, PCAN_USBBUS1, /dev/ttyACM0, /dev/pts/N")
    ap.add_argument("--bitrate", type=int, help="bit rate (the hand runs at 1000000)")
    ap.add_argument("--device-id", type=int, help="hand device id 0-3 (default 0)")
    ap.add_argument("--sim", action="store_true", help="run against the in-process simulated hand")
    ap.add_argument("--hand", choices=("right", "left"), help="expected side (default: as reported)")
    ap.add_argument("--poses", metavar="FILE", help="poses/gains/mounts YAML (GRASPQ_HAND_POSES)")
    ap.add_argument("--router-loss", type=float, metavar="S", help="hold the target S s without a router (10)")
    ap.add_argument("--target-timeout", type=float, metavar="S", help="servo off after S s without a put (off)")
    ap.add_argument("--watchdog-periods", type=int, metavar="N", help="fault after N periods without a set (10)")
    ap.add_argument("--slcan-sleep", type=float, metavar="S", help="wait S s after opening an slcan port (default 0)")
    ap.add_argument("--command-rate", type=float, metavar="HZ", help="targets served per second, the latest wins (100)")
    ap.add_argument(
        "--no-guardian",
        action="store_true",
        help="run in this process, without the guardian that zeroes the hand when the service dies",
    )
    ap.add_argument(
        "--hang-timeout",
        type=float,
        metavar="S",
        help="the guardian kills the service and zeroes the hand when its control loop is silent S s (5; 0: never)",
    )
    ap.add_argument("--guarded-by", type=int, metavar="PID", help=argparse.SUPPRESS)  # set by the guardian
    ap.add_argument("--heartbeat-fd", type=int, metavar="FD", help=argparse.SUPPRESS)  # set by the guardian
    add_common_args(ap)
    return ap


def build(args: argparse.Namespace) -> HandConfig:
    fields: dict[str, Any] = {}
    for flag, name in (
        ("interface", "interface"),
        ("channel", "channel"),
        ("bitrate", "bitrate"),
        ("device_id", "device_id"),
        ("hand", "hand"),
        ("router_loss", "router_loss_s"),
        ("target_timeout", "target_timeout_s"),
        ("slcan_sleep", "slcan_sleep_s"),
        ("watchdog_periods", "watchdog_periods"),
        ("command_rate", "command_rate_hz"),
        ("guarded_by", "guarded_by"),
        ("heartbeat_fd", "heartbeat_fd"),
        ("hang_timeout", "hang_timeout_s"),
    ):
        value = getattr(args, flag)
        if value is not None:
            fields[name] = value
    poses, source = file_path(args.poses, "GRASPQ_HAND_POSES", "--poses")
    if poses:
        load_yaml(poses, source)  # a missing or malformed file: the one error every command gives
        fields["poses"] = poses
    if args.sim:
        fields["sim"] = True
    if args.no_guardian:
        fields["guardian"] = False
    fields.update(common_config(args))
    config = HandConfig(**fields)
    check_config(config)
    return config


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    config = parse_or_exit(parser(), build, argv)
    if config.guarded_by is not None:
        guardian.die_with_guardian(config.guarded_by)
    elif config.guardian:
        return guardian.run(config, argv)
    return run(service_main, config)


if __name__ == "__main__":
    sys.exit(main())
