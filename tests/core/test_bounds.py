"""The intervals of (3.19) from Assumption 3.5, and the refusals that name the failing inequality."""

import numpy as np
import pytest

from swarm.core import bounds
from swarm.core.expr import Signal
from swarm.core.reference import ReferenceSpec, reference_on_grid
from swarm.errors import AssumptionError


def straight(v0="0.5", omega0="0", scale="1"):
    om = Signal.from_text(omega0)
    g = Signal.from_text(scale, variables=("t", "psi0"), rates={"psi0": om.expr})
    z = Signal.from_text("0")
    spec = ReferenceSpec((0.0, 0.0), 0.0, Signal.from_text(v0), om, (g, z, z, g))
    return reference_on_grid(spec, np.linspace(0, 100, 2001))


def test_straight_line_by_hand():
    # v0 = 0.5, ω0 = 0, G0 = I: ṙ*_k = v0 u(ψ0), 𝓕_k = 0, v̌⁺ = v_max = 0.5; W is [0, 0] widened by 1e-3
    b = bounds.derive_intervals(straight(), np.array([5.0, 5.0]), np.array([0.0, 1.0]), "tracking", -1.0, 1.0, -2.0, 2.0, 2.0)
    iv = b.intervals
    assert b.v_check_hi == pytest.approx(0.5)
    assert (iv.V_lo, iv.V_hi, iv.X_hi) == pytest.approx((-0.5, 0.5, 0.5))
    assert (iv.W_lo, iv.W_hi) == pytest.approx((-1e-3, 1e-3))
    # ϑ⁺ = ω⁺ − W⁺ − 3 v̌⁺/√(2γ1) = 2 − 0.001 − 0.75
    assert iv.vartheta_hi == pytest.approx(2 - 1e-3 - 0.75)


def test_scaling_enters_v_check():
    # G0 = (1 + 0.4 sin(0.02t)) I: σ(Ġ0) ≤ 0.008, so v̌⁺ = 0.5 + 5·0.008 (ω0 = 0)
    b = bounds.derive_intervals(
        straight(scale="1 + 0.4*sin(0.02*t)"), np.array([5.0]), np.array([0.0]), "tracking", -1.0, 1.0, -2.0, 2.0, 2.0
    )
    assert b.v_check_hi == pytest.approx(0.5 + 5 * 0.008, rel=1e-4)


def test_refusals_say_which_inequality_and_by_how_much():
    ref = straight()
    with pytest.raises(AssumptionError, match=r"Assumption 3.2 fails: v0 ranges over \[0.5, 0.5\]"):
        bounds.derive_intervals(ref, np.array([5.0]), np.array([0.0]), "tracking", -0.4, 0.4, -2, 2, 2.0)
    # d = 40 with σ(Ġ0) ≤ 0.4·0.02: v̌⁺ = 0.5 + 40·0.008 = 0.82, so v⁺ = 0.6 is short by 0.22 m/s
    with pytest.raises(AssumptionError, match=r"v̌⁺ = ±0.82 m/s.*short by 0.22 m/s") as exc:
        bounds.derive_intervals(
            straight(scale="1 + 0.4*sin(0.02*t)"), np.array([40.0]), np.array([0.0]), "tracking", -0.6, 0.6, -9, 9, 2.0
        )
    assert exc.value.field == "$.limits.v_max_m_s"
    # ω⁺ must exceed W⁺ + 3v̌⁺/√(2γ1) = 0.001 + 0.75: ω⁺ = 0.7 is short by 0.051 rad/s
    with pytest.raises(AssumptionError, match=r"ω bound under Theorem 3.1 fails.*short by 0.051 rad/s"):
        bounds.derive_intervals(ref, np.array([5.0]), np.array([0.0]), "tracking", -1.0, 1.0, -0.7, 0.7, 2.0)


def test_vanishing_desired_speed_needs_a_practical_W():
    # a pattern so large that ṙ*_k passes near zero: v0 = 0.5, ω0 = 0.1, d = 5 → |ṙ*| = |0.5 ± 0.5| vanishes
    om = Signal.from_text("0.1")
    g = Signal.from_text("1", variables=("t", "psi0"), rates={"psi0": om.expr})
    z = Signal.from_text("0")
    ref = reference_on_grid(ReferenceSpec((0.0, 0.0), 0.0, Signal.from_text("0.5"), om, (g, z, z, g)), np.linspace(0, 50, 1001))
    phi = np.array([np.pi / 2])  # ċ*_k = ω0 u(ψ0 + π) = −ω0 u(ψ0): ṙ* = (v0 − d ω0) u(ψ0) = 0
    with pytest.raises(AssumptionError, match="W_rad_s"):
        bounds.derive_intervals(ref, np.array([5.0]), phi, "tracking", -3, 3, -9, 9, 2.0)
    b = bounds.derive_intervals(ref, np.array([5.0]), phi, "tracking", -3, 3, -9, 9, 2.0, W_override=(-1.0, 1.0))
    assert b.W_from_config and b.warnings and "outside the theorem" in b.warnings[0]
