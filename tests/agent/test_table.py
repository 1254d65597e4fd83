"""The agent's neighbour table and the rows ↔ wire conversions (no processes)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarm.agent.table import NeighbourTable
from swarm.core import laws
from swarm.core.expr import Signal
from swarm.core.reference import ReferenceSpec, pack_reference, reference_on_grid
from swarm.core.state import LawParams, OwnData, zeros_state
from swarm.errors import ConfigError
from swarm.proc.common import reference_message, row_from_reference, row_from_state, state_message
from swarm.proc.reference import check_reshape
from swarm.transport.messages import Relative


def rel(j: int, d: float) -> Relative:
    return Relative(id=j, r_rel=(d, 0.0), O_rel=0.0, range_m=d)


def state(j: int, step: int, seq: int):
    s = zeros_state((1,))
    row = laws.pack_rows(LawParams(),
                         OwnData(np.ones(1), np.zeros(1), np.zeros(1)), s, np.zeros(1, complex), np.zeros(1), np.zeros(1),
                         np.zeros((1, 2), complex))[0]
    return state_message(j, seq, step * 0.01, step, "tracking", row, 0.0, (), False)


def test_row_round_trip_is_exact_to_rounding():
    rng = np.random.default_rng(0)
    row = rng.normal(size=laws.WIDTH)
    row[0] = abs(row[0])
    back = row_from_state(state_message(2, 0, 0.0, 0, "tracking", row, 0.0, (), False))
    assert np.allclose(back, row, atol=1e-14, rtol=0)


def test_the_wire_matrices_are_the_pairs_of_core_geometry():
    """AgentState carries row-major 2x2 matrices; the row carries geometry.mat's pairs [alpha, beta]."""
    from swarm.core import geometry

    rng = np.random.default_rng(1)
    row = rng.normal(size=laws.WIDTH)
    row[0] = abs(row[0])
    m = state_message(2, 0, 0.0, 0, "tracking", row, 0.0, (), False)
    pairs = row[laws.MAT_BLOCK].view(complex).reshape(len(laws.MATRICES), 2)
    for name, P in zip(laws.MATRICES, pairs, strict=True):
        assert np.allclose(np.reshape(getattr(m, name), (2, 2)), geometry.real_mat(P), atol=1e-15, rtol=0), name
        assert np.allclose(geometry.mat(np.reshape(getattr(m, name), (2, 2))), P, atol=1e-15, rtol=0), name
    assert np.array_equal(row_from_state(m)[laws.MAT_BLOCK].view(complex).reshape(-1, 2), geometry.mat(
        np.array([np.reshape(getattr(m, name), (2, 2)) for name in laws.MATRICES])))
    assert (m.c_hat, m.z_hat, m.z_hat_dot, m.e_hat) == tuple(tuple(row[laws.VEC_BLOCK][2 * i:2 * i + 2]) for i in range(4))


def test_the_reference_row_off_the_wire_is_pack_reference():
    """ReferenceState → row (row_from_reference) against the simulator's own rows, for a turning,
    reshaping reference (every field nonzero)."""
    spec = ReferenceSpec((1.0, -2.0), 0.3, Signal.from_text("0.5 + 0.1*sin(t)"), Signal.from_text("0.2*cos(t)"),
                         tuple(Signal.from_text(x) for x in ("1 + 0.1*t", "0.2", "-0.3*sin(t)", "0.9")))
    ref = reference_on_grid(spec, np.linspace(0.0, 5.0, 11))
    rows = pack_reference(ref)
    for i in (0, 3, 10):
        got = row_from_reference(reference_message(ref, i, i, float(ref.t[i]), i, 0.0))
        assert np.allclose(got, rows[i], atol=1e-14, rtol=0), i
    assert np.count_nonzero(rows[3]) >= 20


def test_range_filter_has_hysteresis():
    t = NeighbourTable(1, r_in_m=5.0, r_out_m=8.0, max_neighbours=2)
    assert [r.id for r in t.select((rel(2, 6.0),), 0)] == []  # beyond r_in: does not join
    assert [r.id for r in t.select((rel(2, 4.0),), 1)] == [2]  # joins inside r_in
    assert [r.id for r in t.select((rel(2, 7.0),), 2)] == [2]  # stays until r_out
    assert [r.id for r in t.select((rel(2, 8.5),), 3)] == []  # leaves beyond r_out
    got = t.select((rel(2, 1.0), rel(3, 3.0), rel(4, 2.0)), 4)
    assert [r.id for r in got] == [2, 4]  # the max_neighbours nearest, nearest first


