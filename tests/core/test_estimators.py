"""Hand-worked cases of (3.27)-(3.31) and the frame equivariance of Remark 3.5."""

import numpy as np
import pytest

from swarm.core import estimators as est
from swarm.core import geometry as g


def R(phi):
    return np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])


def test_speed_and_heading_consensus_by_hand():
    # (3.28) agent with neighbours {0, 2}: v̂̇ = ½[(v̂̇_0 + β1(v̂_0 − v̂)) + (v̂̇_2 + β1(v̂_2 − v̂))]
    # v̂ = 0.3, v̂_0 = 0.5 (v̇0 = 0.1), v̂_2 = 0.1 (v̂̇_2 = −0.2), β1 = 3 → ½[(0.1 + 0.6) + (−0.2 − 0.6)] = −0.05
    mask = np.array([True, True])
    out = est.speed_rate(np.array(0.3), np.array([0.5, 0.1]), np.array([0.1, -0.2]), mask, np.array(0.5), 3.0)
    assert out == pytest.approx(-0.05)
    # (3.29) with a masked third slot that must not count
    out = est.heading_rate(
        np.array(1.0), np.array([1.2, 0.7, 99.0]), np.array([0.01, 0.02, 99.0]), np.array([True, True, False]), np.array(0.5), 3.0
    )
    assert out == pytest.approx(0.5 * ((0.01 + 0.6) + (0.02 - 0.9)))


def test_center_vector_rate_by_hand():
    # (3.27) one neighbour (the reference), φ*_k = π/2, φ*_0 = 0:
    # ẑ̇ = R(π/2)ẑ̇_0 + α1(R(π/2)ẑ_0 − ẑ) + α2(R(π/2)ĉ_0 − ĉ), α1 = 2, α2 = 1
    c, z = np.array([0.0, 1.0]), np.array([0.1, 0.0])
    c0, z0, zd0 = np.array([1.0, 0.0]), np.array([0.0, 0.2]), np.array([-0.04, 0.0])
    want = R(np.pi / 2) @ zd0 + 2 * (R(np.pi / 2) @ z0 - z) + (R(np.pi / 2) @ c0 - c)  # = [0, -0.04] + 2[-0.3, 0] + [0, 0]
    np.testing.assert_allclose(want, [-0.6, -0.04])
    cd, zd = est.center_vector_rates(
        g.vec(c),
        g.vec(z),
        np.array(np.pi / 2),
        np.array([0.0]),
        np.array([g.vec(c0)]),
        np.array([g.vec(z0)]),
        np.array([g.vec(zd0)]),
        np.array([True]),
        np.array(1.0),
        2.0,
        1.0,
    )
    assert cd == pytest.approx(g.vec(z))
    np.testing.assert_allclose(g.real_vec(zd), want, atol=1e-12)


def test_affine_consensus_by_hand():
    # (3.30) one neighbour: Ĝ̈ = Ĝ̈_j + β3(Ĝ̇_j − Ĝ̇) + β4(Ĝ_j − Ĝ), β3 = 2, β4 = 1
    G, Gd = np.eye(2), np.zeros((2, 2))
    Gj, Gdj, Gddj = np.array([[2.0, 1], [0, 1]]), np.array([[0.1, 0], [0, 0.1]]), np.array([[0.0, 0.01], [0, 0]])
    want = Gddj + 2 * (Gdj - Gd) + (Gj - G)
    out = est.affine_accel(
        g.mat(G), g.mat(Gd), g.mat(Gj)[None], g.mat(Gdj)[None], g.mat(Gddj)[None], np.array([True]), np.array(1.0), 2.0, 1.0
    )
    np.testing.assert_allclose(g.real_mat(out), want, atol=1e-12)


def test_error_observer_by_hand():
    # (3.31) pinned agent, reference only: ê̇ = β5[0 − ê + r_0k + d Ĝ ĉ − 0] + v̂u(ψ̂) − v u(ψ) + dĜẑ + dĜ̇ĉ
    e, d, G, Gd = np.array([0.5, -0.2]), 2.0, np.array([[1.0, 0.2], [0, 1]]), np.array([[0.0, 0], [0.1, 0]])
    c, z, vh, psih, v, psi = np.array([0.0, 1.0]), np.array([0.3, 0.0]), 0.4, 0.1, 0.6, -0.3
    r0k = np.array([3.0, 4.0])
    want = (
        5.0 * (-e + r0k + d * G @ c)
        + vh * np.array([np.cos(psih), np.sin(psih)])
        - v * np.array([np.cos(psi), np.sin(psi)])
        + d * G @ z
        + d * Gd @ c
    )
    out = est.error_observer_rate(
        g.vec(e),
        np.array(d),
        g.mat(G),
        g.mat(Gd),
        g.vec(c),
        g.vec(z),
        np.array(vh),
        np.array(psih),
        np.array(v),
        np.array(psi),
        np.array([0j]),
        np.array([g.vec(r0k)]),
        np.array([0.0]),
        g.mat(np.eye(2))[None],
        np.array([1 + 0j]),
        np.array([True]),
        5.0,
    )
    np.testing.assert_allclose(g.real_vec(out), want, atol=1e-12)
    # the consensus term vanishes when every estimate is exact (e_j − e_k + r_j − r_k + d_k G c_k − d_j G c_j = 0)
    rng = np.random.default_rng(0)
    r = rng.normal(size=(3, 2)) * 5
    G0 = np.array([[1.2, 0.3], [0.1, 0.9]])
    cs = np.exp(1j * rng.uniform(-3, 3, 3))
    ds = np.array([0.0, 4.0, 6.0])  # slot 0 is the reference
    e_true = [complex(*(r[0] - r[k])) + ds[k] * g.apply(g.mat(G0), cs[k]) for k in range(3)]
    e_true[0] = 0j
    k = 1
    nb = [0, 2]
    out = est.error_observer_rate(
        np.array(e_true[k]),
        np.array(ds[k]),
        g.mat(G0),
        g.mat(np.zeros((2, 2))),
        np.array(cs[k]),
        np.array(0j),
        np.array(0.0),
        np.array(0.0),
        np.array(0.0),
        np.array(0.0),
        np.array([e_true[j] for j in nb]),
        np.array([complex(*(r[j] - r[k])) for j in nb]),
        ds[nb],
        np.stack([g.mat(G0)] * 2),
        cs[nb],
        np.array([True, True]),
        5.0,
    )
    assert abs(out) < 1e-9
