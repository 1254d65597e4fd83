"""``swarm plot``, ``swarm animate``, ``swarm replay``: what a run directory's ``run.mcap`` gives back
(docs/results.md, "run.mcap: the recording")."""

from __future__ import annotations

import argparse
from pathlib import Path

from swarm.cli.common import positive_int, positive_number


def cmd_plot(args: argparse.Namespace) -> int:
    from swarm.record.plot import plot_from_recording

    for path in plot_from_recording(Path(args.run_dir), Path(args.out) if args.out else None):
        print(path)
    return 0


def cmd_animate(args: argparse.Namespace) -> int:
    from swarm.record.animate import animate_run

    options = {"fps": args.fps, "duration_s": args.duration, "trail_s": args.trail, "dpi": args.dpi, "follow": not args.whole}
    if args.every is not None:
        options["every"] = args.every
    path, frames = animate_run(Path(args.run_dir), Path(args.out) if args.out else None, **options)
    print(f"{path} ({frames} frames)")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    import asyncio  # here, not at the top: every `swarm` command imports this module to register its parser

    from swarm.record.replay import replay_run

    stats = asyncio.run(replay_run(Path(args.run_dir), args.router, speed=args.speed, name=args.name,
                                   start_s=args.start, end_s=args.end))
    print(stats)
    return 0


def add_subcommands(sub) -> None:
    """Register ``plot``, ``animate`` and ``replay`` on the ``swarm`` parser's subparsers."""
    pl = sub.add_parser("plot", help="rebuild every PNG of a run directory from its run.mcap alone")
    pl.add_argument("run_dir", help="a run directory (or its run.mcap)")
    pl.add_argument("--out", help="where to write the PNGs (default: the run directory)")
    pl.set_defaults(func=cmd_plot)

    an = sub.add_parser("animate", help="a GIF (or MP4 with ffmpeg) of the formation forming, from run.mcap")
    an.add_argument("run_dir", help="a run directory (or its run.mcap)")
    an.add_argument("--out", help="output file, .gif or .mp4 (default RUN_DIR/formation.gif)")
    an.add_argument("--fps", type=positive_number("--fps"), default=15.0, help="frames per second (default 15)")
    an.add_argument("--duration", type=positive_number("--duration"), default=20.0,
                    help="length of the animation, s (default 20; ignored with --every)")
    an.add_argument("--every", type=positive_int("--every"), help="use every E-th recorded instant instead of --duration")
    an.add_argument("--trail", type=positive_number("--trail"), default=10.0, help="trail length, s of the run (default 10)")
    an.add_argument("--dpi", type=positive_number("--dpi"), default=80.0, help="resolution (default 80)")
    an.add_argument("--whole", action="store_true", help="show the whole run's extent instead of following the swarm")
    an.set_defaults(func=cmd_animate)

    rp = sub.add_parser("replay", help="re-publish a recording's poses and commands over Zenoh at any speed")
    rp.add_argument("run_dir", help="a run directory (or its run.mcap)")
    rp.add_argument("--router", help="Zenoh router endpoint (default tcp/127.0.0.1:7447)")
    rp.add_argument("--speed", type=positive_number("--speed"), default=1.0, help="times real time (default 1)")
    rp.add_argument("--name", help="swarm name in the keys (default: the recording's)")
    rp.add_argument("--from", dest="start", type=float, help="start at this time of the run, s")
    rp.add_argument("--to", dest="end", type=float, help="stop at this time of the run, s")
    rp.set_defaults(func=cmd_replay)
