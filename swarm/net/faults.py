"""Faults on the wire: the ``[runtime.faults]`` schema and one model per link direction.

The models decide, for each packet (UDP) or segment (TCP) that enters a link at time t, when it
leaves, or that it never does. They hold no sockets and read no clock (numpy + stdlib only); the
proxies of :mod:`swarm.net.proxy` feed them arrival times and send at the times they return.
What each fault means on each transport (docs/network.md, "Fault model"):

- delay + jitter: UDP per packet, TCP per segment; FIFO (never before the packet ahead).
- loss (Bernoulli or Gilbert-Elliott): UDP drops the packet. TCP cannot lose bytes: a lost segment
  is a retransmission stall and everything behind it waits. The sender's recovery is modelled, not
  run: ``tcp_recovery = "rack"`` (default; a stream that keeps sending, so SACK/RACK-TLP detect the
  loss) resends 1.25 round trips after each lost transmission; ``"rto"`` (an idle stream, no SACK)
  resends after the retransmission timeout, doubling while the retransmissions are lost too.
- reorder: UDP holds the packet ``reorder_ms`` more and later ones overtake it; TCP delivers the
  segment ``reorder_ms`` late and the bytes behind it wait (head-of-line).
- duplicate: UDP sends a second copy right behind it; TCP's receiver discards the copy, which only
  costs bottleneck time.
- rate cap: a bottleneck at ``rate_kbit_s`` with a queue of ``queue_bytes``; UDP drops at the tail
  of a full queue, the TCP proxy stops reading (back-pressure into the sender, no drop).
- partition: UDP drops while the link is cut; TCP's retransmission timer backs off during the cut
  (200 ms + the round trip, doubling), so a segment comes after the heal, at the next attempt.

Seeding: every random choice of link ``index`` in ``direction`` (0: towards the router, 1: from it)
comes from ``numpy.random.default_rng([seed, FAULT_STREAM, index, direction, kind])``, one
generator per kind of fault, each drawn once for every packet or segment (kept or not), so the i-th
packet has the same delay whatever the loss: sweeps compare like with like.
"""

from __future__ import annotations

import bisect
import math
import re
from collections.abc import Mapping, Sequence
from typing import Annotated, Literal

import msgspec
import numpy as np

from swarm.errors import ConfigError

FAULT_STREAM = 23
"""The seed stream of the fault models (the initial conditions use 1-5, sensing noise 13, the world 17)."""

KIND_LOSS, KIND_DELAY, KIND_REORDER, KIND_DUPLICATE = range(4)

TCP_RTO_MIN_MS = 200.0
"""Linux's minimum retransmission timeout (TCP_RTO_MIN); the model's RTO is this plus the round trip."""

RACK_FLOOR_MS = 10.0
"""The shortest loss recovery of ``tcp_recovery = "rack"`` (a round trip of ~0 on loopback)."""

TCP_RTO_MAX_S = 120.0
"""Linux's maximum retransmission timeout (TCP_RTO_MAX): the back-off stops doubling there."""

FIFO_STEP_S = 1e-9
"""A FIFO packet leaves at least this long after the one ahead of it (so the send order is never a tie)."""

Prob = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
LossProb = Annotated[float, msgspec.Meta(ge=0.0, lt=1.0)]
NonNeg = Annotated[float, msgspec.Meta(ge=0.0)]
Pos = Annotated[float, msgspec.Meta(gt=0.0)]


