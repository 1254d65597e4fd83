"""The ahead-of-time kernel (swarm/compiled/aot.py): built once here (numba's pycc, ~1 min of CPU), it
gives the JIT's records bit for bit on every kind of run, loads without numba, and stands only for
the sources it was built from."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sim_helpers import CONFIGS, ROOT, load

from swarm.compiled import aot
from swarm.config import build_setup
from swarm.sim import kernel
from swarm.sim.simulator import SimRecord, Simulator

NOISE = ("sensing.noise_pos_m=0.05", "sensing.noise_angle_rad=0.02")


@pytest.fixture(autouse=True)
def aot_enabled(monkeypatch) -> None:
    monkeypatch.delenv("SWARM_AOT", raising=False)
    monkeypatch.setattr(aot, "_loaded", {})


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("aot")
    path = aot.build("sim", folder)
    assert path.exists() and path.parent == folder
    return folder


def records_equal(a: SimRecord, b: SimRecord) -> None:
    for f in dataclasses.fields(SimRecord):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert np.array_equal(x, y), f.name
        else:
            assert x == y, f.name


@pytest.mark.parametrize(("name", "overrides", "duration"), [
    ("sim1_natural_tracking.toml", (), 20.0),
    ("rovers5.toml", (), 20.0),
    ("sim6_ordered_rotating.toml", NOISE, 20.0),
    ("sim8_integrator_baseline.toml", (), 20.0),
    ("sim1_natural_tracking.toml", ("discretisation='exact'",), 2.0),
    ("sim6_ordered_rotating.toml", ("discretisation='exact'",), 2.0),
])  # fmt: skip
def test_ahead_of_time_equals_jit_bit_for_bit(built: Path, name: str, overrides: tuple[str, ...], duration: float) -> None:
    mod = aot.load("sim", built)
    assert mod is not None and not hasattr(mod.run_block, "py_func")
    setup, _ = build_setup(load(name, overrides), seeds=[0, 1], duration_s=duration, engine="compiled")
    jit = Simulator(setup)
    jit.kernel = kernel
    ahead = Simulator(setup)
    ahead.kernel = mod
    records_equal(ahead.run(), jit.run())


def test_a_process_with_the_module_never_imports_numba(built: Path, tmp_path: Path) -> None:
    code = (
        "import sys, json\n"
        "from swarm.config import load_scenario\n"
        "from swarm.run import simulate\n"
        f"res = simulate(load_scenario({str(CONFIGS / 'sim1_natural_tracking.toml')!r}), duration_s=5.0)\n"
        "print(json.dumps({'kernel': res.summaries[0]['kernel'], 'numba': 'numba' in sys.modules, 'err': res.summaries[0]['final_error_m']}))\n"
    )
    env = {**os.environ, "SWARM_AOT_DIR": str(built), "SWARM_AOT_BUILD": "0", "SWARM_AOT": "1"}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr
    got = json.loads(done.stdout)
    assert got == {"kernel": "aot", "numba": False, "err": got["err"]} and got["err"] > 0.0
    env["SWARM_AOT"] = "0"  # disabled: the JIT
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr
    jit = json.loads(done.stdout)
    assert jit["kernel"] == "jit" and jit["numba"] and jit["err"] == got["err"]


def test_the_digest_follows_the_kernels_sources(tmp_path: Path, monkeypatch) -> None:
    copy = tmp_path / "swarm"
    shutil.copytree(aot.PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(aot, "PACKAGE", copy)
    before = aot.source_digest()
    (copy / "cli" / "sim.py").write_text((copy / "cli" / "sim.py").read_text() + "\n# not inlined by the kernel\n")
    assert aot.source_digest() == before
    for source in ("compiled/laws.py", "core/order.py", "sim/kernel.py"):
        f = copy / source
        text = f.read_text()
        f.write_text(text + "\n# changed\n")
        assert aot.source_digest() != before, source
        f.write_text(text)
        assert aot.source_digest() == before


def test_a_missing_or_broken_module_is_a_miss(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(aot, "_loaded", {})
    assert aot.load("sim", tmp_path) is None
    aot.module_path("sim", folder=tmp_path).write_bytes(b"not an ELF file")
    monkeypatch.setattr(aot, "_loaded", {})
    assert aot.load("sim", tmp_path) is None
    monkeypatch.setenv("SWARM_AOT", "0")
    monkeypatch.setattr(aot, "_loaded", {})
    assert aot.load("sim", tmp_path) is None


def test_background_builds_are_refused_when_disabled_or_running(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("SWARM_AOT_DIR", str(tmp_path))
    monkeypatch.setenv("SWARM_AOT_BUILD", "0")
    assert aot.build_in_background("sim") is None
    monkeypatch.setenv("SWARM_AOT_BUILD", "1")
    lock = aot._lock_path("sim")
    lock.write_text(str(os.getpid()))  # a live builder
    assert not aot._stale(lock)
    assert aot.build_in_background("sim") is None
    (tmp_path / (aot.module_name("sim") + ".failed")).write_text("no compiler\n")
    lock.unlink()
    assert aot.build_in_background("sim") is None  # these sources failed before: not retried
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock.write_text(str(dead.pid))
    assert aot._stale(lock)
