"""The constrained controller (3.19)/(4.14) and the Sim VIII baseline (complex vectors, [α, β] matrices).

| equation         | function                      | meaning                                                   |
|------------------|-------------------------------|-----------------------------------------------------------|
| sec. 3.4.3       | :func:`desired_velocity`      | w_k = v̂_k u(ψ̂_k) + d*_k Ĝ_k ẑ_k + d*_k Ĝ̇_k ĉ_k and ẇ_k     |
| sec. 3.4.3, R3.6 | :func:`unicycle_form`         | v̌_k = |w_k|, ψ̌_k = ∠w_k, ω̌_k = w_k × ẇ_k / max(|w_k|², ε²) |
| (3.17)           | :func:`transformed_error`     | [x̃, ỹ] = R(−ψ_k) ê_k, ψ̃ = ψ̌ − ψ_k wrapped to (−π, π]      |
| (3.19), (4.14)   | :func:`constrained_control`   | saturated (v_k, ω_k)                                      |
| [16, 17]         | :func:`integrator_control`    | single-integrator design mapped to the unicycle (baseline)|
"""

from __future__ import annotations

import numpy as np

from swarm.core.geometry import apply, sat, wrap
from swarm.core.state import Intervals


def desired_velocity(
    v_hat: np.ndarray,
    v_hat_dot: np.ndarray,
    psi_hat: np.ndarray,
    psi_hat_dot: np.ndarray,
    d_star: np.ndarray,
    G_hat: np.ndarray,
    G_hat_dot: np.ndarray,
    G_hat_ddot: np.ndarray,
    c_hat: np.ndarray,
    z_hat: np.ndarray,
    z_hat_dot: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """w_k = v̂_k u(ψ̂_k) + d*_k Ĝ_k ẑ_k + d*_k Ĝ̇_k ĉ_k (the estimate of ṙ*_k, sec. 3.4.3) and

    ẇ_k = v̂̇_k u(ψ̂_k) + v̂_k ψ̂̇_k R(π/2)u(ψ̂_k) + d*_k (Ĝ_k ẑ̇_k + 2 Ĝ̇_k ẑ_k + Ĝ̈_k ĉ_k).
    Complex (...), m/s and m/s².
    """
    u = np.exp(1j * psi_hat)
    w = v_hat * u + d_star * (apply(G_hat, z_hat) + apply(G_hat_dot, c_hat))
    w_dot = (v_hat_dot + 1j * v_hat * psi_hat_dot) * u + d_star * (
        apply(G_hat, z_hat_dot) + 2.0 * apply(G_hat_dot, z_hat) + apply(G_hat_ddot, c_hat)
    )
    return w, w_dot


def unicycle_form(w: np.ndarray, w_dot: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unicycle form of a velocity: v̌ = |w|, ψ̌ = ∠w, ω̌ = ψ̌̇ = (w × ẇ)/|w|².

    Remark 3.6: |w|² is regularised as max(|w|², ε²). THESIS-NOTES: ε = 0.02 m/s flips the heading
    target at a near-cusp; 1e-3 avoids that and saturation clips the spikes it allows.
    """
    speed2 = w.real**2 + w.imag**2
    omega_check = (np.conj(w) * w_dot).imag / np.maximum(speed2, eps * eps)
    return np.sqrt(speed2), np.angle(w), omega_check


def transformed_error(e_hat: np.ndarray, psi: np.ndarray, psi_check: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(3.17): x̃_k + i ỹ_k = e^{−iψ_k} ê_k, and ψ̃_k = ψ̌_k − ψ_k wrapped to (−π, π] (the space χ of (3.18))."""
    body = np.exp(-1j * psi) * e_hat
    return body.real, body.imag, wrap(psi_check - psi)


def constrained_control(
    v_check: np.ndarray,
    omega_check: np.ndarray,
    x_tilde: np.ndarray,
    y_tilde: np.ndarray,
    psi_tilde: np.ndarray,
    gamma1: float,
    gamma2: float,
    gamma3: float,
    iv: Intervals,
    saturate: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The constrained control input, eq. (3.19) (identical to (4.14)):

    ω_k = sat_W(ω̌_k) + sat_V(v̌_k) ỹ_k (2 − cos ψ̃_k) / (γ1 + ½x̃_k² + ½ỹ_k²) + sat_ϑ(γ2 sin ψ̃_k)
    v_k = sat_V(v̌_k) cos ψ̃_k + sat_X(γ3 x̃_k)

    With ``saturate=False`` every sat is the identity (the Sim V baseline). With saturation the
    result is finally clamped to [v−, v+] × [ω−, ω+]; the third output marks where that clamp
    changed anything (it never should when the intervals satisfy Assumption 3.5).
    """
    cos_t = np.cos(psi_tilde)
    sin_t = np.sin(psi_tilde)
    if saturate:
        sv = sat(v_check, iv.V_lo, iv.V_hi)
        sw = sat(omega_check, iv.W_lo, iv.W_hi)
        turn = sat(gamma2 * sin_t, -iv.vartheta_hi, iv.vartheta_hi)
        push = sat(gamma3 * x_tilde, -iv.X_hi, iv.X_hi)
    else:
        sv, sw, turn, push = v_check, omega_check, gamma2 * sin_t, gamma3 * x_tilde
    omega = sw + sv * y_tilde * (2.0 - cos_t) / (gamma1 + 0.5 * (x_tilde * x_tilde + y_tilde * y_tilde)) + turn
    v = sv * cos_t + push
    if not saturate:
        return v, omega, np.zeros(np.shape(v), dtype=bool)
    v_out = sat(v, iv.v_lo, iv.v_hi)
    omega_out = sat(omega, iv.omega_lo, iv.omega_hi)
    clamped = (v_out != v) | (omega_out != omega)
    return v_out, omega_out, clamped


def integrator_control(
    w: np.ndarray,
    w_dot: np.ndarray,
    e_hat: np.ndarray,
    e_hat_dot_free: np.ndarray,
    psi: np.ndarray,
    k_p: float,
    k_psi: float,
    eps: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Baseline of Sim VIII: the single-integrator design ṙ_k = μ_k = w_k + k_p ê_k of [16, 17],
    mapped to the unicycle by v_k = μ_k · u(ψ_k), ω_k = (μ_k × μ̇_k)/|μ_k|² + k_ψ sin(∠μ_k − ψ_k).

    ``e_hat_dot_free`` is ê̇_k without the −v_k u(ψ_k) term (added here with the v just chosen).
    Unsaturated by design: the 1/|μ|² of the model transformation is where its large inputs come from.
    """
    mu = w + k_p * e_hat
    u = np.exp(1j * psi)
    v = (np.conj(u) * mu).real
    mu_dot = w_dot + k_p * (e_hat_dot_free - v * u)
    speed2 = mu.real**2 + mu.imag**2
    omega = (np.conj(mu) * mu_dot).imag / np.maximum(speed2, eps * eps) + k_psi * np.sin(np.angle(mu) - psi)
    return v, omega
