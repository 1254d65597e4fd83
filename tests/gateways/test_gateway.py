"""The gateway against stand-in rovers running as real processes (gateways/mavlink/gateway/).

The gateway runs on an asyncio loop; an :class:`Observer` (a second TCP connection, its own thread)
watches what the *vehicle* received through the stand-in's debug NAMED_VALUE_FLOATs.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import random
import select
import socket
import threading
import time
import tty

import msgspec
import pytest
from gateway_helpers import HOME, free_port
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gateways.mavlink import convert
from gateways.mavlink.convert import RoverMode
from gateways.mavlink.gateway import (
    EventKind,
    GatewayConfig,
    GatewayState,
    LimitPolicy,
    RoverGateway,
    SaturationBounds,
    SetpointMessage,
    VehicleLimits,
    reconcile_bounds,
)
from swarm.errors import ConfigError, GatewayError

BOUNDS = SaturationBounds(v_min_m_s=-1.0, v_max_m_s=1.5, omega_min_rad_s=-1.0, omega_max_rad_s=1.0)
TEST_TIMEOUT_S = 25.0


def make_config(port: int, **overrides: object) -> GatewayConfig:
    fields = {
        "endpoint": f"tcp:127.0.0.1:{port}",
        "vehicle_sysid": 1,
        "bounds": BOUNDS,
        "anchor_lat_deg": HOME[0],
        "anchor_lon_deg": HOME[1],
        "anchor_alt_m": HOME[2],
    }
    fields.update(overrides)
    return GatewayConfig(**fields)


def run(coro) -> object:
    """Run one scenario on a fresh loop, with a deadline for the whole test."""

    async def bounded():
        async with asyncio.timeout(TEST_TIMEOUT_S):
            return await coro

    return asyncio.run(bounded())


async def until(predicate, timeout_s: float, what: str, interval_s: float = 0.01) -> object:
    """Poll ``predicate`` on the loop until it is truthy; AssertionError naming ``what`` at the deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(interval_s)


class Driver:
    """Submits (v, ω) at a fixed rate on the loop, like the controller would."""

    def __init__(self, gw: RoverGateway, v_m_s: float, omega_rad_s: float, rate_hz: float = 10.0) -> None:
        self.gw, self.v, self.omega, self.rate_hz = gw, v_m_s, omega_rad_s, rate_hz
        self.last_submit_s: float | None = None
        self._task: asyncio.Task | None = None

    async def _run(self) -> None:
        while True:
            self.gw.submit_command(self.v, self.omega, time.monotonic())
            self.last_submit_s = time.monotonic()
            await asyncio.sleep(1.0 / self.rate_hz)  # the controller's cadence

    def __enter__(self) -> Driver:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="test-driver")
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            self._task = None


def collect_events(gw: RoverGateway) -> list:
    events: list = []
    sub = gw.events()

    async def pump():
        async for event in sub:
            events.append(event)

    asyncio.get_running_loop().create_task(pump(), name="test-events")
    return events


def kinds(events) -> list[EventKind]:
    return [e.kind for e in events]


# --- configuration (no processes) ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "overrides, field",
    [
        ({"stream_rate_hz": 5.0}, "$.stream_rate_hz"),
        ({"stale_after_s": 3.0}, "$.stale_after_s"),
        ({"stale_after_s": math.nan}, "$.stale_after_s"),
        ({"endpoint": "bogus"}, "$.endpoint"),
        ({"vehicle_sysid": 0}, "$.vehicle_sysid"),
        ({"anchor_lat_deg": 91.0}, "$.anchor_lat_deg"),
        ({"backoff_max_s": 0.01}, "$.backoff_max_s"),
    ],
)
def test_config_errors_name_the_field(overrides, field):
    with pytest.raises(ConfigError) as info:
        make_config(5760, **overrides)
    assert info.value.field == field


def test_bounds_are_validated():
    with pytest.raises(ConfigError) as info:
        SaturationBounds(v_min_m_s=1.0, v_max_m_s=0.5, omega_min_rad_s=-1.0, omega_max_rad_s=1.0)
    assert info.value.field == "$.bounds.v_min_m_s"
    with pytest.raises(ConfigError, match="finite"):
        SaturationBounds(v_min_m_s=0.0, v_max_m_s=math.inf, omega_min_rad_s=-1.0, omega_max_rad_s=1.0)


