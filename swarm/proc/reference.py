"""``swarm reference``: agent 0. Integrates r0, ψ0 (:func:`swarm.core.reference.integrate_reference`),
samples every signal with exact derivatives (:func:`swarm.core.reference.sample_signals`) and
publishes :class:`ReferenceState`; applies operator :class:`Reshape` messages online as
:class:`ReshapeEvent` blends starting at the current time (C², so Ġ0 and G̈0 stay bounded).

Lockstep: the world's tick for step n (its Sensing on ``agent/0/sensing``) makes the reference
publish every step up to n + :data:`LOCKSTEP_AHEAD` not yet published, exactly on the grid t = m·dt
(one integration over the whole chunk), so the values are the simulator's and neither the world nor
an agent waits for the reference: the world ticks only when fewer than half of those steps are left
(:func:`tick_due`), so the reference wakes about once per ``LOCKSTEP_AHEAD / 2`` steps instead of
every step, and its samples reach the world, the hosts and the recorder in bursts. Real time: published at ``rate_hz`` with
t = wall-clock time since the run's epoch (t = 0 until the epoch).

Reshapes arrive on every operator's key (``reference/reshape/*``; ``issued_by`` is the key's
operator, docs/security.md). Each blend starts on the dt grid, at step s = the first step not yet
published (lockstep) or the first grid point at or after now (real time): t_start = s·dt. The
reference acknowledges each in its Status counters (``reshape_<i>_at_step``, ``_seq``, ``_boot``
for the last :data:`RESHAPE_ACKS_KEPT`), so the launcher's recorder, which computes the reference
itself from the scenario and the reshapes it saw (swarm/proc/launcher.py), starts each blend at
the same instant.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time

import numpy as np

from swarm.core.reference import ReshapeEvent, integrate_reference, sample_signals
from swarm.errors import MessageError
from swarm.proc.common import LOCKSTEP_AHEAD, Lifecycle, Loaded, reference_message, swarm_name
from swarm.transport.codec import Validator, log_first_reject
from swarm.transport.keys import SwarmKeys
from swarm.transport.messages import Reshape, Status, boot_id
from swarm.transport.session import Bus

RESHAPE_ACKS_KEPT = 16
"""Reshapes acknowledged in each Status (the latest; a Status goes out every second)."""

SINGULAR_DET = 1e-9
"""A reshape target with |det| below this is refused (a formation cannot be squashed to a line)."""


def reshape_target(msg: Reshape) -> tuple[float, float, float, float] | None:
    """The target multiplier of a validated Reshape, or None if it is singular (refused)."""
    a, b, c, d = msg.G_target
    return None if abs(a * d - b * c) < SINGULAR_DET else (a, b, c, d)


class ReferenceProcess:
    def __init__(self, loaded: Loaded, bus: Bus, life: Lifecycle, *, clock: str = "lockstep", rate_hz: float = 50.0,
                 epoch: float | None = None, name: str | None = None) -> None:
        self.spec = loaded.setup.reference
        self.dt = loaded.setup.dt
        self.bus, self.life, self.clock, self.rate_hz = bus, life, clock, rate_hz
        self.epoch = epoch if epoch is not None else time.time()
        self.keys = SwarmKeys(name or swarm_name(loaded.scenario))
        self.runtime = loaded.scenario.runtime
        self.validator = Validator(self.keys, on_first_reject=log_first_reject)
        self.r0 = np.asarray(self.spec.r0_0, dtype=float)
        self.psi0 = float(self.spec.psi0_0)
        self.t = 0.0
        self.step = -1  # last published lockstep step
        self.seq = 0
        self.status_seq = 0
        self.reshapes_applied = 0
        self.reshape_log: list[str] = []  # every reshape applied: when, to what, and who issued it
        self.reshape_acks: list[tuple[int, int, int, int]] = []  # (index, start step, seq, boot) of the latest
        self.ticked = asyncio.Event()
        self.tick_step = -1

    # ---- inputs ----------------------------------------------------------------------------------------
    def on_tick(self, key: str, payload: bytes) -> None:
        try:
            _, msg = self.validator(key, payload)
        except MessageError:
            return
        if msg.step > self.tick_step:
            self.tick_step = msg.step
            self.ticked.set()

    def on_reshape(self, key: str, payload: bytes) -> None:
        try:
            _, msg = self.validator(key, payload)
        except MessageError:
            return
        target = reshape_target(msg)
        if target is None:
            self.validator.counter["singular"] += 1
            return
        # lockstep: the first step not yet published; real time: the first grid point from now on
        now = max(self.t, time.time() - self.epoch)
        at_step = self.step + 1 if self.clock == "lockstep" else max(0, math.ceil(now / self.dt))
        start = at_step * self.dt
        ev = ReshapeEvent(start, float(msg.over_s), target)
        self.spec = dataclasses.replace(self.spec, reshapes=(*self.spec.reshapes, ev))
        self.reshape_acks = [*self.reshape_acks, (self.reshapes_applied, at_step, msg.seq, msg.boot)][-RESHAPE_ACKS_KEPT:]
        self.reshapes_applied += 1
        a, b, c, d = target
        self.reshape_log.append(f"t={start:.2f}s reshape to ({a:g}, {b:g}, {c:g}, {d:g}) over {msg.over_s:g} s "
                                f"issued by {msg.issued_by!r} (boot {msg.boot:x})")

    # ---- output ----------------------------------------------------------------------------------------
    def advance_to(self, t: float) -> None:
        if t > self.t:
            r, p = integrate_reference(self.spec, np.array([self.t, t]), self.r0, self.psi0)
            self.r0, self.psi0, self.t = r[-1], float(p[-1]), t

    def publish(self, step: int) -> None:
        ref = sample_signals(self.spec, np.array([self.t]), self.r0[None, :], np.array([self.psi0]))
        msg = reference_message(ref, 0, self.seq, self.t, step, self.spec.varpi0)
        self.seq += 1
        self.bus.publish(self.keys.reference_state(), msg)

    def publish_step(self, n: int) -> None:
        """Publish every step after the last published one up to ``n``: one integration over the grid
        m·dt of the whole chunk (:func:`integrate_reference`), then one ReferenceState per step."""
        if n <= self.step:
            return
        steps = np.arange(self.step + 1, n + 1)
        grid = steps * self.dt
        if grid[0] > self.t:
            r, p = integrate_reference(self.spec, np.concatenate([[self.t], grid]), self.r0, self.psi0)
            r, p = r[1:], p[1:]
        else:  # step 0 at t = 0: the start itself
            r, p = integrate_reference(self.spec, grid, self.r0, self.psi0)
        ref = sample_signals(self.spec, grid, r, p)
        for i, m in enumerate(steps.tolist()):
            self.bus.publish(self.keys.reference_state(), reference_message(ref, i, self.seq, float(grid[i]), m, self.spec.varpi0))
            self.seq += 1
        self.r0, self.psi0, self.t, self.step = r[-1], float(p[-1]), float(grid[-1]), n

    def status(self, state: str = "running") -> None:
        c = {"published": self.seq, "reshapes_applied": self.reshapes_applied, "step": max(self.step, 0)}
        c.update(self.validator.counter.as_status_counters())
        for i, at_step, seq, boot in self.reshape_acks:
            c.update({f"reshape_{i}_at_step": at_step, f"reshape_{i}_seq": seq, f"reshape_{i}_boot": boot})
        self.bus.publish(self.keys.proc_status("reference"), Status(
            who="reference", seq=self.status_seq, t_s=max(0.0, time.time() - self.epoch), state=state, counters=c,
            detail="; ".join(self.reshape_log[-8:])[:1024], boot=boot_id()))
        self.status_seq += 1

    async def lockstep(self) -> None:
        while not self.life.stop.is_set():
            if self.tick_step >= 0 and self.tick_step + LOCKSTEP_AHEAD > self.step:
                self.publish_step(self.tick_step + LOCKSTEP_AHEAD)
            self.ticked.clear()
            await _either(self.ticked, self.life.stop, 1.0)

    async def realtime(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self.life.stop.is_set():
            self.advance_to(max(0.0, time.time() - self.epoch))
            self.publish(-1)
            next_t += period
            next_t = max(next_t, time.monotonic() - period)
            await self.life.stop.sleep(next_t - time.monotonic())

    async def status_loop(self) -> None:
        while not self.life.stop.is_set():
            self.status()
            await self.life.stop.sleep(1.0)

    async def run(self) -> None:
        self.bus.subscribe(self.keys.sensing(0), self.on_tick)
        self.bus.subscribe(self.keys.all_reshapes(), self.on_reshape)
        from swarm.proc.sessions import state_reliability

        self.bus.publisher(self.keys.reference_state(), reliability=state_reliability(self.runtime, self.clock))
        self.bus.declare_token(self.keys.alive(0))
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self.lockstep() if self.clock == "lockstep" else self.realtime(), name="reference-loop")
            tg.create_task(self.status_loop(), name="reference-status")
            tg.create_task(self.life.watchdog(), name="reference-watchdog")
        self.status("stopped")


async def _either(a: asyncio.Event, b: asyncio.Event, timeout: float) -> None:
    fa = asyncio.ensure_future(a.wait())
    fb = asyncio.ensure_future(b.wait())
    try:
        await asyncio.wait({fa, fb}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
    finally:
        fa.cancel()
        fb.cancel()


def check_reshape(scale: float | None, matrix: str | None, over: float) -> tuple[float, float, float, float]:
    """Validate ``swarm reshape`` inputs → the target multiplier (row-major); ConfigError on bad input."""
    from swarm.errors import ConfigError

    if (scale is None) == (matrix is None):
        raise ConfigError("give exactly one of --scale S or --matrix a,b,c,d", "--scale/--matrix")
    if not (isinstance(over, float | int) and math.isfinite(over) and over > 0):
        raise ConfigError(f"--over must be a finite number of seconds > 0, got {over!r}", "--over")
    if scale is not None:
        if not math.isfinite(scale) or scale == 0.0:
            raise ConfigError(f"--scale must be finite and non-zero, got {scale!r}", "--scale")
        target = (scale, 0.0, 0.0, scale)
    else:
        try:
            vals = tuple(float(x) for x in matrix.split(","))
        except ValueError as exc:
            raise ConfigError(f"--matrix takes four numbers a,b,c,d, got {matrix!r}", "--matrix") from exc
        if len(vals) != 4:
            raise ConfigError(f"--matrix takes four numbers a,b,c,d, got {len(vals)}", "--matrix")
        if not all(math.isfinite(v) for v in vals):
            raise ConfigError(f"--matrix entries must be finite, got {matrix!r}", "--matrix")
        a, b, c, d = vals
        if abs(a * d - b * c) < 1e-9:
            raise ConfigError(f"--matrix {matrix!r} is singular (det = {a * d - b * c:g})", "--matrix")
        target = vals
    if max(abs(x) for x in target) > 1e4:
        raise ConfigError("reshape entries must be within ±1e4", "--scale/--matrix")
    return target
