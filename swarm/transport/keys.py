"""Key expressions of one swarm, built and parsed in one place.

Every key lives under ``swarm/<name>/``:

| key (after ``swarm/<name>/``)      | kind        | publisher → subscribers               | message        |
|------------------------------------|-------------|---------------------------------------|----------------|
| ``agent/<k>/state``                | state       | agent k → its neighbours              | AgentState     |
| ``cell/<cx>/<cy>/agent/<k>/state`` | state       | agent k → agents whose range reaches  | AgentState     |
| ``agent/<k>/cmd``                  | cmd         | agent k → plant / gateway             | Command        |
| ``agent/<k>/pose``                 | pose        | plant / gateway → agent k, recorder   | Pose           |
| ``agent/<k>/sensing``              | sensing     | plant / gateway → agent k             | Sensing        |
| ``agent/<k>/status``               | status      | agent k → launcher / recorder         | Status         |
| ``proc/<name>/status``             | proc_status | world, reference, launcher → recorder | Status         |
| ``reference/state``                | reference   | agent 0 → pinned agents               | ReferenceState |
| ``reference/reshape/<operator>``   | reshape     | operator → agent 0, recorder          | Reshape        |
| ``alive/agent/<k>``                | alive       | liveliness token of agent k           | (none)         |
| ``host/<lo>-<hi>/sensing``         | host_sensing | world → the host of agents lo..hi    | SensingBatch   |
| ``host/<lo>-<hi>/cmd``             | host_cmd    | the host of agents lo..hi → world, recorder | CommandBatch |

Agent ids are canonical decimals (``0`` … ``100000``, no sign, no leading zeros), so one agent has
exactly one key. An operator's reshapes go on its own key (``<operator>``: :data:`OPERATOR_NAME`,
the NAME of its certificate ``operator-NAME``), so with security on the router's access control,
which lets operator NAME put only there, makes the key name the authenticated issuer
(docs/security.md); the message's ``issued_by`` must equal it. Cell coordinates are signed
canonical decimals. An incoming key that does not match this table exactly raises
:class:`~swarm.errors.MessageError` with reason ``"key"``.

A host (``swarm agents --ids LO-HI``) is named by its range ``<lo>-<hi>`` (canonical decimals,
1 ≤ lo ≤ hi), the ``LO-HI`` of its certificate ``agents-LO-HI``: its batches carry one Sensing or
Command per hosted agent (docs/protocol.md, "The host link").

Cells (:func:`cell_of`, :func:`cells_within`) tile the shared world plane (the simulator's world
frame; on rovers a local ENU frame around a common origin, from GNSS) into squares of side
``cell_size_m``. They are a routing aid only: an agent publishes its state on the key of its own
cell and subscribes to the cells its sensing range reaches, so the router forwards it only what can
matter. The control laws never see cell coordinates.
"""

from __future__ import annotations

import math
import re
from enum import StrEnum
from typing import NamedTuple

from swarm.errors import ConfigError, MessageError

MAX_AGENT_ID = 100_000
"""Largest agent id a key (or a message) may carry; agent 0 is the reference."""

MAX_CELLS = 4096
"""Most cells :func:`cells_within` returns; a radius that needs more is a configuration error."""

_SWARM_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
_PROC_NAME = _SWARM_NAME
OPERATOR_NAME = re.compile(r"[a-z0-9][a-z0-9_-]{0,31}")
"""An operator's name: in its reshape key and its certificate's CN (``operator-NAME``)."""


class Kind(StrEnum):
    """What a key carries (the ``kind`` of :class:`ParsedKey`)."""

    STATE = "state"
    CMD = "cmd"
    POSE = "pose"
    SENSING = "sensing"
    STATUS = "status"
    PROC_STATUS = "proc_status"
    REFERENCE = "reference"
    RESHAPE = "reshape"
    ALIVE = "alive"
    HOST_SENSING = "host_sensing"
    HOST_CMD = "host_cmd"


_AGENT_KINDS = {
    "state": Kind.STATE,
    "cmd": Kind.CMD,
    "pose": Kind.POSE,
    "sensing": Kind.SENSING,
    "status": Kind.STATUS,
}


class ParsedKey(NamedTuple):
    """An incoming key taken apart: ``agent`` is the id in the key (None for reference/proc keys),
    ``cell`` the ``(cx, cy)`` of a cell-variant state key, ``name`` the process of a proc key or the
    operator of a reshape key."""

    kind: Kind
    agent: int | None
    cell: tuple[int, int] | None = None
    name: str | None = None


