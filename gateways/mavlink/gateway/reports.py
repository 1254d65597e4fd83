"""What the gateway reports: the preflight report, poses, statistics, its state, events, the vehicle's
status, and the subscriptions that deliver events and poses."""

from __future__ import annotations

import asyncio
import enum
import math
from dataclasses import dataclass

from gateways.mavlink.gateway.config import SaturationBounds, _Struct
from gateways.mavlink.gateway.limits import VehicleLimits


class PreflightReport(_Struct):
    vehicle_limits: VehicleLimits
    requested_bounds: SaturationBounds
    effective_bounds: SaturationBounds
    lowered: tuple[str, ...]
    warnings: tuple[str, ...]
    ekf_flags: int


class RoverPose(_Struct):
    """One telemetry sample, converted at the edge: positions about the configured anchor (ENU),
    heading ψ counter-clockwise from east, yaw rate counter-clockwise."""

    stamp_monotonic_s: float
    time_boot_ms: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    east_m: float
    north_m: float
    up_m: float
    heading_rad: float
    speed_m_s: float  # signed forward speed
    yaw_rate_rad_s: float
    attitude_age_s: float | None  # None: heading from GLOBAL_POSITION_INT.hdg, yaw rate unknown (0)
    ekf_east_m: float | None = None  # LOCAL_POSITION_NED: about the vehicle's own EKF origin
    ekf_north_m: float | None = None
    heading_offset_rad: float = 0.0  # course alignment (course.py) already added to heading_rad


class GatewayStats(_Struct):
    setpoints_sent: int
    setpoint_rate_hz: float  # over the last RATE_WINDOW_S of writes
    latency_samples: int
    latency_p50_ms: float | None  # submit_command → bytes written
    latency_p95_ms: float | None
    latency_max_ms: float | None
    commands_submitted: int
    commands_rejected_non_finite: int
    commands_rejected_stale: int
    commands_rejected_future: int
    commands_clipped: int
    stale_stops: int
    link_lost_stops: int
    link_drops: int
    reconnects: int
    connect_failures: int
    messages_received: int
    latency_p99_ms: float | None = None
    poses_without_location: int = 0  # GLOBAL_POSITION_INT at lat = lon = 0: the vehicle has no position yet
    heading_offset_deg: float = 0.0  # course alignment: GNSS course − the vehicle's heading, CCW (course.py)
    heading_offset_clamped: bool = False


class GatewayState(enum.StrEnum):
    STARTING = "starting"  # link coming up / preflight not passed
    READY = "ready"  # preflight passed, not commanding
    CONTROLLING = "controlling"  # GUIDED + armed, streaming setpoints
    SUSPENDED = "suspended"  # was controlling, the vehicle link is down
    RELEASED = "released"  # the vehicle left GUIDED or disarmed; waits for take_control()
    CLOSED = "closed"


class EventKind(enum.StrEnum):
    CONNECTED = "connected"  # first vehicle HEARTBEAT on this link
    RECONNECTED = "reconnected"
    LINK_LOST = "link_lost"  # connection closed, or no HEARTBEAT for vehicle_heartbeat_timeout_s
    LIMITS_LOWERED = "limits_lowered"
    WARNING = "warning"
    CONTROL_TAKEN = "control_taken"
    CONTROL_RESUMED = "control_resumed"
    CONTROL_RELEASED = "control_released"  # the vehicle left GUIDED / disarmed, or release_control()
    STOP_COMMANDED = "stop_commanded"  # streaming a stop: stale, non_finite, future, link_lost, no_command
    STATUSTEXT = "statustext"


class GatewayEvent(_Struct):
    kind: EventKind
    detail: str
    stamp_monotonic_s: float


@dataclass(frozen=True, slots=True)
class VehicleStatus:
    """The latest vehicle HEARTBEAT / EKF / GPS state."""

    custom_mode: int | None = None
    armed: bool = False
    heartbeat_monotonic_s: float | None = None
    ekf_flags: int | None = None
    gps_fix_type: int | None = None
    origin: tuple[float, float, float] | None = None  # GPS_GLOBAL_ORIGIN lat, lon deg, alt m


def _percentile(sorted_values: list[float], q: float) -> float:
    index = min(len(sorted_values) - 1, max(0, math.ceil(q * len(sorted_values)) - 1))
    return sorted_values[index]


class _Subscription:
    """An async iterator over events or poses; registered on creation, closed with ``close()``."""

    def __init__(self, owner: set[_Subscription], maxsize: int) -> None:
        self._owner = owner
        self._queue: asyncio.Queue = asyncio.Queue(maxsize=maxsize)
        self.dropped = 0
        owner.add(self)

    def put(self, item: object) -> None:
        if self._queue.full():
            self._queue.get_nowait()  # drop the oldest: consumers want the latest
            self.dropped += 1
        self._queue.put_nowait(item)

    def close(self) -> None:
        self._owner.discard(self)
        if self._queue.full():
            self._queue.get_nowait()
        self._queue.put_nowait(_CLOSED)

    def __aiter__(self) -> _Subscription:
        return self

    async def __anext__(self) -> object:
        item = await self._queue.get()
        if item is _CLOSED:
            self._owner.discard(self)
            raise StopAsyncIteration
        return item

    async def __aenter__(self) -> _Subscription:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()


_CLOSED = object()
