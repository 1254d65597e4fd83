"""A host's single-agent fallback (swarm.agent.host: ``AgentHost.single``, ``sensed_by``, ``command_of``): a
world NOT told the partition (no ``swarm world --hosted``: a world started by hand, or an older one) sends
each hosted agent's Sensing on ``agent/<k>/sensing``, and the host answers per agent on ``agent/<k>/cmd``
instead of in a CommandBatch. ``swarm run --hosts 1 --no-host-link`` runs that with real processes; and
``swarm run --hosted 1-3``, a host of agents 1-3 on the host link beside agents 4 and 5 in a process each.
Both reproduce ``swarm sim`` in lockstep as the one-host runs of tests/processes/test_lockstep.py do."""

from __future__ import annotations

import numpy as np
import pytest
from process_helpers import CONFIGS, run_ok, summary, swarm, trajectories

from swarm.errors import ConfigError
from swarm.proc.common import load
from swarm.proc.launcher import Launcher

pytestmark = pytest.mark.processes

CFG = CONFIGS / "sim1_natural_tracking.toml"
DURATION = "3"  # 300 lockstep steps of Sim I (dt 0.01 s): every agent commands at every step


def _run_and_sim(tmp_path, *layout: str) -> tuple[dict, dict]:
    sim_out, run_out = tmp_path / "sim", tmp_path / "run"
    run_ok(swarm("sim", str(CFG), "--duration", DURATION, "--out", str(sim_out), "--no-plots"), 300)
    run_ok(swarm("run", str(CFG), "--clock", "lockstep", "--duration", DURATION, *layout, "--out", str(run_out), "--json"), 300)
    a, b = trajectories(run_out), trajectories(sim_out)
    assert a["r"].shape == b["r"].shape
    assert np.abs(a["r"] - b["r"]).max() < 1e-6  # the same paths, every recorded instant
    assert np.abs(b["r"] - b["r"][0]).max() > 1.0  # and the agents moved (metres in 3 s)
    s = summary(run_out)
    msgs = s["messages"]
    assert msgs["total"]["missed_ticks"] == 0 and not msgs["total"]["rejects"], msgs["total"]
    return s, msgs


def test_a_host_of_a_world_not_told_the_partition_answers_per_agent_and_matches_the_simulator(tmp_path):
    s, msgs = _run_and_sim(tmp_path, "--hosts", "1", "--no-host-link")
    world, host = msgs["world"], msgs["hosts"]["host-1-5"]
    # the world sent every Sensing on agent/<k>/sensing and took no batch; the host put no CommandBatch
    assert world["sensing_batches"] == 0 and world["cmd_batches"] == 0
    assert host["sensing_batches"] == 0 and host["cmd_batches"] == 0
    # every Sensing the world published reached the host and was answered with a Command on agent/<k>/cmd
    # (each count from its process's last Status: one step, 5 Sensing, may lie between them at the end)
    published = world["sensing_published"]
    assert published >= 5 * 300
    assert published - 5 <= host["sensing"] <= published
    assert host["sensing"] - 5 <= host["single_cmds"] <= host["sensing"]
    assert all(a["rates_hz"]["cmd"] > 0 for a in msgs["per_agent"].values())  # the recorder saw each agent's own commands
    assert s["process_run"]["exit_codes"] == {"world": 0, "reference": 0, "host0": 0}


def test_a_host_of_agents_1_to_3_beside_two_agent_processes_matches_the_simulator(tmp_path):
    s, msgs = _run_and_sim(tmp_path, "--hosted", "1-3")
    world, host = msgs["world"], msgs["hosts"]["host-1-3"]
    assert set(s["process_run"]["exit_codes"]) == {"world", "reference", "host0", "agent4", "agent5"}
    # host 1-3 on the host link: one SensingBatch a step, its agents' Commands in CommandBatches only (one a
    # step: AgentHost.lockstep holds a step's commands until none of its agents still waits for inputs; it
    # put a step whose agents ticked apart in two batches before, 302 for 301 steps), none on their own keys
    assert host["single_cmds"] == 0
    # (each count from its process's last Status: one step may lie between them at the end, and a Status
    # may be taken while a batch's items are counted)
    assert world["sensing_batches"] >= 300
    assert world["sensing_batches"] - 1 <= host["sensing_batches"] <= world["sensing_batches"]
    assert 3 * (host["sensing_batches"] - 1) <= host["sensing"] <= 3 * host["sensing_batches"]
    assert host["sensing_batches"] - 1 <= host["cmd_batches"] <= host["sensing_batches"]
    assert world["sensing_batches"] - 1 <= world["cmd_batches"] <= host["cmd_batches"]
    assert host["sensing"] - 3 <= world["cmd_batch_items"] <= host["sensing"]  # agents 1-3's every answer, in a batch
    assert world["sensing_published"] == 5 * world["sensing_batches"]
    assert all(a["rates_hz"]["cmd"] > 0 for a in msgs["per_agent"].values())


def test_in_real_time_a_host_of_a_world_not_told_the_partition_answers_per_agent(tmp_path):
    """Real time (rovers5, 20 Hz, 8 s): the host's rounds put each agent's Command on its own key, none in a
    batch; every vehicle is driven by them (moves metres). Not compared with ``swarm sim`` (real time is not
    reproducible); the counts only, which hold however slow the machine is."""
    out = tmp_path / "run"
    run_ok(swarm("run", str(CONFIGS / "rovers5.toml"), "--clock", "realtime", "--duration", "8", "--hosts", "1", "--no-host-link",
                 "--out", str(out), "--json"), 300)
    s = summary(out)
    msgs = s["messages"]
    world, host = msgs["world"], msgs["hosts"]["host-1-5"]
    assert world["sensing_batches"] == world["cmd_batches"] == host["sensing_batches"] == host["cmd_batches"] == 0
    assert host["single_cmds"] >= 5 * 20  # 20 rounds of the 160 at least (measured: 110 on a loaded machine)
    assert world["sensing_published"] >= host["sensing"] > 0
    assert not msgs["total"]["rejects"], msgs["total"]["rejects"]
    assert all(a["rates_hz"]["cmd"] > 0 for a in msgs["per_agent"].values())
    r = trajectories(out)["r"]
    assert (np.abs(r - r[0]).max(axis=(0, 1, 3)) > 0.5).all()  # every vehicle moved (measured 3.7-5.7 m)


def test_the_launcher_refuses_a_host_layout_it_cannot_run(tmp_path):
    loaded = load(str(CFG))

    def make(**kw) -> Launcher:
        return Launcher(loaded, str(CFG), [], tmp_path, clock="lockstep", duration=1.0, **kw)

    for kw, field in [({"host_link": False}, "--no-host-link"), ({"hosts": 2, "hosted": [(1, 3)]}, "--hosted"),
                      ({"hosted": [(4, 6)]}, "--hosted"), ({"hosted": [(1, 3), (3, 4)]}, "--hosted")]:
        with pytest.raises(ConfigError) as err:
            make(**kw)
        assert err.value.field == field, (kw, str(err.value))
    mixed = make(hosted=[(2, 3)])
    assert mixed.single_agents(5) == [1, 4, 5]
    # the children, hosts first (each child's --netns namespace and fault link is its place in this list)
    assert mixed._child_names() == ["world", "reference", "host0", "agent1", "agent4", "agent5"]
    assert make(hosts=2).single_agents(5) == []
    assert make(hosts=2)._child_names() == ["world", "reference", "host0", "host1"]
    assert make()._child_names() == ["world", "reference", *(f"agent{k}" for k in range(1, 6))]
