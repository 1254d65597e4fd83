"""``RoverGateway``: its state, lifecycle (an async context manager running the loops in a TaskGroup),
subscriptions, and the helpers its parts share. The parts, one concern each, are mixins:
:class:`~gateways.mavlink.gateway.preflight.PreflightMixin`, :class:`~gateways.mavlink.gateway.control.ControlMixin`,
:class:`~gateways.mavlink.gateway.watchdog.WatchdogMixin`, :class:`~gateways.mavlink.gateway.link_events.LinkEventsMixin`."""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
import random
import threading
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gateways.mavlink.gateway.config import GatewayConfig, SaturationBounds
from gateways.mavlink.gateway.control import ControlMixin, _Command
from gateways.mavlink.gateway.course import CourseAligner
from gateways.mavlink.gateway.limits import VehicleLimits
from gateways.mavlink.gateway.link_events import LinkEventsMixin
from gateways.mavlink.gateway.preflight import PreflightMixin
from gateways.mavlink.gateway.reports import (
    EventKind,
    GatewayEvent,
    GatewayState,
    PreflightReport,
    RoverPose,
    VehicleStatus,
    _Subscription,
)
from gateways.mavlink.gateway.watchdog import WatchdogMixin
from gateways.mavlink.link import LinkEndpoint, MavlinkLink
from swarm.errors import GatewayError

log = logging.getLogger("gateways.mavlink")


