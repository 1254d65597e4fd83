"""Fixtures of the transport tests: a router session on a fresh loopback port per test."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from transport_helpers import free_port

from swarm.transport.session import open_session, router_config


@pytest.fixture
def router_port() -> Iterator[int]:
    """A hub: a router session listening on tcp/127.0.0.1:<port>, open for the test's duration."""
    port = free_port()
    with open_session(router_config(port)):
        yield port
