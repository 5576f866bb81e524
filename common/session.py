"""Zenoh sessions opened from one place: mode, endpoints, config file; multicast scouting always off.

Every graspq command and ``common.client.Client`` resolve their Zenoh settings here, the same
way: a flag (or keyword argument), then the environment (``GRASPQ_CONNECT``, ``GRASPQ_LISTEN``,
``GRASPQ_MODE``, ``GRASPQ_ZENOH_CONFIG``, ``GRASPQ_RECONNECT``, ``GRASPQ_STREAMS``), then the ``--zenoh-config``
file, then the defaults below. Whatever else the file sets (access control, authentication,
TLS, timeouts) is kept as written.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import zenoh

from common.errors import LinkError
from common.lifecycle import Backoff

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: where ``graspq router`` listens unless told otherwise (zenoh's own default is every interface)
DEFAULT_LISTEN = DEFAULT_ENDPOINT
MODES = ("client", "peer", "router")
#: the longest wait, in seconds, between attempts to reach a lost router; attempts start
#: RECONNECT_FIRST s after the loss and double up to it. Zenoh's own default is 1 s doubling to
#: 4 s, so a service finds a restarted router up to 4 s late; one TCP connect attempt every
#: 0.5 s costs nothing on a lab network.
DEFAULT_RECONNECT = 0.5
RECONNECT_FIRST = 0.1
#: how the high-rate streams (joints, forces, pose, metrics) travel: "tcp", on the one reliable
#: link; or "udp", best effort on a second, UDP link to the same host and port beside the TCP one,
#: which keeps everything else (commands, queries, declarations). Over a lossy link a lost TCP
#: segment holds every later sample until it is retransmitted; a lost UDP datagram is one lost
#: sample (docs/network.md).
STREAMS = ("tcp", "udp")
#: with ``--streams udp``: how long a new session may take to show its UDP link, how many times
#: it is opened for one, and how long Zenoh waits for a link's handshake (its default, 10 s, is
#: what each try of a lost UDP handshake costs)
STREAM_LINK_WAIT, STREAM_LINK_TRIES, STREAM_OPEN_TIMEOUT_MS = 1.0, 3, 4000


class SessionError(LinkError, ConnectionError):
    """A Zenoh session could not be opened."""


@dataclass
class ZenohOptions:
    """Resolved Zenoh settings: build them with :func:`zenoh_options` (flags) or :func:`resolve`.

    ``connect`` empty means the default endpoint for a client; ``reconnect`` (the longest wait
    between attempts to reach a lost router, s) None means the config file's ``connect/retry``
    if it has one, else ``DEFAULT_RECONNECT``.
    """

    mode: str = "client"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    config_file: str | None = None
    reconnect: float | None = None
    streams: str = "tcp"
    #: config settings written over the file's, by path (a router's login and access control)
    settings: dict[str, Any] = field(default_factory=dict)

    def endpoints(self) -> list[str]:
        """Connect endpoints, defaulting to the local router for a client."""
        if self.connect:
            return self.connect
        return [DEFAULT_ENDPOINT] if self.mode == "client" else []


def _split(value: str | None) -> list[str]:
    return [part.strip() for part in (value or "").split(",") if part.strip()]


def _zenoh_reason(exc: Exception) -> str:
    """Zenoh's parse error as a short phrase with its line and column."""
    text = re.sub(r" at \S+\.rs:\d+\.?", "", str(exc))
    found = re.search(r'msg: "(.*?)", location: Some\(Location \{ line: (\d+), column: (\d+)', text)
    if found:
        return f"{found[1]} (line {found[2]}, column {found[3]})"
    found = re.search(r"-->\s*(\d+):(\d+).*?=\s*([^\n]+)", text, re.S)
    if found:
        return f"{found[3].strip()} (line {found[1]}, column {found[2]})"
    first = next((line.strip() for line in text.splitlines() if line.strip()), "unreadable")
    return first[:200]


