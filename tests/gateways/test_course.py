"""Course alignment (gateways/mavlink/gateway/course.py): the reported heading follows the GNSS course."""

from __future__ import annotations

import math

import pytest

from gateways.mavlink.gateway.course import CourseAligner, CourseSample


def drive(aligner: CourseAligner, *, bias_rad: float, v: float, omega: float, seconds: float, rate_hz: float = 20.0,
          start=(0.0, 0.0, 0.3, 0.0)) -> tuple[float, float, float, float]:
    """A unicycle at (v, ω) whose reported heading is ``bias_rad`` clockwise of its true one; returns the end state."""
    x, y, psi, t = start
    dt = 1.0 / rate_hz
    for _ in range(round(seconds * rate_hz)):
        t += dt
        x += v * math.cos(psi + 0.5 * omega * dt) * dt
        y += v * math.sin(psi + 0.5 * omega * dt) * dt
        psi += omega * dt
        aligner.update(CourseSample(t, round(x, 2), round(y, 2), psi - bias_rad, v))  # GNSS at 1 cm
    return x, y, psi, t


@pytest.mark.parametrize("bias_deg", [1.7, -3.0])
def test_a_constant_heading_offset_is_learnt_on_straight_and_curved_driving(bias_deg):
    a = CourseAligner(tau_s=5.0)
    state = drive(a, bias_rad=math.radians(bias_deg), v=0.4, omega=0.0, seconds=30.0)
    assert math.degrees(a.offset_rad) == pytest.approx(bias_deg, abs=0.15)
    drive(a, bias_rad=math.radians(bias_deg), v=0.4, omega=0.1, seconds=30.0, start=state)  # an arc: its chords point mid-window
    assert math.degrees(a.offset_rad) == pytest.approx(bias_deg, abs=0.15)


def test_reverse_driving_is_not_a_half_turn_offset():
    a = CourseAligner(tau_s=5.0)
    drive(a, bias_rad=math.radians(2.0), v=-0.4, omega=0.0, seconds=30.0)
    assert math.degrees(a.offset_rad) == pytest.approx(2.0, abs=0.15)


def test_standing_and_turning_on_the_spot_hold_the_estimate():
    a = CourseAligner(tau_s=5.0)
    state = drive(a, bias_rad=math.radians(2.0), v=0.4, omega=0.0, seconds=30.0)
    learnt = a.offset_rad
    used = a.samples_used
    state = drive(a, bias_rad=math.radians(-20.0), v=0.0, omega=0.0, seconds=20.0, start=state)
    drive(a, bias_rad=math.radians(-20.0), v=0.05, omega=0.8, seconds=20.0, start=state)  # slow, turning hard
    assert a.offset_rad == learnt and a.samples_used == used


def test_a_disagreement_beyond_the_bound_is_clamped_and_flagged():
    a = CourseAligner(tau_s=2.0)
    drive(a, bias_rad=math.radians(40.0), v=0.5, omega=0.0, seconds=30.0)
    assert a.clamped and a.offset_rad == pytest.approx(math.radians(10.0))


def test_a_reboot_or_a_gap_starts_a_new_window():
    """No chord spans a reboot (vehicle time going back) or a gap in the telemetry: a chord across
    either would mix positions of unrelated instants."""
    a = CourseAligner(tau_s=5.0)
    drive(a, bias_rad=math.radians(2.0), v=0.4, omega=0.0, seconds=20.0)
    before, used = a.offset_rad, a.samples_used
    a.update(CourseSample(0.5, 50.0, 50.0, 0.0, 0.4))  # rebooted: time went back, the rover is elsewhere
    a.update(CourseSample(0.55, 50.02, 50.0, 0.0, 0.4))
    assert (a.offset_rad, a.samples_used) == (before, used)
    a.update(CourseSample(3.0, 51.0, 55.0, 0.0, 0.4))  # 2.45 s later: a gap, not a window
    assert (a.offset_rad, a.samples_used) == (before, used)
