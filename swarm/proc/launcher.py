"""``swarm run``: the process swarm launched by one command, and its recorder.

Opens the router session in this process (``mode: "router"``, ``tcp/127.0.0.1:<free port>``,
multicast scouting off), starts the world, the reference and one process per agent
(``sys.executable -m swarm …``, each its own Zenoh client session), records poses, commands,
states, sensing, the reference and statuses, shows progress, and stops every child on completion,
Ctrl-C or SIGTERM (SIGTERM, then SIGKILL after a grace period). Children also stop by themselves
when the launcher dies (PR_SET_PDEATHSIG and a parent-pid watchdog).

The run directory is ``swarm sim``'s (:func:`swarm.run.write_run_dir`) with ``run.mcap`` (the
recording, on the swarm's epoch) plus ``router.txt`` (the endpoint, for ``swarm reshape --run-dir``),
``pids.json``, ``logs/``, ``live.txt`` (with ``live``: the URL of the Foxglove live view) and, in ``summary.json``,
``messages`` (rates, ages at use p50/p99, drops, rejects per reason, per agent and in total) and
``process_run`` (clock, wall time, events such as lost or rejoined agents, exit codes, the reshapes
operators issued, and how the published reference compared with the scenario's).

What the summary measures against: the recorder does not take r0, ψ0, G0 from the
``reference/state`` messages it hears (anyone who may put there, or anyone at all with security
off, could move the measure). It computes the reference itself from the scenario
(:func:`swarm.core.reference.reference_at`, the spec the reference process runs; deterministic in
t, on the swarm's epoch) plus the reshapes it saw on the operators' keys (``reference/reshape/*``;
with security on only an operator may put there, and only on its own name's key). Each reshape's
blend starts at the step the reference acknowledged in its Status (so both agree exactly) if that
is within :data:`RESHAPE_ACK_WINDOW_S` of the recorder's own estimate, else at the estimate. The
published states are then compared with the computed reference and the gaps reported
(``process_run.reference``): large gaps mean the agents were fed another reference, which is what
the summary then says, not hides.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from array import array
from collections import Counter, defaultdict
from collections.abc import Callable
from operator import itemgetter
from pathlib import Path

import numpy as np

from swarm.core.reference import ReshapeEvent
from swarm.errors import ConfigError, MessageError, SwarmError
from swarm.net.faults import faults_from_runtime
from swarm.net.launch import free_ports
from swarm.proc.common import CMD_TIMEOUT_S, Lifecycle, Loaded, die_with_parent, freeze_heap, swarm_name
from swarm.run import analyse, write_run_dir
from swarm.sim.simulator import SimRecord
from swarm.transport.codec import Validator, split_status_counters
from swarm.transport.keys import Kind, SwarmKeys, host_range
from swarm.transport.messages import Command
from swarm.transport.session import Bus, Subscription

WATCH_PERIOD_S = 0.1
"""The launcher's watch loop: progress, the world's liveness, and the recorder's drain."""

RESHAPE_ACK_WINDOW_S = 1.0
"""A reshape's start acknowledged by the reference is used only within this much swarm time of the
recorder's own estimate (its arrival), so a forged acknowledgement moves a blend by at most this."""

REFERENCE_AGREEMENT = 1e-6
"""A published reference state agrees with the computed one when r0 (m), ψ0 (rad) and every G0
entry are within this (rounding and Simpson's O(h⁴) between grid points are far below it)."""

REFERENCE_CHECK_AFTER_S = 1.0
"""Published states stamped later than the record's last time plus this are not evaluated (counted
as outside the run: a forged t_s could otherwise make the recorder integrate to t = 1e10 s)."""

STOP_GRACE_S = 5.0

STATUS_SILENCE_S = 5.0
"""An agent whose last Status arrived longer than this before the end of the run is reported silent
(:meth:`Recorder.silent_agents`): it sends one a second."""

