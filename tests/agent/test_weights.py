"""Weighted neighbours (laws.agent_update ``nbr.weight``, beyond the thesis): weights in {0, 1} are the
thesis's mask exactly; fractional weights are continuous (a slot fading to 0 joins the result without
it, an agent whose only data fades slows to the hold); the compiled tick computes what numpy does."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_compiled_tick import CONFIGS, NO_BODIES, OFF, TOL, random_case

from swarm.agent.runtime import _flat_state, _state_of_flat
from swarm.compiled import laws as kernel
from swarm.compiled.layout import law_mode
from swarm.core import laws
from swarm.core.safety import N_MEMORY
from swarm.core.state import EstimatorState, OwnData, euler_advance
from swarm.proc.common import load


@pytest.fixture(scope="module")
def params():
    return load(str(CONFIGS / "sim1_natural_tracking.toml")).setup.params


def numpy_update(p, case, weight):
    rows, O_rel, r_rel, mask, own_vals, state = case
    M = mask.size
    own = OwnData(np.array([own_vals[0]]), np.array([own_vals[1]]), np.array([own_vals[2]]))
    phase = mask[None].copy()
    phase[0, 0] = False
    w = None if weight is None else np.asarray(weight, float)[None]
    view = laws.unpack_neighbours(rows[None], O_rel[None], r_rel[None], mask[None], phase, np.zeros((1, M)), w)
    u = laws.agent_update(p, own, state, view, np.ones((1, M)))
    new = laws.finish_step(p, euler_advance(state, u.deriv, 0.01), None)
    return u, new, laws.pack_published(p, own, new, u)[0]


def compiled_tick(p, case, weight):
    rows, O_rel, r_rel, mask, own, state = case
    m = mask if weight is None else np.asarray(weight, float) * mask
    M = mask.shape[0]
    return kernel.agent_tick(rows, O_rel, r_rel, m, *own, _flat_state(state), 0.01, kernel.law_vector(p), bool(p.saturate),
                             p.controller == "integrator", law_mode(p), np.zeros(M), np.ones(M), 0.0, False, OFF.vector(), *NO_BODIES,
                             np.zeros(N_MEMORY), np.zeros(0))


def same(a, b) -> None:
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(np.asarray(x), np.asarray(y)), (x, y)


def test_weights_in_0_1_are_the_mask_bit_for_bit(params) -> None:
    for seed in range(6):
        rng = np.random.default_rng(seed)
        case = random_case(rng, 5, True, False)
        weight = rng.integers(0, 2, 5).astype(float)
        if not weight.any():
            weight[1] = 1.0
        masked = (*case[:3], case[3] & weight.astype(bool), *case[4:])
        u0, new0, row0 = numpy_update(params, masked, None)
        u1, new1, row1 = numpy_update(params, case, weight)
        same((u0.v, u0.omega, row0), (u1.v, u1.omega, row1))
        same(new0, new1)
        same(compiled_tick(params, masked, None)[:4], compiled_tick(params, case, weight)[:4])


def test_compiled_weights_match_numpy(params) -> None:
    for seed in range(8):
        rng = np.random.default_rng(100 + seed)
        for M in (1, 2, 4, 6):
            case = random_case(rng, M, bool(seed % 2), False)
            weight = rng.uniform(0.0, 1.0, M) * (rng.uniform(size=M) > 0.2)
            u, new_ref, row_ref = numpy_update(params, case, weight)
            new, row, v, om, holding, _, finite, _, _ = compiled_tick(params, case, weight)
            assert finite and holding == bool(u.holding[0])
            np.testing.assert_allclose([v, om], [u.v[0], u.omega[0]], rtol=TOL, atol=TOL)
            np.testing.assert_allclose(row, row_ref, rtol=TOL, atol=TOL)
            for name, a, b in zip(EstimatorState._fields, _state_of_flat(new, case[5]), new_ref, strict=True):
                np.testing.assert_allclose(a, b, rtol=TOL, atol=TOL, err_msg=name)


def test_a_fading_slot_joins_the_result_without_it(params) -> None:
    """Σ w ≥ 1 stays the normalised mean: a slot whose weight goes to 0 leaves continuously."""
    rng = np.random.default_rng(7)
    case = random_case(rng, 4, True, False)
    without = numpy_update(params, case, [1.0, 1.0, 1.0, 0.0])
    for eps in (1e-3, 1e-6, 1e-9):
        near = numpy_update(params, case, [1.0, 1.0, 1.0, eps])
        for a, b in zip(near[1], without[1], strict=True):
            np.testing.assert_allclose(a, b, atol=50 * eps)
        np.testing.assert_allclose([near[0].v, near[0].omega], [without[0].v, without[0].omega], atol=50 * eps)


def test_an_agent_whose_only_data_fades_slows_to_the_hold(params) -> None:
    """One slot of weight w < 1: rates and command scale by w, so w → 0 meets the hold (v = ω = 0,
    frozen estimates) continuously; a count would jump from the full law to the hold."""
    p = dataclasses.replace(params, intervals=dataclasses.replace(params.intervals, v_lo=-5.0, v_hi=5.0, omega_lo=-5.0, omega_hi=5.0))
    rng = np.random.default_rng(3)
    case = random_case(rng, 2, False, False)  # slot 0 (reference) off, one neighbour
    state = case[5]
    full = numpy_update(p, case, [0.0, 1.0])[0]
    for w in (0.5, 0.1, 1e-4):
        u = numpy_update(p, case, [0.0, w])[0]
        assert not u.holding[0]
        np.testing.assert_allclose(u.deriv.v_hat, w * full.deriv.v_hat, rtol=1e-12)
        np.testing.assert_allclose(u.deriv.psi_hat, w * full.deriv.psi_hat, rtol=1e-12)
        np.testing.assert_allclose(u.deriv.G_hat_dot, w * full.deriv.G_hat_dot, rtol=1e-12)
        assert abs(u.v[0]) <= w * abs(full.v[0]) * (1 + 1e-12) + 1e-15  # the command fades (inside the box)
        assert abs(u.omega[0]) <= w * max(abs(full.omega[0]), 5.0) + 1e-15
    hold = numpy_update(p, case, [0.0, 0.0])[0]
    assert hold.holding[0] and hold.v[0] == 0.0 and hold.omega[0] == 0.0
    tiny = numpy_update(p, case, [0.0, 1e-9])[0]
    assert abs(tiny.v[0]) < 1e-8 and abs(tiny.deriv.v_hat[0]) < 1e-7
    assert np.isfinite(state.v_hat).all()


def test_faded_command_stays_in_the_box(params) -> None:
    p = dataclasses.replace(params, intervals=dataclasses.replace(params.intervals, v_lo=-0.3, v_hi=0.3, omega_lo=-0.2, omega_hi=0.2))
    rng = np.random.default_rng(5)
    for _ in range(50):
        case = random_case(rng, 3, False, False)
        w = rng.uniform(0, 0.5, 3)
        u = numpy_update(p, case, w)[0]
        c = compiled_tick(p, case, w)
        for v, om in ((u.v[0], u.omega[0]), (c[2], c[3])):
            assert -0.3 <= v <= 0.3 and -0.2 <= om <= 0.2
