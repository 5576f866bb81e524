"""The pieces every driver, simulator and service shares: retry backoff, deadlines, a closeable
base and counted drops with rate-limited logging. One copy each, as pyserial's ``Timeout``.

All times are ``time.monotonic()`` seconds, so a wall-clock step never shortens or stretches them.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from types import FrameType, TracebackType
from typing import Any, Self

log = logging.getLogger(__name__)

#: the signals that stop a process
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def serve_until_signalled(paths: Sequence[str], poll: float = 0.5) -> None:
    """A simulator run from the command line: print where it serves (one path or URL a line, so
    a parent process reads them), then wait for SIGTERM or SIGINT."""
    stop = threading.Event()
    with Signals(STOP_SIGNALS, lambda signum: stop.set()):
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


class Signals(Closeable):
    """``on_signal(signum)`` called for each of ``signals``, from a thread of its own.

    The handler itself only writes the signal's number to a pipe. A Python handler runs in the main
    thread between two bytecodes, maybe while that thread holds a lock: the lock of an event it is
    waiting on, of a counter or of a log handler. A handler taking that lock waits for it forever,
    and the process ignores SIGTERM (docs/architecture.md, Signals). The thread takes locks like any other.

    Made in the main thread (Python's rule for handlers); ``close()`` puts back the handlers it
    found. Signals that come faster than the thread reads them may be counted once."""

    def __init__(
        self, signals: Sequence[int], on_signal: Callable[[int], object], name: str = "graspq-signals"
    ) -> None:
        self._on_signal = on_signal
        self._read, self._write = os.pipe()
        os.set_blocking(self._write, False)  # a full pipe drops the byte: the handler never blocks
        self._old: dict[int, Any] = {}
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()
        try:
            for sig in signals:
                self._old[sig] = signal.signal(sig, self._handler)
        except BaseException:
            self.close()
            raise

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        # full (a storm: one byte is enough) or closed (a late signal after close)
        with contextlib.suppress(OSError):
            os.write(self._write, bytes((signum,)))

    def _run(self) -> None:
        while True:
            try:
                data = os.read(self._read, 64)
            except OSError:
                data = b""
            if not data:  # close(): the write end is gone
                os.close(self._read)
                return
            for signum in data:
                try:
                    self._on_signal(signum)
                except Exception:  # one bad callback must not end the signal handling
                    log.exception("handling %s", signal.Signals(signum).name)

    def close(self) -> None:
        """Put back the old handlers and end the thread (after it handled what it was sent)."""
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()
        if self._write >= 0:
            # after the handlers are back: a late handler writes to no reused descriptor
            os.close(self._write)
            self._write = -1
        if self._thread is not threading.current_thread():
            self._thread.join(1.0)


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
