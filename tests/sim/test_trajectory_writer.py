"""trajectories.npz written while the run is analysed (swarm.run.TrajectoryWriter, what `swarm sim`
uses): the same arrays as the plain writer; a failed run leaves no partial file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sim_helpers import load

from swarm.run import TrajectoryWriter, simulate, write_run_dir


def test_the_overlapped_file_has_the_plain_files_arrays(tmp_path: Path) -> None:
    sc = load("sim6_ordered_rotating.toml")
    writer = TrajectoryWriter(tmp_path / "a" / "trajectories.npz")
    res = simulate(sc, seeds=[0, 3, 4], duration_s=5.0, engine="compiled", workers=1, on_record=writer.start)
    write_run_dir(tmp_path / "a", res, "", [], plots=False, trajectories=writer)
    write_run_dir(tmp_path / "b", res, "", [], plots=False)
    a, b = np.load(tmp_path / "a" / "trajectories.npz"), np.load(tmp_path / "b" / "trajectories.npz")
    assert sorted(a.files) == sorted(b.files) and {"r", "targets", "error", "seeds"} <= set(a.files)
    for name in b.files:
        assert a[name].dtype == b[name].dtype and np.array_equal(a[name], b[name]), name
    assert a["r"].shape[1] == 3


def test_a_failed_run_leaves_no_partial_file(tmp_path: Path) -> None:
    sc = load("sim1_natural_tracking.toml")
    writer = TrajectoryWriter(tmp_path / "trajectories.npz")

    def start_then_fail(rec, seeds):
        writer.start(rec, seeds)
        raise RuntimeError("analysis failed")

    with pytest.raises(RuntimeError, match="analysis failed"):
        simulate(sc, duration_s=1.0, workers=1, on_record=start_then_fail)
    assert (tmp_path / "trajectories.npz").exists()  # being written
    writer.abort()
    assert not (tmp_path / "trajectories.npz").exists()
    TrajectoryWriter(tmp_path / "never_started.npz").abort()  # nothing to stop
    assert not (tmp_path / "never_started.npz").exists()
