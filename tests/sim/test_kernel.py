"""The compiled engine (swarm/sim/kernel.py) against the numpy laws of swarm/core: the same SimRecord
on short runs of every thesis scenario (tracking and rotating, the baselines, sensing noise, both
discretisations), on range graphs (with an agent that holds), on seed batches, and with the kernel
run as plain Python; what it refuses, and the CLI flag."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest
from sim_helpers import CONFIGS, ROOT, load

from swarm.compiled import laws as compiled_laws
from swarm.config import Scenario, build_setup
from swarm.errors import ConfigError
from swarm.sim import kernel
from swarm.sim.simulator import SimRecord, Simulator, compiled_unsupported

FLOAT_FIELDS = ("t", "r", "psi", "v", "omega", "theta_hat", "w", "r0", "psi0", "psi_c", "G0", "v_extreme", "omega_extreme", "pair_min_m",
                "pair_min_t_s")
EXACT_FIELDS = ("holding", "clamped", "n_neighbours", "safety_counts", "pair_min_pair")
RTOL = 1e-9


def run(sc: Scenario, engine: str, duration_s: float | None = None, seeds: list[int] | None = None, progress=None) -> SimRecord:
    setup, _ = build_setup(sc, seeds=seeds, duration_s=duration_s, engine=engine)
    sim = Simulator(setup)
    assert sim.engine == engine
    return sim.run(progress)


def assert_same_record(a: SimRecord, b: SimRecord) -> float:
    """Every field of two records agrees: floats to RTOL of the field's scale, flags and counts exactly.
    Returns the largest relative difference seen."""
    worst = 0.0
    for name in FLOAT_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, (name, x.shape, y.shape)
        assert np.all(np.isfinite(x)), name
        scale = max(1.0, float(np.abs(y).max()))
        diff = float(np.abs(x - y).max()) / scale
        assert diff <= RTOL, f"{name}: max difference {diff:.3e} of scale {scale:.3g}"
        worst = max(worst, diff)
    for name in EXACT_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.dtype == y.dtype, name
        assert np.array_equal(x, y), f"{name}: {int((x != y).sum())} entries differ"
    assert a.clamped_steps == b.clamped_steps
    return worst


def compare(sc: Scenario, duration_s: float, seeds: list[int] | None = None) -> tuple[SimRecord, SimRecord]:
    compiled = run(sc, "compiled", duration_s, seeds)
    reference = run(sc, "numpy", duration_s, seeds)
    worst = assert_same_record(compiled, reference)
    print(f"{sc.scenario}: {compiled.t.size} records, largest relative difference {worst:.2e}")
    return compiled, reference


TRACKING = [
    ("sim1_natural_tracking.toml", ()),
    ("sim2_fixed_orientation.toml", ()),
    ("sim3_predefined_orientation.toml", ()),
    ("sim4_affine.toml", ()),
    ("sim5_with_saturation.toml", ()),
    ("sim5_no_saturation.toml", ()),
    # Sim VIII's integrator baseline on a tracking scenario (Sim VIII itself is rotating: numpy only)
    ("sim4_affine.toml", ("baseline.controller='integrator'", "baseline.saturate=false")),
    # graph switches and recordings off each other's ticks, the last tick not a recording
    ("sim1_natural_tracking.toml", ("graph.period_s=3.337", "record_dt_s=0.07")),
    ("rovers5.toml", ()),
]
NOISE = ("sensing.noise_pos_m=0.05", "sensing.noise_angle_rad=0.02")
ROTATING = [
    ("sim6_ordered_rotating.toml", ()),
    ("sim7_set1.toml", ()),
    ("sim7_set2.toml", ()),
    ("sim8_ours.toml", ()),
    ("sim8_integrator_baseline.toml", ()),
    ("fig4_3_trap.toml", ()),
    ("sim6_ordered_rotating.toml", ("order.flow_split='equal'",)),
    ("sim6_ordered_rotating.toml", ("baseline.flow_exchange=false",)),
    ("sim6_ordered_rotating.toml", ("order.split_period_s=0.37", "graph.period_s=2.9")),
    ("sim6_ordered_rotating.toml", NOISE),
    ("sim1_natural_tracking.toml", NOISE),
]
EXACT = [  # the joint RK4 of the validation path (numpy: ~1 s per simulated second)
    ("sim1_natural_tracking.toml", ("discretisation='exact'",)),
    ("sim4_affine.toml", ("discretisation='exact'", "baseline.controller='integrator'", "baseline.saturate=false")),
    ("sim6_ordered_rotating.toml", ("discretisation='exact'",)),
    ("sim8_integrator_baseline.toml", ("discretisation='exact'",)),
    ("sim6_ordered_rotating.toml", ("discretisation='exact'", *NOISE)),
]
CASES = [(n, o, 12.0) for n, o in TRACKING + ROTATING] + [(n, o, 2.0) for n, o in EXACT]


@pytest.mark.parametrize(("name", "overrides", "duration"), CASES, ids=[f"{n}{'+' if o else ''}{'|'.join(o)}" for n, o, _ in CASES])
def test_compiled_matches_numpy(name: str, overrides: tuple[str, ...], duration: float) -> None:
    sc = load(name, overrides)
    _, reference = compare(sc, duration)
    # the runs did something: the agents moved and (saturated designs) the commands are non-trivial
    assert float(np.abs(reference.r[-1] - reference.r[0]).max()) > (1.0 if duration > 5 else 0.1)
    assert float(np.abs(reference.v).max()) > 0.1
    if sc.mode == "rotating":  # the order estimator moved, and with the flow exchange the weights did
        assert float(np.abs(np.diff(reference.theta_hat, axis=0)).max()) > 0.0
        if sc.baseline.flow_exchange:
            assert float(np.abs(reference.w[-1] - reference.w[0]).max()) > 1e-3
        else:
            assert np.array_equal(reference.w[-1], reference.w[0])


def test_noise_changes_the_run_and_is_the_same_in_any_batch() -> None:
    """Sensing noise is drawn per (seed, agent, tick, neighbour), counter-based: seeds 4 and 5 batched
    together see exactly the noise each sees alone; the noise-free run differs."""
    sc = load("sim6_ordered_rotating.toml", NOISE)
    both = run(sc, "numpy", 3.0, [4, 5])
    alone = run(sc, "numpy", 3.0, [5])
    assert np.array_equal(both.r[:, 1], alone.r[:, 0])
    quiet = run(load("sim6_ordered_rotating.toml"), "numpy", 3.0, [5])
    assert float(np.abs(quiet.r - alone.r).max()) > 1e-3


def test_unsaturated_and_saturated_differ_in_the_compiled_engine() -> None:
    """``saturate`` reaches the kernel: the Sim V baseline leaves the bounds where (3.19) does not."""
    sat = run(load("sim5_with_saturation.toml"), "compiled", 12.0)
    free = run(load("sim5_no_saturation.toml"), "compiled", 12.0)
    assert float(np.abs(free.v_extreme).max()) > float(np.abs(sat.v_extreme).max()) + 0.1


def test_seed_batch_matches_numpy() -> None:
    compiled, _ = compare(load("sim1_natural_tracking.toml"), 8.0, seeds=[3, 4, 5])
    assert compiled.r.shape[1] == 3
    assert not np.allclose(compiled.r[:, 0], compiled.r[:, 1])  # distinct seeds, distinct runs


def crowd(n: int = 11, duration_s: float = 6.0, dt_s: float = 0.02) -> Scenario:
    """A range graph with up to 8 neighbours (9 slots: numpy's pairwise summation order) and one
    agent far away from everyone and not pinned, which holds for the whole run."""
    phi = [*(2 * np.pi * np.arange(n - 1) / (n - 1)).tolist(), 0.0]
    rng = np.random.default_rng(7)
    pos = np.stack((4.0 * np.cos(phi), 4.0 * np.sin(phi)), -1) + rng.normal(0.0, 0.5, (n, 2))
    pos[-1] = [200.0, 200.0]
    doc = {
        "scenario": "crowd",
        "mode": "tracking",
        "duration_s": duration_s,
        "dt_s": dt_s,
        "pattern": {"d_star": [4.0] * n, "phi_r": phi, "phi_star": phi},
        "reference": {"r0": [0.0, 0.0], "psi0": 0.3, "v0": "0.4", "omega0": "0.02", "G0_scale": "1 + 0.2*sin(0.1*t)"},
        "limits": {"v_max_m_s": 2.0, "omega_max_rad_s": 2.0},
        "graph": {"kind": "range", "r_in_m": 9.0, "r_out_m": 11.0, "max_neighbours": 8, "pinned": [1, 4], "update_every_s": 0.1},
        "initial": {"positions": pos.tolist()},
        "seed": 2,
    }
    return msgspec.convert(doc, type=Scenario, strict=True)


def test_range_graph_with_a_holding_agent_matches_numpy() -> None:
    compiled, reference = compare(crowd(), 6.0, seeds=[2, 9])
    assert int(reference.n_neighbours.max()) == 9  # 8 neighbours + the reference slot: pairwise sums
    far = compiled.holding[:, :, -1]
    assert far.all() and not compiled.holding[:, :, :-1].any()
    assert np.all(compiled.v[:, :, -1] == 0.0) and np.all(compiled.omega[:, :, -1] == 0.0)
    assert np.array_equal(compiled.r[:, :, -1], np.broadcast_to(compiled.r[0, :, -1], compiled.r[:, :, -1].shape))


SAFETY_ON = ("safety.enabled=true", "safety.radius_m=0.4")


@pytest.mark.parametrize(("name", "overrides", "duration"), [
    ("crossing.toml", (), 25.0),  # eight rovers through the centre: cuts and right-hand-rule turns
    ("sim1_natural_tracking.toml", SAFETY_ON, 15.0),
    ("sim4_affine.toml", (*SAFETY_ON, "safety.max_neighbours=2"), 12.0),  # fewer slots than agents in range
    ("sim6_ordered_rotating.toml", (*SAFETY_ON, "safety.radius_m=1.2"), 12.0),  # chapter 4 with the filter
    ("crossing.toml", ("discretisation='exact'",), 8.0),  # the validation path: the filter at every RK4 stage
], ids=["crossing", "sim1", "sim4-k2", "sim6", "crossing-exact"])
def test_compiled_matches_numpy_with_the_safety_filter(name: str, overrides: tuple[str, ...], duration: float) -> None:
    """The filter on: filter_one jitted inside the kernel against safety_filter in agent_update, with the
    same safety neighbours (the K nearest within range, whatever the graph), statuses counted alike."""
    _, reference = compare(load(name, overrides), duration, seeds=[1, 2])
    counts = reference.safety_counts.sum(0)
    assert counts[1] > 0  # the filter changed commands, in both engines alike (compared exactly above)
    if name == "crossing.toml":
        assert counts[3] > 0  # and the right-hand rule fired
    assert np.all(reference.pair_min_m >= 0.8)  # and kept the bodies apart


def test_compiled_matches_numpy_with_the_filter_memory() -> None:
    """The filter's memory (S9) carried from tick to tick in the kernel (``g_mem``, filter_step jitted)
    and in the numpy loop (SafetyInput.memory, safety_filter): the same runs, and the memory changed them."""
    sc = load("crossing.toml", ("safety.commit_s=3", "safety.commit_window_s=0.5"))
    compiled, reference = compare(sc, 25.0, seeds=[1, 2])
    plain = run(load("crossing.toml"), "compiled", 25.0, [1, 2])
    assert np.abs(plain.r - compiled.r).max() > 0.1  # the detours moved the rovers
    assert np.all(reference.pair_min_m >= 0.8)


def test_compiled_matches_numpy_making_room() -> None:
    """(S10) in the kernel (filter_step with |ê_k| of the state, the pressed mean in ``g_mem``) and in the
    numpy loop (safety_filter with |EstimatorState.e_hat|): the same runs, and the room made changed them."""
    room = ("safety.commit_s=3", "safety.commit_window_s=0.5", "safety.yield_speed_m_s=0.3", "safety.yield_reach_m=0.6",
            "safety.yield_error_m=1.0", "safety.yield_turn_rad=1.2", "safety.yield_window_s=0.5")
    compiled, reference = compare(load("crossing.toml", room), 25.0, seeds=[1, 2])
    plain = run(load("crossing.toml", room[:2]), "compiled", 25.0, [1, 2])
    assert np.abs(plain.r - compiled.r).max() > 0.01  # the room made moved the rovers (measured: 4.1 cm at most in 25 s)
    assert np.all(reference.pair_min_m >= 0.8)


def test_compiled_matches_numpy_with_the_stuck_gate() -> None:
    """(S11) in the kernel (filter_step with |ê_k| of the state, the previous |ê_k| and the stuck mean in
    ``g_mem``) and in the numpy loop: the same runs with the cone and the commitment behind the gate, and
    the gate changed them (it kept both off on the crossing's agents while they closed on their slots)."""
    memory = ("safety.formation_frame=true", "safety.deadlock_cone_rad=0.5", "safety.commit_s=3", "safety.commit_window_s=0.5")
    compiled, reference = compare(load("crossing.toml", (*memory, "safety.stuck_rate_m_s=0.05", "safety.stuck_window_s=1")),
                                  25.0, seeds=[1, 2])
    ungated = run(load("crossing.toml", memory), "compiled", 25.0, [1, 2])
    assert np.abs(ungated.r - compiled.r).max() > 0.01
    assert np.all(reference.pair_min_m >= 0.8)


@pytest.mark.parametrize("stuck", [True, False], ids=["or-stuck", "settled-only"])
def test_compiled_matches_numpy_with_the_settled_gate(stuck: bool) -> None:
    """(S12) in the kernel (each sensed agent's |ê_j| from its row in ``pub`` when it is a graph neighbour
    this tick, +inf otherwise) and in the numpy loop (swarm.sim.simulator.guard_row_errors): the same runs,
    and the gate changed them against the same filter without it."""
    memory = ("safety.formation_frame=true", "safety.deadlock_cone_rad=0.5", "safety.commit_s=3", "safety.commit_window_s=0.5",
              *(("safety.stuck_rate_m_s=0.05", "safety.stuck_window_s=1") if stuck else ()))
    compiled, reference = compare(load("crossing.toml", (*memory, "safety.settled_error_m=1.5")), 25.0, seeds=[1, 2])
    ungated = run(load("crossing.toml", memory), "compiled", 25.0, [1, 2])
    assert np.abs(ungated.r - compiled.r).max() > 0.01
    assert np.all(reference.pair_min_m >= 0.8)


@pytest.mark.parametrize("engine", ["compiled", "numpy"])
def test_a_settled_gate_that_never_opens_changes_nothing(engine: str) -> None:
    """(S11) or (S12) with an e_set that no |ê_j| is below (1e-12 m) is (S11) alone, bit for bit: the rows'
    |ê_j| reach the filter without touching anything else."""
    memory = ("safety.formation_frame=true", "safety.deadlock_cone_rad=0.5", "safety.commit_s=3", "safety.commit_window_s=0.5",
              "safety.stuck_rate_m_s=0.05", "safety.stuck_window_s=1")
    a = run(load("crossing.toml", memory), engine, 25.0, [1, 2])
    b = run(load("crossing.toml", (*memory, "safety.settled_error_m=1e-12")), engine, 25.0, [1, 2])
    for name in (*FLOAT_FIELDS, *EXACT_FIELDS):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.safety_counts[:, 3].sum() > 0  # the cone or the commitment fired, behind (S11)


def test_range_graph_crowd_with_the_safety_filter_matches_numpy() -> None:
    """Eleven agents on a 4 m ring (the crowd): up to 10 others within range, the K = 3 nearest taken."""
    sc = msgspec.structs.replace(crowd(), safety=msgspec.convert({"enabled": True, "max_neighbours": 3, "range_m": 6.0},
                                                                type=type(crowd().safety)))
    _, reference = compare(sc, 6.0, seeds=[2, 9])
    assert reference.safety_counts.sum(0)[1] > 0


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # SplitMix64 wraps on purpose (numpy scalars warn)
def test_kernel_as_plain_python_matches_numpy() -> None:
    """The kernel's Python originals (``py_func``), no JIT: the law code itself against swarm/core."""
    cases = [(load("sim1_natural_tracking.toml"), 0.6, None), (crowd(duration_s=0.3), 0.3, None),
             (load("sim6_ordered_rotating.toml", NOISE), 0.3, None), (load("sim1_natural_tracking.toml", ("discretisation='exact'",)), 0.05, None),
             (load("sim8_ours.toml", ("discretisation='exact'",)), 0.05, None),
             (load("crossing.toml"), 0.5, None)]
    for sc, duration, seeds in cases:
        reference = run(sc, "numpy", duration, seeds)
        with kernel.pure_python():
            assert not hasattr(kernel.run_block, "py_func")  # really the Python function now
            compiled = run(sc, "compiled", duration, seeds)
        assert hasattr(kernel.run_block, "py_func")
        assert_same_record(compiled, reference)


def test_progress_calls_are_the_same() -> None:
    sc = load("sim1_natural_tracking.toml", ("record_dt_s=0.07",))
    seen: dict[str, list[float]] = {"compiled": [], "numpy": []}
    for engine, calls in seen.items():
        run(sc, engine, 3.0, progress=calls.append)
    assert seen["compiled"] == seen["numpy"] and seen["numpy"][-1] == 1.0 and len(seen["numpy"]) > 100


def test_kernel_sums_in_numpys_order() -> None:
    rng = np.random.default_rng(0)
    for m in range(1, 40):
        x = rng.normal(size=m) * 10.0 ** rng.uniform(-8, 8, m)
        z = (rng.normal(size=m) + 1j * rng.normal(size=m)) * 10.0 ** rng.uniform(-8, 8, m)
        for fn in (compiled_laws._sum_real, compiled_laws._sum_real.py_func):
            assert fn(x, m) == x.sum(), m
        for fn in (compiled_laws._sum_complex, compiled_laws._sum_complex.py_func):
            assert fn(z, m) == z.sum(), m


def test_record_command_writes_the_tick_its_recording_extremes_and_counts_clamps() -> None:
    # both kernels record a tick's command through this one function; the thesis runs never clamp,
    # so its clamp count is checked here directly (compiled and as Python)
    for fn in (kernel.record_command, kernel.record_command.py_func):
        cmd = np.zeros((2, 1, 2))
        flags = np.zeros((2, 1, 2), dtype=bool)
        extremes = np.zeros((4, 1, 2))
        rec_cmd = np.zeros((3, 2, 1, 2))
        rec_flags = np.zeros((3, 2, 1, 2), dtype=bool)
        assert fn(cmd, flags, extremes, rec_cmd, rec_flags, 0, 1, 2, 0.5, -0.25, False, True) == 1
        assert cmd[:, 0, 1].tolist() == [0.5, -0.25] and flags[:, 0, 1].tolist() == [False, True]
        assert rec_cmd[2, :, 0, 1].tolist() == [0.5, -0.25] and rec_flags[2, :, 0, 1].tolist() == [False, True]
        assert fn(cmd, flags, extremes, rec_cmd, rec_flags, 0, 1, -1, -0.75, 0.125, True, False) == 0  # a tick not recorded
        assert cmd[:, 0, 1].tolist() == [-0.75, 0.125] and flags[:, 0, 1].tolist() == [True, False]
        assert rec_cmd[2, :, 0, 1].tolist() == [0.5, -0.25] and rec_flags[2, :, 0, 1].tolist() == [False, True]
        assert not rec_cmd[:2].any() and not rec_flags[:2].any()
        assert extremes[:, 0, 1].tolist() == [-0.75, 0.5, -0.25, 0.125]
        assert not cmd[:, 0, 0].any() and not flags[:, 0, 0].any() and not extremes[:, 0, 0].any()  # agent 0 untouched


@pytest.mark.parametrize(("name", "overrides", "_d"), CASES[:: 3], ids=[f"{n}{'+' if o else ''}{'|'.join(o)}" for n, o, _ in CASES[:: 3]])
def test_auto_picks_compiled_everywhere(name: str, overrides: tuple[str, ...], _d: float) -> None:
    setup, _ = build_setup(load(name, overrides), duration_s=1.0)
    assert compiled_unsupported(setup) is None
    assert setup.engine == "auto" and Simulator(setup).engine == "compiled"


def test_compiled_refuses_a_controller_it_does_not_have() -> None:
    setup, _ = build_setup(load("sim1_natural_tracking.toml"), duration_s=1.0, engine="compiled")
    odd = dataclasses.replace(setup, params=dataclasses.replace(setup.params, controller="other"))
    with pytest.raises(ConfigError, match="engine 'compiled' cannot run this scenario") as exc:
        Simulator(odd)
    assert exc.value.field == "$.baseline.controller"
    assert Simulator(dataclasses.replace(odd, engine="auto")).engine == "numpy"


def test_engine_field_is_validated() -> None:
    with pytest.raises(ConfigError) as exc:
        load("sim1_natural_tracking.toml", ("engine='fast'",))
    assert exc.value.field == "$.engine"
    sc = load("sim1_natural_tracking.toml", ("engine='numpy'",))
    setup, _ = build_setup(sc, duration_s=1.0)
    assert Simulator(setup).engine == "numpy"


_ENTRY = Path(sys.executable).parent / "swarm"
SWARM = [str(_ENTRY)] if _ENTRY.exists() else [sys.executable, "-m", "swarm.cli"]


def swarm(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*SWARM, *args], capture_output=True, text=True, cwd=ROOT, timeout=300)


def test_cli_engine_flag(tmp_path: Path) -> None:
    sim1 = str(CONFIGS / "sim1_natural_tracking.toml")
    finals = {}
    for engine in ("compiled", "numpy"):
        proc = swarm("sim", sim1, "--engine", engine, "--duration", "3", "--no-plots", "--json", "--out", str(tmp_path / engine))
        assert proc.returncode == 0, proc.stderr
        summary = json.loads(proc.stdout)
        assert summary["engine"] == engine
        finals[engine] = summary["final_error_m"]
    assert finals["compiled"] == pytest.approx(finals["numpy"], rel=1e-9)
    rot = {}
    for engine in ("compiled", "numpy"):
        proc = swarm("sim", str(CONFIGS / "sim6_ordered_rotating.toml"), "--engine", engine, "--duration", "2", "--no-plots", "--json",
                     "--out", str(tmp_path / f"rot-{engine}"))
        assert proc.returncode == 0, proc.stderr
        rot[engine] = json.loads(proc.stdout)
    assert rot["compiled"]["engine"] == "compiled" and rot["numpy"]["engine"] == "numpy"
    assert rot["compiled"]["final_error_m"] == pytest.approx(rot["numpy"]["final_error_m"], rel=1e-9)
