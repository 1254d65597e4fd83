"""The generated access control, enforced by a real router over mutual TLS on loopback.

Absence is never waited for with a sleep: each forbidden put is followed by an allowed marker put
from the same session (one transport, so the router handles them in order), and the forbidden one
is judged absent once the marker arrived; for subscriptions the marker is put only after a
recorder received every probe (so the router had routed them all before)."""

from __future__ import annotations

import threading

import pytest
import zenoh
from security_helpers import N_AGENTS, SWARM, repeat_until

from swarm.security.acl import access_control, rights
from swarm.security.identity import Identity, Role, parse_common_name
from swarm.transport.keys import SwarmKeys
from swarm.transport.session import client_config, open_session

KEYS = SwarmKeys(SWARM)
P = KEYS.prefix
PROBE_KEYS = [
    *(KEYS.state(k) for k in range(1, N_AGENTS + 1)), KEYS.cell_state(2, (0, -1)),
    *(KEYS.cmd(k) for k in range(1, N_AGENTS + 1)), *(KEYS.sensing(k) for k in range(N_AGENTS + 1)),
    *(KEYS.pose(k) for k in range(1, N_AGENTS + 1)), *(KEYS.status(k) for k in range(1, N_AGENTS + 1)),
    KEYS.proc_status("world"), KEYS.proc_status("reference"), KEYS.proc_status("gateway-2"), KEYS.proc_status("host-1-3"),
    KEYS.reference_state(), KEYS.reshape("alice"), KEYS.reshape("bob"), "swarm/other/agent/2/state",
    KEYS.host_sensing(1, 3), KEYS.host_cmd(1, 3), KEYS.host_sensing(4, 5), KEYS.host_cmd(4, 5),  # the host link (issue 18)
]
MEMBERS = ["agent-1", "agent-2", "agent-3", "agents-1-3", "gateway-2", "world", "reference", "operator-alice", "recorder"]


def identity(principal: str) -> Identity:
    return parse_common_name(f"{principal}.{SWARM}")


def includes(patterns: tuple[str, ...], key: str) -> bool:
    return any(zenoh.KeyExpr(p).includes(zenoh.KeyExpr(key)) for p in patterns)


class Seen:
    """What one subscriber received: (subscription, key, payload), appended on Zenoh's threads."""

    def __init__(self) -> None:
        self.items: list[tuple[str, str, bytes]] = []
        self.lock = threading.Lock()

    def callback(self, sub: str):
        def on_sample(sample: zenoh.Sample) -> None:
            with self.lock:
                self.items.append((sub, str(sample.key_expr), sample.payload.to_bytes()))
        return on_sample

    def payloads(self) -> set[bytes]:
        with self.lock:
            return {p for _, _, p in self.items}

    def keys_of(self, sub: str) -> set[str]:
        with self.lock:
            return {k for s, k, _ in self.items if s == sub}


def session(pki, port: int, principal: str):
    return open_session(client_config(port, tls=pki.tls_files(f"{principal}.{SWARM}"), connect_timeout_ms=5000))


def test_an_agent_2_certificate_puts_only_on_its_own_keys(pki, secured_router) -> None:
    """The acceptance case of issue 14: agent 2 cannot put on agent/3/*, reference/*, agent/2/pose."""
    seen = Seen()
    with session(pki, secured_router, "recorder") as rec, session(pki, secured_router, "agent-2") as agent2:
        rec.declare_subscriber(KEYS.everything(), seen.callback("all"))
        repeat_until(lambda: agent2.put(KEYS.state(2), b"ready"), lambda: b"ready" in seen.payloads(), "agent 2 ready")
        denied = [KEYS.state(3), KEYS.cmd(3), KEYS.status(3), KEYS.sensing(2), KEYS.pose(2), KEYS.reference_state(),
                  KEYS.reshape("alice"), KEYS.reshape("operator"), KEYS.proc_status("world")]
        for round_ in range(3):
            for key in denied:
                agent2.put(key, f"forged {key} {round_}".encode())
            marker = f"agent 2 round {round_}".encode()
            repeat_until(lambda marker=marker: agent2.put(KEYS.state(2), marker), lambda marker=marker: marker in seen.payloads(),
                         "agent 2's own state reaching the recorder")
        for key in (KEYS.cmd(2), KEYS.status(2)):  # its other own keys arrive too
            repeat_until(lambda key=key: agent2.put(key, b"own"), lambda key=key: key in seen.keys_of("all"), key)
    assert seen.keys_of("all") == {KEYS.state(2), KEYS.cmd(2), KEYS.status(2)}
    assert not any(p.startswith(b"forged") for p in seen.payloads())


