"""The stand-in's vehicle model: parameters, EKF/GPS start-up stages, modes and arming, the guided
setpoints (SET_POSITION_TARGET_LOCAL_NED, SET_ATTITUDE_TARGET) and the physics: ArduPilot's speed and
turn-rate limits, a first-order actuator lag, and the unicycle (3.1)."""

from __future__ import annotations

import collections
import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gateways.mavlink import convert
from gateways.mavlink.convert import RoverMode
from gateways.mavlink.standin.config import (
    SERVO_CHANNELS,
    SERVO_FUNCTION_THROTTLE_LEFT,
    SERVO_FUNCTION_THROTTLE_RIGHT,
    StandinConfig,
    _param_table,
)
from swarm.sim.plant import step_actuator_lag, step_unicycle

FORCE_ARM_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that skips the arming checks
PREARM_DISPLAY_PERIOD_S = 30.0  # AP_Arming.cpp PREARM_DISPLAY_PERIOD: failing checks reported this often

REQUIRES_POSITION = frozenset({RoverMode.LOITER, RoverMode.AUTO, RoverMode.RTL, RoverMode.SMART_RTL, RoverMode.GUIDED})
HAS_MANUAL_INPUT = frozenset({RoverMode.MANUAL, RoverMode.ACRO, RoverMode.STEERING})
AUTOPILOT_MODES = frozenset({RoverMode.LOITER, RoverMode.AUTO, RoverMode.RTL, RoverMode.SMART_RTL, RoverMode.GUIDED})

# EKF_STATUS_REPORT flag sets at each stage of start-up
EKF_FLAGS_NO_POSITION = mavlink2.EKF_ATTITUDE | mavlink2.EKF_VELOCITY_VERT | mavlink2.EKF_POS_VERT_ABS | mavlink2.EKF_CONST_POS_MODE
EKF_FLAGS_ORIGIN_SET = EKF_FLAGS_NO_POSITION | mavlink2.EKF_PRED_POS_HORIZ_REL | mavlink2.EKF_PRED_POS_HORIZ_ABS
EKF_FLAGS_USING_GPS = (
    mavlink2.EKF_ATTITUDE
    | mavlink2.EKF_VELOCITY_HORIZ
    | mavlink2.EKF_VELOCITY_VERT
    | mavlink2.EKF_POS_HORIZ_REL
    | mavlink2.EKF_POS_HORIZ_ABS
    | mavlink2.EKF_POS_VERT_ABS
    | mavlink2.EKF_PRED_POS_HORIZ_REL
    | mavlink2.EKF_PRED_POS_HORIZ_ABS
)

#: Default telemetry intervals (s of stand-in time); None = not streamed until requested.
DEFAULT_INTERVALS_S: dict[int, float | None] = {
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 0.25,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1.0 / 3.0,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / 3.0,
    mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT: 0.5,
    mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 0.5,
    mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: None,
}


@dataclass(slots=True)
class _GuidedTarget:
    """ModeGuided's HeadingAndSpeed / TurnRateAndSpeed sub-modes."""

    kind: str  # "turn_rate" or "heading"
    speed_m_s: float
    turn_rate_ned_rad_s: float = 0.0
    heading_ned_rad: float = 0.0
    stamp_s: float = 0.0


@dataclass(slots=True)
class _Counters:
    setpoint_stamps_s: collections.deque = field(default_factory=lambda: collections.deque(maxlen=2000))
    refused_acc_ignore: int = 0
    dropped: int = 0


