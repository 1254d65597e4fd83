"""In-process simulator benchmarks: ``python benchmarks/run.py [--quick]``.

Prints a table and writes ``benchmarks/results.json``:

* Sim I (5 agents, 200 s, one seed, distributed mode), 3 runs: simulated seconds per wall second.
* A 50-seed sweep of Sim I: one batched :func:`swarm.run.simulate` call, and the CLI equivalent
  ``swarm sim configs/sim1_natural_tracking.toml --seeds 0:50 --no-plots``.
* Agent-steps per second for 5, 50, 500 and 1000 agents on a range graph (a synthetic circle pattern,
  ~4-8 neighbours each, max_neighbours 8, agent 1 pinned): is the cost linear in agents × neighbours?
"""

from __future__ import annotations

import argparse
import json
import os
import platform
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


def bench_sim1(duration: float, repeats: int) -> dict:
    sc = load_scenario(SIM1)
    simulate(sc, duration_s=5.0)  # warm-up (imports, compiled formulas)
    walls = []
    for _ in range(repeats):
        res = simulate(sc, duration_s=duration)
        walls.append(res.wall_time_s)
    rates = [duration / w for w in walls]
    return {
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
        "duration_s": res.setup.duration,
        "api_wall_s": api_wall,
        "api_simulator_wall_s": res.wall_time_s,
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
        except ImportError as exc:  # swarm/sim/graphs.py needs scipy (cKDTree) above 256 agents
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short runs (a smoke test of the benchmark itself)")
    ap.add_argument("--out", default=str(RESULTS), help="where to write the JSON results")
    args = ap.parse_args(argv)
    quick = args.quick
    out: dict = {
        "quick": quick,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "load_average_at_start": os.getloadavg(),
    }
    print("Sim I single seed ...", flush=True)
    out["sim1"] = bench_sim1(20.0 if quick else 200.0, 1 if quick else 3)
    print("Sim I 50-seed sweep ...", flush=True)
    out["sweep"] = bench_sweep(5 if quick else 50, 20.0 if quick else None)
    print("range-graph scaling ...", flush=True)
    sizes = [5, 50, 100, 250, 500, 1000]
    dur = 1.0 if quick else 5.0
    reps = 1 if quick else 3
    out["scaling_every_step"] = bench_scaling(sizes, dur, 0.0, reps)
    out["scaling_update_0p1s"] = bench_scaling(sizes, dur, 0.1, reps)
    out["linear_every_step"] = linear_verdict(out["scaling_every_step"])
    out["linear_update_0p1s"] = linear_verdict(out["scaling_update_0p1s"])
    out["load_average_at_end"] = os.getloadavg()
    Path(args.out).write_text(json.dumps(out, indent=2))

    s1, sw = out["sim1"], out["sweep"]
    print()
    print(
        f"Sim I, {s1['duration_s']:.0f} s, 1 seed, distributed: best {s1['sim_s_per_wall_s_best']:.1f}x, "
        f"median {s1['sim_s_per_wall_s_median']:.1f}x real time (walls {', '.join(f'{w:.2f}' for w in s1['wall_s'])} s)"
        f"  target >= 100x: {'met' if s1['met'] else 'NOT met'}"
    )
    print(
        f"Sim I sweep of {sw['seeds']} seeds ({sw['duration_s']:.0f} s): API {sw['api_wall_s']:.1f} s, CLI {sw['cli_wall_s']:.1f} s"
        f"  target < 60 s: {'met' if sw['met'] else 'NOT met'}; {sw['settled_below_0p1']}/{sw['seeds']} settled below 0.1 m"
    )
    for key, verdict in (("scaling_every_step", "linear_every_step"), ("scaling_update_0p1s", "linear_update_0p1s")):
        print(f"\nrange graph, graph update every {out[key][0]['graph_update_every_s']} s (0 = every step), {dur} s simulated, best of {reps}:")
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
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
