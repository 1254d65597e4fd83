"""``swarm sim``: a scenario in-process (the embedded simulator, :mod:`swarm.sim`), written to a run directory."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from swarm.cli.common import print_summary, run_exit_code, seeds_of, stderr_console


class LazyProgress:
    """A progress bar (rich) that appears only once a run has taken :attr:`after_s`: a short run, the
    usual case on the compiled engine, never imports rich (~0.05-0.1 s) nor draws one."""

    after_s = 1.0

    def __init__(self, description: str, disabled: bool) -> None:
        self.description = description
        self.disabled = disabled
        self.t0 = time.monotonic()
        self.bar = None
        self.task = None

    def __call__(self, fraction: float) -> None:
        if self.bar is None:
            if self.disabled or time.monotonic() - self.t0 < self.after_s:
                return
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self.bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.percentage:>5.1f}%"),
                                TimeElapsedColumn(), transient=True, console=stderr_console())
            self.bar.start()
            self.task = self.bar.add_task(self.description, total=1.0)
        self.bar.update(self.task, completed=fraction)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def cmd_sim(args: argparse.Namespace) -> int:
    from swarm.config import load_scenario_with
    from swarm.run import TrajectoryWriter, simulate, write_plots_of, write_run_dir

    sc, text = load_scenario_with(args.config, args.set)
    seeds = seeds_of(args, sc.seed)
    out = Path(args.out) if args.out else Path("runs") / sc.scenario
    disc = "exact" if args.exact else None
    bar = LazyProgress(f"{sc.scenario} × {len(seeds)} seed(s)", disabled=args.json)
    npz = TrajectoryWriter(out / "trajectories.npz")  # written while the run is analysed
    try:
        result = simulate(sc, seeds=seeds, duration_s=args.duration, discretisation=disc, frames=args.frames, progress=bar,
                          engine=args.engine, workers=args.workers, on_record=npz.start)
    except BaseException:
        npz.abort()
        raise
    finally:
        bar.close()
    summary = write_run_dir(out, result, text, args.set, plots=False, mcap=args.mcap, trajectories=npz)
    for w in result.bounds.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print_summary(summary, out)
    sys.stdout.flush()
    if not args.no_plots:  # after the summary: drawing takes longer than the simulation
        write_plots_of(out, result)
    if summary.get("kernel") == "jit":  # the next runs start without numba once this is built
        from swarm.compiled import aot

        pid = aot.build_in_background("sim")
        if pid is not None:
            print(f"note: compiling the kernel ahead of time in the background (pid {pid}, 1-2 min of CPU at low priority); "
                  f"later runs start faster ({aot.cache_dir()})", file=sys.stderr)
    return run_exit_code(summary)


def _workers(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"--workers must be auto or an integer >= 1, got {text!r}")
    return n


def add_subcommands(sub) -> None:
    """Register ``sim`` on the ``swarm`` parser's subparsers."""
    sim = sub.add_parser("sim", help="run a scenario in-process (the embedded simulator)")
    sim.add_argument("config", help="scenario TOML file (see docs/config.md)")
    sim.add_argument("--out", help="run directory (default runs/<scenario>)")
    sim.add_argument("--seed", type=int, help="redraw everything the file leaves random")
    sim.add_argument("--seeds", help="a sweep: A:B (range) or a comma list of seeds, batched in one run")
    sim.add_argument("--sweep", type=int, help="a sweep over N ≥ 1 seeds starting at --seed (or the file's seed)")
    sim.add_argument("--duration", type=float, help="override duration_s")
    sim.add_argument("--exact", action="store_true", help="validation mode: joint RK4 with the exact neighbour-derivative solve")
    sim.add_argument("--frames", choices=["random", "aligned"], help="override initial.frames (agents' frame orientations O_k)")
    sim.add_argument(
        "--engine",
        choices=["auto", "numpy", "compiled"],
        help="override engine: the compiled per-tick kernel (tracking, distributed, no sensing noise), numpy, or auto (default)",
    )
    sim.add_argument(
        "--workers",
        type=_workers,
        default="auto",
        help="processes a sweep's seeds are split over: a number, or auto (default: every core, for sweeps worth it)",
    )
    sim.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value (repeatable)")
    sim.add_argument("--json", action="store_true", help="print summary.json to stdout")
    sim.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    sim.add_argument("--mcap", action="store_true", help="also write run.mcap (the first seed, Foxglove schemas; docs/results.md)")
    sim.set_defaults(func=cmd_sim)
