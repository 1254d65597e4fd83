"""Access-control rules of a swarm's router, generated from who is in the swarm.

Each identity (:mod:`swarm.security.identity`) gets exactly the rights its process needs, read from
what each process declares (swarm/agent/runtime.py, host.py, swarm/proc/world.py, reference.py,
launcher.py's Recorder, gateways/mavlink/bridge.py, ``swarm reshape``); everything else is denied,
ingress and egress (``default_permission: deny``; a client whose certificate CN is in no policy
gets nothing at all). Keys are those of :class:`~swarm.transport.keys.SwarmKeys`, under
``swarm/<name>/``:

- **agent K** puts ``agent/K/state``, ``cell/*/*/agent/K/state``, ``agent/K/cmd``,
  ``agent/K/status``; subscribes ``agent/*/state``, ``cell/*/*/agent/*/state``,
  ``agent/K/sensing``, ``reference/state``; holds the token ``alive/agent/K``; watches
  ``alive/agent/*``.
- **agents LO-HI** (a host): the same for each K in LO..HI (``agent/K/sensing`` each), and the host
  link: puts ``host/LO-HI/cmd`` (its CommandBatch) and subscribes ``host/LO-HI/sensing`` (its
  SensingBatch), no other host's; also puts ``proc/host-LO-HI/status``.
- **gateway K** puts ``agent/K/pose``, ``agent/K/sensing``, ``proc/gateway-K/status``; subscribes
  ``agent/K/cmd``, ``agent/*/pose`` (the others' positions for K's sensing), ``reference/state``;
  watches ``alive/agent/*``.
- **world** puts ``agent/*/pose``, ``agent/*/sensing`` (with agent 0's lockstep tick), ``host/*/sensing``,
  ``proc/world/status``; subscribes ``agent/*/cmd``, ``host/*/cmd``, ``reference/state``; watches
  ``alive/agent/*``. (Which host's batch may command which vehicle is the world's check, not the
  router's: it applies an item of host/LO-HI/cmd only for an agent in LO..HI.)
- **reference** puts ``reference/state``, ``proc/reference/status``; subscribes ``agent/0/sensing``
  and ``reference/reshape/*``; holds the token ``alive/agent/0``.
- **operator NAME** puts ``reference/reshape/NAME`` only (so the key names the authenticated issuer:
  Zenoh does not tell subscribers who put a sample); subscribes everything (``**``), watches ``alive/**``.
- **recorder** puts nothing; subscribes everything, watches ``alive/**``.
- **router**: nothing (its own session is not filtered: the launcher's recorder runs in it).

In Zenoh terms (1.x; the router filters the messages of each client's transport; a rule matches
when its key expression *includes* the message's): put K = ingress ``put`` on K; subscribe E =
ingress ``declare_subscriber`` on E and egress ``put`` on E; token K = ingress
``liveliness_token`` on K; watch E = ingress ``declare_liveliness_subscriber`` and
``liveliness_query`` (a ``liveliness().get``, answered by the router) on E and egress
``liveliness_token`` on E. And every member receives egress ``declare_subscriber`` on
``swarm/<name>/**``: a client publishes only once it knows a subscriber matches (measured: without
it, a client's puts stop after the first); it tells a member which key expressions are subscribed
to, nothing more. Each of these is verified with real TLS sessions in tests/security/.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from swarm.security.identity import Identity, Role, make_identity
from swarm.transport.keys import Kind, SwarmKeys


@dataclass(frozen=True)
class Rights:
    """What one identity may do on the swarm's keys (key expressions, full)."""

    put: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()
    watch: tuple[str, ...] = ()
    notes: tuple[str, ...] = field(default=(), compare=False)