class VehicleModel:
    """The vehicle: what a MAVLink message does to it and how it moves. Sending is the protocol's
    (:class:`~gateways.mavlink.standin.protocol.ProtocolMixin`: ``_statustext``, ``_broadcast``)."""

    def __init__(self, config: StandinConfig) -> None:
        self.cfg = config
        self._specs = _param_table(config.frame, config.sysid)
        self.params: dict[str, float] = {name: spec.default for name, spec in self._specs.items()}
        for name, value in config.param_overrides:
            self.params[name] = self._coerce(name, value)
        self.sysid = config.sysid
        self.mode = RoverMode.MANUAL
        self.armed = False
        self.target: _GuidedTarget | None = None
        self.counters = _Counters()
        # plant state: east/north about home (m), ψ counter-clockwise from east (rad)
        self._r = np.zeros(2)
        self._psi = np.asarray(float(convert.ned_yaw_to_math_heading(math.radians(config.home_heading_deg))))
        self._speed_m_s = 0.0  # actual forward speed
        self._yaw_rate_ned_rad_s = 0.0  # actual yaw rate, clockwise
        self._des_speed_m_s = 0.0  # acceleration-limited desired speed
        self._des_turn_ned_rad_s = 0.0  # acceleration/rate-limited desired turn rate
        self._origin: tuple[float, float, float] | None = None
        self._stage_announced: set[str] = set()
        self._text_id = 0
        self._intervals = dict(DEFAULT_INTERVALS_S)
        self._next_due: dict[int, float] = {}
        self._sim_s = 0.0  # stand-in time, s
        self._next_prearm_report_s = PREARM_DISPLAY_PERIOD_S  # AP_Arming::update: the first report 30 s after boot
        self._after_ack: list[tuple[int, str]] = []  # STATUSTEXTs that follow the COMMAND_ACK being answered

    def _coerce(self, name: str, value: float) -> float:
        spec = self._specs[name]
        if spec.param_type != mavlink2.MAV_PARAM_TYPE_REAL32:
            return float(int(value))
        return float(value)

    @property
    def skid_steering(self) -> bool:
        """AP_MotorsUGV::have_skid_steering: ThrottleLeft (73) and ThrottleRight (74) both assigned."""
        functions = {int(self.params[f"SERVO{c}_FUNCTION"]) for c in range(1, SERVO_CHANNELS + 1)}
        return SERVO_FUNCTION_THROTTLE_LEFT in functions and SERVO_FUNCTION_THROTTLE_RIGHT in functions

    @property
    def gps_fix(self) -> bool:
        return self._sim_s >= self.cfg.gps_delay_s

    @property
    def ekf_using_gps(self) -> bool:
        return self._sim_s >= self.cfg.ekf_delay_s

    def _ekf_flags(self) -> int:
        if self.ekf_using_gps:
            return EKF_FLAGS_USING_GPS
        if self._origin is not None:
            return EKF_FLAGS_ORIGIN_SET
        return EKF_FLAGS_NO_POSITION

    def _position_ok(self) -> bool:
        """Rover::ekf_position_ok: predicted position suffices while disarmed, armed needs a real one."""
        flags = self._ekf_flags()
        horiz = mavlink2.EKF_POS_HORIZ_ABS | mavlink2.EKF_POS_HORIZ_REL
        if not self.armed:
            return self._origin is not None and bool(flags & (horiz | mavlink2.EKF_PRED_POS_HORIZ_ABS | mavlink2.EKF_PRED_POS_HORIZ_REL))
        return bool(flags & horiz) and not flags & mavlink2.EKF_CONST_POS_MODE

    def _prearm_failure(self) -> str | None:
        """The first failing arming check, in AP_Arming::pre_arm_checks order (INS before GPS), or None.

        ArduPilot prefixes it "PreArm: " in the periodic report and "Arm: " when an arm command runs
        the checks (AP_Arming::check_failed, ``running_arming_checks``)."""
        offsets = [self.params[f"INS_ACCOFFS_{axis}"] for axis in "XYZ"]
        if self.params["ARMING_CHECK"] != 0 and all(x == 0.0 for x in offsets):
            return "3D Accel calibration needed"  # AP_InertialSensor::accel_calibrated_ok_all: offset exactly 0
        if not self.gps_fix:
            return "GPS 1: Bad fix"
        if self._origin is None:
            return "AHRS: waiting for home"
        if not self.ekf_using_gps:
            return "Need Position Estimate"
        if self.params["WP_SPEED"] <= 0.0:
            return "WP_SPEED too low"
        return None

    def _report_prearm(self) -> None:
        """AP_Arming::update: while disarmed, the failing check as "PreArm: …" every 30 s."""
        if self.armed or self._sim_s < self._next_prearm_report_s:
            return
        self._next_prearm_report_s = self._sim_s + PREARM_DISPLAY_PERIOD_S
        failure = self._prearm_failure()
        if failure is not None:
            self._statustext(mavlink2.MAV_SEVERITY_CRITICAL, f"PreArm: {failure}")

    def _update_stages(self) -> None:
        if self.gps_fix and "gps" not in self._stage_announced:
            self._stage_announced.add("gps")
            self._log("GPS 3D fix")
        if self._sim_s >= self.cfg.origin_delay_s and self._origin is None:
            lat, lon, alt = self.location()
            self._origin = (lat, lon, alt)
            self._statustext(mavlink2.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set")
            self._broadcast(self._gps_global_origin_msg())
        if self.ekf_using_gps and "ekf" not in self._stage_announced:
            self._stage_announced.add("ekf")
            self._statustext(mavlink2.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS")
        self._report_prearm()

    def set_mode(self, mode_number: int, reason: str) -> bool:
        """Rover::set_mode: unknown modes fail; modes needing a position fail while armed without one."""
        try:
            mode = RoverMode(mode_number)
        except ValueError:
            self._log(f"mode {mode_number} unknown ({reason})")
            return False
        if mode == RoverMode.INITIALISING:
            return False
        if mode == self.mode:
            return True
        if self.armed and mode in REQUIRES_POSITION and not self._position_ok():
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, "Flight mode change failed")
            return False
        self._log(f"mode {self.mode.name} -> {mode.name} ({reason})")
        self.mode = mode
        self.target = None  # ModeGuided::_enter starts in SubMode::Stop
        return True

    def arm(self, force: bool) -> bool:
        """AP_Arming::arm. A refusal's reason goes out as "Arm: …" *after* the COMMAND_ACK, as
        ArduPilot's queued STATUSTEXTs do (seen on SITL: the ACK, then the text)."""
        if self.armed:
            return True
        if not force:
            failure = self._prearm_failure()
            if failure is not None:
                self._after_ack.append((mavlink2.MAV_SEVERITY_CRITICAL, f"Arm: {failure}"))
                self._log(f"arming refused: {failure}")
                return False
        self.armed = True
        self._statustext(mavlink2.MAV_SEVERITY_INFO, "Throttle armed")
        self._log("armed")
        return True

    def disarm(self) -> bool:
        if self.armed:
            self.armed = False
            self._statustext(mavlink2.MAV_SEVERITY_INFO, "Throttle disarmed")
            self._log("disarmed")
        return True

    def handle_set_position_target_local_ned(self, m: mavlink2.MAVLink_message) -> None:
        if self.mode != RoverMode.GUIDED:
            self.counters.dropped += 1
            return
        if self._origin is None:  # need ekf origin
            self.counters.dropped += 1
            return
        if m.coordinate_frame not in convert.ACCEPTED_LOCAL_FRAMES:
            self.counters.dropped += 1
            return
        mask = m.type_mask
        pos_ignore = bool(mask & convert.POSITION_IGNORE_BITS)
        vel_ignore = bool(mask & convert.VELOCITY_IGNORE_BITS)
        acc_ignore = bool(mask & convert.ACCELERATION_IGNORE_BITS)
        yaw_ignore = bool(mask & mavlink2.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
        yaw_rate_ignore = bool(mask & mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
        body = m.coordinate_frame in (mavlink2.MAV_FRAME_BODY_NED, mavlink2.MAV_FRAME_BODY_OFFSET_NED)
        yaw_now = self.yaw_ned_rad()
        target_speed = 0.0
        target_yaw = 0.0
        if not vel_ignore:
            speed_max = self.params["WP_SPEED"]
            target_speed = min(max(math.hypot(m.vx, m.vy), -speed_max), speed_max)
            target_yaw = math.atan2(m.vy, m.vx) + (yaw_now if body else 0.0)
        if not yaw_ignore:
            target_yaw = m.yaw + (yaw_now if body else 0.0)
        target_turn = 0.0 if yaw_rate_ignore else float(m.yaw_rate)
        speed_dir = 1.0
        if not vel_ignore and (not yaw_ignore or not yaw_rate_ignore) and m.vx < 0.0:
            speed_dir = -1.0
        if not acc_ignore:
            self.counters.refused_acc_ignore += 1
            self._statustext(mavlink2.MAV_SEVERITY_INFO, "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask")
            return
        if not pos_ignore:
            self.counters.dropped += 1  # position targets: accepted by ArduPilot, not modelled here
            return
        if not vel_ignore and yaw_ignore and not yaw_rate_ignore:
            self._set_target(_GuidedTarget("turn_rate", speed_dir * target_speed, target_turn))
        elif not vel_ignore and yaw_rate_ignore:
            self._set_target(_GuidedTarget("heading", speed_dir * target_speed, heading_ned_rad=target_yaw))
        elif vel_ignore and not yaw_ignore and yaw_rate_ignore:
            self._set_target(_GuidedTarget("heading", 0.0, heading_ned_rad=target_yaw))
        elif vel_ignore and yaw_ignore and not yaw_rate_ignore:
            self._set_target(_GuidedTarget("turn_rate", 0.0, target_turn))
        else:
            self.counters.dropped += 1

    def handle_set_attitude_target(self, m: mavlink2.MAVLink_message) -> None:
        if self.mode != RoverMode.GUIDED:
            self.counters.dropped += 1
            return
        if m.type_mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            self.counters.dropped += 1
            return
        thrust = min(max(float(m.thrust), -1.0), 1.0)
        speed = self.params["WP_SPEED"] * thrust
        if m.type_mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE:
            w, x, y, z = (float(c) for c in m.q)
            heading = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
            self._set_target(_GuidedTarget("heading", speed, heading_ned_rad=heading))
        else:
            self._set_target(_GuidedTarget("turn_rate", speed, float(m.body_yaw_rate)))

    def _set_target(self, target: _GuidedTarget) -> None:
        if not (math.isfinite(target.speed_m_s) and math.isfinite(target.turn_rate_ned_rad_s) and math.isfinite(target.heading_ned_rad)):
            self.counters.dropped += 1
            return
        target.stamp_s = self._sim_s
        self.target = target
        self.counters.setpoint_stamps_s.append(time.monotonic())

    def location(self) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m): the plant's east/north about home, at home's altitude."""
        lat, lon, _ = convert.enu_to_geodetic(self._r[0], self._r[1], 0.0, self.cfg.home_lat_deg, self.cfg.home_lon_deg, self.cfg.home_alt_m)
        return float(lat), float(lon), self.cfg.home_alt_m

    def yaw_ned_rad(self) -> float:
        return float(convert.math_heading_to_ned_yaw(self._psi))

    def _guided_timeout_s(self) -> float:
        return max(self.params["GUID_TIMEOUT"], 0.1)  # ModeGuided::get_timeout_ms

    def step(self, dt: float) -> None:
        """Advance the vehicle by ``dt`` seconds of stand-in time."""
        if dt <= 0.0:
            return
        target = self.target
        if target is not None and self._sim_s - target.stamp_s > self._guided_timeout_s():
            self._statustext(
                mavlink2.MAV_SEVERITY_WARNING,
                f"target not received last {self._guided_timeout_s():.1f} secs, stopping",
            )
            self.target = target = None
        speed_cmd = 0.0
        turn_cmd = 0.0
        if self.armed and self.mode == RoverMode.GUIDED and target is not None:
            speed_cmd = target.speed_m_s
            if target.kind == "turn_rate":
                turn_cmd = target.turn_rate_ned_rad_s
            else:  # heading: AR_AttitudeControl::get_turn_rate_from_heading (P on the yaw error)
                error = math.remainder(target.heading_ned_rad - self.yaw_ned_rad(), 2.0 * math.pi)
                turn_cmd = self.params["ATC_STR_ANG_P"] * error
        # speed: AR_AttitudeControl::get_desired_speed_accel_limited
        accel = self.params["ATC_ACCEL_MAX"]
        decel = self.params["ATC_DECEL_MAX"]
        if accel > 0.0:
            slowing = abs(speed_cmd) < abs(self._des_speed_m_s)
            change = (decel if (slowing and decel > 0.0) else accel) * dt
            self._des_speed_m_s = min(max(speed_cmd, self._des_speed_m_s - change), self._des_speed_m_s + change)
        else:
            self._des_speed_m_s = speed_cmd
        # turn rate: AR_AttitudeControl::get_steering_out_rate (accel limit, rate limit, G limit)
        steer_accel = self.params["ATC_STR_ACC_MAX"]
        if steer_accel > 0.0:
            change = math.radians(steer_accel) * dt
            turn_cmd = min(max(turn_cmd, self._des_turn_ned_rad_s - change), self._des_turn_ned_rad_s + change)
        limit = convert.turn_rate_limit_rad_s(self._speed_m_s, self.params["ATC_STR_RAT_MAX"], self.params["ATC_TURN_MAX_G"])
        self._des_turn_ned_rad_s = min(max(turn_cmd, -limit), limit)
        # actuators: first-order lag, then what the chassis can physically do
        tau = self.cfg.actuator_tau_s
        self._speed_m_s = float(step_actuator_lag(np.asarray(self._speed_m_s), np.asarray(self._des_speed_m_s), tau, dt))
        yaw_rate = float(step_actuator_lag(np.asarray(self._yaw_rate_ned_rad_s), np.asarray(self._des_turn_ned_rad_s), tau, dt))
        if not self.skid_steering:
            radius = max(self.params["TURN_RADIUS"], 0.05)
            max_rate = abs(self._speed_m_s) / radius
            yaw_rate = min(max(yaw_rate, -max_rate), max_rate)
        self._yaw_rate_ned_rad_s = yaw_rate
        omega = -yaw_rate  # counter-clockwise for the unicycle
        r, psi = step_unicycle(self._r, self._psi, np.asarray(self._speed_m_s), np.asarray(omega), dt)
        self._r = r
        self._psi = np.asarray(math.remainder(float(psi), 2.0 * math.pi))

    def _log(self, text: str) -> None:
        print(f"standin[{self.sysid}] t={self._sim_s:7.3f}: {text}", file=sys.stderr, flush=True)
