"""Formulas of time for reference signals, with exact symbolic derivatives (never eval'd).

Scenario configs give v₀(t), ω₀(t), the G₀ scale and similar signals as text such as
``"0.4 + 0.2*cos(0.2*t)"``; the laws need their first and second time derivatives exactly.

| piece                         | name                    | meaning                                         |
|-------------------------------|-------------------------|-------------------------------------------------|
| text → tree                   | :func:`parse`           | whitelisted walk of ``ast.parse(mode="eval")``  |
| f(env)                        | :meth:`Expr.evaluate`   | numpy-vectorised tree walk (the reference)      |
| ∂f/∂v                         | :meth:`Expr.diff`       | symbolic partial derivative, lightly simplified |
| fast f(env)                   | :meth:`Expr.compile`    | closures: ``math`` on scalars, numpy on arrays  |
| df/dt = ∂f/∂t + Σ_v ∂f/∂v · v̇ | :func:`time_derivative` | total derivative, given each non-t rate v̇      |
| (f, ḟ, f̈)                     | :class:`Signal`         | a formula with both time derivatives compiled   |

Grammar: real numbers, the given variables (default ``t``), the constants ``pi`` and ``e``, binary
``+ - * / **``, unary ``+ -`` and one-argument calls of ``sin cos tan exp log sqrt tanh atan abs sign``
(``sign`` is the derivative of ``abs``; it is accepted so that every printed derivative parses again).
Anything else raises :class:`~swarm.errors.ExpressionError` naming the piece and its 1-based column.

Trees are immutable (frozen dataclasses :class:`Const`, :class:`Var`, :class:`Neg`, :class:`Add`,
:class:`Sub`, :class:`Mul`, :class:`Div`, :class:`Pow`, :class:`Func`). Building through :func:`parse`,
:meth:`Expr.diff` or the arithmetic operators folds constants and drops 0 and 1 terms; constructing a
node class directly does not simplify. Domain errors (``log(0)``, ``1/0``) follow numpy: inf or nan
with a RuntimeWarning, never an exception.
"""

from __future__ import annotations

import ast
import keyword
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import ClassVar

import numpy as np

from swarm.errors import ExpressionError

__all__ = [
    "CONSTANTS",
    "FUNCTIONS",
    "MAX_DEPTH",
    "MAX_LENGTH",
    "Add",
    "Const",
    "Div",
    "Expr",
    "Func",
    "Mul",
    "Neg",
    "Pow",
    "Signal",
    "Sub",
    "Var",
    "parse",
    "time_derivative",
]

MAX_LENGTH = 2000
"""Longest accepted formula, in characters."""
MAX_DEPTH = 100
"""Deepest accepted nesting of the parsed syntax tree."""

CONSTANTS: Mapping[str, float] = {"pi": math.pi, "e": math.e}

Value = float | np.ndarray
Env = Mapping[str, float | np.ndarray]
Compiled = Callable[[Env], Value]


# --------------------------------------------------------------------------------------------------
# The trees
# --------------------------------------------------------------------------------------------------