def load_zenoh_file(path: str, source: str = "--zenoh-config") -> zenoh.Config:
    """A Zenoh JSON5/YAML config file; a missing or malformed one is a ValueError naming it."""
    if not os.path.isfile(path):
        raise ValueError(f"{source} {path}: no such file")
    try:
        return zenoh.Config.from_file(path)
    except zenoh.ZError as exc:
        raise ValueError(f"{source} {path}: not a valid zenoh config: {_zenoh_reason(exc)}") from None


_DEFAULTS = zenoh.Config()


def _file_value(config: zenoh.Config, key: str) -> Any:
    """A setting the file gives (None when it leaves zenoh's default)."""
    value = json.loads(config.get_json(key))
    return None if value == json.loads(_DEFAULTS.get_json(key)) else value


def _endpoints_for(value: Any, mode: str) -> list[str]:
    """A file's endpoint list, or its per-mode map's entry for ``mode``."""
    if isinstance(value, Mapping):
        value = value.get(mode)
    return [str(v) for v in value] if isinstance(value, list) else []


def resolve(
    *,
    mode: str | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    config_file: str | None = None,
    reconnect: float | None = None,
    streams: str | None = None,
    default_mode: str = "client",
    router: bool = False,
    env: Mapping[str, str] | None = None,
) -> ZenohOptions:
    """Settings from arguments, then the environment, then the config file, then defaults.

    ``router``: the settings of ``graspq router``, which is always a router, listens on
    ``DEFAULT_LISTEN`` unless told otherwise, and ignores ``GRASPQ_CONNECT`` and ``GRASPQ_MODE``
    (they say where the *clients* go; a router given them would connect to itself).
    ValueError names the setting that is wrong.
    """
    env = os.environ if env is None else env
    source = "--zenoh-config" if config_file else "GRASPQ_ZENOH_CONFIG"
    config_file = config_file or env.get("GRASPQ_ZENOH_CONFIG") or None
    file = load_zenoh_file(config_file, source) if config_file else None
    if router:
        mode = "router"
    else:
        env_mode = env.get("GRASPQ_MODE")
        if not mode and env_mode and env_mode not in MODES:
            raise ValueError(f"GRASPQ_MODE: {env_mode!r} is not one of {', '.join(MODES)}")
        mode = mode or env_mode or (_file_value(file, "mode") if file else None) or default_mode
    if mode not in MODES:
        raise ValueError(f"--mode: {mode!r} is not one of {', '.join(MODES)}")
    connect = list(connect or ([] if router else _split(env.get("GRASPQ_CONNECT"))))
    if not connect and file is not None:
        connect = _endpoints_for(_file_value(file, "connect/endpoints"), mode)
    listen = list(listen or _split(env.get("GRASPQ_LISTEN")))
    if not listen and file is not None:
        listen = _endpoints_for(_file_value(file, "listen/endpoints"), mode)
    if not listen and mode == "router":
        listen = [DEFAULT_LISTEN]
    for endpoint in [*connect, *listen]:
        if "/" not in endpoint:
            raise ValueError(f"--connect/--listen: {endpoint!r} is not an endpoint like tcp/HOST:PORT")
    if reconnect is None and env.get("GRASPQ_RECONNECT"):
        try:
            reconnect = float(env["GRASPQ_RECONNECT"])
        except ValueError:
            raise ValueError(f"GRASPQ_RECONNECT: {env['GRASPQ_RECONNECT']!r} is not a number of seconds") from None
    if reconnect is not None and not 0.01 <= reconnect <= 60:
        raise ValueError(f"--reconnect: {reconnect!r} s is outside 0.01-60 s")
    where = "--streams" if streams else "GRASPQ_STREAMS"
    streams = streams or env.get("GRASPQ_STREAMS") or "tcp"
    if streams not in STREAMS:
        raise ValueError(f"{where}: {streams!r} is not one of {', '.join(STREAMS)}")
    if streams == "udp":
        for endpoint in [*connect, *listen]:
            if not endpoint.startswith(("tcp/", "udp/")):
                raise ValueError(
                    f"--streams udp: {endpoint!r} is not a tcp/ endpoint; the streams' UDP link would not be"
                    " encrypted as a tls/ or quic/ link is (use --streams tcp there)"
                )
    return ZenohOptions(
        mode=mode, connect=connect, listen=listen, config_file=config_file, reconnect=reconnect, streams=streams
    )


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """The Zenoh flags every graspq command takes."""
    group = parser.add_argument_group("zenoh (flag > environment > --zenoh-config file > default)")
    group.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (GRASPQ_CONNECT, comma separated; default {DEFAULT_ENDPOINT})",
    )
    group.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on (GRASPQ_LISTEN)",
    )
    group.add_argument("--mode", choices=MODES, help="zenoh mode (GRASPQ_MODE; default client)")
    group.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 config file (GRASPQ_ZENOH_CONFIG)")
    group.add_argument(
        "--reconnect",
        type=float,
        metavar="S",
        help=f"longest wait between attempts to reach a lost router, s (GRASPQ_RECONNECT; "
        f"default: the --zenoh-config file's connect/retry, else {DEFAULT_RECONNECT:g})",
    )
    group.add_argument(
        "--streams",
        choices=STREAMS,
        help="how joints, forces, pose and metrics travel: tcp (one reliable link) or udp (best effort on a"
        " second, UDP link beside each tcp/ one, for lossy networks; the router needs it too)"
        " (GRASPQ_STREAMS; default tcp)",
    )