class Base(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Every table rejects keys it does not know."""


class GilbertElliott(Base):
    """The four-parameter Gilbert-Elliott channel, per packet: a Markov chain of two states, Good and
    Bad; ``p`` = P(Good → Bad), ``r`` = P(Bad → Good) at each packet; a packet is lost with
    ``loss_good`` in Good and ``loss_bad`` in Bad (1 − k and 1 − h in Gilbert-Elliott's notation).
    Stationary loss: (r·loss_good + p·loss_bad)/(p + r)."""

    p: Prob
    r: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)]
    loss_good: Prob = 0.0
    loss_bad: Prob = 1.0


class Partition(Base):
    """The link is cut from ``start_s`` for ``duration_s`` (seconds since the run's epoch)."""

    start_s: NonNeg
    duration_s: Pos


class LinkFaults(Base):
    """One link's faults, applied to each of its two directions with separate random draws.

    ``delay_ms`` + jitter (``jitter_ms``: half-width of a uniform, or the standard deviation of a
    normal, ``jitter_distribution``; clamped at zero). ``loss``: the stationary loss rate, Bernoulli
    unless ``loss_burst_packets`` (mean burst length L) makes it a Gilbert channel (lost in Bad
    only, r = 1/L, p = loss·r/(1 − loss)); ``gilbert_elliott`` gives the full four parameters
    instead. ``reorder``: probability a packet is held back ``reorder_ms``. ``duplicate``:
    probability of a second copy. ``rate_kbit_s``: a bottleneck with a queue of ``queue_bytes``.
    ``partitions``: when the link is cut. TCP only: ``tcp_mss_bytes`` (the unit that is lost),
    ``tcp_recovery`` and ``tcp_retransmit_ms`` (the stall of a lost transmission; default: "rack"
    1.25 round trips, at least 10 ms; "rto" 200 ms + the round trip, doubling), the round trip
    taken as 2·delay_ms (module docstring).
    """

    delay_ms: NonNeg = 0.0
    jitter_ms: NonNeg = 0.0
    jitter_distribution: Literal["uniform", "normal"] = "uniform"
    loss: LossProb = 0.0
    loss_burst_packets: Annotated[float, msgspec.Meta(ge=1.0)] | None = None
    gilbert_elliott: GilbertElliott | None = None
    reorder: Prob = 0.0
    reorder_ms: Pos = 10.0
    duplicate: Prob = 0.0
    rate_kbit_s: Pos | None = None
    queue_bytes: Annotated[int, msgspec.Meta(ge=1500)] = 262144
    partitions: list[Partition] = []
    tcp_mss_bytes: Annotated[int, msgspec.Meta(ge=64, le=65535)] = 1448
    tcp_recovery: Literal["rack", "rto"] = "rack"
    tcp_retransmit_ms: Pos | None = None

    @property
    def ge(self) -> GilbertElliott | None:
        """The loss process as Gilbert-Elliott parameters (None: no loss)."""
        if self.gilbert_elliott is not None:
            return self.gilbert_elliott
        if self.loss == 0.0:
            return None
        if self.loss_burst_packets is None:  # Bernoulli: a chain that forgets its state (p + r = 1)
            return GilbertElliott(p=self.loss, r=1.0 - self.loss)
        r = 1.0 / self.loss_burst_packets
        return GilbertElliott(p=self.loss * r / (1.0 - self.loss), r=r)

    @property
    def mean_loss(self) -> float:
        """The stationary loss rate of :attr:`ge`."""
        ge = self.ge
        return 0.0 if ge is None else (ge.r * ge.loss_good + ge.p * ge.loss_bad) / (ge.p + ge.r)

    @property
    def rto_s(self) -> float:
        """The model's first retransmission timeout: Linux's minimum plus the round trip (2·delay_ms)."""
        return (TCP_RTO_MIN_MS + 2.0 * self.delay_ms) / 1000.0

    @property
    def retransmit_s(self) -> float:
        """The stall of a segment's first lost transmission (``tcp_recovery``, ``tcp_retransmit_ms``)."""
        if self.tcp_retransmit_ms is not None:
            return self.tcp_retransmit_ms / 1000.0
        if self.tcp_recovery == "rto":
            return self.rto_s
        return max(RACK_FLOOR_MS, 1.25 * 2.0 * self.delay_ms) / 1000.0

    @property
    def is_clean(self) -> bool:
        """No fault at all (the proxy then only copies bytes)."""
        return self == LinkFaults()


_LINK_FIELDS = frozenset(LinkFaults.__struct_fields__)


class Faults(LinkFaults):
    """``[runtime.faults]``: the profile of every link (the fields of :class:`LinkFaults`) plus which
    links exist and how they are reached. ``transport``: the children's Zenoh link to the router
    through the fault layer. ``links``: ``"agents"`` (every agent or agent host) or ``"all"`` (also
    the world and the reference). ``seed``: of the fault draws (default: the scenario's).
    ``link``: per-link overrides, ``[runtime.faults.link.agent3]``, fields of :class:`LinkFaults`
    that replace the profile's for that link only.
    """

    transport: Literal["tcp", "udp", "tcp+udp"] = "tcp"
    links: Literal["agents", "all"] = "agents"
    seed: int | None = None
    link: dict[str, dict[str, object]] = {}

    def profile(self, name: str) -> LinkFaults:
        """The faults of link ``name`` (the profile with its overrides)."""
        base = {f: getattr(self, f) for f in _LINK_FIELDS}
        over = self.link.get(name)
        if not over:
            return LinkFaults(**base)
        doc = msgspec.to_builtins({**base, **over})
        return _convert(doc, LinkFaults, f"$.runtime.faults.link.{name}")


def _convert(doc: object, typ: type, where: str):
    try:
        value = msgspec.convert(doc, type=typ, strict=True)
    except msgspec.ValidationError as exc:
        text, _, path = str(exc).rpartition(" - at `")
        if not text:
            text, path = str(exc), "$"
        raise ConfigError(text, where + path.rstrip("`").removeprefix("$")) from exc
    check_link_faults(value, where)
    return value


def check_link_faults(f: LinkFaults, where: str) -> None:
    """What the types cannot say (exclusive fields, partitions in order); ConfigError naming the field."""
    if f.gilbert_elliott is not None and (f.loss or f.loss_burst_packets is not None):
        raise ConfigError("give loss (and loss_burst_packets) or gilbert_elliott, not both", f"{where}.gilbert_elliott")
    if f.loss_burst_packets is not None:
        if f.loss == 0.0:
            raise ConfigError("loss_burst_packets needs a loss rate > 0", f"{where}.loss_burst_packets")
        if f.loss * (1.0 / f.loss_burst_packets) / (1.0 - f.loss) > 1.0:
            raise ConfigError(f"a mean burst of {f.loss_burst_packets} packets cannot reach a loss rate of {f.loss} "
                              f"(needs at least {f.loss / (1.0 - f.loss):.3g})", f"{where}.loss_burst_packets")
    last_end = -1.0
    for i, part in enumerate(f.partitions):
        if part.start_s < last_end:
            raise ConfigError("partitions must be in time order and must not overlap", f"{where}.partitions[{i}].start_s")
        last_end = part.start_s + part.duration_s


def faults_from_runtime(runtime: Mapping[str, object]) -> Faults | None:
    """The validated ``runtime.faults`` table of a scenario, or None when it has none (no fault layer).

    Raises ConfigError naming the field, e.g. ``$.runtime.faults.link.agent2.loss``.
    """
    doc = runtime.get("faults")
    if doc is None:
        return None
    if not isinstance(doc, dict):
        raise ConfigError("must be a table", "$.runtime.faults")
    faults = _convert(doc, Faults, "$.runtime.faults")
    for name, over in faults.link.items():
        unknown = sorted(set(over) - _LINK_FIELDS)
        if unknown:
            raise ConfigError(f"unknown field {unknown[0]!r} (a link override takes the fields of a link's faults)",
                              f"$.runtime.faults.link.{name}.{unknown[0]}")
        faults.profile(name)  # validates the merged profile, naming the override's path
    return faults


def faults_overrides(text: str | None) -> list[str]:
    """A ``--faults`` value → ``--set`` items under ``runtime.faults`` (validated with the scenario).

    ``"delay_ms=100,jitter_ms=20,partitions=[{start_s=30,duration_s=10}]"`` →
    ``["runtime.faults.delay_ms=100", "runtime.faults.jitter_ms=20", "runtime.faults.partitions=[...]"]``.
    Commas inside brackets or braces do not split. Values are TOML literals, never evaluated.
    """
    if text is None:
        return []
    items, depth, start = [], 0, 0
    for i, ch in enumerate(text + ","):
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
            if depth < 0:
                raise ConfigError(f"unbalanced {ch!r} in {text!r}", "--faults")
        elif ch == "," and depth == 0:
            item = text[start:i].strip()
            start = i + 1
            if not item:
                continue
            key, sep, value = item.partition("=")
            if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*", key.strip()):
                raise ConfigError(f"needs KEY=VALUE items separated by commas, got {item!r}", "--faults")
            items.append(f"runtime.faults.{key.strip()}={value.strip()}")
    if depth != 0:
        raise ConfigError(f"unbalanced brackets in {text!r}", "--faults")
    return items


# ---- the models ----------------------------------------------------------------------------------------------
def fault_rng(seed: int, index: int, direction: int, kind: int) -> np.random.Generator:
    """The generator of one kind of fault of one link direction (module docstring)."""
    return np.random.default_rng([seed, FAULT_STREAM, index, direction, kind])


class _Uniforms:
    """Uniform [0, 1) numbers from one generator, drawn 4096 at a time."""

    __slots__ = ("_buf", "_i", "_rng")

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._buf: list[float] = []
        self._i = 0

    def __call__(self) -> float:
        if self._i >= len(self._buf):
            self._buf = self._rng.random(4096).tolist()
            self._i = 0
        self._i += 1
        return self._buf[self._i - 1]


class LossProcess:
    """Gilbert-Elliott loss, one call per packet: ``lost()``. The chain starts in its stationary
    distribution; each packet is lost with its state's loss probability, then the state moves."""

    __slots__ = ("_u", "bad", "ge")

    def __init__(self, ge: GilbertElliott | None, rng: np.random.Generator) -> None:
        self.ge = ge
        self._u = _Uniforms(rng)
        self.bad = ge is not None and self._u() < ge.p / (ge.p + ge.r)

    def lost(self) -> bool:
        ge = self.ge
        if ge is None:
            return False
        u = self._u
        lost = u() < (ge.loss_bad if self.bad else ge.loss_good)
        self.bad = (u() >= ge.r) if self.bad else (u() < ge.p)
        return lost


class Schedule:
    """The partitions of a link: ``cut(t)`` and ``heal(t)`` (the end of the cut holding t)."""

    __slots__ = ("_ends", "_starts")

    def __init__(self, partitions: Sequence[Partition]) -> None:
        self._starts = [p.start_s for p in partitions]
        self._ends = [p.start_s + p.duration_s for p in partitions]

    def _at(self, t: float) -> int:
        i = bisect.bisect_right(self._starts, t) - 1
        return i if i >= 0 and t < self._ends[i] else -1

    def cut(self, t: float) -> bool:
        return self._at(t) >= 0

    def heal(self, t: float) -> float:
        i = self._at(t)
        return self._ends[i] if i >= 0 else t


class _Counters:
    __slots__ = ("bytes_in", "delivered", "duplicated", "lost", "packets_in", "partitioned", "queue_dropped",
                 "reordered", "retransmissions", "stall_max_s")

    def __init__(self) -> None:
        for name in self.__slots__:
            setattr(self, name, 0)
        self.stall_max_s = 0.0

    def as_dict(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in self.__slots__}


class _Direction:
    """What both transports share: the draws, the bottleneck, the FIFO release."""

    def __init__(self, faults: LinkFaults, seed: int, index: int, direction: int) -> None:
        self.faults = faults
        self.loss = LossProcess(faults.ge, fault_rng(seed, index, direction, KIND_LOSS))
        self._delay_rng = fault_rng(seed, index, direction, KIND_DELAY)
        self._delays: list[float] = []
        self._reorder = _Uniforms(fault_rng(seed, index, direction, KIND_REORDER))
        self._duplicate = _Uniforms(fault_rng(seed, index, direction, KIND_DUPLICATE))
        self.schedule = Schedule(faults.partitions)
        self.byte_s = 0.0 if faults.rate_kbit_s is None else 8.0 / (faults.rate_kbit_s * 1000.0)
        self.free_at = -math.inf  # when the bottleneck has sent everything admitted so far
        self.last_release = -math.inf
        self.counters = _Counters()

    def delay(self) -> float:
        """One propagation delay draw, s."""
        f = self.faults
        if f.jitter_ms == 0.0:
            return f.delay_ms / 1000.0
        if not self._delays:
            z = self._delay_rng.uniform(-1.0, 1.0, 4096) if f.jitter_distribution == "uniform" else self._delay_rng.standard_normal(4096)
            self._delays = np.maximum(0.0, f.delay_ms + f.jitter_ms * z)[::-1].tolist()
        return self._delays.pop() / 1000.0

    def reordered(self) -> bool:
        return self.faults.reorder > 0.0 and self._reorder() < self.faults.reorder

    def duplicated(self) -> bool:
        return self.faults.duplicate > 0.0 and self._duplicate() < self.faults.duplicate

    def backlog_bytes(self, t: float) -> float:
        """Bytes the bottleneck still has to send at t."""
        return 0.0 if self.byte_s == 0.0 else max(0.0, self.free_at - t) / self.byte_s


class DatagramModel(_Direction):
    """One direction of a UDP link: :meth:`admit` a packet, get its release times."""

    def admit(self, t: float, size: int) -> list[float]:
        """Release times (s, the clock of ``t``) of a packet of ``size`` bytes entering at ``t``: none
        if it is lost, two if it is duplicated."""
        c = self.counters
        c.packets_in += 1
        c.bytes_in += size
        delay, reordered, duplicated = self.delay(), self.reordered(), self.duplicated()  # drawn for every packet
        if self.schedule.cut(t):
            c.partitioned += 1
            return []
        if self.loss.lost():
            c.lost += 1
            return []
        if self.byte_s:
            start = max(t, self.free_at)
            if (start - t) / self.byte_s + size > self.faults.queue_bytes:
                c.queue_dropped += 1
                return []
            self.free_at = start + size * self.byte_s
            t = self.free_at
        release = t + delay
        if reordered:
            c.reordered += 1
            release += self.faults.reorder_ms / 1000.0  # held back; the FIFO behind it moves on
        else:  # strictly after the packet ahead: a timer queue may swap equal times, and Zenoh drops reordered frames
            release = max(release, self.last_release + FIFO_STEP_S)
            self.last_release = release
        out = [release]
        if duplicated:
            c.duplicated += 1
            out.append(release + FIFO_STEP_S)
        c.delivered += len(out)
        return out


class StreamModel(_Direction):
    """One direction of a TCP link: :meth:`admit` bytes read from the stream, get when each segment
    may be written on (in order: a stall holds everything behind it)."""

    def admit(self, t: float, size: int) -> list[tuple[float, int]]:
        """``[(release_s, n_bytes), ...]`` for ``size`` bytes read at ``t``, cut into segments of
        ``tcp_mss_bytes``; the n_bytes add up to ``size``."""
        c = self.counters
        f = self.faults
        out = []
        mss = f.tcp_mss_bytes
        for off in range(0, size, mss):
            n = min(mss, size - off)
            c.packets_in += 1
            c.bytes_in += n
            delay, reordered, duplicated = self.delay(), self.reordered(), self.duplicated()
            t_try = max(t, self.free_at) if self.byte_s else t
            rto, retransmit, back_off = f.rto_s, f.retransmit_s, f.tcp_recovery == "rto"
            first = t_try
            while True:
                sent = t_try + n * self.byte_s
                if self.schedule.cut(t_try):  # nothing is acknowledged: the timer backs off
                    c.partitioned += 1
                    t_try += rto
                    rto = min(2.0 * rto, TCP_RTO_MAX_S)
                elif self.loss.lost():
                    c.lost += 1
                    t_try += retransmit
                    if back_off:
                        retransmit = min(2.0 * retransmit, TCP_RTO_MAX_S)
                else:
                    break
                c.retransmissions += 1
            c.stall_max_s = max(c.stall_max_s, t_try - first)
            if duplicated:  # the receiver discards the copy; it took the bottleneck's time
                c.duplicated += 1
                sent += n * self.byte_s
            if self.byte_s:
                self.free_at = sent
            release = sent + delay
            if reordered:
                c.reordered += 1
                release += f.reorder_ms / 1000.0
            release = max(release, self.last_release)
            self.last_release = release
            c.delivered += 1
            out.append((release, n))
        return out


def link_models(faults: LinkFaults, protocol: Literal["tcp", "udp"], seed: int, index: int) -> tuple[_Direction, _Direction]:
    """The (towards the router, from the router) models of link ``index``."""
    cls = StreamModel if protocol == "tcp" else DatagramModel
    return cls(faults, seed, index, 0), cls(faults, seed, index, 1)