class Expr:
    """A formula tree. Subclasses are frozen dataclasses, so trees are hashable and compare structurally."""

    __slots__ = ()

    def evaluate(self, env: Env) -> Value:
        """The value for ``env`` (names → floats or broadcastable arrays), computed with numpy ufuncs."""
        return self._eval(env)

    def diff(self, var: str) -> Expr:
        """∂self/∂var, symbolic and lightly simplified (0 when ``var`` does not occur)."""
        if not isinstance(var, str):
            raise ExpressionError(f"diff() needs a variable name, got {var!r}")
        if var not in self.variables():
            return ZERO
        return self._d(var)

    def variables(self) -> frozenset[str]:
        """The variable names the formula uses (``pi`` and ``e`` are constants, not variables)."""
        raise NotImplementedError

    def is_constant(self) -> bool:
        """True when no variable occurs, e.g. ``"2*pi"`` or the derivative of ``"0.4*t"``."""
        return not self.variables()

    def compile(self) -> Compiled:
        """A fast evaluator ``env -> value`` built from nested closures (no eval, no code generation).

        When every variable read is a Python (or numpy) float or int, the closures use ``math`` and
        float operators; the first array read switches the call to a numpy evaluation that matches
        :meth:`evaluate`. A domain error on the scalar path (``math.log(0)``, ``1/0``) re-runs the
        call on the numpy path, so both paths give numpy's inf/nan.

        Measured per call (Python 3.11, numpy 2.4, scalar floats; Sim I formulas):
        ``v0 = 0.4 + 0.2*cos(0.2*t)``, its 1st and 2nd derivatives ~0.2 µs each; ``omega0`` ~0.3 µs;
        the ψ₀-dependent G₀ entry ~1.2 µs, its 1st total derivative ~3 µs, its 2nd ~8.5 µs. Closures of
        numpy ufuncs (the array path, used alone) cost ~10x more on scalars: 2.3 µs, 12, 25 and 65 µs.
        """
        if isinstance(self, Const):
            value = self.value
            return lambda env: value
        scalar = self._scalar()
        vector = self._vector()

        def run(env: Env) -> Value:
            try:
                return scalar(env)
            except ExpressionError:
                raise
            except (_Vectorise, ArithmeticError, ValueError):
                return vector(env)

        return run

    def __str__(self) -> str:
        """A formula that :func:`parse` reads back to the same tree (same values, bit for bit)."""
        return self._fmt()[0]

    # -- arithmetic builds simplified trees: Var("t") * 2 + 1 ------------------------------------

    def __neg__(self) -> Expr:
        return _neg(self)

    def __pos__(self) -> Expr:
        return self

    def __add__(self, other: Expr | float) -> Expr:
        o = _lift(other)
        return NotImplemented if o is None else _add(self, o)

    def __radd__(self, other: float) -> Expr:
        o = _lift(other)
        return NotImplemented if o is None else _add(o, self)

    def __sub__(self, other: Expr | float) -> Expr:
        o = _lift(other)
        return NotImplemented if o is None else _sub(self, o)

    def __rsub__(self, other: float) -> Expr:
        o = _lift(other)
        return NotImplemented if o is None else _sub(o, self)

    def __mul__(self, other: Expr | float) -> Expr:
        o = _lift(other)
        return NotImplemented if o is None else _mul(self, o)

    def __rmul__(self, other: float) -> Expr:
        o = _lift(other)
        return NotImplemented if o is None else _mul(o, self)

    def __truediv__(self, other: Expr | float) -> Expr:
        o = _lift(other)
        return NotImplemented if o is None else _div(self, o)

    def __rtruediv__(self, other: float) -> Expr:
        o = _lift(other)
        return NotImplemented if o is None else _div(o, self)

    def __pow__(self, other: Expr | float) -> Expr:
        o = _lift(other)
        return NotImplemented if o is None else _power(self, o)

    def __rpow__(self, other: float) -> Expr:
        o = _lift(other)
        return NotImplemented if o is None else _power(o, self)

    # -- per-node internals -----------------------------------------------------------------------

    def _eval(self, env: Env) -> Value:
        raise NotImplementedError

    def _d(self, var: str) -> Expr:
        raise NotImplementedError

    def _fmt(self) -> tuple[str, int]:
        """(text, precedence): 1 + -, 2 * /, 3 unary minus, 4 **, 5 atoms."""
        raise NotImplementedError

    def _scalar(self) -> Compiled:
        raise NotImplementedError

    def _vector(self) -> Compiled:
        raise NotImplementedError


@dataclass(frozen=True, slots=True)
class Const(Expr):
    """A finite real number (stored as a float; -0.0 is stored as 0.0)."""

    value: float

    def __post_init__(self) -> None:
        if isinstance(self.value, bool) or not isinstance(self.value, int | float | np.floating | np.integer):
            raise ExpressionError(f"a constant must be a real number, got {self.value!r}")
        v = float(self.value)
        if not math.isfinite(v):
            raise ExpressionError(f"a constant must be finite, got {v!r}")
        object.__setattr__(self, "value", v + 0.0)

    def variables(self) -> frozenset[str]:
        return _NO_VARS

    def _eval(self, env: Env) -> Value:
        return self.value

    def _d(self, var: str) -> Expr:
        return ZERO

    def _fmt(self) -> tuple[str, int]:
        v = self.value
        text = str(int(v)) if v.is_integer() and abs(v) < 1e16 else repr(v)
        return text, (5 if v >= 0 else 3)

    def _scalar(self) -> Compiled:
        v = self.value
        return lambda env: v

    _vector = _scalar


@dataclass(frozen=True, slots=True)
class Var(Expr):
    """A named variable such as ``t`` or ``psi0``."""

    name: str

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and self.name.isidentifier() and self.name.isascii()):
            raise ExpressionError(f"a variable name must be an ASCII identifier, got {self.name!r}")

    def variables(self) -> frozenset[str]:
        return frozenset((self.name,))

    def _eval(self, env: Env) -> Value:
        return np.asarray(_read(env, self.name), dtype=float)

    def _d(self, var: str) -> Expr:
        return ONE if var == self.name else ZERO

    def _fmt(self) -> tuple[str, int]:
        return self.name, 5

    def _scalar(self) -> Compiled:
        name = self.name

        def read(env: Env) -> float:
            try:
                v = env[name]
            except KeyError:
                raise _missing(name, env) from None
            if type(v) is float:
                return v
            if isinstance(v, int | float):  # numpy float64, int, bool
                return float(v)
            raise _Vectorise

        return read

    def _vector(self) -> Compiled:
        name = self.name
        return lambda env: np.asarray(_read(env, name), dtype=float)


