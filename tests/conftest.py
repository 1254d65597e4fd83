"""Session-wide settings for every test."""

import os

# no background ahead-of-time kernel builds from the `swarm sim` subprocesses the tests start (a minute of
# CPU on a machine the timing tests share); tests/sim/test_aot.py builds one explicitly
os.environ.setdefault("SWARM_AOT_BUILD", "0")
