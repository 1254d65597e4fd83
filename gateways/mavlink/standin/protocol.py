"""The stand-in's MAVLink side: HEARTBEAT and telemetry on their intervals, the messages it answers
(COMMAND_LONG/COMMAND_INT, SET_MODE, PARAM_REQUEST_READ/LIST, PARAM_SET, setpoints) and STATUSTEXT,
each as ArduPilot Rover does (docs/mavlink.md)."""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gateways.mavlink import convert
from gateways.mavlink.convert import RoverMode
from gateways.mavlink.standin.vehicle import AUTOPILOT_MODES, DEFAULT_INTERVALS_S, FORCE_ARM_MAGIC, HAS_MANUAL_INPUT

if TYPE_CHECKING:
    from gateways.mavlink.standin.server import Peer


class ProtocolMixin:
    """MAVLink in and out for :class:`~gateways.mavlink.standin.server.StandinRover`; peers are the
    server's (:class:`~gateways.mavlink.standin.server.Peer`)."""

    def _boot_ms(self) -> int:
        return int(self._sim_s * 1000.0) & 0xFFFFFFFF

    def _heartbeat_msg(self) -> mavlink2.MAVLink_message:
        base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.mode in HAS_MANUAL_INPUT:
            base_mode |= mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in AUTOPILOT_MODES:
            base_mode |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base_mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink2.MAV_STATE_STANDBY if self.mode == RoverMode.HOLD else mavlink2.MAV_STATE_ACTIVE
        return mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_GROUND_ROVER,
            mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode,
            int(self.mode),
            status,
            3,
        )

    def _velocity_ned(self) -> tuple[float, float]:
        psi = float(self._psi)
        return self._speed_m_s * math.sin(psi), self._speed_m_s * math.cos(psi)  # (north, east)

    def _telemetry_msg(self, msg_id: int) -> mavlink2.MAVLink_message | None:
        lat, lon, alt = self.location()
        v_north, v_east = self._velocity_ned()
        yaw = self.yaw_ned_rad() + math.radians(self.cfg.yaw_bias_deg)  # the estimate: --yaw-bias-deg off the truth
        psi_reported = float(convert.ned_yaw_to_math_heading(yaw))
        if msg_id == mavlink2.MAVLINK_MSG_ID_ATTITUDE:
            return mavlink2.MAVLink_attitude_message(self._boot_ms(), 0.0, 0.0, yaw, 0.0, 0.0, self._yaw_rate_ned_rad_s)
        if msg_id == mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            if not self.gps_fix:
                # no location yet: ArduPilot still streams it, all zeros (GCS_MAVLINK::send_global_position_int
                # sends the Location that AHRS::get_location left untouched; seen on SITL for the first ~8 s)
                return mavlink2.MAVLink_global_position_int_message(
                    self._boot_ms(), 0, 0, 0, 0, 0, 0, 0, convert.math_heading_to_hdg_cdeg(psi_reported)
                )
            return mavlink2.MAVLink_global_position_int_message(
                self._boot_ms(),
                round(lat * 1e7),
                round(lon * 1e7),
                round(alt * 1000.0),
                0,
                round(v_north * 100.0),
                round(v_east * 100.0),
                0,
                convert.math_heading_to_hdg_cdeg(psi_reported),
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if self._origin is None:
                return None
            east, north, up = convert.geodetic_to_enu(lat, lon, alt, *self._origin)
            return mavlink2.MAVLink_local_position_ned_message(self._boot_ms(), float(north), float(east), float(-up), v_north, v_east, 0.0)
        if msg_id == mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT:
            fix = mavlink2.GPS_FIX_TYPE_3D_FIX if self.gps_fix else mavlink2.GPS_FIX_TYPE_NO_FIX
            cog = round(math.degrees(math.atan2(v_east, v_north)) % 360.0 * 100.0) % 36000
            return mavlink2.MAVLink_gps_raw_int_message(
                int(self._sim_s * 1e6),
                fix,
                round(lat * 1e7) if self.gps_fix else 0,
                round(lon * 1e7) if self.gps_fix else 0,
                round(alt * 1000.0) if self.gps_fix else 0,
                121 if self.gps_fix else 65535,
                200 if self.gps_fix else 65535,
                round(abs(self._speed_m_s) * 100.0),
                cog,
                10 if self.gps_fix else 0,
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            good = self.ekf_using_gps
            return mavlink2.MAVLink_ekf_status_report_message(self._ekf_flags(), 0.05 if good else 0.0, 0.05 if good else 0.0, 0.05, 0.02, 0.0)
        if msg_id == mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            return self._gps_global_origin_msg()
        return None

    def _gps_global_origin_msg(self) -> mavlink2.MAVLink_message | None:
        if self._origin is None:
            return None
        lat, lon, alt = self._origin
        return mavlink2.MAVLink_gps_global_origin_message(round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0), int(self._sim_s * 1e6))

    def _debug_msgs(self) -> list[mavlink2.MAVLink_message]:
        now = time.monotonic()
        stamps = self.counters.setpoint_stamps_s
        recent = sum(1 for t in stamps if now - t <= 1.0)
        target = self.target
        values = {
            "SP_HZ": float(recent),
            "SP_SPD": target.speed_m_s if target is not None else 0.0,
            "SP_YAWR": target.turn_rate_ned_rad_s if target is not None else 0.0,
            "SP_REF": float(self.counters.refused_acc_ignore),
            "SP_DROP": float(self.counters.dropped),
            "SPEED": self._speed_m_s,
        }
        return [mavlink2.MAVLink_named_value_float_message(self._boot_ms(), name.encode(), value) for name, value in values.items()]

    def _send_due_telemetry(self) -> None:
        now = self._sim_s
        if now >= self._next_due.get(mavlink2.MAVLINK_MSG_ID_HEARTBEAT, 0.0):
            self._next_due[mavlink2.MAVLINK_MSG_ID_HEARTBEAT] = now + 1.0
            self._broadcast(self._heartbeat_msg())
        for msg_id, interval in self._intervals.items():
            if interval is None:
                continue
            due = self._next_due.get(msg_id, 0.0)
            if now >= due:
                following = due + interval
                self._next_due[msg_id] = following if following > now else now + interval
                msg = self._telemetry_msg(msg_id)
                if msg is not None:
                    self._broadcast(msg)
        if self.cfg.debug_telemetry and now >= self._next_due.get(-1, 0.0):
            self._next_due[-1] = now + 0.1
            for msg in self._debug_msgs():
                self._broadcast(msg)

    def _for_me(self, m: mavlink2.MAVLink_message) -> bool:
        target_system = getattr(m, "target_system", 0)
        target_component = getattr(m, "target_component", 0)
        return target_system in (0, self.sysid) and target_component in (0, mavlink2.MAV_COMP_ID_AUTOPILOT1)

    def handle(self, m: mavlink2.MAVLink_message, peer: Peer) -> None:
        kind = m.get_type()
        if kind in ("HEARTBEAT", "STATUSTEXT") or not self._for_me(m):
            return
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            self.handle_set_position_target_local_ned(m)
        elif kind == "SET_ATTITUDE_TARGET":
            self.handle_set_attitude_target(m)
        elif kind == "COMMAND_LONG":
            self._handle_command(m, peer, (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7))
        elif kind == "COMMAND_INT":
            self._handle_command(m, peer, (m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z))
        elif kind == "SET_MODE":
            ok = bool(m.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and self.set_mode(m.custom_mode, f"SET_MODE from {peer.label}")
            result = mavlink2.MAV_RESULT_ACCEPTED if ok else mavlink2.MAV_RESULT_FAILED
            # ArduPilot acks SET_MODE with a COMMAND_ACK whose command is the message id (11)
            peer.send(mavlink2.MAVLink_command_ack_message(mavlink2.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))
        elif kind == "PARAM_REQUEST_READ":
            self._handle_param_read(m, peer)
        elif kind == "PARAM_REQUEST_LIST":
            for index, name in enumerate(self.params):
                peer.send(self._param_value_msg(name, index))
        elif kind == "PARAM_SET":
            self._handle_param_set(m)

    def _handle_command(self, m: mavlink2.MAVLink_message, peer: Peer, p: tuple[float, ...]) -> None:
        cmd = m.command
        result = mavlink2.MAV_RESULT_UNSUPPORTED
        if cmd == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                ok = self.arm(force=int(p[1]) == FORCE_ARM_MAGIC)
            elif p[0] == 0.0:
                ok = self.disarm()
            else:
                ok = False
            result = mavlink2.MAV_RESULT_ACCEPTED if ok else mavlink2.MAV_RESULT_FAILED
        elif cmd == mavlink2.MAV_CMD_DO_SET_MODE:
            ok = (int(p[0]) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and self.set_mode(int(p[1]), f"DO_SET_MODE from {peer.label}")
            result = mavlink2.MAV_RESULT_ACCEPTED if ok else mavlink2.MAV_RESULT_FAILED
        elif cmd == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(p[0]), float(p[1]))
        elif cmd == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0])
            msg = (
                self._heartbeat_msg()
                if msg_id == mavlink2.MAVLINK_MSG_ID_HEARTBEAT
                else (self._telemetry_msg(msg_id) if msg_id in DEFAULT_INTERVALS_S else None)
            )
            result = mavlink2.MAV_RESULT_ACCEPTED if msg is not None else mavlink2.MAV_RESULT_FAILED
            peer.send(mavlink2.MAVLink_command_ack_message(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))
            if msg is not None:
                peer.send(msg)
            return
        peer.send(mavlink2.MAVLink_command_ack_message(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))
        texts, self._after_ack = self._after_ack, []
        for severity, text in texts:
            self._statustext(severity, text)

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        if msg_id not in DEFAULT_INTERVALS_S or not math.isfinite(interval_us):
            return mavlink2.MAV_RESULT_FAILED
        if interval_us == 0.0:
            self._intervals[msg_id] = DEFAULT_INTERVALS_S[msg_id]
        elif interval_us < 0.0:
            self._intervals[msg_id] = None
        else:
            self._intervals[msg_id] = max(interval_us * 1e-6, 1.0 / self.cfg.rate_hz)
        self._next_due[msg_id] = self._sim_s
        return mavlink2.MAV_RESULT_ACCEPTED

    def _param_value_msg(self, name: str, index: int | None = None) -> mavlink2.MAVLink_message:
        if index is None:
            index = list(self.params).index(name)
        return mavlink2.MAVLink_param_value_message(name.encode(), self.params[name], self._specs[name].param_type, len(self.params), index)

    def _handle_param_read(self, m: mavlink2.MAVLink_message, peer: Peer) -> None:
        names = list(self.params)
        name = m.param_id
        if m.param_index >= 0 and not name:
            if m.param_index < len(names):
                peer.send(self._param_value_msg(names[m.param_index], m.param_index))
            return
        if name in self.params:
            peer.send(self._param_value_msg(name))
        # unknown names get no answer, as in ArduPilot

    def _handle_param_set(self, m: mavlink2.MAVLink_message) -> None:
        name = m.param_id
        value = float(m.param_value)
        if name not in self.params or not math.isfinite(value):
            return
        self.params[name] = self._coerce(name, value)
        self._log(f"param {name} = {self.params[name]}")
        self._broadcast(self._param_value_msg(name))

    def _statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT; a text over 50 bytes goes in chunks sharing a non-zero id (MAVLink 2)."""
        data = text.encode()
        if len(data) <= 50:
            self._broadcast(mavlink2.MAVLink_statustext_message(severity, data))
            return
        self._text_id = self._text_id % 65535 + 1
        chunks = [data[i : i + 50] for i in range(0, len(data), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")  # a short (here empty) chunk marks the end
        for seq, chunk in enumerate(chunks):
            self._broadcast(mavlink2.MAVLink_statustext_message(severity, chunk, self._text_id, seq))
