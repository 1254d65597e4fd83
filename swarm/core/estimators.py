"""Distributed estimators of natural tracking, in the agent's own frame (Remark 3.5).

| equation        | function                       | estimates                     |
|-----------------|--------------------------------|-------------------------------|
| (3.27)          | :func:`center_vector_rates`    | ĉ_k → c*_k                    |
| (3.28)          | :func:`speed_rate`             | v̂_k → v0                      |
| (3.29)          | :func:`heading_rate`           | ψ̂_k → ψ0                      |
| (3.30)          | :func:`affine_accel`           | Ĝ_k → G0 (second order)       |
| (3.31), (4.12)  | :func:`error_observer_rate`    | ê_k → e_k                     |

Every function takes agent k's own values with leading shape ``...`` and its neighbours' values with
shape ``(..., M, ·)`` and a mask ``(..., M)``; vectors are complex, matrices [α, β] pairs
(:mod:`swarm.core.geometry`). The neighbour-derivative terms (ẑ̇_j, v̂̇_j, ψ̂̇_j, Ĝ̈_j) are inputs:
a distributed agent passes the latest ones each neighbour published (a Jacobi step per tick); the
simulator's validation path passes the exact joint solve (:mod:`swarm.core.coupling`).
Frame changes of neighbour data happen before, in :func:`swarm.core.laws.unpack_neighbours`.
"""

from __future__ import annotations

import numpy as np

from swarm.core.geometry import apply


def masked_mean(term: np.ndarray, mask: np.ndarray, inv_n: np.ndarray) -> np.ndarray:
    """(1/|N̄_k|) Σ_{j∈N̄_k} term_j for ``term`` (..., M, *tail) and ``mask`` (..., M)."""
    extra = term.ndim - mask.ndim
    if extra:
        m = mask.reshape(mask.shape + (1,) * extra)
        return (term * m).sum(axis=mask.ndim - 1) * inv_n.reshape(inv_n.shape + (1,) * extra)
    return (term * mask).sum(axis=-1) * inv_n


def center_vector_rates(
    c_hat: np.ndarray,
    z_hat: np.ndarray,
    phi_star: np.ndarray,
    nbr_phi_star: np.ndarray,
    nbr_c_hat: np.ndarray,
    nbr_z_hat: np.ndarray,
    nbr_z_hat_dot: np.ndarray,
    mask: np.ndarray,
    inv_n: np.ndarray,
    alpha1: float,
    alpha2: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Adaptive estimation of the unit center vector, eq. (3.27):

    ĉ̇_k = ẑ_k,
    ẑ̇_k = (1/|N̄_k|) Σ_j [R(φ*_kj) ẑ̇_j + α1 (R(φ*_kj) ẑ_j − ẑ_k) + α2 (R(φ*_kj) ĉ_j − ĉ_k)],

    with φ*_kj = φ*_k − φ*_j (THESIS-NOTES: the alignment phases, not φ^r) and φ*_k0 = φ*_k.
    Returns (ĉ̇_k, ẑ̇_k), complex (...).
    """
    rot = np.exp(1j * (phi_star[..., None] - nbr_phi_star))
    term = rot * (nbr_z_hat_dot + alpha1 * nbr_z_hat + alpha2 * nbr_c_hat) - (alpha1 * z_hat + alpha2 * c_hat)[..., None]
    return z_hat, masked_mean(term, mask, inv_n)


def speed_rate(
    v_hat: np.ndarray, nbr_v_hat: np.ndarray, nbr_v_hat_dot: np.ndarray, mask: np.ndarray, inv_n: np.ndarray, beta1: float
) -> np.ndarray:
    """Consensus on the reference speed, eq. (3.28): v̂̇_k = (1/|N̄_k|) Σ_j [v̂̇_j + β1 (v̂_j − v̂_k)]."""
    return masked_mean(nbr_v_hat_dot + beta1 * (nbr_v_hat - v_hat[..., None]), mask, inv_n)


def heading_rate(
    psi_hat: np.ndarray,
    nbr_psi_hat: np.ndarray,
    nbr_psi_hat_dot: np.ndarray,
    mask: np.ndarray,
    inv_n: np.ndarray,
    beta2: float,
) -> np.ndarray:
    """Consensus on the reference heading, eq. (3.29): ψ̂̇_k = (1/|N̄_k|) Σ_j [ψ̂̇_j + β2 (ψ̂_j − ψ̂_k)].

    Linear in unwrapped angles (THESIS-NOTES); ``nbr_psi_hat`` must already be in k's frame
    (ψ̂_j − O_kj with relative orientations that are consistent around cycles).
    """
    return masked_mean(nbr_psi_hat_dot + beta2 * (nbr_psi_hat - psi_hat[..., None]), mask, inv_n)


def affine_accel(
    G_hat: np.ndarray,
    G_hat_dot: np.ndarray,
    nbr_G_hat: np.ndarray,
    nbr_G_hat_dot: np.ndarray,
    nbr_G_hat_ddot: np.ndarray,
    mask: np.ndarray,
    inv_n: np.ndarray,
    beta3: float,
    beta4: float,
) -> np.ndarray:
    """Second-order consensus on the affine command, eq. (3.30):

    Ĝ̈_k = (1/|N̄_k|) Σ_j [Ĝ̈_j + β3 (Ĝ̇_j − Ĝ̇_k) + β4 (Ĝ_j − Ĝ_k)], pairs (..., 2).
    """
    term = nbr_G_hat_ddot + beta3 * nbr_G_hat_dot + beta4 * nbr_G_hat - (beta3 * G_hat_dot + beta4 * G_hat)[..., None, :]
    return masked_mean(term, mask, inv_n)


def error_observer_rate(
    e_hat: np.ndarray,
    d_star: np.ndarray,
    G_hat: np.ndarray,
    G_hat_dot: np.ndarray,
    c_hat: np.ndarray,
    z_hat: np.ndarray,
    v_hat: np.ndarray,
    psi_hat: np.ndarray,
    v: np.ndarray,
    psi: np.ndarray,
    nbr_e_hat: np.ndarray,
    nbr_r_rel: np.ndarray,
    nbr_d_star: np.ndarray,
    nbr_G_hat: np.ndarray,
    nbr_c_hat: np.ndarray,
    mask: np.ndarray,
    beta5: float,
) -> np.ndarray:
    """Distributed observer of the position error, eq. (3.31) (and (4.12) with ĉ = u(θ̂), ẑ = ϖ̂ R(π/2) u(θ̂)):

    ê̇_k = β5 Σ_{j∈N̄_k} [ê_j − ê_k + r_jk + d*_k Ĝ_k ĉ_k − d*_j Ĝ_j ĉ_j]
          + v̂_k u(ψ̂_k) − v_k u(ψ_k) + d*_k Ĝ_k ẑ_k + d*_k Ĝ̇_k ĉ_k.

    No 1/|N̄_k| factor, as printed. For the reference slot ê_0 = 0 and d*_0 = 0. Complex (...), m/s.
    """
    own = d_star * apply(G_hat, c_hat) - e_hat
    nbr = nbr_e_hat + nbr_r_rel - nbr_d_star * apply(nbr_G_hat, nbr_c_hat)
    count = mask.sum(axis=-1)
    consensus = (nbr * mask).sum(axis=-1) + count * own
    feed = v_hat * np.exp(1j * psi_hat) - v * np.exp(1j * psi)
    return beta5 * consensus + feed + d_star * (apply(G_hat, z_hat) + apply(G_hat_dot, c_hat))
