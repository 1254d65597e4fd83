"""The control stream: taking control (GUIDED, arm), the controller's commands, the setpoints streamed
from them (a stop when a command is stale, non-finite, from the future, or the controller's link is
lost), and releasing control."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gateways.mavlink import convert
from gateways.mavlink.convert import RoverMode
from gateways.mavlink.gateway.config import AUTOPILOT_COMPONENT_ID, SetpointMessage
from gateways.mavlink.gateway.preflight import _result_name
from gateways.mavlink.gateway.reports import EventKind, GatewayState
from swarm.errors import GatewayError


@dataclass(frozen=True, slots=True)
class _Command:
    v_m_s: float
    omega_rad_s: float
    stamp_monotonic_s: float
    submitted_monotonic_s: float


@dataclass(frozen=True, slots=True)
class _SetpointTag:
    submitted_monotonic_s: float | None  # set on the first write of a new command: a latency sample


FUTURE_STAMP_TOLERANCE_S = 0.05
REFUSAL_TEXT_WAIT_S = 1.0
"""How long a refusal waits for the vehicle's STATUSTEXT saying why (they follow the COMMAND_ACK)."""
PREARM_LOOKBACK_S = 35.0
"""Periodic "PreArm: …" texts this recent are part of a refusal's reasons (ArduPilot: every 30 s)."""


def _is_reason(text: str) -> bool:
    """A STATUSTEXT that explains a refused arm or mode change (AP_Arming::check_failed, Rover::set_mode)."""
    return text.startswith(("Arm:", "PreArm:")) or "mode change failed" in text.lower() or "mode change to" in text.lower()


