"""Wire messages: versioned msgspec Structs, msgpack-encoded, one tag namespace (field ``type``).

| tag       | struct               | encoding | key                                    | rate      |
|-----------|----------------------|----------|----------------------------------------|-----------|
| state     | :class:`AgentState`  | array    | ``agent/<k>/state`` (or cell variant)  | tick rate |
| reference | :class:`ReferenceState` | array | ``reference/state``                    | tick rate |
| sensing   | :class:`Sensing`     | array    | ``agent/<k>/sensing``                  | tick rate |
| command   | :class:`Command`     | array    | ``agent/<k>/cmd``                      | tick rate |
| pose      | :class:`Pose`        | array    | ``agent/<k>/pose``                     | tick rate |
| reshape   | :class:`Reshape`     | map      | ``reference/reshape/<operator>``       | rare      |
| status    | :class:`Status`      | map      | ``agent/<k>/status``, ``proc/<p>/status`` | ~1 Hz  |
| sensing_batch | :class:`SensingBatch` | array | ``host/<lo>-<hi>/sensing``             | tick rate |
| command_batch | :class:`CommandBatch` | array | ``host/<lo>-<hi>/cmd``                 | tick rate |

Every struct starts with ``v``, the schema revision of that message type (2 today, Sensing 3, AgentState 4:
revision 2 appended ``boot`` to every message; Sensing's revision 3 appended ``safety``, AgentState's ``ff`` (and
its revision 4 ``hop``), and
:class:`Relative` its last field ``psi_rel_rad``). Fields are only ever *appended*, each with a
default, and ``v`` is bumped; a breaking change gets a new tag. The high-rate (array) structs accept
trailing elements they do not know (a newer sender's appended fields) and fill missing trailing ones
with defaults (an older sender); Reshape forbids unknown fields, since an operator command half
understood is worse than one refused (so a revision-1 receiver refuses a revision-2 Reshape).

msgspec cannot mix array-like and map-like structs in one ``Union``, so the codec keeps one decoder
per encoding and picks it from the first msgpack byte (array or map); the tags stay unique across both.

Magnitude limits live in the field types below (``Metres``, ``Speed``…); msgspec checks them while
decoding, in C, and a NaN fails every bound, so a decoded message is finite and within its limits.

``boot`` (last field of every message): the sending process's boot id (:func:`boot_id`), a random
non-zero 63-bit number drawn once per process, so a restarted process starts a new sequence stream
and a receiver keeps ``seq`` per (sender, boot) (:class:`swarm.transport.codec.SequenceTracker`);
0 means "not given" (a revision-1 sender).

Frames: AgentState and Sensing are in the *sender's own local frame* (agent k's frame, orientation
O_k unknown to anyone else); ReferenceState, Pose and Reshape are in the world frame. Matrices are
2×2 row-major ``(G11, G12, G21, G22)``; vectors ``(x, y)``; angles rad, counter-clockwise.
"""

from __future__ import annotations

import os
import secrets
from typing import Annotated, Literal

import msgspec
from msgspec import Meta, Struct

from swarm.core.limits import (  # the divergence limits: a state its sender holds sane is one its neighbours accept
    ACCEL_LIMIT,
    ANGLE_LIMIT_RAD,
    DIMENSIONLESS_LIMIT,
    MATRIX_LIMIT,
    POSITION_LIMIT_M,
    SPEED_LIMIT,
)
from swarm.transport.keys import MAX_AGENT_ID

# ---- bounded scalar types: the magnitude table of docs/protocol.md ------------------------------------
TIME_LIMIT_S = 1e10
STEP_LIMIT_S = 1e3
MAX_SEQ = 2**63 - 1
MAX_LIST = 1024
MAX_HOP = MAX_AGENT_ID + 1
"""The largest hop count an AgentState carries (swarm.core.tree: N + 1 means no path known)."""
MAX_COUNTERS = 256
MAX_BATCH = 4096
"""Most items a SensingBatch or CommandBatch carries (one per hosted agent)."""


def _bounded(limit: float, description: str) -> Meta:
    return Meta(ge=-limit, le=limit, description=description)


