"""In-process simulator benchmarks: ``python benchmarks/run.py [--quick] [--only first_call,sim1,sweep,scaling,cli,sweeps,exact,modes]``.

Prints a table and writes ``benchmarks/results.json`` (with the load average before each part):

* The compiled engine's one-off costs, each in a fresh process: compiling the kernel into an empty
  numba cache, and loading it from the cache (the first run of every later process).
* Sim I (5 agents, 200 s, one seed, distributed mode), 3 warm runs each with the default engine
  (``auto``: the compiled kernel for Sim I) and with the numpy engine: simulated seconds per wall second.
* A 50-seed sweep of Sim I: one batched :func:`swarm.run.simulate` call (default engine, and numpy for
  comparison), and the CLI equivalent ``swarm sim configs/sim1_natural_tracking.toml --seeds 0:50 --no-plots``.
* Agent-steps per second for 5, 50, 500 and 1000 agents on a range graph (a synthetic circle pattern,
  ~4-8 neighbours each, max_neighbours 8, agent 1 pinned): is the cost linear in agents × neighbours?
* ``cli``: ``swarm sim configs/sim1_natural_tracking.toml --no-plots`` end to end (a fresh process each,
  what a user waits for), 5 times with the ahead-of-time kernel (built first if missing,
  :mod:`swarm.compiled.aot`) and 5 times on numba's JIT (``SWARM_AOT=0``, its cache warm), and twice
  with the plots: wall and CPU (the child's ``getrusage``). The package's bytecode is compiled first
  (``compileall``: this machine sets PYTHONDONTWRITEBYTECODE, so it would otherwise be compiled anew
  in every process).
* ``sweeps``: ``swarm sim <config> --seeds 0:50 --no-plots`` for every thesis config (``configs/sim*``,
  ``fig4_3_trap``), seeds split over every core (``--workers auto``), and Sim I on one process
  (``--workers 1``): wall, CPU of all processes, processes used.
* ``exact``: ``--exact`` (joint RK4) of Sim I, the compiled engine over the whole 200 s against the
  numpy engine over 5 s: simulated seconds per CPU second of each.
* ``modes``: one 200-s seed of Sim VI (rotating, flow exchange) and of Sim VIII's integrator baseline,
  compiled against numpy (numpy over 20 s): simulated seconds per CPU second.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgspec
import numpy as np

from swarm.config import Scenario, load_scenario
from swarm.run import simulate

ROOT = Path(__file__).resolve().parents[1]
SIM1 = ROOT / "configs" / "sim1_natural_tracking.toml"
RESULTS = ROOT / "benchmarks" / "results.json"


def circle_scenario(n: int, duration_s: float, update_every_s: float, spacing_m: float = 1.0) -> Scenario:
    """N agents on a circle (neighbour spacing ``spacing_m``), natural tracking of a straight reference,
    range graph with r_in = 3.5 spacings (≈ 6 neighbours; all 4 others for N = 5)."""
    radius = max(n * spacing_m / (2 * np.pi), 0.8)
    phi = (2 * np.pi * np.arange(n) / n).tolist()
    rng = np.random.default_rng(n)
    target = radius * np.stack((np.cos(phi), np.sin(phi)), -1)
    positions = (target + rng.normal(0.0, 0.2 * spacing_m, target.shape)).tolist()
    doc = {
        "scenario": f"circle{n}",
        "mode": "tracking",
        "duration_s": duration_s,
        "dt_s": 0.01,
        "record_dt_s": 1.0,
        "pattern": {"d_star": [radius] * n, "phi_r": phi, "phi_star": phi},
        "reference": {"r0": [0.0, 0.0], "psi0": 0.0, "v0": "0.4", "omega0": "0", "G0_scale": "1"},
        "limits": {"v_max_m_s": 1.0, "omega_max_rad_s": 2.0},
        "graph": {
            "kind": "range",
            "r_in_m": 3.5 * spacing_m,
            "r_out_m": 4.5 * spacing_m,
            "max_neighbours": 8,
            "pinned": [1],
            "update_every_s": update_every_s,
        },
        "initial": {"positions": positions, "headings": [0.0] * n},
        "seed": 0,
    }
    return msgspec.convert(doc, type=Scenario, strict=True)


def _from_config(name: str, changes: dict) -> Scenario:
    """A thesis config with whole tables replaced (``changes``: top-level key → value or {field: value})."""
    doc = msgspec.toml.decode((ROOT / "configs" / name).read_bytes())
    for key, value in changes.items():
        doc[key] = {**doc.get(key, {}), **value} if isinstance(value, dict) else value
    return msgspec.convert(doc, type=Scenario, strict=True)


def heptagon_tracking() -> Scenario:
    """Seven agents (Sim I's gains, reference and limits) on a regular heptagon, d* = 5 m, an undirected
    ring with agent 1 pinned: the 7-agent scenario whose ``--exact`` the issue timed."""
    phi = (2 * np.pi * np.arange(7) / 7).tolist()
    ring = [[0, 2, 7], *[[k - 1, k + 1] for k in range(2, 7)], [6, 1]]
    rng = np.random.default_rng(7)
    return _from_config("sim1_natural_tracking.toml", {
        "scenario": "heptagon7",
        "pattern": {"d_star": [5.0] * 7, "phi_r": phi, "phi_star": phi},
        "graph": {"kind": "switching", "graphs": [ring], "sequence": [1], "period_s": 10.0},
        "initial": {"positions": rng.uniform(-8.0, 8.0, (7, 2)).tolist()},
    })  # fmt: skip


def rotating_square() -> Scenario:
    """Four agents (Sim VI's gains, reference, limits and flow exchange) rotating on a square, d* = 5 m,
    an undirected ring with agent 1 pinned: the issue's 4-agent rotating square."""
    return _from_config("sim6_ordered_rotating.toml", {
        "scenario": "square4",
        "pattern": {"d_star": [5.0] * 4, "phi_r": (np.pi / 2 * np.arange(4)).tolist()},
        "graph": {"kind": "switching", "graphs": [[[0, 2, 4], [1, 3], [2, 4], [3, 1]]], "sequence": [1], "period_s": 10.0},
        "initial": {"positions": [[5.6, -6.2], [-4.8, 8.0], [1.9, 0.1], [2.3, 6.4]]},
    })  # fmt: skip


# Run in a fresh interpreter: import time, then two 1-s Sim I runs on the compiled engine. The first
# run compiles the kernel (or loads it from numba's cache), the second is warm; their difference is the one-off cost.
_FIRST_CALL_PROBE = """
import json, sys, time
t0 = time.perf_counter()
from swarm.config import build_setup, load_scenario
from swarm.sim import kernel  # noqa: F401 (imports numba)
from swarm.sim.simulator import Simulator
t1 = time.perf_counter()
sc = load_scenario(sys.argv[1])
walls = []
for _ in range(2):
    sim = Simulator(build_setup(sc, duration_s=1.0, engine="compiled")[0])
    t = time.perf_counter()
    sim.run()
    walls.append(time.perf_counter() - t)
print(json.dumps({"import_s": t1 - t0, "first_run_s": walls[0], "warm_run_s": walls[1]}))
"""


def bench_first_call() -> dict:
    """Compile time (empty numba cache) and cache-load time of the kernel, each in a fresh process."""
    out: dict = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for key in ("empty_cache", "cached"):
            proc = subprocess.run([sys.executable, "-c", _FIRST_CALL_PROBE, str(SIM1)], env=env, cwd=ROOT, capture_output=True, text=True, check=True)
            probe = json.loads(proc.stdout)
            probe["one_off_s"] = probe["first_run_s"] - probe["warm_run_s"]
            out[key] = probe
    out["compile_s"] = out["empty_cache"]["one_off_s"]
    out["cache_load_s"] = out["cached"]["one_off_s"]
    return out


def bench_sim1(duration: float, repeats: int, engine: str | None = None) -> dict:
    sc = load_scenario(SIM1)
    simulate(sc, duration_s=5.0, engine=engine)  # warm-up (imports, compiled formulas, the kernel compiled or loaded)
    walls = []
    used = None
    for _ in range(repeats):
        res = simulate(sc, duration_s=duration, engine=engine)
        walls.append(res.wall_time_s)
        used = res.summaries[0]["engine"]
    rates = [duration / w for w in walls]
    return {
        "engine_requested": engine or sc.engine,
        "engine": used,
        "duration_s": duration,
        "repeats": repeats,
        "wall_s": walls,
        "sim_s_per_wall_s_best": max(rates),
        "sim_s_per_wall_s_median": statistics.median(rates),
        "target": ">= 100x real time on one core",
        "met": statistics.median(rates) >= 100.0,
    }


def bench_sweep(seeds: int, duration: float | None) -> dict:
    sc = load_scenario(SIM1)
    t0 = time.perf_counter()
    res = simulate(sc, seeds=list(range(seeds)), duration_s=duration)
    api_wall = time.perf_counter() - t0
    settled = sum(1 for s in res.summaries if s["settle_time_0p1_s"] is not None)
    t0 = time.perf_counter()
    simulate(sc, seeds=list(range(seeds)), duration_s=duration, engine="numpy")
    numpy_wall = time.perf_counter() - t0
    exe = Path(sys.executable).parent / "swarm"
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(exe), "sim", str(SIM1), "--seeds", f"0:{seeds}", "--no-plots", "--out", tmp]
        if duration is not None:
            cmd += ["--duration", str(duration)]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT)
        cli_wall = time.perf_counter() - t0
    shown = f"swarm sim configs/sim1_natural_tracking.toml --seeds 0:{seeds} --no-plots"
    return {
        "seeds": seeds,
        "engine": res.summaries[0]["engine"],
        "duration_s": res.setup.duration,
        "api_wall_s": api_wall,
        "api_simulator_wall_s": res.wall_time_s,
        "api_numpy_engine_wall_s": numpy_wall,
        "cli_wall_s": cli_wall,
        "cli_command": shown + (f" --duration {duration}" if duration is not None else ""),
        "settled_below_0p1": settled,
        "target": "< 60 s",
        "met": cli_wall < 60.0 and api_wall < 60.0,
    }


