"""The saturation intervals of (3.19)/(4.14), derived from the scenario and the input limits.

| quantity                                  | source                                   | here                          |
|-------------------------------------------|------------------------------------------|-------------------------------|
| ṙ*_k, r̈*_k (desired velocity, accel.)    | (3.2)/(4.2) differentiated               | :func:`desired_motion`        |
| 𝓕_k = (ṙ* × r̈*)/|ṙ*|²                    | Assumption 3.5 (THESIS-NOTES: as printed it is garbled) | :func:`desired_motion` |
| v̌⁺ = sup[v_max + d σ(Ġ0) + d ω_max σ(G0)] | Assumption 3.5 (factor 2 for 4.5)        | :func:`derive_intervals`      |
| W = [ω̌⁻, ω̌⁺] ⊇ [inf 𝓕, sup 𝓕]             | Theorem 3.1                              | :func:`derive_intervals`      |
| V = [−v̌⁺, v̌⁺], X = [−v_gap, v_gap]        | Theorem 3.1                              | :func:`derive_intervals`      |
| ϑ⁺ from ω± ≥ W± ± (3 v̌⁺/√(2γ1) + ϑ⁺)       | note under Theorem 3.1, THESIS-NOTES     | :func:`derive_intervals`      |

Every derived quantity must be finite: where finite inputs overflow in a product (a huge d*, G0 or
limit), :func:`derive_intervals` refuses naming the largest factor rather than deriving NaN intervals.
The sups are taken over the run's horizon (THESIS-NOTES: ω0 of Sims II-V grows without bound).
For ω_max we use the largest rate of the orientation signal ψ_c (ω0 when natural, 0 when fixed,
ψ̇_c when predefined): that is the rate of c*_k in ṙ*_k, which the thesis's bound is for.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from swarm.core.reference import ReferenceSamples
from swarm.core.state import Intervals
from swarm.errors import AssumptionError

# Below this desired speed the a-priori ω̌ interval is meaningless (Assumption 3.5 first part).
VANISHING_SPEED_M_S = 0.05


@dataclass(frozen=True)
class DerivedBounds:
    """What :func:`derive_intervals` found: the intervals, the quantities behind them, and warnings."""

    intervals: Intervals
    v_check_hi: float
    F_min: float
    F_max: float
    min_desired_speed: float
    min_speed_agent: int
    min_speed_time_s: float
    W_from_config: bool
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        iv = self.intervals
        return {
            "v_bounds": [iv.v_lo, iv.v_hi],
            "omega_bounds": [iv.omega_lo, iv.omega_hi],
            "W": [iv.W_lo, iv.W_hi],
            "V": [iv.V_lo, iv.V_hi],
            "X": [-iv.X_hi, iv.X_hi],
            "vartheta": [-iv.vartheta_hi, iv.vartheta_hi],
            "v_check_hi": self.v_check_hi,
            "F_range": [self.F_min, self.F_max],
            "min_desired_speed_m_s": self.min_desired_speed,
            "W_from_config": self.W_from_config,
            "warnings": list(self.warnings),
        }


def desired_motion(
    ref: ReferenceSamples, d_star: np.ndarray, phi: np.ndarray, mode: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ṙ*_k and r̈*_k (T, K, 2) and 𝓕_k (T, K) for every agent (and, rotating, every common phase offset).

    Tracking: c*_k = u(ψ_c + φ*_k); for rotating scenarios see :func:`desired_motion_rotating`.
    """
    T = ref.t.shape[0]
    u0 = np.stack((np.cos(ref.psi0), np.sin(ref.psi0)), -1)[:, None, :]
    u0p = np.stack((-np.sin(ref.psi0), np.cos(ref.psi0)), -1)[:, None, :]
    if mode == "rotating":
        raise ValueError("use desired_motion_rotating for rotating scenarios")
    ang = ref.psi_c[:, None] + phi[None, :]
    rate = np.broadcast_to(ref.psi_c_dot[:, None], ang.shape)
    acc = np.broadcast_to(ref.psi_c_ddot[:, None], ang.shape)
    d = np.broadcast_to(d_star[None, :], ang.shape)
    return _motion(ref, u0, u0p, ang, rate, acc, d, T)


