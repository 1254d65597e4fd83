"""`swarm run --clock realtime`: Sim I for 60 s of wall-clock time converges towards the formation."""

from __future__ import annotations

import numpy as np
import pytest
from process_helpers import CONFIGS, run_ok, summary, swarm, trajectories

pytestmark = pytest.mark.processes


def test_realtime_sim1_converges_and_respects_bounds(tmp_path):
    out = tmp_path / "rt"
    run_ok(swarm("run", str(CONFIGS / "sim1_natural_tracking.toml"), "--clock", "realtime", "--duration", "60",
                 "--out", str(out), "--json"), 180)
    s, z = summary(out), trajectories(out)
    e, t = z["error"][:, 0], z["t"]
    assert t[-1] - t[0] >= 55.0
    first, last = e[t < t[0] + 5.0].mean(), e[t > t[-1] - 5.0].mean()
    assert last < 0.75 * first, (first, last)  # the simulator goes 14.7 m → 7.0 m over the same 60 s
    assert np.all(np.isfinite(z["v"])) and np.all(np.isfinite(z["omega"]))
    assert s["bounds_respected"]
    for k, a in s["messages"]["per_agent"].items():
        assert a["ticks"] >= 0.9 * 20 * 55, (k, a["ticks"])  # 20 Hz
        assert a["tick_dt_p99_ms"] < 100.0, (k, a)  # 50 ms nominal
        assert a["age_at_use_p99_ms"] < 300.0, (k, a)  # 50 ms nominal; the machine is shared (p99 measured 106-178 ms)
        assert a["missed_ticks"] <= 0.05 * a["ticks"], (k, a)
    assert not s["messages"]["total"]["rejects"]


def test_realtime_crossing_keeps_the_bodies_apart(tmp_path):
    """Eight rovers crossing through the centre in real time (20 Hz agents hosted in one process, whose
    real-time rounds run the batched numpy filter; sensing up to a period old): the world, which
    measures every physics step, never sees two centres closer than 2R."""
    out = tmp_path / "rt"
    run_ok(swarm("run", str(CONFIGS / "crossing.toml"), "--clock", "realtime", "--duration", "40", "--hosts", "1",
                 "--out", str(out), "--json"), 240)
    s = summary(out)
    g = s["safety"]
    assert g["enabled"] and g["min_pair_source"].startswith("every physics step of the world")
    assert g["min_pair_distance_m"] is not None and g["min_pair_distance_m"] >= g["safety_distance_m"], g
    assert g["changed_steps"] > 100, g  # they did meet: the filter changed commands
    assert s["bounds_respected"]
    # the same start without the filter drives them through each other (tests/sim/test_safety_runs.py)