def test_range_filter_without_hysteresis_joins_below_and_leaves_at_the_one_radius():
    """r_in_m == r_out_m (issue 12): a neighbour is in range exactly while its range is below the radius."""
    t = NeighbourTable(1, r_in_m=5.0, r_out_m=5.0, max_neighbours=2)
    assert [r.id for r in t.select((rel(2, 4.9),), 0)] == [2]
    assert [r.id for r in t.select((rel(2, 5.0),), 1)] == []  # at the radius: out (distance < r_in to join)
    assert [r.id for r in t.select((rel(2, 4.99),), 2)] == [2]
    assert [r.id for r in t.select((rel(2, 5.01),), 3)] == []  # no hysteresis band to stay in


def test_switching_filter_keeps_sensing_order_and_skips_self():
    t = NeighbourTable(2)
    assert [r.id for r in t.select((rel(5, 1.0), rel(2, 0.0), rel(3, 9.0)), 0)] == [5, 3]


def test_lockstep_use_prefers_the_step_and_drops_stale_data():
    t = NeighbourTable(1, stale_s=0.5)
    for step in (3, 4, 5):
        t.update(state(2, step, step), now_s=0.0)
    assert t.use(2, 4, 0.01, 0.0).message.step == 4
    assert t.use(2, 9, 0.01, 0.0).message.step == 5  # latest before the step, still fresh
    assert t.use(2, 5 + 51, 0.01, 0.0) is None  # 0.51 s old in simulated time
    t.set_alive(2, False)
    assert not t.alive(2)
    t.set_alive(2, True)
    assert t.use(2, 5, 0.01, 0.0) is None  # a restarted process: its old data is dropped


def test_lockstep_entries_stay_sorted_by_step_and_one_per_step_whatever_the_arrival_order():
    """In order (the usual case, appended), out of order, a step again (its later seq replaces it), and
    more than KEEP_STEPS: the entries are the last KEEP_STEPS steps, sorted, one each."""
    from swarm.agent.table import KEEP_STEPS

    t = NeighbourTable(1, stale_s=10.0)
    for step, seq in [(1, 1), (2, 2), (4, 4), (3, 3), (2, 9), (6, 6), (6, 7), (5, 5)]:
        t.update(state(2, step, seq), now_s=0.0)
    entries = t.nbrs[2].entries
    assert [(e.message.step, e.message.seq) for e in entries] == [(1, 1), (2, 9), (3, 3), (4, 4), (5, 5), (6, 7)][-KEEP_STEPS:]
    for step, seq in [(s, s) for s in range(7, 7 + KEEP_STEPS)] + [(8, 99)]:
        t.update(state(2, step, seq), now_s=0.0)
    entries = t.nbrs[2].entries
    assert [e.message.step for e in entries] == list(range(7, 7 + KEEP_STEPS))
    assert [e.message.seq for e in entries if e.message.step == 8] == [99]


def test_realtime_use_drops_data_by_arrival_age():
    t = NeighbourTable(1, stale_s=0.5)
    t.update(state(2, -1, 0), now_s=10.0)
    assert t.use(2, -1, 0.01, 10.4) is not None
    assert t.use(2, -1, 0.01, 10.6) is None


@pytest.mark.parametrize(("scale", "matrix", "over", "match"), [
    (None, None, 1.0, "exactly one"), (2.0, "1,0,0,1", 1.0, "exactly one"), (math.nan, None, 1.0, "finite"),
    (2.0, None, 0.0, "--over"), (2.0, None, math.inf, "--over"), (None, "1,2,2,4", 1.0, "singular"),
    (None, "1,2,3", 1.0, "four numbers"), (None, "1,nan,0,1", 1.0, "finite"), (1e5, None, 1.0, "1e4"),
])
def test_check_reshape_rejects_bad_input(scale, matrix, over, match):
    with pytest.raises(ConfigError, match=match):
        check_reshape(scale, matrix, over)


def test_check_reshape_targets():
    assert check_reshape(1.5, None, 2.0) == (1.5, 0.0, 0.0, 1.5)
    assert check_reshape(None, "1,0.5,0,2", 2.0) == (1.0, 0.5, 0.0, 2.0)
