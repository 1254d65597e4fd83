"""Delay-aware use of neighbour data (swarm.agent.delay, AgentProcess.prepare): each neighbour row is
moved to the time of use by its age since publication on the shared epoch (transport included),
weighted 1 → 0 between ``fade_from_s`` and ``max_age_s``, left out beyond, and ramped in after a gap;
``[runtime.delay]`` errors name their field."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest
from test_compiled_tick import CONFIGS, NullBus

from swarm.agent.delay import DelaySettings, age_weight, delay_settings, ramp_weight, shift_s
from swarm.agent.runtime import AgentOptions, AgentProcess
from swarm.errors import ConfigError
from swarm.proc.common import Lifecycle, load
from swarm.transport.messages import Relative, Sensing

PERIOD = 0.05  # 20 Hz


def make_agents(clock, delay: DelaySettings) -> dict[int, AgentProcess]:
    loaded = load(str(CONFIGS / "rovers5.toml"))
    epoch = clock.time() - 100.0  # a shared epoch: ages count from publication (t_s on the swarm clock)
    return {k: AgentProcess(loaded, AgentOptions(k=k, clock="realtime", engine="numpy", epoch=epoch, delay=delay), NullBus(),
                            Lifecycle()) for k in (1, 2)}


def state_of(a: AgentProcess, clock, published_ago_s: float):
    """Agent ``a``'s AgentState dated ``published_ago_s`` before now on the swarm clock."""
    a.publish_state(-1, 0.0)
    msg = a.bus.out[a.keys.state(a.k)]
    return msgspec.structs.replace(msg, t_s=clock.time() - a.epoch - published_ago_s)


def sensing(k: int, j: int) -> Sensing:
    rel = Relative(id=j, r_rel=(3.0, 1.0), O_rel=0.2, range_m=math.hypot(3.0, 1.0))
    return Sensing(agent=k, seq=0, t_s=0.0, step=-1, psi=0.3, v_meas=0.0, omega_meas=0.0, neighbours=(rel,))


def inputs_after(frozen_clock, delay: DelaySettings, published_ago_s: float):
    group = make_agents(frozen_clock, delay)
    a, b = group[1], group[2]
    a.accept_state(state_of(b, frozen_clock, published_ago_s))  # arrives now: only its publication date says it is old
    return a, a.prepare(sensing(1, 2), None, -1, 0)


def test_a_neighbour_is_moved_by_its_age_since_publication(frozen_clock) -> None:
    for d, lead in ((DelaySettings(max_age_s=0.5), 0.0), (DelaySettings(max_age_s=0.5, max_shift_s=0.1), 0.1),
                    (DelaySettings(max_age_s=0.5, max_shift_s=1.0), 1.0)):
        for ago in (0.0, 0.03, 0.08, 0.12, 0.3, 0.45):
            _, tin = inputs_after(frozen_clock, d, ago)
            assert tin.ids == [0, 2] and tin.weight == [0.0, 1.0]
            # the row runs one period ahead of its derivatives; a forward move is bounded by max_shift_s
            assert tin.shift[1] == pytest.approx(min(ago - PERIOD, lead), abs=1e-6)
    # "arrival": blind to the transport (the state arrived now), "none": as published
    _, tin = inputs_after(frozen_clock, DelaySettings(predict="arrival"), 0.3)
    assert tin.shift[1] == pytest.approx(-PERIOD, abs=1e-6) and tin.weight[1] == 1.0
    _, tin = inputs_after(frozen_clock, DelaySettings(predict="none"), 0.3)
    assert tin.shift is None and np.array_equal(tin.law_rows()[1], np.asarray(tin.rows[1]))


