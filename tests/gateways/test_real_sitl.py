"""The gateway against real ArduPilot SITL (``ardurover``), run only when ARDUPILOT_SITL names the binary.

    ARDUPILOT_SITL=$HOME/ardupilot/build/sitl/bin/ardurover \\
    ARDUPILOT_SITL_PRELOAD=/path/to/bind_loopback.so \\
    .venv/bin/pytest tests/gateways/test_real_sitl.py -s

The SITL command line is the launcher's (``deploy/sitl/launch.py`` ``sitl_argv``, after
libraries/AP_HAL_SITL/SITL_cmdline.cpp): ``--model rover-skid`` (SimRover, skid-steered), ``-I N``
(every port + 10·N, so SERIAL0 is TCP 5760 + 10·N), ``--home LAT,LON,ALT,YAW``, ``--defaults
FILE[,FILE]``, ``--speedup``, ``-w`` (wipe the stored parameters so the defaults apply). The defaults
are the project's own ``deploy/sitl/rover-skid.parm`` (what ``swarm sitl up`` passes), or
ARDUPILOT_SITL_DEFAULTS (comma-separated files). SITL binds every interface: ARDUPILOT_SITL_PRELOAD
names an ``LD_PRELOAD`` library for it (a shim that rewrites wildcard binds to 127.0.0.1); each test
prints a warning when its SITL listens beyond loopback.

SITL's EKF needs about 40 s before it can arm (ARDUPILOT_SITL_SPEEDUP shortens the wall time), so each
test takes about a minute at speed-up 1.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import socket
import subprocess
import time
from pathlib import Path

import msgspec
import pytest
from gateway_helpers import HOME

from gateways.mavlink.gateway import GatewayConfig, LimitPolicy, RoverGateway, SaturationBounds
from swarm.cli.sitl import load_launcher
from swarm.errors import GatewayError

SITL = os.environ.get("ARDUPILOT_SITL")
pytestmark = [
    pytest.mark.processes,
    pytest.mark.slow,
    pytest.mark.skipif(not SITL, reason="set ARDUPILOT_SITL to the path of an ardurover SITL binary"),
]
LAUNCH = load_launcher()


def _defaults() -> str:
    return os.environ.get("ARDUPILOT_SITL_DEFAULTS") or str(LAUNCH.default_params_file("rover-skid"))


def _free_instance() -> int:
    """The lowest SITL instance whose TCP ports 5760+10·i .. 5763+10·i are all free on 127.0.0.1."""
    for instance in range(0, 50):
        try:
            for offset in range(4):
                with socket.socket() as s:
                    s.bind(("127.0.0.1", 5760 + 10 * instance + offset))
        except OSError:
            continue
        return instance
    raise AssertionError("no free SITL instance")


def _start_sitl(tmp_path: Path, defaults: str) -> tuple[subprocess.Popen, int, float, Path]:
    binary = Path(SITL or "")
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        pytest.fail(f"ARDUPILOT_SITL={SITL!r} is not an executable file")
    speedup = float(os.environ.get("ARDUPILOT_SITL_SPEEDUP", "1"))
    instance = _free_instance()
    home = f"{HOME[0]},{HOME[1]},{HOME[2]},0"
    cmd = LAUNCH.sitl_argv(binary, model="rover-skid", index=instance, home=home, sysid=1, defaults=defaults.split(","),
                           speedup=speedup)
    env = dict(os.environ)
    if os.environ.get("ARDUPILOT_SITL_PRELOAD"):
        env["LD_PRELOAD"] = os.environ["ARDUPILOT_SITL_PRELOAD"]
    log_path = tmp_path / "sitl.log"
    with log_path.open("w") as log:
        process = subprocess.Popen(cmd, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT, env=env)
    port = 5760 + 10 * instance
    deadline = time.monotonic() + 30.0
    while not LAUNCH.port_open(port) and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)  # waiting for another process to listen: nothing to wait on but the port
    wide = LAUNCH.listening_beyond_loopback(process.pid)
    if wide:
        print(f"warning: SITL listens beyond loopback: {wide} (set ARDUPILOT_SITL_PRELOAD)")
    return process, port, speedup, log_path


def _stop(process: subprocess.Popen) -> None:
    process.terminate()
    try:
        process.wait(10)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(10)


def test_sitl_turns_counter_clockwise_at_the_commanded_rate(tmp_path: Path):
    process, port, speedup, log_path = _start_sitl(tmp_path, _defaults())
    try:
        asyncio.run(_drive(port, speedup))
    except BaseException:
        print(log_path.read_text()[-4000:])
        raise
    finally:
        _stop(process)


@pytest.mark.parametrize("trim_tau_s", [5.0, 0.0])
def test_the_motion_trim_makes_sitl_drive_the_command(tmp_path: Path, trim_tau_s: float):
    """A circle at (0.4 m/s, 0.1 rad/s) for 50 s of vehicle time. Measured without the trim
    (benchmarks/sitl_response.py --profile circle, 1 s chords): SITL's positions advance 0.9 % and its
    heading turns 1.3 % faster than commanded. With the motion trim (gateway/trim.py) the last 15 s are
    within 0.4 % in speed and 0.6 % in turn rate; without it, the same rover is more than 0.5 % fast
    (the case where it must say no)."""
    process, port, speedup, log_path = _start_sitl(tmp_path, _defaults())
    try:
        async def circle():
            config = msgspec.structs.replace(_config(port, speedup), motion_trim_tau_s=trim_tau_s)
            async with asyncio.timeout(300.0), RoverGateway(config) as gw:
                await gw.preflight()
                await gw.take_control()
                poses = await _command_for(gw, 0.4, 0.1, 50.0 / speedup, poll_s=0.05)
                stats = gw.stats()
                await gw.release_control(set_hold=True)
            return poses, stats

        poses, stats = asyncio.run(circle())
        end_ms = poses[-1].time_boot_ms
        last = [p for p in poses if p.time_boot_ms >= end_ms - 15000]
        span = (last[-1].time_boot_ms - last[0].time_boot_ms) / 1000.0
        rate = sum(math.remainder(b.heading_rad - a.heading_rad, 2 * math.pi) for a, b in itertools.pairwise(last)) / span
        # the path from 1 s chords: lat/lon have a resolution of 1.1 cm, so the 2 cm steps between poses
        # would add their noise to the length (0.5 % here); a 40 cm chord of this circle is 0.04 % short of its arc
        chords = [last[0]]
        for p in last:
            if p.time_boot_ms - chords[-1].time_boot_ms >= 1000:
                chords.append(p)
        length = sum(math.hypot(b.east_m - a.east_m, b.north_m - a.north_m) for a, b in itertools.pairwise(chords))
        speed = length / ((chords[-1].time_boot_ms - chords[0].time_boot_ms) / 1000.0)
        print(f"\ntrim {trim_tau_s}: speed {speed:.4f} m/s (0.4), turn {rate:.4f} rad/s (0.1), "
              f"scales {stats.trim_speed_scale:.4f} / {stats.trim_turn_scale:.4f}, samples {stats.trim_samples}")
        if trim_tau_s > 0:
            assert speed == pytest.approx(0.4, rel=0.004) and rate == pytest.approx(0.1, rel=0.006)
            assert stats.trim_samples > 0 and not stats.trim_clamped
        else:
            assert speed > 0.4 * 1.005 and stats.trim_samples == 0
    except BaseException:
        print(log_path.read_text()[-4000:])
        raise
    finally:
        _stop(process)


def test_a_refused_arm_carries_ardupilots_own_reason(tmp_path: Path):
    """Without the accelerometer calibration of the project's defaults, SITL refuses to arm and says why
    ("Arm: 3D Accel calibration needed", after the ACK): the gateway's error carries it (issue 15)."""
    skid_only = tmp_path / "skid-only.parm"
    skid_only.write_text("SERVO1_FUNCTION 73\nSERVO3_FUNCTION 74\n")
    process, port, speedup, log_path = _start_sitl(tmp_path, str(skid_only))
    try:
        async def refused() -> str:
            async with asyncio.timeout(240.0), RoverGateway(_config(port, speedup)) as gw:
                await gw.preflight()
                with pytest.raises(GatewayError) as info:
                    await gw.take_control()
                return str(info.value)

        text = asyncio.run(refused())
        print(f"\n{text}")
        assert "refused to arm" in text and "Arm: 3D Accel calibration needed" in text
    except BaseException:
        print(log_path.read_text()[-4000:])
        raise
    finally:
        _stop(process)