def test_config_decodes_from_json_and_rejects_unknown_fields():
    raw = (
        b'{"endpoint": "udpin:127.0.0.1:14550", "vehicle_sysid": 2, "anchor_lat_deg": 47.0,'
        b' "anchor_lon_deg": 8.0, "limit_policy": "lower", "bounds": {"v_min_m_s": 0, "v_max_m_s": 1,'
        b' "omega_min_rad_s": -1, "omega_max_rad_s": 1}}'
    )
    config = msgspec.json.decode(raw, type=GatewayConfig)
    assert config.limit_policy is LimitPolicy.LOWER and config.stream_rate_hz == 20.0
    with pytest.raises(msgspec.ValidationError, match="speed"):
        msgspec.json.decode(raw[:-1] + b', "speed": 3}', type=GatewayConfig)


LIMITS = VehicleLimits(
    wp_speed_m_s=2.0,
    accel_max_m_s2=1.0,
    decel_max_m_s2=0.0,
    str_rat_max_deg_s=120.0,
    turn_max_g=0.6,
    guided_timeout_s=3.0,
    skid_steering=True,
    turn_radius_m=0.9,
    frame_class=1,
)


def test_bounds_inside_the_vehicle_are_kept():
    assert reconcile_bounds(BOUNDS, LIMITS, LimitPolicy.REFUSE) == (BOUNDS, ())


def test_bounds_outside_the_vehicle_are_refused_naming_bound_and_limit():
    wide = SaturationBounds(v_min_m_s=-3.0, v_max_m_s=3.0, omega_min_rad_s=-1.0, omega_max_rad_s=2.5, accel_max_m_s2=2.0)
    with pytest.raises(GatewayError) as info:
        reconcile_bounds(wide, LIMITS, LimitPolicy.REFUSE)
    text = str(info.value)
    assert "v_max_m_s=3 m/s exceeds the vehicle's WP_SPEED=2 m/s" in text
    assert "v_min_m_s=-3" in text
    assert "omega_max_rad_s=2.5" in text and "ATC_STR_RAT_MAX=120 deg/s" in text
    assert "ATC_ACCEL_MAX=1" in text
    assert info.value.operation == "preflight()"


def test_bounds_are_lowered_when_allowed_and_the_turn_g_limit_binds_at_speed():
    fast = VehicleLimits(**{**msgspec.structs.asdict(LIMITS), "wp_speed_m_s": 5.0})
    wide = SaturationBounds(v_min_m_s=0.0, v_max_m_s=5.0, omega_min_rad_s=-2.0, omega_max_rad_s=2.0)
    lowered, notes = reconcile_bounds(wide, fast, LimitPolicy.LOWER)
    g_limit = 0.6 * convert.GRAVITY_M_S2 / 5.0  # 1.18 rad/s at 5 m/s
    assert lowered.omega_max_rad_s == pytest.approx(g_limit)
    assert lowered.omega_min_rad_s == pytest.approx(-g_limit)
    assert lowered.v_max_m_s == 5.0
    assert len(notes) == 2 and all("ATC_TURN_MAX_G=0.6 g" in n and n.endswith("lowered") for n in notes)


# --- against the stand-in ---------------------------------------------------------------------------------


@pytest.mark.processes
def test_preflight_reads_limits_and_commands_nothing(standin_factory, observer_factory):
    s = standin_factory(home=(*HOME, 0.0))
    obs = observer_factory(s.port)

    async def scenario():
        async with RoverGateway(make_config(s.port)) as gw:
            report = await gw.preflight()
            await until(lambda: gw.latest_pose is not None, 3.0, "a pose")
            assert gw.state is GatewayState.READY
            lim = report.vehicle_limits
            assert (lim.wp_speed_m_s, lim.accel_max_m_s2) == pytest.approx((2.0, 1.0))
            assert (lim.str_rat_max_deg_s, lim.turn_max_g) == pytest.approx((120.0, 0.6))
            assert lim.skid_steering is True and lim.guided_timeout_s == pytest.approx(3.0)
            assert report.effective_bounds == BOUNDS and report.warnings == ()
            pose = gw.latest_pose
            assert pose.heading_rad == pytest.approx(math.pi / 2, abs=1e-3)  # facing north
            assert abs(pose.east_m) < 0.02 and abs(pose.north_m) < 0.02
            assert gw.stats().setpoints_sent == 0
            await until(lambda: len(obs.heartbeats) >= 2, 3.0, "two heartbeats")
            assert all(mode == RoverMode.MANUAL and not armed for _, mode, armed in obs.heartbeats)

    run(scenario())


