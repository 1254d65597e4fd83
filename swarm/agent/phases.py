"""Tick phases: when, within the tick period, each real-time agent process ticks.

Why. A 20 Hz agent reads its neighbours' 20 Hz publications. If neighbour j ticks (and publishes)
just after agent k, k always uses j's *previous* publication, one whole period old, and a little
jitter flips it between "just arrived" and "a period old". Started at random instants, some pair of
neighbours in a 40-agent swarm always ends up almost in phase, and the p99 age of the data used
sits at the period plus jitter (docs/performance.md). With the phases of neighbours kept at least
``separation`` of a period apart, every datum used is at most ``1 - separation`` of a period old
plus jitter, as long as the jitter stays below ``separation`` of a period.

How. Every agent computes the same table from the scenario alone (same input, same output, no
messages): the neighbour graph at the start (range graph: within ``r_out_m`` of the initial
positions, which is what the world senses; switching graphs: every neighbour any graph gives),
then greedy passes over ``slots`` evenly spaced candidate phases. Each agent takes, among the
candidates at least ``separation`` from every neighbour placed so far, the one shared with the
fewest agents (ties: the earliest), so that ticks spread over the period instead of waking a whole
colour class at once. The largest separation some pass achieves wins (:func:`spread_phases`).
Agents that move change neighbours; the table is not recomputed (it only shapes ages, never
correctness), and ``tick_phases = "none"`` turns it off.

Wall clock. A phase is applied on ``time.time()`` (:class:`swarm.proc.common.Pacer`): one clock
for every process on a machine, and for companion computers as good as their clock sync
(NTP/PTP; a few ms of offset only shifts the phases).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from swarm.sim.graphs import RangeGraph

PHASE_MODES = ("spread", "none")


def circular_distance(a: float, b: float) -> float:
    """Distance between two phases in [0, 1), around the circle (at most 0.5)."""
    d = abs(a - b) % 1.0
    return min(d, 1.0 - d)


def initial_neighbours(setup) -> list[set[int]]:
    """Each agent's neighbour ids (1-based) at the start of the scenario ``setup`` (a SimSetup)."""
    g = setup.graph
    n = setup.d_star.shape[0]
    if isinstance(g, RangeGraph):
        xy = np.asarray(setup.initial.r[0], float).reshape(n, 2)
        r = xy[:, 0] + 1j * xy[:, 1]
        d = np.abs(r[:, None] - r[None, :])
        return [{j + 1 for j in np.flatnonzero(d[k] < g.r_out) if j != k} for k in range(n)]
    out = [set() for _ in range(n)]
    for graph in g.graphs:
        for k in range(n):
            for j in graph[k]:
                if 1 <= j <= n and j != k + 1:
                    out[k].add(int(j))
                    out[int(j) - 1].add(k + 1)  # a phase separation is mutual
    return out


SEPARATIONS = (0.25, 0.225, 0.2, 0.175, 0.15, 0.125, 0.1)
"""Separations tried, largest first (a fraction of the period)."""

ORDERS = 32
"""Greedy passes per separation: id order, then seeded shuffles (the same in every process)."""


def _greedy(neighbours: list[set[int]], order: list[int], slots: int, separation: float) -> list[float] | None:
    candidates = [c / slots for c in range(slots)]
    load = [0] * slots
    phase: dict[int, float] = {}
    for k in order:
        placed = [phase[j] for j in neighbours[k - 1] if j in phase]
        far = [i for i, c in enumerate(candidates) if all(circular_distance(c, q) >= separation - 1e-12 for q in placed)]
        if not far:
            return None
        best = min(far, key=lambda i: (load[i], i))
        load[best] += 1
        phase[k] = candidates[best]
    return [phase[k] for k in range(1, len(neighbours) + 1)]


def _most_on_one_phase(phase: list[float]) -> int:
    return max(Counter(phase).values())


def spread_phases(neighbours: list[set[int]], *, slots: int | None = None) -> list[float]:
    """Phase in [0, 1) of each agent (index k-1 for agent k); see the module docstring.

    The largest of :data:`SEPARATIONS` that some greedy pass achieves with at most two agents per
    candidate phase (more would wake together and make the jitter the separation must absorb; of
    those passes, the one with the fewest agents on one phase); failing that, the largest separation
    achieved at all; all zeros if none is (a graph too dense for phases to help)."""
    n = len(neighbours)
    slots = slots or max(8, n)
    crowd = 2 * -(-n // slots)  # agents on one phase beyond which their wake-ups collide
    rng = np.random.default_rng(0)
    orders = [list(range(1, n + 1))] + [list(rng.permutation(np.arange(1, n + 1))) for _ in range(ORDERS - 1)]
    first = None
    for separation in SEPARATIONS:
        found = [p for order in orders if (p := _greedy(neighbours, [int(k) for k in order], slots, separation)) is not None]
        if found:
            best = min(found, key=_most_on_one_phase)
            if _most_on_one_phase(best) <= crowd:
                return best
            first = first or best
    return first or [0.0] * n


def tick_phase(setup, k: int) -> float:
    """Agent ``k``'s phase (fraction of the period) in the scenario ``setup``."""
    return spread_phases(initial_neighbours(setup))[k - 1]
