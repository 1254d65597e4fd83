"""A seed sweep on every core: the seeds split over worker processes, one :class:`SimRecord` back.

Seeds never interact: every per-seed quantity of a run (initial conditions, frames, flow splits,
weight resets, sensing noise) is drawn from that seed alone (counter-based draws,
:mod:`swarm.core.order`), and both engines compute each seed's lanes on their own. A batch split
into parts and merged is therefore the batch run at once, bit for bit
(``tests/sim/test_parallel.py``).

The parent runs the first part itself and forks one worker per other part (``fork`` start method:
a worker inherits the imported modules and the loaded compiled kernel, so it starts in
milliseconds instead of importing numba and loading the kernel again). Forking needs the
``fork`` start method (Linux); elsewhere, or with ``workers=1``, the batch runs in this process.
A worker gets no progress callback (the parent's part reports progress; its parts are as long).
Work that is per seed after the run (the analysis of :func:`swarm.run.simulate`) can be done in the
same processes, each on its own part (:func:`run_parts`' ``per_part``), so the parent does not do it
all alone after the merge.
"""

from __future__ import annotations

import copy
import dataclasses
import os
from collections.abc import Callable

import numpy as np

from swarm.errors import SwarmError
from swarm.sim.graphs import RangeGraph
from swarm.sim.simulator import InitialConditions, SimRecord, SimSetup, Simulator, resolve_engine

# how the SimRecord fields merge across parts: seed axis 1 (T, S, ...), seed axis 0 (S, ...), the
# same in every part (the reference and the time grid), or summed over parts
PER_SEED_T = ("r", "psi", "v", "omega", "theta_hat", "w", "holding", "clamped", "n_neighbours")
PER_SEED = ("v_extreme", "omega_extreme", "diverged_step", "safety_counts", "pair_min_m", "pair_min_t_s", "pair_min_pair",
            "comm_age_ticks", "comm_messages")
SHARED = ("t", "r0", "psi0", "psi_c", "G0", "pair_min_source")
SUMMED = ("clamped_steps",)

MIN_PARALLEL_S = 0.5
"""``workers="auto"`` splits a batch only when it would take at least this long in one process
(estimated: :func:`estimated_cost_s`); a fork and the transfer of a record cost ~10-50 ms."""


def available_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def can_fork() -> bool:
    import multiprocessing  # here, not at import: a one-process run (``swarm sim`` of one seed) never needs it

    return "fork" in multiprocessing.get_all_start_methods()


def estimated_cost_s(setup: SimSetup, engine: str) -> float:
    """A rough single-process time of ``setup`` (measured rates of docs/performance.md: ~0.4 µs per
    agent-tick compiled; ~300 µs per tick plus ~1 µs per agent-tick on numpy; ×8 for ``exact``)."""
    S, N = setup.initial.psi.shape
    steps = round(setup.duration / setup.dt)
    per_tick = S * N * 0.4e-6 if engine == "compiled" else 3e-4 + S * N * 1e-6
    return steps * per_tick * (8.0 if setup.discretisation == "exact" else 1.0)


def plan_workers(setup: SimSetup, workers: int | str, engine: str) -> int:
    """How many processes run ``setup``: ``workers`` (an int ≥ 1, at most one per seed) or ``"auto"``
    (every available core, when the batch is worth splitting: :data:`MIN_PARALLEL_S`)."""
    S = setup.initial.psi.shape[0]
    if workers == "auto":
        if S < 2 or not can_fork() or estimated_cost_s(setup, engine) < MIN_PARALLEL_S:
            return 1
        return max(1, min(available_cores(), S))
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be 'auto' or an int >= 1, got {workers!r}")
    return min(workers, S) if can_fork() else 1


def part_setup(setup: SimSetup, idx: np.ndarray) -> SimSetup:
    """``setup`` restricted to the seeds at positions ``idx`` (a fresh graph state for them)."""
    ini = setup.initial
    initial = InitialConditions(r=ini.r[idx], psi=ini.psi[idx], O=ini.O[idx], state_world=type(ini.state_world)(*(x[idx] for x in ini.state_world)))
    seeds = [setup.seeds[i] for i in idx] if setup.seeds else []
    graph = copy.deepcopy(setup.graph)
    if isinstance(graph, RangeGraph):  # hysteresis state from an earlier run of the same setup: its seeds only
        if graph._prev is not None:
            graph._prev = graph._prev[idx]
        if graph._prev_idx is not None:
            graph._prev_idx = (graph._prev_idx[0][idx], graph._prev_idx[1][idx])
    return dataclasses.replace(setup, initial=initial, seeds=seeds, graph=graph, rng_seed=seeds[0] if seeds else setup.rng_seed)


