"""Is a grasp's measurement to be trusted? Watches every service while a hold window is open,
then judges the window: a fault, a dead or restarted service, a stale stream, too few metrics or a
world that fell behind make the grasp invalid, with the reason and the log to read.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import zenoh

from common.client import decode_reply
from common.errors import LinkError
from common.keys import Keys

if TYPE_CHECKING:
    from services.world.operator import GraspRecord

log = logging.getLogger("graspq.health")
#: how often every service's status is asked for, s, and how long a reply may take
POLL_PERIOD = 0.25
POLL_TIMEOUT = 1.0
#: a service that answers no status query for this long is silent (stopped, hung, swamped), s
SILENCE = 2.0
#: the longest gap between metrics (or ground truth) inside a hold window before the stream is
#: stale, s; a set skipped now and then (one stream a few ms late) is not a stale stream
STALE_GAP = 0.5
#: a window with fewer than this fraction of the expected metrics is not a measurement
MIN_METRICS = 0.5
#: the fraction of truth samples in which every finger of the grasp must touch the object
MIN_HELD = 0.5
#: the quality service's status names a stale stream; the service behind it has the log to read
STREAM_SOURCE = {"joints": "hand", "forces": "tactile", "pose": "tracker"}
#: hand counters that grow on every fault (each fault zeroes the torques and reopens the bus)
HAND_FAULT_COUNTERS = ("can_reopen", "can_watchdog", "can_bus_error", "can_error_frame")
#: a death seen this soon after a window closed is that window's too (a process takes a while to end)
DEATH_GRACE = 2.0
#: problems sort by this rank, worst first: the first one is the console's sentence
RANK = {"died": 0, "restarted": 1, "fault": 2, "silent": 3, "stale": 4, "sensor": 4, "behind": 5, "few": 6, "held": 7,
        "cut": 8}  # fmt: skip
#: finger states in the metrics that say the pipeline could not use that finger's sensor
UNUSABLE = ("outside_valid_region", "no_data")
#: a grasp finger unusable in more than this fraction of the window's sets makes the grasp invalid
MAX_UNUSABLE = 0.5


class ServiceDied(LinkError):
    """A process of the rig exited."""


@dataclass(frozen=True)
class Problem:
    """Why a grasp is invalid: ``kind`` (a key of RANK), the service whose log tells more, the text."""

    kind: str
    service: str | None
    text: str


def add(problems: list[Problem], problem: Problem) -> None:
    """Keep one problem of each kind per service (a fault polled four times is one fault)."""
    if not any(p.kind == problem.kind and p.service == problem.service for p in problems):
        problems.append(problem)


class Monitor:
    """Polls every service's ``<service>/status`` and the rig's child processes; while a record is
    open, every fault, restart, death or silence it sees is added to that record's problems.

    ``exited()`` returns ``(service, exit code)`` for each child process that has ended.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        services: tuple[str, ...],
        exited: Callable[[], list[tuple[str, int]]] = list,
    ) -> None:
        self.session = session
        self.keys = keys
        self.services = services
        self.exited = exited
        self.status: dict[str, dict[str, Any]] = {}
        self.died: dict[str, str] = {}  # service -> what happened, for the whole run
        self._seen: dict[str, float] = {}
        self._lock = threading.Lock()
        self._poll_lock = threading.RLock()  # one round, or one reply, judged at a time
        self._record: GraspRecord | None = None
        self._last: GraspRecord | None = None  # the newest record, for DEATH_GRACE
        self._hand_fault_count = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="graspq-monitor", daemon=True)
        self._thread.start()

    def open(self, record: GraspRecord | None) -> None:
        """Watch for ``record`` (None: stop watching). Problems already known count at once; on
        closing, one more round of status queries sees what began late in the window (a fault
        counter that grew, a state the last round missed)."""
        if record is None and self._record is not None:
            try:
                self.poll()
            except Exception as exc:  # as in _run: the window closes whatever a reply holds
                log.warning("status poll failed: %s", exc)
        with self._lock:
            self._record = record
            if record is not None:
                self._last = record
            self._hand_fault_count = self._hand_faults()
            if record is not None:
                for name, text in self.died.items():
                    add(record.problems, Problem("died", name, text))

    def _problem(self, problem: Problem) -> None:
        with self._lock:
            if self._record is not None:
                add(self._record.problems, problem)

    def _recent(self) -> GraspRecord | None:
        """The record whose window closed less than DEATH_GRACE ago, if any."""
        last = self._last
        if last is not None and last.closed is not None and time.monotonic() - last.closed < DEATH_GRACE:
            return last
        return None

    def _hand_faults(self) -> int:
        counters = self.status.get("hand", {}).get("counters") or {}
        return sum(int(counters.get(name, 0) or 0) for name in HAND_FAULT_COUNTERS)

    def _run(self) -> None:
        while not self._stop.wait(POLL_PERIOD):
            try:
                self.poll(wait=False)
            except Exception as exc:  # the monitor must outlive any odd reply
                log.warning("status poll failed: %s", exc)

    def check_exits(self) -> None:
        """Raise ServiceDied when a child process has exited (the open record gets the problem)."""
        for name, code in self.exited():
            with self._lock:
                text = self.died.setdefault(name, f"the {name} process exited (code {code})")
                record = self._record or self._recent()
                if record is not None:
                    add(record.problems, Problem("died", name, text))
            raise ServiceDied(text)

    def poll(self, wait: bool = True) -> None:
        """One round: child processes, then every service's status; with ``wait``, every reply
        (or its timeout) is judged before this returns."""
        with self._poll_lock:
            self._poll(wait)

    def _poll(self, wait: bool) -> None:
        with contextlib.suppress(ServiceDied):
            self.check_exits()
        now = time.monotonic()
        # each service by its exact key, all at once: a wildcard query may be refused by the
        # router's access control; each reply is judged as it comes, so a service that does not
        # answer (a stopped tracker) never holds back the others' states for its timeout
        try:
            if wait:
                pending = [self.session.get(self.keys.status(name), timeout=POLL_TIMEOUT) for name in self.services]
                for handler in pending:
                    for reply in handler:
                        self._on_reply(reply)
            else:
                for name in self.services:
                    self.session.get(self.keys.status(name), handler=self._on_reply, timeout=POLL_TIMEOUT)
        except zenoh.ZError as exc:
            log.debug("status query: %s", exc)
        for name in self.services:
            last = self._seen.get(name)
            if last is not None and now - last > SILENCE and name not in self.died:
                self._problem(Problem("silent", name, f"{name} answered no status query for {now - last:.1f} s"))

    def _on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is None:
            return
        try:
            status = decode_reply(reply.ok.payload, reply.ok.encoding)
            if isinstance(status, dict) and isinstance(status.get("service"), str):
                with self._poll_lock:
                    self._check(status, time.monotonic())
        except Exception as exc:  # the monitor must outlive any odd reply
            log.warning("status reply not judged: %s", exc)

    def _check(self, status: dict[str, Any], now: float) -> None:
        name = status["service"]
        before = self.status.get(name)
        if before is not None and before.get("pid") == status.get("pid") and _stamp(status) < _stamp(before):
            return  # an older reply than the one kept (a slow round)
        self.status[name] = status
        self._seen[name] = now
        if before is not None and (
            before.get("pid") != status.get("pid") or float(status.get("uptime", 0)) < float(before.get("uptime", 0))
        ):
            text = f"the {name} service restarted (pid {before.get('pid')} then {status.get('pid')})"
            log.warning("%s (uptime %s then %s)", text, before.get("uptime"), status.get("uptime"))
            with self._lock:
                self.died.setdefault(name, text)
                record = self._record or self._recent()
                if record is not None:
                    add(record.problems, Problem("restarted", name, text))
        state, detail = status.get("state"), status.get("detail") or ""
        log.debug("%s %s %r (window %s)", name, state, detail, "open" if self._record is not None else "closed")
        if state in ("degraded", "error") or (state != "running" and name == "hand"):
            self._problem(Problem("fault", name, f"{name} {state}" + (f": {detail}" if detail else "")))
        elif state == "stale" and name != "quality":  # the quality service's stale sets: see judge()
            self._problem(Problem("stale", name, f"{name} stale" + (f": {detail}" if detail else "")))
        if state == "stale" and name == "quality" and detail:
            with self._lock:
                if self._record is not None:
                    self._record.stale_details.append(detail)
        if name == "hand":
            control = status.get("control") or {}
            if control.get("servo") is False:
                why = control.get("servo_reason") or "off"
                self._problem(Problem("fault", "hand", f"the hand's servo was off ({why})"))
            with self._lock:
                faults = self._hand_faults()
                if faults > self._hand_fault_count and self._record is not None:
                    add(self._record.problems, Problem("fault", "hand", "hand fault: torque zeroed, servo off"))
                self._hand_fault_count = faults

    def close(self) -> None:
        self._stop.set()
        self._thread.join(POLL_TIMEOUT + 2 * POLL_PERIOD + 1.0)


