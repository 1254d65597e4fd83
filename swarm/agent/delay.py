"""Delay-aware use of neighbour data in real time (beyond the thesis): ``[runtime.delay]``.

A real-time agent on a shared epoch knows how old each neighbour state is when it uses it: its age
since publication (``AgentProcess.accept_state``), transport included. With it the agent

- **moves** each row to the time of use (``predict``): by its age since publication minus the
  period it was published ahead (``"publication"``, the default: the transport included), by its
  age since arrival minus that period (``"arrival"``: blind to the transport), or not at all
  (``"none"``, ``--no-predict``). A forward move (age − period > 0: extrapolating old data) is
  bounded by the time the data waited here since its arrival (:func:`shift_s`): a row is moved as
  far as before issue 16 (the whole age − period) whenever the link took less than a period, as on
  one machine, and the link's delay beyond that is never extrapolated (moving by the whole age
  diverged Sim I at 100 ms per link, docs/network.md). ``max_shift_s``, if set, bounds the forward
  move by the whole lag instead (0: no forward move at all). The move is bounded by ``max_age_s``.
  The reference row, published for its own t_s, is moved by its whole age (its motion is the
  reference's own, not an estimate).
- **weights** it by its age (:func:`age_weight`): 1 up to ``fade_from_s``, falling linearly to 0 at
  ``max_age_s``; data older than ``max_age_s`` is left out of N̄_k (an agent left with nothing
  holds: v = ω = 0). The laws take the weights (``swarm.core.laws.agent_update``): with every weight
  1 they are the thesis's.
- **ramps in** a neighbour whose data comes back after a gap (nothing for longer than
  ``max_age_s``, e.g. a partition that healed): its weight is also scaled by the time since it came
  back over ``rejoin_s`` (:func:`ramp_weight`), so a rejoining neighbour, whose estimates moved on
  while it was away, enters the sums, and a holding agent leaves the hold, continuously.

Pure: no clock is read here; the agent passes ages and times.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Literal

import msgspec

from swarm.errors import ConfigError

PREDICT_MODES = ("publication", "arrival", "none")


class DelaySettings(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """``[runtime.delay]`` (every field optional). Seconds of swarm time."""

    predict: Literal["publication", "arrival", "none"] = "publication"
    max_shift_s: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] | None = None
    """The most a neighbour row is moved forward (age − period, the extrapolation beyond the time its
    values are for), whatever the link's delay. Default None: forward by at most the time the row
    waited since its arrival (:func:`shift_s`), which is the whole lag whenever the link took less
    than a period. 0: older data used as published (this branch's first default: it left about half
    of the uses of a one-machine run at 100 Hz unmoved, where main moved them; docs/network.md).
    Measured (docs/performance.md, "Network"): forward moves of up to 0.05 s (a 0.1 s bound) and of
    the whole age (~0.18 s) both diverged Sim I at 100 ms per link."""
    max_age_s: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.5
    fade_from_s: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] | None = None
    """Default: ``max_age_s`` (no fade: full weight up to the bound, then out)."""
    rejoin_s: Annotated[float, msgspec.Meta(ge=0.0, le=60.0)] = 1.0

    @property
    def fade_start_s(self) -> float:
        return self.max_age_s if self.fade_from_s is None else self.fade_from_s


def delay_settings(runtime: Mapping[str, object] | None, *, predict: str | None = None, max_age_s: float | None = None) -> DelaySettings:
    """The validated ``runtime.delay`` table of a scenario, with command-line overrides
    (``--predict``/``--no-predict``, ``--max-age``); ConfigError naming the field."""
    doc = (runtime or {}).get("delay", {})
    if not isinstance(doc, dict):
        raise ConfigError("must be a table", "$.runtime.delay")
    doc = dict(doc)
    if predict is not None:
        doc["predict"] = predict
    if max_age_s is not None:
        doc["max_age_s"] = max_age_s
    try:
        s = msgspec.convert(doc, type=DelaySettings, strict=True)
    except msgspec.ValidationError as exc:
        text, _, path = str(exc).rpartition(" - at `")
        if not text:
            text, path = str(exc), "$"
        raise ConfigError(text, "$.runtime.delay" + path.rstrip("`").removeprefix("$")) from exc
    if s.fade_start_s > s.max_age_s:
        raise ConfigError(f"fade_from_s ({s.fade_start_s}) must not exceed max_age_s ({s.max_age_s})", "$.runtime.delay.fade_from_s")
    return s


def age_weight(age_s: float, s: DelaySettings) -> float:
    """The weight of data ``age_s`` old: 1 up to ``fade_start_s``, linear to 0 at ``max_age_s``, 0 beyond."""
    if age_s <= s.fade_start_s:
        return 1.0
    if age_s >= s.max_age_s:
        return 0.0
    return (s.max_age_s - age_s) / (s.max_age_s - s.fade_start_s)


def ramp_weight(back_for_s: float, s: DelaySettings) -> float:
    """The weight of a neighbour whose data came back ``back_for_s`` ago after a gap: min(1, t/rejoin_s)."""
    if s.rejoin_s <= 0.0 or back_for_s >= s.rejoin_s:
        return 1.0
    return max(0.0, back_for_s) / s.rejoin_s


def shift_s(age_pub_s: float, age_arrival_s: float, period_s: float, s: DelaySettings, *, reference: bool = False) -> float:
    """Seconds to move a row by before use (module docstring).

    A neighbour's row was published one period h ahead of its derivatives: it is moved by the lag
    age − h. Back (lag ≤ 0) always; forward (default) by at most ``age_arrival_s`` = a, the time since
    it was received, i.e. by a + min(link − h, 0) with link = age − a the time it took to arrive: the
    whole lag while the link took at most a period, as on one machine (the same move as before issue
    16: exactly on an arrival-stamped path; a state pulled from its inbox is stamped at the drain,
    up to a period after it arrived, which leaves a difference of at most the link's own time), and
    only the local wait when the link took longer (its delay is not extrapolated). With
    ``max_shift_s`` set: forward by the lag, at most ``max_shift_s``. The reference's row is for its
    own time: moved by its age."""
    if s.predict == "none":
        return 0.0
    age = age_pub_s if s.predict == "publication" else age_arrival_s
    age = min(age, s.max_age_s)
    if reference:
        return age
    lag = age - period_s
    if lag <= 0.0:
        return lag
    if s.max_shift_s is not None:
        return min(lag, s.max_shift_s)
    return min(lag, max(0.0, age_arrival_s))