@dataclass(frozen=True, slots=True)
class Neg(Expr):
    """−arg."""

    arg: Expr

    def variables(self) -> frozenset[str]:
        return self.arg.variables()

    def _eval(self, env: Env) -> Value:
        return np.negative(self.arg._eval(env))

    def _d(self, var: str) -> Expr:
        return _neg(self.arg._d(var))

    def _fmt(self) -> tuple[str, int]:
        s, p = self.arg._fmt()
        return ("-" + (s if p >= 3 else f"({s})")), 3

    def _scalar(self) -> Compiled:
        f = self.arg._scalar()
        return lambda env: -f(env)

    def _vector(self) -> Compiled:
        f = self.arg._vector()
        return lambda env: np.negative(f(env))


@dataclass(frozen=True, slots=True)
class _Binary(Expr):
    left: Expr
    right: Expr

    _symbol: ClassVar[str] = "?"
    _prec: ClassVar[int] = 0
    _ufunc: ClassVar[Callable[..., Value]]

    def variables(self) -> frozenset[str]:
        return self.left.variables() | self.right.variables()

    def _eval(self, env: Env) -> Value:
        return type(self)._ufunc(self.left._eval(env), self.right._eval(env))

    def _fmt(self) -> tuple[str, int]:
        ls, lp = self.left._fmt()
        rs, rp = self.right._fmt()
        p = self._prec
        # left-associative: the left operand may share the precedence, the right one must bind tighter
        left_paren, right_paren = (lp < 5, rp < 3) if p == 4 else (lp < p, rp <= p)
        if left_paren:
            ls = f"({ls})"
        if right_paren:
            rs = f"({rs})"
        return f"{ls}{self._symbol}{rs}", p

    def _vector(self) -> Compiled:
        u = type(self)._ufunc
        fa = self.left._vector()
        fb = self.right._vector()
        return lambda env: u(fa(env), fb(env))

    def _operands(self) -> tuple[Compiled, Compiled, float | None, float | None]:
        ca = self.left.value if isinstance(self.left, Const) else None
        cb = self.right.value if isinstance(self.right, Const) else None
        return self.left._scalar(), self.right._scalar(), ca, cb


@dataclass(frozen=True, slots=True)
class Add(_Binary):
    """left + right."""

    _symbol: ClassVar[str] = " + "
    _prec: ClassVar[int] = 1
    _ufunc = staticmethod(np.add)

    def _d(self, var: str) -> Expr:
        return _add(self.left._d(var), self.right._d(var))

    def _scalar(self) -> Compiled:
        fa, fb, ca, cb = self._operands()
        if ca is not None:
            return lambda env: ca + fb(env)
        if cb is not None:
            return lambda env: fa(env) + cb
        return lambda env: fa(env) + fb(env)


@dataclass(frozen=True, slots=True)
class Sub(_Binary):
    """left − right."""

    _symbol: ClassVar[str] = " - "
    _prec: ClassVar[int] = 1
    _ufunc = staticmethod(np.subtract)

    def _d(self, var: str) -> Expr:
        return _sub(self.left._d(var), self.right._d(var))

    def _scalar(self) -> Compiled:
        fa, fb, ca, cb = self._operands()
        if ca is not None:
            return lambda env: ca - fb(env)
        if cb is not None:
            return lambda env: fa(env) - cb
        return lambda env: fa(env) - fb(env)


@dataclass(frozen=True, slots=True)
class Mul(_Binary):
    """left · right (simplified trees keep a constant factor on the left)."""

    _symbol: ClassVar[str] = "*"
    _prec: ClassVar[int] = 2
    _ufunc = staticmethod(np.multiply)

    def _d(self, var: str) -> Expr:
        a, b = self.left, self.right
        return _add(_mul(a._d(var), b), _mul(a, b._d(var)))

    def _scalar(self) -> Compiled:
        fa, fb, ca, cb = self._operands()
        if ca is not None:
            return lambda env: ca * fb(env)
        if cb is not None:
            return lambda env: fa(env) * cb
        return lambda env: fa(env) * fb(env)


@dataclass(frozen=True, slots=True)
class Div(_Binary):
    """left / right."""

    _symbol: ClassVar[str] = "/"
    _prec: ClassVar[int] = 2
    _ufunc = staticmethod(np.divide)

    def _d(self, var: str) -> Expr:
        a, b = self.left, self.right
        da = a._d(var)
        if var not in b.variables():
            return _div(da, b)
        return _sub(_div(da, b), _div(_mul(a, b._d(var)), _power(b, TWO)))

    def _scalar(self) -> Compiled:
        fa, fb, ca, cb = self._operands()
        if ca is not None:
            return lambda env: ca / fb(env)
        if cb is not None:
            return lambda env: fa(env) / cb
        return lambda env: fa(env) / fb(env)


