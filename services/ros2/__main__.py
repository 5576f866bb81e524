"""``graspq ros2``: command-line entry of the ROS 2 bridge (rmw_zenoh format; docs/ros2.md)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from common.geometry import transform_of
from common.kinematics import HandModel, mounts_from_config
from common.messages import FINGERS
from common.router import add_security_args, router_settings, tls_of
from common.service import add_common_args, common_config, parse_or_exit, run
from common.session import DEFAULT_LISTEN, ZenohOptions, zenoh_options
from common.settings import load_yaml, whole_number
from services.ros2.bridge import TIMESTAMPING, Frames, HandGeometry, InMap, Ros2Config
from services.ros2.bridge import main as run_bridge
from services.ros2.format import DURABILITY, HISTORY, RELIABILITY, FormatError, Qos

DEFAULT_QUALITY = Path(__file__).resolve().parents[2] / "config" / "quality.yaml"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="graspq ros2",
        description="Mirror graspq's streams as ROS 2 topics (rmw_zenoh), and feed graspq from ROS 2 topics (--in).",
    )
    parser.add_argument("--domain", help="ROS domain id (ROS_DOMAIN_ID; default 0)")
    parser.add_argument("--namespace", help="topic namespace (default /graspq/<rig>)")
    parser.add_argument("--node-name", default="graspq_bridge", help="ROS node name (default graspq_bridge)")
    parser.add_argument("--reliability", choices=sorted(RELIABILITY), default="reliable")
    parser.add_argument("--durability", choices=sorted(DURABILITY), default="volatile")
    parser.add_argument("--history", choices=sorted(HISTORY), default="keep_last")
    parser.add_argument("--depth", default="10", help="history depth (default 10)")
    parser.add_argument("--in", dest="inbound", metavar="MAP", help="YAML map of ROS topics to graspq inputs")
    parser.add_argument("--no-out", action="store_true", help="do not mirror graspq's keys to ROS (only --in)")
    parser.add_argument("--no-pose-tf", action="store_true", help="do not send tracker -> object on /tf")
    parser.add_argument("--config", metavar="FILE", help="YAML: joint_names, frames (GRASPQ_ROS2_CONFIG)")
    parser.add_argument(
        "--quality-config",
        metavar="FILE",
        help="the quality service's YAML, whose contact section (hand, mounts, palm_in_tracker) places the sensor "
        "frames on /tf (default config/quality.yaml)",
    )
    parser.add_argument("--no-sensor-tf", action="store_true", help="do not send tracker -> palm -> sensors on /tf")
    parser.add_argument(
        "--router",
        action="store_true",
        help="be the rig's router too, in place of `graspq router` (listens on --listen, default "
        f"{DEFAULT_LISTEN}, with its login and access control): graspq's samples reach ROS without "
        "a second hop through a router (docs/ros2.md)",
    )
    add_common_args(parser)
    add_security_args(parser)
    return parser


def _text(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{where}: expected a non-empty text")
    return value


def _names(value: Any, where: str) -> tuple[str, ...]:
    if not isinstance(value, list) or len(value) != 16:
        raise ValueError(f"{where}: expected a list of 16 joint names in graspq's order")
    return tuple(_text(v, f"{where}[{i}]") for i, v in enumerate(value))


def _section(data: dict[str, Any], name: str, where: str) -> dict[str, Any]:
    value = data.get(name) or {}
    if not isinstance(value, dict):
        raise ValueError(f"{where}.{name}: expected a mapping")
    return value


def frames_from(data: dict[str, Any], where: str) -> Frames:
    section = _section(data, "frames", where)
    defaults = Frames()
    sensors = dict(defaults.sensors)
    for finger, frame in _section(section, "sensors", f"{where}.frames").items():
        if finger not in FINGERS:
            raise ValueError(f"{where}.frames.sensors.{finger}: unknown finger (expected one of {FINGERS})")
        sensors[finger] = _text(frame, f"{where}.frames.sensors.{finger}")
    return Frames(
        sensors=sensors,
        tracker=_text(section.get("tracker", defaults.tracker), f"{where}.frames.tracker"),
        object=_text(section.get("object", defaults.object), f"{where}.frames.object"),
        contact_prefix=_text(section.get("contact_prefix", defaults.contact_prefix), f"{where}.frames.contact_prefix"),
        palm=_text(section.get("palm", defaults.palm), f"{where}.frames.palm"),
    )


def geometry_from(path: str) -> HandGeometry:
    """The quality config's ``contact`` section: the hand, its sensor mounts, palm_in_tracker."""
    contact = load_yaml(path, "--quality-config").get("contact") or {}
    if not isinstance(contact, dict):
        raise ValueError("--quality-config: contact: expected a mapping")
    side = contact.get("hand", "right")
    if side not in ("right", "left"):
        raise ValueError(f"--quality-config: contact.hand: expected right or left, got {side!r}")
    return HandGeometry(
        HandModel.for_side(side),
        mounts_from_config(contact.get("mounts") or {}),
        transform_of(contact.get("palm_in_tracker", {}), "contact.palm_in_tracker"),
    )