def bench_scaling(sizes: list[int], duration: float, update_every_s: float, repeats: int = 3) -> list[dict]:
    rows = []
    for n in sizes:
        sc = circle_scenario(n, duration, update_every_s)
        try:
            runs = [simulate(sc) for _ in range(repeats)]  # best of `repeats`: the machine may be shared
        except ImportError as exc:  # swarm/sim/graphs.py needs scipy (cKDTree) above 128 agents
            rows.append({"agents": n, "duration_s": duration, "graph_update_every_s": update_every_s, "failed": repr(exc)})
            continue
        res = min(runs, key=lambda x: x.wall_time_s)
        steps = round(duration / sc.dt_s)
        nn = res.record.n_neighbours[:, 0]  # (T, N) slots in use incl. the reference for pinned agents
        mean_nbrs = float(nn.mean())
        rate = n * steps / res.wall_time_s
        rows.append(
            {
                "agents": n,
                "duration_s": duration,
                "graph_update_every_s": update_every_s,
                "steps": steps,
                "wall_s": res.wall_time_s,
                "wall_s_all": [x.wall_time_s for x in runs],
                "agent_steps_per_s": rate,
                "mean_neighbours": mean_nbrs,
                "min_neighbours": int(nn.min()),
                "max_neighbours_seen": int(nn.max()),
                "agent_neighbour_steps_per_s": rate * mean_nbrs,
                "final_error_m": float(res.error[-1, 0]),
            }
        )
    return rows


