"""`swarm run --clock lockstep` reproduces `swarm sim` (same config, same seed)."""

from __future__ import annotations

import numpy as np
import pytest
from process_helpers import CONFIGS, run_ok, summary, swarm, trajectories

pytestmark = pytest.mark.processes

# (config, duration_s): Sim I settles at ~128 s (0.5 m) / ~137 s (0.1 m), so it needs 150 s to compare
# settling times; Sim VI settles at ~32 s. Lockstep runs ~1-1.5 simulated s per wall s on 2 cores.
CASES = [("sim1_natural_tracking.toml", 150.0), ("sim6_ordered_rotating.toml", 45.0)]


@pytest.mark.parametrize(("config", "duration"), CASES, ids=["sim1", "sim6"])
def test_lockstep_run_matches_simulator(tmp_path, config, duration):
    cfg = str(CONFIGS / config)
    sim_out, run_out = tmp_path / "sim", tmp_path / "run"
    run_ok(swarm("sim", cfg, "--duration", str(duration), "--out", str(sim_out), "--no-plots"), 120)
    run_ok(swarm("run", cfg, "--clock", "lockstep", "--duration", str(duration), "--out", str(run_out), "--json"), 900)
    a, b = trajectories(run_out), trajectories(sim_out)
    assert a["r"].shape == b["r"].shape
    final_gap = np.abs(a["r"][-1] - b["r"][-1]).max()
    # every agent ends within 0.05 m of where the simulator puts it
    assert np.linalg.norm(a["r"][-1] - b["r"][-1], axis=-1).max() < 0.05, final_gap
    s_run, s_sim = summary(run_out), summary(sim_out)
    for key in ("settle_time_0p5_s", "settle_time_0p1_s"):
        assert s_sim[key] is not None, f"the simulator does not settle ({key}) within {duration} s"
        assert s_run[key] is not None
        assert abs(s_run[key] - s_sim[key]) <= 0.05 * s_sim[key], (key, s_run[key], s_sim[key])
    assert s_run["bounds_respected"]
    msgs = s_run["messages"]["total"]
    assert msgs["missed_ticks"] == 0
    assert not msgs["rejects"]
    assert s_run["process_run"]["sim_seconds_per_wall_second"] > 0.3
    if s_sim.get("order") is not None:
        assert s_run["order"] == s_sim["order"]


def test_a_rotating_formation_in_one_host_matches_the_simulator(tmp_path):
    """Sim VI (ordered rotating, the flow exchange through the states) with its five agents in one host:
    each step's compiled agents in one kernel call and their states after the CommandBatch
    (AgentHost.tick_batch, publish_held) give the simulator's paths and order."""
    cfg, duration = str(CONFIGS / "sim6_ordered_rotating.toml"), "45"
    sim_out, run_out = tmp_path / "sim", tmp_path / "run"
    run_ok(swarm("sim", cfg, "--duration", duration, "--out", str(sim_out), "--no-plots"), 120)
    run_ok(swarm("run", cfg, "--clock", "lockstep", "--duration", duration, "--hosts", "1", "--out", str(run_out), "--json"), 900)
    a, b = trajectories(run_out), trajectories(sim_out)
    assert a["r"].shape == b["r"].shape
    assert np.abs(a["r"] - b["r"]).max() < 1e-6  # the same paths, every recorded instant
    s_run, s_sim = summary(run_out), summary(sim_out)
    assert s_run["order"] == s_sim["order"] and s_run["order_correct"]
    host = s_run["messages"]["hosts"]["host-1-5"]
    assert host["batched_ticks"] == 5 * (round(float(duration) / s_run["dt_s"]) + 1)  # every tick (steps 0..the last) in the one call
    msgs = s_run["messages"]["total"]
    assert msgs["missed_ticks"] == 0 and not msgs["rejects"]


