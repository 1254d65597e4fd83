"""What every process of the swarm shares: scenario loading, lifecycle, and rows ↔ wire messages.

| function                 | what                                                                      |
|--------------------------|---------------------------------------------------------------------------|
| :func:`load`             | scenario + :class:`SimSetup` exactly as ``swarm sim`` builds it (seed, duration) |
| :func:`swarm_name`       | the key prefix name of a scenario (``swarm/<name>/…``)                     |
| :func:`state_message`    | a packed row of :mod:`swarm.core.laws` → :class:`AgentState` (sender's frame) |
| :func:`row_from_state`   | :class:`AgentState` → packed row (still in the sender's frame)            |
| :func:`reference_message`| reference samples at one time → :class:`ReferenceState` (world frame)     |
| :func:`row_from_reference`| :class:`ReferenceState` → the reference row of :func:`pack_reference`     |
| :class:`Lifecycle`       | SIGTERM/SIGINT → a stop event; parent watchdog; PR_SET_PDEATHSIG          |
| :class:`Samples`         | bounded samples of ages for p50/p99                                       |
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import gc
import os
import re
import signal
import sys
import time
from dataclasses import dataclass

import numpy as np

from swarm.config import Scenario, build_setup, load_scenario_with
from swarm.core import laws
from swarm.core.bounds import DerivedBounds
from swarm.sim.simulator import SimSetup
from swarm.transport.messages import AgentState, ReferenceState, boot_id

DEFAULT_PORT = 7447
DEFAULT_ROUTER = f"tcp/127.0.0.1:{DEFAULT_PORT}"
PR_SET_PDEATHSIG = 1


CMD_TIMEOUT_S = 0.5
"""A vehicle holds (v = ω = 0) once its latest command is older than this (``swarm world --cmd-timeout``;
a gateway's ``stale_after_s`` is the same 0.5 s by default)."""


@dataclass
class Loaded:
    scenario: Scenario
    text: str
    setup: SimSetup
    bounds: DerivedBounds
    seed: int


def load(config: str, seed: int | None = None, duration_s: float | None = None, overrides: list[str] | None = None) -> Loaded:
    """The scenario and its setup for one seed, built exactly as ``swarm sim --seed`` builds it."""
    sc, text = load_scenario_with(config, overrides or [])
    s = sc.seed if seed is None else seed
    setup, bounds = build_setup(sc, seeds=[s], duration_s=duration_s)
    return Loaded(sc, text, setup, bounds, s)


def swarm_name(sc: Scenario) -> str:
    """``runtime.name`` of the scenario if given, else its ``scenario`` id made key-safe."""
    name = str(sc.runtime.get("name", sc.scenario))
    name = re.sub(r"[^A-Za-z0-9_-]", "_", name).lstrip("_-") or "swarm"
    return name[:64]


def router_endpoint(text: str | None) -> tuple[str, int]:
    """``tcp/HOST:PORT`` or ``tls/HOST:PORT`` → (host, port); None → the default loopback router."""
    return router_address(text)[1:]


def router_address(text: str | None) -> tuple[str, str, int]:
    """``tcp/HOST:PORT``, ``udp/HOST:PORT`` or ``tls/HOST:PORT`` → (protocol, host, port); None → the default loopback router."""
    text = text or DEFAULT_ROUTER
    m = re.fullmatch(r"(tcp|udp|tls)/(\[[^\]]+\]|[^:/]+):(\d+)", text.strip())
    if m is None:
        from swarm.errors import ConfigError

        raise ConfigError(f"router endpoint {text!r} must look like tcp/127.0.0.1:7447 (or tls/… when secured)", "--router")
    return m.group(1), m.group(2).strip("[]"), int(m.group(3))


# ---- rows ↔ wire -----------------------------------------------------------------------------------------
_ROW_LAYOUT = (slice(8, 16), slice(16, 28))  # VEC_BLOCK, MAT_BLOCK as the converters below index them
if (laws.VEC_BLOCK, laws.MAT_BLOCK) != _ROW_LAYOUT:
    raise ImportError("swarm.proc.common's row converters hard-code the packed row layout of swarm.core.laws")


def state_message(
    k: int, seq: int, t_s: float, step: int, mode: str, row: np.ndarray, varpi_hat: float,
    flows: tuple[tuple[int, float], ...], holding: bool, ff_row: np.ndarray | None = None, hop: int | None = None,
) -> AgentState:
    """Agent k's packed row (WIDTH,) → AgentState; every vector/matrix/angle stays in k's frame.

    Scalar Python on ``row.tolist()`` (one conversion; per-field numpy indexing dominated a hosted
    agent's publication). The pairs [α, β] of the matrix block become row-major (G11, G12, G21, G22)
    as :func:`swarm.core.geometry.real_mat` does."""
    x = row.tolist()
    return AgentState(
        sender=k, seq=seq, t_s=max(0.0, float(t_s)), mode=mode, holding=bool(holding),
        d_star=x[0], phi_star=x[1], v_hat=x[2], v_hat_dot=x[3], psi_hat=x[4], psi_hat_dot=x[5], theta_hat=x[6], w=x[7],
        c_hat=(x[8], x[9]), z_hat=(x[10], x[11]), z_hat_dot=(x[12], x[13]), e_hat=(x[14], x[15]),
        G_hat=_real4(x, 16), G_hat_dot=_real4(x, 20), G_hat_ddot=_real4(x, 24),
        varpi_hat=float(varpi_hat), flows=flows, step=step, boot=boot_id(), ff=None if ff_row is None else _ff(ff_row.tolist()),
        hop=hop,
    )


def _ff(x: list[float]) -> tuple[float, ...]:
    """A packed row's derivative columns as AgentState.ff (v̂̇, ψ̂̇, ẑ̇x, ẑ̇y, Ĝ̈ row-major)."""
    return (x[3], x[5], x[12], x[13], *_real4(x, 24))


def ff_columns(m: AgentState) -> np.ndarray | None:
    """AgentState.ff → the packed row's derivative columns (swarm.agent.delay.derivative_columns order), or None."""
    f = m.ff
    if f is None:
        return None
    return np.array((f[0], f[1], f[2], f[3], *_pair4(f[4:8])))


def _real4(x: list[float], i: int) -> tuple[float, float, float, float]:
    """The pair [α, β] stored as x[i:i+4] = (Re α, Im α, Re β, Im β) → row-major (a, b, c, d)."""
    ar, ai, br, bi = x[i], x[i + 1], x[i + 2], x[i + 3]
    return (ar + br, bi - ai, ai + bi, ar - br)


def _pair4(G: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """Row-major (a, b, c, d) → (Re α, Im α, Re β, Im β): :func:`swarm.core.geometry.mat` for one matrix."""
    a, b, c, d = G
    return (0.5 * (a + d), 0.5 * (c - b), 0.5 * (a - d), 0.5 * (c + b))


def row_from_state(m: AgentState) -> np.ndarray:
    """AgentState → packed row (WIDTH,), in the sender's frame (rotate with unpack_neighbours)."""
    return np.array((
        m.d_star, m.phi_star, m.v_hat, m.v_hat_dot, m.psi_hat, m.psi_hat_dot, m.theta_hat, m.w,
        *m.c_hat, *m.z_hat, *m.z_hat_dot, *m.e_hat, *_pair4(m.G_hat), *_pair4(m.G_hat_dot), *_pair4(m.G_hat_ddot),
    ))  # fmt: skip


LOCKSTEP_AHEAD = 32
"""Lockstep: steps the reference publishes ahead of the world's tick (0.32 s of Sim I). A reshape
starts at the first step not yet published, so at most this many steps after it arrives."""

REFERENCES_KEPT = 2 * LOCKSTEP_AHEAD + 8
"""Lockstep: ReferenceStates a consumer keeps by step (the chunk ahead of it and a few behind)."""


def tick_due(n: int, published: int) -> bool:
    """Lockstep, in the world: send the reference its tick at step ``n`` when the reference has
    published only up to step ``published`` (−1: nothing yet)? At step 0, and whenever fewer than
    ``LOCKSTEP_AHEAD / 2`` steps from ``n`` on are published: the answer then arrives while the world
    still has steps in hand, and the reference wakes about once per ``LOCKSTEP_AHEAD / 2`` steps."""
    return n == 0 or published < n + LOCKSTEP_AHEAD // 2


def latest_by_step(by_step: dict, n: int):
    """The entry of ``by_step`` for the largest step ≤ ``n`` (None if there is none): the reference a
    lockstep consumer falls back to when step ``n``'s is missing (never one of a later step)."""
    best = max((m for m in by_step if m <= n), default=None)
    return None if best is None else by_step[best]


def keep_by_step(by_step: dict, step: int, item) -> None:
    """Store ``item`` under ``step`` and drop the oldest beyond :data:`REFERENCES_KEPT`."""
    by_step[step] = item
    while len(by_step) > REFERENCES_KEPT:
        del by_step[min(by_step)]



def reference_message(ref, i: int, seq: int, t_s: float, step: int, varpi0: float) -> ReferenceState:
    """Sample ``i`` of :class:`swarm.core.reference.ReferenceSamples` → ReferenceState (world frame)."""

    def v2(a: np.ndarray) -> tuple[float, float]:
        return (float(a[0]), float(a[1]))

    def m4(a: np.ndarray) -> tuple[float, float, float, float]:
        return (float(a[0, 0]), float(a[0, 1]), float(a[1, 0]), float(a[1, 1]))

    return ReferenceState(
        seq=seq, t_s=max(0.0, float(t_s)), step=step, r0=v2(ref.r0[i]), psi0=float(ref.psi0[i]),
        v0=float(ref.v0[i]), v0_dot=float(ref.v0_dot[i]), omega0=float(ref.omega0[i]), omega0_dot=float(ref.omega0_dot[i]),
        c0=v2(ref.c0[i]), c0_dot=v2(ref.c0_dot[i]), c0_ddot=v2(ref.c0_ddot[i]),
        G0=m4(ref.G0[i]), G0_dot=m4(ref.G0_dot[i]), G0_ddot=m4(ref.G0_ddot[i]), varpi0=float(varpi0), boot=boot_id(),
    )


def row_from_reference(m: ReferenceState) -> np.ndarray:
    """ReferenceState → the reference row of :func:`swarm.core.reference.pack_reference` (world frame):
    v0, v̇0, ψ0, ω0 in the scalar block, c0, ċ0, c̈0 in the first three vector slots, G0, Ġ0, G̈0
    in the matrix block (scalar Python, one array: a pinned agent converts one per tick)."""
    return np.array((
        0.0, 0.0, m.v0, m.v0_dot, m.psi0, m.omega0, 0.0, 0.0,
        *m.c0, *m.c0_dot, *m.c0_ddot, 0.0, 0.0, *_pair4(m.G0), *_pair4(m.G0_dot), *_pair4(m.G0_ddot),
    ))  # fmt: skip


# ---- statistics ------------------------------------------------------------------------------------------
class Samples:
    """The last ``maxlen`` samples of a quantity (e.g. ages at use, s) for percentiles.

    A numpy ring buffer: :meth:`add` is one store, :meth:`percentiles` one ``np.percentile`` call for
    several q (a host publishes the Status of hundreds of agents every second)."""

    def __init__(self, maxlen: int = 20000) -> None:
        self._buf = np.zeros(maxlen)
        self._max = maxlen
        self.count = 0

    def add(self, x: float) -> None:
        self._buf[self.count % self._max] = x
        self.count += 1

    def _kept(self, last: int | None = None) -> np.ndarray:
        n = min(self.count, self._max, last or self._max)
        end = self.count % self._max
        if n <= end:
            return self._buf[end - n:end]
        return np.concatenate((self._buf[self._max - (n - end):], self._buf[:end]))

    def percentile(self, q: float, last: int | None = None) -> float:
        """The q-th percentile of the kept samples, or of the ``last`` most recent ones (0 if none)."""
        return self.percentiles((q,), last)[0]

    def percentiles(self, qs: tuple[float, ...], last: int | None = None) -> list[float]:
        if not self.count:
            return [0.0] * len(qs)
        return [float(x) for x in np.percentile(self._kept(last), qs)]


# ---- lifecycle -------------------------------------------------------------------------------------------
GC_GEN0_THRESHOLD = 20_000
"""Allocations between two collections of the youngest generation in a running process (CPython: 700)."""


def freeze_heap() -> None:
    """Collect, then move every object alive now out of the cyclic garbage collector's reach
    (:func:`gc.freeze`), once a process is set up and before its loop starts.

    An agent process holds a large heap it never frees (numpy, numba and llvmlite, the scenario);
    without this, each full (generation 2) collection walks all of it. Measured in a 200-agent host
    before this: full collections paused the loop for 60-150 ms (the launcher's: up to 200 ms), which
    is a missed tick and a late neighbour state.

    Then a youngest-generation threshold of :data:`GC_GEN0_THRESHOLD` allocations instead of 700: a
    tick's garbage is freed by reference counting, but with 700 the objects a tick keeps for the
    next (messages, table entries, inputs) were promoted to the older generations and triggered
    full collections of 20-35 ms every few seconds in the same host.
    """
    gc.collect()
    gc.freeze()
    _, g1, g2 = gc.get_threshold()
    gc.set_threshold(GC_GEN0_THRESHOLD, g1, g2)


def die_with_parent() -> None:
    """``preexec_fn`` of every child: SIGTERM when the launcher dies (Linux PR_SET_PDEATHSIG)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError):  # non-glibc systems: the parent watchdog still works
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


def _wake(future: asyncio.Future) -> None:
    if not future.done():
        future.set_result(None)


class StopEvent(asyncio.Event):
    """An :class:`asyncio.Event` whose :meth:`sleep` ends early when it is set.

    ``await asyncio.wait_for(event.wait(), t)``, the usual way to sleep until a stop, costs a task,
    a timeout, a cancellation and about six event-loop callbacks each time; in a 20 Hz agent it was
    a tenth of the main thread's CPU (py-spy, docs/performance.md). :meth:`sleep` costs one future
    and one timer.
    """

    def __init__(self) -> None:
        super().__init__()
        self._sleepers: set[asyncio.Future] = set()

    def set(self) -> None:
        super().set()
        for future in list(self._sleepers):
            _wake(future)

    async def sleep(self, seconds: float) -> bool:
        """Sleep ``seconds`` (≤ 0: just yield), or less if the event is set meanwhile; True if it is set."""
        if self.is_set():
            return True
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        timer = loop.call_later(max(0.0, seconds), _wake, future)
        self._sleepers.add(future)
        try:
            await future
        finally:
            timer.cancel()
            self._sleepers.discard(future)
        return self.is_set()


async def wait_any(seconds: float, *events: StopEvent) -> None:
    """Until one of ``events`` is set or ``seconds`` pass (≤ 0: just yield): one future and one timer
    (the futures, timeout and cancellations of ``asyncio.wait`` cost a lockstep step several
    event-loop callbacks each time it waited for an input; docs/performance.md)."""
    if any(e.is_set() for e in events):
        return
    loop = asyncio.get_running_loop()
    future = loop.create_future()
    timer = loop.call_later(max(0.0, seconds), _wake, future)
    for e in events:
        e._sleepers.add(future)
    try:
        await future
    finally:
        timer.cancel()
        for e in events:
            e._sleepers.discard(future)


class Lifecycle:
    """A stop event set by SIGTERM/SIGINT, or by the parent watchdog when ``parent_pid`` is gone."""

    def __init__(self, parent_pid: int | None = None) -> None:
        self.stop = StopEvent()
        self.parent_pid = parent_pid
        self.reason = ""

    def install(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self.request, sig.name)

    def request(self, reason: str) -> None:
        if not self.stop.is_set():
            self.reason = reason
            self.stop.set()

    async def watchdog(self, period_s: float = 0.5) -> None:
        """Stop when the launcher that started this process is gone (its pid is no longer our parent)."""
        if self.parent_pid is None:
            return
        while not self.stop.is_set():
            if os.getppid() != self.parent_pid:
                self.request("launcher gone")
                return
            await self.stop.sleep(period_s)


class Pacer:
    """Fixed-rate deadlines on the monotonic clock for the real-time loops of agents and hosts.

    When a wait finds the loop more than one period behind, the missed periods are counted and the
    schedule re-anchors at now, so a stalled loop does not fire a burst of catch-up ticks.

    ``phase`` (a fraction of the period, :mod:`swarm.agent.phases`): deadlines fall where the wall
    clock ``time.time()`` is ``phase`` of a period past a multiple of the period, so processes
    sharing a clock tick in a chosen order; re-anchoring keeps the phase. None: wherever the loop
    started.
    """

    def __init__(self, period_s: float, stop: StopEvent, phase: float | None = None) -> None:
        self.period = period_s
        self.stop = stop
        self.phase = phase
        self.deadline = self._anchor() - (period_s if phase is not None else 0.0)

    def _anchor(self) -> float:
        """Now on the monotonic clock, moved forward to the next instant of the phase if there is one."""
        now = time.monotonic()
        if self.phase is None:
            return now
        return now + (self.phase * self.period - time.time()) % self.period

    async def wait(self) -> int | None:
        """Sleep until the next deadline; return the periods missed (normally 0), or None once ``stop`` is set."""
        self.deadline += self.period
        delay = self.deadline - time.monotonic()
        missed = 0
        if delay < -self.period:
            missed = int(-delay / self.period)
            self.deadline = self._anchor()
            delay = self.deadline - time.monotonic()
        return None if await self.stop.sleep(delay) else missed

