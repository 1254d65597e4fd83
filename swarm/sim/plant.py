"""Unicycle kinematics (3.1): ṙ_k = v_k u(ψ_k), ψ̇_k = ω_k.

| equation | function                  |
|----------|---------------------------|
| (3.1)    | :func:`step_unicycle`     |
| —        | :func:`step_actuator_lag` |

Positions are world-frame metres ``(..., 2)``; headings rad ``(...)``, counter-clockwise from +x.
"""

from __future__ import annotations

import numpy as np


def step_unicycle(
    r: np.ndarray, psi: np.ndarray, v: np.ndarray, omega: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Integrate (3.1) exactly over ``dt`` with (v, ω) held constant: the motion is an arc.

    ``r``: (..., 2) m; ``psi``, ``v``, ``omega``: (...) rad, m/s, rad/s. Returns (r', ψ') with ψ'
    unwrapped (ψ + ω dt). For |ω dt| below 1e-9 the straight-line limit is used.
    """
    dpsi = omega * dt
    small = np.abs(dpsi) < 1e-9
    safe = np.where(small, 1.0, dpsi)
    # ∫₀^dt v u(ψ + ω s) ds = v dt · [sin(ψ+Δ) − sin ψ, cos ψ − cos(ψ+Δ)] / Δ
    psi1 = psi + dpsi
    fx = np.where(small, np.cos(psi + 0.5 * dpsi), (np.sin(psi1) - np.sin(psi)) / safe)
    fy = np.where(small, np.sin(psi + 0.5 * dpsi), (np.cos(psi) - np.cos(psi1)) / safe)
    step = (v * dt)[..., None] * np.stack((fx, fy), axis=-1)
    return r + step, psi1


def step_actuator_lag(actual: np.ndarray, commanded: np.ndarray, tau_s: float, dt: float) -> np.ndarray:
    """First-order actuator lag τ ẋ = x_cmd − x, integrated exactly over ``dt`` (τ = 0: no lag)."""
    if tau_s <= 0.0:
        return np.asarray(commanded, dtype=float)
    a = np.exp(-dt / tau_s)
    return a * actual + (1.0 - a) * commanded
