"""Simulations I-VIII with the thesis's own design: convergence, input bounds at every step, and the
orientation / shape each scenario prescribes (sec. 5.1-5.2). One run per config file (its own seed),
cached across the tests of this module."""

from __future__ import annotations

import numpy as np
import pytest
from sim_helpers import formation_orientation, index_at, run_file, wrap

pytestmark = pytest.mark.slow

SATURATED = [
    "sim1_natural_tracking.toml",
    "sim2_fixed_orientation.toml",
    "sim3_predefined_orientation.toml",
    "sim4_affine.toml",
    "sim5_with_saturation.toml",
    "sim6_ordered_rotating.toml",
    "sim8_ours.toml",
]


def _within(rng: list[float], bounds: list[float]) -> bool:
    return bounds[0] - 1e-9 <= rng[0] and rng[1] <= bounds[1] + 1e-9


@pytest.mark.parametrize("name", SATURATED)
def test_thesis_design_converges_inside_bounds(name: str) -> None:
    res = run_file(name)
    s = res.summaries[0]
    print(
        f"{name}: settle 0.1 m at {s['settle_time_0p1_s']} s, final {s['final_error_m']:.3g} m, "
        f"|v| {s['max_abs_v_m_s']:.3g}, |ω| {s['max_abs_omega_rad_s']:.3g}, wall {res.wall_time_s:.1f} s"
    )
    settle = s["settle_time_0p1_s"]
    assert settle is not None and settle < res.setup.duration, f"never settles below 0.1 m: final {s['final_error_m']}"
    assert float(res.error[-1, 0]) < 0.1
    # v_range / omega_range are the extremes over every simulation step (not only recorded ones)
    assert _within(s["v_range_m_s"], s["v_bounds"]), (s["v_range_m_s"], s["v_bounds"])
    assert _within(s["omega_range_rad_s"], s["omega_bounds"]), (s["omega_range_rad_s"], s["omega_bounds"])
    assert s["bounds_respected"] is True
    if res.scenario.mode == "rotating":
        assert s["order_correct"] is True, s["order"]


def test_sim5_without_saturation_converges_but_leaves_the_bounds() -> None:
    res = run_file("sim5_no_saturation.toml")
    s = res.summaries[0]
    lim = res.scenario.limits
    print(f"sim5 no saturation: settle {s['settle_time_0p1_s']} s, |v| {s['max_abs_v_m_s']:.3g}, |ω| {s['max_abs_omega_rad_s']:.3g}")
    assert s["saturated"] is False
    assert s["settle_time_0p1_s"] is not None and float(res.error[-1, 0]) < 0.1
    assert s["bounds_respected"] is False
    assert s["max_abs_v_m_s"] > lim.v_max_m_s or s["max_abs_omega_rad_s"] > lim.omega_max_rad_s


@pytest.mark.parametrize(
    ("name", "psi_c"),
    [
        ("sim2_fixed_orientation.toml", lambda t, psi0: 3 * np.pi / 4 + 0 * t),
        ("sim3_predefined_orientation.toml", lambda t, psi0: 3 * np.pi / 4 * np.cos(0.05 * t)),
        ("sim1_natural_tracking.toml", lambda t, psi0: psi0),  # natural: follows the travel direction ψ0
    ],
    ids=["sim2-fixed", "sim3-predefined", "sim1-natural"],
)
def test_formation_follows_its_orientation_signal(name: str, psi_c) -> None:
    res = run_file(name)
    rec = res.record
    seen = formation_orientation(res, k=0)
    want = psi_c(rec.t, rec.psi0)
    miss = float(np.abs(wrap(seen[-1] - want[-1])))
    print(f"{name}: orientation at T = {seen[-1]:.4f}, want {want[-1]:.4f}, off by {miss:.2e} rad")
    assert miss < 0.05
    if name.startswith("sim1"):
        # contrast: a natural formation is NOT at the fixed 3π/4 orientation of Sim II
        assert float(np.abs(wrap(seen[-1] - 3 * np.pi / 4))) > 0.05


def test_sim4_follows_affine_G0_along_and_across_travel() -> None:
    res = run_file("sim4_affine.toml")
    rec = res.record
    s = res.summaries[0]
    assert s["settle_time_0p1_s"] is not None and float(res.error[-1, 0]) < 0.1
    settle = s["settle_time_0p1_s"]
    assert np.abs(rec.G0[:, 0, 1]).max() > 0.05  # G0 really is the ψ0-dependent affine map, not a scaling
    pattern_along = res.setup.d_star * np.cos(res.setup.phi_law)  # a = 1 scales this spread
    pattern_across = res.setup.d_star * np.sin(res.setup.phi_law)  # b = 1 scales this one

    def a(t: float) -> float:
        return 1 + 0.25 * np.sin(0.08 * t - 4.4)

    def b(t: float) -> float:
        return 0.6 + 0.4 * np.cos(0.08 * t - 4.4)

    ratios = []
    for t in (100.0, 150.0):
        assert t > settle
        i = index_at(res, t)
        psi0 = rec.psi0[i]
        u = np.array([np.cos(psi0), np.sin(psi0)])
        n = np.array([-np.sin(psi0), np.cos(psi0)])
        rel = rec.r[i, 0] - rec.r0[i]
        along, across = rel @ u, rel @ n
        spread_along, spread_across = np.ptp(along), np.ptp(across)
        want_along = a(rec.t[i]) * np.ptp(pattern_along)
        want_across = b(rec.t[i]) * np.ptp(pattern_across)
        print(f"t = {rec.t[i]:.1f}: along {spread_along:.3f} (want {want_along:.3f}), across {spread_across:.3f} (want {want_across:.3f})")
        assert spread_along == pytest.approx(want_along, rel=0.05)
        assert spread_across == pytest.approx(want_across, rel=0.05)
        ratios.append(spread_along / spread_across)
    want_change = (a(100.0) / b(100.0)) / (a(150.0) / b(150.0))
    assert ratios[0] / ratios[1] == pytest.approx(want_change, rel=0.08)
    assert abs(want_change - 1.0) > 0.5  # the two times do differ in shape


def test_sim8_baseline_needs_much_larger_inputs() -> None:
    ours = run_file("sim8_ours.toml").summaries[0]
    base = run_file("sim8_integrator_baseline.toml").summaries[0]
    print(
        f"sim8 ours |v| {ours['max_abs_v_m_s']:.3g} |ω| {ours['max_abs_omega_rad_s']:.3g}; "
        f"baseline |v| {base['max_abs_v_m_s']:.3g} |ω| {base['max_abs_omega_rad_s']:.3g}"
    )
    assert base["controller"] == "integrator" and ours["controller"] == "thesis"
    assert base["max_abs_omega_rad_s"] >= 5.0 * ours["max_abs_omega_rad_s"]
    assert base["max_abs_v_m_s"] > ours["max_abs_v_m_s"]
    assert ours["bounds_respected"] is True
