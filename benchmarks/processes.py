"""Benchmarks of the process swarm (docs/performance.md, "Process swarm").

    .venv/bin/python benchmarks/processes.py [--quick] [--n 5,10,20,40] [--seconds 20] [--only swarm,bare,host,cells,lockstep]

Writes ``benchmarks/results_processes.json``. Parts (run one after another, never two at once):

- ``swarm``: ``swarm run <synthetic config> --clock realtime`` (router + world + reference + N
  ``swarm agent`` processes) for each N. Synthetic config: N agents on a circle (4 m apart),
  tracking a reference at 0.3 m/s, range graph r_in 12.8 m / r_out 14.8 m, ≤ 6 neighbours each.
  After every agent ticks, a warm-up, then a window of ``--seconds``: per agent process CPU from
  /proc/<pid>/stat, tick CPU (``tick_cpu_us``, thread time inside ``tick()``), missed ticks and
  p99 age of the neighbour data at use (Status counters, ``age_p99_recent_us``: last 1000 uses;
  counted from publication, the agents share the run's epoch), the main thread's and Zenoh's
  threads' CPU apart (/proc/<pid>/task), and the CPU of draining the inputs (``inputs_cpu_us``).
- ``bare``: the same topology with no control: N processes publishing an AgentState (same size,
  msgspec msgpack) and a Command at 20 Hz, each subscribed, like a real-time range-graph agent, to
  ``agent/<j>/state`` of every agent within its subscribe range at the start (13.8 m, r_in plus half
  the hysteresis band: ``swarm.agent.runtime.SUBSCRIBE_MARGIN``) and to its sensing, pulled from
  Zenoh ring channels at each 20 Hz tick as the agent does (``STATE_RING``), decoding everything,
  each ticking at the wall-clock phase the agent
  would (``swarm.agent.phases``: spread ticks deliver one sample per wake-up, which costs more CPU
  than the bursts of processes ticking together); one bare world publishing N Sensing (6
  neighbours each) at 20 Hz. Per process CPU per tick, p99 latency.
- ``host``: 200 agents in ONE ``swarm agents`` process (``swarm run --hosts 1``), same measures,
  and the bare equivalent (one process, one session, one wildcard subscriber, 200 publishers).
- ``cells``: 200 agents on a large circle (8 m apart, R ≈ 255 m), hosted in 4 processes by
  contiguous arcs: subscribe ``agent/*/state`` and filter by range afterwards, vs publish on
  ``cell/<cx>/<cy>/agent/<k>/state`` and subscribe the cells within range (cell = 15 m). Received
  and decoded per process and per agent per second, CPU, p99 latency. Bare messaging, static positions.
- ``lockstep``: ``swarm run configs/sim1_natural_tracking.toml --clock lockstep`` (one process per agent, and
  ``--hosts 1``): simulated s per wall s of the whole Sim I (200 s; ``--lockstep-duration``), start-up
  included (a 30 s run, the default until 18 Dec, reads about a fifth lower: the processes' start-up is
  1-2 s of it).
- ``secure`` (not in the default set): for each N, the ``swarm`` part plain and secured (``[runtime.security]``:
  mutual TLS and the generated access control on every session, keys made in the run directory),
  alternating, twice each; the ratio of their process CPU per agent tick per pair and its median
  (`--secure-hosts K`: the agents hosted in K processes, so K TLS sessions instead of N).
- ``phases`` (not in the default set): the ``swarm`` part at the largest ``--n`` with
  ``--tick-phases spread`` and ``none``, alternating, twice each.
- ``pairs`` (not in the default set): for each N, three alternating (swarm, bare) pairs; the ratio
  of their CPU per agent tick per pair and its median.
- ``together`` (not in the default set; ``--n 5,10``): the swarm and the bare baseline running at
  the same time, so that both see the same machine speed (which changes by 2x over minutes here);
  CPU per agent tick of each over one shared window, main thread and Zenoh's threads apart
  (/proc/<pid>/task). Only for N whose two sides fit on the 2 cores together.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from swarm.agent.phases import spread_phases  # noqa: E402
from swarm.agent.runtime import STATE_RING, SUBSCRIBE_MARGIN  # noqa: E402
from swarm.transport import codec  # noqa: E402
from swarm.transport.keys import Kind, SwarmKeys, cell_of, cells_within  # noqa: E402
from swarm.transport.messages import AgentState, Command, Relative, Sensing, Status  # noqa: E402
from swarm.transport.session import Bus, client_config, prefer_one_runtime_thread, router_config, tcp_endpoint  # noqa: E402

PY = sys.executable
RATE = 20.0
SPACING = 4.0
R_IN, R_OUT = 3.2 * SPACING, 3.7 * SPACING  # the synthetic configs' range graph
R_SUBSCRIBE = R_IN + SUBSCRIBE_MARGIN * (R_OUT - R_IN)
"""Where a real-time agent of those configs subscribes to a sensed agent's state (swarm.agent.runtime._follow)."""
CLK = os.sysconf("SC_CLK_TCK")


def load_avg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


# ---- the machine's own speed ------------------------------------------------------------------------------------
# These VMs change speed by up to 2x from one second to the next with nothing else running (a fixed
# pure-Python loop takes 7 ms, then 13 ms, then 7 ms again: docs/performance.md). Every window is
# therefore measured beside a probe: that fixed loop every 0.25 s (~2% of a core), its CPU time (how
# fast the CPU is running our code) and wall time (that, plus waiting for a core), and the CPU time of
# 200 000 scattered reads from 16 MB (caches and memory, which a loop in L1 does not see), reported as
# medians over the window against the fastest seen on the idle machine at start.
def _probe_work() -> int:
    s = 0
    for i in range(100_000):
        s += i * i % 7
    return s


