"""Shortest-path consensus: the laws of chapter 3 on a spanning tree of the graph (beyond the thesis; issue 16).

Why. The means of (3.27)-(3.30) hand each neighbour's rate to agent k whole (the terms ẑ̇_j, v̂̇_j,
ψ̂̇_j, Ĝ̈_j over 1/|N̄_k|). Written for all agents, the rates solve x = P x + g with P the graph's
averaging matrix without the reference (:mod:`swarm.core.coupling`), so what the reference does
reaches agent k through (I − P)⁻¹: a random walk on the graph that ends only at a pinned agent's
reference slot. Its expected length from k, the k-th entry of (I − P)⁻¹·1, is how many hops of
delay the reference's motion takes to reach k when every hop is delayed: for Sim I's four graphs
10, 10, 25 and 14 (the undirected path and the two cycles are the longest), against the 5 hops of the
shortest path. Through radio links (100 ms per link, a state 200 ms agent to agent) that is seconds
of lag, and Sim I's error rises above 0.5 m in every phase of graphs 3 and 4 (docs/network.md,
"Steady state through radio links").

What. Each agent k publishes its hop count h_k, the length of its shortest path to the reference
over the graph it hears: h_0 = 0 for the reference, and per tick

    h_k = min(H, 1 + min_{j ∈ N̄_k} h_j),        parents P_k = {j ∈ N̄_k : h_j = h_k − 1},

from the counts its neighbours published (a distributed Bellman-Ford, one hop per tick and
link delay; no extra message: the count travels in :class:`swarm.transport.messages.AgentState`).
The laws (3.27)-(3.31) then run on P_k instead of N̄_k: with every agent's parents the graph used is
a tree (more exactly a DAG of shortest paths) rooted at the reference, whose L̄ = L + B is
triangular with a positive diagonal, invertible as Lemma 3.1 needs; its P is nilpotent, so (I − P)⁻¹
is a finite sum and the reference's motion reaches k after exactly h_k hops. The graph's strong
connectivity (Assumption 3.1) is not used by the subgraph; the convergence on it under delay is
measured, not proven (docs/network.md). An agent that cannot reach the reference (a partition: the
counts of a cut-off group count up to H = N + 1 within N hops) has h_k = H and uses all of N̄_k,
the thesis's laws among themselves; its counts come down when the link heals.

Counts that are unknown (a sender that publishes none, the first tick) are H. Undelayed, Sim I on
the tree settles as on the graph (below 0.5 m at 128.8 s against 128.3 s).
"""

from __future__ import annotations

import numpy as np


def unreached(n_agents: int) -> int:
    """H: the hop count of an agent with no known path to the reference (N + 1 for N agents)."""
    return int(n_agents) + 1


def hops_and_parents(slot_hops: np.ndarray, mask: np.ndarray, H: int) -> tuple[np.ndarray, np.ndarray]:
    """(h_k, P_k) from the hop counts ``slot_hops`` (..., M) of the slots (0 for the reference's slot)
    and the slots with data ``mask`` (..., M) bool: h_k = min(H, 1 + min over the mask), the parents
    the slots of the mask at h_k − 1, or the whole mask when h_k = H (no path: the thesis's laws).
    Returns h (...) int and the parents' mask (..., M) bool."""
    hops = np.asarray(slot_hops, dtype=np.int64)
    mask = np.asarray(mask, dtype=bool)
    seen = np.where(mask, hops, H)
    h = np.minimum(H, 1 + seen.min(axis=-1, initial=H))
    parents = mask & (hops == (h - 1)[..., None])
    return h, np.where((h < H)[..., None], parents, mask)
