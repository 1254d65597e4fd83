"""The stand-in ArduPilot Rover as a real process, driven with real MAVLink bytes (gateways/mavlink/standin/).

Each test starts ``python -m gateways.mavlink.standin`` on a free port and talks to it with pymavlink.
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time

import pytest
from gateway_helpers import REPO_ROOT, Client, free_port
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gateways.mavlink import convert
from gateways.mavlink.convert import RoverMode

pytestmark = pytest.mark.processes

COLLECT = ("ATTITUDE", "GLOBAL_POSITION_INT", "NAMED_VALUE_FLOAT", "STATUSTEXT", "HEARTBEAT")


class Pumped(list):
    """The (receive time, message) pairs ``pump`` kept, and when it last sent."""

    last_send_s: float | None = None


def pump(client: Client, duration_s: float, send=None, rate_hz: float = 10.0) -> Pumped:
    """Read (and keep) vehicle messages for ``duration_s``, calling ``send()`` at ``rate_hz`` if given."""
    out = Pumped()
    start = time.monotonic()
    deadline = start + duration_s
    next_send = start
    while (now := time.monotonic()) < deadline:
        if send is not None and now >= next_send:
            send()
            out.last_send_s = time.monotonic()
            next_send += 1.0 / rate_hz
        wake = min(next_send, deadline) if send is not None else deadline
        msg = client.conn.recv_match(blocking=True, timeout=max(0.001, wake - time.monotonic()))
        if msg is not None and msg.get_srcSystem() == 1 and msg.get_type() in COLLECT:
            out.append((time.monotonic(), msg))
    return out


def statustexts(msgs) -> list[str]:
    """STATUSTEXT texts, long ones reassembled from their chunks (MAVLink 2 id / chunk_seq)."""
    texts, chunks = [], {}
    for _, m in msgs:
        if m.get_type() != "STATUSTEXT":
            continue
        if m.id == 0:
            texts.append(m.text)
            continue
        chunks.setdefault(m.id, []).append(m.text)
        if len(m.text) < 50:  # a short chunk is the last
            texts.append("".join(chunks.pop(m.id)))
    return texts


def values(msgs, name):
    return [(t, m.value) for t, m in msgs if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == name]


def headings(msgs):
    """(vehicle time s, ψ, NED yawspeed) from ATTITUDE: the vehicle's clock, immune to receive jitter."""
    return [(m.time_boot_ms / 1000.0, float(convert.ned_yaw_to_math_heading(m.yaw)), m.yawspeed) for _, m in msgs if m.get_type() == "ATTITUDE"]


def guided_and_armed(client: Client) -> None:
    assert client.wait_ekf_ready(10.0)
    assert client.set_mode(RoverMode.GUIDED) == mavlink2.MAV_RESULT_ACCEPTED
    assert client.arm() == mavlink2.MAV_RESULT_ACCEPTED  # ArduPilot acks once it is done


def unwrap_delta(a: float, b: float) -> float:
    return math.remainder(b - a, 2 * math.pi)


# --- identity, modes, arming -----------------------------------------------------------------------------
def test_heartbeat_identifies_an_ardupilot_rover(standin_factory, client_factory):
    s = standin_factory(sysid=7)
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    c.target_system = 7
    hb = c.recv("HEARTBEAT", 3.0)
    assert hb is not None
    assert hb.type == mavlink2.MAV_TYPE_GROUND_ROVER
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.custom_mode == RoverMode.MANUAL
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.get_srcComponent() == mavlink2.MAV_COMP_ID_AUTOPILOT1
    assert c.conn.WIRE_PROTOCOL_VERSION == "2.0" and hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 framing


