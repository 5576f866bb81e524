"""``graspq router``: a Zenoh router in a Python session (routing only; zenohd is for compose).

Secure by default: unless ``--no-auth`` is given, the router requires a usrpwd login and applies
access control per role (docs/security.md). The credentials directory (``--secrets``, default
``~/.config/graspq/<rig>/``) is made on the first run: a random password per role and a client
config per role to give each service with ``--zenoh-config``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
from pathlib import Path
from typing import Any

import zenoh

from common import security
from common.keys import check_rig
from common.lifecycle import STOP_SIGNALS, Signals
from common.session import ZenohOptions, add_zenoh_args, flatten, make_config, zenoh_options

log = logging.getLogger("graspq.router")
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def run_router(
    options: ZenohOptions,
    stop: threading.Event,
    ready: threading.Event | None = None,
    settings: dict[str, Any] | None = None,
) -> int:
    """Run a router until ``stop`` is set; ``settings`` (a config map) go over ``options``' config."""
    config = make_config(options)
    for key, value in flatten(settings or {}):
        config.insert_json5(key, json.dumps(value))
    with zenoh.open(config) as session:
        listening = json.loads(config.get_json("listen/endpoints"))  # with --streams udp's UDP twins
        log.info("router %s listening on %s", session.zid(), ", ".join(map(str, listening)))
        if ready is not None:
            ready.set()
        stop.wait()
    log.info("router stopped")
    return 0


def file_secures(options: ZenohOptions) -> bool:
    """True when the --zenoh-config file brings its own usrpwd dictionary or access control."""
    if not options.config_file:
        return False
    config = zenoh.Config.from_file(options.config_file)
    dictionary = json.loads(config.get_json("transport/auth/usrpwd/dictionary_file"))
    return bool(dictionary) or bool(json.loads(config.get_json("access_control/enabled")))


def add_security_args(parser: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    """The router's login and access-control flags (also ``graspq ros2 --router``'s)."""
    sec = parser.add_argument_group("security (docs/security.md)")
    sec.add_argument(
        "--secrets",
        metavar="DIR",
        help="credentials directory, made if missing (GRASPQ_SECRETS; default ~/.config/graspq/<rig>)",
    )
    sec.add_argument(
        "--no-auth",
        action="store_true",
        help="no login and no access control: anyone who reaches the port may publish (tests, a closed bench)",
    )
    sec.add_argument("--tls-cert", type=Path, metavar="FILE", help="router certificate (PEM) for tls/ listeners")
    sec.add_argument("--tls-key", type=Path, metavar="FILE", help="the certificate's private key (PEM)")
    sec.add_argument("--tls-ca", type=Path, metavar="FILE", help="CA the clients check the router against (PEM)")
    return sec


def tls_of(args: argparse.Namespace) -> security.Tls:
    """The --tls-* flags, checked (ValueError names the one that is wrong)."""
    tls = security.Tls(args.tls_cert, args.tls_key, args.tls_ca)
    tls.check()
    return tls


def parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="graspq router", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_zenoh_args(parser)
    parser.add_argument(
        "--rig", default=os.environ.get("GRASPQ_RIG", "default"), help="rig the access control is for (GRASPQ_RIG)"
    )
    sec = add_security_args(parser)
    sec.add_argument("--init-only", action="store_true", help="write the credentials directory and exit")
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    args = parser.parse_args(argv)
    try:
        check_rig(args.rig)
        args.options = zenoh_options(args, default_mode="router", router=True)
        args.tls = tls_of(args)
        if args.no_auth and args.init_only:
            raise ValueError("--init-only: writes credentials, which --no-auth does without")
    except ValueError as exc:
        parser.exit(2, f"graspq router: error: {exc}\n")
    # resolve(router=True) made it a router listening on DEFAULT_LISTEN unless told otherwise, and
    # connecting only where --connect or the config file say (never to GRASPQ_CONNECT)
    return args


def secure(args: argparse.Namespace) -> dict[str, Any]:
    """Make the credentials directory and return the router's settings; prints where they are."""
    directory = Path(args.secrets or os.environ.get("GRASPQ_SECRETS") or security.default_dir(args.rig))
    creds = security.prepare(directory, args.rig, args.tls)
    verb = "made" if creds.created else "using"
    print(f"graspq router: {verb} credentials for rig {args.rig!r} in {creds.directory}", flush=True)
    print(f"graspq router: give each service --zenoh-config {creds.directory}/<role>.json5", flush=True)
    print(f"graspq router: roles {', '.join(security.ROLES)}", flush=True)
    return security.router_settings(creds.directory, args.rig, args.tls)


def router_settings(args: argparse.Namespace, init_only: bool = False) -> dict[str, Any]:
    """The config settings for the router's login and access control: none with --no-auth, the
    --zenoh-config file's own when it brings them, else the credentials directory's (made if
    missing). ``args``: the security flags, ``rig``, ``tls`` and ``options``."""
    if args.no_auth:
        log.warning("--no-auth: no login and no access control on %s", ", ".join(args.options.listen))
        return security.router_settings_tls(args.tls)
    if file_secures(args.options) and not init_only:
        log.info("login and access control from %s", args.options.config_file)
        return security.router_settings_tls(args.tls)
    return secure(args)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        settings = router_settings(args, init_only=args.init_only)
        if args.init_only:
            return 0
    except (OSError, ValueError) as exc:
        print(f"graspq router: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    try:
        with Signals(STOP_SIGNALS, lambda signum: stop.set()):
            return run_router(args.options, stop, settings=settings)
    except Exception as exc:  # a bad endpoint or a taken port: one sentence, non-zero
        print(f"graspq router: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
