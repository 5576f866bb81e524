"""The hand's dead-man: a small parent process that zeroes the hand whenever the hand service ends.

The Allegro firmware has no command timeout (shared/hardware/allegro.md): the hand keeps applying
the last torque frames until told otherwise, so a service killed by SIGKILL would leave it
squeezing. ``graspq hand`` therefore runs :func:`run`, which starts the real service as its child
and, when the child ends for any reason, opens the same bus and sends the documented shutdown
(zero torques, servo off, period 0), then exits with the child's code (it does not restart it:
whatever ended the service may still be there, so a restart is the supervisor's call). The child
gets SIGTERM when the guardian dies (PR_SET_PDEATHSIG) and then stops cleanly, zeroing the hand
itself. A service that hangs without dying is treated as dead: its control loop beats on a pipe
(:mod:`services.hand.heartbeat`), and after ``hang_timeout_s`` without a beat while the hand may
hold torque, the guardian kills it with SIGKILL and zeroes the hand. Linux only (prctl);
docs/hand.md has the measured times.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import logging
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType

import can
import numpy as np

from common.service import setup_logging

from . import protocol as p
from .bus import open_bus
from .heartbeat import HOLDING
from .service import HandConfig, bus_kwargs

log = logging.getLogger("graspq.hand.guardian")

ROOT = Path(__file__).resolve().parents[2]
PR_SET_PDEATHSIG = 1
#: how long the service may take to stop after a forwarded SIGTERM/SIGINT before it is killed
#: (the hand is then zeroed from here); shorter than the 10 s graspq up and the tests allow
STOP_TIMEOUT_S = 5.0
#: signals passed on to the service (SIGHUP as SIGTERM: a closed terminal stops it cleanly)
FORWARDED = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


def die_with_guardian(guardian_pid: int) -> None:
    """In the service: get SIGTERM when the guardian dies (the service then stops and zeroes the
    hand itself); exit at once if the guardian is already gone."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"prctl(PR_SET_PDEATHSIG): {os.strerror(err)}")
    if os.getppid() != guardian_pid:
        # the guardian died before prctl took effect: nobody would zero the hand after this process
        sys.exit(f"graspq hand: guardian {guardian_pid} is gone; not starting")


def shutdown_hand(config: HandConfig) -> float | None:
    """Open the hand's bus and send zero torques, servo off, period 0 (sheet section 7).

    Returns the seconds it took, or None when there is no bus to reach (``--sim`` or ``virtual``:
    that hand lived in the service process) or it could not be opened (logged).
    """
    if config.sim or config.interface == "virtual":
        return None
    start = time.monotonic()
    d = config.device_id
    try:
        bus = open_bus(config.interface, config.channel, config.bitrate, **bus_kwargs(config, config.interface))
    except (can.CanError, OSError, ValueError) as exc:
        log.error("cannot open %s %s to zero the hand: %s", config.interface, config.channel, exc)
        return None
    failed = 0
    try:
        for msg in [*p.torque_frames(np.zeros(16), d), p.servo(False, d), p.set_period(0, 0, 0, 0, d)]:
            try:
                bus.send(msg, timeout=0.05)
            except (can.CanError, OSError):
                failed += 1
    finally:
        with contextlib.suppress(can.CanError, OSError):
            bus.shutdown()
    if failed:
        log.error("%d of 6 shutdown frames could not be sent to the hand", failed)
    return time.monotonic() - start


def _preload(interface: str) -> None:
    """Import the python-can backend now, so zeroing the hand later does not wait for it."""
    backend = can.interfaces.BACKENDS.get(interface)
    if backend is not None:
        with contextlib.suppress(ImportError):
            importlib.import_module(backend[0])


