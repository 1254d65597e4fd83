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
``process_run`` (clock, wall time, events such as lost or rejoined agents, exit codes).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from operator import itemgetter
from pathlib import Path

import numpy as np

from swarm.errors import MessageError, SwarmError
from swarm.net.faults import faults_from_runtime
from swarm.net.launch import free_ports
from swarm.proc.common import Lifecycle, Loaded, die_with_parent, freeze_heap, swarm_name
from swarm.run import analyse, write_run_dir
from swarm.sim.simulator import SimRecord
from swarm.transport.codec import Validator
from swarm.transport.keys import Kind, SwarmKeys
from swarm.transport.session import Bus, Subscription, router_config, tcp_endpoint

WATCH_PERIOD_S = 0.1
"""The launcher's watch loop: progress, the world's liveness, and the recorder's drain."""

STOP_GRACE_S = 5.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Recorder:
    """Everything a run directory needs, gathered from the bus (on the launcher's event loop)."""

    def __init__(self, loaded: Loaded, keys: SwarmKeys, clock: str) -> None:
        self.loaded = loaded
        self.N = loaded.setup.d_star.shape[0]
        self.keys = keys
        self.clock = clock
        self.validator = Validator(keys)
        self.poses: dict[int, dict[int, tuple]] = defaultdict(dict)  # step (or pose seq) → k → (t, x, y, psi, v, om)
        self.cmds: dict[int, dict[int, tuple]] = defaultdict(dict)  # step → k → (v, om, holding)
        self.cmd_latest: dict[int, tuple] = {}
        self.states: dict[int, dict[int, tuple]] = defaultdict(dict)  # step → k → (theta_hat, w)
        self.state_latest: dict[int, tuple] = {}
        self.nn: dict[int, dict[int, int]] = defaultdict(dict)
        self.nn_latest: dict[int, int] = {}
        self.complete: list[int] = []  # pose rounds (step or seq) in the order they became complete (the live view's feed)
        self.refs: dict[int, tuple] = {}
        self.ref_list: list[tuple] = []
        self.statuses: dict[str, object] = {}
        self.counts: Counter[tuple[str, int]] = Counter()
        self.v_ext = np.zeros((self.N, 2))
        self.om_ext = np.zeros((self.N, 2))
        self.alive_events: list[str] = []
        self.world_step = 0
        self.world_t = 0.0
        self.world_done = asyncio.Event()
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
                self.cmds[idx] = dict(self.cmd_latest)
        if m.step >= 0:
            self.world_step = max(self.world_step, m.step)
        self.world_t = max(self.world_t, m.t_s)

    def _last_step(self) -> int:
        return round(self.loaded.setup.duration / self.loaded.setup.dt)

    def on_cmd(self, key: str, payload: bytes) -> None:
        got = self._ok(key, payload)
        if got is None:
            return
        m = got[1]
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
        if m.step >= 0:
            if m.step % self.record_every == 0 or m.step == self._last_step():
                self.refs[m.step] = entry
        else:
            self.ref_list.append(entry)

    def on_status(self, key: str, payload: bytes) -> None:
        got = self._ok(key, payload)
        if got is None:
            return
        parsed, m = got
        self.statuses[m.who] = m
        if parsed.kind is Kind.PROC_STATUS and m.who == "world" and m.state == "done":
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
                   (k.reference_state(), self.on_reference)]
        if self.loaded.scenario.mode == "rotating":  # θ̂, w are recorded for rotating runs only
            streams.append((k.all_of_kind(Kind.STATE), self.on_state))
        for key_expr, handler in streams:
            def later(key: str, payload: bytes, arrived_s: float, handler=handler) -> None:
                self._pending.append((arrived_s, handler, key, payload))

            self.drained.append(bus.subscribe(key_expr, later, capacity=100000, wake=False))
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
        if not self.refs and not self.ref_list:
            raise SwarmError("the run recorded no reference state (did the reference process start?)")
        if self.clock == "lockstep":
            ref = np.array([self.refs.get(i, self.refs[max(j for j in self.refs if j <= i)]) for i in idxs])
        else:
            rl = np.array(sorted(self.ref_list))
            ref = np.stack([np.interp(t, rl[:, 0], rl[:, c]) for c in range(rl.shape[1])], -1)
        r0 = ref[:, 1:3]
        psi0 = ref[:, 3]
        psi_c = np.unwrap(ref[:, 4]) if self.loaded.scenario.reference.orientation != "natural" else psi0
        G0 = ref[:, 5:9].reshape(T, 2, 2)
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

    def _neighbour_counts(self, t: float, r: np.ndarray) -> list[int]:
        """|N̄_k| as the world senses it at ``t`` (switching schedule; range: within r_out), for the record."""
        from swarm.sim.graphs import SwitchingGraphs

        g = self.loaded.setup.graph
        if isinstance(g, SwitchingGraphs):
            _, mask, _ = g.at(float(t), 1)
            return [int(x) for x in mask[0].sum(-1)]
        d = np.sqrt(((r[:, None] - r[None]) ** 2).sum(-1))
        return [int(min(g.m, ((d[k] < g.r_out).sum() - 1)) + bool(g.pinned[k])) for k in range(self.N)]

    def message_stats(self, wall_s: float, dropped: dict[str, int]) -> dict:
        per_agent = {}
        total_rejects: Counter[str] = Counter()
        for k in range(1, self.N + 1):
            m = self.statuses.get(f"agent/{k}")
            c = dict(m.counters) if m is not None else {}
            rejects = {key[len("reject_"):]: n for key, n in c.items() if key.startswith("reject_")}
            total_rejects.update(rejects)
            per_agent[str(k)] = {
                "last_status": m.state if m is not None else None,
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
                "received": c.get("received"),
                "rejects": rejects,
                "rates_hz": {kind: self.counts[(kind, k)] / wall_s for kind in ("state", "cmd", "sensing", "pose") if wall_s > 0},
            }
        for who in ("world", "reference"):
            m = self.statuses.get(who)
            if m is not None:
                total_rejects.update({key[len("reject_"):]: n for key, n in m.counters.items() if key.startswith("reject_")})
        total_msgs = sum(self.counts.values())
        p50 = [a["age_at_use_p50_ms"] for a in per_agent.values()]
        p99 = [a["age_at_use_p99_ms"] for a in per_agent.values()]
        return {
            "per_agent": per_agent,
            "total": {
                "recorded_messages": total_msgs,
                "recorded_rate_hz": total_msgs / wall_s if wall_s > 0 else None,
                "rejects": dict(total_rejects),
                "recorder_rejects": dict(self.validator.counter),
                "recorder_dropped": dropped,
                "agent_inbox_dropped": sum(int(a["inbox_dropped"] or 0) for a in per_agent.values()),
                "missed_ticks": sum(int(a["missed_ticks"] or 0) for a in per_agent.values()),
                "uses_older_than_period_fraction": _fraction(sum(int(a["uses_older_than_period"] or 0) for a in per_agent.values()),
                                                             sum(int(a["uses"] or 0) for a in per_agent.values())),
                "age_at_use_p50_ms_median_over_agents": float(np.median(p50)) if p50 else None,
                "age_at_use_p99_ms_max_over_agents": max(p99) if p99 else None,
            },
            "world": dict(self.statuses["world"].counters) if "world" in self.statuses else None,
            "reference": dict(self.statuses["reference"].counters) if "reference" in self.statuses else None,
        }


