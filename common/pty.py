"""Pseudo-terminal pairs: the serial transport between a device simulator and its driver."""

from __future__ import annotations

import contextlib
import os
import pty
import termios
import tty

from common.lifecycle import Closeable


class Pty(Closeable):
    """A pty pair in raw mode; the simulator owns ``master`` (an fd), the driver opens ``path``.

    The slave end is kept open by this object too, so the driver can close and reopen
    ``path`` (unplug and replug) without the master seeing a hang-up.
    """

    def __init__(self) -> None:
        self.master, self._slave = pty.openpty()
        tty.setraw(self._slave, termios.TCSANOW)
        tty.setraw(self.master, termios.TCSANOW)
        self.path = os.ttyname(self._slave)
        self._closed = False

    def close(self) -> None:
        """Close both ends; idempotent."""
        if self._closed:
            return
        self._closed = True
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    @property
    def closed(self) -> bool:
        return self._closed