def test_arming_is_refused_until_the_ekf_is_ready(standin_factory, client_factory):
    s = standin_factory(extra=["--gps-delay-s", "0.5", "--origin-delay-s", "1.0", "--ekf-delay-s", "2.0"])
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    assert c.recv("HEARTBEAT", 3.0) is not None
    assert c.set_mode(RoverMode.GUIDED) == mavlink2.MAV_RESULT_ACCEPTED  # disarmed: any mode is allowed
    assert c.arm() == mavlink2.MAV_RESULT_FAILED
    assert not [m for m in c.statustexts if m.text.startswith("Arm:")]  # ArduPilot: the reason follows the ACK
    reason = c.recv("STATUSTEXT", 2.0, lambda m: m.text.startswith("Arm: "))
    assert reason is not None and reason.severity == mavlink2.MAV_SEVERITY_CRITICAL
    # the EKF evolves: GPS fix, origin, then "using GPS"
    origin = c.recv("GPS_GLOBAL_ORIGIN", 5.0)
    assert origin is not None and origin.latitude == pytest.approx(47.397742e7, abs=2)
    assert c.wait_ekf_ready(5.0)
    assert c.arm() == mavlink2.MAV_RESULT_ACCEPTED
    assert c.recv("HEARTBEAT", 3.0, lambda m: m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED) is not None


def test_set_mode_message_is_acked_with_its_message_id(standin_factory, client_factory):
    s = standin_factory()
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    c.send(mavlink2.MAVLink_set_mode_message(1, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, RoverMode.HOLD))
    ack = c.recv("COMMAND_ACK", 3.0, lambda m: m.command == mavlink2.MAVLINK_MSG_ID_SET_MODE)
    assert ack is not None and ack.result == mavlink2.MAV_RESULT_ACCEPTED
    assert c.recv("HEARTBEAT", 3.0, lambda m: m.custom_mode == RoverMode.HOLD) is not None
    assert c.set_mode(42) == mavlink2.MAV_RESULT_FAILED  # no such Rover mode


# --- GUIDED velocity setpoints ---------------------------------------------------------------------------
def test_ccw_omega_makes_the_math_heading_increase_over_tcp(standin_factory, client_factory):
    s = standin_factory(home=(47.397742, 8.545594, 488.0, 0.0))  # facing north: ψ = π/2
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    guided_and_armed(c)
    vx, yaw_rate = convert.controller_to_body(1.0, 0.3)  # ω = +0.3 rad/s counter-clockwise
    msgs = pump(c, 3.0, lambda: c.velocity_setpoint(vx, yaw_rate))
    h = headings(msgs)
    h = [x for x in h if x[0] >= h[0][0] + 1.0]  # after the lag has settled
    t0, psi0, _ = h[0]
    t1, psi1, yawspeed = h[-1]
    rate = unwrap_delta(psi0, psi1) / (t1 - t0)
    assert rate == pytest.approx(0.3, abs=0.05)  # counter-clockwise, at the commanded rate
    assert yawspeed == pytest.approx(-0.3, abs=0.02)  # ATTITUDE.yawspeed is NED (clockwise)
    speed = values(msgs, "SPEED")[-1][1]
    assert speed == pytest.approx(1.0, abs=0.05)


def test_guided_over_udp_with_the_standin_bound(standin_factory, client_factory):
    s = standin_factory(transport="udp", port=free_port(socket.SOCK_DGRAM))
    c = client_factory(f"udpout:127.0.0.1:{s.port}")
    c.send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    assert c.recv("HEARTBEAT", 3.0) is not None
    guided_and_armed(c)
    vx, yaw_rate = convert.controller_to_body(0.8, -0.4)  # clockwise this time
    msgs = pump(c, 2.5, lambda: c.velocity_setpoint(vx, yaw_rate))
    h = headings(msgs)
    h = [x for x in h if x[0] >= h[0][0] + 1.0]
    rate = unwrap_delta(h[0][1], h[-1][1]) / (h[-1][0] - h[0][0])
    assert rate == pytest.approx(-0.4, abs=0.06)


