"""The stand-in's configuration (:class:`StandinConfig`, validated on construction; errors name the
option) and its parameter table (ArduPilot's names, defaults and types)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gateways.mavlink.convert import RoverMode
from swarm.errors import ConfigError

SERVO_FUNCTION_THROTTLE_LEFT = 73
SERVO_FUNCTION_THROTTLE_RIGHT = 74
SERVO_FUNCTION_GROUND_STEERING = 26
SERVO_FUNCTION_THROTTLE = 70
SERVO_CHANNELS = 16


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """One parameter: its default, its MAV_PARAM_TYPE and the range the stand-in accepts."""

    default: float
    param_type: int
    minimum: float
    maximum: float


def _param_table(frame: str, sysid: int) -> dict[str, ParamSpec]:
    real = mavlink2.MAV_PARAM_TYPE_REAL32
    int8 = mavlink2.MAV_PARAM_TYPE_INT8
    int16 = mavlink2.MAV_PARAM_TYPE_INT16
    table = {
        # defaults as in the ArduPilot source (AR_WPNav, AR_AttitudeControl, Rover/Parameters.cpp)
        "WP_SPEED": ParamSpec(2.0, real, 0.0, 100.0),
        "CRUISE_SPEED": ParamSpec(2.0, real, 0.0, 100.0),
        "ATC_ACCEL_MAX": ParamSpec(1.0, real, 0.0, 10.0),
        "ATC_DECEL_MAX": ParamSpec(0.0, real, 0.0, 10.0),
        "ATC_STR_ACC_MAX": ParamSpec(120.0, real, 0.0, 1000.0),
        "ATC_STR_ANG_P": ParamSpec(2.0, real, 0.0, 10.0),
        "ATC_STR_RAT_MAX": ParamSpec(120.0, real, 0.0, 1000.0),
        "ATC_TURN_MAX_G": ParamSpec(0.6, real, 0.0, 10.0),
        "ATC_STOP_SPEED": ParamSpec(0.1, real, 0.0, 0.5),
        "GUID_TIMEOUT": ParamSpec(3.0, real, 0.1, 5.0),
        "TURN_RADIUS": ParamSpec(0.9, real, 0.0, 10.0),
        "FRAME_CLASS": ParamSpec(1.0, int8, 0.0, 3.0),
        "FRAME_TYPE": ParamSpec(0.0, int8, 0.0, 3.0),
        "SYSID_THISMAV": ParamSpec(float(sysid), int16, 1.0, 255.0),
        # AP_Arming's CHECK bitmask (1: all) and the accelerometer offsets its INS check reads (exactly 0
        # on every axis: never calibrated). The stand-in starts calibrated, as SITL with rover.parm does.
        "ARMING_CHECK": ParamSpec(1.0, mavlink2.MAV_PARAM_TYPE_INT32, 0.0, 2.0**31 - 1.0),
        "INS_ACCOFFS_X": ParamSpec(0.001, real, -3.5, 3.5),
        "INS_ACCOFFS_Y": ParamSpec(0.001, real, -3.5, 3.5),
        "INS_ACCOFFS_Z": ParamSpec(0.001, real, -3.5, 3.5),
    }
    if frame == "skid":
        outputs = {1: SERVO_FUNCTION_THROTTLE_LEFT, 3: SERVO_FUNCTION_THROTTLE_RIGHT}
    else:
        outputs = {1: SERVO_FUNCTION_GROUND_STEERING, 3: SERVO_FUNCTION_THROTTLE}
    for channel in range(1, SERVO_CHANNELS + 1):
        table[f"SERVO{channel}_FUNCTION"] = ParamSpec(float(outputs.get(channel, 0)), int16, -1.0, 200.0)
    return dict(sorted(table.items()))


@dataclass(frozen=True, slots=True)
class StandinConfig:
    """Everything the stand-in needs, validated on construction (errors name the option)."""

    transport: str  # "tcp" (server), "udp" (bind, answer peers) or "udp-out" (send to a peer)
    host: str
    port: int
    sysid: int
    home_lat_deg: float
    home_lon_deg: float
    home_alt_m: float
    home_heading_deg: float
    frame: str = "skid"
    gps_delay_s: float = 0.2
    origin_delay_s: float = 0.4
    ekf_delay_s: float = 0.6
    speed_up: float = 1.0
    rate_hz: float = 50.0
    actuator_tau_s: float = 0.15
    yaw_bias_deg: float = 0.0  # the reported yaw (ATTITUDE, hdg) is this much clockwise of the true one
    pilot_schedule: tuple[tuple[float, RoverMode], ...] = ()
    param_overrides: tuple[tuple[str, float], ...] = ()
    debug_telemetry: bool = False

    def __post_init__(self) -> None:
        if self.transport not in ("tcp", "udp", "udp-out"):
            raise ConfigError(f"unknown transport {self.transport!r}", field="--tcp/--udp/--udp-out")
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"port must be in [0, 65535], got {self.port}", field=f"--{self.transport}")
        if self.transport == "udp-out" and self.port == 0:
            raise ConfigError("the peer port of --udp-out cannot be 0", field="--udp-out")
        if not 1 <= self.sysid <= 255:
            raise ConfigError(f"sysid must be in [1, 255], got {self.sysid}", field="--sysid")
        for name in (
            "home_lat_deg",
            "home_lon_deg",
            "home_alt_m",
            "home_heading_deg",
            "gps_delay_s",
            "origin_delay_s",
            "ekf_delay_s",
            "speed_up",
            "rate_hz",
            "actuator_tau_s",
            "yaw_bias_deg",
        ):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"{name} must be finite", field=_option_of(name))
        if not -90.0 <= self.home_lat_deg <= 90.0:
            raise ConfigError(f"latitude must be in [-90, 90], got {self.home_lat_deg}", field="--home")
        if not -180.0 <= self.home_lon_deg <= 180.0:
            raise ConfigError(f"longitude must be in [-180, 180], got {self.home_lon_deg}", field="--home")
        if self.frame not in ("skid", "ackermann"):
            raise ConfigError(f"frame must be skid or ackermann, got {self.frame!r}", field="--frame")
        if self.gps_delay_s < 0.0:
            raise ConfigError("gps delay must be >= 0", field="--gps-delay-s")
        if self.origin_delay_s < self.gps_delay_s:
            raise ConfigError("the EKF origin cannot be set before the GPS fix", field="--origin-delay-s")
        if self.ekf_delay_s < self.origin_delay_s:
            raise ConfigError("the EKF cannot use GPS before its origin is set", field="--ekf-delay-s")
        if not 0.01 <= self.speed_up <= 100.0:
            raise ConfigError(f"speed-up must be in [0.01, 100], got {self.speed_up}", field="--speed-up")
        if not 5.0 <= self.rate_hz <= 400.0:
            raise ConfigError(f"rate must be in [5, 400] Hz, got {self.rate_hz}", field="--rate-hz")
        if not -30.0 <= self.yaw_bias_deg <= 30.0:
            raise ConfigError("yaw bias must be in [-30, 30] deg", field="--yaw-bias-deg")
        if not 0.0 <= self.actuator_tau_s <= 5.0:
            raise ConfigError("actuator lag must be in [0, 5] s", field="--actuator-tau-s")
        table = _param_table(self.frame, self.sysid)
        for name, value in self.param_overrides:
            spec = table.get(name)
            if spec is None:
                raise ConfigError(f"unknown parameter {name!r}", field="--param")
            if not (math.isfinite(value) and spec.minimum <= value <= spec.maximum):
                raise ConfigError(f"{name}={value} outside [{spec.minimum}, {spec.maximum}]", field="--param")


def _option_of(name: str) -> str:
    return {
        "home_lat_deg": "--home",
        "home_lon_deg": "--home",
        "home_alt_m": "--home",
        "home_heading_deg": "--home",
    }.get(name, "--" + name.replace("_", "-"))
