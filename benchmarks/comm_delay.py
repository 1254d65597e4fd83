"""The delay bound of a scenario's gains, in ``swarm sim`` (``[sim.comm]``, swarm.sim.comm; issue 16).

For each agent-to-agent delay τ (the other streams at τ/2, as through the radio links of
docs/network.md: two crossings for a state, one for the reference, the sensing and the command),
run the scenario on the numpy engine with the delivery model and report when it settles below
0.5 m against the undelayed run's settle time. ``--set`` items go to every run (``[runtime.delay]``
candidates, jitter, loss). Deterministic: the draws are the scenario seed's.

    python benchmarks/comm_delay.py configs/sim1_natural_tracking.toml --delays 0,0.1,0.2,0.3 \\
        [--set sim.comm.jitter_s=0.04 --set sim.comm.loss=0.2] [--set runtime.delay.feedforward=0.5] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from swarm.config import load_scenario_with
from swarm.run import simulate


def one(config: str, overrides: list[str]) -> dict:
    sc, _ = load_scenario_with(config, ['engine="numpy"', *overrides])
    t0 = time.perf_counter()
    s = simulate(sc, workers=1).summaries[0]
    comm = s.get("comm") or {}
    return {"overrides": overrides, "settle_time_0p5_s": s["settle_time_0p5_s"], "final_error_m": s["final_error_m"],
            "diverged": s["diverged"], "bounds_respected": s["bounds_respected"], "age_at_use_p50_s": comm.get("age_at_use_p50_s"),
            "states_lost": comm.get("states_lost"), "states_sent": comm.get("states_sent"), "wall_s": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config")
    ap.add_argument("--delays", default="0,0.1,0.2,0.3", help="agent-to-agent delays τ, s (comma list)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", help="also write the rows here")
    args = ap.parse_args(argv)
    rows = [one(args.config, [x for x in args.set if not x.startswith("sim.comm.")])]  # undelayed: the reference settle time
    base = rows[0]["settle_time_0p5_s"]
    print(f"undelayed: settle {base} s, final {rows[0]['final_error_m']:.3f} m", flush=True)
    for tau in (float(x) for x in args.delays.split(",")):
        half = tau / 2.0
        over = [f"sim.comm.delay_s={tau}", f"sim.comm.reference_delay_s={half}", f"sim.comm.sensing_delay_s={half}",
                f"sim.comm.command_delay_s={half}", "sim.comm.on=true", *args.set]
        r = one(args.config, over)
        r["tau_s"] = tau
        settle = r["settle_time_0p5_s"]
        r["ratio"] = settle / base if settle is not None and base else None
        rows.append(r)
        ratio = "-" if r["ratio"] is None else f"{r['ratio']:.3f}"
        print(f"τ = {tau:.3f} s: settle {settle} s (×{ratio}), final {r['final_error_m']:.3f} m, diverged {r['diverged']}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
