"""The host's batched tick (all hosted agents' laws in one call over the agent axis) publishes what
each agent's own ``tick()`` publishes, given the same inputs (no Zenoh: a recording bus)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from agent_helpers import RecordingBus

from swarm.agent.host import AgentHost, parse_ids
from swarm.agent.runtime import AgentOptions, AgentProcess
from swarm.proc.common import Lifecycle, load
from swarm.transport.messages import AgentState, Command, Relative, Sensing

CONFIGS = Path(__file__).resolve().parents[2] / "configs"



def _feed(agents: dict[int, AgentProcess], positions: np.ndarray, states: dict[int, AgentState], now: float) -> None:
    for k, a in agents.items():
        rels = tuple(Relative(id=j, r_rel=tuple(map(float, positions[j - 1] - positions[k - 1])), O_rel=0.0,
                              range_m=float(np.linalg.norm(positions[j - 1] - positions[k - 1]))) for j in agents if j != k)
        a.accept_sensing(Sensing(agent=k, seq=0, t_s=0.0, step=-1, psi=1.5708, v_meas=0.0, omega_meas=0.0, neighbours=rels))
        for j, m in states.items():
            if j != k:
                a.accept_state(m, now_s=now)


def _same_publications(singles: dict[int, AgentProcess], single_bus: RecordingBus, host: AgentHost, host_bus: RecordingBus) -> None:
    batch = host_bus.out[host.cmd_batch_key]  # the host's commands: one CommandBatch a round (issue 18's host link)
    assert batch.host == "1-5" and sorted(c.agent for c in batch.items) == sorted(singles)
    host_cmds = {c.agent: c for c in batch.items}
    for k in singles:
        for key in (singles[k].keys.state(k), singles[k].keys.cmd(k)):
            a, b = single_bus.out[key], host_cmds[k] if key == singles[k].keys.cmd(k) else host_bus.out[key]
            assert type(a) is type(b) and isinstance(a, AgentState | Command)
            for f in (f for f in a.__struct_fields__ if f not in ("t_s", "seq", "mode", "reason", "flows")):
                np.testing.assert_allclose(np.asarray(getattr(a, f), dtype=float), np.asarray(getattr(b, f), dtype=float),
                                           rtol=1e-12, atol=1e-12, err_msg=f"agent {k} {key} {f}")
            if isinstance(a, AgentState):
                assert [j for j, _ in a.flows] == [j for j, _ in b.flows], f"agent {k} flows"
                np.testing.assert_allclose([f for _, f in a.flows], [f for _, f in b.flows], rtol=1e-12, atol=1e-12)
        assert singles[k].counters["neighbours"] == host.agents[k].counters["neighbours"] >= 2


@pytest.mark.parametrize("predict", [True, False])
@pytest.mark.parametrize("config", ["rovers5.toml", "sim6_ordered_rotating.toml"])
def test_batched_round_matches_single_ticks(config: str, predict: bool, frozen_clock):
    """Two rounds, so that the second uses the states (and, rotating with random flow splits, the
    flows f_kj) the first published. ``predict``: neighbour rows moved to the time of use (here by
    −period: the states were received at the tick's instant), or used as published."""
    clock = frozen_clock
    loaded = load(str(CONFIGS / config))
    ids = list(range(1, 6))
    positions = np.array([[0.0, 2.0], [5.0, -13.0], [-5.0, -13.0], [8.0, -3.0], [-8.0, -3.0]])  # rovers5 homes
    single_bus, host_bus = RecordingBus(), RecordingBus()
    # no shared epoch: the states fed are dated by their (frozen) arrival, and every agent's swarm time
    # counts from the same frozen instant
    singles = {k: AgentProcess(loaded, AgentOptions(k=k, clock="realtime", predict=predict), single_bus, Lifecycle())
               for k in ids}
    host = AgentHost(loaded, ids, AgentOptions(k=1, clock="realtime", predict=predict), host_bus, Lifecycle())
    for a in singles.values():
        a.publish_state(-1, 0.0)
    counts = dict.fromkeys(ids, 0)
    for n in range(2):
        states = {k: single_bus.out[singles[k].keys.state(k)] for k in ids}
        for a in (*singles.values(), *host.agents.values()):
            a.table.nbrs.clear()
        now = clock.t = clock.t + 0.05
        _feed(singles, positions, states, now)
        _feed(host.agents, positions, states, now)
        for a in singles.values():
            assert a.realtime_step(now, 0.05, n) == 1
        host.round(list(host.agents.values()), now, 0.05, {}, counts)
        host.flush_commands(-1, 0.0)
        assert host.counters["batched_ticks"] == 5 * (n + 1)
        _same_publications(singles, single_bus, host, host_bus)
    if singles[1].hands_out_flows:
        assert any(f != 0.0 for k in ids for _, f in single_bus.out[singles[k].keys.state(k)].flows)


def test_parse_ids():
    assert parse_ids("1-3,7,5-6") == [1, 2, 3, 5, 6, 7]


@pytest.mark.parametrize("predict", [True, False])
def test_real_time_rows_are_moved_by_their_age_less_a_period(predict: bool, frozen_clock):
    """A neighbour state published 20 ms before the tick holds the sender's estimates for its next
    tick, 30 ms after this one at 20 Hz: prepare() moves its row by 0.02 − 0.05 s; the reference
    slot (values for its t_s) and lockstep steps are not moved; --no-predict moves nothing."""
    clock = frozen_clock
    loaded = load(str(CONFIGS / "rovers5.toml"))
    bus = RecordingBus()
    a, b = (AgentProcess(loaded, AgentOptions(k=k, clock="realtime", epoch=0.0, predict=predict), bus, Lifecycle()) for k in (1, 2))
    b.publish_state(-1, 0.0)
    a.accept_state(bus.out[b.keys.state(2)], now_s=clock.t, published_s=clock.t - 0.02)
    s = Sensing(agent=1, seq=0, t_s=0.0, step=-1, psi=0.0, v_meas=0.0, omega_meas=0.0,
                neighbours=(Relative(id=2, r_rel=(3.0, 0.0), O_rel=0.0, range_m=3.0),))
    tin = a.prepare(s, None, -1, 0)
    assert tin.ids == [0, 2]
    if predict:
        assert tin.shift == [0.0, pytest.approx(0.02 - a.period, abs=1e-9)]
    else:
        assert tin.shift is None
    assert a.prepare(s, None, 0, 0).shift is None  # a lockstep step uses the data of that step as it is
