"""Stability of the discrete Jacobi step a distributed agent runs (ARCHITECTURE §1).

A distributed agent cannot solve the neighbour-derivative terms of (3.27)-(3.30); at tick n it uses
the derivatives its neighbours published at tick n−1 and advances by forward Euler. For one of the
first-order consensus laws (3.28)/(3.29) the tick map is

    d(n) = P d(n−1) + β C x(n),     x(n+1) = x(n) + h d(n),

with P the neighbour-averaging matrix (P_kj = 1/|N̄_k| for j ∈ N_k) and C x = mean_j (x_j − x_k);
the second-order laws (3.27)/(3.30) add a rate state. In continuous time (h → 0) the delay is
harmless (Lemma 3.1). At a finite tick it is not: where P has eigenvalues near the unit circle
(directed cycles, or bipartite graphs such as a path, whose spectrum reaches −1) the one-tick delay
pushes a root of the tick map out of the unit disc once h·β grows. On Simulation I's path graph the
spectral radius crosses 1 between h = 0.01 s and 0.02 s for the chapter-5 gains.

| function                     | meaning                                                         |
|------------------------------|-----------------------------------------------------------------|
| :func:`tick_map_radius`      | spectral radius of the tick map of every consensus law, one graph |
| :func:`max_stable_dt`        | the largest tick (on a grid) at which every law is stable        |
"""

from __future__ import annotations

import numpy as np


def _averaging(neighbours: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """P (agents only) and C (mean of x_j − x_k over N̄_k, the reference contributing −x_k) for N_k lists (0 = reference)."""
    n = len(neighbours)
    P = np.zeros((n, n))
    C = np.zeros((n, n))
    for k, nk in enumerate(neighbours):
        if not nk:
            continue
        w = 1.0 / len(nk)
        for j in nk:
            C[k, k] -= w
            if j >= 1:
                P[k, j - 1] += w
                C[k, j - 1] += w
    return P, C


def _radius_first_order(P: np.ndarray, C: np.ndarray, h: float, beta: float) -> float:
    n = P.shape[0]
    eye = np.eye(n)
    # state (x(n), d(n−1)) → (x(n+1), d(n))
    M = np.block([[eye + h * beta * C, h * P], [beta * C, P]])
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def _radius_second_order(P: np.ndarray, C: np.ndarray, h: float, gain_rate: float, gain_value: float) -> float:
    n = P.shape[0]
    eye = np.eye(n)
    zero = np.zeros((n, n))
    # a(n) = P a(n−1) + g1 C y(n) + g2 C x(n);  x(n+1) = x + h y;  y(n+1) = y + h a(n); state (x, y, a(n−1))
    A_x = gain_value * C
    A_y = gain_rate * C
    M = np.block([
        [eye, h * eye, zero],
        [h * A_x, eye + h * A_y, h * P],
        [A_x, A_y, P],
    ])
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def tick_map_radius(
    neighbours: list[list[int]],
    h: float,
    beta1: float,
    beta2: float,
    beta3: float,
    beta4: float,
    alpha1: float | None = None,
    alpha2: float | None = None,
) -> float:
    """The largest spectral radius of the tick maps of (3.28), (3.29), (3.30) and, if given, (3.27)
    on the graph ``neighbours`` (N_k lists, 0 = reference) at tick ``h`` s. Below 1: stable."""
    P, C = _averaging(neighbours)
    radii = [_radius_first_order(P, C, h, beta1), _radius_first_order(P, C, h, beta2), _radius_second_order(P, C, h, beta3, beta4)]
    if alpha1 is not None and alpha2 is not None:
        # (3.27) carries rotations R(φ*_kj); they are unitary and leave this bound's structure unchanged
        # for the consistent phases of a pattern (the transformed variables p_k of Lemma 3.2 see plain P).
        radii.append(_radius_second_order(P, C, h, alpha1, alpha2))
    return max(radii)


def max_stable_dt(neighbours: list[list[int]], gains: dict[str, float], grid: np.ndarray | None = None) -> float:
    """The largest tick on ``grid`` (default 1 ms … 0.2 s) at which :func:`tick_map_radius` < 1."""
    grid = np.arange(0.001, 0.2001, 0.001) if grid is None else grid
    best = 0.0
    for h in grid:
        if tick_map_radius(neighbours, float(h), **gains) < 1.0:
            best = float(h)
        else:
            break
    return best