Metres = Annotated[float, _bounded(POSITION_LIMIT_M, "position or length, m")]
NonNegMetres = Annotated[float, Meta(ge=0.0, le=POSITION_LIMIT_M, description="distance, m")]
Speed = Annotated[float, _bounded(SPEED_LIMIT, "linear speed m/s or angular rate rad/s")]
Accel = Annotated[float, _bounded(ACCEL_LIMIT, "linear accel m/s² or angular accel rad/s²")]
Radians = Annotated[float, _bounded(ANGLE_LIMIT_RAD, "angle, rad (may be unwrapped)")]
MatrixEntry = Annotated[float, _bounded(MATRIX_LIMIT, "entry of a 2x2 shape matrix or its derivatives")]
Dimensionless = Annotated[float, _bounded(DIMENSIONLESS_LIMIT, "unit vectors, weights, flows")]
TimeS = Annotated[float, Meta(ge=0.0, le=TIME_LIMIT_S, description="clock time, s")]
StepS = Annotated[float, Meta(ge=0.0, le=STEP_LIMIT_S, description="lockstep step length, s")]
DurationS = Annotated[float, Meta(gt=0.0, le=TIME_LIMIT_S, description="duration, s, > 0")]

AgentId = Annotated[int, Meta(ge=0, le=MAX_AGENT_ID)]
Seq = Annotated[int, Meta(ge=0, le=MAX_SEQ)]
Step = Annotated[int, Meta(ge=-1, le=MAX_SEQ, description="lockstep step index, -1 in real time")]
Version = Annotated[int, Meta(ge=1, le=65535)]
BootId = Annotated[int, Meta(ge=0, le=MAX_SEQ, description="sending process's boot id, 0 = not given")]
ShortStr = Annotated[str, Meta(max_length=64)]
LongStr = Annotated[str, Meta(max_length=1024)]

Vec2 = tuple[Metres, Metres]
Vec2Speed = tuple[Speed, Speed]
Vec2Dimensionless = tuple[Dimensionless, Dimensionless]
Mat2 = tuple[MatrixEntry, MatrixEntry, MatrixEntry, MatrixEntry]
Flow = tuple[AgentId, Dimensionless]
Feedforward = tuple[Accel, Speed, Speed, Speed, MatrixEntry, MatrixEntry, MatrixEntry, MatrixEntry]
Counters = Annotated[dict[ShortStr, Annotated[int, Meta(ge=0, le=MAX_SEQ)]], Meta(max_length=MAX_COUNTERS)]

_FAST = {"array_like": True, "frozen": True, "gc": False, "kw_only": True, "tag_field": "type"}


class Relative(Struct, array_like=True, frozen=True, gc=False):
    """One sensed neighbour, in the sensing agent k's own frame.

    ``id``: neighbour j (0 = the reference). ``r_rel``: (2,) r_j − r_k, m, agent k's frame.
    ``O_rel``: relative orientation O_k − O_j, rad (rotate j's vectors by R(−O_kj), Remark 3.5).
    ``range_m``: |r_rel| as measured, m. ``psi_rel_rad``: j's heading in k's frame, ψ_j − O_k, rad
    (appended in Sensing revision 3 for the collision filter; filled in ``Sensing.safety``, 0 where
    the sender does not measure it).
    """

    id: AgentId
    r_rel: Vec2
    O_rel: Radians
    range_m: NonNegMetres
    psi_rel_rad: Radians = 0.0


class AgentState(Struct, tag="state", **_FAST):
    """Agent k's estimates for its neighbours, every vector/matrix/angle in agent k's OWN frame.

    ``sender``: k. ``seq``: per-sender counter. ``t_s``: sender's clock (sim time in lockstep), s.
    ``mode``: "tracking" or "rotating". ``holding``: k is holding still (e.g. waiting for data).
    ``d_star`` m, ``phi_star`` rad: k's pattern slot. ``c_hat``: (2,) estimate of the orientation
    signal c0 (unit-ish). ``z_hat`` (2,) m, ``z_hat_dot`` (2,) m/s. ``v_hat`` m/s, ``v_hat_dot`` m/s².
    ``psi_hat`` rad, ``psi_hat_dot`` rad/s. ``G_hat``, ``G_hat_dot``, ``G_hat_ddot``: (4,) row-major
    2×2 shape estimate and its first two derivatives (1, 1/s, 1/s²). ``e_hat``: (2,) m.
    ``theta_hat`` rad, ``varpi_hat`` rad/s: order estimator (4.5). ``w``: phase weight.
    ``flows``: (neighbour j, f_kj) phase-penalty flows k hands to each neighbour (4.4).
    ``step``: lockstep step index, -1 in real time.
    """

    v: Version = 4
    sender: AgentId
    seq: Seq
    t_s: TimeS
    mode: Literal["tracking", "rotating"]
    holding: bool
    d_star: NonNegMetres
    phi_star: Radians
    c_hat: Vec2Dimensionless
    z_hat: Vec2
    z_hat_dot: Vec2Speed
    v_hat: Speed
    v_hat_dot: Accel
    psi_hat: Radians
    psi_hat_dot: Speed
    G_hat: Mat2
    G_hat_dot: Mat2
    G_hat_ddot: Mat2
    e_hat: Vec2
    theta_hat: Radians
    varpi_hat: Speed
    w: Dimensionless
    flows: Annotated[tuple[Flow, ...], Meta(max_length=MAX_LIST)] = ()
    step: Step = -1
    boot: BootId = 0
    ff: Feedforward | None = None
    """Revision 3 (``[runtime.delay] late = "feedforward"``, swarm.agent.delay.feedforward_terms): the
    neighbour-derivative part of (v̂̇, ψ̂̇, ẑ̇, Ĝ̈), ẑ̇ as (x, y), Ĝ̈ row-major; None: not sent."""
    hop: Annotated[int, Meta(ge=1, le=MAX_HOP)] | None = None
    """Revision 4 (``[graph] consensus = "tree"``, swarm.core.tree): the sender's hop count to the reference
    (N + 1: none known); None: not sent (a receiver takes it as unknown)."""


