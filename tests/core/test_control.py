"""The controller (3.19): hand-worked cases, and the saturation guarantee as a property."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.core import control
from swarm.core.state import Intervals


def intervals(v_hi=2.0, om_hi=2.0, W=(-0.15, 0.12), V_hi=0.83, gamma1=2.0):
    lateral = 3 * V_hi / np.sqrt(2 * gamma1)
    vartheta = min(om_hi - W[1], W[0] + om_hi) - lateral
    return Intervals(-v_hi, v_hi, -om_hi, om_hi, W[0], W[1], -V_hi, V_hi, v_hi - V_hi, vartheta)


def test_unicycle_form_by_hand():
    # w = [1, 0], ẇ = [0, 2]: v̌ = 1, ψ̌ = 0, ω̌ = (w × ẇ)/|w|² = 2
    v, psi, om = control.unicycle_form(np.array(1 + 0j), np.array(2j), 1e-3)
    assert (v, psi, om) == pytest.approx((1.0, 0.0, 2.0))
    # Remark 3.6: a vanishing w is regularised by ε², not divided by zero
    _, _, om = control.unicycle_form(np.array(0j), np.array(1 + 0j), 1e-3)
    assert np.isfinite(om) and om == 0.0


def test_desired_velocity_by_hand():
    # w = v̂u(ψ̂) + d Ĝ ẑ + d Ĝ̇ ĉ with Ĝ = I, Ĝ̇ = 0, ψ̂ = 0: w = [v̂, 0] + d ẑ
    from swarm.core import geometry as g

    I2, Z = g.mat(np.eye(2)), g.mat(np.zeros((2, 2)))
    w, wd = control.desired_velocity(
        np.array(0.5),
        np.array(0.1),
        np.array(0.0),
        np.array(0.2),
        np.array(2.0),
        I2,
        Z,
        Z,
        np.array(1j),
        np.array(-0.3 + 0j),
        np.array(0.05j),
    )
    assert w == pytest.approx(0.5 - 0.6)
    # ẇ = v̂̇u + v̂ψ̂̇ R(π/2)u + d Ĝ ẑ̇ = [0.1, 0] + [0, 0.1] + 2·[0, 0.05]
    assert wd == pytest.approx(0.1 + 0.2j)


def test_constrained_control_by_hand():
    iv = intervals()
    # x̃ = 0.5, ỹ = 1, ψ̃ = 0, v̌ = 0.5, ω̌ = 0.05:
    # ω = 0.05 + 0.5·1·(2−1)/(2 + 0.125 + 0.5) + 0 ; v = 0.5 + sat(0.5) = 1.0
    v, om, clamped = control.constrained_control(
        np.array(0.5), np.array(0.05), np.array(0.5), np.array(1.0), np.array(0.0), 2.0, 0.8, 1.0, iv
    )
    assert v == pytest.approx(1.0)
    assert om == pytest.approx(0.05 + 0.5 / 2.625)
    assert not clamped
    # the saturations bind: v̌ above V, ω̌ above W, γ3 x̃ above X, γ2 sin ψ̃ above ϑ
    v, om, _ = control.constrained_control(
        np.array(5.0), np.array(3.0), np.array(50.0), np.array(0.0), np.array(np.pi / 2), 2.0, 10.0, 1.0, iv
    )
    assert v == pytest.approx(iv.V_hi * np.cos(np.pi / 2) + iv.X_hi)
    assert om == pytest.approx(iv.W_hi + iv.vartheta_hi)


@settings(max_examples=400, deadline=None)
@given(
    v_check=st.floats(0, 100),
    om_check=st.floats(-1e4, 1e4),
    x=st.floats(-1e4, 1e4),
    y=st.floats(-1e4, 1e4),
    psi_t=st.floats(-np.pi, np.pi),
    gamma2=st.floats(0.01, 50),
    gamma3=st.floats(0.01, 50),
)
def test_output_inside_bounds_by_construction(v_check, om_check, x, y, psi_t, gamma2, gamma3):
    """Theorem 3.1's intervals keep (v, ω) in [v−, v+] × [ω−, ω+] without the final clamp."""
    iv = intervals()
    v, om, clamped = control.constrained_control(
        np.array(v_check), np.array(om_check), np.array(x), np.array(y), np.array(psi_t), 2.0, gamma2, gamma3, iv
    )
    assert not clamped, (v, om)
    assert iv.v_lo - 1e-12 <= v <= iv.v_hi + 1e-12
    assert iv.omega_lo - 1e-12 <= om <= iv.omega_hi + 1e-12


def test_without_saturation_the_bounds_are_not_enforced():
    iv = intervals()
    v, om, clamped = control.constrained_control(
        np.array(10.0), np.array(30.0), np.array(0.0), np.array(0.0), np.array(0.0), 2.0, 0.8, 1.0, iv, saturate=False
    )
    assert (v, om) == pytest.approx((10.0, 30.0))
    assert not clamped
