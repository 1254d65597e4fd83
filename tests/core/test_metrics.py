"""Evaluation metrics: tracking error (3.5), best-fit rotating error (4.2), counter-clockwise order."""

import numpy as np
import pytest

from swarm.core import metrics


def pentagon(r0, theta, d=5.0, G=None, order=(0, 1, 2, 3, 4)):
    G = np.eye(2) if G is None else G
    phi = np.array(order) * 2 * np.pi / 5
    return r0 + d * (G @ np.stack((np.cos(theta + phi), np.sin(theta + phi)))).T, phi


def test_tracking_error_is_zero_on_target_and_the_distance_otherwise():
    d, phi = np.array([5.6, 4.1]), np.array([0.0, 1.0])
    r0, G, psi_c = np.array([1.0, 2.0]), np.diag([1.2, 0.8]), np.array(0.4)
    target = r0 + d[:, None] * (G @ np.stack((np.cos(psi_c + phi), np.sin(psi_c + phi)))).T
    assert metrics.tracking_error(target, r0, G, psi_c, d, phi) == pytest.approx(0.0, abs=1e-12)
    moved = target + np.array([[0.0, 0.0], [0.3, 0.4]])
    assert metrics.tracking_error(moved, r0, G, psi_c, d, phi) == pytest.approx(0.5)


def test_rotating_error_finds_the_common_phase():
    r0 = np.array([3.0, -1.0])
    r, phi = pentagon(r0, 1.234, G=np.array([[1.2, 0.3], [0.0, 0.9]]))
    err, theta = metrics.rotating_error(r, r0, np.array([[1.2, 0.3], [0.0, 0.9]]), np.full(5, 5.0), phi)
    assert err == pytest.approx(0.0, abs=1e-5)
    assert np.mod(theta - 1.234 + np.pi, 2 * np.pi) - np.pi == pytest.approx(0.0, abs=1e-5)


def brute_rotating_error(r, r0, G0, d_star, phi_r, grid=180):
    """The definition on a dense grid with the same refinements, every target built in the plane."""
    theta = np.broadcast_to(np.linspace(0.0, 2.0 * np.pi, grid, endpoint=False), (*r.shape[:-2], grid))
    step = 2.0 * np.pi / grid
    for _ in range(5):
        err = np.sqrt(((metrics.rotating_targets(r0, G0, theta, d_star, phi_r) - r[..., None, :, :]) ** 2).sum(-1)).max(-1)
        best = np.take_along_axis(theta, err.argmin(-1)[..., None], -1)
        best_err = err.min(-1)
        theta = best + np.linspace(-step, step, 41)
        step = step / 20.0
    return best_err


@pytest.mark.parametrize("scale", [3.0, 1e-2, 1e-5])
def test_rotating_error_equals_the_definition_on_batches(scale):
    """Random affine G0 per record, per-seed positions near or far from a rotating target, in chunks
    smaller than the batch: the trigonometric-polynomial search gives the brute-force grid's minimum
    (to 1e-9 m: the two pick the same grid cells up to ties well below the refinement's resolution)."""
    rng = np.random.default_rng(int(1 / scale))
    T, S, N = 37, 4, 5
    r0 = rng.normal(size=(T, 1, 2))
    G0 = np.eye(2) + 0.3 * rng.normal(size=(T, 1, 2, 2))
    d, phi = rng.uniform(3.0, 6.0, N), np.sort(rng.uniform(0.0, 2 * np.pi, N))
    theta = rng.uniform(0.0, 2 * np.pi, (T, S))
    target = metrics.rotating_targets(r0, G0, theta[..., None], d, phi)[..., 0, :, :]
    r = target + scale * rng.normal(size=target.shape)
    err, best = metrics.rotating_error(r, r0, G0, d, phi, chunk=13)
    assert err.shape == best.shape == (T, S)
    np.testing.assert_allclose(err, brute_rotating_error(r, r0, G0, d, phi), rtol=1e-9, atol=1e-9)
    at_best = np.sqrt(((metrics.rotating_targets(r0, G0, best[..., None], d, phi)[..., 0, :, :] - r) ** 2).sum(-1)).max(-1)
    np.testing.assert_allclose(err, at_best, rtol=1e-12, atol=1e-12)  # the error is the one at the phase returned


def test_rotating_error_of_a_diverged_run_is_nan():
    r, phi = pentagon(np.zeros(2), 0.3)
    r = np.stack((r, r))
    r[1, 2, 0] = np.nan
    err, _ = metrics.rotating_error(r, np.zeros(2), np.eye(2), np.full(5, 5.0), phi)
    assert err[0] < 1e-5 and np.isnan(err[1])


def test_order_detects_the_figure_4_3_arrangement():
    r0 = np.zeros(2)
    good, phi = pentagon(r0, 0.5)
    assert metrics.ccw_order(good, r0, np.eye(2)) == [1, 2, 3, 4, 5] == metrics.desired_order(phi)
    # positions of 1-4-2-5-3: agent k at angle θ_k with θ = 0, 4π/5, 8π/5, 2π/5, 6π/5
    th = np.array([0, 4, 8, 2, 6]) * np.pi / 5
    bad = 5 * np.stack((np.cos(th), np.sin(th)), -1)
    assert metrics.ccw_order(bad, r0, np.eye(2)) == [1, 4, 2, 5, 3]
    err, _ = metrics.rotating_error(bad, r0, np.eye(2), np.full(5, 5.0), phi)
    assert err > 3.0


def test_settle_time():
    t = np.arange(10.0)
    e = np.array([5, 3, 0.4, 0.2, 0.6, 0.3, 0.05, 0.04, 0.03, 0.02])
    assert metrics.settle_time(t, e, 0.5) == 5.0
    assert metrics.settle_time(t, e, 0.1) == 6.0
    assert metrics.settle_time(t, e, 0.01) is None


def test_settle_time_never_counts_a_non_finite_error_as_settled():
    t = np.arange(6) * 1.0
    assert metrics.settle_time(t, np.array([2.0, 0.05, 0.04, 0.03, 0.02, 0.01]), 0.1) == 1.0
    # NaN (a diverged run) or inf is above every level: at the end it never settled, in the middle it resets
    assert metrics.settle_time(t, np.array([2.0, 0.05, 0.04, 0.03, np.nan, np.nan]), 0.1) is None
    assert metrics.settle_time(t, np.array([2.0, 0.05, np.inf, 0.03, 0.02, 0.01]), 0.1) == 3.0
    assert metrics.settle_time(t, np.full(6, np.nan), 0.5) is None


def test_closest_pair_over_time():
    r = np.array([[[0.0, 0.0], [3.0, 0.0], [0.0, 1.0]], [[0.0, 0.0], [0.5, 0.0], [np.nan, np.nan]]])
    d, a, b = metrics.closest_pair(r)
    assert d.tolist() == [1.0, 0.5]
    assert (a.tolist(), b.tolist()) == ([0, 0], [2, 1])  # a NaN position is never the closest
