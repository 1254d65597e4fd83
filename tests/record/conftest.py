"""Fixtures of the recording tests: one short tracking run and one short rotating run, shared by the session."""

from __future__ import annotations

import pytest
from record_helpers import sim_run


@pytest.fixture(scope="session")
def sim1(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim1")
    result, summary = sim_run(out, "sim1_natural_tracking.toml", 25.0)  # 25 s: crosses two switches of the graph schedule
    return out, result, summary


@pytest.fixture(scope="session")
def sim6(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim6")
    result, summary = sim_run(out, "sim6_ordered_rotating.toml", 12.0)
    return out, result, summary

