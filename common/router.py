"""``graspq router``: a Zenoh router in a Python session (routing only; zenohd is for compose)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from common.session import ZenohOptions, add_zenoh_args, open_session, zenoh_options

log = logging.getLogger("graspq.router")
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def run_router(options: ZenohOptions, stop: threading.Event, ready: threading.Event | None = None) -> int:
    """Run a router until ``stop`` is set."""
    with open_session(options) as session:
        log.info("router %s listening on %s", session.zid(), ", ".join(options.listen))
        if ready is not None:
            ready.set()
        stop.wait()
    log.info("router stopped")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="graspq router", description=__doc__)
    add_zenoh_args(parser)
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    args = parser.parse_args(argv)
    try:
        options = zenoh_options(args, default_mode="router")
    except ValueError as exc:
        parser.error(str(exc))
    options.mode = "router"
    options.listen = options.listen or [DEFAULT_LISTEN]
    if not args.connect:
        options.connect = []  # a router connects to nothing unless told to
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        return run_router(options, stop)
    except Exception as exc:  # a bad endpoint or a taken port: one sentence, non-zero
        print(f"graspq router: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
