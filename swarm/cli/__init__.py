"""The ``swarm`` command line: one module per verb group, shared helpers in :mod:`swarm.cli.common`.

| verbs                                                  | module                 |
|--------------------------------------------------------|------------------------|
| ``swarm sim``                                          | :mod:`swarm.cli.sim`     |
| ``swarm run``, ``agent``, ``agents``, ``reference``, ``world``, ``reshape`` | :mod:`swarm.cli.procs` |
| ``swarm gateway mavlink``                              | :mod:`swarm.cli.gateway` |
| ``swarm sitl up|down``                                 | :mod:`swarm.cli.sitl`    |
| ``swarm plot``, ``animate``, ``replay``                | :mod:`swarm.cli.record`  |
| ``swarm keys init|issue|list|revoke|router-config``    | :mod:`swarm.cli.keys`    |

Every subcommand exits with status 2 and a message naming the field on bad input (a
:class:`swarm.errors.ConfigError`), never with a traceback. Nothing below the command line imports
this package (``tests/test_layers.py``).
"""

from __future__ import annotations

import argparse
import sys

from swarm.errors import ConfigError, SwarmError


def build_parser() -> argparse.ArgumentParser:
    from swarm.cli import gateway, keys, procs, record, sim, sitl

    ap = argparse.ArgumentParser(prog="swarm", description="Distributed saturated formation control of unicycle rovers.")
    sub = ap.add_subparsers(dest="command", required=True)
    for verbs in (sim, procs, gateway, sitl, record, keys):
        verbs.add_subcommands(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SwarmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