_PROBE_MEM: list[np.ndarray] = []  # made on first use, in the probe process only


def _probe_memory() -> int:
    if not _PROBE_MEM:
        _PROBE_MEM[:] = [np.arange(1 << 21, dtype=np.int64), np.random.default_rng(0).integers(0, 1 << 21, 200_000)]  # 16 MB
    mem, idx = _PROBE_MEM
    return int(mem[idx].sum())  # 200 000 scattered reads: cache and memory bandwidth


def probe_child(seconds: float) -> None:
    out = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        c, w = time.thread_time(), time.perf_counter()
        _probe_work()
        c1 = time.thread_time()
        _probe_memory()
        out.append((1e3 * (c1 - c), 1e3 * (time.perf_counter() - w), 1e3 * (time.thread_time() - c1)))
        time.sleep(0.25)
    print(json.dumps(out))


class SpeedProbe:
    """``with SpeedProbe(seconds) as p: ...``, then ``p.result()``: the probe's CPU ms over the window."""

    idle_ms: float | None = None  # fastest probe on the idle machine (set once by calibrate())

    def __init__(self, seconds: float) -> None:
        self.proc = subprocess.Popen([PY, __file__, "--probe", str(seconds)], stdout=subprocess.PIPE, cwd=ROOT)
        self.samples: list[float] = []

    def __enter__(self) -> SpeedProbe:
        return self

    def __exit__(self, *_exc: object) -> None:
        out, _ = self.proc.communicate(timeout=120)
        self.samples = json.loads(out.decode().strip().splitlines()[-1])

    @classmethod
    def calibrate(cls, seconds: float = 4.0) -> float:
        with cls(seconds) as p:
            pass
        cls.idle_ms = min(c for c, _, _ in p.samples)
        cls.idle_mem_ms = min(m for _, _, m in p.samples)
        return cls.idle_ms

    idle_mem_ms: float | None = None

    def result(self) -> dict:
        cpu, wall, mem = ([x[i] for x in self.samples] for i in range(3))
        med, med_mem = pct(cpu, 50), pct(mem, 50)
        return {"probe_cpu_ms_median": med, "probe_cpu_ms_p90": pct(cpu, 90), "probe_wall_ms_median": pct(wall, 50),
                "probe_wall_ms_p90": pct(wall, 90), "probe_idle_ms": self.idle_ms,
                "probe_memory_ms_median": med_mem, "probe_memory_idle_ms": self.idle_mem_ms,
                "machine_slowdown": med / self.idle_ms if self.idle_ms else None,
                "memory_slowdown": med_mem / self.idle_mem_ms if self.idle_mem_ms else None}


