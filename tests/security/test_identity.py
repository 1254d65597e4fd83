"""The certificate common-name grammar: every role round-trips, anything else is refused."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarm.errors import ConfigError
from swarm.security.identity import Identity, Role, make_identity, parse_common_name


@pytest.mark.parametrize(
    ("cn", "identity"),
    [
        ("agent-3.rovers5", Identity(Role.AGENT, "rovers5", agent=3)),
        ("agent-100000.s", Identity(Role.AGENT, "s", agent=100000)),
        ("agents-1-20.bench", Identity(Role.HOST, "bench", agents=(1, 20))),
        ("gateway-7.rovers5", Identity(Role.GATEWAY, "rovers5", agent=7)),
        ("operator-alice.rovers5", Identity(Role.OPERATOR, "rovers5", name="alice")),
        ("operator-ground_station-2.rovers5", Identity(Role.OPERATOR, "rovers5", name="ground_station-2")),
        ("reference.rovers5", Identity(Role.REFERENCE, "rovers5")),
        ("world.rovers5", Identity(Role.WORLD, "rovers5")),
        ("recorder.rovers5", Identity(Role.RECORDER, "rovers5")),
        ("router.rovers5", Identity(Role.ROUTER, "rovers5")),
        ("agent-3.v2.rovers5", Identity(Role.AGENT, "rovers5", agent=3, generation=2)),
        ("agent-3.v2", Identity(Role.AGENT, "v2", agent=3)),  # the last part is always the swarm
        ("world.v12.v2", Identity(Role.WORLD, "v2", generation=12)),
    ],
)
def test_each_role_parses_and_round_trips(cn: str, identity: Identity) -> None:
    assert parse_common_name(cn) == identity
    assert identity.common_name == cn


@pytest.mark.parametrize(
    "cn",
    [
        "", "rovers5", "agent.rovers5", "agent-.rovers5", "agent-03.rovers5", "agent-0.rovers5", "agent-+3.rovers5",
        "agent-100001.rovers5", "agent--3.rovers5", "Agent-3.rovers5", "agent-3", "agent-3.", ".rovers5",
        "agent-3..rovers5", "agent-3.v1.rovers5", "agent-3.v0.rovers5", "agent-3.v02.rovers5", "agent-3.x2.rovers5",
        "agent-3.v2.v3.rovers5", "agents-5-2.rovers5", "agents-1.rovers5", "agents-1-2-3.rovers5", "gateway-0.rovers5",
        "operator-.rovers5", "operator-Alice.rovers5", "operator-al ice.rovers5", "operator-a.b.rovers5",
        "admin.rovers5", "reference-1.rovers5", "agent-3.rovers/5", "agent-3.rovers*", "agent-3.-rovers",
        "agent-٣.rovers5", "agent-3.rovers5\n", "world.r" + "x" * 60, "agent-3.rövers",
    ],
)
def test_anything_else_is_refused(cn: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_common_name(cn)
    assert info.value.field == "cn"


def test_a_common_name_of_another_swarm_is_refused_when_the_swarm_is_known() -> None:
    assert parse_common_name("agent-3.a", "a").agent == 3
    with pytest.raises(ConfigError, match="belongs to swarm 'b'"):
        parse_common_name("agent-3.b", "a")


@pytest.mark.parametrize(
    ("role", "ident", "match"),
    [
        ("pilot", None, "role"), ("agent", None, "agent id"), ("agent", 0, "agent id"), ("agent", True, "agent id"),
        ("agent", "3a", "canonical"), ("agents", "3", "range"), ("agents", "4-3", "empty"), ("world", 3, "takes no id"),
        ("operator", "Bob", "operator name"), ("operator", None, "operator name"),
    ],
)
def test_make_identity_names_what_is_wrong(role: str, ident: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        make_identity(role, "rovers5", ident)


def test_a_common_name_longer_than_x509_allows_is_refused_at_issue() -> None:
    with pytest.raises(ConfigError, match=r"more than X\.509's 64"):
        make_identity("operator", "s" * 60, "alice")


@given(
    role=st.sampled_from(list(Role)),
    k=st.integers(1, 100000),
    span=st.integers(0, 50),
    name=st.from_regex(r"[a-z0-9][a-z0-9_-]{0,9}", fullmatch=True),
    swarm=st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_-]{0,19}", fullmatch=True),
    generation=st.integers(1, 10**6),
)
def test_every_identity_round_trips_through_its_common_name(role, k, span, name, swarm, generation) -> None:
    ident = {Role.AGENT: k, Role.GATEWAY: k, Role.HOST: f"{k}-{min(k + span, 100000)}", Role.OPERATOR: name}.get(role)
    identity = make_identity(role, swarm, ident, generation=generation)
    assert parse_common_name(identity.common_name, swarm) == identity
