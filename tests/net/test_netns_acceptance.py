"""Issue 16's acceptance, across network namespaces (``swarm run --netns``): every agent process in a
namespace of its own, the router, world, reference and fault proxy in the hub (the base station),
every agent's link to it through the fault proxy with 100 ± 20 ms one-way delay and 20% loss on
both its TCP and its UDP link (``transport = "tcp+udp"``, docs/network.md "Transport choices").

- Sim I in real time settles below 0.5 m within 1.5× the undisturbed settle time (``swarm sim`` of
  the same scenario) and stays below to the end of 300 s of motion, with no command out of bounds
  and no rejected input;
- a 10 s partition of two rovers (both their links cut: they lose the others and the reference)
  reconverges within 60 s after the heal (below 0.5 m for good: the last crossing), the two holding
  (v = ω = 0, as the world applied it) while cut.

Both run the delay-aware laws for radio links (``graph.consensus = "tree"``, ``late = "feedforward"``:
docs/network.md, "Shortest-path consensus"). They run in CI (``CI=true``) and with
SWARM_NETNS_ACCEPTANCE=1, and are skipped with the reason otherwise (6-7 and 5-6 min of real time:
12 min of CI); marked slow.
Real time on a shared 2-core machine: a failure under heavy load should be re-run alone before it
is believed (docs/network.md has the load averages measured)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from swarm.net import netns
from swarm.net.netns import list_namespaces

reason = netns.unavailable()
pytestmark = [pytest.mark.slow, pytest.mark.processes,
              pytest.mark.skipif(reason is not None, reason=f"network namespaces unavailable: {reason}")]

ROOT = Path(__file__).resolve().parents[2]
SIM1 = str(ROOT / "configs" / "sim1_natural_tracking.toml")
RADIO = "delay_ms=100,jitter_ms=20,loss=0.2,transport=tcp+udp"


def _swarm(*args: str, timeout_s: float) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarm", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)


def _undisturbed_settle_s(tmp_path: Path) -> float:
    out = tmp_path / "sim"
    done = _swarm("sim", SIM1, "--duration", "200", "--out", str(out), "--no-plots", timeout_s=600)
    assert done.returncode == 0, done.stderr[-2000:]
    settle = json.loads((out / "summary.json").read_text())["settle_time_0p5_s"]
    assert settle is not None and 60.0 < settle < 190.0, settle
    return float(settle)


def _run(tmp_path: Path, duration_s: float, *extra: str) -> tuple[dict, dict]:
    out = tmp_path / "run"
    done = _swarm("run", SIM1, "--clock", "realtime", "--duration", f"{duration_s:.0f}", "--netns", "--faults", RADIO,
                  "--json", "--out", str(out), *extra, timeout_s=duration_s + 600)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    rec = dict(np.load(out / "trajectories.npz"))
    launcher = json.loads((out / "pids.json").read_text())["launcher"]
    left = [ns for ns in list_namespaces() if ns.startswith(f"{netns.PREFIX}-{launcher}-")]
    assert not left, f"namespaces left behind: {left}"
    return summary, rec


def _check_radio(summary: dict) -> None:
    """Five agents in five namespaces, each through a lossy TCP and UDP link; nothing rejected, nothing out of bounds."""
    pr = summary["process_run"]
    hosts = pr["netns"]["hosts"]
    assert sorted(hosts) == [f"agent{k}" for k in range(1, 6)] and len(set(hosts.values())) == 5
    assert all(code in (0, -15) for code in pr["exit_codes"].values()), pr["exit_codes"]
    links = summary["faults"]["links"]
    assert summary["faults"]["transport"] == "tcp+udp" and len(links) == 10
    for name, link in links.items():
        if name.endswith("/udp"):
            sent = link["up"]["packets_in"] + link["down"]["packets_in"]
            lost = link["up"]["lost"] + link["down"]["lost"]
            assert sent > 1000 and 0.15 < lost / sent < 0.25, (name, sent, lost)  # the states went over it, 20% lost
    assert summary["messages"]["total"]["rejects"] == {}
    assert not summary["diverged"] and summary["bounds_respected"], (summary["divergence"], summary["v_range_m_s"])
    for k, agent in summary["messages"]["per_agent"].items():
        assert agent["uses"] > 0 and agent["age_at_use_p50_ms"] >= 200.0, (k, agent)  # two crossings of 100 ms


MEASURED = ("issue 16's acceptance: both met on 18 Dec with the laws on shortest paths (graph.consensus = \"tree\"), one "
           "run each (radio links, 300 s: settled at 0.92x the undisturbed time and stayed below 0.5 m, nothing rejected; "
           "partition: below 0.5 m for good 25.8 s after the heal)")


RADIO_LAWS = ("--set", 'graph.consensus="tree"', "--set", 'runtime.delay.late="feedforward"')
"""The delay-aware laws the radio runs use (docs/network.md, "Shortest-path consensus")."""

RUN_IT = os.environ.get("SWARM_NETNS_ACCEPTANCE", "1" if os.environ.get("CI") == "true" else "0") == "1"
NOT_RUN = MEASURED + ("; 5-7 min of real time each: they run in CI (CI=true) and with SWARM_NETNS_ACCEPTANCE=1, "
                      "SWARM_NETNS_ACCEPTANCE=0 skips them")


@pytest.mark.skipif(not RUN_IT, reason=NOT_RUN)
def test_sim1_settles_through_radio_links_across_namespaces(tmp_path):
    settle_sim = _undisturbed_settle_s(tmp_path)
    # --lead: t = 0 (the reference's start) after the start-up, as in swarm sim; without it the
    # reference had run for the start-up (21.9 s on 17 Dec) before the vehicles moved, which
    # doubled the error they start from (22.1 m against swarm sim's 10.5 m)
    # the delay-aware laws for radio links: consensus on shortest paths to the reference (swarm.core.tree)
    # and late = "feedforward" (swarm.agent.delay); neither is the thesis's default. 300 s of motion, so
    # "settled" (the last crossing of 0.5 m) means staying below for 100 s past 1.5x, through every graph
    # of Sim I's switching 2.5 times (without the tree the error rose above 0.5 m in graphs 3 and 4)
    summary, rec = _run(tmp_path, 300.0, "--lead", "60", *RADIO_LAWS)
    _check_radio(summary)
    t0 = float(rec["t"][0])  # the vehicles' start (a real-time record starts at the start-up time)
    assert rec["t"][-1] - t0 >= 290.0
    settle = summary["settle_time_0p5_s"]
    assert settle is not None, f"not settled: final error {summary['final_error_m']:.3f} m"
    assert settle - t0 <= 1.5 * settle_sim, (settle - t0, settle_sim)


@pytest.mark.skipif(not RUN_IT, reason=NOT_RUN)
def test_a_partition_of_two_rovers_reconverges_after_the_heal(tmp_path):
    # --lead puts t = 0 at the vehicles' start when start-up takes less: the partition is then at 150 s of motion
    cut, heal = 150.0, 160.0
    parts = f"[{{start_s={cut:.0f},duration_s={heal - cut:.0f}}}]"
    summary, rec = _run(tmp_path, heal + 75.0, "--lead", "90",
                        "--set", f"runtime.faults.link.agent1.partitions={parts}",
                        "--set", f"runtime.faults.link.agent2.partitions={parts}",  # both links of each (tcp+udp)
                        *RADIO_LAWS)
    _check_radio(summary)
    t = rec["t"]
    assert t[0] < 5.0, f"start-up took longer than --lead: the vehicles started at t = {t[0]:.1f} s"
    links = summary["faults"]["links"]
    for name, link in links.items():
        hit = link["up"]["partitioned"] + link["down"]["partitioned"]
        assert (hit > 0) == (name.split("/")[0] in ("agent1", "agent2")), (name, hit)
    # while cut (from 2 s in, once their data is older than max_age_s and their sensing is gone): they stop
    during = (t > cut + 2.0) & (t < heal)
    v, om = rec["v"][:, 0], rec["omega"][:, 0]
    assert during.sum() >= 5
    assert np.all(v[during][:, :2] == 0.0) and np.all(om[during][:, :2] == 0.0)
    # reconverged: below 0.5 m for good within 60 s of the heal (the last crossing of 0.5 m; before the
    # tree, 17 Dec, the error crossed 0.5 m again in graph 4's phases without any partition, and this
    # test asked only for "back below 0.5 m and no worse than the minute before the cut")
    e = rec["error"][:, 0]
    above = np.flatnonzero((t > heal) & (e >= 0.5))
    t_back = heal if not above.size else float(t[above[-1] + 1]) if above[-1] + 1 < t.size else float("inf")
    assert t_back <= heal + 60.0, (t_back, heal, summary["final_error_m"])
