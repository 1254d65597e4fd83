"""Benchmarks of the swarm over faulty links (docs/network.md, docs/performance.md "Network").

    .venv/bin/python benchmarks/network.py transport [--seconds 20] [--delay-ms 100 --jitter-ms 20 --loss 0.2]
    nice .venv/bin/python benchmarks/network.py sweep --engine sim [--delays 0,50,100 --losses 0,0.2 --settings none,rate,feedforward]
    .venv/bin/python benchmarks/network.py sweep --engine realtime [--delays 0,100,200,300 --losses 0,0.2,0.4]

Writes ``benchmarks/results_network.json`` (each part its own key) and, for ``sweep``, a heat map
PNG in ``docs/img/``.

- ``transport``: which Zenoh link carries a state best between two hosts. Two routers in this
  process, as on two rovers (docs/network.md, "Field harness"): router A connects to router B
  through the fault proxy (``python -m swarm.net.proxy``: the wire between the hosts, one crossing),
  a publisher is a client of A and a subscriber a client of B, both on loopback. The publisher puts
  a 320-byte payload
  (the size of an AgentState) at 100 Hz for ``--seconds``. Measured at the subscriber (one process,
  one monotonic clock): the time until router A has its first link to B (and all of them), the time from declaring the
  subscriber to its first sample (the declaration crosses the lossy link too), the fraction
  delivered, the one-way latency of what arrives (p50, p99, max), and the **age at use**: at every
  tick of a 100 Hz consumer, now − the send time of the newest sample it has (p50, p99, max, and the
  fraction of ticks whose newest sample is older than 0.5 s, the staleness limit ``--stale``). That
  last one is what an agent feels: a late state and a lost one both make it use old data.
  Links compared: ``tcp+udp`` (one session over two links, Zenoh's multilink: both sides list a
  ``tcp/`` and a ``udp/`` endpoint (router to router; a client would open only one); Zenoh sends a
  ``Reliability.BEST_EFFORT`` put on the UDP link and everything reliable, declarations included,
  on the TCP link; each of the two links through its own proxy link with the same profile),
  ``tcp`` (the proxy models a lost segment as a retransmission stall of 1.25 round trips, RACK),
  ``udp`` (datagrams, no retransmission: a lost one is gone), ``udp?rel=1`` (Zenoh's
  reliable UDP: unsecured QUIC streams, real retransmissions), ``udp?rel=1;mixed_rel=1`` (the same
  QUIC connection with a second, best-effort link of QUIC datagrams: the publisher marked
  ``Reliability.BEST_EFFORT`` goes there, declarations stay reliable), ``quic`` and
  ``quic?mixed_rel=1`` (the same with TLS: a throwaway CA from ``swarm keys``).
- ``sweep --engine sim`` (the model): Sim I in ``swarm sim`` with ``[sim.comm]`` (swarm.sim.comm; the
  numpy engine, deterministic, seed 1, 200 s), on a grid of **one-way delay per crossing** d (jitter
  ± 20% of it) × **independent loss per crossing** ℓ, for each delay-aware setting of ``--settings``
  (:data:`SIM_SETTINGS`): ``none`` (``predict = "none"``: rows used as they arrived, the thesis's
  laws on delayed data), ``rate`` (the default shift: ``predict = "publication"``, ``late = "rate"``),
  ``feedforward`` (the shift with ``late = "feedforward"``), and ``tree`` / ``tree_feedforward``
  (``rate`` / ``feedforward`` with the laws on shortest paths to the reference, ``graph.consensus =
  "tree"``: swarm.core.tree). A crossing is one link of the
  real-time harness (agent → router or router → agent): a neighbour state crosses two (2d ± 0.4d,
  lost with 1 − (1 − ℓ)²), the reference's state, the sensing and the command one (d, the same
  jitter, ℓ; comm_delay.radio_overrides). Per cell: the settle times below 0.5 m and 0.1 m, the final
  error, divergence, bounds, holding and the status (comm_delay.status: diverged, non-finite, not
  settled or settled). Cells run in ``--workers`` processes at ``--nice``. Writes ``sweep_sim`` in the
  JSON and ``docs/img/network_sweep_sim.png``.
- ``sweep --engine realtime`` (the real network): Sim I in real time (``swarm run``, one process per agent)
  through every agent's ``tcp+udp`` link of the fault proxy, on a grid of one-way delay per link
  (jitter ± 20% of it) × independent loss, for each ``predict`` mode given (``publication``: the
  delay-aware shift by the measured age; ``arrival``: by the age since arrival); per cell the settle
  time below 0.5 m from the vehicles' start, the final error, divergence, bounds, missed ticks and the
  load average (~4 min a cell). Writes ``sweep`` in the JSON and the heat maps
  ``docs/img/network_sweep.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results_network.json"
PAYLOAD_BYTES = 320
HEADER = struct.Struct("!Id")  # seq, time.monotonic() at the put


def _save(part: str, value: object) -> None:
    data = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    data[part] = value
    RESULTS.write_text(json.dumps(data, indent=2) + "\n")


def _load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


# ---- transport ---------------------------------------------------------------------------------------------
TRANSPORTS = {
    # name: (endpoint suffix, protocol through the proxy, TLS, publisher reliability)
    "tcp": ("tcp", "", "tcp", False, "reliable"),
    "udp": ("udp", "", "udp", False, "best_effort"),
    "udp?rel=1": ("udp", "?rel=1", "udp", False, "reliable"),
    "udp?rel=1;mixed_rel=1": ("udp", "?rel=1;mixed_rel=1", "udp", False, "best_effort"),
    "quic": ("quic", "", "udp", True, "reliable"),
    "quic?mixed_rel=1": ("quic", "?mixed_rel=1", "udp", True, "best_effort"),
    "tcp+udp": ("tcp+udp", "", "tcp+udp", False, "best_effort"),
}


def _zconf(mode: str, listen=(), connect=(), tls_dir: Path | None = None, router_cn: str = "router.bench"):
    import zenoh

    c = zenoh.Config()
    for path, value in (("mode", mode), ("listen/endpoints", list(listen)), ("connect/endpoints", list(connect)),
                        ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False), ("connect/timeout_ms", 60000),
                        ("transport/unicast/open_timeout", 2000), ("transport/unicast/max_links", 2)):
        c.insert_json5(path, json.dumps(value))
    if tls_dir is not None:
        c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls_dir / "ca.pem")))
        if mode == "router":
            c.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(tls_dir / f"{router_cn}.pem")))
            c.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(tls_dir / f"{router_cn}.key")))
    return c


def _free_port(kind) -> int:
    import socket

    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _ProxyProcess:
    """The fault proxy as its own process (as ``swarm run`` starts it)."""

    def __init__(self, tmp: Path, links: list[dict], seed: int) -> None:
        self.stats_path = tmp / "proxy_stats.json"
        spec = {"links": links, "seed": seed, "stats_path": str(self.stats_path)}
        path = tmp / "proxy_spec.json"
        path.write_text(json.dumps(spec))
        self.proc = subprocess.Popen([sys.executable, "-m", "swarm.net.proxy", str(path)], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)
        line = self.proc.stdout.readline()
        if not line.startswith(b"ready"):
            self.proc.kill()
            raise RuntimeError(f"proxy did not start: {self.proc.stderr.read().decode()[-500:]}")

    def stop(self) -> dict:
        self.proc.terminate()
        self.proc.wait(20)
        return json.loads(self.stats_path.read_text()) if self.stats_path.exists() else {}


def transport_trial(name: str, faults: dict, seconds: float, seed: int, tmp: Path, tls_dir: Path | None) -> dict:
    """One link kind between two routers (module docstring)."""
    import socket

    import zenoh

    proto, suffix, _, tls, reliability = TRANSPORTS[name]
    protos = ["tcp", "udp"] if proto == "tcp+udp" else [proto]
    kinds = {"tcp": socket.SOCK_STREAM, "udp": socket.SOCK_DGRAM, "quic": socket.SOCK_DGRAM}
    links, listen_b, connect_a = [], [], []
    for pr in protos:
        port_b = _free_port(kinds[pr])
        listen_b.append(f"{pr}/127.0.0.1:{port_b}{suffix}")
        port = _free_port(kinds[pr])
        links.append({"name": f"wire-{pr}", "protocol": "tcp" if pr == "tcp" else "udp", "listen": ["127.0.0.1", port],
                      "upstream": ["127.0.0.1", port_b], "index": len(links), "faults": faults})
        connect_a.append(f"{pr}/127.0.0.1:{port}{suffix}")
    local_a, local_b = _free_port(socket.SOCK_STREAM), _free_port(socket.SOCK_STREAM)
    proxy = _ProxyProcess(tmp, links, seed)
    out: dict = {"transport": name}
    tls_path = tls_dir if tls else None
    sessions = []
    try:
        # router B (its host's clients on loopback), router A connecting to B across the faulted wire;
        # QUIC names router B by its certificate: the proxy's address is 127.0.0.1 like B's
        router_b = zenoh.open(_zconf("router", [*listen_b, f"tcp/127.0.0.1:{local_b}"], tls_dir=tls_path))
        sessions.append(router_b)
        t0 = time.monotonic()
        router_a = zenoh.open(_zconf("router", [f"tcp/127.0.0.1:{local_a}"], connect_a, tls_dir=tls_path))
        sessions.append(router_a)
        while not any(True for _ in router_a.info.links()) and time.monotonic() - t0 < 60.0:
            time.sleep(0.01)
        out["open_s"] = round(time.monotonic() - t0, 3)
        t_all = time.monotonic()
        while len(list(router_a.info.links())) < len(protos) and time.monotonic() - t_all < 60.0:
            time.sleep(0.01)
        out["all_links_s"] = round(time.monotonic() - t0, 3)
        out["links"] = [str(link).split(", group")[0].split("src: ")[-1] for link in router_a.info.links()]
        pub_s = zenoh.open(_zconf("client", connect=[f"tcp/127.0.0.1:{local_a}"]))
        sessions.append(pub_s)
        sub_s = zenoh.open(_zconf("client", connect=[f"tcp/127.0.0.1:{local_b}"]))
        sessions.append(sub_s)
        arrivals: list[tuple[int, float, float]] = []
        lock = threading.Lock()

        def on_sample(sample) -> None:
            now = time.monotonic()
            seq, sent = HEADER.unpack_from(bytes(sample.payload))
            with lock:
                arrivals.append((seq, sent, now))

        rel = zenoh.Reliability.BEST_EFFORT if reliability == "best_effort" else zenoh.Reliability.RELIABLE
        publisher = pub_s.declare_publisher("bench/state", reliability=rel, congestion_control=zenoh.CongestionControl.DROP)
        t_declare = time.monotonic()
        sub_s.declare_subscriber("bench/state", on_sample)
        pad = bytes(PAYLOAD_BYTES - HEADER.size)
        period = 0.01
        seq = 0
        first = None
        # warm-up: until the subscriber's declaration has crossed the lossy wire (its first sample), at most 30 s
        deadline = time.monotonic() + 30.0
        next_t = time.monotonic()
        while time.monotonic() < deadline:
            publisher.put(HEADER.pack(seq, time.monotonic()) + pad)
            seq += 1
            with lock:
                if arrivals:
                    first = arrivals[0][2]
                    break
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        out["first_sample_s"] = None if first is None else round(first - t_declare, 3)
        if first is None:
            return out
        with lock:
            arrivals.clear()
        seq0 = seq
        ages: list[float] = []
        newest = -1.0
        t_end = time.monotonic() + seconds
        next_t = time.monotonic()
        taken = 0
        while time.monotonic() < t_end:
            publisher.put(HEADER.pack(seq, time.monotonic()) + pad)
            seq += 1
            with lock:
                new = arrivals[taken:]
                taken = len(arrivals)
            for _, sent, _ in new:
                newest = max(newest, sent)
            if newest > 0:
                ages.append(time.monotonic() - newest)
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        time.sleep(1.0)  # what is still in flight
        sent_n = seq - seq0
        with lock:
            got = [(s, a - b) for s, b, a in arrivals if s >= seq0]
        uniq = {s for s, _ in got}
        lat = np.array([x for _, x in got]) if got else np.array([np.nan])
        age = np.array(ages) if ages else np.array([np.nan])
        out.update({
            "sent": sent_n, "delivered_fraction": round(len(uniq) / sent_n, 4),
            "latency_ms": {"p50": round(1e3 * float(np.percentile(lat, 50)), 1), "p99": round(1e3 * float(np.percentile(lat, 99)), 1),
                           "max": round(1e3 * float(np.max(lat)), 1)},
            "age_at_use_ms": {"p50": round(1e3 * float(np.percentile(age, 50)), 1), "p99": round(1e3 * float(np.percentile(age, 99)), 1),
                              "max": round(1e3 * float(np.max(age)), 1)},
            "ticks_older_than_0p5_s": round(float(np.mean(age > 0.5)), 4),
        })
        return out
    finally:
        for s in sessions[::-1]:
            s.close()
        out["proxy"] = {k: {d: {c: v for c, v in dd.items() if c in ("packets_in", "lost", "delivered", "retransmissions", "stall_max_s")}
                            for d, dd in link.items() if isinstance(dd, dict) and d in ("up", "down")}
                        for k, link in proxy.stop().items() if isinstance(link, dict)}


def transport(args) -> dict:
    faults = {"delay_ms": args.delay_ms, "jitter_ms": args.jitter_ms, "loss": args.loss}
    if args.burst:
        faults["loss_burst_packets"] = args.burst
    names = args.transports.split(",") if args.transports else list(TRANSPORTS)
    results = {"faults": faults, "seconds": args.seconds, "load_average_before": _load_average(), "trials": []}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        tls_dir = None
        if any(TRANSPORTS[n][3] for n in names):
            tls_dir = tmp / "keys"
            for cmd in (["keys", "init", "--dir", str(tls_dir), "--name", "bench"],
                        ["keys", "issue", "router", "--host", "127.0.0.1", "--dir", str(tls_dir)]):
                subprocess.run([sys.executable, "-m", "swarm", *cmd], check=True, capture_output=True)
        for name in names:
            trial = transport_trial(name, faults, args.seconds, args.seed, tmp, tls_dir)
            trial["load_average"] = _load_average()
            print(json.dumps(trial), flush=True)
            results["trials"].append(trial)
    results["load_average_after"] = _load_average()
    return results


# ---- sweep -------------------------------------------------------------------------------------------------
SIM1 = ROOT / "configs" / "sim1_natural_tracking.toml"
SWEEP_PNG = ROOT / "docs" / "img" / "network_sweep.png"


def sweep_cell(delay_ms: float, loss: float, predict: str, duration_s: float, tmp: Path) -> dict:
    """One real-time run of Sim I through faulted links (module docstring)."""
    out = tmp / f"d{delay_ms:g}-l{loss:g}-{predict}"
    faults = f"delay_ms={delay_ms:g},jitter_ms={0.2 * delay_ms:g},loss={loss:g},transport=tcp+udp"
    cmd = [sys.executable, "-m", "swarm", "run", str(SIM1), "--clock", "realtime", "--duration", f"{duration_s:g}", "--faults", faults,
           "--set", f'runtime.delay.predict="{predict}"', "--json", "--out", str(out)]
    load_before = _load_average()
    t0 = time.monotonic()
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=duration_s + 900)
    cell = {"delay_ms": delay_ms, "loss": loss, "predict": predict, "exit_code": done.returncode, "wall_s": round(time.monotonic() - t0, 1),
            "load_average_before": load_before, "load_average_after": _load_average()}
    try:
        s = json.loads((out / "summary.json").read_text())
        t = np.load(out / "trajectories.npz")["t"]
    except (OSError, ValueError) as exc:
        cell["failure"] = f"no run directory: {exc}; stderr: {done.stderr[-400:]}"
        return cell
    start = float(t[0])
    settle = s.get("settle_time_0p5_s")
    tot = s["messages"]["total"]
    cell.update({
        "start_t_s": round(start, 2), "end_t_s": round(float(t[-1]), 2),
        "settle_0p5_s": None if settle is None else round(float(settle) - start, 2),  # from the vehicles' start
        "final_error_m": s.get("final_error_m"), "diverged": s.get("diverged"), "bounds_respected": s.get("bounds_respected"),
        "divergence": (s.get("divergence") or [])[:3], "missed_ticks": tot.get("missed_ticks"), "rejects": tot.get("rejects"),
        "age_at_use_p50_ms_median": tot.get("age_at_use_p50_ms_median_over_agents"),
        "age_at_use_p99_ms_max": tot.get("age_at_use_p99_ms_max_over_agents"), "failure": s.get("failure"),
    })
    return cell


def sweep_plot(cells: list[dict], delays: list[float], losses: list[float], modes: list[str], duration_s: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(modes), figsize=(4.6 * len(modes), 7.2), squeeze=False)
    for col, mode in enumerate(modes):
        settle = np.full((len(losses), len(delays)), np.nan)
        final = np.full_like(settle, np.nan)
        for c in cells:
            if c["predict"] != mode:
                continue
            i, j = losses.index(c["loss"]), delays.index(c["delay_ms"])
            settle[i, j] = np.nan if c.get("settle_0p5_s") is None else c["settle_0p5_s"]
            fe = c.get("final_error_m")
            final[i, j] = np.nan if fe is None or c.get("diverged") else fe
        for row, (data, title, unit) in enumerate(((settle, "settle below 0.5 m", "s"), (final, "final error", "m"))):
            ax = axes[row][col]
            shown = np.log10(data) if row == 1 else data
            cmap = plt.get_cmap("viridis").with_extremes(bad="lightgrey")  # not settled, diverged, not run: said in the cell
            im = ax.imshow(np.ma.masked_invalid(shown), origin="lower", aspect="auto", cmap=cmap)
            for i in range(len(losses)):
                for j in range(len(delays)):
                    c = next((x for x in cells if x["predict"] == mode and x["loss"] == losses[i] and x["delay_ms"] == delays[j]), None)
                    if c is None:
                        text = "not run"
                    elif c.get("diverged"):
                        text = "DIVERGED"
                    elif np.isnan(data[i, j]):
                        text = f"not settled\nin {duration_s:g} s" if row == 0 else "n/a"
                    else:
                        text = f"{data[i, j]:.0f} s" if row == 0 else f"{data[i, j]:.3g} m"
                    ax.text(j, i, text, ha="center", va="center", color="k" if np.isnan(data[i, j]) else "w", fontsize=8)
            ax.set_xticks(range(len(delays)), [f"{d:g}" for d in delays])
            ax.set_yticks(range(len(losses)), [f"{int(100 * x)}%" for x in losses])
            ax.set_xlabel("one-way delay per link, ms (jitter ±20%)")
            ax.set_ylabel("loss per link")
            ax.set_title(f"predict = {mode}: {title}" + (" (log10 m)" if row == 1 else f" ({unit})"), fontsize=9)
            fig.colorbar(im, ax=ax)
    fig.suptitle("Sim I in real time through tcp+udp fault links (every agent link; two crossings agent to agent)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sweep(args) -> dict:
    delays = [float(x) for x in args.delays.split(",")]
    losses = [float(x) for x in args.losses.split(",")]
    modes = args.predict.split(",")
    plan = [(d, lo, m) for lo in losses for m in modes for d in delays]  # row by row: a stopped sweep still has whole rows
    if args.only_no_loss_for:  # the second mode on the loss-free row only (a coarse grid: stated in the JSON)
        few = [float(x) for x in args.only_delays.split(",")] if args.only_delays else delays
        plan = [(d, lo, m) for d, lo, m in plan if m not in args.only_no_loss_for.split(",") or (lo == 0.0 and d in few)]
    results = {"scenario": str(SIM1.relative_to(ROOT)), "duration_s": args.duration, "delays_ms": delays, "losses": losses,
               "modes": modes, "grid_note": args.only_no_loss_for and f"{args.only_no_loss_for}: loss 0 only, delays {args.only_delays or 'all'}",
               "load_average_before": _load_average(), "cells": []}
    with tempfile.TemporaryDirectory() as tmp:
        for d, lo, m in plan:
            cell = sweep_cell(d, lo, m, args.duration, Path(tmp))
            print(json.dumps(cell), flush=True)
            results["cells"].append(cell)
            _save(args.tag, {**results, "load_average_after": _load_average(), "complete": False})
            sweep_plot(results["cells"], delays, losses, modes, args.duration, Path(args.png) if args.png else SWEEP_PNG)
    results["load_average_after"] = _load_average()
    results["complete"] = True
    return results


# ---- sweep --engine sim: the model ------------------------------------------------------------------------
SIM_SWEEP_PNG = ROOT / "docs" / "img" / "network_sweep_sim.png"
SIM_SETTINGS = {  # name: ([runtime.delay] overrides, what it is)
    "none": (['runtime.delay.predict="none"'], 'no shift: predict = "none", rows used as they arrived (the thesis\'s laws on delayed data)'),
    "rate": (['runtime.delay.predict="publication"', 'runtime.delay.late="rate"'],
             'the default shift: predict = "publication", late = "rate" (the thesis\'s rates)'),
    "feedforward": (['runtime.delay.predict="publication"', 'runtime.delay.late="feedforward"'],
                    'the shift with late = "feedforward"'),
    "tree": (['runtime.delay.predict="publication"', 'runtime.delay.late="rate"', 'graph.consensus="tree"'],
             'the default shift on shortest paths to the reference (graph.consensus = "tree", swarm.core.tree)'),
    "tree_feedforward": (['runtime.delay.predict="publication"', 'runtime.delay.late="feedforward"', 'graph.consensus="tree"'],
                         'late = "feedforward" on shortest paths to the reference (the radio setting)'),
}
SIM_DELAYS = "0,50,75,100,125,150,200,300"
SIM_LOSSES = "0,0.1,0.2,0.3,0.4"
JITTER_FRACTION = 0.2


def sim_cell(config: str, delay_ms: float, loss: float, setting: str, extra: list[str] = ()) -> dict:
    """One ``swarm sim`` run of ``config`` with ``[sim.comm]`` radio links of ``delay_ms`` ± 20% and ``loss``
    per crossing, the delay-aware ``setting`` (module docstring) and the ``extra`` overrides."""
    from comm_delay import one, radio_overrides

    over = [*radio_overrides(delay_ms / 1e3, JITTER_FRACTION * delay_ms / 1e3, loss), *SIM_SETTINGS[setting][0], *extra]
    return {"delay_ms": delay_ms, "loss": loss, "setting": setting, **one(config, over)}


def _nice_worker(niceness: int) -> None:
    """At least ``niceness`` (not added to the parent's: ``nice -n 10 … --nice 10`` is 10)."""
    os.nice(max(0, niceness - os.nice(0)))


def sim_sweep(args, save: bool = True) -> dict:
    """The model's grid (module docstring): every cell in ``args.workers`` processes; the JSON and the heat
    map rewritten as cells finish (``save``), so a stopped sweep keeps what it had."""
    import concurrent.futures
    import multiprocessing

    from comm_delay import one

    delays = [float(x) for x in (args.delays or SIM_DELAYS).split(",")]
    losses = [float(x) for x in (args.losses or SIM_LOSSES).split(",")]
    settings = args.settings.split(",")
    unknown = [x for x in settings if x not in SIM_SETTINGS]
    if unknown:
        raise SystemExit(f"unknown setting(s) {unknown}; known: {', '.join(SIM_SETTINGS)}")
    config = str(args.config)
    png = Path(args.png) if args.png else SIM_SWEEP_PNG
    extra = [*(args.set or []), *([f"duration_s={args.duration:g}"] if args.duration is not None else [])]
    t0 = time.monotonic()
    results = {
        "engine": "swarm sim (numpy engine) with [sim.comm]: the model, not the real network",
        "scenario": str(Path(config).resolve().relative_to(ROOT)) if Path(config).resolve().is_relative_to(ROOT) else config,
        "overrides": extra, "delays_ms": delays, "losses": losses,
        "delay_axis": "one-way delay d per crossing (one link agent -> router or router -> agent, as in the real-time harness); "
                      "a neighbour state crosses two: 2d agent to agent; the reference's state, the sensing and the command one: d",
        "jitter": f"uniform ± {2 * JITTER_FRACTION:g}·d on every stream (± {JITTER_FRACTION:g}·d per crossing, twice for a state; "
                  "the model has one jitter for every stream, so the one-crossing streams get a state's)",
        "loss_axis": "independent loss ℓ per crossing: a state is lost with 1 − (1 − ℓ)², the reference, sensing and command with ℓ",
        "settings": {k: {"overrides": SIM_SETTINGS[k][0], "meaning": SIM_SETTINGS[k][1]} for k in settings},
        "settled_means": "below 0.5 m from then to the end of the run, not diverged, final error finite",
        "workers": args.workers, "nice": args.nice, "cells": [],
    }
    tag = args.tag or "sweep_sim"
    old = json.loads(RESULTS.read_text()).get(tag) if getattr(args, "resume", False) and RESULTS.exists() else None
    runs = []
    if old is not None:  # add to an earlier sweep of the same scenario and overrides: its cells kept, its axes merged
        if old.get("scenario") != results["scenario"] or old.get("overrides") != extra:
            raise SystemExit(f"--resume: {tag} in {RESULTS} is of {old.get('scenario')} with {old.get('overrides')}, not this sweep")
        results["cells"] = [c for c in old["cells"] if c.get("status") != "failed"]
        results["undelayed"], results["duration_s"] = old["undelayed"], old["duration_s"]
        runs = old.get("runs", [])
        results["settings"] = {**old["settings"], **results["settings"]}
        settings = list(results["settings"])
        results["delays_ms"] = sorted({*old["delays_ms"], *delays})
        results["losses"] = sorted({*old["losses"], *losses})
    else:
        results["undelayed"] = one(config, extra)  # undelayed, comm off: the reference settle time
        results["duration_s"] = results["undelayed"]["duration_s"]
    base = results["undelayed"]
    print(f"undelayed: {base['status']}, settle {base['settle_time_0p5_s']} s, final {base['final_error_m']}", flush=True)
    # the rows of 0, 20 and 40% loss first, each delay for every setting: a stopped sweep has whole rows of them
    first = [lo for lo in losses if lo in (0.0, 0.2, 0.4)] + [lo for lo in losses if lo not in (0.0, 0.2, 0.4)]
    done = {(c["delay_ms"], c["loss"], c["setting"]) for c in results["cells"]}
    plan = [(d, lo, m) for lo in first for d in delays for m in args.settings.split(",") if (d, lo, m) not in done]
    this_run = {"delays_ms": delays, "losses": losses, "settings": args.settings.split(","), "cells_planned": len(plan),
                "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "load_average_before": _load_average()}
    results["runs"] = [*runs, this_run]
    ctx = multiprocessing.get_context("fork")
    with concurrent.futures.ProcessPoolExecutor(max_workers=args.workers, mp_context=ctx, initializer=_nice_worker,
                                                initargs=(args.nice,)) as pool:
        futures = {pool.submit(sim_cell, config, d, lo, m, extra): (d, lo, m) for d, lo, m in plan}
        for fut in concurrent.futures.as_completed(futures):
            d, lo, m = futures[fut]
            try:
                cell = fut.result()
            except Exception as exc:  # a cell that failed is reported as failed, never as a result
                cell = {"delay_ms": d, "loss": lo, "setting": m, "status": "failed", "failure": repr(exc)}
            b = base["settle_time_0p5_s"]
            settle = cell.get("settle_time_0p5_s")
            cell["ratio_to_undelayed"] = round(settle / b, 4) if cell["status"] == "settled" and b else None
            print(json.dumps({k: cell.get(k) for k in ("setting", "delay_ms", "loss", "status", "settle_time_0p5_s",
                                                        "final_error_m", "ratio_to_undelayed", "wall_s")}), flush=True)
            results["cells"].append(cell)
            this_run["cells_done"] = this_run.get("cells_done", 0) + 1
            if save:
                results["cells"].sort(key=lambda c: (settings.index(c["setting"]), c["loss"], c["delay_ms"]))
                results["convergence_lost_ms"] = convergence_lost(results["cells"], results["losses"], settings)
                _save(tag, {**results, "complete": False})
                sim_sweep_plot(results, png)
    results["cells"].sort(key=lambda c: (settings.index(c["setting"]), c["loss"], c["delay_ms"]))
    results["convergence_lost_ms"] = convergence_lost(results["cells"], results["losses"], settings)
    this_run["load_average_after"] = _load_average()
    this_run["wall_s"] = round(time.monotonic() - t0, 1)
    n_grid = len(results["delays_ms"]) * len(results["losses"]) * len(settings)
    results["complete"] = len(results["cells"]) == n_grid  # False: a coarser grid in some rows ("not run" cells)
    results.pop("load_average_before", None)
    if save:
        sim_sweep_plot(results, png)
    return results


def convergence_lost(cells: list[dict], losses: list[float], settings: list[str]) -> dict:
    """Per setting and loss: the last delay of the grid up to which every delay settled
    (``last_settled_ms``), the first that did not (``first_lost_ms``, None: all settled) and what it did,
    and any larger delay that settled again (``settled_beyond_ms``: the loss of convergence is then
    not monotonic in the delay); None for a row with no cell run."""
    out: dict = {}
    for m in settings:
        out[m] = {}
        for lo in losses:
            by_d = {c["delay_ms"]: c for c in cells if c["setting"] == m and c["loss"] == lo}
            last, lost, what = None, None, None
            for d in sorted(by_d):  # the delays run in that row (a row may be coarser than the grid)
                c = by_d[d]
                if c["status"] != "settled":
                    lost, what = d, c["status"]
                    break
                last = d
            beyond = [d for d in sorted(by_d) if lost is not None and d > lost and by_d[d]["status"] == "settled"]
            row = {"last_settled_ms": last, "first_lost_ms": lost, "first_lost_status": what, "settled_beyond_ms": beyond}
            out[m][f"{lo:g}"] = row if by_d else None
    return out


def sim_sweep_plot(results: dict, path: Path) -> None:
    """Rows: the settings; columns: settle time below 0.5 m and final error; every cell that did not
    settle is grey with what it did written in it (DIVERGED, NON-FINITE, not settled, held)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    delays, losses, settings = results["delays_ms"], results["losses"], list(results["settings"])
    cells = results["cells"]
    dur = results["duration_s"] or (results.get("undelayed") or {}).get("duration_s")
    base = (results.get("undelayed") or {}).get("settle_time_0p5_s")
    fig, axes = plt.subplots(len(settings), 2, figsize=(11.5, 3.3 * len(settings) + 0.6), squeeze=False)
    settled = [c["settle_time_0p5_s"] for c in cells if c["status"] == "settled"]
    finals = [c["final_error_m"] for c in cells if c["status"] in ("settled", "not settled") and c.get("final_error_m")]
    settle_lim = (min(settled, default=0.0), max(max(settled, default=1.0), dur or 1.0))  # one scale for every row
    final_lim = (max(1e-4, min(finals, default=1e-3)), max(finals, default=1.0) * 1.01)
    for row, m in enumerate(settings):
        settle = np.full((len(losses), len(delays)), np.nan)
        final = np.full_like(settle, np.nan)
        texts = [["not run"] * len(delays) for _ in losses]
        ftexts = [["not run"] * len(delays) for _ in losses]
        for c in cells:
            if c["setting"] != m or c["loss"] not in losses or c["delay_ms"] not in delays:
                continue
            i, j = losses.index(c["loss"]), delays.index(c["delay_ms"])
            st = c["status"]
            fe = c.get("final_error_m")
            if st in ("settled", "not settled") and fe is not None:
                final[i, j] = fe
                ftexts[i][j] = f"{fe:.2g} m"
            if st == "settled":
                settle[i, j] = c["settle_time_0p5_s"]
                texts[i][j] = f"{c['settle_time_0p5_s']:.0f} s" + (f"\n×{c['ratio_to_undelayed']:.2f}" if c.get("ratio_to_undelayed") else "")
            else:
                word = {"diverged": "DIVERGED", "non-finite": "NON-FINITE", "failed": "FAILED"}.get(st, "not\nsettled")
                if st == "not settled" and (c.get("holding_fraction") or 0) > 0.5:
                    word = "not settled\n(held)"
                texts[i][j] = word
                if st != "not settled":
                    ftexts[i][j] = word
            if c.get("bounds_respected") is False and st in ("settled", "not settled"):
                texts[i][j] += "\nBOUNDS"
        for col, (data, txt, title, cmap_name, lim) in enumerate((
                (settle, texts, "settle below 0.5 m (s; grey: not settled)", "viridis", settle_lim),
                (final, ftexts, "final error (m, log colour)", "magma_r", final_lim))):
            ax = axes[row][col]
            cmap = plt.get_cmap(cmap_name).with_extremes(bad="#d9d9d9")
            log = col == 1
            norm = matplotlib.colors.LogNorm(*lim) if log else matplotlib.colors.Normalize(*lim)
            im = ax.imshow(np.ma.masked_invalid(data), origin="lower", aspect="auto", cmap=cmap, norm=norm)
            for i in range(len(losses)):
                for j in range(len(delays)):
                    bold = txt[i][j].startswith(("DIVERGED", "NON-FINITE", "FAILED"))
                    if bold:
                        colour = "crimson"
                    elif np.isnan(data[i, j]):
                        colour = "k"
                    else:  # black on light colours, white on dark ones
                        r, g, b, _ = cmap(norm(data[i, j]))
                        colour = "k" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "w"
                    ax.text(j, i, txt[i][j], ha="center", va="center", fontsize=6.5, color=colour, fontweight="bold" if bold else "normal")
            ax.set_xticks(range(len(delays)), [f"{d:g}" for d in delays])
            ax.set_yticks(range(len(losses)), [f"{100 * x:g}%" for x in losses])
            ax.set_xlabel("one-way delay per crossing d, ms (±20%); agent to agent 2d")
            ax.set_ylabel("loss per crossing")
            ax.set_title(f"{m}: {title}", fontsize=9)
            fig.colorbar(im, ax=ax)
    fig.suptitle(f"Model: {Path(results['scenario']).stem} in swarm sim with [sim.comm], {dur:g} s (undelayed settles at {base} s); "
                 "rows: the delay-aware settings (SIM_SETTINGS)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="part", required=True)
    t = sub.add_parser("transport")
    t.add_argument("--seconds", type=float, default=20.0)
    t.add_argument("--delay-ms", type=float, default=100.0)
    t.add_argument("--jitter-ms", type=float, default=20.0)
    t.add_argument("--loss", type=float, default=0.2)
    t.add_argument("--burst", type=float, default=None, help="mean loss burst, packets (Gilbert)")
    t.add_argument("--transports", help=f"comma list of {', '.join(TRANSPORTS)}")
    t.add_argument("--seed", type=int, default=1)
    t.add_argument("--tag", default="transport", help="key in results_network.json")
    w = sub.add_parser("sweep")
    w.add_argument("--engine", choices=("sim", "realtime"), default="sim",
                   help="sim: swarm sim with [sim.comm] (the model); realtime: swarm run through the fault proxy")
    w.add_argument("--delays", help="one-way delay per link (crossing), ms (comma list; default sim "
                   f"{SIM_DELAYS}, realtime 0,100,200,300)")
    w.add_argument("--losses", help=f"loss per link (crossing) (comma list; default sim {SIM_LOSSES}, realtime 0,0.2,0.4)")
    w.add_argument("--settings", default=",".join(SIM_SETTINGS), help="sim: delay-aware settings (comma list)")
    w.add_argument("--workers", type=int, default=2, help="sim: processes over cells")
    w.add_argument("--nice", type=int, default=10, help="sim: niceness of the worker processes")
    w.add_argument("--config", default=str(SIM1), help="sim: the scenario")
    w.add_argument("--replot", action="store_true", help="sim: run nothing; recompute convergence_lost_ms and redraw the "
                   "heat map from the JSON (after a stopped sweep)")
    w.add_argument("--resume", action="store_true", help="sim: add to the tag's earlier sweep (same scenario and overrides): "
                   "its cells are kept, only the missing ones run")
    w.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="sim: a scenario override for every run")
    w.add_argument("--predict", default="arrival,publication", help="realtime: predict modes (comma list)")
    w.add_argument("--only-no-loss-for", default="publication", help="realtime: modes run on the loss-free row only ('' for all)")
    w.add_argument("--only-delays", default="", help="realtime: the delays of those modes (default all)")
    w.add_argument("--duration", type=float, help="s (default sim: the scenario's; realtime 160)")
    w.add_argument("--tag", help="key in results_network.json (default sim: sweep_sim; realtime: sweep)")
    w.add_argument("--png", help="the heat map (default docs/img/network_sweep_sim.png or network_sweep.png)")
    args = ap.parse_args(argv)
    if args.part == "transport":
        _save(args.tag, transport(args))
    elif args.part == "sweep" and args.engine == "sim" and args.replot:
        tag = args.tag or "sweep_sim"
        res = json.loads(RESULTS.read_text())[tag]
        res["convergence_lost_ms"] = convergence_lost(res["cells"], res["losses"], list(res["settings"]))
        _save(tag, res)
        sim_sweep_plot(res, Path(args.png) if args.png else SIM_SWEEP_PNG)
    elif args.part == "sweep" and args.engine == "sim":
        _save(args.tag or "sweep_sim", sim_sweep(args))
    elif args.part == "sweep":
        args.delays = args.delays or "0,100,200,300"
        args.losses = args.losses or "0,0.2,0.4"
        args.duration = 160.0 if args.duration is None else args.duration
        args.tag = args.tag or "sweep"
        _save(args.tag, sweep(args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
