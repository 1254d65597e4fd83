"""Scenario validation: every error is a ConfigError that names the offending field path, and the
saturation limits are checked against Assumption 3.5 / 4.5 with the numbers in the message."""

from __future__ import annotations

import re
from pathlib import Path

import msgspec
import numpy as np
import pytest

from swarm.config import Scenario, build_setup, load_scenario, load_scenario_with, parse_scenario
from swarm.errors import AssumptionError, ConfigError, ExpressionError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SIM1 = (CONFIGS / "sim1_natural_tracking.toml").read_text()
SIM6 = (CONFIGS / "sim6_ordered_rotating.toml").read_text()


def resolve(raw: str, *overrides: str) -> Scenario:
    """parse + build (the assumption checks run when the setup is built)."""
    sc = parse_scenario(raw, overrides=list(overrides))
    build_setup(sc)
    return sc


def without_line(raw: str, key: str) -> str:
    out, n = re.subn(rf"(?m)^{re.escape(key)}\s*=.*$", "", raw)
    assert n == 1, f"{key} not found exactly once"
    return out


@pytest.mark.parametrize("name", sorted(p.name for p in CONFIGS.glob("*.toml")))
def test_every_shipped_config_resolves(name: str) -> None:
    sc = load_scenario(CONFIGS / name)
    setup, bounds = build_setup(sc, duration_s=sc.duration_s)
    iv = bounds.intervals
    assert iv.v_lo < 0 < iv.v_hi and iv.omega_lo < 0 < iv.omega_hi
    assert setup.d_star.shape[0] == len(sc.pattern.phi_star if sc.mode == "tracking" else sc.pattern.phi_r)


def test_unknown_key_names_its_table() -> None:
    with pytest.raises(ConfigError, match=r"unknown field `v_max`") as exc:
        parse_scenario(SIM1.replace("v_max_m_s = 2.0", "v_max = 2.0"))
    assert exc.value.field == "$.limits"


def test_unknown_top_level_table() -> None:
    with pytest.raises(ConfigError, match=r"unknown field `gainz`"):
        parse_scenario(SIM1.replace("[gains]", "[gainz]"))


def test_wrong_type_names_the_field() -> None:
    with pytest.raises(ConfigError, match=r"Expected `float`, got `str`") as exc:
        parse_scenario(SIM1.replace("v_max_m_s = 2.0", 'v_max_m_s = "fast"'))
    assert exc.value.field == "$.limits.v_max_m_s"
    assert "$.limits.v_max_m_s" in str(exc.value)


def test_negative_gain_rejected() -> None:
    with pytest.raises(ConfigError, match=r"Expected `float` >= 0|Expected `float` > 0") as exc:
        parse_scenario(SIM1, overrides=["gains.gamma1=-1"])
    assert exc.value.field == "$.gains.gamma1"


def test_not_toml() -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        parse_scenario("scenario = = 1")


def test_missing_file() -> None:
    with pytest.raises(ConfigError, match="cannot read scenario file"):
        load_scenario(CONFIGS / "no_such_file.toml")


@pytest.mark.parametrize(
    ("override", "field", "message"),
    [
        ("pattern.phi_r=[1.6, 2.6]", "$.pattern.phi_r", "phi_r has 2 entries for 5 agents"),
        ("pattern.phi_star=[0, 1, 2]", "$.pattern.phi_star", "phi_star has 3 entries for 5 agents"),
        ("initial.positions=[[0, 0], [1, 1]]", "$.initial.positions", "positions has 2 entries for 5 agents"),
        ("initial.headings=[0.0]", "$.initial.headings", "headings has 1 entries for 5 agents"),
        ("graph.graphs=[[[0, 5], [1], [2], [3]]]", "$.graph.graphs[0]", "graph 1 lists neighbours for 4 agents, the pattern has 5"),
    ],
)
def test_wrong_list_lengths(override: str, field: str, message: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)) as exc:
        parse_scenario(SIM1, overrides=[override])
    assert exc.value.field == field


def test_vec2_length_checked_by_schema() -> None:
    with pytest.raises(ConfigError, match="length") as exc:
        parse_scenario(SIM1, overrides=["reference.r0=[1, 2, 3]"])
    assert exc.value.field == "$.reference.r0"


def test_graph_not_strongly_connected() -> None:
    # agent 3 hears 4, 4 hears 3, nobody hears 3 or 4 from the rest: {3,4} can't reach 1, 2, 5
    with pytest.raises(ConfigError, match=r"graph 2 is not strongly connected \(Assumption 3\.1\)") as exc:
        parse_scenario(SIM1, overrides=["graph.graphs=[[[0, 5], [1], [2], [3], [4]], [[0, 2], [1], [4], [3], [1]]]"])
    assert exc.value.field == "$.graph.graphs[1]"


def test_graph_without_pinned_agent() -> None:
    with pytest.raises(ConfigError, match=r"no agent hears the reference \(agent 0\)") as exc:
        parse_scenario(SIM1, overrides=["graph.graphs=[[[5], [1], [2], [3], [4]]]"])
    assert exc.value.field == "$.graph.graphs[0]"


def test_graph_neighbour_out_of_range_and_self_loop() -> None:
    with pytest.raises(ConfigError, match="lists neighbour 7, but there are only 5 agents") as exc:
        parse_scenario(SIM1, overrides=["graph.graphs=[[[0, 7], [1], [2], [3], [4]]]"])
    assert exc.value.field == "$.graph.graphs[0][0]"
    with pytest.raises(ConfigError, match="agent 2 lists itself as a neighbour"):
        parse_scenario(SIM1, overrides=["graph.graphs=[[[0, 5], [2], [2], [3], [4]]]"])