def test_without_added_delay_rows_move_as_before_issue_16(frozen_clock) -> None:
    """The default on one machine (a link faster than a period): every row is moved by its whole lag
    age − h, forward too, as main moved it (min(age, stale_s) − h); a link slower than a period has
    only the time the row waited here extrapolated, never the link's delay. The branch's first
    default (no forward move) left rows that waited longer than a period unmoved."""
    d = DelaySettings(max_age_s=0.5)
    for link in (0.0, 0.004, 0.04):  # the time to arrive (≤ h = 0.05)
        for wait in (0.0, 0.02, 0.06, 0.11, 0.3):  # then waited here before its use (missed ticks, a late tick)
            group = make_agents(frozen_clock, d)
            a, b = group[1], group[2]
            a.accept_state(state_of(b, frozen_clock, link))  # received now, published `link` ago
            frozen_clock.t += wait
            tin = a.prepare(sensing(1, 2), None, -1, 0)
            age = link + wait
            assert tin.shift[1] == pytest.approx(min(age, a.opts.stale_s) - PERIOD, abs=1e-6), (link, wait)
    # a radio link: 0.2 s to arrive. The longest wait keeps the age (0.45 s) clear of max_age_s: at
    # 0.2 + 0.3 = 0.5 s the row sat on the boundary where it is left out, and the swarm clock's rounding
    # (time() ~ 1.8e9 s, steps of 2.4e-7 s) put it on either side, failing about 1 run in 75
    for link, wait in ((0.2, 0.0), (0.2, 0.03), (0.2, 0.25)):
        group = make_agents(frozen_clock, d)
        a, b = group[1], group[2]
        a.accept_state(state_of(b, frozen_clock, link))
        frozen_clock.t += wait
        tin = a.prepare(sensing(1, 2), None, -1, 0)
        assert tin.shift[1] == pytest.approx(min(wait, 0.5 - PERIOD), abs=1e-6), (link, wait)


def test_old_data_fades_then_is_left_out(frozen_clock) -> None:
    d = DelaySettings(predict="publication", max_age_s=0.5, fade_from_s=0.3, max_shift_s=1.0)
    _, tin = inputs_after(frozen_clock, d, 0.4)
    assert tin.weight[1] == pytest.approx(0.5, abs=1e-6)
    assert tin.shift[1] == pytest.approx(0.4 - PERIOD, abs=1e-6)
    a, tin = inputs_after(frozen_clock, d, 0.6)
    assert tin.ids == [0] and a.counters["too_old"] == 1  # beyond the bound: not in N̄_k, so the laws hold
    a.realtime_step(frozen_clock.t, PERIOD, 0)
    cmd = a.bus.out[a.keys.cmd(1)]
    assert cmd.holding and cmd.v_m_s == 0.0 and cmd.omega_rad_s == 0.0


def test_a_neighbour_back_after_a_gap_ramps_in(frozen_clock) -> None:
    d = DelaySettings(max_age_s=0.5, rejoin_s=1.0)
    group = make_agents(frozen_clock, d)
    a, b = group[1], group[2]
    a.accept_state(state_of(b, frozen_clock, 0.0))
    assert a.prepare(sensing(1, 2), None, -1, 0).weight[1] == 1.0
    frozen_clock.t += 10.0  # a partition: nothing for 10 s
    a.accept_state(state_of(b, frozen_clock, 0.0))
    weights = []
    for _ in range(5):
        frozen_clock.t += 0.25
        a.accept_state(state_of(b, frozen_clock, 0.0))
        weights.append(a.prepare(sensing(1, 2), None, -1, 0).weight[1])
    np.testing.assert_allclose(weights, [0.25, 0.5, 0.75, 1.0, 1.0], atol=1e-6)


def test_pure_functions() -> None:
    d = DelaySettings(predict="publication", max_age_s=0.5, fade_from_s=0.25, rejoin_s=2.0)
    assert [age_weight(x, d) for x in (0.0, 0.25, 0.375, 0.5, 3.0)] == [1.0, 1.0, 0.5, 0.0, 0.0]
    assert [ramp_weight(x, d) for x in (-1.0, 0.0, 1.0, 2.0)] == [0.0, 0.0, 0.5, 1.0]
    assert shift_s(9.0, 0.1, PERIOD, d) == pytest.approx(0.1)  # forward: by the local wait only (received 0.1 s ago)
    assert shift_s(0.12, 0.1, PERIOD, d) == pytest.approx(0.12 - PERIOD)  # a fast link: the whole lag
    assert shift_s(9.0, 0.1, PERIOD, DelaySettings(max_shift_s=0.0)) == 0.0  # max_shift_s 0: no forward move
    assert shift_s(0.02, 0.1, PERIOD, d) == pytest.approx(0.02 - PERIOD)  # fresh: back to the time of use
    assert shift_s(0.2, 0.1, PERIOD, d, reference=True) == pytest.approx(0.2)  # the reference by its age
    wide = DelaySettings(max_age_s=0.5, max_shift_s=5.0)
    assert shift_s(9.0, 0.1, PERIOD, wide) == pytest.approx(0.5 - PERIOD)  # and by max_age_s
    assert shift_s(0.2, 0.1, PERIOD, wide, reference=True) == pytest.approx(0.2)