def desired_motion_rotating(
    ref: ReferenceSamples, d_star: np.ndarray, phi_r: np.ndarray, varpi0: float, theta_offsets: int = 48
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """As :func:`desired_motion` for (4.2): θ*_k = ϖ0 t + φ^r_k + θ over a grid of θ."""
    T = ref.t.shape[0]
    u0 = np.stack((np.cos(ref.psi0), np.sin(ref.psi0)), -1)[:, None, :]
    u0p = np.stack((-np.sin(ref.psi0), np.cos(ref.psi0)), -1)[:, None, :]
    offs = np.linspace(0.0, 2.0 * np.pi, theta_offsets, endpoint=False)
    ang = varpi0 * ref.t[:, None] + (phi_r[:, None] + offs[None, :]).ravel()[None, :]
    rate = np.full(ang.shape, varpi0)
    acc = np.zeros(ang.shape)
    d = np.broadcast_to(np.repeat(d_star, theta_offsets)[None, :], ang.shape)
    return _motion(ref, u0, u0p, ang, rate, acc, d, T)


def _sigma_max_real(G: np.ndarray) -> np.ndarray:
    """σ(G), the largest singular value of real (..., 2, 2) matrices, in closed form."""
    a, b, c, d = G[..., 0, 0], G[..., 0, 1], G[..., 1, 0], G[..., 1, 1]
    s1 = a * a + b * b + c * c + d * d
    det = a * d - b * c
    return np.sqrt(0.5 * (s1 + np.sqrt(np.maximum(s1 * s1 - 4.0 * det * det, 0.0))))


def _matvec(G: np.ndarray, x: np.ndarray) -> np.ndarray:
    """G x for (..., 2, 2) and (..., 2), written out (numpy's einsum is ~10× slower on these broadcast shapes)."""
    x0, x1 = x[..., 0], x[..., 1]
    return np.stack((G[..., 0, 0] * x0 + G[..., 0, 1] * x1, G[..., 1, 0] * x0 + G[..., 1, 1] * x1), -1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _motion(ref, u0, u0p, ang, rate, acc, d, T):
    c = np.stack((np.cos(ang), np.sin(ang)), -1)
    cp = np.stack((-np.sin(ang), np.cos(ang)), -1)
    c_dot = rate[..., None] * cp
    c_ddot = acc[..., None] * cp - (rate**2)[..., None] * c
    G = ref.G0[:, None]
    Gd = ref.G0_dot[:, None]
    Gdd = ref.G0_ddot[:, None]
    dd = d[..., None]
    r_dot = ref.v0[:, None, None] * u0 + dd * (_matvec(Gd, c) + _matvec(G, c_dot))
    r_ddot = (
        ref.v0_dot[:, None, None] * u0
        + (ref.v0 * ref.omega0)[:, None, None] * u0p
        + dd * (_matvec(Gdd, c) + 2.0 * _matvec(Gd, c_dot) + _matvec(G, c_ddot))
    )
    speed2 = np.maximum((r_dot**2).sum(-1), 1e-300)
    F = _cross(r_dot, r_ddot) / speed2
    return r_dot, r_ddot, F


def derive_intervals(
    ref: ReferenceSamples,
    d_star: np.ndarray,
    phi: np.ndarray,
    mode: str,
    v_lo: float,
    v_hi: float,
    omega_lo: float,
    omega_hi: float,
    gamma1: float,
    varpi0: float = 0.0,
    W_override: tuple[float, float] | None = None,
    vartheta_override: float | None = None,
    W_margin: float = 0.1,
    where: str = "$.limits",
    fields: dict[str, str] | None = None,
) -> DerivedBounds:
    """Derive W, V, X, ϑ for (3.19) from the reference over the horizon, the pattern and the limits.

    Raises :class:`AssumptionError` naming the inequality that fails and by how much:
    Assumption 3.2 (v0, ω0 inside the limits), Assumption 3.5 (v± beyond ±v̌⁺), the ω bound of the
    note under Theorem 3.1 (room for ϑ⁺ > 0), and an unbounded ω̌ interval with no practical W given.
    Also when a derived quantity (v̌⁺, 𝓕, W, 3v̌⁺/√(2γ1), the intervals) is not finite: ``fields`` maps
    the inputs ``d_star``, ``G0``, ``v0``, ``rate`` (the orientation's rate), ``varpi0``, ``gamma1`` and
    ``W_margin`` to the config paths named then (default: ``where``).
    """
    warnings: list[str] = []
    names = dict(fields or {})
    d_star = np.asarray(d_star, dtype=float)
    phi = np.asarray(phi, dtype=float)
    if not (v_lo < 0.0 < v_hi and omega_lo < 0.0 < omega_hi):
        raise AssumptionError("limits must satisfy v− < 0 < v+ and ω− < 0 < ω+ (sec. 3.3)", where)
    for name in ref._fields:
        if not np.all(np.isfinite(getattr(ref, name))):  # callers name the formula (swarm.core.reference.first_non_finite)
            raise AssumptionError(f"the reference sample {name} is not finite on the horizon", where)
    if not (np.all(np.isfinite(d_star)) and np.all(np.isfinite(phi))):
        raise AssumptionError("the pattern (d*, φ) is not finite", where)
    v_max = float(np.max(np.abs(ref.v0)))
    om0_lo, om0_hi = float(np.min(ref.omega0)), float(np.max(ref.omega0))
    if float(np.max(ref.v0)) >= v_hi or float(np.min(ref.v0)) <= v_lo:
        raise AssumptionError(
            f"Assumption 3.2 fails: v0 ranges over [{np.min(ref.v0):.4g}, {np.max(ref.v0):.4g}] m/s, which must lie "
            f"strictly inside [v−, v+] = [{v_lo:.4g}, {v_hi:.4g}] m/s",
            f"{where}.v_max_m_s",
        )
    if om0_hi >= omega_hi or om0_lo <= omega_lo:
        raise AssumptionError(
            f"Assumption 3.2 fails: ω0 ranges over [{om0_lo:.4g}, {om0_hi:.4g}] rad/s, which must lie strictly inside "
            f"[ω−, ω+] = [{omega_lo:.4g}, {omega_hi:.4g}] rad/s",
            f"{where}.omega_max_rad_s",
        )

    sG = _sigma_max_real(ref.G0)
    sGd = _sigma_max_real(ref.G0_dot)
    d_max = float(np.max(d_star))
    if mode == "rotating":
        r_dot, _, F = desired_motion_rotating(ref, d_star, phi, varpi0)
        v_check_hi = v_max + float(np.max(2.0 * d_max * sGd + 2.0 * d_max * abs(varpi0) * sG))
        label = "Assumption 4.5"
    else:
        r_dot, _, F = desired_motion(ref, d_star, phi, mode)
        om_max = float(np.max(np.abs(ref.psi_c_dot)))
        v_check_hi = v_max + float(np.max(d_max * sGd + d_max * om_max * sG))
        label = "Assumption 3.5"
    # (label, value, input) of every factor of v̌⁺ and 𝓕; an overflow is blamed on the largest
    factors = [
        ("d* = max d*_k", float(np.max(np.abs(d_star))), "d_star"),
        ("sup σ(G0)", float(np.max(sG)), "G0"),
        ("sup σ(Ġ0)", float(np.max(sGd)), "G0"),
        ("v_max = sup |v0|", v_max, "v0"),
        ("|ϖ0|", abs(varpi0), "varpi0") if mode == "rotating" else ("ω_max = sup |ψ̇_c|", om_max, "rate"),
    ]

    def overflow(what: str, value: float) -> AssumptionError:
        label, _, key = max(factors, key=lambda f: f[1] if np.isfinite(f[1]) else np.inf)
        listed = ", ".join(f"{name} = {val:.4g}" for name, val, _ in factors)
        return AssumptionError(
            f"{what} is not finite ({value}): the inputs are too large for floating point ({listed}); the largest is {label}",
            names.get(key, where),
        )

    if not np.isfinite(v_check_hi):
        raise overflow("v̌⁺ = sup[v_max + d*σ(Ġ0) + d*ω_max σ(G0)] (Assumption 3.5/4.5)", v_check_hi)
    speed = np.sqrt((r_dot**2).sum(-1))
    idx = np.unravel_index(int(np.argmin(speed)), speed.shape)
    min_speed = float(speed[idx])
    n_agents = d_star.shape[0]
    agent = int(idx[1] % n_agents if mode != "rotating" else idx[1] // (F.shape[1] // n_agents)) + 1
    t_min = float(ref.t[idx[0]])

    if v_hi <= v_check_hi or v_lo >= -v_check_hi:
        short = max(v_check_hi - v_hi, v_lo + v_check_hi)
        raise AssumptionError(
            f"{label} fails: v+ = {v_hi:.4g} m/s and v− = {v_lo:.4g} m/s must lie beyond ±v̌⁺ = ±{v_check_hi:.4g} m/s "
            f"(v̌⁺ = sup[v_max + d*σ(Ġ0) + d*ω_max σ(G0)] over the horizon); short by {short:.4g} m/s",
            f"{where}.v_max_m_s",
        )

    if not np.all(np.isfinite(F)):
        raise overflow("the desired heading rate 𝓕_k = (ṙ*_k × r̈*_k)/|ṙ*_k|²", float(F[~np.isfinite(F)][0]))
    F_min, F_max = float(np.min(F)), float(np.max(F))
    if W_override is not None:
        W_lo, W_hi = float(W_override[0]), float(W_override[1])
        if not W_lo < W_hi:
            raise AssumptionError(f"W must be an interval lo < hi, got [{W_lo}, {W_hi}]", f"{where}.W_rad_s")
        if F_min < W_lo or F_max > W_hi or min_speed < VANISHING_SPEED_M_S:
            warnings.append(
                f"practical W = [{W_lo:.3g}, {W_hi:.3g}] rad/s is narrower than the ω̌* range [{F_min:.3g}, {F_max:.3g}] rad/s "
                f"of {label} (min desired speed {min_speed:.3g} m/s, agent {agent}, t = {t_min:.1f} s): "
                "convergence is then outside the theorem's guarantee"
            )
        W_from_config = True
    else:
        if min_speed < VANISHING_SPEED_M_S:
            raise AssumptionError(
                f"{label}: the desired velocity of agent {agent} nearly vanishes (min |ṙ*_k| = {min_speed:.3g} m/s at "
                f"t = {t_min:.1f} s), so the a-priori ω̌ interval is effectively unbounded ([{F_min:.3g}, {F_max:.3g}] rad/s). "
                "Give a practical interval in limits.W_rad_s (e.g. [-1, 1]); the run will warn that it is outside the theorem",
                f"{where}.W_rad_s",
            )
        W_lo = min(F_min, 0.0) * (1.0 + W_margin) - 1e-3
        W_hi = max(F_max, 0.0) * (1.0 + W_margin) + 1e-3
        W_from_config = False

    if not (np.isfinite(W_lo) and np.isfinite(W_hi)):
        raise AssumptionError(
            f"W = [{W_lo}, {W_hi}] is not finite: the ω̌* range [{F_min:.4g}, {F_max:.4g}] rad/s widened by "
            f"W_margin = {W_margin:g} overflows",
            names.get("W_margin", where),
        )
    lateral = 3.0 * v_check_hi / np.sqrt(2.0 * gamma1)
    if not np.isfinite(lateral):
        raise AssumptionError(
            f"3v̌⁺/√(2γ1) is not finite ({lateral}): v̌⁺ = {v_check_hi:.4g} m/s over √(2γ1) with γ1 = {gamma1:.4g}",
            names.get("gamma1", where),
        )
    room = min(omega_hi - W_hi, W_lo - omega_lo) - lateral
    if vartheta_override is not None:
        vartheta_hi = float(vartheta_override)
        if vartheta_hi <= 0.0:
            raise AssumptionError("ϑ⁺ must be positive", f"{where}.vartheta_rad_s")
        if vartheta_hi > room:
            need_hi = W_hi + lateral + vartheta_hi
            raise AssumptionError(
                "the ω bound under Theorem 3.1 fails: ω+ ≥ W+ + 3v̌⁺/√(2γ1) + ϑ⁺ = "
                f"{W_hi:.4g} + {lateral:.4g} + {vartheta_hi:.4g} "
                f"= {need_hi:.4g} rad/s (and symmetrically for ω−) needs {vartheta_hi - room:.4g} rad/s more than "
                f"[ω−, ω+] = [{omega_lo:.4g}, {omega_hi:.4g}] allows; lower ϑ⁺, raise γ1 or widen the ω limits",
                f"{where}.vartheta_rad_s",
            )
    else:
        if room <= 0.0:
            raise AssumptionError(
                f"the ω bound under Theorem 3.1 fails: ω± must exceed W± ± 3v̌⁺/√(2γ1) (W = [{W_lo:.4g}, {W_hi:.4g}], "
                f"3v̌⁺/√(2γ1) = {lateral:.4g}) leaving room for ϑ⁺ > 0, but [ω−, ω+] = [{omega_lo:.4g}, {omega_hi:.4g}] rad/s "
                f"is short by {-room:.4g} rad/s; widen the ω limits, raise γ1 or narrow W",
                f"{where}.omega_max_rad_s",
            )
        vartheta_hi = room
    v_gap = min(-v_check_hi - v_lo, v_hi - v_check_hi)
    iv = Intervals(
        v_lo=v_lo,
        v_hi=v_hi,
        omega_lo=omega_lo,
        omega_hi=omega_hi,
        W_lo=W_lo,
        W_hi=W_hi,
        V_lo=-v_check_hi,
        V_hi=v_check_hi,
        X_hi=v_gap,
        vartheta_hi=vartheta_hi,
    )
    for name in iv.__dataclass_fields__:
        value = getattr(iv, name)
        if not np.isfinite(value):  # every input and step above is checked; this is the last line of defence
            raise AssumptionError(f"the derived interval bound {name} = {value} is not finite", where)
    return DerivedBounds(iv, v_check_hi, F_min, F_max, min_speed, agent, t_min, W_from_config, warnings)
