"""Complex representation of plane vectors and 2x2 matrices (swarm.core.geometry)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarm.core import geometry as g

finite = st.floats(-50, 50, allow_nan=False)


def R(phi):
    return np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])


@given(finite, finite, finite, finite, finite, finite, st.floats(-10, 10))
def test_pair_acts_like_the_real_matrix(a, b, c, d, x, y, phi):
    G = np.array([[a, b], [c, d]])
    P = g.mat(G)
    z = complex(x, y)
    np.testing.assert_allclose(g.real_vec(g.apply(P, z)), G @ [x, y], atol=1e-9 * (1 + abs(G).max() * (abs(x) + abs(y))))
    np.testing.assert_allclose(g.real_mat(P), G, atol=1e-12 * (1 + abs(G).max()))
    # Remark 3.5: R(phi) G R(-phi) is (alpha, e^{2i phi} beta)
    np.testing.assert_allclose(g.real_mat(g.conjugate(phi, P)), R(phi) @ G @ R(-phi), atol=1e-9 * (1 + abs(G).max()))
    # largest singular value in closed form
    assert g.sigma_max(P) == pytest.approx(np.linalg.svd(G, compute_uv=False)[0], rel=1e-9, abs=1e-9)


def test_rotation_unit_cross_dot_by_hand():
    # R(pi/2) [1, 0] = [0, 1]; u(pi/3) = [1/2, sqrt(3)/2]
    assert g.rotate(np.pi / 2, 1 + 0j) == pytest.approx(1j)
    assert g.unit(np.pi / 3) == pytest.approx(0.5 + 1j * np.sqrt(3) / 2)
    # [2, 1] x [1, 3] = 2*3 - 1*1 = 5 ; dot = 2 + 3 = 5
    assert g.cross(2 + 1j, 1 + 3j) == pytest.approx(5.0)
    assert g.dot(2 + 1j, 1 + 3j) == pytest.approx(5.0)
    A, B = np.array([[1.0, 2], [3, 4]]), np.array([[0.5, -1], [2, 0]])
    np.testing.assert_allclose(g.real_mat(g.compose(g.mat(A), g.mat(B))), A @ B)


def test_wrap_and_sat():
    np.testing.assert_allclose(
        g.wrap(np.array([np.pi, -np.pi, 3 * np.pi, 0.5, -7.0])), [np.pi, np.pi, np.pi, 0.5, -7.0 + 2 * np.pi]
    )
    np.testing.assert_allclose(g.sat(np.array([-3.0, 0.2, 9.0]), -1.0, 2.0), [-1.0, 0.2, 2.0])
