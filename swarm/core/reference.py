"""Agent 0: the reference signals and every derivative the laws use, exactly.

| quantity                          | source                                  | function                    |
|-----------------------------------|-----------------------------------------|-----------------------------|
| ṙ0 = v0 u(ψ0), ψ̇0 = ω0 (sec. 3.3) | formulas of t, integrated (Simpson)     | :func:`integrate_reference` |
| v̇0, ω̇0                            | symbolic derivatives of the formulas    | :func:`sample_signals`      |
| ψ_c: natural/fixed/predefined     | Remarks 3.2, 3.4                        | :func:`sample_signals`      |
| ĉ_0 = u(ψ_c), ĉ̇_0, ĉ̈_0           | Lemma 3.2                               | :func:`sample_signals`      |
| G0, Ġ0, G̈0 (Assumption 3.4)      | formulas of t and ψ0, times a reshape M | :func:`sample_signals`      |
| online reshape M(t)               | C² quintic blends, superposed           | :func:`reshape_multiplier`  |
| the reference as a neighbour row  | Lemma 3.3's agent-0 conventions         | :func:`pack_reference`      |
| the reference at arbitrary times  | integrated over the dt grid plus them   | :func:`reference_at`        |
| where a signal is first not finite | every sample the laws use               | :func:`first_non_finite`    |

Derivatives of the formulas are symbolic (:mod:`swarm.core.expr`), so nothing lags. Only r0 and ψ0
are integrated numerically (composite Simpson per step, error O(h⁴)).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from swarm.core import laws
from swarm.core.expr import Signal
from swarm.core.geometry import mat

ORIENTATION_MODES = ("natural", "fixed", "predefined")


@dataclass(frozen=True)
class ReshapeEvent:
    """An operator's reshape: blend the multiplier M from the previous target to ``target`` over ``over_s`` from ``t_start_s``."""

    t_start_s: float
    over_s: float
    target: tuple[float, float, float, float]  # row-major 2x2


@dataclass(frozen=True)
class ReferenceSpec:
    """What agent 0 is given: initial pose, v0(t), ω0(t), the orientation signal, G0(t, ψ0), ϖ0.

    ``orientation``: ``natural`` (ψ_c = ψ0), ``fixed`` (ψ_c = ``psi_c`` constant) or ``predefined``
    (ψ_c = ``psi_c`` a formula of t). ``G0``: four formulas (row-major) of t and psi0.
    """

    r0_0: tuple[float, float]
    psi0_0: float
    v0: Signal
    omega0: Signal
    G0: tuple[Signal, Signal, Signal, Signal]
    orientation: str = "natural"
    psi_c: Signal | None = None
    varpi0: float = 0.0
    reshapes: tuple[ReshapeEvent, ...] = field(default_factory=tuple)


class ReferenceSamples(NamedTuple):
    """Reference signals at times ``t`` (T,): world frame. Shapes (T,), (T, 2) or (T, 2, 2)."""

    t: np.ndarray
    r0: np.ndarray
    psi0: np.ndarray
    v0: np.ndarray
    v0_dot: np.ndarray
    omega0: np.ndarray
    omega0_dot: np.ndarray
    psi_c: np.ndarray
    psi_c_dot: np.ndarray
    psi_c_ddot: np.ndarray
    c0: np.ndarray
    c0_dot: np.ndarray
    c0_ddot: np.ndarray
    G0: np.ndarray
    G0_dot: np.ndarray
    G0_ddot: np.ndarray


def _env(t: np.ndarray, psi0: np.ndarray | None = None) -> dict[str, np.ndarray]:
    env = {"t": t}
    if psi0 is not None:
        env["psi0"] = psi0
    return env


