"""Mutual TLS with real Zenoh sessions on loopback: who can connect to a secured router, and how a
user's Zenoh config file combines with the swarm's settings. Each Zenoh key security relies on
(``transport/link/tls/*``, ``transport/link/protocols``) is exercised here."""

from __future__ import annotations

import json
from importlib.metadata import version

import pytest
from security_helpers import SWARM, free_port, repeat_until

from swarm.errors import ConfigError
from swarm.transport.session import (
    TLS,
    TransportError,
    client_config,
    config_for,
    load_zenoh_config,
    open_session,
    router_config,
)


def test_the_installed_zenoh_is_the_one_verified() -> None:
    assert version("eclipse-zenoh").split(".")[0] == "1"  # access control and mTLS as of Zenoh 1.x


def test_a_member_connects_and_exchanges_data(pki, secured_router) -> None:
    got: list[bytes] = []
    with open_session(client_config(secured_router, tls=pki.tls_files(f"recorder.{SWARM}"))) as rec, \
         open_session(client_config(secured_router, tls=pki.tls_files(f"agent-2.{SWARM}"))) as agent:
        rec.declare_subscriber(f"swarm/{SWARM}/agent/2/state", lambda s: got.append(s.payload.to_bytes()))
        publisher = agent.declare_publisher(f"swarm/{SWARM}/agent/2/state")
        repeat_until(lambda: publisher.put(b"hello"), lambda: got, "agent 2's state reaching the recorder")
    assert got[0] == b"hello"


def test_a_client_without_a_certificate_cannot_connect(pki, secured_router) -> None:
    no_cert = config_for("client", connect=[f"tls/127.0.0.1:{secured_router}"],
                         extra={f"{TLS}root_ca_certificate": str(pki.path / "ca.pem")})
    with pytest.raises(TransportError), open_session(no_cert):
        pass
    with pytest.raises(TransportError), open_session(client_config(secured_router)):  # plain tcp/ to the tls/ port
        pass


def test_a_client_presents_its_certificate_only_with_enable_mtls(pki, secured_router) -> None:
    """Zenoh sends no client certificate unless the connecting side sets enable_mtls too."""
    files = pki.tls_files(f"agent-2.{SWARM}")
    quiet = config_for("client", connect=[f"tls/127.0.0.1:{secured_router}"], tls=files, extra={f"{TLS}enable_mtls": False})
    with pytest.raises(TransportError), open_session(quiet):
        pass


def test_a_certificate_of_another_ca_cannot_connect(pki, stranger, secured_router) -> None:
    files = stranger.tls_files(f"agent-2.{SWARM}")  # the genuine CN, the wrong issuer
    trusting_our_ca = type(files)(ca=pki.path / "ca.pem", cert=files.cert, key=files.key)
    with pytest.raises(TransportError), open_session(client_config(secured_router, tls=trusting_our_ca)):
        pass


def test_a_member_refuses_a_router_of_another_ca(pki, stranger) -> None:
    port = free_port()
    with open_session(router_config(port, tls=stranger.tls_files(f"router.{SWARM}"))):
        with pytest.raises(TransportError), open_session(client_config(port, tls=pki.tls_files(f"agent-2.{SWARM}"))):
            pass
        # the stranger's own member connects: the refusal above is the CA, not the setup
        with open_session(client_config(port, tls=stranger.tls_files(f"agent-2.{SWARM}"))):
            pass


def test_a_member_checks_the_routers_name(pki) -> None:
    """verify_name_on_connect: the router's certificate names localhost, 127.0.0.1 and ::1, not 127.0.0.2."""
    port = free_port()
    agent = pki.tls_files(f"agent-2.{SWARM}")
    with open_session(router_config(port, "127.0.0.2", tls=pki.tls_files(f"router.{SWARM}"))):
        with pytest.raises(TransportError), open_session(client_config(port, "127.0.0.2", tls=agent)):
            pass
        lax = config_for("client", connect=[f"tls/127.0.0.2:{port}"], tls=agent, extra={f"{TLS}verify_name_on_connect": False})
        with open_session(lax):  # the same client without the name check connects: the refusal was the name
            pass
    port = free_port()
    with open_session(router_config(port, tls=pki.tls_files(f"router.{SWARM}"))), \
         open_session(client_config(port, "localhost", tls=pki.tls_files(f"agent-2.{SWARM}"))):
        pass


