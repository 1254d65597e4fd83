"""The model's delay × loss sweep (``benchmarks/network.py sweep --engine sim``): every cell says what it
did — a diverged run is "diverged", one that holds through too old data "not settled", never
"settled" — and the delay axis is per crossing (a neighbour state is 2d old at use)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import network  # noqa: E402
from test_divergence import PAIR_CUT  # noqa: E402

ROVERS5 = str(ROOT / "configs" / "rovers5.toml")
QUICK = ["safety.enabled=false", "duration_s=50"]  # rovers5 settles in ~40 s; delayed sensing is refused with the filter


def test_a_diverged_cell_is_reported_diverged_and_counts_as_lost(tmp_path) -> None:
    cfg = tmp_path / "pair_cut.toml"
    cfg.write_text(PAIR_CUT)  # two agents cut off from everyone: the Jacobi step runs them away
    cell = network.sim_cell(str(cfg), 0.0, 0.0, "rate")  # through the delivery model, at zero delay
    assert cell["status"] == "diverged" and cell["diverged"] is True
    assert [d["agent"] for d in cell["divergence"]] == [5, 6]
    assert cell["settle_time_0p5_s"] is None and cell["bounds_respected"] is False
    lost = network.convergence_lost([cell], [0.0], ["rate"])["rate"]["0"]
    assert lost == {"last_settled_ms": None, "first_lost_ms": 0.0, "first_lost_status": "diverged", "settled_beyond_ms": []}
    # the classifier's order: divergence and a non-finite error before any settle time a summary might carry
    from comm_delay import status

    assert status({"diverged": True, "final_error_m": 0.01, "settle_time_0p5_s": 1.0}) == "diverged"
    assert status({"diverged": False, "final_error_m": None, "settle_time_0p5_s": 1.0}) == "non-finite"


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    return network.sim_sweep(quick_args("0,50,300"), save=False)


def quick_args(delays: str, **kw) -> argparse.Namespace:
    return argparse.Namespace(**{"delays": delays, "losses": "0", "settings": "rate", "workers": 2, "nice": 5, "config": ROVERS5,
                                 "set": QUICK, "duration": None, "tag": None, "png": None, **kw})


def test_each_cell_says_what_it_did(sweep) -> None:
    base = sweep["undelayed"]
    assert base["status"] == "settled" and base["settle_time_0p5_s"] < 50
    cells = {c["delay_ms"]: c for c in sweep["cells"]}
    assert sweep["complete"] and sorted(cells) == [0.0, 50.0, 300.0]
    # zero delay through the delivery model is the undelayed run bit for bit
    assert cells[0.0]["status"] == "settled" and cells[0.0]["settle_time_0p5_s"] == base["settle_time_0p5_s"]
    assert cells[0.0]["ratio_to_undelayed"] == 1.0
    # 300 ms per crossing: every neighbour state is 600 ± 120 ms old, mostly beyond max_age_s (0.5 s): the agents hold
    far = cells[300.0]
    assert far["status"] == "not settled" and far["settle_time_0p5_s"] is None and far["ratio_to_undelayed"] is None
    assert far["holding_fraction"] > 0.3 and far["final_error_m"] > 1.0
    assert cells[50.0]["status"] == "settled"  # 100 ms agent to agent: rovers5 settles as fast (0.99×)
    lost = sweep["convergence_lost_ms"]["rate"]["0"]
    assert lost == {"last_settled_ms": 50.0, "first_lost_ms": 300.0, "first_lost_status": "not settled", "settled_beyond_ms": []}


def test_the_delay_axis_is_per_crossing(sweep) -> None:
    cell = next(c for c in sweep["cells"] if c["delay_ms"] == 50.0)
    assert "sim.comm.delay_s=0.1" in cell["overrides"] and "sim.comm.reference_delay_s=0.05" in cell["overrides"]
    assert cell["age_at_use_p50_s"] == pytest.approx(0.1, abs=0.05 + 1e-9)  # 2d agent to agent, ± 0.4 d, in ticks of 0.05 s


def test_the_heat_map_is_written(sweep, tmp_path) -> None:
    png = tmp_path / "sweep.png"
    network.sim_sweep_plot(sweep, png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_resume_keeps_the_cells_and_runs_only_the_missing_ones(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(network, "RESULTS", tmp_path / "results.json")
    png = str(tmp_path / "sweep.png")
    first = network.sim_sweep(quick_args("300", png=png))
    again = network.sim_sweep(quick_args("0,300", png=png, resume=True))
    assert again["undelayed"] == first["undelayed"] and len(again["runs"]) == 2
    assert again["runs"][1]["cells_planned"] == 1  # 300 ms was there already
    assert [(c["delay_ms"], c["status"]) for c in again["cells"]] == [(0.0, "settled"), (300.0, "not settled")]
    assert again["cells"][1] == first["cells"][0]
    assert again["convergence_lost_ms"]["rate"]["0"]["first_lost_ms"] == 300.0
