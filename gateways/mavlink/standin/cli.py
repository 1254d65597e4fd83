"""The stand-in's command line: ``python -m gateways.mavlink.standin --tcp 127.0.0.1:PORT --sysid 1 --home …``."""

from __future__ import annotations

import argparse
import math
import signal
import sys

from gateways.mavlink.convert import RoverMode
from gateways.mavlink.standin.config import StandinConfig, _param_table
from gateways.mavlink.standin.server import StandinRover
from swarm.errors import ConfigError

DESCRIPTION = "A stand-in ArduPilot Rover: a real OS process that speaks MAVLink 2 (pymavlink) like ArduPilot."


def _host_port(text: str, option: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"expected HOST:PORT, got {text!r}", field=option)
    try:
        return host, int(port)
    except ValueError:
        raise ConfigError(f"port must be an integer, got {port!r}", field=option) from None


def _floats(text: str, count: int, option: str) -> list[float]:
    parts = text.split(",")
    if len(parts) != count:
        raise ConfigError(f"expected {count} comma-separated numbers, got {text!r}", field=option)
    try:
        return [float(p) for p in parts]
    except ValueError:
        raise ConfigError(f"not a number in {text!r}", field=option) from None


def _pilot_entry(text: str) -> tuple[float, RoverMode]:
    when, sep, mode = text.partition(":")
    if not sep:
        raise ConfigError(f"expected T:MODE, got {text!r}", field="--pilot-mode-at-s")
    try:
        t = float(when)
    except ValueError:
        raise ConfigError(f"time must be a number, got {when!r}", field="--pilot-mode-at-s") from None
    if not (math.isfinite(t) and t >= 0.0):
        raise ConfigError(f"time must be >= 0, got {when!r}", field="--pilot-mode-at-s")
    name = mode.strip().upper()
    if name.isdigit():
        try:
            return t, RoverMode(int(name))
        except ValueError:
            pass
    elif name in RoverMode.__members__:
        return t, RoverMode[name]
    raise ConfigError(f"unknown mode {mode!r}", field="--pilot-mode-at-s")


