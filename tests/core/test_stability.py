"""Stability of the distributed Jacobi step (swarm.core.stability)."""

import numpy as np
import pytest

from swarm.core.stability import _averaging, _radius_first_order, _radius_second_order, max_stable_dt, tick_map_radius

GAINS = dict(beta1=3.0, beta2=3.0, beta3=2.0, beta4=1.0, alpha1=2.0, alpha2=1.0)
PATH = [[0, 2], [1, 3], [2, 4], [3, 5], [4]]  # Simulation I's graph 3: bipartite, spectrum of P reaches −1
RING = [[0, 5], [1], [2], [3], [4]]


def test_single_pinned_agent_by_hand():
    # N_1 = {0}: P = 0, C = −1. First order: x(n+1) = (1 − hβ) x(n), radius |1 − hβ|.
    P, C = _averaging([[0]])
    assert _radius_first_order(P, C, 0.1, 3.0) == pytest.approx(0.7)
    assert _radius_first_order(P, C, 0.7, 3.0) == pytest.approx(1.1)
    # Second order: (x, y) ↦ (x + h y, y + h(−g1 y − g2 x)), det = 1 − h g1 + h² g2: radius √det when complex
    assert _radius_second_order(P, C, 0.1, 0.5, 0.1) == pytest.approx(np.sqrt(1 - 0.05 + 0.001))


def test_the_one_tick_delay_limits_the_tick():
    assert tick_map_radius(PATH, 0.01, **GAINS) < 1.0 < tick_map_radius(PATH, 0.02, **GAINS)
    assert tick_map_radius(RING, 0.01, **GAINS) < 1.0 < tick_map_radius(RING, 0.05, **GAINS)
    assert 0.01 < max_stable_dt(PATH, GAINS) < 0.02 < max_stable_dt(RING, GAINS) < 0.05


def test_radius_approaches_one_from_below_as_the_tick_shrinks():
    radii = [tick_map_radius(RING, h, **GAINS) for h in (0.004, 0.002, 0.001)]
    assert all(r < 1.0 for r in radii) and np.all(np.diff(radii) > 0)
