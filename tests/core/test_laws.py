"""The whole agent update: frame invariance (Remark 3.5), holding, bounds, and the Jacobi map."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.core import coupling, laws
from swarm.core import geometry as g
from swarm.core.state import EstimatorState, Intervals, LawParams, OwnData
from swarm.sim.simulator import state_to_local

IV = Intervals(-2, 2, -2, 2, -0.15, 0.12, -0.83, 0.83, 1.17, 0.6)


def random_world(rng, n):
    G = rng.normal(size=(n, 2, 2)) * 0.2 + np.eye(2)
    return EstimatorState(
        c_hat=np.exp(1j * rng.uniform(-3, 3, n)),
        z_hat=rng.normal(size=n) + 1j * rng.normal(size=n),
        v_hat=rng.uniform(0, 1, n),
        psi_hat=rng.uniform(-3, 3, n),
        G_hat=g.mat(G),
        G_hat_dot=g.mat(rng.normal(size=(n, 2, 2)) * 0.05),
        e_hat=rng.normal(size=n) * 3 + 1j * rng.normal(size=n) * 3,
        theta_hat=rng.uniform(-3, 3, n),
        varpi_hat=rng.normal(size=n) * 0.1,
        w=rng.uniform(1, 5, n),
    )


def one_update(mode, O, seed=0):
    """Agent 0 of 4 agents (+ reference) with every estimate in its own frame given orientations O (4,)."""
    rng = np.random.default_rng(seed)
    n = 4
    world = random_world(rng, n)
    r = rng.normal(size=n) * 5 + 1j * rng.normal(size=n) * 5
    psi = rng.uniform(-3, 3, n)
    d = rng.uniform(3, 6, n)
    phi = rng.uniform(-3, 3, n)
    derivs = (
        rng.normal(size=n) + 1j * rng.normal(size=n),
        rng.normal(size=n),
        rng.normal(size=n),
        g.mat(rng.normal(size=(n, 2, 2))),
    )
    p = LawParams(mode=mode, intervals=IV)
    local = state_to_local(world, O)
    own_all = OwnData(d_star=d, phi_star=phi, psi=psi - O)
    # derivatives are frame quantities too: ẑ̇ rotates, Ĝ̈ conjugates, scalars do not
    d_local = (np.exp(-1j * O) * derivs[0], derivs[1], derivs[2], g.conjugate(-O, derivs[3]))
    rows = laws.pack_rows(p, own_all, local, *d_local)
    ref_row = np.zeros(laws.WIDTH)  # reference slot, world frame: c0 = u(0.4), v0 = 0.5, ψ0 = 0.4, G0 = 1.1 I
    ref_row[2], ref_row[4] = 0.5, 0.4
    ref_row[laws.VEC_BLOCK].view(complex)[0] = np.exp(0.4j)
    ref_row[laws.MAT_BLOCK].view(complex)[0] = 1.1
    k, nb = 0, [1, 3]
    r0 = 2.0 + 1.0j
    table = np.vstack([ref_row, rows[nb]])
    O_rel = np.array([O[k] - 0.0, O[k] - O[1], O[k] - O[3]])
    r_rel = np.exp(-1j * O[k]) * (np.array([r0, r[1], r[3]]) - r[k])
    mask = np.array([True, True, True])
    pm = np.array([False, True, True])
    view = laws.unpack_neighbours(table, O_rel, r_rel, mask, pm, np.array([0.0, 0.3, 0.1]))
    s_k = EstimatorState(*(x[k] for x in local))
    own = OwnData(d_star=np.array(d[k]), phi_star=np.array(phi[k]), psi=np.array(psi[k] - O[k]))
    return laws.agent_update(p, own, s_k, view, np.array([1.0, 0.5, 0.7])), O[k]


@pytest.mark.parametrize("mode", ["tracking", "rotating"])
def test_frame_invariance_of_one_update(mode):
    """Remark 3.5: the command is the same in any frames, and derivatives transform as their quantities."""
    base, _ = one_update(mode, np.zeros(4))
    rng = np.random.default_rng(42)
    for _ in range(5):
        O = rng.uniform(-np.pi, np.pi, 4)
        u, Ok = one_update(mode, O)
        assert u.v == pytest.approx(base.v, abs=1e-10)
        assert u.omega == pytest.approx(base.omega, abs=1e-10)
        assert np.exp(1j * Ok) * u.deriv.e_hat == pytest.approx(base.deriv.e_hat, abs=1e-9)
        assert u.deriv.v_hat == pytest.approx(base.deriv.v_hat, abs=1e-10)
        assert u.deriv.varpi_hat == pytest.approx(base.deriv.varpi_hat, abs=1e-10)
        np.testing.assert_allclose(g.real_mat(g.conjugate(Ok, u.deriv.G_hat_dot)), g.real_mat(base.deriv.G_hat_dot), atol=1e-9)


def test_no_neighbours_holds():
    p = LawParams(intervals=IV)
    s = random_world(np.random.default_rng(3), 1)
    s = EstimatorState(*(x[0] for x in s))
    empty = laws.unpack_neighbours(
        np.zeros((1, laws.WIDTH)), np.zeros(1), np.zeros(1, complex), np.array([False]), np.array([False]), np.zeros(1)
    )
    u = laws.agent_update(p, OwnData(np.array(4.0), np.array(0.3), np.array(0.1)), s, empty, np.ones(1))
    assert u.holding and u.v == 0.0 and u.omega == 0.0
    assert all(np.all(d == 0) for d in u.deriv)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10**6), mode=st.sampled_from(["tracking", "rotating"]))
def test_random_states_give_commands_inside_bounds(seed, mode):
    """For random states and neighbour data the controller's output is inside [v−, v+] × [ω−, ω+]."""
    u, _ = one_update(mode, np.random.default_rng(seed).uniform(-3, 3, 4), seed=seed)
    assert not u.clamped
    assert IV.v_lo <= u.v <= IV.v_hi and IV.omega_lo <= u.omega <= IV.omega_hi


