"""``swarm gateway mavlink`` (one rover's gateway process) and ``swarm sitl`` (the SITL/stand-in launcher).

```
swarm gateway mavlink --id K --config FILE --connect URL
                      [--router tcp/HOST:PORT | --zenoh-config FILE] [--take-control] [--limits refuse|lower]
                      [--epoch UNIX_S] [--name SWARM] [--set KEY=VALUE]
swarm sitl up   --config FILE (--ardurover PATH | --standin) [--count N] [--run-dir DIR] [--duration S] …
swarm sitl down --run-dir DIR
```

URL: ``tcp:HOST:PORT`` (SITL: 5760 + 10·i), ``udp:HOST:PORT`` (listen, e.g. mavlink-router's UDP out),
``udpout:HOST:PORT``, or a serial device with its baud, ``/dev/ttyAMA0,921600``.

The gateway process prints one JSON line on stdout per milestone (``{"event": "preflight", …}``,
``{"event": "controlling"}``, ``{"event": "stopped", "stats": {…}}``) for launchers and tests;
logs go to stderr. Exit status: 0 after SIGINT/SIGTERM, 1 when the vehicle refuses (GatewayError)
or Zenoh cannot be opened, 2 on bad input (a ConfigError naming the field).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib.util
import json
import logging
import math
import signal
import sys
from pathlib import Path

import msgspec

from swarm.cli import positive_number
from swarm.errors import ConfigError, GatewayError

LAUNCHER = Path(__file__).resolve().parents[2] / "deploy" / "sitl" / "launch.py"
RELEASE_TIMEOUT_S = 3.0


def _emit(event: str, **fields: object) -> None:
    print(json.dumps(msgspec.to_builtins({"event": event, **fields}), default=str), flush=True)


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


async def _until(coro, stop: asyncio.Event):
    """Run ``coro`` unless ``stop`` is set first (then it is cancelled and None returned)."""
    task = asyncio.ensure_future(coro)
    waiter = asyncio.ensure_future(stop.wait())
    try:
        await asyncio.wait({task, waiter}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        waiter.cancel()
    if task.done():
        return task.result()
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    return None


async def serve_gateway(settings, zconf) -> int:
    """One gateway process: RoverGateway + Bridge until SIGINT/SIGTERM. Returns the exit status."""
    from gateways.mavlink.bridge import Bridge
    from gateways.mavlink.gateway import GatewayState, RoverGateway
    from swarm.transport.session import Bus

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    status = 0
    with Bus(zconf) as bus:
        async with RoverGateway(settings.gateway) as gw:
            bridge = Bridge(settings, gw, bus)
            runner = asyncio.create_task(bridge.run(stop), name="bridge")
            try:
                report = await _until(gw.preflight(), stop)
                if report is not None:
                    _emit("preflight", effective_bounds=report.effective_bounds, lowered=report.lowered,
                          warnings=report.warnings, vehicle_limits=report.vehicle_limits)
                    if settings.take_control:
                        await _until(gw.take_control(), stop)
                        if gw.state is GatewayState.CONTROLLING:
                            _emit("controlling", agent=settings.k, sysid=settings.gateway.vehicle_sysid)
                    await stop.wait()
            except GatewayError as exc:
                print(f"error: {exc}", file=sys.stderr)
                _emit("error", detail=str(exc))
                status = 1
            finally:
                stop.set()
                await runner
                if gw.state in (GatewayState.CONTROLLING, GatewayState.SUSPENDED):
                    try:
                        async with asyncio.timeout(RELEASE_TIMEOUT_S):
                            await gw.release_control(set_hold=True)
                    except (TimeoutError, GatewayError) as exc:
                        logging.getLogger("gateways.mavlink").warning("release on exit: %s", exc)
                with contextlib.suppress(Exception):
                    bridge.publish_status("stopped")
                _emit("stopped", stats=gw.stats(), counters=bridge.status_counters())
    return status


def cmd_gateway_mavlink(args: argparse.Namespace) -> int:
    from gateways.mavlink.bridge import resolve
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
    """Register ``gateway mavlink`` and ``sitl up|down`` on the ``swarm`` parser's subparsers."""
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

    sitl = sub.add_parser("sitl", help="bring up N ArduPilot SITL (or stand-in) rovers + gateways + agents + reference")
    sitl_sub = sitl.add_subparsers(dest="sitl_command", required=True)
    up = sitl_sub.add_parser("up", help="start everything; Ctrl-C / SIGTERM stops every child by PID")
    up.add_argument("--config", required=True)
    vehicle = up.add_mutually_exclusive_group(required=True)
    vehicle.add_argument("--ardurover", help="path of an ArduPilot SITL `ardurover` binary")
    vehicle.add_argument("--standin", action="store_true", help="the MAVLink stand-in instead of SITL")
    up.add_argument("--count", type=int, help="rovers to start (default: every [[gateway.rovers]] entry)")
    up.add_argument("--run-dir", help="logs and pids.json (default runs/sitl-<scenario>-<time>)")
    up.add_argument("--duration", type=positive_number("--duration"), help="stop after this many seconds of control "
                                                                          "(default: the scenario's duration_s)")
    up.add_argument("--router-port", type=int, default=0, help="Zenoh router port on 127.0.0.1 (0 = free port)")
    up.add_argument("--base-port", type=int, default=5760, help="stand-in i listens on base + 10·i (0: free ports; SITL always uses 5760 + 10·i)")
    up.add_argument("--model", default="rover-skid", help="SITL --model (default rover-skid)")
    up.add_argument("--defaults", help="SITL --defaults parameter file(s), comma separated "
                                       "(e.g. Tools/autotest/default_params/rover.parm,…/rover-skid.parm)")
    up.add_argument("--speedup", type=positive_number("--speedup"), default=1.0, help="SITL --speedup (keep 1: agents run in real time)")
    up.add_argument("--ready-timeout", type=positive_number("--ready-timeout"), default=None,
                    help="seconds for every gateway to take control (default 30 stand-in, 180 SITL)")
    up.add_argument("--lead", type=positive_number("--lead"), default=20.0,
                    help="seconds between starting the agents/reference and t = 0 (they must be alive by then)")
    up.add_argument("--limits", choices=["refuse", "lower"])
    up.add_argument("--rate-hz", type=positive_number("--rate-hz"), help="agent tick rate (default runtime.rate_hz)")
    up.add_argument("--json", action="store_true", help="print the run summary as JSON")
    up.set_defaults(func=cmd_sitl)
    down = sitl_sub.add_parser("down", help="stop a running `swarm sitl up` (SIGTERM to its launcher by PID)")
    down.add_argument("--run-dir", required=True)
    down.set_defaults(func=cmd_sitl)
