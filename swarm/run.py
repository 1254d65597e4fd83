"""Running a scenario and writing its run directory (shared by ``swarm sim`` and ``swarm run``).

A run directory holds ``config.toml`` (the file as given), ``config.resolved.json`` (every value after
defaults, overrides and derived saturation intervals), ``trajectories.npz``, ``summary.json`` and PNG
plots. ``summary.json`` fields are documented in ``docs/results.md``.
"""

from __future__ import annotations

import json
import math
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np

from swarm.config import Scenario, build_setup
from swarm.core import metrics
from swarm.core.bounds import DerivedBounds
from swarm.sim import parallel
from swarm.sim.simulator import SimRecord, SimSetup, compiled_kernel, resolve_engine

BOUND_TOLERANCE = 1e-9
COLLAPSE_FRACTION = 0.1
"""A formation is *collapsed* when its closest pair of agents ends closer than this fraction of the
closest pair of their targets (the desired formation at the end): an order read from agents that
sit on top of each other is noise, not an order."""


@dataclass
class RunResult:
    scenario: Scenario
    setup: SimSetup
    bounds: DerivedBounds
    record: SimRecord
    seeds: list[int]
    wall_time_s: float
    error: np.ndarray  # (T, S)
    targets: np.ndarray  # (T, S, N, 2)
    summaries: list[dict]


def simulate(
    sc: Scenario,
    seeds: list[int] | None = None,
    duration_s: float | None = None,
    discretisation: str | None = None,
    frames: str | None = None,
    progress: Callable[[float], None] | None = None,
    engine: str | None = None,
    workers: int | str = "auto",
    on_record: Callable[[SimRecord, list[int]], None] | None = None,
) -> RunResult:
    """Run ``sc`` in-process for each seed (batched) and analyse the result. ``engine`` overrides
    the scenario's (``auto``, ``numpy`` or ``compiled``; see :mod:`swarm.sim.simulator`).
    ``workers``: processes the seeds are split over (:func:`swarm.sim.parallel.run_batch`; ``auto``:
    every core when the sweep is worth it); the record is the same either way. Each process analyses
    the seeds it ran (:func:`analyse_part`), the parent merges. ``on_record`` is called with the merged
    record (and the seeds) as soon as there is one (:class:`TrajectoryWriter` starts writing then); the
    wall time ends there (in a sweep over processes the parent's part's analysis may fall within it)."""
    seeds = seeds if seeds is not None else [sc.seed]
    setup, bounds = build_setup(sc, seeds=seeds, duration_s=duration_s, discretisation=discretisation, frames=frames, engine=engine)
    engine_used = resolve_engine(setup)
    t0 = time.perf_counter()
    kernel = compiled_kernel()[1] if engine_used == "compiled" else None  # loads it: part of the wall time, as before

    def per_part(part: SimSetup, part_rec: SimRecord) -> tuple[np.ndarray, np.ndarray, list[dict]]:
        return analyse_part(sc, part, bounds, part_rec, engine_used)

    recorded_at = [0.0]

    def have_record(r: SimRecord) -> None:
        recorded_at[0] = time.perf_counter()
        if on_record is not None:
            on_record(r, seeds)

    rec, used, parts = parallel.run_parts(setup, workers, progress, per_part, have_record)
    wall = recorded_at[0] - t0
    err = np.concatenate([p[0] for p in parts], axis=1) if len(parts) > 1 else parts[0][0]
    targets = np.concatenate([p[1] for p in parts], axis=1) if len(parts) > 1 else parts[0][1]
    summaries = [x for p in parts for x in p[2]]
    for s in summaries:
        _timing(s, setup, rec, seeds, wall)
        s["processes"] = used
        s["kernel"] = kernel
    return RunResult(sc, setup, bounds, rec, seeds, wall, err, targets, summaries)


def analyse_part(
    sc: Scenario, part: SimSetup, bounds: DerivedBounds, rec: SimRecord, engine: str | None
) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """:func:`analyse` of one part of a sweep (``part.seeds``, the part's record): its error, targets and
    summaries, what a worker process hands back (:func:`swarm.sim.parallel.run_parts`). Seeds are analysed
    one by one, so a seed's numbers do not depend on the part it ran in; the timing fields are filled in
    by the caller (:func:`_timing`)."""
    res = analyse(sc, part, bounds, rec, list(part.seeds), 0.0, engine=engine)
    return res.error, res.targets, res.summaries


