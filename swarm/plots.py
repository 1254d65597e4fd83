"""PNG plots of one recorded run (one seed), for a researcher to look at.

:func:`write_plots` writes, into ``out_dir``:

| file               | content                                                                     |
|--------------------|-----------------------------------------------------------------------------|
| ``trajectories.png`` | agent paths, reference r0, formation snapshots with headings and targets  |
| ``error.png``      | formation error (log scale), the 0.5 m / 0.1 m levels and settling times     |
| ``inputs.png``     | v(t) and ω(t) of every agent with the input bounds                           |
| ``phases.png``     | rotating runs only: θ̂_k − θ̂_1 (wrapped) vs φ^r_k − φ^r_1, and weights w_k   |
| ``neighbours.png`` | neighbour count per agent (step plot): switching graphs and holds           |
| ``safety.png``     | closest pair's centre distance over time, the safety distance 2R, the closest approach (N ≥ 2) |

Only matplotlib's non-interactive Agg backend is used; every figure is closed after saving. Long
series are decimated to at most :data:`MAX_POINTS` points per line (piecewise-constant series such
as neighbour counts keep every change instead, as long as there are not too many).
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

__all__ = ["MAX_POINTS", "N_SNAPSHOTS", "write_plots"]

DPI = 110
MAX_POINTS = 4000
N_SNAPSHOTS = 6
LEVELS_M = (0.5, 0.1)

TRAJECTORIES = "trajectories.png"
ERROR = "error.png"
INPUTS = "inputs.png"
PHASES = "phases.png"
NEIGHBOURS = "neighbours.png"
SAFETY = "safety.png"


# -- helpers ------------------------------------------------------------------------------------------


def _stride_index(n: int, max_points: int = MAX_POINTS) -> np.ndarray:
    """Indices of at most ``max_points`` evenly strided samples of 0..n-1, always keeping the last."""
    if n <= max_points:
        return np.arange(n)
    step = math.ceil(n / max_points)
    idx = np.arange(0, n, step)
    if idx[-1] != n - 1:
        idx = np.append(idx[: max_points - 1], n - 1)
    return idx


def _change_index(y: np.ndarray, max_points: int = MAX_POINTS) -> np.ndarray:
    """Indices keeping every change of a piecewise-constant series (exact for a post-step plot),
    falling back to a plain stride when there are more changes than ``max_points``."""
    n = len(y)
    if n <= max_points:
        return np.arange(n)
    changed = np.flatnonzero(y[1:] != y[:-1]) + 1
    idx = np.unique(np.concatenate(([0], changed, [n - 1])))
    return idx if len(idx) <= max_points else _stride_index(n, max_points)


def _colours(n: int) -> list:
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20" if n <= 20 else "turbo")
    if n <= 20:
        return [cmap(k % cmap.N) for k in range(n)]
    return [cmap(x) for x in np.linspace(0.05, 0.95, n)]


def _wrap(x: np.ndarray) -> np.ndarray:
    """Wrap angles to (−π, π]."""
    return np.pi - np.mod(np.pi - x, 2.0 * np.pi)


def _break_wraps(y: np.ndarray) -> np.ndarray:
    """Insert NaN where a wrapped series jumps by more than π so no vertical streak is drawn."""
    y = np.array(y, dtype=float)
    if len(y) > 1:
        jumps = np.abs(np.diff(y)) > np.pi
        y[1:][jumps] = np.nan
    return y


def _title(summary: Mapping[str, object], what: str) -> str:
    scenario = str(summary.get("scenario", "run"))
    title = summary.get("title")
    mode = summary.get("mode")
    head = f"{scenario}: {title}" if title else scenario
    if mode:
        head += f" ({mode})"
    return f"{head}\n{what}"


def _bounds(summary: Mapping[str, object], key: str) -> tuple[float, float] | None:
    b = summary.get(key)
    if b is None:
        return None
    try:
        lo, hi = (float(x) for x in b)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        return None
    return lo, hi


def _agent_legend(ax: Axes, n: int, **kw) -> None:
    ax.legend(fontsize="small", ncol=max(1, math.ceil(n / 12)), **kw)


def _save(fig: Figure, path: pathlib.Path) -> pathlib.Path:
    try:
        fig.tight_layout()
        fig.savefig(path, dpi=DPI, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


# -- the plots -----------------------------------------------------------------------------------------


def _plot_trajectories(
    path: pathlib.Path, data: Mapping[str, np.ndarray], summary: Mapping[str, object]
) -> pathlib.Path:
    t = np.asarray(data["t"], dtype=float)
    r = np.asarray(data["r"], dtype=float)
    psi = np.asarray(data["psi"], dtype=float)
    r0 = np.asarray(data["r0"], dtype=float)
    targets = np.asarray(data["targets"], dtype=float) if "targets" in data else None
    T, N = r.shape[0], r.shape[1]
    colours = _colours(N)
    idx = _stride_index(T)

    pts_all = np.concatenate((r.reshape(-1, 2), r0.reshape(-1, 2)))
    pts_all = pts_all[np.isfinite(pts_all).all(-1)]
    ext = np.ptp(pts_all, axis=0) if len(pts_all) else np.ones(2)
    aspect = float(ext[1] / ext[0]) if ext[0] > 0 else 1.0
    fig, ax = plt.subplots(figsize=(9.0, float(np.clip(6.2 * aspect + 1.6, 4.5, 9.5))))
    try:
        for k in range(N):
            ax.plot(r[idx, k, 0], r[idx, k, 1], color=colours[k], lw=1.0, alpha=0.85, label=f"agent {k + 1}")
        ax.plot(r0[idx, 0], r0[idx, 1], color="black", ls="--", lw=1.2, label="reference $r_0$")

        if T > 0:
            snaps = np.unique(np.round(np.linspace(0, T - 1, min(N_SNAPSHOTS, T))).astype(int))
            finite = r[np.isfinite(r).all(-1)]
            span = float(np.ptp(finite, axis=0).max()) if len(finite) else 1.0
            arrow = 0.04 * (span if span > 0 else 1.0)
            for i in snaps:
                pts = r[i]
                ring = np.vstack((pts, pts[:1]))
                ax.plot(ring[:, 0], ring[:, 1], color="0.45", lw=0.7, zorder=2)
                ax.scatter(
                    pts[:, 0], pts[:, 1], c=colours, s=22, zorder=4, edgecolors="black", linewidths=0.4
                )
                ax.quiver(
                    pts[:, 0], pts[:, 1], arrow * np.cos(psi[i]), arrow * np.sin(psi[i]),
                    color=colours, angles="xy", scale_units="xy", scale=1.0, width=0.003, zorder=5,
                )
                if targets is not None:
                    tg = targets[i]
                    ok = np.isfinite(tg).all(-1)
                    if ok.any():
                        ax.scatter(
                            tg[ok, 0], tg[ok, 1], s=48, facecolors="none",
                            edgecolors=[colours[k] for k in np.flatnonzero(ok)], linewidths=1.1, zorder=3,
                        )
                centre = r0[i] if np.isfinite(r0[i]).all() else np.nanmean(pts, axis=0)
                if np.isfinite(centre).all():
                    top = np.nanmax(pts[:, 1]) if np.isfinite(pts[:, 1]).any() else centre[1]
                    ax.annotate(
                        f"t = {t[i]:.1f} s", (centre[0], top), textcoords="offset points", xytext=(0, 6),
                        ha="center", fontsize="x-small", color="0.3",
                    )

        handles, _ = ax.get_legend_handles_labels()
        handles += [
            Line2D([], [], color="0.45", lw=0.7, marker="o", mfc="0.6", mec="black", ms=4,
                   label=f"formation at {N_SNAPSHOTS} instants"),
            Line2D([], [], ls="none", marker="o", mfc="none", mec="0.3", ms=7, label="desired targets"),
        ]
        ax.legend(handles=handles, fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0),
                  ncol=max(1, math.ceil(len(handles) / 24)), borderaxespad=0.0)
        ax.margins(0.07)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(True, alpha=0.3)
        ax.set_title(_title(summary, "trajectories (arrows: headings ψ)"))
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, path)


def _plot_error(
    path: pathlib.Path, data: Mapping[str, np.ndarray], summary: Mapping[str, object]
) -> pathlib.Path:
    t = np.asarray(data["t"], dtype=float)
    err = np.asarray(data["error"], dtype=float)
    idx = _stride_index(len(t))

    fig, ax = plt.subplots(figsize=(8.0, 4.5))
    try:
        e = err[idx]
        positive = e[np.isfinite(e) & (e > 0)]
        floor = float(positive.min()) * 0.5 if len(positive) else 1e-3
        floor = min(floor, 0.05)
        ax.semilogy(t[idx], np.where(e > 0, e, floor), color="C0", lw=1.2, label="formation error")
        for level, colour in zip(LEVELS_M, ("C1", "C2"), strict=True):
            ax.axhline(level, color=colour, ls=":", lw=1.0, label=f"{level:g} m")
        for key, level, colour in (("settle_time_0p5_s", 0.5, "C1"), ("settle_time_0p1_s", 0.1, "C2")):
            ts = summary.get(key)
            if ts is not None and np.isfinite(float(ts)):  # type: ignore[arg-type]
                ax.axvline(float(ts), color=colour, ls="--", lw=1.0,  # type: ignore[arg-type]
                           label=f"settled < {level:g} m at {float(ts):.1f} s")  # type: ignore[arg-type]
        final = summary.get("final_error_m")
        what = "formation error"
        if final is not None:
            what += f" (final {float(final):.3g} m)"  # type: ignore[arg-type]
        for d in summary.get("divergence") or []:  # type: ignore[attr-defined]
            ax.axvline(float(d["t_s"]), color="red", lw=1.4,
                       label=f"DIVERGED: {'agent ' + str(d['agent']) if d.get('agent') else 'error'} at {float(d['t_s']):.1f} s")
        if summary.get("diverged"):
            what += " — DIVERGED, not settled"
        ax.set_title(_title(summary, what))
        ax.set_xlabel("time t [s]")
        ax.set_ylabel("formation error [m]")
        ax.grid(True, which="both", alpha=0.3)
        if len(t):
            ax.set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1.0)
        ax.legend(fontsize="small", loc="upper right")
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, path)


def _bound_lines(ax: Axes, bounds: tuple[float, float] | None, enforced: bool) -> None:
    if bounds is None:
        return
    label = "bounds" if enforced else "bounds (not enforced)"
    ls = "-" if enforced else "--"
    for j, b in enumerate(bounds):
        if np.isfinite(b):
            ax.axhline(b, color="red", ls=ls, lw=1.1, label=label if j == 0 else None, zorder=5)


def _plot_inputs(
    path: pathlib.Path, data: Mapping[str, np.ndarray], summary: Mapping[str, object]
) -> pathlib.Path:
    t = np.asarray(data["t"], dtype=float)
    v = np.asarray(data["v"], dtype=float)
    om = np.asarray(data["omega"], dtype=float)
    N = v.shape[1]
    colours = _colours(N)
    idx = _stride_index(len(t))
    enforced = summary.get("saturated", True) is not False

    fig, (ax_v, ax_w) = plt.subplots(2, 1, figsize=(8.5, 6.5), sharex=True)
    try:
        for k in range(N):
            ax_v.plot(t[idx], v[idx, k], color=colours[k], lw=0.9, label=f"agent {k + 1}")
            ax_w.plot(t[idx], om[idx, k], color=colours[k], lw=0.9, label=f"agent {k + 1}")
        _bound_lines(ax_v, _bounds(summary, "v_bounds"), enforced)
        _bound_lines(ax_w, _bounds(summary, "omega_bounds"), enforced)
        ax_v.set_ylabel("linear speed v [m/s]")
        ax_w.set_ylabel("turn rate ω [rad/s]")
        ax_w.set_xlabel("time t [s]")
        for ax in (ax_v, ax_w):
            ax.grid(True, alpha=0.3)
        _agent_legend(ax_v, N + 1, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
        h, lab = ax_w.get_legend_handles_labels()
        bound = [(hh, ll) for hh, ll in zip(h, lab, strict=True) if ll.startswith("bounds")]
        if bound:
            ax_w.legend(*zip(*bound, strict=True), fontsize="small", loc="upper left",
                        bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
        if len(t):
            ax_w.set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1.0)
        ax_v.set_title(_title(summary, "commanded inputs"))
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, path)


def _plot_phases(
    path: pathlib.Path, data: Mapping[str, np.ndarray], summary: Mapping[str, object]
) -> pathlib.Path:
    t = np.asarray(data["t"], dtype=float)
    th = np.asarray(data["theta_hat"], dtype=float)
    w = np.asarray(data["w"], dtype=float) if "w" in data else None
    N = th.shape[1]
    colours = _colours(N)
    idx = _stride_index(len(t))
    phi_r = summary.get("phi_r")
    phi = np.asarray(phi_r, dtype=float) if phi_r is not None else None
    if phi is not None and phi.shape != (N,):
        phi = None

    rows = 2 if w is not None else 1
    fig, axes = plt.subplots(rows, 1, figsize=(8.5, 3.6 * rows + 0.6), sharex=True, squeeze=False)
    ax_p = axes[0, 0]
    try:
        rel = _wrap(th[idx] - th[idx, :1])
        for k in range(1, N):
            ax_p.plot(t[idx], _break_wraps(rel[:, k]), color=colours[k], lw=1.0,
                      label=rf"agent {k + 1}: $\hat\theta_{{{k + 1}}} - \hat\theta_1$")
            if phi is not None:
                want = float(_wrap(phi[k] - phi[0]))
                # −π and π are the same phase: show a desired value at π on both edges
                for level in (want, -np.pi) if np.isclose(want, np.pi) else (want,):
                    ax_p.axhline(level, color=colours[k], ls=":", lw=1.3)
        handles, _ = ax_p.get_legend_handles_labels()
        if phi is not None:
            desired = r"desired $\varphi^r_k - \varphi^r_1$"
            handles.append(Line2D([], [], color="0.3", ls=":", lw=1.3, label=desired))
        if handles:
            ax_p.legend(handles=handles, fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0),
                        borderaxespad=0.0, ncol=max(1, math.ceil(len(handles) / 14)))
        ax_p.set_ylim(-np.pi * 1.08, np.pi * 1.08)
        ax_p.set_yticks([-np.pi, -np.pi / 2, 0.0, np.pi / 2, np.pi], ["−π", "−π/2", "0", "π/2", "π"])
        ax_p.set_ylabel("relative phase [rad]")
        ax_p.grid(True, alpha=0.3)
        what = "order-estimator phases relative to agent 1"
        order = summary.get("order")
        if summary.get("collapsed"):
            c = summary.get("collapse") or {}
            what += f"\nCOLLAPSED: agents {c.get('closest_pair')} end {float(c.get('closest_distance_m') or 0.0):.2g} m apart: no order"  # type: ignore[union-attr]
        elif order is not None:
            what += f"\nfinal ccw order {list(order)}"  # type: ignore[call-overload]
            ok = summary.get("order_correct")
            if ok is not None:
                what += " (correct)" if ok else " (WRONG)"
        ax_p.set_title(_title(summary, what))
        if w is not None:
            ax_w = axes[1, 0]
            for k in range(N):
                ax_w.plot(t[idx], w[idx, k], color=colours[k], lw=1.0, label=f"agent {k + 1}")
            ax_w.set_ylabel("phase weight $w_k$ (dimensionless)")
            ax_w.grid(True, alpha=0.3)
            _agent_legend(ax_w, N, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
        axes[-1, 0].set_xlabel("time t [s]")
        if len(t):
            axes[-1, 0].set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1.0)
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, path)


def _plot_neighbours(
    path: pathlib.Path, data: Mapping[str, np.ndarray], summary: Mapping[str, object]
) -> pathlib.Path:
    t = np.asarray(data["t"], dtype=float)
    nn = np.asarray(data["n_neighbours"], dtype=float)
    N = nn.shape[1]
    colours = _colours(N)
    # a small vertical offset per agent so coinciding counts stay distinguishable
    offsets = (np.arange(N) - (N - 1) / 2.0) * (0.3 / max(N, 1))

    fig, ax = plt.subplots(figsize=(8.5, 4.5))
    try:
        for k in range(N):
            idx = _change_index(nn[:, k])
            ax.step(t[idx], nn[idx, k] + offsets[k], where="post", color=colours[k], lw=1.0,
                    label=f"agent {k + 1}")
        finite = nn[np.isfinite(nn)]
        top = int(finite.max()) if len(finite) else 1
        ax.set_ylim(-0.5, top + 0.5)
        ax.yaxis.get_major_locator().set_params(integer=True)
        ax.set_xlabel("time t [s]")
        ax.set_ylabel("neighbours (count)")
        ax.grid(True, alpha=0.3)
        if len(t):
            ax.set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1.0)
        _agent_legend(ax, N, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
        ax.set_title(_title(summary, "neighbours per agent (lines offset slightly for visibility)"))
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, path)


def _closest_pair_series(r: np.ndarray) -> np.ndarray:
    """The smallest centre distance over all pairs at each instant: ``r`` (T, N, 2) → (T,) m."""
    i, j = np.triu_indices(r.shape[1], 1)
    d = np.sqrt(((r[:, i, :] - r[:, j, :]) ** 2).sum(-1))
    return np.where(np.isnan(d), np.inf, d).min(-1)


def _plot_safety(
    path: pathlib.Path, data: Mapping[str, np.ndarray], summary: Mapping[str, object]
) -> pathlib.Path:
    t = np.asarray(data["t"], dtype=float)
    d = _closest_pair_series(np.asarray(data["r"], dtype=float))
    safety = summary.get("safety") or {}
    assert isinstance(safety, Mapping)
    fig, ax = plt.subplots(figsize=(8.5, 4.5))
    try:
        idx = _stride_index(len(t))
        ax.plot(t[idx], np.where(np.isfinite(d[idx]), d[idx], np.nan), color="C0", lw=1.2, label="closest pair (recorded instants)")
        two_r = safety.get("safety_distance_m")
        if isinstance(two_r, float | int):
            ax.axhline(float(two_r), color="C3", ls="--", lw=1.0, label=f"safety distance 2R = {float(two_r):.3g} m")
        low, at, pair = safety.get("min_pair_distance_m"), safety.get("min_pair_t_s"), safety.get("min_pair")
        if isinstance(low, float | int) and isinstance(at, float | int):
            where = str(safety.get("min_pair_source", ""))
            ax.plot([float(at)], [float(low)], "v", color="k", ms=7,
                    label=f"closest approach {float(low):.3g} m, agents {pair} at t = {float(at):.1f} s ({where})")
        on = safety.get("enabled")
        ax.set_xlabel("time t [s]")
        ax.set_ylabel("closest pair, centre to centre [m]")
        finite = d[np.isfinite(d)]
        top = max(float(finite.max()) if finite.size else 1.0, float(two_r) if isinstance(two_r, float | int) else 0.0)
        ax.set_ylim(0.0, 1.05 * top if top > 0 else 1.0)
        if len(t):
            ax.set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1.0)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        ax.set_title(_title(summary, f"closest pair of agents (safety filter {'on' if on else 'off'})"))
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, path)


# -- entry point ---------------------------------------------------------------------------------------


def write_plots(
    out_dir: pathlib.Path, data: Mapping[str, np.ndarray], summary: Mapping[str, object]
) -> list[pathlib.Path]:
    """Write the run's PNG plots into ``out_dir`` (created if missing) and return their paths.

    ``data`` holds one run's records (``t`` (T,), ``r`` (T, N, 2), ``psi``, ``v``, ``omega``,
    ``n_neighbours`` (T, N), ``r0`` (T, 2), ``targets`` (T, N, 2), ``error`` (T,), optionally
    ``theta_hat`` and ``w`` (T, N)); ``summary`` its scalar results (see the module docstring).
    ``phases.png`` is written only when ``theta_hat`` is present and the mode is not "tracking".
    """
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [
        _plot_trajectories(out_dir / TRAJECTORIES, data, summary),
        _plot_error(out_dir / ERROR, data, summary),
        _plot_inputs(out_dir / INPUTS, data, summary),
    ]
    if "theta_hat" in data and summary.get("mode") != "tracking":
        written.append(_plot_phases(out_dir / PHASES, data, summary))
    written.append(_plot_neighbours(out_dir / NEIGHBOURS, data, summary))
    if np.shape(data["r"])[1] >= 2:
        written.append(_plot_safety(out_dir / SAFETY, data, summary))
    return written


def expected_files(data: Mapping[str, np.ndarray], summary: Mapping[str, object]) -> Sequence[str]:
    """The file names :func:`write_plots` writes for these inputs (in order)."""
    names = [TRAJECTORIES, ERROR, INPUTS]
    if "theta_hat" in data and summary.get("mode") != "tracking":
        names.append(PHASES)
    names.append(NEIGHBOURS)
    if np.shape(data["r"])[1] >= 2:
        names.append(SAFETY)
    return names