def test_a_secured_router_accepts_no_other_link_protocol(pki, tmp_path) -> None:
    """transport/link/protocols = ["tls"]: a file that adds a tcp listener makes the router refuse to open."""
    tls_port, tcp_port = free_port(), free_port()
    path = tmp_path / "router.json5"
    path.write_text(f'{{ listen: {{ endpoints: ["tls/127.0.0.1:{tls_port}", "tcp/127.0.0.1:{tcp_port}"] }} }}')
    with pytest.raises(TransportError, match="Unsupported protocol: tcp"), \
         open_session(router_config(tls_port, tls=pki.tls_files(f"router.{SWARM}"), base=load_zenoh_config(path))):
        pass


def test_a_user_config_file_is_the_base_and_wins(pki, tmp_path) -> None:
    path = tmp_path / "client.json5"
    path.write_text('// a rover\'s client\n{ mode: "client", connect: { endpoints: ["tcp/10.0.0.1:7447"], timeout_ms: -1 },'
                    ' metadata: { name: "rover-3" } }')
    config = client_config(7447, connect_timeout_ms=10000, base=load_zenoh_config(path))
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]  # the file's
    assert json.loads(config.get_json("connect/timeout_ms")) == -1  # the file's
    assert json.loads(config.get_json("listen/endpoints")) == []  # the swarm's: listen nowhere
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False  # the swarm's
    assert json.loads(config.get_json("metadata"))["name"] == "rover-3"
    secured = client_config(7447, tls=pki.tls_files(f"agent-2.{SWARM}"), base=load_zenoh_config(path))
    assert json.loads(secured.get_json(f"{TLS}enable_mtls")) is True
    assert json.loads(secured.get_json("transport/link/protocols")) == ["tls"]
    path.write_text(f'{{ transport: {{ link: {{ tls: {{ root_ca_certificate: "{tmp_path}/other-ca.pem" }} }} }} }}')
    with pytest.raises(ConfigError, match="set both by the Zenoh config file"):
        client_config(7447, tls=pki.tls_files(f"agent-2.{SWARM}"), base=load_zenoh_config(path))
    path.write_text("{ mode: ")
    with pytest.raises(ConfigError, match="--zenoh-config"):
        load_zenoh_config(path)
    with pytest.raises(ConfigError, match="no such file"):
        load_zenoh_config(tmp_path / "missing.json5")


def test_security_needs_tls_endpoints_and_existing_files(pki, tmp_path) -> None:
    files = pki.tls_files(f"agent-2.{SWARM}")
    with pytest.raises(ConfigError, match="must be tls/"):
        config_for("client", connect=["tcp/127.0.0.1:7447"], tls=files)
    missing = type(files)(ca=tmp_path / "nope.pem", cert=files.cert, key=files.key)
    with pytest.raises(ConfigError, match="no such file"):
        client_config(7447, tls=missing)


def test_the_deployed_tls_client_file_is_a_valid_secured_client(pki, secured_router, tmp_path) -> None:
    """deploy/zenoh/client-tls.json5 with this test's paths and port connects to a secured router."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "client-tls.json5").read_text()
    files = pki.tls_files(f"agent-2.{SWARM}")
    text = (text.replace("tls/10.0.0.1:7447", f"tls/127.0.0.1:{secured_router}").replace("timeout_ms: -1", "timeout_ms: 5000")
            .replace("/etc/swarm/keys/ca.pem", str(files.ca)).replace("/etc/swarm/keys/agent-3.rovers5.pem", str(files.cert))
            .replace("/etc/swarm/keys/agent-3.rovers5.key", str(files.key)))
    path = tmp_path / "client-tls.json5"
    path.write_text(text)
    with open_session(load_zenoh_config(path)):
        pass