def test_a_diverging_pair_is_held_and_reported_by_the_agents_as_by_the_simulator(tmp_path):
    """The divergence guard in the agent processes (swarm.core.limits): the cut-off pair of
    tests/sim/test_divergence.py diverges at the same tick in lockstep processes as in `swarm sim`,
    the agents hold and say so in their Status, no neighbour rejects a state, and `swarm run` exits 3."""
    import json
    import subprocess

    from process_helpers import ROOT

    sim_tests = ROOT / "tests" / "sim"
    text = (sim_tests / "test_divergence.py").read_text()
    cfg = tmp_path / "pair_cut.toml"
    cfg.write_text(text.split('PAIR_CUT = """', 1)[1].split('"""', 1)[0])
    sim_out, run_out = tmp_path / "sim", tmp_path / "run"
    sim = subprocess.run(swarm("sim", str(cfg), "--out", str(sim_out), "--no-plots"), capture_output=True, text=True, timeout=300)
    assert sim.returncode == 3, sim.stderr
    run = subprocess.run(swarm("run", str(cfg), "--clock", "lockstep", "--out", str(run_out)), capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 3, run.stdout + run.stderr
    assert "DIVERGED: agent 5 at" in run.stdout
    s_run, s_sim = summary(run_out), summary(sim_out)
    assert [(d["agent"], d["t_s"]) for d in s_run["divergence"]] == [(d["agent"], d["t_s"]) for d in s_sim["divergence"]]
    assert s_run["diverged"] is True and s_run["settle_time_0p1_s"] is None and s_run["bounds_respected"] is False
    assert not s_run["messages"]["total"]["rejects"]  # the guard held them before a state the wire refuses went out
    for k in (5, 6):
        assert s_run["messages"]["per_agent"][str(k)]["holding_ticks"] > 100
    json.loads((run_out / "summary.json").read_text())


@pytest.mark.parametrize("hosts", [0, 1, 2], ids=["one-process-per-agent", "one-host", "two-hosts"])
def test_lockstep_run_with_the_safety_filter_matches_the_simulator(tmp_path, hosts):
    """The collision filter in the agents (compiled tick, fed Sensing.safety by the world: every agent
    within range, whatever the graph) reproduces `swarm sim`'s filter in the kernel: eight rovers
    crossing through the centre, the same paths, the same closest approach and the same filter actions."""
    cfg = str(CONFIGS / "crossing.toml")
    duration = "30"
    sim_out, run_out = tmp_path / "sim", tmp_path / "run"
    run_ok(swarm("sim", cfg, "--duration", duration, "--out", str(sim_out), "--no-plots"), 300)
    run_ok(swarm("run", cfg, "--clock", "lockstep", "--duration", duration, "--hosts", str(hosts), "--out", str(run_out), "--json"), 900)
    a, b = trajectories(run_out), trajectories(sim_out)
    assert a["r"].shape == b["r"].shape
    assert np.abs(a["r"] - b["r"]).max() < 1e-6  # the same paths, every recorded instant
    s_run, s_sim = summary(run_out)["safety"], summary(sim_out)["safety"]
    assert s_run["enabled"] and s_sim["enabled"]
    assert s_run["min_pair_source"].startswith("every world step")
    assert s_run["min_pair"] == s_sim["min_pair"] and s_run["min_pair_t_s"] == pytest.approx(s_sim["min_pair_t_s"])
    assert s_run["min_pair_distance_m"] == pytest.approx(s_sim["min_pair_distance_m"], abs=2e-6)  # the world reports µm
    assert s_sim["min_pair_distance_m"] >= s_sim["safety_distance_m"]
    assert s_sim["changed_steps"] > 100 and s_sim["deadlock_break_steps"] > 0
    for key in ("filtered_steps", "changed_steps", "modified_steps", "deadlock_break_steps", "infeasible_steps"):
        assert s_run[key] == s_sim[key], key  # the agents' counts (their answers to the final sensing, never applied, left out)
    msgs = summary(run_out)["messages"]["total"]
    assert msgs["missed_ticks"] == 0 and not msgs["rejects"]


COMMIT = ("--set", "safety.commit_s=3", "--set", "safety.commit_window_s=0.5")


@pytest.mark.parametrize("hosts", [0, 1], ids=["one-process-per-agent", "one-host"])
def test_lockstep_run_with_the_filter_memory_matches_the_simulator(tmp_path, hosts):
    """The filter's memory (S9) in the agents (AgentProcess.safety_memory: the compiled tick's, or the
    host's batched filter) carried tick to tick as `swarm sim` carries it: the crossing with committed
    detours gives the same paths and filter counts, and the detours changed the run (by metres).
    20 s, not 30: at t = 21.3 s a neighbour of agent 8 sits on the contact boundary of (S9) (look-ahead
    points D + commit_reach_m apart), and the last-bit differences between the world's sensed relative
    positions and the simulator's own put it inside in one run and outside in the other: measured,
    paths identical to the bit up to 21.2 s, then 2.4 cm apart for one agent (a threshold of the
    memory, not a difference of the state it carries)."""
    cfg = str(CONFIGS / "crossing.toml")
    duration = "20"
    sim_out, run_out, plain_out = tmp_path / "sim", tmp_path / "run", tmp_path / "plain"
    run_ok(swarm("sim", cfg, "--duration", duration, "--out", str(sim_out), "--no-plots", *COMMIT), 300)
    run_ok(swarm("sim", cfg, "--duration", duration, "--out", str(plain_out), "--no-plots"), 300)
    run_ok(swarm("run", cfg, "--clock", "lockstep", "--duration", duration, "--hosts", str(hosts), "--out", str(run_out), "--json",
                 *COMMIT), 900)  # fmt: skip
    a, b = trajectories(run_out), trajectories(sim_out)
    assert a["r"].shape == b["r"].shape
    assert np.abs(a["r"] - b["r"]).max() < 1e-6
    assert np.abs(b["r"] - trajectories(plain_out)["r"]).max() > 1.0  # the memory did something
    s_run, s_sim = summary(run_out)["safety"], summary(sim_out)["safety"]
    for key in ("filtered_steps", "changed_steps", "modified_steps", "deadlock_break_steps", "infeasible_steps"):
        assert s_run[key] == s_sim[key], key
    assert s_sim["min_pair_distance_m"] >= s_sim["safety_distance_m"]
    assert summary(run_out)["messages"]["total"]["missed_ticks"] == 0


TREE = ("--set", 'graph.consensus="tree"')


@pytest.mark.parametrize("hosts", [0, 1], ids=["one-process-per-agent", "one-host"])
def test_lockstep_run_on_the_tree_matches_the_simulator(tmp_path, hosts):
    """Shortest-path consensus (swarm.core.tree) in the agents: each publishes its hop count in its
    AgentState, counts its own from its neighbours' and runs the laws on its parents, as `swarm sim`
    does; the same paths as the simulator's, and not the graph's (the tree changed the run)."""
    cfg = str(CONFIGS / "sim1_natural_tracking.toml")
    duration = "30"
    sim_out, run_out, graph_out = tmp_path / "sim", tmp_path / "run", tmp_path / "graph"
    run_ok(swarm("sim", cfg, "--duration", duration, "--out", str(sim_out), "--no-plots", *TREE), 300)
    run_ok(swarm("sim", cfg, "--duration", duration, "--out", str(graph_out), "--no-plots"), 300)
    run_ok(swarm("run", cfg, "--clock", "lockstep", "--duration", duration, "--hosts", str(hosts), "--out", str(run_out), "--json",
                 *TREE), 900)  # fmt: skip
    a, b = trajectories(run_out), trajectories(sim_out)
    assert a["r"].shape == b["r"].shape
    assert np.abs(a["r"] - b["r"]).max() < 1e-6
    assert np.abs(b["r"] - trajectories(graph_out)["r"]).max() > 0.1
    msgs = summary(run_out)["messages"]
    assert msgs["total"]["missed_ticks"] == 0 and not msgs["total"]["rejects"]
    # their last counts: graph 3 (the path, agent 1 pinned) until 30 s, and graph 4 then: 1..5 in both
    assert {k: a["hop"] for k, a in msgs["per_agent"].items()} == {str(k): k for k in range(1, 6)}


ROOM = ("--set", "safety.yield_speed_m_s=0.3", "--set", "safety.yield_reach_m=1.0", "--set", "safety.yield_error_m=2.0",
        "--set", "safety.yield_turn_rad=1.2", "--set", "safety.yield_window_s=0.5")  # wide, so that it acts within 20 s (from 14.3 s)


SETTLED = ("--set", "safety.formation_frame=true", "--set", "safety.deadlock_cone_rad=0.5", "--set", "safety.settled_error_m=1.5")


@pytest.mark.parametrize("hosts", [0, 1], ids=["one-process-per-agent", "one-host"])
def test_lockstep_run_with_the_settled_gate_matches_the_simulator(tmp_path, hosts):
    """(S12) in the agents: each sensed body's |ê_j| from its AgentState row in a used slot (+inf when it
    sent none), in the compiled tick and the host's batched filter. The crossing with the cone and the
    commitment behind the settled gate gives the same paths and filter counts as `swarm sim` (which takes
    |ê_j| from the published rows of the graph neighbours), and differs from the run without the gate."""
    cfg = str(CONFIGS / "crossing.toml")
    duration = "20"
    sim_out, run_out, plain_out = tmp_path / "sim", tmp_path / "run", tmp_path / "plain"
    run_ok(swarm("sim", cfg, "--duration", duration, "--out", str(sim_out), "--no-plots", *COMMIT, *SETTLED), 300)
    run_ok(swarm("sim", cfg, "--duration", duration, "--out", str(plain_out), "--no-plots", *COMMIT, *SETTLED[:4]), 300)
    run_ok(swarm("run", cfg, "--clock", "lockstep", "--duration", duration, "--hosts", str(hosts), "--out", str(run_out), "--json",
                 *COMMIT, *SETTLED), 900)  # fmt: skip
    a, b = trajectories(run_out), trajectories(sim_out)
    assert a["r"].shape == b["r"].shape
    assert np.abs(a["r"] - b["r"]).max() < 1e-6
    assert np.abs(b["r"] - trajectories(plain_out)["r"]).max() > 0.05  # the gate did something
    s_run, s_sim = summary(run_out)["safety"], summary(sim_out)["safety"]
    for key in ("filtered_steps", "changed_steps", "modified_steps", "deadlock_break_steps", "infeasible_steps"):
        assert s_run[key] == s_sim[key], key
    assert s_sim["min_pair_distance_m"] >= s_sim["safety_distance_m"]


@pytest.mark.parametrize("hosts", [0, 1], ids=["one-process-per-agent", "one-host"])
def test_lockstep_run_making_room_matches_the_simulator(tmp_path, hosts):
    """(S10) in the agents: |ê_k| from each agent's own estimator state, the pressed mean in
    AgentProcess.safety_memory. The crossing with the memory and the room made gives the same paths and
    filter counts as `swarm sim`, and differs from the run without (S10)."""
    cfg = str(CONFIGS / "crossing.toml")
    duration = "20"
    sim_out, run_out, plain_out = tmp_path / "sim", tmp_path / "run", tmp_path / "plain"
    run_ok(swarm("sim", cfg, "--duration", duration, "--out", str(sim_out), "--no-plots", *COMMIT, *ROOM), 300)
    run_ok(swarm("sim", cfg, "--duration", duration, "--out", str(plain_out), "--no-plots", *COMMIT), 300)
    run_ok(swarm("run", cfg, "--clock", "lockstep", "--duration", duration, "--hosts", str(hosts), "--out", str(run_out), "--json",
                 *COMMIT, *ROOM), 900)  # fmt: skip
    a, b = trajectories(run_out), trajectories(sim_out)
    assert a["r"].shape == b["r"].shape
    assert np.abs(a["r"] - b["r"]).max() < 1e-6
    assert np.abs(b["r"] - trajectories(plain_out)["r"]).max() > 0.05  # (S10) did something (measured: 15 cm)
    s_run, s_sim = summary(run_out)["safety"], summary(sim_out)["safety"]
    for key in ("filtered_steps", "changed_steps", "modified_steps", "deadlock_break_steps", "infeasible_steps"):
        assert s_run[key] == s_sim[key], key
    assert s_sim["min_pair_distance_m"] >= s_sim["safety_distance_m"]