def host_name(lo: int, hi: int) -> str:
    """The name ``<lo>-<hi>`` of the host of agents lo..hi (1 ≤ lo ≤ hi ≤ :data:`MAX_AGENT_ID`)."""
    for k in (lo, hi):
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= MAX_AGENT_ID:
            raise ConfigError(f"host range {lo!r}-{hi!r}: ids must be ints in 1..{MAX_AGENT_ID}", field="host")
    if hi < lo:
        raise ConfigError(f"host range {lo}-{hi} ends before it starts", field="host")
    return f"{lo}-{hi}"


def host_range(name: str) -> tuple[int, int] | None:
    """``"<lo>-<hi>"`` (canonical decimals, 1 ≤ lo ≤ hi ≤ :data:`MAX_AGENT_ID`) → (lo, hi), else None."""
    lo_s, sep, hi_s = name.partition("-")
    if not sep:
        return None
    lo, hi = _parse_id(lo_s), _parse_id(hi_s)
    if lo is None or hi is None or not 1 <= lo <= hi <= MAX_AGENT_ID:
        return None
    return lo, hi


def validate_swarm_name(name: str) -> str:
    """Return ``name`` if it is a safe swarm name (1-64 of ``[A-Za-z0-9_-]``, first alphanumeric).

    Raises :class:`~swarm.errors.ConfigError`: anything else could inject key-expression syntax
    (``/``, ``*``, ``$``, ``?``, ``#``) into every key of the swarm.
    """
    if not isinstance(name, str) or _SWARM_NAME.fullmatch(name) is None:
        raise ConfigError(
            f"swarm name {name!r} must be 1-64 characters of [A-Za-z0-9_-] starting with a letter or digit",
            field="swarm.name",
        )
    return name


def validate_operator_name(name: str) -> str:
    """Return ``name`` if it is an operator's name (:data:`OPERATOR_NAME`: 1-32 of ``[a-z0-9_-]``,
    first a letter or digit); else :class:`~swarm.errors.ConfigError`."""
    if not isinstance(name, str) or OPERATOR_NAME.fullmatch(name) is None:
        raise ConfigError(f"operator name {name!r} must be 1-32 of [a-z0-9_-], starting with a letter or digit",
                          field="operator")
    return name


def _check_agent(k: int) -> int:
    if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k <= MAX_AGENT_ID:
        raise ConfigError(f"agent id {k!r} must be an int in 0..{MAX_AGENT_ID}", field="agent")
    return k


def _check_cell(cell: tuple[int, int]) -> tuple[int, int]:
    cx, cy = cell
    for c in (cx, cy):
        if isinstance(c, bool) or not isinstance(c, int):
            raise ConfigError(f"cell coordinates {cell!r} must be ints", field="cell")
    return cx, cy


def _parse_id(text: str, *, signed: bool = False) -> int | None:
    """Canonical decimal → int, or None (no '+', no leading zeros, no '-0', ASCII digits only)."""
    body = text[1:] if signed and text.startswith("-") else text
    if not body or not body.isascii() or not body.isdigit():
        return None
    if len(body) > 1 and body[0] == "0":
        return None
    if body != text and body == "0":
        return None
    return int(text)


def cell_of(x: float, y: float, cell_size_m: float) -> tuple[int, int]:
    """The cell ``(⌊x/s⌋, ⌊y/s⌋)`` holding the world-frame point (x, y) m, s = ``cell_size_m``."""
    s = _check_cell_size(cell_size_m)
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ConfigError(f"position ({x!r}, {y!r}) must be finite", field="position")
    return math.floor(x / s), math.floor(y / s)


def cells_within(x: float, y: float, radius_m: float, cell_size_m: float) -> list[tuple[int, int]]:
    """Every cell whose square comes within ``radius_m`` of the world-frame point (x, y), sorted.

    A cell [cx·s, (cx+1)·s) × [cy·s, (cy+1)·s) is included when the closest point of its square
    is at distance ≤ ``radius_m`` from (x, y); the cell holding (x, y) is always included.
    """
    s = _check_cell_size(cell_size_m)
    if not (math.isfinite(radius_m) and radius_m >= 0.0):
        raise ConfigError(f"radius {radius_m!r} m must be finite and >= 0", field="radius_m")
    cell_of(x, y, s)  # validates x, y
    lo_x, hi_x = math.floor((x - radius_m) / s), math.floor((x + radius_m) / s)
    lo_y, hi_y = math.floor((y - radius_m) / s), math.floor((y + radius_m) / s)
    if (hi_x - lo_x + 1) * (hi_y - lo_y + 1) > MAX_CELLS:
        raise ConfigError(
            f"radius {radius_m} m over cells of {s} m spans more than {MAX_CELLS} cells; use larger cells",
            field="cell_size_m",
        )
    r2 = radius_m * radius_m
    cells = []
    for cx in range(lo_x, hi_x + 1):
        dx = max(cx * s - x, 0.0, x - (cx + 1) * s)
        for cy in range(lo_y, hi_y + 1):
            dy = max(cy * s - y, 0.0, y - (cy + 1) * s)
            if dx * dx + dy * dy <= r2:
                cells.append((cx, cy))
    return cells