@dataclass(frozen=True, slots=True)
class Pow(_Binary):
    """left ** right (right-associative, binds tighter than unary minus on its left)."""

    _symbol: ClassVar[str] = "**"
    _prec: ClassVar[int] = 4
    _ufunc = staticmethod(np.power)

    def _d(self, var: str) -> Expr:
        base, n = self.left, self.right
        if var not in n.variables():
            return _mul(_mul(n, _power(base, _sub(n, ONE))), base._d(var))
        if var not in base.variables():
            return _mul(_mul(self, _func("log", base)), n._d(var))
        return _mul(self, _add(_mul(n._d(var), _func("log", base)), _div(_mul(n, base._d(var)), base)))

    def _scalar(self) -> Compiled:
        fa, fb, ca, cb = self._operands()
        pw = math.pow  # raises ValueError where a float ** would go complex; numpy then gives nan
        if cb == 2.0:

            def square(env: Env) -> float:
                x = fa(env)
                return x * x

            return square
        if ca is not None:
            return lambda env: pw(ca, fb(env))
        if cb is not None:
            return lambda env: pw(fa(env), cb)
        return lambda env: pw(fa(env), fb(env))


@dataclass(frozen=True, slots=True)
class Func(Expr):
    """name(arg) for a function in :data:`FUNCTIONS`."""

    name: str
    arg: Expr

    def __post_init__(self) -> None:
        if self.name not in FUNCTIONS:
            raise ExpressionError(f"unknown function {self.name!r}; allowed functions: {_FUNCTION_LIST}")

    def variables(self) -> frozenset[str]:
        return self.arg.variables()

    def _eval(self, env: Env) -> Value:
        return FUNCTIONS[self.name].ufunc(self.arg._eval(env))

    def _d(self, var: str) -> Expr:
        return _mul(FUNCTIONS[self.name].slope(self.arg), self.arg._d(var))

    def _fmt(self) -> tuple[str, int]:
        return f"{self.name}({self.arg._fmt()[0]})", 5

    def _scalar(self) -> Compiled:
        f = FUNCTIONS[self.name].scalar
        fa = self.arg._scalar()
        return lambda env: f(fa(env))

    def _vector(self) -> Compiled:
        u = FUNCTIONS[self.name].ufunc
        fa = self.arg._vector()
        return lambda env: u(fa(env))


@dataclass(frozen=True, slots=True)
class _Function:
    ufunc: Callable[[Value], Value]
    scalar: Callable[[float], float]
    slope: Callable[[Expr], Expr]
    """f′(a) as an expression of the argument a (the chain rule multiplies by a′)."""


def _sign(x: float) -> float:
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return x * 0.0  # ±0 → 0, nan → nan, like np.sign


FUNCTIONS: Mapping[str, _Function] = {
    "sin": _Function(np.sin, math.sin, lambda a: _func("cos", a)),
    "cos": _Function(np.cos, math.cos, lambda a: _neg(_func("sin", a))),
    "tan": _Function(np.tan, math.tan, lambda a: _div(ONE, _power(_func("cos", a), TWO))),
    "exp": _Function(np.exp, math.exp, lambda a: _func("exp", a)),
    "log": _Function(np.log, math.log, lambda a: _div(ONE, a)),
    "sqrt": _Function(np.sqrt, math.sqrt, lambda a: _div(Const(0.5), _func("sqrt", a))),
    "tanh": _Function(np.tanh, math.tanh, lambda a: _sub(ONE, _power(_func("tanh", a), TWO))),
    "atan": _Function(np.arctan, math.atan, lambda a: _div(ONE, _add(ONE, _power(a, TWO)))),
    "abs": _Function(np.abs, abs, lambda a: _func("sign", a)),
    "sign": _Function(np.sign, _sign, lambda a: ZERO),
}
_FUNCTION_LIST = ", ".join(FUNCTIONS)

ZERO = Const(0.0)
ONE = Const(1.0)
TWO = Const(2.0)
_NO_VARS: frozenset[str] = frozenset()


class _Vectorise(Exception):
    """Raised by a scalar-path variable read that found an array: re-run the call with numpy."""


def _read(env: Env, name: str) -> float | np.ndarray:
    try:
        return env[name]
    except KeyError:
        raise _missing(name, env) from None


def _missing(name: str, env: Env) -> ExpressionError:
    given = ", ".join(sorted(map(str, env))) or "nothing"
    return ExpressionError(f"variable '{name}' has no value (given: {given})")


# --------------------------------------------------------------------------------------------------
# Simplifying constructors: constant folding, 0 and 1 rules, constant factors to the front
# --------------------------------------------------------------------------------------------------


