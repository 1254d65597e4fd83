"""A scenario in ``swarm sim`` and on N ArduPilot SITL rovers, side by side (issue 15, docs/performance.md).

    .venv/bin/python benchmarks/sitl.py --config configs/rovers5_turn.toml --ardurover PATH/ardurover \\
        [--sitl-preload SHIM.so] [--defaults FILES] [--out benchmarks/results_sitl.json] [--keep DIR]

Runs ``swarm sim CONFIG`` and then ``swarm sitl up --config CONFIG --ardurover …`` (every
``[[gateway.rovers]]`` entry: configs/rovers5_turn.toml has 5, configs/rovers10_turn.toml 10) and
reports, from both run directories' ``summary.json`` and ``trajectories.npz``:

- settle times below 0.5 m and 0.1 m, the final error, and the *residual*: the mean and the largest
  formation error over the last 30 s of swarm time;
- per gateway (SITL run): the setpoint rate (setpoints written / time in control, and the gateway's
  rate over its last 2 s), submit → bytes latency p50/p99 (the gateway's last 2000 commands), the
  reject counters;
- CPU per rover: user + system seconds of each SITL, gateway and agent process (``/proc/<pid>/stat``,
  sampled every second while the swarm runs, so a process's last second is not counted) divided by the
  swarm time they ran, i.e. cores per rover; and the 1-minute load average before and after.

The machine's load matters: on two shared cores SITL rovers compete with everything else, so the
load average is printed next to every number.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float | None:
    """utime + stime of ``pid`` in seconds, or None when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _lines(stream, into: list, as_json: bool) -> None:
    for line in stream:
        if not as_json:
            into.append(line)
        elif line.startswith("{"):
            with contextlib.suppress(ValueError):
                into.append(json.loads(line))


def residual(run_dir: Path, window_s: float = 30.0) -> dict:
    z = np.load(run_dir / "trajectories.npz")
    t, e = z["t"], z["error"][:, 0]
    last = t >= t[-1] - window_s
    return {"t_end_s": float(t[-1]), "residual_mean_m": float(np.mean(e[last])), "residual_max_m": float(np.max(e[last])),
            "error_every_10s_m": [round(float(e[np.argmin(np.abs(t - x))]), 3) for x in np.arange(0.0, t[-1] + 1e-9, 10.0)]}


def run_sim(config: Path, out: Path) -> dict:
    cmd = [sys.executable, "-m", "swarm", "sim", str(config), "--out", str(out), "--json"]
    p = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=1800)
    if p.returncode not in (0, 3):
        raise SystemExit(f"swarm sim failed ({p.returncode}): {p.stderr[-2000:]}")
    s = json.loads((out / "summary.json").read_text())
    return {"command": " ".join(cmd), **_core(s), **residual(out)}


def _core(s: dict) -> dict:
    keys = ("settle_time_0p5_s", "settle_time_0p1_s", "final_error_m", "bounds_respected", "max_abs_v_m_s", "max_abs_omega_rad_s",
            "diverged", "failure")
    return {k: s.get(k) for k in keys}


