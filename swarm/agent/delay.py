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

- uses a row still **late** after its move (its link took longer than a period) with its sender's
  feedforward (``late = "feedforward"``, the default: :func:`feedforward_terms`, :func:`late_row`)
  instead of its whole rates, moved over its whole lag. Measured candidates kept off by default:
  ``observer = "matched"`` (:func:`matched_relative`), ``own = "delayed"`` (:func:`own_delayed_row`),
  ``feedforward`` < 1 (:func:`feedforward_row`); docs/network.md, "The delay bound".

``swarm sim`` with ``[sim.comm]`` (:mod:`swarm.sim.comm`) calls these same functions.

Pure: no clock is read here; the agent passes ages and times.
"""

from __future__ import annotations

import bisect
from collections.abc import Mapping
from typing import Annotated, Literal

import msgspec
import numpy as np

from swarm.errors import ConfigError

PREDICT_MODES = ("publication", "arrival", "none")
OBSERVER_MODES = ("as_sensed", "matched")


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
    observer: Literal["as_sensed", "matched"] = "as_sensed"
    """The sensed relative position r_jk in the observer (3.31) when a neighbour's row is older than its
    move to the time of use covers (:func:`matched_relative`): ``"as_sensed"`` the latest sensing (the
    thesis's, delay-blind), ``"matched"`` the sensing of the row's own time moved by the agent's own
    motion since."""
    feedforward: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 1.0
    """The factor on the neighbour-derivative terms (ẑ̇_j, v̂̇_j, ψ̂̇_j, Ĝ̈_j of (3.27)-(3.30)) of a row
    a period or more older than its move covers, blended linearly to 1 at none (:func:`feedforward_factor`,
    :func:`feedforward_row`); 1: the thesis's."""
    late: Literal["rate", "feedforward"] = "rate"
    """The derivatives a row older than its move covers is used with: ``"rate"`` (default) the whole
    rates it carries (the thesis's); ``"feedforward"`` (for radio links: docs/network.md) the
    neighbour-derivative part of its sender's rates, which every agent publishes beside them
    (:func:`feedforward_terms`, ``AgentState.ff``), the row then moved along them over its whole lag
    (:func:`late_row`), blended in over the first period behind. A row no later than its move covers
    (every row on one machine whose link takes less than a period) is used exactly as with
    ``"rate"``. Measured in ``swarm sim`` (docs/network.md, "The delay bound"): Sim I at 200 ms agent
    to agent, ±40 ms, 20% loss settles at 155.8 s with it, 192.1 s without (undelayed: 128.3 s). Not
    the default because every real-time agent then computes its feedforward at every tick: 23% of a
    200-agent host's samples (py-spy, 17 Dec), a cost where no link is slow."""
    own: Literal["now", "delayed"] = "now"
    """The agent's own estimates in the consensus terms of (3.27)-(3.30) against a neighbour's row that is
    older than its move covers: ``"now"`` its current ones (the thesis's x_j − x_k with x_j delayed),
    ``"delayed"`` its own of the row's time (:func:`own_delayed_row`)."""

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


class Trail:
    """Recent (time, value) pairs, times increasing: what an agent sensed, or its own motion, a short
    while back (:func:`matched_relative`). ``keep_s``: how far back it is kept (at least 2 entries)."""

    __slots__ = ("keep_s", "times", "values")

    def __init__(self, keep_s: float) -> None:
        self.keep_s = keep_s
        self.times: list[float] = []
        self.values: list[object] = []

    def add(self, t_s: float, value: object) -> None:
        if self.times and t_s <= self.times[-1]:  # the same instant again (or a clock step back): replaces the newest
            while self.times and t_s <= self.times[-1]:
                self.times.pop()
                self.values.pop()
        self.times.append(t_s)
        self.values.append(value)
        if len(self.times) > 64 and t_s - self.times[32] > self.keep_s:
            cut = bisect.bisect_left(self.times, t_s - self.keep_s) - 1
            if cut > 0:
                del self.times[:cut]
                del self.values[:cut]

    def at(self, t_s: float) -> tuple[float, object] | None:
        """The newest entry not after ``t_s`` (None: none that old)."""
        i = bisect.bisect_right(self.times, t_s + 1e-9) - 1
        if i < 0:
            return None
        return self.times[i], self.values[i]

    def latest(self) -> tuple[float, object] | None:
        return (self.times[-1], self.values[-1]) if self.times else None


def motion_rate(v_hat, psi_hat, v, psi):
    """d/dt of :func:`matched_relative`'s own motion integral: v̂_k u(ψ̂_k) − v_k u(ψ_k) (own frame, complex):
    where the reference goes by k's estimate, minus where k goes by its command and sensed heading."""
    return v_hat * np.exp(1j * psi_hat) - v * np.exp(1j * psi)


def matched_relative(then_s: float, sensed: Trail, key, motion: Trail, motion_key=None) -> complex | None:
    """The sensed relative position r_jk of neighbour ``key`` to pair, in the observer (3.31), with data
    whose values are for time ``then_s`` (beyond the thesis; ``observer = "matched"``).

    The observer's consensus term for neighbour j, ê_j − ê_k + r_jk + d*_k Ĝ_k ĉ_k − d*_j Ĝ_j ĉ_j, is
    zero at the truth only when every part is of one instant. A delayed row carries ê_j − d*_j Ĝ_j ĉ_j
    of its time t − τ while r_jk is sensed now, so the term is biased by what j moved relative to the
    reference in τ (up to the formation's speed × τ while it converges). Here r_jk is taken from the
    sensing of t − τ (the newest not after it: that pairs j's own data with where j was) and moved to
    now by what k itself moved relative to the reference since, ∫ (v̂_k u(ψ̂_k) − v_k u(ψ_k)) dt, the
    motion part of (3.31)'s own feed, known to k without delay (``motion``: its running integral). The
    term is then ê_j(t − τ) − d*_j Ĝ_j ĉ_j(t − τ) + r_jk(t − τ) + [k's motion] − ê_k(t) + d*_k Ĝ_k ĉ_k(t):
    unbiased, with k's own estimate at t, so the consensus keeps the form x_j(t − τ) − x_k(t) whose
    stability does not depend on a constant delay (L. Moreau, "Stability of continuous-time distributed
    consensus algorithms", CDC 2004; U. Münz, A. Papachristodoulou, F. Allgöwer, "Delay robustness in
    consensus problems", Automatica 46(8), 2010), instead of x_j(t − τ) − x_k(t − τ), whose delay
    margin is π/(2 λ_max) (R. Olfati-Saber, R. M. Murray, IEEE TAC 49(9), 2004): 0.08 s for (3.31)'s
    β5 = 5 over two neighbours. The idea, a prediction by the known own input over the delay, is the
    one of predictor feedback (Z. Artstein, "Linear systems with delayed controls: a reduction", IEEE
    TAC 27(4), 1982; M. Krstić, "Delay Compensation for Nonlinear, Adaptive, and PDE Systems", 2009).

    ``sensed``: entries (t, values) with ``values[key]`` the sensed r_jk (own frame); ``motion``:
    (t, integral) with ``integral[motion_key]`` (or the integral itself when ``motion_key`` is None).
    None when there is nothing that old (or ``key`` was not sensed then): use the sensing as it is."""
    got = sensed.at(then_s)
    if got is None:
        return None
    t_seen, values = got
    try:
        rel = values[key]
    except (KeyError, IndexError):
        return None
    now = motion.latest()
    before = motion.at(t_seen)
    if now is None or before is None:
        return None
    f_now, f_then = (now[1], before[1]) if motion_key is None else (now[1][motion_key], before[1][motion_key])
    return complex(rel) + complex(f_now) - complex(f_then)


def own_delayed_row(row: np.ndarray, O_rel: float, phi_k: float, own_now: np.ndarray, own_then: np.ndarray) -> np.ndarray:
    """Neighbour ``row`` (its sender's frame) with the receiver's own change since the row's time added to
    its estimates, so that (3.27)-(3.30)'s consensus differences become x_j(t − τ) − x_k(t − τ)
    (``own = "delayed"``; beyond the thesis).

    For the differences only: each term of (3.28)-(3.30) is ẋ_j + β (x_j − x_k), of (3.27)
    R(φ*_kj)(ẑ̇_j + α1 ẑ_j + α2 ĉ_j) − α1 ẑ_k − α2 ĉ_k, and adding Δ = x_k(t) − x_k(t − τ) to x_j (for
    ĉ, ẑ rotated back by R(−φ*_kj)) compares the neighbour with the agent as it was when the
    neighbour's values were taken. With a constant delay and both sides equally old that consensus
    has no lag bias, but a delay margin (π/(2 λ_max) for first-order consensus: R. Olfati-Saber,
    R. M. Murray, IEEE TAC 49(9), 2004) where x_j(t − τ) − x_k(t) has none (L. Moreau, CDC 2004).
    ``own_now``/``own_then``: the receiver's own packed rows (its frame, :func:`swarm.core.laws.pack_rows`)
    now and at the neighbour row's time; ``O_rel`` = O_kj, ``phi_k`` = φ*_k. The derivatives, ê, θ̂ and the
    pattern values are left as they are."""
    from swarm.core import laws

    out = np.array(row, dtype=float)
    d = np.asarray(own_now, dtype=float) - np.asarray(own_then, dtype=float)
    out[_V] += d[_V]
    out[_PSI] += d[_PSI]
    back = np.exp(1j * O_rel)  # own frame → the sender's (the inverse of unpack_neighbours)
    vec = out[laws.VEC_BLOCK].view(complex)
    dvec = d[laws.VEC_BLOCK].view(complex)
    turn = back * np.exp(-1j * (phi_k - out[1]))  # and R(φ*_kj) undone: (3.27) compares R(φ*_kj) x_j with x_k
    vec[0] += turn * dvec[0]  # ĉ
    vec[1] += turn * dvec[1]  # ẑ
    mats = out[laws.MAT_BLOCK].view(complex)
    dmats = d[laws.MAT_BLOCK].view(complex)
    for i in (0, 2):  # Ĝ, Ĝ̇ as [α, β]: β turns twice
        mats[i] += dmats[i]
        mats[i + 1] += back * back * dmats[i + 1]
    return out


_V, _PSI = 2, 4  # v̂, ψ̂ in the packed row (swarm.core.laws.SCALARS)


_DERIVATIVES = None


def feedforward_factor(behind_s: float, period_s: float, s: DelaySettings) -> float:
    """The factor of :func:`feedforward_row` for a row whose moved values are ``behind_s`` older than now:
    1 at 0 (the thesis's), ``s.feedforward`` from one period on, linear in between (continuous in the age)."""
    if behind_s <= 0.0 or s.feedforward == 1.0:
        return 1.0
    x = min(1.0, behind_s / period_s) if period_s > 0.0 else 1.0
    return 1.0 - x * (1.0 - s.feedforward)


def feedforward_row(row: np.ndarray, factor: float) -> np.ndarray:
    """``row`` with its neighbour-derivative terms v̂̇_j, ψ̂̇_j, ẑ̇_j, Ĝ̈_j scaled by ``factor`` (``feedforward``)."""
    out = np.array(row, dtype=float)
    out[derivative_columns()] *= factor
    return out


def feedforward_terms(nbr, phi_star: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The neighbour-derivative part of (3.27)-(3.30) for ``late = "feedforward"`` (beyond the thesis):
    (ẑ̇, v̂̇, ψ̂̇, Ĝ̈) = the weighted means over N̄_k of R(φ*_kj) ẑ̇_j, v̂̇_j, ψ̂̇_j, Ĝ̈_j (the reference's
    slot with its exact derivatives), i.e. each rate of the thesis without its consensus correction.

    Why: each published rate v̂̇_j = mean_i [v̂̇_i + β (v̂_i − v̂_j)] carries j's own correction, so with a
    delay τ the terms v̂̇_j(t − τ) + β (v̂_j(t − τ) − v̂_k) pass a deviation of j on to k whole, at every
    frequency (per hop e^{−sτ}(s + β)/(s + β)): deviations circulate around the graph's cycles and
    decay only through the pinned agent, once per trip around a cycle, which takes τ per hop
    instead of a tick (measured in ``swarm sim`` with ``[sim.comm]``: v̂ off v0 by 0.04-0.06 m/s on
    average at 200 ms, against 0.0002 undelayed; docs/network.md). Published without the correction, the derivative is the swarm's estimate of
    the reference's motion: a deviation of j then reaches k as e^{−sτ} β/(s + β), damped at every
    frequency, as in the consensus tracking of a reference whose rate the followers estimate
    (W. Ren, "Multi-vehicle consensus with a time-varying reference state", Systems & Control
    Letters 56(7-8), 2007), and the row can be moved over its whole age along the reference's
    estimated motion (predict) without the lead term that diverged. ``nbr``: the
    :class:`~swarm.core.state.NeighbourView` the laws used; ``phi_star``: φ*_k (...)."""
    from swarm.core.estimators import masked_mean

    mask = nbr.mask if nbr.weight is None else nbr.weight * nbr.mask
    inv_n = 1.0 / np.maximum(mask.sum(axis=-1), 1)
    rot = np.exp(1j * (phi_star[..., None] - nbr.phi_star))
    return (masked_mean(rot * nbr.z_hat_dot, mask, inv_n), masked_mean(nbr.v_hat_dot, mask, inv_n),
            masked_mean(nbr.psi_hat_dot, mask, inv_n), masked_mean(nbr.G_hat_ddot, mask, inv_n))


def late_row(row: np.ndarray, ff: np.ndarray | None, moved_s: float, behind_s: float, period_s: float,
             s: DelaySettings) -> tuple[np.ndarray, float]:
    """``late = "feedforward"``: a neighbour ``row`` whose move by ``moved_s`` (:func:`shift_s`) still leaves
    it ``behind_s`` older than now, and its sender's published feedforward ``ff`` (the row's derivative
    columns, :data:`DERIVATIVE_COLUMNS` order): (the row with x·ff + (1 − x)·its derivatives, the move
    moved_s + x·behind_s), x = min(1, behind_s / period_s). Unchanged when ``ff`` is None, nothing is
    behind or ``late`` is ``"rate"``."""
    if s.late != "feedforward" or ff is None or behind_s <= 0.0:
        return row, moved_s
    x = min(1.0, behind_s / period_s) if period_s > 0.0 else 1.0
    out = np.array(row, dtype=float)
    cols = derivative_columns()
    out[cols] += x * (np.asarray(ff, dtype=float) - out[cols])
    return out, moved_s + x * behind_s


def derivative_columns() -> np.ndarray:
    """The packed row's derivative columns v̂̇, ψ̂̇, ẑ̇ (2), Ĝ̈ (4) (:mod:`swarm.core.laws`)."""
    global _DERIVATIVES
    if _DERIVATIVES is None:
        from swarm.core import laws

        ns = len(laws.SCALARS)
        z = ns + 2 * laws.VECTORS.index("z_hat_dot")
        g = laws.MAT_BLOCK.start + 4 * laws.MATRICES.index("G_hat_ddot")
        _DERIVATIVES = np.array([laws.SCALARS.index("v_hat_dot"), laws.SCALARS.index("psi_hat_dot"), z, z + 1, g, g + 1, g + 2, g + 3])
    return _DERIVATIVES


PHI_STAR_COLUMN = 1
"""φ*_j's column of a packed row (``swarm.core.laws.SCALARS``; tests/agent/test_delay.py checks it)."""


def feedforward_published(row: np.ndarray, rows: np.ndarray, O_rel: np.ndarray, weight: np.ndarray, phi_star_k: float) -> np.ndarray:
    """The published ``row`` with its derivative columns replaced by :func:`feedforward_terms` of one
    agent's neighbours, computed from the packed rows directly (what an agent publishes as
    ``AgentState.ff``): the same means, without building the whole neighbour view and packing the
    row again (measured: most of the cost of ``late = "feedforward"`` in real time).

    ``rows`` (M, WIDTH): the neighbours' rows in their frames, as the laws used them; ``O_rel`` (M,):
    O_kj; ``weight`` (M,): each slot's weight in the means (the mask, times the fade where there is
    one); ``phi_star_k``: φ*_k. Remark 3.5 as :func:`swarm.core.laws.unpack_neighbours`: ẑ̇_j ↦
    e^{−iO_kj} ẑ̇_j, Ĝ̈_j = (α, β) ↦ (α, e^{−2iO_kj} β)."""
    cols = derivative_columns()
    inv_n = 1.0 / max(float(weight.sum()), 1.0)
    out = np.array(row, dtype=float)
    rot = np.exp(-1j * O_rel)
    zc = cols[2]
    z_dot = (rows[:, zc] + 1j * rows[:, zc + 1]) * rot * np.exp(1j * (phi_star_k - rows[:, PHI_STAR_COLUMN]))
    z = (z_dot * weight).sum() * inv_n
    g = cols[4]
    alpha = ((rows[:, g] + 1j * rows[:, g + 1]) * weight).sum() * inv_n
    beta = ((rows[:, g + 2] + 1j * rows[:, g + 3]) * (rot * rot) * weight).sum() * inv_n
    out[cols] = ((rows[:, cols[0]] * weight).sum() * inv_n, (rows[:, cols[1]] * weight).sum() * inv_n,
                 z.real, z.imag, alpha.real, alpha.imag, beta.real, beta.imag)
    return out
