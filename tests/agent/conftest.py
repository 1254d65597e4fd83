"""Fixtures of the in-process agent tests."""

from __future__ import annotations

import time

import pytest
from agent_helpers import FrozenMonotonic


@pytest.fixture
def frozen_clock(monkeypatch) -> FrozenMonotonic:
    """``time.monotonic()`` frozen for :mod:`swarm.agent.runtime` and :mod:`swarm.agent.host`."""
    import swarm.agent.host
    import swarm.agent.runtime

    clock = FrozenMonotonic(time.monotonic())
    monkeypatch.setattr(swarm.agent.runtime, "time", clock)
    monkeypatch.setattr(swarm.agent.host, "time", clock)
    return clock
