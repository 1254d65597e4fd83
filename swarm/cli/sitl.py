"""``swarm sitl up|down``: N ArduPilot SITL (or stand-in) rovers, their gateways, agents and reference.

```
swarm sitl up   --config FILE (--ardurover PATH | --standin) [--count N] [--run-dir DIR] [--duration S]
                [--defaults FILES] [--sitl-preload LIB] …
swarm sitl down --run-dir DIR
```

The launcher itself is ``deploy/sitl/launch.py`` (beside the systemd units, not in the package).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

from swarm.cli.common import positive_number
from swarm.errors import ConfigError

LAUNCHER = Path(__file__).resolve().parents[2] / "deploy" / "sitl" / "launch.py"


def load_launcher():
    """``deploy/sitl/launch.py`` as a module (it lives beside the systemd units, not in the package)."""
    if not LAUNCHER.is_file():
        raise ConfigError(f"{LAUNCHER} not found: `swarm sitl` needs a source checkout", "sitl")
    spec = importlib.util.spec_from_file_location("swarm_sitl_launch", LAUNCHER)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def cmd_sitl(args: argparse.Namespace) -> int:
    return int(load_launcher().run_from_args(args))


def add_subcommands(sub) -> None:
    """Register ``sitl up|down`` on the ``swarm`` parser's subparsers."""
    sitl = sub.add_parser("sitl", help="bring up N ArduPilot SITL (or stand-in) rovers + gateways + agents + reference")
    sitl_sub = sitl.add_subparsers(dest="sitl_command", required=True)
    up = sitl_sub.add_parser("up", help="start everything; Ctrl-C / SIGTERM stops every child by PID")
    up.add_argument("--config", required=True)
    vehicle = up.add_mutually_exclusive_group(required=True)
    vehicle.add_argument("--ardurover", help="path of an ArduPilot SITL `ardurover` binary")
    vehicle.add_argument("--standin", action="store_true", help="the MAVLink stand-in instead of SITL")
    up.add_argument("--count", type=int, help="rovers to start (default: every [[gateway.rovers]] entry)")
    up.add_argument("--run-dir", help="logs and pids.json (default runs/sitl-<scenario>-<time>)")
    up.add_argument("--duration", type=positive_number("--duration"), help="stop when swarm time reaches this many "
                                                                          "seconds (default: the scenario's duration_s)")
    up.add_argument("--router-port", type=int, default=0, help="Zenoh router port on 127.0.0.1 (0 = free port)")
    up.add_argument("--base-port", type=int, default=5760, help="stand-in i listens on base + 10·i (0: free ports; SITL always uses 5760 + 10·i)")
    up.add_argument("--model", default="rover-skid", help="SITL --model (default rover-skid)")
    up.add_argument("--defaults", help="SITL --defaults parameter file(s), comma separated (default: the launcher's own "
                                       "for --model, deploy/sitl/rover-skid.parm); the stand-ins read them too")
    up.add_argument("--sitl-preload", metavar="LIB", help="LD_PRELOAD for the SITL processes, e.g. a shim that binds "
                                                          "127.0.0.1 only (SITL listens on every interface otherwise)")
    up.add_argument("--standin-arg", action="append", default=[], metavar="ARG",
                    help="one more argument for every stand-in, e.g. --standin-arg=--gps-delay-s=2 (repeatable)")
    up.add_argument("--speedup", type=positive_number("--speedup"), default=1.0, help="SITL --speedup (keep 1: agents run in real time)")
    up.add_argument("--ready-timeout", type=positive_number("--ready-timeout"), default=None,
                    help="seconds for every gateway to take control (default 30 stand-in, 180 SITL)")
    up.add_argument("--lead", type=positive_number("--lead"), default=20.0,
                    help="seconds between starting the agents/reference and t = 0 (they must be alive by then)")
    up.add_argument("--limits", choices=["refuse", "lower"])
    up.add_argument("--rate-hz", type=positive_number("--rate-hz"), help="agent tick rate (default runtime.rate_hz)")
    up.add_argument("--json", action="store_true", help="print the run summary as JSON")
    up.add_argument("--live", nargs="?", const="", metavar="[HOST:]PORT",
                    help="serve the run live to Foxglove over its WebSocket protocol from t = 0 (default 127.0.0.1:8765; "
                         "RUN/live.txt has the address bound)")
    up.add_argument("--keys", metavar="DIR", help="secure every session with this key directory (missing certificates are "
                                                  "issued where its CA key is); [runtime.security] without keys: a fresh CA in RUN/keys")
    up.set_defaults(func=cmd_sitl)
    down = sitl_sub.add_parser("down", help="stop a running `swarm sitl up` (SIGTERM to its launcher by PID)")
    down.add_argument("--run-dir", required=True)
    down.set_defaults(func=cmd_sitl)
