"""``run.mcap``: a run's recording in MCAP with Foxglove's well-known schemas, and its read-back.

:func:`write_recording` writes one seed of a run (a :class:`Track`: the arrays of ``trajectories.npz``
for that seed) through foxglove-sdk's MCAP writer on the channels of :mod:`swarm.record.channels`,
plus the events of the run as ``foxglove.Log`` (:func:`run_logs`), a metadata record ``swarm``
(:class:`~swarm.record.channels.RunInfo` as strings) and attachments (``summary.json``,
``config.toml``, ``config.resolved.json``), so the file alone is enough to rebuild the plots.

Time base: log time (ns) = ``epoch_ns`` + round(t · 10⁹) with t the run's time. ``swarm sim``:
``epoch_ns`` = 0. ``swarm run``: the swarm's epoch (the launcher's wall clock at start, which every
process measures its t from), so a real-time run's log times are wall-clock times.

:func:`read_recording` reads the file back with the ``mcap`` package's reader into the arrays of
``trajectories.npz`` (with a seed axis of length 1) from the JSON channels, which carry the numbers
exactly.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swarm.record.channels import (
    METRICS,
    REFERENCE_STATE,
    ROVERS_STATE,
    Frame,
    RunInfo,
    SwarmChannels,
)
from swarm.sim.graphs import RangeGraph, SwitchingGraphs

RECORDING = "run.mcap"
FORMAT = "swarm-recording/1"
BOUND_TOLERANCE = 1e-9


@dataclass
class Track:
    """One seed of a run, world frame, T recorded instants, N agents (shapes as in ``trajectories.npz``
    without the seed axis)."""

    t: np.ndarray  # (T,) s
    r: np.ndarray  # (T, N, 2) m
    psi: np.ndarray  # (T, N) rad
    v: np.ndarray  # (T, N) m/s
    omega: np.ndarray  # (T, N) rad/s
    holding: np.ndarray  # (T, N) bool
    n_neighbours: np.ndarray  # (T, N) int
    theta_hat: np.ndarray  # (T, N) rad, world frame
    w: np.ndarray  # (T, N)
    r0: np.ndarray  # (T, 2) m
    psi0: np.ndarray  # (T,) rad
    psi_c: np.ndarray  # (T,) rad
    G0: np.ndarray  # (T, 2, 2)
    targets: np.ndarray  # (T, N, 2) m
    error: np.ndarray  # (T,) m

    @classmethod
    def from_result(cls, result, seed_index: int = 0) -> Track:
        """Seed ``seed_index`` of a :class:`swarm.run.RunResult`."""
        rec, i = result.record, seed_index
        return cls(t=rec.t, r=rec.r[:, i], psi=rec.psi[:, i], v=rec.v[:, i], omega=rec.omega[:, i], holding=rec.holding[:, i],
                   n_neighbours=rec.n_neighbours[:, i], theta_hat=rec.theta_hat[:, i], w=rec.w[:, i], r0=rec.r0, psi0=rec.psi0,
                   psi_c=rec.psi_c, G0=rec.G0, targets=result.targets[:, i], error=result.error[:, i])

    def frame(self, a: int, edges: np.ndarray | None = None) -> Frame:
        return Frame(t_s=float(self.t[a]), r=self.r[a], psi=self.psi[a], v=self.v[a], omega=self.omega[a], holding=self.holding[a],
                     n_neighbours=self.n_neighbours[a], theta_hat=self.theta_hat[a], w=self.w[a], r0=self.r0[a], psi0=float(self.psi0[a]),
                     psi_c=float(self.psi_c[a]), G0=self.G0[a], targets=self.targets[a], error=float(self.error[a]), edges=edges)


class NeighbourLinks:
    """The links j → k (j ∈ N̄_k, j = 0 the reference) at recorded instants, from the run's graph.

    Switching graphs: exactly the graph σ(t) active at t. Range graphs: recomputed from the recorded
    positions with the same hysteresis and truncation (on a fresh graph fed the recorded instants
    in order, so it approximates the links used between records)."""

    def __init__(self, graph: SwitchingGraphs | RangeGraph, n_agents: int) -> None:
        self.switching = graph if isinstance(graph, SwitchingGraphs) else None
        self.range = None if self.switching is not None else RangeGraph(
            n_agents, graph.r_in, graph.r_out, graph.m, [int(k) + 1 for k in np.flatnonzero(graph.pinned)])

    def at(self, t: float, r: np.ndarray) -> np.ndarray:
        """(E, 2) int pairs (j, k) at time ``t`` for positions ``r`` (N, 2)."""
        if self.switching is not None:
            nbr, mask, _ = self.switching.at(float(t), 1)
        else:
            assert self.range is not None
            nbr, mask, _ = self.range.update(np.asarray(r, dtype=float)[None])
        k, slot = np.nonzero(mask[0])
        return np.stack((nbr[0][k, slot], k + 1), -1)


_EVENT_TIME = re.compile(r"^t=([0-9.eE+-]+)s\s+(.*)$")


def run_logs(track: Track, info: RunInfo, summary: Mapping[str, object], graph: SwitchingGraphs | RangeGraph | None = None) -> list[tuple]:
    """The run's events as (t, level, name, message), sorted by t: the run itself and its warnings (t = 0),
    switches of a switching graph, agents starting / ending a hold, commands outside [v−, v+] × [ω−, ω+]
    at recorded instants, settling below 0.5 m / 0.1 m, the final result, and for a process run its
    events (lost / rejoined agents), liveliness changes, rejects per reason, exit codes and each rover
    gateway's telemetry counters of its last Status (setpoints, rates, latencies, rejects)."""
    t = np.asarray(track.t, dtype=float)
    if len(t) == 0:
        return []
    t_end = float(t[-1])
    out: list[tuple] = [(float(t[0]), "info", "swarm", f"{info.source}: {info.scenario} ({info.mode}), {info.n_agents} agents, seed {info.seed}")]
    out += [(float(t[0]), "warning", "bounds", str(wmsg)) for wmsg in summary.get("warnings", []) or []]  # type: ignore[union-attr]
    if isinstance(graph, SwitchingGraphs):
        idx = graph.indices_at(t)
        changes = [a for a in range(len(t)) if a == 0 or idx[a] != idx[a - 1]]
        out += [(float(t[a]), "info", "graph", f"switching graph {int(idx[a]) + 1} active (graph.graphs, 1-based)") for a in changes]
    hold = np.asarray(track.holding, dtype=bool)
    for k in range(hold.shape[1]):
        h = hold[:, k]
        starts = np.flatnonzero(h & ~np.concatenate(([False], h[:-1])))
        ends = np.flatnonzero(~h & np.concatenate(([False], h[:-1])))
        out += [(float(t[a]), "warning", f"agent/{k + 1}", f"agent {k + 1} holds (no neighbours)") for a in starts]
        out += [(float(t[a]), "info", f"agent/{k + 1}", f"agent {k + 1} resumes") for a in ends]
    (v_lo, v_hi), (w_lo, w_hi) = info.v_bounds, info.omega_bounds
    enforced = summary.get("saturated", True) is not False
    out_of = ((track.v < v_lo - BOUND_TOLERANCE) | (track.v > v_hi + BOUND_TOLERANCE)
              | (track.omega < w_lo - BOUND_TOLERANCE) | (track.omega > w_hi + BOUND_TOLERANCE))
    for k in range(out_of.shape[1]):
        o = out_of[:, k]
        for a in np.flatnonzero(o & ~np.concatenate(([False], o[:-1]))):
            out.append((float(t[a]), "error" if enforced else "warning", f"agent/{k + 1}",
                        f"agent {k + 1}: command (v, ω) = ({track.v[a, k]:.4g} m/s, {track.omega[a, k]:.4g} rad/s) outside "
                        f"[{v_lo:g}, {v_hi:g}] × [{w_lo:g}, {w_hi:g}]" + ("" if enforced else " (bounds not enforced)")))
    for key, level in (("settle_time_0p5_s", 0.5), ("settle_time_0p1_s", 0.1)):
        ts = summary.get(key)
        if isinstance(ts, int | float) and math.isfinite(ts):
            out.append((float(ts), "info", "metrics", f"formation error below {level:g} m from t = {float(ts):.2f} s to the end"))
    final = summary.get("final_error_m")
    if final is not None:
        out.append((t_end, "info" if summary.get("bounds_respected") else "error", "metrics",
                    f"final error {float(final):.4g} m; bounds respected: {summary.get('bounds_respected')}"))  # type: ignore[arg-type]
    if int(summary.get("final_clamp_active_steps") or 0) > 0:  # type: ignore[call-overload]
        out.append((t_end, "warning", "bounds", f"the last-line clamp changed {summary['final_clamp_active_steps']} commands"))
    proc = summary.get("process_run")
    if isinstance(proc, Mapping):
        if proc.get("interrupted"):
            out.append((t_end, "warning", "launcher", "the run was interrupted"))
        for ev in proc.get("events") or []:
            m = _EVENT_TIME.match(str(ev))
            out.append((float(m.group(1)), "warning", "world", m.group(2)) if m else (t_end, "warning", "world", str(ev)))
        for ev in proc.get("liveliness") or []:
            out.append((t_end, "info", "liveliness", f"(wall clock) {ev}"))
        codes = proc.get("exit_codes") or {}
        bad = {k: c for k, c in codes.items() if c not in (0, None)}
        if bad:
            out.append((t_end, "warning", "launcher", "exit codes: " + ", ".join(f"{k} {c}" for k, c in bad.items())))
    msgs = summary.get("messages")
    if isinstance(msgs, Mapping):
        total = msgs.get("total") or {}
        for what in ("rejects", "recorder_rejects"):
            for reason, n in (total.get(what) or {}).items():
                out.append((t_end, "warning", what, f"{what.replace('_', ' ')}: {reason} × {n}"))
        for what in ("network_drops", "recorder_network_drops"):  # the network's (a message overtaken), not bad input
            for reason, n in (total.get(what) or {}).items():
                out.append((t_end, "info", what, f"{what.replace('_', ' ')}: {reason} × {n}"))
        for k, g in (msgs.get("gateways") or {}).items():  # rover gateways (swarm sitl up): their last Status
            if isinstance(g, Mapping):
                counters = ", ".join(f"{name} {value}" for name, value in g.items() if name not in ("last_status", "detail"))
                out.append((t_end, "info", f"gateway/{k}", f"gateway {k} ({g.get('last_status')}): {counters}"))
    return sorted(out, key=lambda e: e[0])


