"""Shared fixtures: a real Zenoh router on a free loopback port and client sessions to it."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import zenoh

from services.quality.warm_up import warm_up
from tests.helpers import client, start_router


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
