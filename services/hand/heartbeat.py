"""The hand service's heartbeat to its guardian: a byte on an inherited pipe from the control loop.

A service that hangs without dying (a deadlock, a stopped process, a loop that no longer runs)
would keep the hand squeezing as surely as a dead one, so the guardian also watches this pipe:
each beat says whether the hand may be applying torque (``HOLDING``: servo on, or asked for) or
not (``IDLE``); no beat for ``hang_timeout`` seconds after a ``HOLDING`` one, and it kills the
service and zeroes the hand. A service that is silent while idle (a bus reopen after a fault can
take seconds on a busy host) leaves the hand without torque and is left alone. The pipe also
ends (EOF) the moment the service dies, which wakes the guardian at once.
"""

from __future__ import annotations

import contextlib
import os
import time

#: seconds between two beats (the control loop runs every period, a few ms)
BEAT_S = 0.1
#: default seconds without a beat before the guardian kills the service: above the loop's stalls
#: on a heavily loaded host (seconds were seen beside CPU hogs without raised priority; tens of ms
#: is usual), short against the time a hung grip could do harm
HANG_TIMEOUT_S = 5.0
HOLDING, IDLE = b"1", b"0"


class Heartbeat:
    """Writes a beat to ``fd`` at most every ``BEAT_S`` (nothing without an fd). Never blocks:
    a guardian that does not read (it is stopped) must not stop the control loop."""

    def __init__(self, fd: int | None) -> None:
        self.fd = fd
        self._next = 0.0
        self._holding = False
        if fd is not None:
            os.set_blocking(fd, False)

    def beat(self, holding: bool) -> None:
        """``holding``: the hand may apply torque before the next beat (servo on or asked for)."""
        if self.fd is None:
            return
        now = time.monotonic()
        if now < self._next and holding == self._holding:
            return
        self._next, self._holding = now + BEAT_S, holding
        with contextlib.suppress(BlockingIOError, BrokenPipeError):
            os.write(self.fd, HOLDING if holding else IDLE)
