"""Communication graphs: predefined switching graphs with a schedule (Definitions 2.7-2.9) or range
graphs with hysteresis (ARCHITECTURE §4).

Both produce padded neighbour arrays: ``nbr`` (S, N, M) of indices into 0..N where 0 is the
reference (agent 0), ``mask`` (S, N, M) for N̄_k and ``phase_mask`` for N_k (agents only, (4.4)-(4.5)).
Slot 0 is always the reference slot (masked unless the agent is pinned).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def strongly_connected(neighbours: list[list[int]]) -> bool:
    """Assumption 3.1: the graph on agents 1..N (edges j → k for j ∈ N_k, j ≥ 1) is strongly connected."""
    n = len(neighbours)
    fwd = [[] for _ in range(n)]
    back = [[] for _ in range(n)]
    for k, nk in enumerate(neighbours):
        for j in nk:
            if j >= 1:
                fwd[j - 1].append(k)
                back[k].append(j - 1)

    def reach(adj: list[list[int]]) -> int:
        seen = {0}
        stack = [0]
        while stack:
            a = stack.pop()
            for b in adj[a]:
                if b not in seen:
                    seen.add(b)
                    stack.append(b)
        return len(seen)

    return n > 0 and reach(fwd) == n and reach(back) == n


def pad_neighbours(neighbours: list[list[int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(nbr, mask, phase_mask), each (N, M) with M = 1 + max agent-degree, slot 0 the reference."""
    n = len(neighbours)
    m = 1 + max((sum(1 for j in nk if j >= 1) for nk in neighbours), default=0)
    nbr = np.zeros((n, m), dtype=np.int64)
    mask = np.zeros((n, m), dtype=bool)
    for k, nk in enumerate(neighbours):
        mask[k, 0] = 0 in nk
        agents = [j for j in nk if j >= 1]
        nbr[k, 1 : 1 + len(agents)] = agents
        mask[k, 1 : 1 + len(agents)] = True
    phase = mask.copy()
    phase[:, 0] = False
    return nbr, mask, phase


