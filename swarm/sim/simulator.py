"""The in-process simulator: every agent's core laws, the plant and sensing, batched over seeds.

Two discretisations of the same laws (:func:`swarm.core.laws.agent_update`, unchanged):

- ``distributed`` (default): what a process agent does each tick. Neighbour values are those
  published at the previous tick (state at t_n, derivatives of t_{n−1}: the Jacobi step across ticks),
  estimators advance by forward Euler, the plant integrates the held (v, ω) exactly.
- ``exact`` (validation): the joint continuous-time system with RK4 and the neighbour-derivative
  terms solved exactly each stage (:mod:`swarm.core.coupling`).

Two engines run both discretisations (``SimSetup.engine``): ``numpy`` calls the laws of
:mod:`swarm.core` on (S, N) arrays each tick (the reference); ``compiled`` runs the same ticks as numba
kernels (:mod:`swarm.sim.kernel`, the per-agent laws of :mod:`swarm.compiled.laws`) in scalar loops:
tracking and rotating, the baselines, sensing noise and the collision filter; only a controller the
kernel does not have stays on numpy (:func:`compiled_unsupported`). ``auto`` (default) picks
``compiled`` where it applies. Both give the same :class:`SimRecord` up to rounding; random draws
(flow splits, weight resets, sensing noise) are counter-based (:mod:`swarm.core.order`), the same on
either engine and in any batch of seeds, so a sweep split over processes (:mod:`swarm.sim.parallel`)
is the batch bit for bit.

Arrays carry a leading seed axis S and an agent axis N; the neighbour table has N+1 rows with row 0
the reference (agent 0). Every agent's estimates live in its own frame (random O_k per seed).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import numpy as np

from swarm.compiled import aot, choose_engine, compiled_laws_unsupported
from swarm.compiled.layout import MODE_ROTATING_FLOWS, RANDOM_SPLIT, law_mode, law_vector
from swarm.core import coupling, laws, limits, order, tree
from swarm.core.geometry import conjugate, real_vec, rotate, vec
from swarm.core.reference import ReferenceSpec, pack_reference, reference_on_grid
from swarm.core.safety import N_MEMORY, SafetyInput, SafetyParams
from swarm.core.state import Derivatives, EstimatorState, LawParams, OwnData, euler_advance
from swarm.sim.comm import CommSettings, Delivery
from swarm.sim.graphs import RangeGraph, SwitchingGraphs
from swarm.sim.plant import step_unicycle_complex


@dataclass
class InitialConditions:
    """World-frame initial values, leading shape (S, N). Estimates are given in the world frame
    and converted into each agent's frame with its O_k, so runs differing only in O_k are comparable."""

    r: np.ndarray
    psi: np.ndarray
    O: np.ndarray
    state_world: EstimatorState


@dataclass
class SimSetup:
    """A resolved scenario, ready to run."""

    params: LawParams
    reference: ReferenceSpec
    d_star: np.ndarray
    phi_law: np.ndarray
    phi_r: np.ndarray
    graph: SwitchingGraphs | RangeGraph
    dt: float
    duration: float
    initial: InitialConditions
    record_dt: float = 0.1
    discretisation: str = "distributed"
    graph_update_every: int = 1
    sensing_noise_pos_m: float = 0.0
    sensing_noise_angle_rad: float = 0.0
    rng_seed: int = 0
    flow_split: str = "random"
    split_period_s: float = 1.0  # the random flow partition is redrawn this often (order.split_index)
    seeds: list[int] = field(default_factory=list)
    engine: str = "auto"  # "auto" | "numpy" | "compiled" (see the module docstring)
    safety: SafetyParams = field(default_factory=SafetyParams)  # the collision filter ([safety], docs/safety.md)
    comm: CommSettings = field(default_factory=CommSettings)  # communication delay and loss ([sim.comm], swarm.sim.comm)
    consensus: str = "graph"  # "tree": the laws on shortest paths to the reference ([graph] consensus, swarm.core.tree)
    delay: Any = None  # swarm.agent.delay.DelaySettings: how aged data is used ([runtime.delay], with comm only; imported then)


def compiled_unsupported(setup: SimSetup) -> tuple[str, str] | None:
    """Why the compiled engine cannot run ``setup``, as (config field, reason); None if it can."""
    why = compiled_laws_unsupported(setup.params)
    if why is not None:
        return why
    if setup.comm.enabled:
        return "$.sim.comm", "communication delay runs on the numpy engine only"
    if setup.consensus == "tree":
        return "$.graph.consensus", "consensus = \"tree\" runs on the numpy engine only"
    return None


def resolve_engine(setup: SimSetup) -> str:
    """The engine that runs ``setup``: ``numpy`` or ``compiled`` (ConfigError for ``compiled`` where it cannot)."""
    return choose_engine(setup.engine, compiled_unsupported(setup), "$.engine", "scenario")


def compiled_kernel() -> tuple[ModuleType, str]:
    """The compiled engine's kernel and where it comes from: :mod:`swarm.sim.kernel` (numba's JIT, "jit")
    if this process has imported it already (its functions may be swapped for their Python originals,
    :func:`swarm.sim.kernel.pure_python`), else the ahead-of-time module built for the current sources
    ("aot", :mod:`swarm.compiled.aot`: no numba import), else the JIT. Both compute the same bits."""
    mod = sys.modules.get("swarm.sim.kernel")
    if mod is not None:
        return mod, "jit"
    mod = aot.load("sim")
    if mod is not None:
        return mod, "aot"
    from swarm.sim import kernel

    return kernel, "jit"