@pytest.mark.parametrize(("table", "field"), [
    ({"predict": "future"}, "$.runtime.delay.predict"),
    ({"max_age_s": 0.0}, "$.runtime.delay.max_age_s"),
    ({"max_age_s": 0.3, "fade_from_s": 0.4}, "$.runtime.delay.fade_from_s"),
    ({"rejoin": 1.0}, "$.runtime.delay"),
    ({"max_shift_s": -0.1}, "$.runtime.delay.max_shift_s"),
])
def test_bad_delay_tables_name_the_field(table, field) -> None:
    with pytest.raises(ConfigError) as exc:
        delay_settings({"delay": table})
    assert exc.value.field == field


def sensing_at(k: int, j: int, a: AgentProcess, clock, r_rel: tuple[float, float]) -> Sensing:
    """Agent ``k``'s sensing of ``j`` at ``r_rel``, dated now on the swarm clock."""
    rel = Relative(id=j, r_rel=r_rel, O_rel=0.2, range_m=math.hypot(*r_rel))
    return Sensing(agent=k, seq=0, t_s=clock.time() - a.epoch, step=-1, psi=0.3, v_meas=0.0, omega_meas=0.0, neighbours=(rel,))


def test_feedforward_scales_only_rows_older_than_their_move(frozen_clock) -> None:
    from swarm.core import laws

    cols = [laws.SCALARS.index("v_hat_dot"), laws.SCALARS.index("psi_hat_dot")]
    d = DelaySettings(max_age_s=0.5, feedforward=0.25)
    for link, c in ((0.0, 1.0), (0.03, 1.0), (0.3, 0.25), (PERIOD + 0.5 * PERIOD, None)):
        group = make_agents(frozen_clock, d)
        a, b = group[1], group[2]
        msg = state_of(b, frozen_clock, link)
        msg = msgspec.structs.replace(msg, v_hat_dot=0.4, psi_hat_dot=-0.2)
        a.accept_state(msg)  # received now: a link of `link` s
        tin = a.prepare(sensing(1, 2), None, -1, 0)
        row = np.asarray(tin.rows[1])
        behind = max(0.0, link - PERIOD)
        want = c if c is not None else 1.0 - min(1.0, behind / PERIOD) * 0.75  # blended over the first period behind
        np.testing.assert_allclose(row[cols], [0.4 * want, -0.2 * want], atol=1e-12, err_msg=str(link))


def test_matched_observer_pairs_a_late_row_with_the_sensing_of_its_time(frozen_clock) -> None:
    d = DelaySettings(max_age_s=0.5, observer="matched")
    group = make_agents(frozen_clock, d)
    a, b = group[1], group[2]
    a.accept_sensing(sensing_at(1, 2, a, frozen_clock, (3.0, 1.0)))
    a.prepare(sensing_at(1, 2, a, frozen_clock, (3.0, 1.0)), None, -1, 0)  # starts the own-motion integral (still: 0)
    frozen_clock.t += 0.3
    now = sensing_at(1, 2, a, frozen_clock, (4.0, 1.5))
    a.accept_sensing(now)
    a.accept_state(state_of(b, frozen_clock, 0.3 + PERIOD))  # its values are of 0.3 s ago, when j was sensed at (3, 1)
    tin = a.prepare(now, None, -1, 0)
    assert tin.r_rel[1] == pytest.approx(3.0 + 1.0j)
    a.accept_state(state_of(b, frozen_clock, 0.0))  # fresh: the sensing as it is
    assert a.prepare(now, None, -1, 0).r_rel[1] == pytest.approx(4.0 + 1.5j)
    # and the own motion since is added: v̂ u(ψ̂) − v u(ψ) held since the last tick
    a.motion_rate = 0.5 + 0.0j
    a.accept_state(state_of(b, frozen_clock, 0.3 + PERIOD))
    frozen_clock.t += 0.1
    tin = a.prepare(now, None, -1, 0)
    assert tin.r_rel[1] == pytest.approx(3.0 + 1.0j + 0.5 * 0.1)


def test_as_sensed_is_the_default_and_keeps_the_sensing() -> None:
    d = DelaySettings()
    assert d.observer == "as_sensed" and d.own == "now" and d.feedforward == 1.0 and d.late == "rate"  # feedforward costs every tick: for radio links