def _timing(summary: dict, setup: SimSetup, rec: SimRecord, seeds: list[int], wall: float) -> None:
    """The fields of a summary that are about the whole run, not its seed: the wall time, the simulated
    seconds per wall second, and the final clamp's count (one-seed runs only)."""
    summary["wall_time_s"] = wall
    summary["sim_seconds_per_wall_second"] = setup.duration * len(seeds) / wall if wall > 0 else None
    summary["final_clamp_active_steps"] = int(rec.clamped_steps) if len(seeds) == 1 else None


def comm_summary(setup: SimSetup, rec: SimRecord, i: int) -> dict[str, object]:
    """``[sim.comm]`` of seed ``i``: the settings, how old the neighbour states were at use (since
    publication: one tick without delay), and how many were lost."""
    hist = rec.comm_age_ticks[i]
    uses = int(hist.sum())

    def pct(q: float) -> float | None:
        if uses == 0:
            return None
        return float(np.searchsorted(np.cumsum(hist), q / 100.0 * uses) * setup.dt)

    sent, lost = (int(x) for x in rec.comm_messages[i])
    return {"settings": msgspec.to_builtins(setup.comm), "delay": msgspec.to_builtins(setup.delay), "uses": uses,
            "age_at_use_p50_s": pct(50), "age_at_use_p99_s": pct(99),
            "age_at_use_max_s": float(np.flatnonzero(hist)[-1] * setup.dt) if uses else None,
            "states_sent": sent, "states_lost": lost}


def formation_error(sc: Scenario, setup: SimSetup, rec: SimRecord) -> tuple[np.ndarray, np.ndarray]:
    """Error (T, S) and targets (T, S, N, 2): max_k |e_k| of (3.5) for tracking; for rotating the
    distance to the best-fitting rotating target min_θ max_k |r0 + d*_k G0 u(θ + φ^r_k) − r_k| (4.2)."""
    r = rec.r  # (T, S, N, 2)
    r0 = rec.r0[:, None, :]
    G0 = rec.G0[:, None]
    if sc.mode == "tracking":
        err = metrics.tracking_error(r, r0, G0, rec.psi_c[:, None], setup.d_star, setup.phi_law)
        ang = rec.psi_c[:, None, None] + setup.phi_law
    else:
        err, theta = metrics.rotating_error(r, r0, G0, setup.d_star, setup.phi_r)
        ang = theta[..., None] + setup.phi_r
    c = np.stack((np.cos(ang), np.sin(ang)), -1)
    targets = r0[:, :, None, :] + setup.d_star[:, None] * np.einsum("tsij,tsnj->tsni", np.broadcast_to(G0, (*r.shape[:2], 2, 2)), c)
    return err, targets