def merge_records(parts: list[SimRecord]) -> SimRecord:
    """The records of consecutive seed parts as one record (seeds in part order)."""
    known = set(PER_SEED_T + PER_SEED + SHARED + SUMMED)
    fields = [f.name for f in dataclasses.fields(SimRecord)]
    unknown = [f for f in fields if f not in known]
    if unknown:  # a new SimRecord field must say how it merges
        raise TypeError(f"merge_records: no merge rule for SimRecord field(s) {unknown}")
    if len(parts) == 1:
        return parts[0]
    out = {}
    for name in fields:
        values = [getattr(p, name) for p in parts]
        if name in PER_SEED_T:
            out[name] = np.concatenate(values, axis=1)
        elif name in PER_SEED:
            out[name] = np.concatenate(values, axis=0)
        elif name in SUMMED:
            out[name] = sum(values)
        else:
            out[name] = values[0]
    return SimRecord(**out)


PerPart = Callable[[SimSetup, SimRecord], object]


def _worker(setup: SimSetup, conn, per_part: PerPart | None) -> None:
    try:
        rec = Simulator(setup).run()
        conn.send(("ok", (rec, per_part(setup, rec) if per_part is not None else None)))
    except BaseException as exc:  # handed to the parent, which raises it
        conn.send(("error", exc))
    finally:
        conn.close()


def run_batch(setup: SimSetup, workers: int | str = "auto", progress: Callable[[float], None] | None = None) -> tuple[SimRecord, int]:
    """Run ``setup``'s seeds on ``workers`` processes (:func:`plan_workers`); returns the merged record
    and the number of processes used."""
    rec, n, _ = run_parts(setup, workers, progress)
    return rec, n


def run_parts(
    setup: SimSetup,
    workers: int | str = "auto",
    progress: Callable[[float], None] | None = None,
    per_part: PerPart | None = None,
    on_record: Callable[[SimRecord], None] | None = None,
) -> tuple[SimRecord, int, list]:
    """:func:`run_batch`, and ``per_part(part setup, part record)`` run on each part in the process that
    ran it (the parent's part in the parent; its result must pickle): returns the merged record, the
    number of processes, and the results of ``per_part`` in part order (seed order; one part, the
    whole ``setup``, when one process runs; empty without ``per_part``). ``on_record`` is called with
    the merged record as soon as there is one (in one process: before ``per_part``)."""
    engine = resolve_engine(setup)
    n = plan_workers(setup, workers, engine)
    if n == 1:
        rec = Simulator(setup).run(progress)
        if on_record is not None:
            on_record(rec)
        return rec, 1, ([per_part(setup, rec)] if per_part is not None else [])
    S = setup.initial.psi.shape[0]
    parts = [part_setup(setup, idx) for idx in np.array_split(np.arange(S), n)]
    if engine == "compiled":  # load (or compile) the kernel once, here: the workers inherit it
        Simulator(dataclasses.replace(part_setup(setup, np.arange(1)), duration=setup.dt)).run()
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    procs = []
    try:
        for part in parts[1:]:
            recv, send = ctx.Pipe(duplex=False)
            p = ctx.Process(target=_worker, args=(part, send, per_part), daemon=True)
            p.start()
            send.close()
            procs.append((p, recv))
        records = [Simulator(parts[0]).run(progress)]
        results = [per_part(parts[0], records[0])] if per_part is not None else []
        for p, recv in procs:
            try:
                status, value = recv.recv()
            except EOFError:
                p.join()
                raise SwarmError(f"a simulation worker process ended without a result (exit code {p.exitcode})") from None
            if status == "error":
                raise value
            records.append(value[0])
            if per_part is not None:
                results.append(value[1])
    finally:
        for p, recv in procs:
            recv.close()
            if p.is_alive():
                p.join(timeout=1.0)
            if p.is_alive():
                p.terminate()
                p.join()
    rec = merge_records(records)
    if on_record is not None:
        on_record(rec)
    return rec, n, results