def zenoh_options(args: argparse.Namespace, default_mode: str = "client", router: bool = False) -> ZenohOptions:
    """Options from parsed flags, then the environment, the config file and defaults (:func:`resolve`)."""
    return resolve(
        mode=getattr(args, "mode", None),
        connect=getattr(args, "connect", None),
        listen=getattr(args, "listen", None),
        config_file=getattr(args, "zenoh_config", None),
        reconnect=getattr(args, "reconnect", None),
        streams=getattr(args, "streams", None),
        default_mode=default_mode,
        router=router,
    )


def make_config(options: ZenohOptions) -> zenoh.Config:
    """A zenoh.Config for ``options`` over its config file, with multicast scouting switched off.

    Only what ``options`` resolved is written (mode, endpoints, retry period); everything else in
    the file, such as access control, authentication and TLS, is kept as the file has it.
    """
    config = load_zenoh_file(options.config_file) if options.config_file else zenoh.Config()
    config.insert_json5("mode", json.dumps(options.mode))
    endpoints: list[Any] = list(options.endpoints())
    listen = list(options.listen)
    if options.streams == "udp":
        endpoints = [_with_udp_link(e) for e in endpoints]
        listen += [_udp_twin(e) for e in listen if e.startswith("tcp/")]
        # zenoh admits one link per session unless told otherwise, on both sides
        config.insert_json5("transport/unicast/max_links", json.dumps(max(2, _links(config))))
        config.insert_json5("transport/unicast/open_timeout", json.dumps(STREAM_OPEN_TIMEOUT_MS))
    if endpoints:
        config.insert_json5("connect/endpoints", json.dumps(endpoints))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    period = options.reconnect
    if period is None and (options.config_file is None or _file_value(config, "connect/retry") is None):
        period = DEFAULT_RECONNECT
    if period is not None:
        max_ms = max(1, round(period * 1000))
        retry = {
            "period_init_ms": min(max_ms, round(RECONNECT_FIRST * 1000)),
            "period_max_ms": max_ms,
            "period_increase_factor": 2.0,
        }
        config.insert_json5("connect/retry", json.dumps(retry))
    for key, value in flatten(options.settings):
        config.insert_json5(key, json.dumps(value))
    # Only loopback traffic is allowed on these machines, and labs rarely want discovery by
    # broadcast: multicast scouting is off in every graspq configuration.
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def flatten(settings: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """Leaf paths of a config map, so inserting them keeps the file's other settings; the
    ``access_control`` block goes in whole (its lists are one setting)."""
    out: list[tuple[str, Any]] = []
    for key, value in settings.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping) and key != "access_control":
            out += flatten(value, path + "/")
        else:
            out.append((path, value))
    return out