def test_guided_over_udp_with_the_standin_sending(standin_factory, client_factory):
    port = free_port(socket.SOCK_DGRAM)
    c = client_factory(f"udpin:127.0.0.1:{port}")  # like a GCS listening for SITL's udpclient
    s = standin_factory(transport="udp-out", port=port)
    assert s.announced["peer_port"] == port
    assert c.recv("HEARTBEAT", 3.0) is not None
    guided_and_armed(c)
    msgs = pump(c, 1.5, lambda: c.velocity_setpoint(1.0, 0.0))
    assert values(msgs, "SPEED")[-1][1] > 0.5


def test_reverse_drives_backwards(standin_factory, client_factory):
    s = standin_factory(home=(47.397742, 8.545594, 488.0, 90.0))  # facing east
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    guided_and_armed(c)
    vx, yaw_rate = convert.controller_to_body(-0.5, 0.0)
    msgs = pump(c, 2.0, lambda: c.velocity_setpoint(vx, yaw_rate))
    positions = [m for _, m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
    assert positions[-1].lon < positions[0].lon - 50  # moved west (> 0.4 m), still facing east
    assert positions[-1].hdg == pytest.approx(9000, abs=50)
    assert values(msgs, "SPEED")[-1][1] == pytest.approx(-0.5, abs=0.05)


def test_wrong_frame_is_silently_dropped(standin_factory, client_factory):
    s = standin_factory()
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    guided_and_armed(c)
    msgs = pump(c, 1.0, lambda: c.velocity_setpoint(1.0, 0.0, frame=mavlink2.MAV_FRAME_LOCAL_ENU))
    assert all(abs(v) < 1e-6 for _, v in values(msgs, "SPEED"))
    assert values(msgs, "SP_DROP")[-1][1] >= 5
    assert not [t for t in statustexts(msgs) if "Ignoring" in t]


def test_missing_acceleration_ignore_bits_are_refused_with_statustext(standin_factory, client_factory):
    s = standin_factory()
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    guided_and_armed(c)
    mask = convert.TYPE_MASK_VELOCITY_YAW_RATE & ~convert.ACCELERATION_IGNORE_BITS  # 0x407
    msgs = pump(c, 1.0, lambda: c.velocity_setpoint(1.0, 0.0, type_mask=mask))
    texts = statustexts(msgs)
    assert "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask" in texts
    assert all(abs(v) < 1e-6 for _, v in values(msgs, "SPEED"))


def test_setpoints_outside_guided_are_ignored(standin_factory, client_factory):
    s = standin_factory()
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    assert c.wait_ekf_ready(5.0)
    assert c.arm() == mavlink2.MAV_RESULT_ACCEPTED  # armed in MANUAL
    msgs = pump(c, 1.0, lambda: c.velocity_setpoint(1.0, 0.0))
    assert all(abs(v) < 1e-6 for _, v in values(msgs, "SPEED"))


def test_setpoints_without_an_ekf_origin_are_ignored(standin_factory, client_factory):
    s = standin_factory(extra=["--origin-delay-s", "20", "--ekf-delay-s", "20"])
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    assert c.recv("HEARTBEAT", 3.0) is not None
    assert c.set_mode(RoverMode.GUIDED) == mavlink2.MAV_RESULT_ACCEPTED
    assert c.arm(force=True) == mavlink2.MAV_RESULT_ACCEPTED  # forced past the pre-arm checks
    msgs = pump(c, 1.0, lambda: c.velocity_setpoint(1.0, 0.0))
    assert all(abs(v) < 1e-6 for _, v in values(msgs, "SPEED"))
    assert values(msgs, "SP_DROP")[-1][1] >= 5
    assert c.recv("LOCAL_POSITION_NED", 0.5) is None  # no origin, no local position


def test_guided_timeout_stops_the_rover_but_it_stays_guided_and_armed(standin_factory, client_factory):
    s = standin_factory()
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    guided_and_armed(c)
    last_setpoint = pump(c, 1.6, lambda: c.velocity_setpoint(1.0, 0.0)).last_send_s
    msgs = pump(c, 4.5)
    speeds = values(msgs, "SPEED")
    still_moving = [v for t, v in speeds if t - last_setpoint < 2.8]
    assert min(still_moving) > 0.9  # the last target holds for GUID_TIMEOUT = 3 s
    stop_texts = [t for t, m in msgs if m.get_type() == "STATUSTEXT" and m.text.startswith("target not received")]
    assert stop_texts and 2.9 <= stop_texts[0] - last_setpoint <= 3.6
    assert abs(speeds[-1][1]) < 0.05  # stopped (ATC_ACCEL_MAX = 1 m/s² → about 1 s)
    hb = [m for _, m in msgs if m.get_type() == "HEARTBEAT"][-1]
    assert hb.custom_mode == RoverMode.GUIDED and hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED


def test_wp_speed_clips_the_speed(standin_factory, client_factory):
    s = standin_factory(extra=["--param", "WP_SPEED=1.2", "--param", "ATC_ACCEL_MAX=0"])
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    guided_and_armed(c)
    msgs = pump(c, 1.5, lambda: c.velocity_setpoint(3.0, 0.0))
    assert values(msgs, "SP_SPD")[-1][1] == pytest.approx(1.2, abs=1e-6)
    assert values(msgs, "SPEED")[-1][1] == pytest.approx(1.2, abs=0.02)


def test_acceleration_and_turn_rate_limits(standin_factory, client_factory):
    s = standin_factory(extra=["--param", "ATC_ACCEL_MAX=0.5", "--param", "ATC_STR_RAT_MAX=10"])
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    guided_and_armed(c)
    start = time.monotonic()
    msgs = pump(c, 1.6, lambda: c.velocity_setpoint(2.0, -1.0))
    speeds = [(t - start, v) for t, v in values(msgs, "SPEED")]
    # received after it was produced, so t bounds the time the rover had: v ≤ ATC_ACCEL_MAX · t
    assert all(v <= 0.5 * t + 0.02 for t, v in speeds)
    assert max(v for _, v in speeds) > 0.4  # and it did accelerate
    yawspeed = headings(msgs)[-1][2]
    assert yawspeed == pytest.approx(-math.radians(10.0), abs=0.01)  # ATC_STR_RAT_MAX = 10 deg/s


def test_set_attitude_target_thrust_times_wp_speed(standin_factory, client_factory):
    s = standin_factory(extra=["--param", "ATC_ACCEL_MAX=0"])
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    guided_and_armed(c)
    f = convert.attitude_target_fields(1.0, 0.3, wp_speed_m_s=2.0)

    def send(mask=f.type_mask):
        c.send(mavlink2.MAVLink_set_attitude_target_message(0, 1, 1, mask, list(f.q), 0.0, 0.0, f.body_yaw_rate_rad_s, f.thrust))

    msgs = pump(c, 1.5, send)
    assert values(msgs, "SPEED")[-1][1] == pytest.approx(1.0, abs=0.03)  # 0.5 × WP_SPEED 2 m/s
    assert headings(msgs)[-1][2] == pytest.approx(-0.3, abs=0.02)
    drops = values(msgs, "SP_DROP")[-1][1]
    msgs = pump(c, 0.5, lambda: send(f.type_mask | mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE))
    assert values(msgs, "SP_DROP")[-1][1] > drops  # throttle ignored: refused


def test_car_steering_cannot_turn_at_zero_speed(standin_factory, client_factory):
    s = standin_factory(extra=["--frame", "ackermann", "--param", "ATC_ACCEL_MAX=0"])
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    guided_and_armed(c)
    msgs = pump(c, 1.0, lambda: c.velocity_setpoint(0.0, -0.5))
    assert all(abs(x[2]) < 1e-6 for x in headings(msgs))
    msgs = pump(c, 1.0, lambda: c.velocity_setpoint(0.45, -0.8))
    assert headings(msgs)[-1][2] == pytest.approx(-0.5, abs=0.02)  # |ω| ≤ |v| / TURN_RADIUS = 0.45/0.9


# --- parameters, intervals, pilots, lifecycle ---------------------------------------------------------
def test_parameters(standin_factory, client_factory):
    s = standin_factory(sysid=3, extra=["--frame", "ackermann"])
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    c.target_system = 3

    def read(name):
        c.send(mavlink2.MAVLink_param_request_read_message(3, 1, name.encode(), -1))
        return c.recv("PARAM_VALUE", 2.0, lambda m: m.param_id == name)

    assert read("WP_SPEED").param_value == pytest.approx(2.0)
    assert read("ATC_TURN_MAX_G").param_value == pytest.approx(0.6)
    assert read("ATC_STR_RAT_MAX").param_value == pytest.approx(120.0)
    assert read("SYSID_THISMAV").param_value == 3
    assert read("SERVO1_FUNCTION").param_value == 26  # ground steering: not a skid steer
    assert read("NO_SUCH_PARAM") is None
    c.send(mavlink2.MAVLink_param_set_message(3, 1, b"WP_SPEED", 1.5, mavlink2.MAV_PARAM_TYPE_REAL32))
    assert c.recv("PARAM_VALUE", 2.0, lambda m: m.param_id == "WP_SPEED").param_value == pytest.approx(1.5)
    c.send(mavlink2.MAVLink_param_request_list_message(3, 1))
    first = c.recv("PARAM_VALUE", 2.0)
    names = {first.param_id}
    while len(names) < first.param_count:
        m = c.recv("PARAM_VALUE", 2.0)
        assert m is not None
        names.add(m.param_id)
    assert {"WP_SPEED", "ATC_ACCEL_MAX", "ATC_STR_RAT_MAX", "ATC_TURN_MAX_G", "FRAME_CLASS"} <= names


def test_message_interval_sets_the_rate(standin_factory, client_factory):
    s = standin_factory()
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    assert c.recv("HEARTBEAT", 3.0) is not None
    result = c.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAVLINK_MSG_ID_ATTITUDE, 50_000)
    assert result == mavlink2.MAV_RESULT_ACCEPTED
    msgs = [m for _, m in pump(c, 1.5) if m.get_type() == "ATTITUDE"]
    boot = [m.time_boot_ms for m in msgs[5:]]
    rate = (len(boot) - 1) / ((boot[-1] - boot[0]) / 1000.0)
    assert rate == pytest.approx(20.0, rel=0.15)
    assert c.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 99999, 50_000) == mavlink2.MAV_RESULT_FAILED