class ControlMixin:
    """Commands in, setpoints out: :meth:`take_control`, :meth:`submit_command`, :meth:`link_lost`,
    :meth:`release_control` of :class:`~gateways.mavlink.gateway.RoverGateway` and its setpoint stream."""

    def submit_command(self, v_m_s: float, omega_rad_s: float, stamp_monotonic_s: float) -> bool:
        """Offer the controller's latest (v m/s, ω rad/s CCW) stamped with ``time.monotonic()`` seconds.

        Returns False when the command is rejected: non-finite (→ a stop is streamed), stamped in the
        future (→ stop), or already older than ``stale_after_s`` (the previous command stays, and goes
        stale by itself). Accepted values are clipped to :attr:`effective_bounds`. Thread-safe.
        """
        now = time.monotonic()
        accepted = False
        with self._lock:
            self._counts["commands_submitted"] += 1
            values = (v_m_s, omega_rad_s, stamp_monotonic_s)
            if not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in values):
                self._counts["commands_rejected_non_finite"] += 1
                self._command = None
                self._stop_reason = "non_finite"
            elif stamp_monotonic_s > now + FUTURE_STAMP_TOLERANCE_S:
                self._counts["commands_rejected_future"] += 1
                self._command = None
                self._stop_reason = "future"
            elif now - stamp_monotonic_s > self.config.stale_after_s:
                self._counts["commands_rejected_stale"] += 1
                return False
            else:
                v, omega, clipped = self._effective_bounds.clip(float(v_m_s), float(omega_rad_s))
                if clipped:
                    self._counts["commands_clipped"] += 1
                self._command = _Command(v, omega, float(stamp_monotonic_s), now)
                if self._link_lost_since_s is not None and stamp_monotonic_s > self._link_lost_since_s:
                    self._link_lost_since_s = None
                accepted = True
        self._poke_stream()
        return accepted

    def link_lost(self) -> None:
        """The controller's side of the link is lost: stream a stop until a command newer than now arrives.

        Thread-safe.
        """
        with self._lock:
            self._link_lost_since_s = time.monotonic()
        self._poke_stream()

    async def take_control(self) -> None:
        """Set GUIDED and arm (only here, only when asked), then stream setpoints."""
        op = "take_control()"
        self._require_open(op)
        if self._report is None:
            raise GatewayError("preflight() has not passed", operation=op)
        if self._state is GatewayState.CONTROLLING:
            return
        await self.wait_link_up()
        if self._vehicle.custom_mode != RoverMode.GUIDED:
            mark = time.monotonic()
            result = await self._command_long(
                mavlink2.MAV_CMD_DO_SET_MODE,
                (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, RoverMode.GUIDED),
                op,
            )
            if result != mavlink2.MAV_RESULT_ACCEPTED:
                raise GatewayError(
                    f"the vehicle refused GUIDED ({_result_name(result)}){await self._refusal_reasons(mark)}",
                    operation=op,
                )
            # ArduPilot acks after the mode changed, and sends in order: HEARTBEATs from now on show it
            self._vehicle = dataclasses.replace(self._vehicle, custom_mode=RoverMode.GUIDED)
        if not self._vehicle.armed:
            mark = time.monotonic()
            result = await self._command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0), op)
            if result != mavlink2.MAV_RESULT_ACCEPTED:
                raise GatewayError(
                    f"the vehicle refused to arm ({_result_name(result)}){await self._refusal_reasons(mark)}",
                    operation=op,
                )
            self._vehicle = dataclasses.replace(self._vehicle, armed=True)
        self._control_since_s = time.monotonic()
        self._state = GatewayState.CONTROLLING
        self._emit(EventKind.CONTROL_TAKEN, "GUIDED and armed; streaming setpoints")
        self._poke_stream()

    async def _refusal_reasons(self, mark_s: float) -> str:
        """ArduPilot's own reasons for a refusal of a command sent at ``mark_s``: ": text; text…" or "".

        ArduPilot queues its STATUSTEXTs, so the ones a refused arm produces ("Arm: 3D Accel calibration
        needed") arrive *after* the COMMAND_ACK (seen on SITL): wait up to :data:`REFUSAL_TEXT_WAIT_S`
        for one. Also the periodic "PreArm: …" reports of the last :data:`PREARM_LOOKBACK_S` (ArduPilot
        repeats them every 30 s while disarmed), each text once, oldest first."""
        def after() -> list[str]:
            return [text for t, text in self._statustexts if t >= mark_s]

        with contextlib.suppress(GatewayError):  # no text: the refusal is reported without one
            await self._wait_until(lambda: any(_is_reason(text) for text in after()), REFUSAL_TEXT_WAIT_S, "", "")
        before = [text for t, text in self._statustexts if mark_s - PREARM_LOOKBACK_S <= t < mark_s and text.startswith("PreArm:")]
        texts = list(dict.fromkeys([*before, *after()]))
        return (": " + "; ".join(texts)) if texts else ""

    async def release_control(self, *, set_hold: bool = False) -> None:
        """Stop commanding: a few stop setpoints, then silence (and HOLD if ``set_hold``)."""
        if self._state not in (GatewayState.CONTROLLING, GatewayState.SUSPENDED):
            return
        await self._send_final_stops()
        self._state = GatewayState.READY
        self._emit(EventKind.CONTROL_RELEASED, "released by the gateway")
        if set_hold:
            await self._command_long(
                mavlink2.MAV_CMD_DO_SET_MODE,
                (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, RoverMode.HOLD),
                "release_control()",
            )

    async def _run_setpoint_stream(self) -> None:
        assert self._wake_stream is not None
        period = 1.0 / self.config.stream_rate_hz
        min_gap = 1.0 / self.config.max_rate_hz
        next_due = time.monotonic()
        while True:
            timeout = max(0.0, next_due - time.monotonic())
            try:
                async with asyncio.timeout(timeout):
                    await self._wake_stream.wait()
            except TimeoutError:
                pass
            self._wake_stream.clear()
            now = time.monotonic()
            if self._state is not GatewayState.CONTROLLING or not self._link_alive:
                next_due = now + period
                continue
            if self._setpoint_changed(now):
                # a new command or a new stop goes out at once, at most max_rate_hz such sends
                if now - self._last_urgent_s < min_gap:
                    next_due = min(next_due, self._last_urgent_s + min_gap)
                    continue
                self._last_urgent_s = now
            elif now < next_due:
                continue  # woken early with nothing new: keep the stream's cadence
            self._send_setpoint(now)
            next_due = now + period
            with self._lock:  # wake exactly when the command goes stale, not up to a period later
                command = self._command
            if command is not None and self._last_setpoint[2] == "command":
                next_due = min(next_due, command.stamp_monotonic_s + self.config.stale_after_s + 1e-3)

    def _select_setpoint(self, now: float) -> tuple[float, float, str, _Command | None]:
        """(v, ω, reason, command) to stream now; call with the lock held."""
        command = self._command
        if self._link_lost_since_s is not None:
            return 0.0, 0.0, "link_lost", command
        if command is None:
            return 0.0, 0.0, self._stop_reason, command
        if now - command.stamp_monotonic_s > self.config.stale_after_s:
            return 0.0, 0.0, "stale", command
        return command.v_m_s, command.omega_rad_s, "command", command

    def _setpoint_changed(self, now: float) -> bool:
        """True if the setpoint to stream differs from the last one written (a new command or stop)."""
        with self._lock:
            _, _, reason, command = self._select_setpoint(now)
            if reason != self._last_setpoint[2]:
                return True
            return reason == "command" and command is not None and (command.stamp_monotonic_s != self._last_setpoint_stamp)

    def _send_setpoint(self, now: float) -> None:
        assert self._link is not None
        with self._lock:
            v, omega, reason, command = self._select_setpoint(now)
            first_write = reason == "command" and self._last_setpoint_stamp != command.stamp_monotonic_s
            tag = _SetpointTag(command.submitted_monotonic_s if first_write else None)
            if reason == "command":
                self._last_setpoint_stamp = command.stamp_monotonic_s
            previous = self._last_setpoint[2]
            self._last_setpoint = (v, omega, reason)
            if reason != previous and reason != "command":
                if reason == "stale":
                    self._counts["stale_stops"] += 1
                elif reason == "link_lost":
                    self._counts["link_lost_stops"] += 1
        if reason != previous and reason != "command":
            self._emit(EventKind.STOP_COMMANDED, reason)
        self._link.send(self._setpoint_message(v, omega), tag)

    def _setpoint_message(self, v_m_s: float, omega_rad_s: float) -> mavlink2.MAVLink_message:
        boot_ms = int((time.monotonic() - self._t0) * 1000.0) & 0xFFFFFFFF
        target = (self.config.vehicle_sysid, AUTOPILOT_COMPONENT_ID)
        if self.config.setpoint_message is SetpointMessage.ATTITUDE_TARGET:
            wp_speed = self._vehicle_limits.wp_speed_m_s if self._vehicle_limits else 0.0
            f = convert.attitude_target_fields(v_m_s, omega_rad_s, wp_speed)
            return mavlink2.MAVLink_set_attitude_target_message(
                boot_ms,
                *target,
                f.type_mask,
                list(f.q),
                f.body_roll_rate_rad_s,
                f.body_pitch_rate_rad_s,
                f.body_yaw_rate_rad_s,
                f.thrust,
            )
        vx_body_m_s, yaw_rate_ned_rad_s = convert.controller_to_body(v_m_s, omega_rad_s)
        return mavlink2.MAVLink_set_position_target_local_ned_message(
            boot_ms,
            *target,
            mavlink2.MAV_FRAME_BODY_NED,
            convert.TYPE_MASK_VELOCITY_YAW_RATE,
            0.0,
            0.0,
            0.0,
            vx_body_m_s,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            yaw_rate_ned_rad_s,
        )

    async def _send_final_stops(self) -> None:
        assert self._link is not None
        for _ in range(3):
            with self._lock:
                self._last_setpoint = (0.0, 0.0, "released")
            self._link.send(self._setpoint_message(0.0, 0.0), _SetpointTag(None))
            await asyncio.sleep(0.05)  # spacing between redundant stops, not a synchronisation
