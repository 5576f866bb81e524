"""Start and stop the processes of a simulated rig: router, world, four services (by PID, in order)."""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import yaml

from common import security
from common.lifecycle import Closeable, Deadline
from services.world.scenario import Scenario

log = logging.getLogger("graspq.up")
ROOT = Path(__file__).resolve().parents[2]
SERVICES = ("world", "hand", "tactile", "tracker", "quality")
PR_SET_PDEATHSIG = 1
#: niceness of the processes that close the hand's control loop: the world (it stands for the
#: hand's own board, whose clock no host load slows) and the hand service (a control PC gives its
#: loop priority). On a busy host the loop otherwise runs late, and the PD control then makes
#: the fingers bounce on the object (measured: with one CPU hog, 7 of 16 grasps lacked force
#: closure, against 2 of 22 with this)
NICE = {"world": -10, "hand": -10}
#: metrics per second the rig's quality service publishes (its ``max_rate``)
METRICS_RATE = 100.0


def _die_with_parent() -> None:
    """In the child: get SIGTERM if graspq up dies, so no service outlives it (Linux)."""
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def _child_setup(nice: int) -> Callable[[], None]:
    """What the child runs before exec: :func:`_die_with_parent`, then ``nice`` where allowed
    (a negative one needs root or CAP_SYS_NICE; the caller checks what it got)."""

    def setup() -> None:
        _die_with_parent()
        if nice:
            with contextlib.suppress(OSError):
                os.nice(nice)

    return setup


def port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def pick_port(preferred: int) -> int:
    if port_free(preferred):
        return preferred
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def quality_settings(scenario: Scenario) -> dict[str, Any]:
    """The quality service's config for this scenario's rig (the same static frames as the world)."""
    from scipy.spatial.transform import Rotation

    palm = scenario.palm_in_tracker
    quat = Rotation.from_matrix(palm[:3, :3]).as_quat(scalar_first=True)
    return {
        "edges": scenario.edges,
        "rho": scenario.rho,
        "max_rate": METRICS_RATE,
        "contact": {
            "hand": scenario.hand,
            "dome_radius": scenario.dome_radius,
            # the simulated sensors' true mounts: what a calibrated rig's config holds
            "mounts": {f: {"xyz": list(m.xyz), "rpy": list(m.rpy)} for f, m in scenario.mounts.items()},
            "palm_in_tracker": {
                "position": [float(x) for x in palm[:3, 3]],
                "orientation": [float(x) for x in quat],
            },
        },
    }