def _check_cell_size(cell_size_m: float) -> float:
    if not (isinstance(cell_size_m, int | float) and math.isfinite(cell_size_m) and cell_size_m > 0.0):
        raise ConfigError(f"cell size {cell_size_m!r} m must be finite and > 0", field="cell_size_m")
    return float(cell_size_m)


class SwarmKeys:
    """Builds and parses the keys of the swarm ``name`` (validated by :func:`validate_swarm_name`).

    Builders take agent ids as ints in 0..:data:`MAX_AGENT_ID` and raise
    :class:`~swarm.errors.ConfigError` otherwise; :meth:`parse` is for keys received from the
    network and raises :class:`~swarm.errors.MessageError` (reason ``"key"``).
    """

    __slots__ = ("_n_prefix", "name", "prefix")

    def __init__(self, name: str) -> None:
        self.name = validate_swarm_name(name)
        self.prefix = f"swarm/{name}/"
        self._n_prefix = len(self.prefix)

    def __repr__(self) -> str:
        return f"SwarmKeys({self.name!r})"

    # ---- keys of one agent -------------------------------------------------------------------------
    def state(self, k: int) -> str:
        """``swarm/<name>/agent/<k>/state``: AgentState of agent k for its neighbours."""
        return f"{self.prefix}agent/{_check_agent(k)}/state"

    def cell_state(self, k: int, cell: tuple[int, int]) -> str:
        """``swarm/<name>/cell/<cx>/<cy>/agent/<k>/state``: the same AgentState, routed by cell."""
        cx, cy = _check_cell(cell)
        return f"{self.prefix}cell/{cx}/{cy}/agent/{_check_agent(k)}/state"

    def cmd(self, k: int) -> str:
        """``swarm/<name>/agent/<k>/cmd``: Command (v, ω) of agent k to its plant or gateway."""
        return f"{self.prefix}agent/{_check_agent(k)}/cmd"

    def pose(self, k: int) -> str:
        """``swarm/<name>/agent/<k>/pose``: world-frame Pose of agent k from the plant or gateway."""
        return f"{self.prefix}agent/{_check_agent(k)}/pose"

    def sensing(self, k: int) -> str:
        """``swarm/<name>/agent/<k>/sensing``: Sensing of agent k (its own frame) from the plant."""
        return f"{self.prefix}agent/{_check_agent(k)}/sensing"

    def status(self, k: int) -> str:
        """``swarm/<name>/agent/<k>/status``: Status of agent k's process."""
        return f"{self.prefix}agent/{_check_agent(k)}/status"

    def proc_status(self, proc: str) -> str:
        """``swarm/<name>/proc/<proc>/status``: Status of a non-agent process (world, launcher…)."""
        if not isinstance(proc, str) or _PROC_NAME.fullmatch(proc) is None:
            raise ConfigError(f"process name {proc!r} must be 1-64 of [A-Za-z0-9_-]", field="proc")
        return f"{self.prefix}proc/{proc}/status"

    def alive(self, k: int) -> str:
        """``swarm/<name>/alive/agent/<k>``: liveliness token of agent k's process."""
        return f"{self.prefix}alive/agent/{_check_agent(k)}"

    # ---- keys of one host (swarm agents --ids LO-HI) ---------------------------------------------------
    def host_sensing(self, lo: int, hi: int) -> str:
        """``swarm/<name>/host/<lo>-<hi>/sensing``: one SensingBatch per world sensing step for the host of lo..hi."""
        return f"{self.prefix}host/{host_name(lo, hi)}/sensing"

    def host_cmd(self, lo: int, hi: int) -> str:
        """``swarm/<name>/host/<lo>-<hi>/cmd``: one CommandBatch per round (step) of the host of lo..hi."""
        return f"{self.prefix}host/{host_name(lo, hi)}/cmd"

    def all_host_cmds(self) -> str:
        """``swarm/<name>/host/*/cmd``: every host's command batches (world, recorder)."""
        return f"{self.prefix}host/*/cmd"

    # ---- singletons ----------------------------------------------------------------------------------
    def reference_state(self) -> str:
        """``swarm/<name>/reference/state``: ReferenceState of agent 0."""
        return f"{self.prefix}reference/state"

    def reshape(self, operator: str) -> str:
        """``swarm/<name>/reference/reshape/<operator>``: the Reshape commands of one operator."""
        return f"{self.prefix}reference/reshape/{validate_operator_name(operator)}"

    def all_reshapes(self) -> str:
        """``swarm/<name>/reference/reshape/*``: every operator's reshapes (agent 0, the recorder)."""
        return f"{self.prefix}reference/reshape/*"

    # ---- wildcard subscriptions ----------------------------------------------------------------------
    def all_states(self) -> str:
        """``swarm/<name>/agent/*/state``: every agent's state (one wildcard subscriber per process)."""
        return f"{self.prefix}agent/*/state"

    def cell_states(self, cell: tuple[int, int]) -> str:
        """``swarm/<name>/cell/<cx>/<cy>/agent/*/state``: every state published in one cell."""
        cx, cy = _check_cell(cell)
        return f"{self.prefix}cell/{cx}/{cy}/agent/*/state"

    def cell_states_within(self, x: float, y: float, radius_m: float, cell_size_m: float) -> list[str]:
        """One :meth:`cell_states` key per cell of :func:`cells_within` (world-frame x, y in m)."""
        return [self.cell_states(c) for c in cells_within(x, y, radius_m, cell_size_m)]

    def all_cell_states(self) -> str:
        """``swarm/<name>/cell/*/*/agent/*/state``: every cell-routed state (recorder)."""
        return f"{self.prefix}cell/*/*/agent/*/state"

    def all_of_kind(self, kind: Kind) -> str:
        """``swarm/<name>/agent/*/<kind>`` for an agent kind (state, cmd, pose, sensing, status)."""
        if kind not in _AGENT_KINDS.values():
            raise ConfigError(f"{kind!r} is not a per-agent key kind", field="kind")
        return f"{self.prefix}agent/*/{kind.value}"

    def all_alive(self) -> str:
        """``swarm/<name>/alive/agent/*``: liveliness of every agent."""
        return f"{self.prefix}alive/agent/*"

    def everything(self) -> str:
        """``swarm/<name>/**``: every key of the swarm (recorder)."""
        return f"{self.prefix}**"

    # ---- parsing ---------------------------------------------------------------------------------------
    def parse(self, key: str) -> ParsedKey:
        """Take an incoming key apart; raise MessageError("key") unless it matches the table exactly."""
        if not key.startswith(self.prefix):
            raise MessageError("key", f"{key!r} is not under {self.prefix!r}")
        parts = key[self._n_prefix :].split("/")
        n = len(parts)
        head = parts[0]
        if head == "agent" and n == 3:
            kind = _AGENT_KINDS.get(parts[2])
            k = _parse_id(parts[1])
            if kind is not None and k is not None and k <= MAX_AGENT_ID:
                return ParsedKey(kind, k)
        elif head == "cell" and n == 6 and parts[3] == "agent" and parts[5] == "state":
            cx = _parse_id(parts[1], signed=True)
            cy = _parse_id(parts[2], signed=True)
            k = _parse_id(parts[4])
            if cx is not None and cy is not None and k is not None and k <= MAX_AGENT_ID:
                return ParsedKey(Kind.STATE, k, (cx, cy))
        elif head == "reference" and n == 2 and parts[1] == "state":
            return ParsedKey(Kind.REFERENCE, None)
        elif head == "reference" and n == 3 and parts[1] == "reshape" and OPERATOR_NAME.fullmatch(parts[2]):
            return ParsedKey(Kind.RESHAPE, None, name=parts[2])
        elif head == "alive" and n == 3 and parts[1] == "agent":
            k = _parse_id(parts[2])
            if k is not None and k <= MAX_AGENT_ID:
                return ParsedKey(Kind.ALIVE, k)
        elif head == "host" and n == 3 and parts[2] in ("sensing", "cmd") and host_range(parts[1]) is not None:
            return ParsedKey(Kind.HOST_SENSING if parts[2] == "sensing" else Kind.HOST_CMD, None, name=parts[1])
        elif head == "proc" and n == 3 and parts[2] == "status" and _PROC_NAME.fullmatch(parts[1]):
            return ParsedKey(Kind.PROC_STATUS, None, name=parts[1])
        raise MessageError("key", f"malformed key {key!r}")