def analyse(
    sc: Scenario, setup: SimSetup, bounds: DerivedBounds, rec: SimRecord, seeds: list[int], wall: float, engine: str | None = None
) -> RunResult:
    """Errors, targets and one summary per seed; ``engine`` (the simulator engine that ran) goes into the summary when given."""
    with np.errstate(invalid="ignore", over="ignore"):
        err, targets = formation_error(sc, setup, rec)
    iv = bounds.intervals
    summaries = []
    for i, seed in enumerate(seeds):
        v_lo, v_hi = float(rec.v_extreme[i, :, 0].min()), float(rec.v_extreme[i, :, 1].max())
        w_lo, w_hi = float(rec.omega_extreme[i, :, 0].min()), float(rec.omega_extreme[i, :, 1].max())
        respected = (  # NaN fails every comparison
            v_lo >= iv.v_lo - BOUND_TOLERANCE
            and v_hi <= iv.v_hi + BOUND_TOLERANCE
            and w_lo >= iv.omega_lo - BOUND_TOLERANCE
            and w_hi <= iv.omega_hi + BOUND_TOLERANCE
        )
        e = err[:, i]
        divergence = _divergence(rec, i, setup.dt, e)
        diverged = bool(divergence)
        collapse = _collapse(rec.r[-1, i], targets[-1, i])
        summary: dict[str, object] = {
            "scenario": sc.scenario,
            "title": sc.title,
            "mode": sc.mode,
            "seed": seed,
            "duration_s": setup.duration,
            "dt_s": setup.dt,
            "agents": int(setup.d_star.shape[0]),
            "discretisation": setup.discretisation,
            "controller": sc.baseline.controller,
            "saturated": bool(sc.baseline.saturate and sc.baseline.controller == "thesis"),
            "flow_exchange": bool(sc.baseline.flow_exchange),
            "diverged": diverged,
            "divergence": divergence,
            "settle_time_0p5_s": None if diverged else metrics.settle_time(rec.t, e, 0.5),
            "settle_time_0p1_s": None if diverged else metrics.settle_time(rec.t, e, 0.1),
            "final_error_m": _finite(e[-1]),
            "collapsed": collapse["collapsed"],
            "collapse": collapse,
            "max_abs_v_m_s": _finite(max(abs(v_lo), abs(v_hi))),
            "max_abs_omega_rad_s": _finite(max(abs(w_lo), abs(w_hi))),
            "v_range_m_s": [_finite(v_lo), _finite(v_hi)],
            "omega_range_rad_s": [_finite(w_lo), _finite(w_hi)],
            "v_bounds": [iv.v_lo, iv.v_hi],
            "omega_bounds": [iv.omega_lo, iv.omega_hi],
            "bounds_respected": bool(respected) and not diverged,
            "final_clamp_active_steps": int(rec.clamped_steps) if len(seeds) == 1 else None,
            "hold_agent_records": int(rec.holding[:, i].sum()),
            "order": None,
            "desired_order": None,
            "order_correct": None,
            "intervals": bounds.as_dict(),
            "warnings": list(bounds.warnings),
            "wall_time_s": wall,
            "sim_seconds_per_wall_second": setup.duration * len(seeds) / wall if wall > 0 else None,
        }
        summary["safety"] = safety_summary(setup, rec, i)
        if setup.comm.enabled:
            summary["comm"] = comm_summary(setup, rec, i)
        if engine is not None:
            summary["engine"] = engine
        if sc.mode == "rotating":
            want = metrics.desired_order(setup.phi_r)
            # an order of agents on top of each other (or of a diverged run) is noise: none is reported
            order = None if collapse["collapsed"] or diverged else metrics.ccw_order(rec.r[-1, i], rec.r0[-1], rec.G0[-1])
            summary.update(order=order, desired_order=want, order_correct=order == want, phi_r=list(map(float, setup.phi_r)))
        summaries.append(summary)
    return RunResult(sc, setup, bounds, rec, seeds, wall, err, targets, summaries)


