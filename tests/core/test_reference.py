"""Agent 0: integration of r0, ψ0 and the exact derivatives of the reference signals."""

import itertools

import numpy as np
import pytest

from swarm.core import reference as ref
from swarm.core.expr import Signal


def spec(v0="0.5", omega0="0.1", G0=("1", "0", "0", "1"), orientation="natural", psi_c=None, reshapes=()):
    om = Signal.from_text(omega0)
    rates = {"psi0": om.expr}
    return ref.ReferenceSpec(
        r0_0=(1.0, 2.0),
        psi0_0=0.3,
        v0=Signal.from_text(v0),
        omega0=om,
        G0=tuple(Signal.from_text(x, variables=("t", "psi0"), rates=rates) for x in G0),
        orientation=orientation,
        psi_c=Signal.from_text(psi_c) if psi_c else None,
        reshapes=tuple(reshapes),
    )


def test_constant_inputs_draw_the_exact_circle():
    # v0 = 0.5, ω0 = 0.1: a circle of radius 5; r0(t) = r0(0) + (v/ω)[sin(ψ0+ωt) − sin ψ0, cos ψ0 − cos(ψ0+ωt)]
    t = np.linspace(0, 60, 601)
    r, psi = ref.integrate_reference(spec(), t)
    want = np.array([1.0, 2.0]) + 5.0 * np.stack((np.sin(0.3 + 0.1 * t) - np.sin(0.3), np.cos(0.3) - np.cos(0.3 + 0.1 * t)), -1)
    np.testing.assert_allclose(psi, 0.3 + 0.1 * t, atol=1e-12)
    np.testing.assert_allclose(r, want, atol=1e-9)


def test_piecewise_integration_matches_the_whole_grid():
    # the reference process integrates step by step; the simulator on the whole grid: same values
    s = spec(v0="0.4 + 0.2*cos(0.2*t)", omega0="0.015 - 0.01*sin(0.2*t) - t/4000")
    t = np.arange(0, 501) * 0.01
    r_all, p_all = ref.integrate_reference(s, t)
    r_now, p_now = np.array(s.r0_0), s.psi0_0
    for n in range(1, 501):
        r1, p1 = ref.integrate_reference(s, t[n - 1 : n + 1], r_now, p_now)
        r_now, p_now = r1[-1], p1[-1]
    np.testing.assert_allclose(r_now, r_all[-1], atol=1e-12)
    assert p_now == pytest.approx(p_all[-1], abs=1e-12)


def test_integration_in_pieces_of_any_length_is_bit_for_bit_the_whole_grid():
    # the lockstep reference integrates chunks whose ends depend on when the world's ticks arrive:
    # the values must not depend on where the chunks end (a run would not repeat itself otherwise)
    s = spec(v0="0.4 + 0.2*cos(0.2*t)", omega0="0.015 - 0.01*sin(0.2*t) - t/4000")
    t = np.arange(0, 2001) * 0.01
    r_all, p_all = ref.integrate_reference(s, t)
    rng = np.random.default_rng(3)
    for _ in range(3):
        cuts = np.unique(np.concatenate([[0, 2000], rng.integers(1, 2000, 40)]))
        r_now, p_now = np.array(s.r0_0), s.psi0_0
        r_parts, p_parts = [r_now[None, :]], [np.array([p_now])]
        for a, b in itertools.pairwise(cuts.tolist()):
            r1, p1 = ref.integrate_reference(s, t[a : b + 1], r_now, p_now)
            r_parts.append(r1[1:])
            p_parts.append(p1[1:])
            r_now, p_now = r1[-1], p1[-1]
        assert np.array_equal(np.concatenate(r_parts), r_all)
        assert np.array_equal(np.concatenate(p_parts), p_all)


def test_exact_derivatives_of_a_psi0_dependent_G0():
    # Simulation IV's G0 = b I + (a − b) u(ψ0)u(ψ0)ᵀ, derivatives via ψ̇0 = ω0 (chain rule): check by central differences
    a, b = "(1 + 0.25*sin(0.08*t - 4.4))", "(0.6 + 0.4*cos(0.08*t - 4.4))"
    G0 = (
        f"{b} + ({a} - {b})*cos(psi0)**2",
        f"({a} - {b})*cos(psi0)*sin(psi0)",
        f"({a} - {b})*cos(psi0)*sin(psi0)",
        f"{b} + ({a} - {b})*sin(psi0)**2",
    )
    s = spec(v0="0.4 + 0.2*cos(0.2*t)", omega0="0.015 - 0.01*sin(0.2*t) - t/4000", G0=G0)
    h = 1e-3
    t = np.arange(0, 40001) * h
    samples = ref.reference_on_grid(s, t)
    i = 23456
    d1 = (samples.G0[i + 1] - samples.G0[i - 1]) / (2 * h)
    d2 = (samples.G0[i + 1] - 2 * samples.G0[i] + samples.G0[i - 1]) / h**2
    np.testing.assert_allclose(samples.G0_dot[i], d1, atol=1e-6)
    np.testing.assert_allclose(samples.G0_ddot[i], d2, atol=1e-4)
    # v̇0 = −0.04 sin(0.2 t), ω̇0 = −0.002 cos(0.2 t) − 1/4000
    assert samples.v0_dot[i] == pytest.approx(-0.04 * np.sin(0.2 * t[i]))
    assert samples.omega0_dot[i] == pytest.approx(-0.002 * np.cos(0.2 * t[i]) - 1 / 4000)


