"""Key scheme: builders and parse round trips, rejections, swarm names, spatial cells."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.errors import ConfigError, MessageError
from swarm.transport.keys import (
    MAX_AGENT_ID,
    Kind,
    ParsedKey,
    SwarmKeys,
    cell_of,
    cells_within,
    validate_swarm_name,
)

KEYS = SwarmKeys("demo-1")
agent_ids = st.integers(min_value=0, max_value=MAX_AGENT_ID)
cells = st.tuples(st.integers(-(10**6), 10**6), st.integers(-(10**6), 10**6))


def test_hand_built_keys() -> None:
    assert KEYS.state(3) == "swarm/demo-1/agent/3/state"
    assert KEYS.cmd(3) == "swarm/demo-1/agent/3/cmd"
    assert KEYS.pose(3) == "swarm/demo-1/agent/3/pose"
    assert KEYS.sensing(3) == "swarm/demo-1/agent/3/sensing"
    assert KEYS.status(3) == "swarm/demo-1/agent/3/status"
    assert KEYS.alive(3) == "swarm/demo-1/alive/agent/3"
    assert KEYS.cell_state(3, (-2, 5)) == "swarm/demo-1/cell/-2/5/agent/3/state"
    assert KEYS.reference_state() == "swarm/demo-1/reference/state"
    assert KEYS.reshape("alice") == "swarm/demo-1/reference/reshape/alice"
    assert KEYS.all_reshapes() == "swarm/demo-1/reference/reshape/*"
    assert KEYS.proc_status("world") == "swarm/demo-1/proc/world/status"
    assert KEYS.all_states() == "swarm/demo-1/agent/*/state"
    assert KEYS.all_of_kind(Kind.CMD) == "swarm/demo-1/agent/*/cmd"
    assert KEYS.cell_states((0, -1)) == "swarm/demo-1/cell/0/-1/agent/*/state"
    assert KEYS.all_cell_states() == "swarm/demo-1/cell/*/*/agent/*/state"
    assert KEYS.all_alive() == "swarm/demo-1/alive/agent/*"
    assert KEYS.everything() == "swarm/demo-1/**"


@given(k=agent_ids)
def test_agent_keys_round_trip(k: int) -> None:
    assert KEYS.parse(KEYS.state(k)) == ParsedKey(Kind.STATE, k)
    assert KEYS.parse(KEYS.cmd(k)) == ParsedKey(Kind.CMD, k)
    assert KEYS.parse(KEYS.pose(k)) == ParsedKey(Kind.POSE, k)
    assert KEYS.parse(KEYS.sensing(k)) == ParsedKey(Kind.SENSING, k)
    assert KEYS.parse(KEYS.status(k)) == ParsedKey(Kind.STATUS, k)
    assert KEYS.parse(KEYS.alive(k)) == ParsedKey(Kind.ALIVE, k)


@given(k=agent_ids, cell=cells)
def test_cell_state_keys_round_trip(k: int, cell: tuple[int, int]) -> None:
    assert KEYS.parse(KEYS.cell_state(k, cell)) == ParsedKey(Kind.STATE, k, cell)


def test_singleton_keys_round_trip() -> None:
    assert KEYS.parse(KEYS.reference_state()) == ParsedKey(Kind.REFERENCE, None)
    assert KEYS.parse(KEYS.reshape("alice")) == ParsedKey(Kind.RESHAPE, None, name="alice")
    assert KEYS.parse(KEYS.reshape("cli")) == ParsedKey(Kind.RESHAPE, None, name="cli")
    assert KEYS.parse(KEYS.proc_status("launcher")) == ParsedKey(Kind.PROC_STATUS, None, name="launcher")


@pytest.mark.parametrize(
    "key",
    [
        "swarm/other/agent/3/state",  # another swarm
        "swarm/demo-1x/agent/3/state",
        "swarm/demo-1/agent/03/state",  # not canonical: two keys for one agent
        "swarm/demo-1/agent/+3/state",
        "swarm/demo-1/agent/-3/state",
        "swarm/demo-1/agent/ 3/state",
        "swarm/demo-1/agent/3.0/state",
        "swarm/demo-1/agent/\u0663/state",  # an Arabic-Indic digit: str.isdigit() is True
        f"swarm/demo-1/agent/{MAX_AGENT_ID + 1}/state",
        "swarm/demo-1/agent/3/velocity",  # unknown kind
        "swarm/demo-1/agent/3/state/extra",
        "swarm/demo-1/agent/*/state",  # wildcards never arrive on samples
        "swarm/demo-1/agent//state",
        "swarm/demo-1/agent/3",
        "swarm/demo-1/cell/1/2/agent/3/cmd",
        "swarm/demo-1/cell/01/2/agent/3/state",
        "swarm/demo-1/cell/-0/2/agent/3/state",
        "swarm/demo-1/cell/1/agent/3/state",
        "swarm/demo-1/reference/other",
        "swarm/demo-1/reference",
        "swarm/demo-1/reference/reshape",  # a reshape names its operator
        "swarm/demo-1/reference/reshape/Alice",  # not an operator name (nor a certificate's)
        "swarm/demo-1/reference/reshape/-x",
        "swarm/demo-1/reference/reshape/" + "a" * 33,
        "swarm/demo-1/reference/reshape/alice/extra",
        "swarm/demo-1/alive/agent/x",
        "swarm/demo-1/alive/3",
        "swarm/demo-1/proc/bad$name/status",
        "swarm/demo-1/",
        "",
    ],
)
def test_malformed_keys_are_rejected(key: str) -> None:
    with pytest.raises(MessageError, match=r"^key") as info:
        KEYS.parse(key)
    assert info.value.reason == "key"


@pytest.mark.parametrize("name", ["a", "demo", "Swarm_2", "x-y-z", "a" * 64])
def test_valid_swarm_names(name: str) -> None:
    assert validate_swarm_name(name) == name


@pytest.mark.parametrize("name", ["", "-lead", "_lead", "a/b", "a*", "a$b", "a?", "a#", "a b", "é", "a" * 65, 3])
def test_unsafe_swarm_names_are_rejected(name: object) -> None:
    with pytest.raises(ConfigError, match="swarm name"):
        SwarmKeys(name)  # type: ignore[arg-type]


@pytest.mark.parametrize("k", [-1, MAX_AGENT_ID + 1, True, "3", 2.0])
def test_builders_reject_bad_agent_ids(k: object) -> None:
    with pytest.raises(ConfigError, match="agent id"):
        KEYS.state(k)  # type: ignore[arg-type]


def test_builders_reject_bad_cells_and_names() -> None:
    with pytest.raises(ConfigError, match="cell"):
        KEYS.cell_state(1, (0.5, 1))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="process name"):
        KEYS.proc_status("a/b")
    with pytest.raises(ConfigError, match="per-agent"):
        KEYS.all_of_kind(Kind.RESHAPE)
    for name in ("", "Alice", "a*", "a/b", "$x", "a" * 33, None):
        with pytest.raises(ConfigError, match="operator name"):
            KEYS.reshape(name)  # type: ignore[arg-type]


def test_cell_of_hand_worked() -> None:
    assert cell_of(2.5, -0.1, 1.0) == (2, -1)
    assert cell_of(0.0, 0.0, 10.0) == (0, 0)
    assert cell_of(-10.0, 9.999, 10.0) == (-1, 0)
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ConfigError, match="cell size"):
            cell_of(0.0, 0.0, bad)
    with pytest.raises(ConfigError, match="finite"):
        cell_of(math.nan, 0.0, 1.0)


def test_cells_within_hand_worked() -> None:
    # (5, 5) is the centre of cell (0, 0) of side 10: its edge neighbours are 5 m away, its corner
    # neighbours 5·√2 ≈ 7.07 m away.
    assert cells_within(5.0, 5.0, 4.0, 10.0) == [(0, 0)]
    assert cells_within(5.0, 5.0, 6.0, 10.0) == [(-1, 0), (0, -1), (0, 0), (0, 1), (1, 0)]
    assert cells_within(5.0, 5.0, 7.5, 10.0) == [(cx, cy) for cx in (-1, 0, 1) for cy in (-1, 0, 1)]
    # Near a corner the reach is lopsided: (9, 9) with radius 2 touches the 3 cells beyond it.
    assert cells_within(9.0, 9.0, 2.0, 10.0) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    with pytest.raises(ConfigError, match="radius"):
        cells_within(0.0, 0.0, -1.0, 1.0)
    with pytest.raises(ConfigError, match="more than"):
        cells_within(0.0, 0.0, 1e6, 1.0)


@settings(max_examples=200)
@given(
    x=st.floats(-1e4, 1e4),
    y=st.floats(-1e4, 1e4),
    radius=st.floats(0.0, 50.0),
    size=st.floats(2.0, 40.0),
    bearing=st.floats(0.0, 2 * math.pi),
    fraction=st.floats(0.0, 1.0),
)
def test_cells_within_cover_the_disc_and_only_it(
    x: float, y: float, radius: float, size: float, bearing: float, fraction: float
) -> None:
    def distance_to(cell: tuple[int, int]) -> float:
        cx, cy = cell
        dx = max(cx * size - x, 0.0, x - (cx + 1) * size)
        dy = max(cy * size - y, 0.0, y - (cy + 1) * size)
        return math.hypot(dx, dy)

    found = cells_within(x, y, radius, size)
    assert found == sorted(set(found))
    assert cell_of(x, y, size) in found
    # Any point of the disc lies in a returned cell (an agent in range publishes on one of them);
    # only a point within rounding of the circle may land in a cell just beyond it.
    px, py = x + fraction * radius * math.cos(bearing), y + fraction * radius * math.sin(bearing)
    own = cell_of(px, py, size)
    assert own in found or distance_to(own) > radius - 1e-6
    # Every returned cell really comes within the radius (no useless subscriptions).
    assert all(distance_to(cell) <= radius + 1e-9 for cell in found)


def test_cell_subscriptions_parse_back() -> None:
    for key in KEYS.cell_states_within(5.0, 5.0, 6.0, 10.0):
        concrete = key.replace("*", "7")
        parsed = KEYS.parse(concrete)
        assert parsed.kind is Kind.STATE and parsed.agent == 7 and parsed.cell is not None
