"""Communication delay and loss in the in-process simulator (``[sim.comm]``, beyond the thesis; issue 16).

A real-time swarm uses aged data: each neighbour's state crosses the network (two links through a
router, docs/network.md), the reference's state one link, the world's sensing one, the command
back one. ``swarm run`` measures it slowly and noisily; this gives the same effect in ``swarm sim``,
deterministically, so the delay bound of a set of gains can be found in seconds.

Model (numpy engine, distributed discretisation). Every message is one publication of one sender
for one receiver: a neighbour state for t_p (what an agent publishes after its tick p − 1: the
state at t_p with the derivatives of tick p − 1), the reference's row for t_p, the world's sensing
of t_p (every position and heading at the start of tick p), a command of tick p. It arrives
``delay + U(−jitter, +jitter)`` (clamped at 0) after its publication, rounded up to the next tick,
or is lost with probability ``loss`` (independently per message: one receiver's loss is not
another's); draws are counter-based on (seed, receiver, publication tick, sender)
(:func:`swarm.core.order.uniform_draw`, streams 5 and 6), so they do not depend on the batch. The
receiver keeps the newest publication that has arrived (an older one arriving after a newer is
refused, as the agents' sequence check does), as :class:`swarm.agent.table.NeighbourTable` does
in real time. At t = 0 every stream's first message is there (the swarm was up and still before
the start).

Use, the agent runtime's exactly (:mod:`swarm.agent.delay`, shared, not copied): a neighbour row of
age a since publication and a' since arrival is moved by :func:`swarm.agent.delay.shift_s` (the
reference's by its whole age) along its derivatives (:func:`swarm.core.laws.advance_rows`),
weighted by :func:`~swarm.agent.delay.age_weight` × :func:`~swarm.agent.delay.ramp_weight` (data
back after a gap of more than ``max_age_s`` ramps in), left out at weight 0; the settings are the
scenario's ``[runtime.delay]``, the same table the agent processes read. A neighbour state used
at tick n is ``(n − p + 1)·dt`` old (one period without delay, as in real time). The candidates of
``[runtime.delay]`` that need a short history (``observer = "matched"``: what each agent sensed
and its own motion; ``own = "delayed"``: its own rows) keep it in :class:`swarm.agent.delay.Trail`
here as the agent process does, and ``late = "feedforward"`` sends each agent's feedforward
(:func:`swarm.agent.delay.feedforward_terms`) beside its row, as ``AgentState.ff`` does.

With every delay, jitter and loss 0 the run is the undelayed simulator's bit for bit
(``tests/sim/test_comm.py``). Not modelled: the neighbour set follows the graph at the tick, not
at the sensing's time; flows of chapter 4 (refused with flow exchange); the collision filter with
delayed sensing (refused).
"""

from __future__ import annotations

import math
from typing import Annotated

import msgspec
import numpy as np

from swarm.core import order

STREAM_JITTER = 5
STREAM_LOSS = 6
SENSING_SENDER = 1 << 20
"""The ``other`` counter of the sensing's draws (senders 0..N are the reference and the agents)."""
COMMAND_SENDER = (1 << 20) + 1

_Delay = Annotated[float, msgspec.Meta(ge=0.0, le=5.0)]


