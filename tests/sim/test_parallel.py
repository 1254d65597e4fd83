"""Seed sweeps split over processes (swarm/sim/parallel.py): the merged record is the batch run in one
process, bit for bit, on both engines, tracking and rotating, switching and range graphs; a worker's
error reaches the caller; the CLI flag."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sim_helpers import CONFIGS, ROOT, load
from test_kernel import crowd

from swarm.config import build_setup
from swarm.sim import parallel
from swarm.sim.simulator import SimRecord, Simulator

pytestmark = pytest.mark.skipif(not parallel.can_fork(), reason="needs the fork start method")


def assert_identical(a: SimRecord, b: SimRecord) -> None:
    for f in dataclasses.fields(SimRecord):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.shape == y.shape and x.dtype == y.dtype, f.name
            assert np.array_equal(x, y, equal_nan=True), f"{f.name} differs"
        else:
            assert x == y, f.name


SAFETY_ON = ("safety.enabled=true", "safety.radius_m=0.4")
CASES = [
    ("sim1_natural_tracking.toml", (), "compiled", 4.0, [0, 1, 2, 7, 9]),
    ("sim1_natural_tracking.toml", (), "numpy", 1.0, [3, 4, 5]),
    ("sim6_ordered_rotating.toml", (), "numpy", 1.0, [0, 1, 2]),  # random flow splits and weight resets per seed
    ("sim6_ordered_rotating.toml", (), "compiled", 4.0, [0, 1, 2, 5]),  # the same on the compiled kernel
    ("sim1_natural_tracking.toml", SAFETY_ON, "compiled", 15.0, [0, 1, 3]),  # the collision filter: counts, closest pairs
]


@pytest.mark.parametrize(("name", "overrides", "engine", "duration", "seeds"), CASES,
                         ids=[f"{c[0]}-{c[2]}{'-safety' if c[1] else ''}" for c in CASES])
def test_split_equals_one_batch(name: str, overrides: tuple[str, ...], engine: str, duration: float, seeds: list[int]) -> None:
    setup, _ = build_setup(load(name, overrides), seeds=seeds, duration_s=duration, engine=engine)
    whole = Simulator(setup).run()
    for workers in (2, 3):
        split, used = parallel.run_batch(setup, workers)
        assert used == workers
        assert_identical(split, whole)
    assert whole.r.shape[1] == len(seeds) and not np.array_equal(whole.r[:, 0], whole.r[:, 1])
    if setup.safety.enabled:
        assert whole.safety_counts.shape == (len(seeds), 4) and whole.safety_counts[:, 1].sum() > 0


def test_split_range_graph_equals_one_batch() -> None:
    setup, _ = build_setup(crowd(duration_s=2.0), seeds=[2, 9, 4], engine="compiled")
    whole = Simulator(setup).run()
    split, used = parallel.run_batch(setup, 2)
    assert used == 2
    assert_identical(split, whole)


def test_auto_splits_only_what_is_worth_it() -> None:
    sc = load("sim1_natural_tracking.toml")
    short, _ = build_setup(sc, seeds=[0, 1], duration_s=1.0, engine="compiled")
    assert parallel.plan_workers(short, "auto", "compiled") == 1
    one, _ = build_setup(sc, seeds=[0], engine="compiled")
    assert parallel.plan_workers(one, "auto", "compiled") == 1
    sweep, _ = build_setup(sc, seeds=list(range(50)), engine="compiled")
    assert parallel.plan_workers(sweep, "auto", "compiled") == min(parallel.available_cores(), 50)
    assert parallel.plan_workers(sweep, 8, "compiled") == 8
    assert parallel.plan_workers(short, 8, "compiled") == 2  # at most one process per seed
    with pytest.raises(ValueError):
        parallel.plan_workers(sweep, 0, "compiled")


class _FailsOnSeed7(Simulator):
    def run(self, progress=None):
        if 7 in self.setup.seeds:
            raise RuntimeError("seed 7 broke in its worker")
        return super().run(progress)


def test_a_workers_error_reaches_the_caller(monkeypatch) -> None:
    setup, _ = build_setup(load("sim1_natural_tracking.toml"), seeds=[0, 7], duration_s=0.5, engine="compiled")
    monkeypatch.setattr(parallel, "Simulator", _FailsOnSeed7)  # the forked worker inherits the patch
    with pytest.raises(RuntimeError, match="seed 7 broke in its worker"):
        parallel.run_batch(setup, 2)


def test_a_worker_that_dies_is_reported(monkeypatch) -> None:
    class Dies(Simulator):
        def run(self, progress=None):
            if 7 in self.setup.seeds:
                os._exit(9)
            return super().run(progress)

    setup, _ = build_setup(load("sim1_natural_tracking.toml"), seeds=[0, 7], duration_s=0.5, engine="compiled")
    monkeypatch.setattr(parallel, "Simulator", Dies)
    with pytest.raises(Exception, match="exit code 9"):
        parallel.run_batch(setup, 2)


def test_merge_needs_a_rule_for_every_field() -> None:
    known = set(parallel.PER_SEED_T + parallel.PER_SEED + parallel.SHARED + parallel.SUMMED)
    assert {f.name for f in dataclasses.fields(SimRecord)} <= known


def test_cli_workers(tmp_path: Path) -> None:
    entry = Path(sys.executable).parent / "swarm"
    cmd = [str(entry)] if entry.exists() else [sys.executable, "-m", "swarm"]
    per_seed = {}
    for workers in ("1", "2"):
        proc = subprocess.run([*cmd, "sim", str(CONFIGS / "sim1_natural_tracking.toml"), "--seeds", "0:4", "--duration", "20", "--workers",
                               workers, "--no-plots", "--json", "--out", str(tmp_path / workers)], capture_output=True, text=True, cwd=ROOT,
                              timeout=300)
        assert proc.returncode == 0, proc.stderr
        summary = json.loads(proc.stdout)
        assert summary["processes"] == int(workers)
        per_seed[workers] = summary["per_seed"]
    assert per_seed["1"] == per_seed["2"]
    bad = subprocess.run([*cmd, "sim", str(CONFIGS / "sim1_natural_tracking.toml"), "--workers", "0"], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert bad.returncode == 2 and "--workers" in bad.stderr