class RoverGateway(PreflightMixin, ControlMixin, WatchdogMixin, LinkEventsMixin):
    """One rover's MAVLink gateway. See :mod:`gateways.mavlink.gateway` for the lifecycle.

    ``on_event(GatewayEvent)`` and ``on_pose(RoverPose)`` are called on the event loop; exceptions they
    raise are logged and swallowed.
    """

    def __init__(
        self,
        config: GatewayConfig,
        *,
        on_event: Callable[[GatewayEvent], None] | None = None,
        on_pose: Callable[[RoverPose], None] | None = None,
        rng: random.Random | None = None,
    ) -> None:
        self.config = config
        self._endpoint = LinkEndpoint.parse(config.endpoint, field="$.endpoint")
        self._on_event = on_event
        self._on_pose = on_pose
        self._rng = rng
        self._state = GatewayState.STARTING
        self._vehicle = VehicleStatus()
        self._effective_bounds = config.bounds
        self._vehicle_limits: VehicleLimits | None = None
        self._report: PreflightReport | None = None
        self._params: dict[str, float] = {}
        self._latest_pose: RoverPose | None = None
        self._attitude: tuple[float, float, float] | None = None  # yaw, yawspeed (NED), rx time
        self._ekf_local: tuple[float, float, float] | None = None  # east, north, rx time
        self._course = CourseAligner(tau_s=config.course_alignment_tau_s) if config.course_alignment_tau_s > 0 else None
        self._statustexts: collections.deque[tuple[float, str]] = collections.deque(maxlen=50)
        self._text_chunks: dict[int, list[str]] = {}
        self._event_subs: set[_Subscription] = set()
        self._pose_subs: set[_Subscription] = set()
        self._ever_up = False
        self._link_alive = False
        self._control_since_s = 0.0
        self._t0 = time.monotonic()
        # command slot and counters: shared with other threads (submit_command, link writes)
        self._lock = threading.Lock()
        self._command: _Command | None = None
        self._stop_reason = "no_command"
        self._link_lost_since_s: float | None = None
        self._counts = collections.Counter()
        self._write_times: collections.deque[float] = collections.deque(maxlen=4000)
        self._latencies_s: collections.deque[float] = collections.deque(maxlen=2000)
        self._last_setpoint: tuple[float, float, str] = (0.0, 0.0, "no_command")
        self._last_setpoint_stamp: float | None = None
        self._last_urgent_s = -math.inf
        # asyncio objects, created in __aenter__
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread = 0
        self._link: MavlinkLink | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._tasks: list[asyncio.Task] = []
        self._changed: asyncio.Event | None = None
        self._wake_stream: asyncio.Event | None = None
        self._link_connected: asyncio.Event | None = None
        self._acks: dict[int, asyncio.Future] = {}
        self._command_locks: dict[int, asyncio.Lock] = {}
        self._param_waiters: dict[str, asyncio.Future] = {}
        self._handlers: dict[str, Callable[[mavlink2.MAVLink_message, float], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_ACK": self._on_command_ack,
            "PARAM_VALUE": self._on_param_value,
            "STATUSTEXT": self._on_statustext,
            "EKF_STATUS_REPORT": self._on_ekf_status_report,
            "GPS_RAW_INT": self._on_gps_raw_int,
            "GPS_GLOBAL_ORIGIN": self._on_gps_global_origin,
            "ATTITUDE": self._on_attitude,
            "LOCAL_POSITION_NED": self._on_local_position_ned,
            "GLOBAL_POSITION_INT": self._on_global_position_int,
        }

    @property
    def state(self) -> GatewayState:
        return self._state

    @property
    def link_up(self) -> bool:
        """True while vehicle HEARTBEATs arrive (within ``vehicle_heartbeat_timeout_s``)."""
        return self._link_alive

    @property
    def vehicle(self) -> VehicleStatus:
        return self._vehicle

    @property
    def effective_bounds(self) -> SaturationBounds:
        """The bounds commands are clipped to (the requested ones, or lowered by preflight)."""
        return self._effective_bounds

    @property
    def vehicle_limits(self) -> VehicleLimits | None:
        return self._vehicle_limits

    @property
    def preflight_report(self) -> PreflightReport | None:
        return self._report

    @property
    def latest_pose(self) -> RoverPose | None:
        return self._latest_pose

    @property
    def last_setpoint(self) -> tuple[float, float, str]:
        """(v m/s, ω rad/s, reason) of the last setpoint written; reason "command" or a stop reason."""
        with self._lock:
            return self._last_setpoint

    def recent_statustexts(self) -> list[str]:
        return [text for _, text in self._statustexts]

    async def __aenter__(self) -> RoverGateway:
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        self._changed = asyncio.Event()
        self._wake_stream = asyncio.Event()
        self._link_connected = asyncio.Event()
        self._link = MavlinkLink(
            self._endpoint,
            self.config.vehicle_sysid,
            on_message=self._from_link_message,
            on_state=self._from_link_state,
            on_written=self._from_link_written,
            backoff_initial_s=self.config.backoff_initial_s,
            backoff_max_s=self.config.backoff_max_s,
            connect_timeout_s=self.config.connect_timeout_s,
            rng=self._rng,
        )
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        self._tasks = [
            self._tg.create_task(self._run_companion_heartbeat(), name="companion-heartbeat"),
            self._tg.create_task(self._run_setpoint_stream(), name="setpoint-stream"),
            self._tg.create_task(self._run_watchdog(), name="vehicle-watchdog"),
        ]
        self._link.start()
        try:
            if self.config.preflight_on_start or self.config.take_control_on_start:
                await self.preflight()
            if self.config.take_control_on_start:
                await self.take_control()
        except BaseException as exc:
            await self.__aexit__(type(exc), exc, exc.__traceback__)
            raise
        return self

    async def __aexit__(self, exc_type: object, exc: object, tb: object) -> None:
        try:
            if self._state in (GatewayState.CONTROLLING, GatewayState.SUSPENDED):
                await self._send_final_stops()
        finally:
            self._state = GatewayState.CLOSED
            for task in self._tasks:
                task.cancel()
            if self._tg is not None:
                await self._tg.__aexit__(None, None, None)
            if self._link is not None:
                await asyncio.to_thread(self._link.stop)
            for sub in list(self._event_subs) + list(self._pose_subs):
                sub.close()

    def events(self, maxsize: int = 256) -> _Subscription:
        """An async iterator of :class:`GatewayEvent` from now on (the oldest dropped when full)."""
        return _Subscription(self._event_subs, maxsize)

    def poses(self, maxsize: int = 64) -> _Subscription:
        """An async iterator of :class:`RoverPose` from now on (the oldest dropped when full)."""
        return _Subscription(self._pose_subs, maxsize)

    async def wait_link_up(self, timeout_s: float | None = None) -> None:
        """Wait for vehicle HEARTBEATs (GatewayError after ``timeout_s``, default ``link_up_timeout_s``)."""
        timeout_s = self.config.link_up_timeout_s if timeout_s is None else timeout_s
        await self._wait_until(
            lambda: self._link_alive,
            timeout_s,
            f"no HEARTBEAT from system {self.config.vehicle_sysid} on {self._endpoint}",
            "wait_link_up()",
        )

    def _call_in_loop(self, fn: Callable[..., object], *args: object) -> None:
        loop = self._loop
        if loop is None:
            return
        if threading.get_ident() == self._loop_thread:
            fn(*args)
            return
        with contextlib.suppress(RuntimeError):  # the loop is closed: we are shutting down
            loop.call_soon_threadsafe(fn, *args)

    def _poke_stream(self) -> None:
        if self._wake_stream is not None:
            self._call_in_loop(self._wake_stream.set)

    def _emit(self, kind: EventKind, detail: str) -> None:
        event = GatewayEvent(kind=kind, detail=detail, stamp_monotonic_s=time.monotonic())
        if kind is not EventKind.STATUSTEXT:
            log.info("event %s: %s", kind.value, detail)
        if self._on_event is not None:
            try:
                self._on_event(event)
            except Exception:  # a consumer's bug must not stop the gateway
                log.exception("on_event callback failed")
        for sub in list(self._event_subs):
            sub.put(event)

    def _notify(self) -> None:
        if self._changed is not None:
            self._changed.set()

    async def _wait_until(
        self,
        predicate: Callable[[], bool],
        timeout_s: float,
        failure: str | Callable[[], str],
        operation: str,
    ) -> None:
        assert self._changed is not None
        deadline = time.monotonic() + timeout_s
        while not predicate():
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                text = failure() if callable(failure) else failure
                raise GatewayError(f"{text} (after {timeout_s:g} s)", operation=operation)
            self._changed.clear()
            try:
                async with asyncio.timeout(remaining):
                    await self._changed.wait()
            except TimeoutError:
                pass

    def _require_open(self, operation: str) -> None:
        if self._loop is None or self._state is GatewayState.CLOSED:
            raise GatewayError("the gateway is not running (use `async with RoverGateway(...)`)", operation)