def test_orientation_modes_give_the_center_vector_and_its_derivatives():
    t = np.linspace(0, 10, 11)
    nat = ref.reference_on_grid(spec(), t)
    np.testing.assert_allclose(nat.psi_c, nat.psi0)
    fixed = ref.reference_on_grid(spec(orientation="fixed", psi_c="3*pi/4"), t)
    np.testing.assert_allclose(fixed.c0, np.tile([np.cos(3 * np.pi / 4), np.sin(3 * np.pi / 4)], (11, 1)), atol=1e-12)
    np.testing.assert_allclose(fixed.c0_dot, 0.0, atol=1e-12)
    pre = ref.reference_on_grid(spec(orientation="predefined", psi_c="3*pi/4*cos(0.05*t)"), t)
    rate = -3 * np.pi / 4 * 0.05 * np.sin(0.05 * t)
    np.testing.assert_allclose(pre.c0_dot, rate[:, None] * np.stack((-np.sin(pre.psi_c), np.cos(pre.psi_c)), -1), atol=1e-12)


def test_reshape_blend_is_smooth_and_ends_at_the_target():
    ev = (ref.ReshapeEvent(10.0, 5.0, (0.5, 0.0, 0.0, 0.5)), ref.ReshapeEvent(12.0, 4.0, (1.0, 0.3, 0.0, 1.0)))
    t = np.linspace(0, 30, 30001)
    M, dM, ddM = ref.reshape_multiplier(t, ev)
    np.testing.assert_allclose(M[0], np.eye(2))
    np.testing.assert_allclose(M[-1], [[1.0, 0.3], [0.0, 1.0]])
    # C²: no jumps in M, Ṁ, M̈ (steps of the sampled curves stay small), and Ṁ is the derivative of M
    assert np.abs(np.diff(dM, axis=0)).max() < 1e-2
    assert np.abs(np.diff(ddM, axis=0)).max() < 1e-2
    np.testing.assert_allclose(np.gradient(M, t, axis=0)[1:-1], dM[1:-1], atol=1e-5)
    # bounded, as Assumption 3.4 needs: |Ṁ| ≤ 1.875 |ΔM| / T
    assert np.abs(dM).max() < 1.875 * 0.5 / 5 + 1.875 * 0.5 / 4 + 1e-9


def test_reference_at_arbitrary_times_is_the_grid_reference_and_a_piecewise_integration():
    """What the launcher's recorder measures against (reference_at) equals, on the dt grid, the
    simulator's reference_on_grid; at any other instants (a real-time reference process publishing
    when its clock says), the values of a step-by-step integration through exactly those instants."""
    s = spec(v0="0.4 + 0.2*cos(0.2*t)", omega0="0.015 - 0.01*sin(0.2*t) - t/4000", G0=("1 + 0.1*sin(t)", "0", "0", "cos(psi0)"),
             reshapes=[ref.ReshapeEvent(3.0, 2.0, (1.5, 0.2, 0.0, 0.5))])
    dt = 0.05
    grid = np.arange(0, 201) * dt
    on_grid = ref.reference_on_grid(s, grid)
    picked = np.array([150, 3, 77, 200, 0, 77])  # any order, repeats
    got = ref.reference_at(s, grid[picked], dt)
    for name in ("r0", "psi0", "G0", "G0_dot", "c0"):
        np.testing.assert_allclose(getattr(got, name), getattr(on_grid, name)[picked], rtol=0, atol=1e-12, err_msg=name)
    rng = np.random.default_rng(3)
    instants = np.cumsum(rng.uniform(0.005, 0.04, 400))  # a 50 Hz-ish clock with jitter, off the grid
    r_now, p_now, t_now, rows = np.array(s.r0_0), s.psi0_0, 0.0, []
    for t in instants:
        r1, p1 = ref.integrate_reference(s, np.array([t_now, t]), r_now, p_now)
        r_now, p_now, t_now = r1[-1], float(p1[-1]), t
        rows.append((*r_now, p_now))
    rows = np.array(rows)
    got = ref.reference_at(s, instants[::-1], dt)
    np.testing.assert_allclose(got.r0[::-1], rows[:, :2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.psi0[::-1], rows[:, 2], rtol=0, atol=1e-9)
    direct = ref.sample_signals(s, instants, rows[:, :2], rows[:, 2])
    np.testing.assert_allclose(got.G0[::-1], direct.G0, rtol=0, atol=1e-9)
    for bad in (np.array([-0.1]), np.array([np.nan]), np.array([[1.0]])):
        with pytest.raises(ValueError):
            ref.reference_at(s, bad, dt)