@pytest.mark.parametrize("principal", [m for m in MEMBERS if rights(identity(m)).put])
def test_each_member_puts_exactly_what_its_rights_allow(pki, secured_router, principal) -> None:
    r = rights(identity(principal))
    seen = Seen()
    with session(pki, secured_router, "recorder") as rec, session(pki, secured_router, principal) as member:
        rec.declare_subscriber(KEYS.everything(), seen.callback("all"))
        marker_key = next(k for k in PROBE_KEYS if includes(r.put, k))
        # a client sends a put only once it knows a subscriber matches: wait until it knows the recorder's
        repeat_until(lambda: member.put(marker_key, b"ready"), lambda: b"ready" in seen.payloads(), f"{principal} ready")
        for key in PROBE_KEYS:
            member.put(key, f"{principal} {key}".encode())
        repeat_until(lambda: member.put(marker_key, b"marker"), lambda: b"marker" in seen.payloads(), f"{principal}'s marker")
    got = {k for k in seen.keys_of("all") if f"{principal} {k}".encode() in seen.payloads()}
    assert got == {k for k in PROBE_KEYS if includes(r.put, k)}


PUBLISHER_OF = {key: next((m for m in MEMBERS if includes(rights(identity(m)).put, key)), None) for key in PROBE_KEYS}
SUB_PROBES = [k for k in PROBE_KEYS if PUBLISHER_OF[k] is not None] + [f"{P}**", f"{P}agent/*/sensing", f"{P}agent/*/state",
                                                                        f"{P}agent/*/cmd"]


@pytest.mark.parametrize("principal", MEMBERS)
def test_each_member_receives_exactly_what_its_rights_allow(pki, secured_router, principal) -> None:
    r = rights(identity(principal))
    published = [k for k in PROBE_KEYS if PUBLISHER_OF[k] is not None]
    seen, all_seen = Seen(), Seen()
    with session(pki, secured_router, principal) as member, session(pki, secured_router, "recorder") as rec:
        rec.declare_subscriber(KEYS.everything(), all_seen.callback("all"))
        marker_key = next(k for k in published if includes(r.subscribe, k))
        for sub in [*SUB_PROBES, marker_key]:  # the marker's subscription last: once it works, the others are declared
            member.declare_subscriber(sub, seen.callback(sub))
        publishers = {m: session(pki, secured_router, m) for m in {PUBLISHER_OF[k] for k in published}}
        try:
            sessions = {m: s.__enter__() for m, s in publishers.items()}
            marker_by = sessions[PUBLISHER_OF[marker_key]]
            repeat_until(lambda: marker_by.put(marker_key, b"ready"), lambda: b"ready" in seen.payloads(), "the subscriptions")
            for key in published:
                sessions[PUBLISHER_OF[key]].put(key, f"probe {key}".encode())
            repeat_until(lambda: None, lambda: all(f"probe {k}".encode() in all_seen.payloads() for k in published),
                         "the recorder receiving every probe (the router routed them all)")
            repeat_until(lambda: marker_by.put(marker_key, b"done"), lambda: b"done" in seen.payloads(), "the marker")
        finally:
            for s in publishers.values():
                s.__exit__(None, None, None)
    # The session receives a key iff its rights allow it (the router refuses the declaration of a
    # subscription its rights do not include, and egress puts outside them). What it receives, Zenoh
    # hands to every local subscriber that matches, the refused ones too: so a refused `**` sees
    # exactly the member's allowed keys, and nothing else ever arrives.
    for sub in SUB_PROBES:
        expected = {k for k in published if includes(r.subscribe, k) and zenoh.KeyExpr(sub).includes(zenoh.KeyExpr(k))}
        with seen.lock:
            got = {k for s, k, p in seen.items if s == sub and p == f"probe {k}".encode()}
        assert got == expected, (principal, sub)
    with seen.lock:
        received = {k for _, k, _ in seen.items}
    assert received == {k for k in published if includes(r.subscribe, k)}, principal


