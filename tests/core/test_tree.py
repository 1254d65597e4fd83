"""Shortest-path consensus (swarm.core.tree): hop counts, parents, and why it matters under delay."""

from __future__ import annotations

import numpy as np

from swarm.core import estimators, tree

# Sim I's four graphs (configs/sim1_natural_tracking.toml): agent k's neighbours, 0 the reference
SIM1 = [
    [[0, 5], [1], [2], [3], [4]],
    [[2], [0, 3], [4], [5], [1]],
    [[0, 2], [1, 3], [2, 4], [3, 5], [4]],
    [[0, 3], [1], [2, 5], [3], [4]],
]


def slots(graph):
    """(nbr, mask) padded to M slots per agent."""
    M = max(len(g) for g in graph)
    nbr = np.zeros((len(graph), M), np.int64)
    mask = np.zeros((len(graph), M), bool)
    for k, g in enumerate(graph):
        nbr[k, : len(g)] = g
        mask[k, : len(g)] = True
    return nbr, mask


def settle_hops(graph, ticks, hops=None):
    """Iterate the distributed count ``ticks`` times (every agent from the counts of the tick before)."""
    N = len(graph)
    H = tree.unreached(N)
    nbr, mask = slots(graph)
    pub = np.array([0] + [H] * N) if hops is None else np.concatenate([[0], hops])
    for _ in range(ticks):
        h, parents = tree.hops_and_parents(pub[nbr], mask, H)
        pub = np.concatenate([[0], h])
    return pub[1:], parents, nbr


def bfs(graph):
    """Shortest path lengths to the reference (0), by breadth-first search over 'k hears j'."""
    N = len(graph)
    dist = {0: 0}
    while True:
        new = {k + 1: min(dist[j] for j in graph[k] if j in dist) + 1 for k in range(N) if k + 1 not in dist and any(j in dist for j in graph[k])}
        if not new:
            break
        dist.update(new)
    return np.array([dist.get(k, tree.unreached(N)) for k in range(1, N + 1)])


def test_one_tick_of_the_count():
    h, parents = tree.hops_and_parents(np.array([[0, 3, 2], [0, 3, 2], [0, 6, 6]]), np.array([[True, True, True], [False, True, True],
                                                                                            [False, True, True]]), 6)
    assert h.tolist() == [1, 3, 6]
    assert parents.tolist() == [[True, False, False], [False, False, True], [False, True, True]]  # unreached: every slot


def test_the_counts_are_the_shortest_paths_after_as_many_ticks_as_agents():
    for graph in SIM1:
        hops, parents, nbr = settle_hops(graph, len(graph))
        assert hops.tolist() == bfs(graph).tolist()
        for k in range(len(graph)):  # every parent is one hop nearer, every agent has one
            ps = nbr[k][parents[k]]
            assert len(ps) >= 1
            assert all((0 if j == 0 else hops[j - 1]) == hops[k] - 1 for j in ps)


def averaging_matrix(graph, use):
    N = len(graph)
    nbr, _ = slots(graph)
    P = np.zeros((N, N))
    for k in range(N):
        js = nbr[k][use[k]]
        for j in js:
            if j:
                P[k, j - 1] = 1.0 / len(js)
    return P


def test_on_the_parents_the_rates_reach_every_agent_in_its_hop_count():
    """(I − P)⁻¹·1 is the expected number of hops the reference's motion takes to reach an agent
    through the means of (3.27)-(3.30). On Sim I's graphs it is 10-25; on the parents P is nilpotent
    and it is at most the hop count."""
    longest_graph, longest_tree = [], []
    for graph in SIM1:
        hops, parents, _ = settle_hops(graph, len(graph))
        _, mask = slots(graph)
        P_graph, P_tree = averaging_matrix(graph, mask), averaging_matrix(graph, parents)
        walk = np.linalg.solve(np.eye(len(graph)) - P_graph, np.ones(len(graph)))
        assert np.allclose(np.linalg.matrix_power(P_tree, len(graph)), 0.0)  # nilpotent
        walk_tree = np.linalg.solve(np.eye(len(graph)) - P_tree, np.ones(len(graph)))
        assert (walk_tree <= hops + 1e-9).all()
        longest_graph.append(walk.max())
        longest_tree.append(walk_tree.max())
    assert max(longest_graph) > 20.0 and max(longest_tree) <= 5.0  # graph 3: 25 against 5


def test_a_cut_off_group_counts_up_to_unreached_and_uses_every_neighbour():
    graph = SIM1[2]  # the path; cut the reference off: nobody hears agent 0
    cut = [[j for j in g if j != 0] for g in graph]
    hops, _, _ = settle_hops(graph, 5)
    H = tree.unreached(5)
    hops_cut, parents_cut, _ = settle_hops(cut, 2 * H, hops)
    assert (hops_cut == H).all()
    assert parents_cut.tolist() == slots(cut)[1].tolist()
    healed, _, _ = settle_hops(graph, 5, hops_cut)  # and back to the shortest paths when the link heals
    assert healed.tolist() == bfs(graph).tolist()


def speed_lag(use_tree: bool, delay_s: float = 0.2, dt: float = 0.01, T: float = 60.0) -> float:
    """Consensus on the reference speed (3.28) over Sim I's graph 3 (the path) with every neighbour's
    v̂_j, v̂̇_j arriving ``delay_s`` late and used as published (the reference's own undelayed): the
    largest |v̂_k − v0| over the last half. (Moved over their whole lag along their rates, the graph's
    estimates diverge at 0.2 s, as docs/network.md found for the whole swarm; the parents' track to 3 mm.)"""
    graph = SIM1[2]
    N, lag = len(graph), round(delay_s / dt)
    nbr, mask = slots(graph)
    if use_tree:
        _, mask, _ = settle_hops(graph, N)
    steps = round(T / dt)
    t = np.arange(steps + 1) * dt
    v0 = 0.4 + 0.2 * np.cos(0.2 * t)
    v0_dot = -0.04 * np.sin(0.2 * t)
    v = np.full(N, 0.4)
    hist_v = np.tile(v, (steps + 1, 1))
    hist_d = np.zeros((steps + 1, N))
    worst = 0.0
    for n in range(steps):
        p = max(0, n - lag)
        nv = np.concatenate([[v0[n]], hist_v[p]])[nbr]  # as published (the reference's own: undelayed)
        nd = np.concatenate([[v0_dot[n]], hist_d[p]])[nbr]
        inv = 1.0 / mask.sum(-1)
        rate = estimators.speed_rate(v, nv, nd, mask, inv, 3.0)
        v = v + dt * rate
        hist_v[n + 1], hist_d[n + 1] = v, rate
        if t[n] > T / 2:
            worst = max(worst, float(np.abs(v - v0[n + 1]).max()))
    return worst


def test_delayed_speed_consensus_lags_less_on_the_parents():
    """The mechanism of docs/network.md ("Steady state through radio links"): at 200 ms per hop the
    path's speed estimates lag the reference several times more on the whole graph than on the parents."""
    on_graph, on_tree = speed_lag(False), speed_lag(True)  # measured: 0.150 and 0.032 m/s
    assert on_tree < 0.5 * on_graph, (on_tree, on_graph)
    assert speed_lag(False, delay_s=0.0) < 1e-3 and speed_lag(True, delay_s=0.0) < 1e-3  # undelayed both track
