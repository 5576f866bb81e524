"""The device side of an slcan (LAWICEL) serial-line CAN adapter, on a pty master fd.

:class:`SlcanDevice` is a python-can bus: what the host writes as ASCII commands (``t1008...``)
comes out of :meth:`recv` as frames, and frames given to :meth:`send` are written to the host as
ASCII lines, so ``can.Bus(interface="slcan", channel=<pty path>, bitrate=1000000)`` on the other
end talks to whatever runs on this bus (the Allegro simulator).
"""

from __future__ import annotations

import collections
import logging
import os
import select
import threading
import time
from typing import Any

import can

log = logging.getLogger(__name__)

_OK = b"\r"
_ERR = b"\a"
_BITRATES = {
    "S0": 10_000,
    "S1": 20_000,
    "S2": 50_000,
    "S3": 100_000,
    "S4": 125_000,
    "S5": 250_000,
    "S6": 500_000,
    "S7": 750_000,
    "S8": 1_000_000,
    "S9": 83_300,
}
_MAX_PENDING = 1 << 16  # bytes buffered towards a slow host before frames are dropped


def encode_frame(msg: can.Message) -> bytes | None:
    """ASCII slcan line for a frame (None for error frames, which slcan cannot carry)."""
    if msg.is_error_frame:
        return None
    if msg.is_remote_frame:
        head = f"R{msg.arbitration_id:08X}" if msg.is_extended_id else f"r{msg.arbitration_id:03X}"
        return f"{head}{msg.dlc:d}".encode() + _OK
    head = f"T{msg.arbitration_id:08X}" if msg.is_extended_id else f"t{msg.arbitration_id:03X}"
    return f"{head}{len(msg.data):d}{bytes(msg.data).hex().upper()}".encode() + _OK


def parse_frame(line: str) -> can.Message | None:
    """Frame from an ASCII ``t``/``T``/``r``/``R`` line (without CR); None if malformed."""
    try:
        kind = line[0]
        ext = kind in "TR"
        n_id = 8 if ext else 3
        arb = int(line[1 : 1 + n_id], 16)
        dlc = int(line[1 + n_id])
        if dlc > 8 or arb > (0x1FFFFFFF if ext else 0x7FF):
            return None
        if kind in "rR":
            if len(line) != 2 + n_id:
                return None
            return can.Message(arbitration_id=arb, is_extended_id=ext, is_remote_frame=True, dlc=dlc)
        hexdata = line[2 + n_id :]
        if len(hexdata) != 2 * dlc:
            return None
        return can.Message(arbitration_id=arb, is_extended_id=ext, data=bytes.fromhex(hexdata))
    except (IndexError, ValueError):
        return None


class SlcanDevice(can.BusABC):
    """An slcan adapter as seen from the CAN side; the host speaks slcan on the pty slave.

    Frames are exchanged only while the host has the channel open (``O``/``L``) at
    1 Mbit/s (``S8``); at another bit rate nothing gets through, as on a real bus.
    ``counts`` holds what was dropped and why.
    """

    def __init__(self, fd: int, *, bitrate: int = 1_000_000, **kwargs: Any) -> None:
        self._fd = fd
        os.set_blocking(fd, False)
        self._bus_bitrate = bitrate
        self._rx = bytearray()
        self._pending = bytearray()
        self._lines: collections.deque[str] = collections.deque()
        self._wlock = threading.Lock()
        self.is_open = False
        self.listen_only = False
        self.host_bitrate: int | None = None
        self.counts: collections.Counter[str] = collections.Counter()
        super().__init__(channel=f"slcan-device:{fd}", **kwargs)

    # ------------------------------------------------------------ host -> bus

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            while self._lines:
                msg = self._handle(self._lines.popleft())
                if msg is not None:
                    return msg, False
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not self._fill(left):
                return None, False

    def _fill(self, timeout: float | None) -> bool:
        """Read what the host wrote; False when nothing came within ``timeout``."""
        try:
            ready, _, _ = select.select([self._fd], [], [], timeout)
            if not ready:
                return False
            chunk = os.read(self._fd, 4096)
        except BlockingIOError:
            return True
        except OSError:
            # EIO: no host has the slave open right now; behave like an idle line
            if timeout:
                time.sleep(min(timeout, 0.01))
            return False
        self._rx.extend(chunk)
        *lines, rest = self._rx.split(b"\r")
        self._rx = bytearray(rest)
        for raw in lines:
            self._lines.append(raw.decode("ascii", "replace").strip("\n"))
        return True

    def _reply(self, data: bytes) -> None:
        with self._wlock:
            self._write_locked(data)

    def _handle(self, line: str) -> can.Message | None:
        if not line:
            self._reply(_OK)
            return None
        cmd = line[0]
        if cmd in "tTrR":
            if not self.is_open or self.listen_only:
                self.counts["closed"] += 1
                self._reply(_ERR)
                return None
            msg = parse_frame(line)
            if msg is None:
                self.counts["bad_line"] += 1
                self._reply(_ERR)
                return None
            self._reply(b"Z\r" if cmd in "TR" else b"z\r")
            if self.host_bitrate != self._bus_bitrate:
                self.counts["bitrate_mismatch"] += 1
                return None
            msg.timestamp = time.time()
            return msg
        if cmd in "OL":
            self.is_open, self.listen_only = True, cmd == "L"
            self._reply(_OK)
        elif cmd == "C":
            self.is_open = False
            self._reply(_OK)
        elif cmd == "S" and line in _BITRATES and not self.is_open:
            self.host_bitrate = _BITRATES[line]
            self._reply(_OK)
        elif cmd == "s" and not self.is_open:
            self.host_bitrate = None  # custom bit timing: not what the hand runs at
            self._reply(_OK)
        elif cmd == "V":
            self._reply(b"V1013\r")
        elif cmd == "N":
            self._reply(b"NSIM0\r")
        elif cmd == "F":
            self._reply(b"F00\r")
        elif cmd in "ZXWMm":
            self._reply(_OK)
        else:
            self.counts["bad_command"] += 1
            self._reply(_ERR)
        return None

    # ------------------------------------------------------------ bus -> host

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        line = encode_frame(msg)
        if line is None:
            self.counts["error_frame_not_carried"] += 1
            return
        if not self.is_open:
            self.counts["closed"] += 1
            return
        if self._bus_bitrate != self.host_bitrate:
            self.counts["bitrate_mismatch"] += 1
            return
        with self._wlock:
            if len(self._pending) > _MAX_PENDING:
                self.counts["overflow"] += 1
                return
            self._write_locked(line)

    def _write_locked(self, data: bytes) -> None:
        self._pending.extend(data)
        try:
            n = os.write(self._fd, self._pending)
        except BlockingIOError:
            return
        except OSError:
            self._pending.clear()  # nobody listening: the bytes are lost, as on a wire
            self.counts["no_host"] += 1
            return
        del self._pending[:n]

    def shutdown(self) -> None:
        """Stop using the fd (the pty owner closes it); idempotent."""
        self.is_open = False
        super().shutdown()