def _as_array(x: float | np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.broadcast_to(np.asarray(x, dtype=float), t.shape).astype(float)


def integrate_reference(
    spec: ReferenceSpec, t: np.ndarray, r0_start: np.ndarray | None = None, psi0_start: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """ψ0 and r0 on the grid ``t`` (T,), starting at t[0] from (``r0_start``, ``psi0_start``)
    (default: the spec's initial pose, which must then be at t[0] = 0).

    Each step [t_n, t_{n+1}] uses composite Simpson with ω0 at quarter points for ψ0 and with
    v0 u(ψ0) at the step's ends and midpoint for r0: O(h⁴), vectorised. The steps' increments are
    added to the start one after another (a running sum from the start value, not the start plus a
    sum of increments), so the result is bit for bit the same whether the grid is integrated at once
    (the simulator) or in pieces of any length (the reference process, whose pieces depend on when the
    world's ticks arrive).
    """
    t = np.asarray(t, dtype=float)
    r_start = np.asarray(spec.r0_0 if r0_start is None else r0_start, dtype=float)
    p_start = spec.psi0_0 if psi0_start is None else psi0_start
    if t.size == 1:
        return r_start[None, :].copy(), np.array([p_start])
    h = np.diff(t)
    tq = np.concatenate([(t[:-1, None] + h[:, None] * np.array([0.0, 0.25, 0.5, 0.75])).ravel(), t[-1:]])
    om = _as_array(spec.omega0.value(_env(tq)), tq)
    om4 = om[:-1].reshape(-1, 4)
    om_end = np.concatenate([om4[1:, 0], om[-1:]])
    # ψ0 over the first half of each step (Simpson on [t, t+h/2]) and over the whole step.
    half = h / 12.0 * (om4[:, 0] + 4.0 * om4[:, 1] + om4[:, 2])
    full_first = h / 12.0 * (om4[:, 2] + 4.0 * om4[:, 3] + om_end)
    psi_steps = half + full_first
    psi = np.cumsum(np.concatenate([[p_start], psi_steps]))  # ψ0 + s_0 + s_1 + ..., summed left to right
    psi_mid = psi[:-1] + half
    tm = t[:-1] + 0.5 * h
    v_nodes = _as_array(spec.v0.value(_env(t)), t)
    v_mid = _as_array(spec.v0.value(_env(tm)), tm)
    f0 = v_nodes[:-1, None] * np.stack((np.cos(psi[:-1]), np.sin(psi[:-1])), -1)
    fm = v_mid[:, None] * np.stack((np.cos(psi_mid), np.sin(psi_mid)), -1)
    f1 = v_nodes[1:, None] * np.stack((np.cos(psi[1:]), np.sin(psi[1:])), -1)
    dr = h[:, None] / 6.0 * (f0 + 4.0 * fm + f1)
    r = np.cumsum(np.concatenate([r_start[None, :], dr]), axis=0)
    return r, psi


def _smoothstep(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quintic s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on [0, 1] with s', s'' (zero at both ends: C² blends)."""
    x = np.clip(tau, 0.0, 1.0)
    inside = (tau > 0.0) & (tau < 1.0)
    s = x**3 * (10.0 - 15.0 * x + 6.0 * x * x)
    ds = np.where(inside, 30.0 * x * x * (1.0 - x) ** 2, 0.0)
    dds = np.where(inside, 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x), 0.0)
    return s, ds, dds


def reshape_multiplier(t: np.ndarray, events: tuple[ReshapeEvent, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """M(t), Ṁ(t), M̈(t) (T, 2, 2): M = I + Σ_i (target_i − target_{i−1}) s((t − t_i)/T_i).

    Each term is C² and bounded, so Ġ0 and G̈0 stay bounded (Assumption 3.4) even when a reshape
    arrives in the middle of another; after the last blend M equals the last target.
    """
    t = np.asarray(t, dtype=float)
    M = np.broadcast_to(np.eye(2), (*t.shape, 2, 2)).copy()
    dM = np.zeros((*t.shape, 2, 2))
    ddM = np.zeros((*t.shape, 2, 2))
    previous = np.eye(2)
    for ev in events:
        target = np.asarray(ev.target, dtype=float).reshape(2, 2)
        delta = target - previous
        s, ds, dds = _smoothstep((t - ev.t_start_s) / ev.over_s)
        M += s[..., None, None] * delta
        dM += (ds / ev.over_s)[..., None, None] * delta
        ddM += (dds / np.float64(ev.over_s) ** 2)[..., None, None] * delta  # numpy: inf, not OverflowError, for a huge over_s
        previous = target
    return M, dM, ddM


def sample_signals(spec: ReferenceSpec, t: np.ndarray, r0: np.ndarray, psi0: np.ndarray) -> ReferenceSamples:
    """Every reference signal at times ``t`` given the integrated (r0, ψ0) there."""
    t = np.asarray(t, dtype=float)
    env = _env(t, psi0)
    v0 = _as_array(spec.v0.value(env), t)
    v0_dot = _as_array(spec.v0.rate(env), t)
    om = _as_array(spec.omega0.value(env), t)
    om_dot = _as_array(spec.omega0.rate(env), t)
    if spec.orientation == "natural":
        pc, pc_dot, pc_ddot = psi0, om, om_dot
    elif spec.orientation in ("fixed", "predefined"):
        assert spec.psi_c is not None
        pc = _as_array(spec.psi_c.value(env), t)
        pc_dot = _as_array(spec.psi_c.rate(env), t)
        pc_ddot = _as_array(spec.psi_c.accel(env), t)
    else:  # pragma: no cover - validated at config load
        raise ValueError(f"unknown orientation mode {spec.orientation!r}")
    u = np.stack((np.cos(pc), np.sin(pc)), -1)
    up = np.stack((-np.sin(pc), np.cos(pc)), -1)
    c0_dot = pc_dot[..., None] * up
    c0_ddot = pc_ddot[..., None] * up - (pc_dot**2)[..., None] * u
    Gf = np.stack([_as_array(g.value(env), t) for g in spec.G0], -1).reshape(*t.shape, 2, 2)
    Gf_dot = np.stack([_as_array(g.rate(env), t) for g in spec.G0], -1).reshape(*t.shape, 2, 2)
    Gf_ddot = np.stack([_as_array(g.accel(env), t) for g in spec.G0], -1).reshape(*t.shape, 2, 2)
    if spec.reshapes:
        M, dM, ddM = reshape_multiplier(t, spec.reshapes)
        G0 = M @ Gf
        G0_dot = dM @ Gf + M @ Gf_dot
        G0_ddot = ddM @ Gf + 2.0 * dM @ Gf_dot + M @ Gf_ddot
    else:
        G0, G0_dot, G0_ddot = Gf, Gf_dot, Gf_ddot
    return ReferenceSamples(t, r0, psi0, v0, v0_dot, om, om_dot, pc, pc_dot, pc_ddot, u, c0_dot, c0_ddot, G0, G0_dot, G0_ddot)


def reference_on_grid(spec: ReferenceSpec, t: np.ndarray) -> ReferenceSamples:
    """Integrate and sample the reference on a grid starting at t = 0."""
    r0, psi0 = integrate_reference(spec, t)
    return sample_signals(spec, t, r0, psi0)


def reference_at(spec: ReferenceSpec, t: np.ndarray, dt: float) -> ReferenceSamples:
    """The reference at arbitrary times ``t`` (T,) ≥ 0, in any order, as agent 0 publishes it.

    r0, ψ0 are integrated from t = 0 over the grid k·``dt`` (k = 0 … ⌊max t/dt⌋) merged with ``t``
    itself, so on the grid the values are :func:`reference_on_grid`'s (a lockstep run's, the
    simulator's) and between grid points they differ from any other piecewise integration (a
    real-time reference process stepping at its own instants) by Simpson's O(h⁴) only. Everything
    else is a formula of t (and ψ0), sampled exactly. ValueError for a time that is negative or not
    finite; the work grows with max t / dt, so callers bound ``t``.
    """
    t = np.asarray(t, dtype=float)
    if t.ndim != 1:
        raise ValueError("t must be one-dimensional")
    if t.size and not (np.isfinite(t).all() and (t >= 0.0).all()):
        raise ValueError("times must be finite and >= 0")
    if not (np.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be finite and > 0, got {dt!r}")
    t_max = float(t.max()) if t.size else 0.0
    grid = np.union1d(np.arange(int(np.floor(t_max / dt)) + 1) * dt, t)  # sorted, unique, starts at 0
    r0, psi0 = integrate_reference(spec, grid)
    at = np.searchsorted(grid, t)
    return sample_signals(spec, t, r0[at], psi0[at])


class NonFinite(NamedTuple):
    """Where a reference signal is first not finite: ``what`` (e.g. "the exact time derivative of v0"),
    the formula's config ``field`` (None for a reshape event, then ``reshape`` is its index), time, value."""

    what: str
    field: str | None
    t_s: float
    value: float
    reshape: int | None = None


def _first_bad(x: np.ndarray, t: np.ndarray) -> tuple[float, float] | None:
    bad = ~np.isfinite(np.asarray(x, dtype=float).reshape(t.shape[0], -1)).all(axis=1)
    if not bad.any():
        return None
    i = int(np.argmax(bad))
    row = np.asarray(x, dtype=float).reshape(t.shape[0], -1)[i]
    return float(t[i]), float(row[~np.isfinite(row)][0])


def first_non_finite(spec: ReferenceSpec, ref: ReferenceSamples) -> NonFinite | None:
    """The first reference quantity that is not finite on the grid ``ref.t``, or None if all are.

    Checked in the order the laws depend on them: v0 and v̇0, ω0 and ω̇0; the integrated ψ0 and r0
    (which also see the quarter and mid points of each step); ψ_c and its two derivatives (fixed or
    predefined); each G0 formula with both derivatives; each reshape's multiplier; then every
    remaining sample (c0 and its derivatives, the product G0 = M·G and its derivatives), so a value
    that overflows only in a product is still found. Evaluate with ``np.errstate(all="ignore")``.
    """
    t = ref.t
    env = _env(t)

    def signal(name: str, sig: Signal, env: dict[str, np.ndarray], accel: bool = False) -> NonFinite | None:
        parts = [(name, sig.value), (f"the exact time derivative of {name}", sig.rate)]
        if accel:
            parts.append((f"the exact second time derivative of {name}", sig.accel))
        hits = [(hit, what) for what, fn in parts if (hit := _first_bad(_as_array(fn(env), t), t)) is not None]
        if not hits:
            return None
        (t_s, value), what = min(hits, key=lambda h: h[0][0])  # the earliest time; the value before its derivatives
        return NonFinite(what, sig.field, t_s, value)

    for name, sig in (("v0", spec.v0), ("ω0", spec.omega0)):
        found = signal(name, sig, env)
        if found is not None:
            return found
    for what, sig, x in (("ψ0 = ψ0(0) + ∫ω0 dt", spec.omega0, ref.psi0), ("r0 = r0(0) + ∫v0 u(ψ0) dt", spec.v0, ref.r0)):
        hit = _first_bad(x, t)
        if hit is not None:
            return NonFinite(what, sig.field, *hit)
    env = _env(t, ref.psi0)
    if spec.orientation != "natural" and spec.psi_c is not None:
        found = signal("ψ_c", spec.psi_c, env, accel=True)
        if found is not None:
            return found
    scaled = spec.G0[0] is spec.G0[3]  # G0 = g(t) I: one formula on the diagonal
    for i, sig in enumerate(spec.G0):
        found = signal("g in G0 = g·I" if scaled else f"G0[{i}]", sig, env, accel=True)
        if found is not None:
            return found
    for i, ev in enumerate(spec.reshapes):
        for what, x in zip(("M", "Ṁ", "M̈"), reshape_multiplier(t, (ev,)), strict=True):
            hit = _first_bad(x, t)
            if hit is not None:
                return NonFinite(f"the reshape multiplier {what}(t)", None, *hit, reshape=i)
    psi_c = spec.psi_c if spec.orientation != "natural" and spec.psi_c is not None else spec.omega0
    g_field = spec.G0[0].field
    checks = [
        ("ψ_c", psi_c, ref.psi_c), ("ψ̇_c", psi_c, ref.psi_c_dot), ("ψ̈_c", psi_c, ref.psi_c_ddot),
        ("ĉ_0 = u(ψ_c)", psi_c, ref.c0), ("ĉ̇_0", psi_c, ref.c0_dot), ("ĉ̈_0", psi_c, ref.c0_ddot),
    ]  # fmt: skip
    for what, sig, x in checks:
        hit = _first_bad(x, t)
        if hit is not None:
            return NonFinite(what, sig.field, *hit)
    for what, x in (("G0", ref.G0), ("Ġ0", ref.G0_dot), ("G̈0", ref.G0_ddot)):
        hit = _first_bad(x, t)
        if hit is not None:
            if not spec.reshapes:
                return NonFinite(what, g_field, *hit)
            # the formulas and each multiplier are finite, so the product M·G overflows: blame the last reshape begun by then
            begun = [i for i, ev in enumerate(spec.reshapes) if ev.t_start_s <= hit[0]]
            return NonFinite(f"{what} = M(t)·G(t) (overflows)", None, *hit, reshape=begun[-1] if begun else 0)
    return None


def pack_reference(ref: ReferenceSamples) -> np.ndarray:
    """Reference rows (T, WIDTH) in the neighbour layout of :mod:`swarm.core.laws` (world frame):
    ĉ_0 = u(ψ_c) with exact ĉ̇_0, ĉ̈_0; v̂_0 = v0, v̂̇_0 = v̇0; ψ̂_0 = ψ0, ψ̂̇_0 = ω0; Ĝ_0 = G0 with
    Ġ0, G̈0; ê_0 = 0; d*_0 = 0; φ*_0 = 0; θ̂_0 = w_0 = 0 (unused: agent 0 is never in N_k)."""
    T = ref.t.shape[0]
    rows = np.zeros((T, laws.WIDTH))
    col = {name: i for i, name in enumerate(laws.SCALARS)}
    rows[:, col["v_hat"]] = ref.v0
    rows[:, col["v_hat_dot"]] = ref.v0_dot
    rows[:, col["psi_hat"]] = ref.psi0
    rows[:, col["psi_hat_dot"]] = ref.omega0
    vecs = rows[:, laws.VEC_BLOCK].view(complex)
    vecs[:, 0] = ref.c0[:, 0] + 1j * ref.c0[:, 1]
    vecs[:, 1] = ref.c0_dot[:, 0] + 1j * ref.c0_dot[:, 1]
    vecs[:, 2] = ref.c0_ddot[:, 0] + 1j * ref.c0_ddot[:, 1]
    mats = rows[:, laws.MAT_BLOCK].view(complex)
    mats[:, 0:2] = mat(ref.G0)
    mats[:, 2:4] = mat(ref.G0_dot)
    mats[:, 4:6] = mat(ref.G0_ddot)
    return rows
