"""What comes from the link: connection changes, vehicle messages (HEARTBEAT → mode, arming and
control release; telemetry → :class:`~gateways.mavlink.gateway.reports.RoverPose`; acks, parameters,
status texts), the bytes written (setpoint rate and latency), and the statistics of all of it."""

from __future__ import annotations

import dataclasses
import logging
import math
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gateways.mavlink import convert
from gateways.mavlink.convert import RoverMode, mode_name
from gateways.mavlink.gateway.config import AUTOPILOT_COMPONENT_ID
from gateways.mavlink.gateway.control import _SetpointTag
from gateways.mavlink.gateway.course import CourseSample
from gateways.mavlink.gateway.reports import EventKind, GatewayState, GatewayStats, RoverPose, _percentile
from gateways.mavlink.link import Outgoing

log = logging.getLogger("gateways.mavlink")
RATE_WINDOW_S = 2.0


class LinkEventsMixin:
    """The link thread's callbacks and their handlers in the loop, for :class:`~gateways.mavlink.gateway.RoverGateway`."""

    def stats(self) -> GatewayStats:
        now = time.monotonic()
        with self._lock:
            writes = [t for t in self._write_times if now - t <= RATE_WINDOW_S]
            latencies = sorted(self._latencies_s)
            counts = dict(self._counts)
        rate = 0.0
        if len(writes) >= 2 and writes[-1] > writes[0]:
            rate = (len(writes) - 1) / (writes[-1] - writes[0])
        link = self._link
        return GatewayStats(
            setpoints_sent=counts.get("setpoints_sent", 0),
            setpoint_rate_hz=rate,
            latency_samples=len(latencies),
            latency_p50_ms=_percentile(latencies, 0.5) * 1e3 if latencies else None,
            latency_p95_ms=_percentile(latencies, 0.95) * 1e3 if latencies else None,
            latency_max_ms=latencies[-1] * 1e3 if latencies else None,
            commands_submitted=counts.get("commands_submitted", 0),
            commands_rejected_non_finite=counts.get("commands_rejected_non_finite", 0),
            commands_rejected_stale=counts.get("commands_rejected_stale", 0),
            commands_rejected_future=counts.get("commands_rejected_future", 0),
            commands_clipped=counts.get("commands_clipped", 0),
            stale_stops=counts.get("stale_stops", 0),
            link_lost_stops=counts.get("link_lost_stops", 0),
            link_drops=counts.get("link_drops", 0),
            reconnects=counts.get("reconnects", 0),
            connect_failures=link.connect_failures if link is not None else 0,
            messages_received=counts.get("messages_received", 0),
            latency_p99_ms=_percentile(latencies, 0.99) * 1e3 if latencies else None,
            poses_without_location=counts.get("poses_without_location", 0),
            heading_offset_deg=math.degrees(self._course.offset_rad) if self._course is not None else 0.0,
            heading_offset_clamped=bool(self._course is not None and self._course.clamped),
        )

    def backoff_history_s(self) -> list[float]:
        """The delays the link waited before its recent connection attempts."""
        return list(self._link.backoff_history_s) if self._link is not None else []

    def _from_link_message(self, msg: mavlink2.MAVLink_message, rx_s: float) -> None:
        self._call_in_loop(self._handle_message, msg, rx_s)

    def _from_link_state(self, connected: bool, detail: str) -> None:
        self._call_in_loop(self._handle_link_state, connected, detail)

    def _from_link_written(self, item: Outgoing, written_s: float) -> None:
        tag = item.tag
        if not isinstance(tag, _SetpointTag):
            return
        with self._lock:
            self._counts["setpoints_sent"] += 1
            self._write_times.append(written_s)
            if tag.submitted_monotonic_s is not None:
                self._latencies_s.append(written_s - tag.submitted_monotonic_s)

    def _handle_link_state(self, connected: bool, detail: str) -> None:
        if connected:
            log.info("link: %s", detail)
            if self._link_connected is not None:
                self._link_connected.set()
        else:
            self._declare_link_down(detail)

    def _declare_link_down(self, detail: str) -> None:
        if not self._link_alive:
            return
        self._link_alive = False
        # what the EKF said no longer holds: the vehicle may have rebooted (preflight must see it again)
        self._vehicle = dataclasses.replace(self._vehicle, ekf_flags=None, gps_fix_type=None, origin=None)
        with self._lock:
            self._counts["link_drops"] += 1
        if self._state is GatewayState.CONTROLLING:
            self._state = GatewayState.SUSPENDED
        self._emit(EventKind.LINK_LOST, detail)
        self._notify()

    def _handle_message(self, msg: mavlink2.MAVLink_message, rx_s: float) -> None:
        if self._state is GatewayState.CLOSED:
            return
        if msg.get_srcSystem() != self.config.vehicle_sysid or msg.get_srcComponent() != AUTOPILOT_COMPONENT_ID:
            return
        with self._lock:
            self._counts["messages_received"] += 1
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            handler(msg, rx_s)
        self._notify()

    def _on_heartbeat(self, msg: mavlink2.MAVLink_message, rx_s: float) -> None:
        if msg.type in (mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER) or (msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID):
            return
        armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
        self._vehicle = dataclasses.replace(self._vehicle, custom_mode=msg.custom_mode, armed=armed, heartbeat_monotonic_s=rx_s)
        if not self._link_alive:
            self._link_alive = True
            if self._ever_up:
                with self._lock:
                    self._counts["reconnects"] += 1
                self._emit(EventKind.RECONNECTED, f"vehicle HEARTBEATs again on {self._endpoint}")
            else:
                self._ever_up = True
                self._emit(EventKind.CONNECTED, f"vehicle system {self.config.vehicle_sysid} on {self._endpoint}")
            if self._state is GatewayState.SUSPENDED:
                if msg.custom_mode == RoverMode.GUIDED and armed:
                    self._state = GatewayState.CONTROLLING
                    self._control_since_s = rx_s
                    self._emit(EventKind.CONTROL_RESUMED, "the vehicle is still GUIDED and armed")
                    self._poke_stream()
                else:
                    self._release(f"after reconnecting the vehicle is {mode_name(msg.custom_mode)}, {'armed' if armed else 'disarmed'}")
                return
        if self._state is GatewayState.CONTROLLING and rx_s > self._control_since_s:
            if msg.custom_mode != RoverMode.GUIDED:
                self._release(f"the vehicle left GUIDED: now {mode_name(msg.custom_mode)}")
            elif not armed:
                self._release("the vehicle disarmed")

    def _release(self, detail: str) -> None:
        self._state = GatewayState.RELEASED
        with self._lock:
            self._last_setpoint = (0.0, 0.0, "released")
        log.warning("control released: %s", detail)
        self._emit(EventKind.CONTROL_RELEASED, detail)

    def _on_command_ack(self, msg: mavlink2.MAVLink_message, rx_s: float) -> None:
        future = self._acks.pop(msg.command, None)
        if future is not None and not future.done():
            future.set_result(msg.result)

    def _on_param_value(self, msg: mavlink2.MAVLink_message, rx_s: float) -> None:
        name = msg.param_id
        self._params[name] = float(msg.param_value)
        future = self._param_waiters.pop(name, None)
        if future is not None and not future.done():
            future.set_result(float(msg.param_value))

    def _on_statustext(self, msg: mavlink2.MAVLink_message, rx_s: float) -> None:
        text = msg.text
        chunk_id = getattr(msg, "id", 0)
        if chunk_id:  # MAVLink 2 long text: chunks share an id; a short chunk is the last
            parts = self._text_chunks.setdefault(chunk_id, [])
            parts.append(text)
            if len(text) >= 50 and len(parts) < 20:
                return
            text = "".join(self._text_chunks.pop(chunk_id))
        self._statustexts.append((rx_s, text))
        self._emit(EventKind.STATUSTEXT, text)

    def _on_ekf_status_report(self, msg: mavlink2.MAVLink_message, rx_s: float) -> None:
        self._vehicle = dataclasses.replace(self._vehicle, ekf_flags=int(msg.flags))

    def _on_gps_raw_int(self, msg: mavlink2.MAVLink_message, rx_s: float) -> None:
        self._vehicle = dataclasses.replace(self._vehicle, gps_fix_type=int(msg.fix_type))

    def _on_gps_global_origin(self, msg: mavlink2.MAVLink_message, rx_s: float) -> None:
        self._vehicle = dataclasses.replace(self._vehicle, origin=(msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1e3))

    def _on_attitude(self, msg: mavlink2.MAVLink_message, rx_s: float) -> None:
        self._attitude = (float(msg.yaw), float(msg.yawspeed), rx_s)

    def _on_local_position_ned(self, msg: mavlink2.MAVLink_message, rx_s: float) -> None:
        east, north, _ = convert.ned_to_enu(msg.x, msg.y, msg.z)
        self._ekf_local = (east, north, rx_s)

    def _on_global_position_int(self, msg: mavlink2.MAVLink_message, rx_s: float) -> None:
        cfg = self.config
        if msg.lat == 0 and msg.lon == 0:
            # ArduPilot streams GLOBAL_POSITION_INT before it has a location, all zeros (SITL: the first
            # ~8 s, before GPS); 0°N 0°E is not a place a rover of this swarm is, but "no position yet"
            with self._lock:
                self._counts["poses_without_location"] += 1
            return
        lat, lon, alt = msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1e3
        east, north, up = (float(c) for c in convert.geodetic_to_enu(lat, lon, alt, cfg.anchor_lat_deg, cfg.anchor_lon_deg, cfg.anchor_alt_m))
        attitude = self._attitude
        if attitude is not None and rx_s - attitude[2] <= 1.0:
            yaw, yawspeed, age = attitude[0], attitude[1], rx_s - attitude[2]
            heading = float(convert.ned_yaw_to_math_heading(yaw))
            _, yaw_rate = convert.body_to_controller(0.0, yawspeed)
        else:
            heading_or_none = convert.hdg_cdeg_to_math_heading(msg.hdg)
            if heading_or_none is None:
                return
            heading, yaw_rate, age = heading_or_none, 0.0, None
            yaw = float(convert.math_heading_to_ned_yaw(heading))
        offset = 0.0
        if self._course is not None:  # the direction the rover moves, not where its compass says it points
            raw_speed = float(convert.forward_speed_from_ned(msg.vx / 100.0, msg.vy / 100.0, yaw))
            offset = self._course.update(CourseSample(msg.time_boot_ms / 1000.0, east, north, heading, raw_speed))
            heading = math.remainder(heading + offset, 2.0 * math.pi)
            yaw = float(convert.math_heading_to_ned_yaw(heading))
        speed = float(convert.forward_speed_from_ned(msg.vx / 100.0, msg.vy / 100.0, yaw))
        ekf = self._ekf_local if self._ekf_local is not None and rx_s - self._ekf_local[2] <= 1.0 else None
        pose = RoverPose(
            stamp_monotonic_s=rx_s,
            time_boot_ms=int(msg.time_boot_ms),
            lat_deg=lat,
            lon_deg=lon,
            alt_m=alt,
            east_m=east,
            north_m=north,
            up_m=up,
            heading_rad=heading,
            speed_m_s=speed,
            yaw_rate_rad_s=yaw_rate,
            attitude_age_s=age,
            ekf_east_m=ekf[0] if ekf else None,
            ekf_north_m=ekf[1] if ekf else None,
            heading_offset_rad=offset,
        )
        self._latest_pose = pose
        if self._on_pose is not None:
            try:
                self._on_pose(pose)
            except Exception:  # a consumer's bug must not stop the telemetry path
                log.exception("on_pose callback failed")
        for sub in list(self._pose_subs):
            sub.put(pose)