class ReferenceState(Struct, tag="reference", **_FAST):
    """Agent 0's signals for pinned agents, world frame (sec. 2.2-2.3, Remarks 3.2/3.4).

    ``r0`` (2,) m; ``psi0`` rad; ``v0`` m/s, ``v0_dot`` m/s²; ``omega0`` rad/s, ``omega0_dot`` rad/s².
    ``c0``: (2,) unit vector of the orientation signal, ``c0_dot`` (1/s), ``c0_ddot`` (1/s²) its exact
    derivatives. ``G0``, ``G0_dot``, ``G0_ddot``: (4,) row-major shape matrix and derivatives.
    ``varpi0``: reference rotation rate of the ordered-rotating mode, rad/s.
    """

    v: Version = 2
    seq: Seq
    t_s: TimeS
    step: Step
    r0: Vec2
    psi0: Radians
    v0: Speed
    v0_dot: Accel
    omega0: Speed
    omega0_dot: Accel
    c0: Vec2Dimensionless
    c0_dot: Vec2Dimensionless
    c0_ddot: Vec2Dimensionless
    G0: Mat2
    G0_dot: Mat2
    G0_ddot: Mat2
    varpi0: Speed
    boot: BootId = 0


class Sensing(Struct, tag="sensing", **_FAST):
    """What the plant/gateway measured for agent k, in agent k's own frame.

    ``psi``: own heading in own frame, rad. ``v_meas`` m/s, ``omega_meas`` rad/s: measured inputs.
    ``neighbours``: agents within sensing range. ``reference``: agent 0 (id 0) when k is pinned,
    else None. ``dt_s``: lockstep step length, 0 in real time. ``boot`` (revision 2). ``safety`` (revision 3): every agent
    within the safety range (``[safety] range_m``), whatever the communication graph, with its
    heading ``psi_rel_rad``, for the collision filter (docs/safety.md); empty when the filter is off.
    """

    v: Version = 3
    agent: AgentId
    seq: Seq
    t_s: TimeS
    step: Step
    psi: Radians
    v_meas: Speed
    omega_meas: Speed
    neighbours: Annotated[tuple[Relative, ...], Meta(max_length=MAX_LIST)] = ()
    reference: Relative | None = None
    dt_s: StepS = 0.0
    boot: BootId = 0
    safety: Annotated[tuple[Relative, ...], Meta(max_length=MAX_LIST)] = ()


class Command(Struct, tag="command", **_FAST):
    """Agent k's input to its plant or gateway: ``v_m_s`` m/s, ``omega_rad_s`` rad/s (already
    saturated by the agent). ``holding``: k asks to hold still; ``reason`` says why (free text)."""

    v: Version = 2
    agent: AgentId
    seq: Seq
    t_s: TimeS
    step: Step
    v_m_s: Speed
    omega_rad_s: Speed
    holding: bool = False
    reason: ShortStr = ""
    boot: BootId = 0


class Pose(Struct, tag="pose", **_FAST):
    """Ground truth (simulator) or GNSS + heading (rover) of agent k, world frame.

    For recording, plotting and choosing spatial cells only: control uses :class:`Sensing`.
    ``r_world_m`` (2,) m, ``psi_world_rad`` rad, ``v_m_s`` m/s, ``omega_rad_s`` rad/s.
    """

    v: Version = 2
    agent: AgentId
    seq: Seq
    t_s: TimeS
    step: Step
    r_world_m: Vec2
    psi_world_rad: Radians
    v_m_s: Speed = 0.0
    omega_rad_s: Speed = 0.0
    boot: BootId = 0