def run_sitl(config: Path, out: Path, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, "-m", "swarm", "sitl", "up", "--config", str(config), "--ardurover", args.ardurover,
           "--run-dir", str(out), "--json", "--ready-timeout", "400"]
    if args.sitl_preload:
        cmd += ["--sitl-preload", args.sitl_preload]
    if args.defaults:
        cmd += ["--defaults", args.defaults]
    load0 = os.getloadavg()
    process = subprocess.Popen(cmd, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    events: list[dict] = []
    errors: list[str] = []
    readers = [threading.Thread(target=_lines, args=(process.stdout, events, True), daemon=True),
               threading.Thread(target=_lines, args=(process.stderr, errors, False), daemon=True)]
    for r in readers:
        r.start()
    cpu: dict[str, tuple[float, float]] = {}  # name → (first sample, last sample)
    while not any(e.get("event") == "up" for e in events):  # the launcher prints "up" once everything runs
        if process.poll() is not None:
            for r in readers:
                r.join(5)
            raise SystemExit(f"swarm sitl up did not come up ({process.returncode}): {''.join(errors)[-3000:]}")
        time.sleep(0.2)  # polling another process's output, collected by the reader thread
    up = next(e for e in events if e.get("event") == "up")
    pids, t_up = up["pids"], time.monotonic()
    sample_t: dict[str, tuple[float, float]] = {}
    load_mid = None
    while process.poll() is None:
        now = time.monotonic()
        for name, pid in pids.items():
            c = cpu_s(pid)
            if c is None:
                continue
            first = cpu.get(name, (c, c))[0]
            cpu[name] = (first, c)
            sample_t[name] = (sample_t.get(name, (now, now))[0], now)
        if load_mid is None and t_up is not None and now - t_up > 60.0:
            load_mid = os.getloadavg()
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(1.0)
    load1 = os.getloadavg()
    for r in readers:
        r.join(10)
    if process.returncode not in (0, 3):
        raise SystemExit(f"swarm sitl up failed ({process.returncode}): {''.join(errors)[-3000:]}")
    s = json.loads((out / "summary.json").read_text())
    gws = s["messages"]["gateways"]
    launch = json.loads((out / "launch.json").read_text())
    controlled = launch["controlled_s"]

    def cores(name: str) -> float | None:
        if name not in cpu or sample_t[name][1] <= sample_t[name][0]:
            return None
        return (cpu[name][1] - cpu[name][0]) / (sample_t[name][1] - sample_t[name][0])

    n = len(gws)
    per_rover = {}
    for k in sorted(gws, key=int):
        g = gws[k]
        per_rover[k] = {
            "setpoints_per_s_in_control": g["setpoints_sent"] / controlled if controlled else None,
            "setpoint_rate_last_2s_hz": g["setpoint_rate_mhz"] / 1000.0,
            "latency_p50_ms": g["latency_p50_us"] / 1000.0,
            "latency_p99_ms": g["latency_p99_us"] / 1000.0,
            "latency_samples": g["latency_samples"],
            "rejects": {c: v for c, v in g.items() if c.startswith("reject_")},
            "cpu_cores": {"sitl": cores(f"sitl-{k}"), "gateway": cores(f"gateway-{k}"), "agent": cores(f"agent-{k}")},
        }
    totals = {part: [r["cpu_cores"][part] for r in per_rover.values() if r["cpu_cores"][part] is not None]
              for part in ("sitl", "gateway", "agent")}
    return {
        "command": " ".join(cmd),
        "rovers": n,
        "load_average_1min": {"before": load0[0], "one_minute_into_the_run": (load_mid or load1)[0], "after": load1[0]},
        **_core(s),
        **residual(out),
        "total_rejects": s["messages"]["total"]["rejects"],
        "per_rover": per_rover,
        "cpu_cores_per_rover_mean": {part: float(np.mean(v)) if v else None for part, v in totals.items()},
        "cpu_cores_router_reference": {"router": cores("router"), "reference": cores("reference")},
        "events": s["process_run"]["events"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(REPO_ROOT / "configs" / "rovers5_turn.toml"))
    ap.add_argument("--ardurover", default=os.environ.get("ARDUPILOT_SITL"))
    ap.add_argument("--sitl-preload", default=os.environ.get("ARDUPILOT_SITL_PRELOAD"))
    ap.add_argument("--defaults", help="comma-separated SITL parameter files (default: the launcher's)")
    ap.add_argument("--out", help="append the result to this JSON file (a list)")
    ap.add_argument("--keep", help="keep the run directories here (default: a temporary directory)")
    ap.add_argument("--skip-sim", action="store_true")
    args = ap.parse_args()
    if not args.ardurover:
        raise SystemExit("give --ardurover or set ARDUPILOT_SITL")
    config = Path(args.config).resolve()
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-sitl-"))
    base.mkdir(parents=True, exist_ok=True)
    result = {"config": str(config.relative_to(REPO_ROOT)) if config.is_relative_to(REPO_ROOT) else str(config),
              "date": time.strftime("%Y-%m-%d %H:%M"), "cores": os.cpu_count()}
    if not args.skip_sim:
        result["sim"] = run_sim(config, base / "sim")
    result["sitl"] = run_sitl(config, base / "sitl", args)
    print(json.dumps(result, indent=1))
    sim, sitl = result.get("sim"), result["sitl"]
    print(f"\n{result['config']}: {sitl['rovers']} rovers; load average {sitl['load_average_1min']}")
    for name, r in (("swarm sim", sim), ("SITL", sitl)):
        if r is None:
            continue
        print(f"  {name:9s}: settle 0.5 m {r['settle_time_0p5_s']} s, 0.1 m {r['settle_time_0p1_s']} s; final {r['final_error_m']:.4f} m; "
              f"residual (last 30 s) mean {r['residual_mean_m']:.4f} m, max {r['residual_max_m']:.4f} m")
    rates = [r["setpoints_per_s_in_control"] for r in sitl["per_rover"].values()]
    p50 = [r["latency_p50_ms"] for r in sitl["per_rover"].values()]
    p99 = [r["latency_p99_ms"] for r in sitl["per_rover"].values()]
    print(f"  setpoints {min(rates):.1f}-{max(rates):.1f} /s; submit→bytes p50 {min(p50):.2f}-{max(p50):.2f} ms, "
          f"p99 {min(p99):.2f}-{max(p99):.2f} ms; CPU cores per rover {sitl['cpu_cores_per_rover_mean']}; rejects {sitl['total_rejects']}")
    if args.out:
        path = Path(args.out)
        doc = json.loads(path.read_text()) if path.is_file() else []
        doc.append(result)
        path.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
