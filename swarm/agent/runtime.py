"""One agent's process: subscriptions, the tick loop (lockstep or real time), publishing.

Per tick (the ``distributed`` branch of :meth:`swarm.sim.simulator.Simulator.run`, for one agent):
sensing at t_n, the reference row at t_n, each neighbour's row published for t_n (its state at t_n
with the derivatives of its tick n−1) → :func:`swarm.core.laws.agent_update` (with the collision
filter on the K nearest agents of ``Sensing.safety`` when ``[safety]`` is on) → forward Euler by dt →
:func:`swarm.core.laws.finish_step` with :func:`swarm.core.order.reset_draw` → publish the
Command (v, ω) and the new AgentState (state at t_{n+1}, this tick's derivatives, flows f_kj).

Zenoh callbacks only queue payloads (:class:`swarm.transport.session.Bus`); decoding, validation
and every computation run on the event loop. Protocol, deadlines and failure handling:
``docs/runtime.md``.
"""

from __future__ import annotations

import asyncio
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import msgspec
import numpy as np

from swarm.agent.delay import (
    DelaySettings,
    Trail,
    age_weight,
    delay_settings,
    feedforward_factor,
    feedforward_published,
    feedforward_row,
    late_row,
    matched_relative,
    motion_rate,
    own_delayed_row,
    ramp_weight,
    shift_s,
)
from swarm.agent.phases import PHASE_MODES, tick_phase
from swarm.agent.table import NeighbourTable
from swarm.compiled import choose_engine, compiled_laws_unsupported
from swarm.compiled.layout import law_mode
from swarm.config import safety_params
from swarm.core import laws, limits, order, tree
from swarm.core import safety as core_safety
from swarm.core.safety import SafetyInput
from swarm.core.state import OwnData, euler_advance
from swarm.errors import ConfigError, MessageError
from swarm.proc.common import (
    Lifecycle,
    Loaded,
    Pacer,
    Samples,
    StopEvent,
    ff_columns,
    keep_by_step,
    latest_by_step,
    row_from_reference,
    state_message,
    swarm_name,
    wait_any,
)
from swarm.sim.graphs import RangeGraph
from swarm.sim.simulator import state_to_local
from swarm.transport.codec import Validator, log_first_reject
from swarm.transport.keys import Kind, SwarmKeys
from swarm.transport.messages import AgentState, Command, ReferenceState, Sensing, Status, agent_who, boot_id
from swarm.transport.session import Bus, Subscription

DT_MAX_FACTOR = 5.0
"""Real time: a tick integrates at most DT_MAX_FACTOR / rate_hz seconds (a stalled loop must not jump)."""


def substeps(dt: float, h_max: float | None) -> tuple[int, float]:
    """(n, h): a late real-time tick's ``dt`` integrated as n Euler steps of h = dt / n ≤ ``h_max`` (None: one).

    The laws' Euler step is stable only up to a step the gains allow: configs/rovers5_turn.toml is at
    dt = 0.05 s and diverges at 0.1 s (`swarm sim --set dt_s=0.1`). A tick delayed by a starved CPU
    (SITL and its gateways on two loaded cores: ticks 2-5 periods apart) must not become one such step,
    so it takes several of at most one period each, the neighbours' data held over them."""
    if h_max is None or dt <= h_max * (1.0 + 1e-9):
        return 1, dt
    n = math.ceil(dt / h_max - 1e-9)
    return n, dt / n


SUBSCRIBE_MARGIN = 0.5
"""Real time, range graph: subscribe to a sensed agent's state once its sensed range is below
r_in + SUBSCRIBE_MARGIN·(r_out − r_in) (at least 5% past r_in), before the hysteresis filter can
let it in at r_in, so its data is there when it joins (see :meth:`AgentProcess._follow`)."""

STATE_RING = 4
"""Real time with a shared epoch: a polled neighbour-state subscription's ring (only the latest
state is used; a full ring at a drain means the loop stalled for 4 of the neighbour's periods)."""

UNSUBSCRIBE_AFTER_S = 2.0
"""Real time, range graph: undeclare a state subscription after this long unwanted (beyond the
subscribe range and not in the filter's range)."""

RECENT_SAMPLES = 1000
"""Status ``age_p99_recent_us``: p99 over the most recent ages at use only (a window past start-up)."""

PERCENTILES_EVERY = 5
"""Real time: a Status refreshes its age/dt percentiles every this many periods (its counters every
period; the last Status, "stopped", always). Percentiles over 20 000 samples cost 0.54-0.86 ms of CPU
in a process that has just woken up: about a twentieth of a 20 Hz agent's main thread if paid every
second (docs/runtime.md)."""

_TRACE = bool(os.environ.get("SWARM_TRACE"))


@dataclass
class AgentOptions:
    k: int
    clock: str = "lockstep"
    rate_hz: float = 20.0
    deadline_s: float = 2.0
    stale_s: float = 0.5
    sensing_timeout_s: float = 0.5
    status_period_s: float = 1.0
    epoch: float | None = None
    name: str | None = None
    engine: str = "auto"
    """Laws of a tick: ``compiled`` (:func:`swarm.compiled.laws.agent_tick`, tracking and rotating), ``numpy``, or
    ``auto`` (compiled where it applies and numba imports, else numpy)."""
    tick_phases: str = "spread"
    """Real time: ``spread`` ticks at this agent's phase of :mod:`swarm.agent.phases` (neighbours apart
    in the period, on the wall clock); ``none`` wherever the process started."""
    predict: bool = True
    """Real time: move each neighbour's row to the time of use (:func:`swarm.core.laws.advance_rows`);
    False uses rows as published (docs/runtime.md, "Neighbour data moved to the time of use"): the
    ``predict = "none"`` of :class:`~swarm.agent.delay.DelaySettings`."""
    delay: DelaySettings | None = None
    """Real time: how neighbour data is moved, weighted and bounded by its age (:mod:`swarm.agent.delay`);
    None: the scenario's ``[runtime.delay]``."""


