"""The ``swarm sim`` command, run as a real subprocess: run directory, --json, exit status 2 on bad
config, sweeps and seeds."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
SIM1 = str(CONFIGS / "sim1_natural_tracking.toml")
_ENTRY = Path(sys.executable).parent / "swarm"
SWARM = [str(_ENTRY)] if _ENTRY.exists() else [sys.executable, "-m", "swarm.cli"]

SUMMARY_KEYS = {
    "scenario", "mode", "duration_s", "dt_s", "agents", "settle_time_0p5_s", "settle_time_0p1_s", "final_error_m",
    "max_abs_v_m_s", "max_abs_omega_rad_s", "v_bounds", "omega_bounds", "bounds_respected", "order", "order_correct",
    "wall_time_s",
}  # fmt: skip


def swarm(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([*SWARM, *args], capture_output=True, text=True, cwd=ROOT, timeout=300)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def sim1_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess]:
    out = tmp_path_factory.mktemp("sim1")
    return out, swarm("sim", SIM1, "--duration", "20", "--out", str(out), "--json")


def test_sim_writes_the_run_directory(sim1_run) -> None:
    out, _ = sim1_run
    for name in ("config.toml", "config.resolved.json", "trajectories.npz", "summary.json"):
        assert (out / name).is_file(), name
    for png in ("trajectories.png", "error.png", "inputs.png", "neighbours.png"):
        assert (out / png).stat().st_size > 1000, png
    assert not (out / "phases.png").exists()  # tracking runs have no phase plot
    assert (out / "config.toml").read_text() == Path(SIM1).read_text()
    resolved = json.loads((out / "config.resolved.json").read_text())
    assert resolved["duration_s"] == 20.0
    assert resolved["scenario"]["limits"]["v_max_m_s"] == 2.0
    assert "derived" in resolved
    with np.load(out / "trajectories.npz") as z:
        t, r = z["t"], z["r"]
    assert t[-1] == pytest.approx(20.0)
    assert r.shape == (t.size, 1, 5, 2)


def test_summary_fields(sim1_run) -> None:
    out, _ = sim1_run
    s = json.loads((out / "summary.json").read_text())
    missing = SUMMARY_KEYS - s.keys()
    assert not missing, missing
    assert s["scenario"] == "sim1" and s["mode"] == "tracking"
    assert s["duration_s"] == 20.0 and s["dt_s"] == 0.01 and s["agents"] == 5
    assert s["bounds_respected"] is True
    assert s["v_bounds"] == [-2.0, 2.0] and s["omega_bounds"] == [-2.0, 2.0]
    assert s["max_abs_v_m_s"] <= 2.0 + 1e-9 and s["max_abs_omega_rad_s"] <= 2.0 + 1e-9
    assert s["final_error_m"] > 0.1  # 20 s is far from settled (Sim I settles after ~130 s)
    assert s["settle_time_0p1_s"] is None
    assert s["order"] is None and s["order_correct"] is None  # tracking: no order
    assert s["wall_time_s"] > 0


def test_json_prints_the_same_summary(sim1_run) -> None:
    out, proc = sim1_run
    printed = json.loads(proc.stdout)
    assert printed == json.loads((out / "summary.json").read_text())


def test_rotating_run_writes_phases_plot(tmp_path: Path) -> None:
    swarm("sim", str(CONFIGS / "sim6_ordered_rotating.toml"), "--duration", "10", "--out", str(tmp_path))
    assert (tmp_path / "phases.png").stat().st_size > 1000
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["mode"] == "rotating" and s["order"] is not None and isinstance(s["order_correct"], bool)


def test_bad_config_exits_2_with_field_path(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(Path(SIM1).read_text().replace("v_max_m_s = 2.0", 'v_max_m_s = "fast"'))
    proc = swarm("sim", str(bad), "--out", str(tmp_path / "run"), check=False)
    assert proc.returncode == 2
    assert "$.limits.v_max_m_s" in proc.stderr
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    assert not (tmp_path / "run").exists()


def test_bad_override_exits_2(tmp_path: Path) -> None:
    proc = swarm("sim", SIM1, "--set", "limits.v_max_m_s=0.7", "--out", str(tmp_path), check=False)
    assert proc.returncode == 2
    assert "Assumption 3.5" in proc.stderr and "$.limits.v_max_m_s" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_missing_file_exits_2(tmp_path: Path) -> None:
    proc = swarm("sim", str(tmp_path / "nope.toml"), check=False)
    assert proc.returncode == 2 and "cannot read scenario file" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_sweep_writes_aggregate_summary(tmp_path: Path) -> None:
    swarm("sim", SIM1, "--duration", "10", "--sweep", "4", "--seed", "11", "--no-plots", "--out", str(tmp_path))
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["seeds"] == [11, 12, 13, 14]
    assert [p["seed"] for p in s["per_seed"]] == [11, 12, 13, 14]
    assert s["final_error_m"] == max(p["final_error_m"] for p in s["per_seed"])
    assert "converged_0p1" in s
    assert not list(tmp_path.glob("*.png"))
    with np.load(tmp_path / "trajectories.npz") as z:
        assert z["r"].shape[1] == 4


def _trajectories(tmp: Path, *args: str) -> np.ndarray:
    out = tmp / "_".join(args).replace("-", "")
    swarm("sim", SIM1, "--duration", "5", "--no-plots", "--out", str(out), *args)
    with np.load(out / "trajectories.npz") as z:
        return z["r"].copy(), z["psi"].copy()


def test_seed_changes_draws_and_reproduces(tmp_path: Path) -> None:
    r_a, psi_a = _trajectories(tmp_path, "--seed", "21")
    r_b, psi_b = _trajectories(tmp_path / "again", "--seed", "21")
    r_c, psi_c = _trajectories(tmp_path, "--seed", "22")
    assert np.array_equal(r_a, r_b) and np.array_equal(psi_a, psi_b)  # bit-identical
    assert not np.array_equal(psi_a[0], psi_c[0])  # headings are drawn from the seed
    assert np.abs(r_a - r_c).max() > 1e-3  # and so the trajectories differ
    assert np.array_equal(r_a[0], r_c[0])  # while the file's own initial positions are kept


# ---- issue 12: bad numbers are exit status 2 naming the field or option, never a traceback ----


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--duration", "inf"], "--duration"),
        (["--duration", "nan"], "--duration"),
        (["--duration", "-1"], "--duration"),
        (["--seed", "-5"], "--seed"),
        (["--seeds", "1,-5"], "--seed"),
        (["--seeds=-3:-1"], "--seed"),
        (["--sweep", "-2"], "--sweep"),
        (["--sweep", "0"], "--sweep"),
        (["--set", 'reference.v0="sqrt(-1)"'], "$.reference.v0"),
        (["--set", "duration_s=inf"], "$.duration_s"),
        (["--set", "gains.alpha1=inf"], "$.gains.alpha1"),
        (["--set", "seed=-5"], "$.seed"),
        (["--set", "initial.v_hat_range_m_s=[nan, 1]"], "$.initial.v_hat_range_m_s[0]"),
        (["--set", "sensing.noise_pos_m=inf"], "$.sensing.noise_pos_m"),
    ],
)
def test_sim_bad_numbers_exit_2_naming_the_field(tmp_path: Path, capsys, args: list[str], named: str) -> None:
    from swarm.cli import main

    out = tmp_path / "run"
    assert main(["sim", SIM1, "--out", str(out), "--no-plots", *args]) == 2
    err = capsys.readouterr().err
    assert "error: " in err and f"(at {named}" in err and "Traceback" not in err
    assert not out.exists()  # refused before anything ran


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--set", 'reference.v0="sqrt(-1)"'], "$.reference.v0"),
        (["--set", "gains.alpha1=inf"], "$.gains.alpha1"),
        (["--seed", "-5"], "--seed"),
        (["--set", "runtime.delay.max_age_s=-1"], "$.runtime.delay.max_age_s"),
    ],
)
def test_run_bad_numbers_exit_2_before_any_process_starts(tmp_path: Path, capsys, args: list[str], named: str) -> None:
    from swarm.cli import main

    out = tmp_path / "run"
    assert main(["run", SIM1, "--out", str(out), *args]) == 2
    assert f"(at {named})" in capsys.readouterr().err
    assert not out.exists()


# ---- issue 17: the recording's verbs, from a `swarm sim --mcap` run directory ----


def test_sim_mcap_then_plot_and_animate_from_the_recording(tmp_path: Path) -> None:
    out = tmp_path / "run"
    swarm("sim", SIM1, "--duration", "6", "--out", str(out), "--mcap", "--no-plots")
    assert (out / "run.mcap").stat().st_size > 1000
    assert not (out / "error.png").exists()
    pngs = tmp_path / "pngs"
    listed = swarm("plot", str(out), "--out", str(pngs)).stdout.split()
    assert sorted(Path(p).name for p in listed) == ["error.png", "inputs.png", "neighbours.png", "safety.png", "trajectories.png"]
    assert all((pngs / name).stat().st_size > 1000 for name in ("error.png", "trajectories.png"))
    proc = swarm("animate", str(out), "--every", "10", "--out", str(tmp_path / "f.gif"))
    assert "(7 frames)" in proc.stdout  # 61 instants at 0.1 s, every 10th: ⌈60/10⌉ + 1
    from PIL import Image

    with Image.open(tmp_path / "f.gif") as gif:
        assert gif.n_frames == 7


def test_recording_verbs_refuse_a_directory_without_a_recording(tmp_path: Path) -> None:
    for verb in ("plot", "animate"):
        proc = swarm(verb, str(tmp_path), check=False)
        assert proc.returncode == 2 and "run.mcap" in proc.stderr and "Traceback" not in proc.stderr


def test_run_bad_faults_exit_2_naming_the_option(tmp_path: Path) -> None:
    proc = swarm("run", SIM1, "--out", str(tmp_path / "run"), "--faults", "delay_ms=[1", check=False)
    assert proc.returncode == 2 and "--faults" in proc.stderr
    assert not (tmp_path / "run").exists()
