"""The collision safety filter (swarm.core.safety): closed form against library solvers, invariants,
the scalar/batched/numba versions against each other, and small closed loops of unicycles."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from qpsolvers import solve_qp
from scipy.optimize import linprog

from swarm.core import safety as sf
from swarm.errors import ConfigError

BOX = (-2.0, 2.0, -2.5, 1.5)  # (v−, v+, ω−, ω+): asymmetric on purpose
M = 8


def random_case(rng: np.random.Generator, count: int, near: float = 0.8, far: float = 4.0, vel: float = 0.0, ref: float = 0.0) -> dict:
    """One agent's inputs with ``count`` neighbours between ``near`` and ``far`` metres (own frame); with
    probability ``ref`` a random formation velocity q_ref of (S7), else 0."""
    ang = rng.uniform(-np.pi, np.pi, M)
    rad = rng.uniform(near, far, M)
    return dict(
        v_nom=float(rng.uniform(BOX[0], BOX[1])),
        omega_nom=float(rng.uniform(BOX[2], BOX[3])),
        psi=float(rng.uniform(-np.pi, np.pi)),
        rel_x=rad * np.cos(ang),
        rel_y=rad * np.sin(ang),
        psi_nbr=rng.uniform(-np.pi, np.pi, M),
        pdot_x=rng.normal(0.0, 1.0, M),
        pdot_y=rng.normal(0.0, 1.0, M),
        vel_known=rng.random(M) < vel,
        count=count,
        q_ref=complex(*rng.normal(0.0, 0.5, 2)) if ref > 0.0 and rng.random() < ref else 0j,  # no draw when ref = 0
    )


def call_one(p: sf.SafetyParams, c: dict) -> tuple[float, float, int]:
    return sf.filter_one(
        c["v_nom"], c["omega_nom"], c["psi"], c["rel_x"], c["rel_y"], c["psi_nbr"], c["pdot_x"], c["pdot_y"],
        c["vel_known"], c["count"], p.vector(), *BOX, c["q_ref"].real, c["q_ref"].imag,
    )  # fmt: skip


def rows_of(p: sf.SafetyParams, c: dict) -> sf.BarrierRows:
    n = c["count"]
    return sf.barrier_rows(
        p.distance_m, p.lookahead_m, p.gamma, c["psi"], c["rel_x"][:n] + 1j * c["rel_y"][:n], c["psi_nbr"][:n],
        np.ones(n, bool), c["pdot_x"][:n] + 1j * c["pdot_y"][:n], c["vel_known"][:n],
    )  # fmt: skip


def library_qp(p: sf.SafetyParams, c: dict, solver: str) -> np.ndarray | None:
    """(S5) handed to a maintained QP solver: min w_v Δv² + w_ω Δω² s.t. a·x ≥ b, the box."""
    rows = rows_of(p, c)
    wv, ww = p.speed_weight, p.omega_weight
    P = np.diag([2.0 * wv, 2.0 * ww])
    q = np.array([-2.0 * wv * c["v_nom"], -2.0 * ww * c["omega_nom"]])
    G = -np.stack((rows.a_v, rows.a_omega), -1) if c["count"] else None
    h = -rows.b if c["count"] else None
    lb = np.array([BOX[0], BOX[2]])
    ub = np.array([BOX[1], BOX[3]])
    return solve_qp(P, q, G, h, lb=lb, ub=ub, solver=solver)


def best_worst_slack(p: sf.SafetyParams, c: dict) -> float:
    """max over the box of min_j of the normalised barrier slack (S6), by scipy's LP solver (HiGHS)."""
    rows = rows_of(p, c)
    norm = 2.0 * np.maximum(np.hypot(rows.d_x, rows.d_y), 1e-9)
    gv, gw, gc = rows.a_v / norm, rows.a_omega / norm, rows.b / norm
    # variables (v, ω, t): maximise t s.t. t − gv v − gw ω ≤ −gc
    A = np.stack((-gv, -gw, np.ones_like(gv)), -1)
    res = linprog([0.0, 0.0, -1.0], A_ub=A, b_ub=-gc, bounds=[(BOX[0], BOX[1]), (BOX[2], BOX[3]), (None, None)], method="highs")
    assert res.status == 0
    return -res.fun


NO_TIE_BREAK = sf.SafetyParams(enabled=True, deadlock_ratio=0.0)


# ---- the closed form is the QP's optimum ------------------------------------------------------------------


@pytest.mark.parametrize("solver", ["quadprog", "daqp"])
@pytest.mark.parametrize(
    "params",
    [NO_TIE_BREAK, sf.SafetyParams(enabled=True, deadlock_ratio=0.0, turn_weight_m2=1.0, speed_weight=0.3, gamma=5.0, lookahead_m=0.5)],
    ids=["lookahead-metric", "other-weights"],
)
def test_closed_form_equals_library_qp(solver, params):
    rng = np.random.default_rng(13)
    seen = {sf.NOMINAL: 0, sf.MODIFIED: 0, sf.INFEASIBLE: 0}
    ambiguous = 0
    for trial in range(600):
        # close neighbours make active barriers and, below D, infeasible cases; velocities add (S4)'s other branch
        c = random_case(rng, int(rng.integers(0, M + 1)), near=rng.choice([0.3, 0.9, 1.5]), far=3.5, vel=0.3 * (trial % 2))
        v, w, status = call_one(params, c)
        seen[status] += 1
        x = library_qp(params, c, solver)
        if c["count"] and abs(best_worst_slack(params, c)) < 1e-7:
            ambiguous += 1  # feasible set a single point or nearly empty: either verdict is within tolerance
            continue
        if x is None:
            assert status == sf.INFEASIBLE, (trial, c)
            continue
        assert status in (sf.NOMINAL, sf.MODIFIED), (trial, c)
        assert v == pytest.approx(x[0], abs=1e-7, rel=1e-7), (trial, c)
        assert w == pytest.approx(x[1], abs=1e-7, rel=1e-7), (trial, c)
    assert min(seen.values()) > 60, seen  # every outcome well represented
    assert ambiguous < 6


def _solve_lines(lines, x0, y0):
    a = np.array(lines, dtype=float).reshape(-1, 3)
    return sf.qp_on_lines(np.ascontiguousarray(a[:, 0]), np.ascontiguousarray(a[:, 1]), np.ascontiguousarray(a[:, 2]), len(a), x0, y0)


def _library_lines(lines, x0, y0):
    a = np.array(lines, dtype=float).reshape(-1, 3)
    return solve_qp(2.0 * np.eye(2), -2.0 * np.array([x0, y0]), -a[:, :2], -a[:, 2], solver="quadprog")


