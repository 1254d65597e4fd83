"""The Zenoh config of each process of a swarm, from its command line and its scenario.

Every process (``swarm run``'s router, ``agent``, ``agents``, ``reference``, ``world``, ``gateway
mavlink``, ``reshape``, ``sitl up``) builds its session with one of these two functions, so that
``--router``, ``--zenoh-config FILE``, ``--keys DIR`` and ``[runtime.security]`` mean the same
everywhere:

- ``--zenoh-config FILE``: the base config; what it sets wins (:func:`swarm.transport.session.config_for`).
  Without ``--router`` the file alone says where and how to connect (its mode, endpoints,
  scouting): the swarm adds only its security settings.
- ``--router`` may list several endpoints, comma-separated: several routers of one protocol
  (``tcp/A:7447,tcp/B:7447``) make a client that fails over between them (a second base-station
  router: docs/network.md); one router's ``tcp/`` and ``udp/`` endpoints (``tcp/A:7447,udp/A:7448``)
  make a session over both links (Zenoh's multilink), which sends best-effort puts (real-time
  states) on the UDP link and everything reliable, declarations included, on the TCP link
  (measured: docs/network.md, "Transport choices"). That session is a ``router`` listening nowhere
  (a rover's own router, as in the field): a client opens one link only (measured: a client given
  both endpoints opened the TCP one alone), and a router does not forward between two ``peer``
  sessions connected to it (measured: 0 of 50 puts from one multilink peer reached another).
- security is on when ``[runtime.security] enabled`` or ``--keys`` is given; the process then uses
  its own certificate from the key directory (its role and id), the router the ACL generated
  from the directory, and every endpoint is ``tls/``. ``--router tcp/…`` with security on is a
  ConfigError; so is ``tls/…`` with security off, unless the file configures TLS itself.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import zenoh

from swarm.errors import ConfigError
from swarm.proc.common import DEFAULT_PORT, router_address
from swarm.security.identity import Role
from swarm.security.settings import parse_security, process_security, router_security
from swarm.transport.session import RADIO_LEASE_MS, TCP_FIRST, TLS, config_for, endpoint, load_zenoh_config, router_config, secure


def _file_has_tls(base: zenoh.Config | None) -> bool:
    return base is not None and base.get_json(f"{TLS}root_ca_certificate") != "null"


def _router(router: str | None, secured: bool, base: zenoh.Config | None) -> tuple[Literal["tcp", "udp", "tls"], str, int]:
    """(protocol, host, port) of ``--router``; the default router speaks TLS when security or the file does."""
    if router is None:
        return ("tls" if secured or _file_has_tls(base) else "tcp"), "127.0.0.1", DEFAULT_PORT
    protocol, host, port = router_address(router)
    if secured and protocol != "tls":
        raise ConfigError(f"security is on: the router is tls/{host}:{port}, not {router!r}", "--router")
    if not secured and protocol == "tls" and not _file_has_tls(base):
        raise ConfigError(f"{router!r} is a TLS router: turn security on ([runtime.security] or --keys), "
                          "or give a --zenoh-config that configures TLS", "--router")
    return ("tls" if protocol == "tls" else "udp" if protocol == "udp" else "tcp"), host, port


def client_session_config(
    role: str | Role,
    ident: str | int | None,
    swarm: str,
    *,
    router: str | None = None,
    runtime: Mapping[str, Any] | None = None,
    scenario_dir: str | Path | None = None,
    zenoh_config: str | Path | None = None,
    keys: str | Path | None = None,
    connect_timeout_ms: int | None = 10000,
) -> zenoh.Config:
    """The client config of the process ``role`` [``ident``] of ``swarm``: a client of ``router``
    (``tcp/HOST:PORT`` or ``tls/HOST:PORT``, default the loopback router), secured as
    ``runtime["security"]`` (the scenario's ``[runtime]``; relative key paths from
    ``scenario_dir``) or ``keys`` say, on top of the ``zenoh_config`` file if given."""
    base = load_zenoh_config(zenoh_config) if zenoh_config is not None else None
    security = process_security(parse_security(runtime, scenario_dir), role, ident, swarm, keys_override=keys)
    if base is not None and router is None:  # the file says where and how to connect; security only adds TLS
        mode = json.loads(base.get_json("mode")) or "client"
        return secure(base, mode, security.files if security is not None else None)
    parts = [p.strip() for p in router.split(",")] if router is not None else [None]
    routers = [_router(p, security is not None, base) for p in parts]
    endpoints = [endpoint(host, port, protocol) for protocol, host, port in routers]
    tls = security.files if security is not None else None
    protocols = {protocol for protocol, _, _ in routers}
    if len(routers) > 1 and len(protocols) > 1:  # one router's tcp/ and udp/ endpoints: multilink (module docstring)
        if protocols != {"tcp", "udp"} or len({h for _, h, _ in routers}) != 1 or len(routers) != 2:
            raise ConfigError(f"{router!r}: several endpoints are either routers of one protocol (failover) or one tcp/ "
                              "and one udp/ endpoint of the same router (multilink)", "--router")
        tcp = next(e for e in endpoints if e.startswith("tcp/"))
        udp = next(e for e in endpoints if e.startswith("udp/"))
        return config_for("router", connect=[tcp + TCP_FIRST, udp], connect_timeout_ms=connect_timeout_ms, tls=tls, base=base,
                          extra={"transport/unicast/max_links": 2, "transport/link/tx/lease": RADIO_LEASE_MS})
    return config_for("client", connect=endpoints, connect_timeout_ms=connect_timeout_ms, tls=tls, base=base)


def router_session_config(
    swarm: str,
    port: int,
    *,
    host: str = "127.0.0.1",
    runtime: Mapping[str, Any] | None = None,
    scenario_dir: str | Path | None = None,
    zenoh_config: str | Path | None = None,
    keys: str | Path | None = None,
    udp_port: int | None = None,
) -> tuple[zenoh.Config, str]:
    """The router config of ``swarm`` on ``host:port`` and its endpoint text (``tcp/…`` or ``tls/…``),
    secured like :func:`client_session_config` with the ACL of the key directory."""
    base = load_zenoh_config(zenoh_config) if zenoh_config is not None else None
    secured = router_security(parse_security(runtime, scenario_dir), swarm, keys_override=keys)
    if secured is None:
        return router_config(port, host, udp_port=udp_port, base=base), f"tcp/{host}:{port}"
    security, acl = secured
    return router_config(port, host, udp_port=udp_port, tls=security.files, access_control=acl, base=base), f"tls/{host}:{port}"


STATE_RELIABILITY = ("best_effort", "reliable")


def state_reliability(runtime: Mapping[str, Any] | None, clock: str = "realtime") -> zenoh.Reliability:
    """How real-time periodic data is put (agent states and commands, sensing, reference states,
    world-share poses): ``[runtime.transport] states``,
    ``"best_effort"`` (default: a late state is worse than a lost one; on a session with a UDP link
    besides TCP they go there, docs/network.md) or ``"reliable"``. Lockstep always puts them reliably
    (a lost step would hold the whole swarm until the deadline). ConfigError naming the field."""
    table = (runtime or {}).get("transport", {})
    if not isinstance(table, dict):
        raise ConfigError("must be a table", "$.runtime.transport")
    unknown = sorted(set(table) - {"states"})
    if unknown:
        raise ConfigError(f"unknown field {unknown[0]!r}", f"$.runtime.transport.{unknown[0]}")
    value = table.get("states", "best_effort")
    if value not in STATE_RELIABILITY:
        raise ConfigError(f"states must be one of {', '.join(STATE_RELIABILITY)}, got {value!r}", "$.runtime.transport.states")
    if clock != "realtime" or value == "reliable":
        return zenoh.Reliability.RELIABLE
    return zenoh.Reliability.BEST_EFFORT
