"""A lockstep host's step in ONE kernel call (swarm.compiled.laws.agents_tick, AgentHost.tick_batch)
against each agent's own compiled tick: the same floats, states, filter memories and messages.

The kernel is checked bit for bit against n separate agent_tick calls on random padded inputs (every
law variant, the collision filter with its memory and the settled gate, slots and bodies of different
counts per agent); the host against agents ticked one by one on the same sensing, over several steps
and with the filter on. Whole runs (world, reference and host processes against ``swarm sim``) are
tests/processes/test_lockstep.py's."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from agent_helpers import RecordingBus, record_signatures
from test_compiled_tick import CONFIGS, VARIANTS, random_case

from swarm.agent.host import AgentHost
from swarm.agent.runtime import AgentOptions, AgentProcess, _flat_state
from swarm.compiled import laws as kernel
from swarm.compiled.layout import law_mode
from swarm.core.safety import N_MEMORY, SafetyParams
from swarm.proc.common import Lifecycle, load
from swarm.transport.messages import Relative, Sensing


@pytest.fixture(scope="module")
def base_params():
    return load(str(CONFIGS / "sim5_with_saturation.toml")).setup.params


GUARDS = {"off": SafetyParams(), "memory": SafetyParams(enabled=True, commit_s=4.0), "settled": SafetyParams(enabled=True, settled_error_m=0.2)}


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("guard_name", list(GUARDS))
def test_agents_tick_is_agent_tick_of_each_agent(base_params, variant: str, guard_name: str) -> None:
    p = dataclasses.replace(base_params, **VARIANTS[variant])
    g = GUARDS[guard_name]
    rng = np.random.default_rng(7)
    for trial in range(6):
        n = int(rng.integers(1, 6))
        Ms = rng.integers(1, 6, n)
        Ks = rng.integers(0, 4, n) if g.enabled else np.zeros(n, int)
        W, K = int(Ms.max()), int(Ks.max())
        cases = [random_case(rng, int(M), bool(rng.integers(2)), True) for M in Ms]
        rows = rng.normal(size=(n, W, kernel.WIDTH))  # padding of random values: never read
        O_rel, r_rel = rng.normal(size=(n, W)), rng.normal(size=(n, W)) + 1j * rng.normal(size=(n, W))
        mask, flow_in, split = rng.integers(0, 2, (n, W)).astype(bool), rng.uniform(0, 2, (n, W)), rng.uniform(0, 1, (n, W))
        g_rel = rng.normal(scale=1.5, size=(n, K)) + 1j * rng.normal(scale=1.5, size=(n, K))
        g_psi, g_err = rng.uniform(-3, 3, (n, K)), rng.uniform(0.0, 0.5, (n, K))
        memory = rng.uniform(-1, 1, (n, N_MEMORY))
        memory[:, 0] = rng.uniform(0, 3, n)
        own = np.array([c[4] for c in cases])
        state = np.array([_flat_state(c[5]) for c in cases])
        dt, w_draw = rng.uniform(0.005, 0.05, n), rng.uniform(0, 1, n)
        for i, (c, M) in enumerate(zip(cases, Ms, strict=True)):
            rows[i, :M], O_rel[i, :M], r_rel[i, :M], mask[i, :M] = c[0], c[1], c[2], c[3]
        args = (kernel.law_vector(p), bool(p.saturate), p.controller == "integrator", law_mode(p))
        mem_batch = memory.copy()
        got = kernel.agents_tick(rows, Ms.astype(np.intp), O_rel, r_rel, mask, own[:, 0].copy(), own[:, 1].copy(), own[:, 2].copy(),
                                 state, dt, *args, flow_in, split, w_draw, g.enabled, g.vector(), g_rel, Ks.astype(np.intp), g_psi,
                                 mem_batch, g_err)
        for i, (M, k) in enumerate(zip(Ms, Ks, strict=True)):
            mem = memory[i].copy()
            one = kernel.agent_tick(rows[i, :M].copy(), O_rel[i, :M].copy(), r_rel[i, :M].copy(), mask[i, :M].copy(), *own[i], state[i].copy(),
                                    float(dt[i]), *args, flow_in[i, :M].copy(), split[i, :M].copy(), float(w_draw[i]), g.enabled, g.vector(),
                                    g_rel[i, :k].copy(), g_psi[i, :k].copy(), mem, g_err[i, :k].copy())
            where = f"trial {trial} agent {i} (M {M}, K {k})"
            assert got[0][i].tobytes() == one[0].tobytes(), f"state, {where}"
            assert got[1][i].tobytes() == one[1].tobytes(), f"row, {where}"
            assert [got[j][i] for j in (2, 3, 4, 5, 6, 8)] == [one[j] for j in (2, 3, 4, 5, 6, 8)], where
            assert got[7][i, :M].tobytes() == one[7].tobytes(), f"flows, {where}"
            assert mem_batch[i].tobytes() == mem.tobytes(), f"filter memory, {where}"


def _sensing(k: int, step: int, positions: np.ndarray, ids: list[int], safety: bool) -> Sensing:
    rels = tuple(Relative(id=j, r_rel=tuple(map(float, positions[j - 1] - positions[k - 1])), O_rel=0.1 * j,
                          range_m=float(np.linalg.norm(positions[j - 1] - positions[k - 1])),
                          psi_rel_rad=0.2 * j) for j in ids if j != k)
    return Sensing(agent=k, seq=step, t_s=0.01 * step, step=step, psi=0.4 * k, v_meas=0.0, omega_meas=0.0, neighbours=rels, dt_s=0.01,
                   safety=rels if safety else ())


@pytest.mark.parametrize(("config", "overrides"), [("sim1_natural_tracking.toml", []), ("sim6_ordered_rotating.toml", []),
                                                   ("rovers5.toml", ["safety.enabled=true", "safety.radius_m=0.4"])])
def test_a_hosts_batched_step_is_each_agents_own_tick(config: str, overrides: list[str]) -> None:
    """Five agents in one host (tick_batch) and five on their own (AgentProcess.lockstep_tick), fed the
    same sensing and each other's states for 5 steps: the same commands and states, float for float."""
    loaded = load(str(CONFIGS / config), overrides=overrides)
    opts = AgentOptions(k=1, clock="lockstep", engine="compiled")
    host = AgentHost(loaded, [1, 2, 3, 4, 5], opts, RecordingBus(), Lifecycle())
    alone = {k: AgentProcess(loaded, dataclasses.replace(opts, k=k), RecordingBus(), Lifecycle()) for k in range(1, 6)}
    assert host.batch > 1
    rng = np.random.default_rng(3)
    positions = rng.normal(scale=1.2, size=(5, 2))  # close enough for the filter to act and commit (S9)
    safety = loaded.setup.safety.enabled
    for a in [*alone.values(), *host.agents.values()]:
        a.publish_state(0, 0.0)
    for a in host.agents.values():  # as AgentHost.lockstep: the states after the step's CommandBatch
        a.held_states = host.held_states
    for step in range(5):
        for group in (alone, host.agents):  # each other's states of this step, as the router or the host hands them over
            for k, a in group.items():
                for j, b in group.items():
                    if j != k:
                        a.accept_state(b.bus.out[b.keys.state(j)], now_s=0.0)
        sensings = {k: _sensing(k, step, positions, [1, 2, 3, 4, 5], safety) for k in alone}
        for k, a in alone.items():
            a.lockstep_tick(sensings[k], step)
        host.lockstep_step(step, [(host.agents[k], sensings[k], 0.0) for k in host.agents])
        cmds = {c.agent: c for c in host.pending_cmds if c.step == step}  # what the step's CommandBatch carries
        host.pending_cmds.clear()
        assert {a.bus.out[a.keys.state(k)].step for k, a in host.agents.items()} == {step}  # not yet the states of step + 1
        host.publish_held()
        for k, theirs in alone.items():
            mine = host.agents[k]
            assert mine.bus.out[mine.keys.state(k)] == theirs.bus.out[theirs.keys.state(k)], f"state message of {k}, step {step}"
            assert _flat_state(mine.state).tobytes() == _flat_state(theirs.state).tobytes(), f"state of {k}, step {step}"
            assert mine.safety_memory.tobytes() == theirs.safety_memory.tobytes(), f"filter memory of {k}, step {step}"
            alone_cmd = theirs.bus.out[theirs.keys.cmd(k)]
            assert (cmds[k].v_m_s, cmds[k].omega_rad_s, cmds[k].holding, cmds[k].reason) == (
                alone_cmd.v_m_s, alone_cmd.omega_rad_s, alone_cmd.holding, alone_cmd.reason), f"command of {k}, step {step}"
        positions = positions + rng.normal(scale=0.05, size=positions.shape)
    assert host.counters["batched_ticks"] == 25
    if safety:  # the filter acted, and its memory carried something from tick to tick
        for name in ("safety_ticks", "safety_modified"):
            assert sum(a.counters[name] for a in host.agents.values()) == sum(a.counters[name] for a in alone.values()) > 0, name
        assert any(a.safety_memory.any() for a in alone.values())