def test_sequence_names_missing_graph() -> None:
    with pytest.raises(ConfigError, match="sequence names graph 9, only 4 are defined") as exc:
        parse_scenario(SIM1, overrides=["graph.sequence=[1, 9]"])
    assert exc.value.field == "$.graph.sequence[1]"


def test_range_graph_needs_a_pinned_agent() -> None:
    with pytest.raises(ConfigError, match="range graphs need at least one pinned agent") as exc:
        parse_scenario(SIM1, overrides=['graph.kind="range"', "graph.r_in_m=5", "graph.r_out_m=6"])
    assert exc.value.field == "$.graph.pinned"
    with pytest.raises(ConfigError, match="needs r_out_m ≥ r_in_m"):
        parse_scenario(SIM1, overrides=['graph.kind="range"', "graph.r_in_m=5", "graph.r_out_m=4", "graph.pinned=[1]"])


@pytest.mark.parametrize(
    ("formula", "message"),
    [
        ("__import__('os')", "unknown function '__import__'"),
        ("foo(t)", "unknown function 'foo'"),
        ("0.4 + q*t", "unknown name 'q'"),
        ("t.real", "attribute access 't.real' is not allowed"),
        ("(lambda: 1)()", "is not allowed"),
    ],
)
def test_bad_formula(formula: str, message: str) -> None:
    with pytest.raises(ExpressionError, match=re.escape(message)) as exc:
        resolve(SIM1, f'reference.v0="{formula}"')
    assert exc.value.field == "$.reference.v0"
    assert isinstance(exc.value, ConfigError)


def test_bad_formula_lists_what_is_allowed() -> None:
    with pytest.raises(ExpressionError, match=r"allowed variables: t; constants: pi, e"):
        resolve(SIM1, 'reference.omega0="x"')
    with pytest.raises(ExpressionError, match=r"allowed functions: sin, cos"):
        resolve(SIM1, 'reference.G0_scale="gamma(t)"')


def _numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"-?\d+\.?\d*(?:e-?\d+)?", text)]


def test_speed_limit_fails_assumption_3_5_by_how_much() -> None:
    with pytest.raises(AssumptionError, match=r"Assumption 3\.5 fails") as exc:
        resolve(SIM1, "limits.v_max_m_s=0.7")
    msg = str(exc.value)
    assert exc.value.field == "$.limits.v_max_m_s"
    check = float(re.search(r"v̌⁺ = ±(\d+\.\d+)", msg).group(1))
    short = float(re.search(r"short by (\d+\.\d+)", msg).group(1))
    assert check == pytest.approx(0.827, abs=1e-3)
    assert short == pytest.approx(0.127, abs=1e-3)
    assert short == pytest.approx(check - 0.7, abs=1e-3)  # the message is self-consistent


def test_speed_limit_just_above_v_check_is_accepted() -> None:
    resolve(SIM1, "limits.v_max_m_s=0.84")


def test_v0_outside_limits_fails_assumption_3_2() -> None:
    with pytest.raises(AssumptionError, match=r"Assumption 3\.2 fails: v0 ranges over \[0\.2, 0\.6\]"):
        resolve(SIM1, "limits.v_max_m_s=0.5")


def test_omega_limit_too_small_for_vartheta() -> None:
    with pytest.raises(AssumptionError, match=r"the ω bound under Theorem 3\.1 fails") as exc:
        resolve(SIM1, "limits.omega_max_rad_s=1.2")
    msg = str(exc.value)
    assert exc.value.field == "$.limits.omega_max_rad_s"
    lateral = float(re.search(r"3v̌⁺/√\(2γ1\) = (\d+\.\d+)", msg).group(1))
    w_hi = float(re.search(r"W = \[-?\d+\.\d+, (\d+\.\d+)\]", msg).group(1))
    w_lo = float(re.search(r"W = \[(-?\d+\.\d+),", msg).group(1))
    short = float(re.search(r"short by (\d+\.\d+)", msg).group(1))
    # 3 v̌⁺ / √(2 γ1) with v̌⁺ = 0.8268 and γ1 = 2
    assert lateral == pytest.approx(3 * 0.8268 / 2.0, abs=2e-3)
    assert short == pytest.approx(max(w_hi + lateral, -w_lo + lateral) - 1.2, abs=2e-3)


def test_explicit_vartheta_too_large() -> None:
    with pytest.raises(AssumptionError, match=r"needs .* rad/s more than") as exc:
        resolve(SIM1, "limits.vartheta_rad_s=5.0")
    assert exc.value.field == "$.limits.vartheta_rad_s"


def test_sim6_without_practical_W_names_W_rad_s() -> None:
    raw = without_line(SIM6, "W_rad_s")
    with pytest.raises(AssumptionError, match=r"W_rad_s") as exc:
        resolve(raw)
    assert exc.value.field == "$.limits.W_rad_s"
    assert "nearly vanishes" in str(exc.value)


def test_practical_W_warns() -> None:
    sc = parse_scenario(SIM6)
    _, bounds = build_setup(sc)
    assert any("practical W" in w for w in bounds.warnings)


def test_tracking_needs_phi_star() -> None:
    with pytest.raises(ConfigError, match=r"tracking needs the alignment phases phi_star") as exc:
        parse_scenario(without_line(SIM1, "phi_star"))
    assert exc.value.field == "$.pattern.phi_star"


def test_rotating_needs_varpi0() -> None:
    with pytest.raises(ConfigError, match=r"rotating needs the rotation rate varpi0") as exc:
        parse_scenario(without_line(SIM6, "varpi0"))
    assert exc.value.field == "$.reference.varpi0"


def test_fixed_orientation_needs_constant_psi_c() -> None:
    with pytest.raises(ConfigError, match=r"orientation 'fixed' needs a constant psi_c") as exc:
        resolve(SIM1, 'reference.orientation="fixed"', 'reference.psi_c="3*pi/4*cos(0.05*t)"')
    assert exc.value.field == "$.reference.psi_c"
    resolve(SIM1, 'reference.orientation="fixed"', 'reference.psi_c="3*pi/4"')  # a constant is fine


