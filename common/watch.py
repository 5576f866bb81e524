"""``graspq watch``: a live terminal view of the quality metrics and the contact table."""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from common.client import Client
from common.session import add_zenoh_args, zenoh_options


def _fmt(value: Any, digits: int = 6) -> str:
    return f"{value:.{digits}f}" if isinstance(value, int | float) else "-"


def render(metrics: dict[str, Any] | None, status: str = "") -> Group:
    """The view of one metrics message (None: waiting)."""
    if metrics is None:
        return Group(Text(f"waiting for graspq metrics... {status}", style="yellow"))
    summary = Table(title=f"grasp quality  seq {metrics.get('seq')}  stamp {metrics.get('stamp', 0):.3f}")
    summary.add_column("case")
    summary.add_column("Q_LRW (each |f| <= 1)", justify="right")
    summary.add_column("Q'_LRW (sum |f| <= 1)", justify="right")
    summary.add_column("force closure")
    for case in ("unit", "measured"):
        result = metrics.get(case) or {}
        closure = result.get("force_closure")
        summary.add_row(
            "A unit" if case == "unit" else "B measured",
            _fmt(result.get("q_lrw")),
            _fmt(result.get("q_lrw_sum")),
            Text(str(closure), style="green" if closure else "red"),
        )
    contacts = Table(title="contacts (object frame)")
    for name in ("finger", "state", "position [m]", "force [N]", "|f| [N]"):
        contacts.add_column(name)
    by_finger = {c["finger"]: c for c in metrics.get("contacts", [])}
    for finger, state in (metrics.get("fingers") or {}).items():
        c = by_finger.get(finger)
        if c is None:
            contacts.add_row(finger, state, "", "", "")
            continue
        force = c["force"]
        contacts.add_row(
            finger,
            state,
            " ".join(f"{x:+.4f}" for x in c["position"]),
            " ".join(f"{x:+.3f}" for x in force),
            f"{sum(x * x for x in force) ** 0.5:.3f}",
        )
    params = metrics.get("params", {})
    age = metrics.get("age", {})
    footer = Text(
        f"mu {params.get('mu')}  edges {params.get('edges')}  rho {params.get('rho')}   "
        f"set age {_fmt(age.get('set'), 4)} s  compute {_fmt(metrics.get('compute_time', 0) * 1e3, 3)} ms",
        style="dim",
    )
    return Group(summary, contacts, footer)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="graspq watch", description=__doc__)
    p.add_argument("--rig", default="default")
    p.add_argument("--refresh", type=float, default=10.0, help="screen refreshes per second (10)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: never)")
    add_zenoh_args(p)
    args = p.parse_args(argv)
    try:
        options = zenoh_options(args)
    except ValueError as exc:
        p.exit(2, f"graspq watch: error: {exc}\n")
    if args.refresh <= 0:
        p.exit(2, "graspq watch: error: --refresh must be > 0\n")
    latest: dict[str, Any] = {}
    lock = threading.Lock()

    def on_metrics(metrics: dict[str, Any]) -> None:
        with lock:
            latest["m"] = metrics

    deadline = time.monotonic() + args.duration if args.duration > 0 else None
    try:
        with Client(args.rig, options.endpoints(), options.mode) as client:
            client.subscribe(on_metrics)
            with Live(render(None), console=Console(), refresh_per_second=args.refresh) as live:
                while deadline is None or time.monotonic() < deadline:
                    time.sleep(1.0 / args.refresh)
                    with lock:
                        metrics = latest.get("m")
                    live.update(render(metrics))
    except KeyboardInterrupt:
        return 0
    except ConnectionError as exc:
        print(f"graspq watch: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