def _config(port: int, speedup: float) -> GatewayConfig:
    return GatewayConfig(
        endpoint=f"tcp:127.0.0.1:{port}",
        vehicle_sysid=1,
        bounds=SaturationBounds(v_min_m_s=-1.0, v_max_m_s=1.5, omega_min_rad_s=-1.0, omega_max_rad_s=1.0),
        anchor_lat_deg=HOME[0],
        anchor_lon_deg=HOME[1],
        anchor_alt_m=HOME[2],
        limit_policy=LimitPolicy.LOWER,
        link_up_timeout_s=60.0,
        ekf_timeout_s=120.0 / speedup,
        param_timeout_s=10.0,
        backoff_initial_s=0.2,
        backoff_max_s=2.0,
    )


async def _command_for(gw: RoverGateway, v_m_s: float, omega_rad_s: float, seconds: float, poll_s: float) -> list:
    """Submit (v, ω) for ``seconds`` of wall time, a fresh command at least every ``poll_s``, like a
    controller would; returns every pose the gateway published meanwhile."""
    poses = []
    async with gw.poses() as stream:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            gw.submit_command(v_m_s, omega_rad_s, time.monotonic())
            try:
                async with asyncio.timeout(poll_s):  # the next pose, or the next command after poll_s
                    poses.append(await anext(stream))
            except TimeoutError:
                pass
    return poses


async def _drive(port: int, speedup: float) -> None:
    config = _config(port, speedup)
    async with asyncio.timeout(240.0), RoverGateway(config) as gw:
        await gw.preflight()
        await gw.take_control()
        poses = await _command_for(gw, 1.0, 0.3, 10.0 / speedup, poll_s=0.1)  # 10 s of vehicle time
        await gw.release_control(set_hold=True)
    # the rate over the last 6 s of vehicle time (after the speed and turn rate have settled)
    end_ms = poses[-1].time_boot_ms
    settled = [p for p in poses if p.time_boot_ms >= end_ms - 6000]
    turned = sum(math.remainder(b.heading_rad - a.heading_rad, 2 * math.pi) for a, b in itertools.pairwise(settled))
    rate = turned / ((settled[-1].time_boot_ms - settled[0].time_boot_ms) / 1000.0)
    print(f"\nSITL turn rate {rate:.3f} rad/s (commanded +0.3, counter-clockwise)")
    assert rate > 0.0, "the rover turned clockwise: the sign of ω is wrong"
    assert rate == pytest.approx(0.3, abs=0.08)
