"""The Monte Carlo band in a process of its own, so that it never holds the metrics' GIL.

The quality service's ``Decimated`` thread hands each block's job (the newest set's grasp and the
error model) to a child process and waits for the block. In the service's own process the
block's numpy and Python work held the GIL the 1 kHz worker needs, which slowed the metrics
(docs/performance.md). The child runs at ``BAND_NICE``, keeps its own draws (the band's window),
and ends when the service closes the socket between them or when the service is gone.

Started by the service (``BandProcess``); not a command for users.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from common.errors import GraspqError
from services.quality.core.uncertainty import BAND_NICE, Decimated, ErrorModel, Grasp
from services.quality.warm_up import warm_up

log = logging.getLogger("graspq.quality.band")

#: s between two starts of the child, so a child that cannot start is not restarted in a loop
RESTART_AFTER = 1.0
#: s a block may take before its child is taken to be stuck, ended and started again (a niced
#: block on a host kept busy by other work can take tens of seconds)
BLOCK_TIMEOUT = 600.0
#: s the child gets to end by itself when the service closes it, before it is killed
CLOSE_TIMEOUT = 2.0
_ROOT = Path(__file__).resolve().parents[2]
#: the child's first lines, before its imports (a few seconds on a busy host): die with the
#: service (PR_SET_PDEATHSIG, SIGKILL: it holds nothing to clean up), leave Ctrl-C to the service
_BOOT = (
    "import ctypes, signal, sys; "
    "ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0); "
    "signal.signal(signal.SIGINT, signal.SIG_IGN); "
    "from services.quality.band import main; sys.exit(main(sys.argv[1:]))"
)


class BandError(GraspqError, RuntimeError):
    """A block the child could not give: its error, or the child's end."""


class BandProcess:
    """``compute(grasp, model) -> block`` for ``Decimated``, in a child process started on first
    use and again after it ends (at most once every ``RESTART_AFTER`` s). ``stop``: the service's
    stop event, which ends a wait for a block."""

    def __init__(self, stop: threading.Event, seed: int = 0) -> None:
        self._stop = stop
        self._seed = seed
        self._child: subprocess.Popen[bytes] | None = None
        self._conn: Connection | None = None
        self._started = -float("inf")
        self._lock = threading.Lock()  # __call__ on the band's thread, close on the service's
        self._closed = False
        self.restarts = 0

    @property
    def pid(self) -> int | None:
        """The child's pid while it runs."""
        child = self._child
        return None if child is None or child.poll() is not None else child.pid

    def start(self) -> None:
        """Start the child now rather than at the first block (its imports take a few seconds)."""
        with contextlib.suppress(BandError, OSError):
            self._connection()

    def __call__(self, grasp: Grasp, model: ErrorModel) -> dict[str, Any]:
        conn = self._connection()
        try:
            conn.send((grasp, model))
            deadline = time.monotonic() + BLOCK_TIMEOUT
            while not conn.poll(0.05):
                if self._stop.is_set():
                    raise BandError("the service is stopping")
                if time.monotonic() > deadline:
                    self._end(f"no block in {BLOCK_TIMEOUT:.0f} s")
                    raise BandError(f"the Monte Carlo process gave no block in {BLOCK_TIMEOUT:.0f} s; restarted")
            kind, value = conn.recv()
        except (OSError, EOFError) as exc:
            code = self._end(f"{type(exc).__name__}")
            raise BandError(f"the Monte Carlo process ended (exit code {code})") from None
        if kind != "block":
            raise BandError(str(value))
        return value

    def close(self) -> None:
        """End the child for good: its socket closed, then killed if it has not ended within
        ``CLOSE_TIMEOUT``; later calls raise ``BandError``."""
        self._closed = True
        self._end("closed")

    def _connection(self) -> Connection:
        with self._lock:
            if self._closed:
                raise BandError("the Monte Carlo process is closed")
            if self._child is not None and self._conn is not None and self._child.poll() is None:
                return self._conn
            if time.monotonic() - self._started < RESTART_AFTER:
                raise BandError("the Monte Carlo process ended; it is started again shortly")
            if self._child is not None:
                self.restarts += 1
            self._started = time.monotonic()
            ours, theirs = socket.socketpair()
            env = dict(os.environ)
            env["PYTHONPATH"] = os.pathsep.join(filter(None, (str(_ROOT), env.get("PYTHONPATH"))))
            with theirs:
                self._child = subprocess.Popen(
                    [sys.executable, "-c", _BOOT, str(theirs.fileno()), str(self._seed), str(os.getpid())],
                    pass_fds=(theirs.fileno(),), env=env, stdin=subprocess.DEVNULL,
                )  # fmt: skip
            self._conn = Connection(ours.detach())
            log.info("Monte Carlo process started (pid %d)", self._child.pid)
            return self._conn

    def _end(self, why: str) -> int | None:
        """Close the socket and end the child; its exit code (None: killed, or none yet)."""
        with self._lock:
            conn, child = self._conn, self._child
            self._conn = None
            if conn is not None:
                with contextlib.suppress(OSError):
                    conn.close()
            if child is None:
                return None
            try:
                return child.wait(CLOSE_TIMEOUT)
            except subprocess.TimeoutExpired:
                log.warning("Monte Carlo process %d did not end (%s): killed", child.pid, why)
                child.kill()
                child.wait(CLOSE_TIMEOUT)
                return None


def serve(conn: Connection, seed: int, parent: int) -> int:
    """Answer each job on ``conn`` with ``("block", block)`` or ``("error", text)`` until the
    socket closes or the parent ``parent`` is gone."""
    here = Decimated(seed=seed)  # its draws and its block(), without its thread
    while True:
        try:
            if not conn.poll(1.0):
                if os.getppid() != parent:
                    return 0
                continue
            grasp, model = conn.recv()
        except (OSError, EOFError):
            return 0
        try:
            reply: tuple[str, Any] = ("block", here.block(grasp, model))
        except Exception as exc:  # the service counts it (band_error) and goes on
            reply = ("error", f"{type(exc).__name__}: {exc}"[:200])
        try:
            conn.send(reply)
        except OSError:
            return 0


def main(argv: list[str]) -> int:
    """The child: ``argv`` is the socket's fd, the seed of the draws and the service's pid."""
    if len(argv) != 3 or not all(a.isdigit() for a in argv):
        print("usage: <fd> <seed> <service pid> (the quality service starts this process)", file=sys.stderr)
        return 2
    parent = int(argv[2])
    if os.getppid() != parent:  # the service died before the death signal was set
        return 0
    warm_up()  # the compiled core from its cache, at the service's priority: the first block is not late
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, BAND_NICE)
    return serve(Connection(int(argv[0])), int(argv[1]), parent)
