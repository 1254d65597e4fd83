"""State, neighbour data and parameters of one agent's laws.

Glossary (symbol, field, shape, units, frame). ``...`` is any leading batch shape; ``M`` the padded
neighbour axis. Vectors are complex ``(...)`` and 2×2 matrices complex pairs ``(..., 2)`` = [α, β]
(see :mod:`swarm.core.geometry`). Every vector, matrix and angle lives in the frame of the agent that holds it
(Remark 3.5); a neighbour's values are rotated into the receiver's frame by
:func:`swarm.core.estimators.to_own_frame` before any law sees them.

| symbol | field        | shape       | units | meaning                                              |
|--------|--------------|-------------|-------|------------------------------------------------------|
| ĉ_k    | c_hat        | (...) ℂ     | —     | estimate of the unit center vector c*_k (3.27)       |
| ẑ_k    | z_hat        | (...) ℂ     | 1/s   | ĉ̇_k (3.27)                                            |
| v̂_k    | v_hat        | (...)       | m/s   | estimate of v0 (3.28)                                |
| ψ̂_k    | psi_hat      | (...)       | rad   | estimate of ψ0, unwrapped (3.29)                     |
| Ĝ_k    | G_hat        | (..., 2) ℂ  | —     | estimate of G0 (3.30), as [α, β]                     |
| Ĝ̇_k    | G_hat_dot    | (..., 2) ℂ  | 1/s   | its derivative (3.30)                                |
| ê_k    | e_hat        | (...) ℂ     | m     | estimate of the position error e_k (3.5), (3.31)     |
| θ̂_k    | theta_hat    | (...)       | rad   | order estimator phase, unwrapped (4.5)               |
| ϖ̂_k    | varpi_hat    | (...)       | rad/s | its rate (4.5)                                       |
| w_k    | w            | (...)       | —     | phase weighting parameter (4.4)                      |

The reference (agent 0) enters every law as one more neighbour slot whose values are the reference
signals (Lemmas 3.2/3.3: ĉ_0 = u(ψ_c), v̂_0 = v0, ψ̂_0 = ψ0, Ĝ_0 = G0, ê_0 = 0, d*_0 = 0, φ*_0 = 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np


class EstimatorState(NamedTuple):
    """The integrated state of one agent's laws (see the glossary above)."""

    c_hat: np.ndarray
    z_hat: np.ndarray
    v_hat: np.ndarray
    psi_hat: np.ndarray
    G_hat: np.ndarray
    G_hat_dot: np.ndarray
    e_hat: np.ndarray
    theta_hat: np.ndarray
    varpi_hat: np.ndarray
    w: np.ndarray


class Derivatives(NamedTuple):
    """Time derivatives of :class:`EstimatorState` (ĉ̇ = ẑ, ẑ̇, v̂̇, ψ̂̇, Ĝ̇, Ĝ̈, ê̇, θ̂̇, ϖ̂̇, ẇ)."""

    c_hat: np.ndarray
    z_hat: np.ndarray
    v_hat: np.ndarray
    psi_hat: np.ndarray
    G_hat: np.ndarray
    G_hat_dot: np.ndarray
    e_hat: np.ndarray
    theta_hat: np.ndarray
    varpi_hat: np.ndarray
    w: np.ndarray


class NeighbourView(NamedTuple):
    """Neighbour data of agent k, already in agent k's frame, padded to ``M`` slots.

    ``mask`` (..., M): slot is in N̄_k (3.27)-(3.31), the reference slot included when pinned.
    ``phase_mask`` (..., M): slot is in N_k (agents only) for (4.4)-(4.5).
    ``r_rel`` (..., M) ℂ: sensed position of j relative to k, r_jk^k = R(−O_k)(r_j − r_k), m.
    ``flow_in`` (..., M): the phase penalty flow f_jk that neighbour j hands to k (4.4).
    The rest mirror :class:`EstimatorState` plus the derivatives each neighbour published
    (z_hat_dot, v_hat_dot, psi_hat_dot, G_hat_ddot) and its pattern constants (d_star, phi_star).
    ``weight`` (..., M) in [0, 1] or None: how much each slot of ``mask`` counts in the sums of
    (3.27)-(3.31) (:func:`swarm.core.laws.agent_update`); None: every slot of ``mask`` fully (the thesis).
    """

    mask: np.ndarray
    phase_mask: np.ndarray
    d_star: np.ndarray
    phi_star: np.ndarray
    c_hat: np.ndarray
    z_hat: np.ndarray
    z_hat_dot: np.ndarray
    v_hat: np.ndarray
    v_hat_dot: np.ndarray
    psi_hat: np.ndarray
    psi_hat_dot: np.ndarray
    G_hat: np.ndarray
    G_hat_dot: np.ndarray
    G_hat_ddot: np.ndarray
    e_hat: np.ndarray
    r_rel: np.ndarray
    theta_hat: np.ndarray
    w: np.ndarray
    flow_in: np.ndarray
    weight: np.ndarray | None = None


