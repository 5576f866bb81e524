"""Shared fixtures: a real Zenoh router on a free loopback port and client sessions to it."""

from __future__ import annotations

import os
from collections.abc import Iterator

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


@pytest.fixture(scope="session", autouse=True)
def compiled_core() -> None:
    """Compile the quality core once, before any test starts a service that would compile it too."""
    warm_up()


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
