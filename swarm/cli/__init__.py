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


class _Retry(Exception):
    """A one-verb parser met an error: the whole parser parses again and reports it."""


class _OneVerbParser(argparse.ArgumentParser):
    """The parser of one verb group alone (:func:`build_parser` with ``verb``): its errors are left to the
    whole parser, so every message and usage line is the one the whole parser gives."""

    def error(self, message: str):  # type: ignore[override]
        raise _Retry(message)


ALONE = {"sim": "sim"}
"""Verbs whose group is parsed alone (verb → module): ``swarm sim`` then imports and builds no other
verb's parser (~15-20 ms of a run that should take well under half a second)."""


def build_parser(verb: str | None = None, parser_class: type[argparse.ArgumentParser] = argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The ``swarm`` parser: every verb group, or only the module of ``verb`` (a key of :data:`ALONE`)."""
    import importlib

    names = (ALONE[verb],) if verb in ALONE else ("sim", "procs", "gateway", "sitl", "record", "keys")
    ap = parser_class(prog="swarm", description="Distributed saturated formation control of unicycle rovers.")
    sub = ap.add_subparsers(dest="command", required=True)
    for name in names:
        importlib.import_module(f"swarm.cli.{name}").add_subcommands(sub)
    return ap


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """``argv`` (default ``sys.argv[1:]``) parsed: by its verb's group alone where :data:`ALONE` has it, by the
    whole parser otherwise or where the one-verb parser finds an error (the whole parser reports it)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in ALONE:
        try:
            return build_parser(argv[0], _OneVerbParser).parse_args(argv)
        except _Retry:
            pass
    return build_parser().parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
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
