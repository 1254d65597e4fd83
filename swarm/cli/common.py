"""What the verb modules of :mod:`swarm.cli` share: option types, seed lists, the run summary, the stderr console.

Only the command line imports this module; nothing below it does (``tests/test_layers.py``).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from swarm.errors import ConfigError


def positive_number(name: str):
    """An argparse type: a finite number > 0, with a message naming the option."""

    def parse(text: str) -> float:
        try:
            x = float(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from exc
        if not math.isfinite(x) or x <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be finite and > 0, got {text!r}")
        return x

    return parse


def non_negative_number(name: str):
    """An argparse type: a finite number ≥ 0, with a message naming the option."""

    def parse(text: str) -> float:
        try:
            x = float(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from exc
        if not math.isfinite(x) or x < 0:
            raise argparse.ArgumentTypeError(f"{name} must be finite and ≥ 0, got {text!r}")
        return x

    return parse


def positive_int(name: str):
    """An argparse type: an integer ≥ 1, with a message naming the option."""

    def parse(text: str) -> int:
        try:
            x = int(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from exc
        if x < 1:
            raise argparse.ArgumentTypeError(f"{name} must be ≥ 1, got {text!r}")
        return x

    return parse


def seeds_of(args: argparse.Namespace, default: int) -> list[int]:
    """The seeds of ``--seeds A:B | a,b,…``, ``--sweep N`` (from ``--seed`` or ``default``), or ``--seed``."""
    if args.seeds:
        lo, sep, hi = args.seeds.partition(":")
        try:
            if sep:
                a, b = int(lo), int(hi)
                if b <= a:
                    raise ValueError
                seeds = list(range(a, b))
            else:
                seeds = [int(x) for x in args.seeds.split(",")]
        except ValueError as exc:
            raise ConfigError(f"--seeds takes A:B (B > A) or a comma list, got {args.seeds!r}", "--seeds") from exc
        if any(s < 0 for s in seeds):
            raise ConfigError(f"seeds are integers ≥ 0, got {args.seeds!r}", "--seeds")
        return seeds
    if args.sweep is not None:
        if args.sweep < 1:
            raise ConfigError(f"--sweep takes a number of seeds ≥ 1, got {args.sweep}", "--sweep")
        base = args.seed if args.seed is not None else default
        return list(range(base, base + args.sweep))
    return [args.seed if args.seed is not None else default]


def stderr_console():
    """A rich console on stderr: progress bars never mix with ``--json`` on stdout."""
    from rich.console import Console

    return Console(stderr=True)


def print_summary(s: dict, out: Path) -> None:
    """The human-readable lines of a run directory's ``summary.json`` (``swarm sim``, ``swarm run``)."""

    def f(x: object, unit: str = "") -> str:
        return "never" if x is None else (f"{x:.3g}{unit}" if isinstance(x, float) else str(x))

    lines = [f"{s['scenario']}: {s.get('title', '')}"]
    if s.get("failure"):
        lines.append(f"  FAILED: {s['failure']}")
        print("\n".join(lines))
        return
    if s.get("diverged"):
        def who(d: dict) -> str:
            return (f"agent {d['agent']}" if d.get("agent") is not None else "the formation error") + f" at {d['t_s']:.2f} s"

        div = s["divergence"]
        if "seeds" in s:
            first = min(div, key=lambda d: d["t_s"])
            lines.append(f"  DIVERGED on {len(s['diverged_seeds'])}/{len(s['seeds'])} seeds {s['diverged_seeds']}; "
                         f"first: seed {first['seed']}, {who(first)} ({first['reason']})")
        else:
            reasons = sorted({d["reason"] for d in div})
            lines.append(f"  DIVERGED: {', '.join(who(d) for d in div[:8])}{' …' if len(div) > 8 else ''} ({'; '.join(reasons)})")
        lines.append("  no settle time (a diverged agent holds still from then on)")
    else:
        lines.append(f"  settled below 0.5 m at {f(s['settle_time_0p5_s'], ' s')}, below 0.1 m at {f(s['settle_time_0p1_s'], ' s')}")
    lines.append(
        f"  final error {f(s['final_error_m'], ' m')}; |v| ≤ {f(s['max_abs_v_m_s'], ' m/s')} (bounds {s['v_bounds']}), "
        f"|ω| ≤ {f(s['max_abs_omega_rad_s'], ' rad/s')} (bounds {s['omega_bounds']}), respected: {s['bounds_respected']}"
    )
    if s.get("collapsed"):
        c = s.get("collapse") or {}
        lines.append(
            f"  COLLAPSED: agents {c.get('closest_pair')} end {f(c.get('closest_distance_m'), ' m')} apart "
            f"(below {f(c.get('threshold_m'), ' m')}, a tenth of their targets' closest distance)"
            if c else f"  COLLAPSED on seeds {s.get('collapsed_seeds')}"
        )
    if s.get("mode") == "rotating" and s.get("desired_order") is not None:
        got = "none (collapsed)" if s.get("collapsed") and s.get("order") is None else s.get("order")
        lines.append(f"  order {got} (want {s.get('desired_order')}): correct {s['order_correct']}")
    if "converged_0p1" in s:
        lines.append(f"  {s['converged_0p1']}/{len(s['seeds'])} seeds below 0.1 m"
                     + (f"; diverged: seeds {s['diverged_seeds']}" if s.get("diverged_seeds") else ""))
    engine = f" ({s['engine']} engine)" if s.get("engine") else ""
    lines.append(f"  wall {s['wall_time_s']:.2f} s{engine}; results in {out}/")
    print("\n".join(lines))


EXIT_DIVERGED = 3
"""Exit status of ``swarm sim`` / ``swarm run`` when the run diverged (1: it failed, 2: bad input)."""


def run_exit_code(summary: dict) -> int:
    """0 for a run that ran to the end, 1 if it failed (``failure``), :data:`EXIT_DIVERGED` if it diverged."""
    if summary.get("failure"):
        return 1
    return EXIT_DIVERGED if summary.get("diverged") else 0