def safety_summary(setup: SimSetup, rec: SimRecord, i: int) -> dict[str, object]:
    """Seed ``i``'s ``safety`` entry of summary.json (docs/results.md): the filter's parameters, the
    closest approach of any pair (centre to centre) over the run, and the filter's status counts.

    The closest approach is taken over every recorded instant and, where the engine measured it
    (``rec.pair_min_m``), over the start of every tick; ``min_pair_source`` says which."""
    from swarm.core.safety import DEADLOCK_BREAK, INFEASIBLE, MODIFIED

    g = setup.safety
    out: dict[str, object] = {
        "enabled": bool(g.enabled),
        "radius_m": g.radius_m,
        "safety_distance_m": 2.0 * g.radius_m,
        "lookahead_m": g.lookahead_m,
        "margin_m": g.margin_m,
        "keep_out_distance_m": g.distance_m,
        "gamma": g.gamma,
        "range_m": g.range_m,
        "max_neighbours": g.max_neighbours,
    }
    N = rec.r.shape[2]
    best = (math.inf, None, None)
    rec_entry: dict[str, object] = {"min_pair_distance_recorded_m": None, "min_pair_recorded": None, "min_pair_recorded_t_s": None}
    if N >= 2:
        d, a, b = metrics.closest_pair(rec.r[:, i])
        d = np.where(np.isfinite(d), d, np.inf)
        at = int(np.argmin(d))
        if np.isfinite(d[at]):
            pair = [int(a[at]) + 1, int(b[at]) + 1]
            best = (float(d[at]), pair, float(rec.t[at]))
            rec_entry = {"min_pair_distance_recorded_m": best[0], "min_pair_recorded": pair, "min_pair_recorded_t_s": best[2]}
    source = "recorded instants (every record_dt_s)"
    ticks = None
    if rec.pair_min_m.size and N >= 2:
        ticks = _finite(rec.pair_min_m[i])
        source = f"{rec.pair_min_source} and recorded instants"
        if ticks is not None and ticks < best[0]:
            best = (ticks, [int(x) for x in rec.pair_min_pair[i]], float(rec.pair_min_t_s[i]))
    counts = rec.safety_counts[i] if rec.safety_counts.size else np.zeros(4, dtype=np.int64)
    changed = int(counts[MODIFIED] + counts[INFEASIBLE] + counts[DEADLOCK_BREAK])
    out.update(
        min_pair_distance_m=_finite(best[0]),
        min_pair=best[1],
        min_pair_t_s=best[2],
        min_pair_source=source,
        min_pair_distance_ticks_m=ticks,
        **rec_entry,
        kept_safety_distance=bool(best[0] >= 2.0 * g.radius_m) if best[1] is not None else None,
        filtered_steps=int(counts.sum()),
        changed_steps=changed,
        modified_steps=int(counts[MODIFIED]),
        infeasible_steps=int(counts[INFEASIBLE]),
        deadlock_break_steps=int(counts[DEADLOCK_BREAK]),
    )
    return out


def aggregate_safety(summaries: list[dict]) -> dict[str, object]:
    """The ``safety`` entry of a sweep's summary: the first seed's parameters, the worst (smallest)
    closest approach over the seeds with its seed, pair and time, how many seeds kept 2R, the sums of
    the status counts, and per-seed values."""
    per = [x["safety"] for x in summaries]
    out = {k: per[0][k] for k in ("enabled", "radius_m", "safety_distance_m", "lookahead_m", "margin_m", "keep_out_distance_m", "gamma",
                                  "range_m", "max_neighbours")}
    out["min_pair_source"] = per[0]["min_pair_source"]
    known = [(x["safety"]["min_pair_distance_m"], i) for i, x in enumerate(summaries) if x["safety"]["min_pair_distance_m"] is not None]
    if known:
        worst, i = min(known)
        w = summaries[i]["safety"]
        out.update(min_pair_distance_m=worst, min_pair_seed=summaries[i]["seed"], min_pair=w["min_pair"], min_pair_t_s=w["min_pair_t_s"])
    else:
        out.update(min_pair_distance_m=None, min_pair_seed=None, min_pair=None, min_pair_t_s=None)
    out["kept_safety_distance"] = all(x["kept_safety_distance"] is True for x in per)
    out["kept_safety_distance_seeds"] = sum(1 for x in per if x["kept_safety_distance"] is True)
    for key in ("filtered_steps", "changed_steps", "modified_steps", "infeasible_steps", "deadlock_break_steps"):
        out[key] = sum(int(x[key]) for x in per)
    out["per_seed"] = [{"seed": s["seed"], **{k: s["safety"][k] for k in ("min_pair_distance_m", "min_pair", "min_pair_t_s",
                                                                          "changed_steps", "infeasible_steps", "deadlock_break_steps")}}
                       for s in summaries]
    return out