@dataclass
class SimRecord:
    """Recorded world-frame trajectories at ``t`` (T,); agent arrays are (T, S, N, ...)."""

    t: np.ndarray
    r: np.ndarray
    psi: np.ndarray
    v: np.ndarray
    omega: np.ndarray
    theta_hat: np.ndarray
    w: np.ndarray
    holding: np.ndarray
    clamped: np.ndarray
    r0: np.ndarray
    psi0: np.ndarray
    psi_c: np.ndarray
    G0: np.ndarray
    n_neighbours: np.ndarray
    v_extreme: np.ndarray = field(default_factory=lambda: np.zeros(0))
    omega_extreme: np.ndarray = field(default_factory=lambda: np.zeros(0))
    clamped_steps: int = 0
    diverged_step: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """(S, N) the tick at which each agent diverged (:mod:`swarm.core.limits`), −1 if it never did."""
    safety_counts: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), dtype=np.int64))
    """(S, 4) how many (tick, agent) the collision filter returned each status of
    :data:`swarm.core.safety.STATUS_NAMES` (all zero when the filter is off)."""
    pair_min_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(S,) the smallest centre-to-centre distance of any pair at any tick's start (inf: one agent);
    empty when the engine did not measure it at every tick (then only the recorded instants count)."""
    pair_min_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(S,) when :attr:`pair_min_m` happened (the tick's start), s."""
    pair_min_pair: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    """(S, 2) which pair: agents a < b, 1-based."""
    pair_min_source: str = ""
    """What :attr:`pair_min_m` was taken over (e.g. "every tick (numpy engine)"); "" if not measured."""
    comm_age_ticks: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=np.int64))
    """(S, B) with ``[sim.comm]``: how many uses of neighbour states (not the reference) were b ticks
    old since publication (one tick: undelayed), the last bin all older; (0, 0) without."""
    comm_messages: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    """(S, 2) with ``[sim.comm]``: neighbour-state messages sent (one per receiver) and lost."""


