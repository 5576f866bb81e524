"""The hand's dead-man (services/hand/guardian.py): whichever of the two processes dies, by any
signal, the simulated hand behind a real pty stops applying torque."""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from services.hand.guardian import STOP_TIMEOUT_S
from services.hand.simulator import SlcanSimulator
from tests.helpers import Proc, client, service_status, wait_for

pytestmark = pytest.mark.timeout(120)

RIG = "guardtest"
#: an external load on every joint, so the PD loop keeps a non-zero torque against it
LOAD_NM = 0.05


def gone(pid: int) -> bool:
    """True once ``pid`` has ended (a zombie that its new parent has not reaped yet counts)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return True
    return state in ("Z", "X")


@pytest.fixture
def hand() -> Iterator[SlcanSimulator]:
    with SlcanSimulator() as sim:
        sim.sim.set_external_torque(np.full(16, LOAD_NM))
        yield sim


def start_squeezing(router: str, guardian: Proc, sim: SlcanSimulator) -> int:
    """Servo on against the load; wait for non-zero torques; return the service's (child's) pid."""
    status = wait_for(lambda: (s := service_status(router, RIG, "hand", 30))["state"] == "running" and s, 30)
    assert status["guardian_pid"] == guardian.pid and status["pid"] != guardian.pid
    with client(router) as session:

        def squeezing() -> bool:
            session.put(f"graspq/{RIG}/hand/servo", "on")  # again: a new session may not know the route yet
            return sim.sim.servo_on and np.count_nonzero(sim.sim.torques()) >= 8

        wait_for(squeezing, timeout=20, step=0.2)
    return int(status["pid"])


def time_to_zero(sim: SlcanSimulator, timeout: float = 10.0) -> float:
    start = time.monotonic()
    wait_for(lambda: not sim.sim.servo_on and not np.any(sim.sim.torques()), timeout=timeout, step=0.001)
    return time.monotonic() - start


def guarded(router: str, sim: SlcanSimulator) -> Proc:
    args = ["--interface", "slcan", "--channel", sim.path, "--watchdog-periods", "50"]  # 150 ms, as graspq up
    return Proc("-m", "services.hand", *args, "--connect", router, "--rig", RIG)


@contextlib.contextmanager
def reaped(pid: int) -> Iterator[None]:
    """End ``pid`` by PID after the test if it is still there (a failed test leaves nothing)."""
    try:
        yield
    finally:
        if not gone(pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def test_sigkill_of_the_service_zeroes_the_hand(router: str, hand: SlcanSimulator) -> None:
    with guarded(router, hand) as guardian:
        service = start_squeezing(router, guardian, hand)
        with reaped(service):
            os.kill(service, signal.SIGKILL)
            took = time_to_zero(hand)
            assert guardian.popen.wait(15) == 128 + signal.SIGKILL
        assert hand.sim.periods == (0, 0, 0, 0)  # the stream is stopped too
        assert "was killed by SIGKILL; hand zeroed" in guardian.output()
    print(f"torque zero {took * 1000:.1f} ms after SIGKILL of the service")


def test_sigkill_of_the_guardian_stops_the_service(router: str, hand: SlcanSimulator) -> None:
    with guarded(router, hand) as guardian:
        service = start_squeezing(router, guardian, hand)
        with reaped(service):
            os.kill(guardian.pid, signal.SIGKILL)
            took = time_to_zero(hand)
            wait_for(lambda: gone(service), timeout=15)
    print(f"torque zero {took * 1000:.1f} ms after SIGKILL of the guardian")


def test_sigterm_stops_both_cleanly(router: str, hand: SlcanSimulator) -> None:
    with guarded(router, hand) as guardian:
        service = start_squeezing(router, guardian, hand)
        with reaped(service):
            assert guardian.stop() == 0
            assert gone(service)
        assert not hand.sim.servo_on and not np.any(hand.sim.torques())


def test_a_service_that_does_not_stop_is_killed_and_the_hand_zeroed(router: str, hand: SlcanSimulator) -> None:
    with guarded(router, hand) as guardian:
        service = start_squeezing(router, guardian, hand)
        with reaped(service):
            os.kill(service, signal.SIGSTOP)  # hung: it cannot act on the SIGTERM passed on to it
            os.kill(guardian.pid, signal.SIGTERM)
            assert guardian.popen.wait(30) == 128 + signal.SIGKILL
            assert gone(service)
        assert not hand.sim.servo_on and not np.any(hand.sim.torques())
        assert f"did not stop within {STOP_TIMEOUT_S:.0f} s" in guardian.output()


def test_a_hung_service_is_killed_and_the_hand_zeroed(router: str, hand: SlcanSimulator) -> None:
    """A service that stops beating without dying (here: stopped by SIGSTOP, as a deadlock would
    leave it) squeezes on unless the guardian acts: it kills it after the hang timeout."""
    args = ["--interface", "slcan", "--channel", hand.path, "--watchdog-periods", "50", "--hang-timeout", "1"]
    with Proc("-m", "services.hand", *args, "--connect", router, "--rig", RIG) as guardian:
        service = start_squeezing(router, guardian, hand)
        with reaped(service):
            os.kill(service, signal.SIGSTOP)
            took = time_to_zero(hand, timeout=15)
            assert guardian.popen.wait(15) == 128 + signal.SIGKILL
            assert gone(service)
        assert hand.sim.periods == (0, 0, 0, 0)
        assert "no heartbeat for" in guardian.output() and "hung" in guardian.output()
    # not at once: the guardian waited for the timeout, counted from the last beat (at most a beat
    # period before the stop, more when the loop itself lagged on a busy host)
    assert took > 0.5
    print(f"torque zero {took * 1000:.0f} ms after the service stopped (hang timeout 1 s)")


def test_the_hang_timeout_is_checked() -> None:
    done = Proc("-m", "services.hand", "--sim", "--hang-timeout", "0.1")
    with done:
        code = done.popen.wait(30)
    assert code == 2 and "--hang-timeout: must be 0 (never) or 0.5..60 s, got 0.1" in done.output()


def test_a_silent_service_with_the_servo_off_is_left_alone(router: str, hand: SlcanSimulator) -> None:
    """Silence while no torque can be applied (servo off, none asked for: a bus reopen after a
    fault, a busy host) harms nothing: the guardian does not kill the service for it."""
    args = ["--interface", "slcan", "--channel", hand.path, "--watchdog-periods", "50", "--hang-timeout", "1"]
    with Proc("-m", "services.hand", *args, "--connect", router, "--rig", RIG) as guardian:
        status = wait_for(lambda: (s := service_status(router, RIG, "hand", 30))["state"] == "running" and s, 30)
        service = int(status["pid"])
        with reaped(service):
            os.kill(service, signal.SIGSTOP)
            time.sleep(2.5)
            assert guardian.popen.poll() is None and not gone(service)
            os.kill(service, signal.SIGCONT)
            assert guardian.stop() == 0
        assert "no heartbeat" not in guardian.output()
