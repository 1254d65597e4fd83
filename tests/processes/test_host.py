"""``swarm agents --ids 1-20``: 20 agents in one process on one session tick and publish over real Zenoh
(launched by ``swarm run --hosts 1`` with a synthetic 20-agent range-graph scenario)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from process_helpers import Probe, pids, router_port, start, swarm, wait_until

pytestmark = pytest.mark.processes

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))


def test_host_of_20_agents_ticks_and_publishes(tmp_path, reap):
    from processes import circle_config

    from swarm.transport.codec import decode_any

    cfg = circle_config(20, tmp_path / "c20.toml", 600)
    out = tmp_path / "run"
    launcher = start(swarm("run", str(cfg), "--clock", "realtime", "--duration", "600", "--hosts", "1", "--out", str(out)),
                     tmp_path / "launcher.log")
    reap.append(launcher)
    port = router_port(out)
    assert [k for k in pids(out) if k.startswith("host")] == ["host0"]
    assert not any(k.startswith("agent") for k in pids(out))
    states: set[int] = set()
    statuses: dict[str, object] = {}

    def on_state(key: str, payload: bytes) -> None:
        states.add(decode_any(payload).sender)

    def on_status(key: str, payload: bytes) -> None:
        m = decode_any(payload)
        statuses[m.who] = m

    with Probe(port) as probe:
        probe.subscribe("swarm/bench20/agent/*/state", on_state)
        probe.subscribe("swarm/bench20/agent/*/status", on_status)
        wait_until(lambda: len(states) == 20, 40, "states of all 20 agents")
        wait_until(lambda: len(statuses) == 20 and all(s.counters.get("ticks", 0) > 20 and s.counters.get("neighbours", 0) >= 2
                                                        for s in statuses.values()), 40, "20 agents ticking with neighbours")
    assert all(s.counters.get("delivered", 0) > 0 for s in statuses.values())


def test_each_host_receives_only_its_own_agents_sensing(tmp_path, reap):
    """``swarm run --hosts 2`` of 20 agents: each host receives the sensing of its 10 agents only (its
    SensingBatch, ``host/<lo>-<hi>/sensing``), not all 20 (``agent/*/sensing``: each of K hosts received
    all N Sensing of every step, 400 agents in 4 hosts, docs/performance.md). Counted by the host's
    Status (``sensing``: every Sensing it received, batch items included) against the world's
    (``sensing_published``: every Sensing it published, the 20 agents' together)."""
    from processes import circle_config

    from swarm.transport.codec import decode_any

    cfg = circle_config(20, tmp_path / "c20.toml", 600)
    out = tmp_path / "run"
    launcher = start(swarm("run", str(cfg), "--clock", "realtime", "--duration", "600", "--hosts", "2", "--out", str(out)),
                     tmp_path / "launcher.log")
    reap.append(launcher)
    port = router_port(out)
    statuses: dict[str, object] = {}

    def on_status(key: str, payload: bytes) -> None:
        m = decode_any(payload)
        statuses[m.who] = m

    hosts = ("host-1-10", "host-11-20")
    with Probe(port) as probe:
        probe.subscribe("swarm/bench20/proc/*/status", on_status)
        probe.subscribe("swarm/bench20/agent/*/status", on_status)
        wait_until(lambda: all(h in statuses for h in hosts) and "world" in statuses
                   and statuses["world"].counters.get("sensing_published", 0) >= 4000
                   and sum(1 for w, s in statuses.items() if w.startswith("agent/") and s.counters.get("ticks", 0) > 20) == 20,
                   90, "20 hosted agents ticking, 4000 sensing published")
        snap = {w: dict(statuses[w].counters) for w in (*hosts, "world")}
    published = snap["world"]["sensing_published"]
    for h in hosts:
        c = snap[h]
        # its agents' half of what the world published, within the second between the two Statuses
        # (the world publishes 400 a second); every agent's sensing, all 20, with agent/*/sensing
        assert 0.3 * published < c["sensing"] < 0.7 * published, (h, c["sensing"], published)