def test_non_natural_orientation_needs_psi_c() -> None:
    with pytest.raises(ConfigError, match=r"orientation 'predefined' needs psi_c") as exc:
        parse_scenario(SIM1, overrides=['reference.orientation="predefined"'])
    assert exc.value.field == "$.reference.psi_c"


def test_exactly_one_of_G0_or_G0_scale() -> None:
    with pytest.raises(ConfigError, match="give exactly one of G0") as exc:
        parse_scenario(SIM1, overrides=['reference.G0=["1", "0", "0", "1"]'])
    assert exc.value.field == "$.reference.G0"


def test_overrides_apply() -> None:
    sc, text = load_scenario_with(
        CONFIGS / "sim1_natural_tracking.toml",
        ["limits.v_max_m_s=2.5", "baseline.saturate=false", 'reference.v0="0.5"', "initial.box_m=[-1, 1, -2, 2]", "seed=9"],
    )
    assert sc.limits.v_max_m_s == 2.5
    assert sc.baseline.saturate is False
    assert sc.reference.v0 == "0.5"
    assert sc.initial.box_m == [-1.0, 1.0, -2.0, 2.0]
    assert sc.seed == 9
    assert "v_max_m_s = 2.0" in text  # the file's own text is returned untouched
    base = load_scenario(CONFIGS / "sim1_natural_tracking.toml")
    assert (
        msgspec.structs.replace(sc, limits=base.limits, baseline=base.baseline, reference=base.reference, initial=base.initial, seed=base.seed)
        == base
    )


def test_overrides_are_validated() -> None:
    with pytest.raises(ConfigError, match="unknown field `v_maxx`") as exc:
        parse_scenario(SIM1, overrides=["limits.v_maxx=3"])
    assert exc.value.field == "$.limits"
    with pytest.raises(ConfigError, match=r"Expected `float`, got `str`") as exc:
        parse_scenario(SIM1, overrides=["limits.v_max_m_s=fast"])
    assert exc.value.field == "$.limits.v_max_m_s"
    with pytest.raises(ConfigError, match="--set needs KEY=VALUE") as exc:
        parse_scenario(SIM1, overrides=["limits.v_max_m_s"])
    assert exc.value.field == "--set"
    with pytest.raises(ConfigError, match="'mode' is not a table"):
        parse_scenario(SIM1, overrides=["mode.x=1"])
    with pytest.raises(AssumptionError, match=r"Assumption 3\.5 fails"):
        resolve(SIM1, "limits.v_max_m_s=0.7")


def test_a_tick_at_which_the_jacobi_step_diverges_is_refused():
    from swarm.config import build_setup

    sc = load_scenario_with_overrides("configs/sim1_natural_tracking.toml", ["dt_s=0.05"])
    with pytest.raises(ConfigError, match=r"unstable at a tick of 0.05 s on graph 1.*spectral radius 1.01\d+.*about 0.046 s") as exc:
        build_setup(sc)
    assert exc.value.field == "$.dt_s"


def load_scenario_with_overrides(path, overrides):
    from swarm.config import load_scenario_with

    return load_scenario_with(path, overrides)[0]


# ---- issue 12: every number is finite, no tracebacks, estimator initial values, config friction --------

SIM4 = (CONFIGS / "sim4_affine.toml").read_text()
POS5 = "[[0.0, 0.0], [3.0, -4.0], [10.0, -6.0], [14.0, 2.0], [6.0, 9.0]]"


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("reference.r0=[nan, 0.0]", "$.reference.r0[0]"),
        ("reference.psi0=nan", "$.reference.psi0"),
        ("reference.varpi0=inf", "$.reference.varpi0"),
        ("initial.positions=[[0.0, 0.0], [3.0, -4.0], [10.0, nan], [14.0, 2.0], [6.0, 9.0]]", "$.initial.positions[2][1]"),
        ("initial.v_hat=[0.1, 0.2, nan, 0.3, 0.4]", "$.initial.v_hat[2]"),
        ("initial.headings=[0, 0, 0, 0, -inf]", "$.initial.headings[4]"),
        ("initial.box_m=[-inf, 10, -10, 10]", "$.initial.box_m[0]"),
        ("initial.v_hat_range_m_s=[nan, 1]", "$.initial.v_hat_range_m_s[0]"),
        ("pattern.phi_star=[nan, 1.0, 2.5, -2.5, -1.0]", "$.pattern.phi_star[0]"),
        ("pattern.phi_r=[1.6, 2.6, inf, -1.0, 0.5]", "$.pattern.phi_r[2]"),
        ("pattern.d_star=[inf, 4.1, 6.0, 6.0, 4.1]", "$.pattern.d_star[0]"),
        ("sensing.noise_pos_m=inf", "$.sensing.noise_pos_m"),
        ("sensing.noise_angle_rad=nan", "$.sensing.noise_angle_rad"),
        ("gains.alpha1=inf", "$.gains.alpha1"),
        ("gains.gamma1=nan", "$.gains.gamma1"),
        ("limits.v_max_m_s=inf", "$.limits.v_max_m_s"),
        ("limits.v_min_m_s=-inf", "$.limits.v_min_m_s"),
        ("limits.W_rad_s=[-inf, 1.0]", "$.limits.W_rad_s[0]"),
        ("limits.W_margin=inf", "$.limits.W_margin"),
        ("duration_s=inf", "$.duration_s"),
        ("record_dt_s=inf", "$.record_dt_s"),
        ("graph.period_s=inf", "$.graph.period_s"),
        ("graph.times_s=[0, nan, 20, 30]", "$.graph.times_s[1]"),
        ("order.w_initial=nan", "$.order.w_initial"),
        ("order.zeta_eps=inf", "$.order.zeta_eps"),
        ("baseline.k_heading=inf", "$.baseline.k_heading"),
        ("reference.reshape=[{at_s = 10.0, over_s = 5.0, scale = nan}]", "$.reference.reshape[0].scale"),
    ],
)
def test_a_non_finite_literal_is_a_config_error_naming_the_field(override: str, field: str) -> None:
    """Issue 12 (1): nan/inf anywhere in the file (TOML's `nan`/`inf`) is refused at parse time."""
    with pytest.raises(ConfigError, match=r"not a finite number") as exc:
        resolve(SIM1, override)
    assert exc.value.field == field