@dataclass
class SwitchingGraphs:
    """σ(t): graph ``sequence[i]`` is active on [times_s[i], times_s[i+1]); the last one stays active."""

    graphs: list[list[list[int]]]
    times_s: list[float]
    sequence: list[int]

    def __post_init__(self) -> None:
        padded = [pad_neighbours(g) for g in self.graphs]
        m = max(p[0].shape[1] for p in padded)
        n = len(self.graphs[0])
        self._nbr = np.zeros((len(padded), n, m), dtype=np.int64)
        self._mask = np.zeros((len(padded), n, m), dtype=bool)
        self._phase = np.zeros((len(padded), n, m), dtype=bool)
        for i, (a, b, c) in enumerate(padded):
            self._nbr[i, :, : a.shape[1]] = a
            self._mask[i, :, : b.shape[1]] = b
            self._phase[i, :, : c.shape[1]] = c
        self._times = np.asarray(self.times_s, dtype=float)
        self._cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    @property
    def max_slots(self) -> int:
        return int(self._nbr.shape[2])

    def index_at(self, t: float) -> int:
        i = int(np.searchsorted(self._times, t + 1e-12, side="right")) - 1
        return self.sequence[max(i, 0)]

    def indices_at(self, t: np.ndarray) -> np.ndarray:
        """:meth:`index_at` for an array of times (the same comparisons, vectorised)."""
        i = np.searchsorted(self._times, np.asarray(t, dtype=float) + 1e-12, side="right") - 1
        return np.asarray(self.sequence, dtype=np.int64)[np.maximum(i, 0)]

    def at(self, t: float, seeds: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(nbr, mask, phase_mask) of the graph active at ``t``, each (seeds, N, M)."""
        key = (self.index_at(t), seeds)
        cached = self._cache.get(key)
        if cached is None:
            g, shape = key[0], (seeds, *self._nbr.shape[1:])
            cached = tuple(np.ascontiguousarray(np.broadcast_to(a[g], shape)) for a in (self._nbr, self._mask, self._phase))
            self._cache[key] = cached
        return cached


class RangeGraph:
    """Neighbours by range with hysteresis: j joins N_k within ``r_in_m`` and leaves beyond ``r_out_m``
    (Lemma 3.5 needs a dwell time between switches; hysteresis provides it). Of the eligible ones the
    ``max_neighbours`` nearest are kept, and hysteresis applies to the links kept. Without truncation
    links are symmetric (a distance is the same both ways), as chapter 4 assumes; truncation can break
    that in dense crowds. Pinned agents always have the reference slot."""

    def __init__(self, n_agents: int, r_in_m: float, r_out_m: float, max_neighbours: int, pinned: list[int]) -> None:
        self.n = n_agents
        self.r_in = r_in_m
        self.r_out = r_out_m
        self.m = max(1, min(max_neighbours, n_agents - 1))
        self.pinned = np.zeros(n_agents, dtype=bool)
        self.pinned[np.asarray(pinned, dtype=int) - 1] = True
        self.dense_limit = 128  # above this many agents a k-d tree replaces the N×N distance matrix (measured break-even)
        self._prev: np.ndarray | None = None  # (S, N, N) bool adjacency (small swarms)
        self._prev_idx: tuple[np.ndarray, np.ndarray] | None = None  # (S, N, m) indices and validity (large swarms)

    @property
    def max_slots(self) -> int:
        return self.m + 1

    def update(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Neighbour arrays for agent positions ``r`` (S, N, 2), world frame, m."""
        S, N, _ = r.shape
        if self.dense_limit < N:
            return self._update_tree(r)
        diff = r[:, None, :, :] - r[:, :, None, :]
        dist = np.sqrt((diff**2).sum(-1))
        np.einsum("sii->si", dist)[...] = np.inf
        adj = dist < self.r_in
        if self._prev is not None:
            adj |= self._prev & (dist < self.r_out)
        # keep the m nearest of the eligible ones; hysteresis applies to the links kept
        d_adj = np.where(adj, dist, np.inf)
        order = np.argsort(d_adj, axis=-1, kind="stable")[..., : self.m]
        valid = np.isfinite(np.take_along_axis(d_adj, order, -1))
        kept = np.zeros_like(adj)
        np.put_along_axis(kept, order, valid, -1)
        self._prev = kept
        return self._assemble(S, N, order + 1, valid)

    def _update_tree(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Large swarms: a k-d tree finds the m nearest within r_out in O(N log N) (no N×N distances)."""
        from scipy.spatial import cKDTree

        S, N, _ = r.shape
        idx_all = np.zeros((S, N, self.m), dtype=np.int64)
        valid_all = np.zeros((S, N, self.m), dtype=bool)
        prev = self._prev_idx
        k_query = min(N, 4 * self.m + 1)
        for s in range(S):
            d, idx = cKDTree(r[s]).query(r[s], k=k_query, distance_upper_bound=self.r_out)
            d, idx = d[:, 1:], idx[:, 1:]
            ok = np.isfinite(d) & (idx < N)
            keep = ok & (d < self.r_in)
            if prev is not None:
                was = (idx[:, :, None] == np.where(prev[1][s], prev[0][s], -1)[:, None, :]).any(-1)
                keep |= ok & was
            # the m nearest eligible (query results are sorted by distance)
            rank = np.cumsum(keep, axis=1)
            keep &= rank <= self.m
            pos = np.argsort(~keep, axis=1, kind="stable")[:, : self.m]
            idx_all[s] = np.take_along_axis(np.where(keep, idx, 0), pos, 1)
            valid_all[s] = np.take_along_axis(keep, pos, 1)
        self._prev_idx = (idx_all, valid_all)
        return self._assemble(S, N, idx_all + 1, valid_all)

    def _assemble(self, S: int, N: int, idx: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        nbr = np.zeros((S, N, self.m + 1), dtype=np.int64)
        mask = np.zeros((S, N, self.m + 1), dtype=bool)
        nbr[:, :, 1:] = np.where(valid, idx, 0)
        mask[:, :, 1:] = valid
        mask[:, :, 0] = self.pinned[None, :]
        phase = mask.copy()
        phase[:, :, 0] = False
        return nbr, mask, phase
