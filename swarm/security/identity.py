"""Who a certificate says its holder is: the common-name grammar of a swarm's certificates.

A swarm's router admits a client only with a certificate of the swarm's CA (mutual TLS), and its
access control (:mod:`swarm.security.acl`) grants rights by the certificate's common name (CN).
The CN therefore names the role, the agent or operator, and the swarm, and is parsed strictly:

```
common-name = principal [ ".v" generation ] "." swarm
principal   = "agent-" id                 one agent process (swarm agent --id K)
            / "agents-" id "-" id         one host of agents lo..hi (swarm agents --ids lo-hi)
            / "gateway-" id               the MAVLink gateway (or stand-in) of agent K
            / "operator-" name            a person or tool that may reshape (swarm reshape)
            / "reference" / "world" / "recorder" / "router"
id          = canonical decimal 1..100000 (no sign, no leading zeros; agent 0 is "reference")
generation  = canonical decimal >= 2      (re-issued after a revocation; the first has none)
name        = [a-z0-9][a-z0-9_-]{0,31}
swarm       = the swarm name: [A-Za-z0-9][A-Za-z0-9_-]{0,63}, as in every key swarm/<name>/…
```

e.g. ``agent-3.rovers5``, ``agents-1-20.bench``, ``operator-alice.rovers5``, ``agent-3.v2.rovers5``.
The whole CN is at most 64 characters (X.509's bound on a common name). The last dot-separated
part is always the swarm, so ``agent-3.v2`` is agent 3 of a swarm named ``v2``.
"""

from __future__ import annotations

import re
from enum import StrEnum
from typing import NamedTuple

from swarm.errors import ConfigError
from swarm.transport.keys import MAX_AGENT_ID, OPERATOR_NAME, validate_swarm_name

MAX_COMMON_NAME = 64
"""X.509's upper bound on a common name (ub-common-name), in characters."""


class Role(StrEnum):
    """What the holder of a certificate is to the swarm."""

    AGENT = "agent"
    HOST = "agents"
    GATEWAY = "gateway"
    OPERATOR = "operator"
    REFERENCE = "reference"
    WORLD = "world"
    RECORDER = "recorder"
    ROUTER = "router"


SINGLETONS = (Role.REFERENCE, Role.WORLD, Role.RECORDER, Role.ROUTER)
"""Roles without an id or a name."""

_ID = r"(?:[1-9][0-9]{0,5})"
_NAME = OPERATOR_NAME  # one grammar for the CN and the operator's reshape key
_PRINCIPAL = re.compile(
    rf"(?P<role>agent|gateway)-(?P<id>{_ID})"
    rf"|agents-(?P<lo>{_ID})-(?P<hi>{_ID})"
    r"|operator-(?P<name>[a-z0-9][a-z0-9_-]{0,31})"
    r"|(?P<single>reference|world|recorder|router)"
)
_GENERATION = re.compile(r"v(?P<g>[1-9][0-9]{0,8})")


class Identity(NamedTuple):
    """A certificate holder: ``role`` in ``swarm``; ``agent`` for an agent or gateway, ``agents``
    (lo, hi) for a host, ``name`` for an operator; ``generation`` 1, 2, … (a re-issue after a
    revocation gets the next one, so the revoked certificate's CN can be left out of the ACL)."""

    role: Role
    swarm: str
    agent: int | None = None
    agents: tuple[int, int] | None = None
    name: str | None = None
    generation: int = 1

    @property
    def principal(self) -> str:
        """``agent-3``, ``agents-1-20``, ``operator-alice``, ``world`` …: the CN without generation and swarm."""
        if self.role in (Role.AGENT, Role.GATEWAY):
            return f"{self.role.value}-{self.agent}"
        if self.role is Role.HOST:
            assert self.agents is not None
            return f"agents-{self.agents[0]}-{self.agents[1]}"
        if self.role is Role.OPERATOR:
            return f"operator-{self.name}"
        return self.role.value

    @property
    def common_name(self) -> str:
        """The certificate's CN: ``<principal>[.v<generation>].<swarm>``."""
        generation = f".v{self.generation}" if self.generation > 1 else ""
        return f"{self.principal}{generation}.{self.swarm}"

    def agent_ids(self) -> range:
        """The agent ids whose keys this identity publishes as an agent (empty for other roles)."""
        if self.role is Role.AGENT:
            assert self.agent is not None
            return range(self.agent, self.agent + 1)
        if self.role is Role.HOST:
            assert self.agents is not None
            return range(self.agents[0], self.agents[1] + 1)
        return range(0)


def _agent_id(value: object, what: str) -> int:
    if isinstance(value, bool):
        raise ConfigError(f"{what} {value!r} must be an agent id in 1..{MAX_AGENT_ID}", field=what)
    if isinstance(value, str):
        if re.fullmatch(_ID, value) is None:
            raise ConfigError(f"{what} {value!r} must be a canonical decimal in 1..{MAX_AGENT_ID}", field=what)
        value = int(value)
    if not isinstance(value, int) or not 1 <= value <= MAX_AGENT_ID:
        raise ConfigError(f"{what} {value!r} must be an agent id in 1..{MAX_AGENT_ID}", field=what)
    return value


