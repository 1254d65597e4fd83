"""``swarm world``: the embedded plant of a process run.

Integrates every unicycle exactly over each step with the (v, ω) its agent commanded
(:func:`swarm.sim.plant.step_unicycle_complex`), and publishes:

- each agent's :class:`Sensing` in that agent's own frame: neighbours from the scenario's graph
  (switching schedule; or, for a range graph, every agent within the sensing range ``r_out_m``, the
  agent applies the hysteresis itself), r_jk^k = R(−O_k)(r_j − r_k), O_kj = O_k − O_j, range; and
  the reference relative to it (from r0 in the ReferenceState) when it is pinned;
- with the collision filter on (``[safety] enabled``), in every Sensing also ``safety``: every other
  agent within ``safety.range_m`` whatever the graph, with its heading ψ_j − O_k (docs/safety.md);
- a world-frame :class:`Pose` per agent (recording only);
- in lockstep, the step tick: a Sensing addressed to agent 0 (the reference) carrying step n.

Hosted agents (``hosted``: the launcher's partition of ``swarm run --hosts K``, ``swarm world --hosted
1-100,101-200``): the Sensing of a host's agents go out as ONE :class:`SensingBatch` per host per
sensing step on ``host/<lo>-<hi>/sensing``, and each host's :class:`CommandBatch` on
``host/<lo>-<hi>/cmd`` is applied item by item as the per-agent Commands are (clamping, timeouts,
steps), an item counted only if it passes the per-agent checks and its agent is in that host's range
(:meth:`WorldProcess.on_host_cmd`). Every other agent keeps ``agent/<k>/sensing`` and ``agent/<k>/cmd``.

Lockstep: step n = tick → (ReferenceState n) → Pose n, Sensing n → wait for every live agent's
Command n (deadline) → integrate. An agent whose liveliness token is gone is excluded (its vehicle
holds) and reported. Real time: physics at ``physics_hz`` with wall-clock dt, sensing at
``rate_hz``; a command older than ``cmd_timeout_s`` counts as zero; vehicles move once everyone is
alive and t ≥ 0 (an epoch in the future: ``swarm run --lead``). One vehicle per process on its own
host: :mod:`swarm.proc.share` (written, not yet on the CLI).

Every step (lockstep) or physics step (real time) the world also measures the closest pair of
agents, centre to centre, and reports the smallest so far in its Status counters
(``safety_min_pair_um``, ``safety_min_pair_a``/``_b``, ``safety_min_pair_t_ms``): the launcher's
``summary.json`` takes the run's closest approach from them (docs/results.md).
"""

from __future__ import annotations

import asyncio
import cmath
import itertools
import math
import os
import sys
import time

import numpy as np

from swarm.errors import ConfigError, MessageError
from swarm.proc.common import CMD_TIMEOUT_S, Lifecycle, Loaded, StopEvent, keep_by_step, latest_by_step, swarm_name, tick_due, wait_any
from swarm.sim.graphs import RangeGraph, SwitchingGraphs
from swarm.sim.plant import step_unicycle_complex
from swarm.transport.codec import Validator, log_first_reject
from swarm.transport.keys import Kind, SwarmKeys, host_name, host_range
from swarm.transport.messages import Command, Pose, ReferenceState, Relative, Sensing, SensingBatch, Status, boot_id
from swarm.transport.session import Bus

_TRACE = bool(os.environ.get("SWARM_TRACE"))

TREE_N = 128
"""More agents than this: neighbour and safety sets and the closest pair from a k-d tree of the positions
(:meth:`WorldProcess.pairs_within`) instead of the N × N distance matrix (same pairs, same floats)."""


def parse_hosted(text: str | None, n: int) -> list[tuple[int, int]]:
    """``"1-100,101-200"`` → [(1, 100), (101, 200)]: the agent ranges of the hosts of a run of ``n`` agents,
    each within 1..n and none overlapping another; anything else is a ConfigError naming ``--hosted``."""
    if not text:
        return []
    out: list[tuple[int, int]] = []
    for part in text.split(","):
        got = host_range(part.strip())
        if got is None:
            raise ConfigError(f"host range {part.strip()!r} must be LO-HI with 1 <= LO <= HI (canonical decimals)", "--hosted")
        out.append(got)
    return check_hosted(out, n)