POSE_GAP_S = 1.0
""":attr:`Recorder.pose_grid_s`: poses further apart than this are not interpolated across."""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Recorder:
    """Everything a run directory needs, gathered from the bus (on the launcher's event loop).

    ``pose_grid_s``: real-time poses from senders that do not publish in rounds (rover gateways, each
    at its vehicle's telemetry instants) are interpolated onto the grid t = i·pose_grid_s of swarm
    time, each agent between its two poses around the instant (never across a gap over
    :data:`POSE_GAP_S`); a grid instant every agent reached is a record. Without it a real-time round
    is the world's: one ``seq`` shared by every agent's pose."""

    def __init__(self, loaded: Loaded, keys: SwarmKeys, clock: str, epoch: float | None = None,
                 pose_grid_s: float | None = None) -> None:
        self.pose_grid_s = pose_grid_s
        self.t_end_s: float | None = None  # pose_grid_s: no grid instant after this swarm time is recorded
        self._last_pose: dict[int, tuple] = {}
        self.loaded = loaded
        self.epoch = time.time() if epoch is None else epoch  # real time: the swarm's t = 0 (wall clock)
        self.N = loaded.setup.d_star.shape[0]
        self.keys = keys
        self.clock = clock
        self.validator = Validator(keys)
        self.poses: dict[int, dict[int, tuple]] = defaultdict(dict)  # step (or pose seq) → k → (t, x, y, psi, v, om)
        self.cmds: dict[int, dict[int, tuple]] = defaultdict(dict)  # step → k → (v, om, holding)
        self.cmd_latest: dict[int, tuple] = {}
        self.cmd_arrived: dict[int, float] = {}  # k → monotonic arrival of its latest command (real time: is it stale?)
        self.clock_s: Callable[[], float] = time.monotonic  # when a message is handled (a test may set its own)
        self.states: dict[int, dict[int, tuple]] = defaultdict(dict)  # step → k → (theta_hat, w)
        self.state_latest: dict[int, tuple] = {}
        self.nn: dict[int, dict[int, int]] = defaultdict(dict)
        self.nn_latest: dict[int, int] = {}
        self.complete: list[int] = []  # pose rounds (step or seq) in the order they became complete (the live view's feed)
        self.refs: dict[int, tuple] = {}  # what was published (the live view shows it), by lockstep step
        self.ref_list: list[tuple] = []  # the same in real time
        self.ref_all = array("d")  # every published state, 9 doubles each (t_s, r0, psi0, psi_c, G0): compared with the scenario's
        self.reshapes_seen: list[dict] = []  # every operator reshape, in order of arrival
        self.reshape_acks: dict[tuple[int, int], tuple[int, int]] = {}  # (boot, seq) → (index, start step), from the reference
        self.statuses: dict[str, object] = {}
        self.status_at: dict[str, float] = {}  # monotonic arrival of each process's last Status
        self.counts: Counter[tuple[str, int]] = Counter()
        self.v_ext = np.zeros((self.N, 2))
        self.om_ext = np.zeros((self.N, 2))
        self.alive_events: list[str] = []
        self.world_step = 0
        self.world_t = 0.0
        self.world_done = asyncio.Event()  # every one of world_names reported done
        self.world_names = {"world"}  # the world process, or one share per vehicle (Launcher world_shares: world-K)
        self._worlds_done: set[str] = set()
        self.changed = asyncio.Event()
        self.record_every = max(1, round(loaded.setup.record_dt / loaded.setup.dt))
        self.drained: list[Subscription] = []
        self._pending: list[tuple[float, Callable[[str, bytes], None], str, bytes]] = []  # (arrival, handler, key, payload)

    def _ok(self, key: str, payload: bytes):
        try:
            return self.validator(key, payload)
        except MessageError:
            return None

    def on_pose(self, key: str, payload: bytes) -> None:
        got = self._ok(key, payload)
        if got is None:
            return
        m = got[1]
        self.counts[("pose", m.agent)] += 1
        if self.pose_grid_s is not None and m.step < 0:
            self._on_pose_grid(m)
            return
        idx = m.step if m.step >= 0 else m.seq
        if m.step < 0 or m.step % self.record_every == 0 or m.step == self._last_step():
            poses = self.poses[idx]
            new = m.agent not in poses
            poses[m.agent] = (m.t_s, *m.r_world_m, m.psi_world_rad, m.v_m_s, m.omega_rad_s)
            if new and len(poses) == self.N:
                self.complete.append(idx)
            if m.step < 0 and len(poses) == self.N:  # a complete real-time round (the only ones recorded): what came with it
                self.states[idx] = dict(self.state_latest)
                self.nn[idx] = dict(self.nn_latest)
                self.cmds[idx] = self._applied_commands(poses)
        if m.step >= 0:
            self.world_step = max(self.world_step, m.step)
        self.world_t = max(self.world_t, m.t_s)

    def _applied_commands(self, poses: dict[int, tuple]) -> dict[int, tuple]:
        """Real time, the world plant: each vehicle's input at a complete round. Its latest command while
        that is fresh; once older than the world's command timeout, what the world applied instead (the
        pose's v, ω: a hold), marked holding. Repeating a command the recorder last heard (an agent cut off
        by a partition) would record motion the vehicle did not make."""
        now = self.clock_s()
        out = dict(self.cmd_latest)
        for k, arrived in self.cmd_arrived.items():
            if now - arrived > CMD_TIMEOUT_S and k in poses:
                out[k] = (poses[k][4], poses[k][5], True)
        return out

    def _on_pose_grid(self, m) -> None:
        """:attr:`pose_grid_s`: interpolate agent k's motion between its last pose and this one onto
        every grid instant in between (positions and speeds linearly, the heading along the shorter arc)."""
        k = m.agent
        if not 1 <= k <= self.N:
            return
        new = (m.t_s, *m.r_world_m, m.psi_world_rad, m.v_m_s, m.omega_rad_s)
        prev = self._last_pose.get(k)
        if prev is not None and new[0] <= prev[0]:
            return  # a telemetry sample not newer than the last one
        self._last_pose[k] = new
        self.world_t = max(self.world_t, m.t_s)
        g = self.pose_grid_s
        if prev is None:
            if new[0] < g:  # the first pose after the epoch stands for t = 0 (it is less than a grid step later)
                prev = (0.0, *new[1:])
            else:
                return
        if new[0] - prev[0] > POSE_GAP_S:
            return
        span = new[0] - prev[0]
        dpsi = math.remainder(new[3] - prev[3], 2.0 * math.pi)
        first = math.ceil(prev[0] / g) if prev[0] == 0.0 else math.floor(prev[0] / g) + 1
        last = math.floor(new[0] / g)
        if self.t_end_s is not None:
            last = min(last, math.floor(self.t_end_s / g + 1e-9))
        for i in range(first, last + 1):
            a = (i * g - prev[0]) / span if span > 0 else 1.0
            sample = (i * g, prev[1] + a * (new[1] - prev[1]), prev[2] + a * (new[2] - prev[2]), prev[3] + a * dpsi,
                      prev[4] + a * (new[4] - prev[4]), prev[5] + a * (new[5] - prev[5]))
            poses = self.poses[i]
            fresh = k not in poses
            poses[k] = sample
            if fresh and len(poses) == self.N:
                self.complete.append(i)
                self.states[i] = dict(self.state_latest)
                self.nn[i] = dict(self.nn_latest)
                self.cmds[i] = dict(self.cmd_latest)

    def _last_step(self) -> int:
        return round(self.loaded.setup.duration / self.loaded.setup.dt)

    def on_cmd(self, key: str, payload: bytes) -> None:
        got = self._ok(key, payload)
        if got is None:
            return
        self.take_cmd(got[1])

    def on_host_cmd(self, key: str, payload: bytes) -> None:
        """A host's CommandBatch: each item recorded as the Command on its own key would be, after the
        same checks the world makes (codec.Validator.item; an item of an agent outside the host's range
        is rejected, as the world rejects it)."""
        got = self._ok(key, payload)
        if got is None:
            return
        lo, hi = host_range(got[0].name)
        for i, raw in enumerate(got[1].items):
            try:
                m = self.validator.item(key, raw, i, Command, range(lo, hi + 1))
            except MessageError:
                continue
            self.take_cmd(m)

    def take_cmd(self, m: Command) -> None:
        if not 1 <= m.agent <= self.N:
            return
        self.counts[("cmd", m.agent)] += 1
        if m.step >= self._last_step():
            return  # the agents answer the final sensing too; the world never applies that command (nor does swarm sim)
        i = m.agent - 1
        self.v_ext[i] = (min(self.v_ext[i, 0], m.v_m_s), max(self.v_ext[i, 1], m.v_m_s))
        self.om_ext[i] = (min(self.om_ext[i, 0], m.omega_rad_s), max(self.om_ext[i, 1], m.omega_rad_s))
        entry = (m.v_m_s, m.omega_rad_s, m.holding)
        self.cmd_latest[m.agent] = entry
        self.cmd_arrived[m.agent] = self.clock_s()
        if m.step >= 0 and (m.step % self.record_every == 0 or m.step == self._last_step() - 1):
            self.cmds[m.step][m.agent] = entry

    def on_state(self, key: str, payload: bytes) -> None:
        got = self._ok(key, payload)
        if got is None:
            return
        m = got[1]
        if not 1 <= m.sender <= self.N:
            return
        self.counts[("state", m.sender)] += 1
        O = float(self.loaded.setup.initial.O[0, m.sender - 1])
        entry = (m.theta_hat + O, m.w)  # world-frame phase, as the simulator records it
        self.state_latest[m.sender] = entry
        if m.step >= 0 and m.step % self.record_every == 0:
            self.states[m.step][m.sender] = entry

    def on_sensing(self, key: str, payload: bytes) -> None:
        got = self._ok(key, payload)
        if got is None:
            return
        m = got[1]
        if not 1 <= m.agent <= self.N:
            return
        self.counts[("sensing", m.agent)] += 1
        n = len(m.neighbours) + (m.reference is not None)
        self.nn_latest[m.agent] = n
        if m.step >= 0 and m.step % self.record_every == 0:
            self.nn[m.step][m.agent] = n

    def on_reference(self, key: str, payload: bytes) -> None:
        got = self._ok(key, payload)
        if got is None:
            return
        m = got[1]
        self.counts[("reference", 0)] += 1
        entry = (m.t_s, *m.r0, m.psi0, float(np.arctan2(m.c0[1], m.c0[0])), *m.G0)
        self.ref_all.extend(entry)
        if m.step >= 0:
            if m.step % self.record_every == 0 or m.step == self._last_step():
                self.refs[m.step] = entry
        else:
            self.ref_list.append(entry)

    def on_reshape(self, key: str, payload: bytes, arrived_s: float | None = None) -> None:
        """An operator's reshape (the key's operator is ``issued_by``): logged, and applied to the
        reference the summary measures against, from the step :meth:`operator_reshapes` decides."""
        from swarm.proc.reference import reshape_target

        got = self._ok(key, payload)
        if got is None:
            return
        m = got[1]
        target = reshape_target(m)
        if target is None:  # the reference refuses it too
            self.validator.counter["singular"] += 1
            return
        dt = self.loaded.setup.dt
        if self.clock == "lockstep":
            # the world ticked world_step (its latest round heard); the reference has published one more
            t_arrival = self.world_step * dt
            estimate = self.world_step + 2
        else:
            wall = time.time() - (time.monotonic() - arrived_s) if arrived_s is not None else time.time()
            t_arrival = max(0.0, wall - self.epoch)
            estimate = math.ceil(t_arrival / dt)
        self.reshapes_seen.append({"issued_by": m.issued_by, "seq": m.seq, "boot": m.boot, "G_target": list(target),
                                   "over_s": float(m.over_s), "received_t_s": t_arrival, "estimated_step": estimate})

    def _note_reshape_acks(self, m) -> None:
        """The reference's acknowledgements in its Status: ``reshape_<i>_at_step`` / ``_seq`` / ``_boot``."""
        c = m.counters
        for name, at_step in c.items():
            if name.startswith("reshape_") and name.endswith("_at_step"):
                i = name[len("reshape_"):-len("_at_step")]
                seq, boot = c.get(f"reshape_{i}_seq"), c.get(f"reshape_{i}_boot")
                if i.isdigit() and seq is not None and boot is not None:
                    self.reshape_acks[(boot, seq)] = (int(i), at_step)

    def operator_reshapes(self) -> list[tuple[ReshapeEvent, dict]]:
        """Every reshape seen, as the blend the summary applies and its log entry (summary.json
        ``process_run.reshapes``), in the order the reference applies them (by start, then its index)."""
        dt = self.loaded.setup.dt
        out = []
        for n, r in enumerate(self.reshapes_seen):
            ack = self.reshape_acks.get((r["boot"], r["seq"]))
            entry = {"issued_by": r["issued_by"], "received_t_s": r["received_t_s"], "G_target": r["G_target"], "over_s": r["over_s"]}
            if ack is not None and abs(ack[1] - r["estimated_step"]) * dt <= RESHAPE_ACK_WINDOW_S:
                step, order, entry["start_from"] = ack[1], ack[0], "the reference's acknowledgement"
            else:
                step, order = r["estimated_step"], float("inf")
                entry["start_from"] = ("the recorder's arrival time: no acknowledgement from the reference" if ack is None else
                                       f"the recorder's arrival time: the reference acknowledged step {ack[1]}, more than "
                                       f"{RESHAPE_ACK_WINDOW_S:g} s away")
            entry["start_t_s"] = step * dt
            out.append(((step, order, n), ReshapeEvent(step * dt, r["over_s"], tuple(r["G_target"])), entry))
        out.sort(key=itemgetter(0))
        return [(ev, entry) for _, ev, entry in out]

    def on_status(self, key: str, payload: bytes) -> None:
        got = self._ok(key, payload)
        if got is None:
            return
        parsed, m = got
        self.statuses[m.who] = m
        self.status_at[m.who] = self.clock_s()
        if parsed.kind is Kind.PROC_STATUS and m.who == "reference":
            self._note_reshape_acks(m)
        if parsed.kind is Kind.PROC_STATUS and m.who in self.world_names and m.state == "done":
            self._worlds_done.add(m.who)
            if self._worlds_done == self.world_names:
                self.world_done.set()
        self.changed.set()

    def on_alive(self, key: str, alive: bool) -> None:
        try:
            parsed = self.keys.parse(key)
        except MessageError:
            return
        self.alive_events.append(f"{time.strftime('%H:%M:%S')} agent {parsed.agent} {'alive' if alive else 'gone'}")

    def subscribe(self, bus: Bus) -> None:
        """Poses, commands, states and the reference wait in their inboxes for :meth:`drain` (the
        record needs them all, but not at once: one drain per watch period instead of a loop
        wake-up per batch of samples); statuses and liveliness are handled as they come."""
        k = self.keys
        streams = [(k.all_of_kind(Kind.POSE), self.on_pose), (k.all_of_kind(Kind.CMD), self.on_cmd),
                   (k.all_host_cmds(), self.on_host_cmd), (k.reference_state(), self.on_reference)]
        if self.loaded.scenario.mode == "rotating":  # θ̂, w are recorded for rotating runs only
            streams.append((k.all_of_kind(Kind.STATE), self.on_state))
        for key_expr, handler in streams:
            def later(key: str, payload: bytes, arrived_s: float, handler=handler) -> None:
                self._pending.append((arrived_s, handler, key, payload))

            self.drained.append(bus.subscribe(key_expr, later, capacity=100000, wake=False))

        def reshape_later(key: str, payload: bytes, arrived_s: float) -> None:  # in order with the poses: its step
            self._pending.append((arrived_s, functools.partial(self.on_reshape, arrived_s=arrived_s), key, payload))

        self.drained.append(bus.subscribe(k.all_reshapes(), reshape_later, capacity=1000, wake=False))
        bus.subscribe(k.all_of_kind(Kind.STATUS), self.on_status)
        bus.subscribe(f"{k.prefix}proc/*/status", self.on_status)
        bus.subscribe_liveliness(k.all_alive(), self.on_alive)

    def drain(self) -> None:
        """Record what :meth:`subscribe`'s inboxes hold, in order of arrival across the streams (as
        handling each sample on arrival would: a real-time pose round records the latest command)."""
        for sub in self.drained:
            sub.drain()
        batch, self._pending = self._pending, []
        batch.sort(key=itemgetter(0))  # stable: a tie keeps its stream's order
        for _, handler, key, payload in batch:
            handler(key, payload)

    # ---- the record -------------------------------------------------------------------------------------
    def record(self) -> SimRecord:
        st = self.loaded.setup
        N = self.N
        idxs = sorted(i for i, d in self.poses.items() if len(d) == N)
        if len(idxs) < 2:
            raise SwarmError("the run recorded fewer than two complete pose sets")
        T = len(idxs)
        t = np.zeros(T)
        r = np.zeros((T, N, 2))
        psi = np.zeros((T, N))
        v = np.zeros((T, N))
        om = np.zeros((T, N))
        hold = np.zeros((T, N), bool)
        theta = np.zeros((T, N))
        w = np.zeros((T, N))
        nn = np.zeros((T, N), int)
        last_cmd: dict[int, tuple] = {}
        last_state: dict[int, tuple] = {}
        last_nn: dict[int, int] = {}
        for a, i in enumerate(idxs):
            for k, p in self.poses[i].items():
                t[a] = p[0] if self.clock == "realtime" else i * st.dt
                r[a, k - 1] = p[1:3]
                psi[a, k - 1] = p[3]
            sets = self._neighbour_counts(t[a], r[a])
            for k in range(1, N + 1):
                self.nn[i].setdefault(k, sets[k - 1])
                step_cmd = i - 1 if (self.clock == "lockstep" and i == self._last_step()) else i  # the last record repeats the last command
                c = self.cmds.get(step_cmd, {}).get(k, last_cmd.get(k, (0.0, 0.0, True)))
                last_cmd[k] = c
                v[a, k - 1], om[a, k - 1], hold[a, k - 1] = c
                s = self.states.get(i, {}).get(k, last_state.get(k, (0.0, 0.0)))
                last_state[k] = s
                theta[a, k - 1], w[a, k - 1] = s
                q = self.nn.get(i, {}).get(k, last_nn.get(k, 0))
                last_nn[k] = q
                nn[a, k - 1] = q
        if not self.ref_all:
            raise SwarmError("the run recorded no reference state (did the reference process start?)")
        ref = self._measured_reference(t)
        r0, psi0, psi_c, G0 = ref.r0, ref.psi0, ref.psi_c, ref.G0
        clamped_steps = sum(int(m.counters.get("clamped_ticks", 0)) for who, m in self.statuses.items() if who.startswith("agent/"))
        diverged = np.full((1, N), -1, dtype=np.int64)  # the agents' own divergence guards (swarm.core.limits), by swarm time
        for k in range(1, N + 1):
            m = self.statuses.get(f"agent/{k}")
            if m is not None and m.counters.get("diverged"):
                diverged[0, k - 1] = round(m.counters.get("diverged_at_ms", 0) / 1000.0 / st.dt)
        # the collision filter's statuses, as the agents counted them; the closest pair at every step, as the world measured it
        counts = np.zeros((1, 4), dtype=np.int64)
        for who, m in self.statuses.items():
            if who.startswith("agent/"):
                c = m.counters
                counts[0] += (c.get("safety_ticks", 0) - c.get("safety_modified", 0) - c.get("safety_infeasible", 0)
                              - c.get("safety_deadlock", 0), c.get("safety_modified", 0), c.get("safety_infeasible", 0),
                              c.get("safety_deadlock", 0))
        world = self.statuses.get("world")
        pair: dict[str, np.ndarray | str] = {}
        if world is not None and "safety_min_pair_um" in world.counters:
            c = world.counters
            where = "every world step" if self.clock == "lockstep" else "every physics step of the world"
            pair = dict(pair_min_m=np.array([c["safety_min_pair_um"] / 1e6]), pair_min_t_s=np.array([c["safety_min_pair_t_ms"] / 1e3]),
                        pair_min_pair=np.array([[c["safety_min_pair_a"], c["safety_min_pair_b"]]]), pair_min_source=where)
        return SimRecord(
            t=t, r=r[:, None], psi=psi[:, None], v=v[:, None], omega=om[:, None], theta_hat=theta[:, None], w=w[:, None],
            holding=hold[:, None], clamped=np.zeros((T, 1, N), bool), r0=r0, psi0=psi0, psi_c=psi_c, G0=G0,
            n_neighbours=nn[:, None], v_extreme=self.v_ext[None], omega_extreme=self.om_ext[None], clamped_steps=clamped_steps,
            diverged_step=diverged, safety_counts=counts, **pair,  # type: ignore[arg-type]
        )

    def _measured_reference(self, t: np.ndarray):
        """The scenario's reference with the operators' reshapes at the record's times ``t``, and in
        :attr:`reference_report` how every published state compared with it."""
        import dataclasses

        from swarm.core.reference import reference_at

        st = self.loaded.setup
        events = tuple(ev for ev, _ in self.operator_reshapes())
        spec = dataclasses.replace(st.reference, reshapes=(*st.reference.reshapes, *events))
        pub = np.frombuffer(self.ref_all, dtype=float).reshape(-1, 9)
        inside = (pub[:, 0] <= t[-1] + REFERENCE_CHECK_AFTER_S)
        pub_in = pub[inside]
        both = reference_at(spec, np.concatenate([t, pub_in[:, 0]]), st.dt)
        T = t.shape[0]
        ref = type(both)(*(x[:T] for x in both))
        r0_gap = np.hypot(*(pub_in[:, 1:3] - both.r0[T:]).T)
        psi_gap = np.abs(np.remainder(pub_in[:, 3] - both.psi0[T:] + np.pi, 2 * np.pi) - np.pi)
        G0_gap = np.abs(pub_in[:, 5:9] - both.G0[T:].reshape(-1, 4)).max(axis=1) if len(pub_in) else np.zeros(0)
        disagree = (r0_gap > REFERENCE_AGREEMENT) | (psi_gap > REFERENCE_AGREEMENT) | (G0_gap > REFERENCE_AGREEMENT)

        def worst(x: np.ndarray) -> float | None:
            return float(x.max()) if x.size else None

        self.reference_report = {
            "measured_against": "the scenario's reference" + (" and the operators' reshapes (process_run.reshapes)" if events else ""),
            "published_states": int(pub.shape[0]),
            "published_outside_run": int((~inside).sum()),
            "published_disagreeing": int(disagree.sum()),
            "published_max_r0_gap_m": worst(r0_gap),
            "published_max_psi0_gap_rad": worst(psi_gap),
            "published_max_G0_gap": worst(G0_gap),
            "agreement_tolerance": REFERENCE_AGREEMENT,
        }
        return ref

    def _neighbour_counts(self, t: float, r: np.ndarray) -> list[int]:
        """|N̄_k| as the world senses it at ``t`` (switching schedule; range: within r_out), for the record."""
        from swarm.sim.graphs import SwitchingGraphs

        g = self.loaded.setup.graph
        if isinstance(g, SwitchingGraphs):
            _, mask, _ = g.at(float(t), 1)
            return [int(x) for x in mask[0].sum(-1)]
        d = np.sqrt(((r[:, None] - r[None]) ** 2).sum(-1))
        return [int(min(g.m, ((d[k] < g.r_out).sum() - 1)) + bool(g.pinned[k])) for k in range(self.N)]

    def silent_agents(self, now: float | None = None) -> list[tuple[int, float | None]]:
        """The agents whose last Status is older than :data:`STATUS_SILENCE_S` (or that sent none), with
        its age in seconds (None: none). An agent sends one every second (``AgentOptions.status_period_s``)
        from its event loop: a silent agent's loop is stuck (e.g. compiling, swarm.agent.runtime.warm_compiled_tick)
        or its process starved, and its last counters say nothing about the rest of the run."""
        now = self.clock_s() if now is None else now
        out = []
        for k in range(1, self.N + 1):
            at = self.status_at.get(f"agent/{k}")
            if at is None or now - at > STATUS_SILENCE_S:
                out.append((k, None if at is None else now - at))
        return out

    def message_stats(self, wall_s: float, dropped: dict[str, int]) -> dict:
        now = self.clock_s()
        per_agent = {}
        total_rejects: Counter[str] = Counter()
        total_drops: Counter[str] = Counter()  # the network's (codec.NETWORK_DROPS: reordered), not rejects
        for k in range(1, self.N + 1):
            m = self.statuses.get(f"agent/{k}")
            c = dict(m.counters) if m is not None else {}
            rejects, drops = split_status_counters(c)
            total_rejects.update(rejects)
            total_drops.update(drops)
            per_agent[str(k)] = {
                "last_status": m.state if m is not None else None,
                # seconds between its last Status and the end of the run: more than a few, and the counters are stale
                "last_status_age_s": round(now - self.status_at[f"agent/{k}"], 3) if f"agent/{k}" in self.status_at else None,
                "ticks": c.get("ticks"),
                "missed_ticks": c.get("missed_ticks"),
                "holding_ticks": c.get("holding_ticks"),
                "age_at_use_p50_ms": c.get("age_p50_us", 0) / 1000.0,
                "age_at_use_p99_ms": c.get("age_p99_us", 0) / 1000.0,
                "tick_dt_p50_ms": c.get("dt_p50_us", 0) / 1000.0 if "dt_p50_us" in c else None,
                "tick_dt_p99_ms": c.get("dt_p99_us", 0) / 1000.0 if "dt_p99_us" in c else None,
                "tick_late_p99_ms": c.get("late_p99_us", 0) / 1000.0 if "late_p99_us" in c else None,
                "inbox_dropped": c.get("inbox_dropped"),
                "inbox_overflows": c.get("inbox_overflows"),
                "uses": c.get("uses"),
                "uses_older_than_period": c.get("uses_older_than_period"),
                "faded_uses": c.get("faded_uses"),  # [runtime.delay]: uses with a weight below 1 (swarm.agent.delay)
                "too_old": c.get("too_old"),  # uses left out: data older than max_age_s
                "received": c.get("received"),
                "session_reopens": c.get("session_reopens"),  # a multilink session reopened for a lost UDP link (Bus.watch_links)
                "seq_recoveries": c.get("seq_recoveries"),  # streams taken back: a path switch, or a forgery inside the bound
                **({"hop": c["hop"]} if "hop" in c else {}),  # [graph] consensus = "tree": its last hop count (swarm.core.tree)
                "rejects": rejects,
                "network_drops": drops,
                "rates_hz": {kind: self.counts[(kind, k)] / wall_s for kind in ("state", "cmd", "sensing", "pose") if wall_s > 0},
            }
        gateways = {}
        for who, m in sorted(self.statuses.items()):
            if who.startswith("gateway-"):
                gateways[who[len("gateway-"):]] = {"last_status": m.state, "detail": m.detail, **dict(m.counters)}
        shares = {who[len("world-"):]: dict(m.counters) for who, m in sorted(self.statuses.items()) if who.startswith("world-")}
        hosts = {who: dict(m.counters) for who, m in sorted(self.statuses.items()) if who.startswith("host-")}
        for who in ("world", "reference", *(f"gateway-{k}" for k in gateways), *(f"world-{k}" for k in shares)):
            m = self.statuses.get(who)
            if m is not None:
                rejects, drops = split_status_counters(dict(m.counters))
                total_rejects.update(rejects)
                total_drops.update(drops)
        total_msgs = sum(self.counts.values())
        p50 = [a["age_at_use_p50_ms"] for a in per_agent.values()]
        p99 = [a["age_at_use_p99_ms"] for a in per_agent.values()]
        return {
            "per_agent": per_agent,
            "total": {
                "recorded_messages": total_msgs,
                "recorded_rate_hz": total_msgs / wall_s if wall_s > 0 else None,
                "rejects": dict(total_rejects),
                "network_drops": dict(total_drops),
                "recorder_rejects": self.validator.counter.rejects(),
                "recorder_network_drops": self.validator.counter.drops(),
                "recorder_dropped": dropped,
                "agent_inbox_dropped": sum(int(a["inbox_dropped"] or 0) for a in per_agent.values()),
                "missed_ticks": sum(int(a["missed_ticks"] or 0) for a in per_agent.values()),
                "session_reopens": sum(int(a["session_reopens"] or 0) for a in per_agent.values()),
                "seq_recoveries": sum(int(a["seq_recoveries"] or 0) for a in per_agent.values()),
                "uses_older_than_period_fraction": _fraction(sum(int(a["uses_older_than_period"] or 0) for a in per_agent.values()),
                                                             sum(int(a["uses"] or 0) for a in per_agent.values())),
                "age_at_use_p50_ms_median_over_agents": float(np.median(p50)) if p50 else None,
                "age_at_use_p99_ms_max_over_agents": max(p99) if p99 else None,
            },
            "world": dict(self.statuses["world"].counters) if "world" in self.statuses else None,
            "reference": ({k: v for k, v in self.statuses["reference"].counters.items() if not k.startswith("reshape_")}
                          if "reference" in self.statuses else None),  # its reshape acknowledgements: process_run.reshapes
            **({"gateways": gateways} if gateways else {}),
            **({"world_shares": shares} if shares else {}),  # --world-shares: each vehicle's share (swarm.proc.share)
            **({"hosts": hosts} if hosts else {}),  # --hosts: each `swarm agents` host's own Status counters (AgentHost.status)
        }


