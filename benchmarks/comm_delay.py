"""The delay bound of a scenario's gains, in ``swarm sim`` (``[sim.comm]``, swarm.sim.comm; issue 16).

For each agent-to-agent delay τ (the other streams at τ/2, as through the radio links of
docs/network.md: two crossings for a state, one for the reference, the sensing and the command),
run the scenario on the numpy engine with the delivery model and report when it settles below
0.5 m against the undelayed run's settle time. ``benchmarks/network.py sweep --engine sim`` uses
:func:`radio_overrides`, :func:`one` and :func:`status` over a delay × loss grid. ``--set`` items go to every run (``[runtime.delay]``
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


def radio_overrides(delay_s: float, jitter_s: float = 0.0, loss: float = 0.0) -> list[str]:
    """``[sim.comm]`` for radio links of ``delay_s`` ± ``jitter_s`` and ``loss`` per crossing, as in the
    real-time runs (docs/network.md): a neighbour state crosses two links (2·delay, ±2·jitter, lost
    with 1 − (1 − loss)²), the reference's state, the sensing and the command one (delay; the same
    ±2·jitter, the model's one jitter for every stream, so pessimistic for them; loss)."""
    over = [f"sim.comm.delay_s={2.0 * delay_s:.12g}", f"sim.comm.reference_delay_s={delay_s:.12g}", f"sim.comm.sensing_delay_s={delay_s:.12g}",
            f"sim.comm.command_delay_s={delay_s:.12g}", "sim.comm.on=true"]
    if jitter_s > 0.0:
        over.append(f"sim.comm.jitter_s={2.0 * jitter_s:.12g}")
    if loss > 0.0:
        over += [f"sim.comm.loss={loss:.12g}", f"sim.comm.state_loss={1.0 - (1.0 - loss) ** 2:.12g}"]
    return over


def status(summary: dict) -> str:
    """What a run did, in the order that matters: ``"diverged"`` (a state non-finite or beyond the
    magnitude limits), ``"non-finite"`` (the final error), ``"not settled"`` (not below 0.5 m to the
    end), else ``"settled"``. Never "settled" for a diverged or non-finite run."""
    if summary["diverged"]:
        return "diverged"
    if summary["final_error_m"] is None:
        return "non-finite"
    if summary["settle_time_0p5_s"] is None:
        return "not settled"
    return "settled"


def one(config: str, overrides: list[str]) -> dict:
    """One numpy-engine run of ``config`` with ``overrides``: the settle times, final error, divergence,
    bounds, holding and the delivery's counters (:func:`status` says which it was)."""
    sc, _ = load_scenario_with(config, ['engine="numpy"', *overrides])
    t0 = time.perf_counter()
    res = simulate(sc, workers=1)
    s = res.summaries[0]
    comm = s.get("comm") or {}
    held = s["hold_agent_records"] / max(1, res.record.holding[:, 0].size)
    return {"overrides": overrides, "duration_s": s["duration_s"], "status": status(s), "settle_time_0p5_s": s["settle_time_0p5_s"],
            "settle_time_0p1_s": s["settle_time_0p1_s"], "final_error_m": s["final_error_m"], "diverged": s["diverged"],
            "divergence": s["divergence"][:3], "bounds_respected": s["bounds_respected"], "holding_fraction": round(held, 4),
            "age_at_use_p50_s": comm.get("age_at_use_p50_s"), "age_at_use_p99_s": comm.get("age_at_use_p99_s"),
            "states_lost": comm.get("states_lost"), "states_sent": comm.get("states_sent"), "wall_s": round(time.perf_counter() - t0, 2)}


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
        r = one(args.config, [*radio_overrides(tau / 2.0), *args.set])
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