def _finite(x: float) -> float | None:
    """``x`` as a float, or None where it is NaN or infinite (JSON has no NaN; ``diverged`` says why)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _divergence(rec: SimRecord, i: int, dt: float, error: np.ndarray) -> list[dict[str, object]]:
    """Seed ``i``'s diverged agents, by id with the time of their first insane state (swarm.core.limits),
    in order of time; and a non-finite formation error (the plant or reference), if any."""
    out: list[dict[str, object]] = []
    steps = rec.diverged_step[i] if rec.diverged_step.size else np.zeros(0, dtype=int)
    for k in np.argsort(steps, kind="stable"):
        if steps[k] >= 0:
            out.append({"agent": int(k) + 1, "t_s": float(steps[k]) * dt, "reason": "state non-finite or beyond the magnitude limits"})
    bad = np.flatnonzero(~np.isfinite(error))
    if bad.size:
        out.append({"agent": None, "t_s": float(rec.t[bad[0]]), "reason": "formation error non-finite"})
    return out


def _collapse(r: np.ndarray, targets: np.ndarray) -> dict[str, object]:
    """Whether the final positions ``r`` (N, 2) have collapsed (:data:`COLLAPSE_FRACTION` of the closest
    pair of ``targets`` (N, 2)), with the closest pair and both distances."""
    if r.shape[0] < 2:
        return {"collapsed": False, "closest_pair": None, "closest_distance_m": None, "threshold_m": None}
    d, a, b = metrics.closest_pair(r)
    d_target, _, _ = metrics.closest_pair(targets)
    threshold = COLLAPSE_FRACTION * float(d_target)
    d = float(d)
    return {
        "collapsed": bool(np.isfinite(threshold) and not d >= threshold),
        "closest_pair": [int(a) + 1, int(b) + 1],
        "closest_distance_m": _finite(d),
        "threshold_m": _finite(threshold),
    }


def aggregate(result: RunResult) -> dict[str, object]:
    """One summary for a sweep over seeds: the first seed's fields plus per-seed lists and rates."""
    s = result.summaries
    out = dict(s[0])
    out.pop("seed")
    settle = [x["settle_time_0p1_s"] for x in s]
    out.update(
        seeds=result.seeds,
        diverged=any(x["diverged"] for x in s),
        divergence=[{"seed": x["seed"], **d} for x in s for d in x["divergence"]],  # type: ignore[attr-defined]
        diverged_seeds=[x["seed"] for x in s if x["diverged"]],
        collapsed=any(x["collapsed"] for x in s),
        collapse=None,
        collapsed_seeds=[x["seed"] for x in s if x["collapsed"]],
        settle_time_0p1_s=_worst(settle),
        settle_time_0p5_s=_worst([x["settle_time_0p5_s"] for x in s]),
        final_error_m=_worst([x["final_error_m"] for x in s]),
        max_abs_v_m_s=_worst([x["max_abs_v_m_s"] for x in s]),
        max_abs_omega_rad_s=_worst([x["max_abs_omega_rad_s"] for x in s]),
        bounds_respected=all(bool(x["bounds_respected"]) for x in s),
        converged_0p1=sum(1 for x in s if x["settle_time_0p1_s"] is not None and not x["diverged"]),
        safety=aggregate_safety(s),
        per_seed=[{k: x[k] for k in ("seed", "diverged", "collapsed", "settle_time_0p1_s", "final_error_m", "bounds_respected", "order",
                                     "order_correct")} for x in s],
    )
    if result.scenario.mode == "rotating":
        out["order_correct"] = all(bool(x["order_correct"]) for x in s)
        out["order_correct_count"] = sum(1 for x in s if x["order_correct"])
        out["order"] = s[0]["order"]
    return out


def _worst(values: list) -> float | None:
    """The largest of per-seed values, or None if any seed has none (never settled, or non-finite)."""
    return None if any(v is None for v in values) else max(values)


