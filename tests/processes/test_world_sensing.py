"""The world's real-time sensing (swarm/proc/world.py): published at ``rate_hz`` (not at the physics rate
divided by a rounded ratio), and the noiseless Relatives made for all agents at once equal, float for
float, those the per-agent path makes (what every agent computes from its sensing must not move)."""

from __future__ import annotations

import types

import numpy as np
import pytest
from test_world_seq import ListBus, ring_config

from swarm.proc.common import Lifecycle, load
from swarm.proc.world import WorldProcess


def due_steps(physics_hz: float, rate_hz: float, steps: int) -> list[int]:
    w = types.SimpleNamespace(physics_hz=physics_hz, rate_hz=rate_hz, _next_sensing=0.0)
    return [i for i in range(steps) if WorldProcess.sensing_due(w, i)]


@pytest.mark.parametrize(("physics_hz", "rate_hz", "gaps"), [(50.0, 20.0, {2, 3}), (100.0, 20.0, {5}), (50.0, 50.0, {1}),
                                                            (50.0, 100.0, {1}), (50.0, 30.0, {1, 2})])
def test_sensing_is_published_at_rate_hz_on_the_physics_steps(physics_hz, rate_hz, gaps):
    """50 Hz physics, 20 Hz sensing: 20 Sensing a second (2, 3, 2, 3 steps apart). The ratio rounded once
    (``i % round(50 / 20)``) published every 2nd step: 25 a second, a quarter more than agents tick."""
    steps = int(10 * physics_hz)  # 10 s of physics steps
    due = due_steps(physics_hz, rate_hz, steps)
    assert due[0] == 0
    assert len(due) == pytest.approx(10 * min(rate_hz, physics_hz), abs=1)
    assert set(np.diff(due).tolist()) == gaps


def test_every_sensing_step_restarts_the_schedule_at_step_0():
    w = types.SimpleNamespace(physics_hz=50.0, rate_hz=20.0, _next_sensing=123.0)
    assert WorldProcess.sensing_due(w, 0)  # a new run's first physics step senses, whatever came before


@pytest.mark.parametrize("safety", [False, True])
def test_relatives_of_all_agents_at_once_equal_the_per_agent_ones_exactly(tmp_path, safety):
    n = 60
    overrides = ["safety.enabled=true", "safety.range_m=3.0"] if safety else []
    loaded = load(ring_config(tmp_path / "ring.toml", n), overrides=overrides)
    fast, slow = WorldProcess(loaded, ListBus(), Lifecycle()), WorldProcess(loaded, ListBus(), Lifecycle())
    rng = np.random.default_rng(7)
    for w in (fast, slow):  # positions and frames with full mantissas, some agents far from any other
        w.r = w.r + rng.normal(0, 0.3, n) + 1j * rng.normal(0, 0.3, n)
        w.O = rng.uniform(-np.pi, np.pi, n)
        w.psi = rng.uniform(-np.pi, np.pi, n)
        rng = np.random.default_rng(7)
    only = list(range(1, n + 1))
    sets, _ = fast.neighbour_sets(1.0, -1)
    assert sum(map(len, sets)) > 2 * n  # most agents sense two or more
    made = fast.exact_relatives(sets, only)
    fast.publish_sensing(1.0, -1, 0.0, 0.5 + 0.25j, only)
    snap = slow._snapshot()
    pinned = slow.neighbour_sets(1.0, -1)[1]
    near = slow.safety_sets()
    for k in only:
        ref = slow.sensing_for(k, sets[k - 1], pinned[k - 1], 0.5 + 0.25j, 1.0, -1, 0.0, snap, near[k - 1])  # the per-agent path
        got = fast.bus.out[k - 1][1]
        assert got.neighbours == ref.neighbours == made[k - 1], k  # every float equal, not close
        assert (got.reference, got.safety, got.psi) == (ref.reference, ref.safety, ref.psi)
        assert len(got.neighbours) == len(sets[k - 1])


@pytest.mark.parametrize("layout", ["random", "grid"])
def test_tree_pairs_equal_the_distance_matrix(tmp_path, monkeypatch, layout):
    """More than TREE_N agents: the neighbour sets, the safety sets and the closest pair from the k-d tree
    are the N × N matrix's, float for float, ties included (a grid: many pairs at exactly one distance)."""
    import swarm.proc.world as world_module

    n = 300
    loaded = load(ring_config(tmp_path / "ring.toml", n), overrides=["safety.enabled=true", "safety.range_m=3.0"])
    rng = np.random.default_rng(3)
    if layout == "grid":
        r = np.array([complex(2.0 * (i % 20), 2.0 * (i // 20)) for i in range(n)])
    else:
        r = rng.uniform(0, 60, n) + 1j * rng.uniform(0, 60, n)
        r[10], r[11] = r[12] + 0.001, r[12] + 0.001j  # a tie at the closest distance (|dx| = |dy|)
    got = {}
    for name, tree_n in (("matrix", 10**9), ("tree", 0)):
        monkeypatch.setattr(world_module, "TREE_N", tree_n)
        w = WorldProcess(loaded, ListBus(), Lifecycle())
        w.r = r.copy()
        w.note_closest_pair(1.0)
        got[name] = (w.neighbour_sets(1.0, -1)[0], w.safety_sets(), w.pair_min)
        assert (w._tree is None, w._distances is None) == ((True, False) if name == "matrix" else (False, True))  # one path each
    assert got["tree"][0] == got["matrix"][0]
    assert got["tree"][1] == got["matrix"][1]
    assert got["tree"][2] == got["matrix"][2]
    assert sum(map(len, got["tree"][0])) > n and sum(map(len, got["tree"][1])) > n  # pairs to compare
