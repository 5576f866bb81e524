"""``graspq mark EVENT``: one ``experiment/events`` marker from the operator of a real rig (the
start and end of each hold, a note), recorded with the streams by ``graspq record``."""

from __future__ import annotations

import argparse
import sys
import time

import zenoh

from common.keys import Keys
from common.messages import EVENTS, Event
from common.session import add_zenoh_args, open_session, zenoh_options
from common.settings import rig_name


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="graspq mark",
        description="Publish one experiment marker on graspq/<rig>/experiment/events (docs/protocol.md).",
    )
    p.add_argument("event", choices=EVENTS, help="what happened")
    p.add_argument("--grasp", help="the grasp's name, e.g. tripod")
    p.add_argument("--trial", type=int, help="repetition of that grasp, from 0")
    p.add_argument("--note", help="free text")
    p.add_argument("--rig", help="rig name (GRASPQ_RIG; default default)")
    add_zenoh_args(p)
    args = p.parse_args(argv)
    try:
        options = zenoh_options(args)
        keys = Keys(rig_name(args.rig))
        if args.trial is not None and args.trial < 0:
            raise ValueError(f"--trial: expected an integer >= 0, got {args.trial}")
    except ValueError as exc:
        p.exit(2, f"graspq mark: error: {exc}\n")
    # seq: the marker's time in microseconds, increasing across separate invocations of this tool
    msg = Event(time.time(), time.time_ns() // 1000, args.event, args.grasp, args.trial, args.note)
    try:
        with open_session(options) as session:
            session.put(keys.of("experiment", "events"), msg.encode(), congestion_control=zenoh.CongestionControl.BLOCK)
    except ConnectionError as exc:
        print(f"graspq mark: {exc}", file=sys.stderr)
        return 1
    print(f"{keys.of('experiment', 'events')}: {args.event}" + (f" {args.grasp}" if args.grasp else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
