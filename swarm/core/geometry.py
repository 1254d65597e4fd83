"""Planar geometry shared by every law.

| symbol            | function              | meaning                                             |
|-------------------|-----------------------|-----------------------------------------------------|
| R(φ)              | :func:`rot`           | counter-clockwise rotation by φ (sec. 3.4)          |
| u(ψ)              | :func:`unit`          | [cos ψ, sin ψ]ᵀ (Lemma 3.3)                         |
| R(π/2)u(ψ)        | :func:`unit_perp`     | [−sin ψ, cos ψ]ᵀ                                     |
| sat_I(c)          | :func:`sat`           | projection of c onto I = [I⁻, I⁺] (Theorem 3.1)    |
| a × b             | :func:`cross`         | scalar cross product a_x b_y − a_y b_x              |
| wrap to (−π, π]   | :func:`wrap`          | the heading-error space χ of (3.18)                 |

Shapes: vectors are ``(..., 2)``, matrices ``(..., 2, 2)``, angles ``(...)``.
"""

from __future__ import annotations

import numpy as np

TAU = 2.0 * np.pi


def rot(phi: np.ndarray | float) -> np.ndarray:
    """R(φ): ``(..., 2, 2)`` counter-clockwise rotation matrices for angles ``(...)`` in rad."""
    c = np.cos(phi)
    s = np.sin(phi)
    return np.stack((np.stack((c, -s), axis=-1), np.stack((s, c), axis=-1)), axis=-2)


def unit(psi: np.ndarray | float) -> np.ndarray:
    """u(ψ) = [cos ψ, sin ψ]ᵀ, shape ``(..., 2)``."""
    return np.stack((np.cos(psi), np.sin(psi)), axis=-1)


def unit_perp(psi: np.ndarray | float) -> np.ndarray:
    """R(π/2) u(ψ) = [−sin ψ, cos ψ]ᵀ, shape ``(..., 2)``."""
    return np.stack((-np.sin(psi), np.cos(psi)), axis=-1)


def perp(x: np.ndarray) -> np.ndarray:
    """R(π/2) x for vectors ``(..., 2)``."""
    return np.stack((-x[..., 1], x[..., 0]), axis=-1)


def rotate_vec(phi: np.ndarray | float, x: np.ndarray) -> np.ndarray:
    """R(φ) x for vectors ``x`` of shape ``(..., 2)`` and angles broadcastable to ``(...)``."""
    c = np.cos(phi)
    s = np.sin(phi)
    x0 = x[..., 0]
    x1 = x[..., 1]
    return np.stack((c * x0 - s * x1, s * x0 + c * x1), axis=-1)


def conjugate(phi: np.ndarray | float, G: np.ndarray) -> np.ndarray:
    """R(φ) G R(−φ) for matrices ``(..., 2, 2)``.

    Remark 3.5 expresses agent j's matrix in agent k's frame as R(−O_kj) G_j R(O_kj), i.e.
    ``conjugate(-O_kj, G_j)``.
    """
    c = np.cos(phi)
    s = np.sin(phi)
    a, b, cc, d = G[..., 0, 0], G[..., 0, 1], G[..., 1, 0], G[..., 1, 1]
    # R G = [[c a - s cc, c b - s d], [s a + c cc, s b + c d]]; (R G) R(-φ) with R(-φ) = [[c, s], [-s, c]]
    ra, rb, rc, rd = c * a - s * cc, c * b - s * d, s * a + c * cc, s * b + c * d
    return np.stack(
        (np.stack((ra * c - rb * s, ra * s + rb * c), axis=-1), np.stack((rc * c - rd * s, rc * s + rd * c), axis=-1)),
        axis=-2,
    )


def matvec(G: np.ndarray, x: np.ndarray) -> np.ndarray:
    """G x for ``(..., 2, 2)`` matrices and ``(..., 2)`` vectors (cheaper than ``np.matmul`` on tiny arrays)."""
    x0 = x[..., 0]
    x1 = x[..., 1]
    return np.stack((G[..., 0, 0] * x0 + G[..., 0, 1] * x1, G[..., 1, 0] * x0 + G[..., 1, 1] * x1), axis=-1)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Scalar cross product a × b = a_x b_y − a_y b_x of ``(..., 2)`` vectors."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def wrap(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to (−π, π]."""
    a = np.asarray(angle, dtype=float)
    w = np.mod(a + np.pi, TAU) - np.pi
    return np.where(w == -np.pi, np.pi, w)


def sat(c: np.ndarray | float, lower: np.ndarray | float, upper: np.ndarray | float) -> np.ndarray:
    """sat_I(c): the projection of c onto I = [lower, upper] (Theorem 3.1)."""
    return np.minimum(np.maximum(c, lower), upper)


def sigma_max(G: np.ndarray) -> np.ndarray:
    """σ(G): the largest singular value of ``(..., 2, 2)`` matrices, in closed form."""
    a, b, c, d = G[..., 0, 0], G[..., 0, 1], G[..., 1, 0], G[..., 1, 1]
    s1 = a * a + b * b + c * c + d * d
    det = a * d - b * c
    return np.sqrt(0.5 * (s1 + np.sqrt(np.maximum(s1 * s1 - 4.0 * det * det, 0.0))))
