"""``graspq``: one subcommand per service and tool; each forwards its arguments to that module."""

from __future__ import annotations

import importlib
import sys

# subcommand -> (module with ``main(argv) -> int``, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "router": ("common.router", "run a Zenoh router (default tcp/127.0.0.1:7447)"),
    "hand": ("services.hand.__main__", "Allegro Hand v4 service (CAN)"),
    "tactile": ("services.tactile.__main__", "OptoForce fingertip force service (serial DAQ)"),
    "tracker": ("services.tracker.__main__", "Polhemus Fastrak pose service (serial)"),
    "quality": ("services.quality.__main__", "grasp quality service (sync, contacts, Q_LRW)"),
    "evaluate": ("services.quality.evaluate_cli", "evaluate a grasp description (JSON in, JSON out)"),
    "query": ("common.query_cli", "query a key (status, latest metrics, history, ...)"),
    "watch": ("common.watch", "live terminal view of the metrics"),
    "status": ("common.status_cli", "every service of a rig in one table: state, rates, drops, device, servo"),
    "world": ("services.world.__main__", "the simulated world: device simulators on ptys"),
    "up": ("services.world.up", "run a whole simulated rig and the paper's experiment"),
    "calibrate": ("services.calibrate.__main__", "bring-up checks: force sign, tare, sensor mounts, tracker"),
    "record": ("services.recorder.record", "record a rig's streams to an MCAP file (JSON, Foxglove-ready)"),
    "mark": ("common.mark_cli", "publish an experiment marker (hold start/end, a note) for the recording"),
    "replay": ("services.recorder.replay", "republish an MCAP recording with its original timing"),
    "rescore": ("services.recorder.rescore", "re-score a recording offline with other mu, edges or rho"),
    "report": ("services.recorder.report", "a recording's grasps: Table I (Markdown, CSV) and plots"),
    "foxglove": ("services.foxglove.__main__", "a live Foxglove WebSocket server: frames, contacts, metrics"),
    "ros2": ("services.ros2.__main__", "bridge to ROS 2 over rmw_zenoh: topics out, ROS inputs in (--in)"),
}


def usage() -> str:
    width = max(len(name) for name in COMMANDS)
    lines = ["usage: graspq COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    lines += ["", "graspq COMMAND --help shows a command's flags."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"graspq: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    sys.argv = [f"graspq {name}", *rest]
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