def write_run_dir(out: Path, result: RunResult, config_text: str, overrides: list[str], extra: dict | None = None, plots: bool = True,
                  mcap: bool = False, epoch_ns: int = 0, source: str = "sim", trajectories: TrajectoryWriter | None = None) -> dict:
    """Write the run directory; return the summary written to ``summary.json``. ``mcap``: also write
    ``run.mcap`` (the first seed; :func:`swarm.record.recording.write_recording`) with t = 0 at
    ``epoch_ns`` (0 for ``swarm sim``, the swarm's epoch for ``swarm run``). ``trajectories``: a
    :class:`TrajectoryWriter` already writing this run's ``trajectories.npz`` (finished here)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(config_text)
    resolved = {
        "scenario": msgspec.to_builtins(result.scenario),
        "overrides": overrides,
        "seeds": result.seeds,
        "duration_s": result.setup.duration,
        "discretisation": result.setup.discretisation,
        "derived": result.bounds.as_dict(),
        "frames_O_rad": result.setup.initial.O.tolist(),
    }
    (out / "config.resolved.json").write_text(json.dumps(resolved, indent=2))
    arrays = run_arrays(result)
    if trajectories is not None:
        trajectories.finish(arrays)
    else:
        save_npz(out / "trajectories.npz", arrays)
    summary = result.summaries[0] if len(result.summaries) == 1 else aggregate(result)
    if extra:
        summary.update(extra)
    if mcap:
        summary["recording"] = {"file": "run.mcap", "epoch_ns": epoch_ns, "seed": result.seeds[0]}
    summary_text = json.dumps(summary, indent=2, default=_json_default, allow_nan=False)
    (out / "summary.json").write_text(summary_text)
    if mcap:
        from swarm.record.recording import RECORDING, record_result

        files = {"summary.json": ("application/json", summary_text.encode()), "config.toml": ("application/toml", config_text.encode()),
                 "config.resolved.json": ("application/json", (out / "config.resolved.json").read_bytes())}
        if len(result.summaries) > 1:
            files["seed_summary.json"] = ("application/json", json.dumps(result.summaries[0], default=_json_default).encode())
        record_result(out / RECORDING, result, summary, epoch_ns=epoch_ns, source=source, attachments=files)
    if plots:
        write_plots_of(out, result, arrays)
    return summary


def write_plots_of(out: Path, result: RunResult, arrays: dict[str, np.ndarray] | None = None) -> None:
    """The PNG plots of a run directory (:func:`swarm.plots.write_plots`) of ``result``'s first seed."""
    from swarm.plots import write_plots

    arrays = arrays if arrays is not None else run_arrays(result)
    write_plots(out, plot_data(arrays, result.scenario.mode), result.summaries[0])


def run_arrays(result: RunResult) -> dict[str, np.ndarray]:
    """The arrays of ``trajectories.npz`` (docs/results.md)."""
    rec = result.record
    return {
        "t": rec.t,
        "r": rec.r,
        "psi": rec.psi,
        "v": rec.v,
        "omega": rec.omega,
        "r0": rec.r0,
        "psi0": rec.psi0,
        "G0": rec.G0,
        "targets": result.targets,
        "error": result.error,
        "theta_hat": rec.theta_hat,
        "w": rec.w,
        "n_neighbours": rec.n_neighbours,
        "holding": rec.holding,
        "diverged_step": rec.diverged_step,
        "seeds": np.asarray(result.seeds),
    }


NPZ_LEVEL = 1
"""zlib level of ``trajectories.npz``: float trajectories compress little at any level (42 → 17.6 MB at 1,
17.4 MB at numpy's default 6 for a 50-seed Sim I sweep), and level 1 takes two thirds of the time."""

NPZ_DEFLATE_BELOW = 0.75
"""An array of ``trajectories.npz`` is deflated only if samples of it deflate below this fraction of their
size, else stored as it is (:func:`npz_entry`). The trajectories themselves (positions, headings, commands,
the error: 80-94 % at level 1) took 0.58 of the 0.62 s of CPU compressing a 50-seed Sim I sweep
saved, for 4.1 of the 24 MB they would have saved; the constant and slowly varying arrays (θ̂, w, the
neighbour counts, the targets: 0.5-3 %) stay deflated. The file is read by :func:`numpy.load` either way."""

_NPZ_SAMPLE = 1 << 16


def npz_entry(name: str, a: np.ndarray) -> zipfile.ZipInfo:
    """The zip entry of array ``name`` (``name.npy``): deflated at :data:`NPZ_LEVEL` if three samples of
    its bytes (start, middle, end, 64 kB each) deflate below :data:`NPZ_DEFLATE_BELOW` of their size (or
    it is smaller than them), else stored."""
    import zlib

    info = zipfile.ZipInfo(name + ".npy", date_time=time.localtime(time.time())[:6])
    raw = np.ascontiguousarray(a).reshape(-1).view(np.uint8) if a.dtype != object else None
    deflate = True
    if raw is not None and raw.size > 3 * _NPZ_SAMPLE:
        mid = raw.size // 2
        sample = b"".join(bytes(raw[i:i + _NPZ_SAMPLE]) for i in (0, mid, raw.size - _NPZ_SAMPLE))
        deflate = len(zlib.compress(sample, NPZ_LEVEL)) < NPZ_DEFLATE_BELOW * len(sample)
    info.compress_type = zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED
    # what ZipFile.open(name) sets from the file's level (ZipInfo._compresslevel; compress_level since 3.13)
    setattr(info, "compress_level" if hasattr(zipfile.ZipInfo, "compress_level") else "_compresslevel", NPZ_LEVEL)
    return info