def write_recorded_run(out: Path, loaded: Loaded, rec: Recorder, clock: str, interrupted: bool, wall: float, extra: dict,
                       overrides: list[str], *, epoch: float, source: str) -> dict:
    """The run directory of a recorded process run (``swarm run``, ``swarm sitl up``): the record
    analysed as ``swarm sim``'s, ``extra`` added to summary.json, run.mcap on the swarm's epoch. A
    record that cannot be analysed still leaves summary.json, with ``failure`` saying why."""
    try:
        record = rec.record()
        setup = loaded.setup
        if clock == "realtime" or interrupted:
            import dataclasses

            setup = dataclasses.replace(setup, duration=float(record.t[-1]))
        result = analyse(loaded.scenario, setup, loaded.bounds, record, [loaded.seed], wall)
        if "process_run" in extra:
            extra["process_run"]["reference"] = rec.reference_report
            extra["process_run"]["sim_seconds_per_wall_second"] = float(record.t[-1]) / wall if wall > 0 else None
        return write_run_dir(out, result, loaded.text, overrides, extra=extra,
                             mcap=True, epoch_ns=round(epoch * 1e9), source=source)  # run.mcap on the swarm's epoch
    except Exception as exc:  # a failed run still leaves what it has: the config, the counters and why
        return write_failure(out, loaded, exc, extra)