def _lift(x: object) -> Expr | None:
    if isinstance(x, Expr):
        return x
    if isinstance(x, int | float) and not isinstance(x, bool):
        return Const(x)
    return None


def _fold(fn: Callable[..., Value], *args: float) -> Const | None:
    """fn(*args) as a constant when finite and real (so 1/0, log(-1) stay symbolic, as numpy would do)."""
    with np.errstate(all="ignore"):
        v = float(fn(*args))
    return Const(v) if math.isfinite(v) else None


def _negative_scaled(x: Expr) -> bool:
    """x is (negative constant)·y or (negative constant)/y."""
    return isinstance(x, Mul | Div) and isinstance(x.left, Const) and x.left.value < 0.0


def _add(a: Expr, b: Expr) -> Expr:
    if isinstance(a, Const):
        if isinstance(b, Const):
            return _fold(np.add, a.value, b.value) or Add(a, b)
        if a.value == 0.0:
            return b
    if isinstance(b, Const):
        if b.value == 0.0:
            return a
        if b.value < 0.0:
            return _sub(a, Const(-b.value))
    if isinstance(b, Neg):
        return _sub(a, b.arg)
    if isinstance(a, Neg):
        return _sub(b, a.arg)
    if _negative_scaled(b):
        return _sub(a, _neg(b))
    return Add(a, b)


def _sub(a: Expr, b: Expr) -> Expr:
    if isinstance(a, Const) and isinstance(b, Const):
        return _fold(np.subtract, a.value, b.value) or Sub(a, b)
    if isinstance(b, Const) and b.value == 0.0:
        return a
    if isinstance(a, Const) and a.value == 0.0:
        return _neg(b)
    if a == b:
        return ZERO
    if isinstance(b, Const) and b.value < 0.0:
        return _add(a, Const(-b.value))
    if isinstance(b, Neg):
        return _add(a, b.arg)
    if _negative_scaled(b):
        return _add(a, _neg(b))
    return Sub(a, b)


def _neg(a: Expr) -> Expr:
    if isinstance(a, Const):
        return Const(-a.value)
    if isinstance(a, Neg):
        return a.arg
    if isinstance(a, Mul) and isinstance(a.left, Const):
        return _mul(Const(-a.left.value), a.right)
    if isinstance(a, Div) and isinstance(a.left, Const):
        return _div(Const(-a.left.value), a.right)
    if isinstance(a, Sub):
        return _sub(a.right, a.left)
    return Neg(a)


def _mul(a: Expr, b: Expr) -> Expr:
    if isinstance(b, Const) and not isinstance(a, Const):
        a, b = b, a
    if isinstance(a, Const):
        c = a.value
        if isinstance(b, Const):
            return _fold(np.multiply, c, b.value) or Mul(a, b)
        if c == 0.0:
            return ZERO
        if c == 1.0:
            return b
        if c == -1.0:
            return _neg(b)
        if isinstance(b, Neg):
            return _mul(Const(-c), b.arg)
        if isinstance(b, Mul | Div) and isinstance(b.left, Const):
            k = _fold(np.multiply, c, b.left.value)
            if k is not None:
                return _mul(k, b.right) if isinstance(b, Mul) else _div(k, b.right)
        return Mul(a, b)
    if isinstance(a, Neg):
        return _neg(_mul(a.arg, b))
    if isinstance(b, Neg):
        return _neg(_mul(a, b.arg))
    if isinstance(a, Mul) and isinstance(a.left, Const):
        return _mul(a.left, _mul(a.right, b))
    if isinstance(b, Mul) and isinstance(b.left, Const):
        return _mul(b.left, _mul(a, b.right))
    if isinstance(b, Div) and isinstance(b.left, Const):
        return _div(_mul(b.left, a), b.right)
    if isinstance(a, Div) and isinstance(a.left, Const):
        return _div(_mul(a.left, b), a.right)
    if a == b:
        return _power(a, TWO)
    return Mul(a, b)


def _div(a: Expr, b: Expr) -> Expr:
    if isinstance(a, Const):
        if isinstance(b, Const):
            return _fold(np.divide, a.value, b.value) or Div(a, b)
        if a.value == 0.0:
            return ZERO
    if isinstance(b, Const):
        if b.value == 1.0:
            return a
        if b.value == -1.0:
            return _neg(a)
        if isinstance(a, Mul) and isinstance(a.left, Const):
            k = _fold(np.divide, a.left.value, b.value)
            if k is not None:
                return _mul(k, a.right)
    if isinstance(a, Neg):
        return _neg(_div(a.arg, b))
    if isinstance(b, Neg):
        return _neg(_div(a, b.arg))
    return Div(a, b)


