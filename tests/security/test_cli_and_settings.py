"""``swarm keys …`` through its argparse registration, ``[runtime.security]``, and the generated
zenohd router config run as a real router."""

from __future__ import annotations

import argparse
import json

import pytest
import zenoh
from security_helpers import free_port, repeat_until

from swarm.cli.keys import add_subcommands
from swarm.errors import ConfigError
from swarm.security.identity import Role
from swarm.security.keys import KeyDir
from swarm.security.settings import SecurityTable, parse_security, process_security, router_security, run_keys
from swarm.transport.keys import SwarmKeys
from swarm.transport.session import client_config, open_session


def swarm_keys(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="swarm")
    add_subcommands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["keys", *argv])
    return args.func(args)


def test_init_issue_list_revoke(tmp_path, capsys) -> None:
    d = str(tmp_path / "keys")
    assert swarm_keys("init", "--dir", d, "--name", "field") == 0
    for argv in (["agent", "3"], ["agents", "1-4"], ["gateway", "3"], ["operator", "alice"], ["reference"], ["world"],
                 ["recorder"], ["router", "--host", "10.0.0.1"]):
        assert swarm_keys("issue", *argv, "--dir", d) == 0
    assert swarm_keys("revoke", "agent-3.field", "--dir", d) == 0
    assert swarm_keys("issue", "agent", "3", "--dir", d) == 0
    capsys.readouterr()
    assert swarm_keys("list", "--dir", d, "--all", "--json") == 0
    listed = json.loads(capsys.readouterr().out)
    assert listed["swarm"] == "field"
    assert {c["cn"]: c["revoked"] for c in listed["certificates"]} == {
        "agent-3.field": True, "agent-3.v2.field": False, "agents-1-4.field": False, "gateway-3.field": False,
        "operator-alice.field": False, "recorder.field": False, "reference.field": False, "router.field": False,
        "world.field": False}
    with pytest.raises(ConfigError, match="already issued"):
        swarm_keys("issue", "world", "--dir", d)
    with pytest.raises(ConfigError, match="operator name"):
        swarm_keys("issue", "operator", "Bad Name", "--dir", d)
    with pytest.raises(SystemExit):
        swarm_keys("issue", "pilot", "--dir", d)


def test_the_generated_router_config_runs_as_a_router_that_enforces_it(tmp_path, capsys) -> None:
    d = str(tmp_path / "keys")
    swarm_keys("init", "--dir", d, "--name", "field")
    for argv in (["router"], ["agent", "2"], ["recorder"]):
        swarm_keys("issue", *argv, "--dir", d)
    port = free_port()
    out = tmp_path / "router.json5"
    assert swarm_keys("router-config", "--dir", d, "--listen", f"tls/127.0.0.1:{port}", "--out", str(out)) == 0
    assert out.read_text().startswith("//")
    kd, keys = KeyDir(d), SwarmKeys("field")
    seen: list[str] = []
    with open_session(zenoh.Config.from_file(str(out))), \
         open_session(client_config(port, tls=kd.tls_files("recorder.field"))) as rec, \
         open_session(client_config(port, tls=kd.tls_files("agent-2.field"))) as agent:
        rec.declare_subscriber(keys.everything(), lambda s: seen.append(str(s.key_expr)))
        repeat_until(lambda: agent.put(keys.state(2), b"x"), lambda: keys.state(2) in seen, "agent 2's state")
        agent.put(keys.state(3), b"forged")
        repeat_until(lambda: agent.put(keys.cmd(2), b"marker"), lambda: keys.cmd(2) in seen, "agent 2's command")
    assert keys.state(3) not in seen
    with pytest.raises(ConfigError, match="tls/HOST:PORT"):
        swarm_keys("router-config", "--dir", d, "--listen", "tcp/0.0.0.0:7447")


def test_runtime_security_table(tmp_path) -> None:
    assert parse_security({}) == SecurityTable()
    assert parse_security({"security": {"enabled": True, "keys": "k"}}, tmp_path).keys == str(tmp_path / "k")
    assert parse_security({"security": {"keys": "/etc/swarm/keys"}}, tmp_path).keys == "/etc/swarm/keys"
    with pytest.raises(ConfigError, match=r"\$\.runtime\.security\.enabled"):
        parse_security({"security": {"enabled": "yes"}})
    with pytest.raises(ConfigError, match="unknown field"):
        parse_security({"security": {"enabeld": True}})


def test_a_process_finds_its_own_certificate(tmp_path) -> None:
    kd = run_keys(tmp_path / "keys", "field", 3)
    on = SecurityTable(enabled=True, keys=str(kd.path))
    assert process_security(SecurityTable(), Role.AGENT, 2, "field") is None
    agent2 = process_security(on, Role.AGENT, 2, "field")
    assert agent2 is not None and agent2.identity.common_name == "agent-2.field" and agent2.files.key.name == "agent-2.field.key"
    kd.revoke("agent-2.field")
    with pytest.raises(ConfigError, match="no valid certificate for agent-2"):
        process_security(on, Role.AGENT, 2, "field")
    kd.issue(Role.AGENT, 2)
    assert process_security(on, Role.AGENT, 2, "field").identity.common_name == "agent-2.v2.field"
    assert process_security(SecurityTable(), Role.WORLD, None, "field", keys_override=kd.path).identity.role is Role.WORLD
    with pytest.raises(ConfigError, match="not 'other'"):
        process_security(on, Role.WORLD, None, "other")
    with pytest.raises(ConfigError, match="no key directory"):
        process_security(SecurityTable(enabled=True), Role.WORLD, None, "field")
    router, acl = router_security(on, "field")
    cns = {s["id"] for s in acl["subjects"]}
    assert "agent-2.v2.field" in cns and "agent-2.field" not in cns and "operator-cli.field" in cns
    assert router.identity.role is Role.ROUTER
