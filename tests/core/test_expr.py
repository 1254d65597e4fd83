"""swarm.core.expr: the whitelist parser, symbolic derivatives, compiled evaluators and Signal."""

from __future__ import annotations

import ast
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarm.core import expr as expr_module
from swarm.core.expr import (
    MAX_DEPTH,
    MAX_LENGTH,
    Const,
    Expr,
    Func,
    Signal,
    Var,
    parse,
    time_derivative,
)
from swarm.errors import ConfigError, ExpressionError

V = ("t", "psi0")

# Sim I reference signals (scenario text, verbatim).
V0 = "0.4 + 0.2*cos(0.2*t)"
OMEGA0 = "0.015 - 0.01*sin(0.2*t) - t/4000"
G0_SCALE = "1 + 0.4*sin(0.02*t)"
G0_ENTRY = "(0.6+0.4*cos(0.08*t-4.4)) + ((1+0.25*sin(0.08*t-4.4)) - (0.6+0.4*cos(0.08*t-4.4)))*cos(psi0)**2"

POINTS = np.array([-2.3, -0.7, 0.0, 0.4, 1.1, 3.9])


def richardson(f, x, h=1e-3):
    """Central difference with one Richardson step: truncation error O(h⁴), round-off ~ε|f|/h."""
    d_h = (f(x + h) - f(x - h)) / (2.0 * h)
    d_half = (f(x + h / 2) - f(x - h / 2)) / h
    return (4.0 * d_half - d_h) / 3.0


def of_t(e: Expr):
    return lambda x: e.evaluate({"t": x})


# --------------------------------------------------------------------------------------------------
# Derivatives against hand-worked formulas and finite differences
# --------------------------------------------------------------------------------------------------

HAND = [
    ("sin(3*t)", lambda t: 3 * np.cos(3 * t), POINTS),
    ("cos(t**2)", lambda t: -2 * t * np.sin(t**2), POINTS),
    ("exp(-0.5*t)", lambda t: -0.5 * np.exp(-0.5 * t), POINTS),
    ("log(1 + t**2)", lambda t: 2 * t / (1 + t**2), POINTS),
    ("log(t)", lambda t: 1 / t, np.array([0.3, 1.0, 2.5])),
    ("sqrt(4 + t)", lambda t: 0.5 / np.sqrt(4 + t), POINTS),
    ("t**3", lambda t: 3 * t**2, POINTS),
    ("(1 + t**2)**1.5", lambda t: 3 * t * np.sqrt(1 + t**2), POINTS),
    ("2**t", lambda t: 2**t * np.log(2), POINTS),
    (
        "(2 + sin(t))**t",  # d/dt x^t = x^t (ln x + t x'/x), x = 2 + sin t
        lambda t: (2 + np.sin(t)) ** t * (np.log(2 + np.sin(t)) + t * np.cos(t) / (2 + np.sin(t))),
        POINTS,
    ),
    ("t/(1 + t**2)", lambda t: (1 - t**2) / (1 + t**2) ** 2, POINTS),
    ("1/t", lambda t: -1 / t**2, np.array([-1.5, 0.3, 2.0])),
    ("sin(t)*exp(t)", lambda t: np.exp(t) * (np.sin(t) + np.cos(t)), POINTS),
    ("tan(0.5*t)", lambda t: 0.5 / np.cos(0.5 * t) ** 2, POINTS),
    ("tanh(t)", lambda t: 1 - np.tanh(t) ** 2, POINTS),
    ("atan(2*t)", lambda t: 2 / (1 + 4 * t**2), POINTS),
    ("abs(t - 0.5)", lambda t: np.sign(t - 0.5), POINTS),
    (
        "sin(cos(exp(0.3*t)))",
        lambda t: np.cos(np.cos(np.exp(0.3 * t))) * -np.sin(np.exp(0.3 * t)) * 0.3 * np.exp(0.3 * t),
        POINTS,
    ),
    ("pi*t**2 + e", lambda t: 2 * math.pi * t, POINTS),
]


