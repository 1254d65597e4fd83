"""Issue 13's acceptance numbers for the collision safety filter: ``python benchmarks/safety.py [--only PARTS] [--seeds N] [--configs NAMES]``.

Prints a table and writes ``benchmarks/results_safety.json`` (with the load average before each part).
Every sweep is one batched :func:`swarm.run.simulate` call on the default engine (compiled for
tracking), the filter on with ``radius_m = 0.4`` and otherwise its defaults, against the same seeds
with the filter off, i.e. what

    swarm sim CONFIG --seeds 0:50 --duration 260 --set safety.enabled=true --set safety.radius_m=0.4

reports (``--duration 260``; Sim IV keeps its own 200 s, beyond which its desired velocity vanishes
and the config is refused without a practical W):

* ``tracking``: Sims I-IV and configs/range20.toml. Per config: the worst closest approach of any pair
  over the seeds (every tick and recorded instant), the seeds below 2R, whether every command of
  every seed stayed in the box, seeds settled below 0.1 m (filter on / off), median settle time
  (on / off; a seed that never settles counts as +inf), their ratio, and the filter's status counts.
* ``rotating``: Sim VI, both Sim VII sets, the Fig. 4.3 trap (numpy engine, their own seed and
  duration): the final order, right or not, the closest approach, with the filter on and off.
* ``cost``: Sim I (seed 1, 200 s) on the compiled engine, filter on and off, 3 warm runs each:
  simulated seconds per wall second (``sim_seconds_per_wall_second`` of summary.json).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time
from pathlib import Path

from swarm.config import load_scenario_with
from swarm.run import aggregate, simulate

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
RESULTS = ROOT / "benchmarks" / "results_safety.json"
ON = ["safety.enabled=true", "safety.radius_m=0.4"]
OFF = ["safety.enabled=false"]
TRACKING = [("sim1_natural_tracking.toml", 260.0), ("sim2_fixed_orientation.toml", 260.0), ("sim3_predefined_orientation.toml", 260.0),
            ("sim4_affine.toml", None), ("range20.toml", 260.0)]
ROTATING = ["sim6_ordered_rotating.toml", "sim7_set1.toml", "sim7_set2.toml", "fig4_3_trap.toml"]


def load_average() -> float:
    return os.getloadavg()[0]


def sweep(name: str, overrides: list[str], seeds: list[int], duration: float | None) -> tuple[dict, float]:
    sc, _ = load_scenario_with(CONFIGS / name, overrides)
    t0 = time.perf_counter()
    result = simulate(sc, seeds=seeds, duration_s=duration)
    return aggregate(result) if len(seeds) > 1 else result.summaries[0], time.perf_counter() - t0


def settle_list(summary: dict) -> list[float]:
    per = summary.get("per_seed") or [summary]
    return [x["settle_time_0p1_s"] if x["settle_time_0p1_s"] is not None else math.inf for x in per]


def tracking(seeds: list[int], only: set[str] | None = None) -> list[dict]:
    rows = []
    for name, duration in TRACKING:
        if only is not None and name.removesuffix(".toml") not in only:
            continue
        load = load_average()
        on, wall_on = sweep(name, ON, seeds, duration)
        off, wall_off = sweep(name, OFF, seeds, duration)
        s_on, s_off = settle_list(on), settle_list(off)
        horizon = duration if duration is not None else on["duration_s"]
        med_on, med_off = statistics.median(s_on), statistics.median(s_off)
        g = on["safety"]
        below = sum(1 for x in g["per_seed"] if x["min_pair_distance_m"] is None or x["min_pair_distance_m"] < g["safety_distance_m"])
        rows.append({
            "config": name, "seeds": len(seeds), "duration_s": horizon, "load_average": load,
            "min_pair_distance_m": g["min_pair_distance_m"], "min_pair_seed": g["min_pair_seed"], "min_pair": g["min_pair"],
            "min_pair_source": g["min_pair_source"], "seeds_below_2R": below,
            "min_pair_distance_off_m": off["safety"]["min_pair_distance_m"],
            "bounds_respected": bool(on["bounds_respected"]), "diverged_seeds": on["diverged_seeds"],
            "settled_on": sum(1 for x in s_on if x <= horizon), "settled_off": sum(1 for x in s_off if x <= horizon),
            "median_settle_on_s": med_on if math.isfinite(med_on) else None, "median_settle_off_s": med_off if math.isfinite(med_off) else None,
            "median_ratio": med_on / med_off if math.isfinite(med_on) and math.isfinite(med_off) else None,
            "changed_steps": g["changed_steps"], "infeasible_steps": g["infeasible_steps"], "deadlock_break_steps": g["deadlock_break_steps"],
            "filtered_steps": g["filtered_steps"], "unsettled_seeds_on": [x["seed"] for x in on["per_seed"] if x["settle_time_0p1_s"] is None],
            "wall_s_on": wall_on, "wall_s_off": wall_off,
        })
        print_tracking(rows[-1:])
    return rows


def rotating() -> list[dict]:
    rows = []
    for name in ROTATING:
        load = load_average()
        row: dict[str, object] = {"config": name, "load_average": load}
        for tag, overrides in (("on", ON), ("off", OFF)):
            sc, _ = load_scenario_with(CONFIGS / name, overrides)
            res = simulate(sc)
            s = res.summaries[0]
            row[tag] = {"order": s["order"], "desired_order": s["desired_order"], "order_correct": s["order_correct"],
                        "settle_time_0p1_s": s["settle_time_0p1_s"], "min_pair_distance_m": s["safety"]["min_pair_distance_m"],
                        "changed_steps": s["safety"]["changed_steps"], "infeasible_steps": s["safety"]["infeasible_steps"],
                        "deadlock_break_steps": s["safety"]["deadlock_break_steps"], "bounds_respected": s["bounds_respected"],
                        "wall_s": res.wall_time_s}
        rows.append(row)
        print_rotating(rows[-1:])
    return rows


def cost(repeats: int = 3) -> dict:
    out: dict[str, object] = {}
    for tag, overrides in (("on", ON), ("off", OFF)):
        sc, _ = load_scenario_with(CONFIGS / "sim1_natural_tracking.toml", overrides)
        simulate(sc, duration_s=5.0)  # compile or load the kernel first
        rates, loads = [], []
        for _ in range(repeats):
            loads.append(load_average())
            s = simulate(sc).summaries[0]
            assert s["engine"] == "compiled"
            rates.append(s["sim_seconds_per_wall_second"])
        out[tag] = {"sim_seconds_per_wall_second": rates, "best": max(rates), "median": statistics.median(rates), "load_average": loads}
    print(f"cost: Sim I, seed 1, 200 s, compiled engine: filter on {out['on']['median']:.0f}x real time (best {out['on']['best']:.0f}x), "
          f"off {out['off']['median']:.0f}x (best {out['off']['best']:.0f}x); load average {out['on']['load_average']}")
    return out


def _f(x: object, fmt: str = ".3f") -> str:
    return "-" if x is None else format(x, fmt) if isinstance(x, float) and math.isfinite(x) else str(x)


def print_tracking(rows: list[dict]) -> None:
    for r in rows:
        print(f"{r['config']:<34} seeds {r['seeds']:>3}  min pair {_f(r['min_pair_distance_m'])} m (off {_f(r['min_pair_distance_off_m'])}), "
              f"below 2R {r['seeds_below_2R']}, bounds {r['bounds_respected']}, settled by {r['duration_s']:.0f} s {r['settled_on']}/{r['seeds']} "
              f"(off {r['settled_off']}), median {_f(r['median_settle_on_s'], '.1f')} s (off {_f(r['median_settle_off_s'], '.1f')}) "
              f"ratio {_f(r['median_ratio'])}; changed {r['changed_steps']}, infeasible {r['infeasible_steps']}, "
              f"deadlock {r['deadlock_break_steps']}; load {r['load_average']:.1f}", flush=True)


def print_rotating(rows: list[dict]) -> None:
    for r in rows:
        on, off = r["on"], r["off"]
        print(f"{r['config']:<22} on: order {on['order']} correct {on['order_correct']}, min pair {_f(on['min_pair_distance_m'])} m, "
              f"settle {_f(on['settle_time_0p1_s'], '.1f')} s, changed {on['changed_steps']}, infeasible {on['infeasible_steps']} | "
              f"off: correct {off['order_correct']}, min pair {_f(off['min_pair_distance_m'])} m, settle {_f(off['settle_time_0p1_s'], '.1f')} s",
              flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--only", default="tracking,rotating,cost", help="comma list of tracking, rotating, cost")
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--configs", default=None, help="tracking part: comma list of config names (e.g. range20), default all")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra override for the filter-on runs (repeatable)")
    ap.add_argument("--out", type=Path, default=RESULTS, help="results file (default benchmarks/results_safety.json)")
    args = ap.parse_args()
    parts = set(args.only.split(","))
    ON.extend(args.set)
    results: dict[str, object] = json.loads(args.out.read_text()) if args.out.exists() else {}
    results["filter_overrides"] = list(ON)
    results["machine"] = {"python": platform.python_version(), "cpus": os.cpu_count()}
    if "tracking" in parts:
        only = set(args.configs.split(",")) if args.configs else None
        rows = tracking(list(range(args.seeds)), only)
        if only is not None:  # keep the other configs' rows from the last full run
            kept = [r for r in results.get("tracking", []) if r["config"].removesuffix(".toml") not in only]
            rows = sorted(kept + rows, key=lambda r: [n for n, _ in TRACKING].index(r["config"]))
        results["tracking"] = rows
    if "rotating" in parts:
        results["rotating"] = rotating()
    if "cost" in parts:
        results["cost"] = cost()
    args.out.write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()
