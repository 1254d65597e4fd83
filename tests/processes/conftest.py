"""Fixtures of the process-swarm tests (helpers live in ``process_helpers``)."""

from __future__ import annotations

import subprocess

import pytest


@pytest.fixture
def reap():
    """Processes a test starts; whatever is still running at the end is killed (by pid)."""
    procs: list[subprocess.Popen] = []
    yield procs
    for p in procs:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
