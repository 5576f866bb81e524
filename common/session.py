"""Zenoh sessions opened from one place: mode, endpoints, config file; multicast scouting always off."""

from __future__ import annotations

import argparse
import json
import logging
import os
import threading
import time
from dataclasses import dataclass, field

import zenoh

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("client", "peer", "router")


class SessionError(ConnectionError):
    """A Zenoh session could not be opened."""


@dataclass
class ZenohOptions:
    """How to reach the Zenoh network; flag > environment > config file > default."""

    mode: str = "client"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    config_file: str | None = None

    def endpoints(self) -> list[str]:
        """Connect endpoints, defaulting to the local router for a client."""
        if self.connect:
            return self.connect
        return [DEFAULT_ENDPOINT] if self.mode == "client" else []


def _split(value: str | None) -> list[str]:
    return [part.strip() for part in (value or "").split(",") if part.strip()]


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """The Zenoh flags every graspq command takes."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (env GRASPQ_CONNECT; default {DEFAULT_ENDPOINT})",
    )
    group.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on (GRASPQ_LISTEN)",
    )
    group.add_argument("--mode", choices=MODES, help="zenoh mode (GRASPQ_MODE; default client)")
    group.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 config file (GRASPQ_ZENOH_CONFIG)")


def zenoh_options(args: argparse.Namespace, default_mode: str = "client") -> ZenohOptions:
    """Options from parsed flags, falling back to the environment, then to defaults."""
    env = os.environ
    connect = getattr(args, "connect", None) or _split(env.get("GRASPQ_CONNECT"))
    listen = getattr(args, "listen", None) or _split(env.get("GRASPQ_LISTEN"))
    mode = getattr(args, "mode", None) or env.get("GRASPQ_MODE") or default_mode
    if mode not in MODES:
        raise ValueError(f"GRASPQ_MODE: {mode!r} is not one of {', '.join(MODES)}")
    config_file = getattr(args, "zenoh_config", None) or env.get("GRASPQ_ZENOH_CONFIG") or None
    if config_file and not os.path.isfile(config_file):
        raise ValueError(f"--zenoh-config: no such file {config_file!r}")
    for endpoint in [*connect, *listen]:
        if "/" not in endpoint:
            raise ValueError(f"--connect/--listen: {endpoint!r} is not an endpoint like tcp/HOST:PORT")
    return ZenohOptions(mode=mode, connect=list(connect), listen=list(listen), config_file=config_file)


def make_config(options: ZenohOptions) -> zenoh.Config:
    """A zenoh.Config for ``options``, with multicast scouting switched off."""
    config = zenoh.Config.from_file(options.config_file) if options.config_file else zenoh.Config()
    config.insert_json5("mode", json.dumps(options.mode))
    endpoints = options.endpoints()
    if endpoints:
        config.insert_json5("connect/endpoints", json.dumps(endpoints))
    if options.listen:
        config.insert_json5("listen/endpoints", json.dumps(options.listen))
    # Only loopback traffic is allowed on these machines, and labs rarely want discovery by
    # broadcast: multicast scouting is off in every graspq configuration.
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def open_session(
    options: ZenohOptions,
    stop: threading.Event | None = None,
    retry: bool = False,
    max_backoff: float = 5.0,
) -> zenoh.Session:
    """Open a session; with ``retry`` keep trying (with backoff) until it opens or ``stop`` is set."""
    backoff = 0.2
    while True:
        try:
            return zenoh.open(make_config(options))
        except zenoh.ZError as exc:
            if not retry:
                raise SessionError(f"cannot open zenoh session ({options.mode}): {exc}") from exc
            log.warning(
                "zenoh: cannot reach %s, retrying in %.1f s",
                ", ".join(options.endpoints()) or "the network",
                backoff,
            )
            if stop is not None and stop.wait(backoff):
                raise SessionError("stopped before a zenoh session could be opened") from exc
            if stop is None:
                time.sleep(backoff)
            backoff = min(backoff * 2, max_backoff)
