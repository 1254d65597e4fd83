"""swarm.plots: the PNG files of one run exist, are valid images, and odd inputs don't crash."""

from __future__ import annotations

import pathlib

import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pytest

from swarm import plots

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
BASE_FILES = {"trajectories.png", "error.png", "inputs.png", "neighbours.png", "safety.png"}


def synthetic_run(mode: str, T: int = 501, N: int = 4, duration: float = 50.0, seed: int = 0):
    """Agents converging onto (tracking) or circling on (rotating) a circle of radius 2 m around a
    reference moving at ~0.3 m/s, recorded for ``duration`` s. Returns (data, summary)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, duration, T)
    r0 = np.stack((0.3 * t, 1.5 * np.sin(0.04 * t)), -1)
    G0 = np.broadcast_to(np.eye(2), (T, 2, 2)).copy()
    d_star = 2.0
    phi_r = 2.0 * np.pi * np.arange(N) / N
    spin = 0.25 if mode == "rotating" else 0.0  # rad/s
    ang = spin * t[:, None] + phi_r[None, :]
    targets = r0[:, None, :] + d_star * np.stack((np.cos(ang), np.sin(ang)), -1)
    start = rng.uniform(-4.0, 4.0, (N, 2))
    decay = np.exp(-t / 8.0)[:, None, None]
    r = targets + decay * (start[None] - targets[0:1])
    vel = np.gradient(r, t, axis=0)
    psi = np.arctan2(vel[..., 1], vel[..., 0])
    v = np.hypot(vel[..., 0], vel[..., 1])
    omega = np.gradient(np.unwrap(psi, axis=0), t, axis=0)
    error = np.sqrt(((targets - r) ** 2).sum(-1)).max(-1)
    if mode == "rotating":
        targets[t < 5.0] = np.nan  # no common phase agreed yet
    n_neighbours = np.where((t // 10.0)[:, None] % 2 == 0, 2, 1) * np.ones((1, N), dtype=int)
    n_neighbours[(t > 20.0) & (t < 22.0), 0] = 0  # a hold
    data = {
        "t": t, "r": r, "psi": psi, "v": v, "omega": omega, "r0": r0, "G0": G0, "targets": targets,
        "error": error, "n_neighbours": n_neighbours,
    }
    summary: dict[str, object] = {
        "scenario": f"synthetic_{mode}", "title": "synthetic test run", "mode": mode,
        "v_bounds": [0.0, 1.5], "omega_bounds": [-1.0, 1.0],
        "settle_time_0p5_s": float(t[np.argmax(error < 0.5)]), "settle_time_0p1_s": None,
        "final_error_m": float(error[-1]), "order": None, "order_correct": None, "saturated": True,
    }
    if mode == "rotating":
        theta = ang + 0.8 * decay[..., 0] * rng.normal(size=(1, N))
        data["theta_hat"] = theta
        data["w"] = 1.0 - decay[..., 0] * rng.uniform(0.2, 0.8, (1, N))
        summary.update(order=list(range(1, N + 1)), order_correct=True, phi_r=phi_r.tolist())
    return data, summary


def check_png(path: pathlib.Path) -> None:
    assert path.is_file(), path
    assert path.read_bytes()[:8] == PNG_SIGNATURE, path
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4), img.shape
    h, w = img.shape[:2]
    assert 250 <= h <= 3000 and 400 <= w <= 3000, (path.name, img.shape)
    assert float(np.ptp(img[..., :3])) > 0.2, f"{path.name} looks blank"


def test_tracking_files(tmp_path: pathlib.Path) -> None:
    data, summary = synthetic_run("tracking")
    written = plots.write_plots(tmp_path, data, summary)
    assert {p.name for p in written} == BASE_FILES
    assert all(p.parent == tmp_path for p in written)
    for p in written:
        check_png(p)
    assert not (tmp_path / "phases.png").exists()
    assert plt.get_fignums() == [], "figures left open"


def test_rotating_files_with_nan_targets(tmp_path: pathlib.Path) -> None:
    data, summary = synthetic_run("rotating")
    assert np.isnan(data["targets"]).any()
    written = plots.write_plots(tmp_path, data, summary)
    assert {p.name for p in written} == BASE_FILES | {"phases.png"}
    for p in written:
        check_png(p)
    assert plt.get_fignums() == []


def test_tracking_mode_ignores_recorded_phases(tmp_path: pathlib.Path) -> None:
    data, summary = synthetic_run("tracking")
    data["theta_hat"] = np.zeros_like(data["psi"])  # the simulator records estimator phases anyway
    written = plots.write_plots(tmp_path, data, summary)
    assert "phases.png" not in {p.name for p in written}
    assert not (tmp_path / "phases.png").exists()


def test_minimal_summary_and_unsaturated_baseline(tmp_path: pathlib.Path) -> None:
    data, summary = synthetic_run("rotating", N=3)
    del data["w"]
    for key in ("title", "phi_r"):
        summary.pop(key)
    summary.update(saturated=False, settle_time_0p5_s=None, order=None, order_correct=None)
    data["targets"][:] = np.nan  # never any target
    data["error"][:50] = 0.0  # non-positive values on a log axis
    written = plots.write_plots(tmp_path / "nested" / "dir", data, summary)
    assert {p.name for p in written} == BASE_FILES | {"phases.png"}
    for p in written:
        check_png(p)


def test_many_agents_long_run(tmp_path: pathlib.Path) -> None:
    data, summary = synthetic_run("rotating", T=20_000, N=8, duration=200.0)
    written = plots.write_plots(tmp_path, data, summary)
    assert len(written) == 6  # with phases.png and safety.png
    for p in written:
        check_png(p)


def test_safety_plot_draws_the_safety_distance_and_the_closest_approach(tmp_path: pathlib.Path) -> None:
    """safety.png: the closest pair over the recorded instants, 2R and the run's closest approach."""
    data, summary = synthetic_run("tracking")
    summary["safety"] = {"enabled": True, "safety_distance_m": 0.8, "min_pair_distance_m": 0.93, "min_pair": [1, 2],
                         "min_pair_t_s": 3.0, "min_pair_source": "every tick (compiled engine) and recorded instants"}
    written = plots.write_plots(tmp_path, data, summary)
    assert (tmp_path / "safety.png") in written
    check_png(tmp_path / "safety.png")
    series = plots._closest_pair_series(np.asarray(data["r"]))
    r = np.asarray(data["r"])
    brute = np.array([min(np.linalg.norm(r[t, a] - r[t, b]) for a in range(r.shape[1]) for b in range(a)) for t in range(0, len(r), 97)])
    assert np.allclose(series[::97], brute)
    one = dict(data, r=np.asarray(data["r"])[:, :1])  # one agent: no pair, no safety plot
    assert "safety.png" not in plots.expected_files(one, summary)
    assert plt.get_fignums() == []


@pytest.mark.parametrize("n", [1, 10, 3999, 4000, 4001, 20_000, 123_457])
def test_stride_index(n: int) -> None:
    idx = plots._stride_index(n)
    assert len(idx) <= plots.MAX_POINTS
    assert idx[0] == 0 and idx[-1] == n - 1
    assert np.all(np.diff(idx) > 0)


def test_change_index_keeps_every_switch() -> None:
    y = np.zeros(20_000, dtype=int)
    y[7_001:7_003] = 3  # a two-record blip a plain stride would miss
    idx = plots._change_index(y)
    assert len(idx) <= plots.MAX_POINTS
    assert {7_001, 7_003} <= set(idx.tolist())
    # post-step reconstruction from the kept samples equals the series
    rebuilt = y[idx][np.searchsorted(idx, np.arange(len(y)), side="right") - 1]
    assert np.array_equal(rebuilt, y)


def test_wrap_range() -> None:
    x = np.array([-3 * np.pi, -np.pi, 0.0, np.pi, 3 * np.pi, 7.0])
    w = plots._wrap(x)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    assert np.allclose(np.exp(1j * w), np.exp(1j * x))
