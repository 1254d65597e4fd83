"""Unicycle kinematics (3.1): ṙ_k = v_k u(ψ_k), ψ̇_k = ω_k.

| equation | function                  |
|----------|---------------------------|
| (3.1)    | :func:`step_unicycle`     |
| (3.1)    | :func:`step_unicycle_complex` |
| —        | :func:`step_actuator_lag` |

Positions are world-frame metres ``(..., 2)``; headings rad ``(...)``, counter-clockwise from +x.
"""

from __future__ import annotations

import numpy as np


def step_unicycle(r: np.ndarray, psi: np.ndarray, v: np.ndarray, omega: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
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


def step_unicycle_complex(
    r: np.ndarray, psi: np.ndarray, v: np.ndarray, omega: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`step_unicycle` for positions as complex numbers x + iy: r' = r + v ∫₀^dt e^{i(ψ+ωs)} ds."""
    dpsi = omega * dt
    psi1 = psi + dpsi
    e0 = np.exp(1j * psi)
    e1 = np.exp(1j * psi1)
    small = np.abs(dpsi) < 1e-6
    # (e1 − e0)/(iΔ) → e^{i(ψ+Δ/2)}(1 − Δ²/24) as Δ → 0 (series of sin(Δ/2)/(Δ/2))
    arc = np.where(
        small, np.exp(1j * (psi + 0.5 * dpsi)) * (1.0 - dpsi * dpsi / 24.0), (e1 - e0) / (1j * np.where(small, 1.0, dpsi))
    )
    return r + (v * dt) * arc, psi1


def step_actuator_lag(actual: np.ndarray, commanded: np.ndarray, tau_s: float, dt: float) -> np.ndarray:
    """First-order actuator lag τ ẋ = x_cmd − x, integrated exactly over ``dt`` (τ = 0: no lag)."""
    if tau_s <= 0.0:
        return np.asarray(commanded, dtype=float)
    a = np.exp(-dt / tau_s)
    return a * actual + (1.0 - a) * commanded