def write_recording(
    path: Path,
    track: Track,
    info: RunInfo,
    *,
    summary: Mapping[str, object],
    graph: SwitchingGraphs | RangeGraph | None = None,
    attachments: Mapping[str, tuple[str, bytes]] | None = None,
) -> Path:
    """Write ``track`` to ``path`` (overwritten): every channel of :mod:`swarm.record.channels` at each
    recorded instant, :func:`run_logs` on ``/log`` in time order, the metadata record ``swarm`` and
    ``attachments`` (name → (media type, bytes)); ``summary`` is attached as ``summary.json`` unless
    given among them. ``graph`` (the run's communication graph) draws the neighbour links."""
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    path = Path(path)
    ctx = foxglove.Context()
    # zstd level 1 on the calling thread: measured (benchmarks/recording.py) half the CPU of the default level, and a smaller file
    options = MCAPWriteOptions(compression=MCAPCompression.Zstd, compression_level=1, compression_threads=0)
    writer = foxglove.open_mcap(path, allow_overwrite=True, context=ctx, writer_options=options)
    try:
        ch = SwarmChannels(ctx, info)
        links = NeighbourLinks(graph, info.n_agents) if graph is not None else None
        logs = run_logs(track, info, summary, graph)
        li = 0
        for a in range(len(track.t)):
            t = float(track.t[a])
            while li < len(logs) and logs[li][0] <= t:
                ch.log(logs[li][0], logs[li][1], logs[li][3], logs[li][2])
                li += 1
            ch.publish(track.frame(a, links.at(t, track.r[a]) if links is not None else None))
        for e in logs[li:]:
            ch.log(e[0], e[1], e[3], e[2])
        writer.write_metadata("swarm", metadata_strings(info))
        files = dict(attachments or {})
        files.setdefault("summary.json", ("application/json", json.dumps(summary, indent=2, default=_json_default).encode()))
        for name, (media_type, data) in files.items():
            writer.attach(log_time=info.epoch_ns, create_time=info.epoch_ns, name=name, media_type=media_type, data=data)
    finally:
        writer.close()
    return path