class OwnData(NamedTuple):
    """What agent k knows of itself: pattern constants and its own heading.

    ``d_star`` (...): d*_k, m. ``phi_star`` (...): the phase used in relative phases, rad — the
    alignment phase φ*_k for tracking (THESIS-NOTES: never φ^r there), the pattern phase φ^r_k for
    rotating (4.2). ``psi`` (...): own heading ψ_k^k in own frame, rad.
    """

    d_star: np.ndarray
    phi_star: np.ndarray
    psi: np.ndarray


@dataclass(frozen=True, slots=True)
class Intervals:
    """Saturation intervals of (3.19): W = [W_lo, W_hi], V = [V_lo, V_hi], X = [−X_hi, X_hi], ϑ = [−vartheta_hi, vartheta_hi].

    ``v_lo``/``v_hi``/``omega_lo``/``omega_hi`` are the input limits [v−, v+] × [ω−, ω+]; the
    controller's output is clamped to them as a last line of defence (by construction of the
    intervals that clamp is never active; :func:`swarm.core.control.constrained_control` reports it).
    """

    v_lo: float
    v_hi: float
    omega_lo: float
    omega_hi: float
    W_lo: float
    W_hi: float
    V_lo: float
    V_hi: float
    X_hi: float
    vartheta_hi: float


@dataclass(frozen=True, slots=True)
class LawParams:
    """Gains and switches of the laws (chapter 5 names).

    ``mode``: ``"tracking"`` (chapter 3) or ``"rotating"`` (chapter 4).
    ``controller``: ``"thesis"`` (3.19)/(4.14) or ``"integrator"`` (the single-integrator design of
    [16, 17] mapped to the unicycle; the Sim VIII baseline). ``saturate``: False removes every
    saturation (Sim V baseline). ``flow_exchange``: False keeps w_k constant (Sim VII baseline).
    """

    mode: str = "tracking"
    alpha1: float = 2.0
    alpha2: float = 1.0
    beta1: float = 3.0
    beta2: float = 3.0
    beta3: float = 2.0
    beta4: float = 1.0
    beta5: float = 5.0
    gamma1: float = 2.0
    gamma2: float = 0.8
    gamma3: float = 1.0
    c1: float = 2.0
    c2: float = 1.0
    delta: float = 0.3
    varpi0: float = 0.1
    w_lower: float = 1.0
    w_upper: float = 5.0
    flow_exchange: bool = True
    saturate: bool = True
    controller: str = "thesis"
    k_integrator: float = 1.0
    k_heading: float = 2.0
    eps_velocity: float = 1e-3
    zeta_eps: float = 1e-6
    intervals: Intervals = field(default_factory=lambda: Intervals(-2, 2, -2, 2, -1, 1, -1.5, 1.5, 0.5, 0.5))


def zeros_state(shape: tuple[int, ...] = ()) -> EstimatorState:
    """An all-zero :class:`EstimatorState` of leading shape ``shape`` (Ĝ = I, i.e. [1, 0])."""
    eye = np.zeros((*shape, 2), dtype=complex)
    eye[..., 0] = 1.0
    z = np.zeros(shape)
    zc = np.zeros(shape, dtype=complex)
    return EstimatorState(
        c_hat=zc.copy(),
        z_hat=zc.copy(),
        v_hat=z.copy(),
        psi_hat=z.copy(),
        G_hat=eye,
        G_hat_dot=np.zeros((*shape, 2), dtype=complex),
        e_hat=zc.copy(),
        theta_hat=z.copy(),
        varpi_hat=z.copy(),
        w=np.ones(shape),
    )


def euler_advance(state: EstimatorState, deriv: Derivatives, dt: float) -> EstimatorState:
    """x ← x + dt·ẋ for every field (the distributed agent's integration step)."""
    return EstimatorState(*(x + dt * dx for x, dx in zip(state, deriv, strict=True)))