@pytest.mark.parametrize(
    ("raw", "override", "field", "t_s"),
    [
        (SIM1, 'reference.v0="sqrt(-1)"', "$.reference.v0", 0.0),
        (SIM1, 'reference.v0="log(-1)"', "$.reference.v0", 0.0),
        (SIM1, 'reference.v0="0/0"', "$.reference.v0", 0.0),
        (SIM1, 'reference.omega0="0.015 + 1e-9/(t - 5)"', "$.reference.omega0", 5.0),
        (SIM1, 'reference.G0_scale="1 + 0.1*sqrt(100 - t)"', "$.reference.G0_scale", 100.0),  # Ġ0 = -0.05/√(100-t)
        (SIM4, 'reference.G0=["1", "0", "0", "1 + 1e-9/(t - 50)"]', "$.reference.G0[3]", 50.0),
        (SIM1, 'reference.v0="0.4 + exp(t)/exp(t) - 1"', "$.reference.v0", 354.9),  # v̇0 has exp(t)² (overflows)
    ],
)
def test_a_formula_non_finite_on_the_horizon_names_its_field_and_time(raw: str, override: str, field: str, t_s: float) -> None:
    sc = parse_scenario(raw, overrides=[override])
    with pytest.raises(ConfigError, match=rf"not finite .*t = {t_s:g} s") as exc:
        build_setup(sc, duration_s=400.0 if t_s > 200 else None)
    assert exc.value.field == field


def test_a_predefined_orientation_non_finite_on_the_horizon_is_refused() -> None:
    sc = parse_scenario(SIM1, overrides=['reference.orientation="predefined"', 'reference.psi_c="log(10 - t)"'])
    with pytest.raises(ConfigError, match=r"not finite .*t = 10 s") as exc:
        build_setup(sc)
    assert exc.value.field == "$.reference.psi_c"


def test_a_reshape_whose_blend_is_not_finite_is_refused() -> None:
    sc = parse_scenario(SIM1, overrides=["reference.reshape=[{at_s = 9.99, over_s = 1e-310, scale = 2.0}]"])
    with pytest.raises(ConfigError, match=r"not finite") as exc:
        build_setup(sc)
    assert exc.value.field == "$.reference.reshape[0]"


def test_a_derived_interval_that_overflows_is_refused_naming_the_cause() -> None:
    """Finite inputs whose products overflow: 𝓕 = (ṙ* × r̈*)/|ṙ*|² is inf/inf, so W and ϑ⁺ would be NaN."""
    sc = parse_scenario(
        SIM1, overrides=["limits.v_max_m_s=1e300", "limits.omega_max_rad_s=1e300", "pattern.d_star=[1e160, 1e160, 1e160, 1e160, 1e160]"]
    )
    with pytest.raises(ConfigError, match=r"not finite") as exc:
        build_setup(sc)
    assert exc.value.field == "$.pattern.d_star"
    sc = parse_scenario(SIM1, overrides=["pattern.d_star=[1e308, 4.1, 6.0, 6.0, 4.1]", 'reference.G0_scale="1e10"'])
    with pytest.raises(ConfigError, match=r"v̌⁺ .*not finite") as exc:
        build_setup(sc)
    assert exc.value.field == "$.pattern.d_star"


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("duration_s=1e300", "$.duration_s"),
        ("seed=-5", "$.seed"),
        (f"seed={2**63}", "$.seed"),
        ("gains.alpha1=1e300", "$.gains.alpha1"),
        ("initial.v_hat_range_m_s=[-1.7e308, 1.7e308]", "$.initial.v_hat_range_m_s"),
        ("initial.box_m=[-1.7e308, 1.7e308, 0, 1]", "$.initial.box_m"),
        ("graph.period_s=1e-9", "$.graph.period_s"),
        ("graph.update_every_s=1e300", "$.graph.update_every_s"),
        ("dt_s=1e-300", "$.dt_s"),
    ],
)
def test_values_that_used_to_raise_tracebacks_are_config_errors(override: str, field: str) -> None:
    """Issue 12 (2): OverflowError, LinAlgError, ValueError from numpy become ConfigErrors naming the field."""
    with pytest.raises(ConfigError) as exc:
        resolve(SIM1, override)
    assert exc.value.field == field


def test_build_setup_checks_the_seeds_and_duration_it_is_given() -> None:
    """What `swarm sim --seed/--seeds/--sweep/--duration` and `swarm run --seed` pass to build_setup."""
    sc = parse_scenario(SIM1)
    for seeds in ([-5], [1, -2], [2**63]):
        with pytest.raises(ConfigError, match=r"seed") as exc:
            build_setup(sc, seeds=seeds)
        assert exc.value.field == "--seed"
    with pytest.raises(ConfigError, match=r"no seeds") as exc:
        build_setup(sc, seeds=[])
    for duration in (float("inf"), float("nan"), -1.0, 0.0, 1e300):
        with pytest.raises(ConfigError) as exc:
            build_setup(sc, duration_s=duration)
        assert exc.value.field == "--duration"


