"""The host's CAN bus: python-can's interfaces, with slcan reading what the port holds at once.

python-can's slcan (4.6.1, the newest release) reads its serial port one byte per call: a select,
a read and a timeout object for every byte. At the hand's 333 position sets a second (about 28 kB/s
of slcan text) that was most of the hand service's time, and a busy host then fell seconds behind
the hand (docs/hand.md). python-can's main branch reads every waiting byte in one call (pull
request 2028); :class:`SlcanBus` does the same until a release carries it.
"""

from __future__ import annotations

import time
from typing import Any

import can
from can.exceptions import error_check
from can.interfaces.slcan import slcanBus

_OK, _ERROR = slcanBus._OK[0], slcanBus._ERROR[0]


class SlcanBus(slcanBus):
    """python-can's slcan bus; ``_read`` takes every byte the port holds in one read, and a zero
    timeout returns at once when nothing is waiting (python-can's waits the port's 1 ms)."""

    def _read(self, timeout: float | None) -> str | None:
        end = None if timeout is None else time.monotonic() + timeout
        port = self.serialPortOrig
        expired = False
        with error_check("Could not read from serial device"):
            while True:
                line = self._line()
                if line is not None or expired:
                    return line
                waiting = port.in_waiting
                if not waiting and timeout == 0:
                    return None
                self._buffer.extend(port.read(waiting or 1))  # waits at most the port's timeout
                expired = end is not None and time.monotonic() >= end

    def _line(self) -> str | None:
        """The first whole reply or frame in the buffer (with its terminator), taken out of it.
        The error reply is looked for only before the first CR: a backlog's buffer holds hundreds
        of lines, and a search of all of it for each line took most of the split."""
        buf = self._buffer
        ok = buf.find(_OK)
        error = buf.find(_ERROR, 0, ok if ok >= 0 else len(buf))
        end = error if error >= 0 else ok
        if end < 0:
            return None
        line = buf[: end + 1].decode()
        del buf[: end + 1]
        return line


def open_bus(interface: str, channel: str, bitrate: int, **kwargs: Any) -> can.BusABC:
    """``can.Bus`` for ``interface``; slcan reads as :class:`SlcanBus` does."""
    if interface == "slcan":
        return SlcanBus(channel=channel, bitrate=bitrate, **kwargs)
    return can.Bus(interface=interface, channel=channel, bitrate=bitrate, **kwargs)