class TickInputs(NamedTuple):
    """What :meth:`AgentProcess.prepare` hands the laws: M slots, slot 0 the reference (used if
    ``mask[0]``), slots 1.. the neighbours used, every one of them with data. The laws' phase mask
    is ``mask`` without slot 0. Per-slot values are Python lists: one agent's tick makes each an
    array once; a host stacks many agents' lists into one array each."""

    sensing: Sensing
    any_selected: bool
    rows: list[np.ndarray]
    """M packed rows (WIDTH,), each in its sender's frame."""
    O_rel: list[float]
    """The sensed O_kj."""
    r_rel: list[complex]
    """The sensed relative positions, own frame."""
    mask: list[bool]
    ids: list[int]
    """The slots' agent ids (0: the reference)."""
    flow_in: list[float] | None
    """The flows f_jk the neighbours handed this agent (rotating with flow exchange), else None: zeros."""
    own: OwnData
    """Leading axis 1."""
    split: np.ndarray | None
    """(M,): fractions partitioning Φ_k over the slots (rotating with random flow splits), else None: all ones."""
    shift: list[float] | None = None
    """Real time: seconds to move each slot's row by before the laws (:func:`laws.advance_rows`), else None."""
    weight: list[float] | None = None
    """Real time: each slot's weight in [0, 1] (:mod:`swarm.agent.delay`; slot 0 the reference's, 0 if
    unused), else None: the thesis's mask."""
    guard_rel: list[complex] | None = None
    """The collision filter on: the sensed r_jk^k of the K nearest agents of ``Sensing.safety``, nearest first; else None."""
    guard_psi: list[float] | None = None
    """Their headings in own frame, ψ_j − O_k (with :attr:`guard_rel`)."""
    guard_err: list[float] | None = None
    """With ``safety.settled_error_m`` > 0: each sensed body's |ê_j| (:func:`laws.row_error`) from its row
    in a used slot of this tick, +inf for a body with no such row (the settled gate, S12); else None."""

    def law_mask(self) -> np.ndarray:
        """What the laws take as the mask: ``mask`` (bool), or the weights of the used slots (float)."""
        return np.array(self.mask) if self.weight is None else np.array(self.weight) * np.array(self.mask)

    def guard(self, params) -> SafetyInput | None:
        """The filter's input, leading axis 1 (None when the filter is off)."""
        if self.guard_rel is None:
            return None
        K = len(self.guard_rel)
        nbr_err = None if self.guard_err is None else np.array([self.guard_err], float).reshape(1, K)
        return SafetyInput(params, np.array([self.guard_rel], complex).reshape(1, K), np.array([self.guard_psi], float).reshape(1, K),
                           np.ones((1, K), bool), nbr_err=nbr_err)

    def law_rows(self) -> np.ndarray:
        """The rows (M, WIDTH) the laws read: as published, or moved by :attr:`shift`."""
        return np.array(self.rows) if self.shift is None else laws.advance_rows(self.rows, self.shift)


class TickResult(NamedTuple):
    """The fields of :class:`swarm.core.laws.Update` (leading axis 1) that :meth:`AgentProcess.complete`
    reads when it is also given the published row: a compiled tick's or a host's batched result."""

    v: np.ndarray | tuple[float]
    omega: np.ndarray | tuple[float]
    holding: np.ndarray | tuple[bool]
    clamped: np.ndarray | tuple[bool]
    flows_out: np.ndarray | None
    """Read only where flows are handed out (rotating with flow exchange)."""
    safety_status: np.ndarray | tuple[int] | None = None
    """The collision filter's status (:data:`swarm.core.safety.STATUS_NAMES`), None when it is off."""


SAFETY_REASONS = ("", "safety filter: command modified", "safety filter: infeasible, pushing apart",
                  "safety filter: deadlock, keeping right")
"""``Command.reason`` for each status of the collision filter (:data:`swarm.core.safety.STATUS_NAMES`)."""


NO_ROW = np.zeros(laws.WIDTH)
"""The row of an unused slot (the reference slot of an agent that is not pinned, a host's padding)."""
NO_ROW.flags.writeable = False


def _flat_state(s) -> np.ndarray:
    """An :class:`EstimatorState` (leading axis 1) as :func:`swarm.compiled.laws.agent_tick`'s flat vector."""
    return np.concatenate((s.c_hat.view(float), s.z_hat.view(float), s.v_hat, s.psi_hat, s.G_hat.view(float).ravel(),
                           s.G_hat_dot.view(float).ravel(), s.e_hat.view(float), s.theta_hat, s.w, s.varpi_hat))


def _state_of_flat(x: np.ndarray, old):
    """The inverse of :func:`_flat_state` (views of ``x``; ``old`` gives the type)."""
    return type(old)(c_hat=x[0:2].view(complex), z_hat=x[2:4].view(complex), v_hat=x[4:5], psi_hat=x[5:6],
                     G_hat=x[6:10].view(complex).reshape(1, 2), G_hat_dot=x[10:14].view(complex).reshape(1, 2),
                     e_hat=x[14:16].view(complex), theta_hat=x[16:17], varpi_hat=x[18:19], w=x[17:18])


def pick_engine(p, engine: str) -> str:
    """The engine of an agent's tick for laws ``p``: ``numpy`` or ``compiled`` (ConfigError for
    ``compiled`` where it cannot run: :func:`swarm.compiled.compiled_laws_unsupported`, or no numba)."""
    why = None if engine == "numpy" else compiled_laws_unsupported(p)
    if why is None and engine != "numpy":
        try:
            import numba  # noqa: F401
        except ImportError:
            why = ("--engine", "numba is not installed")
    return choose_engine(engine, why, "--engine", "agent")


MASK_DTYPES = (bool, float)
"""The dtypes of the mask a tick hands :func:`swarm.compiled.laws.agent_tick`: :meth:`TickInputs.law_mask`
is bool (lockstep, or real time without age weights) or the float weights of the used slots."""


def warm_compiled_tick(p, dt: float, state: np.ndarray | None = None, guard: core_safety.SafetyParams | None = None, *,
                       batch: bool = False) -> None:
    """Load :func:`swarm.compiled.laws.agent_tick` from numba's cache, compiling it first if the cache has
    none (~8 s a signature). ``swarm run`` calls this once before it starts the agents, so a fresh checkout
    does not compile in every agent process at once, and each agent calls it before it declares itself
    alive, so no tick compiles.

    Every signature a tick can call is loaded (:data:`MASK_DTYPES`): a signature left out is compiled
    in each agent's first tick, on its event loop, all agents at once. That is how a 40-agent
    real-time swarm once never started (18 Dec: the weighted real-time mask was missing, 40 processes
    compiled it at once on 2 cores, none ticked within 180 s; ``tests/agent/test_compiled_tick.py``).
    ``batch``: also :func:`~swarm.compiled.laws.agents_tick`, a lockstep host's call over its agents."""
    from swarm.compiled import laws as compiled_laws

    g = guard if guard is not None else core_safety.SafetyParams()
    x = np.zeros(compiled_laws.N_STATE) if state is None else state
    for mask_dtype in MASK_DTYPES:
        compiled_laws.agent_tick(np.zeros((1, laws.WIDTH)), np.zeros(1), np.zeros(1, complex), np.zeros(1, mask_dtype), 1.0, 0.0, 0.0,
                                 x.copy(), dt, compiled_laws.law_vector(p), bool(p.saturate), p.controller == "integrator", law_mode(p),
                                 np.zeros(1), np.ones(1), 0.0, bool(g.enabled), g.vector(), np.full(1, 10.0 + 0j), np.zeros(1),
                                 np.zeros(core_safety.N_MEMORY), np.full(1, np.inf))
    if batch:  # a lockstep host's step (swarm.agent.host.AgentHost.tick_batch: the bool mask, these dtypes)
        compiled_laws.agents_tick(np.zeros((1, 1, laws.WIDTH)), np.ones(1, np.intp), np.zeros((1, 1)), np.zeros((1, 1), complex),
                                  np.zeros((1, 1), bool), np.ones(1), np.zeros(1), np.zeros(1), x.copy()[None], np.full(1, dt),
                                  compiled_laws.law_vector(p), bool(p.saturate), p.controller == "integrator", law_mode(p), np.zeros((1, 1)),
                                  np.ones((1, 1)), np.zeros(1), bool(g.enabled), g.vector(), np.full((1, 1), 10.0 + 0j),
                                  np.ones(1, np.intp), np.zeros((1, 1)), np.zeros((1, core_safety.N_MEMORY)), np.full((1, 1), np.inf))


