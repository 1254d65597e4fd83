"""``swarm gateway mavlink``: one rover's gateway process (:mod:`gateways.mavlink.process`).

```
swarm gateway mavlink --id K --config FILE --connect URL
                      [--router tcp/HOST:PORT | --zenoh-config FILE] [--take-control] [--limits refuse|lower]
                      [--epoch UNIX_S] [--name SWARM] [--set KEY=VALUE]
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


def zenoh_config(router: str | None, zenoh_config_file: str | None, default_router: str | None):
    """The session config: a client of ``--router``, or ``--zenoh-config`` read as it is (ConfigError)."""
    import zenoh

    from swarm.proc.common import DEFAULT_ROUTER, router_endpoint
    from swarm.transport.session import client_config

    if router and zenoh_config_file:
        raise ConfigError("give --router or --zenoh-config, not both", "--zenoh-config")
    if zenoh_config_file:
        path = Path(zenoh_config_file)
        if not path.is_file():
            raise ConfigError(f"no such file {path}", "--zenoh-config")
        try:
            return zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises ZError (not exported consistently) for syntax and schema errors
            raise ConfigError(f"{path}: {exc}", "--zenoh-config") from exc
    text = router or default_router or DEFAULT_ROUTER
    try:
        host, port = router_endpoint(text)
    except ConfigError:
        raise ConfigError(f"router endpoint {text!r} must look like tcp/127.0.0.1:7447", "--router") from None
    if not 0 < port <= 65535:
        raise ConfigError(f"port {port} must be in 1..65535", "--router")
    return client_config(port, host, connect_timeout_ms=10000)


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
                       take_control=args.take_control, epoch=args.epoch, name=args.name, overrides=args.set)
    zconf = zenoh_config(args.router, args.zenoh_config, settings.runtime.router)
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
    where = mav.add_mutually_exclusive_group()
    where.add_argument("--router", help="Zenoh router, tcp/HOST:PORT (default runtime.router or tcp/127.0.0.1:7447)")
    where.add_argument("--zenoh-config", help="a Zenoh JSON5 config file (e.g. deploy/zenoh/peer-lan.json5)")
    mav.add_argument("--take-control", action="store_true", help="after preflight: GUIDED, arm, stream setpoints")
    mav.add_argument("--limits", choices=["refuse", "lower"], help="bounds wider than the vehicle: refuse (default) or lower")
    mav.add_argument("--epoch", type=float, help="wall-clock time (Unix s) of t = 0 for message stamps (default: start)")
    mav.add_argument("--name", help="swarm name in the keys (default runtime.name or the scenario id)")
    mav.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value (repeatable)")
    mav.set_defaults(func=cmd_gateway_mavlink)