def test_swarm_run_refuses_bad_numbers_before_any_process_starts() -> None:
    from swarm.proc.common import load

    path = str(CONFIGS / "sim1_natural_tracking.toml")
    with pytest.raises(ConfigError) as exc:
        load(path, seed=-5)
    assert exc.value.field == "--seed"
    with pytest.raises(ConfigError, match="not finite") as exc:
        load(path, overrides=['reference.v0="sqrt(-1)"'])
    assert exc.value.field == "$.reference.v0"
    with pytest.raises(ConfigError, match="not a finite number") as exc:
        load(path, overrides=["gains.alpha1=inf"])
    assert exc.value.field == "$.gains.alpha1"


# numeric fields of a valid scenario (a path into the TOML document) and what the fuzz puts there
_NUMERIC_PATHS = [
    ("duration_s",), ("dt_s",), ("record_dt_s",), ("seed",),
    ("pattern", "d_star", 0), ("pattern", "phi_r", 1), ("pattern", "phi_star", 2),
    ("reference", "r0", 0), ("reference", "psi0"),
    ("gains", "alpha1"), ("gains", "beta3"), ("gains", "gamma1"), ("gains", "eps_velocity_m_s"),
    ("limits", "v_max_m_s"), ("limits", "omega_max_rad_s"),
    ("graph", "period_s"),
    ("initial", "positions", 3, 1),
]  # fmt: skip
_OPTIONAL_PATHS = [
    ("limits", "v_min_m_s"), ("limits", "omega_min_rad_s"), ("limits", "vartheta_rad_s"), ("limits", "W_margin"),
    ("initial", "box_m", 1), ("initial", "v_hat_range_m_s", 0), ("initial", "v_hat_range_m_s", 1),
    ("sensing", "noise_pos_m"), ("sensing", "noise_angle_rad"),
    ("order", "w_lower"), ("order", "w_upper"), ("order", "zeta_eps"),
    ("baseline", "k_integrator"), ("reference", "varpi0"), ("graph", "update_every_s"),
    ("limits", "W_rad_s", 0), ("limits", "W_rad_s", 1), ("initial", "v_hat", 2), ("initial", "headings", 0),
    ("reference", "reshape", 0, "at_s"), ("reference", "reshape", 0, "over_s"), ("reference", "reshape", 0, "scale"),
]  # fmt: skip


def test_fuzzed_numbers_give_a_finite_setup_or_a_config_error() -> None:
    """parse_scenario + build_setup on a valid scenario with numeric fields set to nan/inf/negative/huge
    values: either a setup whose every number is finite, or a ConfigError -- never another exception."""
    import warnings

    import numpy as np
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    base = msgspec.toml.decode(SIM1.encode())
    base["initial"].update(box_m=[-10.0, 10.0, -10.0, 10.0], v_hat_range_m_s=[0.0, 1.0])
    base["limits"].update(v_min_m_s=-2.0, omega_min_rad_s=-2.0, vartheta_rad_s=0.2, W_margin=0.1)
    base["sensing"] = {"noise_pos_m": 0.0, "noise_angle_rad": 0.0}
    base["order"] = {"w_lower": 1.0, "w_upper": 5.0, "zeta_eps": 1e-6}
    base["baseline"] = {"k_integrator": 1.0}
    base["reference"]["varpi0"] = 0.0
    base["graph"]["update_every_s"] = 0.0
    base["limits"]["W_rad_s"] = [-0.5, 0.5]
    base["initial"].update(v_hat=[0.5] * 5, headings=[0.0] * 5)
    base["reference"]["reshape"] = [{"at_s": 1.0, "over_s": 20.0, "scale": 1.05}]
    bad = st.sampled_from([float("nan"), float("inf"), float("-inf"), -1.0, 0.0, -0.0, 1e300, -1e300, 1e-300, 1.7976931348623157e308, 5e-324])
    numbers = st.one_of(bad, st.floats(allow_nan=True, allow_infinity=True), st.integers(-(2**70), 2**70))

    def put(doc: dict, path: tuple, value: object) -> None:
        node = doc
        for part in path[:-1]:
            node = node[part]
        node[path[-1]] = int(value) if path == ("seed",) and isinstance(value, float) and np.isfinite(value) else value

    def toml(x: object, top: bool = True) -> str:
        """A TOML document of inline tables (Python's repr of a float is TOML: nan, inf, -inf, 1e+300)."""
        if isinstance(x, dict):
            items = [f"{k} = {toml(v, False)}" for k, v in x.items()]
            return "\n".join(items) if top else "{" + ", ".join(items) + "}"
        if isinstance(x, list):
            return "[" + ", ".join(toml(v, False) for v in x) + "]"
        if isinstance(x, bool):
            return "true" if x else "false"
        if isinstance(x, str):
            return msgspec.json.encode(x).decode()
        return repr(float(x)) if isinstance(x, float) else str(x)

    assert msgspec.toml.decode(toml(base)) == base
    build_setup(parse_scenario(toml(base)), duration_s=2.0)  # the unperturbed document is valid

    def finite_tree(x: object) -> bool:
        if isinstance(x, np.ndarray):
            return x.dtype.kind not in "fc" or bool(np.all(np.isfinite(x)))
        if isinstance(x, float):
            return np.isfinite(x)
        if isinstance(x, tuple | list):
            return all(finite_tree(v) for v in x)
        return True

    @settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(st.lists(st.tuples(st.sampled_from(_NUMERIC_PATHS + _OPTIONAL_PATHS), numbers), min_size=1, max_size=3))
    def check(changes: list) -> None:
        doc = msgspec.json.decode(msgspec.json.encode(base))  # a deep copy
        for path, value in changes:
            put(doc, path, value)
        raw = toml(doc)  # Python's TOML reader takes integers of any size
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a refused config may warn on its way to the error
            try:
                sc = parse_scenario(raw)
                setup, bounds = build_setup(sc, duration_s=min(sc.duration_s, 2.0))
            except ConfigError:
                return
        iv = bounds.intervals
        assert finite_tree([getattr(iv, f) for f in iv.__dataclass_fields__])
        assert finite_tree([bounds.v_check_hi, bounds.F_min, bounds.F_max])
        assert finite_tree(list(setup.initial.state_world)) and finite_tree([setup.initial.r, setup.initial.psi, setup.initial.O])
        assert finite_tree([setup.d_star, setup.phi_law, setup.phi_r, setup.dt, setup.duration, setup.sensing_noise_pos_m])

    check()


