"""An agent process's compiled tick (swarm.compiled.laws.agent_tick) against the numpy chain that
AgentProcess.tick runs (unpack_neighbours → agent_update → euler_advance → finish_step →
pack_published), on random states and neighbour sets; the engine choice of AgentProcess and
``swarm agent --engine``."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from agent_helpers import record_signatures

from swarm.agent.runtime import AgentOptions, AgentProcess, _flat_state, _state_of_flat, pick_engine
from swarm.compiled import laws as kernel
from swarm.compiled.layout import law_mode
from swarm.core import laws
from swarm.core.safety import DEADLOCK_BREAK, MEM_COMMIT, MODIFIED, N_MEMORY, NOMINAL, SafetyInput, SafetyParams
from swarm.core.state import EstimatorState, OwnData, euler_advance
from swarm.errors import ConfigError
from swarm.proc.common import Lifecycle, load
from swarm.transport.messages import Relative, Sensing

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
TOL = 1e-9


@pytest.fixture(scope="module")
def params():
    return load(str(CONFIGS / "sim5_with_saturation.toml")).setup.params


def random_case(rng: np.random.Generator, M: int, reference: bool, holes: bool):
    rows = rng.normal(size=(M, laws.WIDTH))
    rows[:, 0] = rng.uniform(1.0, 5.0, M)  # d*_j
    O_rel = rng.uniform(-np.pi, np.pi, M)
    r_rel = rng.normal(scale=4.0, size=M) + 1j * rng.normal(scale=4.0, size=M)
    mask = np.ones(M, bool)
    if not reference:
        mask[0] = False
    if holes and M > 2:
        mask[rng.choice(np.arange(1, M), size=rng.integers(1, M - 1), replace=False)] = False
    c = lambda *shape: rng.normal(size=shape) + 1j * rng.normal(size=shape)  # noqa: E731
    state = EstimatorState(
        c_hat=c(1), z_hat=c(1), v_hat=rng.normal(size=1), psi_hat=rng.uniform(-3, 3, 1), G_hat=c(1, 2),
        G_hat_dot=0.3 * c(1, 2), e_hat=c(1), theta_hat=rng.normal(size=1), varpi_hat=rng.normal(size=1),
        w=rng.uniform(0.5, 5.5, 1),  # below w̲ = 1 and beyond w̄ = 5 at times: the reset of sec. 4.4.2 (rotating)
    )  # fmt: skip
    own = (float(rng.uniform(1, 5)), float(rng.uniform(-np.pi, np.pi)), float(rng.uniform(-np.pi, np.pi)))
    return rows, O_rel, r_rel, mask, own, state


OFF = SafetyParams()
NO_BODIES = (np.zeros(0, complex), np.zeros(0))


def numpy_tick(p, rows, O_rel, r_rel, mask, own_vals, state, dt, flow_in=None, split=None, draw=0.0, guard=OFF, bodies=NO_BODIES,
               memory=None, nbr_err=None):
    M = mask.size
    flow_in = np.zeros(M) if flow_in is None else flow_in
    split = np.ones(M) if split is None else split
    own = OwnData(np.array([own_vals[0]]), np.array([own_vals[1]]), np.array([own_vals[2]]))
    phase = mask[None].copy()
    phase[0, 0] = False
    view = laws.unpack_neighbours(rows[None], O_rel[None], r_rel[None], mask[None], phase, flow_in[None])
    K = bodies[0].size
    u = laws.agent_update(p, own, state, view, split[None],
                          SafetyInput(guard, bodies[0][None], bodies[1][None], np.ones((1, K), bool),
                                      None if memory is None else memory[None], dt, None if nbr_err is None else nbr_err[None]))
    new = laws.finish_step(p, euler_advance(state, u.deriv, dt), np.array([draw]))
    return new, laws.pack_published(p, own, new, u)[0], u


def check_case(p, case, dt, fn, guard=OFF, bodies=NO_BODIES, memory=None, nbr_err=None) -> tuple[bool, bool, int]:
    """One tick on both paths; with ``memory`` (the filter's, S9) both start from it and must end equal;
    ``nbr_err`` (K): the bodies' |ê_j| of (S12) (None: no rows, +inf on the compiled path)."""
    rows, O_rel, r_rel, mask, own, state = case
    rng = np.random.default_rng(int(1e6 * abs(O_rel[0])))
    M = mask.size
    flow_in, split, draw = rng.uniform(0.0, 2.0, M), rng.uniform(0.0, 1.0, M), float(rng.uniform())
    ref_state, ref_row, u = numpy_tick(p, rows, O_rel, r_rel, mask, own, state, dt, flow_in, split, draw, guard, bodies, memory, nbr_err)
    g_err = np.full(bodies[0].size, np.inf) if nbr_err is None else nbr_err
    mem = np.zeros(N_MEMORY) if memory is None else memory.copy()
    new, row, v, om, holding, clamped, finite, flows, status = fn(
        rows, O_rel, r_rel, mask, *own, _flat_state(state), dt, kernel.law_vector(p), bool(p.saturate), p.controller == "integrator",
        law_mode(p), flow_in, split, draw, guard.enabled, guard.vector(), *bodies, mem, g_err,
    )
    if memory is not None and guard.enabled:
        np.testing.assert_allclose(mem, u.safety_memory[0], rtol=TOL, atol=TOL)
    assert finite
    assert status == int(u.safety_status[0])
    assert holding == bool(u.holding[0]) == (not mask.any())
    assert clamped == bool(u.clamped[0])
    np.testing.assert_allclose([v, om], [u.v[0], u.omega[0]], rtol=TOL, atol=TOL)
    np.testing.assert_allclose(row, ref_row, rtol=TOL, atol=TOL)
    if p.mode == "rotating" and p.flow_exchange:
        np.testing.assert_allclose(flows, u.flows_out[0], rtol=TOL, atol=TOL)
    got = _state_of_flat(new, state)
    for name, a, b in zip(EstimatorState._fields, got, ref_state, strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype, name
        np.testing.assert_allclose(a, b, rtol=TOL, atol=TOL, err_msg=name)
    return bool(holding), bool(clamped), int(status)


VARIANTS = {
    "thesis": {},
    "no_saturation": {"saturate": False},
    "integrator": {"controller": "integrator", "saturate": False},
    # chapter 4: the order estimator (4.5), the flow exchange (4.4) with its reset, (4.13)
    "rotating": {"mode": "rotating", "varpi0": 0.3},
    "rotating_no_flow_exchange": {"mode": "rotating", "varpi0": 0.3, "flow_exchange": False},
    "rotating_integrator": {"mode": "rotating", "varpi0": 0.3, "controller": "integrator", "saturate": False},
}


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_agent_tick_matches_numpy_chain(params, variant: str) -> None:
    p = dataclasses.replace(params, **VARIANTS[variant])
    if variant == "thesis":  # final clamp tighter than the sat bounds of (3.19): it becomes active
        p = dataclasses.replace(p, intervals=dataclasses.replace(p.intervals, v_lo=-0.3, v_hi=0.3, omega_lo=-0.2, omega_hi=0.2))
    seen_holding = seen_clamped = 0
    for seed in range(4):
        rng = np.random.default_rng(seed)
        for M in range(1, 7):
            for reference in (True, False):
                for holes in (False, True):
                    holding, clamped, _ = check_case(p, random_case(rng, M, reference, holes), 0.05, kernel.agent_tick)
                    seen_holding += holding
                    seen_clamped += clamped
    assert seen_holding >= 4  # M = 1 without the reference slot: no neighbours
    if variant == "thesis":
        assert seen_clamped > 0  # the final clamp was exercised


def random_bodies(rng: np.random.Generator, K: int) -> tuple[np.ndarray, np.ndarray]:
    """K sensed bodies 0.9-4 m away (own frame), many close enough to cut the command."""
    ang = rng.uniform(-np.pi, np.pi, K)
    return rng.uniform(0.9, 4.0, K) * np.exp(1j * ang), rng.uniform(-np.pi, np.pi, K)


def test_agent_tick_with_the_safety_filter_matches_numpy_chain(params) -> None:
    """The filter inside the compiled tick (filter_one, jitted) against agent_update's batched filter:
    command, status, and the observer's state, which must integrate the filtered v (both)."""
    guard = SafetyParams(enabled=True, radius_m=0.4, margin_m=0.05, range_m=6.0)
    statuses = set()
    for seed in range(6):
        rng = np.random.default_rng([seed, 13])
        for K in (0, 1, 3, 6):
            for M, reference in ((1, False), (3, True), (5, False)):
                _, _, status = check_case(params, random_case(rng, M, reference, False), 0.05, kernel.agent_tick, guard,
                                          random_bodies(rng, K))
                statuses.add(status)
    assert {NOMINAL, MODIFIED} <= statuses  # both branches ran (INFEASIBLE and the tie-break: tests/core/test_safety.py)


def test_agent_tick_with_the_filter_memory_matches_numpy_chain(params) -> None:
    """The committed detour (S9) inside the compiled tick (filter_step, jitted) against agent_update's
    batched filter: from random memories (some committed, some about to commit) both give the same
    command, status and new memory."""
    guard = SafetyParams(enabled=True, radius_m=0.4, margin_m=0.05, range_m=6.0, commit_s=2.0, commit_window_s=0.2,
                         formation_frame=True, deadlock_cone_rad=0.5, commit_side_rad=0.3)
    gated = dataclasses.replace(guard, stuck_rate_m_s=0.05, stuck_window_s=0.2)  # and behind the stuck gate (S11)
    committed = triggered = 0
    for seed in range(8):
        rng = np.random.default_rng([seed, 9])
        for K in (1, 3, 6):
            for M, reference in ((3, True), (5, False)):
                memory = np.array([rng.uniform(0.0, 1.0), rng.uniform(0.0, 2.0) if rng.random() < 0.5 else 0.0,
                                   rng.choice([0.0, 1.0, -1.0]), rng.uniform(0.0, 1.0), rng.uniform(0.0, 3.0), rng.choice([0.0, 1.0])])
                bodies = random_bodies(rng, K)
                case = random_case(rng, M, reference, False)
                check_case(params, case, 0.05, kernel.agent_tick, gated, bodies, memory)
                _, _, status = check_case(params, case, 0.05, kernel.agent_tick, guard, bodies, memory)
                u = numpy_tick(params, *case, 0.05, guard=guard, bodies=bodies, memory=memory)[2]
                committed += memory[MEM_COMMIT] > 0.0 and status == DEADLOCK_BREAK
                triggered += memory[MEM_COMMIT] == 0.0 and u.safety_memory[0, MEM_COMMIT] == guard.commit_s
    assert committed > 0 and triggered > 0  # both branches of (S9) ran


def test_agent_tick_with_the_settled_gate_matches_numpy_chain(params) -> None:
    """(S12) inside the compiled tick (filter_step gets each body's |ê_j|) against agent_update's batched
    filter (SafetyInput.nbr_err): the same command, status and memory, with the stuck gate (S11) or alone,
    and the gate changed commands or memories against the same filter without it."""
    base = SafetyParams(enabled=True, radius_m=0.4, margin_m=0.05, range_m=6.0, commit_s=2.0, commit_window_s=0.2,
                        formation_frame=True, deadlock_cone_rad=0.5, commit_side_rad=0.3, stuck_rate_m_s=0.05, stuck_window_s=0.2)
    changed = 0
    for guard in (dataclasses.replace(base, settled_error_m=0.3), dataclasses.replace(base, stuck_rate_m_s=0.0, settled_error_m=0.3)):
        off = dataclasses.replace(guard, settled_error_m=0.0)
        for seed in range(20):
            rng = np.random.default_rng([seed, 21])
            for K in (1, 3, 6):
                for M, reference in ((3, True), (5, False)):
                    memory = np.array([rng.uniform(0.0, 1.0), 0.0, 0.0, 0.0, rng.uniform(0.0, 3.0), rng.choice([0.0, 1.0])])
                    bodies = random_bodies(rng, K)
                    nbr_err = np.where(rng.random(K) < 0.2, np.inf, rng.uniform(0.0, 0.6, K))
                    case = random_case(rng, M, reference, False)
                    check_case(params, case, 0.05, kernel.agent_tick, guard, bodies, memory, nbr_err)
                    on = numpy_tick(params, *case, 0.05, guard=guard, bodies=bodies, memory=memory, nbr_err=nbr_err)[2]
                    without = numpy_tick(params, *case, 0.05, guard=off, bodies=bodies, memory=memory)[2]
                    changed += (abs(on.v[0] - without.v[0]) + abs(on.omega[0] - without.omega[0]) > 1e-9
                                or not np.array_equal(on.safety_memory, without.safety_memory))
    assert changed > 10  # measured: 18 of 480 ticks (few random bodies are in contact)


def test_agent_tick_making_room_matches_numpy_chain(params) -> None:
    """(S10) inside the compiled tick (filter_step gets |ê| from the state) against agent_update's batched
    filter (|ê| from EstimatorState.e_hat): the same command, status and memory, and the room made moved
    commands (a gate wide enough that every random ê opens it partly)."""
    base = SafetyParams(enabled=True, radius_m=0.4, margin_m=0.05, range_m=6.0, commit_s=2.0, commit_window_s=0.2,
                        formation_frame=True, deadlock_cone_rad=0.5, commit_side_rad=0.5)
    guard = dataclasses.replace(base, yield_speed_m_s=0.3, yield_reach_m=3.0, yield_error_m=50.0, yield_turn_rad=1.2)
    moved = 0
    for seed in range(8):
        rng = np.random.default_rng([seed, 13])
        for K in (1, 3, 6):
            for M, reference in ((3, True), (5, False)):
                bodies = random_bodies(rng, K)
                case = random_case(rng, M, reference, False)
                check_case(params, case, 0.05, kernel.agent_tick, guard, bodies, np.zeros(N_MEMORY))
                with_room = numpy_tick(params, *case, 0.05, guard=guard, bodies=bodies, memory=np.zeros(N_MEMORY))[2]
                without = numpy_tick(params, *case, 0.05, guard=base, bodies=bodies, memory=np.zeros(N_MEMORY))[2]
                moved += abs(with_room.v[0] - without.v[0]) + abs(with_room.omega[0] - without.omega[0]) > 1e-9
    assert moved > 10


def test_the_observer_integrates_the_applied_command(params) -> None:
    """(3.31) with the filter: ê advances by dt (ê̇_free − v u(ψ)) with v the FILTERED command, not the nominal."""
    guard = SafetyParams(enabled=True, radius_m=0.4, margin_m=0.05, range_m=6.0)
    rng = np.random.default_rng(5)
    dt = 0.05
    for _ in range(50):
        rows, O_rel, r_rel, mask, own, state = random_case(rng, 3, True, False)
        bodies = random_bodies(rng, 4)
        free, _, u_free = numpy_tick(params, rows, O_rel, r_rel, mask, own, state, dt)
        on, _, u_on = numpy_tick(params, rows, O_rel, r_rel, mask, own, state, dt, guard=guard, bodies=bodies)
        if int(u_on.safety_status[0]) == NOMINAL:
            continue
        assert u_on.v[0] != u_free.v[0] or u_on.omega[0] != u_free.omega[0]
        u_psi = np.exp(1j * own[2])
        # the only difference of the two observers is the −v u(ψ) term, with each run's applied v
        np.testing.assert_allclose(on.e_hat - free.e_hat, -dt * (u_on.v - u_free.v) * u_psi, rtol=1e-12, atol=1e-12)
        for name in ("c_hat", "z_hat", "v_hat", "psi_hat", "G_hat", "G_hat_dot"):  # the estimators do not see the filter
            assert np.array_equal(getattr(on, name), getattr(free, name)), name
        c_on = kernel.agent_tick(rows, O_rel, r_rel, mask, *own, _flat_state(state), dt, kernel.law_vector(params), True, False,
                                 law_mode(params), np.zeros(3), np.ones(3), 0.0, True, guard.vector(), *bodies, np.zeros(N_MEMORY),
                                 np.full(4, np.inf))
        np.testing.assert_allclose(_state_of_flat(c_on[0], state).e_hat, on.e_hat, rtol=TOL, atol=TOL)
        return
    pytest.fail("no random case was cut by the filter")


def test_agent_tick_as_plain_python(params) -> None:
    rng = np.random.default_rng(11)
    with kernel.pure_python():
        assert not hasattr(kernel.agent_tick, "py_func")
        for p in (params, dataclasses.replace(params, controller="integrator")):
            for M, reference, holes in ((1, False, False), (4, True, True), (6, False, True)):
                check_case(p, random_case(rng, M, reference, holes), 0.05, kernel.agent_tick)
    assert hasattr(kernel.agent_tick, "py_func")


class NullBus:
    def __init__(self) -> None:
        self.out: dict[str, object] = {}

    def publish(self, key: str, message: object) -> None:
        self.out[key] = message


def agents(engine: str, config: str = "rovers5.toml") -> dict[int, AgentProcess]:
    loaded = load(str(CONFIGS / config))
    # no shared epoch: the states fed are dated by their (frozen) arrival, the same for both groups
    return {k: AgentProcess(loaded, AgentOptions(k=k, clock="realtime", engine=engine), NullBus(), Lifecycle())
            for k in range(1, 6)}


def feed_and_tick(group: dict[int, AgentProcess], positions: np.ndarray, now: float) -> None:
    for a in group.values():
        a.publish_state(-1, 0.0)
    states = {k: a.bus.out[a.keys.state(k)] for k, a in group.items()}
    for k, a in group.items():
        rels = tuple(Relative(id=j, r_rel=tuple(map(float, positions[j - 1] - positions[k - 1])), O_rel=0.1 * j,
                              range_m=float(np.linalg.norm(positions[j - 1] - positions[k - 1]))) for j in group if j != k)
        a.accept_sensing(Sensing(agent=k, seq=0, t_s=0.0, step=-1, psi=0.4 * k, v_meas=0.0, omega_meas=0.0, neighbours=rels))
        for j, m in states.items():
            if j != k:
                a.accept_state(m, now_s=now)
    for a in group.values():
        assert a.realtime_step(now, 0.05, 0) == 1


@pytest.mark.parametrize("config", ["rovers5.toml", "sim6_ordered_rotating.toml"])
def test_agent_process_engines_publish_the_same(frozen_clock, config: str) -> None:
    """Both engines, real time: the same publications over three ticks (the clock frozen, so both
    groups move the neighbour rows by the same ages, laws.advance_rows); tracking on a range graph,
    and chapter 4 with random flow splits, flows handed on and weight resets."""
    positions = np.array([[0.0, 2.0], [5.0, -13.0], [-5.0, -13.0], [8.0, -3.0], [-8.0, -3.0]])
    compiled, numpy_ = agents("auto", config), agents("numpy", config)
    assert {a.engine for a in compiled.values()} == {"compiled"} and {a.engine for a in numpy_.values()} == {"numpy"}
    for _ in range(3):  # three ticks, each on the other agents' latest publications
        frozen_clock.t += 0.05
        feed_and_tick(compiled, positions, frozen_clock.t)
        feed_and_tick(numpy_, positions, frozen_clock.t)
    for k in compiled:
        a, b = compiled[k], numpy_[k]
        np.testing.assert_allclose(a.row, b.row, rtol=TOL, atol=TOL)
        for x, y in zip(a.state, b.state, strict=True):
            assert x.shape == y.shape and x.dtype == y.dtype
            np.testing.assert_allclose(x, y, rtol=TOL, atol=TOL)
        ca, cb = a.bus.out[a.keys.cmd(k)], b.bus.out[b.keys.cmd(k)]
        assert ca.holding == cb.holding and ca.reason == cb.reason
        np.testing.assert_allclose([ca.v_m_s, ca.omega_rad_s], [cb.v_m_s, cb.omega_rad_s], rtol=TOL, atol=TOL)
        assert a.counters["ticks"] == b.counters["ticks"] == 3 and a.counters["neighbours"] == b.counters["neighbours"] >= 2
        assert abs(ca.v_m_s) > 0.0
        assert [j for j, _ in a.flows] == [j for j, _ in b.flows]
        np.testing.assert_allclose([f for _, f in a.flows], [f for _, f in b.flows], rtol=TOL, atol=TOL)
        if a.hands_out_flows:
            assert any(f > 0.0 for _, f in a.flows)


def test_engine_choice() -> None:
    rot = load(str(CONFIGS / "sim6_ordered_rotating.toml")).setup.params
    track = load(str(CONFIGS / "sim1_natural_tracking.toml")).setup.params
    assert pick_engine(track, "auto") == "compiled" and pick_engine(track, "numpy") == "numpy"
    assert pick_engine(rot, "auto") == "compiled" and pick_engine(rot, "compiled") == "compiled"
    with pytest.raises(ConfigError, match="engine 'compiled' cannot run this agent") as exc:
        pick_engine(dataclasses.replace(rot, controller="other"), "compiled")
    assert exc.value.field == "$.baseline.controller"
    assert pick_engine(dataclasses.replace(rot, controller="other"), "auto") == "numpy"
    with pytest.raises(ConfigError):
        pick_engine(track, "fast")


def test_runtime_imports_and_falls_back_without_numba() -> None:
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "from swarm.agent.runtime import pick_engine\n"
        "from swarm.errors import ConfigError\n"
        "from swarm.proc.common import load\n"
        f"p = load({str(CONFIGS / 'sim1_natural_tracking.toml')!r}).setup.params\n"
        "assert pick_engine(p, 'auto') == 'numpy'\n"
        "try:\n    pick_engine(p, 'compiled')\nexcept ConfigError as e:\n    print(e)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert "numba is not installed" in proc.stdout


@pytest.mark.parametrize("config", ["rovers5.toml", "sim6_ordered_rotating.toml"])
def test_an_agents_ticks_call_only_signatures_it_loaded_before_going_alive(frozen_clock, monkeypatch, config: str) -> None:
    """Each argument-type signature a tick hands the compiled kernel was loaded by the warm-up of the
    agent's construction (runtime.warm_compiled_tick), in real time (the age-weighted float mask) and in
    lockstep (the bool mask). A signature the warm-up misses is compiled in the first tick, on the
    event loop, by every agent at once: a 40-agent swarm on 2 cores then never started (18 Dec)."""
    real = kernel.agent_tick
    calls = record_signatures(monkeypatch, kernel, "agent_tick")
    positions = np.array([[0.0, 2.0], [5.0, -13.0], [-5.0, -13.0], [8.0, -3.0], [-8.0, -3.0]])
    realtime = agents("auto", config)
    warmed = set(calls)
    assert warmed and {a.engine for a in realtime.values()} == {"compiled"}
    n_warm = len(calls)
    frozen_clock.t += 0.05
    feed_and_tick(realtime, positions, frozen_clock.t)
    ticked = calls[n_warm:]
    assert len(ticked) >= len(realtime)
    assert any(sig[3] == real.typeof_pyval(np.zeros(1)) for sig in ticked)  # real time weighs its slots by age: the float mask
    assert set(ticked) <= warmed, f"signatures compiled in a real-time tick: {set(ticked) - warmed}"
    loaded = load(str(CONFIGS / config))
    n_ticked = len(calls)
    lockstep = {k: AgentProcess(loaded, AgentOptions(k=k, clock="lockstep", engine="auto"), NullBus(), Lifecycle()) for k in range(1, 6)}
    warmed = set(calls[n_ticked:])
    n_warm = len(calls)
    for a in lockstep.values():
        a.publish_state(0, 0.0)
    for k, a in lockstep.items():
        rels = tuple(Relative(id=j, r_rel=tuple(map(float, positions[j - 1] - positions[k - 1])), O_rel=0.1 * j,
                              range_m=float(np.linalg.norm(positions[j - 1] - positions[k - 1]))) for j in lockstep if j != k)
        for j, b in lockstep.items():
            if j != k:
                a.accept_state(b.bus.out[b.keys.state(j)], now_s=frozen_clock.t)
        a.tick(Sensing(agent=k, seq=0, t_s=0.0, step=0, psi=0.4 * k, v_meas=0.0, omega_meas=0.0, neighbours=rels), None, 0, 0, a.dt)
    ticked = calls[n_warm:]
    assert len(ticked) == len(lockstep) and any(sig[3] == real.typeof_pyval(np.zeros(1, bool)) for sig in ticked)
    assert set(ticked) <= warmed, f"signatures compiled in a lockstep tick: {set(ticked) - warmed}"
