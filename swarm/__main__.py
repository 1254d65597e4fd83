"""``python -m swarm``: the same command line as ``swarm`` (the launcher starts children this way)."""

import sys

from swarm.cli import main

sys.exit(main())
