"""Course alignment: the heading the controller gets is the direction the rover actually moves.

The unicycle (3.1) the swarm controls moves along its heading ψ. A vehicle's heading comes from its
EKF (compass, gyros); its motion comes from GNSS. When the two disagree by a constant δ (a compass
offset, a declination error, a misaligned IMU), the controller steers a vehicle that drifts sideways at
v·sin δ, and the formation settles with a residual it cannot remove. ArduPilot Rover SITL
(``--model rover-skid``, V4.7.0-dev) has one: its EKF yaw is 1.7° clockwise of the simulated vehicle's
true yaw (SIMSTATE) from the start, while the true course and the true yaw agree to 0.05° (measured,
docs/mavlink.md "Real SITL").

:class:`CourseAligner` estimates δ from GNSS alone: over every window of ``window_s`` of vehicle time in
which the rover moved at least ``min_speed_m_s`` along a nearly straight path (heading change under
``max_turn_rad``), the direction of the displacement minus the window's mean heading is one sample of
δ (reversed for reverse driving); δ̂ follows the samples with the time constant ``tau_s`` (of vehicle
time, so a burst of telemetry counts no more than its duration) and is held while the rover stands or
turns on the spot. It is bounded by ``max_offset_rad``: a larger disagreement is not a bias to hide
but a fault (a wrong anchor, a flipped compass), so it is clamped and reported.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class CourseSample:
    t_s: float  # vehicle time (time_boot_ms / 1000)
    east_m: float
    north_m: float
    heading_rad: float  # as the vehicle reports it, counter-clockwise from east
    speed_m_s: float  # signed forward speed


class CourseAligner:
    """δ̂ = course over ground − reported heading (rad, counter-clockwise positive). See the module docstring."""

    def __init__(self, *, tau_s: float = 10.0, window_s: float = 1.0, min_speed_m_s: float = 0.2,
                 max_turn_rad: float = 0.15, max_offset_rad: float = math.radians(10.0)) -> None:
        self.tau_s = tau_s
        self.window_s = window_s
        self.min_speed_m_s = min_speed_m_s
        self.max_turn_rad = max_turn_rad
        self.max_offset_rad = max_offset_rad
        self.offset_rad = 0.0
        self.samples_used = 0
        self.clamped = False
        self._window: collections.deque[CourseSample] = collections.deque()
        self._last_update_t: float | None = None

    def update(self, s: CourseSample) -> float:
        """Take one telemetry sample; returns the current δ̂ (rad)."""
        w = self._window
        if w and s.t_s <= w[-1].t_s:
            if s.t_s < w[-1].t_s - 1.0:  # the vehicle rebooted (time went back): start again
                w.clear()
                self._last_update_t = None
            else:
                return self.offset_rad
        w.append(s)
        while len(w) > 2 and s.t_s - w[1].t_s >= self.window_s:
            w.popleft()
        old = w[0]
        span = s.t_s - old.t_s
        if span < self.window_s or span > 2.0 * self.window_s:
            if span > 2.0 * self.window_s:  # a gap in the telemetry: no chord across it
                w.clear()
                w.append(s)
            return self.offset_rad
        de, dn = s.east_m - old.east_m, s.north_m - old.north_m
        distance = math.hypot(de, dn)
        turn = math.remainder(s.heading_rad - old.heading_rad, 2.0 * math.pi)
        if distance / span < self.min_speed_m_s or abs(turn) > self.max_turn_rad:
            self._last_update_t = s.t_s
            return self.offset_rad
        course = math.atan2(dn, de)
        if old.speed_m_s + s.speed_m_s < 0.0:  # driving backwards: the rover faces away from its course
            course += math.pi
        mid_heading = old.heading_rad + 0.5 * turn  # the chord of an arc points along its middle
        delta = math.remainder(course - mid_heading, 2.0 * math.pi)
        dt = s.t_s - (self._last_update_t if self._last_update_t is not None else s.t_s - 0.05)
        self._last_update_t = s.t_s
        alpha = min(1.0, max(0.0, dt) / self.tau_s) if self.tau_s > 0 else 1.0
        offset = self.offset_rad + alpha * math.remainder(delta - self.offset_rad, 2.0 * math.pi)
        self.clamped = abs(offset) > self.max_offset_rad
        self.offset_rad = max(-self.max_offset_rad, min(self.max_offset_rad, offset))
        self.samples_used += 1
        return self.offset_rad