@pytest.mark.processes
def test_poses_are_about_the_shared_anchor(standin_factory):
    s = standin_factory(home=(*HOME, 90.0))

    async def scenario():
        config = make_config(s.port, anchor_lat_deg=HOME[0] - 0.001, anchor_lon_deg=HOME[1])
        async with RoverGateway(config) as gw:
            async with gw.poses() as poses:
                pose = await anext(poses)
            assert pose.north_m == pytest.approx(111.18, abs=0.05)  # 0.001° of latitude at 47.4°
            assert abs(pose.east_m) < 0.02
            assert pose.heading_rad == pytest.approx(0.0, abs=1e-3)  # facing east
            assert pose.lat_deg == pytest.approx(HOME[0], abs=1e-7)

    run(scenario())


@pytest.mark.processes
def test_streaming_rate_latency_and_a_ccw_turn(standin_factory, observer_factory):
    s = standin_factory(home=(*HOME, 0.0))
    obs = observer_factory(s.port)

    async def scenario():
        async with RoverGateway(make_config(s.port, stream_rate_hz=20.0)) as gw:
            await gw.preflight()
            events = collect_events(gw)
            await gw.take_control()
            assert gw.state is GatewayState.CONTROLLING
            with Driver(gw, 1.0, 0.3, rate_hz=5.0):  # commands slower than the stream: it repeats them
                await until(lambda: (p := gw.latest_pose) and p.speed_m_s > 0.95, 5.0, "cruising speed")
                first = gw.latest_pose
                await asyncio.sleep(1.5)  # let the rover turn for a while
                last = gw.latest_pose
            stats = gw.stats()
            vehicle_rate = obs.latest("SP_HZ")[1]
            print(
                f"\nsetpoint rate {stats.setpoint_rate_hz:.1f} Hz at the gateway, {vehicle_rate:.0f}/s at the "
                f"vehicle; submit→write latency p50 {stats.latency_p50_ms:.2f} ms, p95 "
                f"{stats.latency_p95_ms:.2f} ms, max {stats.latency_max_ms:.2f} ms ({stats.latency_samples})"
            )
            assert stats.setpoint_rate_hz >= 10.0
            assert vehicle_rate >= 10.0
            assert stats.latency_p95_ms < 50.0  # typically ~1 ms; a loaded machine adds scheduling delay
            turn = math.remainder(last.heading_rad - first.heading_rad, 2 * math.pi)
            dt = (last.time_boot_ms - first.time_boot_ms) / 1000.0  # the vehicle's clock
            assert turn / dt == pytest.approx(0.3, abs=0.05)  # counter-clockwise: ψ increases
            assert last.yaw_rate_rad_s == pytest.approx(0.3, abs=0.03)
            assert EventKind.CONTROL_TAKEN in kinds(events)

    run(scenario())


@pytest.mark.processes
def test_a_stale_command_stops_the_vehicle_within_half_a_second(standin_factory, observer_factory):
    s = standin_factory()
    obs = observer_factory(s.port)

    async def scenario():
        async with RoverGateway(make_config(s.port, stale_after_s=0.5)) as gw:
            await gw.preflight()
            events = collect_events(gw)
            await gw.take_control()
            driver = Driver(gw, 1.0, 0.0, rate_hz=10.0)
            with driver:
                await until(lambda: (v := obs.latest("SP_SPD")) and v[1] == pytest.approx(1.0), 3.0, "moving")
            last_submit = driver.last_submit_s
            stopped = await until(
                lambda: next((t for t, v in obs.series("SP_SPD") if t > last_submit and v == 0.0), None), 2.0, "a zero setpoint at the vehicle"
            )
            delay = stopped - last_submit
            print(f"\nstale → stop at the vehicle after {delay:.3f} s")
            assert 0.45 <= delay <= 0.5 + 0.3
            assert gw.last_setpoint == (0.0, 0.0, "stale")
            assert gw.stats().stale_stops == 1
            stop = next(e for e in events if e.kind is EventKind.STOP_COMMANDED and e.detail == "stale")
            assert 0.49 <= stop.stamp_monotonic_s - last_submit <= 0.6  # sent when it goes stale
            assert gw.state is GatewayState.CONTROLLING  # still in control, commanding a stop

    run(scenario())


