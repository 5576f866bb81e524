"""``graspq status``: every service of a rig in one table: state, rates, drops, device, servo.

Queries ``graspq/<rig>/*/status`` twice, ``--window`` seconds apart, so the rates are measured
(the change of each service's counters over the window), and asks who holds a liveliness token
so a service that is up but does not answer is listed too. Without a terminal it prints one plain
line per service; ``--json`` prints a list for scripts. Exit code 1 when no service answers.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import zenoh
from rich.console import Console
from rich.table import Table

from common.client import Client, QueryError
from common.session import add_zenoh_args, zenoh_options
from common.settings import rig_name

#: counters that are not samples (totals of something else) and get no rate
NOT_RATES = ("dropped",)


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def rates(first: dict[str, Any], second: dict[str, Any]) -> dict[str, float]:
    """Per-second rate of each counter between two status replies of one service (same process)."""
    if first.get("pid") != second.get("pid"):
        return {}  # restarted in between: its counters started again
    span_a, span_b = _number(first.get("uptime")), _number(second.get("uptime"))
    if span_a is None or span_b is None or span_b - span_a <= 0:
        return {}
    span = span_b - span_a
    out = {}
    before, after = first.get("counters") or {}, second.get("counters") or {}
    for name, value in after.items():
        old = _number(before.get(name))
        new = _number(value)
        if name in NOT_RATES or old is None or new is None:
            continue
        out[name] = (new - old) / span
    return out


def drops(status: dict[str, Any]) -> dict[str, int]:
    dropped = (status.get("counters") or {}).get("dropped") or {}
    return {str(k): int(v) for k, v in dropped.items() if _number(v) is not None}


def device_text(status: dict[str, Any]) -> str:
    """A one-line summary of the device map: model (or interface/channel) and port(s)."""
    device = status.get("device") or {}
    if not isinstance(device, dict):
        return ""
    parts = []
    name = device.get("model") or "/".join(str(device[k]) for k in ("interface", "channel") if device.get(k))
    if name:
        parts.append(str(name))
    if device.get("sim"):
        parts.append("sim")
    ports = device.get("ports") or ([device["port"]] if device.get("port") else [])
    parts += [str(p) for p in ports]
    if device.get("serial"):
        parts.append(f"serial {device['serial']}")
    return " ".join(parts)


def servo_text(status: dict[str, Any]) -> str:
    """The hand's servo: ``on``, or ``off (reason)``, with a fault; empty for other services."""
    control = status.get("control")
    if not isinstance(control, dict) or "servo" not in control:
        return ""
    text = "on" if control.get("servo") else "off"
    reason = control.get("servo_reason")
    if not control.get("servo") and reason:
        text += f" ({reason})"
    if control.get("fault"):
        text += f", fault: {control['fault']}"
    return text


def row(name: str, status: dict[str, Any] | None, rate: dict[str, float]) -> dict[str, Any]:
    """One service's line of the table, as data (the ``--json`` form)."""
    if status is None:
        return {"service": name, "state": "no reply", "detail": "alive but its status query got no answer"}
    return {
        "service": name,
        "state": status.get("state"),
        "detail": status.get("detail", ""),
        "pid": status.get("pid"),
        "uptime": status.get("uptime"),
        "rates": rate,
        "dropped": drops(status),
        "device": device_text(status),
        "servo": servo_text(status),
    }


def _rate_text(rate: dict[str, float]) -> str:
    shown = {k: v for k, v in rate.items() if k in ("received", "published") or v > 0}
    return ", ".join(f"{k} {v:.0f}/s" for k, v in shown.items()) if rate else "-"


def _drop_text(dropped: dict[str, int]) -> str:
    if not dropped:
        return "0"
    top = sorted(dropped.items(), key=lambda kv: -kv[1])[:3]
    return f"{sum(dropped.values())} (" + ", ".join(f"{k} {v}" for k, v in top) + ")"


def collect(client: Client, window: float, timeout: float) -> list[dict[str, Any]]:
    """Rows for every service that answers or is alive, in name order."""
    first = {s.get("service", "?"): s for s in client.statuses(timeout)}
    if window > 0 and first:
        time.sleep(window)
    second = {s.get("service", "?"): s for s in client.statuses(timeout)} if window > 0 else first
    try:
        alive = set(client.alive(timeout))
    except zenoh.ZError:
        alive = set()
    rows = []
    for name in sorted(set(first) | set(second) | alive):
        status = second.get(name) or first.get(name)
        rate = rates(first[name], second[name]) if name in first and name in second and window > 0 else {}
        rows.append(row(name, status, rate))
    return rows


def plain(r: dict[str, Any]) -> str:
    fields = [f"service={r['service']}", f"state={r['state']}"]
    if r.get("detail"):
        fields.append(f"detail={json.dumps(r['detail'])}")
    if "rates" in r:
        fields += [f"rate.{k}={v:.1f}" for k, v in r["rates"].items()]
        fields.append(f"dropped={sum(r['dropped'].values())}")
        fields += [f"dropped.{k}={v}" for k, v in r["dropped"].items()]
        if r["device"]:
            fields.append(f"device={json.dumps(r['device'])}")
        if r["servo"]:
            fields.append(f"servo={json.dumps(r['servo'])}")
    return " ".join(fields)


def table(rig: str, rows: list[dict[str, Any]]) -> Table:
    t = Table(title=f"graspq rig {rig!r}")
    for name in ("service", "state", "rates", "drops", "device", "servo"):
        t.add_column(name)
    styles = {"running": "green", "waiting": "yellow", "starting": "yellow"}
    for r in rows:
        state = str(r["state"]) + (f": {r['detail']}" if r.get("detail") else "")
        t.add_row(
            r["service"],
            f"[{styles.get(str(r['state']), 'red')}]{state}[/]",
            _rate_text(r.get("rates") or {}),
            _drop_text(r.get("dropped") or {}),
            r.get("device", ""),
            r.get("servo", ""),
        )
    return t


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="graspq status", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--rig", help="rig name (GRASPQ_RIG; default default)")
    p.add_argument("--json", action="store_true", help="print the rows as a JSON list")
    p.add_argument("--window", type=float, default=1.0, metavar="S", help="s between the two queries (1; 0: no rates)")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="s to wait for replies (2)")
    add_zenoh_args(p)
    args = p.parse_args(argv)
    try:
        options = zenoh_options(args)
        rig = rig_name(args.rig)
    except ValueError as exc:
        p.exit(2, f"graspq status: error: {exc}\n")
    if args.window < 0 or args.timeout <= 0:
        p.exit(2, "graspq status: error: --window must be >= 0 and --timeout > 0\n")
    try:
        with Client(rig, options=options) as client:
            key = client.keys.status("*")
            rows = collect(client, args.window, args.timeout)
            hint = "" if rows else client.hint()
    except (ConnectionError, QueryError) as exc:
        print(f"graspq status: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(rows, indent=2, default=str))
    elif sys.stdout.isatty():
        Console().print(table(rig, rows))
    else:
        for r in rows:
            print(plain(r))
    if not any("rates" in r for r in rows):
        print(f"graspq status: no service answered on {key} within {args.timeout:g} s{hint}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