def write_failure(out: Path, loaded: Loaded, exc: Exception, extra: dict) -> dict:
    """summary.json of a run whose record could not be analysed: ``failure`` says why (docs/results.md)."""
    import traceback

    (out / "logs").mkdir(parents=True, exist_ok=True)
    (out / "logs" / "launcher-error.log").write_text("".join(traceback.format_exception(exc)))
    (out / "config.toml").write_text(loaded.text)
    reason = f"{type(exc).__name__}: {exc}" if not isinstance(exc, SwarmError) else str(exc)
    summary = {
        "scenario": loaded.scenario.scenario,
        "title": loaded.scenario.title,
        "mode": loaded.scenario.mode,
        "seed": loaded.seed,
        "failure": "; ".join(x for x in (extra.get("failure"), f"no result: {reason}") if x),
        "diverged": None,
        "settle_time_0p5_s": None,
        "settle_time_0p1_s": None,
        "final_error_m": None,
        "bounds_respected": None,
        **{k: v for k, v in extra.items() if k != "failure"},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str, allow_nan=False))
    return summary


class BackgroundRecorder:
    """A :class:`Recorder` on a thread of its own (its own event loop and Zenoh client session), for a
    launcher that is not asyncio (``swarm sitl up``). :meth:`start` subscribes and returns once it
    listens; :meth:`stop` drains what arrived and returns the recorder."""

    def __init__(self, loaded: Loaded, keys: SwarmKeys, zconf, *, pose_grid_s: float | None = None) -> None:
        import threading

        self.recorder = Recorder(loaded, keys, "realtime", pose_grid_s=pose_grid_s)
        self._zconf = zconf
        self._ready = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name="recorder", daemon=True)
        self.error: BaseException | None = None
        self.dropped: dict[str, int] = {}
        self.view = None  # a swarm.record.live.LiveView (set by the launcher once the epoch is known): fed on every drain

    def start(self, timeout_s: float = 15.0) -> None:
        self._thread.start()
        if not self._ready.wait(timeout_s) or self.error is not None:
            raise SwarmError(f"the recorder did not start: {self.error or 'timed out'}")

    def stop(self, timeout_s: float = 15.0) -> Recorder:
        self._stop.set()
        self._thread.join(timeout_s)
        return self.recorder

    def _main(self) -> None:
        try:
            asyncio.run(self._run())
        except BaseException as exc:  # reported by start() / the caller
            self.error = exc
            self._ready.set()

    async def _run(self) -> None:
        rec = self.recorder
        with Bus(self._zconf) as bus:
            rec.subscribe(bus)
            self._ready.set()
            while not self._stop.is_set():
                rec.drain()
                if self.view is not None:
                    self.view.update(rec)
                await asyncio.sleep(WATCH_PERIOD_S)
            await asyncio.sleep(WATCH_PERIOD_S)  # the last statuses in flight
            rec.drain()
            if self.view is not None:
                self.view.update(rec)
            self.dropped = {s.key_expr: s.dropped for s in bus._subscriptions if s.dropped}