@pytest.mark.processes
def test_non_finite_and_future_commands_are_rejected_counted_and_stop(standin_factory, observer_factory):
    s = standin_factory()
    obs = observer_factory(s.port)

    async def scenario():
        async with RoverGateway(make_config(s.port)) as gw:
            await gw.preflight()
            await gw.take_control()
            assert gw.submit_command(1.0, 0.0, time.monotonic())
            await until(lambda: (v := obs.latest("SP_SPD")) and v[1] > 0.9, 3.0, "moving")
            t_bad = time.monotonic()
            assert gw.submit_command(math.nan, 0.0, time.monotonic()) is False
            await until(lambda: any(t > t_bad and v == 0.0 for t, v in obs.series("SP_SPD")), 0.5, "a stop")
            assert gw.last_setpoint == (0.0, 0.0, "non_finite")
            assert gw.submit_command(1.0, math.inf, time.monotonic()) is False
            assert gw.submit_command(1.0, 0.0, time.monotonic() + 5.0) is False  # stamped in the future
            assert gw.submit_command(1.0, 0.0, time.monotonic() - 2.0) is False  # already stale
            assert gw.submit_command(9.0, -9.0, time.monotonic()) is True  # clipped to the bounds
            await until(lambda: gw.last_setpoint[2] == "command", 1.0, "streaming again")
            assert gw.last_setpoint[:2] == (1.5, -1.0)
            stats = gw.stats()
            assert stats.commands_rejected_non_finite == 2
            assert stats.commands_rejected_future == 1
            assert stats.commands_rejected_stale == 1
            assert stats.commands_clipped == 1

    run(scenario())


@pytest.mark.processes
def test_link_lost_signal_commands_a_stop_until_a_newer_command(standin_factory, observer_factory):
    s = standin_factory()
    obs = observer_factory(s.port)

    async def scenario():
        async with RoverGateway(make_config(s.port)) as gw:
            await gw.preflight()
            await gw.take_control()
            with Driver(gw, 1.0, 0.0, rate_hz=10.0):
                await until(lambda: (v := obs.latest("SP_SPD")) and v[1] > 0.9, 3.0, "moving")
            t_lost = time.monotonic()  # the last command is still fresh: only the signal stops it
            gw.link_lost()
            await until(lambda: any(t > t_lost and v == 0.0 for t, v in obs.series("SP_SPD")), 0.3, "a stop")
            assert gw.last_setpoint == (0.0, 0.0, "link_lost")
            assert gw.stats().link_lost_stops == 1 and gw.stats().stale_stops == 0
            assert gw.submit_command(0.5, 0.0, t_lost - 0.01) is True  # older than the signal: still stopped
            sent = gw.stats().setpoints_sent
            await until(lambda: gw.stats().setpoints_sent >= sent + 2, 1.0, "two more setpoints")
            assert gw.last_setpoint == (0.0, 0.0, "link_lost")
            assert gw.submit_command(0.5, 0.0, time.monotonic())  # newer: streaming resumes
            await until(lambda: gw.last_setpoint == (0.5, 0.0, "command"), 0.5, "commands again")

    run(scenario())


@pytest.mark.processes
def test_reconnects_with_backoff_after_the_vehicle_process_is_killed(standin_factory, observer_factory):
    s = standin_factory()

    async def scenario():
        config = make_config(s.port, backoff_initial_s=0.1, backoff_max_s=1.0)
        async with RoverGateway(config, rng=random.Random(5)) as gw:
            await gw.preflight()
            events = collect_events(gw)
            await gw.take_control()
            with Driver(gw, 0.5, 0.0):
                await until(lambda: gw.stats().setpoints_sent > 5, 3.0, "setpoints")
                s.kill()  # SIGKILL by PID: nothing is closed politely
                await until(lambda: EventKind.LINK_LOST in kinds(events), 3.0, "LINK_LOST")
                assert gw.state is GatewayState.SUSPENDED and not gw.link_up
                await until(lambda: gw.stats().connect_failures >= 3, 5.0, "failed reconnection attempts")
                sent = gw.stats().setpoints_sent
                restarted = standin_factory(port=s.port)  # the same port, a fresh vehicle
                await until(lambda: EventKind.RECONNECTED in kinds(events), 5.0, "RECONNECTED")
                # a fresh vehicle is MANUAL and disarmed: the gateway does not take it over by itself
                await until(lambda: gw.state is GatewayState.RELEASED, 2.0, "RELEASED")
                assert gw.stats().setpoints_sent == sent
            stats = gw.stats()
            assert stats.link_drops == 1 and stats.reconnects == 1
            delays = gw.backoff_history_s()
            for n, delay in enumerate(delays[:4], start=1):
                base = min(1.0, 0.1 * 2 ** (n - 1))
                assert 0.5 * base <= delay <= base  # jittered, doubling
            # asked again, it takes control of the new vehicle
            await gw.preflight()
            await gw.take_control()
            obs = observer_factory(restarted.port)
            await until(lambda: obs.heartbeats and obs.heartbeats[-1][1:] == (RoverMode.GUIDED, True), 3.0, "GUIDED and armed")

    run(scenario())