def test_late_feedforward_uses_the_published_feedforward_and_the_whole_lag(frozen_clock) -> None:
    from swarm.agent.delay import derivative_columns

    d = DelaySettings(max_age_s=0.5, late="feedforward")
    group = make_agents(frozen_clock, d)
    a, b = group[1], group[2]
    assert a.sends_ff and b.sends_ff
    b.ff_row = np.arange(28, dtype=float) * 0.01  # what b publishes as its feedforward (AgentState.ff)
    msg = msgspec.structs.replace(state_of(b, frozen_clock, 0.0), v_hat_dot=0.4, psi_hat_dot=-0.2)
    assert msg.ff is not None and msg.ff[0] == pytest.approx(0.03) and msg.ff[1] == pytest.approx(0.05)
    cols = derivative_columns()
    for link, x in ((0.0, 0.0), (0.03, 0.0), (PERIOD + 0.5 * PERIOD, 0.5), (0.3, 1.0)):
        a.table.nbrs.clear()
        a.accept_state(msgspec.structs.replace(msg, t_s=frozen_clock.time() - a.epoch - link))
        tin = a.prepare(sensing(1, 2), None, -1, 0)
        row = np.asarray(tin.rows[1])
        rate = np.array(laws_row(msg))[cols]
        np.testing.assert_allclose(row[cols], rate + x * (b.ff_row[cols] - rate), atol=1e-12, err_msg=str(link))
        lag = link - PERIOD
        assert tin.shift[1] == pytest.approx(lag if link <= PERIOD else x * lag, abs=1e-9), link  # the whole lag once a period behind
    # "rate" (the thesis's): nothing published beside the rates
    c = make_agents(frozen_clock, DelaySettings(max_age_s=0.5, late="rate"))
    assert not c[1].sends_ff and c[2].publish_state(-1, 0.0) is None and c[2].bus.out[c[2].keys.state(2)].ff is None


def laws_row(msg):
    from swarm.proc.common import row_from_state

    return row_from_state(msg)


def test_an_agent_publishes_its_feedforward_after_a_tick(frozen_clock) -> None:
    group = make_agents(frozen_clock, DelaySettings(late="feedforward"))
    a, b = group[1], group[2]
    a.accept_state(state_of(b, frozen_clock, 0.0))
    a.accept_sensing(sensing(1, 2))
    a.realtime_step(frozen_clock.t, PERIOD, 0)
    msg = a.bus.out[a.keys.state(1)]
    # one neighbour (b, whose derivatives are 0 before its first tick): the feedforward is their mean, 0
    assert msg.ff is not None and all(x == 0.0 for x in msg.ff)


@pytest.mark.parametrize("weighted", [False, True])
def test_the_published_feedforward_is_feedforward_terms_of_the_view(weighted: bool) -> None:
    """AgentState.ff as an agent computes it from the packed rows (feedforward_published) equals
    feedforward_terms of the neighbour view the laws build, packed (to 1e-12), on random rows, frames
    and weights, masked-out slots included; every column but the derivatives is the row's own."""
    from swarm.agent.delay import PHI_STAR_COLUMN, derivative_columns, feedforward_published, feedforward_terms
    from swarm.core import laws
    from swarm.core.state import EstimatorState, OwnData

    assert laws.SCALARS.index("phi_star") == PHI_STAR_COLUMN

    rng = np.random.default_rng(3)
    M = 6
    for _ in range(20):
        rows = rng.normal(size=(M, laws.WIDTH))
        O_rel = rng.uniform(-math.pi, math.pi, M)
        mask = rng.random(M) < 0.7
        weight = rng.uniform(0.0, 1.0, M) if weighted else None
        law_mask = mask.astype(float) if weight is None else weight * mask
        phi_k = float(rng.uniform(-3, 3))
        view = laws.unpack_neighbours(rows[None], O_rel[None], np.zeros((1, M), complex), law_mask[None] > 0,
                                      np.zeros((1, M), bool), np.zeros((1, M)), None if weight is None else weight[None])
        own = OwnData(np.array([4.0]), np.array([phi_k]), np.array([0.3]))
        cplx = {"c_hat", "z_hat", "e_hat"}
        state = EstimatorState(**{f: (rng.normal(size=(1, 2)) + 1j * rng.normal(size=(1, 2))) if f.startswith("G_hat")
                                  else (rng.normal(size=1) + 1j * rng.normal(size=1)) if f in cplx else rng.normal(size=1)
                                  for f in EstimatorState._fields})
        expected = laws.pack_rows(laws_params(), own, state, *feedforward_terms(view, own.phi_star))[0]
        row = laws.pack_rows(laws_params(), own, state, *(np.zeros(1, complex), np.zeros(1), np.zeros(1), np.zeros((1, 2), complex)))[0]
        got = feedforward_published(row, rows, O_rel, law_mask, phi_k)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
        others = np.setdiff1d(np.arange(laws.WIDTH), derivative_columns())
        assert np.array_equal(got[others], row[others])


def laws_params():
    from swarm.core.state import LawParams

    return LawParams()