def record_result(
    path: Path,
    result,
    summary: Mapping[str, object],
    *,
    epoch_ns: int = 0,
    source: str = "sim",
    attachments: Mapping[str, tuple[str, bytes]] | None = None,
) -> Path:
    """:func:`write_recording` of the first seed of a :class:`swarm.run.RunResult` (what ``write_run_dir`` calls)."""
    iv = result.bounds.intervals
    info = RunInfo(scenario=result.scenario.scenario, mode=result.scenario.mode, n_agents=int(result.setup.d_star.shape[0]),
                   seed=int(result.seeds[0]), v_bounds=(float(iv.v_lo), float(iv.v_hi)), omega_bounds=(float(iv.omega_lo), float(iv.omega_hi)),
                   epoch_ns=int(epoch_ns), source=source)
    return write_recording(path, Track.from_result(result, 0), info, summary=summary, graph=result.setup.graph, attachments=attachments)


def metadata_strings(info: RunInfo) -> dict[str, str]:
    """The metadata record ``swarm`` (MCAP metadata values are strings)."""
    return {
        "format": FORMAT,
        "scenario": info.scenario,
        "mode": info.mode,
        "agents": str(info.n_agents),
        "seed": str(info.seed),
        "source": info.source,
        "epoch_ns": str(info.epoch_ns),
        "time_base": "log_time_ns = epoch_ns + round(t_s * 1e9)",
        "v_bounds": json.dumps(list(info.v_bounds)),
        "omega_bounds": json.dumps(list(info.omega_bounds)),
    }