def proc_cpu(pid: int) -> float:
    """utime + stime of a process, s (0 if gone)."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(f[11]) + int(f[12])) / CLK


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(x, q) -> float:
    return float(np.percentile(np.asarray(x, float), q)) if len(x) else 0.0


# ---- synthetic scenario ------------------------------------------------------------------------------------------
def circle_positions(n: int, spacing: float) -> list[tuple[float, float]]:
    R = max(8.0, spacing * n / (2 * math.pi))
    return [(R * math.cos(2 * math.pi * i / n), R * math.sin(2 * math.pi * i / n)) for i in range(n)]


def circle_config(n: int, path: Path, duration: float) -> Path:
    spacing = SPACING
    pos = circle_positions(n, spacing)
    R = math.hypot(*pos[0])
    phis = [2 * math.pi * i / n for i in range(n)]
    pinned = sorted({1 + i * 5 for i in range(max(1, n // 5))})
    path.write_text(f'''scenario = "bench{n}"
title = "benchmark: {n} agents on a circle of radius {R:.1f} m, range graph"
mode = "tracking"
duration_s = {duration}
dt_s = {1 / RATE}
record_dt_s = 0.5
seed = 1

[pattern]
d_star = {[round(R, 3)] * n}
phi_r = {[round(p, 4) for p in phis]}
phi_star = {[round(math.atan2(math.sin(p), math.cos(p)), 4) for p in phis]}

[reference]
r0 = [0.0, 0.0]
psi0 = 0.0
v0 = "0.3"
omega0 = "0.0"
orientation = "natural"
G0_scale = "1"

# Half the default estimator gains: with the defaults the Jacobi tick diverges at 20 Hz on this
# graph (swarm sim of this file: NaN for N = 40, no settling for N = 10; they converge at 100 Hz),
# and a diverging swarm is not a benchmark (states beyond the magnitude limits are rejected, agents
# hold). With these, swarm sim settles below 0.1 m at 124 s (N = 10) and 184 s (N = 40), and so
# does a real-time swarm run (72 s, 127 s) with neighbour rows moved to the time of use, the
# default; with --no-predict it diverges (15 Dec: N = 10 reached 48.7 m and 1762 magnitude rejects
# in 130 s, N = 40 62.6 m and 28 464). docs/runtime.md, "Neighbour data moved to the time of use".
[gains]
alpha1 = 1.0
alpha2 = 0.5
beta1 = 1.5
beta2 = 1.5
beta3 = 1.0
beta4 = 0.5
beta5 = 2.5

[limits]
v_max_m_s = 2.0
omega_max_rad_s = 2.0

[graph]
kind = "range"
r_in_m = {R_IN}
r_out_m = {R_OUT}
max_neighbours = 6
pinned = {pinned}

[initial]
positions = {[[round(x, 3), round(y, 3)] for x, y in pos]}
headings = {[0.0] * n}
frames = "aligned"

[runtime]
name = "bench{n}"
''')
    return path


# ---- a status probe on the launcher's router ------------------------------------------------------------------
class Probe:
    def __init__(self, endpoint: str, name: str, tls=None) -> None:
        host, port = endpoint.removeprefix("tcp/").removeprefix("tls/").rsplit(":", 1)
        self.keys = SwarmKeys(name)
        self.status: dict[str, Status] = {}
        self.bus = Bus(client_config(int(port), host, connect_timeout_ms=10000, tls=tls), loop=asyncio.get_running_loop())
        self.bus.subscribe(f"swarm/{name}/agent/*/status", self.on)
        self.bus.subscribe(f"swarm/{name}/proc/*/status", self.on)

    def on(self, key: str, payload: bytes) -> None:
        try:
            m = codec.decode_any(payload)
        except Exception:
            return
        self.status[m.who] = m

    def agents(self) -> dict[str, dict]:
        return {w: dict(s.counters) for w, s in self.status.items() if w.startswith("agent/")}


async def wait_for(cond, timeout: float, what: str) -> None:
    t = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > t:
            raise TimeoutError(what)
        await asyncio.sleep(0.2)


async def swarm_realtime(cfg: Path, name: str, n: int, seconds: float, hosts: int = 0, warm: float = 3.0,
                         tick_phases: str = "spread", secured: bool = False) -> dict:
    out = Path(tempfile.mkdtemp(prefix=f"bench-{name}-"))
    if secured:  # the same scenario with [runtime.security]: keys made in the run directory
        text = cfg.read_text()
        cfg = cfg.with_name(f"{cfg.stem}-secured.toml")
        cfg.write_text(text + "\n[runtime.security]\nenabled = true\n")
    cmd = [PY, "-m", "swarm", "run", str(cfg), "--clock", "realtime", "--duration", str(seconds + 600), "--out", str(out), "--json",
           "--tick-phases", tick_phases]
    if hosts:
        cmd += ["--hosts", str(hosts)]
    log = open(out.parent / f"{out.name}.log", "wb")  # noqa: SIM115
    launcher = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        await wait_for(lambda: (out / "pids.json").exists(), 60, "pids.json")
        pids = json.loads((out / "pids.json").read_text())
        tls = None
        if secured:
            from swarm.security.keys import KeyDir

            tls = KeyDir(out / "keys").tls_files(f"recorder.{name}")
        probe = Probe((out / "router.txt").read_text().strip(), name, tls)
        t0 = time.monotonic()
        try:
            await wait_for(lambda: len(probe.agents()) == n and all(c.get("ticks", 0) > 0 for c in probe.agents().values()),
                           180, "every agent ticking")
        except TimeoutError:
            seen = probe.agents()
            idle = sorted(int(w.split("/")[1]) for w, c in seen.items() if not c.get("ticks", 0))
            raise TimeoutError(f"every agent ticking: after 180 s {len(seen)} of {n} agents had reported a Status, "
                               f"{len(idle)} of them with 0 ticks {idle[:20]}; run directory {out}") from None
        startup = time.monotonic() - t0
        await asyncio.sleep(warm)
        is_agent = [k for k in pids if k.startswith(("agent", "host"))]
        a0, cpu0, w0 = probe.agents(), {k: proc_cpu(p) for k, p in pids.items()}, time.monotonic()
        th0 = {k: thread_cpu(pids[k]) for k in is_agent}
        load0 = load_avg()
        with SpeedProbe(seconds + 1.0) as speed:
            await asyncio.sleep(seconds)
            await asyncio.sleep(1.1)  # one more status period so the last counters cover the window
            a1, cpu1, w1 = probe.agents(), {k: proc_cpu(p) for k, p in pids.items()}, time.monotonic()
            th1 = {k: thread_cpu(pids[k]) for k in is_agent}
        load1 = load_avg()
        procs = {k: (cpu1[k] - cpu0[k]) / (w1 - w0) for k in pids}
        agent_procs = [procs[k] for k in is_agent]
        d = {w: {c: a1[w].get(c, 0) - a0[w].get(c, 0) for c in ("ticks", "missed_ticks", "tick_cpu_us", "inputs_cpu_us", "holding_ticks",
                                                                 "uses", "uses_older_than_period")}
             for w in a1 if w in a0}
        ticks = sum(x["ticks"] for x in d.values())
        rejects = {w: sum(a1[w].get(c, 0) - a0[w].get(c, 0) for c in a1[w] if c.startswith("reject_")) for w in a1 if w in a0}
        ages = [a1[w].get("age_p99_recent_us", 0) / 1e3 for w in a1]
        agent_cpu_total = sum(agent_procs)
        res = {
            "n": n, "hosts": hosts, "tick_phases": tick_phases, "secured": secured,
            "seconds": w1 - w0, "startup_s": startup, "load_before": load0, "load_after": load1,
            "ticks_per_agent_per_s": ticks / len(d) / (w1 - w0) if d else 0.0,
            "missed_ticks_total": sum(x["missed_ticks"] for x in d.values()),
            # every use in the window, all agents pooled: below 1% means the pooled p99 age is below one period (50 ms)
            "uses_older_than_period_percent": 100 * sum(x["uses_older_than_period"] for x in d.values()) / max(1, sum(x["uses"] for x in d.values())),
            "holding_ticks_total": sum(x["holding_ticks"] for x in d.values()),
            # messages the agents rejected in the window (e.g. ``magnitude``: a diverging neighbour's states)
            "rejects_total": sum(rejects.values()),
            "tick_cpu_us_per_agent_tick": sum(x["tick_cpu_us"] for x in d.values()) / ticks if ticks else None,
            "process_cpu_us_per_agent_tick": 1e6 * agent_cpu_total * (w1 - w0) / ticks if ticks else None,
            # the agent processes' main threads (event loop: inputs, tick, publishing, Status) and Zenoh's threads
            "main_thread_us_per_agent_tick": 1e6 * sum(th1[k]["main"] - th0[k]["main"] for k in is_agent) / ticks if ticks else None,
            "zenoh_threads_us_per_agent_tick": 1e6 * sum(th1[k]["other"] - th0[k]["other"] for k in is_agent) / ticks if ticks else None,
            "inputs_cpu_us_per_agent_tick": sum(x["inputs_cpu_us"] for x in d.values()) / ticks if ticks else None,
            "agents_cpu_percent_total": 100 * agent_cpu_total,
            "world_cpu_percent": 100 * procs.get("world", 0.0),
            "reference_cpu_percent": 100 * procs.get("reference", 0.0),
            "launcher_router_recorder_cpu_percent": 100 * procs.get("launcher", 0.0),
            "age_p99_ms_median_over_agents": pct(ages, 50),
            "age_p99_ms_max_over_agents": max(ages) if ages else None,
            "age_p50_ms_median_over_agents": pct([a1[w].get("age_p50_us", 0) / 1e3 for w in a1], 50),
            "late_p99_ms_max_over_agents": max((a1[w].get("late_p99_us", 0) / 1e3 for w in a1), default=None),
            "received_per_agent_per_s": sum(a1[w].get("received", 0) - a0.get(w, {}).get("received", 0) for w in a1) / max(1, len(a1)) / (w1 - w0),
            **speed.result(),
        }
        probe.bus.close()
        return res
    finally:
        launcher.send_signal(signal.SIGINT)
        try:
            launcher.wait(60)
        except subprocess.TimeoutExpired:
            launcher.kill()
            launcher.wait()
        log.close()


# ---- bare transport ---------------------------------------------------------------------------------------------
def sample_state(k: int) -> AgentState:
    """An AgentState of realistic size (floats with full mantissas, 6 flows)."""
    r = np.random.default_rng(k).uniform(-1, 1, 40)
    f = [float(x) for x in r]
    return AgentState(sender=k, seq=0, t_s=time.time(), mode="tracking", holding=False, d_star=abs(f[0]) * 20, phi_star=f[1],
                      c_hat=(f[2], f[3]), z_hat=(f[4], f[5]), z_hat_dot=(f[6], f[7]), v_hat=f[8], v_hat_dot=f[9], psi_hat=f[10],
                      psi_hat_dot=f[11], G_hat=tuple(f[12:16]), G_hat_dot=tuple(f[16:20]), G_hat_ddot=tuple(f[20:24]),
                      e_hat=(f[24], f[25]), theta_hat=f[26], varpi_hat=f[27], w=f[28], flows=(), step=-1)


async def bare_child(a: argparse.Namespace) -> None:
    """One bare process: agents ``a.ids`` (or the bare world), publish at 20 Hz, decode everything received."""
    import msgspec

    keys = SwarmKeys(a.name)
    host, port = a.endpoint.removeprefix("tcp/").rsplit(":", 1)
    ids = [int(x) for x in a.ids.split(",")] if a.ids else []
    pos = circle_positions(a.n, a.spacing)
    lat: list[float] = []
    stats = {"received": 0, "used": 0, "ticks": 0, "missed": 0}
    state = {"on": False}
    dec = msgspec.msgpack.Decoder()
    drained: list = []
    prefer_one_runtime_thread()  # as the swarm's processes (swarm.cli.procs._bus)
    with Bus(client_config(int(port), host, connect_timeout_ms=10000), direct_callbacks=True) as bus:

        def on_state(key: str, payload: bytes, _arrived: float | None = None) -> None:
            m = codec.decode_any(payload)
            if not state["on"]:
                return
            stats["received"] += 1
            lat.append(time.time() - m.t_s)
            if a.filter:  # which hosted agents this sender is within range of (range filter after receipt)
                pj = pos[m.sender - 1]
                for k in ids:
                    if k != m.sender:
                        pk = pos[k - 1]
                        if (pk[0] - pj[0]) ** 2 + (pk[1] - pj[1]) ** 2 < a.range_m ** 2:
                            stats["used"] += 1

        def on_any(key: str, payload: bytes, _arrived: float | None = None) -> None:
            dec.decode(payload)
            if state["on"]:
                stats["received"] += 1

        if a.world:
            bus.subscribe(keys.all_of_kind(Kind.CMD), on_any)
        else:
            if a.cells:
                cells = sorted({c for k in ids for c in cells_within(*pos[k - 1], a.range_m, a.cell_m)})
                for c in cells:
                    bus.subscribe(keys.cell_states(c), on_state)
            elif a.sensed:  # what a real-time agent does: the keys of the agents in sensing range, pulled at each tick
                near = sorted({j for k in ids for j in range(1, a.n + 1) if j not in ids
                               and math.dist(pos[k - 1], pos[j - 1]) < a.subscribe_m})
                drained.extend(bus.subscribe(keys.state(j), on_state, poll=True, capacity=STATE_RING) for j in near)
            else:
                bus.subscribe(keys.all_states(), on_state)
            if len(ids) == 1:
                drained.append(bus.subscribe(keys.sensing(ids[0]), on_any, poll=a.sensed))
            else:
                bus.subscribe(keys.all_of_kind(Kind.SENSING), on_any)
        tmpl = {k: sample_state(k) for k in ids}
        pubs = {k: bus.publisher(keys.cell_state(k, cell_of(*pos[k - 1], a.cell_m)) if a.cells else keys.state(k)) for k in ids}
        cmd_pubs = {k: bus.publisher(keys.cmd(k)) for k in ids}
        sens_pubs = {k: bus.publisher(keys.sensing(k)) for k in range(1, a.n + 1)} if a.world else {}
        rel = tuple(Relative(id=j, r_rel=(1.234567, -2.345678), O_rel=0.1234567, range_m=2.6789) for j in range(2, 8))
        period = 1 / RATE
        await asyncio.sleep(a.settle)
        t_on = time.monotonic() + a.warm
        t_end = t_on + a.seconds
        next_t = time.monotonic()
        if a.phase is not None:  # tick at the same wall-clock phase as the real agent would (swarm.agent.phases)
            next_t += (a.phase * period - time.time()) % period
        seq = 0
        cpu0 = None
        while True:
            now = time.monotonic()
            if not state["on"] and now >= t_on:
                state["on"], cpu0, w0 = True, time.process_time(), now
            if now >= t_end:
                break
            if a.world:
                for k, p in sens_pubs.items():
                    p.put(codec.encode(Sensing(agent=k, seq=seq, t_s=time.time(), step=-1, psi=0.1, v_meas=0.3, omega_meas=0.01,
                                               neighbours=rel)))
            else:
                for k in ids:
                    m = tmpl[k]
                    pubs[k].put(codec.encode(msgspec.structs.replace(m, seq=seq, t_s=time.time())))
                    cmd_pubs[k].put(codec.encode(Command(agent=k, seq=seq, t_s=time.time(), step=-1, v_m_s=0.3, omega_rad_s=0.01)))
            for sub in drained:
                sub.drain()
            seq += 1
            if state["on"]:
                stats["ticks"] += 1
            next_t += period
            d = next_t - time.monotonic()
            if d < -period:
                stats["missed"] += int(-d / period)
                next_t = time.monotonic()
                d = 0
            await asyncio.sleep(max(0.0, d))
        cpu = time.process_time() - cpu0
        wall = time.monotonic() - w0
    print(json.dumps({"ids": len(ids), "cpu_s": cpu, "wall_s": wall, **stats, "lat_p50_ms": 1e3 * pct(lat, 50),
                      "lat_p99_ms": 1e3 * pct(lat, 99)}))


def bare_run(n: int, groups: list[list[int]], seconds: float, *, world: bool = True, cells: bool = False, filt: bool = False,
             spacing: float = SPACING, range_m: float = R_OUT, cell_m: float = 15.0, warm: float = 3.0, sensed: bool = False,
             subscribe_m: float = R_SUBSCRIBE) -> dict:
    """Router in this process; one bare child per group of agent ids (+ one bare world)."""
    port = free_port()
    endpoint = tcp_endpoint("127.0.0.1", port)
    name = f"bare{n}"
    base = [PY, __file__, "--child", "--endpoint", endpoint, "--name", name, "--n", str(n), "--seconds", str(seconds),
            "--warm", str(warm), "--spacing", str(spacing), "--range-m", str(range_m), "--cell-m", str(cell_m),
            "--subscribe-m", str(subscribe_m)]
    with Bus(router_config(port)):
        settle = 2.0 + 0.15 * len(groups)
        procs = []
        if world:
            procs.append(("world", subprocess.Popen([*base, "--world", "--settle", str(settle)], stdout=subprocess.PIPE, cwd=ROOT)))
        phase = {}
        if sensed and all(len(g) == 1 for g in groups):  # one agent per process: the agents' tick phases
            pos = circle_positions(n, spacing)
            phase = dict(enumerate(spread_phases([{j for j in range(1, n + 1) if j != k and math.dist(pos[k - 1], pos[j - 1]) < range_m}
                                                  for k in range(1, n + 1)]), start=1))
        for g in groups:
            extra = (["--cells"] if cells else []) + (["--filter"] if filt else []) + (["--sensed"] if sensed else [])
            if g[0] in phase:
                extra += ["--phase", repr(phase[g[0]])]
            procs.append(("agents", subprocess.Popen([*base, "--ids", ",".join(map(str, g)), "--settle", str(settle), *extra],
                                                     stdout=subprocess.PIPE, cwd=ROOT)))
        time.sleep(settle + warm)
        load0 = load_avg()
        with SpeedProbe(seconds) as speed:
            outs = [(what, json.loads(p.communicate(timeout=seconds + 120)[0].decode().strip().splitlines()[-1])) for what, p in procs]
        load1 = load_avg()
    ag = [o for w, o in outs if w == "agents"]
    n_ag = sum(o["ids"] for o in ag)
    ticks = sum(o["ticks"] * o["ids"] for o in ag)
    cpu = sum(o["cpu_s"] for o in ag)
    wall = max(o["wall_s"] for o in ag)
    res = {
        "n": n, "processes": len(groups), "seconds": wall, "load_before": load0, "load_after": load1, "cells": cells, "sensed": sensed,
        "agents_cpu_percent_total": 100 * cpu / wall,
        "process_cpu_us_per_agent_tick": 1e6 * cpu / ticks if ticks else None,
        "received_per_process_per_s": pct([o["received"] / o["wall_s"] for o in ag], 50),
        "received_per_agent_per_s": sum(o["received"] for o in ag) / n_ag / wall,
        "in_range_per_agent_per_s": sum(o["used"] for o in ag) / n_ag / wall if filt else None,
        "lat_p99_ms_median_over_processes": pct([o["lat_p99_ms"] for o in ag], 50),
        "lat_p99_ms_max_over_processes": max(o["lat_p99_ms"] for o in ag),
        "missed_ticks_total": sum(o["missed"] for o in ag),
        **speed.result(),
    }
    if world:
        w = next(o for x, o in outs if x == "world")
        res["world_cpu_percent"] = 100 * w["cpu_s"] / w["wall_s"]
    return res


# ---- swarm and bare at the same time --------------------------------------------------------------------------
def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds of process ``pid`` so far: its main thread and all its other threads (Zenoh's)."""
    out = {"main": 0.0, "other": 0.0}
    for tid in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(FileNotFoundError):
            text = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
            f = text[text.rindex(")") + 2:].split()
            out["main" if int(tid) == pid else "other"] += (int(f[11]) + int(f[12])) / CLK
    return out


