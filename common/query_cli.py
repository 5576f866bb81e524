"""``graspq query KEY``: get a key (status, latest, history, evaluate...) and print JSON replies."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from common.client import QueryError, get, rig_hint
from common.keys import PREFIX, Keys
from common.session import add_zenoh_args, open_session, zenoh_options
from common.settings import rig_name


def resolve(key: str, rig: str) -> str:
    """Full keys pass through; a short key such as ``quality/latest`` is put under the rig."""
    return key if key.startswith(f"{PREFIX}/") else f"{Keys(rig).root}/{key.lstrip('/')}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="graspq query",
        description="Query a graspq key and print each reply as JSON. Short keys are under graspq/<rig>/, "
        "e.g. `graspq query quality/latest` or `graspq query hand/status`.",
    )
    p.add_argument("key", help="key or selector, e.g. quality/latest or graspq/default/*/status")
    p.add_argument("--rig", help="rig of short keys (GRASPQ_RIG; default default)")
    p.add_argument("--payload", help="JSON payload, or @FILE, sent with the query (e.g. a grasp for evaluate)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for replies (5)")
    p.add_argument("--indent", type=int, default=2)
    add_zenoh_args(p)
    args = p.parse_args(argv)
    payload: Any = None
    try:
        options = zenoh_options(args)
        rig = rig_name(args.rig)
        selector = resolve(args.key, rig)
    except ValueError as exc:
        p.exit(2, f"graspq query: error: {exc}\n")
    try:
        if args.payload is not None:
            text = Path(args.payload[1:]).read_text() if args.payload.startswith("@") else args.payload
            payload = json.loads(text)
    except (ValueError, OSError) as exc:
        p.exit(2, f"graspq query: error: --payload: {exc}\n")
    try:
        with open_session(options) as session:
            replies = get(session, selector, payload, args.timeout)
            hint = "" if replies or not selector.startswith(f"{Keys(rig).root}/") else rig_hint(session, rig)
    except QueryError as exc:
        print(f"graspq query: {exc}", file=sys.stderr)
        return 1
    except ConnectionError as exc:
        print(f"graspq query: {exc}", file=sys.stderr)
        return 1
    if not replies:
        print(f"graspq query: no reply for {selector} within {args.timeout:g} s{hint}", file=sys.stderr)
        return 1
    for reply in replies:
        print(json.dumps(reply, indent=args.indent or None, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
