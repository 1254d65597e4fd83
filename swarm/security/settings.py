"""``[runtime.security]`` of a scenario, and what it means for one process.

```toml
[runtime.security]
enabled = true        # mutual TLS and access control on every session of the swarm
keys = "keys"         # key directory (swarm keys init/issue); relative to the scenario file
```

A process finds its own certificate in the key directory from its role and id (``swarm agent --id
3`` is ``agent-3.<swarm>``, in its latest valid generation); ``--keys DIR`` on the command line
overrides ``keys`` and turns security on. A router's access control is generated from the
directory's valid certificates (:meth:`~swarm.security.keys.KeyDir.active`). ``swarm run``
without a ``keys`` directory creates a fresh CA and every certificate of the run in
``<run dir>/keys`` (:func:`run_keys`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec

from swarm.errors import ConfigError
from swarm.security.acl import access_control, swarm_identities
from swarm.security.identity import Identity, Role, make_identity
from swarm.security.keys import KeyDir
from swarm.transport.keys import SwarmKeys
from swarm.transport.session import TlsFiles


class SecurityTable(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    """``[runtime.security]``: ``enabled``; ``keys``: the key directory (None: none given)."""

    enabled: bool = False
    keys: str | None = None


def parse_security(runtime: Mapping[str, Any] | None, scenario_dir: str | Path | None = None) -> SecurityTable:
    """Validate ``runtime["security"]`` (ConfigError at ``$.runtime.security…``); a relative ``keys``
    is taken from ``scenario_dir``."""
    doc = (runtime or {}).get("security", {})
    try:
        table = msgspec.convert(doc, type=SecurityTable, strict=True)
    except msgspec.ValidationError as exc:
        text, _, sub = str(exc).rpartition(" - at `$")
        raise ConfigError(text or str(exc), "$.runtime.security" + sub.rstrip("`")) from None
    if table.keys is not None and scenario_dir is not None and not Path(table.keys).is_absolute():
        table = msgspec.structs.replace(table, keys=str(Path(scenario_dir) / table.keys))
    return table


@dataclass(frozen=True)
class ProcessSecurity:
    """One secured process: its key directory, who it is, and the files its session uses."""

    keys: KeyDir
    identity: Identity
    files: TlsFiles


def _key_dir(table: SecurityTable, keys_override: str | Path | None, swarm: str) -> KeyDir | None:
    if not table.enabled and keys_override is None:
        return None
    path = keys_override if keys_override is not None else table.keys
    if path is None:
        raise ConfigError("security is on but no key directory is given: set keys or pass --keys", "$.runtime.security.keys")
    kd = KeyDir(path)
    if kd.swarm != swarm:
        raise ConfigError(f"{kd.path} is the CA of swarm {kd.swarm!r}, not {swarm!r}", "$.runtime.security.keys")
    return kd


def process_security(table: SecurityTable, role: str | Role, ident: str | int | None, swarm: str, *,
                     keys_override: str | Path | None = None) -> ProcessSecurity | None:
    """The security of the process ``role`` [``ident``] of ``swarm``, or None when security is off.

    ConfigError when it is on and the key directory, or a valid certificate of this process in it,
    is missing (the message says which and how to issue it)."""
    kd = _key_dir(table, keys_override, swarm)
    if kd is None:
        return None
    identity = kd.current(make_identity(role, swarm, ident))
    return ProcessSecurity(kd, identity, kd.tls_files(identity))


def router_security(table: SecurityTable, swarm: str, *, keys_override: str | Path | None = None
                    ) -> tuple[ProcessSecurity, dict[str, Any]] | None:
    """A router's security and its access-control block (every valid certificate of the directory), or None."""
    security = process_security(table, Role.ROUTER, None, swarm, keys_override=keys_override)
    if security is None:
        return None
    return security, access_control(security.keys.active(), SwarmKeys(swarm))


def run_keys(directory: str | Path, swarm: str, n_agents: int, *, hosts: Iterable[tuple[int, int]] = (),
             gateways: bool = False, operators: Iterable[str] = ("cli",)) -> KeyDir:
    """A fresh CA in ``directory`` (a run's ``keys/``) and every certificate a process run needs
    (:func:`~swarm.security.acl.swarm_identities`, with the operator ``cli`` for ``swarm reshape``)."""
    kd = KeyDir.init(directory, swarm, force=True)
    kd.ensure(swarm_identities(swarm, n_agents, hosts=hosts, gateways=gateways, operators=operators))
    return kd