def make_identity(role: str | Role, swarm: str, ident: str | int | None = None, *, generation: int = 1) -> Identity:
    """The identity of ``role`` in ``swarm``: ``ident`` is the agent id (agent, gateway), ``"lo-hi"``
    (agents), the operator's name (operator), or None (reference, world, recorder, router).

    Raises :class:`~swarm.errors.ConfigError` naming what is wrong (as ``swarm keys issue`` reports it).
    """
    try:
        role = Role(role)
    except ValueError:
        raise ConfigError(f"role {role!r} must be one of {', '.join(r.value for r in Role)}", field="role") from None
    validate_swarm_name(swarm)
    if isinstance(generation, bool) or not isinstance(generation, int) or not 1 <= generation <= 999_999_999:
        raise ConfigError(f"generation {generation!r} must be an int in 1..999999999", field="generation")
    if role in SINGLETONS:
        if ident is not None:
            raise ConfigError(f"{role.value} takes no id or name (got {ident!r})", field="id")
        identity = Identity(role, swarm, generation=generation)
    elif role in (Role.AGENT, Role.GATEWAY):
        identity = Identity(role, swarm, agent=_agent_id(ident, f"{role.value} id"), generation=generation)
    elif role is Role.HOST:
        parts = str(ident).split("-") if ident is not None else []
        if len(parts) != 2:
            raise ConfigError(f"agents takes a range lo-hi of agent ids, got {ident!r}", field="ids")
        lo, hi = (_agent_id(p, "agents ids") for p in parts)
        if lo > hi:
            raise ConfigError(f"agents range {ident!r} is empty (lo > hi)", field="ids")
        identity = Identity(role, swarm, agents=(lo, hi), generation=generation)
    else:
        if not isinstance(ident, str) or _NAME.fullmatch(ident) is None:
            raise ConfigError(f"operator name {ident!r} must be 1-32 of [a-z0-9_-], starting with a letter or digit",
                              field="name")
        identity = Identity(role, swarm, name=ident, generation=generation)
    cn = identity.common_name
    if len(cn) > MAX_COMMON_NAME:
        raise ConfigError(f"common name {cn!r} is {len(cn)} characters, more than X.509's {MAX_COMMON_NAME}: "
                          "use a shorter swarm or operator name", field="swarm.name")
    return identity


def parse_common_name(cn: str, swarm: str | None = None) -> Identity:
    """A certificate's CN → :class:`Identity` (the grammar in the module docstring), exactly.

    ``swarm``: if given, the CN must belong to that swarm. Raises :class:`~swarm.errors.ConfigError`
    (field ``cn``) for anything else: an unknown role, a non-canonical id, an id out of range, a
    generation of 0 or 1 written out, an empty or invalid swarm, more than 64 characters.
    """
    if not isinstance(cn, str) or not cn.isascii() or len(cn) > MAX_COMMON_NAME:
        raise ConfigError(f"common name {cn!r} must be ASCII of at most {MAX_COMMON_NAME} characters", field="cn")
    parts = cn.split(".")
    if len(parts) not in (2, 3):
        raise ConfigError(f"common name {cn!r} must be <principal>[.v<generation>].<swarm>", field="cn")
    principal, swarm_part = parts[0], parts[-1]
    generation = 1
    if len(parts) == 3:
        m = _GENERATION.fullmatch(parts[1])
        if m is None or int(m["g"]) < 2:
            raise ConfigError(f"common name {cn!r}: generation {parts[1]!r} must be v2, v3, …", field="cn")
        generation = int(m["g"])
    try:
        validate_swarm_name(swarm_part)
    except ConfigError:
        raise ConfigError(f"common name {cn!r}: {swarm_part!r} is not a swarm name", field="cn") from None
    if swarm is not None and swarm_part != swarm:
        raise ConfigError(f"common name {cn!r} belongs to swarm {swarm_part!r}, not {swarm!r}", field="cn")
    m = _PRINCIPAL.fullmatch(principal)
    if m is None:
        raise ConfigError(f"common name {cn!r}: {principal!r} is not agent-K, agents-LO-HI, gateway-K, operator-NAME, "
                          "reference, world, recorder or router", field="cn")
    try:
        if m["single"]:
            identity = make_identity(m["single"], swarm_part, generation=generation)
        elif m["role"]:
            identity = make_identity(m["role"], swarm_part, m["id"], generation=generation)
        elif m["lo"]:
            identity = make_identity(Role.HOST, swarm_part, f"{m['lo']}-{m['hi']}", generation=generation)
        else:
            identity = make_identity(Role.OPERATOR, swarm_part, m["name"], generation=generation)
    except ConfigError as exc:
        raise ConfigError(f"common name {cn!r}: {str(exc).split(' (at ')[0]}", field="cn") from None
    assert identity.common_name == cn
    return identity