def check_hosted(ranges, n: int) -> list[tuple[int, int]]:
    """``ranges`` sorted, each (lo, hi) with 1 ≤ lo ≤ hi ≤ ``n``, none overlapping (else ConfigError ``--hosted``)."""
    out = sorted((int(lo), int(hi)) for lo, hi in ranges)
    for lo, hi in out:
        if not 1 <= lo <= hi <= n:
            raise ConfigError(f"host range {lo}-{hi} is not within the scenario's agents 1..{n}", "--hosted")
    for (lo_a, hi_a), (lo_b, hi_b) in itertools.pairwise(out):
        if lo_b <= hi_a:
            raise ConfigError(f"host ranges {lo_a}-{hi_a} and {lo_b}-{hi_b} overlap (an agent has one host)", "--hosted")
    return out


class WorldProcess:
    def __init__(self, loaded: Loaded, bus: Bus, life: Lifecycle, *, clock: str = "lockstep", rate_hz: float = 20.0,
                 physics_hz: float = 50.0, epoch: float | None = None, name: str | None = None, deadline_s: float = 2.0,
                 startup_timeout_s: float = 60.0, cmd_timeout_s: float = CMD_TIMEOUT_S, hosted=()) -> None:
        st = loaded.setup
        self.st = st
        self.bus, self.life, self.clock = bus, life, clock
        self.rate_hz, self.physics_hz = rate_hz, physics_hz
        self.deadline_s, self.startup_timeout_s, self.cmd_timeout_s = deadline_s, startup_timeout_s, cmd_timeout_s
        self.epoch = epoch if epoch is not None else time.time()
        self.loaded_runtime = loaded.scenario.runtime
        self.keys = SwarmKeys(name or swarm_name(loaded.scenario))
        self.validator = Validator(self.keys, on_first_reject=log_first_reject)
        ini = st.initial
        self.N = ini.psi.shape[1]
        self.r = ini.r[0, :, 0] + 1j * ini.r[0, :, 1]
        self.psi = ini.psi[0].astype(float).copy()
        self.O = ini.O[0].astype(float)
        self.v = np.zeros(self.N)
        self.om = np.zeros(self.N)
        self.cmds: dict[int, Command] = {}
        self.cmd_at: dict[int, float] = {}
        self.cmd_v, self.cmd_om = np.zeros(self.N), np.zeros(self.N)  # each vehicle's latest command, clamped to its box
        self.cmd_t = np.full(self.N, -np.inf)  # its arrival (monotonic s)
        self.alive_arr = np.zeros(self.N, bool)  # self.alive over 1..N, for the real-time physics step
        self.alive: dict[int, bool] = {}
        self.ref_by_step: dict[int, ReferenceState] = {}
        self.ref_latest: ReferenceState | None = None
        self.arrived = StopEvent()
        self.rng = np.random.default_rng([loaded.seed, 17])
        self.seq = {"pose": 0, "status": 0}
        # one sensing stream per addressed agent (key agent/<k>/sensing; 0: the lockstep clock), each
        # counting 1, 2, 3, ... as a receiver's SequenceTracker expects of a stream: one counter shared
        # by all N streams made each jump by N per step, beyond the tracker's bound once N > ~110 at
        # 20 Hz (400 hosted agents: every sensing rejected as "seq", docs/performance.md)
        self.sensing_seq = [0] * (self.N + 1)
        # the hosts' partition: host (lo, hi) → its batch keys; each hosted agent → its host
        self.hosted = check_hosted(hosted, self.N)
        self.host_of: dict[int, tuple[int, int]] = {k: (lo, hi) for lo, hi in self.hosted for k in range(lo, hi + 1)}
        self.host_by_name = {host_name(lo, hi): (lo, hi) for lo, hi in self.hosted}
        self.batch_seq = {h: 0 for h in self.hosted}
        self.counters = {"steps": 0, "missed_commands": 0, "held_vehicles": 0, "ref_missed": 0, "reference_ticks": 0, "cmd_wait_us": 0,
                         "ref_wait_us": 0, "cmd_clamped": 0, "sensing_published": 0, "sensing_batches": 0, "cmd_batches": 0, "cmd_batch_items": 0}
        iv = loaded.setup.params.intervals
        self.v_box, self.om_box = (iv.v_lo, iv.v_hi), (iv.omega_lo, iv.omega_hi)  # the vehicles' actuator limits
        self.excluded: set[int] = set()
        self.events: list[str] = []
        self.step = 0
        self.done = False
        self.record_every = max(1, round(st.record_dt / st.dt))
        self.t_start = 0.0  # real time: when everyone was up (t since the epoch)
        self.subs = []
        self.guard = st.safety
        self.pair_min = (np.inf, 0, 0, 0.0)  # the closest approach so far: (distance m, agent a, agent b, t s)
        self._distances: tuple[np.ndarray, np.ndarray] | None = None  # (positions, their distances): distances()
        self._tree = None  # (positions, their k-d tree): tree(), more than TREE_N agents
        self._next_sensing = 0.0  # real time: the physics step (fractional) of the next sensing, sensing_due()

    # ---- inputs -------------------------------------------------------------------------------------------
    def on_cmd(self, key: str, payload: bytes, arrived_s: float | None = None) -> None:
        try:
            _, msg = self.validator(key, payload)
        except MessageError:
            return
        self.take_cmd(msg, arrived_s)

    def on_host_cmd(self, key: str, payload: bytes, arrived_s: float | None = None) -> None:
        """A host's CommandBatch: each item checked as a Command on its own key would be (codec.Validator.item)
        and from an agent of THAT host's range only; what passes is taken as that Command (:meth:`take_cmd`),
        a bad item is dropped and counted, the others are used."""
        try:
            parsed, batch = self.validator(key, payload)
        except MessageError:
            return
        h = self.host_by_name.get(parsed.name)
        if h is None:  # not a host of this run's partition: nothing it says moves a vehicle
            self.validator.reject(key, MessageError("sender", f"a command batch of host {parsed.name!r}, not one of {self.hosted}"))
            return
        allowed = range(h[0], h[1] + 1)
        self.counters["cmd_batches"] += 1
        for msg in self.validator.items(key, batch, Command, allowed):
            self.counters["cmd_batch_items"] += 1
            self.take_cmd(msg, arrived_s)

    def take_cmd(self, msg: Command, arrived_s: float | None = None) -> None:
        """A validated Command: the vehicle's latest, clamped to its box."""
        if 1 <= msg.agent <= self.N:
            if _TRACE and msg.step % 50 == 0:
                print(f"cmd {msg.agent} step {msg.step} +{1e3 * (time.monotonic() - self._t_pub):.2f} ms", file=sys.stderr)
            i = msg.agent - 1
            self.cmds[msg.agent] = msg
            self.cmd_at[msg.agent] = self.cmd_t[i] = time.monotonic() if arrived_s is None else arrived_s
            # a vehicle cannot exceed its actuators: whatever a command says (a bug, a forgery that passed
            # validation), the plant applies it inside [v−, v+] × [ω−, ω+]; each clamped command counted once
            v = min(max(msg.v_m_s, self.v_box[0]), self.v_box[1])
            om = min(max(msg.omega_rad_s, self.om_box[0]), self.om_box[1])
            self.counters["cmd_clamped"] += int(v != msg.v_m_s or om != msg.omega_rad_s)
            self.cmd_v[i], self.cmd_om[i] = v, om
            self.arrived.set()

    def on_reference(self, key: str, payload: bytes, arrived_s: float | None = None) -> None:
        try:
            _, msg = self.validator(key, payload)
        except MessageError:
            return
        self.ref_latest = msg
        if msg.step >= 0:
            keep_by_step(self.ref_by_step, msg.step, msg)
        self.arrived.set()

    def on_alive(self, key: str, alive: bool) -> None:
        try:
            parsed = self.keys.parse(key)
            self.validator.note_alive(key, alive)
        except MessageError:
            return
        if parsed.kind is Kind.ALIVE and parsed.agent is not None:
            k = parsed.agent
            before = self.alive.get(k)
            self.alive[k] = alive
            if 1 <= k <= self.N:
                self.alive_arr[k - 1] = alive
            if 1 <= k <= self.N and before is not None and before != alive:
                t = self.step * self.st.dt if self.clock == "lockstep" else time.time() - self.epoch
                what = "rejoined" if alive else "lost (liveliness token gone): excluded, vehicle holds"
                self.events.append(f"t={t:.2f}s agent {k} {what}")
                if alive:
                    self.excluded.discard(k)
                else:
                    self.excluded.add(k)
            self.arrived.set()

    def live(self) -> list[int]:
        return [k for k in range(1, self.N + 1) if self.alive.get(k)]

    # ---- sensing ------------------------------------------------------------------------------------------
    def neighbour_sets(self, t: float, step: int) -> tuple[list[list[int]], list[bool]]:
        """Agent ids each agent senses (0 excluded) and whether it hears the reference."""
        g = self.st.graph
        if isinstance(g, SwitchingGraphs):
            nbr, mask, _ = g.at(t, 1)
            sets = [[int(j) for j, m in zip(nbr[0, k, 1:], mask[0, k, 1:], strict=True) if m] for k in range(self.N)]
            return sets, [bool(mask[0, k, 0]) for k in range(self.N)]
        assert isinstance(g, RangeGraph)
        # nearest first, only those within the sensing range, ties by id: all rows in one stable sort by
        # (row, distance) of the in-range pairs (a loop over rows cost 11 ms a step at N = 400)
        if self.N > TREE_N:
            rows, cols, dist = self.pairs_within(g.r_out, strict=True)
        else:
            d = self.distances()
            rows, cols = np.nonzero(d < g.r_out)
            dist = d[rows, cols]
        order = np.lexsort((dist, rows))
        ids = (cols[order] + 1).tolist()
        ends = np.cumsum(np.bincount(rows, minlength=self.N)).tolist()
        sets = [ids[a:b] for a, b in zip([0, *ends[:-1]], ends, strict=True)]
        return sets, [bool(x) for x in g.pinned]

    def safety_sets(self) -> list[list[int]]:
        """Agent ids within ``safety.range_m`` of each agent (centre to centre, ≤), whatever the graph
        (empty lists when the filter is off): who goes into ``Sensing.safety``."""
        if not self.guard.enabled:
            return [[] for _ in range(self.N)]
        if self.N > TREE_N:
            rows, cols, _ = self.pairs_within(self.guard.range_m)
        else:
            rows, cols = np.nonzero(self.distances() <= self.guard.range_m)  # row-major: ascending ids in each row
        ids = (cols + 1).tolist()
        ends = np.cumsum(np.bincount(rows, minlength=self.N)).tolist()
        return [ids[a:b] for a, b in zip([0, *ends[:-1]], ends, strict=True)]

    def distances(self) -> np.ndarray:
        """|r_i − r_j| of every pair, the diagonal +inf (read only): one N × N matrix per set of positions,
        shared by the closest pair, the neighbour and the safety sets of one physics step (400 agents:
        160 000 distances, computed up to three times a step before)."""
        cached = self._distances
        if cached is not None and cached[0] is self.r:
            return cached[1]
        d = np.abs(self.r[None, :] - self.r[:, None])
        np.fill_diagonal(d, np.inf)
        d.setflags(write=False)
        self._distances = (self.r, d)  # keyed by the positions array itself: every step replaces it
        return d

    def tree(self):
        """A k-d tree of the current positions (one per set of positions, as :meth:`distances`)."""
        cached = self._tree
        if cached is not None and cached[0] is self.r:
            return cached[1]
        from scipy.spatial import cKDTree

        tree = cKDTree(np.column_stack((self.r.real, self.r.imag)))
        self._tree = (self.r, tree)
        return tree

    def pairs_within(self, radius: float, *, strict: bool = False, tree=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every ordered pair (row, col) of agents (indices) within ``radius`` of each other (``strict``: <,
        else ≤), in row-major order, with its distance: what ``np.nonzero(distances() <= radius)`` and
        ``distances()[rows, cols]`` give, without the N × N matrix. The tree (its own √(dx² + dy²)) only
        proposes candidates, with a margin of 1e-9 relative that covers its rounding; each distance is then
        |r_col − r_row| as :meth:`distances` computes it, and the bound is applied to that, so the pairs and
        their distances are the matrix's, float for float (tested)."""
        tree = self.tree() if tree is None else tree
        found = tree.query_pairs(radius * (1 + 1e-9), output_type="ndarray")
        i, j = found[:, 0], found[:, 1]
        rows, cols = np.concatenate((i, j)), np.concatenate((j, i))
        dist = np.abs(self.r[cols] - self.r[rows])
        keep = dist < radius if strict else dist <= radius
        rows, cols, dist = rows[keep], cols[keep], dist[keep]
        order = np.lexsort((cols, rows))
        return rows[order], cols[order], dist[order]

    def note_closest_pair(self, t: float) -> None:
        """Fold the current closest pair (centre to centre) into :attr:`pair_min` (reported in the Status).
        Ties: the first pair in row-major order of :meth:`distances`, i.e. the smallest (a, b), a < b.
        More than :data:`TREE_N` agents: a k-d tree's nearest neighbours propose the distance and
        :meth:`pairs_within` gives the exact pairs at it (the N × N matrix at every physics step was
        a sixth of the world's time at N = 400, py-spy)."""
        if self.N < 2:
            return
        if self.N > TREE_N:
            tree = self.tree()
            near = tree.query(tree.data, k=2)[0][:, 1]
            rows, cols, dist = self.pairs_within(float(near.min()), tree=tree)
            if not rows.size:
                return
            i = int(np.argmin(dist))  # the first of the smallest, in row-major order
            a, b, d_ab = int(rows[i]), int(cols[i]), float(dist[i])
        else:
            d = self.distances()
            a, b = divmod(int(np.argmin(d)), self.N)
            d_ab = float(d[a, b])
        if d_ab < self.pair_min[0]:
            self.pair_min = (d_ab, min(a, b) + 1, max(a, b) + 1, t)

    def sensing_for(self, k: int, nbrs: list[int], pinned: bool, r0: complex | None, t: float, step: int, dt: float,
                    snap: tuple[list, list, list, list, list] | None = None, near: list[int] | None = None,
                    others: tuple[Relative, ...] | None = None) -> Sensing:
        """Agent k's Sensing; ``snap``: this step's (r, O, ψ, v, ω) as Python lists (one conversion for all agents);
        ``near``: the agents of ``Sensing.safety`` (:meth:`safety_sets`), none if not given; ``others``: its
        neighbours' Relatives made already (:meth:`exact_relatives`), else made here from ``nbrs``."""
        r, O, psi, v, om = snap if snap is not None else self._snapshot()
        i = k - 1
        r_k, O_k = r[i], O[i]
        rot = cmath.exp(-1j * O_k)
        sig_p, sig_a = self.st.sensing_noise_pos_m, self.st.sensing_noise_angle_rad

        def rel(j: int, pos: complex, O_j: float) -> Relative:
            w = pos - r_k
            O_rel = O_k - O_j
            if sig_p > 0:
                n = self.rng.normal(0.0, sig_p, 2)
                w = w + complex(n[0], n[1])
            if sig_a > 0:
                O_rel = O_rel + float(self.rng.normal(0.0, sig_a))
            x = rot * w
            return Relative(id=j, r_rel=(x.real, x.imag), O_rel=O_rel, range_m=abs(w))

        def body(j: int) -> Relative:  # a safety neighbour: exact geometry and its heading ψ_j − O_k
            w = r[j - 1] - r_k
            x = rot * w
            return Relative(id=j, r_rel=(x.real, x.imag), O_rel=O_k - O[j - 1], range_m=abs(w), psi_rel_rad=psi[j - 1] - O_k)

        if others is None:
            others = tuple(rel(j, r[j - 1], O[j - 1]) for j in nbrs)
        reference = rel(0, complex(r0), 0.0) if pinned and r0 is not None else None
        safety = tuple(body(j) for j in near) if near else ()
        msg = Sensing(agent=k, seq=self.sensing_seq[k], t_s=max(0.0, t), step=step, psi=psi[i] - O_k,
                      v_meas=v[i], omega_meas=om[i], neighbours=others, reference=reference, dt_s=dt, safety=safety, boot=boot_id())
        self.sensing_seq[k] += 1
        return msg

    def _snapshot(self) -> tuple[list, list, list, list, list]:
        return self.r.tolist(), self.O.tolist(), self.psi.tolist(), self.v.tolist(), self.om.tolist()

    def exact_relatives(self, sets: list[list[int]], only: list[int]) -> list[tuple[Relative, ...]]:
        """Without sensing noise: the neighbours' Relatives of every agent of ``only`` (``sets``: their
        ids, :meth:`neighbour_sets`), the arithmetic of :meth:`sensing_for`'s ``rel`` done on arrays of
        all pairs at once, operation for operation (w = r_j − r_k, x = e^{−iO_k}·w as (c·w.real − s·w.imag,
        c·w.imag + s·w.real), |w| by hypot, O_k − O_j), so every float is the one it makes (tested);
        the per-agent loop cost ~10 µs an agent, 400 agents 4 ms a step."""
        ks = np.repeat(np.array(only, np.intp) - 1, [len(sets[k - 1]) for k in only])
        js = np.array([j for k in only for j in sets[k - 1]], np.intp)
        ids = js.tolist()
        js -= 1
        rot = np.array([cmath.exp(-1j * o) for o in self.O.tolist()])  # as sensing_for: cmath, per agent
        w = self.r[js] - self.r[ks]
        wr, wi = w.real, w.imag
        c, sn = rot.real[ks], rot.imag[ks]
        xr = (c * wr - sn * wi).tolist()
        xi = (c * wi + sn * wr).tolist()
        rng = np.hypot(wr, wi).tolist()
        O_rel = (self.O[ks] - self.O[js]).tolist()
        made = [Relative(id=j, r_rel=(a, b), O_rel=o, range_m=d) for j, a, b, o, d in zip(ids, xr, xi, O_rel, rng, strict=True)]
        out, at = [], 0
        for k in only:
            m = len(sets[k - 1])
            out.append(tuple(made[at:at + m]))
            at += m
        return out

    def publish_sensing(self, t: float, step: int, dt: float, r0: complex | None, only: list[int]) -> None:
        sets, pinned = self.neighbour_sets(t, step)
        near = self.safety_sets()
        snap = self._snapshot()
        noisy = self.st.sensing_noise_pos_m > 0 or self.st.sensing_noise_angle_rad > 0  # draws in sensing_for's order
        made = [None] * len(only) if noisy else self.exact_relatives(sets, only)
        batches: dict[tuple[int, int], list[Sensing]] = {}
        host_of = self.host_of
        for k, others in zip(only, made, strict=True):
            msg = self.sensing_for(k, sets[k - 1], pinned[k - 1], r0, t, step, dt, snap, near[k - 1], others)
            h = host_of.get(k)
            if h is None:
                self.bus.publish(self.keys.sensing(k), msg)
            else:
                batches.setdefault(h, []).append(msg)
        for (lo, hi), items in batches.items():  # one message per host: its live agents' Sensing
            self.bus.publish(self.keys.host_sensing(lo, hi), SensingBatch(host=host_name(lo, hi), seq=self.batch_seq[lo, hi], t_s=max(0.0, t),
                                                                          step=step, items=tuple(items), boot=boot_id()))
            self.batch_seq[lo, hi] += 1
        self.counters["sensing_batches"] += len(batches)
        self.counters["sensing_published"] += len(only)

    def publish_poses(self, t: float, step: int) -> None:
        for k in range(1, self.N + 1):
            i = k - 1
            self.bus.publish(self.keys.pose(k), Pose(agent=k, seq=self.seq["pose"], t_s=max(0.0, t), step=step,
                                                     r_world_m=(float(self.r[i].real), float(self.r[i].imag)),
                                                     psi_world_rad=float(self.psi[i]), v_m_s=float(self.v[i]),
                                                     omega_rad_s=float(self.om[i]), boot=boot_id()))
        self.seq["pose"] += 1

    def status(self, state: str = "running", detail: str = "") -> None:
        c = dict(self.counters)
        c["step"] = self.step
        c["live_agents"] = len(self.live())
        d, a, b, t = self.pair_min
        if math.isfinite(d):
            c.update(safety_min_pair_um=round(1e6 * d), safety_min_pair_a=a, safety_min_pair_b=b, safety_min_pair_t_ms=round(1e3 * t))
        c.update(self.validator.counter.as_status_counters())
        c["seq_recoveries"] = sum(t.recoveries for t in self.validator.trackers.values())
        self.bus.publish(self.keys.proc_status("world"), Status(
            who="world", seq=self.seq["status"], t_s=max(0.0, time.time() - self.epoch), state=state,
            detail=(detail or "; ".join(self.events[-8:]))[:1024], counters=c, boot=boot_id()))
        self.seq["status"] += 1

    async def _wait(self, timeout: float) -> None:
        self.arrived.clear()
        await wait_any(timeout, self.arrived, self.life.stop)

    # ---- clocks -------------------------------------------------------------------------------------------
    async def wait_for_everyone(self) -> None:
        deadline = time.monotonic() + self.startup_timeout_s
        while not self.life.stop.is_set() and time.monotonic() < deadline:
            if len(self.live()) == self.N and self.alive.get(0):
                return
            await self._wait(deadline - time.monotonic())
        missing = [k for k in range(0, self.N + 1) if not self.alive.get(k)]
        if missing:
            self.events.append(f"started without {missing} (not alive after {self.startup_timeout_s:.0f} s)")

    async def lockstep(self) -> None:
        dt = self.st.dt
        steps = round(self.st.duration / dt)
        await self.wait_for_everyone()
        for n in range(steps + 1):
            if self.life.stop.is_set():
                return
            self.step = n
            t = n * dt
            if tick_due(n, max(self.ref_by_step, default=-1)):  # the reference runs LOCKSTEP_AHEAD steps ahead
                self.bus.publish(self.keys.sensing(0), Sensing(agent=0, seq=self.sensing_seq[0], t_s=t, step=n, psi=0.0,
                                                               v_meas=0.0, omega_meas=0.0, dt_s=dt, boot=boot_id()))
                self.sensing_seq[0] += 1
                self.counters["reference_ticks"] += 1
            t_ref0 = time.monotonic()
            deadline = t_ref0 + self.deadline_s
            while n not in self.ref_by_step and not self.life.stop.is_set() and time.monotonic() < deadline:
                await self._wait(deadline - time.monotonic())
            self.counters["ref_wait_us"] += int(1e6 * (time.monotonic() - t_ref0))
            ref = self.ref_by_step.get(n)
            if ref is None:
                self.counters["ref_missed"] += 1
                ref = latest_by_step(self.ref_by_step, n)
            r0 = complex(*ref.r0) if ref is not None else None
            live = self.live()
            self.publish_sensing(t, n, dt, r0, live)  # first: the agents tick on it while the world does the rest
            if n % self.record_every == 0 or n == steps:
                self.publish_poses(t, n)
            if n < steps:  # the closest pair at every step the plant takes (as swarm sim measures its ticks)
                self.note_closest_pair(t)
            if _TRACE and n % 50 == 0:
                print(f"step {n} sensing published at {time.time() % 100:.4f}", file=sys.stderr)
            self._t_pub = time.monotonic()
            if n == steps:
                break
            t_cmd0 = time.monotonic()
            deadline = t_cmd0 + self.deadline_s
            while not self.life.stop.is_set():
                waiting = [k for k in self.live() if not (k in self.cmds and self.cmds[k].step == n)]
                if not waiting or time.monotonic() >= deadline:
                    self.counters["missed_commands"] += len(waiting)
                    break
                await self._wait(deadline - time.monotonic())
            self.counters["cmd_wait_us"] += int(1e6 * (time.monotonic() - t_cmd0))
            self.apply_commands(lambda k, n=n: k in self.cmds and self.cmds[k].step == n and self.alive.get(k, False))
            self.r, self.psi = step_unicycle_complex(self.r, self.psi, self.v, self.om, dt)
            self.counters["steps"] += 1
        self.done = True
        self.status("done")

    def apply_commands(self, fresh) -> None:
        """Every vehicle whose latest command is ``fresh(k)`` follows it (clamped at its receipt, :meth:`on_cmd`);
        the others hold (v = ω = 0), counted in ``held_vehicles``."""
        self.apply_mask(np.array([k in self.cmds and fresh(k) for k in range(1, self.N + 1)], bool))

    def apply_mask(self, fresh: np.ndarray) -> None:
        """:meth:`apply_commands` for a boolean array over the vehicles (one numpy step for all of them)."""
        self.v = np.where(fresh, self.cmd_v, 0.0)
        self.om = np.where(fresh, self.cmd_om, 0.0)
        self.counters["held_vehicles"] += int(self.N - np.count_nonzero(fresh))

    def apply_realtime(self, now: float) -> None:
        """Real time, before a physics step at monotonic ``now``: a live agent's vehicle follows its latest
        command for ``cmd_timeout_s`` after its arrival, and holds otherwise."""
        self.apply_mask(self.alive_arr & (now - self.cmd_t <= self.cmd_timeout_s))

    def after_physics_step(self, t: float) -> None:
        """Real time, after each physics step at swarm time ``t``: the closest pair of the whole world."""
        self.note_closest_pair(t)

    def poses_due(self, i: int, t: float) -> bool:
        """Real time: publish the poses at physics step ``i`` (swarm time ``t``)? Every record period."""
        return i % max(1, round(self.physics_hz * self.st.record_dt)) == 0

    def sensing_due(self, i: int) -> bool:
        """Real time: publish sensing at physics step ``i``? At ``rate_hz`` on average over the physics
        steps (``physics_hz / rate_hz`` steps apart, rounded step by step: 2, 3, 2, 3 ... at 50 / 20 Hz).
        The rate rounded once (``i % round(physics_hz / rate_hz)``, until 18 Dec) published 25 Sensing a
        second at 20 Hz: a quarter more than an agent ticks on, for the world to build and the router
        and every host to carry and decode. Call it once per step, ``i`` = 0, 1, 2, ..."""
        every = self.physics_hz / self.rate_hz
        if i == 0:
            self._next_sensing = 0.0
        if i + 0.5 < self._next_sensing:
            return False
        while self._next_sensing <= i + 0.5:
            self._next_sensing += every
        return True

    async def realtime(self) -> None:
        await self.wait_for_everyone()
        while not self.life.stop.is_set() and time.time() < self.epoch:  # t = 0 not yet (swarm run --lead)
            await self.life.stop.sleep(min(0.05, self.epoch - time.time()))
        period = 1.0 / self.physics_hz
        self.t_start = time.time() - self.epoch
        next_t = time.monotonic()
        last = time.monotonic()
        i = 0
        while not self.life.stop.is_set():
            for sub in self.subs:
                sub.drain()
            now_mono = time.monotonic()
            dt = now_mono - last
            last = now_mono
            if i > 0:
                self.apply_realtime(now_mono)
                self.r, self.psi = step_unicycle_complex(self.r, self.psi, self.v, self.om, dt)
                self.counters["steps"] += 1
            t = time.time() - self.epoch
            self.after_physics_step(t)
            if self.sensing_due(i):
                ref = self.ref_latest
                r0 = None
                if ref is not None:
                    lag = max(0.0, t - ref.t_s)  # extrapolate r0 along ṙ0 = v0 u(ψ0) to now
                    r0 = complex(*ref.r0) + lag * ref.v0 * np.exp(1j * ref.psi0)
                self.publish_sensing(t, -1, 0.0, r0, self.live())
            if self.poses_due(i, t):
                self.publish_poses(t, -1)
            if t - self.t_start >= self.st.duration:
                self.done = True
                self.status("done")
                return
            i += 1
            next_t += period
            next_t = max(next_t, time.monotonic() - period)
            if await self.life.stop.sleep(next_t - time.monotonic()):
                return

    async def status_loop(self) -> None:
        while not self.life.stop.is_set():
            self.status("done" if self.done else "running")
            await self.life.stop.sleep(1.0)

    async def run(self) -> None:
        # real time pulls its inputs at each physics step instead (a command's arrival only feeds
        # the command timeout, so the drain's time will do: no Python on Zenoh's threads)
        poll = self.clock == "realtime"
        self.subs = [self.bus.subscribe(self.keys.all_of_kind(Kind.CMD), self.on_cmd, poll=poll),
                     self.bus.subscribe(self.keys.reference_state(), self.on_reference, poll=poll)]
        if self.hosted:  # the hosts' command batches, polled with the rest in real time
            self.subs.insert(1, self.bus.subscribe(self.keys.all_host_cmds(), self.on_host_cmd, poll=poll))
        self.bus.subscribe_liveliness(self.keys.all_alive(), self.on_alive)
        from swarm.proc.sessions import state_reliability

        reliability = state_reliability(self.loaded_runtime, self.clock)  # real time: best-effort by default
        for k in range(0, self.N + 1):  # no batching delay on the lockstep critical path
            if k not in self.host_of:
                self.bus.publisher(self.keys.sensing(k), reliability=reliability)
        for lo, hi in self.hosted:
            self.bus.publisher(self.keys.host_sensing(lo, hi), reliability=reliability)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self.lockstep() if self.clock == "lockstep" else self.realtime(), name="world-clock")
            tg.create_task(self.status_loop(), name="world-status")
            tg.create_task(self.life.watchdog(), name="world-watchdog")
        self.status("stopped")
