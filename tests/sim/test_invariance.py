"""Frame invariance (the agents' frame orientations O_k must not change world trajectories) and the
distributed Jacobi discretisation against the exact joint solve (THESIS-NOTES: O(dt) residual)."""

from __future__ import annotations

import numpy as np
import pytest
from sim_helpers import load

from swarm.run import simulate


@pytest.mark.parametrize("name", ["sim1_natural_tracking.toml", "sim6_ordered_rotating.toml"], ids=["sim1", "sim6-rotating"])
def test_frames_do_not_change_world_trajectories(name: str) -> None:
    sc = load(name)
    aligned = simulate(sc, duration_s=60.0, frames="aligned")
    rand = simulate(sc, duration_s=60.0, frames="random")
    assert np.all(aligned.setup.initial.O == 0.0)
    assert np.ptp(rand.setup.initial.O) > 0.5  # the random frames really differ from each other
    dr = float(np.abs(aligned.record.r - rand.record.r).max())
    moved = float(np.abs(aligned.record.r[-1] - aligned.record.r[0]).max())
    print(f"{name}: max |Δr| between aligned and random frames over 60 s = {dr:.3e} m (agents moved {moved:.1f} m)")
    assert moved > 1.0
    assert dr < 1e-6


@pytest.mark.slow
def test_distributed_jacobi_matches_exact_solve() -> None:
    sc = load("sim1_natural_tracking.toml")
    dist = simulate(sc, discretisation="distributed")
    exact = simulate(sc, discretisation="exact")
    assert exact.setup.discretisation == "exact" and dist.setup.discretisation == "distributed"
    for res in (dist, exact):
        s = res.summaries[0]
        assert s["settle_time_0p1_s"] is not None and s["settle_time_0p1_s"] < res.setup.duration
        assert s["bounds_respected"] is True
    end_gap = float(np.sqrt(((dist.record.r[-1] - exact.record.r[-1]) ** 2).sum(-1)).max())
    worst_gap = float(np.sqrt(((dist.record.r - exact.record.r) ** 2).sum(-1)).max())
    print(
        f"sim1 200 s: distributed settles {dist.summaries[0]['settle_time_0p1_s']} s (wall {dist.wall_time_s:.1f} s), "
        f"exact {exact.summaries[0]['settle_time_0p1_s']} s (wall {exact.wall_time_s:.1f} s); "
        f"end gap {end_gap:.3e} m, largest transient gap {worst_gap:.3f} m"
    )
    assert end_gap < 5e-3