class CommSettings(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """``[sim.comm]``: every field optional, seconds; all 0 (the default): off.

    The real-time radio runs of docs/network.md (every agent's link d ± j with loss ℓ, the world and
    the reference in the hub) correspond to ``delay_s`` = 2d (two crossings), ``reference_delay_s``
    = ``sensing_delay_s`` = ``command_delay_s`` = d, ``jitter_s`` ≈ 2j, and a state lost on either
    link (``state_loss`` = 1 − (1 − ℓ)² for states, ``loss`` = ℓ for the rest)."""

    delay_s: _Delay = 0.0
    """Neighbour states: publication to arrival (agent to agent)."""
    jitter_s: _Delay = 0.0
    """Every stream: the delay is uniform on delay ± jitter, clamped at 0."""
    loss: Annotated[float, msgspec.Meta(ge=0.0, lt=1.0)] = 0.0
    """Every stream: each message lost with this probability, independently."""
    state_loss: Annotated[float, msgspec.Meta(ge=0.0, lt=1.0)] | None = None
    """Neighbour states only, instead of ``loss`` (default None: ``loss``): a state that crosses two
    lossy links, agent → router → agent, is lost with 1 − (1 − ℓ)² when each loses ℓ."""
    reference_delay_s: _Delay = 0.0
    sensing_delay_s: _Delay = 0.0
    """The world's sensing (positions, headings, relative orientations) of each agent."""
    command_delay_s: _Delay = 0.0
    """The command (v, ω) to the vehicle; the vehicle keeps the newest arrived, 0 once it is older than ``cmd_timeout_s``."""
    cmd_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.5
    on: bool | None = None
    """None (default): on when any delay, jitter or loss is non-zero; true: the delayed path even at 0
    (its check: it is then the undelayed run bit for bit); false: off whatever the rest says."""

    @property
    def enabled(self) -> bool:
        if self.on is not None:
            return self.on
        return any(x > 0.0 for x in (self.delay_s, self.jitter_s, self.loss, self.reference_delay_s, self.sensing_delay_s,
                                     self.command_delay_s, self.state_loss or 0.0))

    @property
    def states_loss(self) -> float:
        """The neighbour states' loss: ``state_loss``, or ``loss`` when that is unset."""
        return self.loss if self.state_loss is None else self.state_loss


class SimTable(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """``[sim]``: what only ``swarm sim`` reads."""

    comm: CommSettings = msgspec.field(default_factory=CommSettings)


class Stream:
    """Messages from J senders to R receivers per seed, each publication p arriving or lost per
    (seed, receiver, sender); the newest arrived per (seed, receiver, sender) and what it carried.

    ``lead``: ticks between a publication "for t_p" and its sending (a state is sent after tick
    p − 1, so it can be used at tick p: lead 1; the reference, sensing and commands: 0).
    ``payload`` of :meth:`publish` is (S, J, *shape); :attr:`data` (S, R, J, *shape) holds the
    newest arrived one of each receiver."""

    def __init__(self, seeds: np.ndarray, receivers: np.ndarray, senders: np.ndarray, delay_s: float, jitter_s: float, loss: float,
                 dt: float, lead: int, first: np.ndarray, sender_counter: np.ndarray | None = None, first_pub: int = 0) -> None:
        self.seeds = [int(s) for s in seeds]
        self.S, self.R, self.J = len(self.seeds), len(receivers), len(senders)
        self.receivers = np.asarray(receivers)[:, None]  # draw counters: agent = receiver id, other = sender counter
        self.senders = np.asarray(senders if sender_counter is None else sender_counter)[None, :]
        self.delay, self.jitter, self.loss, self.dt, self.lead = delay_s, jitter_s, loss, dt, lead
        self.W = math.ceil((delay_s + jitter_s) / dt + 1e-9) + 3  # every pending publication fits in the ring
        shape = first.shape[2:]
        self.pending = np.zeros((self.W, self.S, self.J, *shape), dtype=first.dtype)
        self.arrive = np.full((self.W, self.S, self.R, self.J), np.iinfo(np.int64).max, dtype=np.int64)
        self.pub = np.full(self.W, -1, dtype=np.int64)
        self.data = np.broadcast_to(first[:, None], (self.S, self.R, self.J, *shape)).copy()
        self.latest = np.full((self.S, self.R, self.J), first_pub, dtype=np.int64)  # ``first`` is publication first_pub, there at the start
        self.received = np.zeros((self.S, self.R, self.J), dtype=np.int64)
        self.back_since = np.full((self.S, self.R, self.J), -np.inf)  # ticks; see NeighbourTable's gaps
        self.sent = np.zeros(self.S, dtype=np.int64)
        self.lost = np.zeros(self.S, dtype=np.int64)

    def publish(self, p: int, payload: np.ndarray) -> None:
        """Publication ``p`` (ticks) of every sender, drawn per receiver: when it arrives, or lost."""
        w = p % self.W
        self.pending[w] = payload
        self.pub[w] = p
        arrive = np.empty((self.S, self.R, self.J), dtype=np.int64)
        for i, seed in enumerate(self.seeds):
            d = np.full((self.R, self.J), self.delay)
            if self.jitter > 0.0:
                d = d + self.jitter * (2.0 * order.uniform_draw(seed, STREAM_JITTER, self.receivers, p, self.senders) - 1.0)
            ticks = np.ceil(np.maximum(d, 0.0) / self.dt - 1e-9).astype(np.int64)
            a = np.maximum(p, p - self.lead + ticks)
            if self.loss > 0.0:
                gone = order.uniform_draw(seed, STREAM_LOSS, self.receivers, p, self.senders) < self.loss
                a = np.where(gone, np.iinfo(np.int64).max, a)
                self.lost[i] += int(gone.sum())
            arrive[i] = a
            self.sent[i] += a.size
        self.arrive[w] = arrive

    def deliver(self, n: int, gap_ticks: float = math.inf) -> None:
        """Tick ``n``: take in what has arrived by now (the newest per receiver and sender)."""
        here = (self.arrive <= n) & (self.pub[:, None, None, None] > self.latest[None])
        if not here.any():
            return
        cand = np.where(here, self.pub[:, None, None, None], -1)
        w_best = cand.argmax(axis=0)
        best = np.take_along_axis(cand, w_best[None], 0)[0]
        new = best > self.latest
        s, r, j = np.nonzero(new)
        self.data[s, r, j] = self.pending[w_best[s, r, j], s, j]
        gap = new & (n - self.received > gap_ticks)
        self.back_since[gap] = n
        self.latest[new] = best[new]
        self.received[new] = n


def check_supported(comm: CommSettings, mode: str, flow_exchange: bool, discretisation: str, safety_on: bool) -> tuple[str, str] | None:
    """Why ``[sim.comm]`` cannot run with these settings, as (field, reason); None if it can."""
    if not comm.enabled:
        return None
    if discretisation != "distributed":
        return "$.sim.comm", "communication delay needs the distributed discretisation (not --exact)"
    if mode == "rotating" and flow_exchange:
        return "$.sim.comm", "communication delay of chapter 4's flows is not modelled (set baseline.flow_exchange = false)"
    if safety_on and comm.sensing_delay_s > 0.0:
        return "$.sim.comm.sensing_delay_s", "delayed sensing with the collision filter is not modelled"
    return None


class Delivery:
    """The four streams of a run (neighbour states, reference, sensing, commands) and their use.

    ``rows0`` (S, N, WIDTH): the agents' first published rows; ``ref_row0`` (WIDTH,), ``pos0`` (S, N + 1)
    complex (the reference's position first), ``psi0`` (S, N): the state at t = 0."""

    def __init__(self, comm: CommSettings, delay, seeds: np.ndarray, N: int, dt: float, rows0: np.ndarray, ref_row0: np.ndarray,
                 pos0: np.ndarray, psi0: np.ndarray, hops0: np.ndarray | None = None) -> None:
        self.comm, self.delay, self.N, self.dt = comm, delay, N, dt
        S = len(seeds)
        ids = np.arange(1, N + 1)
        c = comm
        from swarm.agent.delay import derivative_columns

        self.cols = derivative_columns()
        self.width = rows0.shape[-1]
        self.ff = delay.late == "feedforward"  # states carry their feedforward too (swarm.agent.delay.late_row)
        first = np.concatenate([rows0, rows0[..., self.cols]], -1) if self.ff else rows0
        self.hops = hops0 is not None  # states carry their sender's hop count too ([graph] consensus = "tree")
        if self.hops:
            first = np.concatenate([first, np.asarray(hops0, float)[..., None]], -1)
        self.states = Stream(seeds, ids, ids, c.delay_s, c.jitter_s, c.states_loss, dt, 1, first)
        self.ref = Stream(seeds, ids, np.zeros(1, np.int64), c.reference_delay_s, c.jitter_s, c.loss, dt, 0,
                          np.broadcast_to(ref_row0, (S, 1, ref_row0.shape[-1])))
        self.sense = Stream(seeds, ids, np.zeros(1, np.int64), c.sensing_delay_s, c.jitter_s, c.loss, dt, 0, self._snapshot(pos0, psi0),
                            sender_counter=np.array([SENSING_SENDER]))
        self.cmd = Stream(seeds, np.array([COMMAND_SENDER]), ids, c.command_delay_s, c.jitter_s, c.loss, dt, 0, np.zeros((S, N, 2)),
                          first_pub=-1)
        from swarm.agent.delay import Trail

        keep = delay.max_age_s + 2.0 * dt
        self.motion = Trail(keep)  # (t, F (S, N)): each agent's own-motion integral (swarm.agent.delay.matched_relative)
        self.F = np.zeros((S, N), dtype=complex)
        self.sensed_trails = [[Trail(keep) for _ in range(N)] for _ in range(S)]  # per agent: (t, r_jk over ids 0..N)
        self.sensed_pub = np.full((S, N), -1, dtype=np.int64)
        self.own_trail = Trail(keep)  # (t, the agents' own rows (S, N, WIDTH)): own = "delayed"
        self.gap_ticks = delay.max_age_s / dt  # NeighbourTable's gap_s: the agent's max_age_s
        self.age_hist = np.zeros((S, math.ceil(delay.max_age_s / dt) + 2), dtype=np.int64)  # used neighbour slots, by age in ticks

    @staticmethod
    def _snapshot(pos: np.ndarray, psi: np.ndarray) -> np.ndarray:
        return np.concatenate([pos, psi.astype(complex)], axis=-1)[:, None]

    def sensed(self, n: int, pos: np.ndarray, psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tick ``n``: the world's snapshot of now sent; each agent's newest arrived one:
        positions (S, N, N + 1) complex (reference first) and headings (S, N, N) as that agent sensed them."""
        if n > 0:
            self.sense.publish(n, self._snapshot(pos, psi))
        self.sense.deliver(n)
        d = self.sense.data[:, :, 0]
        return d[..., : self.N + 1], d[..., self.N + 1 :].real

    def neighbour_rows(self, n: int, ref_row: np.ndarray, nbr: np.ndarray, mask: np.ndarray):
        """Tick ``n``: the rows (S, N, M, WIDTH) each agent has of its slots ``nbr`` (the reference at 0),
        with each slot's shift (s) and weight as the agent runtime computes them (:mod:`swarm.agent.delay`),
        and the mask without the slots of weight 0."""
        from swarm.agent.delay import age_weight, late_row, ramp_weight, shift_s

        S, N = mask.shape[:2]
        if n > 0:
            self.ref.publish(n, np.broadcast_to(ref_row, (S, 1, ref_row.shape[-1])))
        self.ref.deliver(n, self.gap_ticks)
        self.states.deliver(n, self.gap_ticks)
        W = self.width
        rows_tab = np.concatenate([self.ref.data, self.states.data[..., :W]], axis=2)  # (S, N, N + 1, WIDTH)
        ff_tab = self.states.data[..., W:W + len(self.cols)] if self.ff else None
        latest = np.concatenate([self.ref.latest, self.states.latest], axis=2)
        received = np.concatenate([self.ref.received, self.states.received], axis=2)
        back = np.concatenate([self.ref.back_since, self.states.back_since], axis=2)
        s_ix, k_ix = np.arange(S)[:, None, None], np.arange(N)[None, :, None]
        rows = rows_tab[s_ix, k_ix, nbr]
        pub, got, since = latest[s_ix, k_ix, nbr], received[s_ix, k_ix, nbr], back[s_ix, k_ix, nbr]
        dt, d = self.dt, self.delay
        shift = np.zeros(mask.shape)
        weight = np.zeros(mask.shape)
        self.residual = np.zeros(mask.shape)  # s the moved row is still behind now (its lag beyond the move)
        for s, k, m in zip(*np.nonzero(mask), strict=True):
            reference = bool(nbr[s, k, m] == 0)
            # a state for t_p was published after tick p − 1: one period old at tick p (as in real time)
            ticks = n - int(pub[s, k, m]) + (0 if reference else 1)
            age, age_arr = ticks * dt, (n - int(got[s, k, m])) * dt
            w = age_weight(age, d) * ramp_weight((n - since[s, k, m]) * dt, d)
            if w <= 0.0:
                continue
            weight[s, k, m] = w
            shift[s, k, m] = shift_s(age, age_arr, dt, d, reference=reference)
            if not reference:
                self.residual[s, k, m] = min(age, d.max_age_s) - dt - shift[s, k, m]
                if ff_tab is not None and self.residual[s, k, m] > 1e-12:
                    j = int(nbr[s, k, m]) - 1
                    rows[s, k, m], shift[s, k, m] = late_row(rows[s, k, m], ff_tab[s, k, j], shift[s, k, m], self.residual[s, k, m], dt, d)
                    self.residual[s, k, m] = min(age, d.max_age_s) - dt - shift[s, k, m]
                self.age_hist[s, min(ticks, self.age_hist.shape[1] - 1)] += 1
        used = mask & (weight > 0.0)
        return rows, shift, weight, used

    def matched(self, n: int, r_rel: np.ndarray, O: np.ndarray, nbr: np.ndarray, used: np.ndarray) -> np.ndarray:
        """``r_rel`` (S, N, M) with ``observer = "matched"`` (:func:`swarm.agent.delay.matched_relative`): each
        slot whose moved row is still behind now paired with the sensing of its time, the reference's
        slot with a sensing older than a period moved to now, by the agent's own motion since."""
        from swarm.agent.delay import matched_relative

        S, N = self.sense.latest.shape[:2]
        dt = self.dt
        snap = self.sense.data[:, :, 0, : self.N + 1]
        for s in range(S):  # the trails of what each agent sensed, in its own frame
            for k in range(N):
                p = int(self.sense.latest[s, k, 0])
                if p != self.sensed_pub[s, k]:
                    self.sensed_pub[s, k] = p
                    self.sensed_trails[s][k].add(p * dt, np.exp(-1j * O[s, k]) * (snap[s, k] - snap[s, k, k + 1]))
        self.motion.add(n * dt, self.F.copy())
        out = r_rel.copy()
        now = n * dt
        for s, k, m in zip(*np.nonzero(used), strict=True):
            j = int(nbr[s, k, m])
            if j == 0:
                then = self.sensed_pub[s, k] * dt
                if now - then <= dt + 1e-12:
                    continue
            elif self.residual[s, k, m] > 1e-12:
                then = now - self.residual[s, k, m]
            else:
                continue
            got = matched_relative(then, self.sensed_trails[s][k], j, self.motion, (s, k))
            if got is not None:
                out[s, k, m] = got
        return out

    def own_delayed(self, n: int, rows: np.ndarray, own_rows: np.ndarray, O_rel: np.ndarray, phi: np.ndarray, nbr: np.ndarray,
                    used: np.ndarray) -> np.ndarray:
        """``rows`` (S, N, M, WIDTH) with ``own = "delayed"`` (:func:`swarm.agent.delay.own_delayed_row`): each
        agent slot whose moved row is still behind now compared with the agent's own row of its time."""
        from swarm.agent.delay import own_delayed_row

        dt = self.dt
        self.own_trail.add(n * dt, own_rows.copy())
        out = rows
        for s, k, m in zip(*np.nonzero(used & (self.residual > 1e-12)), strict=True):
            if nbr[s, k, m] == 0:
                continue
            then = self.own_trail.at(n * dt - self.residual[s, k, m])
            if then is None:
                continue
            if out is rows:
                out = rows.copy()
            out[s, k, m] = own_delayed_row(rows[s, k, m], O_rel[s, k, m], phi[s, k], own_rows[s, k], then[1][s, k])
        return out

    def feedforward(self, rows: np.ndarray, nbr: np.ndarray, used: np.ndarray) -> np.ndarray:
        """``rows`` with the derivative terms of each agent slot still behind now scaled (``feedforward``)."""
        from swarm.agent.delay import feedforward_factor, feedforward_row

        out = rows
        for s, k, m in zip(*np.nonzero(used & (self.residual > 1e-12)), strict=True):
            c = feedforward_factor(float(self.residual[s, k, m]), self.dt, self.delay)
            if nbr[s, k, m] == 0 or c == 1.0:
                continue
            if out is rows:
                out = rows.copy()
            out[s, k, m] = feedforward_row(rows[s, k, m], c)
        return out

    def moved(self, state, own, v: np.ndarray) -> None:
        """After tick ``n``: each agent's own-motion integral advanced by the tick (the agent's own feed)."""
        from swarm.agent.delay import motion_rate

        self.F = self.F + self.dt * motion_rate(state.v_hat, state.psi_hat, v, own.psi)

    def record_fields(self) -> dict[str, np.ndarray]:
        """The :class:`swarm.sim.simulator.SimRecord` fields of the delivery: ages at use, messages."""
        return {"comm_age_ticks": self.age_hist.copy(), "comm_messages": np.stack([self.states.sent, self.states.lost], -1)}

    def published(self, n: int, rows: np.ndarray, ff_rows: np.ndarray | None = None, hops: np.ndarray | None = None) -> None:
        """After tick ``n``: every agent's row for t_{n+1} sent (with ``late = "feedforward"``: and the
        derivative columns of ``ff_rows``, its feedforward; with hop counts: ``hops`` (S, N) as well)."""
        data = np.concatenate([rows, ff_rows[..., self.cols]], -1) if self.ff else rows
        if self.hops:
            data = np.concatenate([data, np.asarray(hops, float)[..., None]], -1)
        self.states.publish(n + 1, data)

    def slot_hops(self, nbr: np.ndarray) -> np.ndarray:
        """The hop counts (S, N, M) in the newest state each agent has of its slots ``nbr`` (0 for the
        reference's slot; :mod:`swarm.core.tree`)."""
        S, N = nbr.shape[:2]
        tab = np.concatenate([np.zeros((S, N, 1)), self.states.data[..., -1]], axis=2)  # (S, N, N + 1)
        return tab[np.arange(S)[:, None, None], np.arange(N)[None, :, None], nbr].astype(np.int64)

    def applied(self, n: int, v: np.ndarray, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tick ``n``'s commands sent; what each vehicle applies now (the newest arrived, 0 when none is
        younger than ``cmd_timeout_s``)."""
        self.cmd.publish(n, np.stack([v, omega], -1))
        self.cmd.deliver(n)
        c = self.cmd.data[:, 0]
        fresh = (self.cmd.latest[:, 0] >= 0) & ((n - self.cmd.received[:, 0]) * self.dt <= self.comm.cmd_timeout_s + 1e-12)
        return np.where(fresh, c[..., 0], 0.0), np.where(fresh, c[..., 1], 0.0)
