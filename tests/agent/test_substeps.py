"""Late real-time ticks (a starved CPU) are integrated in steps of at most one period (runtime.substeps).

Found on five real ArduPilot SITL rovers at load average 32: ticks 2-5 periods apart integrated as one
Euler step each, and configs/rovers5_turn.toml's laws, stable at dt = 0.05 s, diverge at 0.1 s (every
agent's state left the magnitude limits in a few seconds). No Zenoh here: a recording bus, a frozen
clock, and a unicycle world that moves the agents by their commands.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from agent_helpers import RecordingBus

from swarm.agent.host import AgentHost
from swarm.agent.runtime import DT_MAX_FACTOR, AgentOptions, AgentProcess, substeps
from swarm.proc.common import Lifecycle, load
from swarm.transport.messages import Relative, Sensing

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "rovers5_turn.toml"
PERIOD = 0.05  # 20 Hz, the config's runtime rate
HOMES = np.array([[0.0, 2.0], [5.0, -13.0], [-5.0, -13.0], [8.0, -3.0], [-8.0, -3.0]])



def test_substeps_split_only_what_is_longer_than_the_bound():
    assert substeps(0.05, 0.05) == (1, 0.05)
    assert substeps(0.03, 0.05) == (1, 0.03)
    assert substeps(0.25, None) == (1, 0.25)  # lockstep: the step given, exactly
    n, h = substeps(0.25, 0.05)
    assert n == 5 and h == pytest.approx(0.05)
    n, h = substeps(0.051, 0.05)
    assert n == 2 and h == pytest.approx(0.0255)


def run_late(frozen_clock, dt: float, ticks: int, engine: str = "numpy", hosted: bool = False) -> list[AgentProcess]:
    """``ticks`` real-time ticks, each ``dt`` after the previous, every agent seeing the others' latest
    states and its true relative positions; the unicycles move by the commands between ticks."""
    loaded = load(str(CONFIG))
    bus = RecordingBus()
    ids = list(range(1, 6))
    if hosted:
        host = AgentHost(loaded, ids, AgentOptions(k=1, clock="realtime"), bus, Lifecycle())
        group = host.agents
    else:
        group = {k: AgentProcess(loaded, AgentOptions(k=k, clock="realtime", engine=engine), bus, Lifecycle()) for k in ids}
    pos, psi = HOMES.copy(), np.zeros(5)
    for a in group.values():
        a.publish_state(-1, 0.0)
    counts = dict.fromkeys(ids, 0)
    last: dict[int, float] = {}
    for n in range(ticks):
        frozen_clock.t += dt
        states = {k: bus.out[a.keys.state(k)] for k, a in group.items()}
        for k, a in group.items():
            a.table.nbrs.clear()
            rels = tuple(Relative(id=j, r_rel=tuple(map(float, pos[j - 1] - pos[k - 1])), O_rel=0.0,
                                  range_m=float(np.linalg.norm(pos[j - 1] - pos[k - 1]))) for j in ids if j != k)
            a.accept_sensing(Sensing(agent=k, seq=n, t_s=0.0, step=-1, psi=float(psi[k - 1]), v_meas=0.0, omega_meas=0.0, neighbours=rels))
            for j, m in states.items():
                if j != k:
                    a.accept_state(m, now_s=frozen_clock.t)
        if hosted:
            if n == 0:
                last = {k: frozen_clock.t - dt for k in ids}
            host.round(list(group.values()), frozen_clock.t, PERIOD, last, counts)
            host.flush_commands(-1, 0.0)  # the round's CommandBatch (issue 18's host link)
            got = {c.agent: c for c in bus.out[host.cmd_batch_key].items}
        else:
            for a in group.values():
                assert a.realtime_step(frozen_clock.t, dt, n) == 1
        for k, a in group.items():
            c = got[k] if hosted else bus.out[a.keys.cmd(k)]
            pos[k - 1] += dt * c.v_m_s * np.array([np.cos(psi[k - 1]), np.sin(psi[k - 1])])
            psi[k - 1] += dt * c.omega_rad_s
    return list(group.values())


@pytest.mark.parametrize("engine", ["numpy", "auto"])
def test_ticks_five_periods_apart_do_not_diverge(frozen_clock, engine):
    """Every tick late by the most the runtime allows (DT_MAX_FACTOR periods), for 50 s: before the
    sub-steps every agent was held as diverged; now none is, and every command is inside the bounds."""
    agents = run_late(frozen_clock, DT_MAX_FACTOR * PERIOD, 200, engine)
    for a in agents:
        assert a.counters.get("diverged", 0) == 0, (a.k, a.counters.get("diverged_at_ms"))
        assert a.counters["substepped_ticks"] == 200
        c = a.bus.out[a.keys.cmd(a.k)]
        assert np.isfinite([c.v_m_s, c.omega_rad_s]).all() and not c.holding
        assert a.v_lim[0] <= c.v_m_s <= a.v_lim[1] and a.om_lim[0] <= c.omega_rad_s <= a.om_lim[1]


def test_a_host_round_of_late_agents_does_not_diverge(frozen_clock):
    host_agents = run_late(frozen_clock, DT_MAX_FACTOR * PERIOD, 200, hosted=True)
    assert all(a.counters.get("diverged", 0) == 0 for a in host_agents)


def test_on_time_ticks_are_one_step(frozen_clock):
    agents = run_late(frozen_clock, PERIOD, 20)
    assert all(a.counters.get("substepped_ticks", 0) == 0 and a.counters.get("diverged", 0) == 0 for a in agents)