class AgentProcess:
    """Agent ``k`` of a scenario; :meth:`run` until the lifecycle's stop event."""

    def __init__(self, loaded: Loaded, opts: AgentOptions, bus: Bus, life: Lifecycle) -> None:
        st = self.setup = loaded.setup
        n_agents = st.d_star.shape[0]
        if not 1 <= opts.k <= n_agents:
            raise ConfigError(f"agent id {opts.k} is not in 1..{n_agents} of this scenario", "--id")
        self.k = k = opts.k
        self.opts = opts
        self.bus = bus
        self.life = life
        self.p = st.params
        self.dt = st.dt
        self.seed = int(st.seeds[0]) if st.seeds else int(st.rng_seed)
        self.keys = SwarmKeys(opts.name or swarm_name(loaded.scenario))
        self.state_key, self.cmd_key, self.status_key = self.keys.state(k), self.keys.cmd(k), self.keys.status(k)
        self.epoch = opts.epoch if opts.epoch is not None else time.time()
        # real time: with an epoch shared by the swarm (swarm run passes it), neighbour states are
        # pulled from Zenoh ring channels at each tick and dated by their publication (on_polled_state);
        # without one, a sender's t_s says nothing here, and they are stamped on arrival (on_state)
        self.poll_states = opts.epoch is not None
        self.dated_by_publication = opts.epoch is not None and opts.clock == "realtime"  # see accept_state
        i = slice(k - 1, k)
        world = st.initial.state_world
        # initial estimates are given in the world frame; the agent starts from them in its own frame
        local = state_to_local(type(world)(*(x[0] for x in world)), st.initial.O[0])
        self.state = type(local)(*(np.array(x[i]) for x in local))
        self.d_star = st.d_star[i].astype(float)
        self.phi = st.phi_law[i].astype(float)
        self.hands_out_flows = self.p.mode == "rotating" and self.p.flow_exchange
        self.flow_random = self.hands_out_flows and st.flow_split != "equal"
        self.split_period_s = st.split_period_s
        from swarm.proc.sessions import state_reliability

        self.state_reliability = state_reliability(loaded.scenario.runtime, opts.clock)  # [runtime.transport] states
        self.delay = opts.delay if opts.delay is not None else delay_settings(
            loaded.scenario.runtime, predict=None if opts.predict else "none")
        g = st.graph
        gap = self.delay.max_age_s  # data back after a silence this long ramps in again (swarm.agent.delay)
        if isinstance(g, RangeGraph):
            self.table = NeighbourTable(k, r_in_m=g.r_in, r_out_m=g.r_out, max_neighbours=g.m,
                                        update_every=st.graph_update_every, stale_s=opts.stale_s, gap_s=gap)
            self.possible_neighbours: set[int] | None = None
        else:
            self.table = NeighbourTable(k, stale_s=opts.stale_s, gap_s=gap)
            self.possible_neighbours = {j for graph in g.graphs for j in graph[k - 1] if j >= 1 and j != k}
        self.validator = Validator(self.keys, silence_s=2.0, on_first_reject=log_first_reject)
        if opts.tick_phases not in PHASE_MODES:
            raise ConfigError(f"tick_phases {opts.tick_phases!r} must be one of {', '.join(PHASE_MODES)}", "tick_phases")
        self.tick_phase: float | None = None  # set by realtime() (a host ticks its agents in its own loop)
        own0 = OwnData(self.d_star, self.phi, np.zeros(1))
        z = np.zeros(1)
        self.row = laws.pack_rows(self.p, own0, self.state, np.zeros(1, complex), z, z, np.zeros((1, 2), complex))[0]
        self.flows: tuple[tuple[int, float], ...] = ()
        self.holding = False
        self.on_tree = st.consensus == "tree"  # the laws on shortest paths to the reference (swarm.core.tree)
        self.hop_unreached = tree.unreached(n_agents)
        self.hop = self.hop_unreached  # published; unknown until the first tick
        self.published_step = -1
        self.seq = {"state": 0, "cmd": 0, "status": 0}
        self.sensing: Sensing | None = None
        self.sensing_at = 0.0
        self.ref_by_step: dict[int, ReferenceState] = {}
        self.ref_latest: ReferenceState | None = None
        self.ref_at = 0.0
        self.ref_back_since = -math.inf  # monotonic s: when the reference's data came back after a gap (ramp_weight)
        self.arrived = StopEvent()
        # real time, [runtime.delay] observer = "matched": what this agent sensed and its own motion a
        # short while back (swarm.agent.delay.matched_relative)
        self.matched = opts.clock == "realtime" and self.delay.observer == "matched"
        self.sensed_trail = Trail(self.delay.max_age_s + 0.1)
        self.motion = Trail(self.delay.max_age_s + 0.1)
        self.motion_integral = 0j
        self.motion_at: float | None = None
        self.motion_rate = 0j
        self.own_delayed = opts.clock == "realtime" and self.delay.own == "delayed"
        self.own_trail = Trail(self.delay.max_age_s + 0.1)  # (t, own published row): own = "delayed"
        self.sends_ff = opts.clock == "realtime" and self.delay.late == "feedforward"
        self.ff_row: np.ndarray | None = None  # the published row with the feedforward derivatives (AgentState.ff)
        self.sensing_t = 0.0  # monotonic s: the time the latest sensing is of (its t_s on a shared epoch, else its arrival)
        self.counters: dict[str, int] = {"ticks": 0, "missed_ticks": 0, "holding_ticks": 0, "clamped_ticks": 0,
                                         "diverged": 0, "uses": 0, "uses_older_than_period": 0, "faded_uses": 0,
                                         "too_old": 0}
        self.diverged_at_s: float | None = None  # swarm time of the first insane update (swarm.core.limits); then it holds
        self.period = 1.0 / opts.rate_hz  # uses of neighbour data older than this are counted (a missed update)
        self.ages = Samples()
        self.dts = Samples()
        self.lateness = Samples()
        self.last_reason = ""
        self.subs = []
        # real time: the reference once pinned, and for a range graph one subscription per sensed
        # neighbour (range-filtered on the wire); see _follow
        self.sensed_subs: dict[int, Subscription] = {}
        self.wanted_at: dict[int, float] = {}  # sensed_subs' ids → when last wanted (monotonic s)
        # _follow's counts: subscriptions made and undeclared, and what the undeclared ones had counted
        self.follow_counts = {"received": 0, "inbox_dropped": 0, "inbox_overflows": 0, "state_subscribes": 0, "state_unsubscribes": 0}
        band = self.table.r_out - self.table.r_in
        self.subscribe_m = self.table.r_in + max(SUBSCRIBE_MARGIN * band, 0.05 * self.table.r_in) if math.isfinite(band) else math.inf
        self.ref_sub: Subscription | None = None
        self.follow_sensed = False
        self.on_published: Callable[[AgentState], None] | None = None  # a host's in-process delivery
        self.on_command: Callable[[Command], None] | None = None  # a host's CommandBatch (instead of agent/<k>/cmd)
        self.held_puts: list[tuple[str, AgentState]] | None = None
        """A lockstep host's list: the state puts wait there until the host has put the step's CommandBatch
        (the world's critical path), then go out in order (:meth:`AgentHost.lockstep`); None: put at once."""
        self.held_states: list[tuple[AgentProcess, int, float]] | None = None
        """A lockstep host's list: a tick's :meth:`publish_state` (the message built, handed to the hosted
        agents in-process, put) waits there until the host has put the step's CommandBatch, then is made
        in order (:meth:`AgentHost.publish_held`); None: at once, before the tick's Command."""
        self._percentiles: dict[str, int] = {}
        iv = self.p.intervals
        self.v_lim = (iv.v_lo, iv.v_hi)
        self.om_lim = (iv.omega_lo, iv.omega_hi)
        self.guard = st.safety
        self.last_step = round(st.duration / st.dt)  # lockstep: the world's final step, whose command it never applies
        if self.guard.enabled and opts.clock == "realtime" and loaded.scenario.safety.margin_m is None:
            # the default margin is one tick of delay: in real time the tick is the period, not dt_s
            # (the sensing range stays the scenario's, the one the world and the gateways report)
            sc = loaded.scenario
            fixed = msgspec.structs.replace(sc, safety=msgspec.structs.replace(sc.safety, range_m=self.guard.range_m))
            self.guard = safety_params(fixed, loaded.bounds, tick_s=1.0 / opts.rate_hz)
        self.safety_memory = np.zeros(core_safety.N_MEMORY)
        """The collision filter's memory (S9, :func:`swarm.core.safety.filter_step`), carried from tick to tick."""
        if self.guard.enabled:
            self.counters.update(safety_ticks=0, safety_modified=0, safety_infeasible=0, safety_deadlock=0)
        self.engine = pick_engine(self.p, opts.engine)
        if self.engine == "compiled":
            from swarm.compiled import laws as compiled_laws  # imports numba: only here

            self._laws = compiled_laws
            self._law_vector = compiled_laws.law_vector(self.p)
            self._saturate = bool(self.p.saturate)
            self._integrator = self.p.controller == "integrator"
            self._d_star0, self._phi0 = float(self.d_star[0]), float(self.phi[0])
            self._mode = law_mode(self.p)  # a random flow partition comes drawn, in TickInputs.split
            self._flat: tuple[object, np.ndarray] | None = None  # (state, its flat vector) of the last compiled tick
            self._guard_vector = self.guard.vector()
            warm_compiled_tick(self.p, self.dt, _flat_state(self.state), self.guard)  # load (or compile) now, not in the first tick

    # ---- inputs (on the event loop, via the Bus inboxes) -----------------------------------------------------
    def _validated(self, key: str, payload: bytes):
        try:
            return self.validator(key, payload)
        except MessageError:
            return None  # counted by the validator, dropped

    def on_sensing(self, key: str, payload: bytes, arrived_s: float | None = None) -> None:
        got = self._validated(key, payload)
        if got is not None:
            self.accept_sensing(got[1], arrived_s)

    def accept_sensing(self, msg: Sensing, arrived_s: float | None = None) -> None:
        """A validated Sensing for this agent (also fed directly by :mod:`swarm.agent.host`)."""
        if self.sensing is not None and self.opts.clock == "lockstep" and 0 <= msg.step < self.sensing.step:
            self.validator.counter["late_step"] += 1  # an older step's sensing arriving late: never step back
            return
        self.sensing, self.sensing_at = msg, time.monotonic() if arrived_s is None else arrived_s
        if self.matched:
            age = max(0.0, time.time() - self.epoch - msg.t_s) if self.dated_by_publication else 0.0
            self.sensing_t = self.sensing_at - age
            seen = {r.id: complex(*r.r_rel) for r in msg.neighbours}
            if msg.reference is not None:
                seen[0] = complex(*msg.reference.r_rel)
            self.sensed_trail.add(self.sensing_t, seen)
        if self.follow_sensed:
            self._follow(msg)
        if _TRACE and msg.step % 50 == 0:
            print(f"agent {self.k} sensing {msg.step} at {time.time() % 100:.4f}", file=sys.stderr)
        self.arrived.set()

    def _follow(self, msg: Sensing) -> None:
        """Real time: subscribe to the reference once this agent is pinned and, for a range graph,
        range-filter on the wire: hold a subscription to ``agent/<j>/state`` exactly while ``j`` is
        wanted, i.e. in the hysteresis filter's range or sensed closer than :attr:`subscribe_m`
        (between r_in and r_out, so a joining neighbour's data has arrived by the time the filter
        lets it in at r_in), and undeclare it once ``j`` has been unwanted for
        :data:`UNSUBSCRIBE_AFTER_S`. An agent then receives about the states it uses, not those of
        everyone it ever sensed (N = 10 benchmark circle: 9.5 states a tick received for 4.2 used,
        when subscriptions were kept forever)."""
        if msg.reference is not None and self.ref_sub is None:
            self.ref_sub = self.bus.subscribe(self.keys.reference_state(), self.on_reference, poll=True)
            self.subs.append(self.ref_sub)
        if self.possible_neighbours is not None:
            return
        now, wanted_at, near, table = self.sensing_at, self.wanted_at, self.subscribe_m, self.table
        for rel in msg.neighbours:
            j = rel.id
            if j == self.k or j == 0 or not (rel.range_m < near or table.in_range(j)):
                continue
            wanted_at[j] = now
            if j not in self.sensed_subs:
                key = self.keys.state(j)
                self.sensed_subs[j] = (self.bus.subscribe(key, self.on_polled_state, poll=True, capacity=STATE_RING)
                                       if self.poll_states else self.bus.subscribe(key, self.on_state, wake=False))
                self.follow_counts["state_subscribes"] += 1
        for j in [j for j, t in wanted_at.items() if now - t > UNSUBSCRIBE_AFTER_S]:
            self._unsubscribe(j)

    def _unsubscribe(self, j: int) -> None:
        sub = self.sensed_subs.pop(j)
        del self.wanted_at[j]
        sub.drain()  # what already arrived is counted (and stored) like any other delivery
        sub.undeclare()
        r = self.follow_counts
        r["received"] += sub.delivered
        r["inbox_dropped"] += sub.dropped
        r["inbox_overflows"] += sub.overflows
        r["state_unsubscribes"] += 1

    def on_reference(self, key: str, payload: bytes, arrived_s: float | None = None) -> None:
        got = self._validated(key, payload)
        if got is not None:
            self.accept_reference(got[1], arrived_s)

    def accept_reference(self, msg: ReferenceState, arrived_s: float | None = None) -> None:
        """A validated ReferenceState (also fed directly by :mod:`swarm.agent.host`)."""
        now = time.monotonic() if arrived_s is None else arrived_s
        if self.ref_latest is not None and now - self.ref_at > self.delay.max_age_s:
            self.ref_back_since = now  # back after a gap: ramps in (swarm.agent.delay)
        self.ref_latest, self.ref_at = msg, now
        if msg.step >= 0:
            keep_by_step(self.ref_by_step, msg.step, msg)
        self.arrived.set()

    def _neighbour_state(self, key: str, payload: bytes) -> AgentState | None:
        """A received state validated, or None (rejected and counted, or our own publication)."""
        if key == self.state_key:
            return None
        try:
            return self.validator(key, payload)[1]
        except MessageError:
            return None

    def on_state(self, key: str, payload: bytes, arrived_s: float | None = None) -> None:
        msg = self._neighbour_state(key, payload)
        if msg is not None:
            self.accept_state(msg, now_s=arrived_s)

    def on_polled_state(self, key: str, payload: bytes, drained_s: float) -> None:
        """A neighbour state pulled from its ring at monotonic ``drained_s``: received then for its
        staleness (it arrived after the previous drain, at most a period earlier), and published at
        its ``t_s`` on the clock of the shared epoch, never later than the drain, for its age at use,
        which then includes the transport. A sender whose clock runs ahead is dated by the drain; one
        on another epoch shows as old data in the ages, and is still used while it keeps arriving."""
        msg = self._neighbour_state(key, payload)
        if msg is not None:
            self.accept_state(msg, now_s=drained_s)

    def accept_state(self, msg: AgentState, row: np.ndarray | None = None, now_s: float | None = None,
                     published_s: float | None = None) -> None:
        """A validated neighbour AgentState received at monotonic ``now_s`` (default: now; ``row``: its
        packed row if already computed, shared by a host; ``published_s``: when it was published, if known).

        In real time on a shared epoch, a state's publication is its ``t_s`` on the swarm clock, never
        later than its receipt: its age at use then includes the transport, whichever way it came
        (pulled, stamped on arrival, or fanned out by a host). Without a shared epoch (or in lockstep,
        whose ``t_s`` is simulated time) it is dated by its receipt."""
        if msg.mode != self.p.mode:
            self.validator.counter["mode"] += 1
            return
        now_s = time.monotonic() if now_s is None else now_s
        if published_s is None and self.dated_by_publication:
            published_s = now_s - max(0.0, time.time() - self.epoch - msg.t_s)
        self.table.update(msg, now_s, row, published_s)
        self.arrived.set()

    def on_alive(self, key: str, alive: bool) -> None:
        try:
            parsed = self.keys.parse(key)
            self.validator.note_alive(key, alive)
        except MessageError:
            self.validator.counter["key"] += 1
            return
        if parsed.kind is Kind.ALIVE and parsed.agent not in (0, self.k):
            self.table.set_alive(parsed.agent, alive)
            self.arrived.set()

    # ---- one tick ------------------------------------------------------------------------------------------------
    def tick(self, s: Sensing, ref: ReferenceState | None, step: int, draw_step: int, dt: float, h_max: float | None = None) -> None:
        """Agent k's update for the sensing ``s``; publishes Command and AgentState. ``h_max``: the
        longest Euler step (real time: the period; :func:`substeps`), None: one step of ``dt``."""
        cpu0 = time.thread_time()
        tin = self.prepare(s, ref, step, draw_step)
        n_sub, h = substeps(dt, h_max)
        if n_sub > 1:
            self.counters["substepped_ticks"] = self.counters.get("substepped_ticks", 0) + 1
        if self.engine == "compiled":
            self._tick_compiled(tin, step, draw_step, h, n_sub)
        else:
            M = len(tin.ids)
            mask = np.array([tin.mask])
            phase = mask.copy()
            phase[0, 0] = False
            flow_in = np.zeros((1, M)) if tin.flow_in is None else np.array([tin.flow_in])
            weight = None if tin.weight is None else np.array([tin.weight])
            view = laws.unpack_neighbours(tin.law_rows()[None], np.array([tin.O_rel]), np.array([tin.r_rel]), mask, phase, flow_in,
                                          weight)
            split = np.ones((1, M)) if tin.split is None else tin.split[None]
            guard = tin.guard(self.guard)
            if guard is not None:  # the filter's memory (S9), advanced by every sub-step
                guard = guard._replace(memory=self.safety_memory[None], dt=h)
            draw = order.reset_draw(self.seed, np.array([self.k]), draw_step)
            new_state = self.state
            for _ in range(n_sub):  # the neighbours' data held over the sub-steps (substeps)
                u = laws.agent_update(self.p, tin.own, new_state, view, split, guard)
                new_state = laws.finish_step(self.p, euler_advance(new_state, u.deriv, h), draw)
                if guard is not None:
                    guard = guard._replace(memory=u.safety_memory)
            if guard is not None:
                self.safety_memory = np.array(u.safety_memory[0])
            self.complete(tin, u, new_state, step)
        self.counters["tick_cpu_us"] = self.counters.get("tick_cpu_us", 0) + int(1e6 * (time.thread_time() - cpu0))

    def _tick_compiled(self, tin: TickInputs, step: int, draw_step: int, dt: float, n_sub: int = 1) -> None:
        """The laws, Euler step, weight reset (:func:`laws.finish_step`) and published row of :meth:`tick` in
        :func:`swarm.compiled.laws.agent_tick` (``n_sub`` times, each of ``dt``: :func:`substeps`)."""
        flat = self.flat_state()
        M = len(tin.ids)
        flow_in = np.zeros(M) if tin.flow_in is None else np.array(tin.flow_in)
        split = np.ones(M) if tin.split is None else tin.split
        w_draw = self.reset_draw(draw_step)
        on = tin.guard_rel is not None
        g_rel = np.array(tin.guard_rel if on else (), complex)
        g_psi = np.array(tin.guard_psi if on else (), float)
        g_err = np.array(tin.guard_err, float) if tin.guard_err is not None else np.full(g_psi.shape[0], np.inf)
        rows, O_rel, r_rel, mask = tin.law_rows(), np.array(tin.O_rel), np.array(tin.r_rel), tin.law_mask()
        all_finite = True
        for _ in range(n_sub):
            new, row, v, om, holding, clamped, finite, flows_out, status = self._laws.agent_tick(
                rows, O_rel, r_rel, mask, self._d_star0, self._phi0, tin.sensing.psi,
                flat, float(dt), self._law_vector, self._saturate, self._integrator, self._mode, flow_in, split, w_draw,
                on, self._guard_vector, g_rel, g_psi, self.safety_memory, g_err)  # fmt: skip
            all_finite = all_finite and finite
            flat = new
        self.finish_compiled(tin, step, new, row, v, om, holding, clamped, flows_out, status, all_finite)

    def flat_state(self) -> np.ndarray:
        """The state as the compiled kernel's flat vector (the last compiled tick's, while it is the state)."""
        return self._flat[1] if self._flat is not None and self._flat[0] is self.state else _flat_state(self.state)

    def reset_draw(self, draw_step: int) -> float:
        """The weight reset's draw of a tick (:func:`swarm.core.order.reset_draw`; 0 where no flows are handed out)."""
        return float(order.reset_draw(self.seed, self.k, draw_step)) if self.hands_out_flows else 0.0

    def finish_compiled(self, tin: TickInputs, step: int, new: np.ndarray, row: np.ndarray, v: float, om: float, holding: bool,
                        clamped: bool, flows_out: np.ndarray, status: int, finite: bool, sane: bool | None = None) -> None:
        """Accept a compiled tick's result (:func:`swarm.compiled.laws.agent_tick`'s, or this agent's part of
        :func:`~swarm.compiled.laws.agents_tick`'s): :meth:`complete` with the published ``row``, sane when
        ``finite`` and the row passes :func:`swarm.core.limits.sane_rows` (``sane``: that check made already)."""
        few = TickResult((v,), (om,), (holding,), (clamped,), flows_out[None], (status,) if tin.guard_rel is not None else None)
        if sane is None:
            sane = finite and bool(limits.sane_rows(row, self.state.varpi_hat[0]))
        new_state = _state_of_flat(new, self.state)
        self.complete(tin, few, new_state, step, sane, row)
        if self.state is new_state:  # accepted: its fields are views of ``new``, the next tick's input as it is
            self._flat = (new_state, new)

    def prepare(self, s: Sensing, ref: ReferenceState | None, step: int, draw_step: int) -> TickInputs:
        """The law inputs of one tick: neighbours selected and used, their rows, the sensed geometry,
        as Python lists (per-slot numpy stores cost more than the laws on this path)."""
        now = time.monotonic()
        table, dt, period, ages = self.table, self.dt, self.period, self.ages
        rels = table.select(s.neighbours, step)
        sref = s.reference
        realtime = step < 0
        delay = self.delay
        # real time: every slot weighted by the age of its data and moved to the time of use
        # (swarm.agent.delay: by the age since publication, transport included; laws.advance_rows); data
        # older than max_age_s is left out. The move is bounded by max_age_s: a sender whose clock lags
        # the epoch (its data dated long ago) shows in the ages, but is never extrapolated without bound.
        shift = [] if realtime and delay.predict != "none" else None
        weight = [] if realtime else None
        counters = self.counters
        if sref is not None and ref is not None:
            rows, O_rel, r_rel, mask = [row_from_reference(ref)], [sref.O_rel], [complex(*sref.r_rel)], [True]
            if realtime:
                age_arr = now - self.ref_at
                age = max(0.0, time.time() - self.epoch - ref.t_s) if self.dated_by_publication else age_arr
                w = age_weight(age, delay) * ramp_weight(now - self.ref_back_since, delay)
                if w <= 0.0:
                    counters["too_old"] += age >= delay.max_age_s
                    mask = [False]
                weight.append(w if mask[0] else 0.0)
                if shift is not None:
                    shift.append(shift_s(age, age_arr, period, delay, reference=True) if mask[0] else 0.0)
        else:
            rows, O_rel, r_rel, mask = [NO_ROW], [0.0], [0j], [False]
            if realtime:
                weight.append(0.0)
                if shift is not None:
                    shift.append(0.0)
        matched = self.matched and realtime
        if matched:
            if self.motion_at is not None:
                self.motion_integral += (now - self.motion_at) * self.motion_rate
            self.motion_at = now
            self.motion.add(now, self.motion_integral)
            if mask[0] and now - self.sensing_t > period:  # the reference's sensing moved to now
                got = matched_relative(self.sensing_t, self.sensed_trail, 0, self.motion)
                if got is not None:
                    r_rel[0] = got
        own_delayed = self.own_delayed and realtime
        if own_delayed:
            self.own_trail.add(now, self.row)
        phi_k = float(self.phi[0])
        ids = [0]
        hop_l: list[int | None] | None = [] if self.on_tree else None
        flows = [0.0] if self.hands_out_flows else None
        k = self.k
        old = faded = 0
        for rel in rels:
            e = table.use(rel.id, step, dt, now)
            if e is None:
                continue
            age = now - e.published_s
            if realtime:
                w = age_weight(age, delay) * ramp_weight(now - table.back_since(rel.id), delay)
                if w <= 0.0:
                    counters["too_old"] += age >= delay.max_age_s
                    continue
                weight.append(w)
                faded += w < 1.0
            ages.add(age)
            old += age > period
            moved = 0.0
            row = e.row
            if shift is not None:
                moved = shift_s(age, now - e.received_s, period, delay)
                behind = min(age, delay.max_age_s) - period - moved  # s the moved row's values are still behind now
                if delay.late == "feedforward" and behind > 1e-9:
                    row, moved = late_row(row, ff_columns(e.message), moved, behind, period, delay)
                shift.append(moved)
            behind = min(age, delay.max_age_s) - period - moved
            if realtime and behind > 1e-9:  # older than its move covers (swarm.agent.delay)
                then = self.own_trail.at(now - behind) if own_delayed else None
                if then is not None:
                    row = own_delayed_row(row, rel.O_rel, phi_k, self.row, then[1])
                c = feedforward_factor(behind, period, delay)
                if c != 1.0:
                    row = feedforward_row(row, c)
            rows.append(row)
            O_rel.append(rel.O_rel)
            got = matched_relative(now - behind, self.sensed_trail, rel.id, self.motion) if matched and behind > 1e-9 else None
            r_rel.append(complex(*rel.r_rel) if got is None else got)
            ids.append(rel.id)
            if hop_l is not None:
                hop_l.append(e.message.hop)
            if flows is not None:
                flows.append(next((f for j, f in e.message.flows if j == k), 0.0))
        used = len(ids) - 1
        mask += [True] * used
        if self.on_tree:  # only the parents' data (swarm.core.tree): counts of the slots in ids' order, 0 the reference's
            H = self.hop_unreached
            h, parents = tree.hops_and_parents(np.array([0] + [H if x is None else x for x in hop_l]), np.array(mask), H)
            self.hop = int(h)
            mask = parents.tolist()
        counters["uses"] += used
        counters["uses_older_than_period"] += old
        counters["faded_uses"] += faded
        own = OwnData(self.d_star, self.phi, np.array([s.psi]))
        split = None
        if self.flow_random:  # one random partition per split period of swarm time (order.split_index)
            t = step * self.dt if step >= 0 else time.time() - self.epoch
            split = order.split_fractions(self.seed, np.array([k]), order.split_index(t, self.split_period_s), np.array([ids]))[0]
        guard_rel = guard_psi = guard_err = None
        if self.guard.enabled:  # the K nearest sensed bodies, nearest first, ties by id (as swarm sim picks them)
            g = self.guard
            near = sorted((b for b in s.safety if b.id != k and b.id != 0 and b.range_m <= g.range_m), key=lambda b: (b.range_m, b.id))
            near = near[:g.max_neighbours]
            guard_rel = [complex(*b.r_rel) for b in near]
            guard_psi = [b.psi_rel_rad for b in near]
            if g.settled_error_m > 0.0:  # (S12): |ê_j| from the row of a used slot (ids[0] is the reference's)
                slot = {}
                for m in range(len(ids) - 1, 0, -1):  # the first used slot of each id wins
                    if mask[m]:
                        slot[ids[m]] = m
                guard_err = [float(laws.row_error(np.asarray(rows[slot[b.id]]))) if b.id in slot else math.inf for b in near]
        return TickInputs(s, bool(rels), rows, O_rel, r_rel, mask, ids, flows, own, split, shift, weight, guard_rel, guard_psi,
                          guard_err)

    def complete(self, tin: TickInputs, u: laws.Update, new_state, step: int, sane: bool | None = None,
                 row: np.ndarray | None = None) -> None:
        """Accept the laws' result of :meth:`prepare`'s inputs (leading axis 1): state, counters, publications.
        A caller that ran many agents at once may pass ``row`` (:func:`laws.pack_published` of this
        agent) and ``sane`` (every field of ``new_state`` is finite and ``row`` passes
        :func:`swarm.core.limits.sane_rows`); ``u`` then needs only v, omega, holding, clamped and
        flows_out. An update that is not sane, or any update after one, is the divergence guard's:
        the agent holds with its last sane state, for the rest of the run, and reports it."""
        s, ids = tin.sensing, tin.ids
        before = self.state
        M = len(ids)
        v, om = float(u.v[0]), float(u.omega[0])
        holding = bool(u.holding[0])
        if self.diverged_at_s is None:
            if sane is None:
                with np.errstate(all="ignore"):
                    row = laws.pack_published(self.p, tin.own, new_state, u)[0]
                    sane = bool(limits.sane_rows(row, new_state.varpi_hat[0]))
            if not (sane and math.isfinite(v) and math.isfinite(om)):  # the divergence guard (swarm.core.limits): from now on this agent holds
                self.diverged_at_s = max(0.0, step * self.dt if step >= 0 else time.time() - self.epoch)
                self.counters["diverged"] = 1
                self.counters["diverged_at_ms"] = round(1000.0 * self.diverged_at_s)
        if self.diverged_at_s is not None:
            v = om = 0.0
            holding = True
            reason = f"diverged at t = {self.diverged_at_s:.2f} s: state non-finite or beyond the magnitude limits; holding"
        else:
            if self.sends_ff:  # swarm.agent.delay.feedforward_terms of the rows the laws used
                self.ff_row = feedforward_published(row, tin.law_rows(), np.asarray(tin.O_rel, dtype=float),
                                                    tin.law_mask().astype(float), float(tin.own.phi_star[0]))
            self.state = new_state
            self.row = row
            if self.hands_out_flows:  # f_kj of Definition 4.2 / (4.4): other modes hand out none
                self.flows = tuple((ids[i], float(u.flows_out[0, i])) for i in range(1, M))
            reason = ""
            if holding:
                reason = "no neighbours sensed" if not tin.any_selected and s.reference is None else "neighbour data stale or missing"
            applied = step < 0 or step < self.last_step  # lockstep: the world never applies the answer to its final sensing
            if tin.guard_rel is not None and u.safety_status is not None and applied:  # the filter ran in the laws (ê saw its v)
                status = int(u.safety_status[0])
                c = self.counters
                c["safety_ticks"] += 1
                c["safety_modified"] += status == core_safety.MODIFIED
                c["safety_infeasible"] += status == core_safety.INFEASIBLE
                c["safety_deadlock"] += status == core_safety.DEADLOCK_BREAK
                if status != core_safety.NOMINAL:
                    reason = f"{reason}; {SAFETY_REASONS[status]}" if reason else SAFETY_REASONS[status]
        v = min(max(v, self.v_lim[0]), self.v_lim[1])
        om = min(max(om, self.om_lim[0]), self.om_lim[1])
        if self.matched:  # held until the next tick, as the command is (swarm.agent.delay.matched_relative)
            self.motion_rate = complex(motion_rate(float(before.v_hat[0]), float(before.psi_hat[0]), v, float(tin.own.psi[0])))
        self.holding = holding
        self.last_reason = reason
        self.counters["ticks"] += 1
        self.counters["holding_ticks"] += int(holding)
        self.counters["clamped_ticks"] += int(bool(u.clamped[0]))
        self.counters["neighbours"] = M - 1 + bool(tin.mask[0])  # every neighbour slot of prepare() is used
        if step >= 0:
            t_cmd, t_next, next_step = step * self.dt, (step + 1) * self.dt, step + 1
        else:
            t_cmd = t_next = time.time() - self.epoch
            next_step = -1
        if self.held_states is None:
            self.publish_state(next_step, t_next)
        else:
            self.held_states.append((self, next_step, t_next))
        self.send_command(Command(agent=self.k, seq=self._seq("cmd"), t_s=max(0.0, t_cmd), step=step, v_m_s=v, omega_rad_s=om,
                                  holding=holding, reason=reason[:64], boot=boot_id()))

    def send_command(self, cmd: Command) -> None:
        """Put ``cmd`` on ``agent/<k>/cmd``, or hand it to a host's :attr:`on_command` (its CommandBatch)."""
        if self.on_command is not None:
            self.on_command(cmd)
        else:
            self.bus.publish(self.cmd_key, cmd)

    def publish_state(self, step: int, t_s: float) -> None:
        msg = state_message(self.k, self._seq("state"), max(0.0, t_s), step, self.p.mode, self.row, float(self.state.varpi_hat[0]),
                            self.flows, self.holding, self.ff_row if self.sends_ff else None, self.hop if self.on_tree else None)
        if self.held_puts is None:
            self.bus.publish(self.state_key, msg)
        else:
            self.held_puts.append((self.state_key, msg))
        self.published_step = max(self.published_step, step)
        if self.on_published is not None:
            self.on_published(msg)

    def hold(self, step: int, reason: str) -> None:
        """Publish a holding command without running the laws (no sensing at all)."""
        self.holding = True
        self.last_reason = reason
        self.counters["holding_ticks"] += 1
        t = step * self.dt if step >= 0 else time.time() - self.epoch
        self.send_command(Command(agent=self.k, seq=self._seq("cmd"), t_s=max(0.0, t), step=step, v_m_s=0.0, omega_rad_s=0.0,
                                  holding=True, reason=reason[:64], boot=boot_id()))

    def _seq(self, stream: str) -> int:
        self.seq[stream] += 1
        return self.seq[stream] - 1

    # ---- loops -------------------------------------------------------------------------------------------------
    async def _wait(self, timeout: float) -> None:
        self.arrived.clear()
        await wait_any(timeout, self.arrived, self.life.stop)

    def lockstep_missing(self, s: Sensing, n: int) -> bool:
        """Lockstep: is data of step ``n`` still missing for ``s`` (a live sensed neighbour's state, the reference's)?"""
        if s.reference is not None and n not in self.ref_by_step:
            return True
        return any(r.id not in (0, self.k) and self.table.alive(r.id) and not self.table.has_step(r.id, n) for r in s.neighbours)

    def lockstep_ref(self, n: int) -> ReferenceState | None:
        """Lockstep: the reference of step ``n``, or the latest of an earlier step while not stale (the
        reference runs ahead: never a later one)."""
        ref = self.ref_by_step.get(n)
        if ref is None:
            ref = latest_by_step(self.ref_by_step, n)
            if ref is not None and (n - ref.step) * self.dt > self.opts.stale_s:
                ref = None
        return ref

    def lockstep_dt(self, s: Sensing) -> float:
        """Lockstep: the step a tick on ``s`` integrates over (the world's, else the scenario's)."""
        return s.dt_s if s.dt_s > 0 else self.dt

    def lockstep_tick(self, s: Sensing, n: int) -> None:
        """Lockstep: the tick of step ``n`` on ``s`` with the step's reference (:meth:`lockstep_ref`)."""
        self.tick(s, self.lockstep_ref(n), n, n, self.lockstep_dt(s))

    async def lockstep(self) -> None:
        last = -1
        while not self.life.stop.is_set():
            s = self.sensing
            if s is None or s.step <= last:
                await self._wait(1.0)
                continue
            n = s.step
            if self.published_step < n:  # first step we take part in (start, or a restarted process)
                self.publish_state(n, n * self.dt)
            t_wait0 = time.monotonic()
            self.counters["sensing_lag_us"] = self.counters.get("sensing_lag_us", 0) + int(1e6 * (t_wait0 - self.sensing_at))
            deadline = t_wait0 + self.opts.deadline_s
            while not self.life.stop.is_set():
                s = self.sensing if self.sensing.step == n else s
                if not self.lockstep_missing(s, n):
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    self.counters["missed_ticks"] += 1
                    break
                await self._wait(remaining)
            if self.life.stop.is_set():
                return
            self.counters["data_wait_us"] = self.counters.get("data_wait_us", 0) + int(1e6 * (time.monotonic() - t_wait0))
            t_tick0 = time.monotonic()
            self.lockstep_tick(s, n)
            self.counters["tick_us"] = self.counters.get("tick_us", 0) + int(1e6 * (time.monotonic() - t_tick0))
            if _TRACE and n % 50 == 0:
                t_done = time.monotonic()
                print(f"agent {self.k} tick {n} waited {1e3 * (t_tick0 - t_wait0):.2f} ms, computed {1e3 * (t_done - t_tick0):.2f} ms, "
                      f"done at {time.time() % 100:.4f}", file=sys.stderr)
            last = n

    async def realtime(self) -> None:
        period = 1.0 / self.opts.rate_hz
        if self.opts.tick_phases == "spread":
            self.tick_phase = tick_phase(self.setup, self.k)
        pacer = Pacer(period, self.life.stop, phase=self.tick_phase)
        last_tick = None
        count = 0
        while not self.life.stop.is_set():
            missed = await pacer.wait()
            if missed is None:
                return
            self.counters["missed_ticks"] += missed
            cpu0 = time.thread_time()
            self.drain_inputs()
            self.counters["inputs_cpu_us"] = self.counters.get("inputs_cpu_us", 0) + int(1e6 * (time.thread_time() - cpu0))
            now = time.monotonic()
            self.lateness.add(now - pacer.deadline)
            dt = period if last_tick is None else min(now - last_tick, DT_MAX_FACTOR * period)
            last_tick = now
            count += self.realtime_step(now, dt, count)

    def drain_inputs(self) -> None:
        """Real time: hand what arrived since the last tick to the handlers (states first, sensing last)."""
        for sub in [*self.sensed_subs.values(), *self.subs[::-1]]:
            sub.drain()

    def realtime_step(self, now: float, dt: float, count: int) -> int:
        """One real-time tick at monotonic ``now`` integrating ``dt``; 1 if the laws ran (``count`` = draw step), else 0."""
        self.dts.add(dt)
        s = self.sensing
        if s is None or now - self.sensing_at > self.opts.sensing_timeout_s:
            self.hold(-1, "no sensing")
            self.publish_state(-1, time.time() - self.epoch)
            return 0
        ref = self.ref_latest if self.ref_latest is not None and now - self.ref_at <= self.opts.stale_s else None
        self.tick(s, ref, -1, count, dt, h_max=self.period)
        return 1

    def status(self, state: str = "running", percentiles: bool = True) -> None:
        """Publish this agent's Status. ``percentiles=False``: reuse the last percentiles
        (:data:`PERCENTILES_EVERY`; a host refreshes them for a fifth of its agents each period)."""
        c = dict(self.counters)
        c.update({k: int(v) for k, v in self.validator.counter.as_status_counters().items()})
        c["restarts_seen"] = sum(t.restarts for t in self.validator.trackers.values())
        c["seq_recoveries"] = sum(t.recoveries for t in self.validator.trackers.values())
        subs = [*self.subs, *self.sensed_subs.values()]
        r = self.follow_counts
        c["inbox_dropped"] = r["inbox_dropped"] + sum(sub.dropped for sub in subs)
        c["inbox_overflows"] = r["inbox_overflows"] + sum(sub.overflows for sub in subs)
        c["received"] = r["received"] + sum(sub.delivered for sub in subs)
        c["state_subscriptions"] = len(self.sensed_subs)
        c["state_subscribes"] = r["state_subscribes"]
        c["state_unsubscribes"] = r["state_unsubscribes"]
        c["stale_uses"] = self.table.stale_uses
        c["session_reopens"] = getattr(self.bus, "reopens", 0)  # Bus.watch_links (a test's bus may not have it)
        if self.on_tree:
            c["hop"] = self.hop  # its shortest path to the reference (swarm.core.tree; N + 1: none known)
        if percentiles or not self._percentiles:
            p = self._percentiles = {}
            age_p50, age_p99 = self.ages.percentiles((50, 99))
            p["age_p50_us"] = int(1e6 * age_p50)
            p["age_p99_us"] = int(1e6 * age_p99)
            p["age_p99_recent_us"] = int(1e6 * self.ages.percentile(99, last=RECENT_SAMPLES))
            if self.dts.count:
                dt_p50, dt_p99 = self.dts.percentiles((50, 99))
                p["dt_p50_us"] = int(1e6 * dt_p50)
                p["dt_p99_us"] = int(1e6 * dt_p99)
                p["late_p99_us"] = int(1e6 * max(0.0, self.lateness.percentile(99)))
        c.update(self._percentiles)
        c["age_samples"] = self.ages.count
        c = {k: max(0, int(v)) for k, v in c.items()}
        self.bus.publish(self.status_key, Status(who=agent_who(self.k), seq=self._seq("status"),
                                                          t_s=max(0.0, time.time() - self.epoch), state=state,
                                                          detail=self.last_reason[:1024], counters=c, boot=boot_id()))

    async def status_loop(self) -> None:
        n = 0
        while not self.life.stop.is_set():
            self.status(percentiles=n % PERCENTILES_EVERY == 0)
            n += 1
            await self.life.stop.sleep(self.opts.status_period_s)

    async def run(self) -> None:
        keys, bus = self.keys, self.bus
        # Real time reads its inputs on its own clock: samples wait in their inboxes (no event-loop
        # wake-up per sample) and are drained at each tick (drain_inputs). Lockstep waits for
        # arrivals, so its subscriptions wake the loop.
        realtime = self.opts.clock == "realtime"
        wake = not realtime
        self.subs = [  # real time: sensing pulled at each tick (its arrival only feeds the sensing timeout)
            bus.subscribe(keys.sensing(self.k), self.on_sensing, wake=wake, poll=realtime),
            bus.subscribe_liveliness(keys.all_alive(), self.on_alive),
        ]
        if realtime:
            self.follow_sensed = True  # reference and (range graph) neighbour states: see _follow
        else:
            self.subs.append(bus.subscribe(keys.reference_state(), self.on_reference))
        if self.possible_neighbours is not None:
            # only the agents the scenario's graphs can make neighbours (each delivery costs ~0.1 ms of CPU)
            self.subs += [bus.subscribe(keys.state(j), self.on_state, wake=wake) for j in sorted(self.possible_neighbours)]
        elif not realtime:
            # lockstep, range graph: every state. Subscribing per sensed agent would make a step that
            # was published before the new subscription took effect wait out the deadline.
            self.subs.append(bus.subscribe(keys.all_states(), self.on_state))
        # declared before any put (options apply only then); real-time states best-effort by default
        bus.publisher(keys.state(self.k), reliability=self.state_reliability)
        bus.publisher(keys.cmd(self.k), reliability=self.state_reliability)
        bus.declare_token(keys.alive(self.k))
        loop = self.lockstep() if self.opts.clock == "lockstep" else self.realtime()
        async with asyncio.TaskGroup() as tg:
            tg.create_task(loop, name=f"agent{self.k}-ticks")
            tg.create_task(self.status_loop(), name=f"agent{self.k}-status")
            tg.create_task(self.life.watchdog(), name=f"agent{self.k}-watchdog")
        self.status("stopped")
