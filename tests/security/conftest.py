"""Fixtures of the security tests: a key directory of swarm ``sec`` with every role, a stranger's CA
holding a certificate of the same CN, and a secured router on loopback (helpers: security_helpers)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from security_helpers import N_AGENTS, SWARM, free_port

from swarm.security.acl import access_control, swarm_identities
from swarm.security.keys import KeyDir
from swarm.transport.keys import SwarmKeys


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> KeyDir:
    """Every identity of a 3-agent swarm, gateway 2, a host of agents 1-3 and operator alice."""
    kd = KeyDir.init(tmp_path_factory.mktemp("keys"), SWARM)
    kd.ensure(swarm_identities(SWARM, N_AGENTS, gateways=False, operators=["alice"]))
    kd.issue("gateway", 2)
    kd.issue("agents", "1-3")
    return kd


@pytest.fixture(scope="module")
def stranger(tmp_path_factory) -> KeyDir:
    """Another CA of a swarm with the same name: its agent-2 certificate has the genuine CN."""
    kd = KeyDir.init(tmp_path_factory.mktemp("stranger"), SWARM)
    kd.issue("agent", 2)
    kd.issue("router")
    return kd


@pytest.fixture(scope="module")
def secured_router(pki: KeyDir) -> Iterator[int]:
    """A router session listening on tls/127.0.0.1:PORT with mTLS and the swarm's generated ACL."""
    from swarm.transport.session import open_session, router_config

    port = free_port()
    acl = access_control(pki.active(), SwarmKeys(SWARM))
    with open_session(router_config(port, tls=pki.tls_files(f"router.{SWARM}"), access_control=acl)):
        yield port
