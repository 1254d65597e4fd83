"""Ordered rotating: the phase penalty flow exchange and the order estimator (chapter 4).

| equation        | function                 | meaning                                                  |
|-----------------|--------------------------|----------------------------------------------------------|
| Def. 4.1        | :func:`phase_penalty`    | ζ_k = Σ_{j∈N_k} (1 − cos θ̃_kj)                           |
| Def. 4.2        | :func:`penalty_flow`     | Φ_k = (w_k − w̲) ζ_k and its split f_kj over neighbours   |
| (4.4)           | :func:`weight_rate`      | ẇ_k = (δ/ζ_k)(−Φ_k + Σ_j f_jk), 0 when ζ_k = 0           |
| (4.4) reset     | :func:`reset_weights`    | w_k back into [w̲, w̄) when it reaches w̄                  |
| (4.5)           | :func:`order_rates`      | θ̂̇_k = ϖ̂_k, ϖ̂̇_k = −c1(ϖ̂_k − ϖ0) − c2 Σ (w_k + w_j) sin θ̃_kj |
| (4.13)          | :func:`center_from_phase`| ĉ_k = u(θ̂_k), ẑ_k, ẑ̇_k                                   |

θ̃_kj = θ̂_k − θ̂_j − φ*_kj with φ*_kj = φ^r_k − φ^r_j; θ̂_j already in k's frame (θ̂_j − O_kj).
"""

from __future__ import annotations

import numpy as np


def phase_errors(theta_hat: np.ndarray, phi_star: np.ndarray, nbr_theta_hat: np.ndarray, nbr_phi_star: np.ndarray) -> np.ndarray:
    """θ̃_kj = (θ̂_k − θ̂_j) − (φ*_k − φ*_j), shape (..., M), rad (unwrapped: used only through sin/cos)."""
    return (theta_hat[..., None] - nbr_theta_hat) - (phi_star[..., None] - nbr_phi_star)


def phase_penalty(theta_tilde: np.ndarray, phase_mask: np.ndarray) -> np.ndarray:
    """Definition 4.1: ζ_k = Σ_{j∈N_k} (1 − cos θ̃_kj) ≥ 0, shape (...)."""
    return np.where(phase_mask, 1.0 - np.cos(theta_tilde), 0.0).sum(axis=-1)