def _fraction(part: int, whole: int) -> float | None:
    return part / whole if whole else None


class Launcher:
    def __init__(self, loaded: Loaded, config_path: str, overrides: list[str], out: Path, *, clock: str, duration: float | None,
                 console=None, rate_hz: float = 20.0, deadline_s: float = 2.0, hosts: int = 0,
                 tick_phases: str = "spread", predict: bool = True, live: str | None = None) -> None:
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
        self.tick_phases = tick_phases
        self.predict = predict  # False: agents run with --no-predict
        self.live = live  # "[HOST:]PORT": serve the live view (swarm.record.live) there; None: no live view
        self.view = None
        self.name = swarm_name(loaded.scenario)
        self.keys = SwarmKeys(self.name)
        self.children: dict[str, subprocess.Popen] = {}
        self.life = Lifecycle()
        self.epoch = time.time()
        self.failure: str | None = None  # why the run could not go on (a child it cannot do without exited)
        self.events: list[str] = []
        self.faults = faults_from_runtime(loaded.scenario.runtime)  # [runtime.faults]: children reach the router through it
        self.fault_links = None
        if self.faults is not None:
            from swarm.net.launch import check_links

            check_links(self.faults, self._child_names())

    def _spawn(self, what: str, extra: list[str], endpoint: str) -> None:
        if self.fault_links is not None:
            endpoint = self.fault_links.endpoint(what, endpoint)
        cmd = [sys.executable, "-m", "swarm", *extra, "--config", self.config_path, "--router", endpoint,
               "--seed", str(self.loaded.seed), "--clock", self.clock, "--epoch", repr(self.epoch), "--name", self.name,
               "--parent-pid", str(os.getpid())]
        if self.duration is not None:
            cmd += ["--duration", repr(self.duration)]
        for item in self.overrides:
            cmd += ["--set", item]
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
        self.life.install()
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "logs").mkdir(exist_ok=True)
        port = free_port()
        endpoint = tcp_endpoint("127.0.0.1", port)
        N = self.loaded.setup.d_star.shape[0]
        from swarm.agent.runtime import pick_engine, warm_compiled_tick

        if pick_engine(self.loaded.setup.params, "auto") == "compiled":
            warm_compiled_tick(self.loaded.setup.params, self.loaded.setup.dt)  # the agents then load it from the cache
        udp_port = free_ports(1, protocol="udp")[0] if self.faults is not None and self.faults.transport == "udp" else None
        with Bus(router_config(port, udp_port=udp_port)) as bus, contextlib.ExitStack() as stack:  # callbacks on own threads
            (self.out / "router.txt").write_text(endpoint + "\n")
            (self.out / "swarm_name.txt").write_text(self.name + "\n")
            rec = Recorder(self.loaded, self.keys, self.clock)
            rec.subscribe(bus)
            if self.live is not None:
                from swarm.record.live import LiveView, parse_live

                self.view = stack.enter_context(contextlib.closing(LiveView(self.loaded, self.clock, self.epoch, *parse_live(self.live))))
                (self.out / "live.txt").write_text(self.view.url + "\n")
            if self.faults is not None:
                await self._start_faults(port if udp_port is None else udp_port)
            self._spawn("world", ["world", "--deadline", str(self.deadline_s), "--rate-hz", str(self.rate_hz)], endpoint)
            self._spawn("reference", ["reference"], endpoint)
            no_predict = [] if self.predict else ["--no-predict"]
            if self.hosts > 0:
                K = min(self.hosts, N)
                for h in range(K):
                    lo, hi = h * N // K + 1, (h + 1) * N // K
                    self._spawn(f"host{h}", ["agents", "--ids", f"{lo}-{hi}", "--rate-hz", str(self.rate_hz),
                                             "--deadline", str(self.deadline_s), *no_predict], endpoint)
            else:
                for k in range(1, N + 1):
                    self._spawn(f"agent{k}", ["agent", "--id", str(k), "--rate-hz", str(self.rate_hz), "--deadline", str(self.deadline_s),
                                              "--tick-phases", self.tick_phases, *no_predict], endpoint)
            (self.out / "pids.json").write_text(json.dumps({"launcher": os.getpid(), **{n: p.pid for n, p in self.children.items()}}, indent=2))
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
            },
            "messages": rec.message_stats(wall, dropped),
        }
        if faults is not None:
            extra["faults"] = faults
        try:
            record = rec.record()
            setup = self.loaded.setup
            if self.clock == "realtime" or interrupted:
                import dataclasses

                setup = dataclasses.replace(setup, duration=float(record.t[-1]))
            result = analyse(self.loaded.scenario, setup, self.loaded.bounds, record, [self.loaded.seed], wall)
            extra["process_run"]["sim_seconds_per_wall_second"] = float(record.t[-1]) / wall if wall > 0 else None  # type: ignore[index]
            return write_run_dir(self.out, result, self.loaded.text, self.overrides, extra=extra,
                                 mcap=True, epoch_ns=round(self.epoch * 1e9), source="run")  # run.mcap on the swarm's epoch
        except Exception as exc:  # a failed run still leaves what it has: the config, the counters and why
            return self._write_failure(exc, extra)

    def _write_failure(self, exc: Exception, extra: dict) -> dict:
        """summary.json of a run whose record could not be analysed: ``failure`` says why (docs/results.md)."""
        import traceback

        (self.out / "logs" / "launcher-error.log").write_text("".join(traceback.format_exception(exc)))
        (self.out / "config.toml").write_text(self.loaded.text)
        reason = f"{type(exc).__name__}: {exc}" if not isinstance(exc, SwarmError) else str(exc)
        summary = {
            "scenario": self.loaded.scenario.scenario,
            "title": self.loaded.scenario.title,
            "mode": self.loaded.scenario.mode,
            "seed": self.loaded.seed,
            "failure": "; ".join(x for x in (self.failure, f"no result: {reason}") if x),
            "diverged": None,
            "settle_time_0p5_s": None,
            "settle_time_0p1_s": None,
            "final_error_m": None,
            "bounds_respected": None,
            **{k: v for k, v in extra.items() if k != "failure"},
        }
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2, default=str, allow_nan=False))
        return summary

    def _child_names(self) -> list[str]:
        N = self.loaded.setup.d_star.shape[0]
        agents = [f"host{h}" for h in range(min(self.hosts, N))] if self.hosts > 0 else [f"agent{k}" for k in range(1, N + 1)]
        return ["world", "reference", *agents]

    async def _start_faults(self, router_port: int) -> None:
        """One fault proxy link per child (docs/network.md); children are then spawned at their link's port."""
        from swarm.net.launch import FaultLinks

        names = self._child_names()
        links = FaultLinks(self.faults, names, router_port, self.loaded.seed, self.epoch, self.out,
                           free_ports(len(names), protocol=self.faults.transport))
        await links.start()
        self.fault_links = links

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
                for what in ("world", "reference"):  # the run cannot go on without either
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