def test_pilot_mode_change_from_the_command_line(standin_factory, client_factory):
    s = standin_factory(extra=["--pilot-mode-at-s", "1.0:HOLD", "--pilot-mode-at-s", "1.5:0"])
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    assert c.recv("HEARTBEAT", 3.0, lambda m: m.custom_mode == RoverMode.HOLD) is not None
    assert c.recv("HEARTBEAT", 3.0, lambda m: m.custom_mode == RoverMode.MANUAL) is not None


def test_sigterm_ends_the_process_cleanly(standin_factory):
    s = standin_factory()
    assert s.stop() == 0
    assert "stopped" in s.log()


@pytest.mark.parametrize(
    "args, option",
    [
        (["--tcp", "127.0.0.1:0", "--home", "47.4,8.5,400"], "--home"),
        (["--tcp", "127.0.0.1:0", "--home", "95,8.5,400,0"], "--home"),
        (["--tcp", "127.0.0.1:0", "--home", "47,8,400,0", "--ekf-delay-s", "0.1"], "--ekf-delay-s"),
        (["--tcp", "127.0.0.1:0", "--home", "47,8,400,0", "--param", "WP_SPEED=nan"], "--param"),
        (["--tcp", "127.0.0.1:0", "--home", "47,8,400,0", "--pilot-mode-at-s", "1:FLY"], "--pilot-mode-at-s"),
        (["--tcp", "localhost", "--home", "47,8,400,0"], "--tcp"),
    ],
)
def test_invalid_command_lines_are_rejected_naming_the_option(args, option):
    result = subprocess.run([sys.executable, "-m", "gateways.mavlink.standin", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=20)
    assert result.returncode == 2
    assert option in result.stderr


def test_prearm_failures_are_reported_every_30_s_and_an_uncalibrated_imu_refuses(standin_factory, client_factory):
    """AP_Arming::update reports a failing check as "PreArm: …" every 30 s (at speed-up 20: 1.5 s);
    accelerometer offsets of exactly 0 are "3D Accel calibration needed" (ARMING_CHECK 0 skips it)."""
    s = standin_factory(extra=["--speed-up", "20", "--param", "INS_ACCOFFS_X=0", "--param", "INS_ACCOFFS_Y=0",
                               "--param", "INS_ACCOFFS_Z=0"])
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    first = c.recv("STATUSTEXT", 5.0, lambda m: m.text == "PreArm: 3D Accel calibration needed")
    second = c.recv("STATUSTEXT", 5.0, lambda m: m.text == "PreArm: 3D Accel calibration needed")
    assert first is not None and second is not None
    assert c.arm() == mavlink2.MAV_RESULT_FAILED
    assert c.recv("STATUSTEXT", 2.0, lambda m: m.text == "Arm: 3D Accel calibration needed") is not None
    c.send(mavlink2.MAVLink_param_set_message(1, 1, b"ARMING_CHECK", 0.0, mavlink2.MAV_PARAM_TYPE_INT32))
    assert c.recv("PARAM_VALUE", 2.0, lambda m: m.param_id == "ARMING_CHECK" and m.param_value == 0.0) is not None
    assert c.arm() == mavlink2.MAV_RESULT_ACCEPTED


def test_global_position_int_is_all_zeros_before_the_gps_fix(standin_factory, client_factory):
    """ArduPilot streams GLOBAL_POSITION_INT before it has a location, with lat = lon = 0 (seen on SITL)."""
    s = standin_factory(extra=["--gps-delay-s", "3", "--origin-delay-s", "3.1", "--ekf-delay-s", "3.2"])
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    early = c.recv("GLOBAL_POSITION_INT", 2.0)
    assert early is not None and early.lat == 0 and early.lon == 0
    later = c.recv("GLOBAL_POSITION_INT", 6.0, lambda m: m.lat != 0)
    assert later is not None and later.lat == pytest.approx(47.397742e7, abs=2)


def test_defaults_files_set_the_parameters_modelled_and_ignore_the_rest(standin_factory, client_factory, tmp_path):
    """``--defaults`` reads ArduPilot's parameter-file format (the launcher passes deploy/sitl/rover-skid.parm)."""
    first = tmp_path / "a.parm"
    first.write_text("# a comment\nWP_SPEED 1.5\nATC_SPEED_P,0.3\nSERVO1_FUNCTION 26\n")
    second = tmp_path / "b.parm"
    second.write_text("SERVO1_FUNCTION 73\n")
    s = standin_factory(extra=["--defaults", f"{first},{second}", "--param", "WP_SPEED=1.25"])
    c = client_factory(f"tcp:127.0.0.1:{s.port}")
    for name, value in (("WP_SPEED", 1.25), ("SERVO1_FUNCTION", 73.0)):  # --param over the files; the later file wins
        c.send(mavlink2.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
        got = c.recv("PARAM_VALUE", 3.0, lambda m, name=name: m.param_id == name)
        assert got is not None and got.param_value == pytest.approx(value)
    assert "not modelled, ignored: ATC_SPEED_P" in s.log()


def test_a_defaults_file_with_a_bad_line_is_refused_naming_the_option(tmp_path):
    bad = tmp_path / "bad.parm"
    bad.write_text("WP_SPEED fast\n")
    p = subprocess.run([sys.executable, "-m", "gateways.mavlink.standin", "--tcp", "127.0.0.1:0", "--home", "1,2,3,0",
                        "--defaults", str(bad)], capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "--defaults" in p.stderr and "bad.parm:1" in p.stderr, p.stderr
