"""The pieces every driver, simulator and service shares: retry backoff, deadlines, a closeable
base and counted drops with rate-limited logging. One copy each, as pyserial's ``Timeout``.

All times are ``time.monotonic()`` seconds, so a wall-clock step never shortens or stretches them.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Sequence
from types import TracebackType
from typing import Self


def serve_until_signalled(paths: Sequence[str], poll: float = 0.5) -> None:
    """A simulator run from the command line: print where it serves (one path or URL a line, so
    a parent process reads them), then wait for SIGTERM or SIGINT."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: stop.set())
    for path in paths:
        sys.stdout.write(path + "\n")
    sys.stdout.flush()
    while not stop.wait(poll):
        pass


class Backoff:
    """Exponential retry delays: ``initial``, doubled on each failure up to ``maximum``; ``reset()``
    after a success. ``schedule()`` books the next attempt and ``due()`` says when it has come."""

    def __init__(self, initial: float, maximum: float) -> None:
        if not 0 < initial <= maximum:
            raise ValueError(f"backoff: expected 0 < initial <= maximum, got {initial}, {maximum}")
        self.initial, self.maximum = initial, maximum
        self._delay = initial
        self._at = 0.0

    @property
    def delay(self) -> float:
        """The delay the next failure will wait."""
        return self._delay

    def failed(self) -> float:
        """The delay to wait now; the one after it doubles."""
        delay = self._delay
        self._delay = min(self._delay * 2.0, self.maximum)
        return delay

    def schedule(self) -> float:
        """Book the next attempt one delay from now (the delay doubles); returns that moment."""
        self._at = time.monotonic() + self.failed()
        return self._at

    def due(self) -> bool:
        return time.monotonic() >= self._at

    @property
    def next_attempt(self) -> float:
        return self._at

    def reset(self) -> None:
        self._delay, self._at = self.initial, 0.0


class Deadline:
    """A moment ``seconds`` from now: ``left()`` (never negative), ``expired()``."""

    def __init__(self, seconds: float) -> None:
        self.at = time.monotonic() + seconds

    def left(self) -> float:
        return max(0.0, self.at - time.monotonic())

    def expired(self) -> bool:
        return time.monotonic() >= self.at


class Closeable:
    """``with thing:`` closes it, on an exception too. Subclasses write ``close()`` (idempotent)."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class Drops:
    """Thread-safe counts by reason, with logging at most once per ``every`` seconds per reason and
    the running count in each line (one line per burst, never one per message)."""

    def __init__(self, logger: logging.Logger, every: float = 1.0) -> None:
        self._log, self._every = logger, every
        self._lock = threading.Lock()
        self.counts: Counter[str] = Counter()
        self._logged: dict[str, float] = {}

    def count(self, reason: str, n: int = 1) -> int:
        """Count ``n`` under ``reason`` without logging; returns the new total."""
        with self._lock:
            self.counts[reason] += n
            return self.counts[reason]

    def drop(self, reason: str, detail: str = "", n: int = 1, logger: logging.Logger | None = None) -> None:
        """Count ``n`` dropped inputs under ``reason``; log ``detail`` unless this reason logged lately."""
        total = self.count(reason, n)
        if self._due(reason):
            (logger or self._log).warning("dropped (%s, %d so far): %s", reason, total, detail)

    def warn(self, reason: str, text: str) -> None:
        """Log ``text`` with the count of ``reason`` so far, unless this reason logged lately."""
        if self._due(reason):
            self._log.warning("%s (%s: %d so far)", text, reason, self[reason])

    def _due(self, reason: str) -> bool:
        now = time.monotonic()
        with self._lock:
            if now - self._logged.get(reason, -1e9) < self._every:
                return False
            self._logged[reason] = now
            return True

    def __getitem__(self, reason: str) -> int:
        with self._lock:
            return self.counts[reason]

    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)
