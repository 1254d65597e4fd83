"""The Zenoh side of one rover's gateway: agent k's commands in, GNSS + heading telemetry out.

```
agent k ──agent/k/cmd (Command)──▶ Bridge ──submit_command(v, ω, stamp)──▶ RoverGateway ──▶ ArduPilot
                                    │  ▲
 other gateways ──agent/j/pose──────┘  └── poses() (GLOBAL_POSITION_INT + ATTITUDE, about the anchor)
 reference ──reference/state────────┘
agent k ◀──agent/k/sensing (Sensing, agent k's frame)── Bridge ──agent/k/pose (Pose, anchored plane)──▶ others
```

| task (TaskGroup)        | what                                                                                 |
|-------------------------|--------------------------------------------------------------------------------------|
| ``bridge-telemetry``    | each RoverPose → own :class:`Pose` on ``agent/k/pose`` (the shared anchored plane)   |
| ``bridge-sensing``      | at ``sensing_rate_hz``: :class:`Sensing` for agent k from the own and others' poses  |
| ``bridge-agent-watch``  | no command for ``agent_lost_after_s`` or agent k's liveliness token gone → link_lost |
| ``bridge-status``       | 1 Hz :class:`Status` on ``proc/gateway-k/status``: rate, latency, drops, rejects     |
| ``bridge-events``       | gateway events → the log (and the status detail)                                     |

Why a shared anchored plane: every vehicle's EKF has its own origin (LOCAL_POSITION_NED is about
it), so positions from different rovers are only comparable through GNSS: each gateway converts
GLOBAL_POSITION_INT to east/north about the same anchor lat/lon (``[gateway] anchor_*``), which is
also the scenario's world frame (the reference's r0). Relative sensing for agent k is then, with
p_j the world-frame positions and O_k the (configured) orientation of agent k's frame:

    r_rel = R(−O_k)(p_j − p_k),   O_rel = O_k − O_j,   range = |p_j − p_k|,   ψ = ψ_world,k − O_k

With ENU-aligned agent frames (``initial.frames = "aligned"``) O_k = 0, so O_rel = 0, but the
rotation is kept so frames configured otherwise stay consistent with what agent k was started with.

With the collision filter on (``[safety] enabled``), each Sensing also lists in ``safety`` every
rover whose fresh pose is within ``safety.range_m``, whatever the communication graph (no
switching-schedule filter: bodies collide whether or not they talk), with its dead-reckoned heading
in k's frame ψ_j − O_k (docs/safety.md).

Positions are dead-reckoned from the sample's time to the publishing instant along the measured
speed and heading (at most ``MAX_EXTRAPOLATION_S``), with ages measured on this host's monotonic
clock at receipt, so wall-clock skew between machines does not enter. A neighbour whose pose is
older than ``pose_max_age_s`` is not reported; with no fresh own pose no Sensing is published at all
(the agent then holds by its own sensing timeout).

Commands: every sample on ``agent/k/cmd`` goes through :class:`swarm.transport.codec.Validator`
(msgpack schema, finite numbers and magnitudes, key/sender agreement, sequence); a rejected one is
counted per reason and never reaches the vehicle. An accepted one is stamped with its receipt time
on this host's monotonic clock (the gateway's staleness clock).

Every message carries this process's boot id (:func:`swarm.transport.messages.boot_id`), so a
restarted gateway (systemd) starts a new sequence stream that the agents' trackers accept at once;
sequence numbers still start at the Unix time in milliseconds, for receivers that predate boot ids.
"""

from __future__ import annotations

import asyncio
import cmath
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import msgspec
import numpy as np

from gateways.mavlink import convert
from gateways.mavlink.gateway import (
    GatewayConfig,
    GatewayEvent,
    LimitPolicy,
    RoverGateway,
    RoverPose,
    SaturationBounds,
    SetpointMessage,
    TelemetryRates,
)
from swarm.errors import ConfigError, MessageError
from swarm.transport.codec import Validator, log_first_reject
from swarm.transport.keys import Kind, SwarmKeys
from swarm.transport.messages import Command, Pose, ReferenceState, Relative, Sensing, Status, boot_id
from swarm.transport.session import Bus

log = logging.getLogger("gateways.mavlink.bridge")

MAX_EXTRAPOLATION_S = 0.5
"""Dead reckoning never bridges more than this (an older sample is used as it is)."""

STATUS_PERIOD_S = 1.0


