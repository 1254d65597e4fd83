"""The exact joint solve of the neighbour-derivative terms (validation only; ARCHITECTURE §1).

(3.27)-(3.30) put neighbours' derivatives on the right-hand side: x_k = Σ_{j∈N_k} (1/|N̄_k|) T_kj x_j + g_k,
where g_k holds every other term (the reference's derivative included) and T_kj maps j's frame to
k's. In complex form every T_kj is a multiplication: 1 for v̂̇, ψ̂̇ and the α part of Ĝ̈,
e^{i(φ*_kj − O_kj)} for ẑ̇, e^{−2iO_kj} for the β part of Ĝ̈. Stacked, the system matrix is a
rotated form of L̄ = L + B, invertible by Lemma 3.1. A distributed agent cannot solve it; it iterates
it across ticks (Jacobi). The simulator's exact mode solves it directly with :func:`solve_coupled`.

Shapes: ``nbr`` (S, N, M) indices into 0..N (0 = the reference, whose terms are already in g),
``weight`` (S, N, M) = mask/|N̄_k| with the reference slot zeroed, ``factor`` (S, N, M), ``g`` (S, N).
"""

from __future__ import annotations

import numpy as np


def solve_coupled(nbr: np.ndarray, weight: np.ndarray, factor: np.ndarray | float, g: np.ndarray) -> np.ndarray:
    """x (S, N) solving x_k = Σ_m weight_km · factor_km · x_{nbr_km} + g_k (real or complex)."""
    S, N, M = nbr.shape
    factor = np.broadcast_to(np.asarray(factor), nbr.shape)
    dtype = np.result_type(factor, g, float)
    A = np.zeros((S, N, N), dtype=dtype)
    s_idx = np.arange(S)[:, None]
    k_idx = np.arange(N)[None, :]
    for m in range(M):
        j = nbr[:, :, m] - 1
        valid = (j >= 0) & (weight[:, :, m] != 0.0)
        np.add.at(A, (s_idx, k_idx, np.where(valid, j, 0)), np.where(valid, -weight[:, :, m] * factor[:, :, m], 0.0))
    A += np.eye(N)
    return np.linalg.solve(A, g[..., None])[..., 0]
