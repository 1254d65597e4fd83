"""Motion trim (gateways/mavlink/gateway/trim.py): the rover moves by the command as the swarm sees it."""

from __future__ import annotations

import itertools
import math

import pytest

from gateways.mavlink.gateway.trim import MotionTrim, TrimSample


class Rover:
    """A unicycle whose ground motion is ``speed_scale`` / ``turn_scale`` times what it is sent, after a
    first-order lag of ``tau_s``; positions reported at 1 cm, heading exact, at ``rate_hz``."""

    def __init__(self, speed_scale: float, turn_scale: float, tau_s: float = 0.15, rate_hz: float = 20.0) -> None:
        self.ks, self.kt, self.tau, self.dt = speed_scale, turn_scale, tau_s, 1.0 / rate_hz
        self.x = self.y = self.t = 0.0
        self.psi = 0.3
        self.v = self.w = 0.0
        self.path: list[tuple[float, float, float, float]] = []  # t, x, y, psi

    def step(self, v_sent: float, w_sent: float) -> TrimSample:
        a = 1.0 - math.exp(-self.dt / self.tau)
        self.v += a * (v_sent - self.v)
        self.w += a * (w_sent - self.w)
        gv, gw = self.ks * self.v, self.kt * self.w
        self.x += gv * math.cos(self.psi + 0.5 * gw * self.dt) * self.dt
        self.y += gv * math.sin(self.psi + 0.5 * gw * self.dt) * self.dt
        self.psi += gw * self.dt
        self.t += self.dt
        self.path.append((self.t, self.x, self.y, self.psi))
        return TrimSample(self.t, self.t, round(self.x, 2), round(self.y, 2), self.psi)


def drive(trim: MotionTrim | None, rover: Rover, command, seconds: float) -> None:
    """Stream ``command(t) -> (v, ω, live)`` through the trim (when given) for ``seconds``."""
    for _ in range(round(seconds / rover.dt)):
        v, w, live = command(rover.t)
        if trim is not None:
            if live:
                v, w = trim.apply(v, w)
            trim.command(rover.t, v, w, live)
        sample = rover.step(v, w)
        if trim is not None:
            trim.observe(sample)


def observed(rover: Rover, seconds: float) -> tuple[float, float]:
    """Mean forward speed and turn rate over the last ``seconds`` of the rover's path."""
    t1, _, _, p1 = rover.path[-1]
    t0, _, _, p0 = next(p for p in rover.path if p[0] >= t1 - seconds)
    length = sum(math.hypot(b[1] - a[1], b[2] - a[2]) for a, b in itertools.pairwise(rover.path) if a[0] >= t0)
    return length / (t1 - t0), (p1 - p0) / (t1 - t0)


@pytest.mark.parametrize("speed_scale, turn_scale", [(1.009, 1.013), (0.9, 1.1), (1.2, 0.85)])
def test_a_scale_error_is_learnt_and_the_rover_then_moves_by_the_command(speed_scale, turn_scale):
    trim = MotionTrim(tau_s=5.0)
    rover = Rover(speed_scale, turn_scale)
    drive(trim, rover, lambda t: (0.4, 0.1, True), 60.0)
    assert trim.k_v == pytest.approx(speed_scale, rel=0.005)
    assert trim.k_omega == pytest.approx(turn_scale, rel=0.005)
    assert not trim.clamped
    v, w = observed(rover, 10.0)
    assert v == pytest.approx(0.4, rel=0.005)
    assert w == pytest.approx(0.1, rel=0.005)


def test_without_the_trim_the_same_rover_misses_the_command():
    """The case where it must say no: the error the trim removes is there without it."""
    rover = Rover(1.1, 0.9)
    drive(None, rover, lambda t: (0.4, 0.1, True), 30.0)
    v, w = observed(rover, 10.0)
    assert v == pytest.approx(0.44, rel=0.005)
    assert w == pytest.approx(0.09, rel=0.005)


def test_a_slowly_varying_command_is_followed_too():
    trim = MotionTrim(tau_s=5.0)
    rover = Rover(1.05, 1.05)
    drive(trim, rover, lambda t: (0.45 + 0.1 * math.cos(0.2 * t), 0.1 + 0.03 * math.sin(0.2 * t), True), 120.0)
    assert trim.k_v == pytest.approx(1.05, rel=0.01)
    assert trim.k_omega == pytest.approx(1.05, rel=0.01)


def test_a_turn_too_slow_to_measure_teaches_nothing():
    trim = MotionTrim(tau_s=5.0)
    drive(trim, Rover(1.0, 1.2), lambda t: (0.45, 0.02, True), 60.0)
    assert trim.samples_omega == 0 and trim.k_omega == 1.0 and trim.samples_v > 0


def test_a_stop_stays_a_stop_and_standing_teaches_nothing():
    trim = MotionTrim(tau_s=5.0)
    rover = Rover(1.1, 1.1)
    drive(trim, rover, lambda t: (0.4, 0.0, True), 40.0)  # straight: k_v learnt, k_ω has no sample
    k_v, k_w, n_w = trim.k_v, trim.k_omega, trim.samples_omega
    assert k_v == pytest.approx(1.1, rel=0.005) and k_w == 1.0 and n_w == 0
    assert trim.apply(0.0, 0.0) == (0.0, 0.0)
    drive(trim, rover, lambda t: (0.0, 0.0, False), 20.0)  # a stop streamed by the gateway
    assert (trim.k_v, trim.k_omega) == (k_v, k_w)


def test_a_scale_beyond_the_bound_is_clamped_and_reported():
    trim = MotionTrim(tau_s=5.0, max_scale=1.25)
    rover = Rover(1.6, 1.0)
    drive(trim, rover, lambda t: (0.4, 0.1, True), 60.0)
    assert trim.k_v == pytest.approx(1.25)
    assert trim.clamped


def test_driving_against_the_command_is_no_sample():
    """A rover pushed backwards (a collision, a slope) does not turn into a negative or huge scale."""
    trim = MotionTrim(tau_s=5.0)
    rover = Rover(-1.0, 1.0)  # moves backwards whatever it is sent
    drive(trim, rover, lambda t: (0.4, 0.1, True), 30.0)
    assert trim.k_v == 1.0


def test_a_vehicle_reboot_starts_again_at_one():
    trim = MotionTrim(tau_s=5.0)
    rover = Rover(1.2, 1.2)
    drive(trim, rover, lambda t: (0.4, 0.1, True), 30.0)
    assert trim.k_v > 1.1
    trim.observe(TrimSample(0.5, rover.t + 1.0, 0.0, 0.0, 0.0))  # time_boot_ms went back
    assert (trim.k_v, trim.k_omega) == (1.0, 1.0)


def test_parameters_are_checked():
    with pytest.raises(ValueError):
        MotionTrim(tau_s=0.0)
    with pytest.raises(ValueError):
        MotionTrim(max_scale=1.0)
