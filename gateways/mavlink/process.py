"""One rover's gateway process: :class:`~gateways.mavlink.gateway.RoverGateway` and
:class:`~gateways.mavlink.bridge.Bridge` on one Zenoh session until SIGINT/SIGTERM.

``swarm gateway mavlink`` (:mod:`swarm.cli.gateway`) starts it. It prints one JSON line on stdout per
milestone (``{"event": "preflight", …}``, ``{"event": "controlling"}``, ``{"event": "epoch", …}``,
``{"event": "stopped", "stats": {…}}``) for launchers and tests; logs go to stderr.

With ``--epoch-stdin`` the swarm's epoch is not known at start: the launcher (``swarm sitl up``)
picks it once every gateway controls its rover and writes one line ``{"epoch": UNIX_S}`` on this
process's stdin. Until then nothing that carries swarm time is published (no Pose, no Sensing;
Status says ``t_s = 0``). End of stdin before an epoch (the launcher is gone) stops the gateway.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import signal
import sys
import threading
import time

import msgspec

from swarm.errors import GatewayError

RELEASE_TIMEOUT_S = 3.0
EPOCH_SANITY_S = 86400.0
"""An epoch handed over on stdin must be within a day of this host's clock (a typo is not a time base)."""


def emit(event: str, **fields: object) -> None:
    """One milestone as a JSON line on stdout."""
    print(json.dumps(msgspec.to_builtins({"event": event, **fields}), default=str), flush=True)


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


def parse_epoch_line(line: str, now_s: float) -> float:
    """``{"epoch": UNIX_S}`` → the epoch; ValueError naming what is wrong (JSON is parsed, never evaluated)."""
    try:
        doc = json.loads(line)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON: {exc}") from None
    value = doc.get("epoch") if isinstance(doc, dict) else None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"expected {{\"epoch\": <finite Unix time>}}, got {line.strip()[:80]!r}")
    if abs(value - now_s) > EPOCH_SANITY_S:
        raise ValueError(f"epoch {value} is more than {EPOCH_SANITY_S:g} s from this host's clock ({now_s:.0f})")
    return float(value)


def _take_epoch(bridge, epoch: float) -> None:
    bridge.set_epoch(epoch)
    emit("epoch", epoch=epoch, t_s=time.time() - epoch)


def _read_epoch(loop: asyncio.AbstractEventLoop, bridge, stop: asyncio.Event) -> None:
    """Thread: wait for the epoch line on stdin, hand it to the bridge on the loop (or stop at EOF)."""
    log = logging.getLogger("gateways.mavlink")
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            epoch = parse_epoch_line(line, time.time())
        except ValueError as exc:
            log.error("stdin: %s", exc)
            continue
        loop.call_soon_threadsafe(_take_epoch, bridge, epoch)
        return
    log.error("stdin closed before an epoch arrived: stopping")
    loop.call_soon_threadsafe(stop.set)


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
            if settings.epoch is None:
                threading.Thread(target=_read_epoch, args=(loop, bridge, stop), name="epoch-stdin", daemon=True).start()
            runner = asyncio.create_task(bridge.run(stop), name="bridge")
            watch = asyncio.create_task(bus.watch_links(), name="session-links")  # multilink only (Bus.watch_links)
            try:
                report = await _until(gw.preflight(), stop)
                if report is not None:
                    emit("preflight", effective_bounds=report.effective_bounds, lowered=report.lowered,
                         warnings=report.warnings, vehicle_limits=report.vehicle_limits)
                    if settings.take_control:
                        await _until(gw.take_control(), stop)
                        if gw.state is GatewayState.CONTROLLING:
                            emit("controlling", agent=settings.k, sysid=settings.gateway.vehicle_sysid)
                    await stop.wait()
            except GatewayError as exc:
                print(f"error: {exc}", file=sys.stderr)
                emit("error", detail=str(exc))
                status = 1
            finally:
                stop.set()
                watch.cancel()
                await runner
                if gw.state in (GatewayState.CONTROLLING, GatewayState.SUSPENDED):
                    try:
                        async with asyncio.timeout(RELEASE_TIMEOUT_S):
                            await gw.release_control(set_hold=True)
                    except (TimeoutError, GatewayError) as exc:
                        logging.getLogger("gateways.mavlink").warning("release on exit: %s", exc)
                with contextlib.suppress(Exception):
                    bridge.publish_status("stopped")
                emit("stopped", stats=gw.stats(), counters=bridge.status_counters())
    return status
