"""``graspq replay``: republish an MCAP recording as msgpack with its original timing.

Messages go out in file order, each at its recorded ``log_time`` (relative to the first, divided
by ``--speed``). Stamps are moved to the replay's clock (docs/recording.md): a quality service
checks them against its own clock and would refuse an hour-old recording.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from common.keys import PREFIX, check_rig
from common.service import Service, ServiceConfig, add_common_args, common_config, parse_or_exit
from services.recorder.mcapio import Reading, Recorded, from_json
from services.recorder.schemas import key_path

log = logging.getLogger("graspq.replay")

#: keys never replayed: commands to devices and services. Replaying a recorded target into a
#: live rig would move the hand; a params put would undo the parameters a re-run is meant to try.
COMMANDS = ("hand/target", "hand/servo", "sim/scene", "quality/params")


@dataclass
class ReplayConfig(ServiceConfig):
    path: str = ""
    speed: float = 1.0
    loop: bool = False
    target_rig: str | None = None  # rewrite graspq/<rig>/ to this rig
    include: list[str] = field(default_factory=list)  # key path patterns; empty: all
    exclude: list[str] = field(default_factory=list)
    restamp: bool = True
    progress: float = 1.0


def wanted(path: str, config: ReplayConfig) -> bool:
    """Whether key path ``path`` (``tactile/forces``) is replayed."""
    if path in COMMANDS:
        return False
    if config.include and not any(fnmatch.fnmatchcase(path, p) for p in config.include):
        return False
    return not any(fnmatch.fnmatchcase(path, p) for p in config.exclude)


def target_key(topic: str, rig: str | None) -> str:
    """The key to publish a recorded topic on: its rig chunk replaced by ``rig`` when given."""
    parts = topic.split("/", 2)
    if rig is None or len(parts) < 3 or parts[0] != PREFIX:
        return topic
    return f"{PREFIX}/{rig}/{parts[2]}"


def first_stamp(message: Recorded) -> float:
    """The message's ``stamp`` (s), else its receive time."""
    try:
        stamp = json.loads(message.data).get("stamp")
    except (ValueError, AttributeError):
        stamp = None
    ok = isinstance(stamp, int | float) and not isinstance(stamp, bool)
    return float(stamp) if ok else message.log_time / 1e9


class Player:
    """One pass over the file per :meth:`play`; publishers are made once per key."""

    def __init__(self, svc: Service, config: ReplayConfig) -> None:
        self.svc = svc
        self.config = config
        self._pubs: dict[str, zenoh.Publisher] = {}
        self.sent = 0
        self.skipped = 0
        self.recorded_s = 0.0  # s of recording played in this pass
        self.passes = 0
        self._last_line = time.monotonic()

    def show(self, force: bool = False) -> None:
        """The progress line, at most every ``progress`` s unless ``force``."""
        now = time.monotonic()
        if not force and now - self._last_line < self.config.progress:
            return
        self._last_line = now
        print(
            f"replay {self.config.path}: pass {self.passes + 1}, {self.recorded_s:.1f} s, {self.sent:,} messages "
            f"sent, {self.skipped:,} skipped, {self.svc.counters.dropped():,} drops",
            file=sys.stderr,
            flush=True,
        )

    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self.svc.publisher(key)
            self._pubs[key] = pub
        return pub

    def play(self) -> Reading:
        """Play the file once; returns the reading (``complete`` False for a file cut short)."""
        config = self.config
        with open(config.path, "rb") as stream:
            reading = Reading(stream)
            first_log: int | None = None
            start = wall = 0.0
            anchors: dict[str, tuple[float, float]] = {}  # topic -> (origin, offset) of its stamps
            for message in reading:
                if self.svc.stop.is_set():
                    break
                path = key_path(message.topic)
                if not wanted(path, config):
                    self.skipped += 1
                    continue
                if first_log is None:
                    first_log, start, wall = message.log_time, time.monotonic(), time.time()
                elapsed = (message.log_time - first_log) / 1e9
                self.recorded_s = elapsed
                delay = start + elapsed / config.speed - time.monotonic()
                if delay > 0 and self.svc.wait(delay):
                    break
                anchor = anchors.get(message.topic)
                if anchor is None:
                    # a key's first message keeps its stamp's distance from its receipt, at the
                    # receipt's place in the replay; its later stamps keep their distances from that
                    # first stamp, divided by --speed (so each stream stays evenly spaced)
                    receipt = wall + elapsed / config.speed
                    anchor = (first_stamp(message), receipt - message.log_time / 1e9)
                    anchors[message.topic] = anchor
                origin, offset = anchor if config.restamp else (0.0, 0.0)
                scale = 1.0 / config.speed if config.restamp else 1.0
                try:
                    payload = from_json(message.data, offset, scale, origin)
                except ValueError as exc:  # not JSON: a file not written by graspq record
                    self.svc.counters.drop("not_json", f"{message.topic}: {exc}", log)
                    continue
                self._publisher(target_key(message.topic, config.target_rig)).put(payload)
                self.sent += 1
                self.svc.counters.inc("published")
                self.show()
        return reading


def replay(config: ReplayConfig) -> int:
    with Service("replay", config) as svc:
        player = Player(svc, config)
        svc.set_state("running", f"replaying {config.path}")
        while not svc.stop.is_set():
            reading = player.play()
            if not reading.complete:
                log.warning(
                    "%s ends before its summary (%s): replayed up to its last whole chunk", config.path, reading.error
                )
            if not config.loop or player.sent == 0:
                break
            player.passes += 1
        player.show(force=True)
    return 0


def build(args: argparse.Namespace) -> ReplayConfig:
    base = common_config(args)
    if not Path(args.file).is_file():
        raise ValueError(f"FILE: {args.file}: no such file")
    with open(args.file, "rb") as stream:
        if stream.read(8) != b"\x89MCAP0\r\n":
            raise ValueError(f"FILE: {args.file} is not an MCAP file")
    if not 0.01 <= args.speed <= 1000:
        raise ValueError(f"--speed: {args.speed!r} is outside 0.01-1000")
    return ReplayConfig(
        **base,
        path=args.file,
        speed=args.speed,
        loop=args.loop,
        target_rig=check_rig(args.rig) if args.rig else None,
        include=list(args.include or []),
        exclude=list(args.exclude or []),
        restamp=not args.keep_stamps,
    )


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="graspq replay",
        description="Republish a graspq MCAP recording as msgpack with its original timing; --rig R "
        f"publishes under graspq/R/ instead of the recorded rig. Commands ({', '.join(COMMANDS)}) are never "
        "replayed.",
    )
    p.add_argument("file", metavar="FILE", help="an MCAP file written by graspq record")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed (default 1: real time)")
    p.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    p.add_argument(
        "--include",
        action="append",
        metavar="PATTERN",
        help="replay only key paths matching PATTERN (fnmatch, e.g. 'tactile/*'), repeatable",
    )
    p.add_argument(
        "--exclude",
        action="append",
        metavar="PATTERN",
        help="do not replay key paths matching PATTERN, e.g. 'quality/*' when a quality service "
        "recomputes the metrics; repeatable",
    )
    p.add_argument(
        "--keep-stamps",
        action="store_true",
        help="publish the recorded stamps unchanged (a quality service refuses old stamps)",
    )
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    from common.service import run

    config = parse_or_exit(parser(), build, argv)
    return run(replay, config)


if __name__ == "__main__":
    sys.exit(main())
