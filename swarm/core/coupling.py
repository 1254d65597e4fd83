"""The exact joint solve of the neighbour-derivative terms (validation only; ARCHITECTURE §1).

(3.27)-(3.30) put neighbours' derivatives on the right-hand side: x_k = Σ_{j∈N_k} (1/|N̄_k|) T_kj x_j + g_k,
where g_k holds every other term (the reference's derivative included) and T_kj maps j's frame to
k's: the identity for v̂̇ and ψ̂̇, R(φ*_kj − O_kj) for ẑ̇, X ↦ R(−O_kj) X R(O_kj) for Ĝ̈. Stacked, the
system matrix is a rotated form of L̄ = L + B, invertible by Lemma 3.1. A distributed agent cannot
solve it; it iterates it across ticks (Jacobi). The simulator's exact mode solves it directly here.

| function                      | solves for          |
|-------------------------------|---------------------|
| :func:`solve_scalar`          | v̂̇, ψ̂̇ (3.28), (3.29) |
| :func:`solve_vector`          | ẑ̇ (3.27)            |
| :func:`solve_matrix`          | Ĝ̈ (3.30)           |

Shapes: ``nbr`` (S, N, M) indices into 0..N (0 = reference, excluded from the unknowns),
``weight`` (S, N, M) = mask/|N̄_k|, ``g`` (S, N, ·).
"""

from __future__ import annotations

import numpy as np


def _coupling_blocks(nbr: np.ndarray, weight: np.ndarray, blocks: np.ndarray, size: int) -> np.ndarray:
    """A = I − P with P[k, j] = Σ_m weight[k,m] · blocks[k,m] over slots m whose neighbour is agent j."""
    S, N, M = nbr.shape
    A = np.zeros((S, N, size, N, size))
    s_idx = np.arange(S)[:, None]
    k_idx = np.arange(N)[None, :]
    for m in range(M):
        j = nbr[:, :, m] - 1
        valid = (j >= 0) & (weight[:, :, m] != 0.0)
        jj = np.where(valid, j, 0)
        contrib = np.where(valid[..., None, None], weight[:, :, m, None, None] * blocks[:, :, m], 0.0)
        np.add.at(A, (s_idx, k_idx, slice(None), jj, slice(None)), -contrib)
    eye = np.eye(size)
    for k in range(N):
        A[:, k, :, k, :] += eye
    return A.reshape(S, N * size, N * size)


def solve_scalar(nbr: np.ndarray, weight: np.ndarray, g: np.ndarray) -> np.ndarray:
    """x (S, N) solving x_k = Σ_m weight_km x_{nbr_km} + g_k."""
    S, N, M = nbr.shape
    blocks = np.ones((S, N, M, 1, 1))
    A = _coupling_blocks(nbr, weight, blocks, 1)
    return np.linalg.solve(A, g[..., None])[..., 0]


def solve_vector(nbr: np.ndarray, weight: np.ndarray, angle: np.ndarray, g: np.ndarray) -> np.ndarray:
    """x (S, N, 2) solving x_k = Σ_m weight_km R(angle_km) x_{nbr_km} + g_k (angle = φ*_kj − O_kj)."""
    S, N, M = nbr.shape
    c, s = np.cos(angle), np.sin(angle)
    blocks = np.stack((np.stack((c, -s), -1), np.stack((s, c), -1)), -2)
    A = _coupling_blocks(nbr, weight, blocks, 2)
    return np.linalg.solve(A, g.reshape(S, N * 2, 1)).reshape(S, N, 2)


def solve_matrix(nbr: np.ndarray, weight: np.ndarray, O_rel: np.ndarray, g: np.ndarray) -> np.ndarray:
    """X (S, N, 2, 2) solving X_k = Σ_m weight_km R(−O_km) X_{nbr_km} R(O_km) + g_k.

    Row-major vec(A X B) = (A ⊗ Bᵀ) vec(X); with A = R(−O), B = R(O), Bᵀ = R(−O): block R(−O) ⊗ R(−O).
    """
    S, N, M = nbr.shape
    c, s = np.cos(-O_rel), np.sin(-O_rel)
    R = np.stack((np.stack((c, -s), -1), np.stack((s, c), -1)), -2)
    blocks = np.einsum("...ij,...kl->...ikjl", R, R).reshape(S, N, M, 4, 4)
    A = _coupling_blocks(nbr, weight, blocks, 4)
    return np.linalg.solve(A, g.reshape(S, N * 4, 1)).reshape(S, N, 2, 2)