def _json_default(x: object) -> object:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"cannot serialise {type(x).__name__}")


# ---- read-back ------------------------------------------------------------------------------------------


@dataclass
class Recording:
    """What :func:`read_recording` found in a ``run.mcap``."""

    arrays: dict[str, np.ndarray]  # the trajectories.npz arrays, seed axis of length 1 (+ psi_c)
    info: RunInfo
    summary: dict
    attachments: dict[str, bytes] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    message_counts: dict[str, int] = field(default_factory=dict)  # per topic, from the summary section's statistics

    def plot_summary(self) -> dict:
        """The summary the PNGs of the recorded seed use (the seed's own for a sweep)."""
        if "seed_summary.json" in self.attachments:
            return json.loads(self.attachments["seed_summary.json"])
        return self.summary


def _none_nan(x: object) -> float:
    return math.nan if x is None else float(x)  # type: ignore[arg-type]


def read_recording(path: Path) -> Recording:
    """Read ``path`` back with the ``mcap`` reader into ``trajectories.npz``'s arrays: ``t`` (T,),
    ``r`` (T, 1, N, 2), ``psi``, ``v``, ``omega``, ``theta_hat``, ``w``, ``n_neighbours``, ``holding``
    (T, 1, N), ``r0`` (T, 2), ``psi0`` (T,), ``psi_c`` (T,), ``G0`` (T, 2, 2), ``targets`` (T, 1, N, 2),
    ``error`` (T, 1), ``seeds`` (1,). Instants are the log times of ``/swarm/metrics``."""
    from mcap.reader import make_reader

    path = Path(path)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        files = {a.name: bytes(a.data) for a in reader.iter_attachments()}
        s = reader.get_summary()
        by_id = {c.id: c.topic for c in s.channels.values()} if s is not None else {}
        counts = {by_id[cid]: int(n) for cid, n in s.statistics.channel_message_counts.items()} if s is not None and s.statistics else {}
        if "swarm" not in meta:
            from swarm.errors import ConfigError

            raise ConfigError(f"{path}: no 'swarm' metadata record: not a swarm recording", "RUN_DIR")
        m = meta["swarm"]
        info = RunInfo(scenario=m["scenario"], mode=m["mode"], n_agents=int(m["agents"]), seed=int(m["seed"]),
                       v_bounds=tuple(json.loads(m["v_bounds"])), omega_bounds=tuple(json.loads(m["omega_bounds"])),
                       epoch_ns=int(m["epoch_ns"]), source=m["source"])
        N = info.n_agents
        metrics, refs, rows = [], {}, {}
        for _, channel, message in reader.iter_messages(topics=[METRICS, REFERENCE_STATE, ROVERS_STATE], log_time_order=True):
            if channel.topic == METRICS:
                metrics.append((message.log_time, json.loads(message.data)))
            elif channel.topic == REFERENCE_STATE:
                refs[message.log_time] = json.loads(message.data)
            else:
                rows[message.log_time] = message.data
    T = len(metrics)
    row_of = {ns: a for a, (ns, _) in enumerate(metrics)}
    t = np.array([_none_nan(d["t_s"]) for _, d in metrics])
    error = np.array([_none_nan(d["error_m"]) for _, d in metrics])
    r = np.full((T, N, 2), np.nan)
    targets = np.full((T, N, 2), np.nan)
    psi, v, om, th, w = (np.full((T, N), np.nan) for _ in range(5))
    nn = np.zeros((T, N), dtype=np.int64)
    hold = np.zeros((T, N), dtype=bool)
    def column(d: dict, key: str) -> np.ndarray:
        return np.array([math.nan if x is None else x for x in d[key]], dtype=float)

    for ns, data in rows.items():
        a = row_of.get(ns)
        if a is None:
            continue
        d = json.loads(data)
        cols = np.asarray(d["agent"], dtype=np.int64) - 1
        r[a, cols, 0], r[a, cols, 1] = column(d, "x_m"), column(d, "y_m")
        targets[a, cols, 0], targets[a, cols, 1] = column(d, "target_x_m"), column(d, "target_y_m")
        psi[a, cols], v[a, cols], om[a, cols] = column(d, "psi_rad"), column(d, "v_m_s"), column(d, "omega_rad_s")
        th[a, cols], w[a, cols] = column(d, "theta_hat_rad"), column(d, "w")
        nn[a, cols], hold[a, cols] = d["n_neighbours"], d["holding"]
    r0 = np.full((T, 2), np.nan)
    psi0, psi_c = np.full(T, np.nan), np.full(T, np.nan)
    G0 = np.full((T, 2, 2), np.nan)
    for a, (ns, _) in enumerate(metrics):
        d = refs.get(ns)
        if d is not None:
            r0[a] = (_none_nan(d["x_m"]), _none_nan(d["y_m"]))
            psi0[a], psi_c[a] = _none_nan(d["psi_rad"]), _none_nan(d["psi_c_rad"])
            G0[a] = np.array([_none_nan(g) for g in d["G0"]]).reshape(2, 2)
    arrays = {
        "t": t, "r": r[:, None], "psi": psi[:, None], "v": v[:, None], "omega": om[:, None], "r0": r0, "psi0": psi0, "G0": G0,
        "targets": targets[:, None], "error": error[:, None], "theta_hat": th[:, None], "w": w[:, None], "n_neighbours": nn[:, None],
        "holding": hold[:, None], "seeds": np.array([info.seed]), "psi_c": psi_c,
    }
    summary = json.loads(files["summary.json"]) if "summary.json" in files else {}
    return Recording(arrays=arrays, info=info, summary=summary, attachments=files, metadata=meta, message_counts=counts)