class Reshape(Struct, tag="reshape", kw_only=True, frozen=True, tag_field="type", forbid_unknown_fields=True):
    """Operator command: blend G0 to ``G_target`` (4,) row-major, world frame, over ``over_s`` s (> 0).

    ``issued_by`` names the operator: the ``<operator>`` of the key it is put on (a receiver rejects
    any other as ``sender``), with security on the NAME of the ``operator-NAME`` certificate that
    alone may put there; also the key of its sequence tracker.
    """

    v: Version = 2
    seq: Seq
    t_s: TimeS
    G_target: Mat2
    over_s: DurationS
    issued_by: ShortStr
    boot: BootId = 0


class Status(Struct, tag="status", kw_only=True, frozen=True, tag_field="type"):
    """Health of one process for the launcher/recorder. ``who``: "agent/<k>" for agents, else the
    process name of its ``proc/<who>/status`` key. ``state``: e.g. "starting", "running",
    "stopping". ``counters``: e.g. reject counts per reason."""

    v: Version = 2
    who: ShortStr
    seq: Seq
    t_s: TimeS
    state: ShortStr
    detail: LongStr = ""
    counters: Counters = msgspec.field(default_factory=dict)
    boot: BootId = 0


HostName = Annotated[str, Meta(max_length=24)]
"""A host's ``<lo>-<hi>`` (swarm.transport.keys.host_name): a receiver checks it equal to its key's, which
:meth:`SwarmKeys.parse` holds to canonical decimals 1 ≤ lo ≤ hi."""


class SensingBatch(Struct, tag="sensing_batch", **_FAST):
    """The world's Sensing of every live agent of one host at one sensing step (``host/<lo>-<hi>/sensing``):
    one message per host per step instead of one per agent. ``host``: ``<lo>-<hi>``, the key's.
    ``seq``: per host. ``t_s``, ``step``: the step's (each item carries its own as well). ``items``:
    one :class:`Sensing` per agent, each exactly what ``agent/<k>/sensing`` would carry (its own
    per-agent ``seq``), validated one by one by the receiver (a bad item is dropped and counted,
    its error naming ``$.items[i].<field>``; an item of an agent outside lo..hi is a ``sender`` reject)."""

    v: Version = 1
    host: HostName
    seq: Seq
    t_s: TimeS
    step: Step
    items: Annotated[tuple[Sensing, ...], Meta(max_length=MAX_BATCH)] = ()
    boot: BootId = 0


class CommandBatch(Struct, tag="command_batch", **_FAST):
    """One host's Commands of one round (real time) or step (lockstep), ``host/<lo>-<hi>/cmd``: each
    item exactly the :class:`Command` its agent would put on ``agent/<k>/cmd`` (own ``seq``), applied
    by the world and recorded by the recorder item by item as such; items of agents outside lo..hi
    are rejected (``sender``), the vehicle untouched."""

    v: Version = 1
    host: HostName
    seq: Seq
    t_s: TimeS
    step: Step
    items: Annotated[tuple[Command, ...], Meta(max_length=MAX_BATCH)] = ()
    boot: BootId = 0


ArrayMessage = AgentState | ReferenceState | Sensing | Command | Pose | SensingBatch | CommandBatch
MapMessage = Reshape | Status
Message = ArrayMessage | MapMessage
"""Every wire message (one tag namespace across both encodings)."""

ARRAY_MESSAGES: tuple[type, ...] = (AgentState, ReferenceState, Sensing, Command, Pose, SensingBatch, CommandBatch)
MAP_MESSAGES: tuple[type, ...] = (Reshape, Status)
ALL_MESSAGES: tuple[type, ...] = ARRAY_MESSAGES + MAP_MESSAGES


_BOOT_ID = 0


def boot_id() -> int:
    """This process's boot id: random, non-zero, drawn on first use and again in a forked child.

    Every message a process sends carries it in ``boot``, so its receivers keep a separate sequence
    stream for each incarnation of a sender (a restart needs no restart rule) and a forged message
    with another boot id cannot touch the genuine stream's sequence."""
    global _BOOT_ID
    if _BOOT_ID == 0:
        _BOOT_ID = secrets.randbelow(MAX_SEQ) + 1
    return _BOOT_ID


def _new_boot_in_child() -> None:
    global _BOOT_ID
    _BOOT_ID = 0


os.register_at_fork(after_in_child=_new_boot_in_child)


def agent_who(k: int) -> str:
    """The ``Status.who`` of agent k's process: ``"agent/<k>"``."""
    return f"agent/{k}"