def _stamp(status: dict[str, Any]) -> float:
    stamp = status.get("stamp")
    return float(stamp) if isinstance(stamp, (int, float)) else 0.0


def judge(record: GraspRecord, expected_rate: float) -> list[Problem]:
    """Every reason the record's hold window is not a measurement, worst first (empty: valid).

    ``expected_rate``: metrics per second the quality service publishes when all is well.
    """
    problems = list(record.problems)
    if not record.complete:
        add(problems, Problem("cut", None, "the hold window was cut short"))
    # the metrics counted by their stamps in the marked window, as graspq report counts them
    opened, closed = record.opened_at, record.closed_at
    duration = closed - opened if opened is not None and closed is not None else 0.0
    expected = expected_rate * duration
    if len(record.metrics) < MIN_METRICS * expected:
        add(problems, Problem("few", "quality", f"{len(record.metrics)} metrics of the {expected:.0f} expected"))
    gap = largest_gap([float(m["stamp"]) for m in record.metrics], opened, closed)
    if gap > STALE_GAP:
        # every stream the quality service named while the window was open, most often first
        named = {s: sum(s in d for d in record.stale_details) for s in STREAM_SOURCE}
        streams = sorted((s for s in named if named[s]), key=lambda s: -named[s])
        for stream in streams:
            detail = next(d for d in reversed(record.stale_details) if stream in d)
            add(problems, Problem("stale", STREAM_SOURCE[stream], f"no metrics for {gap:.1f} s (quality: {detail})"))
        if not streams:
            add(problems, Problem("stale", "quality", f"no metrics for {gap:.1f} s"))
    for finger in record.grasp.fingers:
        states = [(m.get("fingers") or {}).get(finger) for m in record.metrics]
        bad = [state for state in states if state in UNUSABLE]
        if states and len(bad) > MAX_UNUSABLE * len(states):
            worst = max(set(bad), key=bad.count)
            text = f"the {finger} sensor was {worst.replace('_', ' ')} in {len(bad)} of {len(states)} sets"
            add(problems, Problem("sensor", "tactile", text))
    truth_gap = largest_gap(record.truth_times, record.opened, record.closed)
    if truth_gap > STALE_GAP:
        add(problems, Problem("behind", "world", f"no ground truth for {truth_gap:.1f} s (the world stalled)"))
    paces = [float(t["pace"]) for t in record.truth if t.get("behind") and isinstance(t.get("pace"), (int, float))]
    if paces:
        text = f"the simulated world fell behind (its clock ran at {min(paces):.2f} of the wall's)"
        add(problems, Problem("behind", "world", text))
    if record.truth:
        fingers = record.grasp.fingers
        held = sum(all((t.get("in_contact") or {}).get(f) for f in fingers) for t in record.truth)
        if held < MIN_HELD * len(record.truth):
            add(problems, Problem("held", "world", "the simulated hand did not hold the object (its ground truth)"))
    return sorted(problems, key=lambda p: RANK.get(p.kind, 99))


def largest_gap(times: list[float], opened: float | None, closed: float | None) -> float:
    """The longest span (s) without an arrival in [opened, closed], ends included."""
    if opened is None or closed is None:
        return 0.0
    points = [opened, *sorted(t for t in times if opened <= t <= closed), closed]
    return max(b - a for a, b in itertools.pairwise(points))
