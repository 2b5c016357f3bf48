"""Shared fixtures: a real Zenoh router on a free loopback port, closed after the test."""

from __future__ import annotations

import uuid

import pytest
from hypothesis import settings

from services.transport import client_settings, open_session, router_settings
from tests.net import free_tcp_port

# Timing deadlines measure the machine, not the code: this suite runs on 2 shared cores.
settings.register_profile("fleet", deadline=None)
settings.load_profile("fleet")


@pytest.fixture
def zenoh_router():
    """A real in-process Zenoh router; yields its endpoint, e.g. `tcp/127.0.0.1:40123`."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = open_session(router_settings(endpoint))
    try:
        yield endpoint
    finally:
        router.close()


@pytest.fixture
def zenoh_client(zenoh_router):
    """A client session connected to `zenoh_router`."""
    s = open_session(client_settings(zenoh_router))
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def run_name() -> str:
    """A unique run name so concurrent tests never share keys."""
    return "t" + uuid.uuid4().hex[:8]