@pytest.mark.processes
@pytest.mark.parametrize("pilot_action", ["mode", "disarm"])
def test_a_pilot_taking_over_stops_streaming_and_is_reported(standin_factory, observer_factory, pilot_action):
    s = standin_factory()
    pilot = observer_factory(s.port)

    async def scenario():
        async with RoverGateway(make_config(s.port)) as gw:
            await gw.preflight()
            events = collect_events(gw)
            await gw.take_control()
            with Driver(gw, 1.0, 0.2):
                await until(lambda: (v := pilot.latest("SP_HZ")) and v[1] >= 10, 3.0, "streaming")
                if pilot_action == "mode":
                    pilot.send(mavlink2.MAVLink_set_mode_message(1, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, RoverMode.HOLD))
                    expected = "left GUIDED: now HOLD (4)"
                else:
                    pilot.send(mavlink2.MAVLink_command_long_message(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0))
                    expected = "disarmed"
                await until(lambda: gw.state is GatewayState.RELEASED, 3.0, "RELEASED")
                released = [e for e in events if e.kind is EventKind.CONTROL_RELEASED]
                assert released and expected in released[0].detail
                sent = gw.stats().setpoints_sent
                t_released = time.monotonic()
                await until(lambda: (v := pilot.latest("SP_HZ")) and v[0] > t_released + 1.2 and v[1] == 0, 3.0, "silence at the vehicle")
                assert gw.stats().setpoints_sent == sent  # the driver kept submitting; nothing went out
            # the gateway never takes control back by itself
            assert pilot.heartbeats[-1][1:] == ((RoverMode.HOLD, True) if pilot_action == "mode" else (RoverMode.GUIDED, False))
            await gw.take_control()  # ... only when asked
            assert gw.state is GatewayState.CONTROLLING
            await until(lambda: pilot.heartbeats[-1][1:] == (RoverMode.GUIDED, True), 3.0, "GUIDED again")

    run(scenario())


@pytest.mark.processes
def test_limits_wider_than_the_vehicle_are_refused(standin_factory, observer_factory):
    s = standin_factory(extra=["--param", "WP_SPEED=1.0"])
    obs = observer_factory(s.port)

    async def scenario():
        wide = SaturationBounds(v_min_m_s=-0.5, v_max_m_s=1.5, omega_min_rad_s=-3.0, omega_max_rad_s=3.0)
        async with RoverGateway(make_config(s.port, bounds=wide)) as gw:
            with pytest.raises(GatewayError) as info:
                await gw.preflight()
            text = str(info.value)
            assert "v_max_m_s=1.5 m/s exceeds the vehicle's WP_SPEED=1 m/s" in text
            assert "omega_max_rad_s=3" in text and "ATC_STR_RAT_MAX=120 deg/s" in text
            assert gw.state is GatewayState.STARTING
            with pytest.raises(GatewayError, match="preflight"):
                await gw.take_control()
        assert all(mode == RoverMode.MANUAL and not armed for _, mode, armed in obs.heartbeats)

    run(scenario())


@pytest.mark.processes
def test_limits_wider_than_the_vehicle_are_lowered_when_allowed(standin_factory, observer_factory):
    s = standin_factory(extra=["--param", "WP_SPEED=1.0", "--param", "ATC_STR_RAT_MAX=30"])
    obs = observer_factory(s.port)

    async def scenario():
        wide = SaturationBounds(v_min_m_s=-0.5, v_max_m_s=1.5, omega_min_rad_s=-1.0, omega_max_rad_s=1.0)
        config = make_config(s.port, bounds=wide, limit_policy=LimitPolicy.LOWER)
        async with RoverGateway(config) as gw:
            events = collect_events(gw)
            report = await gw.preflight()
            b = report.effective_bounds
            assert (b.v_min_m_s, b.v_max_m_s) == (-0.5, 1.0)
            assert (b.omega_min_rad_s, b.omega_max_rad_s) == pytest.approx((-math.radians(30), math.radians(30)))
            assert len(report.lowered) == 3
            assert kinds(events).count(EventKind.LIMITS_LOWERED) == 3
            await gw.take_control()
            assert gw.submit_command(1.5, 1.0, time.monotonic())
            await until(lambda: (v := obs.latest("SP_YAWR")) and v[1] < -0.5, 3.0, "the clipped setpoint")
            assert obs.latest("SP_YAWR")[1] == pytest.approx(-math.radians(30), abs=1e-6)
            assert obs.latest("SP_SPD")[1] == pytest.approx(1.0)
            assert gw.stats().commands_clipped == 1

    run(scenario())