def _udp_twin(endpoint: str) -> str:
    """``udp/HOST:PORT?rel=0`` beside ``tcp/HOST:PORT[?metadata][#config]``: best-effort traffic
    only (TCP's socket options do not apply to it)."""
    locator = endpoint.partition("#")[0].removeprefix("tcp/")
    return f"udp/{locator}{';' if '?' in locator else '?'}rel=0"


def _with_udp_link(endpoint: str) -> str | dict[str, Any]:
    """A tcp/ connect endpoint as two links to the same router: it and its UDP twin. "allOf" is
    how a client (which keeps one router) asks for more than one link to it."""
    if not endpoint.startswith("tcp/"):
        return endpoint
    return {"strategy": "allOf", "locators": [endpoint, _udp_twin(endpoint)]}


def _links(config: zenoh.Config) -> int:
    value = json.loads(config.get_json("transport/unicast/max_links"))
    return int(value) if isinstance(value, int) else 1


def has_udp_link(session: zenoh.Session) -> bool:
    """Whether the session has a UDP link (``--streams udp``'s, for the streams)."""
    return any(str(link.src).startswith("udp/") for link in session.info.links())


def _with_stream_link(options: ZenohOptions, session: zenoh.Session) -> zenoh.Session:
    """With ``--streams udp``, a session whose UDP link did not open is opened again: Zenoh opens
    the links of an "allOf" group best effort and never retries a missing one, and a UDP
    handshake is lost with any of its datagrams (one in five on a link that loses 5 %). After
    ``STREAM_LINK_TRIES`` the session is kept on TCP alone, and the streams travel there."""
    if options.streams != "udp" or not any(e.startswith("tcp/") for e in options.endpoints()):
        return session
    for attempt in range(1, STREAM_LINK_TRIES + 1):
        deadline = time.monotonic() + STREAM_LINK_WAIT
        while not has_udp_link(session) and time.monotonic() < deadline:
            time.sleep(0.02)
        if has_udp_link(session):
            return session
        if attempt == STREAM_LINK_TRIES:
            break
        log.info("zenoh: no UDP link for the streams yet (try %d of %d); opening again", attempt, STREAM_LINK_TRIES)
        session.close()
        session = zenoh.open(make_config(options))
    log.warning(
        "zenoh: --streams udp, but no UDP link to %s after %d tries; the streams travel on TCP"
        " (is the router run with --streams udp, and UDP open to its port?)",
        ", ".join(options.endpoints()),
        STREAM_LINK_TRIES,
    )
    return session


def open_session(
    options: ZenohOptions,
    stop: threading.Event | None = None,
    retry: bool = False,
    max_backoff: float = 5.0,
) -> zenoh.Session:
    """Open a session; with ``retry`` keep trying (with backoff) until it opens or ``stop`` is set."""
    retry_delay = Backoff(0.2, max_backoff)
    make_config(options)  # a bad config file is a ValueError here, never a retry loop
    while True:
        try:
            return _with_stream_link(options, zenoh.open(make_config(options)))
        except zenoh.ZError as exc:
            if not retry:
                reason = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(exc)).strip()
                where = ", ".join(options.endpoints()) or "the network"
                raise SessionError(f"cannot open a zenoh {options.mode} session to {where}: {reason}") from exc
            delay = retry_delay.failed()
            log.warning(
                "zenoh: cannot reach %s, retrying in %.1f s",
                ", ".join(options.endpoints()) or "the network",
                delay,
            )
            if stop is not None and stop.wait(delay):
                raise SessionError("stopped before a zenoh session could be opened") from exc
            if stop is None:
                time.sleep(delay)