def _fraction(part: int, whole: int) -> float | None:
    return part / whole if whole else None


class Launcher:
    def __init__(self, loaded: Loaded, config_path: str, overrides: list[str], out: Path, *, clock: str, duration: float | None,
                 console=None, rate_hz: float = 20.0, deadline_s: float = 2.0, hosts: int = 0,
                 tick_phases: str = "spread", predict: bool = True, live: str | None = None, keys_dir: str | None = None,
                 zenoh_config: str | None = None, netns: bool = False, lead_s: float = 0.0, world_shares: bool = False,
                 host_link: bool = True, hosted: list[tuple[int, int]] | None = None) -> None:
        self.loaded = loaded
        self.config_path = str(Path(config_path).resolve())
        self.overrides = overrides
        self.out = out
        self.clock = clock
        self.duration = duration
        self.console = console  # a rich Console for the progress bar (None: no progress shown)
        self.rate_hz = rate_hz
        self.deadline_s = deadline_s
        self.hosts = hosts  # 0: one process per agent; K > 0: the agents spread over K `swarm agents` hosts
        # False (--no-host-link): the world is not told the partition, so every host answers per agent on
        # agent/<k>/cmd to the Sensing on agent/<k>/sensing (a world started by hand: the hosts' fallback)
        self.host_link = host_link
        # hosted (--hosted LO-HI,...): these ranges a `swarm agents` host each, every other agent a process of its own
        self.hosted: list[tuple[int, int]] | None = None
        if hosted is not None:
            if hosts > 0:
                raise ConfigError("give --hosts K (K equal ranges) or --hosted LO-HI,... (these ranges), not both", "--hosted")
            from swarm.proc.world import check_hosted

            self.hosted = check_hosted(hosted, loaded.setup.d_star.shape[0])
            if not self.hosted:
                raise ConfigError("--hosted names no host range", "--hosted")
            self.hosts = len(self.hosted)
        if not host_link and self.hosts <= 0:
            raise ConfigError("--no-host-link leaves the world without the hosts' partition: it needs --hosts K or --hosted",
                              "--no-host-link")
        self.tick_phases = tick_phases
        self.predict = predict  # False: agents run with --no-predict
        self.live = live  # "[HOST:]PORT": serve the live view (swarm.record.live) there; None: no live view
        self.view = None
        self.keys_dir = keys_dir  # --keys: security on with this key directory (docs/security.md)
        self.zenoh_config = zenoh_config  # --zenoh-config of the router (the children get none)
        self.security_dir: str | None = None  # the key directory in use once run() secured the swarm
        self.name = swarm_name(loaded.scenario)
        self.keys = SwarmKeys(self.name)
        self.children: dict[str, subprocess.Popen] = {}
        self.life = Lifecycle()
        self.epoch = time.time() + lead_s  # --lead: t = 0 (the vehicles' start) that far ahead, e.g. for partitions on t
        self.netns = netns  # --netns: each agent (or host) process in a network namespace of its own (docs/network.md)
        self.net = None  # the swarm.net.netns.Netns of the run while it runs
        self.bind_host = "127.0.0.1"  # where the router and the fault links listen (the hub's bridge address with --netns)
        self.failure: str | None = None  # why the run could not go on (a child it cannot do without exited)
        self.world_shares = world_shares  # the world as one share per vehicle beside its agent (swarm.proc.share)
        if world_shares:
            if clock != "realtime":
                raise ConfigError("world shares run in real time only (lockstep needs one world)", "--world-shares")
            if self.hosts > 0:
                raise ConfigError("world shares go beside one process per agent, not with --hosts", "--world-shares")
            from swarm.security.settings import parse_security

            if keys_dir is not None or parse_security(loaded.scenario.runtime).enabled:
                raise ConfigError("world shares are not secured yet (a share would need its own certificate and rules: "
                                  "docs/network.md, 'Not done yet')", "--world-shares")
        self.events: list[str] = []
        self.faults = faults_from_runtime(loaded.scenario.runtime)  # [runtime.faults]: children reach the router through it
        from swarm.agent.delay import delay_settings

        delay_settings(loaded.scenario.runtime)  # [runtime.delay]: a bad value refused here, naming it, not in every agent
        self.fault_links = None
        if self.faults is not None:
            from swarm.net.launch import check_links

            check_links(self.faults, self._child_names())

    def _spawn(self, what: str, extra: list[str], endpoint: str) -> None:
        beside = f"agent{what.removeprefix('world-')}" if what.startswith("world-") else what  # a share: its agent's host
        if self.fault_links is not None:
            endpoint = self.fault_links.endpoint(beside, endpoint)  # a share shares its rover's link
        cmd = [sys.executable, "-m", "swarm", *extra, "--config", self.config_path, "--router", endpoint,
               "--seed", str(self.loaded.seed), "--clock", self.clock, "--epoch", repr(self.epoch), "--name", self.name,
               "--parent-pid", str(os.getpid())]
        if self.security_dir is not None:
            cmd += ["--keys", self.security_dir]
        if self.duration is not None:
            cmd += ["--duration", repr(self.duration)]
        for item in self.overrides:
            cmd += ["--set", item]
        if self.net is not None and beside.startswith(("agent", "host")):  # its own "computer" (world, reference: the hub)
            import shutil

            i = self._child_names()[2:].index(beside)  # the hosts first, then the agents of no host (--hosted)
            cmd = [shutil.which("ip") or "/usr/sbin/ip", "netns", "exec", self.net.hosts[i].ns, *cmd]
        log = open(self.out / "logs" / f"{what}.log", "wb")  # noqa: SIM115 - owned by the child
        self.children[what] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                               preexec_fn=die_with_parent)
        log.close()

    async def _stop_children(self) -> dict[str, int | None]:
        for p in self.children.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        while any(p.poll() is None for p in self.children.values()) and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        for p in self.children.values():
            if p.poll() is None:
                p.kill()
        for p in self.children.values():
            p.wait()
        return {name: p.returncode for name, p in self.children.items()}

    async def run(self) -> dict:
        if not self.netns:
            return await self._run()
        from swarm.net.netns import Netns, NetnsError, unavailable

        reason = unavailable()
        if reason is not None:
            raise ConfigError(f"--netns: {reason}", "--netns")
        with Netns(len(self._child_names()) - 2) as net:
            # this process becomes the base station: the router, recorder, world, reference and fault proxy
            # live in the hub namespace; each agent process in a host namespace (_spawn)
            try:
                net.enter(net.hub)
            except NetnsError as exc:
                raise ConfigError(f"--netns: {exc}", "--netns") from exc
            self.net, self.bind_host = net, net.hub.address
            try:
                return await self._run()
            finally:
                self.net = None

    async def _run(self) -> dict:
        self.life.install()
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "logs").mkdir(exist_ok=True)
        port = free_port()
        N = self.loaded.setup.d_star.shape[0]
        from swarm.agent.runtime import pick_engine, warm_compiled_tick

        if pick_engine(self.loaded.setup.params, "auto") == "compiled":
            # the agents then load it from the cache (a lockstep host also the call over its agents)
            warm_compiled_tick(self.loaded.setup.params, self.loaded.setup.dt, batch=self.clock == "lockstep" and bool(self.host_ranges(N)))
        udp_port = (free_ports(1, self.bind_host, protocol="udp")[0]
                    if self.faults is not None and self.faults.transport in ("udp", "tcp+udp") else None)
        router_conf, endpoint = self._router_config(port, N, udp_port)
        with Bus(router_conf) as bus, contextlib.ExitStack() as stack:  # callbacks on own threads
            (self.out / "router.txt").write_text(endpoint + "\n")
            (self.out / "swarm_name.txt").write_text(self.name + "\n")
            rec = Recorder(self.loaded, self.keys, self.clock, self.epoch)
            rec.subscribe(bus)
            if self.live is not None:
                from swarm.record.live import LiveView, parse_live

                self.view = stack.enter_context(contextlib.closing(LiveView(self.loaded, self.clock, self.epoch, *parse_live(self.live))))
                (self.out / "live.txt").write_text(self.view.url + "\n")
            if self.faults is not None:
                await self._start_faults(port, udp_port)
            world = ["world", "--deadline", str(self.deadline_s), "--rate-hz", str(self.rate_hz)]
            if self.hosts > 0 and self.host_link:  # the partition: each host's agents get one SensingBatch a step, answer with one CommandBatch
                world += ["--hosted", ",".join(f"{lo}-{hi}" for lo, hi in self.host_ranges(N))]
            if self.world_shares:  # one share per vehicle, beside its agent: its namespace, its link
                rec.world_names = {f"world-{k}" for k in range(1, N + 1)}
                for k in range(1, N + 1):
                    self._spawn(f"world-{k}", [*world, "--share", str(k)], endpoint)
            else:
                self._spawn("world", world, endpoint)
            self._spawn("reference", ["reference"], endpoint)
            no_predict = [] if self.predict else ["--no-predict"]
            for h, (lo, hi) in enumerate(self.host_ranges(N)):
                self._spawn(f"host{h}", ["agents", "--ids", f"{lo}-{hi}", "--rate-hz", str(self.rate_hz),
                                         "--deadline", str(self.deadline_s), *no_predict], endpoint)
            for k in self.single_agents(N):
                self._spawn(f"agent{k}", ["agent", "--id", str(k), "--rate-hz", str(self.rate_hz), "--deadline", str(self.deadline_s),
                                          "--tick-phases", self.tick_phases, *no_predict], endpoint)
            tmp = self.out / "pids.json.tmp"  # replaced whole: a reader never sees it half written
            tmp.write_text(json.dumps({"launcher": os.getpid(), **{n: p.pid for n, p in self.children.items()}}, indent=2))
            tmp.replace(self.out / "pids.json")
            freeze_heap()  # the recorder's loop is not paused by collections walking the whole heap
            t_start = time.perf_counter()
            interrupted = await self._watch(rec)
            wall = time.perf_counter() - t_start
            if not interrupted:
                await asyncio.sleep(0.3)  # a grace period for the last statuses in flight before the children stop
            codes = await self._stop_children()
            faults = self.fault_links.stop() if self.fault_links is not None else None
            t_wait = time.monotonic() + 1.0
            while time.monotonic() < t_wait and not all(
                getattr(rec.statuses.get(f"agent/{k}"), "state", "") == "stopped" for k in range(1, N + 1)
            ):
                rec.changed.clear()
                try:
                    await asyncio.wait_for(rec.changed.wait(), max(0.0, t_wait - time.monotonic()))
                except TimeoutError:
                    break
            rec.drain()
            if self.view is not None:
                self.view.update(rec)
            dropped = {s.key_expr: s.dropped for s in bus._subscriptions if s.dropped}
        world_status = rec.statuses.get("world")
        events = [e for e in (world_status.detail.split("; ") if world_status is not None and world_status.detail else []) if e]
        events += self.events
        silent = rec.silent_agents()
        if silent:  # said, not hidden behind its last counters (the 18 Dec 40-agent start-up that never ticked)
            events.append(f"{len(silent)} of {rec.N} agents sent no Status in the last {STATUS_SILENCE_S:g} s of the run: "
                          + ", ".join(f"{k} ({'none at all' if age is None else f'last {age:.0f} s before the end'})"
                                      for k, age in silent[:12]) + (" ..." if len(silent) > 12 else "")
                          + "; their counters are from before they went silent")
        reshapes = [entry for _, entry in rec.operator_reshapes()]
        extra = {
            "failure": self.failure,
            "process_run": {
                "clock": self.clock,
                "router": endpoint,
                "interrupted": interrupted,
                "wall_time_s": wall,
                "sim_seconds_per_wall_second": None,
                "events": events,
                "liveliness": rec.alive_events,
                "exit_codes": codes,
                "security": self._security_summary(),
                # --netns: where each process ran (world, reference, router, recorder and fault proxy: the hub)
                "netns": None if self.net is None else {
                    "hub": self.net.hub.address,
                    "hosts": {n: h.address for n, h in zip(self._child_names()[2:], self.net.hosts, strict=True)},
                    **({"world_shares": {f"world-{k}": h.address for k, h in enumerate(self.net.hosts, 1)}} if self.world_shares else {})},
                # every reshape the recorder saw and applied to what it measures against, with its issuer: the
                # operator of its key (with security on, only that operator's certificate may put there)
                "reshapes": reshapes,
            },
            "messages": rec.message_stats(wall, dropped),
        }
        if faults is not None:
            extra["faults"] = faults
        return write_recorded_run(self.out, self.loaded, rec, self.clock, interrupted, wall, extra, self.overrides,
                                  epoch=self.epoch, source="run")

    def _child_names(self) -> list[str]:
        N = self.loaded.setup.d_star.shape[0]
        return ["world", "reference", *(f"host{h}" for h in range(len(self.host_ranges(N)))),
                *(f"agent{k}" for k in self.single_agents(N))]

    async def _start_faults(self, port: int, udp_port: int | None) -> None:
        """One fault proxy link per child (two with ``tcp+udp``; docs/network.md); children are then spawned
        at their link's port."""
        from swarm.net.launch import FaultLinks

        names = self._child_names()
        transport = self.faults.transport
        links = FaultLinks(self.faults, names, udp_port if transport == "udp" else port, self.loaded.seed, self.epoch, self.out,
                           free_ports(len(names), self.bind_host, protocol="udp" if transport == "udp" else "tcp"), host=self.bind_host,
                           udp_router_port=udp_port, udp_ports=free_ports(len(names), self.bind_host, protocol="udp")
                           if transport == "tcp+udp" else ())
        await links.start()
        self.fault_links = links

    def host_ranges(self, N: int) -> list[tuple[int, int]]:
        """The (lo, hi) agent ids of each ``swarm agents`` host: ``--hosted``'s, or ``--hosts K``'s K equal
        ranges (none: one process per agent)."""
        if self.hosted is not None:
            return list(self.hosted)
        K = min(self.hosts, N)
        return [(h * N // K + 1, (h + 1) * N // K) for h in range(K)] if self.hosts > 0 else []

    def single_agents(self, N: int) -> list[int]:
        """The agents of no host, one ``swarm agent`` process each (all N without hosts; none with ``--hosts K``)."""
        covered = {k for lo, hi in self.host_ranges(N) for k in range(lo, hi + 1)}
        return [k for k in range(1, N + 1) if k not in covered]

    def _router_config(self, port: int, N: int, udp_port: int | None = None):
        """The router's config and endpoint; with security on ([runtime.security] or --keys), the
        key directory first: the given one (certificates still missing are issued where its CA key
        is), or a fresh CA and every certificate of the run in ``<run dir>/keys``."""
        from swarm.proc.sessions import router_session_config
        from swarm.security.acl import swarm_identities
        from swarm.security.keys import KeyDir
        from swarm.security.settings import parse_security, run_keys

        scenario_dir = Path(self.config_path).parent
        table = parse_security(self.loaded.scenario.runtime, scenario_dir)
        if table.enabled or self.keys_dir is not None:
            if self.faults is not None:
                raise ConfigError("[runtime.faults] and security together are not supported: the fault links are plain "
                                  "tcp/udp proxies", "$.runtime.security")
            path = self.keys_dir if self.keys_dir is not None else table.keys
            hosts = self.host_ranges(N)
            if path is None:
                kd = run_keys(self.out / "keys", self.name, N, hosts=hosts)
            else:
                kd = KeyDir(path)
                kd.ensure(swarm_identities(self.name, N, hosts=hosts, operators=["cli"]))
            self.security_dir = str(kd.path.resolve())
        return router_session_config(self.name, port, runtime=self.loaded.scenario.runtime, scenario_dir=scenario_dir,
                                     zenoh_config=self.zenoh_config, keys=self.security_dir, udp_port=udp_port, host=self.bind_host)

    def _security_summary(self) -> dict:
        if self.security_dir is None:
            return {"tls": False}
        from swarm.security.keys import KeyDir

        return {"tls": True, "mutual": True, "access_control": True, "keys": self.security_dir,
                "members": sorted(i.common_name for i in KeyDir(self.security_dir).active())}

    async def _watch(self, rec: Recorder) -> bool:
        """Until the world reports done (False) or we are stopped / the world died (True)."""
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        total = self.loaded.setup.duration
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[t]:>7.1f} s"),
                      TimeElapsedColumn(), transient=True, disable=self.console is None, console=self.console) as bar:
            task = bar.add_task(f"{self.loaded.scenario.scenario} ({self.clock}) × {rec.N} agents", total=total, t=0.0)
            while not self.life.stop.is_set() and not rec.world_done.is_set():
                rec.drain()
                if self.view is not None:
                    self.view.update(rec)
                for what in (*sorted(rec.world_names), "reference"):  # the run cannot go on without any of them
                    code = self.children[what].poll()
                    if code is not None:
                        self.failure = f"the {what} process exited with code {code} at t = {rec.world_t:.1f} s (logs/{what}.log)"
                        self.events.append(self.failure)
                        return True
                t = rec.world_step * self.loaded.setup.dt if self.clock == "lockstep" else rec.world_t
                bar.update(task, completed=min(t, total), t=t)
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(rec.world_done.wait(), WATCH_PERIOD_S)
        return self.life.stop.is_set()