# ---- estimator initial values (issue 12, item 5) ----


G_HAT = [[1.1, 0.2, -0.1, 0.9], [1.0, 0.0, 0.0, 1.0], [0.5, 0.0, 0.0, 0.5], [2.0, 1.0, 0.0, 1.0], [1.0, -0.3, 0.3, 1.0]]
G_HAT_DOT = [[0.01, 0.0, 0.0, 0.02], [0.0] * 4, [0.0, 0.1, -0.1, 0.0], [0.0] * 4, [0.3, 0.0, 0.0, 0.0]]
E_HAT = [[1.0, -2.0], [0.0, 0.0], [0.5, 0.5], [-3.0, 1.0], [0.0, 4.0]]
Z_HAT = [[0.1, 0.0], [0.0, -0.2], [0.0, 0.0], [0.05, 0.05], [-0.1, 0.3]]
ESTIMATES = [f"initial.G_hat={G_HAT}", f"initial.G_hat_dot={G_HAT_DOT}", f"initial.e_hat={E_HAT}", f"initial.z_hat={Z_HAT}"]


def test_estimator_initial_values_are_settable_in_the_world_frame() -> None:
    import numpy as np

    from swarm.core.geometry import conjugate, mat, rotate
    from swarm.sim.simulator import state_to_local

    sc = parse_scenario(SIM1, overrides=ESTIMATES)
    setup, _ = build_setup(sc, seeds=[1, 2])
    w = setup.initial.state_world
    for s in range(2):
        assert np.allclose(w.G_hat[s], mat(np.asarray(G_HAT).reshape(5, 2, 2)))
        assert np.allclose(w.G_hat_dot[s], mat(np.asarray(G_HAT_DOT).reshape(5, 2, 2)))
        assert np.allclose(w.e_hat[s], np.asarray(E_HAT) @ [1, 1j])
        assert np.allclose(w.z_hat[s], np.asarray(Z_HAT) @ [1, 1j])
    local = state_to_local(w, setup.initial.O)
    assert np.allclose(local.G_hat, conjugate(-setup.initial.O, w.G_hat))
    assert np.allclose(local.e_hat, rotate(-setup.initial.O, w.e_hat))
    # every other draw is as it was without them (independent streams)
    plain, _ = build_setup(parse_scenario(SIM1), seeds=[1, 2])
    for name in set(w._fields) - {"G_hat", "G_hat_dot", "e_hat", "z_hat"}:
        assert np.array_equal(getattr(plain.initial.state_world, name), getattr(w, name)), name
    assert np.array_equal(plain.initial.r, setup.initial.r) and np.array_equal(plain.initial.O, setup.initial.O)


def test_estimator_initial_values_default_to_identity_and_zero() -> None:
    """The documented defaults (docs/config.md: Ĝ = I, Ĝ̇ = 0, ê = 0, ẑ = 0, not drawn)."""
    import numpy as np

    w = build_setup(parse_scenario(SIM1), seeds=[3])[0].initial.state_world
    assert np.array_equal(w.G_hat, np.broadcast_to([1.0 + 0j, 0.0], w.G_hat.shape))
    for x in (w.G_hat_dot, w.e_hat, w.z_hat):
        assert not np.any(x)


@pytest.mark.parametrize("name", ["G_hat", "G_hat_dot", "e_hat", "z_hat"])
def test_estimator_initial_values_need_one_entry_per_agent(name: str) -> None:
    width = 4 if name.startswith("G") else 2
    with pytest.raises(ConfigError, match=rf"{name} has 2 entries for 5 agents") as exc:
        parse_scenario(SIM1, overrides=[f"initial.{name}={[[0.0] * width] * 2}"])
    assert exc.value.field == f"$.initial.{name}"
    with pytest.raises(ConfigError) as exc:
        parse_scenario(SIM1, overrides=[f"initial.{name}={[[0.0] * (width + 1)] * 5}"])
    assert exc.value.field == f"$.initial.{name}[0]"


def test_estimator_initial_values_leave_world_trajectories_frame_invariant() -> None:
    """Remark 3.5 with non-default Ĝ(0), Ĝ̇(0), ê(0), ẑ(0): given in the world frame, the world motion
    does not depend on the agents' frames O_k."""
    import numpy as np

    from swarm.run import simulate

    sc = parse_scenario(SIM1, overrides=ESTIMATES)
    rand = simulate(sc, duration_s=3.0, frames="random", engine="numpy")
    aligned = simulate(sc, duration_s=3.0, frames="aligned", engine="numpy")
    plain = simulate(parse_scenario(SIM1), duration_s=3.0, frames="aligned", engine="numpy")
    assert np.max(np.abs(rand.record.r - aligned.record.r)) < 1e-9
    assert np.max(np.abs(plain.record.r - aligned.record.r)) > 1e-3  # the estimates do change the motion