class Rig(Closeable):
    """The processes of one simulated rig; a context manager that always ends them."""

    def __init__(
        self,
        scenario_path: str | None,
        scenario: Scenario,
        rig: str,
        port: int,
        logs: Path,
        record: Path | None = None,
        foxglove: int | None = None,
        ros2: bool = False,
    ) -> None:
        self.scenario_path = scenario_path
        #: where ``graspq record`` writes the whole run (None: not recorded)
        self.record = record
        #: the port of ``graspq foxglove`` (a free one when that is taken; None: no viewer)
        self.foxglove = pick_port(foxglove) if foxglove is not None else None
        #: run ``graspq ros2 --router`` (the rig's streams as ROS 2 topics over rmw_zenoh) as the
        #: rig's router, in place of ``graspq router``
        self.ros2 = ros2
        wanted = {"recorder": record is not None, "foxglove": foxglove is not None, "ros2": ros2}
        tools = tuple(name for name, on in wanted.items() if on)
        #: the processes that must be alive (their liveliness tokens) before the experiment starts
        self.services = (*SERVICES, *tools)
        self.scenario = scenario
        self.rig = rig
        self.port = pick_port(port)
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.logs = logs
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._files: list[IO[bytes]] = []
        self._tmp = tempfile.TemporaryDirectory(prefix="graspq-up-")
        #: this run's credentials (a fresh password per role, gone with the run): docs/security.md
        self.credentials = security.prepare(Path(self._tmp.name) / "secrets", rig)

    def _spawn(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        self.logs.mkdir(parents=True, exist_ok=True)
        out = (self.logs / f"{name}.log").open("wb")
        self._files.append(out)
        proc = subprocess.Popen(
            [sys.executable, *args],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            # a simulated run starts from the configs, not from a previous run's params or tare
            env={**os.environ, "PYTHONUNBUFFERED": "1", "GRASPQ_STATE_DIR": str(Path(self._tmp.name) / "state")},
            start_new_session=True,  # Ctrl-C reaches graspq up only; it stops these in order
            preexec_fn=_child_setup(NICE.get(name, 0)),
        )
        self.procs[name] = proc
        log.info("started %s (pid %d)", name, proc.pid)
        wanted = max(-20, os.getpriority(os.PRIO_PROCESS, 0) + NICE.get(name, 0))  # -20: the highest
        with contextlib.suppress(OSError):  # the child may already have gone
            if os.getpriority(os.PRIO_PROCESS, proc.pid) > wanted:
                log.warning("%s runs at normal priority (raising it needs root or CAP_SYS_NICE)", name)
        return proc

    def _common(self, role: str) -> list[str]:
        """Where the router is, the rig, and the login of ``role`` (its own user and password)."""
        login = ["--zenoh-config", str(self.credentials.config(role))]
        return ["--connect", self.endpoint, "--rig", self.rig, *login]

    def start(self, timeout: float = 30.0) -> dict[str, str]:
        """Router, world (devices on ptys), then the four services; returns the device paths."""
        secrets = ["--rig", self.rig, "--secrets", str(self.credentials.directory)]
        settings = Path(self._tmp.name) / "quality.yaml"
        settings.write_text(yaml.safe_dump(quality_settings(self.scenario)))
        if self.ros2:  # the bridge is the router: samples reach ROS without a second hop (docs/ros2.md)
            bridge = ["--router", "--listen", self.endpoint, *secrets, "--quality-config", str(settings)]
            self._spawn("router", "-m", "services.ros2", *bridge)
        else:
            self._spawn("router", "-m", "common.router", "--listen", self.endpoint, *secrets)
        if self.record is not None:  # first, so that it has every stream from its first sample
            recording = ["-o", str(self.record), "--overwrite", "--attach", str(settings)]
            self._spawn("recorder", "-m", "services.recorder.record", *self._common("recorder"), *recording)
        ready = Path(self._tmp.name) / "devices.json"
        scenario_args = ["--scenario", self.scenario_path] if self.scenario_path else []
        self._spawn("world", "-m", "services.world", *self._common("world"), *scenario_args, "--ready-file", str(ready))
        deadline = Deadline(timeout)
        while not ready.exists():
            self._check_alive()
            if deadline.expired():
                raise TimeoutError(f"the world simulator did not start within {timeout} s (see {self.logs})")
            time.sleep(0.05)
        devices = json.loads(ready.read_text())
        # The simulated hand shares two cores with six other processes, so its frames jitter far
        # more than a real hand's: a 150 ms watchdog still catches a dead bus at once.
        hand = ["--interface", "slcan", "--channel", devices["hand"], "--watchdog-periods", "50"]
        self._spawn("hand", "-m", "services.hand", *self._common("hand"), *hand)
        self._spawn("tactile", "-m", "services.tactile", *self._common("tactile"), "--port", devices["tactile"])
        self._spawn("tracker", "-m", "services.tracker", *self._common("tracker"), "--port", devices["tracker"])
        self._spawn("quality", "-m", "services.quality", *self._common("quality"), "--config", str(settings))
        if self.foxglove is not None:
            viewer = ["--port", str(self.foxglove), "--quality-config", str(settings)]
            self._spawn("foxglove", "-m", "services.foxglove", *self._common("foxglove"), *viewer)
        return dict(devices)

    def _check_alive(self) -> None:
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited with code {proc.returncode} (see {self.logs / (name + '.log')})")

    def check(self) -> None:
        """Raise if any process has died."""
        self._check_alive()

    def exited(self) -> list[tuple[str, int]]:
        """``(name, exit code)`` of every process that has ended (a signal's code is negative)."""
        return [(name, proc.returncode) for name, proc in self.procs.items() if proc.poll() is not None]

    def log_of(self, name: str) -> Path:
        return self.logs / f"{name}.log"

    def signal(self, name: str, sig: signal.Signals) -> None:
        """Send ``sig`` to one process by its PID (fault injection: SIGKILL, SIGSTOP, SIGCONT)."""
        proc = self.procs[name]
        if proc.poll() is None:
            os.kill(proc.pid, sig)

    def close(self, timeout: float = 10.0) -> None:
        """SIGTERM each process by PID, services before the world and the router; SIGKILL laggards."""
        order = ["ros2", "foxglove", "quality", "tracker", "tactile", "hand", "world", "recorder", "router"]
        for name in order:
            proc = self.procs.get(name)
            if proc is None or proc.poll() is not None:
                continue
            os.kill(proc.pid, signal.SIGCONT)  # a stopped process (fault injection) cannot end
            os.kill(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.0f s; killing it", name, timeout)
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(5)
        for handle in self._files:
            handle.close()
        self._files.clear()
        self._tmp.cleanup()
