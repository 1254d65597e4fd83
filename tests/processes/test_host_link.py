"""The host link (issue 18): with ``swarm run --hosts K`` the world sends each host ONE SensingBatch per
sensing step and takes ONE CommandBatch per host round, item by item as the per-agent messages, and only
from the agents of that host's range: a batch of host h carrying another host's agent moves nothing."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest
from process_helpers import CONFIGS, Probe, router_port, start, summary, swarm, wait_until

from swarm.proc.common import Lifecycle, load
from swarm.proc.world import WorldProcess
from swarm.transport.codec import decode_any, encode
from swarm.transport.messages import Command, CommandBatch

pytestmark = pytest.mark.processes


def command(k: int, v: float, seq: int = 0, step: int = -1) -> Command:
    return Command(agent=k, seq=seq, t_s=0.0, step=step, v_m_s=v, omega_rad_s=0.0, boot=3)


def test_the_world_applies_only_items_of_the_batch_senders_own_agents():
    """Host 1-2's batch carrying agent 1 (its own), agent 2 with a non-finite speed and agent 3 (host 3-5's):
    vehicle 1 moves, vehicles 2 and 3 do not; a batch of a host outside the partition moves nothing either."""
    loaded = load(str(CONFIGS / "rovers5.toml"))
    world = WorldProcess(loaded, bus=None, life=Lifecycle(), clock="realtime", hosted=[(3, 5), (1, 2)])
    for k in range(0, 6):
        world.on_alive(world.keys.alive(k), True)
    tree = msgspec.msgpack.decode(encode(CommandBatch(host="1-2", seq=0, t_s=0.0, step=-1,
                                                      items=(command(1, 0.5), command(2, 0.5), command(3, 0.8)), boot=4)))
    tree[6][1][6] = float("nan")
    world.on_host_cmd(world.keys.host_cmd(1, 2), msgspec.msgpack.encode(tree), arrived_s=10.0)
    # host 6-7 is in no partition; and 3-4 is not host 3-5 (a range of its own, no host of the run)
    for lo, hi in ((6, 7), (3, 4)):
        forged = CommandBatch(host=f"{lo}-{hi}", seq=0, t_s=0.0, step=-1, items=(command(4, 0.8),), boot=4)
        world.on_host_cmd(world.keys.prefix + f"host/{lo}-{hi}/cmd", encode(forged), arrived_s=10.0)
    r0 = world.r.copy()
    world.apply_realtime(10.0)
    world.r, world.psi = world.r + 0.1 * world.v * np.exp(1j * world.psi), world.psi  # what the physics step does with v
    moved = np.abs(world.r - r0) > 0
    assert moved.tolist() == [True, False, False, False, False]
    assert world.v.tolist() == [0.5, 0.0, 0.0, 0.0, 0.0]
    c = world.validator.counter
    assert (c["sender"], c["non_finite"]) == (3, 1)  # agent 3's item, the two batches of no host; agent 2's speed
    assert "$.items[1].v_m_s" in world.validator.first_rejects["non_finite"]
    assert world.counters["cmd_batch_items"] == 1


def test_in_lockstep_a_batch_item_counts_for_its_step_only():
    loaded = load(str(CONFIGS / "sim1_natural_tracking.toml"))
    world = WorldProcess(loaded, bus=None, life=Lifecycle(), hosted=[(1, 5)])
    items = tuple(command(k, 0.3, step=7) for k in range(1, 6))
    world.on_host_cmd(world.keys.host_cmd(1, 5), encode(CommandBatch(host="1-5", seq=0, t_s=0.0, step=7, items=items, boot=4)))
    world.apply_commands(lambda k: world.cmds[k].step == 8)
    assert world.v.tolist() == [0.0] * 5
    world.apply_commands(lambda k: world.cmds[k].step == 7)
    assert world.v.tolist() == [0.3] * 5


def test_two_hosts_get_one_sensing_batch_per_step_and_answer_with_one_command_batch(tmp_path, reap):
    """``swarm run --hosts 2`` of five rovers in real time, over a real router: each host's agents' Sensing come
    in its own batch (agents 1-2, 3-5), no ``agent/<k>/sensing`` or ``agent/<k>/cmd`` is put at all, each
    host answers with one CommandBatch of its agents a round, and the recorder records each agent's commands
    from them (summary rates). A forged batch of host 1-2 carrying agent 3 is counted by the world as a
    ``sender`` reject and nothing else is rejected."""
    out = tmp_path / "run"
    launcher = start(swarm("run", str(CONFIGS / "rovers5.toml"), "--clock", "realtime", "--duration", "12", "--hosts", "2",
                           "--out", str(out), "--json"), tmp_path / "launcher.log")
    reap.append(launcher)
    port = router_port(out)
    prefix = f"swarm/{(out / 'swarm_name.txt').read_text().strip()}/"
    seen: dict[str, list] = {}
    statuses: dict[str, object] = {}

    def on(key: str, payload: bytes) -> None:
        seen.setdefault(key[len(prefix):], []).append(decode_any(payload))

    def on_status(_key: str, payload: bytes) -> None:
        m = decode_any(payload)
        statuses[m.who] = m

    with Probe(port) as probe:
        for sub in ("host/*/sensing", "host/*/cmd", "agent/*/sensing", "agent/*/cmd"):
            probe.subscribe(prefix + sub, on)
        probe.subscribe(prefix + "proc/*/status", on_status)
        wait_until(lambda: len(seen.get("host/1-2/cmd", ())) >= 40 and len(seen.get("host/3-5/cmd", ())) >= 40, 60,
                   "both hosts answering in batches")
        sensing = {h: seen[f"host/{h}/sensing"] for h in ("1-2", "3-5")}
        cmds = {h: seen[f"host/{h}/cmd"] for h in ("1-2", "3-5")}
        assert {tuple(s.agent for s in b.items) for b in sensing["1-2"]} == {(1, 2)}
        assert {tuple(s.agent for s in b.items) for b in sensing["3-5"]} == {(3, 4, 5)}
        assert {tuple(c.agent for c in b.items) for b in cmds["1-2"][5:]} == {(1, 2)}
        assert {tuple(c.agent for c in b.items) for b in cmds["3-5"][5:]} == {(3, 4, 5)}
        assert [b.seq for b in cmds["1-2"]] == list(range(cmds["1-2"][0].seq, cmds["1-2"][0].seq + len(cmds["1-2"])))
        assert not [k for k in seen if k.startswith("agent/")], sorted(seen)
        # the forgery: host 1-2's key, agent 3's command (full speed) with agent 3's next seq, in a batch
        # stream of its own (another boot id: the genuine host 1-2's stream goes on untouched)
        last = cmds["3-5"][-1].items[0]
        forged = CommandBatch(host="1-2", seq=0, t_s=last.t_s, step=-1, boot=12345,
                              items=(msgspec.structs.replace(last, seq=last.seq + 1, v_m_s=1.0, omega_rad_s=1.0),))
        probe.bus.publish(prefix + "host/1-2/cmd", forged)
        wait_until(lambda: "world" in statuses and statuses["world"].counters.get("reject_sender", 0) >= 1, 20,
                   "the world rejecting the forged item")
    assert launcher.wait(60) == 0
    s = summary(out)
    rates = {k: v["rates_hz"]["cmd"] for k, v in s["messages"]["per_agent"].items()}
    assert all(r > 10 for r in rates.values()), rates  # 20 Hz each, recorded from the batches
    assert s["messages"]["total"]["rejects"] == {"sender": 1}, s["messages"]["total"]["rejects"]
    world = s["messages"]["world"]
    assert world["cmd_batches"] > 0 and world["sensing_batches"] > 0
