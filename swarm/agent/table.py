"""Agent k's table of neighbour data: what each neighbour last published, when it arrived, and
which sensed neighbours count (range filter with hysteresis, ARCHITECTURE §4; staleness).

Shapes are per neighbour; rows are the packed layout of :mod:`swarm.core.laws` in the *sender's*
frame (they are rotated by :func:`swarm.core.laws.unpack_neighbours` with the sensed O_kj).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from swarm.proc.common import row_from_state
from swarm.transport.messages import AgentState, Relative

KEEP_STEPS = 6
"""Lockstep: messages kept per neighbour (a neighbour may already have published later steps)."""


class Entry:
    """One accepted AgentState; when it was received (monotonic s: staleness counts from it) and
    published (monotonic s, the same unless the receiver knows better: ages at use count from it);
    its packed row, converted on first use (:func:`swarm.proc.common.row_from_state`; a real-time
    agent receives states it never uses: superseded ones, and neighbours not, or not yet, in the
    range filter)."""

    __slots__ = ("_row", "message", "published_s", "received_s")

    def __init__(self, message: AgentState, row: np.ndarray | None, received_s: float, published_s: float | None = None) -> None:
        self.message = message
        self._row = row
        self.received_s = received_s
        self.published_s = received_s if published_s is None else published_s

    @property
    def row(self) -> np.ndarray:
        if self._row is None:
            self._row = row_from_state(self.message)
        return self._row


@dataclass
class Neighbour:
    entries: list[Entry] = field(default_factory=list)  # oldest first, at most KEEP_STEPS
    alive: bool | None = None  # from liveliness: None = not heard of yet
    in_range: bool = False  # hysteresis state of the range filter
    back_since: float = -math.inf  # when its data last came back after a gap: swarm.agent.delay.ramp_weight
    last_received: float | None = None  # the latest arrival (kept when a restart clears the entries)


class NeighbourTable:
    """Neighbour data of agent ``k``.

    Range filter (``r_in_m``/``r_out_m`` finite, i.e. a range-graph scenario): a sensed neighbour
    joins when its sensed range is below ``r_in_m`` and leaves beyond ``r_out_m``; the
    ``max_neighbours`` nearest of those in range are used, re-evaluated every ``update_every``
    steps (as :class:`swarm.sim.graphs.RangeGraph` does). With infinite radii every sensed
    neighbour counts (a switching-graph scenario: the plant senses the scheduled neighbours).

    Staleness: data older than ``stale_s`` (lockstep: in simulated time, ``(n − step)·dt``;
    real time: since arrival) is not used; a neighbour without usable data is left out of N̄_k.

    Gaps: a state that arrives more than ``gap_s`` after the one before it (a partition that
    healed, a restarted process) marks its neighbour as back since then (:meth:`back_since`; a
    real-time agent ramps it in again). The first state of a neighbour is not a return.
    """

    def __init__(self, k: int, *, r_in_m: float = math.inf, r_out_m: float = math.inf, max_neighbours: int = 1 << 30,
                 update_every: int = 1, stale_s: float = 0.5, gap_s: float = math.inf) -> None:
        self.k = k
        self.r_in = r_in_m
        self.r_out = r_out_m
        self.max_neighbours = max_neighbours
        self.update_every = max(1, update_every)
        self.stale_s = stale_s
        self.gap_s = gap_s
        self.nbrs: dict[int, Neighbour] = {}
        self._selected: list[int] | None = None
        self._in_range: set[int] = set()  # ids whose hysteresis state is in range (a table may know every agent)
        self.stale_uses = 0

    def _get(self, j: int) -> Neighbour:
        n = self.nbrs.get(j)
        if n is None:
            n = self.nbrs[j] = Neighbour()
        return n

    # ---- inputs ------------------------------------------------------------------------------------------
    def update(self, message: AgentState, now_s: float, row: np.ndarray | None = None, published_s: float | None = None) -> None:
        """Store an accepted AgentState of neighbour ``message.sender`` received at ``now_s`` (``row``:
        its packed row, if already computed; read-only, it may be shared between tables;
        ``published_s``: when it was published, if known, on the same clock)."""
        n = self._get(message.sender)
        if n.last_received is not None and now_s - n.last_received > self.gap_s:
            n.back_since = now_s
        n.last_received = now_s if n.last_received is None else max(n.last_received, now_s)
        entry = Entry(message, row, now_s, published_s)
        if message.step < 0:  # real time: only the latest is ever used, and validated seqs only move forward
            n.entries = [entry]
            return
        entries = n.entries
        if entries and entries[-1].message.step >= message.step:  # out of order, or a step again: keep them sorted
            entries = n.entries = [e for e in entries if e.message.step != message.step]
            entries.append(entry)
            entries.sort(key=lambda e: (e.message.step, e.message.seq))
        else:  # the usual case, a later step than any held: the same list as the sort makes
            entries.append(entry)
        del entries[:-KEEP_STEPS]

    def set_alive(self, j: int, alive: bool) -> None:
        n = self._get(j)
        n.alive = alive
        if alive:
            n.entries.clear()  # a restarted process: its old data is another life's

    def in_range(self, j: int) -> bool:
        """Whether the range filter's hysteresis holds ``j`` in range (as of the last :meth:`select`)."""
        return j in self._in_range

    def back_since(self, j: int) -> float:
        """When ``j``'s data last came back after a gap of more than ``gap_s`` (−inf: never), s."""
        n = self.nbrs.get(j)
        return n.back_since if n is not None else -math.inf

    def alive(self, j: int) -> bool:
        """Whether neighbour ``j`` is worth waiting for: not known to be gone."""
        n = self.nbrs.get(j)
        return n is None or n.alive is not False

    # ---- the range filter ----------------------------------------------------------------------------------
    def select(self, sensed: tuple[Relative, ...], step: int) -> list[Relative]:
        """The sensed neighbours that count, nearest first for a range filter, sensing order otherwise."""
        if math.isinf(self.r_in) and math.isinf(self.r_out):
            return [r for r in sensed if r.id != self.k and r.id != 0]
        by_id = {r.id: r for r in sensed if r.id != self.k and r.id != 0}
        if self._selected is None or step < 0 or step % self.update_every == 0:
            nbrs, r_in, r_out = self.nbrs, self.r_in, self.r_out
            for j in self._in_range.difference(by_id):  # no longer sensed: out of range
                nbrs[j].in_range = False
            in_range: set[int] = set()
            ranked = []
            for j, r in by_id.items():
                n = nbrs.get(j)
                if n is None:
                    n = nbrs[j] = Neighbour()
                d = r.range_m
                n.in_range = d < r_in or (n.in_range and d < r_out)
                if n.in_range:
                    in_range.add(j)
                    ranked.append((d, j))
            self._in_range = in_range
            ranked.sort()
            self._selected = [j for _, j in ranked[: self.max_neighbours]]
        return [by_id[j] for j in self._selected if j in by_id]

    # ---- use -----------------------------------------------------------------------------------------------
    def has_step(self, j: int, step: int) -> bool:
        n = self.nbrs.get(j)
        return n is not None and any(e.message.step == step for e in n.entries)

    def use(self, j: int, step: int, dt_s: float, now_s: float) -> Entry | None:
        """The data of ``j`` to use at lockstep step ``step`` (``step`` < 0: real time, the latest).

        Lockstep: the entry published for ``step`` if present, else the latest one before it,
        unless older than ``stale_s`` of simulated time. Real time: the latest, unless it arrived
        more than ``stale_s`` ago. None if nothing usable (j is then left out).
        """
        n = self.nbrs.get(j)
        if n is None or not n.entries:
            return None
        if step >= 0:
            usable = [e for e in n.entries if 0 <= e.message.step <= step]
            if not usable:
                return None
            e = usable[-1]
            if (step - e.message.step) * dt_s > self.stale_s + 1e-12:
                self.stale_uses += 1
                return None
            return e
        e = n.entries[-1]
        if now_s - e.received_s > self.stale_s:
            self.stale_uses += 1
            return None
        return e