@pytest.mark.parametrize(
    ("name", "lines", "nominal"),
    [
        ("one active", [(1, 0, 1)], (0.0, 0.0)),
        ("vertex", [(1, 0, 1), (0, 1, 1)], (0.0, 0.0)),
        ("duplicate lines", [(1, 1, 1), (1, 1, 1), (2, 2, 2)], (0.0, 0.0)),
        ("parallel, one binding", [(1, 1, 1), (1, 1, 3), (1, 1, 2)], (0.0, 0.0)),
        ("strip (opposite normals)", [(1, 0, 1), (-1, 0, -2)], (0.0, 5.0)),
        ("strip of zero width", [(1, 0, 1), (-1, 0, -1), (0, 1, -10)], (3.0, 0.5)),
        ("three lines through one vertex", [(1, 0, 1), (0, 1, 1), (1, 1, 2)], (0.0, 0.0)),
        ("nearly parallel", [(1, 1e-9, 1), (1, -1e-9, 1), (0, 1, -5)], (0.0, 0.3)),
        ("nominal on a line", [(1, 0, 0), (0, 1, -1)], (0.0, 0.0)),
        ("vanishing normal, satisfied", [(0, 0, -1), (1, 0, 1)], (0.0, 0.0)),
        ("obtuse corner", [(1, 0.2, 1), (-0.3, 1, 1)], (-1.0, -1.0)),
    ],
)
def test_degenerate_lines_match_library(name, lines, nominal):
    x, y, ok = _solve_lines(lines, *nominal)
    ref = _library_lines(lines, *nominal)
    assert ok and ref is not None
    assert (x, y) == pytest.approx(tuple(ref), abs=1e-7)


@pytest.mark.parametrize(
    ("name", "lines"),
    [
        ("crossed strip", [(1, 0, 2), (-1, 0, -1)]),
        ("vanishing normal, violated", [(0, 0, 1), (1, 0, 0)]),
        ("three half-planes with empty intersection", [(1, 0, 0), (0, 1, 0), (-1, -1, 1)]),
    ],
)
def test_infeasible_lines_are_flagged(name, lines):
    x, y, ok = _solve_lines(lines, 0.3, -0.2)
    assert not ok and (x, y) == (0.3, -0.2)
    assert _library_lines(lines, 0.3, -0.2) is None


def test_infeasible_case_maximises_the_worst_slack():
    """(S6): the max-min command reaches the LP optimum (scipy/HiGHS) and stays in the box."""
    rng = np.random.default_rng(5)
    n = 0
    while n < 200:
        c = random_case(rng, int(rng.integers(1, M + 1)), near=0.2, far=1.6)
        v, w, status = call_one(NO_TIE_BREAK, c)
        if status != sf.INFEASIBLE:
            continue
        n += 1
        rows = rows_of(NO_TIE_BREAK, c)
        norm = 2.0 * np.maximum(np.hypot(rows.d_x, rows.d_y), 1e-9)
        worst = np.min((rows.a_v * v + rows.a_omega * w - rows.b) / norm)
        t_star = best_worst_slack(NO_TIE_BREAK, c)
        assert t_star < 0.0
        assert worst == pytest.approx(t_star, abs=1e-8)
        assert BOX[0] <= v <= BOX[1] and BOX[2] <= w <= BOX[3]
        assert np.min(rows.h) < 0.0  # infeasible only once a pair is inside its inflated disc


# ---- invariants ------------------------------------------------------------------------------------------


def test_hand_worked_head_on():
    """Own heading +x, neighbour 2 m ahead facing back: d = −1.6, h = 1.6² − 1.3² = 0.87, a_v = −3.2,
    b = −(γ/2) h = −0.87, so v ≤ 0.87/3.2 = 0.271875 and ω is untouched (a_ω = 0)."""
    p = sf.SafetyParams(enabled=True, radius_m=0.4, lookahead_m=0.2, margin_m=0.1, gamma=2.0)
    assert p.distance_m == pytest.approx(1.3)
    c = random_case(np.random.default_rng(0), 1)
    c.update(v_nom=1.0, omega_nom=0.0, psi=0.0, count=1)
    c["rel_x"][0], c["rel_y"][0], c["psi_nbr"][0] = 2.0, 0.0, math.pi
    v, w, status = call_one(p, c)
    assert (v, w, status) == (pytest.approx(0.271875, abs=1e-12), pytest.approx(0.0, abs=1e-12), sf.MODIFIED)


def test_required_margin_hand_worked():
    # s = hypot(1, 0.2·2) = 1.07703; 2 s τ + s ω̄ dt (2τ + dt) = 0.107703 + 1.07703·2·0.05·0.15
    assert sf.required_margin(0.05, 0.05, 1.0, 2.0, 0.2) == pytest.approx(0.107703 + 0.0161555, rel=1e-5)
    assert sf.required_margin(0.01, 0.0, 2.0, 2.0, 0.2) == pytest.approx(math.hypot(2, 0.4) * 2 * 1e-4)


def test_invariants_box_barriers_nominal():
    """Always in the box; with every h ≥ 0 feasible (stopping is) and every (S4) kept; nominal returned
    exactly when it satisfies everything, and only then."""
    p = sf.SafetyParams(enabled=True)
    rng = np.random.default_rng(3)
    for trial in range(1500):
        c = random_case(rng, int(rng.integers(0, M + 1)), near=p.distance_m + 0.45, far=5.0)  # look-ahead points ≥ D apart
        v, w, status = call_one(p, c)
        assert BOX[0] <= v <= BOX[1] and BOX[2] <= w <= BOX[3]
        rows = rows_of(p, c)
        assert np.all(rows.h >= 0.0)
        assert np.all(rows.b <= 0.0)  # (0, 0) satisfies every row: stopping is feasible
        assert status != sf.INFEASIBLE
        slack = rows.a_v * v + rows.a_omega * w - rows.b
        assert np.all(slack >= -1e-9 * (1.0 + np.abs(rows.b))), trial
        nominal_ok = np.all(rows.a_v * c["v_nom"] + rows.a_omega * c["omega_nom"] >= rows.b)
        assert (status == sf.NOMINAL) == nominal_ok
        if nominal_ok:
            assert (v, w) == (c["v_nom"], c["omega_nom"])


def test_frame_rotation_leaves_the_command_unchanged():
    p = sf.SafetyParams(enabled=True)
    rng = np.random.default_rng(11)
    for _ in range(500):
        c = random_case(rng, int(rng.integers(1, M + 1)), near=0.6, far=3.0, vel=0.4)
        phi = float(rng.uniform(-np.pi, np.pi))
        rot = np.exp(1j * phi)
        r, pd = (c["rel_x"] + 1j * c["rel_y"]) * rot, (c["pdot_x"] + 1j * c["pdot_y"]) * rot
        turned = dict(c, psi=c["psi"] + phi, psi_nbr=c["psi_nbr"] + phi, rel_x=r.real, rel_y=r.imag, pdot_x=pd.real, pdot_y=pd.imag)
        a, b = call_one(p, c), call_one(p, turned)
        assert a[2] == b[2]
        assert a[:2] == pytest.approx(b[:2], abs=1e-9)


