"""Scenario validation: every error is a ConfigError that names the offending field path, and the
saturation limits are checked against Assumption 3.5 / 4.5 with the numbers in the message."""

from __future__ import annotations

import re
from pathlib import Path

import msgspec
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
    assert setup.d_star.shape[0] == len(sc.pattern.phi_r)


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
    with pytest.raises(ConfigError, match="hysteresis needs r_out_m > r_in_m"):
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
