"""The gateway's configuration schema: :class:`GatewayConfig` and its parts, validated on construction
(errors carry a ``$.field`` path)."""

from __future__ import annotations

import enum
import importlib.util
import math

import msgspec
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gateways.mavlink.link import LinkEndpoint
from swarm.errors import ConfigError

AUTOPILOT_COMPONENT_ID = mavlink2.MAV_COMP_ID_AUTOPILOT1
"""The component every command goes to and every telemetry message must come from."""


class _Struct(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Base of the gateway's configuration and reports: frozen, no unknown fields."""


def _check_finite(value: float, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"must be a finite number, got {value!r}", field=path)
    return float(value)


def _check_range(value: float, lo: float, hi: float, path: str, *, lo_open: bool = False) -> None:
    value = _check_finite(value, path)
    if value > hi or value < lo or (lo_open and value == lo):
        lo_text = f"({lo}" if lo_open else f"[{lo}"
        raise ConfigError(f"must be in {lo_text}, {hi}], got {value}", field=path)


class SaturationBounds(_Struct):
    """The box [v−, v+] × [ω−, ω+] the controller's inputs stay in (Assumption 3.5), m/s and rad/s CCW."""

    v_min_m_s: float
    v_max_m_s: float
    omega_min_rad_s: float
    omega_max_rad_s: float
    accel_max_m_s2: float | None = None  # optional: the controller's assumed |v̇| bound

    def __post_init__(self) -> None:
        for name in ("v_min_m_s", "v_max_m_s", "omega_min_rad_s", "omega_max_rad_s"):
            _check_finite(getattr(self, name), f"$.bounds.{name}")
        if self.v_min_m_s > self.v_max_m_s:
            raise ConfigError("v_min_m_s must not exceed v_max_m_s", field="$.bounds.v_min_m_s")
        if self.omega_min_rad_s > self.omega_max_rad_s:
            raise ConfigError("omega_min_rad_s must not exceed omega_max_rad_s", field="$.bounds.omega_min_rad_s")
        if self.accel_max_m_s2 is not None:
            _check_range(self.accel_max_m_s2, 0.0, 100.0, "$.bounds.accel_max_m_s2", lo_open=True)

    def clip(self, v_m_s: float, omega_rad_s: float) -> tuple[float, float, bool]:
        """sat(v), sat(ω) and whether either was changed."""
        v = min(max(v_m_s, self.v_min_m_s), self.v_max_m_s)
        omega = min(max(omega_rad_s, self.omega_min_rad_s), self.omega_max_rad_s)
        return v, omega, (v != v_m_s or omega != omega_rad_s)


class TelemetryRates(_Struct):
    """Rates requested with MAV_CMD_SET_MESSAGE_INTERVAL (Hz; 0 leaves the vehicle's default)."""

    attitude_hz: float = 20.0
    global_position_int_hz: float = 10.0
    local_position_ned_hz: float = 5.0
    ekf_status_report_hz: float = 2.0
    gps_raw_int_hz: float = 2.0

    def __post_init__(self) -> None:
        for name in self.__struct_fields__:
            _check_range(getattr(self, name), 0.0, 50.0, f"$.telemetry_rates.{name}")

    def by_message_id(self) -> dict[int, float]:
        return {
            mavlink2.MAVLINK_MSG_ID_ATTITUDE: self.attitude_hz,
            mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position_int_hz,
            mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.local_position_ned_hz,
            mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT: self.ekf_status_report_hz,
            mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT: self.gps_raw_int_hz,
        }


class LimitPolicy(enum.StrEnum):
    """What preflight does when the requested bounds exceed what the vehicle allows."""

    REFUSE = "refuse"  # raise GatewayError naming the bound and the vehicle's limit
    LOWER = "lower"  # shrink the bounds to the vehicle's and emit a LIMITS_LOWERED event


class SetpointMessage(enum.StrEnum):
    POSITION_TARGET = "position_target"  # SET_POSITION_TARGET_LOCAL_NED, BODY_NED, mask 0x5C7
    ATTITUDE_TARGET = "attitude_target"  # SET_ATTITUDE_TARGET, thrust = v / WP_SPEED, body yaw rate


class GatewayConfig(_Struct):
    """Everything one gateway needs; validated on construction (errors carry a ``$.field`` path)."""

    endpoint: str
    vehicle_sysid: int
    bounds: SaturationBounds
    anchor_lat_deg: float
    anchor_lon_deg: float
    anchor_alt_m: float = 0.0
    limit_policy: LimitPolicy = LimitPolicy.REFUSE
    setpoint_message: SetpointMessage = SetpointMessage.POSITION_TARGET
    stream_rate_hz: float = 20.0
    max_rate_hz: float = 50.0
    stale_after_s: float = 0.5
    companion_heartbeat_hz: float = 1.0
    vehicle_heartbeat_timeout_s: float = 2.0
    connect_timeout_s: float = 2.0
    link_up_timeout_s: float = 10.0
    param_timeout_s: float = 5.0
    command_timeout_s: float = 1.0
    command_retries: int = 3
    ekf_timeout_s: float = 60.0
    telemetry_rates: TelemetryRates = msgspec.field(default_factory=TelemetryRates)
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 5.0
    course_alignment_tau_s: float = 10.0  # course.py: heading += (GNSS course − heading) filtered over this (0: off)
    preflight_on_start: bool = False  # run preflight() in __aenter__
    take_control_on_start: bool = False  # also GUIDED + arm in __aenter__ (implies preflight_on_start)

    def __post_init__(self) -> None:
        endpoint = LinkEndpoint.parse(self.endpoint, field="$.endpoint")
        if endpoint.kind == "serial" and importlib.util.find_spec("serial") is None:
            raise ConfigError("a serial endpoint needs pyserial (pip install pyserial)", field="$.endpoint")
        if isinstance(self.vehicle_sysid, bool) or not isinstance(self.vehicle_sysid, int) or not (1 <= self.vehicle_sysid <= 255):
            raise ConfigError(f"must be an integer in [1, 255], got {self.vehicle_sysid!r}", "$.vehicle_sysid")
        _check_range(self.anchor_lat_deg, -90.0, 90.0, "$.anchor_lat_deg")
        _check_range(self.anchor_lon_deg, -180.0, 180.0, "$.anchor_lon_deg")
        _check_range(self.anchor_alt_m, -1000.0, 10000.0, "$.anchor_alt_m")
        if not isinstance(self.limit_policy, LimitPolicy):
            raise ConfigError(f"must be one of {[p.value for p in LimitPolicy]}", "$.limit_policy")
        if not isinstance(self.setpoint_message, SetpointMessage):
            raise ConfigError(f"must be one of {[p.value for p in SetpointMessage]}", "$.setpoint_message")
        _check_range(self.stream_rate_hz, 10.0, 200.0, "$.stream_rate_hz")
        _check_range(self.max_rate_hz, self.stream_rate_hz, 400.0, "$.max_rate_hz")
        # a stop must reach the vehicle well before ArduPilot's own 3 s guided timeout
        _check_range(self.stale_after_s, 0.0, 2.0, "$.stale_after_s", lo_open=True)
        _check_range(self.companion_heartbeat_hz, 0.2, 10.0, "$.companion_heartbeat_hz")
        for name in (
            "vehicle_heartbeat_timeout_s",
            "connect_timeout_s",
            "link_up_timeout_s",
            "param_timeout_s",
            "command_timeout_s",
            "ekf_timeout_s",
            "backoff_initial_s",
        ):
            _check_range(getattr(self, name), 0.0, 3600.0, f"$.{name}", lo_open=True)
        _check_range(self.backoff_max_s, self.backoff_initial_s, 3600.0, "$.backoff_max_s")
        _check_range(self.course_alignment_tau_s, 0.0, 3600.0, "$.course_alignment_tau_s")
        if isinstance(self.command_retries, bool) or not isinstance(self.command_retries, int) or not (0 <= self.command_retries <= 10):
            raise ConfigError(f"must be an integer in [0, 10], got {self.command_retries!r}", "$.command_retries")