@pytest.mark.processes
def test_a_car_steered_rover_is_reported(standin_factory):
    s = standin_factory(extra=["--frame", "ackermann"])

    async def scenario():
        async with RoverGateway(make_config(s.port)) as gw:
            events = collect_events(gw)
            report = await gw.preflight()
            assert report.vehicle_limits.skid_steering is False
            assert any("cannot turn at v = 0" in w and "TURN_RADIUS=0.9 m" in w for w in report.warnings)
            await until(lambda: EventKind.WARNING in kinds(events), 1.0, "a WARNING event")

    run(scenario())


@pytest.mark.processes
def test_preflight_waits_for_the_ekf_and_times_out(standin_factory):
    s = standin_factory(extra=["--origin-delay-s", "20", "--ekf-delay-s", "20"])

    async def scenario():
        async with RoverGateway(make_config(s.port, ekf_timeout_s=1.0)) as gw:
            with pytest.raises(GatewayError, match=r"EKF is not ready .*flags 0x00a5.*after 1 s"):
                await gw.preflight()

    run(scenario())


@pytest.mark.processes
def test_set_attitude_target_is_selectable(standin_factory, observer_factory):
    s = standin_factory(home=(*HOME, 0.0), extra=["--param", "ATC_ACCEL_MAX=0"])
    obs = observer_factory(s.port)

    async def scenario():
        config = make_config(s.port, setpoint_message=SetpointMessage.ATTITUDE_TARGET)
        async with RoverGateway(config) as gw:
            await gw.preflight()
            await gw.take_control()
            with Driver(gw, 1.0, 0.3):
                await until(lambda: (p := gw.latest_pose) and p.yaw_rate_rad_s > 0.28, 3.0, "turning CCW")
                await until(lambda: (v := obs.latest("SPEED")) and abs(v[1] - 1.0) < 0.03, 3.0, "1 m/s")
            assert obs.latest("SP_DROP")[1] == 0

    run(scenario())


@pytest.mark.processes
def test_over_udp_and_a_silent_vehicle_is_a_lost_link(standin_factory, observer_factory):
    s = standin_factory(transport="udp", port=free_port(socket.SOCK_DGRAM))

    async def scenario():
        config = make_config(s.port, endpoint=f"udpout:127.0.0.1:{s.port}", vehicle_heartbeat_timeout_s=1.5)
        async with RoverGateway(config) as gw:
            events = collect_events(gw)
            await gw.preflight()
            await gw.take_control()
            with Driver(gw, 0.8, -0.2):
                await until(lambda: (p := gw.latest_pose) and p.speed_m_s > 0.7, 4.0, "moving")
                assert gw.latest_pose.yaw_rate_rad_s < -0.15  # clockwise, as commanded
                s.kill()  # UDP has no EOF: only the missing HEARTBEATs tell
                await until(lambda: EventKind.LINK_LOST in kinds(events), 4.0, "LINK_LOST")
                lost = next(e for e in events if e.kind is EventKind.LINK_LOST)
                silent_for = lost.stamp_monotonic_s - gw.vehicle.heartbeat_monotonic_s
                assert 1.5 <= silent_for <= 1.5 + 0.5
                assert "no HEARTBEAT" in lost.detail
                assert gw.state is GatewayState.SUSPENDED

    run(scenario())


@pytest.mark.processes
def test_companion_heartbeat_identity_and_rate():
    """A test acting as the vehicle (pymavlink TCP server) receives the gateway's companion HEARTBEAT."""
    port = free_port()
    vehicle = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}", source_system=4, source_component=1)
    seen: list[tuple[float, object]] = []
    stop = threading.Event()

    def serve():  # the vehicle's side, on its own thread: heartbeat at 2 Hz, record what arrives
        next_beat = 0.0
        while not stop.is_set():
            now = time.monotonic()
            if now >= next_beat and vehicle.port is not None:
                vehicle.mav.send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GROUND_ROVER, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 0, 4, 3))
                next_beat = now + 0.5
            msg = vehicle.recv_match(type="HEARTBEAT", blocking=True, timeout=0.05)
            if msg is not None:
                seen.append((time.monotonic(), msg))

    thread = threading.Thread(target=serve, name="fake-vehicle", daemon=True)
    thread.start()

    async def scenario():
        async with RoverGateway(make_config(port, vehicle_sysid=4)) as gw:
            await gw.wait_link_up(5.0)
            await until(lambda: len(seen) >= 3, 5.0, "three companion heartbeats")

    try:
        run(scenario())
    finally:
        stop.set()
        thread.join(2.0)
        vehicle.close()
    msg = seen[0][1]
    assert msg.get_srcSystem() == 4 and msg.get_srcComponent() == 191
    assert msg.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER and msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(seen)]  # one beat a second from the first
    assert 0.8 <= sum(gaps) / len(gaps) <= 1.25
    assert all(0.3 <= g <= 2.0 for g in gaps)  # one late beat on a loaded machine is not a failure


