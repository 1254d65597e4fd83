"""The collision filter in whole simulated runs (issue 13): crossing rovers collide without it and keep
their bodies apart with it, summary.json's ``safety`` entry is what the run did, sweeps aggregate it,
and the filter off leaves a run exactly as it was."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sim_helpers import load

from swarm.config import build_setup
from swarm.core import laws
from swarm.run import simulate, write_run_dir
from swarm.sim.simulator import Simulator


def closest_pairs_of(rec) -> np.ndarray:
    """The smallest centre distance at every recorded instant, per seed (T, S), by brute force."""
    z = rec.r[..., 0] + 1j * rec.r[..., 1]
    n = z.shape[-1]
    return np.min([np.abs(z[..., a] - z[..., b]) for a in range(n) for b in range(a)], axis=0)


@pytest.fixture(scope="module")
def crossing():
    return {on: simulate(load("crossing.toml", (f"safety.enabled={'true' if on else 'false'}",))) for on in (True, False)}


def test_crossing_rovers_collide_without_the_filter_and_keep_2r_with_it(crossing):
    off, on = crossing[False].summaries[0], crossing[True].summaries[0]
    assert off["safety"]["min_pair_distance_m"] < 0.1  # eight paths through the centre: the bodies overlap
    assert off["settle_time_0p1_s"] is not None  # ... and the formation is reached, through each other
    g = on["safety"]
    assert g["enabled"] and g["safety_distance_m"] == 0.8
    assert g["min_pair_distance_m"] >= 0.8, g  # with the filter the centres stay ≥ 2R apart at every tick
    assert g["min_pair_distance_m"] >= g["keep_out_distance_m"] - 2 * g["lookahead_m"] - g["margin_m"]  # (S8): ≥ 2R + m − m
    assert on["settle_time_0p1_s"] is not None, on["final_error_m"]  # and they still get there, by the right-hand rule
    assert on["bounds_respected"] and g["infeasible_steps"] == 0
    assert g["changed_steps"] > 500 and g["deadlock_break_steps"] > 0


def test_the_safety_summary_is_what_the_run_did(crossing):
    res = crossing[True]
    rec, g = res.record, res.summaries[0]["safety"]
    recorded = closest_pairs_of(rec)[:, 0]
    assert g["min_pair_distance_recorded_m"] == pytest.approx(recorded.min(), abs=1e-12)
    assert g["min_pair_recorded_t_s"] == pytest.approx(rec.t[int(np.argmin(recorded))])
    assert g["min_pair_source"] == "every tick (compiled engine) and recorded instants"
    assert g["min_pair_distance_ticks_m"] <= g["min_pair_distance_recorded_m"] + 1e-12  # the ticks include the recorded ones
    assert g["min_pair_distance_m"] == min(g["min_pair_distance_ticks_m"], g["min_pair_distance_recorded_m"])
    a, b = g["min_pair"]
    assert 1 <= a < b <= 8
    steps = round(res.setup.duration / res.setup.dt)
    assert g["filtered_steps"] == steps * 8  # every agent, every tick
    assert g["changed_steps"] == g["modified_steps"] + g["infeasible_steps"] + g["deadlock_break_steps"]
    assert g["kept_safety_distance"] is True


def test_sweeps_aggregate_the_worst_approach_and_the_sums(tmp_path):
    sc = load("sim1_natural_tracking.toml", ("safety.enabled=true", "safety.radius_m=0.4"))
    res = simulate(sc, seeds=[3, 4, 5], duration_s=25.0)
    summary = write_run_dir(tmp_path / "run", res, "", [], plots=True)
    g = summary["safety"]
    per = [s["safety"] for s in res.summaries]
    worst = min(range(3), key=lambda i: per[i]["min_pair_distance_m"])
    assert g["min_pair_distance_m"] == per[worst]["min_pair_distance_m"] and g["min_pair_seed"] == [3, 4, 5][worst]
    for key in ("filtered_steps", "changed_steps", "modified_steps", "infeasible_steps", "deadlock_break_steps"):
        assert g[key] == sum(p[key] for p in per), key
    assert [x["seed"] for x in g["per_seed"]] == [3, 4, 5]
    assert g["kept_safety_distance_seeds"] == sum(1 for p in per if p["kept_safety_distance"])
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["safety"] == json.loads(json.dumps(g))
    assert (tmp_path / "run" / "safety.png").is_file()


def test_the_filter_off_leaves_the_laws_as_they_were():
    """``guard`` None, or given but off: the same Update, bit for bit (thesis configs reproduce exactly)."""
    sc = load("sim1_natural_tracking.toml")
    setup, _ = build_setup(sc, seeds=[1, 2], duration_s=3.0, engine="numpy")
    recs = []
    original = laws.agent_update
    for strip in (False, True):
        def no_guard(p, own, s, nbr, split, guard=None, strip=strip):
            return original(p, own, s, nbr, split, None if strip else guard)

        laws.agent_update = no_guard
        try:
            recs.append(Simulator(setup).run())
        finally:
            laws.agent_update = original
    for name in ("r", "psi", "v", "omega"):
        assert np.array_equal(getattr(recs[0], name), getattr(recs[1], name)), name
    assert not recs[0].safety_counts.any()


PLAIN = ("safety.lookahead_m=0.2", "safety.formation_frame=false", "safety.deadlock_cone_rad=0", "safety.commit_s=0",
         "safety.commit_side_rad=0", "safety.commit_speed_m_s=0.5", "safety.yield_speed_m_s=0", "safety.yield_reach_m=0.2",
         "safety.yield_error_m=0.3", "safety.yield_turn_rad=0")
"""The [safety] table's defaults before 18 Dec (l = 0.2 m, every deadlock mechanism off): the tests of each
mechanism below switch it on over these, as they were measured."""
RANGE20_BOTH = (*PLAIN, "safety.formation_frame=true", "safety.deadlock_cone_rad=0.5")


def test_range20_seed_29s_head_on_pair_is_not_locked_with_the_memory():
    """range20 seed 29 (compiled engine): agents 5 and 14 (indices) meet at t ≈ 5 s, each one's slot
    beyond the other. With (S4') and the cone they lock on each other, ~1 m apart, and are dragged off
    the ring (24 m and 20 m from their slots at t = 30 s; the full run then diverges). With the memory
    (S9) both commit, turn round each other the same way, and head for their slots."""
    out = {}
    for tag, extra in (("locked", ()), ("commit", ("safety.commit_s=4",))):
        res = simulate(load("range20.toml", (*RANGE20_BOTH, *extra)), seeds=[29], duration_s=30.0)
        assert res.summaries[0]["engine"] == "compiled"
        r = res.record.r[-1, 0]
        err = np.hypot(*np.moveaxis(r - res.targets[-1, 0], -1, 0))
        gap = float(np.hypot(*(r[5] - r[14])))
        out[tag] = (err[[5, 14]], gap, res.summaries[0]["safety"])
    (err_l, gap_l, _), (err_c, gap_c, g) = out["locked"], out["commit"]
    assert err_l.min() > 15.0 and gap_l < 1.5  # locked together, far from the ring
    assert err_c.max() < 6.0 and gap_c > 5.0  # apart, each near its own slot
    assert g["min_pair_distance_m"] >= 0.8


RANGE20_COMMIT = (*RANGE20_BOTH, "safety.commit_s=4", "safety.commit_side_rad=0.5")
RANGE20_ROOM = (*RANGE20_COMMIT, "safety.yield_speed_m_s=0.3", "safety.yield_reach_m=0.4", "safety.yield_error_m=0.5",
                "safety.yield_turn_rad=1.2")


@pytest.mark.slow
def test_range20_seed_40s_intruder_gets_through_when_the_ring_makes_room():
    """range20 seed 40 (compiled engine): agent 7 (index) ends up outside the settled ring, against
    agent 13, with its slot straight across the ring; the gaps to 12 and 14 leave its look-ahead point
    no slack to D. With (S4'), the cone and the memory (S9) it is still about 14 m from its slot at
    240 s; when the settled agents make room (S10) it passes and the seed settles (measured at 220.8 s)."""
    out = {}
    for tag, extra in (("stuck", RANGE20_COMMIT), ("room", RANGE20_ROOM)):
        res = simulate(load("range20.toml", extra), seeds=[40], duration_s=240.0)
        assert res.summaries[0]["engine"] == "compiled"
        r = res.record.r[-1, 0]
        out[tag] = (np.hypot(*np.moveaxis(r - res.targets[-1, 0], -1, 0)), res.summaries[0])
    (err_s, _), (err_r, s_r) = out["stuck"], out["room"]
    assert err_s[7] > 10.0
    assert err_r.max() < 0.1 and s_r["settle_time_0p1_s"] is not None
    assert s_r["safety"]["min_pair_distance_m"] >= 0.8 and s_r["bounds_respected"] and not s_r["diverged"]


@pytest.mark.slow
def test_range20_hard_seeds_settle_with_the_tables_defaults():
    """The [safety] table's defaults (docs/safety.md, "Defaults"), nothing set but the filter on: range20's
    seeds 29 (the head-on pair above), 40 (the intruder above) and 14 (a head-on pair nose to nose at t ≈ 4 s,
    dragged off the ring and diverging at 19 s with l = 0.08 m, or with θ_y = 1.0) settle below 0.1 m by 260 s,
    every pair ≥ 2R apart, in the box. With the defaults before 18 Dec (PLAIN) 40 did not settle (29 did, at 208.7 s)."""
    res = simulate(load("range20.toml", ()), seeds=[14, 29, 40], duration_s=260.0)
    for s in res.summaries:
        assert s["engine"] == "compiled" and s["safety"]["enabled"]
        assert s["settle_time_0p1_s"] is not None, s["seed"]
        assert s["bounds_respected"] and not s["diverged"], s["seed"]
        assert s["safety"]["min_pair_distance_m"] >= 0.8, s["seed"]
    old = simulate(load("range20.toml", PLAIN), seeds=[40], duration_s=260.0).summaries[0]
    assert old["settle_time_0p1_s"] is None and not old["diverged"]
