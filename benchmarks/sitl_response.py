"""How one ArduPilot Rover follows (v, ω) steps through the gateway (issue 15, docs/performance.md).

    ARDUPILOT_SITL=PATH/ardurover .venv/bin/python benchmarks/sitl_response.py \\
        [--defaults deploy/sitl/rover-skid.parm[,MORE.parm]] [--param NAME=VALUE]... [--preload SHIM.so] \\
        [--profile default|speed|turn] [--out FILE.json] [--standin]

Starts one SITL (``--model rover-skid``, the launcher's command line and defaults file) or, with
``--standin``, the MAVLink stand-in; takes control with :class:`RoverGateway` and submits each step
of the profile at 20 Hz, recording every telemetry pose (GLOBAL_POSITION_INT + ATTITUDE: the signed
forward speed and the yaw rate, as the gateway converts them). For each step it reports the mean
speed and yaw rate over the step's second half (the steady state) against the command, and the time
after the step at which the speed and the yaw rate first reach 63 % and 90 % of the change. ``--param``
values go into one more defaults file after the others (ArduPilot applies the files in order).

One SITL needs about a minute before it arms (its EKF). Every SITL listens on 127.0.0.1 only when
``--preload`` names the loopback shim (``LD_PRELOAD``); the script checks that after the start.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from gateways.mavlink.gateway import GatewayConfig, LimitPolicy, RoverGateway, SaturationBounds  # noqa: E402
from swarm.cli.sitl import load_launcher  # noqa: E402

HOME = (-35.363261, 149.165230, 584.0)
RATE_HZ = 20.0

# (seconds, v m/s, ω rad/s CCW)
PROFILES = {
    "default": [(4, 0.0, 0.0), (8, 0.4, 0.0), (8, 0.8, 0.0), (8, 0.4, 0.0), (8, 0.4, 0.3), (8, 0.4, -0.3), (6, 0.0, 0.5), (6, 0.0, 0.0)],
    "speed": [(4, 0.0, 0.0), (8, 0.2, 0.0), (8, 0.4, 0.0), (8, 0.6, 0.0), (8, 1.0, 0.0), (8, 0.4, 0.0), (6, 0.0, 0.0)],
    "straight": [(4, 0.0, 0.0), (30, 0.4, 0.0), (4, 0.0, 0.0)],
    "circle": [(4, 0.0, 0.0), (70, 0.4, 0.1), (4, 0.0, 0.0)],
    "turn": [(4, 0.0, 0.0), (8, 0.4, 0.1), (8, 0.4, 0.3), (8, 0.4, 0.6), (8, 0.4, -0.3), (8, 0.0, 0.3), (6, 0.0, 0.0)],
}


def _write_params(params: list[str], directory: Path) -> Path | None:
    if not params:
        return None
    path = directory / "extra.parm"
    lines = []
    for item in params:
        name, sep, value = item.partition("=")
        if not sep or not name or not math.isfinite(float(value)):
            raise SystemExit(f"--param takes NAME=VALUE, got {item!r}")
        lines.append(f"{name.strip()} {float(value):g}")
    path.write_text("\n".join(lines) + "\n")
    return path


async def drive(port: int, profile: list[tuple[float, float, float]]) -> dict:
    config = GatewayConfig(
        endpoint=f"tcp:127.0.0.1:{port}",
        vehicle_sysid=1,
        bounds=SaturationBounds(v_min_m_s=-1.0, v_max_m_s=1.5, omega_min_rad_s=-1.0, omega_max_rad_s=1.0),
        anchor_lat_deg=HOME[0],
        anchor_lon_deg=HOME[1],
        anchor_alt_m=HOME[2],
        limit_policy=LimitPolicy.LOWER,
        link_up_timeout_s=60.0,
        ekf_timeout_s=180.0,
        param_timeout_s=15.0,
    )
    samples = []
    commands = []
    async with asyncio.timeout(400.0), RoverGateway(config) as gw:
        await gw.preflight()
        await gw.take_control()
        async with gw.poses() as stream:
            t0 = time.monotonic()
            collector = asyncio.create_task(_collect(stream, samples, t0))
            start = 0.0
            for seconds, v, omega in profile:
                commands.append({"t0_s": start, "t1_s": start + seconds, "v_m_s": v, "omega_rad_s": omega})
                end = start + seconds
                next_t = t0 + start
                while time.monotonic() < t0 + end:
                    gw.submit_command(v, omega, time.monotonic())
                    next_t += 1.0 / RATE_HZ
                    await asyncio.sleep(max(0.0, next_t - time.monotonic()))
                start = end
            collector.cancel()
        stats = gw.stats()
        await gw.release_control(set_hold=True)
    return {"commands": commands, "samples": samples, "setpoint_rate_hz": stats.setpoint_rate_hz,
            "latency_p50_ms": stats.latency_p50_ms, "latency_p95_ms": stats.latency_p95_ms}


async def _collect(stream, samples: list, t0: float) -> None:
    async for pose in stream:
        samples.append({"t_s": pose.stamp_monotonic_s - t0, "boot_ms": pose.time_boot_ms, "east_m": pose.east_m,
                        "north_m": pose.north_m, "heading_rad": pose.heading_rad, "speed_m_s": pose.speed_m_s,
                        "yaw_rate_rad_s": pose.yaw_rate_rad_s, "ekf_east_m": pose.ekf_east_m, "ekf_north_m": pose.ekf_north_m})


def analyse(run: dict) -> list[dict]:
    """Per step: steady-state means over the second half, and the 63 %/90 % times of the change."""
    samples = run["samples"]
    out = []
    prev = (0.0, 0.0)
    for c in run["commands"]:
        t0, t1 = c["t0_s"], c["t1_s"]
        inside = [s for s in samples if t0 <= s["t_s"] < t1]
        late = [s for s in inside if s["t_s"] >= 0.5 * (t0 + t1)]
        row = {"t0_s": t0, "v_cmd": c["v_m_s"], "omega_cmd": c["omega_rad_s"]}
        if late:
            row["v_mean"] = sum(s["speed_m_s"] for s in late) / len(late)
            row["omega_mean"] = sum(s["yaw_rate_rad_s"] for s in late) / len(late)
        for what, key, cmd, before in (("v", "speed_m_s", c["v_m_s"], prev[0]), ("omega", "yaw_rate_rad_s", c["omega_rad_s"], prev[1])):
            change = cmd - before
            if abs(change) < 1e-9:
                continue
            for frac in (0.63, 0.9):
                level = before + frac * change
                hit = next((s["t_s"] - t0 for s in inside if (s[key] - level) * math.copysign(1.0, change) >= 0.0), None)
                row[f"{what}_t{round(frac * 100)}_s"] = hit
        prev = (c["v_m_s"], c["omega_rad_s"])
        out.append(row)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ardurover", default=os.environ.get("ARDUPILOT_SITL"))
    ap.add_argument("--defaults", help="comma-separated parameter files (default: the launcher's for rover-skid)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--preload", default=os.environ.get("ARDUPILOT_SITL_PRELOAD"), help="LD_PRELOAD for SITL (the loopback shim)")
    ap.add_argument("--profile", choices=sorted(PROFILES), default="default")
    ap.add_argument("--instance", type=int, default=7, help="SITL -I (TCP 5760 + 10·I)")
    ap.add_argument("--standin", action="store_true", help="the MAVLink stand-in instead of SITL (plumbing check)")
    ap.add_argument("--out", help="write the samples and the table as JSON here")
    args = ap.parse_args()
    launch = load_launcher()
    work = Path(tempfile.mkdtemp(prefix="sitl-response-"))
    home = f"{HOME[0]},{HOME[1]},{HOME[2]},0"
    extra = _write_params(args.param, work)
    defaults = [Path(p) for p in args.defaults.split(",")] if args.defaults else [launch.default_params_file("rover-skid")]
    if extra is not None:
        defaults.append(extra)
    port = 5760 + 10 * args.instance
    env = dict(os.environ)
    if args.standin:
        argv = [sys.executable, "-m", "gateways.mavlink.standin", "--tcp", f"127.0.0.1:{port}", "--sysid", "1", f"--home={home}",
                "--defaults", ",".join(map(str, defaults))]
    else:
        if not args.ardurover:
            raise SystemExit("give --ardurover or set ARDUPILOT_SITL")
        argv = launch.sitl_argv(Path(args.ardurover), model="rover-skid", index=args.instance, home=home, sysid=1,
                                defaults=[str(p) for p in defaults])
        if args.preload:
            env["LD_PRELOAD"] = args.preload
    log = (work / "vehicle.log").open("wb")
    process = subprocess.Popen(argv, cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60.0
        while not launch.port_open(port):
            if process.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"the vehicle did not listen on {port}: {(work / 'vehicle.log').read_text()[-2000:]}")
            time.sleep(0.1)
        if not args.standin:
            wide = launch.listening_beyond_loopback(process.pid)
            if wide:
                print(f"warning: SITL listens beyond loopback on {wide}", file=sys.stderr)
        load0 = os.getloadavg()
        run = asyncio.run(drive(port, PROFILES[args.profile]))
        load1 = os.getloadavg()
    finally:
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        log.close()
    table = analyse(run)
    print(f"load average before {load0[0]:.2f}, after {load1[0]:.2f}; setpoints {run['setpoint_rate_hz']:.1f} Hz, "
          f"submit->bytes p50 {run['latency_p50_ms']:.2f} ms")
    print(f"{'t0':>5} {'v_cmd':>6} {'v_ss':>7} {'v_t63':>6} {'v_t90':>6} {'w_cmd':>6} {'w_ss':>7} {'w_t63':>6} {'w_t90':>6}")
    for r in table:
        def f(key: str, fmt: str = "6.2f", r: dict = r) -> str:
            value = r.get(key)
            return format(value, fmt) if value is not None else "     -"
        print(f"{r['t0_s']:5.0f} {r['v_cmd']:6.2f} {f('v_mean', '7.3f')} {f('v_t63_s')} {f('v_t90_s')} "
              f"{r['omega_cmd']:6.2f} {f('omega_mean', '7.3f')} {f('omega_t63_s')} {f('omega_t90_s')}")
    if args.out:
        Path(args.out).write_text(json.dumps({"argv": argv, "defaults": [str(p) for p in defaults], "params": args.param,
                                              "load": [load0, load1], "table": table, **run}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
