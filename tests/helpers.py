"""Test plumbing: free loopback ports, processes stopped by PID, bounded waits, client sessions."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import Any

import zenoh

from common.messages import unpack_map
from common.session import ZenohOptions, open_session

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def wait_for(predicate: Callable[[], Any], timeout: float = 10.0, step: float = 0.02) -> Any:
    """Poll ``predicate`` until it returns something truthy, at most ``timeout`` s; return it."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"condition not met within {timeout} s")
        time.sleep(step)


def port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.settimeout(0.2)
        return sock.connect_ex(("127.0.0.1", port)) == 0


class Proc:
    """A subprocess started with this interpreter, ended by PID (SIGTERM, then SIGKILL)."""

    def __init__(self, *args: str, env: dict[str, str] | None = None, prefix: tuple[str, ...] = ()) -> None:
        """``prefix``: a command that execs the interpreter in turn (``ip netns exec NS``), so
        the PID is still the Python process's own."""
        self._log = tempfile.TemporaryFile(mode="w+b")  # noqa: SIM115 (closed in __exit__)
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.popen = subprocess.Popen(
            [*prefix, sys.executable, *args],
            cwd=ROOT,
            env=full_env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self._log,
        )
        self.pid = self.popen.pid
        self._final = ""

    def output(self) -> str:
        """What the process wrote on stderr so far (its log); still readable after ``with``."""
        if self._log.closed:
            return self._final
        self._log.flush()
        self._log.seek(0)
        return self._log.read().decode(errors="replace")

    def readline(self, timeout: float = 10.0) -> str:
        """One line of stdout, waiting at most ``timeout`` s."""
        import selectors

        assert self.popen.stdout is not None
        with selectors.DefaultSelector() as sel:
            sel.register(self.popen.stdout, selectors.EVENT_READ)
            if not sel.select(timeout):
                raise TimeoutError(f"no output within {timeout} s; log:\n{self.output()}")
        return self.popen.stdout.readline().decode().strip()

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM by PID and wait; SIGKILL if it does not end in time. Returns the exit code."""
        if self.popen.poll() is None:
            os.kill(self.pid, signal.SIGTERM)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                os.kill(self.pid, signal.SIGKILL)
                self.popen.wait(5)
        if self.popen.stdout is not None:
            self.popen.stdout.close()
        code = self.popen.returncode
        return int(code)

    def __enter__(self) -> Proc:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
        self._final = self.output()
        self._log.close()


def start_router(port: int | None = None, args: tuple[str, ...] = ("--no-auth",)) -> tuple[Proc, str]:
    """A ``graspq router`` on a free loopback port; returns the process and its endpoint.

    The router is open (``--no-auth``: no login, no access control) unless ``args`` say
    otherwise, so a test about one service needs no credentials; tests/test_security.py passes
    ``("--secrets", DIR, "--rig", RIG)`` to test the secure default itself.
    """
    port = port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = Proc("-m", "common.router", "--listen", endpoint, *args)
    try:
        wait_for(lambda: port_open(port) or proc.popen.poll() is not None, timeout=15)
    except TimeoutError:
        proc.stop()
        raise
    if proc.popen.poll() is not None:
        raise RuntimeError(f"router exited: {proc.output()}")
    return proc, endpoint


def client(endpoint: str) -> zenoh.Session:
    return open_session(ZenohOptions(mode="client", connect=[endpoint]))


def query_map(session: zenoh.Session, key: str, timeout: float = 5.0) -> list[dict[str, Any]]:
    """Decoded msgpack replies of a get (errors raise)."""
    out = []
    for reply in session.get(key, timeout=timeout):
        if reply.ok is None:
            raise RuntimeError(f"{key}: {reply.err.payload.to_string() if reply.err else 'error'}")
        out.append(unpack_map(reply.ok.payload.to_bytes()))
    return out


def status_when_up(session: zenoh.Session, rig: str, service: str, timeout: float = 1.0) -> dict[str, Any] | None:
    """``service``'s status once it is up, its state past ``starting``; None while it is not. A
    service answers status while ``starting``, before its other queryables are declared: a query
    then finds none and gets no reply at all (docs/protocol.md; a busy host made that flaky)."""
    try:
        replies = query_map(session, f"graspq/{rig}/{service}/status", timeout=timeout)
    except RuntimeError:  # a Zenoh timeout reply from a service still starting on a busy host
        return None
    return dict(replies[0]) if replies and replies[0].get("state") != "starting" else None


def service_status(endpoint: str, rig: str, service: str, timeout: float = 15.0) -> dict[str, Any]:
    """Wait until ``service`` is up (``status_when_up``); return its status."""
    with client(endpoint) as session:
        status: dict[str, Any] = wait_for(lambda: status_when_up(session, rig, service), timeout)
        return status
