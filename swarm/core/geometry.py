"""Planar geometry shared by every law, in complex form.

Inside ``swarm.core`` a plane vector x = [x₁, x₂]ᵀ is the complex number x₁ + i x₂, and a real 2×2
matrix G is the pair (α, β) with G z = α z + β z̄ (α = ((a+d) + i(c−b))/2, β = ((a−d) + i(c+b))/2 for
G = [[a, b], [c, d]]). Then R(φ) x = e^{iφ} x, and R(φ) G R(−φ) = (α, e^{2iφ} β): the frame changes
of Remark 3.5 are single multiplications. Conversions to and from real arrays happen at the edges.

| symbol              | function                | meaning                                                 |
|---------------------|-------------------------|---------------------------------------------------------|
| u(ψ)                | :func:`unit`            | e^{iψ} = [cos ψ, sin ψ]ᵀ (Lemma 3.3)                    |
| R(φ) x              | :func:`rotate`          | e^{iφ} x, counter-clockwise (sec. 3.4)                  |
| R(φ) G R(−φ)        | :func:`conjugate`       | (α, e^{2iφ} β)                                          |
| G x                 | :func:`apply`           | α x + β x̄                                               |
| a × b, a · b        | :func:`cross`, :func:`dot` | Im(ā b), Re(ā b)                                     |
| σ(G)                | :func:`sigma_max`       | |α| + |β|, the largest singular value                   |
| sat_I(c)            | :func:`sat`             | projection of c onto I = [I⁻, I⁺] (Theorem 3.1)        |
| wrap to (−π, π]     | :func:`wrap`            | the heading-error space χ of (3.18)                     |
| real ↔ complex      | :func:`vec`, :func:`real_vec`, :func:`mat`, :func:`real_mat` | edge conversions        |

Shapes: vectors ``(...)`` complex; matrices ``(..., 2)`` complex [α, β]; angles ``(...)`` real.
"""

from __future__ import annotations

import numpy as np

TAU = 2.0 * np.pi


def unit(psi: np.ndarray | float) -> np.ndarray:
    """u(ψ) = e^{iψ}."""
    return np.exp(1j * np.asarray(psi, dtype=float))


def rotate(phi: np.ndarray | float, x: np.ndarray) -> np.ndarray:
    """R(φ) x = e^{iφ} x."""
    return np.exp(1j * np.asarray(phi, dtype=float)) * x


def conjugate(phi: np.ndarray | float, G: np.ndarray) -> np.ndarray:
    """R(φ) G R(−φ) = (α, e^{2iφ} β) for matrices ``(..., 2)``. Remark 3.5: agent j's matrix in
    agent k's frame is R(−O_kj) G_j R(O_kj) = ``conjugate(-O_kj, G_j)``."""
    out = np.array(G, dtype=complex, copy=True)
    out[..., 1] *= np.exp(2j * np.asarray(phi, dtype=float))
    return out


def apply(G: np.ndarray, x: np.ndarray) -> np.ndarray:
    """G x = α x + β x̄ for matrices ``(..., 2)`` and vectors ``(...)``."""
    return G[..., 0] * x + G[..., 1] * np.conj(x)


def compose(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The pair of the product A B: (α_A α_B + β_A β̄_B, α_A β_B + β_A ᾱ_B)."""
    a1, b1, a2, b2 = A[..., 0], A[..., 1], B[..., 0], B[..., 1]
    return np.stack((a1 * a2 + b1 * np.conj(b2), a1 * b2 + b1 * np.conj(a2)), axis=-1)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b = a₁ b₂ − a₂ b₁ = Im(ā b)."""
    return (np.conj(a) * b).imag


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a · b = Re(ā b)."""
    return (np.conj(a) * b).real


def sigma_max(G: np.ndarray) -> np.ndarray:
    """σ(G): the largest singular value |α| + |β| of matrices ``(..., 2)``."""
    return np.abs(G[..., 0]) + np.abs(G[..., 1])


def wrap(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to (−π, π]."""
    a = np.asarray(angle, dtype=float)
    w = np.mod(a + np.pi, TAU) - np.pi
    return np.where(w == -np.pi, np.pi, w)


def sat(c: np.ndarray | float, lower: np.ndarray | float, upper: np.ndarray | float) -> np.ndarray:
    """sat_I(c): the projection of c onto I = [lower, upper] (Theorem 3.1)."""
    return np.minimum(np.maximum(c, lower), upper)


def vec(x: np.ndarray) -> np.ndarray:
    """Real vectors ``(..., 2)`` → complex ``(...)``."""
    x = np.asarray(x, dtype=float)
    return x[..., 0] + 1j * x[..., 1]


def real_vec(z: np.ndarray) -> np.ndarray:
    """Complex ``(...)`` → real vectors ``(..., 2)``."""
    z = np.asarray(z)
    return np.stack((z.real, z.imag), axis=-1)


def mat(G: np.ndarray) -> np.ndarray:
    """Real matrices ``(..., 2, 2)`` → pairs ``(..., 2)`` [α, β]."""
    G = np.asarray(G, dtype=float)
    a, b, c, d = G[..., 0, 0], G[..., 0, 1], G[..., 1, 0], G[..., 1, 1]
    return np.stack((0.5 * ((a + d) + 1j * (c - b)), 0.5 * ((a - d) + 1j * (c + b))), axis=-1)


def real_mat(P: np.ndarray) -> np.ndarray:
    """Pairs ``(..., 2)`` [α, β] → real matrices ``(..., 2, 2)``."""
    P = np.asarray(P)
    al, be = P[..., 0], P[..., 1]
    a = al.real + be.real
    d = al.real - be.real
    c = al.imag + be.imag
    b = be.imag - al.imag
    return np.stack((np.stack((a, b), axis=-1), np.stack((c, d), axis=-1)), axis=-2)