def _power(a: Expr, b: Expr) -> Expr:
    if isinstance(b, Const):
        if isinstance(a, Const):
            return _fold(np.power, a.value, b.value) or Pow(a, b)
        if b.value == 0.0:
            return ONE
        if b.value == 1.0:
            return a
    if isinstance(a, Const) and a.value == 1.0:
        return ONE
    return Pow(a, b)


def _func(name: str, a: Expr) -> Expr:
    if isinstance(a, Const):
        folded = _fold(FUNCTIONS[name].ufunc, a.value)
        if folded is not None:
            return folded
    return Func(name, a)


# --------------------------------------------------------------------------------------------------
# Parsing: a whitelist walk of Python's own expression grammar
# --------------------------------------------------------------------------------------------------

_BINARY: Mapping[type[ast.operator], Callable[[Expr, Expr], Expr]] = {
    ast.Add: _add,
    ast.Sub: _sub,
    ast.Mult: _mul,
    ast.Div: _div,
    ast.Pow: _power,
}
_OPERATOR_SYMBOLS: Mapping[type[ast.AST], str] = {
    ast.FloorDiv: "//",
    ast.Mod: "%",
    ast.MatMult: "@",
    ast.BitXor: "^",
    ast.BitAnd: "&",
    ast.BitOr: "|",
    ast.LShift: "<<",
    ast.RShift: ">>",
    ast.Invert: "~",
    ast.Not: "not",
}
_KINDS: Mapping[type[ast.AST], str] = {
    ast.Attribute: "attribute access",
    ast.Subscript: "subscript",
    ast.Slice: "slice",
    ast.Compare: "comparison",
    ast.BoolOp: "boolean operator",
    ast.IfExp: "conditional expression",
    ast.Lambda: "lambda",
    ast.NamedExpr: "assignment expression",
    ast.Starred: "unpacking",
    ast.Tuple: "tuple",
    ast.List: "list",
    ast.Set: "set",
    ast.Dict: "dict",
    ast.ListComp: "comprehension",
    ast.SetComp: "comprehension",
    ast.DictComp: "comprehension",
    ast.GeneratorExp: "generator expression",
    ast.JoinedStr: "f-string",
    ast.Await: "await",
    ast.Yield: "yield",
    ast.YieldFrom: "yield",
}