@pytest.mark.processes
def test_a_serial_endpoint_over_a_pseudo_terminal():
    """``/dev/pts/N,57600``: the gateway opens the pty's slave with pyserial; the test is the vehicle on the master."""
    pytest.importorskip("serial", reason="serial endpoints need pyserial")
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo before pyserial configures the line
    vehicle = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    received: list[object] = []
    stop = threading.Event()

    def serve():
        parser = mavlink2.MAVLink(None)
        next_beat = 0.0
        while not stop.is_set():
            if time.monotonic() >= next_beat:
                hb = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GROUND_ROVER, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 0, 4, 3)
                os.write(master, hb.pack(vehicle))
                next_beat = time.monotonic() + 0.5
            ready, _, _ = select.select([master], [], [], 0.05)
            if ready:
                received.extend(parser.parse_buffer(os.read(master, 4096)) or [])

    thread = threading.Thread(target=serve, name="pty-vehicle", daemon=True)
    thread.start()

    async def scenario():
        async with RoverGateway(make_config(0, endpoint=f"{os.ttyname(slave)},57600")) as gw:
            await gw.wait_link_up(5.0)
            await until(lambda: any(m.get_type() == "HEARTBEAT" for m in received), 3.0, "a companion heartbeat")

    try:
        run(scenario())
    finally:
        stop.set()
        thread.join(2.0)
        os.close(master)
        os.close(slave)
    hb = next(m for m in received if m.get_type() == "HEARTBEAT")
    assert (hb.get_srcSystem(), hb.get_srcComponent(), hb.type) == (1, 191, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER)


# --- issue 15: a refusal says why; a vehicle without a position is no pose -------------------------------
@pytest.mark.processes
def test_a_refused_arm_reports_ardupilots_own_reasons(standin_factory):
    """ArduPilot sends the reason after the COMMAND_ACK ("Arm: …") and repeats failing checks every 30 s
    ("PreArm: …"): both are in the error (speed-up 20: the periodic report comes 1.5 s after start)."""
    uncalibrated = ["--param", "INS_ACCOFFS_X=0", "--param", "INS_ACCOFFS_Y=0", "--param", "INS_ACCOFFS_Z=0"]
    s = standin_factory(extra=[*uncalibrated, "--speed-up", "20"])

    async def scenario():
        async with RoverGateway(make_config(s.port)) as gw:
            await gw.preflight()
            await until(lambda: any(t.startswith("PreArm:") for t in gw.recent_statustexts()), 10.0, "a periodic PreArm report")
            with pytest.raises(GatewayError) as info:
                await gw.take_control()
            text = str(info.value)
            assert "refused to arm (MAV_RESULT_FAILED)" in text
            assert "Arm: 3D Accel calibration needed" in text
            assert "PreArm: 3D Accel calibration needed" in text
            assert gw.state is not GatewayState.CONTROLLING

    run(scenario())


@pytest.mark.processes
def test_global_position_before_a_gps_fix_is_no_pose(standin_factory):
    """Before its GPS fix ArduPilot streams GLOBAL_POSITION_INT with lat = lon = 0 (seen on SITL): about the
    anchor that is ~10⁷ m away, so it is counted (poses_without_location) and never becomes a pose."""
    s = standin_factory(extra=["--gps-delay-s", "2.5", "--origin-delay-s", "2.6", "--ekf-delay-s", "2.7"])

    async def scenario():
        async with RoverGateway(make_config(s.port)) as gw:
            poses = []
            sub = gw.poses()

            async def pump():
                async for pose in sub:
                    poses.append(pose)

            task = asyncio.get_running_loop().create_task(pump())
            await gw.preflight()  # waits for the EKF: past the GPS fix
            await until(lambda: poses, 3.0, "a pose after the fix")
            task.cancel()
            assert gw.stats().poses_without_location > 0
            assert all(abs(p.east_m) < 100.0 and abs(p.north_m) < 100.0 for p in poses), [(p.east_m, p.north_m) for p in poses[:3]]

    run(scenario())