def test_velocity_estimate_never_relaxes_the_half():
    """b_kj = max(own half, all of it given ṗ_j): a neighbour seen moving away changes nothing,
    one seen charging makes k do more."""
    p = sf.SafetyParams(enabled=True, gamma=2.0)  # the hand numbers below are for γ = 2
    base = dict(psi=0.0, r_rel=np.array([2.0 + 0j]), psi_nbr=np.array([math.pi]), mask=np.array([True]))
    half = sf.barrier_rows(p.distance_m, p.lookahead_m, p.gamma, base["psi"], base["r_rel"], base["psi_nbr"], base["mask"])
    away = sf.barrier_rows(p.distance_m, p.lookahead_m, p.gamma, **base, p_dot_nbr=np.array([1.0 + 0j]), vel_mask=np.array([True]))
    charging = sf.barrier_rows(p.distance_m, p.lookahead_m, p.gamma, **base, p_dot_nbr=np.array([-1.0 + 0j]), vel_mask=np.array([True]))
    assert away.b[0] == half.b[0]
    assert charging.b[0] > half.b[0]
    # d = −1.6: full = −γh + 2 d·ṗ_j = −2·0.87 + 2·(−1.6)(−1) = 1.46
    assert charging.b[0] == pytest.approx(1.46)


def test_params_are_validated_with_the_field():
    with pytest.raises(ConfigError, match=r"safety.lookahead_m must be > 0.*\$\.safety\.lookahead_m"):
        sf.SafetyParams(lookahead_m=0.0)
    with pytest.raises(ConfigError, match=r"\$\.safety\.radius_m"):
        sf.SafetyParams(radius_m=float("nan"))
    with pytest.raises(ConfigError, match=r"\$\.safety\.deadlock_turn_rad"):
        sf.SafetyParams(deadlock_turn_rad=2.0)


# ---- scalar, batched and compiled versions agree ----------------------------------------------------------


