"""The shared device skeleton (common/lifecycle.py): backoff, deadlines, closing, counted drops,
signals handled in a thread."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.lifecycle import Backoff, Closeable, Deadline, Drops, Signals

ROOT = Path(__file__).resolve().parent.parent


def test_backoff_doubles_to_its_cap_and_resets() -> None:
    backoff = Backoff(0.1, 0.5)
    assert [backoff.failed() for _ in range(5)] == [0.1, 0.2, 0.4, 0.5, 0.5]
    backoff.reset()
    assert backoff.delay == 0.1
    with pytest.raises(ValueError, match="initial <= maximum"):
        Backoff(1.0, 0.5)
    with pytest.raises(ValueError):
        Backoff(0.0, 1.0)


def test_backoff_schedule_books_one_delay_ahead() -> None:
    backoff = Backoff(0.2, 1.0)
    assert backoff.due()  # nothing booked yet: try now
    before = time.monotonic()
    at = backoff.schedule()
    assert before + 0.2 <= at <= time.monotonic() + 0.2
    assert not backoff.due() and backoff.next_attempt == at
    assert backoff.delay == 0.4


def test_deadline_counts_down_and_never_goes_negative() -> None:
    deadline = Deadline(0.05)
    assert 0.0 < deadline.left() <= 0.05 and not deadline.expired()
    time.sleep(0.06)
    assert deadline.expired() and deadline.left() == 0.0


def test_closeable_closes_on_an_exception_too() -> None:
    class Thing(Closeable):
        closed = 0

        def close(self) -> None:
            self.closed += 1

    thing = Thing()
    with pytest.raises(RuntimeError), thing as entered:
        assert entered is thing
        raise RuntimeError("boom")
    assert thing.closed == 1


def test_drops_count_by_n_and_log_once_per_burst(caplog: pytest.LogCaptureFixture) -> None:
    drops = Drops(logging.getLogger("test.drops"), every=60.0)
    with caplog.at_level(logging.WARNING, logger="test.drops"):
        drops.drop("garbled", "first", n=3)
        drops.drop("garbled", "second")
        drops.drop("late", "other reason")
    assert drops["garbled"] == 4 and drops["late"] == 1 and drops.total() == 5
    assert drops.snapshot() == {"garbled": 4, "late": 1}
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["dropped (garbled, 3 so far): first", "dropped (late, 1 so far): other reason"]


def test_drops_are_exact_across_threads() -> None:
    drops = Drops(logging.getLogger("test.drops"), every=60.0)
    workers = [threading.Thread(target=lambda: [drops.drop("x") for _ in range(2000)]) for _ in range(4)]
    for w in workers:
        w.start()
    for w in workers:
        w.join(timeout=10)
    assert drops["x"] == 8000


def test_warn_logs_the_running_count_once_per_burst(caplog: pytest.LogCaptureFixture) -> None:
    drops = Drops(logging.getLogger("test.drops"), every=60.0)
    with caplog.at_level(logging.WARNING, logger="test.drops"):
        assert drops.count("fault") == 1 and drops.count("fault", 2) == 3
        drops.warn("fault", "bus down")
        drops.warn("fault", "bus still down")
    assert [r.getMessage() for r in caplog.records] == ["bus down (fault: 3 so far)"]


# The moment a stop signal deadlocked a process: the main thread holds the lock of the event the
# handler sets, as it does for a moment inside ``event.wait``. ``raise_signal`` runs the handler
# right there, inside the ``with``; a child process, because a deadlock would hang this one.
_HOLDING = """
import signal, sys, threading
from common.lifecycle import Signals
stop = threading.Event()
if sys.argv[1] == "thread":
    Signals((signal.SIGTERM,), lambda signum: stop.set())
else:
    signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
with stop._cond:
    signal.raise_signal(signal.SIGTERM)
print(stop.wait(5), flush=True)
"""


def _holding(how: str, timeout: float) -> tuple[int | None, str]:
    child = subprocess.Popen([sys.executable, "-c", _HOLDING, how], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        out, _ = child.communicate(timeout=timeout)
        return child.returncode, out.strip()
    except subprocess.TimeoutExpired:
        child.kill()
        child.communicate(timeout=5)
        return None, ""


def test_a_stop_signal_while_the_main_thread_holds_the_events_lock_stops_the_process() -> None:
    assert _holding("thread", timeout=20) == (0, "True")


def test_a_handler_setting_the_event_itself_deadlocks_at_that_moment() -> None:
    """The control for the test above: the moment it makes is the one that hangs a plain handler."""
    assert _holding("plain", timeout=2) == (None, "")


def test_signals_calls_back_in_its_thread_survives_a_bad_callback_and_puts_back_the_handlers(
    caplog: pytest.LogCaptureFixture,
) -> None:
    seen: list[tuple[int, str]] = []
    done = threading.Event()

    def on_signal(signum: int) -> None:
        seen.append((signum, threading.current_thread().name))
        if len(seen) == 1:
            raise RuntimeError("a bad callback")
        done.set()

    before = signal.getsignal(signal.SIGUSR2)
    with caplog.at_level(logging.ERROR, logger="common.lifecycle"), Signals((signal.SIGUSR2,), on_signal, name="t-sig"):
        os.kill(os.getpid(), signal.SIGUSR2)
        deadline = Deadline(5.0)
        while not seen and not deadline.expired():
            time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGUSR2)
        assert done.wait(5.0)
    assert seen == [(signal.SIGUSR2, "t-sig")] * 2
    assert "handling SIGUSR2" in caplog.text and "a bad callback" in caplog.text
    assert signal.getsignal(signal.SIGUSR2) is before


def test_a_service_that_cannot_open_puts_back_the_signal_handlers(tmp_path: Path) -> None:
    from common.service import Service, ServiceConfig
    from common.session import ZenohOptions

    before = signal.getsignal(signal.SIGTERM)
    bad = tmp_path / "zenoh.json5"
    bad.write_text("{ mode: ")
    service = Service("t", ServiceConfig(zenoh=ZenohOptions(config_file=str(bad))))
    with pytest.raises(Exception, match=r"zenoh\.json5"), service:
        pass
    assert signal.getsignal(signal.SIGTERM) is before
