"""The world process's sensing (swarm/proc/world.py) for the collision filter: ``Sensing.safety`` lists
every agent within the safety range whatever the communication graph, in the sensing agent's frame."""

from __future__ import annotations

import cmath
import math
from pathlib import Path

import numpy as np
import pytest

from swarm.proc.common import Lifecycle, load
from swarm.proc.world import WorldProcess
from swarm.transport.messages import Sensing

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SIM1 = str(CONFIGS / "sim1_natural_tracking.toml")


class NullBus:
    def __init__(self) -> None:
        self.out: dict[str, object] = {}

    def publish(self, key: str, message: object) -> None:
        self.out[key] = message


def world(*overrides: str) -> WorldProcess:
    return WorldProcess(load(SIM1, overrides=list(overrides)), NullBus(), Lifecycle())


def test_safety_lists_every_agent_in_range_whatever_the_graph():
    """Sim I's path graph (graph 3, t ∈ [20, 30) s): 1-2-3-4-5. Agents 1 and 3 are not neighbours, yet 2 m
    apart: agent 1's Sensing leaves 3 out of ``neighbours`` and has it (and only those in range) in ``safety``."""
    w = world("safety.enabled=true", "safety.range_m=4.0")
    w.r = np.array([0.0, 3.0 + 1.0j, 2.0, 20.0, 3.5 + 1.0j])  # 2 is 3.16 m from 1, 3 is 2 m, 4 is 20 m, 5 is 3.64 m
    w.psi = np.array([0.1, 0.7, -2.0, 1.0, 3.0])
    t = 25.0
    sets, pinned = w.neighbour_sets(t, 2500)
    assert sets[0] == [2] and pinned[0]  # the path: 1 hears 0 and 2 only
    w.publish_sensing(t, 2500, 0.01, 1 + 1j, [1, 2, 3, 4, 5])
    s1: Sensing = w.bus.out[w.keys.sensing(1)]
    assert s1.v == 3
    assert [r.id for r in s1.neighbours] == [2]
    assert sorted(r.id for r in s1.safety) == [2, 3, 5]  # within 4 m of agent 1, the graph regardless
    O = w.O
    for b in s1.safety:
        j = b.id - 1
        rel = cmath.exp(-1j * O[0]) * (w.r[j] - w.r[0])  # R(−O_1)(r_j − r_1): agent 1's own frame
        assert b.r_rel == pytest.approx((rel.real, rel.imag), abs=1e-12)
        assert b.range_m == pytest.approx(abs(w.r[j] - w.r[0]), abs=1e-12)
        assert b.O_rel == pytest.approx(O[0] - O[j], abs=1e-12)
        assert b.psi_rel_rad == pytest.approx(w.psi[j] - O[0], abs=1e-12)  # j's heading in 1's frame
    s4: Sensing = w.bus.out[w.keys.sensing(4)]
    assert s4.safety == ()  # nobody within 4 m of agent 4


def test_safety_is_empty_with_the_filter_off_and_the_closest_pair_is_reported():
    w = world()
    w.r = np.array([0.0, 1.0, 2.0, 3.0 + 0.5j, 10.0])
    w.publish_sensing(25.0, 2500, 0.01, 0j, [1, 2, 3, 4, 5])
    assert all(w.bus.out[w.keys.sensing(k)].safety == () for k in range(1, 6))
    w.note_closest_pair(1.5)
    w.r = np.array([0.0, 5.0, 2.0, 2.3, 10.0])  # 3 and 4 now 0.3 m apart, at t = 2 s
    w.note_closest_pair(2.0)
    w.r = np.array([0.0, 5.0, 2.0, 4.0, 10.0])
    w.note_closest_pair(2.5)
    w.status()
    c = w.bus.out[w.keys.proc_status("world")].counters
    assert (c["safety_min_pair_um"], c["safety_min_pair_a"], c["safety_min_pair_b"], c["safety_min_pair_t_ms"]) == (300000, 3, 4, 2000)
    assert math.isclose(w.pair_min[0], 0.3, abs_tol=1e-12)


def test_the_distances_follow_every_move_of_the_positions():
    """WorldProcess.distances() is shared by a step's closest pair, neighbour and safety sets: a step
    (a new positions array) or a world share's pose (positions moved in place) makes it new."""
    w = world("safety.enabled=true", "safety.range_m=4.0")
    w.r = np.array([0.0, 3.0, 10.0, 20.0, 30.0 + 0j])
    assert w.distances()[0, 1] == 3.0 and w.safety_sets()[0] == [2]
    w.r = np.array([0.0, 5.0, 10.0, 20.0, 30.0 + 0j])  # the next step
    assert w.distances()[0, 1] == 5.0 and w.safety_sets()[0] == []
    assert np.isinf(np.diag(w.distances())).all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_range_and_safety_sets_are_the_per_agent_definitions(tmp_path, seed):
    """The world's sets, computed for all agents at once, are what each agent's definition says: the ids
    within r_out, nearest first, equal distances by id; the ids within the safety range, by id. Positions
    on a 1 m grid make many equal distances (ties); range20's graph (r_out 12 m)."""
    w = WorldProcess(load(str(CONFIGS / "range20.toml"), overrides=["safety.range_m=3.0"]), NullBus(), Lifecycle())
    rng = np.random.default_rng(seed)
    w.r = rng.integers(0, 12, w.N) + 1j * rng.integers(0, 12, w.N).astype(float)
    sets, _ = w.neighbour_sets(0.0, 0)
    near = w.safety_sets()
    r_out = w.st.graph.r_out
    dist = w.distances()
    for k in range(1, w.N + 1):
        d = {j: float(dist[k - 1, j - 1]) for j in range(1, w.N + 1) if j != k}
        assert all(abs(d[j] - abs(w.r[j - 1] - w.r[k - 1])) < 1e-12 for j in d)  # (sqrt(85) from (2, 9) and (6, 7) may differ in the last bit)
        assert sets[k - 1] == sorted((j for j in d if d[j] < r_out), key=lambda j: (d[j], j))
        assert near[k - 1] == [j for j in sorted(d) if d[j] <= 3.0]
    assert any(len(s) != len({float(dist[i, j - 1]) for j in s}) for i, s in enumerate(sets))  # exact ties present