def linear_verdict(rows: list[dict]) -> dict:
    """Cost at most linear in agents × neighbours ⇔ the cost of one agent-neighbour-step does not grow
    with N: from 50 agents on (where fixed per-step overheads no longer dominate), no size is more than
    1.5× slower per agent-neighbour-step than the best smaller size. Faster at larger N (overheads
    amortised) is fine."""
    big = [r for r in rows if r["agents"] >= 50 and "failed" not in r]
    rates = [r["agent_neighbour_steps_per_s"] for r in big]
    worst_slowdown = max((max(rates[: i + 1]) / rates[i] for i in range(len(rates))), default=float("nan"))
    failed = [r["agents"] for r in rows if "failed" in r]
    return {
        "agents_considered": [r["agents"] for r in big],
        "agents_failed": failed,
        "max_over_min_rate": max(rates) / min(rates) if rates else float("nan"),
        "worst_slowdown_vs_smaller_n": worst_slowdown,
        "linear": bool(worst_slowdown <= 1.5) if len(big) >= 2 else None,
    }


SWARM = [str(Path(sys.executable).parent / "swarm")]
THESIS = sorted([p.name for p in (ROOT / "configs").glob("sim*.toml")] + ["fig4_3_trap.toml"])


def _child_run(cmd: list[str], env: dict | None = None) -> tuple[float, float, subprocess.CompletedProcess]:
    """Wall and CPU (user + system of the child and its children) of one command."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode not in (0, 3):
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), proc


def bench_cli(repeats: int) -> dict:
    """``swarm sim`` of Sim I end to end, ahead-of-time kernel and JIT, with and without plots."""
    from swarm.compiled import aot

    subprocess.run([sys.executable, "-m", "compileall", "-q", str(ROOT / "swarm")], check=True, capture_output=True)
    built_now = False
    if aot.load("sim") is None:
        aot.build("sim")
        built_now = True
    out: dict = {"aot_built_now": built_now, "aot_module": str(aot.module_path("sim"))}
    with tempfile.TemporaryDirectory() as tmp:
        base = [*SWARM, "sim", str(SIM1), "--out", tmp]
        env_jit = dict(os.environ, SWARM_AOT="0")
        subprocess.run([*base, "--no-plots"], cwd=ROOT, capture_output=True, env=env_jit, check=True)  # the JIT's cache, warm
        for key, extra, env, n in (("aot", ["--no-plots"], None, repeats), ("jit", ["--no-plots"], env_jit, repeats),
                                   ("aot_with_plots", [], None, max(1, repeats // 2))):
            runs = []
            for _ in range(n):
                load0 = os.getloadavg()[0]
                wall, cpu, proc = _child_run([*base, *extra, "--json"], env)
                summary = json.loads(proc.stdout)
                runs.append({"wall_s": wall, "cpu_s": cpu, "kernel": summary.get("kernel"), "load_1min": load0})
            out[key] = {"runs": runs, "wall_best_s": min(r["wall_s"] for r in runs), "wall_median_s": statistics.median(r["wall_s"] for r in runs),
                        "cpu_best_s": min(r["cpu_s"] for r in runs), "cpu_median_s": statistics.median(r["cpu_s"] for r in runs)}
    out["command"] = "swarm sim configs/sim1_natural_tracking.toml --no-plots"
    out["target"] = "< 0.5 s end to end with a warm cache"
    out["met"] = out["aot"]["wall_median_s"] < 0.5
    return out


def bench_sweeps(seeds: int, duration: float | None, configs: list[str]) -> dict:
    """A ``seeds``-seed CLI sweep of each config on every core, and Sim I on one process."""
    out: dict = {"seeds": seeds, "cores": os.cpu_count(), "configs": {}}
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [(c, "auto") for c in configs] + [("sim1_natural_tracking.toml", "1")]
        for name, workers in jobs:
            cmd = [*SWARM, "sim", str(ROOT / "configs" / name), "--seeds", f"0:{seeds}", "--no-plots", "--json", "--workers", workers,
                   "--out", f"{tmp}/{name}"]
            if duration is not None:
                cmd += ["--duration", str(duration)]
            load0 = os.getloadavg()
            wall, cpu, proc = _child_run(cmd)
            summary = json.loads(proc.stdout)
            row = {"wall_s": wall, "cpu_s": cpu, "processes": summary.get("processes"), "engine": summary.get("engine"),
                   "kernel": summary.get("kernel"), "simulator_wall_s": summary.get("wall_time_s"), "load_before": list(load0),
                   "diverged_seeds": summary.get("diverged_seeds"), "converged_0p1": summary.get("converged_0p1"),
                   "order_correct_count": summary.get("order_correct_count")}
            out["configs"][name if workers == "auto" else f"{name} --workers 1"] = row
    walls = [r["wall_s"] for k, r in out["configs"].items() if "--workers 1" not in k]
    out["worst_wall_s"] = max(walls)
    out["target"] = "< 10 s on 2 cores, using both cores"
    out["met"] = out["worst_wall_s"] < 10.0
    return out


def _cpu_run(sc: Scenario, duration: float, engine: str | None, discretisation: str | None = None) -> dict:
    c0 = time.process_time()
    res = simulate(sc, duration_s=duration, discretisation=discretisation, engine=engine, workers=1)
    cpu = time.process_time() - c0
    s0 = res.summaries[0]
    return {"duration_s": duration, "cpu_s": cpu, "wall_s": res.wall_time_s, "sim_s_per_cpu_s": duration / cpu, "engine": s0["engine"],
            "final_error_m": s0["final_error_m"]}


def bench_exact(numpy_s: float) -> dict:
    """``exact`` (joint RK4) of the 7-agent heptagon and of Sim I: compiled over the whole run, numpy
    (the only engine of ``--exact`` before) over ``numpy_s``; simulated s per CPU s of each."""
    out: dict = {}
    for key, sc in (("heptagon7", heptagon_tracking()), ("sim1", load_scenario(SIM1))):
        simulate(sc, duration_s=0.1, discretisation="exact", workers=1)  # kernel loaded
        row = {"agents": len(sc.pattern.d_star),
               "compiled": _cpu_run(sc, sc.duration_s, None, "exact"), "numpy": _cpu_run(sc, numpy_s, "numpy", "exact")}
        row["speedup"] = row["compiled"]["sim_s_per_cpu_s"] / row["numpy"]["sim_s_per_cpu_s"]
        row["numpy_full_run_s_estimate"] = sc.duration_s / row["numpy"]["sim_s_per_cpu_s"]
        out[key] = row
    out["target"] = ">= 10x faster than the numpy engine (the only --exact before)"
    out["met"] = all(r["speedup"] >= 10.0 for k, r in out.items() if isinstance(r, dict))
    return out


def bench_modes(numpy_s: float) -> dict:
    """One seed of the rotating square, Sim VI and Sim VIII's integrator baseline: compiled over the
    whole run against numpy (the only engine of rotating scenarios before) over ``numpy_s``."""
    out: dict = {}
    cases = (("square4", rotating_square()), ("sim6_ordered_rotating.toml", load_scenario(ROOT / "configs" / "sim6_ordered_rotating.toml")),
             ("sim8_integrator_baseline.toml", load_scenario(ROOT / "configs" / "sim8_integrator_baseline.toml")))
    for name, sc in cases:
        simulate(sc, duration_s=0.1, workers=1)
        row = {"compiled": _cpu_run(sc, sc.duration_s, None), "numpy": _cpu_run(sc, numpy_s, "numpy")}
        row["speedup"] = row["compiled"]["sim_s_per_cpu_s"] / row["numpy"]["sim_s_per_cpu_s"]
        out[name] = row
    return out


PARTS = ("first_call", "sim1", "sweep", "scaling", "cli", "sweeps", "exact", "modes")
DEFAULT_PARTS = PARTS


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short runs (a smoke test of the benchmark itself)")
    ap.add_argument("--out", default=str(RESULTS), help="where to write the JSON results")
    ap.add_argument("--only", default=",".join(DEFAULT_PARTS), help=f"comma list of parts to run (default all: {','.join(PARTS)})")
    args = ap.parse_args(argv)
    quick = args.quick
    parts = [x.strip() for x in args.only.split(",") if x.strip()]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        ap.error(f"--only: unknown part(s) {', '.join(unknown)}; choose from {', '.join(PARTS)}")
    out: dict = {
        "quick": quick,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "load_average_at_start": os.getloadavg(),
    }
    loads: dict[str, list[float]] = {}
    started: dict[str, str] = {}

    def mark(key: str) -> None:
        """The load average and the time (UTC) before a part."""
        loads[key] = list(os.getloadavg())
        started[key] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    dur = 1.0 if quick else 5.0
    reps = 1 if quick else 3
    if "first_call" in parts:
        print("compiled kernel: compile and cache load, in fresh processes ...", flush=True)
        mark("first_call")
        out["first_call"] = bench_first_call()
    if "sim1" in parts:
        print("Sim I single seed ...", flush=True)
        mark("sim1")
        out["sim1"] = bench_sim1(20.0 if quick else 200.0, 1 if quick else 3)
        mark("sim1_numpy")
        out["sim1_numpy"] = bench_sim1(20.0 if quick else 200.0, 1 if quick else 3, engine="numpy")
    if "sweep" in parts:
        print("Sim I 50-seed sweep ...", flush=True)
        mark("sweep")
        out["sweep"] = bench_sweep(5 if quick else 50, 20.0 if quick else None)
    if "scaling" in parts:
        print("range-graph scaling ...", flush=True)
        sizes = [5, 50, 100, 250, 500, 1000]
        mark("scaling_every_step")
        out["scaling_every_step"] = bench_scaling(sizes, dur, 0.0, reps)
        mark("scaling_update_0p1s")
        out["scaling_update_0p1s"] = bench_scaling(sizes, dur, 0.1, reps)
        out["linear_every_step"] = linear_verdict(out["scaling_every_step"])
        out["linear_update_0p1s"] = linear_verdict(out["scaling_update_0p1s"])
    if "cli" in parts:
        print("swarm sim end to end ...", flush=True)
        mark("cli")
        out["cli"] = bench_cli(2 if quick else 5)
    if "sweeps" in parts:
        print("50-seed sweeps of every thesis config ...", flush=True)
        mark("sweeps")
        out["sweeps"] = bench_sweeps(4 if quick else 50, 10.0 if quick else None, THESIS[:2] if quick else THESIS)
    if "exact" in parts:
        print("--exact ...", flush=True)
        mark("exact")
        out["exact"] = bench_exact(1.0 if quick else 5.0)
    if "modes" in parts:
        print("rotating and the integrator baseline, one seed ...", flush=True)
        mark("modes")
        out["modes"] = bench_modes(2.0 if quick else 20.0)
    out["load_average_before_part"] = loads
    out["load_average_at_end"] = os.getloadavg()
    previous = json.loads(Path(args.out).read_text()) if Path(args.out).exists() else {}
    out["part_started_at_utc"] = started
    if isinstance(previous, dict) and set(parts) != set(PARTS):  # a partial run keeps the other parts' results (and their loads)
        for key in previous:
            out.setdefault(key, previous[key])
        for key, value in previous.get("load_average_before_part", {}).items():
            loads.setdefault(key, value)
        for key, value in previous.get("part_started_at_utc", {}).items():
            started.setdefault(key, value)
    Path(args.out).write_text(json.dumps(out, indent=2))

    def load(key: str) -> str:
        return load_str(loads[key]) if key in loads else "not recorded"

    print()
    print(f"load average at start {load_str(out['load_average_at_start'])}, at end {load_str(out['load_average_at_end'])}")
    if "first_call" in out:
        fc = out["first_call"]
        print(
            f"compiled kernel, once per process: compile into an empty cache {fc['compile_s']:.2f} s, "
            f"load from the cache {fc['cache_load_s']:.2f} s (importing swarm + numba {fc['cached']['import_s']:.2f} s)"
            f"  [load {load('first_call')}]"
        )
    for key in ("sim1", "sim1_numpy"):
        if key not in out:
            continue
        s = out[key]
        print(
            f"Sim I, {s['duration_s']:.0f} s, 1 seed, distributed, engine {s['engine_requested']} ({s['engine']}): "
            f"best {s['sim_s_per_wall_s_best']:.1f}x, median {s['sim_s_per_wall_s_median']:.1f}x real time "
            f"(walls {', '.join(f'{w:.3f}' for w in s['wall_s'])} s)  target >= 100x: {'met' if s['met'] else 'NOT met'}"
            f"  [load {load(key)}]"
        )
    if "sweep" in out:
        sw = out["sweep"]
        print(
            f"Sim I sweep of {sw['seeds']} seeds ({sw['duration_s']:.0f} s), engine {sw['engine']}: API {sw['api_wall_s']:.1f} s, "
            f"CLI {sw['cli_wall_s']:.1f} s (numpy engine, API: {sw['api_numpy_engine_wall_s']:.1f} s)"
            f"  target < 60 s: {'met' if sw['met'] else 'NOT met'}; {sw['settled_below_0p1']}/{sw['seeds']} settled below 0.1 m"
            f"  [load {load('sweep')}]"
        )
    for key, verdict in (("scaling_every_step", "linear_every_step"), ("scaling_update_0p1s", "linear_update_0p1s")):
        if key not in out:
            continue
        print(
            f"\nrange graph, graph update every {out[key][0]['graph_update_every_s']} s (0 = every step), {dur} s simulated, "
            f"best of {reps}  [load {load(key)}]:"
        )
        print(f"{'agents':>7} {'wall s':>8} {'agent-steps/s':>14} {'mean nbrs':>10} {'agent·nbr-steps/s':>18}")
        for r in out[key]:
            if "failed" in r:
                print(f"{r['agents']:>7}  FAILED: {r['failed']}")
                continue
            print(
                f"{r['agents']:>7} {r['wall_s']:>8.2f} {r['agent_steps_per_s']:>14.0f} {r['mean_neighbours']:>10.2f} "
                f"{r['agent_neighbour_steps_per_s']:>18.0f}"
            )
        v = out[verdict]
        print(
            f"  at most linear in agents x neighbours (no size > 1.5x slower per agent-neighbour-step than a smaller one, "
            f"N = {v['agents_considered']}): {v['linear']} (worst slowdown {v['worst_slowdown_vs_smaller_n']:.2f}); "
            f"failed sizes: {v['agents_failed']}"
        )
    if "cli" in parts:
        c = out["cli"]
        for key in ("aot", "jit", "aot_with_plots"):
            r = c[key]
            loads_1 = ", ".join(f"{x['load_1min']:.1f}" for x in r["runs"])
            print(f"swarm sim Sim I end to end, {key}: wall best {r['wall_best_s']:.3f} / median {r['wall_median_s']:.3f} s, "
                  f"CPU best {r['cpu_best_s']:.3f} / median {r['cpu_median_s']:.3f} s  (1-min load {loads_1})")
        print(f"  target < 0.5 s (no plots, ahead-of-time kernel): {'met' if c['met'] else 'NOT met'}  [load {load('cli')}]")
    if "sweeps" in parts:
        sw = out["sweeps"]
        print(f"\n{sw['seeds']}-seed CLI sweeps  [load {load('sweeps')}]:")
        for name, r in sw["configs"].items():
            print(f"  {name:45s} wall {r['wall_s']:6.2f} s  CPU {r['cpu_s']:6.2f} s  processes {r['processes']}  "
                  f"({r['engine']}, {r['kernel']})  load {r['load_before'][0]:.1f}")
        print(f"  worst {sw['worst_wall_s']:.2f} s; target < 10 s: {'met' if sw['met'] else 'NOT met'}")
    if "exact" in parts:
        for key in ("heptagon7", "sim1"):
            e = out["exact"][key]
            print(f"\n--exact {key} ({e['agents']} agents): compiled {e['compiled']['sim_s_per_cpu_s']:.1f} sim s per CPU s "
                  f"({e['compiled']['cpu_s']:.2f} s for {e['compiled']['duration_s']:.0f} s), numpy {e['numpy']['sim_s_per_cpu_s']:.3f} "
                  f"({e['numpy']['cpu_s']:.2f} s for {e['numpy']['duration_s']:.0f} s, ~{e['numpy_full_run_s_estimate']:.0f} s for the "
                  f"whole run): {e['speedup']:.0f}x  [load {load('exact')}]")
        print(f"  target >= 10x: {'met' if out['exact']['met'] else 'NOT met'}")
    if "modes" in parts:
        for name, r in out["modes"].items():
            print(f"{name}: compiled {r['compiled']['sim_s_per_cpu_s']:.0f} sim s per CPU s, numpy {r['numpy']['sim_s_per_cpu_s']:.1f}: "
                  f"{r['speedup']:.0f}x  [load {load('modes')}]")
    print(f"\nwrote {args.out}")
    return 0


def load_str(avg: tuple[float, ...] | list[float]) -> str:
    return " ".join(f"{x:.2f}" for x in avg)


if __name__ == "__main__":
    sys.exit(main())