def penalty_flow(
    w: np.ndarray, zeta: np.ndarray, w_lower: float, split: np.ndarray, phase_mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Definition 4.2 and the exchange: Φ_k = (w_k − w̲) ζ_k, f_kj = Φ_k · split_kj.

    ``split`` (..., M): non-negative fractions; they are renormalised over N_k so Σ_j f_kj = Φ_k
    (the thesis partitions at random; the caller draws them). Returns (Φ_k (...), f_kj (..., M)).
    """
    Phi = np.maximum(w - w_lower, 0.0) * zeta
    s = np.where(phase_mask, np.maximum(split, 0.0), 0.0)
    total = s.sum(axis=-1, keepdims=True)
    frac = np.divide(s, total, out=np.zeros_like(s), where=total > 0)
    return Phi, Phi[..., None] * frac


def weight_rate(
    zeta: np.ndarray, Phi: np.ndarray, flow_in: np.ndarray, phase_mask: np.ndarray, delta: float, zeta_eps: float
) -> np.ndarray:
    """Eq. (4.4): ẇ_k = (δ/ζ_k)(−Φ_k + Σ_{j∈N_k} f_jk) if ζ_k ≠ 0, else 0.

    The δ/ζ_k factor is stiff as ζ_k → 0 (THESIS-NOTES): ζ_k below ``zeta_eps`` counts as zero.
    """
    inflow = np.where(phase_mask, flow_in, 0.0).sum(axis=-1)
    active = zeta > zeta_eps
    safe = np.where(active, zeta, 1.0)
    return np.where(active, delta * (inflow - Phi) / safe, 0.0)


def reset_weights(w: np.ndarray, w_lower: float, w_upper: float, draw: np.ndarray) -> np.ndarray:
    """Section 4.4.2: when w_k reaches w̄ it is reset to w̲ + draw·(w̄ − w̲), ``draw`` ∈ [0, 1) (lowers V of (4.6)).

    Also keeps w_k ≥ w̲ (the lower bound (4.4) guarantees in continuous time).
    """
    reset = w >= w_upper
    w = np.where(reset, w_lower + draw * (w_upper - w_lower), w)
    return np.maximum(w, w_lower)


def order_rates(
    varpi_hat: np.ndarray,
    w: np.ndarray,
    theta_tilde: np.ndarray,
    nbr_w: np.ndarray,
    phase_mask: np.ndarray,
    c1: float,
    c2: float,
    varpi0: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Order estimator, eq. (4.5): θ̂̇_k = ϖ̂_k, ϖ̂̇_k = −c1 (ϖ̂_k − ϖ0) − c2 Σ_{j∈N_k} (w_k + w_j) sin θ̃_kj."""
    coupling = np.where(phase_mask, (w[..., None] + nbr_w) * np.sin(theta_tilde), 0.0).sum(axis=-1)
    return varpi_hat, -c1 * (varpi_hat - varpi0) - c2 * coupling


def center_from_phase(
    theta_hat: np.ndarray, varpi_hat: np.ndarray, varpi_hat_dot: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. (4.13): ĉ_k = u(θ̂_k); hence ẑ_k = ĉ̇_k = ϖ̂_k R(π/2) u(θ̂_k) and ẑ̇_k = ϖ̂̇_k R(π/2) u(θ̂_k) − ϖ̂_k² u(θ̂_k).

    Complex: ĉ = e^{iθ̂}, ẑ = iϖ̂ ĉ, ẑ̇ = (iϖ̂̇ − ϖ̂²) ĉ.
    """
    u = np.exp(1j * theta_hat)
    return u, 1j * varpi_hat * u, (1j * varpi_hat_dot - varpi_hat**2) * u


_MASK64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser on uint64 arrays (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        z = x + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def uniform_draw(seed: int, stream: int, agent: np.ndarray, step: np.ndarray | int, other: np.ndarray | int = 0) -> np.ndarray:
    """A reproducible uniform number in [0, 1) for (seed, stream, agent, step, other).

    Counter-based, so a distributed agent and the in-process simulator draw the same random flow
    partitions and weight resets whatever order they evaluate agents in (the lockstep equivalence
    test relies on it). ``stream`` separates uses (1: flow split, 2: weight reset, 3 and 4: the
    simulator's sensing noise, :func:`normal_pair`).
    """
    a = np.asarray(agent).astype(np.uint64)
    s = np.asarray(step).astype(np.uint64)
    o = np.asarray(other).astype(np.uint64)
    with np.errstate(over="ignore"):
        h = _splitmix64(np.uint64(seed & 0xFFFFFFFFFFFFFFFF) ^ (np.uint64(stream) << np.uint64(56)))
        h = _splitmix64(h ^ a)
        h = _splitmix64(h ^ s)
        h = _splitmix64(h ^ o)
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def normal_pair(seed: int, stream: int, agent: np.ndarray | int, step: np.ndarray | int, other: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
    """Two independent standard normal numbers for (seed, stream, agent, step, other): Box-Muller over
    the draws of ``other`` 2·other and 2·other + 1 (:func:`uniform_draw`), r = √(−2 ln(1 − u₁)),
    (r cos 2πu₂, r sin 2πu₂). Counter-based like every draw here, so a run's sensing noise does not
    depend on how its seeds are batched or on the engine (the simulator's streams: 3 relative
    positions, 4 relative orientations)."""
    o = np.asarray(other).astype(np.int64)
    u1 = uniform_draw(seed, stream, agent, step, 2 * o)
    u2 = uniform_draw(seed, stream, agent, step, 2 * o + 1)
    radius = np.sqrt(-2.0 * np.log(1.0 - u1))
    angle = 2.0 * np.pi * u2
    return radius * np.cos(angle), radius * np.sin(angle)


def split_fractions(seed: int, agent: np.ndarray, draw: int, neighbours: np.ndarray) -> np.ndarray:
    """Random partition weights for Φ_k over neighbour ids ``neighbours`` (..., M) for the split
    period ``draw`` (:func:`split_index`; sec. 4.4.1: "randomly partitioning"); renormalised over
    N_k by :func:`penalty_flow`."""
    return uniform_draw(seed, 1, np.asarray(agent)[..., None], draw, neighbours)


def split_index(t_s: float, period_s: float) -> int:
    """Which random flow partition holds at swarm time ``t_s``: the partition is redrawn every
    ``period_s`` seconds (``order.split_period_s``), not every tick, so the strength of the flow
    exchange (4.4) does not depend on the tick rate. Ticks on the grid n·dt land in the period they
    start (a relative tolerance of 1e-9 absorbs n·dt's rounding)."""
    return int(np.floor(t_s / period_s + 1e-9))


def reset_draw(seed: int, agent: np.ndarray, step: int) -> np.ndarray:
    """The draw in [0, 1) that places a reset w_k in [w̲, w̄) (sec. 4.4.2)."""
    return uniform_draw(seed, 2, agent, step)