def parse(text: str, variables: Iterable[str] = ("t",)) -> Expr:
    """Parse a formula of the given variables into a simplified :class:`Expr`.

    ``variables`` lists the allowed names (a single string is taken as one name). Newlines and tabs
    count as spaces; leading and trailing blanks are ignored and columns count from the first
    non-blank character, 1-based. Raises :class:`ExpressionError` for anything outside the grammar of
    the module docstring, for texts longer than :data:`MAX_LENGTH` and for nesting deeper than
    :data:`MAX_DEPTH`.
    """
    names = _check_variables(variables)
    formula = _normalise(text)
    try:
        tree = ast.parse(formula, mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(_syntax_message(exc, formula)) from exc
    except (RecursionError, MemoryError) as exc:  # the parser's own limits, before ours
        raise ExpressionError(f'formula is nested too deeply to parse: "{_excerpt(formula, 0)}"') from exc
    return _Walker(formula, names).walk(tree.body, 1)


def _check_variables(variables: Iterable[str]) -> tuple[str, ...]:
    if isinstance(variables, str):
        variables = (variables,)
    names = tuple(dict.fromkeys(variables))
    for n in names:
        if not (isinstance(n, str) and n.isidentifier() and n.isascii()) or keyword.iskeyword(n):
            raise ExpressionError(f"variable name {n!r} is not an ASCII identifier")
        if n in CONSTANTS or n in FUNCTIONS:
            raise ExpressionError(f"variable name '{n}' clashes with the built-in {n}")
    return names


def _normalise(text: str) -> str:
    if not isinstance(text, str):
        raise ExpressionError(f"a formula must be a string, got {type(text).__name__} {text!r}")
    if len(text) > MAX_LENGTH:
        raise ExpressionError(
            f'formula is {len(text)} characters long, over the limit of {MAX_LENGTH}: "{text[:40]}..."'
        )
    formula = text.translate({9: 32, 10: 32, 13: 32}).strip()
    if not formula:
        raise ExpressionError("formula is empty")
    if not (formula.isascii() and formula.isprintable()):
        for i, ch in enumerate(formula):
            if not " " <= ch <= "~":
                raise ExpressionError(
                    _at(f"character {ch!r} is not allowed (formulas are printable ASCII)", i, formula)
                )
    return formula


def _excerpt(formula: str, col: int) -> str:
    if len(formula) <= 100:
        return formula
    lo, hi = max(0, col - 40), min(len(formula), col + 40)
    return ("..." if lo else "") + formula[lo:hi] + ("..." if hi < len(formula) else "")


def _at(what: str, col: int, formula: str, tail: str = "") -> str:
    return f'{what} at column {col + 1} in "{_excerpt(formula, col)}"{tail}'


def _syntax_message(exc: SyntaxError, formula: str) -> str:
    msg = exc.msg or "invalid syntax"
    offset = exc.offset or 0
    if 1 <= offset <= len(formula):
        return _at(f"syntax error ({msg})", offset - 1, formula)
    return f'syntax error ({msg}) at the end of "{_excerpt(formula, len(formula))}"'


def _short(piece: str) -> str:
    return piece if len(piece) <= 60 else piece[:57] + "..."


class _Walker:
    """Turns a whitelisted ``ast`` tree into an :class:`Expr`; everything else is an error."""

    def __init__(self, formula: str, names: tuple[str, ...]) -> None:
        self.formula = formula
        self.names = names

    def fail(self, what: str, where: ast.AST | int, tail: str = "") -> None:
        col = where if isinstance(where, int) else getattr(where, "col_offset", 0)
        raise ExpressionError(_at(what, col, self.formula, tail))

    def piece(self, node: ast.AST) -> str:
        return _short(ast.get_source_segment(self.formula, node) or type(node).__name__)

    def walk(self, node: ast.AST, depth: int) -> Expr:
        if depth > MAX_DEPTH:
            self.fail(f"formula is nested deeper than {MAX_DEPTH} levels", node)
        if isinstance(node, ast.Constant):
            return self.constant(node)
        if isinstance(node, ast.Name):
            return self.name(node)
        if isinstance(node, ast.BinOp):
            return self.binary(node, depth)
        if isinstance(node, ast.UnaryOp):
            return self.unary(node, depth)
        if isinstance(node, ast.Call):
            return self.call(node, depth)
        kind = _KINDS.get(type(node), type(node).__name__)
        self.fail(f"{kind} '{self.piece(node)}' is not allowed", node)
        raise AssertionError  # unreachable: fail() raises

    def constant(self, node: ast.Constant) -> Expr:
        v = node.value
        if isinstance(v, bool):
            self.fail(f"boolean '{self.piece(node)}' is not a number", node)
        if isinstance(v, int | float):
            try:
                f = float(v)
            except OverflowError:
                f = math.inf
            if not math.isfinite(f):
                self.fail(f"number '{self.piece(node)}' is not finite", node)
            return Const(f)
        kind = {complex: "complex number", str: "string", bytes: "bytes"}.get(type(v), "constant")
        self.fail(f"{kind} '{self.piece(node)}' is not allowed", node, "; only real numbers are")
        raise AssertionError

    def name(self, node: ast.Name) -> Expr:
        n = node.id
        if n in self.names:
            return Var(n)
        if n in CONSTANTS:
            return Const(CONSTANTS[n])
        if n in FUNCTIONS:
            self.fail(f"function '{n}' must be called, as in {n}(t)", node)
        allowed = ", ".join(self.names) or "none"
        self.fail(f"unknown name '{n}'", node, f"; allowed variables: {allowed}; constants: pi, e")
        raise AssertionError

    def binary(self, node: ast.BinOp, depth: int) -> Expr:
        build = _BINARY.get(type(node.op))
        if build is None:
            symbol = _OPERATOR_SYMBOLS.get(type(node.op), type(node.op).__name__)
            col = self.formula.find(symbol, node.left.end_col_offset or 0, node.right.col_offset)
            hint = (
                "; use ** for powers" if isinstance(node.op, ast.BitXor) else "; only + - * / ** are allowed"
            )
            where = max(col, node.col_offset)
            self.fail(f"operator '{symbol}' in '{self.piece(node)}' is not allowed", where, hint)
        return build(self.walk(node.left, depth + 1), self.walk(node.right, depth + 1))

    def unary(self, node: ast.UnaryOp, depth: int) -> Expr:
        if isinstance(node.op, ast.UAdd):
            return self.walk(node.operand, depth + 1)
        if isinstance(node.op, ast.USub):
            return _neg(self.walk(node.operand, depth + 1))
        symbol = _OPERATOR_SYMBOLS.get(type(node.op), type(node.op).__name__)
        self.fail(f"operator '{symbol}' in '{self.piece(node)}' is not allowed", node, "; only unary + - are")
        raise AssertionError

    def call(self, node: ast.Call, depth: int) -> Expr:
        f = node.func
        if not isinstance(f, ast.Name):
            self.fail(
                f"call of '{self.piece(f)}' is not allowed", node, f"; only {_FUNCTION_LIST} can be called"
            )
            raise AssertionError
        if f.id not in FUNCTIONS:
            if f.id in self.names or f.id in CONSTANTS:
                self.fail(f"'{f.id}' is not a function", f)
            self.fail(f"unknown function '{f.id}'", f, f"; allowed functions: {_FUNCTION_LIST}")
        if node.keywords:
            kw = node.keywords[0]
            self.fail(f"keyword argument '{self.piece(kw)}' is not allowed in {f.id}()", kw)
        if len(node.args) != 1:
            self.fail(f"{f.id}() takes exactly one argument, got {len(node.args)}", node)
        return _func(f.id, self.walk(node.args[0], depth + 1))


# --------------------------------------------------------------------------------------------------
# Total time derivatives and precompiled signals
# --------------------------------------------------------------------------------------------------


def time_derivative(expr: Expr, rates: Mapping[str, Expr] | None = None) -> Expr:
    """d expr/dt = ∂expr/∂t + Σ_v ∂expr/∂v · rates[v] over every variable v ≠ t in ``expr``.

    ``rates`` maps each such variable to an expression of its time derivative, e.g.
    ``{"psi0": omega0}`` for ψ̇₀ = ω₀. Rates may use any variable that itself has a rate (or t), so
    applying this twice gives the exact second derivative along the trajectory.
    """
    rates = dict(rates or {})
    if "t" in rates:
        raise ExpressionError("'t' is time itself (dt/dt = 1); do not give it a rate")
    out = expr.diff("t")
    for v in sorted(expr.variables() - {"t"}):
        rate = rates.get(v)
        if rate is None:
            raise ExpressionError(
                f"the time derivative needs the rate of '{v}'; give rates={{'{v}': <formula of d{v}/dt>}}"
            )
        if not isinstance(rate, Expr):
            raise ExpressionError(f"the rate of '{v}' must be an Expr, got {type(rate).__name__}")
        out = _add(out, _mul(expr.diff(v), rate))
    return out


def _locate(fn: Compiled, field: str | None) -> Compiled:
    """``fn`` with ExpressionErrors re-raised carrying ``field`` (unchanged when field is None)."""
    if field is None:
        return fn

    def located(env: Env) -> Value:
        try:
            return fn(env)
        except ExpressionError as exc:
            if exc.field is not None:
                raise
            raise ExpressionError(str(exc), field=field) from exc

    return located


@dataclass(frozen=True, slots=True)
class Signal:
    """A reference signal f with ḟ and f̈ precompiled: ``value``, ``rate`` and ``accel`` of an env."""

    text: str
    expr: Expr
    rate_expr: Expr
    accel_expr: Expr
    field: str | None = None
    _value: Compiled = dc_field(init=False, repr=False, compare=False)
    _rate: Compiled = dc_field(init=False, repr=False, compare=False)
    _accel: Compiled = dc_field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_value", _locate(self.expr.compile(), self.field))
        object.__setattr__(self, "_rate", _locate(self.rate_expr.compile(), self.field))
        object.__setattr__(self, "_accel", _locate(self.accel_expr.compile(), self.field))

    @classmethod
    def from_text(
        cls,
        text: str,
        variables: Iterable[str] = ("t",),
        rates: Mapping[str, Expr | str] | None = None,
        field: str | None = None,
    ) -> Signal:
        """Parse ``text`` and differentiate it twice in time. Rates may be given as text (parsed with the
        same variables). ``field`` (a config path such as ``$.reference.v0``) is named by every error."""
        try:
            names = _check_variables(variables)
            parsed_rates: dict[str, Expr] = {}
            for v, r in (rates or {}).items():
                try:
                    parsed_rates[v] = parse(r, names) if isinstance(r, str) else r
                except ExpressionError as exc:
                    raise ExpressionError(f"rate of '{v}': {exc}") from exc
            return cls.from_expr(parse(text, names), parsed_rates, field=field, text=text)
        except ExpressionError as exc:
            if field is None or exc.field is not None:
                raise
            raise ExpressionError(str(exc), field=field) from exc

    @classmethod
    def from_expr(
        cls,
        expr: Expr,
        rates: Mapping[str, Expr] | None = None,
        field: str | None = None,
        text: str | None = None,
    ) -> Signal:
        """Like :meth:`from_text` for an already built tree (``text`` defaults to ``str(expr)``)."""
        try:
            first = time_derivative(expr, rates)
            second = time_derivative(first, rates)
        except ExpressionError as exc:
            if field is None or exc.field is not None:
                raise
            raise ExpressionError(str(exc), field=field) from exc
        return cls(str(expr) if text is None else text, expr, first, second, field)

    def value(self, env: Env) -> Value:
        """f(env)."""
        return self._value(env)

    def rate(self, env: Env) -> Value:
        """ḟ(env), the exact first time derivative."""
        return self._rate(env)

    def accel(self, env: Env) -> Value:
        """f̈(env), the exact second time derivative."""
        return self._accel(env)

    def variables(self) -> frozenset[str]:
        """Every name that ``value``, ``rate`` and ``accel`` read from the env."""
        return self.expr.variables() | self.rate_expr.variables() | self.accel_expr.variables()