def pids_matching(pattern: str) -> list[int]:
    return [int(x) for x in subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True).stdout.split()]


def together(n: int, seconds: float, tmp: Path) -> dict:
    """The swarm and its bare baseline running at once, so both see the same machine speed; CPU per
    agent tick of each over one shared window, split into the main thread and Zenoh's threads."""
    cfg = circle_config(n, tmp / f"c{n}.toml", 600)
    out = Path(tempfile.mkdtemp(prefix=f"bench-together{n}-"))
    swarm = subprocess.Popen([PY, "-m", "swarm", "run", str(cfg), "--clock", "realtime", "--duration", str(seconds + 60), "--out",
                              str(out / "run")], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    bare = subprocess.Popen([PY, __file__, "--only", "bare", "--n", str(n), "--seconds", str(seconds + 40), "--out", str(out / "bare.json")],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while True:  # both sides up: every agent process and every bare child
            agents = pids_matching(f"swarm agent --id .* --name bench{n} ")
            children = pids_matching(f"processes.py --child .*--name bare{n} .*--ids ")
            if len(agents) == n and len(children) == n:
                break
            if time.monotonic() > deadline:
                raise TimeoutError(f"together {n}: {len(agents)} agents and {len(children)} bare processes after 120 s")
            time.sleep(0.5)
        time.sleep(12.0)  # both past start-up and the bare's warm-up
        c0, w0 = {p: thread_cpu(p) for p in agents + children}, time.monotonic()
        with SpeedProbe(seconds) as speed:
            time.sleep(seconds)
            c1, w1 = {p: thread_cpu(p) for p in agents + children}, time.monotonic()
        ticks = RATE * (w1 - w0)  # both tick at 20 Hz (missed ticks are reported by the swarm and bare parts)

        def per_tick(pids: list[int], part: str) -> float:
            return 1e6 * sum(c1[p][part] - c0[p][part] for p in pids) / len(pids) / ticks

        res = {"n": n, "seconds": w1 - w0,
               "swarm_main_us_per_agent_tick": per_tick(agents, "main"), "swarm_zenoh_us_per_agent_tick": per_tick(agents, "other"),
               "bare_main_us_per_agent_tick": per_tick(children, "main"), "bare_zenoh_us_per_agent_tick": per_tick(children, "other")}
        res["swarm_us_per_agent_tick"] = res["swarm_main_us_per_agent_tick"] + res["swarm_zenoh_us_per_agent_tick"]
        res["bare_us_per_agent_tick"] = res["bare_main_us_per_agent_tick"] + res["bare_zenoh_us_per_agent_tick"]
        res["ratio"] = res["swarm_us_per_agent_tick"] / res["bare_us_per_agent_tick"]
        res.update(speed.result())
        return res
    finally:
        for p in (swarm, bare):
            p.send_signal(signal.SIGINT)
        for p in (swarm, bare):
            try:
                p.wait(60)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def lockstep(hosts: int, duration: float = 200.0) -> dict:
    out = Path(tempfile.mkdtemp(prefix="bench-lockstep-"))
    cmd = [PY, "-m", "swarm", "run", "configs/sim1_natural_tracking.toml", "--clock", "lockstep", "--duration", f"{duration:g}",
           "--out", str(out), "--json"] + (["--hosts", str(hosts)] if hosts else [])
    load0 = load_avg()
    with SpeedProbe(8.0) as speed:  # the machine's speed over the run's first seconds (its start-up included)
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    s = json.loads(p.stdout)
    pr = s["process_run"]
    world = s["messages"].get("world") or {}
    return {"hosts": hosts, "duration_s": duration, "load_before": load0, "load_after": load_avg(), "wall_s": pr["wall_time_s"],
            "sim_seconds_per_wall_second": pr["sim_seconds_per_wall_second"],
            "world_cmd_wait_us_per_step": world.get("cmd_wait_us", 0) / max(1, world.get("steps", 0)),
            "sensing_batches": world.get("sensing_batches", 0), "cmd_batches": world.get("cmd_batches", 0),
            "missed_ticks": s["messages"]["total"]["missed_ticks"], "final_error_m": s.get("final_error_m", s.get("errors")),
            "at_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()), **speed.result()}


def laws_cost(cfg: Path, ns: tuple[int, ...] = (1, 200), m: int = 7, repeat: int = 200) -> dict:
    """CPU of one law step (unpack_neighbours → agent_update → euler → finish_step → pack_published)
    for n agents at once with m rows each (the reference + 6 neighbours): what a host that batched
    its agents over the leading axis would pay per round, against n single-agent calls."""
    from swarm.core import laws, order
    from swarm.core.state import OwnData, euler_advance
    from swarm.proc.common import load
    from swarm.sim.simulator import state_to_local

    loaded = load(str(cfg))
    st = loaded.setup
    p = st.params
    world = st.initial.state_world
    local = state_to_local(type(world)(*(x[0] for x in world)), st.initial.O[0])
    out = {}
    for n in ns:
        state = type(local)(*(np.array(x[:n]) for x in local))
        own = OwnData(st.d_star[:n].astype(float), st.phi_law[:n].astype(float), np.zeros(n))
        row = laws.pack_rows(p, own, state, np.zeros(n, complex), np.zeros(n), np.zeros(n), np.zeros((n, 2), complex))
        rows = np.repeat(row[:, None, :], m, axis=1)
        rng = np.random.default_rng(0)
        r_rel = rng.normal(0, 5, (n, m)) + 1j * rng.normal(0, 5, (n, m))
        O_rel = np.zeros((n, m))
        mask = np.ones((n, m), bool)
        phase = mask.copy()
        phase[:, 0] = False
        ks = np.arange(1, n + 1)

        def step(own=own, state=state, rows=rows, O_rel=O_rel, r_rel=r_rel, mask=mask, phase=phase, ks=ks, n=n) -> None:
            view = laws.unpack_neighbours(rows, O_rel, r_rel, mask, phase, np.zeros((n, m)))
            u = laws.agent_update(p, own, state, view, np.ones((n, m)))
            s2 = laws.finish_step(p, euler_advance(state, u.deriv, 0.05), order.reset_draw(1, ks, 0))
            laws.pack_published(p, own, s2, u)

        step()
        t0 = time.thread_time()
        for _ in range(repeat):
            step()
        per = (time.thread_time() - t0) / repeat
        out[str(n)] = {"us_per_step": 1e6 * per, "us_per_agent": 1e6 * per / n}
    out["load"] = load_avg()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n", default="5,10,20,40")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--only", default="swarm,bare,host,cells,lockstep,laws")
    ap.add_argument("--host-k", default="1,2", help="host part: the agents in K processes, for each K of this list (e.g. --host-n 400 --host-k 4)")
    ap.add_argument("--host-n", type=int, default=200)
    ap.add_argument("--lockstep-hosts", default="0,1", help="lockstep part: one run per K of this list (0: one process per agent)")
    ap.add_argument("--lockstep-duration", type=float, default=200.0, help="lockstep part: simulated s (Sim I's own 200 s)")
    ap.add_argument("--secure-hosts", type=int, default=0, help="secure part: host the agents in K processes (0: one per agent)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results_processes.json"))
    # bare child
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--probe", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--world", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--cells", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--filter", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--sensed", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--name", help=argparse.SUPPRESS)
    ap.add_argument("--ids", default="", help=argparse.SUPPRESS)
    ap.add_argument("--phase", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--warm", type=float, default=3.0, help=argparse.SUPPRESS)
    ap.add_argument("--settle", type=float, default=2.0, help=argparse.SUPPRESS)
    ap.add_argument("--spacing", type=float, default=4.0, help=argparse.SUPPRESS)
    ap.add_argument("--range-m", type=float, default=14.8, help=argparse.SUPPRESS)
    ap.add_argument("--cell-m", type=float, default=15.0, help=argparse.SUPPRESS)
    ap.add_argument("--subscribe-m", type=float, default=R_SUBSCRIBE, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.probe is not None:
        probe_child(a.probe)
        return
    if a.child:
        a.n = int(a.n)
        sys.setswitchinterval(0.0002)
        asyncio.run(bare_child(a))
        return
    ns = [int(x) for x in a.n.split(",")]
    seconds = a.seconds
    if a.quick:
        ns, seconds = [5, 10], min(seconds, 5.0)
    only = set(a.only.split(","))
    out = Path(a.out)
    results = json.loads(out.read_text()) if out.exists() else {}
    results["machine"] = {"cores": os.cpu_count(), "python": sys.version.split()[0], "probe_idle_ms": SpeedProbe.calibrate()}
    print(f"speed probe on the idle machine: {SpeedProbe.idle_ms:.2f} ms of CPU (fastest of 4 s)", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench-cfg-"))

    def save() -> None:
        out.write_text(json.dumps(results, indent=2) + "\n")

    def keep(key: str, r: dict, where: dict | None = None) -> None:
        """``where[key] = r``; an earlier entry there is kept, appended to ``results["earlier"][key]``."""
        label = key if where is None else f"lockstep/{key}"
        where = results if where is None else where
        if key in where:
            results.setdefault("earlier", {}).setdefault(label, []).append(where[key])
        where[key] = r

    for n in ns:
        if "swarm" in only:
            r = asyncio.run(swarm_realtime(circle_config(n, tmp / f"c{n}.toml", 600), f"bench{n}", n, seconds))
            print("swarm", json.dumps(r), flush=True)
            results.setdefault("swarm", {})[str(n)] = r
            save()
        if "bare" in only:
            r = bare_run(n, [[k] for k in range(1, n + 1)], seconds, sensed=True)
            print("bare", json.dumps(r), flush=True)
            results.setdefault("bare", {})[str(n)] = r
            save()
    if "pairs" in only:  # the own-tick/bare ratio from alternating pairs (run-to-run variation is larger than the target's margin)
        for n in ns:
            ratios = []
            for rep in range(3):
                s = asyncio.run(swarm_realtime(circle_config(n, tmp / f"c{n}.toml", 600), f"bench{n}", n, seconds))
                b = bare_run(n, [[k] for k in range(1, n + 1)], seconds, sensed=True)
                ratios.append(s["process_cpu_us_per_agent_tick"] / b["process_cpu_us_per_agent_tick"])
                results.setdefault("pairs", {})[f"{n}_{rep}"] = {"swarm": s, "bare": b, "ratio": ratios[-1]}
                print("pair", n, rep, f"swarm {s['process_cpu_us_per_agent_tick']:.0f} us, bare {b['process_cpu_us_per_agent_tick']:.0f} us, "
                      f"ratio {ratios[-1]:.2f}", flush=True)
                save()
            results["pairs"][f"{n}_median_ratio"] = float(np.median(ratios))
            save()
    if "together" in only:  # swarm and bare at once: the same machine speed for both (small N: both must fit on 2 cores)
        for n in ns:
            r = together(n, seconds, tmp)
            print("together", json.dumps(r), flush=True)
            results.setdefault("together", {})[str(n)] = r
            save()
    if "secure" in only:  # plain vs mutual TLS + access control, alternating pairs
        for n in ns:
            ratios = []
            for rep in range(2):
                hk = a.secure_hosts
                plain = asyncio.run(swarm_realtime(circle_config(n, tmp / f"c{n}.toml", 600), f"bench{n}", n, seconds, hosts=hk))
                sec = asyncio.run(swarm_realtime(circle_config(n, tmp / f"c{n}.toml", 600), f"bench{n}", n, seconds, hosts=hk,
                                                 secured=True))
                ratios.append(sec["process_cpu_us_per_agent_tick"] / plain["process_cpu_us_per_agent_tick"])
                tag = f"{n}_hosts{hk}" if hk else f"{n}"
                results.setdefault("secure", {})[f"{tag}_{rep}"] = {"plain": plain, "secured": sec, "ratio": ratios[-1]}
                print("secure", n, f"hosts {hk}", rep, f"plain {plain['process_cpu_us_per_agent_tick']:.0f} us, secured "
                      f"{sec['process_cpu_us_per_agent_tick']:.0f} us per agent tick, ratio {ratios[-1]:.2f}; missed "
                      f"{plain['missed_ticks_total']} / {sec['missed_ticks_total']}, age p99 max {plain['age_p99_ms_max_over_agents']:.1f} / "
                      f"{sec['age_p99_ms_max_over_agents']:.1f} ms", flush=True)
                save()
            results["secure"][f"{tag}_median_ratio"] = float(np.median(ratios))
            save()
    if "phases" in only:  # A/B of tick phases, alternating, at the largest N
        n = ns[-1]
        for rep in range(2):
            for mode in ("spread", "none"):
                r = asyncio.run(swarm_realtime(circle_config(n, tmp / f"c{n}.toml", 600), f"bench{n}", n, seconds, tick_phases=mode))
                print("phases", mode, json.dumps(r), flush=True)
                results.setdefault("phases", {})[f"{n}_{mode}_{rep}"] = r
                save()
    if "host" in only:
        n = 20 if a.quick else a.host_n
        for k in (int(x) for x in a.host_k.split(",")):
            r = asyncio.run(swarm_realtime(circle_config(n, tmp / f"c{n}.toml", 600), f"bench{n}", n, seconds, hosts=k))
            print(f"host{k} n={n}", json.dumps(r), flush=True)
            print(f"host{k} n={n}: {r['ticks_per_agent_per_s']:.2f} ticks/s per agent, {r['missed_ticks_total']} missed, "
                  f"{r['process_cpu_us_per_agent_tick']:.0f} us CPU per agent tick, world {r['world_cpu_percent']:.0f}%, "
                  f"speed probe {r['probe_cpu_ms_median']:.2f} ms (idle {SpeedProbe.idle_ms:.2f} ms)", flush=True)
            keep("host" if k == 1 else f"host{k}", r)
            save()
            if k == 1:
                r = bare_run(n, [list(range(1, n + 1))], seconds)
                print("host bare", json.dumps(r), flush=True)
                results["host_bare"] = r
                save()
    if "cells" in only:
        n = 40 if a.quick else 200
        groups = [list(range(1 + h * n // 4, 1 + (h + 1) * n // 4)) for h in range(4)]
        for mode in (False, True):
            r = bare_run(n, groups, seconds, world=False, cells=mode, filt=True, spacing=8.0, range_m=15.0, cell_m=15.0)
            print("cells" if mode else "all", json.dumps(r), flush=True)
            results.setdefault("cells", {})["cell_keys" if mode else "subscribe_all"] = r
            save()
    if "laws" in only:
        r = laws_cost(circle_config(200, tmp / "c200.toml", 600))
        print("laws", json.dumps(r), flush=True)
        results["laws_batched_vs_single"] = r
        save()
    if "lockstep" in only:
        for hosts in (int(x) for x in a.lockstep_hosts.split(",")):
            r = lockstep(hosts, a.lockstep_duration)
            print("lockstep", json.dumps(r), flush=True)
            print(f"lockstep hosts={hosts}: {r['sim_seconds_per_wall_second']:.2f} sim s per wall s, speed probe "
                  f"{r['probe_cpu_ms_median']:.2f} ms (idle {SpeedProbe.idle_ms:.2f} ms)", flush=True)
            keep(f"hosts{hosts}", r, results.setdefault("lockstep", {}))
            save()


if __name__ == "__main__":
    main()
