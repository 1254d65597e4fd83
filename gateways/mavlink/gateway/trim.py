"""Motion trim: the rover moves as fast and turns as fast as the controller asked, as the swarm sees it.

The laws (3.19) assume the unicycle (3.1) drives exactly the saturated (v, ω) they command. An
autopilot closes its own speed and turn-rate loops on its own estimates, and what the swarm measures
(the vehicle's reported positions and heading) can move a few percent faster or slower than those
loops believe: wheel slip, a wheel-diameter or gyro scale error, or, on ArduPilot Rover SITL
(``rover-skid``, V4.7.0-dev, measured with benchmarks/sitl_response.py), positions that advance 0.9 %
faster than the commanded 0.4 m/s and a heading that turns 1.3 % faster than the commanded 0.1 rad/s.
A steady scale error k on a command the laws hold for a long time is a steady-state formation error
the laws cannot remove: they answer it with a position error e such that their feedback cancels
(k − 1) times the feed-forward (on SITL, 0.05-0.06 m on ``configs/rovers5_turn.toml``).

:class:`MotionTrim` estimates two scale factors from the same poses the swarm gets,

    k_v = (displacement along the mid-window heading) / (Δt · v̄_cmd),
    k_ω = (heading change) / (Δt · ω̄_cmd),

over windows of ``window_s`` of vehicle time, where v̄_cmd, ω̄_cmd are the means of the setpoints
streamed (after the trim) over the same window shifted back by the vehicle's response lag ``lag_s``.
A window counts for k_v only if every setpoint in it carried a live controller command (not a stop), all of the same sign
with magnitude at least ``min_speed_m_s``, varying by less than ``max_change`` of their mean; the same
for k_ω with ``min_turn_rad_s``. Each accepted sample moves the estimate towards it with the time
constant ``tau_s`` of vehicle time (a telemetry burst counts no more than its duration). The gateway
then streams (v / k̂_v, ω / k̂_ω), clipped to its effective bounds: the trim is a scale, so a stop
stays a stop, and the saturation box is never left.

Bounds: k̂ is kept in [1/``max_scale``, ``max_scale``]; a larger disagreement is not a scale error to
hide but a fault (wrong anchor, wrong WP_SPEED, a stuck wheel), so it is clamped and reported
(``GatewayStats.trim_clamped``). The estimate is held while the rover stands, turns on the spot (for
k_v) or drives straight (for k_ω), and starts again at 1 when the vehicle reboots. ``min_turn_rad_s``
is 0.05 rad/s: over a 1 s window a slower turn is a heading change of the size of the EKF's heading
noise (on SITL, samples at 0.02 rad/s scattered by ±5 % and k̂_ω wandered 0.98-1.04 on a formation
turning at that rate), and there the scale error matters least (1.3 % of 0.02 rad/s).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class TrimSample:
    t_s: float  # vehicle time (time_boot_ms / 1000)
    rx_s: float  # when the gateway received it (time.monotonic()): the commands' clock
    east_m: float
    north_m: float
    heading_rad: float  # counter-clockwise from east, course-aligned as the swarm gets it


class MotionTrim:
    """k̂_v, k̂_ω: observed motion / commanded motion (see the module docstring)."""

    def __init__(self, *, tau_s: float = 10.0, window_s: float = 1.0, lag_s: float = 0.3,
                 min_speed_m_s: float = 0.1, min_turn_rad_s: float = 0.05, max_change: float = 0.2,
                 max_scale: float = 1.25) -> None:
        if not (tau_s > 0.0 and window_s > 0.0 and lag_s >= 0.0 and max_scale > 1.0):
            raise ValueError("MotionTrim: tau_s, window_s > 0, lag_s >= 0, max_scale > 1")
        self.tau_s = tau_s
        self.window_s = window_s
        self.lag_s = lag_s
        self.min_speed_m_s = min_speed_m_s
        self.min_turn_rad_s = min_turn_rad_s
        self.max_change = max_change
        self.max_scale = max_scale
        self.k_v = 1.0
        self.k_omega = 1.0
        self.samples_v = 0
        self.samples_omega = 0
        self.clamped_v = False
        self.clamped_omega = False
        self._poses: collections.deque[TrimSample] = collections.deque()
        # (monotonic s, v, ω, live): the setpoint streamed from then on; live False is a stop
        self._commands: collections.deque[tuple[float, float, float, bool]] = collections.deque()

    # -- inputs -----------------------------------------------------------------------------------

    def command(self, now_s: float, v_m_s: float, omega_rad_s: float, live: bool) -> None:
        """The setpoint streamed from ``now_s`` (monotonic) on, as sent (after :meth:`apply`); ``live``
        False for a stop the gateway streams on its own (stale command, lost link)."""
        c = self._commands
        if c and c[-1][1:] == (v_m_s, omega_rad_s, live):
            return
        c.append((now_s, v_m_s, omega_rad_s, live))
        horizon = now_s - 4.0 * (self.window_s + self.lag_s) - 1.0
        while len(c) > 2 and c[1][0] < horizon:
            c.popleft()

    def observe(self, s: TrimSample) -> None:
        """One telemetry pose (after course alignment)."""
        w = self._poses
        if w and s.t_s <= w[-1].t_s:
            if s.t_s < w[-1].t_s - 1.0:  # the vehicle rebooted: its scale may have changed too
                w.clear()
                self.k_v = self.k_omega = 1.0
                self.clamped_v = self.clamped_omega = False
            else:
                return
        w.append(s)
        while len(w) > 2 and s.t_s - w[1].t_s >= self.window_s:
            w.popleft()
        old = w[0]
        span = s.t_s - old.t_s
        if span < self.window_s:
            return
        if span > 2.0 * self.window_s:  # a gap in the telemetry: no chord across it
            w.clear()
            w.append(s)
            return
        v_cmd, omega_cmd = self._mean_command(old.rx_s - self.lag_s, s.rx_s - self.lag_s)
        turn = math.remainder(s.heading_rad - old.heading_rad, 2.0 * math.pi)
        alpha = min(1.0, span / self.tau_s)
        if v_cmd is not None:
            mid = old.heading_rad + 0.5 * turn  # the chord of an arc points along its middle
            along = (s.east_m - old.east_m) * math.cos(mid) + (s.north_m - old.north_m) * math.sin(mid)
            self.k_v, self.clamped_v = self._move(self.k_v, along / (span * v_cmd), alpha, self.clamped_v)
            self.samples_v += 1
        if omega_cmd is not None:
            self.k_omega, self.clamped_omega = self._move(self.k_omega, turn / (span * omega_cmd), alpha, self.clamped_omega)
            self.samples_omega += 1
        w.clear()  # windows do not overlap: each stretch of motion is one sample
        w.append(s)

    # -- output -----------------------------------------------------------------------------------

    def apply(self, v_m_s: float, omega_rad_s: float) -> tuple[float, float]:
        """(v, ω) to send so that the rover moves by the command."""
        return v_m_s / self.k_v, omega_rad_s / self.k_omega

    # -- internals --------------------------------------------------------------------------------

    @property
    def clamped(self) -> bool:
        """Either scale is held at its bound (the last sample pushed it beyond)."""
        return self.clamped_v or self.clamped_omega

    def _move(self, k: float, sample: float, alpha: float, clamped: bool) -> tuple[float, bool]:
        if not math.isfinite(sample) or sample <= 0.0:
            return k, clamped  # moving against the command: not a scale (a reversal, a collision): no sample
        lo, hi = 1.0 / self.max_scale, self.max_scale
        # the log-scale mean, so 1.1 and 1/1.1 weigh alike
        k = math.exp(math.log(k) + alpha * (math.log(min(max(sample, lo * lo), hi * hi)) - math.log(k)))
        return min(max(k, lo), hi), not (lo <= k <= hi)

    def _mean_command(self, t0: float, t1: float) -> tuple[float | None, float | None]:
        """Time means of v and ω over [t0, t1] (monotonic), or None where the window does not qualify."""
        c = self._commands
        if not c or c[0][0] > t0 or t1 <= t0:
            return None, None  # not all of the window is known
        sum_v = sum_w = 0.0
        vs: list[float] = []
        ws: list[float] = []
        for i, (start, v, w, live) in enumerate(c):
            end = c[i + 1][0] if i + 1 < len(c) else math.inf
            a, b = max(start, t0), min(end, t1)
            if b <= a:
                continue
            if not live:
                return None, None
            sum_v += v * (b - a)
            sum_w += w * (b - a)
            vs.append(v)
            ws.append(w)
        span = t1 - t0
        return self._qualify(vs, sum_v / span, self.min_speed_m_s), self._qualify(ws, sum_w / span, self.min_turn_rad_s)

    def _qualify(self, values: list[float], mean: float, minimum: float) -> float | None:
        if not values or abs(mean) < minimum:
            return None
        if any(x * mean <= 0.0 or abs(x - mean) > self.max_change * abs(mean) for x in values):
            return None
        return mean