def test_estimator_initial_values_reach_the_agent_processes() -> None:
    import numpy as np

    from swarm.agent.runtime import AgentOptions, AgentProcess
    from swarm.core.geometry import conjugate, mat, rotate
    from swarm.proc.common import Lifecycle, load

    class NullBus:
        def publish(self, key: str, message: object) -> None:
            pass

    loaded = load(str(CONFIGS / "sim1_natural_tracking.toml"), overrides=ESTIMATES)
    O = loaded.setup.initial.O[0]
    for k in (1, 4):
        agent = AgentProcess(loaded, AgentOptions(k=k, clock="realtime", epoch=0.0), NullBus(), Lifecycle())
        want_G = conjugate(-O[k - 1], mat(np.asarray(G_HAT[k - 1]).reshape(2, 2)))
        assert np.allclose(agent.state.G_hat[0], want_G)
        assert np.allclose(agent.state.e_hat[0], rotate(-O[k - 1], E_HAT[k - 1][0] + 1j * E_HAT[k - 1][1]))
        assert np.allclose(agent.state.z_hat[0], rotate(-O[k - 1], Z_HAT[k - 1][0] + 1j * Z_HAT[k - 1][1]))


# ---- config friction (issue 12, item 6) ----


def test_tracking_does_not_need_phi_r() -> None:
    import numpy as np

    sc = parse_scenario(without_line(SIM1, "phi_r"))
    setup, _ = build_setup(sc)
    assert np.array_equal(setup.phi_r, np.asarray(sc.pattern.phi_star))  # the documented stand-in


def test_rotating_needs_phi_r() -> None:
    with pytest.raises(ConfigError, match=r"rotating needs the pattern phases phi_r") as exc:
        parse_scenario(without_line(SIM6, "phi_r"))
    assert exc.value.field == "$.pattern.phi_r"


def test_a_range_graph_may_have_no_hysteresis() -> None:
    ranged = ['graph.kind="range"', "graph.r_in_m=6.0", "graph.pinned=[1]"]
    setup, _ = build_setup(parse_scenario(SIM1, overrides=[*ranged, "graph.r_out_m=6.0"]))
    assert setup.graph.r_in == setup.graph.r_out == 6.0
    with pytest.raises(ConfigError, match=r"r_out_m ≥ r_in_m") as exc:
        parse_scenario(SIM1, overrides=[*ranged, "graph.r_out_m=5.9"])
    assert exc.value.field == "$.graph.r_out_m"


def test_docs_state_the_k_d_tree_threshold_of_the_code() -> None:
    from swarm.sim.graphs import RangeGraph

    root = CONFIGS.parent
    limit = RangeGraph(2, 1.0, 1.0, 1, [1]).dense_limit
    docs = (root / "docs" / "config.md").read_text()
    assert "not a declared dependency" not in docs
    assert f"above {limit} agents use `scipy.spatial.cKDTree`" in " ".join(docs.split())
    pyproject = (root / "pyproject.toml").read_text()
    line = next(x for x in pyproject.splitlines() if x.strip().startswith('"scipy'))
    assert f"more than {limit} agents" in line


# ---- [safety]: the collision filter's table -------------------------------------------------------------------


def test_safety_defaults_derive_the_margin_and_the_range_from_the_limits_and_the_tick() -> None:
    from swarm.core.safety import default_range, required_margin

    sc = parse_scenario(SIM1, overrides=["safety.enabled=true"])
    setup, bounds = build_setup(sc)
    g, iv = setup.safety, bounds.intervals
    v_max, w_max = max(-iv.v_lo, iv.v_hi), max(-iv.omega_lo, iv.omega_hi)
    assert g.enabled and g.radius_m == 0.4 and g.lookahead_m == 0.1 and g.gamma == 8.0 and g.max_neighbours == 8
    assert g.margin_m == required_margin(sc.dt_s, sc.dt_s, v_max, w_max, 0.1)  # one tick of delay (S8)
    assert g.distance_m == pytest.approx(0.8 + 0.2 + g.margin_m)
    assert g.range_m == default_range(g.distance_m, 8.0, v_max, w_max, 0.1)
    # the deadlock mechanisms the acceptance setting turns on (docs/safety.md, "Defaults")
    assert g.formation_frame and g.deadlock_cone_rad == 0.5 and g.commit_s == 4.0 and g.commit_side_rad == 0.5
    assert g.commit_speed_m_s == 0.7 and (g.yield_speed_m_s, g.yield_reach_m, g.yield_error_m, g.yield_turn_rad) == (0.3, 0.4, 0.5, 1.2)
    assert g.stuck_rate_m_s == 0.0 and g.settled_error_m == 0.0 and g.yield_window_s == 0.0
    given = build_setup(parse_scenario(SIM1, overrides=["safety.enabled=true", "safety.margin_m=0.3", "safety.range_m=9.0"]))[0].safety
    assert given.margin_m == 0.3 and given.range_m == 9.0


