"""Whether the metrics keep the pace their forces allow, over the last few seconds.

Over a lossy TCP link a lost segment holds every later sample until it is retransmitted: the
force samples come late and in bursts, most of them coalesce, and the metrics fall to a fraction
of their rate while each one still looks fine. :class:`Pace` counts what came in and what went
out, so that status can say so (docs/network.md).
"""

from __future__ import annotations

from collections import deque

#: seconds of history the verdict is taken over
WINDOW = 3.0
#: below this share of the rate the forces allow, the metrics are too few to be trusted as a
#: stream (the same share under which ``graspq up`` marks a grasp invalid)
MIN_SHARE = 0.5
#: a metric later than this after its force sample (p99 over the window) is named in the detail
#: (of a ``running`` status too: the rate kept, the age not)
LATE_S = 0.15
#: s between two recomputations of the lateness note (a sort of the window's ages)
NOTE_PERIOD = 0.5


class Pace:
    """Arrival times of the force samples and publication times (with ages) of the metrics."""

    def __init__(self, max_rate: float, window: float = WINDOW) -> None:
        self.max_rate = max_rate
        self.window = window
        self._forces: deque[float] = deque()
        self._metrics: deque[tuple[float, float]] = deque()  # (time, age of its force sample)
        self._start: float | None = None
        self._noted = -1e9  # when the lateness note was made
        self._note: str | None = None
        self._late: tuple[float, float | None] = (-1e9, None)  # (when, late()) for short()

    def forces(self, now: float) -> None:
        if self._start is None:
            self._start = now
        self._forces.append(now)
        self._trim(now)

    def metric(self, now: float, age: float) -> None:
        self._metrics.append((now, age))
        self._trim(now)

    def _trim(self, now: float) -> None:
        edge = now - self.window
        while self._forces and self._forces[0] < edge:
            self._forces.popleft()
        while self._metrics and self._metrics[0][0] < edge:
            self._metrics.popleft()

    def late(self) -> float | None:
        """The p99 age (s) of the window's metrics, when it is over ``LATE_S``."""
        ages = sorted(age for _, age in self._metrics)
        if not ages:
            return None
        p99 = ages[min(len(ages) - 1, int(0.99 * len(ages)))]
        return p99 if p99 > LATE_S else None

    def lateness(self, now: float) -> str | None:
        """A note for a ``running`` status while the metrics keep their rate but come late (p99
        over ``LATE_S`` after their force samples); recomputed at most every ``NOTE_PERIOD``."""
        if now - self._noted >= NOTE_PERIOD:
            self._noted = now
            late = self.late()
            self._note = (
                None
                if late is None
                else f"metrics {1000 * late:.0f} ms after their force samples (p99 over the last {self.window:g} s)"
            )
        return self._note

    def short(self, now: float) -> str | None:
        """Why the metrics fall short of the rate the forces allow, or None while they keep it
        (or before a whole window has been seen)."""
        self._trim(now)
        if self._start is None or now - self._start < self.window:
            return None
        allowed = min(self.max_rate, len(self._forces) / self.window)
        rate = len(self._metrics) / self.window
        if allowed <= 0 or rate >= MIN_SHARE * allowed:
            return None
        why = f"metrics at {rate:.0f} Hz, {100 * rate / allowed:.0f} % of the {allowed:.0f} Hz the forces allow"
        if now - self._late[0] >= NOTE_PERIOD:  # a sort of the window: not at every set of a slow service
            self._late = (now, self.late())
        late = self._late[1]
        if late is not None:
            why += (
                f", {1000 * late:.0f} ms after their force samples (p99): the samples come late and in"
                " bursts (a lossy link under TCP? --streams udp, docs/network.md)"
            )
        return why + f", over the last {self.window:g} s"