# --- the [gateway] and [runtime] tables of a scenario ---------------------------------------------------
class _Table(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Base of the scenario tables this module owns: frozen, unknown keys are errors."""


class RoverEntry(_Table):
    """One rover of ``[[gateway.rovers]]``: agent ``id``, MAVLink ``sysid`` and its home.

    The home is either ``east_m``/``north_m`` about the anchor or ``lat_deg``/``lon_deg``; the heading
    is a compass heading (degrees clockwise from north, as SITL's ``--home`` takes it). ``connect``:
    the default MAVLink URL of this rover's gateway (``--connect`` overrides it).
    """

    id: int
    sysid: int
    east_m: float | None = None
    north_m: float | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None
    heading_compass_deg: float = 0.0
    connect: str | None = None


class GatewayTable(_Table):
    """``[gateway]`` of a scenario: what every rover's gateway and the SITL launcher share."""

    anchor_lat_deg: float
    anchor_lon_deg: float
    anchor_alt_m: float = 0.0
    sensing_range_m: float | None = None  # default: graph.r_out_m for a range graph, else unlimited
    stale_after_s: float = 0.5
    setpoint_rate_hz: float = 20.0
    sensing_rate_hz: float = 20.0
    agent_lost_after_s: float = 1.5
    pose_max_age_s: float = 1.0
    limit_policy: Literal["refuse", "lower"] = "refuse"
    setpoint_message: Literal["position_target", "attitude_target"] = "position_target"
    course_alignment_tau_s: float = 10.0  # the gateway's heading follows the GNSS course (gateway/course.py); 0: off
    motion_trim_tau_s: float = 10.0  # setpoints scaled so the rover moves by the command (gateway/trim.py); 0: off
    reference_origin_lat_deg: float | None = None  # the reference's frame, if not anchored at the anchor
    reference_origin_lon_deg: float | None = None
    rovers: list[RoverEntry] = []


class RuntimeTable(_Table):
    """``[runtime]`` of a scenario, as far as the rover deployment reads it."""

    name: str | None = None  # swarm name in the keys (swarm/<name>/…)
    clock: Literal["realtime", "lockstep"] = "realtime"
    rate_hz: float = 20.0  # the agents' tick rate
    router: str | None = None  # default Zenoh router endpoint, tcp/HOST:PORT (tls/HOST:PORT when secured)
    security: dict[str, object] | None = None  # [runtime.security], validated by swarm.security.settings.parse_security


def _convert(doc: dict, kind: type, path: str) -> object:
    try:
        return msgspec.convert(doc, type=kind, strict=True)
    except msgspec.ValidationError as exc:
        text = str(exc)
        where = path
        if " - at `$" in text:
            text, _, sub = text.rpartition(" - at `$")
            where = path + sub.rstrip("`")
        raise ConfigError(text, where) from exc


def _finite(value: float | None, lo: float, hi: float, path: str, *, lo_open: bool = False) -> None:
    if value is None:
        return
    if not math.isfinite(value) or value > hi or value < lo or (lo_open and value == lo):
        raise ConfigError(f"must be a finite number in {'(' if lo_open else '['}{lo}, {hi}], got {value}", path)


def parse_gateway_table(doc: dict, n_agents: int) -> GatewayTable:
    """Validate ``[gateway]`` (ConfigError naming ``$.gateway.<field>``)."""
    if not doc:
        raise ConfigError("the scenario has no [gateway] table (anchor_lat_deg, anchor_lon_deg, rovers…)", "$.gateway")
    table: GatewayTable = _convert(doc, GatewayTable, "$.gateway")  # type: ignore[assignment]
    p = "$.gateway."
    _finite(table.anchor_lat_deg, -90.0, 90.0, p + "anchor_lat_deg")
    _finite(table.anchor_lon_deg, -180.0, 180.0, p + "anchor_lon_deg")
    _finite(table.anchor_alt_m, -1000.0, 10000.0, p + "anchor_alt_m")
    _finite(table.sensing_range_m, 0.0, 1e5, p + "sensing_range_m", lo_open=True)
    _finite(table.stale_after_s, 0.0, 2.0, p + "stale_after_s", lo_open=True)
    _finite(table.setpoint_rate_hz, 10.0, 200.0, p + "setpoint_rate_hz")
    _finite(table.sensing_rate_hz, 1.0, 100.0, p + "sensing_rate_hz")
    _finite(table.agent_lost_after_s, 0.05, 60.0, p + "agent_lost_after_s")
    _finite(table.pose_max_age_s, 0.05, 10.0, p + "pose_max_age_s")
    _finite(table.course_alignment_tau_s, 0.0, 3600.0, p + "course_alignment_tau_s")
    _finite(table.motion_trim_tau_s, 0.0, 3600.0, p + "motion_trim_tau_s")
    if (table.reference_origin_lat_deg is None) != (table.reference_origin_lon_deg is None):
        raise ConfigError("give both reference_origin_lat_deg and reference_origin_lon_deg, or neither", p + "reference_origin_lat_deg")
    _finite(table.reference_origin_lat_deg, -90.0, 90.0, p + "reference_origin_lat_deg")
    _finite(table.reference_origin_lon_deg, -180.0, 180.0, p + "reference_origin_lon_deg")
    ids: set[int] = set()
    sysids: set[int] = set()
    for i, rover in enumerate(table.rovers):
        where = f"{p}rovers[{i}]"
        if not 1 <= rover.id <= n_agents:
            raise ConfigError(f"agent id {rover.id} is not in 1..{n_agents} of this scenario", where + ".id")
        if rover.id in ids:
            raise ConfigError(f"agent id {rover.id} appears twice", where + ".id")
        if not 1 <= rover.sysid <= 255:
            raise ConfigError(f"sysid {rover.sysid} must be in 1..255", where + ".sysid")
        if rover.sysid in sysids:
            raise ConfigError(f"sysid {rover.sysid} appears twice: SYSID_THISMAV must be unique per rover", where + ".sysid")
        ids.add(rover.id)
        sysids.add(rover.sysid)
        local = rover.east_m is not None or rover.north_m is not None
        geodetic = rover.lat_deg is not None or rover.lon_deg is not None
        if local == geodetic:
            raise ConfigError("give the home as east_m + north_m or as lat_deg + lon_deg (one pair)", where)
        if local and (rover.east_m is None or rover.north_m is None):
            raise ConfigError("east_m and north_m go together", where + ".east_m")
        if geodetic and (rover.lat_deg is None or rover.lon_deg is None):
            raise ConfigError("lat_deg and lon_deg go together", where + ".lat_deg")
        _finite(rover.east_m, -1e5, 1e5, where + ".east_m")
        _finite(rover.north_m, -1e5, 1e5, where + ".north_m")
        _finite(rover.lat_deg, -90.0, 90.0, where + ".lat_deg")
        _finite(rover.lon_deg, -180.0, 180.0, where + ".lon_deg")
        _finite(rover.heading_compass_deg, -360.0, 360.0, where + ".heading_compass_deg")
        if rover.connect is not None:
            from gateways.mavlink.link import LinkEndpoint

            LinkEndpoint.parse(rover.connect, field=where + ".connect")
    return table


def parse_runtime_table(doc: dict) -> RuntimeTable:
    """Validate ``[runtime]`` (ConfigError naming ``$.runtime.<field>``)."""
    table: RuntimeTable = _convert(doc or {}, RuntimeTable, "$.runtime")  # type: ignore[assignment]
    _finite(table.rate_hz, 0.1, 1000.0, "$.runtime.rate_hz", lo_open=True)
    if table.router is not None:
        from swarm.proc.common import router_endpoint

        try:
            router_endpoint(table.router)
        except ConfigError as exc:
            raise ConfigError(str(exc).split(" (at ")[0], "$.runtime.router") from None
    return table


@dataclass(frozen=True)
class Home:
    """A rover's home: geodetic and about the anchor (east, north m), compass heading deg."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    east_m: float
    north_m: float
    heading_compass_deg: float

    def sitl_home(self) -> str:
        """``LAT,LON,ALT,HDG`` for ``ardurover --home`` and the stand-in's ``--home``."""
        return f"{self.lat_deg:.8f},{self.lon_deg:.8f},{self.alt_m:.2f},{self.heading_compass_deg % 360.0:.1f}"


def home_of(table: GatewayTable, rover: RoverEntry) -> Home:
    alt = table.anchor_alt_m if rover.alt_m is None else rover.alt_m
    if rover.lat_deg is not None and rover.lon_deg is not None:
        e, n, _ = (
            float(x)
            for x in convert.geodetic_to_enu(rover.lat_deg, rover.lon_deg, alt, table.anchor_lat_deg, table.anchor_lon_deg, table.anchor_alt_m)
        )
        return Home(rover.lat_deg, rover.lon_deg, alt, e, n, rover.heading_compass_deg)
    assert rover.east_m is not None and rover.north_m is not None
    lat, lon, _ = convert.enu_to_geodetic(
        rover.east_m, rover.north_m, alt - table.anchor_alt_m, table.anchor_lat_deg, table.anchor_lon_deg, table.anchor_alt_m
    )
    return Home(float(lat), float(lon), alt, rover.east_m, rover.north_m, rover.heading_compass_deg)


# --- one bridge's resolved settings -------------------------------------------------------------------
@dataclass(frozen=True)
class BridgeSettings:
    """Everything one bridge needs, resolved from a scenario and the command line.

    ``O_rad``: (N + 1,) orientation of each agent's frame in the world plane (index 0: the reference,
    always 0). ``pinned``: (N,) whether agent k hears the reference (range graphs; for switching
    graphs the schedule decides, see :meth:`Bridge.pinned_now`). ``reference_offset_m``: the
    reference frame's origin in the anchored plane (0 when the reference is given about the anchor).
    """

    k: int
    n_agents: int
    keys: SwarmKeys
    gateway: GatewayConfig
    table: GatewayTable
    runtime: RuntimeTable
    O_rad: tuple[float, ...]
    pinned: tuple[bool, ...]
    sensing_range_m: float
    reference_offset_m: complex
    epoch: float | None  # Unix time of t = 0; None: not known yet (``--epoch-stdin``: set_epoch() later)
    take_control: bool
    graph: object = None  # swarm.sim.graphs.SwitchingGraphs for a switching schedule, else None
    safety_range_m: float | None = None  # the collision filter on: report every rover this close in Sensing.safety


def resolve(
    config_path: str | Path,
    k: int,
    *,
    connect: str | None = None,
    limit_policy: str | None = None,
    take_control: bool = False,
    epoch: float | None = None,
    name: str | None = None,
    overrides: Sequence[str] = (),
    epoch_later: bool = False,
) -> BridgeSettings:
    """Load the scenario (as ``swarm agent`` does) and build agent k's bridge settings (ConfigError).

    ``epoch``: t = 0 of the swarm (Unix s); without one the gateway's own start is t = 0, unless
    ``epoch_later`` (the launcher hands it over once chosen: :meth:`Bridge.set_epoch`)."""
    from swarm.proc.common import load, swarm_name
    from swarm.sim.graphs import RangeGraph, SwitchingGraphs

    loaded = load(str(config_path), overrides=list(overrides))
    sc, st = loaded.scenario, loaded.setup
    n = int(st.d_star.shape[0])
    if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= n:
        raise ConfigError(f"agent id {k!r} is not in 1..{n} of this scenario", "--id")
    table = parse_gateway_table(dict(sc.gateway), n)
    runtime = parse_runtime_table(dict(sc.runtime))
    rover = next((r for r in table.rovers if r.id == k), None)
    endpoint = connect or (rover.connect if rover is not None else None)
    if endpoint is None:
        raise ConfigError(f"no MAVLink URL for agent {k}: pass --connect or set connect in its [[gateway.rovers]] entry", "--connect")
    from gateways.mavlink.link import LinkEndpoint

    LinkEndpoint.parse(endpoint, field="--connect" if connect else f"$.gateway.rovers[{table.rovers.index(rover)}].connect")
    sysid = rover.sysid if rover is not None else k
    iv = st.params.intervals
    bounds = SaturationBounds(
        v_min_m_s=float(iv.v_lo), v_max_m_s=float(iv.v_hi), omega_min_rad_s=float(iv.omega_lo), omega_max_rad_s=float(iv.omega_hi)
    )
    rate = max(table.sensing_rate_hz, 10.0)
    gateway = GatewayConfig(
        endpoint=endpoint,
        vehicle_sysid=sysid,
        bounds=bounds,
        anchor_lat_deg=table.anchor_lat_deg,
        anchor_lon_deg=table.anchor_lon_deg,
        anchor_alt_m=table.anchor_alt_m,
        limit_policy=LimitPolicy(limit_policy or table.limit_policy),
        setpoint_message=SetpointMessage(table.setpoint_message),
        stream_rate_hz=table.setpoint_rate_hz,
        max_rate_hz=max(50.0, table.setpoint_rate_hz),
        stale_after_s=table.stale_after_s,
        telemetry_rates=TelemetryRates(attitude_hz=min(50.0, 2.0 * rate), global_position_int_hz=min(50.0, rate)),
        course_alignment_tau_s=table.course_alignment_tau_s,
        motion_trim_tau_s=table.motion_trim_tau_s,
    )
    g = st.graph
    if isinstance(g, RangeGraph):
        pinned = tuple(bool(x) for x in g.pinned)
        default_range = float(g.r_out)
        schedule = None
    else:
        assert isinstance(g, SwitchingGraphs)
        pinned = (False,) * n
        default_range = math.inf
        schedule = g
    O = (0.0, *(float(x) for x in np.asarray(st.initial.O)[0]))
    offset = 0j
    if table.reference_origin_lat_deg is not None and table.reference_origin_lon_deg is not None:
        e, nn, _ = convert.geodetic_to_enu(
            table.reference_origin_lat_deg,
            table.reference_origin_lon_deg,
            table.anchor_alt_m,
            table.anchor_lat_deg,
            table.anchor_lon_deg,
            table.anchor_alt_m,
        )
        offset = complex(float(e), float(nn))
    return BridgeSettings(
        k=k,
        n_agents=n,
        keys=SwarmKeys(name or runtime.name or swarm_name(sc)),
        gateway=gateway,
        table=table,
        runtime=runtime,
        O_rad=O,
        pinned=pinned,
        sensing_range_m=table.sensing_range_m if table.sensing_range_m is not None else default_range,
        reference_offset_m=offset,
        epoch=float(epoch) if epoch is not None else (None if epoch_later else time.time()),
        take_control=take_control,
        graph=schedule,
        safety_range_m=float(st.safety.range_m) if st.safety.enabled else None,
    )


# --- pure helpers ---------------------------------------------------------------------------------------
def dead_reckon(position: complex, heading_rad: float, speed_m_s: float, yaw_rate_rad_s: float, age_s: float) -> complex:
    """The unicycle (3.1) carried ``age_s`` forward (clipped to [0, MAX_EXTRAPOLATION_S]), world frame."""
    tau = min(max(age_s, 0.0), MAX_EXTRAPOLATION_S)
    if abs(yaw_rate_rad_s) < 1e-6:
        return position + speed_m_s * tau * cmath.exp(1j * heading_rad)
    # exact arc: ∫ v u(ψ + ω s) ds
    return position + speed_m_s / yaw_rate_rad_s * (-1j) * (cmath.exp(1j * (heading_rad + yaw_rate_rad_s * tau)) - cmath.exp(1j * heading_rad))


def relative(j: int, p_j: complex, p_k: complex, O_k: float, O_j: float, psi_j: float | None = None) -> Relative:
    """Neighbour j as agent k senses it: r_rel = R(−O_k)(p_j − p_k), O_rel = O_k − O_j, range |p_j − p_k|;
    ``psi_j``: j's world heading if known, reported as ψ_j − O_k (read by the collision filter; else 0)."""
    w = p_j - p_k
    x = cmath.exp(-1j * O_k) * w
    return Relative(id=j, r_rel=(float(x.real), float(x.imag)), O_rel=float(O_k - O_j), range_m=float(abs(w)),
                    psi_rel_rad=0.0 if psi_j is None else float(psi_j - O_k))


@dataclass
class _Track:
    """A world-frame pose and when this host received it (monotonic s)."""

    position: complex
    heading_rad: float
    speed_m_s: float
    yaw_rate_rad_s: float
    received_s: float

    def at(self, now_s: float) -> complex:
        return dead_reckon(self.position, self.heading_rad, self.speed_m_s, self.yaw_rate_rad_s, now_s - self.received_s)

    def heading_at(self, now_s: float) -> float:
        """The heading carried forward as :meth:`at` carries the position (ψ + ω τ, τ clipped the same way)."""
        return self.heading_rad + self.yaw_rate_rad_s * min(max(now_s - self.received_s, 0.0), MAX_EXTRAPOLATION_S)


# --- the bridge -------------------------------------------------------------------------------------------
class Bridge:
    """Agent k's bridge between the bus and a running :class:`RoverGateway` (see the module docstring)."""

    def __init__(self, settings: BridgeSettings, gateway: RoverGateway, bus: Bus) -> None:
        self.s = settings
        self.k = settings.k
        self.gw = gateway
        self.bus = bus
        self.keys = settings.keys
        self.validator = Validator(settings.keys, silence_s=2.0, on_first_reject=log_first_reject)
        self.counters: dict[str, int] = {
            "commands_received": 0,
            "commands_forwarded": 0,
            "commands_refused_by_gateway": 0,
            "sensing_published": 0,
            "poses_published": 0,
            "sensing_skipped_no_pose": 0,
            "agent_lost": 0,
            "agent_token_lost": 0,
            "commands_while_agent_absent": 0,
            "poses_held_before_epoch": 0,
        }
        base = int(time.time() * 1000)
        self._seq = {"sensing": base, "pose": base, "status": base}
        self.epoch: float | None = settings.epoch
        self.own: _Track | None = None
        self.others: dict[int, _Track] = {}
        self.reference: tuple[ReferenceState, float] | None = None
        self.last_command_s: float | None = None
        self.agent_alive: bool | None = None
        self._agent_lost_declared = False
        self.last_event = ""
        self.last_sensing: Sensing | None = None

    # ---- clock ----
    def t_s(self) -> float:
        """Swarm time now (0 until the epoch is known or reached)."""
        return 0.0 if self.epoch is None else max(0.0, time.time() - self.epoch)

    def set_epoch(self, epoch: float) -> None:
        """The swarm's epoch, handed over once chosen (``--epoch-stdin``): from t = 0 on, Pose and Sensing
        are published, stamped on it. Only the first call counts."""
        if self.epoch is None:
            self.epoch = float(epoch)

    def started(self) -> bool:
        """Swarm time has begun: the epoch is known and reached. Before it no Pose or Sensing is
        published (nothing could be stamped, and the agents hold, so the rovers stay at their homes
        until t = 0, as in ``swarm sim``)."""
        return self.epoch is not None and time.time() >= self.epoch

    def _next(self, stream: str) -> int:
        self._seq[stream] += 1
        return self._seq[stream] - 1

    # ---- inputs, on the loop ----
    def on_cmd(self, key: str, payload: bytes) -> None:
        self.counters["commands_received"] += 1
        try:
            _, msg = self.validator(key, payload)
        except MessageError as exc:
            log.debug("command rejected: %s", exc)
            return  # counted by the validator, never reaches the vehicle
        assert isinstance(msg, Command)
        now = time.monotonic()
        if self.agent_alive is False:
            # the agent's token was seen and is gone: its process (or its session) is dead as far as
            # Zenoh knows; whatever still arrives on its key is not trusted until the token is back
            self.counters["commands_while_agent_absent"] += 1
            self.gw.link_lost()
            return
        self.last_command_s = now
        self._agent_lost_declared = False
        if self.gw.submit_command(msg.v_m_s, msg.omega_rad_s, now):
            self.counters["commands_forwarded"] += 1
        else:
            self.counters["commands_refused_by_gateway"] += 1

    def on_pose(self, key: str, payload: bytes) -> None:
        try:
            parsed, msg = self.validator(key, payload)
        except MessageError:
            return
        assert isinstance(msg, Pose)
        j = parsed.agent
        if j is None or j == self.k or not 1 <= j <= self.s.n_agents:
            return
        self.others[j] = _Track(complex(*msg.r_world_m), msg.psi_world_rad, msg.v_m_s, msg.omega_rad_s, time.monotonic())

    def on_reference(self, key: str, payload: bytes) -> None:
        try:
            _, msg = self.validator(key, payload)
        except MessageError:
            return
        assert isinstance(msg, ReferenceState)
        self.reference = (msg, time.monotonic())

    def on_alive(self, key: str, alive: bool) -> None:
        try:
            parsed = self.keys.parse(key)
            self.validator.note_alive(key, alive)
        except MessageError:
            return
        if parsed.kind is Kind.ALIVE and parsed.agent == self.k:
            was = self.agent_alive
            self.agent_alive = alive
            if was and not alive:
                self.counters["agent_token_lost"] += 1
                self._declare_agent_lost(f"agent {self.k}'s liveliness token is gone")
        elif parsed.kind is Kind.ALIVE and parsed.agent is not None and not alive:
            self.others.pop(parsed.agent, None)

    def on_rover_pose(self, pose: RoverPose) -> None:
        """A telemetry sample: publish agent k's world-frame Pose at once (the others' sensing uses it)."""
        now = time.monotonic()
        age = max(0.0, now - pose.stamp_monotonic_s)
        self.own = _Track(complex(pose.east_m, pose.north_m), pose.heading_rad, pose.speed_m_s, pose.yaw_rate_rad_s, pose.stamp_monotonic_s)
        if not self.started():  # no swarm time yet: nothing goes on the bus that would need one
            self.counters["poses_held_before_epoch"] += 1
            return
        self.bus.publish(
            self.keys.pose(self.k),
            Pose(
                agent=self.k,
                seq=self._next("pose"),
                t_s=max(0.0, self.t_s() - age),
                step=-1,
                r_world_m=(pose.east_m, pose.north_m),
                psi_world_rad=pose.heading_rad,
                v_m_s=pose.speed_m_s,
                omega_rad_s=pose.yaw_rate_rad_s,
                boot=boot_id(),
            ),
        )
        self.counters["poses_published"] += 1

    # ---- outputs ----
    def _declare_agent_lost(self, why: str) -> None:
        if self._agent_lost_declared:
            return
        self._agent_lost_declared = True
        self.counters["agent_lost"] += 1
        self.last_event = why
        log.warning("%s: commanding a stop (link_lost)", why)
        self.gw.link_lost()

    def pinned_now(self, t_s: float) -> bool:
        g = self.s.graph
        if g is None:
            return self.s.pinned[self.k - 1]
        _, mask, _ = g.at(t_s, 1)
        return bool(mask[0, self.k - 1, 0])

    def scheduled_neighbours(self, t_s: float) -> set[int] | None:
        g = self.s.graph
        if g is None:
            return None
        nbr, mask, _ = g.at(t_s, 1)
        return {int(j) for j, m in zip(nbr[0, self.k - 1, 1:], mask[0, self.k - 1, 1:], strict=True) if m}

    def sensing(self, now_s: float) -> Sensing | None:
        """Agent k's Sensing from the poses held now, or None without a fresh own pose."""
        own = self.own
        max_age = self.s.table.pose_max_age_s
        if own is None or now_s - own.received_s > max_age:
            return None
        O = self.s.O_rad
        O_k = O[self.k]
        p_k = own.at(now_s)
        t = self.t_s()
        allowed = self.scheduled_neighbours(t)
        rels = []
        bodies = []
        guard = self.s.safety_range_m
        for j, track in self.others.items():
            if now_s - track.received_s > max_age:
                continue
            rel = relative(j, track.at(now_s), p_k, O_k, O[j], track.heading_at(now_s))
            if guard is not None and rel.range_m <= guard:  # collision safety: every rover this close, whatever the graph
                bodies.append(rel)
            if (allowed is None or j in allowed) and rel.range_m <= self.s.sensing_range_m:
                rels.append(rel)
        rels.sort(key=lambda r: r.range_m)
        bodies.sort(key=lambda r: (r.range_m, r.id))
        reference = None
        if self.reference is not None and self.pinned_now(t):
            ref, received = self.reference
            if now_s - received <= max_age:
                lag = min(max(0.0, now_s - received), MAX_EXTRAPOLATION_S)
                r0 = complex(*ref.r0) + self.s.reference_offset_m + lag * ref.v0 * cmath.exp(1j * ref.psi0)
                reference = relative(0, r0, p_k, O_k, 0.0)
        return Sensing(
            agent=self.k,
            seq=self._next("sensing"),
            t_s=t,
            step=-1,
            psi=float(own.heading_rad - O_k),
            v_meas=float(own.speed_m_s),
            omega_meas=float(own.yaw_rate_rad_s),
            neighbours=tuple(rels),
            reference=reference,
            dt_s=0.0,
            boot=boot_id(),
            safety=tuple(bodies),
        )

    def status_counters(self) -> dict[str, int]:
        st = self.gw.stats()
        rejects = self.validator.counter
        c = dict(self.counters)
        c.update(rejects.as_status_counters())
        c.update(
            {
                "commands_rejected": int(sum(rejects.rejects().values())) + st.commands_rejected_non_finite + st.commands_rejected_future,
                "setpoints_sent": st.setpoints_sent,
                "setpoint_rate_mhz": round(st.setpoint_rate_hz * 1000.0),
                "latency_samples": st.latency_samples,
                "latency_p50_us": round((st.latency_p50_ms or 0.0) * 1000.0),
                "latency_p95_us": round((st.latency_p95_ms or 0.0) * 1000.0),
                "latency_max_us": round((st.latency_max_ms or 0.0) * 1000.0),
                "link_drops": st.link_drops,
                "reconnects": st.reconnects,
                "stale_stops": st.stale_stops,
                "link_lost_stops": st.link_lost_stops,
                "commands_clipped": st.commands_clipped,
                "gateway_rejected_stale": st.commands_rejected_stale,
                "latency_p99_us": round((st.latency_p99_ms or 0.0) * 1000.0),
                "poses_without_location": st.poses_without_location,
                "heading_offset_ccw_mdeg": round(max(0.0, st.heading_offset_deg) * 1000.0),
                "heading_offset_cw_mdeg": round(max(0.0, -st.heading_offset_deg) * 1000.0),
                "trim_speed_scale_ppm": round(st.trim_speed_scale * 1e6),  # motion trim (gateway/trim.py), 1e6 = 1
                "trim_turn_scale_ppm": round(st.trim_turn_scale * 1e6),
                "trim_samples": st.trim_samples,
                "trim_clamped": int(st.trim_clamped),
                "neighbours_tracked": len(self.others),
            }
        )
        return {k: max(0, int(v)) for k, v in c.items()}

    def publish_status(self, state: str | None = None) -> None:
        who = f"gateway-{self.k}"
        self.bus.publish(
            self.keys.proc_status(who),
            Status(
                who=who,
                seq=self._next("status"),
                t_s=self.t_s(),
                state=state or self.gw.state.value,
                detail=self.last_event[:1024],
                counters=self.status_counters(),
                boot=boot_id(),
            ),
        )

    # ---- tasks ----
    async def _telemetry(self) -> None:
        async with self.gw.poses() as poses:
            async for pose in poses:
                self.on_rover_pose(pose)  # type: ignore[arg-type]

    async def _sensing_loop(self, stop: asyncio.Event) -> None:
        period = 1.0 / self.s.table.sensing_rate_hz
        next_t = time.monotonic()
        while not stop.is_set():
            started = self.started()
            msg = self.sensing(time.monotonic()) if started else None
            if msg is None:
                if started:
                    self.counters["sensing_skipped_no_pose"] += 1
            else:
                self.bus.publish(self.keys.sensing(self.k), msg)
                self.last_sensing = msg
                self.counters["sensing_published"] += 1
            next_t = max(next_t + period, time.monotonic() - period)
            if await _wait(stop, next_t - time.monotonic()):
                return

    async def _agent_watch(self, stop: asyncio.Event) -> None:
        timeout = self.s.table.agent_lost_after_s
        started = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            last = self.last_command_s
            silent_since = last if last is not None else started
            if now - silent_since > timeout and (last is not None or self.gw.state.value == "controlling"):
                self._declare_agent_lost(f"no command from agent {self.k} for {timeout:g} s")
            if await _wait(stop, min(0.1, timeout / 4.0)):
                return

    async def _status_loop(self, stop: asyncio.Event) -> None:
        while not stop.is_set():
            self.publish_status()
            if await _wait(stop, STATUS_PERIOD_S):
                return

    async def _events(self) -> None:
        async with self.gw.events() as events:
            async for event in events:
                assert isinstance(event, GatewayEvent)
                if event.kind.value != "statustext":
                    self.last_event = f"{event.kind.value}: {event.detail}"

    async def run(self, stop: asyncio.Event) -> None:
        """Subscribe, run the tasks until ``stop``, then undeclare. The gateway must be entered already."""
        keys = self.keys
        subs = [
            self.bus.subscribe(keys.cmd(self.k), self.on_cmd, capacity=64),
            self.bus.subscribe(keys.all_of_kind(Kind.POSE), self.on_pose),
            self.bus.subscribe(keys.reference_state(), self.on_reference, capacity=64),
            self.bus.subscribe_liveliness(keys.all_alive(), self.on_alive),
        ]
        try:
            async with asyncio.TaskGroup() as tg:
                tasks = [
                    tg.create_task(self._telemetry(), name="bridge-telemetry"),
                    tg.create_task(self._events(), name="bridge-events"),
                ]
                loops = [
                    tg.create_task(self._sensing_loop(stop), name="bridge-sensing"),
                    tg.create_task(self._agent_watch(stop), name="bridge-agent-watch"),
                    tg.create_task(self._status_loop(stop), name="bridge-status"),
                ]
                await stop.wait()
                for task in tasks:
                    task.cancel()
                await asyncio.gather(*loops, return_exceptions=True)
        finally:
            for sub in subs:
                sub.undeclare()


async def _wait(event: asyncio.Event, timeout_s: float) -> bool:
    """Wait for ``event`` at most ``timeout_s``; True if it is set."""
    if event.is_set():
        return True
    try:
        async with asyncio.timeout(max(0.0, timeout_s)):
            await event.wait()
    except TimeoutError:
        return False
    return True
