"""The gateway against real ArduPilot SITL (``ardurover``), run only when ARDUPILOT_SITL names the binary.

    ARDUPILOT_SITL=$HOME/ardupilot/build/sitl/bin/ardurover \\
    ARDUPILOT_SITL_DEFAULTS=$HOME/ardupilot/Tools/autotest/default_params/rover.parm,$HOME/ardupilot/Tools/autotest/default_params/rover-skid.parm \\
    .venv/bin/pytest tests/gateways/test_real_sitl.py -s

The SITL command line follows libraries/AP_HAL_SITL/SITL_cmdline.cpp: ``--model rover-skid`` (SimRover,
skid-steered), ``-I N`` (every port + 10·N, so SERIAL0 is TCP 5760 + 10·N), ``--home LAT,LON,ALT,YAW``,
``--defaults FILE[,FILE]``, ``--speedup``, ``-w`` (wipe the stored parameters so the defaults apply).
Without ARDUPILOT_SITL_DEFAULTS a minimal defaults file is written: the skid-steer outputs of
Tools/autotest/default_params/rover-skid.parm (SERVO1_FUNCTION 73, SERVO3_FUNCTION 74) and the small
accelerometer offsets rover.parm sets so the INS counts as calibrated.

SITL's EKF needs about 40 s before it can arm (ARDUPILOT_SITL_SPEEDUP shortens the wall time), so this
test takes about a minute at speed-up 1: it is the one test here that is not "well under 30 s".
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

import pytest
from conftest import HOME

from gateways.mavlink.gateway import GatewayConfig, LimitPolicy, RoverGateway, SaturationBounds

SITL = os.environ.get("ARDUPILOT_SITL")
pytestmark = [
    pytest.mark.processes,
    pytest.mark.slow,
    pytest.mark.skipif(not SITL, reason="set ARDUPILOT_SITL to the path of an ardurover SITL binary"),
]

MINIMAL_DEFAULTS = """\
SERVO1_FUNCTION 73
SERVO3_FUNCTION 74
INS_ACCOFFS_X 0.001
INS_ACCOFFS_Y 0.001
INS_ACCOFFS_Z 0.001
INS_ACCSCAL_X 1.001
INS_ACCSCAL_Y 1.001
INS_ACCSCAL_Z 1.001
INS_ACC2OFFS_X 0.001
INS_ACC2OFFS_Y 0.001
INS_ACC2OFFS_Z 0.001
INS_ACC2SCAL_X 1.001
INS_ACC2SCAL_Y 1.001
INS_ACC2SCAL_Z 1.001
"""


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


def test_sitl_turns_counter_clockwise_at_the_commanded_rate(tmp_path: Path):
    binary = Path(SITL or "")
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        pytest.fail(f"ARDUPILOT_SITL={SITL!r} is not an executable file")
    defaults = os.environ.get("ARDUPILOT_SITL_DEFAULTS")
    if not defaults:
        path = tmp_path / "rover-skid-minimal.parm"
        path.write_text(MINIMAL_DEFAULTS)
        defaults = str(path)
    speedup = float(os.environ.get("ARDUPILOT_SITL_SPEEDUP", "1"))
    instance = _free_instance()
    home = f"{HOME[0]},{HOME[1]},{HOME[2]},0"
    log_path = tmp_path / "sitl.log"
    cmd = [str(binary), "--model", "rover-skid", "-I", str(instance), "--home", home, "--defaults", defaults, "--speedup", str(speedup), "-w"]
    with log_path.open("w") as log:
        process = subprocess.Popen(cmd, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT)
    try:
        asyncio.run(_drive(5760 + 10 * instance, speedup))
    except BaseException:
        print(log_path.read_text()[-4000:])
        raise
    finally:
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(10)


async def _drive(port: int, speedup: float) -> None:
    config = GatewayConfig(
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
    async with asyncio.timeout(240.0), RoverGateway(config) as gw:
        await gw.preflight()
        await gw.take_control()
        poses = []
        async with gw.poses() as stream:
            deadline = time.monotonic() + 10.0 / speedup  # 10 s of vehicle time
            while time.monotonic() < deadline:
                gw.submit_command(1.0, 0.3, time.monotonic())
                try:
                    async with asyncio.timeout(0.1):
                        poses.append(await anext(stream))
                except TimeoutError:
                    pass
        await gw.release_control(set_hold=True)
    # the rate over the last 6 s of vehicle time (after the speed and turn rate have settled)
    end_ms = poses[-1].time_boot_ms
    settled = [p for p in poses if p.time_boot_ms >= end_ms - 6000]
    turned = sum(math.remainder(b.heading_rad - a.heading_rad, 2 * math.pi) for a, b in itertools.pairwise(settled))
    rate = turned / ((settled[-1].time_boot_ms - settled[0].time_boot_ms) / 1000.0)
    print(f"\nSITL turn rate {rate:.3f} rad/s (commanded +0.3, counter-clockwise)")
    assert rate > 0.0, "the rover turned clockwise: the sign of ω is wrong"
    assert rate == pytest.approx(0.3, abs=0.08)
