"""The config each process builds from --router, --zenoh-config, --keys and [runtime.security]
(swarm/proc/sessions.py), used for real: a secured router and members of every role."""

from __future__ import annotations

import json

import pytest
from security_helpers import SWARM, free_port, repeat_until

from swarm.errors import ConfigError
from swarm.proc.sessions import client_session_config, router_session_config
from swarm.transport.keys import SwarmKeys
from swarm.transport.session import TLS, open_session

KEYS = SwarmKeys(SWARM)


def test_security_off_is_the_plain_tcp_swarm() -> None:
    config, endpoint = router_session_config(SWARM, 7447)
    assert endpoint == "tcp/127.0.0.1:7447" and json.loads(config.get_json(f"{TLS}enable_mtls")) is None
    client = client_session_config("agent", 3, SWARM, router="tcp/127.0.0.1:7447")
    assert json.loads(client.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_runtime_security_secures_router_and_members(pki) -> None:
    runtime = {"security": {"enabled": True, "keys": str(pki.path)}}
    port = free_port()
    config, endpoint = router_session_config(SWARM, port, runtime=runtime)
    assert endpoint == f"tls/127.0.0.1:{port}"
    seen: list[str] = []
    payloads: list[bytes] = []
    with open_session(config), \
         open_session(client_session_config("recorder", None, SWARM, router=endpoint, runtime=runtime)) as rec, \
         open_session(client_session_config("agent", 3, SWARM, router=endpoint, runtime=runtime)) as agent3, \
         open_session(client_session_config("world", None, SWARM, router=endpoint, keys=pki.path)) as world:
        rec.declare_subscriber(KEYS.everything(), lambda s: (seen.append(str(s.key_expr)), payloads.append(s.payload.to_bytes())))
        repeat_until(lambda: agent3.put(KEYS.state(3), b"s"), lambda: KEYS.state(3) in seen, "agent 3's state")
        agent3.put(KEYS.pose(3), b"forged")  # the world's key
        repeat_until(lambda: world.put(KEYS.pose(3), b"p"), lambda: KEYS.pose(3) in seen, "the world's pose")
        repeat_until(lambda: agent3.put(KEYS.cmd(3), b"c"), lambda: KEYS.cmd(3) in seen, "agent 3's command")
    assert b"forged" not in payloads  # agent 3's command, put after its forged pose, arrived: the pose did not


def test_endpoint_and_security_must_agree(pki, tmp_path) -> None:
    runtime = {"security": {"enabled": True, "keys": str(pki.path)}}
    with pytest.raises(ConfigError, match="security is on"):
        client_session_config("agent", 3, SWARM, router="tcp/127.0.0.1:7447", runtime=runtime)
    with pytest.raises(ConfigError, match="is a TLS router"):
        client_session_config("agent", 3, SWARM, router="tls/127.0.0.1:7447")
    default = client_session_config("agent", 3, SWARM, runtime=runtime)
    assert json.loads(default.get_json("connect/endpoints")) == ["tls/127.0.0.1:7447"]
    files = pki.tls_files(f"agent-3.{SWARM}")
    path = tmp_path / "tls.json5"
    path.write_text(json.dumps({"transport": {"link": {"tls": {"root_ca_certificate": str(files.ca), "enable_mtls": True,
                    "connect_certificate": str(files.cert), "connect_private_key": str(files.key)}}}}))
    from_file = client_session_config("agent", 3, SWARM, router="tls/127.0.0.1:7447", zenoh_config=path)
    assert json.loads(from_file.get_json(f"{TLS}connect_certificate")) == str(files.cert)
    with pytest.raises(ConfigError, match="set both"):
        client_session_config("agent", 3, SWARM, router="tls/127.0.0.1:7447", zenoh_config=path, runtime=runtime)
    with pytest.raises(ConfigError, match="no valid certificate for agent-7"):
        client_session_config("agent", 7, SWARM, runtime=runtime)
