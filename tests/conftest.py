"""Shared fixtures: a real Zenoh router on a free loopback port and client sessions to it."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import zenoh

from tests.helpers import client, start_router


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
