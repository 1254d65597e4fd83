"""Tick phases (swarm.agent.phases) and the Pacer's wall-clock phase (swarm.proc.common)."""

import asyncio
import time
from collections import Counter
from pathlib import Path

import pytest

from swarm.agent.phases import SEPARATIONS, circular_distance, initial_neighbours, spread_phases, tick_phase
from swarm.proc.common import Pacer, StopEvent, load

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def ring(n: int, reach: int) -> list[set[int]]:
    """Agents 1..n on a ring, each the neighbour of those within ``reach`` steps (the benchmark's graph)."""
    return [{(k - 1 + d) % n + 1 for d in range(-reach, reach + 1) if d} for k in range(1, n + 1)]


def min_separation(nbrs: list[set[int]], phase: list[float]) -> float:
    return min(circular_distance(phase[k - 1], phase[j - 1]) for k in range(1, len(nbrs) + 1) for j in nbrs[k - 1])


def test_circular_distance():
    assert circular_distance(0.1, 0.9) == pytest.approx(0.2)
    assert circular_distance(0.0, 0.5) == pytest.approx(0.5)
    assert circular_distance(0.3, 0.3) == 0.0


@pytest.mark.parametrize("n", [5, 10, 20, 40, 100])
def test_neighbours_tick_apart_and_ticks_spread_over_the_period(n):
    nbrs = ring(n, 3 if n > 7 else 1)
    phase = spread_phases(nbrs)
    assert all(0.0 <= p < 1.0 for p in phase)
    assert min_separation(nbrs, phase) >= min(SEPARATIONS) - 1e-9
    assert max(Counter(phase).values()) <= 2  # no crowd of agents waking together


def test_a_graph_with_a_large_circular_chromatic_number_keeps_the_largest_separation_it_can():
    # 4 agents all neighbours of each other: phases a quarter apart, one per agent
    nbrs = [{j for j in range(1, 5) if j != k} for k in range(1, 5)]
    phase = spread_phases(nbrs)
    assert min_separation(nbrs, phase) == pytest.approx(0.25)
    assert len(set(phase)) == 4


def test_every_process_computes_the_same_table_from_the_scenario():
    setup = load(str(CONFIGS / "sim1_natural_tracking.toml")).setup
    nbrs = initial_neighbours(setup)
    table = spread_phases(nbrs)
    assert [tick_phase(setup, k) for k in range(1, len(nbrs) + 1)] == table == spread_phases(nbrs)
    assert all(k not in s for k, s in enumerate(nbrs, start=1))
    assert all(k in nbrs[j - 1] for k, s in enumerate(nbrs, start=1) for j in s)  # mutual
    assert min_separation(nbrs, table) >= 0.25 - 1e-9


def test_the_pacer_puts_its_deadlines_at_the_phase_of_the_wall_clock():
    async def main():
        period, phase = 0.02, 0.35
        pacer = Pacer(period, StopEvent(), phase=phase)
        for _ in range(5):
            assert await pacer.wait() == 0
            wall_at_deadline = time.time() - (time.monotonic() - pacer.deadline)
            offset = (wall_at_deadline - phase * period) % period
            assert min(offset, period - offset) < 1e-3
        time.sleep(0.07)  # a stall: re-anchored on the phase, not at now
        missed = await pacer.wait()
        assert missed is not None and missed >= 2
        wall_at_deadline = time.time() - (time.monotonic() - pacer.deadline)
        offset = (wall_at_deadline - phase * period) % period
        assert min(offset, period - offset) < 1e-3

    asyncio.run(main())