@pytest.mark.parametrize(("config", "overrides"), [("sim1_natural_tracking.toml", []), ("rovers5.toml", ["safety.enabled=true"])])
def test_a_hosts_batched_step_calls_only_the_signature_it_loaded_before_going_alive(monkeypatch, config: str, overrides: list[str]) -> None:
    """The host loads agents_tick's lockstep signature at its construction (runtime.warm_compiled_tick,
    ``batch``): a signature it missed would compile in the first step, ~10 s on the event loop."""
    calls = record_signatures(monkeypatch, kernel, "agents_tick")
    loaded = load(str(CONFIGS / config), overrides=overrides)
    host = AgentHost(loaded, [1, 2, 3, 4, 5], AgentOptions(k=1, clock="lockstep", engine="compiled"), RecordingBus(), Lifecycle())
    warmed = set(calls)
    assert len(warmed) == 1
    n_warm = len(calls)
    positions = np.random.default_rng(5).normal(scale=1.2, size=(5, 2))
    for a in host.agents.values():
        a.publish_state(0, 0.0)
    host.lockstep_step(0, [(a, _sensing(k, 0, positions, [1, 2, 3, 4, 5], loaded.setup.safety.enabled), 0.0) for k, a in host.agents.items()])
    ticked = calls[n_warm:]
    assert len(ticked) == 1 and set(ticked) <= warmed, f"signatures compiled in a lockstep step: {set(ticked) - warmed}"