def rights(identity: Identity, keys: SwarmKeys | None = None) -> Rights:
    """The rights of ``identity`` (the table in the module docstring) on the keys of its swarm."""
    keys = keys or SwarmKeys(identity.swarm)
    if keys.name != identity.swarm:
        raise ValueError(f"{identity.common_name} is not of swarm {keys.name!r}")
    p = keys.prefix
    role = identity.role
    if role in (Role.AGENT, Role.HOST):
        ids = identity.agent_ids()
        put = [key for k in ids for key in (keys.state(k), f"{p}cell/*/*/agent/{k}/state", keys.cmd(k), keys.status(k))]
        sensing = [keys.sensing(k) for k in ids]
        if role is Role.HOST:
            assert identity.agents is not None
            lo, hi = identity.agents
            put += [keys.host_cmd(lo, hi), keys.proc_status(f"host-{lo}-{hi}")]
            sensing.append(keys.host_sensing(lo, hi))
        return Rights(put=tuple(put), subscribe=(keys.all_states(), keys.all_cell_states(), *sensing, keys.reference_state()),
                      tokens=tuple(keys.alive(k) for k in ids), watch=(keys.all_alive(),))
    if role is Role.GATEWAY:
        k = identity.agent
        assert k is not None
        return Rights(put=(keys.pose(k), keys.sensing(k), keys.proc_status(f"gateway-{k}")),
                      subscribe=(keys.cmd(k), keys.all_of_kind(Kind.POSE), keys.reference_state()), watch=(keys.all_alive(),))
    if role is Role.WORLD:
        return Rights(put=(keys.all_of_kind(Kind.POSE), keys.all_of_kind(Kind.SENSING), f"{p}host/*/sensing", keys.proc_status("world")),
                      subscribe=(keys.all_of_kind(Kind.CMD), keys.all_host_cmds(), keys.reference_state()), watch=(keys.all_alive(),))
    if role is Role.REFERENCE:
        return Rights(put=(keys.reference_state(), keys.proc_status("reference")),
                      subscribe=(keys.sensing(0), keys.all_reshapes()), tokens=(keys.alive(0),))
    if role is Role.OPERATOR:
        assert identity.name is not None
        return Rights(put=(keys.reshape(identity.name),), subscribe=(keys.everything(),), watch=(f"{p}alive/**",))
    if role is Role.RECORDER:
        return Rights(subscribe=(keys.everything(),), watch=(f"{p}alive/**",))
    return Rights(notes=("the router's own session is not filtered by its access control",))


def _rule(rule_id: str, flow: str, messages: list[str], key_exprs: Iterable[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": sorted(set(key_exprs))}


def access_control(identities: Iterable[Identity], keys: SwarmKeys) -> dict[str, Any]:
    """The router's ``access_control`` block admitting exactly ``identities`` (by certificate CN)
    with their :func:`rights`; default deny. Identities of another swarm are a ValueError."""
    rules: list[dict[str, Any]] = [
        _rule("members-learn-subscribers", "egress", ["declare_subscriber"], [keys.everything()]),
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    seen: set[str] = set()
    for identity in identities:
        cn = identity.common_name
        if identity.swarm != keys.name:
            raise ValueError(f"{cn} is not of swarm {keys.name!r}")
        if cn in seen:
            continue
        seen.add(cn)
        r = rights(identity, keys)
        own: list[dict[str, Any]] = []
        if r.put:
            own.append(_rule(f"{cn}:put", "ingress", ["put"], r.put))
        if r.subscribe:
            own.append(_rule(f"{cn}:subscribe", "ingress", ["declare_subscriber"], r.subscribe))
            own.append(_rule(f"{cn}:receive", "egress", ["put"], r.subscribe))
        if r.tokens:
            own.append(_rule(f"{cn}:tokens", "ingress", ["liveliness_token"], r.tokens))
        if r.watch:
            own.append(_rule(f"{cn}:watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], r.watch))
            own.append(_rule(f"{cn}:see-tokens", "egress", ["liveliness_token"], r.watch))
        rules += own
        subjects.append({"id": cn, "cert_common_names": [cn]})
        policies.append({"id": cn, "subjects": [cn], "rules": ["members-learn-subscribers", *(x["id"] for x in own)]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def swarm_identities(swarm: str, n_agents: int, *, hosts: Iterable[tuple[int, int]] = (), gateways: bool = False,
                     operators: Iterable[str] = ()) -> list[Identity]:
    """Everyone a process run of ``n_agents`` needs: reference, world, recorder, router, and the
    agents 1..N one process each, or ``hosts`` (lo, hi) ranges (and each agent in none of them, one process
    each: ``swarm run --hosted``); gateway K for each agent if
    ``gateways``; the named ``operators``."""
    out = [make_identity(role, swarm) for role in (Role.ROUTER, Role.REFERENCE, Role.WORLD, Role.RECORDER)]
    hosts = list(hosts)
    out += [make_identity(Role.HOST, swarm, f"{lo}-{hi}") for lo, hi in hosts]
    covered = {k for lo, hi in hosts for k in range(lo, hi + 1)}
    out += [make_identity(Role.AGENT, swarm, k) for k in range(1, n_agents + 1) if k not in covered]
    if gateways:
        out += [make_identity(Role.GATEWAY, swarm, k) for k in range(1, n_agents + 1)]
    out += [make_identity(Role.OPERATOR, swarm, name) for name in operators]
    return out