async def _motion_over(gw: RoverGateway, seconds: float) -> tuple[float, float]:
    """Forward speed and turn rate of the rover over ``seconds``, from the gateway's own poses (what the swarm sees)."""
    sub = gw.poses()
    poses = []

    async def pump():
        async for pose in sub:
            poses.append(pose)

    task = asyncio.get_running_loop().create_task(pump())
    await until(lambda: poses and poses[-1].time_boot_ms - poses[0].time_boot_ms >= seconds * 1000.0, seconds + 5.0, "poses")
    task.cancel()
    length = sum(math.hypot(b.east_m - a.east_m, b.north_m - a.north_m) for a, b in itertools.pairwise(poses))
    turn = sum(math.remainder(b.heading_rad - a.heading_rad, 2 * math.pi) for a, b in itertools.pairwise(poses))
    span = (poses[-1].time_boot_ms - poses[0].time_boot_ms) / 1000.0
    return length / span, turn / span


@pytest.mark.processes
@pytest.mark.parametrize("trim_tau_s", [1.5, 0.0])
def test_a_rover_that_moves_faster_than_it_is_told_is_trimmed(standin_factory, trim_tau_s):
    """A rover whose ground speed is 1.1× and turn rate 0.9× what its autopilot holds and reports (the
    stand-in's --speed-scale/--turn-scale; SITL: about 1.009× and 1.013×): with the motion trim (gateway/trim.py)
    the gateway learns both scales from its own poses and the rover then drives the command; without it,
    the same rover drives 10 % off."""
    s = standin_factory(extra=["--speed-scale", "1.1", "--turn-scale", "0.9"])

    async def scenario():
        async with RoverGateway(make_config(s.port, motion_trim_tau_s=trim_tau_s)) as gw:
            await gw.preflight()
            await gw.take_control()
            with Driver(gw, 0.8, 0.3, rate_hz=20.0):
                if trim_tau_s > 0:
                    await until(lambda: abs(gw.stats().trim_speed_scale - 1.1) < 0.01 and abs(gw.stats().trim_turn_scale - 0.9) < 0.01,
                                15.0, "the scales learnt")
                # the autopilot holds the speed it was sent (it reports the held speed, not the ground's)
                await until(lambda: gw.latest_pose is not None and abs(gw.latest_pose.speed_m_s * gw.stats().trim_speed_scale - 0.8) < 0.01,
                            5.0, "up to speed")
                v, w = await _motion_over(gw, 3.0)
            stats = gw.stats()
            await gw.release_control()
        if trim_tau_s > 0:
            assert v == pytest.approx(0.8, rel=0.02) and w == pytest.approx(0.3, rel=0.02), (v, w)
            assert not stats.trim_clamped and stats.trim_samples > 0
        else:
            assert v == pytest.approx(0.88, rel=0.02) and w == pytest.approx(0.27, rel=0.02), (v, w)
            assert (stats.trim_speed_scale, stats.trim_turn_scale, stats.trim_samples) == (1.0, 1.0, 0)

    run(scenario())


@pytest.mark.processes
def test_a_compass_offset_is_removed_by_course_alignment(standin_factory):
    """A vehicle whose reported yaw is 2° clockwise of its true one (SITL's EKF: 1.7°) drives straight:
    the gateway's heading converges on the GNSS course (gateway/course.py), so the controller steers the
    direction the rover actually moves."""
    s = standin_factory(extra=["--yaw-bias-deg", "2.0"])

    async def scenario():
        async with RoverGateway(make_config(s.port, course_alignment_tau_s=1.5)) as gw:
            await gw.preflight()
            await gw.take_control()
            with Driver(gw, 0.8, 0.0, rate_hz=20.0):
                await until(lambda: gw.stats().heading_offset_deg > 1.8, 15.0, "the offset learnt")
                pose = gw.latest_pose
            true_heading = math.pi / 2  # the stand-in starts north (home heading 0) and drives straight
            assert math.degrees(math.remainder(pose.heading_rad - true_heading, 2 * math.pi)) == pytest.approx(0.0, abs=0.3)
            assert math.degrees(pose.heading_offset_rad) == pytest.approx(2.0, abs=0.3)
            await gw.release_control()

    run(scenario())
