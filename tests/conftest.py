"""Shared fixtures: a real Zenoh router on a free loopback port and client sessions to it."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from services.quality.warm_up import warm_up
from tests.helpers import client, start_router


@pytest.fixture(scope="session", autouse=True)
def private_state(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """State and credentials under a temporary folder: run-time params, tare offsets and router
    passwords persist across runs by design, and a test must neither read nor leave a user's."""
    base = tmp_path_factory.mktemp("graspq-home")
    names = {"GRASPQ_STATE_DIR": "state", "XDG_STATE_HOME": "xdg-state", "XDG_CONFIG_HOME": "xdg-config"}
    saved = {name: os.environ.get(name) for name in names}
    os.environ.update({name: str(base / sub) for name, sub in names.items()})
    yield
    for name, value in saved.items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value


_compiled = False


def pytest_collection_finish(session: pytest.Session) -> None:
    """Compile the quality core before the first test when any collected test needs it, so the
    compile (a minute or two in a fresh checkout, several on a busy host) does not count against
    the first such test's timeout (pyproject.toml: a test that took part of it failed beside two
    CPU-bound processes, and the tests after it with it)."""
    global _compiled
    if any(item.get_closest_marker("core") is not None for item in session.items):
        warm_up()
        _compiled = True


@pytest.fixture(scope="session")
def compiled_core() -> None:
    """Compile the quality core once, before any test starts a service that would compile it too."""
    if not _compiled:
        warm_up()


@pytest.fixture(autouse=True)
def core_when_marked(request: pytest.FixtureRequest) -> None:
    """Only tests marked ``core`` wait for the compile (up to a minute in a fresh checkout): a run
    of the protocol and driver tests alone never pays for it."""
    if request.node.get_closest_marker("core") is not None:
        request.getfixturevalue("compiled_core")


#: how long a test's threads, children and sessions may take to end after it returns
LEAK_GRACE = 5.0
#: sessions opened and not yet seen closed (zenoh's Session takes no weak reference)
_sessions: list[zenoh.Session] = []
_open = zenoh.open


def _tracked_open(*args: object, **kwargs: object) -> zenoh.Session:
    session = _open(*args, **kwargs)  # type: ignore[arg-type]
    _sessions.append(session)
    return session


zenoh.open = _tracked_open  # type: ignore[assignment]


def _children() -> set[int]:
    """PIDs whose parent is this process, zombies included (a child ended but never waited for)."""
    found = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == os.getpid():
            found.add(int(stat.parent.name))
    return found


def _open_sessions() -> list[zenoh.Session]:
    _sessions[:] = [session for session in _sessions if not session.is_closed()]
    return list(_sessions)


def _left(threads: set[threading.Thread], children: set[int], sessions: set[int]) -> list[str]:
    left = [f"thread {t.name}" for t in threading.enumerate() if t not in threads and t.is_alive()]
    left += [f"process {pid}" for pid in sorted(_children() - children)]
    left += ["an open Zenoh session" for session in _open_sessions() if id(session) not in sessions]
    return left


@pytest.fixture(autouse=True)
def nothing_left_behind() -> Iterator[None]:
    """Fail a test that leaves a thread, a child process or a Zenoh session behind (after a grace
    of ``LEAK_GRACE`` s for things already told to stop), as python-can's conftest checks its buses."""
    # what module fixtures set up before this test is theirs to end
    threads, children, sessions = set(threading.enumerate()), _children(), {id(s) for s in _open_sessions()}
    yield
    deadline = time.monotonic() + LEAK_GRACE
    while (left := _left(threads, children, sessions)) and time.monotonic() < deadline:
        time.sleep(0.05)
    for session in _open_sessions():  # so that one leak fails one test, not every test after it
        if id(session) not in sessions:
            session.close()
    assert not left, f"left behind: {', '.join(left)}"


@pytest.fixture
def router() -> Iterator[str]:
    """Endpoint ``tcp/127.0.0.1:<port>`` of a ``graspq router`` subprocess, stopped by PID after."""
    proc, endpoint = start_router()
    with proc:
        yield endpoint


@pytest.fixture
def zsession(router: str) -> Iterator[zenoh.Session]:
    """A client session connected to the ``router`` fixture."""
    with client(router) as session:
        yield session