@pytest.mark.parametrize(("text", "hand", "points"), HAND, ids=[h[0] for h in HAND])
def test_first_derivative_matches_hand_formula_and_finite_difference(text, hand, points):
    d = parse(text).diff("t")
    got = d.evaluate({"t": points})
    np.testing.assert_allclose(got, hand(points), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(got, richardson(of_t(parse(text)), points), rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize(
    ("text", "hand2"),
    [
        ("sin(3*t)", lambda t: -9 * np.sin(3 * t)),
        ("exp(-0.5*t)", lambda t: 0.25 * np.exp(-0.5 * t)),
        ("t**3", lambda t: 6 * t),
        ("log(1 + t**2)", lambda t: (2 - 2 * t**2) / (1 + t**2) ** 2),
        ("sqrt(4 + t)", lambda t: -0.25 * (4 + t) ** -1.5),
    ],
)
def test_second_derivative_matches_hand_formula(text, hand2):
    d2 = parse(text).diff("t").diff("t")
    np.testing.assert_allclose(d2.evaluate({"t": POINTS}), hand2(POINTS), rtol=1e-12, atol=1e-14)
    d1 = parse(text).diff("t")
    np.testing.assert_allclose(d2.evaluate({"t": POINTS}), richardson(of_t(d1), POINTS), rtol=1e-7, atol=1e-9)


def test_partial_derivatives_treat_other_variables_as_constants():
    e = parse("t**2*sin(psi0) + psi0", V)
    env = {"t": 1.7, "psi0": 0.4}
    assert e.diff("t").evaluate(env) == pytest.approx(2 * 1.7 * math.sin(0.4), rel=1e-14)
    assert e.diff("psi0").evaluate(env) == pytest.approx(1.7**2 * math.cos(0.4) + 1, rel=1e-14)
    assert e.diff("x") == Const(0.0)


def test_repeated_derivatives_stay_small():
    e = parse("sin(2*t)")
    for _ in range(4):
        e = e.diff("t")
    assert e == parse("16*sin(2*t)")
    e = parse(V0)
    for _ in range(10):
        e = e.diff("t")
    assert len(str(e)) < 40, str(e)


@pytest.mark.parametrize(
    ("text", "simplified"),
    [
        ("0*sin(t)", "0"),
        ("1*t", "t"),
        ("t*1", "t"),
        ("t + 0", "t"),
        ("0 + t", "t"),
        ("t - 0", "t"),
        ("t**1", "t"),
        ("t**0", "1"),
        ("2*3 + 1", "7"),
        ("2*(3*t)", "6*t"),
        ("t - t", "0"),
        ("-(-t)", "t"),
        ("t + -2", "t - 2"),
        ("sin(0)", "0"),
    ],
)
def test_simplification_while_building(text, simplified):
    assert str(parse(text)) == simplified


def test_domain_errors_are_not_folded_and_follow_numpy():
    for text in ("1/0", "log(0)", "sqrt(-1)", "(-8)**(1/3)"):
        e = parse(text)
        assert not isinstance(e, Const), text
    with np.errstate(all="ignore"):
        assert parse("1/0").evaluate({}) == np.inf
        assert parse("log(t)").compile()({"t": 0.0}) == -np.inf
        assert parse("1/t").compile()({"t": 0.0}) == np.inf
        assert np.isnan(parse("sqrt(t)").compile()({"t": -1.0}))
        assert np.isnan(parse("t**0.5").compile()({"t": -1.0}))  # numpy nan, not a Python complex
        assert parse("exp(t)").compile()({"t": 1000.0}) == np.inf


# --------------------------------------------------------------------------------------------------
# Sim I signals
# --------------------------------------------------------------------------------------------------


def test_sim1_v0_and_its_derivatives():
    s = Signal.from_text(V0, field="$.reference.v0")
    t = np.linspace(0.0, 100.0, 201)
    np.testing.assert_allclose(s.value({"t": t}), 0.4 + 0.2 * np.cos(0.2 * t), rtol=1e-15)
    np.testing.assert_allclose(s.rate({"t": t}), -0.04 * np.sin(0.2 * t), rtol=1e-14, atol=1e-17)
    np.testing.assert_allclose(s.accel({"t": t}), -0.008 * np.cos(0.2 * t), rtol=1e-14, atol=1e-17)
    assert s.text == V0
    assert s.variables() == frozenset({"t"})


def test_sim1_omega0_derivative():
    s = Signal.from_text(OMEGA0)
    t = np.linspace(0.0, 100.0, 201)
    np.testing.assert_allclose(s.rate({"t": t}), -0.002 * np.cos(0.2 * t) - 1 / 4000, rtol=1e-14)
    np.testing.assert_allclose(s.accel({"t": t}), 0.0004 * np.sin(0.2 * t), rtol=1e-13, atol=1e-18)


def test_sim1_g0_scale_second_derivative():
    s = Signal.from_text(G0_SCALE)
    t = np.linspace(0.0, 400.0, 401)
    np.testing.assert_allclose(s.accel({"t": t}), -0.4 * 0.02**2 * np.sin(0.02 * t), rtol=1e-13, atol=1e-19)
    np.testing.assert_allclose(s.rate({"t": t}), 0.4 * 0.02 * np.cos(0.02 * t), rtol=1e-13, atol=1e-19)


def _rk4_heading(rate, psi_init: float, t_end: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Integrate ψ₀' = rate(t, ψ₀) with classical RK4 (scalar calls of the compiled rate)."""
    n = round(t_end / dt)
    ts = np.arange(n + 1) * dt
    psi = np.empty(n + 1)
    psi[0] = psi_init

    def f(t: float, p: float) -> float:
        return rate({"t": t, "psi0": p})

    for k in range(n):
        t, p = float(ts[k]), float(psi[k])
        k1 = f(t, p)
        k2 = f(t + dt / 2, p + dt / 2 * k1)
        k3 = f(t + dt / 2, p + dt / 2 * k2)
        k4 = f(t + dt, p + dt * k3)
        psi[k + 1] = p + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ts, psi


@pytest.mark.parametrize("rate_text", [OMEGA0, "0.015 + 0.3*cos(psi0) - t/4000"], ids=["omega0(t)", "rate(t,psi0)"])
def test_sim1_psi0_dependent_entry_along_integrated_heading(rate_text):
    rate = parse(rate_text, V)
    s = Signal.from_text(G0_ENTRY, V, rates={"psi0": rate}, field="$.reference.G0[0][0]")
    dt = 2e-3
    ts, psi = _rk4_heading(rate.compile(), 0.3, 12.0, dt)
    env = {"t": ts, "psi0": psi}
    f, df, ddf = s.value(env), s.rate(env), s.accel(env)
    # five-point stencils: truncation O(dt⁴) (RK4's global error is O(dt⁴) and smooth too);
    # round-off ≈ ε|f|/dt ≈ 1e-13 for the rate and ≈ 5ε|f|/dt² ≈ 3e-10 for the acceleration
    fd1 = (-f[4:] + 8 * f[3:-1] - 8 * f[1:-3] + f[:-4]) / (12 * dt)
    fd2 = (-f[4:] + 16 * f[3:-1] - 30 * f[2:-2] + 16 * f[1:-3] - f[:-4]) / (12 * dt**2)
    np.testing.assert_allclose(df[2:-2], fd1, rtol=0, atol=1e-10)
    np.testing.assert_allclose(ddf[2:-2], fd2, rtol=0, atol=3e-9)
    # the ψ₀ terms matter at this tolerance: ∂f/∂ψ₀·ψ₀' alone is far larger than atol
    partial = s.expr.diff("psi0").evaluate(env) * rate.evaluate(env)
    assert np.max(np.abs(partial)) > 1e-4
    # scalar calls (the compiled fast path) agree with the array path
    k = 2500
    assert s.accel({"t": float(ts[k]), "psi0": float(psi[k])}) == pytest.approx(ddf[k], rel=1e-12, abs=1e-18)


def test_signal_rates_given_as_text_match_rates_given_as_trees():
    a = Signal.from_text(G0_ENTRY, V, rates={"psi0": OMEGA0})
    b = Signal.from_text(G0_ENTRY, V, rates={"psi0": parse(OMEGA0, V)})
    assert a.rate_expr == b.rate_expr and a.accel_expr == b.accel_expr


def test_time_derivative_needs_a_rate_for_every_non_time_variable():
    e = parse(G0_ENTRY, V)
    with pytest.raises(ExpressionError, match=r"rate of 'psi0'"):
        time_derivative(e)
    with pytest.raises(ExpressionError, match=r"'t' is time itself"):
        time_derivative(e, {"t": Const(1.0), "psi0": Const(0.0)})
    # a rate for an unused variable is ignored; a constant rate gives the chain rule by hand
    d = time_derivative(parse("sin(psi0) + t", V), {"psi0": Const(0.5), "unused": Const(1.0)})
    assert d.evaluate({"t": 0.0, "psi0": 0.2}) == pytest.approx(1 + 0.5 * math.cos(0.2), rel=1e-15)


def test_signal_errors_name_the_config_field():
    with pytest.raises(ExpressionError, match=re.escape("(at $.reference.v0)")) as info:
        Signal.from_text("0.4 + x", field="$.reference.v0")
    assert info.value.field == "$.reference.v0"
    assert isinstance(info.value, ConfigError) and isinstance(info.value, ValueError)
    with pytest.raises(ExpressionError, match=r"rate of 'psi0'.*\(at \$\.reference\.G0\)"):
        Signal.from_text(G0_ENTRY, V, field="$.reference.G0")
    with pytest.raises(ExpressionError, match=r"rate of 'psi0': unknown name 'q'.*\(at \$\.g\)"):
        Signal.from_text(G0_ENTRY, V, rates={"psi0": "q"}, field="$.g")
    s = Signal.from_text(G0_ENTRY, V, rates={"psi0": OMEGA0}, field="$.reference.G0")
    with pytest.raises(ExpressionError, match=r"variable 'psi0' has no value.*\(at \$\.reference\.G0\)"):
        s.value({"t": 1.0})


# --------------------------------------------------------------------------------------------------
# Rejected constructs
# --------------------------------------------------------------------------------------------------

REJECTED = [
    ("0.4 + x", r"unknown name 'x' at column 7 in \"0\.4 \+ x\"; allowed variables: t, psi0"),
    ("__import__('os').system('x')", r"call of '__import__\('os'\)\.system' is not allowed"),
    ("().__class__", r"attribute access '\(\)\.__class__' is not allowed at column 1"),
    ("__import__", r"unknown name '__import__'"),
    ("t.real", r"attribute access 't\.real'"),
    ("t[0]", r"subscript 't\[0\]'"),
    ("t < 1", r"comparison 't < 1'"),
    ("t ^ 2", r"operator '\^' in 't \^ 2' is not allowed at column 3 in \"t \^ 2\"; use \*\* for powers"),
    ("t // 2", r"operator '//' in 't // 2'"),
    ("t % 2", r"operator '%'"),
    ("t @ t", r"operator '@'"),
    ("t << 1", r"operator '<<'"),
    ("t & 1", r"operator '&'"),
    ("~t", r"operator '~' in '~t'"),
    ("not t", r"operator 'not' in 'not t'"),
    ("lambda: 1", r"lambda 'lambda: 1'"),
    ("sin(x=t)", r"keyword argument 'x=t' is not allowed in sin\(\) at column 5"),
    ("sin(t, t)", r"sin\(\) takes exactly one argument, got 2"),
    ("cos()", r"cos\(\) takes exactly one argument, got 0"),
    ("sin(*t)", r"unpacking '\*t'"),
    ("foo(t)", r"unknown function 'foo' at column 1.*allowed functions: sin, cos"),
    ("2*t(1)", r"'t' is not a function at column 3"),
    ("pi(1)", r"'pi' is not a function"),
    ("sin", r"function 'sin' must be called"),
    ("True", r"boolean 'True'"),
    ("1j", r"complex number '1j'"),
    ("'abc'", r"string ''abc''"),
    ("None", r"constant 'None'"),
    ("1e999", r"number '1e999' is not finite"),
    ("t if t else 1", r"conditional expression"),
    ("t and 1", r"boolean operator"),
    ("(y := t)", r"assignment expression 'y := t'"),
    ("[t]", r"list '\[t\]'"),
    ("(t, 1)", r"tuple"),
    ("{t}", r"set '\{t\}'"),
    ("{1: t}", r"dict"),
    ("[t for t in (1,)]", r"comprehension"),
    ("f'{t}'", r"f-string"),
    ("0.4 +", r"syntax error"),
    ("sin(t", r"syntax error"),
    ("1 2", r"syntax error"),
    ("t = 1", r"syntax error"),
    ("ψ0 + t", r"character 'ψ' is not allowed .* at column 1"),
    ("t\x00", r"character '\\x00'"),
    ("", r"formula is empty"),
    ("  \n\t ", r"formula is empty"),
    ("t+" * 1000 + "t", rf"2001 characters long, over the limit of {MAX_LENGTH}"),
    ("sin(" * 120 + "t" + ")" * 120, rf"nested deeper than {MAX_DEPTH} levels"),
    ("(" * 300 + "t" + ")" * 300, r"syntax error \(too many nested parentheses\)"),
    ("1+" * 150 + "1", rf"nested deeper than {MAX_DEPTH} levels"),
]


@pytest.mark.parametrize(("text", "message"), REJECTED, ids=[repr(r[0][:30]) for r in REJECTED])
def test_rejected_constructs_name_the_offending_piece(text, message):
    with pytest.raises(ExpressionError, match=message):
        parse(text, V)


def test_syntax_errors_chain_the_original():
    with pytest.raises(ExpressionError) as info:
        parse("0.4 +")
    assert isinstance(info.value.__cause__, SyntaxError)


def test_injection_attempts_never_run(monkeypatch):
    calls = []
    monkeypatch.setattr(os, "system", lambda *a: calls.append(a))
    for text in (
        "__import__('os').system('x')",
        "().__class__",
        "().__class__.__bases__[0].__subclasses__()",
    ):
        with pytest.raises(ExpressionError):
            parse(text)
    assert calls == []


def test_non_string_and_bad_variable_lists_are_rejected():
    with pytest.raises(ExpressionError, match="must be a string, got float"):
        parse(0.4)
    with pytest.raises(ExpressionError, match="clashes with the built-in pi"):
        parse("t", ("t", "pi"))
    with pytest.raises(ExpressionError, match="not an ASCII identifier"):
        parse("t", ("2x",))
    with pytest.raises(ExpressionError, match="not an ASCII identifier"):
        parse("t", ("lambda",))
    assert parse("psi0", "psi0") == Var("psi0")  # one string is one name, not its letters


def test_limits_are_inclusive():
    assert parse("t" + " " * (MAX_LENGTH - 1)) == Var("t")
    deepest = "sin(" * (MAX_DEPTH - 1) + "t" + ")" * (MAX_DEPTH - 1)
    assert parse(deepest).variables() == frozenset({"t"})
    with pytest.raises(ExpressionError, match="nested deeper"):
        parse("sin(" + deepest + ")")


def test_unicode_lookalikes_are_not_normalised_into_names():
    # Python's parser NFKC-normalises identifiers (𝑡 → t); the ASCII check refuses them first.
    with pytest.raises(ExpressionError, match="character"):
        parse("\U0001d461")


def test_evaluating_without_a_variable_names_it():
    e = parse("t*psi0", V)
    with pytest.raises(ExpressionError, match=r"variable 'psi0' has no value \(given: t\)"):
        e.evaluate({"t": 1.0})
    with pytest.raises(ExpressionError, match=r"variable 'psi0' has no value"):
        e.compile()({"t": 1.0})
    with pytest.raises(ExpressionError, match=r"variable 'psi0' has no value"):
        e.compile()({"t": np.ones(3)})


def test_module_uses_no_eval_and_only_allowed_imports():
    tree = ast.parse(Path(expr_module.__file__).read_text())
    banned = {"eval", "exec", "compile", "__import__", "globals", "locals"}
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            assert node.func.id not in banned, ast.unparse(node)
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add((node.module or "").split(".")[0])
    allowed = {
        "__future__",
        "ast",
        "keyword",
        "math",
        "collections",
        "dataclasses",
        "typing",
        "numpy",
        "swarm",
    }
    assert imported <= allowed


# --------------------------------------------------------------------------------------------------
# Printing, the tree API, compile
# --------------------------------------------------------------------------------------------------

ROUND_TRIP = [
    V0,
    OMEGA0,
    G0_SCALE,
    G0_ENTRY,
    "-2**2",
    "(-2)**t",
    "t**-1.5",
    "2**3**t",
    "(2**3)**t",
    "t - (psi0 - 1)",
    "t/(psi0*t)",
    "t*(psi0*t)",
    "t*(psi0/t)",
    "-(t*psi0)",
    "-t**2",
    "1e-07*t + 1e+20",
    "abs(t - psi0)",
    "2*pi*t + e",
]


@pytest.mark.parametrize("text", ROUND_TRIP)
def test_str_round_trips_exactly(text):
    rates = {"psi0": parse(OMEGA0, V)}
    e = parse(text, V)
    env = {"t": np.array([0.3, 1.7, 2.9]), "psi0": np.array([0.2, -1.1, 0.7])}
    for tree in (e, e.diff("t"), e.diff("psi0"), time_derivative(time_derivative(e, rates), rates)):
        again = parse(str(tree), V)
        assert again == tree, str(tree)
        with np.errstate(invalid="ignore"):  # (-2)**t is nan for these t, on both sides
            assert np.array_equal(again.evaluate(env), tree.evaluate(env), equal_nan=True)


def test_printing_respects_precedence():
    t, psi0 = Var("t"), Var("psi0")
    assert str(-(t**2)) == "-t**2"
    assert str(Const(-2.0) ** t) == "(-2)**t"
    assert str(t ** (psi0 * 2)) == "t**(2*psi0)"
    assert str(t - (psi0 + 1)) == "t - (psi0 + 1)"
    assert str(t / (psi0 * t)) == "t/(psi0*t)"
    assert str(parse(V0).diff("t")) == f"{0.2 * -0.2!r}*sin(0.2*t)"


def test_operators_build_simplified_trees():
    t = Var("t")
    assert 2 * t + 1 == parse("2*t + 1")
    assert (t * 0 + 1) * t == t
    assert (1 - t) / 2 == parse("(1 - t)/2")
    assert 2**t == parse("2**t")
    assert Func("sin", t).diff("t") == Func("cos", t)
    with pytest.raises(TypeError):
        _ = t + "1"
    with pytest.raises(ExpressionError, match="unknown function"):
        Func("system", t)
    with pytest.raises(ExpressionError, match="finite"):
        Const(math.inf)


def test_variables_and_is_constant():
    e = parse("t*psi0 + pi", V)
    assert e.variables() == frozenset({"t", "psi0"})
    assert not e.is_constant()
    assert parse("2*pi").is_constant()
    assert parse("2*pi").evaluate({}) == pytest.approx(2 * math.pi, rel=1e-16)
    assert parse("0.4*t").diff("t").is_constant()
    assert parse("e").evaluate({}) == math.e


def test_trees_are_immutable_and_hashable():
    e = parse(V0)
    with pytest.raises(AttributeError):
        e.left = Const(1.0)  # type: ignore[attr-defined]
    assert hash(e) == hash(parse(V0))
    assert len({e, parse(V0)}) == 1


def test_evaluate_broadcasts():
    e = parse("t + psi0", V)
    out = e.evaluate({"t": np.zeros((3, 1)), "psi0": np.arange(4.0)})
    assert out.shape == (3, 4)
    out = e.compile()({"t": np.zeros((3, 1)), "psi0": 1.5})
    assert out.shape == (3, 1)


@pytest.mark.parametrize("text", [V0, OMEGA0, G0_ENTRY, "abs(t - 0.3)*sign(psi0) + tan(t)**3 / sqrt(2 + t**2)"])
def test_compile_agrees_with_evaluate_for_every_input_kind(text):
    e = parse(text, V)
    rates = {"psi0": parse(OMEGA0, V)}
    for tree in (e, time_derivative(time_derivative(e, rates), rates)):
        f = tree.compile()
        for env in (
            {"t": 1.3, "psi0": -0.4},
            {"t": np.float64(1.3), "psi0": np.float64(-0.4)},
            {"t": 2, "psi0": 0},
        ):
            got = f(env)
            assert type(got) is float  # the scalar path ran
            assert got == pytest.approx(float(tree.evaluate(env)), rel=1e-12, abs=1e-15)
        arrays = {"t": np.linspace(0, 5, 7), "psi0": np.linspace(-1, 1, 7)}
        assert np.array_equal(f(arrays), tree.evaluate(arrays))  # the array path is numpy, exactly
        mixed = {"t": 1.3, "psi0": np.linspace(-1, 1, 7)}
        assert np.array_equal(f(mixed), tree.evaluate(mixed))


# --------------------------------------------------------------------------------------------------
# Properties on random formulas
# --------------------------------------------------------------------------------------------------

_variables = st.sampled_from(["t", "psi0"])
_leaves = st.one_of(_variables, _variables, st.integers(-20, 20).map(lambda k: f"{k / 10}"))
# every template is smooth and defined on all of R (denominators and log arguments stay >= 1)
_UNARY = [
    "sin({})",
    "cos({})",
    "tanh({})",
    "atan({})",
    "exp(sin({}))",
    "sqrt(1 + ({})**2)",
    "log(2 + cos({}))",
    "-({})",
]
_BINARY = [
    "({} + {})",
    "({} - {})",
    "({})*({})",
    "({})/(1.5 + ({})**2)",
    "(1.5 + sin({}))**(0.5*cos({}))",
]


def _extend(children: st.SearchStrategy[str]) -> st.SearchStrategy[str]:
    return st.one_of(
        st.tuples(st.sampled_from(_UNARY), children).map(lambda p: p[0].format(p[1])),
        st.tuples(st.sampled_from(_BINARY), children, children).map(lambda p: p[0].format(p[1], p[2])),
        st.tuples(children, st.integers(0, 3)).map(lambda p: f"({p[0]})**{p[1]}"),
    )


formulas = st.recursive(_leaves, _extend, max_leaves=12)
coords = st.floats(-1.5, 1.5, allow_nan=False)


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=formulas, t=coords, psi0=coords)
def test_property_diff_agrees_with_finite_differences(text, t, psi0):
    e = parse(text, V)
    for var in V:
        d = e.diff(var)

        def along(x, var=var, e=e):
            return e.evaluate({"t": t, "psi0": psi0, var: x})

        x0 = t if var == "t" else psi0
        exact = float(d.evaluate({"t": t, "psi0": psi0}))
        approx = float(richardson(along, x0))
        scale = max(1.0, abs(exact), max(abs(float(along(x0 + s))) for s in (-1e-3, 0.0, 1e-3)))
        assert abs(exact - approx) <= 1e-6 * scale, (text, var, str(d), exact, approx)


@settings(max_examples=500, deadline=None)
@given(text=formulas, t=coords, psi0=coords)
def test_property_round_trip_and_compile(text, t, psi0):
    e = parse(text, V)
    env = {"t": t, "psi0": psi0}
    for tree in (e, e.diff("t")):
        again = parse(str(tree), V)
        assert again == tree
        assert again.evaluate(env) == tree.evaluate(env)
        value = float(tree.evaluate(env))
        assert tree.compile()(env) == pytest.approx(value, rel=1e-9, abs=1e-12)