def nearest_within(r: np.ndarray, range_m: float, k_max: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every agent's safety neighbours: the K = min(k_max, N − 1) nearest other agents within
    ``range_m`` (centre to centre, ≤), whatever the communication graph, nearest first and ties by id.

    ``r`` (S, N) complex world positions. Returns ``idx`` (S, N, K) agent indices (0-based), ``mask``
    (S, N, K) which slots hold one, and the distances ``d`` (S, N, N), d[s, k, j] = |r_j − r_k|
    (inf on the diagonal). The compiled kernel selects the same agents in the same order.
    """
    N = r.shape[1]
    d = np.abs(r[:, None, :] - r[:, :, None])
    d[:, np.arange(N), np.arange(N)] = np.inf
    K = max(0, min(k_max, N - 1))
    within = np.where(d <= range_m, d, np.inf)
    idx = np.argsort(within, axis=-1, kind="stable")[..., :K]
    mask = np.isfinite(np.take_along_axis(within, idx, -1))
    return idx, mask, d


def guard_row_errors(idx: np.ndarray, gmask: np.ndarray, nbr: np.ndarray, mask: np.ndarray, err: np.ndarray) -> np.ndarray:
    """The settled gate's |ê_j| (S12) per safety slot: ``idx``, ``gmask`` (S, N, K) the safety neighbours
    (0-based agents, :func:`nearest_within`); ``nbr``, ``mask`` (S, N, M) the graph slots this tick (slot
    value j + 1 for agent j, 0 the reference); ``err`` (S, N) each agent's |ê| from its published row.
    Returns (S, N, K): err[j] where j is one of k's used graph slots, +inf otherwise (no row: not settled)."""
    S = idx.shape[0]
    has = ((nbr[:, :, None, :] == idx[:, :, :, None] + 1) & (mask[:, :, None, :] != 0)).any(-1) & gmask
    return np.where(has, err[np.arange(S)[:, None, None], idx], np.inf)


def closest_pairs(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closest pair per seed of distances ``d`` (S, N, N) (inf on the diagonal): (distance (S,),
    a (S,), b (S,)) with 0-based a < b, the first such pair in (a, b) order on a tie."""
    S, N = d.shape[:2]
    flat = d.reshape(S, N * N)
    i = np.argmin(flat, -1)
    return flat[np.arange(S), i], i // N, i % N


def state_to_local(s: EstimatorState, O: np.ndarray) -> EstimatorState:
    """World-frame estimates → each agent's frame (Remark 3.5 with the agent's O_k)."""
    neg = -O
    return EstimatorState(
        c_hat=rotate(neg, s.c_hat),
        z_hat=rotate(neg, s.z_hat),
        v_hat=s.v_hat,
        psi_hat=s.psi_hat - O,
        G_hat=conjugate(neg, s.G_hat),
        G_hat_dot=conjugate(neg, s.G_hat_dot),
        e_hat=rotate(neg, s.e_hat),
        theta_hat=s.theta_hat - O,
        varpi_hat=s.varpi_hat,
        w=s.w,
    )


def _kernel_array(a: np.ndarray, owned: dict[int, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """``a`` as a writable C-contiguous array, so the kernel is compiled for one array type only.
    Read-only graph arrays (the cached broadcasts of :class:`SwitchingGraphs`) are copied once per run:
    ``owned`` maps id → (original, copy) and holds the original, so an id is never reused meanwhile."""
    if a.flags.writeable and a.flags.c_contiguous:
        return a
    hit = owned.get(id(a))
    if hit is None or hit[0] is not a:
        hit = owned[id(a)] = (a, np.array(a, order="C"))
    return hit[1]


class Simulator:
    """Runs a :class:`SimSetup`. ``progress`` is called with the fraction done (0..1) now and then."""

    def __init__(self, setup: SimSetup) -> None:
        self.setup = setup
        ini = setup.initial
        self.S, self.N = ini.psi.shape
        self.p = setup.params
        self.agent_ids = np.broadcast_to(np.arange(1, self.N + 1), (self.S, self.N))
        self.seeds = np.asarray(setup.seeds if setup.seeds else [setup.rng_seed] * self.S)
        self.d_star = np.broadcast_to(setup.d_star, (self.S, self.N)).astype(float)
        self.phi_law = np.broadcast_to(setup.phi_law, (self.S, self.N)).astype(float)
        self.O = ini.O.astype(float)
        self.O_all = np.concatenate([np.zeros((self.S, 1)), self.O], axis=1)
        self.s_ix = np.arange(self.S)[:, None, None]
        self.k_ix = np.arange(1, self.N + 1)[None, :, None]
        self.engine = resolve_engine(setup)
        self.kernel: ModuleType | None = None  # the compiled engine's kernel; None: compiled_kernel()

    # -- sensing and the neighbour view ------------------------------------------------------------
    def _noise(self, stream: int, step: int, nbr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Standard normal pairs (S, N, M) for each agent's sensing of each slot's agent at tick ``step``
        (:func:`swarm.core.order.normal_pair`, stream 3: positions, 4: orientations)."""
        draws = [order.normal_pair(int(sd), stream, self.agent_ids[i][:, None], step, nbr[i]) for i, sd in enumerate(self.seeds)]
        return np.stack([d[0] for d in draws]), np.stack([d[1] for d in draws])

    def _view(self, rows_table, r, r0, nbr, mask, phase, flow_table, step):
        s_ix = self.s_ix
        rows = rows_table[s_ix, nbr]
        pos_all = np.empty((self.S, self.N + 1), dtype=complex)
        pos_all[:, 0] = complex(r0[0], r0[1])
        pos_all[:, 1:] = r
        rel_world = pos_all[s_ix, nbr] - r[:, :, None]
        O_k = self.O[:, :, None]
        O_rel = O_k - self.O_all[s_ix, nbr]
        sig_p, sig_a = self.setup.sensing_noise_pos_m, self.setup.sensing_noise_angle_rad
        if sig_p > 0.0:  # counter-based (order.normal_pair): the same numbers in any batch and on either engine
            nx, ny = self._noise(3, step, nbr)
            rel_world = rel_world + sig_p * nx + 1j * (sig_p * ny)
        if sig_a > 0.0:
            O_rel = O_rel + sig_a * self._noise(4, step, nbr)[0]
        r_rel = np.exp(-1j * O_k) * rel_world
        flow_in = flow_table[s_ix, nbr, self.k_ix] if flow_table is not None else np.zeros(nbr.shape)
        return laws.unpack_neighbours(rows, O_rel, r_rel, mask, phase, flow_in), O_rel

    def _comm_view(self, comm: Delivery, n, ref_row, r, r0, psi, nbr, mask, phase, flow_table, own_rows, H=None):
        """:meth:`_view` and the own data through delayed links (:class:`swarm.sim.comm.Delivery`): each
        agent's newest arrived sensing and neighbour rows, moved and weighted by their ages as the agent
        runtime does. With ``H`` (``consensus = "tree"``) the slots used are the parents among those with
        data, from the hop counts delivered with the rows (:mod:`swarm.core.tree`); returns (view, own,
        the agents' hop counts (S, N) or None)."""
        S, N = self.S, self.N
        pos_all = np.empty((S, N + 1), dtype=complex)
        pos_all[:, 0] = complex(r0[0], r0[1])
        pos_all[:, 1:] = r
        pos, psi_seen = comm.sensed(n, pos_all, psi)  # (S, N, N + 1), (S, N, N): as each agent sensed them
        k0 = np.arange(N)[None, :, None]
        s_ix = self.s_ix
        rows, shift, weight, used = comm.neighbour_rows(n, ref_row, nbr, mask)
        hops = None
        if H is not None:
            hops, used = tree.hops_and_parents(comm.slot_hops(nbr), used, H)
            weight = np.where(used, weight, 0.0)
        rel_world = pos[s_ix, k0, nbr] - pos[s_ix, k0, self.k_ix]
        O_k = self.O[:, :, None]
        O_rel = O_k - self.O_all[s_ix, nbr]
        sig_p, sig_a = self.setup.sensing_noise_pos_m, self.setup.sensing_noise_angle_rad
        if sig_p > 0.0:
            nx, ny = self._noise(3, n, nbr)
            rel_world = rel_world + sig_p * nx + 1j * (sig_p * ny)
        if sig_a > 0.0:
            O_rel = O_rel + sig_a * self._noise(4, n, nbr)[0]
        r_rel = np.exp(-1j * O_k) * rel_world
        if self.setup.delay.observer == "matched":
            r_rel = comm.matched(n, r_rel, self.O, nbr, used)
        if self.setup.delay.own == "delayed":
            rows = comm.own_delayed(n, rows, own_rows, O_rel, self.phi_law, nbr, used)
        if self.setup.delay.feedforward != 1.0:
            rows = comm.feedforward(rows, nbr, used)
        flow_in = flow_table[s_ix, nbr, self.k_ix] if flow_table is not None else np.zeros(nbr.shape)
        view = laws.unpack_neighbours(laws.advance_rows(rows, shift), O_rel, r_rel, used, phase & used, flow_in, weight)
        own_psi = psi_seen[np.arange(S)[:, None], np.arange(N)[None, :], np.arange(N)[None, :]]
        return view, self._own(own_psi), hops

    def _own(self, psi):
        return OwnData(d_star=self.d_star, phi_star=self.phi_law, psi=psi - self.O)

    def _guard_view(self, r, psi, published=None, nbr=None, mask=None) -> tuple[SafetyInput | None, np.ndarray]:
        """The collision filter's input from world positions ``r`` (S, N) ℂ and headings ``psi``: the
        nearest agents within ``safety.range_m`` (:func:`nearest_within`) as r_jk^k = R(−O_k)(r_j − r_k)
        and ψ_j − O_k, each agent's own frame (None when the filter is off); and the distances (S, N, N).
        With ``safety.settled_error_m`` > 0 and the rows ``published`` (S, N + 1, WIDTH) of this tick, the
        graph slots ``nbr``, ``mask`` (S, N, M): each sensed agent's |ê_j| (S12) from its row when it is one
        of k's neighbours this tick, +inf when not (:func:`guard_row_errors`)."""
        g = self.setup.safety
        if not g.enabled:
            d = np.abs(r[:, None, :] - r[:, :, None])
            d[:, np.arange(self.N), np.arange(self.N)] = np.inf
            return None, d
        idx, gmask, d = nearest_within(r, g.range_m, g.max_neighbours)
        s_ix = self.s_ix
        O_k = self.O[:, :, None]
        r_rel = np.exp(-1j * O_k) * (r[s_ix, idx] - r[:, :, None])
        nbr_err = None
        if g.settled_error_m > 0.0 and published is not None:
            nbr_err = guard_row_errors(idx, gmask, nbr, mask, laws.row_error(published[:, 1:]))
        return SafetyInput(g, r_rel, psi[s_ix, idx] - O_k, gmask, nbr_err=nbr_err), d

    def _count_pairs(self, d, n, pair_min, pair_at) -> None:
        """Fold tick ``n``'s closest pair per seed into the running minimum (``pair_min`` (S,), ``pair_at`` (S, 3))."""
        if self.N < 2:
            return
        dist, a, b = closest_pairs(d)
        better = dist < pair_min
        pair_min[better] = dist[better]
        pair_at[better] = np.stack((np.full(self.S, n), a + 1, b + 1), -1)[better]

    def _split(self, nbr, step):
        """Flow partition weights (S, N, M) for tick ``step`` (counter-based, per seed/agent/neighbour,
        redrawn every ``split_period_s``)."""
        if self.p.mode != "rotating" or not self.p.flow_exchange or self.setup.flow_split == "equal":
            return np.ones(nbr.shape)
        draw = order.split_index(step * self.setup.dt, self.setup.split_period_s)
        return np.stack([order.split_fractions(int(sd), self.agent_ids[i], draw, nbr[i]) for i, sd in enumerate(self.seeds)])

    def _reset(self, step):
        if self.p.mode != "rotating" or not self.p.flow_exchange:
            return None
        return np.stack([order.reset_draw(int(sd), self.agent_ids[i], step) for i, sd in enumerate(self.seeds)])

    def _graph(self, t, r, step):
        g = self.setup.graph
        if isinstance(g, SwitchingGraphs):
            return g.at(t, self.S)
        if step % self.setup.graph_update_every == 0 or self._last_graph is None:
            self._last_graph = g.update(np.stack((r.real, r.imag), -1))
        return self._last_graph

    # -- the run -------------------------------------------------------------------------------------
    def run(self, progress: Callable[[float], None] | None = None) -> SimRecord:
        if self.engine == "compiled":
            return self._run_compiled(progress)
        st = self.setup
        steps = round(st.duration / st.dt)
        every = max(1, round(st.record_dt / st.dt))
        exact = st.discretisation == "exact"
        grid = np.arange(2 * steps + 1) * (st.dt / 2.0) if exact else np.arange(steps + 1) * st.dt
        ref = reference_on_grid(st.reference, grid)
        ref_rows = pack_reference(ref)
        stride = 2 if exact else 1

        ini = st.initial
        state = state_to_local(ini.state_world, self.O)
        r = vec(ini.r)  # complex positions inside the loop
        psi = ini.psi.astype(float).copy()
        S, N = self.S, self.N
        self._last_graph = None

        rec = {name: [] for name in ("t", "r", "psi", "v", "omega", "theta", "w", "hold", "clamp", "nn")}
        rec_ref_idx = []
        v_ext = np.zeros((S, N))
        om_ext = np.zeros((S, N))
        v_min = np.zeros((S, N))
        om_min = np.zeros((S, N))
        clamped_steps = 0
        flow_table = np.zeros((S, N + 1, N + 1))
        own = self._own(psi)
        # tick n uses neighbours' state at t_n and derivatives of t_{n−1} (zero before the first tick)
        published = np.empty((S, N + 1, laws.WIDTH))
        published[:, 1:] = laws.pack_rows(
            self.p, own, state, np.zeros((S, N), complex), np.zeros((S, N)), np.zeros((S, N)), np.zeros((S, N, 2), complex)
        )
        last_v = np.zeros((S, N))
        last_om = np.zeros((S, N))
        last_hold = np.zeros((S, N), dtype=bool)
        last_clamp = np.zeros((S, N), dtype=bool)
        diverged_step = np.full((S, N), -1, dtype=np.int64)  # the tick each agent diverged at, −1 if never
        safety_counts = np.zeros((S, 4), dtype=np.int64)
        g_mem = np.zeros((S, N, N_MEMORY))  # the filter's memory (S9)
        pair_min = np.full(S, np.inf)
        pair_at = np.zeros((S, 3), dtype=np.int64)
        report_every = max(1, steps // 200)
        on_tree = st.consensus == "tree"  # hop counts as published (the reference's 0), unknown before the first tick
        H = tree.unreached(N)
        hops_pub = np.zeros((S, N + 1), dtype=np.int64)
        hops_pub[:, 1:] = H
        comm = None
        if st.comm.enabled:
            pos0 = np.concatenate([np.full((S, 1), complex(ref.r0[0][0], ref.r0[0][1])), r], axis=1)
            comm = Delivery(st.comm, st.delay, self.seeds, N, st.dt, published[:, 1:].copy(), ref_rows[0], pos0, psi,
                            hops_pub[:, 1:] if on_tree else None)
        hops = None
        for n in range(steps + 1):
            t = n * st.dt
            nbr, mask, phase = self._graph(t, r, n)
            if n % every == 0:
                rec["t"].append(t)
                rec["r"].append(np.stack((r.real, r.imag), -1))
                rec["psi"].append(psi.copy())
                rec["theta"].append(state.theta_hat + self.O)
                rec["w"].append(state.w.copy())
                rec_ref_idx.append(n * stride)
                rec["nn"].append(mask.sum(-1))
            if n == steps:
                break
            if exact:
                self._count_pairs(self._guard_view(r, psi)[1], n, pair_min, pair_at)
                with np.errstate(all="ignore"):
                    new_state, r_new, psi_new, u = self._rk4_step(state, r, psi, ref, ref_rows, n, nbr, mask, phase)
                    rows = laws.pack_published(self.p, self._own(psi), new_state, u)
                    sane = limits.sane_rows(rows, new_state.varpi_hat) & np.isfinite(u.v) & np.isfinite(u.omega)
                if not sane.all() or diverged_step.max() >= 0:  # a diverged agent stays where it was
                    u, new_state, _ = self._guard(n, sane, diverged_step, u, state, new_state, rows, rows)
                    bad = diverged_step >= 0
                    r_new, psi_new = np.where(bad, r, r_new), np.where(bad, psi, psi_new)
                state, r, psi = new_state, r_new, psi_new
            else:
                published[:, 0] = ref_rows[n]
                if on_tree and comm is None:  # the laws on the parents (swarm.core.tree); with comm: of the delivered counts
                    hops, mask = tree.hops_and_parents(hops_pub[self.s_ix[..., 0], nbr], mask, H)
                    phase = phase & mask
                if comm is None:
                    own = self._own(psi)
                    view, _ = self._view(published, r, ref.r0[n], nbr, mask, phase, flow_table, n)
                else:
                    view, own, hops = self._comm_view(comm, n, ref_rows[n], r, ref.r0[n], psi, nbr, mask, phase, flow_table,
                                                      published[:, 1:], H if on_tree else None)
                guard, dist = self._guard_view(r, psi, published, nbr, mask)
                if guard is not None:  # the filter's memory (S9), carried from tick to tick
                    guard = guard._replace(memory=g_mem, dt=st.dt)
                self._count_pairs(dist, n, pair_min, pair_at)
                with np.errstate(all="ignore"):  # an overflow is caught by the divergence guard below
                    u = laws.agent_update(self.p, own, state, view, self._split(nbr, n), guard)
                    new_state = laws.finish_step(self.p, euler_advance(state, u.deriv, st.dt), self._reset(n))
                    rows = laws.pack_published(self.p, own, new_state, u)
                    ff_rows = None
                    if comm is not None and comm.ff:  # swarm.agent.delay.feedforward_terms, published beside the rates
                        from swarm.agent.delay import feedforward_terms

                        ff_rows = laws.pack_rows(self.p, own, new_state, *feedforward_terms(view, own.phi_star))
                    sane = limits.sane_rows(rows, new_state.varpi_hat) & np.isfinite(u.v) & np.isfinite(u.omega)
                if guard is not None:
                    g_mem = u.safety_memory
                if not sane.all() or diverged_step.max() >= 0:
                    u, new_state, rows = self._guard(n, sane, diverged_step, u, state, new_state, rows, published[:, 1:])
                state_before, state = state, new_state
                if comm is None:
                    r, psi = step_unicycle_complex(r, psi, u.v, u.omega, st.dt)
                else:
                    comm.moved(state_before, own, u.v)
                    comm.published(n, rows, ff_rows, hops)
                    r, psi = step_unicycle_complex(r, psi, *comm.applied(n, u.v, u.omega), st.dt)
                published[:, 1:] = rows
                if hops is not None:
                    hops_pub[:, 1:] = hops
                if self.p.mode == "rotating" and self.p.flow_exchange:
                    flow_table[:] = 0.0
                    flow_table[self.s_ix, self.k_ix, nbr] = np.where(phase, u.flows_out, 0.0)
            v_ext = np.maximum(v_ext, u.v)
            v_min = np.minimum(v_min, u.v)
            om_ext = np.maximum(om_ext, u.omega)
            om_min = np.minimum(om_min, u.omega)
            clamped_steps += int(np.count_nonzero(u.clamped))
            if st.safety.enabled:
                safety_counts += np.stack([np.count_nonzero(u.safety_status == c, axis=-1) for c in range(4)], -1)
            if n % every == 0:
                rec["v"].append(u.v.copy())
                rec["omega"].append(u.omega.copy())
                rec["hold"].append(u.holding.copy())
                rec["clamp"].append(u.clamped.copy())
            last_v, last_om, last_hold, last_clamp = u.v, u.omega, u.holding, u.clamped
            if progress is not None and n % report_every == 0:
                progress(n / steps)
        # the final record has no command of its own: repeat the last one applied
        while len(rec["v"]) < len(rec["t"]):
            rec["v"].append(last_v.copy())
            rec["omega"].append(last_om.copy())
            rec["hold"].append(last_hold.copy())
            rec["clamp"].append(last_clamp.copy())
        if progress is not None:
            progress(1.0)
        idx = np.asarray(rec_ref_idx)
        return SimRecord(
            t=np.asarray(rec["t"]),
            r=np.asarray(rec["r"]),
            psi=np.asarray(rec["psi"]),
            v=np.asarray(rec["v"]),
            omega=np.asarray(rec["omega"]),
            theta_hat=np.asarray(rec["theta"]),
            w=np.asarray(rec["w"]),
            holding=np.asarray(rec["hold"]),
            clamped=np.asarray(rec["clamp"]),
            r0=ref.r0[idx],
            psi0=ref.psi0[idx],
            psi_c=ref.psi_c[idx],
            G0=ref.G0[idx],
            n_neighbours=np.asarray(rec["nn"]),
            v_extreme=np.stack([v_min, v_ext], -1),
            omega_extreme=np.stack([om_min, om_ext], -1),
            clamped_steps=clamped_steps,
            diverged_step=diverged_step,
            safety_counts=safety_counts,
            pair_min_m=pair_min,
            pair_min_t_s=pair_at[:, 0] * st.dt,
            pair_min_pair=pair_at[:, 1:].copy(),
            pair_min_source="every tick (numpy engine)",
            **({} if comm is None else comm.record_fields()),
        )

    @staticmethod
    def _guard(n, sane, diverged_step, u, state, new_state, rows, old_rows):
        """The divergence guard (:mod:`swarm.core.limits`): an agent whose new state, published row or
        command at tick ``n`` is not sane is diverged from then on (``diverged_step`` records the first
        tick). A diverged agent holds: v = ω = 0, its last sane state and row kept (and published)."""
        first = ~sane & (diverged_step < 0)
        diverged_step[first] = n
        bad = diverged_step >= 0
        keep = [np.where(bad.reshape(bad.shape + (1,) * (a.ndim - bad.ndim)), a, b) for a, b in zip(state, new_state, strict=True)]
        zero = np.zeros_like(u.v)
        u = u._replace(v=np.where(bad, zero, u.v), omega=np.where(bad, zero, u.omega), holding=u.holding | bad, clamped=u.clamped & ~bad)
        return u, type(state)(*keep), np.where(bad[..., None], old_rows, rows)

    # -- the compiled engine ---------------------------------------------------------------------------
    def _block_starts(self, steps: int, report_every: int | None) -> list[int]:
        """Ticks where the kernel hands back to Python: graph switches or range-graph updates, progress
        reports (every ``report_every`` ticks; None: no progress reported), the end. The kernel records."""
        st = self.setup
        marks = [np.array([0, steps])]
        if report_every is not None:
            marks.append(np.arange(0, steps + 1, report_every))
        g = st.graph
        if isinstance(g, SwitchingGraphs):
            idx = g.indices_at(np.arange(steps + 1) * st.dt)
            marks.append(np.flatnonzero(np.diff(idx)) + 1)
        else:
            marks.append(np.arange(0, steps + 1, st.graph_update_every))
        return sorted(set(np.concatenate(marks).tolist()))  # not np.unique: it imports numpy.ma (~15 ms)

    def _compiled_mode(self) -> tuple[int, np.ndarray, np.ndarray]:
        """The compiled kernel's ``mode`` (:func:`swarm.compiled.layout.law_mode`, plus ``RANDOM_SPLIT``), the
        seeds as int64 bits (the draws of :mod:`swarm.core.order` mask a seed to 64 bits) and ``sim_par``
        (split period, sensing noise σ of positions and orientations)."""
        st = self.setup
        mode = law_mode(self.p)
        if mode == MODE_ROTATING_FLOWS and st.flow_split != "equal":
            mode += RANDOM_SPLIT
        seeds = np.array([int(x) & 0xFFFFFFFFFFFFFFFF for x in self.seeds], dtype=np.uint64).view(np.int64)
        sim_par = np.array([st.split_period_s, st.sensing_noise_pos_m, st.sensing_noise_angle_rad], dtype=float)
        return mode, seeds, sim_par

    def _max_slots(self) -> int:
        g = self.setup.graph
        return int(g.max_slots)

    def _run_compiled(self, progress: Callable[[float], None] | None) -> SimRecord:
        """The distributed discretisation with :func:`swarm.sim.kernel.run_block` between block starts.

        Same ticks, graph calls, recordings and progress calls as the numpy loop of :meth:`run`; state
        lives in flat (S, N) arrays for the whole run and the kernel updates it in place.
        """
        kernel = self.kernel if self.kernel is not None else compiled_kernel()[0]
        st = self.setup
        steps = round(st.duration / st.dt)
        every = max(1, round(st.record_dt / st.dt))
        exact = st.discretisation == "exact"  # RK4 stages read the reference at half ticks
        stride = 2 if exact else 1
        grid = np.arange(stride * steps + 1) * (st.dt / stride) if exact else np.arange(steps + 1) * st.dt
        ref = reference_on_grid(st.reference, grid)
        ref_rows = np.ascontiguousarray(pack_reference(ref))
        ref_r0 = np.ascontiguousarray(ref.r0, dtype=float)
        S, N = self.S, self.N
        self._last_graph = None

        ini = st.initial
        state = state_to_local(ini.state_world, self.O)
        c_hat, z_hat, e_hat = (np.array(x, dtype=complex, order="C") for x in (state.c_hat, state.z_hat, state.e_hat))
        v_hat, psi_hat = (np.array(x, dtype=float, order="C") for x in (state.v_hat, state.psi_hat))
        G_hat, G_hat_dot = (np.array(x, dtype=complex, order="C") for x in (state.G_hat, state.G_hat_dot))
        r = np.array(vec(ini.r), dtype=complex, order="C")
        psi = np.array(ini.psi, dtype=float, order="C")
        O = np.ascontiguousarray(self.O)
        d_star = np.ascontiguousarray(self.d_star)
        phi_law = np.ascontiguousarray(self.phi_law)
        par = law_vector(self.p)
        saturate = bool(self.p.saturate)
        integrator = self.p.controller == "integrator"
        varpi_hat = np.array(state.varpi_hat, dtype=float, order="C")
        mode, seeds, sim_par = self._compiled_mode()
        M = self._max_slots()
        flows = np.zeros((2, S, N, M))  # chapter 4: the flows f_kj handed out at the previous tick and this one
        flow_ids = np.zeros((2, S, N, M), dtype=np.int64)
        row_limits = np.append(limits.ROW_LIMITS, limits.SPEED_LIMIT)  # the row, then ϖ̂_k

        pub = np.zeros((S, N + 1, laws.WIDTH))
        zeros = (np.zeros((S, N), complex), np.zeros((S, N)), np.zeros((S, N)), np.zeros((S, N, 2), complex))
        pub[:, 1:] = laws.pack_rows(self.p, self._own(psi), state, *zeros)
        if exact:  # the state as run_exact_block holds it: (ĉ, ẑ, ê, Ĝ, Ĝ̇) and (v̂, ψ̂, θ̂, ϖ̂, w)
            X = np.ascontiguousarray(np.concatenate([np.stack([c_hat, z_hat, e_hat], -1), G_hat, G_hat_dot], -1))
            Y = np.ascontiguousarray(np.stack([v_hat, psi_hat, state.theta_hat, varpi_hat, state.w], -1).astype(float))

        T = steps // every + 1
        rec_r = np.empty((T, S, N), dtype=complex)
        rec_psi = np.empty((T, S, N))
        rec_theta = np.empty((T, S, N))
        rec_w = np.empty((T, S, N))
        rec_nn = np.empty((T, S, N), dtype=np.int64)
        rec_cmd = np.zeros((T, 2, S, N))  # (v, ω) of each recorded tick
        rec_flags = np.zeros((T, 2, S, N), dtype=bool)  # (holding, clamp active) of the same ticks
        cmd = np.zeros((2, S, N))  # (v, ω) of the last tick run
        flags = np.zeros((2, S, N), dtype=bool)  # its (holding, clamp active)
        extremes = np.zeros((4, S, N))  # min v, max v, min ω, max ω (from 0, as the numpy loop)
        clamped_steps = 0
        diverged_step = np.full((S, N), -1, dtype=np.int64)
        guard = st.safety
        g_par = guard.vector()
        g_on, g_range, g_max = bool(guard.enabled), float(guard.range_m), int(guard.max_neighbours)
        safety_counts = np.zeros((S, 4), dtype=np.int64)
        g_mem = np.zeros((S, N, N_MEMORY))  # the filter's memory (S9), carried over blocks
        pair_min = np.full(S, np.inf)
        pair_at = np.zeros((S, 3), dtype=np.int64)
        report_every = max(1, steps // 200)

        starts = self._block_starts(steps, report_every if progress is not None else None)
        recording = (every, rec_r, rec_psi, rec_theta, rec_w, rec_nn, rec_cmd, rec_flags)  # the kernel records
        owned: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for n0, n1 in zip(starts, [*starts[1:], steps], strict=True):
            nbr, mask, _ = self._graph(n0 * st.dt, r, n0)
            if n0 == steps:
                break
            if exact:
                clamped_steps += kernel.run_exact_block(
                    n0, n1, st.dt, _kernel_array(nbr, owned), _kernel_array(mask, owned), ref_rows, ref_r0, O, d_star, phi_law,
                    par, saturate, integrator, mode, seeds, sim_par, X, Y, r, psi, cmd, flags, extremes, row_limits, diverged_step,
                    g_on, g_par, g_range, g_max, safety_counts, pair_min, pair_at, *recording,
                )  # fmt: skip
            else:
                clamped_steps += kernel.run_block(
                    n0, n1, st.dt, _kernel_array(nbr, owned), _kernel_array(mask, owned), ref_rows, ref_r0, O, d_star, phi_law,
                    par, saturate, integrator, pub, c_hat, z_hat, v_hat, psi_hat, G_hat, G_hat_dot, e_hat, r, psi,
                    cmd, flags, extremes, row_limits, diverged_step, mode, seeds, varpi_hat, flows, flow_ids, sim_par,
                    g_on, g_par, g_range, g_max, safety_counts, g_mem, pair_min, pair_at, *recording,
                )  # fmt: skip
            if progress is not None:
                first = -(-n0 // report_every) * report_every
                for n in range(first, n1, report_every):
                    progress(n / steps)
        if steps % every == 0:  # the final record, after the last tick: it has no command of its own, the last one applied is repeated
            i = steps // every
            rec_r[i] = r
            rec_psi[i] = psi
            if exact:
                rec_theta[i] = Y[..., 2] + self.O
                rec_w[i] = Y[..., 4]
            else:
                rec_theta[i] = pub[:, 1:, laws.SCALARS.index("theta_hat")] + self.O  # θ̂_k and w_k travel in the rows
                rec_w[i] = pub[:, 1:, laws.SCALARS.index("w")]
            rec_nn[i] = mask.sum(-1)
            rec_cmd[i], rec_flags[i] = cmd, flags
        if progress is not None:
            progress(1.0)
        idx = np.arange(T) * every
        ref_idx = idx * stride
        return SimRecord(
            t=idx * st.dt,
            r=real_vec(rec_r),
            psi=rec_psi,
            v=np.ascontiguousarray(rec_cmd[:, 0]),
            omega=np.ascontiguousarray(rec_cmd[:, 1]),
            theta_hat=rec_theta,
            w=rec_w,
            holding=np.ascontiguousarray(rec_flags[:, 0]),
            clamped=np.ascontiguousarray(rec_flags[:, 1]),
            r0=ref.r0[ref_idx],
            psi0=ref.psi0[ref_idx],
            psi_c=ref.psi_c[ref_idx],
            G0=ref.G0[ref_idx],
            n_neighbours=rec_nn,
            v_extreme=np.stack([extremes[0], extremes[1]], -1),
            omega_extreme=np.stack([extremes[2], extremes[3]], -1),
            clamped_steps=clamped_steps,
            diverged_step=diverged_step,
            safety_counts=safety_counts,
            pair_min_m=pair_min,
            pair_min_t_s=pair_at[:, 0] * st.dt,
            pair_min_pair=pair_at[:, 1:].copy(),
            pair_min_source="every tick (compiled engine)",
        )

    # -- exact validation path -------------------------------------------------------------------------
    def _exact_update(self, state, r, psi, ref, ref_rows, i, nbr, mask, phase, split, tick):
        S, N = self.S, self.N
        own = self._own(psi)
        table = np.empty((S, N + 1, laws.WIDTH))
        table[:, 0] = ref_rows[i]
        zero = (np.zeros((S, N), complex), np.zeros((S, N)), np.zeros((S, N)), np.zeros((S, N, 2), complex))
        table[:, 1:] = laws.pack_rows(self.p, own, state, *zero)
        view, O_rel = self._view(table, r, ref.r0[i], nbr, mask, phase, None, tick)  # noise: held over the tick's stages
        guard, _ = self._guard_view(r, psi)
        u0 = laws.agent_update(self.p, own, state, view, split, guard)
        n = mask.sum(-1, keepdims=True)
        weight = np.where(mask, 1.0 / np.maximum(n, 1), 0.0)
        weight[:, :, 0] = 0.0  # the reference's derivatives are known, already in g
        v_dot = coupling.solve_coupled(nbr, weight, 1.0, u0.deriv.v_hat)
        psi_dot = coupling.solve_coupled(nbr, weight, 1.0, u0.deriv.psi_hat)
        G_ddot = np.stack(
            (
                coupling.solve_coupled(nbr, weight, 1.0, u0.deriv.G_hat_dot[..., 0]),
                coupling.solve_coupled(nbr, weight, np.exp(-2j * O_rel), u0.deriv.G_hat_dot[..., 1]),
            ),
            -1,
        )
        if self.p.mode == "rotating":
            z_dot = u0.z_dot_used
        else:
            phi_kj = self.phi_law[:, :, None] - np.concatenate([np.zeros((S, 1)), self.phi_law], 1)[self.s_ix, nbr]
            z_dot = coupling.solve_coupled(nbr, weight, np.exp(1j * (phi_kj - O_rel)), u0.deriv.z_hat)
        table[:, 1:] = laws.pack_rows(self.p, own, state, z_dot, v_dot, psi_dot, G_ddot)
        flow_table = np.zeros((S, N + 1, N + 1))
        flow_table[self.s_ix, self.k_ix, nbr] = np.where(phase, u0.flows_out, 0.0)
        view, _ = self._view(table, r, ref.r0[i], nbr, mask, phase, flow_table, tick)
        return laws.agent_update(self.p, own, state, view, split, guard)

    def _rk4_step(self, state, r, psi, ref, ref_rows, n, nbr, mask, phase):
        h = self.setup.dt
        i = 2 * n
        split = self._split(nbr, n)

        def f(s, rr, pp, j):
            u = self._exact_update(s, rr, pp, ref, ref_rows, j, nbr, mask, phase, split, n)
            dr = u.v * np.exp(1j * pp)  # plant (3.1), world frame, complex
            return u, dr, u.omega

        def add(s, d: Derivatives, a):
            return EstimatorState(*(x + a * dx for x, dx in zip(s, d, strict=True)))

        u1, dr1, dp1 = f(state, r, psi, i)
        u2, dr2, dp2 = f(add(state, u1.deriv, h / 2), r + h / 2 * dr1, psi + h / 2 * dp1, i + 1)
        u3, dr3, dp3 = f(add(state, u2.deriv, h / 2), r + h / 2 * dr2, psi + h / 2 * dp2, i + 1)
        u4, dr4, dp4 = f(add(state, u3.deriv, h), r + h * dr3, psi + h * dp3, i + 2)
        combo = Derivatives(*((a + 2 * b + 2 * c + d) / 6.0 for a, b, c, d in zip(u1.deriv, u2.deriv, u3.deriv, u4.deriv, strict=True)))
        new_state = add(state, combo, h)
        new_state = laws.finish_step(self.p, new_state, self._reset(n))
        r_new = r + h / 6.0 * (dr1 + 2 * dr2 + 2 * dr3 + dr4)
        psi_new = psi + h / 6.0 * (dp1 + 2 * dp2 + 2 * dp3 + dp4)
        return new_state, r_new, psi_new, u1