def _watch(
    child: subprocess.Popen[bytes], beats: int, hang_timeout: float, stopping: Callable[[], bool]
) -> float | None:
    """Wait until the service ends (EOF on ``beats``, at once) or falls silent while it may hold
    the hand: ``hang_timeout`` s (0: never) after a ``HOLDING`` beat without another, unless a
    stop is under way. Kills a silent service with SIGKILL and returns how long it was silent;
    None when it ended by itself."""
    last: float | None = None  # the newest HOLDING beat; None while idle (no torque) or starting
    while child.poll() is None:
        ready, _, _ = select.select([beats], [], [], 0.1)
        now = time.monotonic()
        if ready:
            data = os.read(beats, 4096)
            if not data:
                return None  # the write end closed: the service is gone
            last = now if data[-1:] == HOLDING else None
        elif hang_timeout > 0 and last is not None and not stopping() and now - last > hang_timeout:
            log.error("hand service (pid %d): no heartbeat for %.1f s; killing it", child.pid, now - last)
            with contextlib.suppress(ProcessLookupError):
                os.kill(child.pid, signal.SIGKILL)
            return now - last
    return None


def run(config: HandConfig, argv: list[str]) -> int:
    """Run the hand service (``argv``) as a child until it ends; zero the hand; return its code
    (128 + N when signal N ended it)."""
    setup_logging(config.log_level)
    _preload(config.interface)
    child: subprocess.Popen[bytes] | None = None
    asked: list[int] = []  # signals received before the child existed
    killed_late = False
    stopping = False  # a stop was passed on: the service is winding down, no beats expected

    def forward(signum: int, frame: FrameType | None) -> None:
        nonlocal stopping
        stopping = True
        sig = signal.SIGTERM if signum == signal.SIGHUP else signum
        if child is None:
            asked.append(sig)
            return
        if child.returncode is None:
            os.kill(child.pid, sig)
        if signal.getitimer(signal.ITIMER_REAL)[0] == 0:
            signal.setitimer(signal.ITIMER_REAL, STOP_TIMEOUT_S)

    def too_slow(signum: int, frame: FrameType | None) -> None:
        nonlocal killed_late
        if child is not None and child.returncode is None:
            killed_late = True
            os.kill(child.pid, signal.SIGKILL)

    old = {sig: signal.signal(sig, forward) for sig in FORWARDED}
    old[signal.SIGALRM] = signal.signal(signal.SIGALRM, too_slow)
    try:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(x for x in (str(ROOT), env.get("PYTHONPATH", "")) if x)
        beats, beat_end = os.pipe()
        cmd = [sys.executable, "-m", "services.hand", *argv, "--guarded-by", str(os.getpid())]
        cmd += ["--heartbeat-fd", str(beat_end)]
        # its own session: a terminal's Ctrl-C or hang-up, or a kill of this process group,
        # reaches the guardian, which stops the service in order
        child = subprocess.Popen(cmd, env=env, start_new_session=True, pass_fds=(beat_end,))
        os.close(beat_end)  # the service holds the only write end: its death is EOF here
        log.info("guardian %d: hand service started (pid %d)", os.getpid(), child.pid)
        if asked:
            forward(asked[-1], None)
        hung = _watch(child, beats, config.hang_timeout_s, lambda: stopping)
        code = child.wait()
        os.close(beats)
        signal.setitimer(signal.ITIMER_REAL, 0)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    took = shutdown_hand(config)
    how = f"was killed by {signal.Signals(-code).name}" if code < 0 else f"exited with code {code}"
    if killed_late:
        how += f" (it did not stop within {STOP_TIMEOUT_S:.0f} s)"
    if hung is not None:
        how += f" (its control loop was silent for {hung:.1f} s: hung)"
    if took is None:
        log.log(logging.INFO if code == 0 else logging.ERROR, "hand service (pid %d) %s", child.pid, how)
    else:
        level = logging.INFO if code == 0 else logging.ERROR
        log.log(level, "hand service (pid %d) %s; hand zeroed (torques 0, servo off, period 0) in %.1f ms",
                child.pid, how, took * 1000.0)  # fmt: skip
    return code if code >= 0 else 128 - code
