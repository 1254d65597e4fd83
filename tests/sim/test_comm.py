"""Communication delay and loss in ``swarm sim`` (``[sim.comm]``, swarm.sim.comm): off by default and
bit for bit the undelayed run at zero delay; a delay makes the neighbour data it uses that much older,
loss loses that share of it, the draws are the seed's; bad tables exit with the field named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarm.config import build_setup, load_scenario_with
from swarm.errors import ConfigError
from swarm.run import simulate

ROOT = Path(__file__).resolve().parents[2]
SIM1 = str(ROOT / "configs" / "sim1_natural_tracking.toml")
SHORT = ["duration_s=8", 'engine="numpy"']


def run(*overrides: str):
    sc, _ = load_scenario_with(SIM1, [*SHORT, *overrides])
    return simulate(sc, workers=1)


def same_record(a, b) -> None:
    for name in ("r", "psi", "v", "omega", "holding", "clamped", "n_neighbours"):
        assert np.array_equal(getattr(a.record, name), getattr(b.record, name)), name


def test_zero_delay_through_the_delayed_path_is_the_undelayed_run_bit_for_bit() -> None:
    plain = run()
    assert plain.record.comm_age_ticks.shape == (0, 0) and "comm" not in plain.summaries[0]
    through = run("sim.comm.on=true")  # every stream through the delivery model, with no delay, jitter or loss
    same_record(plain, through)
    comm = through.summaries[0]["comm"]
    assert comm["uses"] > 1000 and comm["age_at_use_max_s"] == pytest.approx(0.01)  # one period: as published
    same_record(plain, run("sim.comm.on=true", 'runtime.delay.observer="matched"'))  # nothing to match at one period
    same_record(plain, run("sim.comm.on=true", 'runtime.delay.late="rate"'))  # no row is late: either way the rates as published


def test_a_delay_makes_the_neighbour_data_that_much_older_and_changes_the_run() -> None:
    plain = run()
    late = run("sim.comm.delay_s=0.2")
    comm = late.summaries[0]["comm"]
    assert comm["age_at_use_p50_s"] == pytest.approx(0.2) and comm["age_at_use_max_s"] == pytest.approx(0.2)
    assert comm["states_lost"] == 0
    assert not np.array_equal(plain.record.r, late.record.r)
    jittered = run("sim.comm.delay_s=0.2", "sim.comm.jitter_s=0.04")
    c = jittered.summaries[0]["comm"]
    assert 0.17 <= c["age_at_use_p50_s"] <= 0.22 and c["age_at_use_max_s"] <= 0.24 + 1e-9


def test_late_rows_take_the_published_feedforward() -> None:
    rate = run("sim.comm.delay_s=0.2")  # the default: late = "rate"
    ff = run("sim.comm.delay_s=0.2", 'runtime.delay.late="feedforward"')
    assert ff.summaries[0]["comm"]["age_at_use_p50_s"] == pytest.approx(0.2)  # as old, used otherwise
    assert not np.array_equal(rate.record.r, ff.record.r)


def test_loss_loses_its_share_and_the_draws_are_the_seeds() -> None:
    a = run("sim.comm.delay_s=0.1", "sim.comm.loss=0.2")
    c = a.summaries[0]["comm"]
    sent, lost = c["states_sent"], c["states_lost"]
    p = lost / sent
    assert sent > 5000 and abs(p - 0.2) < 4.5 * np.sqrt(0.2 * 0.8 / sent), (sent, lost)
    # lost data is older at use: the newest that did arrive
    assert c["age_at_use_max_s"] > 0.1 + 0.01
    same_record(a, run("sim.comm.delay_s=0.1", "sim.comm.loss=0.2"))
    b = run("sim.comm.delay_s=0.1", "sim.comm.loss=0.2", "seed=2")
    assert b.summaries[0]["comm"]["states_lost"] != lost


def test_state_loss_is_the_states_own_and_loss_the_other_streams() -> None:
    a = run("sim.comm.delay_s=0.1", "sim.comm.loss=0.2", "sim.comm.state_loss=0.36")  # 20% on each of two crossings
    c = a.summaries[0]["comm"]
    sent, lost = c["states_sent"], c["states_lost"]
    assert sent > 5000 and abs(lost / sent - 0.36) < 4.5 * np.sqrt(0.36 * 0.64 / sent), (sent, lost)
    assert c["settings"]["state_loss"] == 0.36
    # the other streams keep ``loss``: only the states' draws changed, so the run differs from one with 36% everywhere
    assert not np.array_equal(a.record.r, run("sim.comm.delay_s=0.1", "sim.comm.loss=0.36").record.r)
    b = run("sim.comm.delay_s=0.1", "sim.comm.state_loss=0.36")  # on by itself
    assert b.summaries[0]["comm"]["states_lost"] == lost  # the same draws: the loss of each state does not depend on the others'


def test_sensing_and_command_delays_delay_the_vehicle() -> None:
    plain = run()
    late = run("sim.comm.command_delay_s=0.1")
    # a command reaches its vehicle 10 ticks late: the vehicles stand still for the first 0.1 s
    r0 = plain.record.r[0]
    assert np.array_equal(late.record.r[1], r0) and not np.array_equal(plain.record.r[1], r0)
    assert not np.array_equal(run("sim.comm.sensing_delay_s=0.1").record.r, plain.record.r)


def test_the_tree_through_the_delayed_path_counts_hops_from_the_delivered_states() -> None:
    """``[graph] consensus = "tree"`` (swarm.core.tree): through the delivery model with no delay it is
    the undelayed tree run bit for bit (the hop counts travel with the states), and it is not the graph's."""
    tree = run('graph.consensus="tree"')
    assert not np.array_equal(tree.record.r, run().record.r)
    same_record(tree, run('graph.consensus="tree"', "sim.comm.on=true"))
    late = run('graph.consensus="tree"', "sim.comm.delay_s=0.2")
    assert not np.array_equal(tree.record.r, late.record.r)


@pytest.mark.parametrize(("overrides", "field"), [
    (['graph.consensus="tree"', 'engine="compiled"'], "$.graph.consensus"),
    (['graph.consensus="tree"', 'discretisation="exact"'], "$.graph.consensus"),
    (['graph.consensus="all"'], "$.graph.consensus"),
    (["sim.comm.loss=1.0"], "$.sim.comm.loss"),
    (["sim.comm.state_loss=-0.1"], "$.sim.comm.state_loss"),
    (["sim.comm.delay_s=-0.1"], "$.sim.comm.delay_s"),
    (["sim.comm.delay=0.1"], "$.sim.comm"),
    (["sim.comm.delay_s=0.1", 'engine="compiled"'], "$.sim.comm"),
    (["sim.comm.delay_s=0.1", 'discretisation="exact"'], "$.sim.comm"),
    (["sim.comm.delay_s=0.1", 'runtime.delay.observer="later"'], "$.runtime.delay.observer"),
])
def test_bad_tables_name_the_field(overrides, field) -> None:
    with pytest.raises(ConfigError) as exc:
        sc, _ = load_scenario_with(SIM1, overrides)
        setup, _ = build_setup(sc)
        from swarm.sim.simulator import resolve_engine

        resolve_engine(setup)
    assert exc.value.field == field, str(exc.value)