def test_a_host_puts_and_receives_only_its_own_batches(pki, secured_router) -> None:
    """The host link: host 1-3's certificate puts its CommandBatch key host/1-3/cmd, not host 4-5's (nor
    agent 4's command), and receives its own SensingBatch from the world, not host 4-5's."""
    seen, got = Seen(), Seen()
    with session(pki, secured_router, "recorder") as rec, session(pki, secured_router, "agents-1-3") as host, \
         session(pki, secured_router, "world") as world:
        rec.declare_subscriber(KEYS.everything(), seen.callback("all"))
        for key in (KEYS.host_sensing(4, 5), f"{P}host/*/sensing", KEYS.host_sensing(1, 3)):  # the first two refused
            host.declare_subscriber(key, got.callback("sensing"))
        repeat_until(lambda: host.put(KEYS.host_cmd(1, 3), b"ready"), lambda: b"ready" in seen.payloads(), "host 1-3 ready")
        for key in (KEYS.host_cmd(4, 5), KEYS.cmd(4), KEYS.host_sensing(1, 3)):
            host.put(key, b"forged")
        repeat_until(lambda: host.put(KEYS.host_cmd(1, 3), b"marker"), lambda: b"marker" in seen.payloads(), "host 1-3's marker")
        world.put(KEYS.host_sensing(4, 5), b"not yours")
        repeat_until(lambda: world.put(KEYS.host_sensing(1, 3), b"yours"), lambda: b"yours" in got.payloads(), "host 1-3's sensing")
        repeat_until(lambda: None, lambda: b"not yours" in seen.payloads(), "the world's other batch routed")
        repeat_until(lambda: world.put(KEYS.host_sensing(1, 3), b"after"), lambda: b"after" in got.payloads(), "a later batch")
    assert b"forged" not in seen.payloads()
    assert got.keys_of("sensing") == {KEYS.host_sensing(1, 3)} and b"not yours" not in got.payloads()


def test_liveliness_tokens_only_on_ones_own_key(pki, secured_router) -> None:
    seen = Seen()
    with session(pki, secured_router, "recorder") as rec:
        rec.liveliness().declare_subscriber(f"{P}alive/**", seen.callback("alive"), history=True)
        with session(pki, secured_router, "agent-2") as agent2, session(pki, secured_router, "world") as world, \
             session(pki, secured_router, "reference") as reference:
            tokens = [agent2.liveliness().declare_token(KEYS.alive(3)), world.liveliness().declare_token(KEYS.alive(1)),
                      agent2.liveliness().declare_token(KEYS.alive(2)), reference.liveliness().declare_token(KEYS.alive(0))]
            repeat_until(lambda: None, lambda: {KEYS.alive(0), KEYS.alive(2)} <= seen.keys_of("alive"), "agents 2 and 0 alive")
            watched = Seen()
            agent2.liveliness().declare_subscriber(KEYS.all_alive(), watched.callback("w"), history=True)
            repeat_until(lambda: None, lambda: {KEYS.alive(0), KEYS.alive(2)} <= watched.keys_of("w"), "agent 2 watching")
            # a liveliness get (ingress liveliness_query, answered by the router) sees the same; (agent 2's
            # own get would also list its refused alive/agent/3: a session answers from its own tokens too)
            got = {str(r.ok.key_expr) for r in rec.liveliness().get(KEYS.all_alive(), timeout=2.0) if r.ok is not None}
            assert got == {KEYS.alive(0), KEYS.alive(2)}
            mine = {str(r.ok.key_expr) for r in reference.liveliness().get(KEYS.all_alive(), timeout=2.0) if r.ok is not None}
            assert mine == {KEYS.alive(0)}  # the reference may not watch: only its own token, nothing from the router
            assert len(tokens) == 4  # alive (a dropped token is undeclared) until here
    assert seen.keys_of("alive") == {KEYS.alive(0), KEYS.alive(2)}  # agent 2 faked agent 3 and the world agent 1: refused


def test_a_certificate_outside_the_acl_gets_nothing(pki, secured_router) -> None:
    """A certificate of the CA whose CN the ACL does not list (issued after the router started, or
    revoked and left out of a regenerated ACL) connects, but may do nothing: default deny."""
    outsider = pki.issue(Role.GATEWAY, 3)  # issued after the router's ACL was generated
    seen = Seen()
    with session(pki, secured_router, "recorder") as rec, session(pki, secured_router, "gateway-3") as gw3, \
         session(pki, secured_router, "gateway-2") as gw2:
        rec.declare_subscriber(KEYS.everything(), seen.callback("all"))
        gw3.put(KEYS.pose(3), b"outsider")
        repeat_until(lambda: gw2.put(KEYS.pose(2), b"member"), lambda: b"member" in seen.payloads(), "gateway 2's pose")
    assert b"outsider" not in seen.payloads() and outsider.identity.common_name == f"gateway-3.{SWARM}"


def test_the_acl_of_a_swarm_refuses_identities_of_another() -> None:
    with pytest.raises(ValueError, match="not of swarm"):
        access_control([parse_common_name("agent-1.other")], KEYS)
