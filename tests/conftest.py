"""Session-wide settings and fixtures for every test."""

import os
import subprocess

import pytest

# no background ahead-of-time kernel builds from the `swarm sim` subprocesses the tests start (a minute of
# CPU on a machine the timing tests share); tests/sim/test_aot.py builds one explicitly
os.environ.setdefault("SWARM_AOT_BUILD", "0")


@pytest.fixture
def reap():
    """Processes a test starts (append each ``Popen``); whatever is still running at the end is stopped,
    by its pid: terminated, then killed after 10 s."""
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