def _write_npz_entry(z: zipfile.ZipFile, name: str, a: np.ndarray) -> None:
    a = np.asanyarray(a)
    with z.open(npz_entry(name, a), "w", force_zip64=True) as f:
        np.lib.format.write_array(f, a, allow_pickle=False)


def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``arrays`` as an ``.npz`` (what :func:`numpy.savez_compressed` writes, read by :func:`numpy.load`),
    each entry deflated at :data:`NPZ_LEVEL` or stored (:func:`npz_entry`)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=NPZ_LEVEL) as z:
        for name, a in arrays.items():
            _write_npz_entry(z, name, a)


ANALYSED = ("targets", "error")
"""The arrays of ``trajectories.npz`` that come from the analysis, not the record."""


class TrajectoryWriter:
    """``trajectories.npz`` written while the run is analysed: :meth:`start` compresses the record's
    arrays on a thread (zlib and numpy release the GIL, so a sweep's compression overlaps its analysis),
    :meth:`finish` adds the analysed arrays (:data:`ANALYSED`) and closes the file. The file is what
    :func:`save_npz` writes, its entries in another order."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._zip: zipfile.ZipFile | None = None
        self._thread = None
        self._error: BaseException | None = None
        self._written: set[str] = set()

    def _write(self, name: str, a: np.ndarray) -> None:
        assert self._zip is not None
        _write_npz_entry(self._zip, name, a)
        self._written.add(name)

    def _run(self, arrays: dict[str, np.ndarray]) -> None:
        try:
            for name, a in arrays.items():
                self._write(name, a)
        except BaseException as exc:  # re-raised by finish()
            self._error = exc

    def start(self, rec: SimRecord, seeds: list[int]) -> None:
        import threading

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._zip = zipfile.ZipFile(self.path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=NPZ_LEVEL)
        probe = RunResult(None, None, None, rec, seeds, 0.0, None, None, [])  # type: ignore[arg-type]
        arrays = {k: v for k, v in run_arrays(probe).items() if k not in ANALYSED}
        self._thread = threading.Thread(target=self._run, args=(arrays,), name="trajectories.npz", daemon=True)
        self._thread.start()

    def abort(self) -> None:
        """The run failed: stop, and leave no partial file."""
        if self._zip is None:
            return
        if self._thread is not None:
            self._thread.join()
        self._zip.close()
        self._zip = None
        self.path.unlink(missing_ok=True)

    def finish(self, arrays: dict[str, np.ndarray]) -> None:
        """Wait for the record's arrays, then write the rest of ``arrays`` and close the file."""
        if self._zip is None:
            save_npz(self.path, arrays)
            return
        try:
            if self._thread is not None:
                self._thread.join()
            if self._error is not None:
                raise self._error
            for name, a in arrays.items():
                if name not in self._written:
                    self._write(name, a)
        finally:
            self._zip.close()
            self._zip = None


def plot_data(arrays: dict[str, np.ndarray], mode: str, seed_index: int = 0) -> dict[str, np.ndarray]:
    """What :func:`swarm.plots.write_plots` draws of one seed, from ``trajectories.npz``'s arrays (or a
    recording's read-back, :func:`swarm.record.recording.read_recording`)."""
    i = seed_index
    data = {
        "t": arrays["t"],
        "r": arrays["r"][:, i],
        "psi": arrays["psi"][:, i],
        "v": arrays["v"][:, i],
        "omega": arrays["omega"][:, i],
        "r0": arrays["r0"],
        "G0": arrays["G0"],
        "targets": arrays["targets"][:, i],
        "error": arrays["error"][:, i],
        "n_neighbours": arrays["n_neighbours"][:, i],
    }
    if mode == "rotating":
        data["theta_hat"] = arrays["theta_hat"][:, i]
        data["w"] = arrays["w"][:, i]
    return data


def _json_default(x: object) -> object:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"cannot serialise {type(x).__name__}")