@pytest.mark.parametrize("name", sorted(p.name for p in CONFIGS.glob("*.toml")))
def test_thesis_configs_keep_the_filter_off_and_vehicle_configs_turn_it_on(name: str) -> None:
    sc = load_scenario(CONFIGS / name)
    assert sc.safety.enabled == (name in ("rovers5.toml", "rovers5_turn.toml", "rovers10_turn.toml", "crossing.toml", "range20.toml")), name


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        (["safety.radius_m=-0.4"], "$.safety.radius_m"),
        (["safety.radius_m=nan"], "$.safety.radius_m"),
        (["safety.lookahead_m=0.0"], "$.safety.lookahead_m"),
        (["safety.margin_m=-0.1"], "$.safety.margin_m"),
        (["safety.max_neighbours=0"], "$.safety.max_neighbours"),
        (["safety.deadlock_ratio=1.0"], "$.safety.deadlock_ratio"),
        (["safety.deadlock_turn_rad=2.0"], "$.safety.deadlock_turn_rad"),
        (["safety.radius=0.4"], "$.safety"),
        (["safety.enabled=true", "safety.gamma=150.0"], "$.safety.gamma"),  # γ dt = 1.5 > 1
        (["safety.enabled=true", "safety.range_m=1.2"], "$.safety.range_m"),  # below D + 2l + 2 s̄ (τ + dt) = 1.32 m
        (["safety.enabled=true", "baseline.saturate=false"], "$.safety.enabled"),  # no box to keep
        (["safety.enabled=true", "baseline.controller='integrator'"], "$.safety.enabled"),
        (["safety.commit_s=-1.0"], "$.safety.commit_s"),
        (["safety.commit_window_s=0.0"], "$.safety.commit_window_s"),
        (["safety.commit_side_rad=2.0"], "$.safety.commit_side_rad"),
        (["safety.yield_speed_m_s=-0.1"], "$.safety.yield_speed_m_s"),
        (["safety.yield_reach_m=0.0"], "$.safety.yield_reach_m"),
        (["safety.yield_error_m=0.0"], "$.safety.yield_error_m"),
        (["safety.yield_turn_rad=2.0"], "$.safety.yield_turn_rad"),
        (["safety.enabled=true", "safety.yield_speed_m_s=0.3", "safety.yield_window_s=2.0", "discretisation='exact'"],
         "$.safety.yield_window_s"),  # the pressed mean is per-tick memory
        (["safety.enabled=true", "safety.commit_s=4.0", "discretisation='exact'"], "$.safety.commit_s"),  # no per-tick memory there
        (["safety.stuck_rate_m_s=-0.1"], "$.safety.stuck_rate_m_s"),
        (["safety.stuck_window_s=0.0"], "$.safety.stuck_window_s"),
        (["safety.enabled=true", "safety.stuck_rate_m_s=0.05", "discretisation='exact'"], "$.safety.stuck_rate_m_s"),  # per-tick memory
        (["safety.settled_error_m=-0.1"], "$.safety.settled_error_m"),
        (["safety.enabled=true", "safety.settled_error_m=0.3", "discretisation='exact'"], "$.safety.settled_error_m"),  # rows per tick
        (["safety.enabled=true", "safety.settled_error_m=0.3", "sim.comm.on=true"], "$.safety.settled_error_m"),  # delayed rows
    ],
)
def test_bad_safety_values_name_the_field(overrides: list[str], field: str) -> None:
    with pytest.raises(ConfigError) as exc:
        resolve(SIM1, *overrides)
    assert exc.value.field == field, str(exc.value)


def test_the_exact_discretisation_runs_the_filter_without_memory_by_default() -> None:
    """commit_s left out: the default in the distributed discretisation, 0 in the exact one (its RK4 stages keep no memory)."""
    from swarm.config import SAFETY_COMMIT_S

    sc = parse_scenario(SIM1, overrides=["safety.enabled=true"])
    assert build_setup(sc)[0].safety.commit_s == SAFETY_COMMIT_S
    assert build_setup(sc, discretisation="exact")[0].safety.commit_s == 0.0


def _pair_distances(r: np.ndarray) -> np.ndarray:
    z = r[..., 0] + 1j * r[..., 1]
    d = np.abs(z[..., :, None] - z[..., None, :])
    n = d.shape[-1]
    d[..., np.arange(n), np.arange(n)] = np.inf
    return d.min(axis=(-1, -2))


def test_drawn_starts_are_separated_with_the_filter_on_and_unchanged_with_it_off() -> None:
    """20 agents drawn in the default box: off, the plain draws of streams 1 and 2 (most seeds put a pair
    closer than 2R); on, every pair at least D + 2l apart (h ≥ 0 whatever the headings), each agent keeping
    its plain draw unless it is too close to one placed before it, the same again for the same seed."""
    seeds = list(range(50))
    on_sc = load_scenario(CONFIGS / "range20.toml")
    off_sc = parse_scenario((CONFIGS / "range20.toml").read_text(), overrides=["safety.enabled=false"])
    on, _ = build_setup(on_sc, seeds=seeds, duration_s=1.0)
    off, _ = build_setup(off_sc, seeds=seeds, duration_s=1.0)
    g = on.safety
    separation = g.distance_m + 2.0 * g.lookahead_m
    n = len(on_sc.pattern.d_star)
    x0, x1, y0, y1 = on_sc.initial.box_m
    plain = np.stack([np.stack((np.random.default_rng([s, 1]).uniform(x0, x1, n), np.random.default_rng([s, 2]).uniform(y0, y1, n)), -1)
                      for s in seeds])
    assert np.array_equal(off.initial.r, plain)
    assert int((_pair_distances(plain) < 2 * g.radius_m).sum()) >= 25  # the plain draws overlap on most seeds (32/50)
    assert np.all(_pair_distances(on.initial.r) >= separation)
    kept = 0
    for i in range(len(seeds)):
        for k in range(n):
            earlier = on.initial.r[i, :k]
            fits = np.all(np.linalg.norm(earlier - plain[i, k], axis=-1) >= separation)
            if fits and np.array_equal(on.initial.r[i, :k], plain[i, :k]):
                assert np.array_equal(on.initial.r[i, k], plain[i, k]), (seeds[i], k)  # nothing to move: the plain draw
                kept += 1
    assert kept >= 50  # (the first agent of every seed at least)
    again, _ = build_setup(on_sc, seeds=seeds, duration_s=1.0)
    assert np.array_equal(again.initial.r, on.initial.r)
    for name in ("psi", "O"):  # the other draws do not move
        assert np.array_equal(getattr(on.initial, name), getattr(off.initial, name))


def test_a_box_too_small_for_the_bodies_is_refused_naming_it() -> None:
    with pytest.raises(ConfigError, match="cannot place agent") as exc:
        build_setup(parse_scenario((CONFIGS / "range20.toml").read_text(), overrides=["initial.box_m=[0, 3, 0, 3]"]), duration_s=1.0)
    assert exc.value.field == "$.initial.box_m"