def inmap_from(data: dict[str, Any], where: str) -> InMap:
    """The ``--in`` file: ``joints``, ``forces``, ``pose`` sections, at least one (docs/ros2.md)."""
    unknown = set(data) - {"joints", "forces", "pose"}
    if unknown:
        raise ValueError(f"{where}: unknown section {sorted(unknown)[0]!r} (expected joints, forces, pose)")
    joints, forces, pose = (_section(data, n, where) for n in ("joints", "forces", "pose"))
    fields: dict[str, Any] = {}
    if joints:
        fields["joints"] = _text(joints.get("topic"), f"{where}.joints.topic")
        if "names" in joints:
            fields["joint_names"] = _names(joints["names"], f"{where}.joints.names")
    if forces:
        topics = _section(forces, "topics", f"{where}.forces")
        if not topics:
            raise ValueError(f"{where}.forces.topics: expected finger: topic entries")
        for finger, topic in topics.items():
            if finger not in FINGERS:
                raise ValueError(f"{where}.forces.topics.{finger}: unknown finger (expected one of {FINGERS})")
            _text(topic, f"{where}.forces.topics.{finger}")
        fields["forces"] = dict(topics)
        mode = forces.get("mode", "together")
        if mode not in ("together", "latest"):
            raise ValueError(f"{where}.forces.mode: {mode!r} must be together or latest")
        fields["forces_mode"] = mode
    if pose:
        if ("topic" in pose) == ("tf" in pose):
            raise ValueError(f"{where}.pose: give either topic (PoseStamped) or tf (parent, child), not both")
        if "topic" in pose:
            fields["pose"] = _text(pose["topic"], f"{where}.pose.topic")
        else:
            tf = _section(pose, "tf", f"{where}.pose")
            parent = tf.get("parent", "")
            if not isinstance(parent, str):
                raise ValueError(f"{where}.pose.tf.parent: expected a frame name")
            fields["pose_tf"] = (parent, _text(tf.get("child"), f"{where}.pose.tf.child"))
        station = pose.get("station", 1)
        if isinstance(station, bool) or not isinstance(station, int) or station < 1:
            raise ValueError(f"{where}.pose.station: expected a whole number >= 1")
        fields["station"] = station
    if not fields:
        raise ValueError(f"{where}: maps nothing (give joints, forces or pose)")
    return InMap(**fields)


def build_config(args: argparse.Namespace) -> Ros2Config:
    """Flags over environment over file over defaults; ValueError names the bad field."""
    extra: dict[str, Any] = {}
    path = args.config or os.environ.get("GRASPQ_ROS2_CONFIG")
    if path:
        source = "--config" if args.config else "GRASPQ_ROS2_CONFIG"
        data = load_yaml(path, source, section="ros2")
        extra["frames"] = frames_from(data, source)
        if "joint_names" in data:
            extra["joint_names"] = _names(data["joint_names"], f"{source}.joint_names")
    if args.inbound:
        extra["inbound"] = inmap_from(load_yaml(args.inbound, "--in"), "--in")
    domain = args.domain if args.domain is not None else os.environ.get("ROS_DOMAIN_ID") or "0"
    try:
        qos = Qos(args.reliability, args.durability, args.history, whole_number(args.depth, "--depth"))
    except FormatError as exc:
        raise ValueError(str(exc)) from None
    common = common_config(args)
    if args.router:
        common["zenoh"] = hosted_router(args, common["rig"])
    else:
        given = next((f for f in ("secrets", "no_auth", "tls_cert", "tls_key", "tls_ca") if getattr(args, f)), None)
        if given:
            raise ValueError(f"--{given.replace('_', '-')}: a router's setting, only with --router")
    if qos.durability == "transient_local" and not common["zenoh"].config_file:
        raise ValueError(f"--durability transient_local: {TIMESTAMPING}")
    config = Ros2Config(
        **common,
        domain=whole_number(domain, "--domain" if args.domain is not None else "ROS_DOMAIN_ID"),
        namespace=args.namespace or "",
        node=args.node_name,
        qos=qos,
        out=not args.no_out,
        pose_tf=not args.no_pose_tf,
        geometry=None if args.no_sensor_tf else geometry_from(args.quality_config or str(DEFAULT_QUALITY)),
        **extra,
    )
    return config.validate()


def hosted_router(args: argparse.Namespace, rig: str) -> ZenohOptions:
    """The Zenoh options of ``--router``: ``graspq router``'s (a router, listening on --listen or
    DEFAULT_LISTEN, connecting only where told), with its login and access control."""
    if args.mode not in (None, "router"):
        raise ValueError(f"--mode {args.mode}: --router makes the bridge a router")
    args.rig, args.options, args.tls = rig, zenoh_options(args, router=True), tls_of(args)
    options = args.options
    try:
        options.settings = router_settings(args)
    except OSError as exc:
        raise ValueError(f"--secrets: {exc}") from None
    return options


def main(argv: list[str] | None = None) -> int:
    config = parse_or_exit(build_parser(), build_config, argv)
    return run(run_bridge, config)


if __name__ == "__main__":
    sys.exit(main())