def _mixed_cases(seed: int, n: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [random_case(rng, M if i % 3 else int(rng.integers(0, M + 1)), near=rng.choice([0.3, 1.0, 1.6]), far=3.5, vel=0.3, ref=0.5)
            for i in range(n)]


def _batched(p: sf.SafetyParams, cases: list[dict], shape: tuple[int, ...] | None = None, memory: np.ndarray | None = None,
             dt: float = 0.0, err: np.ndarray | None = None, nbr_err: np.ndarray | None = None) -> sf.SafetyResult:
    """:func:`safety_filter` on the cases stacked along a leading axis (reshaped to ``shape``), with the
    filter's ``memory`` (cases, N_MEMORY) if given."""
    st = {k: np.array([c[k] for c in cases]) for k in cases[0]}
    st["mask"] = np.arange(M)[None, :] < st["count"][:, None]
    st["r_rel"] = st["rel_x"] + 1j * st["rel_y"]
    st["p_dot"] = st["pdot_x"] + 1j * st["pdot_y"]
    st["vel_mask"] = st["vel_known"] & st["mask"]
    shape = shape or (len(cases),)
    a = {k: x.reshape(shape + x.shape[1:]) for k, x in st.items()}
    mem = None if memory is None else memory.reshape(shape + memory.shape[1:])
    return sf.safety_filter(p, a["v_nom"], a["omega_nom"], a["psi"], a["r_rel"], a["psi_nbr"], a["mask"], BOX, a["p_dot"], a["vel_mask"],
                            a["q_ref"], memory=mem, dt=dt, err_m=None if err is None else err.reshape(shape),
                            nbr_err_m=None if nbr_err is None else nbr_err.reshape((*shape, M)))


CONE = sf.SafetyParams(enabled=True, deadlock_cone_rad=0.5, formation_frame=True)


@pytest.mark.parametrize("params", [sf.SafetyParams(enabled=True), NO_TIE_BREAK, CONE, dataclasses.replace(CONE, formation_frame=False)],
                         ids=["tie-break", "no-tie-break", "cone", "cone-world-frame"])
def test_batched_equals_scalar(params):
    cases = _mixed_cases(21, 1200)
    res = _batched(params, cases)
    one = np.array([call_one(params, c) for c in cases])
    assert np.array_equal(res.status, one[:, 2].astype(int))
    assert np.allclose(res.v, one[:, 0], rtol=1e-9, atol=1e-9)
    assert np.allclose(res.omega, one[:, 1], rtol=1e-9, atol=1e-9)
    expected = {sf.NOMINAL, sf.MODIFIED, sf.INFEASIBLE} | ({sf.DEADLOCK_BREAK} if params.deadlock_ratio > 0 else set())
    assert set(np.unique(res.status).tolist()) == expected
    shaped = _batched(params, cases[:12], (3, 4))  # a leading (S, N) shape gives the same
    flat = _batched(params, cases[:12])
    for a, b in zip(shaped, flat, strict=True):
        assert (a is None) == (b is None)
        if a is not None:
            assert np.array_equal(a.ravel(), b)


COMMIT = dataclasses.replace(CONE, commit_s=2.0, commit_window_s=0.2)
DT_MEM = 0.05


def step_one(p: sf.SafetyParams, c: dict, mem: np.ndarray, dt: float = DT_MEM, fn=sf.filter_step, err: float = 1e9,
             nbr_err: np.ndarray | None = None) -> tuple[float, float, int]:
    nbr_err = np.full(M, np.inf) if nbr_err is None else nbr_err  # (S12): no neighbour's row known
    return fn(
        c["v_nom"], c["omega_nom"], c["psi"], c["rel_x"], c["rel_y"], c["psi_nbr"], c["pdot_x"], c["pdot_y"],
        c["vel_known"], c["count"], p.vector(), *BOX, c["q_ref"].real, c["q_ref"].imag, mem, dt, err, nbr_err,
    )  # fmt: skip


def random_memories(seed: int, n: int) -> np.ndarray:
    """(n, N_MEMORY): the blocked mean anywhere in [0, 1), half of them committed for up to 2 s, either sense;
    the pressed mean of (S10) anywhere in [0, 1); the low-passed |ê| of (S11) in [0, 0.8], seen on nine
    in ten (the rest: a first tick)."""
    rng = np.random.default_rng(seed)
    return np.stack((rng.uniform(0.0, 1.0, n), np.where(rng.random(n) < 0.5, rng.uniform(0.0, 2.0, n), 0.0),
                     rng.choice([0.0, 1.0, -1.0], n), rng.uniform(0.0, 1.0, n),
                     rng.uniform(0.0, 0.8, n), np.where(rng.random(n) < 0.1, 0.0, 1.0)), -1)


YIELD = dataclasses.replace(COMMIT, commit_side_rad=0.5, yield_speed_m_s=0.3, yield_reach_m=0.4, yield_error_m=0.5, yield_turn_rad=1.2)
YIELD_W = dataclasses.replace(YIELD, yield_window_s=0.2)  # with the persistence gate of the pressed mean
STUCK = dataclasses.replace(YIELD, stuck_rate_m_s=0.05, stuck_window_s=0.2)  # with the stuck gate (S11)
SETTLED = dataclasses.replace(STUCK, settled_error_m=0.3)  # (S11) or the settled gate (S12)
SETTLED_ONLY = dataclasses.replace(YIELD, settled_error_m=0.3)  # (S12) alone: only settled neighbours


def random_nbr_errors(seed: int, n: int) -> np.ndarray:
    """(n, M): each slot's |ê_j| of (S12) in [0, 0.8] (about 40% below 0.3), one in five with no row (+inf),
    and one case in four with every slot settled (0.1)."""
    rng = np.random.default_rng(seed)
    out = np.where(rng.random((n, M)) < 0.2, np.inf, rng.uniform(0.0, 0.8, (n, M)))
    return np.where((rng.random(n) < 0.25)[:, None], 0.1, out)


@pytest.mark.parametrize("params", [COMMIT, dataclasses.replace(COMMIT, formation_frame=False, deadlock_cone_rad=0.0),
                                    dataclasses.replace(COMMIT, deadlock_ratio=0.0),
                                    dataclasses.replace(COMMIT, commit_side_rad=0.3, commit_until_clear=True), YIELD, YIELD_W,
                                    STUCK, dataclasses.replace(STUCK, commit_s=0.0, yield_speed_m_s=0.0), SETTLED, SETTLED_ONLY,
                                    dataclasses.replace(SETTLED_ONLY, commit_s=0.0)],
                         ids=["cone", "plain", "no-tie-break", "side-clear", "make-room", "make-room-pressed", "stuck-gate",
                              "stuck-gate-cone-only", "settled-gate", "settled-only", "settled-only-cone"])
def test_batched_equals_scalar_with_the_memory(params):
    """(S9), (S10): filter_step (scalar, memory in place) against safety_filter (batched, memory returned):
    the same commands, statuses and new memories, with committed agents and agents that commit among
    them, and (make-room) agents near and far from their slots."""
    cases = _mixed_cases(23, 1200)
    errs = np.random.default_rng(9).uniform(0.0, 0.8, len(cases))  # |ê|: half of them inside yield_error_m
    # a nominal on a constraint line within the feasibility tolerance can read NOMINAL in one version and
    # MODIFIED (by 0) in the other, memory or not (rounding of the rows); (S9) counts the tick as blocked
    # in one only. Such ties are rare: leave them out.
    plain = np.array([call_one(params, c) for c in cases])
    tie = _batched(params, cases).status != plain[:, 2]
    assert tie.sum() <= 2
    cases, plain, errs = [c for c, t in zip(cases, tie, strict=True) if not t], plain[~tie], errs[~tie]
    mem = random_memories(5, len(cases))
    nbr_errs = random_nbr_errors(6, len(cases))
    res = _batched(params, cases, memory=mem, dt=DT_MEM, err=errs, nbr_err=nbr_errs)
    new = mem.copy()
    one = np.array([step_one(params, c, new[i], err=errs[i], nbr_err=nbr_errs[i]) for i, c in enumerate(cases)])
    assert np.array_equal(res.status, one[:, 2].astype(int))
    assert np.allclose(res.v, one[:, 0], rtol=1e-9, atol=1e-9)
    assert np.allclose(res.omega, one[:, 1], rtol=1e-9, atol=1e-9)
    assert np.allclose(res.memory, new, rtol=1e-12, atol=1e-12)
    # committed with a neighbour in contact: the detour ran and the time left went down by dt
    detoured = (mem[:, sf.MEM_COMMIT] > DT_MEM) & (new[:, sf.MEM_COMMIT] == mem[:, sf.MEM_COMMIT] - DT_MEM)
    committed = (mem[:, sf.MEM_COMMIT] == 0.0) & (new[:, sf.MEM_COMMIT] == params.commit_s)
    if params.commit_s > 0.0:
        assert detoured.sum() > 50 and committed.sum() > 50  # both branches of (S9) ran, many times
    changed = (np.abs(one[:, 0] - plain[:, 0]) + np.abs(one[:, 1] - plain[:, 1]) > 1e-6) & detoured
    if params.commit_s > 0.0:
        assert changed.sum() > 100  # the detour is not the memoryless command (random cases: often the same box corner)
    if params.settled_error_m > 0.0:  # (S12): the gate changed commands or memories, and nothing where it is wide open
        count = np.array([c["count"] for c in cases])
        known = np.arange(M)[None, :] < count[:, None]
        all_settled = np.all(~known | (nbr_errs < params.settled_error_m), -1) & (count > 0)
        off, off_mem = dataclasses.replace(params, settled_error_m=0.0), mem.copy()
        base = np.array([step_one(off, c, off_mem[i], err=errs[i]) for i, c in enumerate(cases)])
        differs = (base[:, 2] != one[:, 2]) | (np.abs(base[:, 0] - one[:, 0]) + np.abs(base[:, 1] - one[:, 1]) > 1e-9)
        differs |= np.any(off_mem != new, -1)
        if params.stuck_rate_m_s > 0.0:  # (S11) or (S12): opens more than (S11) alone
            gate = new[:, sf.MEM_ERR_LP] - errs < params.stuck_rate_m_s * params.stuck_window_s
            assert not np.any(differs & gate)  # stuck: (S12) adds nothing
        else:  # (S12) alone: every neighbour settled is the ungated filter; far fewer firings elsewhere
            assert not np.any(differs & all_settled)
        assert differs.sum() > 5
        hidden = mem.copy()  # the same neighbours with no rows (+inf) are not settled: as if nothing were known
        blind = np.array([step_one(params, c, hidden[i], err=errs[i]) for i, c in enumerate(cases)])
        blind_b = _batched(params, cases, memory=mem, dt=DT_MEM, err=errs)
        assert np.array_equal(blind_b.status, blind[:, 2].astype(int)) and np.allclose(blind_b.memory, hidden, rtol=1e-12, atol=1e-12)
    if params.stuck_rate_m_s > 0.0 and params.settled_error_m == 0.0:  # (S11): the gate kept |ê| and closed on some agents, open on others
        first = mem[:, sf.MEM_SEEN] == 0.0
        lag = params.stuck_rate_m_s * params.stuck_window_s
        assert np.all(new[:, sf.MEM_SEEN] == 1.0) and np.allclose(new[first, sf.MEM_ERR_LP], errs[first] + 2.0 * lag)
        gate = new[:, sf.MEM_ERR_LP] - errs < lag
        assert not np.any(gate & first)  # the prior: a first tick is never stuck
        assert 100 < gate.sum() < len(cases) - 100
        ungated = mem.copy()
        free = np.array([step_one(dataclasses.replace(params, stuck_rate_m_s=0.0), c, ungated[i], err=errs[i])
                         for i, c in enumerate(cases)])
        differs = (free[:, 2] != one[:, 2]) | (np.abs(free[:, 0] - one[:, 0]) + np.abs(free[:, 1] - one[:, 1]) > 1e-9)
        differs |= np.any(ungated[:, :sf.MEM_ERR_LP] != new[:, :sf.MEM_ERR_LP], -1)  # the blocked mean, a commitment
        assert differs.sum() > 5  # the closed gate changed commands (the cone) or the memory of (S9)
        assert not np.any(differs & gate)  # where it is open, the filter is the ungated one
    assert np.all(one[detoured & (one[:, 2] != sf.INFEASIBLE), 2] == sf.DEADLOCK_BREAK)
    for lo, hi, x in ((BOX[0], BOX[1], one[:, 0]), (BOX[2], BOX[3], one[:, 1])):
        assert np.all((x >= lo) & (x <= hi))  # the box holds on the detour too
    shaped = _batched(params, cases[:12], (3, 4), mem[:12], DT_MEM, errs[:12], nbr_errs[:12])
    assert np.array_equal(shaped.memory.reshape(12, -1),
                          _batched(params, cases[:12], memory=mem[:12], dt=DT_MEM, err=errs[:12], nbr_err=nbr_errs[:12]).memory)
    if params.yield_speed_m_s > 0.0:  # (S10) moved many nominals, and only agents within yield_error_m of their slot
        again = mem.copy()
        far = np.array([step_one(params, c, again[i], err=1e9, nbr_err=nbr_errs[i]) for i, c in enumerate(cases)])
        moved = np.abs(one[:, 0] - far[:, 0]) + np.abs(one[:, 1] - far[:, 1]) > 1e-9
        assert moved.sum() > 50 and np.all(errs[moved] < params.yield_error_m)


def test_without_commit_time_the_memory_is_left_alone():
    """commit_s = 0 (the default): filter_step is filter_one exactly and the memory does not move."""
    p = dataclasses.replace(COMMIT, commit_s=0.0)
    cases = _mixed_cases(29, 300)
    mem = random_memories(7, len(cases))
    new = mem.copy()
    assert [step_one(p, c, new[i]) for i, c in enumerate(cases)] == [call_one(p, c) for c in cases]
    assert np.array_equal(new, mem)
    res = _batched(p, cases, memory=mem, dt=DT_MEM)
    assert np.array_equal(res.memory, mem)
    bare = _batched(p, cases)
    assert np.array_equal(res.v, bare.v) and np.array_equal(res.omega, bare.omega) and np.array_equal(res.status, bare.status)


@pytest.mark.slow
def test_numba_compiles_the_scalar_filter_unchanged():
    numba = pytest.importorskip("numba")
    from numba.extending import register_jitable

    for f in sf.SCALAR_HELPERS:
        register_jitable(f)
    compiled = numba.njit(sf.filter_one)
    for c, p in zip(_mixed_cases(8, 400), [sf.SafetyParams(enabled=True), CONE] * 200, strict=True):
        a = call_one(p, c)
        b = compiled(c["v_nom"], c["omega_nom"], c["psi"], c["rel_x"], c["rel_y"], c["psi_nbr"], c["pdot_x"], c["pdot_y"],
                     c["vel_known"], c["count"], p.vector(), *BOX, c["q_ref"].real, c["q_ref"].imag)  # fmt: skip
        assert a[2] == b[2]
        assert a[:2] == pytest.approx(b[:2], abs=1e-12)
    stepped = numba.njit(sf.filter_step)  # with the memory of (S9), updated in place by both
    cases = _mixed_cases(31, 400)
    mem = random_memories(3, len(cases))
    errs = np.random.default_rng(4).uniform(0.0, 0.8, len(cases))
    nbr_errs = random_nbr_errors(2, len(cases))
    for i, c in enumerate(cases):
        m_py, m_nb = mem[i].copy(), mem[i].copy()
        par = (COMMIT, YIELD, YIELD_W, STUCK, SETTLED, SETTLED_ONLY)[i % 6]  # (S10) on five of six, (S11), (S12) on some
        a = step_one(par, c, m_py, err=errs[i], nbr_err=nbr_errs[i])
        b = step_one(par, c, m_nb, fn=stepped, err=errs[i], nbr_err=nbr_errs[i])
        assert a[2] == b[2]
        assert a[:2] == pytest.approx(b[:2], abs=1e-12)
        assert np.allclose(m_py, m_nb, rtol=0.0, atol=1e-12)


# ---- closed loops: unicycles driven through each other ------------------------------------------------------

DT = 0.05
V_MAX, W_MAX = 1.0, 2.0
LOOP = sf.SafetyParams(enabled=True, radius_m=0.4, lookahead_m=0.2, margin_m=sf.required_margin(DT, DT, V_MAX, W_MAX, 0.2))


def go_to_goal(r, psi, goal):
    """A simple nominal: v = min(v̄, |e|) cos α, ω = 2α, α the bearing of the goal, clipped to the box."""
    e = goal - r
    alpha = np.mod(np.angle(e) - psi + np.pi, 2 * np.pi) - np.pi
    return np.clip(np.minimum(V_MAX, np.abs(e)) * np.cos(alpha), -V_MAX, V_MAX), np.clip(2.0 * alpha, -W_MAX, W_MAX)


def closed_loop(r0, psi0, goals, p: sf.SafetyParams | None, frames=None, duration=150.0) -> dict:
    """Forward Euler at DT; every agent acts on the state of one tick earlier (one tick of delay), in its
    own frame O_k. Returns the exact minimum centre distance over the piecewise-linear paths, the
    minimum look-ahead distance at the ticks, arrival times and status counts."""
    r, psi, goals = np.array(r0, complex), np.array(psi0, float), np.asarray(goals, complex)
    N = len(r)
    O = np.zeros(N) if frames is None else np.asarray(frames, float)
    others = np.array([[j for j in range(N) if j != k] for k in range(N)])
    sample = (r.copy(), psi.copy())
    counts = np.zeros(4, int)
    d_min, p_min = np.inf, np.inf
    arrived = np.full(N, np.nan)
    for n in range(round(duration / DT)):
        rs, ps = sample
        sample = (r.copy(), psi.copy())  # what the agents will see next tick
        v, w = go_to_goal(rs, ps, goals)
        if p is not None:
            rel = (rs[others] - rs[:, None]) * np.exp(-1j * O)[:, None]
            res = sf.safety_filter(p, v, w, ps - O, rel, ps[others] - O[:, None], np.ones(others.shape, bool), (-V_MAX, V_MAX, -W_MAX, W_MAX))
            v, w = res.v, res.omega
            counts += np.bincount(res.status, minlength=4)
        r1 = r + v * np.exp(1j * psi) * DT
        psi1 = psi + w * DT
        d0 = r[:, None] - r[None, :]
        dd = (r1[:, None] - r1[None, :]) - d0
        s = np.clip(-(np.conj(d0) * dd).real / np.maximum(np.abs(dd) ** 2, 1e-300), 0.0, 1.0)
        dist = np.abs(d0 + s * dd)
        np.fill_diagonal(dist, np.inf)
        d_min = min(d_min, dist.min())
        r, psi = r1, psi1
        if p is not None:
            look = r + p.lookahead_m * np.exp(1j * psi)
            pd = np.abs(look[:, None] - look[None, :])
            np.fill_diagonal(pd, np.inf)
            p_min = min(p_min, pd.min())
        arrived = np.where(np.isnan(arrived) & (np.abs(r - goals) < 0.1), (n + 1) * DT, arrived)
        if not np.isnan(arrived).any():
            break
    return dict(d_min=d_min, p_min=p_min, arrived=arrived, counts=counts)


def ring(n: int, radius: float = 5.0):
    ang = 2 * np.pi * np.arange(n) / n
    r0 = radius * np.exp(1j * ang)
    return r0, ang + np.pi, -r0


def assert_safe(out: dict, p: sf.SafetyParams, arrive_by: float) -> None:
    assert out["d_min"] >= 2 * p.radius_m  # bodies never touch, between ticks included
    assert out["p_min"] >= p.distance_m - sf.required_margin(DT, DT, V_MAX, W_MAX, p.lookahead_m)  # (S8)
    assert not np.isnan(out["arrived"]).any(), out  # no deadlock: everyone reaches its goal
    assert np.max(out["arrived"]) <= arrive_by, out
    assert out["counts"][sf.INFEASIBLE] == 0, out


def test_head_on_pair_passes_without_touching():
    r0, psi0, goals = [-5 + 0j, 5 + 0j], [0.0, math.pi], [5 + 0j, -5 + 0j]
    unfiltered = closed_loop(r0, psi0, goals, None)
    assert unfiltered["d_min"] < 0.1  # the nominal drives them through each other
    out = closed_loop(r0, psi0, goals, LOOP, frames=[0.7, -2.0])
    assert_safe(out, LOOP, arrive_by=25.0)
    assert out["counts"][sf.DEADLOCK_BREAK] > 0  # the exact symmetry needed the tie-break


def test_without_the_tie_break_a_ring_deadlocks():
    r0, psi0, goals = ring(4)
    stuck = closed_loop(r0, psi0, goals, dataclasses.replace(LOOP, deadlock_ratio=0.0), duration=150.0)
    assert np.isnan(stuck["arrived"]).all()  # all four stop in front of each other, for good
    assert stuck["d_min"] >= 2 * LOOP.radius_m


@pytest.mark.parametrize(("n", "arrive_by"), [(4, 40.0), (6, 60.0), (8, 90.0)])
def test_ring_swap_through_the_centre(n, arrive_by):
    r0, psi0, goals = ring(n)
    assert closed_loop(r0, psi0, goals, None)["d_min"] < 0.1
    frames = np.random.default_rng(n).uniform(-np.pi, np.pi, n)
    assert_safe(closed_loop(r0, psi0, goals, LOOP, frames=frames), LOOP, arrive_by)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_crossings(seed):
    rng = np.random.default_rng([seed, 13])
    n = 6

    def spread(count):  # points in a 10 m square at least 2 m apart (starts and goals well clear)
        pts = []
        while len(pts) < count:
            z = complex(*rng.uniform(-5, 5, 2))
            if all(abs(z - q) >= 2.0 for q in pts):
                pts.append(z)
        return np.array(pts)

    r0, goals = spread(n), spread(n)
    out = closed_loop(r0, rng.uniform(-np.pi, np.pi, n), goals, LOOP, frames=rng.uniform(-np.pi, np.pi, n))
    assert_safe(out, LOOP, arrive_by=90.0)



# ---- the front agent's half in the formation's frame (S4') -----------------------------------------------------


def test_formation_frame_rows_never_looser_and_stopping_fallback():
    """With a formation velocity q_ref the rows are max(plain half, half relative to q_ref): every plain
    row (S4) is still kept, and while every h ≥ 0 the filter is never infeasible (when the tightened
    rows admit nothing it falls back to the plain ones, which stopping satisfies)."""
    p = sf.SafetyParams(enabled=True, formation_frame=True)
    rng = np.random.default_rng(5)
    fell_back = 0
    for trial in range(1500):
        c = random_case(rng, int(rng.integers(1, M + 1)), near=p.distance_m + 0.45, far=3.0)
        c["q_ref"] = complex(*rng.normal(0.0, 1.0, 2))
        v, w, status = call_one(p, c)
        rows = rows_of(p, c)
        assert np.all(rows.h >= 0.0)
        assert status != sf.INFEASIBLE, trial
        assert np.all(rows.a_v * v + rows.a_omega * w - rows.b >= -1e-9 * (1.0 + np.abs(rows.b))), trial
        tight = np.maximum(rows.b, -0.5 * p.gamma * rows.h + 2.0 * (rows.d_x * c["q_ref"].real + rows.d_y * c["q_ref"].imag))
        kept = np.all(rows.a_v * v + rows.a_omega * w - tight >= -1e-9 * (1.0 + np.abs(tight)))
        fell_back += not kept
        plain = call_one(dataclasses.replace(p, formation_frame=False), dict(c))
        if np.all(tight == rows.b):  # nothing tightened: the plain filter exactly
            assert (v, w, status) == plain
    assert 0 < fell_back < 1500  # both branches were exercised


LOOP_ON = dataclasses.replace(LOOP, formation_frame=True, deadlock_cone_rad=0.5)


def formation_pass(p: sf.SafetyParams, slots, starts, rho_max: float = 0.5, duration: float = 40.0) -> dict:
    """Two agents of a formation moving at c = 0.5 m/s along +x, headings along it. Nominal of each: the
    look-ahead velocity c + 0.5 (slot − p), its part relative to c clipped to ``rho_max``; q_ref = c.
    Returns each agent's largest and final distance from its slot (look-ahead point), their arrival
    times (within 0.1 m) and the minimum centre distance at the ticks."""
    c, dt, l = 0.5 + 0j, 0.05, p.lookahead_m
    slots, r, psi = np.asarray(slots, complex), np.asarray(starts, complex), np.zeros(2)
    dev, arrived, d_min = np.zeros(2), np.full(2, np.nan), np.inf
    memory = np.zeros((2, sf.N_MEMORY))  # the filter's memory (S9), unused unless commit_s > 0
    for n in range(round(duration / dt)):
        goal = slots + c * n * dt
        rho = 0.5 * (goal - (r + l * np.exp(1j * psi)))
        err = np.abs(2.0 * rho)  # each agent's distance from its slot: |ê| of (S10), (S11)
        rho = np.where(np.abs(rho) > rho_max, rho_max * rho / np.maximum(np.abs(rho), 1e-12), rho)
        q = (c + rho) * np.exp(-1j * psi)
        v, w = np.clip(q.real, -V_MAX, V_MAX), np.clip(q.imag / l, -W_MAX, W_MAX)
        rel = (r[::-1] - r)[:, None]
        res = sf.safety_filter(p, v, w, psi, rel, psi[::-1, None], np.ones((2, 1), bool), (-V_MAX, V_MAX, -W_MAX, W_MAX),
                               q_ref=np.full(2, c), memory=memory, dt=dt, err_m=err)
        memory = res.memory
        r = r + res.v * np.exp(1j * psi) * dt
        psi = psi + res.omega * dt
        e = np.abs(slots + c * (n + 1) * dt - (r + l * np.exp(1j * psi)))
        dev = np.maximum(dev, e)
        arrived = np.where(np.isnan(arrived) & (e < 0.1), (n + 1) * dt, arrived)
        d_min = min(d_min, abs(r[0] - r[1]))
    return dict(dev=dev, final=e, arrived=arrived, d_min=d_min)


def test_a_settled_agent_is_not_dragged_by_one_passing_ahead():
    """The world-frame halves charge the formation's motion to the agent behind: when agent 1 (ahead)
    presses back towards agent 0, agent 0 must give way, so it is dragged off its slot by more than
    2 m while agent 1 passes (formation_frame off). With the front agent's half taken relative to the
    formation (S4'), agent 1 may not close on agent 0 in the formation's frame: agent 0 is pushed half
    as far, both still arrive, and the bodies keep their distance. (Agent 0 sits on its slot; agent 1
    starts 1.6 m ahead of it and its slot is 3 m behind agent 0.)"""
    scene = dict(slots=[0j, -3.0 + 0j], starts=[0j, 1.6 + 0j])
    dragged = formation_pass(LOOP, **scene)  # the defaults: both off
    kept = formation_pass(dataclasses.replace(LOOP, formation_frame=True), **scene)
    defaults = formation_pass(LOOP_ON, **scene)  # with the cone too, agent 1 turns away sooner
    assert dragged["dev"][0] > 2.0
    assert kept["dev"][0] < 0.6 * dragged["dev"][0]
    assert defaults["dev"][0] < 0.2 * dragged["dev"][0]
    for out in (dragged, kept, defaults):
        assert not np.isnan(out["arrived"]).any(), out
        assert out["d_min"] >= 2 * LOOP.radius_m


def test_an_agent_stuck_behind_a_settled_one_gets_round_it():
    """range20's moving local minimum in two agents: agent 1 drives 1.45 m behind a settled agent 0 (in
    the formation's direction of travel) towards a slot 3 m ahead of agent 0 and 0.3 m to the side, with
    a weak nominal (0.05 m/s relative to the formation, like (3.19)'s for a large lateral error). The
    agent behind carries the formation's motion in its half, so it is held at a stand-off where the QP
    leaves it a few mm/s: without the cone it is still 1.3 m from its slot after 120 s. With the nominal
    aimed within ``deadlock_cone_rad`` at a neighbour in contact counting as a deadlock, the right-hand
    rule takes it round agent 0."""
    scene = dict(slots=[0j, 3.0 + 0.3j], starts=[0j, -1.45 + 0j], rho_max=0.05, duration=120.0)
    stuck = formation_pass(LOOP, **scene)
    freed = formation_pass(LOOP_ON, **scene)
    assert stuck["final"][1] > 1.3
    assert freed["final"][1] < 0.3
    for out in (stuck, freed):
        assert out["final"][0] < 0.05  # the settled agent stays on its slot
        assert out["d_min"] >= 2 * LOOP.radius_m


LOOP_COMMIT = dataclasses.replace(LOOP_ON, commit_s=4.0)


@pytest.mark.parametrize("slot", [3.0 + 0.3j, 1.5 + 2.0j])
def test_a_committed_detour_clears_the_stand_off_the_cone_leaves(slot):
    """The stand-off of test_an_agent_stuck_behind_a_settled_one_gets_round_it with slots the cone does
    not clear: agent 1 slides out of the cone, the nominal pulls it back, and it dithers 0.2-0.6 m short
    of its slot for 120 s. With the memory (S9) it is blocked for long enough to commit, drives round
    agent 0 for ``commit_s``, and both end on their slots, the bodies apart."""
    scene = dict(slots=[0j, slot], starts=[0j, -1.45 + 0j], rho_max=0.05, duration=120.0)
    cone = formation_pass(LOOP_ON, **scene)
    committed = formation_pass(LOOP_COMMIT, **scene)
    assert cone["final"][1] > 0.2
    assert committed["final"].max() < 0.05
    assert not np.isnan(committed["arrived"]).any()
    assert committed["d_min"] >= 2 * LOOP.radius_m


def test_the_commitment_alone_clears_the_plain_stand_off():
    """Without the cone and (S4'), the stand-off holds agent 1 1.3 m from its slot; the memory alone frees it,
    and so it does behind the stuck gate (S11): a stand-off is no progress."""
    scene = dict(slots=[0j, 3.0 + 0.3j], starts=[0j, -1.45 + 0j], rho_max=0.05, duration=120.0)
    stuck = formation_pass(LOOP, **scene)
    freed = formation_pass(dataclasses.replace(LOOP, commit_s=4.0), **scene)
    gated = formation_pass(dataclasses.replace(LOOP, commit_s=4.0, stuck_rate_m_s=0.05), **scene)
    assert stuck["final"][1] > 1.3
    assert freed["final"].max() < 0.05 and freed["d_min"] >= 2 * LOOP.radius_m
    assert gated["final"].max() < 0.05 and gated["d_min"] >= 2 * LOOP.radius_m


def test_the_stuck_gate_keeps_the_cone_and_the_commitment_off_while_closing_in():
    """(S11): agent k heads at a neighbour 1.4 m away (look-ahead points: inside the cone's contact D + l,
    outside D); the QP cuts its 0.5 m/s to 0.39 m/s, so only the cone of (S7) fires, on the first tick,
    and the blocked mean of (S9) commits it after W ln 2. With the gate (u_s = 0.05 m/s, W_s = 0.5 s),
    while its own |ê| falls at 0.2 m/s neither happens in 4 s; with |ê| standing still, the cone fires once
    the low-passed |ê| has come within u_s W_s of it (from 2 u_s W_s: 7 ticks of 0.05 s), and the
    commitment follows."""
    base = dataclasses.replace(CONE, commit_s=2.0, commit_window_s=0.5)
    gated = dataclasses.replace(base, stuck_rate_m_s=0.05, stuck_window_s=0.5)
    case = dict(v_nom=0.5, omega_nom=0.0, psi=0.0, rel_x=np.array([1.8]), rel_y=np.zeros(1), psi_nbr=np.array([np.pi]),
                pdot_x=np.zeros(1), pdot_y=np.zeros(1), vel_known=np.zeros(1, bool), count=1, q_ref=0j)
    v, _, status = call_one(dataclasses.replace(CONE, deadlock_cone_rad=0.0), case)
    assert status == sf.MODIFIED and 0.3 < v < 0.45  # cut, but not to a deadlock's ratio: the plain rule is silent

    def run(p, rate):
        mem, out = np.zeros(sf.N_MEMORY), []
        for n in range(80):
            out.append((step_one(p, case, mem, dt=DT_MEM, err=2.0 - rate * n * DT_MEM)[2], mem[sf.MEM_COMMIT] > 0.0))
        return np.array(out)

    free, closing, standing = run(base, 0.2), run(gated, 0.2), run(gated, 0.0)
    assert free[0, 0] == sf.DEADLOCK_BREAK and free[:, 1].any()  # ungated: the cone at once, then a commitment
    assert not np.any(closing[:, 0] == sf.DEADLOCK_BREAK) and not closing[:, 1].any()
    assert np.all(standing[:7, 0] == sf.MODIFIED) and np.all(standing[7:, 0] == sf.DEADLOCK_BREAK) and standing[:, 1].any()


@pytest.mark.parametrize(("slots", "starts"), [([2.0 + 0j, -2.0 + 0j], [-1.0 + 0j, 1.0 + 0j]), ([3j, -1.5j], [0j, 1.5j])],
                         ids=["along", "across"])
def test_a_pair_that_must_swap_does_not_lock(slots, starts):
    """Two agents of the moving formation whose slots lie beyond each other, head-on in the formation's
    frame (along its motion, or across it as range20 seed 29's agents 5 and 14), weak nominals
    (0.05 m/s): with the cone and (S4') they are still 0.6-1 m short after 60 s. Both commit, both turn
    the same way about their midpoint (S9), and they swap."""
    scene = dict(slots=slots, starts=starts, rho_max=0.05, duration=60.0)
    cone = formation_pass(LOOP_ON, **scene)
    committed = formation_pass(LOOP_COMMIT, **scene)
    assert cone["final"].max() > 0.6
    assert committed["final"].max() < 0.05
    assert committed["d_min"] >= 2 * LOOP.radius_m


def test_the_detour_goes_round_on_the_nominals_side():
    """commit_side_rad (S9): an agent whose slot lies beyond a neighbour but clearly to one side of it
    goes round on that side, not always counter-clockwise (the long way about half the time). Agent 0
    starts below agent 1 with its slot up and to the right of it, agent 1's slot is below: counter-clockwise
    about each other is the long way, and both arrive at 72 s; on the nominals' sides, at 46 s.
    (Measured, not guaranteed: with other geometries the side made no difference.)"""
    scene = dict(slots=[3 + 3j, 3 - 1.5j], starts=[0j, 1.5j], rho_max=0.05, duration=90.0)
    a = formation_pass(LOOP_COMMIT, **scene)
    b = formation_pass(dataclasses.replace(LOOP_COMMIT, commit_side_rad=0.5), **scene)
    assert not np.isnan(a["arrived"]).any() and not np.isnan(b["arrived"]).any()
    assert b["arrived"].max() < 0.8 * a["arrived"].max(), (a["arrived"], b["arrived"])
    assert b["d_min"] >= 2 * LOOP.radius_m


def gap_pass(p: sf.SafetyParams, gap: float, duration: float = 60.0) -> dict:
    """Three agents of a formation moving at c = 0.5 m/s along +x, headings along it: agents 0 and 1 on
    their slots (0, ±gap/2), agent 2 starting 2.5 m behind the gap with its slot 4 m beyond it. Nominals
    as :func:`formation_pass` (c + 0.5 (slot − p), relative part clipped to 0.5 m/s), |ê| = the
    look-ahead point's distance from its slot. Returns :func:`formation_pass`'s dict for the three."""
    c, dt, l = 0.5 + 0j, 0.05, p.lookahead_m
    slots = np.array([0.5j * gap, -0.5j * gap, 4.0 + 0j])
    r, psi = slots - l + np.array([0j, 0j, -6.5 + 0j]), np.zeros(3)
    dev, arrived, d_min = np.zeros(3), np.full(3, np.nan), np.inf
    memory = np.zeros((3, sf.N_MEMORY))
    others = np.array([[1, 2], [0, 2], [0, 1]])
    e = np.abs(slots - (r + l))
    for n in range(round(duration / dt)):
        goal = slots + c * n * dt
        rho = 0.5 * (goal - (r + l * np.exp(1j * psi)))
        rho = np.where(np.abs(rho) > 0.5, 0.5 * rho / np.maximum(np.abs(rho), 1e-12), rho)
        q = (c + rho) * np.exp(-1j * psi)
        v, w = np.clip(q.real, -V_MAX, V_MAX), np.clip(q.imag / l, -W_MAX, W_MAX)
        res = sf.safety_filter(p, v, w, psi, r[others] - r[:, None], psi[others], np.ones((3, 2), bool), (-V_MAX, V_MAX, -W_MAX, W_MAX),
                               q_ref=np.full(3, c), memory=memory, dt=dt, err_m=e)
        memory = res.memory
        r = r + res.v * np.exp(1j * psi) * dt
        psi = psi + res.omega * dt
        e = np.abs(slots + c * (n + 1) * dt - (r + l * np.exp(1j * psi)))
        dev = np.maximum(dev, e)
        arrived = np.where(np.isnan(arrived) & (e < 0.1), (n + 1) * dt, arrived)
        d_min = min(d_min, np.abs(r[others] - r[:, None]).min())
    return dict(dev=dev, final=e, arrived=arrived, d_min=d_min)


def test_settled_agents_make_room_in_a_gap_too_narrow():
    """(S10): two settled agents whose look-ahead points are 2D − 4 cm apart, and a third whose slot lies
    straight through the gap (the tie-break off, so it cannot go round). No command of agent 2 alone
    gets it through: without (S10) it stands 1 m behind the gap for good. With (S10) (and with its
    persistence gate, ``yield_window_s``) the two settled
    agents step apart (each at most yield_error_m off its slot), agent 2 passes, and all three end
    on their slots with the bodies apart."""
    p = dataclasses.replace(LOOP, formation_frame=True, deadlock_ratio=0.0)
    gap = 2 * p.distance_m - 0.04
    stuck = gap_pass(p, gap)
    made = gap_pass(dataclasses.replace(p, yield_speed_m_s=0.3, yield_reach_m=0.4, yield_error_m=0.5), gap)
    held = gap_pass(dataclasses.replace(p, yield_speed_m_s=0.3, yield_reach_m=0.4, yield_error_m=0.5, yield_window_s=2.0), gap)
    assert stuck["final"][2] > 3.0 and np.all(stuck["final"][:2] < 0.1)
    for out in (made, held):  # at once, or once the neighbour has pressed for about a window (the persistence gate)
        assert not np.isnan(out["arrived"]).any() and np.all(out["final"] < 0.1), out
        assert np.all(out["dev"][:2] < 0.5) and np.all(out["dev"][:2] > 0.1)  # they did step aside, bounded by the gate
    for out in (stuck, made, held):
        assert out["d_min"] >= 2 * LOOP.radius_m


def test_with_every_mechanism_on_an_agent_sensing_no_body_keeps_its_nominal():
    """No body within range (zero safety slots) with the memory (S9), room made (S10), the stuck (S11) and
    settled (S12) gates on: the nominal, status NOMINAL, a memory of the right shape. The batched filter
    raised here (argmin over no slots), which a numpy-engine agent alone in its range met on its first
    tick once the [safety] table's defaults turned the memory on (18 Dec)."""
    p = sf.SafetyParams(enabled=True, formation_frame=True, deadlock_cone_rad=0.5, commit_s=4.0, commit_side_rad=0.5,
                        yield_speed_m_s=0.3, yield_reach_m=0.4, yield_error_m=0.5, yield_turn_rad=1.2, stuck_rate_m_s=0.05,
                        settled_error_m=1.0)
    v, w = np.array([0.7, -0.3]), np.array([0.2, 1.1])
    res = sf.safety_filter(p, v, w, np.zeros(2), np.zeros((2, 0), complex), np.zeros((2, 0)), np.zeros((2, 0), bool),
                           (-2.0, 2.0, -2.0, 2.0), q_ref=np.full(2, 0.4 + 0j), memory=np.zeros((2, sf.N_MEMORY)), dt=0.01,
                           err_m=np.array([3.0, 0.1]), nbr_err_m=np.zeros((2, 0)))
    assert np.array_equal(res.v, v) and np.array_equal(res.omega, w)
    assert np.all(res.status == sf.NOMINAL) and res.memory.shape == (2, sf.N_MEMORY)
    for i in range(2):  # the scalar filter of the compiled kernel agrees
        got = sf.filter_step(float(v[i]), float(w[i]), 0.0, np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0),
                             np.zeros(0, bool), 0, p.vector(), -2.0, 2.0, -2.0, 2.0, 0.4, 0.0, np.zeros(sf.N_MEMORY), 0.01,
                             float([3.0, 0.1][i]), np.zeros(0))
        assert got[0] == v[i] and got[1] == w[i] and got[2] == sf.NOMINAL
