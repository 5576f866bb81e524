"""``graspq watch``: a live view of the quality metrics and the contact table.

Metrics older than ``--stale`` seconds are marked stale (never shown as current), the streams the
quality service is missing are named, and until metrics arrive the view says which key it waits
on. Without a terminal (stdout piped or redirected) it prints one plain line per update.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from common import band
from common.client import Client, QueryError
from common.session import add_zenoh_args, zenoh_options
from common.settings import rig_name

STATUS_PERIOD = 1.0  # s between quality status queries
STATUS_TIMEOUT = 2.0  # s a status query may take (a busy service answers late, not never)
REPEAT = 5.0  # s after which an unchanged waiting/stale line is printed again (no terminal)


def _fmt(value: Any, digits: int = 6) -> str:
    return f"{value:.{digits}f}" if isinstance(value, int | float) and not isinstance(value, bool) else "-"


@dataclass
class Snapshot:
    """What the view shows at one moment."""

    key: str  # the metrics key watched
    metrics: dict[str, Any] | None = None
    metrics_ago: float | None = None  # s since the newest metrics arrived
    status: dict[str, Any] | None = None  # quality status, None when it did not answer
    stale_after: float = 1.0
    hint: str = ""  # which other rigs are up, when this one answers nothing

    @property
    def stale(self) -> bool:
        return self.metrics_ago is not None and self.metrics_ago > self.stale_after

    def missing(self) -> list[str]:
        """Streams the quality service has taken nothing from for ``stale_after`` s, with reasons."""
        out = []
        for name, info in ((self.status or {}).get("streams") or {}).items():
            if not isinstance(info, dict):
                continue
            ago = info.get("last_accepted_s_ago")
            if ago is None or ago > self.stale_after:
                why = info.get("refused") or ("never received" if ago is None else f"none for {ago:.1f} s")
                out.append(f"{name} ({why})")
        return out

    def held(self) -> list[str]:
        """Streams the newest metrics held past max_age (a late stream), with their age."""
        if self.metrics is None:
            return []
        ages = self.metrics.get("age") or {}
        return [f"{name} {_fmt(ages.get(name), 3)} s" for name in self.metrics.get("held") or []]

    def service_state(self) -> str:
        if self.status is None:
            return "quality status: no reply"
        state, detail = self.status.get("state", "?"), self.status.get("detail", "")
        return f"quality {state}" + (f": {detail}" if detail else "")

    def warnings(self) -> list[str]:
        """Why the numbers are not current, one phrase each (empty: they are)."""
        out = []
        if self.stale:
            out.append(f"STALE: no metrics for {self.metrics_ago:.1f} s (over {self.stale_after:g} s)")
        missing = self.missing()
        if missing:
            out.append("missing streams: " + ", ".join(missing))
        held = self.held()
        if held:
            out.append("held: " + ", ".join(held))
        if self.status is None or self.status.get("state") != "running":
            out.append(self.service_state())
        return out


def render(snap: Snapshot) -> Group:
    """The terminal view of a snapshot."""
    metrics = snap.metrics
    if metrics is None:
        return Group(Text(waiting_line(snap), style="yellow"))
    stale = snap.stale
    title = f"grasp quality  seq {metrics.get('seq')}  stamp {_fmt(metrics.get('stamp'), 3)}"
    summary = Table(title=title + ("  [STALE]" if stale else ""), title_style="bold red" if stale else None)
    summary.add_column("case")
    summary.add_column("Q_LRW (each |f| <= 1) [q05, mean+2sd]", justify="right")
    summary.add_column("Q'_LRW (sum |f| <= 1) [q05, mean+2sd]", justify="right")
    summary.add_column("guaranteed >=", justify="right")
    summary.add_column("force closure, P(FC) (95 %)")
    value_style = "dim strike" if stale else None
    for case in ("unit", "measured"):
        result = metrics.get(case) or {}
        closure = result.get("force_closure")
        cells = [
            f"{_fmt(result.get(value))} {band.interval_text(band.interval(metrics, case, value))}".strip()
            for value in ("q_lrw", "q_lrw_sum")
        ]
        summary.add_row(
            "A unit" if case == "unit" else "B measured",
            *(Text(c, style=value_style or "") for c in cells),
            Text(_fmt(band.lower_bound(metrics, case)), style=value_style or ""),
            Text(f"{closure} {band.closure_text(band.closure(metrics, case))}".strip(),
                 style=value_style or ("green" if closure else "red")),
        )  # fmt: skip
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
        f"set age {_fmt(age.get('set'), 4)} s  compute {_fmt((metrics.get('compute_time') or 0) * 1e3, 3)} ms  "
        f"received {_fmt(snap.metrics_ago, 1)} s ago",
        style="dim",
    )
    parts: list[Any] = [summary, contacts, footer]
    parts += [Text(w, style="bold red") for w in snap.warnings()]
    return Group(*parts)


def waiting_line(snap: Snapshot) -> str:
    return f"waiting for metrics on {snap.key} ({snap.service_state()}{snap.hint})"


def plain_line(snap: Snapshot) -> str:
    """One line of ``key=value`` fields for a log or a pipe."""
    m = snap.metrics
    if m is None:
        return waiting_line(snap)
    fields = [f"seq={m.get('seq')}", f"stamp={_fmt(m.get('stamp'), 3)}"]
    for case in ("unit", "measured"):
        result = m.get(case) or {}
        fields += [
            f"{case}.q_lrw={_fmt(result.get('q_lrw'))}",
            f"{case}.q_lrw_sum={_fmt(result.get('q_lrw_sum'))}",
            f"{case}.force_closure={str(result.get('force_closure')).lower()}",
        ]
        lo, interval, p = band.lower_bound(m, case), band.interval(m, case), band.closure(m, case)
        if lo is not None:
            fields.append(f"{case}.q_lrw_lo={_fmt(lo)}")
        if interval is not None and p is not None:
            fields.append(f"{case}.q_lrw_band={_fmt(interval[0])}..{_fmt(interval[1])}")
            fields.append(f"{case}.p_fc={p[0]:.3f}({p[1]:.3f}-{p[2]:.3f})")
    states = m.get("fingers") or {}
    fields.append(f"contacts={sum(1 for s in states.values() if s == 'contact')}/{len(states)}")
    fields.append(f"set_age={_fmt((m.get('age') or {}).get('set'), 4)}")
    warnings = snap.warnings()
    line = " ".join(fields)
    return f"{line}  [{'; '.join(warnings)}]" if warnings else line


class Watcher:
    """The newest metrics and quality status, filled from Zenoh callbacks and a status thread."""

    def __init__(self, client: Client, stale_after: float) -> None:
        self.client = client
        self.stale_after = stale_after
        self._lock = threading.Lock()
        self._metrics: dict[str, Any] | None = None
        self._received = 0.0
        self.count = 0
        self._status: dict[str, Any] | None = None
        self._hint = ""
        self.polled = threading.Event()  # set once the first status query has answered or timed out
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll_status, name="watch-status", daemon=True)

    def start(self) -> None:
        self.client.subscribe(self._on_metrics)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _on_metrics(self, metrics: dict[str, Any]) -> None:
        with self._lock:
            self._metrics, self._received = metrics, time.monotonic()
            self.count += 1

    def _poll_status(self) -> None:
        while not self._stop.is_set():
            try:
                status: dict[str, Any] | None = self.client.status("quality", timeout=STATUS_TIMEOUT)
            except (QueryError, ConnectionError, RuntimeError, zenoh.ZError):
                status = None  # shown as "no reply"; the next poll tries again
            hint = self.client.hint() if status is None else ""
            with self._lock:
                self._status, self._hint = status, hint
            self.polled.set()
            self._stop.wait(STATUS_PERIOD)

    def snapshot(self) -> Snapshot:
        with self._lock:
            ago = time.monotonic() - self._received if self._metrics is not None else None
            return Snapshot(self.client.keys.metrics, self._metrics, ago, self._status, self.stale_after, self._hint)


def run_plain(watcher: Watcher, period: float, deadline: float | None) -> None:
    """One line per new metrics set (at most one a period), and one when the view changes to
    waiting or stale, repeated every REPEAT s while it lasts."""
    printed_count, last_note, last_note_at = -1, "", -1e9
    watcher.polled.wait(STATUS_TIMEOUT + 1.0)  # so a first "waiting" line can say what quality reports
    while deadline is None or time.monotonic() < deadline:
        snap = watcher.snapshot()
        if snap.metrics is not None and not snap.stale:
            if watcher.count != printed_count:
                printed_count = watcher.count
                print(plain_line(snap), flush=True)
                last_note = ""
        else:
            note = plain_line(snap)
            kind = note.split(" (")[0] if snap.metrics is None else "stale " + ",".join(snap.missing())
            if kind != last_note or time.monotonic() - last_note_at >= REPEAT:
                print(note, flush=True)
                last_note, last_note_at = kind, time.monotonic()
        time.sleep(period)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="graspq watch", description=__doc__)
    p.add_argument("--rig", help="rig name (GRASPQ_RIG; default default)")
    p.add_argument("--refresh", type=float, default=10.0, help="screen refreshes (or lines) per second (10)")
    p.add_argument("--stale", type=float, default=1.0, metavar="S", help="metrics older than S s are stale (1)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: never)")
    p.add_argument("--plain", action="store_true", help="plain lines even on a terminal")
    add_zenoh_args(p)
    args = p.parse_args(argv)
    try:
        options = zenoh_options(args)
        rig = rig_name(args.rig)
    except ValueError as exc:
        p.exit(2, f"graspq watch: error: {exc}\n")
    if args.refresh <= 0:
        p.exit(2, "graspq watch: error: --refresh must be > 0\n")
    if args.stale <= 0:
        p.exit(2, "graspq watch: error: --stale must be > 0\n")
    deadline = time.monotonic() + args.duration if args.duration > 0 else None
    period = 1.0 / args.refresh
    try:
        with Client(rig, options=options) as client:
            watcher = Watcher(client, args.stale)
            watcher.start()
            try:
                if args.plain or not sys.stdout.isatty():
                    run_plain(watcher, period, deadline)
                else:
                    with Live(render(watcher.snapshot()), console=Console(), refresh_per_second=args.refresh) as live:
                        while deadline is None or time.monotonic() < deadline:
                            time.sleep(period)
                            live.update(render(watcher.snapshot()))
            finally:
                watcher.stop()
    except KeyboardInterrupt:
        return 0
    except ConnectionError as exc:
        print(f"graspq watch: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