def _param_entry(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise ConfigError(f"expected NAME=VALUE, got {text!r}", field="--param")
    try:
        return name.strip().upper(), float(value)
    except ValueError:
        raise ConfigError(f"value must be a number, got {value!r}", field="--param") from None


def _defaults_entries(text: str, frame: str, sysid: int) -> tuple[list[tuple[str, float]], list[str]]:
    """The parameters of ``--defaults FILE[,FILE]`` (ArduPilot's format: ``NAME VALUE`` per line, also
    ``NAME,VALUE``; ``#`` starts a comment line; later files win), split into those the stand-in
    models and the names it does not (ignored, as SITL ignores names its firmware lacks)."""
    from pathlib import Path

    table = _param_table(frame, sysid)
    known: list[tuple[str, float]] = []
    unknown: list[str] = []
    for item in text.split(","):
        path = Path(item.strip())
        try:
            lines = path.read_text().splitlines()
        except OSError as exc:
            raise ConfigError(f"cannot read {path}: {exc.strerror}", field="--defaults") from None
        for number, line in enumerate(lines, 1):
            words = line.replace(",", " ").replace("=", " ").split()
            if not words or words[0].startswith("#"):
                continue
            name = words[0].upper()
            try:
                value = float(words[1])
            except (IndexError, ValueError):
                raise ConfigError(f"{path}:{number}: expected NAME VALUE, got {line.strip()!r}", field="--defaults") from None
            spec = table.get(name)
            if spec is None:
                unknown.append(name)
            elif not (math.isfinite(value) and spec.minimum <= value <= spec.maximum):
                raise ConfigError(f"{path}:{number}: {name}={value} outside [{spec.minimum}, {spec.maximum}]", field="--defaults")
            else:
                known.append((name, value))
    return known, unknown


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m gateways.mavlink.standin", description=DESCRIPTION)
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--tcp", metavar="HOST:PORT", help="TCP server (like SITL's 5760+10·i); port 0 = free")
    where.add_argument("--udp", metavar="HOST:PORT", help="UDP: bind here and answer whoever sends")
    where.add_argument("--udp-out", metavar="HOST:PORT", help="UDP: send to this peer (SITL udpclient)")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (SYSID_THISMAV), 1-255")
    p.add_argument("--home", required=True, metavar="LAT,LON,ALT,HEADING_DEG")
    p.add_argument("--frame", choices=("skid", "ackermann"), default="skid")
    p.add_argument("--gps-delay-s", type=float, default=0.2, help="GPS 3D fix (SITL: ~9 s)")
    p.add_argument("--origin-delay-s", type=float, default=0.4, help="EKF origin set (SITL: ~19 s)")
    p.add_argument("--ekf-delay-s", type=float, default=0.6, help="EKF using GPS, armable (SITL: ~40 s)")
    p.add_argument("--speed-up", type=float, default=1.0, help="stand-in time / wall time")
    p.add_argument("--rate-hz", type=float, default=50.0, help="physics and scheduling rate")
    p.add_argument("--actuator-tau-s", type=float, default=0.15, help="first-order actuator lag")
    p.add_argument("--yaw-bias-deg", type=float, default=0.0,
                   help="the reported yaw is this much clockwise of the true one (an EKF/compass offset; SITL: ~1.7)")
    p.add_argument(
        "--pilot-mode-at-s",
        action="append",
        default=[],
        metavar="T:MODE",
        help="a pilot switches to MODE (name or number) at stand-in time T; repeatable",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="parameter default, e.g. WP_SPEED=1.5; repeatable",
    )
    p.add_argument("--defaults", metavar="FILE[,FILE]",
                   help="ArduPilot parameter files (NAME VALUE lines) applied before --param; names not modelled are ignored")
    p.add_argument(
        "--debug-telemetry",
        action="store_true",
        help="also send NAMED_VALUE_FLOAT SP_HZ/SP_SPD/SP_YAWR/SP_REF/SP_DROP/SPEED at 10 Hz",
    )
    return p


def config_from_args(argv: list[str] | None = None) -> StandinConfig:
    args = build_parser().parse_args(argv)
    if args.tcp:
        transport, (host, port) = "tcp", _host_port(args.tcp, "--tcp")
    elif args.udp:
        transport, (host, port) = "udp", _host_port(args.udp, "--udp")
    else:
        transport, (host, port) = "udp-out", _host_port(args.udp_out, "--udp-out")
    lat, lon, alt, heading = _floats(args.home, 4, "--home")
    defaults: list[tuple[str, float]] = []
    if args.defaults:
        defaults, ignored = _defaults_entries(args.defaults, args.frame, args.sysid)
        if ignored:
            print(f"standin[{args.sysid}]: --defaults: not modelled, ignored: {' '.join(sorted(set(ignored)))}", file=sys.stderr)
    return StandinConfig(
        transport=transport,
        host=host,
        port=port,
        sysid=args.sysid,
        home_lat_deg=lat,
        home_lon_deg=lon,
        home_alt_m=alt,
        home_heading_deg=heading,
        frame=args.frame,
        gps_delay_s=args.gps_delay_s,
        origin_delay_s=args.origin_delay_s,
        ekf_delay_s=args.ekf_delay_s,
        speed_up=args.speed_up,
        rate_hz=args.rate_hz,
        actuator_tau_s=args.actuator_tau_s,
        yaw_bias_deg=args.yaw_bias_deg,
        pilot_schedule=tuple(_pilot_entry(e) for e in args.pilot_mode_at_s),
        param_overrides=(*defaults, *(_param_entry(e) for e in args.param)),
        debug_telemetry=args.debug_telemetry,
    )


def main(argv: list[str] | None = None) -> int:
    try:
        config = config_from_args(argv)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    rover = StandinRover(config)

    def _on_signal(signum: int, frame: object) -> None:
        rover.stop()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    try:
        return rover.run()
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