def test_jacobi_iteration_converges_to_the_exact_solve():
    """ARCHITECTURE §1: the across-ticks iteration x ← P x + g has the exact solve as its fixed point."""
    rng = np.random.default_rng(5)
    # Simulation I's graph 1 (directed ring, agent 1 pinned); slot 0 = reference
    nbr = np.array([[[0, 5], [0, 1], [0, 2], [0, 3], [0, 4]]])
    mask = np.array([[[True, True], [False, True], [False, True], [False, True], [False, True]]])
    weight = np.where(mask, 1.0 / mask.sum(-1, keepdims=True), 0.0)
    weight[..., 0] = 0.0
    factor = np.exp(1j * rng.uniform(-3, 3, nbr.shape))
    gvec = rng.normal(size=(1, 5)) + 1j * rng.normal(size=(1, 5))
    exact = coupling.solve_coupled(nbr, weight, factor, gvec)
    x = np.zeros_like(gvec)
    for _ in range(200):
        x = (weight * factor * np.concatenate([np.zeros((1, 1)), x], 1)[0][nbr]).sum(-1) + gvec
    np.testing.assert_allclose(x, exact, atol=1e-10)


def test_advance_rows_moves_rows_along_their_published_derivatives():
    """laws.advance_rows: exact for estimates moving as the published derivatives say (ẑ, v̂, ψ̂
    linearly, Ĝ quadratically), the identity at s = 0, and the same before or after the frame
    rotation of unpack_neighbours (it is linear in the row)."""
    rng = np.random.default_rng(3)
    n = 3
    s = random_world(rng, n)
    p = LawParams(mode="tracking", intervals=IV)
    own = OwnData(d_star=rng.uniform(3, 6, n), phi_star=rng.uniform(-3, 3, n), psi=np.zeros(n))
    z_dot, v_dot, psi_dot = rng.normal(size=n) + 1j * rng.normal(size=n), rng.normal(size=n), rng.normal(size=n)
    G_ddot = g.mat(rng.normal(size=(n, 2, 2)))
    rows = laws.pack_rows(p, own, s, z_dot, v_dot, psi_dot, G_ddot)
    before = rows.copy()
    t = np.array([0.03, -0.05, 0.2])
    moved = s._replace(z_hat=s.z_hat + t * z_dot, v_hat=s.v_hat + t * v_dot, psi_hat=s.psi_hat + t * psi_dot,
                       G_hat=s.G_hat + t[:, None] * s.G_hat_dot + 0.5 * t[:, None] ** 2 * G_ddot,
                       G_hat_dot=s.G_hat_dot + t[:, None] * G_ddot)
    out = laws.advance_rows(rows, t)
    np.testing.assert_allclose(out, laws.pack_rows(p, own, moved, z_dot, v_dot, psi_dot, G_ddot), rtol=0, atol=1e-14)
    assert np.array_equal(rows, before)  # a new array
    assert np.array_equal(laws.advance_rows(rows, np.zeros(n)), rows)
    # rotation: O_kj per slot, as a receiver unpacks them
    O_rel = np.array([0.7, -1.2, 2.5])
    args = (O_rel, np.zeros(n, complex), np.ones(n, bool), np.ones(n, bool), np.zeros(n))
    v0, v1 = laws.unpack_neighbours(rows, *args), laws.unpack_neighbours(out, *args)
    np.testing.assert_allclose(v1.z_hat, v0.z_hat + t * v0.z_hat_dot, atol=1e-14)
    np.testing.assert_allclose(v1.psi_hat, v0.psi_hat + t * v0.psi_hat_dot, atol=1e-14)
    np.testing.assert_allclose(v1.G_hat, v0.G_hat + t[:, None] * v0.G_hat_dot + 0.5 * t[:, None] ** 2 * v0.G_hat_ddot, atol=1e-14)
    np.testing.assert_allclose(v1.c_hat, v0.c_hat, atol=0)
