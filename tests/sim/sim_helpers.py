"""Shared helpers for the scenario tests (load a thesis config, wrap angles, formation geometry)."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np

from swarm.config import Scenario, load_scenario_with
from swarm.run import RunResult, simulate

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"


def load(name: str, overrides: tuple[str, ...] = ()) -> Scenario:
    sc, _ = load_scenario_with(CONFIGS / name, list(overrides))
    return sc


@cache
def run_file(name: str, overrides: tuple[str, ...] = ()) -> RunResult:
    """One run of a config with its own seed and duration, cached across the tests of a module."""
    return simulate(load(name, overrides))


def wrap(a: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def formation_orientation(res: RunResult, k: int = 0, seed_index: int = 0) -> np.ndarray:
    """Angle of G0⁻¹(r_k − r0) minus φ*_k over time (T,): the orientation ψ_c the formation shows."""
    rec = res.record
    rel = rec.r[:, seed_index, k] - rec.r0
    local = np.linalg.solve(rec.G0, rel[..., None])[..., 0]
    return np.arctan2(local[:, 1], local[:, 0]) - res.setup.phi_law[k]


def index_at(res: RunResult, t: float) -> int:
    return int(np.argmin(np.abs(res.record.t - t)))
