"""``swarm gateway mavlink``: one rover's gateway process (:mod:`gateways.mavlink.process`).

```
swarm gateway mavlink --id K --config FILE --connect URL
                      [--router tcp/HOST:PORT] [--zenoh-config FILE] [--keys DIR] [--take-control] [--limits refuse|lower]
                      [--epoch UNIX_S | --epoch-stdin] [--name SWARM] [--set KEY=VALUE]
```

URL: ``tcp:HOST:PORT`` (SITL: 5760 + 10·i), ``udp:HOST:PORT`` (listen, e.g. mavlink-router's UDP out),
``udpout:HOST:PORT``, or a serial device with its baud, ``/dev/ttyAMA0,921600``.

The process prints one JSON line on stdout per milestone (``{"event": "preflight", …}``,
``{"event": "controlling"}``, ``{"event": "stopped", "stats": {…}}``) for launchers and tests;
logs go to stderr. Exit status: 0 after SIGINT/SIGTERM, 1 when the vehicle refuses (GatewayError)
or Zenoh cannot be opened, 2 on bad input (a ConfigError naming the field).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from swarm.errors import ConfigError


def zenoh_config(settings, args: argparse.Namespace):
    """The session config of gateway K: --router (default runtime.router), --zenoh-config, --keys and
    [runtime.security], as every process of the swarm builds it (swarm/proc/sessions.py)."""
    from swarm.proc.sessions import client_session_config

    router = args.router if args.router is not None else (settings.runtime.router if args.zenoh_config is None else None)
    return client_session_config("gateway", args.id, settings.keys.name, router=router,
                                 runtime={"security": settings.runtime.security or {}},
                                 scenario_dir=Path(args.config).resolve().parent, zenoh_config=args.zenoh_config, keys=args.keys)


def cmd_gateway_mavlink(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    from gateways.mavlink.bridge import resolve
    from gateways.mavlink.process import serve_gateway
    from swarm.transport.session import TransportError

    if args.id is None or args.id < 1:
        raise ConfigError(f"agent id must be an integer >= 1, got {args.id!r}", "--id")
    if args.epoch is not None and not math.isfinite(args.epoch):
        raise ConfigError("must be a finite Unix time", "--epoch")
    settings = resolve(args.config, args.id, connect=args.connect, limit_policy=args.limits,
                       take_control=args.take_control, epoch=args.epoch, name=args.name, overrides=args.set,
                       epoch_later=args.epoch_stdin)
    zconf = zenoh_config(settings, args)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s gateway-{args.id} %(name)s %(levelname)s: %(message)s")
    try:
        return asyncio.run(serve_gateway(settings, zconf))
    except TransportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


def add_subcommands(sub) -> None:
    """Register ``gateway mavlink`` on the ``swarm`` parser's subparsers."""
    gw = sub.add_parser("gateway", help="vehicle gateways (MAVLink to ArduPilot Rover)")
    gw_sub = gw.add_subparsers(dest="gateway_kind", required=True)
    mav = gw_sub.add_parser("mavlink", help="one rover's gateway: agent K's commands → ArduPilot, GNSS → sensing")
    mav.add_argument("--id", type=int, required=True, help="agent id K (1..N)")
    mav.add_argument("--connect", help="MAVLink URL: tcp:HOST:PORT, udp:HOST:PORT, udpout:HOST:PORT or DEVICE,BAUD "
                                      "(default: connect of the rover's [[gateway.rovers]] entry)")
    mav.add_argument("--config", required=True, help="scenario TOML with [gateway] (and [runtime])")
    mav.add_argument("--router", help="Zenoh router, tcp/HOST:PORT or tls/HOST:PORT when secured "
                                      "(default runtime.router or tcp/127.0.0.1:7447)")
    mav.add_argument("--zenoh-config", help="a Zenoh JSON5 config file as the base (e.g. deploy/zenoh/peer-lan.json5): what it "
                                            "sets wins; without --router it alone says where to connect")
    mav.add_argument("--keys", metavar="DIR", help="key directory: security on, with gateway-K's certificate "
                                                   "(default: [runtime.security] of the scenario)")
    mav.add_argument("--take-control", action="store_true", help="after preflight: GUIDED, arm, stream setpoints")
    mav.add_argument("--limits", choices=["refuse", "lower"], help="bounds wider than the vehicle: refuse (default) or lower")
    when = mav.add_mutually_exclusive_group()
    when.add_argument("--epoch", type=float, help="wall-clock time (Unix s) of t = 0 for message stamps (default: start)")
    when.add_argument("--epoch-stdin", action="store_true",
                      help='wait for a line {"epoch": UNIX_S} on stdin (swarm sitl up); no Pose/Sensing until then')
    mav.add_argument("--name", help="swarm name in the keys (default runtime.name or the scenario id)")
    mav.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value (repeatable)")
    mav.set_defaults(func=cmd_gateway_mavlink)
