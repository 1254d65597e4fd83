"""Many agents in one process: ``swarm agents --ids 1-200`` (large simulated swarms).

Every hosted agent is a :class:`swarm.agent.runtime.AgentProcess` (same tick, laws, table, status
and publications as ``swarm agent``); only the inputs are shared. The host holds ONE Zenoh session
and ONE wildcard subscriber per message kind (sensing, agent states, reference, liveliness), as
ARCHITECTURE measured (one subscriber per agent in one session costs 13x more):

- sensing: validated by the addressed agent, which then "watches" the neighbours it senses. Real
  time: one polled subscription per hosted agent, ``agent/<k>/sensing`` (so the router forwards a
  host only its own agents' sensing: with ``agent/*/sensing``, each of K hosts received, and the
  router sent it, all N Sensing of every step to use N/K of them; docs/performance.md, "400 agents
  in 4 hosts"). Polled subscriptions run no Python on Zenoh's threads, so the cost that made one
  subscriber per agent 13x costlier for states (a GIL hand-over per sample) does not arise.
  Lockstep keeps the one wildcard ``agent/*/sensing``;
- states ``agent/*/state``: decoded and validated ONCE, packed into a row once, and handed only to
  the hosted agents that currently sense the sender (the range filter applied before the table,
  so an agent's table sees what a per-agent subscription to its sensed neighbours would see).
  The last few states of every sender are kept, so an agent that starts sensing ``j`` gets j's
  recent data at once (in lockstep it would otherwise wait for a step it can no longer receive);
- reference: decoded once, handed to every hosted agent.

The host link (a world told the partition, ``swarm world --hosted``, as ``swarm run --hosts K`` does):
the world's Sensing of the hosted agents arrive as ONE :class:`SensingBatch` per sensing step on
``host/<lo>-<hi>/sensing``, each item validated as the per-agent Sensing is (the host's Validator:
sequence per agent, an agent not hosted here is a ``sender`` reject); the hosted agents' Commands of
one round (real time) or step (lockstep) go out as ONE :class:`CommandBatch` on ``host/<lo>-<hi>/cmd``.
``agent/<k>/sensing`` is still subscribed (a world not told the partition sends that); AgentStates
stay per agent (neighbours on other hosts and the recorder subscribe per agent), hosted agents'
states also handed to each other in-process.

Real time: one loop ticks all hosted agents each period, yielding to the event loop between
chunks so deliveries are not held back. Lockstep: one loop ticks every hosted agent of a step as soon
as its step's inputs are complete (:meth:`AgentHost.lockstep`), then puts the step's CommandBatch.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import time
from collections import deque

import numpy as np

from swarm.agent.runtime import DT_MAX_FACTOR, NO_ROW, PERCENTILES_EVERY, AgentOptions, AgentProcess, TickResult, substeps, warm_compiled_tick
from swarm.agent.table import KEEP_STEPS
from swarm.core import laws, limits, order
from swarm.core.safety import SafetyInput
from swarm.core.state import OwnData
from swarm.errors import ConfigError, MessageError
from swarm.proc.common import Lifecycle, Loaded, Pacer, Samples, StopEvent, row_from_state, swarm_name, wait_any
from swarm.transport.codec import Validator, log_first_reject
from swarm.transport.keys import Kind, SwarmKeys, host_name
from swarm.transport.messages import AgentState, Command, CommandBatch, Sensing, Status, boot_id
from swarm.transport.session import Bus, Subscription

CHUNK = 16
"""Real time: agents ticked (or Statuses published) between two yields to the event loop."""

SENSING_RING = 8
"""Real time: the ring of each hosted agent's sensing subscription (one Sensing per step arrives; the
rounds drain them at the same rate, so 8 leaves room for rounds 7 periods late)."""

HOST_SAMPLES = 2000
"""Samples kept per hosted agent for its age/dt percentiles (a single agent process keeps 20000)."""


def _take(x, i: int):
    """Row ``i`` (kept as a leading axis of 1) of a NamedTuple of arrays (a scalar field stays as is)."""
    return x._make([f[i:i + 1] if f.ndim else f for f in x])


def parse_ids(text: str) -> list[int]:
    """``"1-200"``, ``"1,3,7-9"`` → sorted unique ids."""
    ids: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if b < a:
                    raise ValueError
                ids.update(range(a, b + 1))
            else:
                ids.add(int(part))
        except ValueError:
            raise ConfigError(f"agent ids {text!r} must look like 1-200 or 1,3,5-9", "--ids") from None
    if not ids:
        raise ConfigError("no agent ids given", "--ids")
    return sorted(ids)


def padded_slots(tins: list, width: int) -> tuple[np.ndarray, ...]:
    """The neighbour slots of several agents' :class:`~swarm.agent.runtime.TickInputs`, each padded to
    ``width``: rows (n, width, WIDTH), O_kj, r_kj (ℂ), mask (bool), the flows f_jk received and the
    partition fractions (n, width). Padding: :data:`NO_ROW`, 0, 0, False, 0, 1 (masked out: the laws
    read only each agent's own slots)."""
    n = len(tins)
    rows_l: list[np.ndarray] = []
    O_l: list[float] = []
    r_l: list[complex] = []
    mask_l: list[bool] = []
    flow_l: list[float] = []
    split_l: list[float] = []
    for t in tins:
        pad = width - len(t.ids)
        rows_l += t.rows
        rows_l += [NO_ROW] * pad
        O_l += t.O_rel
        O_l += [0.0] * pad
        r_l += t.r_rel
        r_l += [0j] * pad
        mask_l += t.mask
        mask_l += [False] * pad
        flow_l += [0.0] * width if t.flow_in is None else t.flow_in + [0.0] * pad
        split_l += [1.0] * width if t.split is None else list(t.split) + [1.0] * pad
    return (np.array(rows_l).reshape(n, width, laws.WIDTH), np.array(O_l).reshape(n, width), np.array(r_l, complex).reshape(n, width),
            np.array(mask_l, bool).reshape(n, width), np.array(flow_l).reshape(n, width), np.array(split_l).reshape(n, width))


class AgentHost:
    """The agents ``ids`` of one scenario on one shared :class:`Bus`; :meth:`run` until stopped."""

    def __init__(self, loaded: Loaded, ids: list[int], opts: AgentOptions, bus: Bus, life: Lifecycle, *, batch: int = 64) -> None:
        self.opts = opts
        self.batch = max(1, batch)  # agents whose laws run in one call (real time: round(), lockstep: tick_batch; 1: each agent's own tick())
        self.bus = bus
        self.life = life
        self.agents = {k: AgentProcess(loaded, dataclasses.replace(opts, k=k), bus, life) for k in ids}
        for a in self.agents.values():  # smaller sample windows: an agent's Status computes percentiles every second
            a.ages, a.dts, a.lateness = Samples(HOST_SAMPLES), Samples(HOST_SAMPLES), Samples(HOST_SAMPLES)
        self.keys = SwarmKeys(opts.name or swarm_name(loaded.scenario))
        self.loaded_runtime = loaded.scenario.runtime
        self.name = f"host-{ids[0]}-{ids[-1]}"
        self.lo, self.hi = ids[0], ids[-1]
        self.host = host_name(self.lo, self.hi)
        self.batch_key = self.keys.host_sensing(self.lo, self.hi)
        self.cmd_batch_key = self.keys.host_cmd(self.lo, self.hi)
        self.n_agents = loaded.setup.d_star.shape[0]
        self.pending_cmds: list[Command] = []  # this round's (step's) Commands, put as one CommandBatch (flush_commands)
        self.cmd_batch_seq = 0
        self.arrived = StopEvent()  # lockstep: an input arrived (the host's loop waits on it)
        self.epoch = next(iter(self.agents.values())).epoch
        self.single: set[int] = set()  # hosted agents whose latest sensing came on agent/<k>/sensing: they answer on agent/<k>/cmd
        for a in self.agents.values():
            a.on_command = functools.partial(self.command_of, a)
        self.validator = Validator(self.keys, silence_s=2.0, on_first_reject=log_first_reject)
        self.watchers: dict[int, set[int]] = {}  # sender j → hosted agents that sense j
        self.sensed: dict[int, frozenset[int]] = {k: frozenset() for k in ids}
        self.recent: dict[int, deque] = {}  # sender j → its last states (message, row, received_s)
        for k, a in self.agents.items():
            if a.possible_neighbours is not None:  # switching graphs: the scenario says who may be a neighbour
                for j in a.possible_neighbours:
                    self.watchers.setdefault(j, set()).add(k)
        self.counters = {"sensing": 0, "states": 0, "local_states": 0, "state_deliveries": 0, "reference": 0, "ticks": 0,
                         "missed_rounds": 0, "sensing_batches": 0, "cmd_batches": 0,
                         "single_cmds": 0}  # single_cmds: Commands put per agent on agent/<k>/cmd (the fallback, command_of)
        # real time: inputs drained at each round; hosted agents' states delivered in-process; remote
        # senders followed one key each once a hosted agent senses them (range-filtered on the wire)
        self.realtime_inputs = opts.clock == "realtime"
        self.remote_subs: dict[int, Subscription] = {}  # kept once made: a host's agents together sense most of their swarm
        self.round_s = Samples()
        self.subs = []
        self.sensing_subs: list[Subscription] = []  # real time: one per hosted agent (agent/<k>/sensing)
        self.status_seq = 0
        self.held_states: list = []  # lockstep: the round's state publications, after its CommandBatch (publish_held)
        first = next(iter(self.agents.values()))
        if opts.clock == "lockstep" and self.batch > 1 and first.engine == "compiled":  # tick_batch's kernel, loaded before going alive
            warm_compiled_tick(first.p, first.dt, first.flat_state(), first.guard, batch=True)

    # ---- inputs ------------------------------------------------------------------------------------------
    def on_sensing_batch(self, key: str, payload: bytes, arrived_s: float | None = None) -> None:
        """The world's SensingBatch of this host: the batch checked (host, seq per host), then each item as
        the Sensing on ``agent/<k>/sensing`` would be (codec.Validator.item: bounds, seq per agent) and only
        for an agent hosted here; each good one handed to its agent as :meth:`sensed_by` does."""
        try:
            _, batch = self.validator(key, payload)
        except MessageError:
            return
        self.counters["sensing_batches"] += 1
        agents = self.agents
        for msg in self.validator.items(key, batch, Sensing, agents):
            self.counters["sensing"] += 1
            self.sensed_msg(agents[msg.agent], msg, arrived_s)
        self.arrived.set()

    def sensed_by(self, a: AgentProcess, key: str, payload: bytes, arrived_s: float | None = None) -> None:
        """The sample of ``key`` (``agent/<a.k>/sensing``), validated by agent ``a``; the watchers updated."""
        self.counters["sensing"] += 1
        before = a.sensing
        a.on_sensing(key, payload, arrived_s)
        self.arrived.set()
        if a.sensing is not before:  # accepted: this agent answers on agent/<k>/cmd (command_of) until a batch's comes
            self.single.add(a.k)
            self.watch_sensed(a)

    def command_of(self, a: AgentProcess, cmd: Command) -> None:
        """Agent ``a``'s Command: on ``agent/<k>/cmd`` as a single agent's if its latest sensing came there (a
        world not told the partition), else (in a batch, or none yet) into this round's CommandBatch."""
        if a.k in self.single:
            self.bus.publish(a.cmd_key, cmd)
            self.counters["single_cmds"] += 1
        else:
            self.pending_cmds.append(cmd)

    def sensed_msg(self, a: AgentProcess, msg: Sensing, arrived_s: float | None = None) -> None:
        """A validated Sensing of agent ``a`` (from a batch): accepted by ``a``; the watchers updated."""
        self.single.discard(a.k)
        before = a.sensing
        a.accept_sensing(msg, arrived_s)
        if a.sensing is not before:
            self.watch_sensed(a)

    def watch_sensed(self, a: AgentProcess) -> None:
        """``a``'s new sensing: the hosted agents that sense each sender (:attr:`watchers`) updated."""
        k, s = a.k, a.sensing
        if s is None or a.possible_neighbours is not None:
            return
        now_set = frozenset(r.id for r in s.neighbours)
        old = self.sensed[k]
        if now_set == old:
            return
        self.sensed[k] = now_set
        for j in old - now_set:
            w = self.watchers.get(j)
            if w is not None:
                w.discard(k)
        for j in now_set - old:
            self.watchers.setdefault(j, set()).add(k)
            if self.realtime_inputs and j not in self.agents and j not in self.remote_subs:
                self.remote_subs[j] = self.bus.subscribe(self.keys.state(j), self.on_state, wake=False)
            for msg, row, at in self.recent.get(j, ()):
                a.accept_state(msg, row, at)

    def on_state(self, key: str, payload: bytes, arrived_s: float | None = None) -> None:
        self.counters["states"] += 1
        try:
            msg = self.validator(key, payload)[1]
        except MessageError:
            return
        if msg.sender in self.agents:  # lockstep's wildcard: a hosted agent's own, handed over in-process already
            return
        self.arrived.set()
        row = row_from_state(msg)
        row.setflags(write=False)
        self.fan_out(msg, row, time.monotonic() if arrived_s is None else arrived_s)

    def on_local_state(self, msg: AgentState) -> None:
        """Real time: a hosted agent's publication, handed to the hosted agents that sense it without
        the round trip through the router (it is published on Zenoh as well, for everyone else)."""
        row = self.agents[msg.sender].row
        row.setflags(write=False)
        self.counters["local_states"] += 1
        self.fan_out(msg, row, time.monotonic())

    def fan_out(self, msg: AgentState, row: np.ndarray, now: float) -> None:
        j = msg.sender
        q = self.recent.get(j)
        if q is None:
            q = self.recent[j] = deque(maxlen=KEEP_STEPS)
        q.append((msg, row, now))
        for k in self.watchers.get(j, ()):
            if k != j:
                a = self.agents[k]
                a.accept_state(msg, row, now)
                a.counters["delivered"] = a.counters.get("delivered", 0) + 1
                self.counters["state_deliveries"] += 1

    def on_reference(self, key: str, payload: bytes, arrived_s: float | None = None) -> None:
        self.counters["reference"] += 1
        try:
            msg = self.validator(key, payload)[1]
        except MessageError:
            return
        for a in self.agents.values():
            a.accept_reference(msg, arrived_s)
        self.arrived.set()

    def on_alive(self, key: str, alive: bool) -> None:
        try:
            parsed = self.keys.parse(key)
            self.validator.note_alive(key, alive)
        except MessageError:
            self.validator.counter["key"] += 1
            return
        if parsed.kind is Kind.ALIVE and alive and parsed.agent in self.recent:
            self.recent[parsed.agent].clear()  # a restarted agent: its old data is another life's
        for a in self.agents.values():
            a.on_alive(key, alive)
        self.arrived.set()

    # ---- loops -------------------------------------------------------------------------------------------
    async def realtime(self) -> None:
        period = 1.0 / self.opts.rate_hz
        agents = list(self.agents.values())
        last: dict[int, float] = {}
        counts = dict.fromkeys(self.agents, 0)
        pacer = Pacer(period, self.life.stop)
        while not self.life.stop.is_set():
            missed = await pacer.wait()
            if missed is None:
                return
            self.drain_inputs()
            if missed:  # the whole round fell behind by more than a tick
                self.counters["missed_rounds"] += missed
                for a in agents:
                    a.counters["missed_ticks"] += missed
            t0 = time.monotonic()
            for lo in range(0, len(agents), self.batch):
                if lo:
                    await asyncio.sleep(0)  # let the inboxes drain between batches
                self.round(agents[lo:lo + self.batch], pacer.deadline, period, last, counts)
            self.flush_commands(-1, time.time() - self.epoch)
            self.counters["ticks"] += 1
            self.round_s.add(time.monotonic() - t0)

    def drain_inputs(self) -> None:
        """Real time: what arrived since the last round, remote states first, sensing last."""
        for sub in [*self.remote_subs.values(), *self.subs[::-1], *self.sensing_subs]:
            sub.drain()

    def round(self, agents: list[AgentProcess], due: float, period: float, last: dict[int, float], counts: dict[int, int]) -> None:
        """One real-time tick of ``agents``: their laws in ONE call over the leading agent axis."""
        cpu0 = time.thread_time()
        todo = []
        for a in agents:
            now = time.monotonic()
            a.lateness.add(now - due)
            prev = last.get(a.k)
            dt = period if prev is None else min(now - prev, DT_MAX_FACTOR * period)
            last[a.k] = now
            if self.batch <= 1:
                counts[a.k] += a.realtime_step(now, dt, counts[a.k])
                continue
            a.dts.add(dt)
            s = a.sensing
            if s is None or now - a.sensing_at > a.opts.sensing_timeout_s:
                a.hold(-1, "no sensing")
                a.publish_state(-1, time.time() - a.epoch)
                continue
            ref = a.ref_latest if a.ref_latest is not None and now - a.ref_at <= a.opts.stale_s else None
            todo.append((a, a.prepare(s, ref, -1, counts[a.k]), dt, counts[a.k]))
            counts[a.k] += 1
        if not todo:
            return
        n = len(todo)
        width = max(len(t.ids) for _, t, _, _ in todo)
        tins = [t for _, t, _, _ in todo]
        rows, O_rel, r_rel, mask, flow_in, split = padded_slots(tins, width)
        if tins[0].shift is not None:  # every agent's rows moved to the time of use (laws.advance_rows)
            rows = laws.advance_rows(rows, np.array([t.shift + [0.0] * (width - len(t.ids)) for t in tins]))
        phase = mask.copy()
        phase[:, 0] = False  # slot 0, the reference, is not in the phase sums
        first = todo[0][0]
        state = type(first.state)(*(np.concatenate(f) for f in zip(*(a.state for a, _, _, _ in todo), strict=True)))
        own = OwnData(*(np.concatenate(f) for f in zip(*(t.own for _, t, _, _ in todo), strict=True)))
        weight = None if tins[0].weight is None else np.array([t.weight + [0.0] * (width - len(t.ids)) for t in tins])
        view = laws.unpack_neighbours(rows, O_rel, r_rel, mask, phase, flow_in, weight)
        guard = self._guard(first, [t for _, t, _, _ in todo])
        ks = np.array([a.k for a, _, _, _ in todo])
        draws = order.reset_draw(first.seed, ks, np.array([c for _, _, _, c in todo]))
        # a late round: every agent's dt in the same number of sub-steps of at most one period (runtime.substeps)
        n_sub = max(substeps(d, period)[0] for _, _, d, _ in todo)
        h = np.array([d for _, _, d, _ in todo]) / n_sub
        if n_sub > 1:
            self.counters["substepped_rounds"] = self.counters.get("substepped_rounds", 0) + 1
        guard = self._with_memory(guard, [a for a, _, _, _ in todo], h)
        new = state
        for _ in range(n_sub):
            u = laws.agent_update(first.p, own, new, view, split, guard)
            if guard is not None:
                guard = guard._replace(memory=u.safety_memory)
            moved = type(state)(*(x + h.reshape((-1,) + (1,) * (x.ndim - 1)) * d for x, d in zip(new, u.deriv, strict=True)))
            new = laws.finish_step(first.p, moved, draws)
        published = laws.pack_published(first.p, own, new, u)
        sane = limits.sane_rows(published, new.varpi_hat)  # every state field is in the row, but ϖ̂_k
        few = TickResult(u.v, u.omega, u.holding, u.clamped, u.flows_out, u.safety_status)
        for i, (a, t, _, _) in enumerate(todo):
            if guard is not None:
                a.safety_memory = np.array(u.safety_memory[i])
            a.complete(t, _take(few, i), _take(new, i), -1, bool(sane[i]), published[i].copy())
        # the batch's thread CPU shared evenly (two clock reads a batch: a thread-CPU clock read is a
        # system call, 2.3 us here under load: two more per agent were ~5 us of its ~300 us tick)
        share = int(1e6 * (time.thread_time() - cpu0) / n)
        for a, _, _, _ in todo:
            a.counters["tick_cpu_us"] = a.counters.get("tick_cpu_us", 0) + share
        self.counters["batched_ticks"] = self.counters.get("batched_ticks", 0) + n

    @staticmethod
    def _guard(first: AgentProcess, tins: list) -> SafetyInput | None:
        """The collision filter's input for a batch of agents (padded to the most safety neighbours), or None when it is off."""
        if not first.guard.enabled:
            return None
        n, width = len(tins), max(len(t.guard_rel) for t in tins)
        rel = np.zeros((n, width), complex)
        psi = np.zeros((n, width))
        mask = np.zeros((n, width), bool)
        err = np.full((n, width), np.inf) if first.guard.settled_error_m > 0.0 else None  # (S12): +inf pads (no row)
        for i, t in enumerate(tins):
            m = len(t.guard_rel)
            rel[i, :m] = t.guard_rel
            psi[i, :m] = t.guard_psi
            mask[i, :m] = True
            if err is not None and t.guard_err is not None:
                err[i, :m] = t.guard_err
        return SafetyInput(first.guard, rel, psi, mask, nbr_err=err)

    @staticmethod
    def _with_memory(guard: SafetyInput | None, agents: list, h: np.ndarray) -> SafetyInput | None:
        """``guard`` carrying the agents' filter memories (S9) and their sub-step ``h`` (s, per agent)."""
        if guard is None:
            return None
        return guard._replace(memory=np.stack([a.safety_memory for a in agents]), dt=h)

    def flush_commands(self, step: int, t_s: float) -> None:
        """Put this round's (step's) Commands as ONE CommandBatch on ``host/<lo>-<hi>/cmd`` (none: nothing put)."""
        if not self.pending_cmds:
            return
        items = tuple(self.pending_cmds)
        self.pending_cmds.clear()
        self.bus.publish(self.cmd_batch_key, CommandBatch(host=self.host, seq=self.cmd_batch_seq, t_s=max(0.0, t_s), step=step,
                                                          items=items, boot=boot_id()))
        self.cmd_batch_seq += 1
        self.counters["cmd_batches"] += 1

    async def _wait(self, timeout: float) -> None:
        """Until an input arrives (:attr:`arrived`, not cleared here), the stop, or ``timeout``."""
        await wait_any(timeout, self.arrived, self.life.stop)

    async def lockstep(self) -> None:
        """Every hosted agent ticks each step once its step's inputs are complete (the neighbours' states
        and the reference of that step, :meth:`AgentProcess.lockstep_missing`) or its deadline passed,
        exactly the tick :meth:`AgentProcess.lockstep` makes; the commands of each step go out as one
        CommandBatch once every agent addressed at that step has ticked (a missing one: at its deadline).
        The agents' state publications of a round wait (:attr:`AgentProcess.held_states`, then
        :attr:`AgentProcess.held_puts`) until the round's CommandBatch is out: the world waits for that
        batch only; the states are for the hosted agents' next step (which also waits for the world's next
        sensing), the agents of other hosts and the recorder, and are built, handed over and put while the
        world steps its plant."""
        done = dict.fromkeys(self.agents, -1)  # each agent's last ticked step
        since: dict[int, float] = {}  # agents waiting for inputs → when they began to (monotonic s)
        dt = next(iter(self.agents.values())).dt
        held: list = []  # the state puts of this round, after its CommandBatch (the world waits for that, not for them)
        self.held_states = []
        for a in self.agents.values():
            a.held_puts = held
            a.held_states = self.held_states
        try:
            await self._lockstep_rounds(done, since, dt, held)
        finally:
            for a in self.agents.values():
                a.held_puts = a.held_states = None
            self.publish_held()
            self.put_held(held)

    def publish_held(self) -> None:
        """Make the held state publications (:attr:`AgentProcess.held_states`), in the order the agents ticked."""
        held = self.held_states
        for a, step, t_s in held:
            a.publish_state(step, t_s)
        held.clear()

    def put_held(self, held: list) -> None:
        """Put the held state messages, in the order the agents published them."""
        for key, msg in held:
            self.bus.publish(key, msg)
        held.clear()

    async def _lockstep_rounds(self, done: dict[int, int], since: dict[int, float], dt: float, held: list) -> None:
        while not self.life.stop.is_set():
            self.arrived.clear()  # before looking: what arrives from now on wakes the wait below
            now = time.monotonic()
            wait_s = 1.0
            ready: dict[int, list[tuple[AgentProcess, Sensing, float]]] = {}  # step → its agents whose inputs are complete
            for k, a in self.agents.items():
                s = a.sensing
                if s is None or s.step <= done[k]:
                    continue
                n = s.step
                if a.published_step < n:  # first step it takes part in (start, or a restart)
                    a.publish_state(n, n * a.dt)
                t0 = since.setdefault(k, now)
                if a.lockstep_missing(s, n):
                    remaining = t0 + a.opts.deadline_s - now
                    if remaining > 0.0:
                        wait_s = min(wait_s, remaining)
                        continue
                    a.counters["missed_ticks"] += 1
                ready.setdefault(n, []).append((a, s, t0))
            if ready:
                for n in sorted(ready):
                    self.lockstep_step(n, ready[n])
                    for a, _, _ in ready[n]:
                        done[a.k] = n
                        del since[a.k]
                # one CommandBatch per step, once none of the step's agents still waits for its inputs (an
                # agent ticked now, another of the same step later: both go out together, then)
                waiting = {self.agents[k].sensing.step for k in since}
                for n in sorted({c.step for c in self.pending_cmds} - waiting):
                    mine = [c for c in self.pending_cmds if c.step == n]
                    rest = [c for c in self.pending_cmds if c.step != n]
                    self.pending_cmds[:] = mine
                    self.flush_commands(n, n * dt)
                    self.pending_cmds[:] = rest
                self.publish_held()
                self.put_held(held)
                self.counters["ticks"] += 1  # rounds in which some agent ticked
                continue  # ticking delivered states in-process: look again before waiting
            self.publish_held()
            self.put_held(held)
            await self._wait(wait_s)

    def lockstep_step(self, n: int, group: list[tuple[AgentProcess, Sensing, float]]) -> None:
        """The ticks of step ``n`` of the agents of ``group`` (agent, its sensing, since when it waited):
        the compiled ones in calls of up to :attr:`batch` agents (:meth:`tick_batch`), the others one by
        one (:meth:`AgentProcess.lockstep_tick`); each the tick its own process would make."""
        t_tick0 = time.monotonic()
        compiled = [(a, s) for a, s, _ in group if a.engine == "compiled"] if self.batch > 1 else []
        for lo in range(0, len(compiled), self.batch):
            self.tick_batch(n, compiled[lo:lo + self.batch])
        for a, s, _ in group:
            if self.batch <= 1 or a.engine != "compiled":
                a.lockstep_tick(s, n)
        share = int(1e6 * (time.monotonic() - t_tick0) / len(group))
        for a, _, t0 in group:
            a.counters["tick_us"] = a.counters.get("tick_us", 0) + share
            a.counters["data_wait_us"] = a.counters.get("data_wait_us", 0) + int(1e6 * (t_tick0 - t0))

    def tick_batch(self, n: int, batch: list[tuple[AgentProcess, Sensing]]) -> None:
        """Lockstep step ``n`` of compiled agents in ONE kernel call (:func:`swarm.compiled.laws.agents_tick`):
        each agent's inputs (:meth:`AgentProcess.prepare`) padded to the most slots and sensed bodies of
        the batch, each result accepted as its own compiled tick accepts it
        (:meth:`AgentProcess.finish_compiled`): the same floats, states, counters and messages, in the
        agents' order (tests/agent/test_host_lockstep.py). Per agent, the Python around a kernel call
        (argument arrays, its result's checks) cost several times the laws (docs/performance.md)."""
        cpu0 = time.thread_time()
        first = batch[0][0]
        todo = [(a, a.prepare(s, a.lockstep_ref(n), n, n)) for a, s in batch]
        m = len(todo)
        width = max(len(t.ids) for _, t in todo)
        on = first.guard.enabled
        n_body = max((len(t.guard_rel) for _, t in todo), default=0) if on else 0
        rows, O_rel, r_rel, mask, flow_in, split = padded_slots([t for _, t in todo], width)
        g_rel = np.zeros((m, n_body), complex)
        g_psi = np.zeros((m, n_body))
        g_err = np.full((m, n_body), np.inf)
        g_counts = np.zeros(m, np.intp)
        if on:  # every agent's sensed bodies padded to the most (the kernel reads its own only)
            for i, (_, t) in enumerate(todo):
                K = g_counts[i] = len(t.guard_rel)
                g_rel[i, :K] = t.guard_rel
                g_psi[i, :K] = t.guard_psi
                if t.guard_err is not None:
                    g_err[i, :K] = t.guard_err
        counts = np.array([len(t.ids) for _, t in todo], np.intp)
        state = np.array([a.flat_state() for a, _ in todo])
        memory = np.array([a.safety_memory for a, _ in todo])
        new, row, v, om, holding, clamped, finite, flows_out, status = first._laws.agents_tick(
            rows, counts, O_rel, r_rel, mask, np.array([a._d_star0 for a, _ in todo]), np.array([a._phi0 for a, _ in todo]),
            np.array([t.sensing.psi for _, t in todo]),
            state, np.array([a.lockstep_dt(s) for a, s in batch]), first._law_vector, first._saturate, first._integrator, first._mode,
            flow_in, split, np.array([a.reset_draw(n) for a, _ in todo]),
            on, first._guard_vector, g_rel, g_counts, g_psi, memory, g_err)  # fmt: skip
        sane = finite & limits.sane_rows(row, np.array([float(a.state.varpi_hat[0]) for a, _ in todo]))
        vs, oms, holds, clamps, sts, sanes = v.tolist(), om.tolist(), holding.tolist(), clamped.tolist(), status.tolist(), sane.tolist()
        for i, (a, t) in enumerate(todo):
            a.safety_memory[:] = memory[i]  # the filter's memory (S9), as a single tick updates it in place
            a.finish_compiled(t, n, new[i], row[i], vs[i], oms[i], holds[i], clamps[i], flows_out[i, :counts[i]], sts[i], bool(finite[i]),
                              sanes[i])
        share = int(1e6 * (time.thread_time() - cpu0) / m)
        for a, _ in todo:
            a.counters["tick_cpu_us"] = a.counters.get("tick_cpu_us", 0) + share
        self.counters["batched_ticks"] = self.counters.get("batched_ticks", 0) + m

    def status(self, state: str = "running") -> None:
        """The host's own Status (``proc/host-<first>-<last>/status``); agents' Statuses: :meth:`status_loop`."""
        c = dict(self.counters)
        c.update({k: int(v) for k, v in self.validator.counter.as_status_counters().items()})
        c["agents"] = len(self.agents)
        subs = [*self.subs, *self.sensing_subs, *self.remote_subs.values()]
        c["inbox_dropped"] = sum(s.dropped for s in subs)
        c["inbox_overflows"] = sum(s.overflows for s in subs)
        c["received"] = sum(s.delivered for s in subs)
        c["remote_state_subscriptions"] = len(self.remote_subs)
        c["cpu_us"] = int(1e6 * time.process_time())
        if self.round_s.count:
            c["round_p50_us"] = int(1e6 * self.round_s.percentile(50))
            c["round_p99_us"] = int(1e6 * self.round_s.percentile(99))
        self.status_seq += 1
        epoch = next(iter(self.agents.values())).epoch
        self.bus.publish(self.keys.proc_status(self.name), Status(
            who=self.name, seq=self.status_seq, t_s=max(0.0, time.time() - epoch), state=state,
            counters={k: max(0, int(v)) for k, v in c.items()}, boot=boot_id()))

    async def status_loop(self) -> None:
        """Every agent's Status once per period, in chunks between yields (percentiles are not free)."""
        n = 0
        while not self.life.stop.is_set():
            t0 = time.monotonic()
            for i, a in enumerate(self.agents.values()):
                if i and i % CHUNK == 0:
                    await asyncio.sleep(0)
                a.status(percentiles=(i + n) % PERCENTILES_EVERY == 0)
            self.status()
            n += 1
            await self.life.stop.sleep(self.opts.status_period_s - (time.monotonic() - t0))
        for a in self.agents.values():
            a.status("stopped")

    async def run(self) -> None:
        keys, bus = self.keys, self.bus
        # real time: sensing and reference pulled at each round (their arrival only feeds timeouts);
        # remote states keep stamped arrivals (ages at use are measured from them)
        poll = self.realtime_inputs
        self.subs = [
            bus.subscribe(keys.reference_state(), self.on_reference, poll=poll),
            bus.subscribe_liveliness(keys.all_alive(), self.on_alive),
        ]
        # the host link: this host's SensingBatch; and each hosted agent's own sensing key (a world not told
        # the partition publishes there): the router sends this host no other agent's sensing
        self.sensing_subs = [bus.subscribe(self.batch_key, self.on_sensing_batch, poll=poll, capacity=SENSING_RING if poll else None)]
        self.sensing_subs += [bus.subscribe(keys.sensing(k), functools.partial(self.sensed_by, a), poll=poll,
                                            capacity=SENSING_RING if poll else None) for k, a in self.agents.items()]
        for a in self.agents.values():  # hosted agents' states handed to each other in-process (and put for everyone else)
            a.on_published = self.on_local_state
        if self.realtime_inputs:
            for j in {j for j in self.watchers if j not in self.agents}:  # switching graphs: the possible remote neighbours
                self.remote_subs[j] = bus.subscribe(keys.state(j), self.on_state, wake=False)
        elif len(self.agents) < self.n_agents:  # lockstep: every other host's state (a step published before a new
            # subscription took effect would be waited for); a host of all agents needs none
            self.subs.insert(1, bus.subscribe(keys.all_states(), self.on_state))
        from swarm.proc.sessions import state_reliability

        reliability = state_reliability(self.loaded_runtime, self.opts.clock)
        bus.publisher(self.cmd_batch_key, reliability=reliability)
        for k in self.agents:
            bus.publisher(keys.state(k), reliability=reliability)
            bus.publisher(keys.cmd(k), reliability=reliability)
            bus.declare_token(keys.alive(k))
        loop = self.lockstep() if self.opts.clock == "lockstep" else self.realtime()
        async with asyncio.TaskGroup() as tg:
            tg.create_task(loop, name=f"{self.name}-ticks")
            tg.create_task(self.status_loop(), name=f"{self.name}-status")
            tg.create_task(self.life.watchdog(), name=f"{self.name}-watchdog")
        self.status("stopped")
