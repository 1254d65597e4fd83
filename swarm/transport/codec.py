"""Encode, decode and validate wire messages; count what is rejected and why.

| check          | reason        | where                                                               |
|----------------|---------------|---------------------------------------------------------------------|
| size, msgpack  | ``decode``    | empty, > :data:`MAX_PAYLOAD_BYTES`, not msgpack, not the schema      |
| NaN / ±inf     | ``non_finite`` | any float anywhere (bounds in :mod:`.messages` fail on NaN, in C) |
| out of range   | ``magnitude`` | any number outside its bound (table in ``docs/protocol.md``)         |
| tag vs key     | ``type``      | a valid message of another type than the key carries                 |
| sender vs key  | ``sender``    | the id in the message is not the id in the key                       |
| age            | ``stale``     | optional: ``now_s − t_s > max_age_s``                                |
| sequence       | ``seq``       | replayed, far out of order or too far ahead (:class:`SequenceTracker`) |
| sequence       | ``reordered`` | a network drop, not a reject: overtaken, at most ~5 s of the stream behind |
| key            | ``key``       | the key itself is malformed (:meth:`SwarmKeys.parse`)                |

Batches (SensingBatch, CommandBatch on ``host/<lo>-<hi>/...``): the batch itself passes the checks above
(its ``host`` must be the key's; its ``seq`` is tracked per host), with its items kept undecoded
(:data:`MAX_BATCH_PAYLOAD_BYTES`); then each item is checked by :meth:`Validator.item` exactly as the
per-agent message is (decode, bounds, type, sequence per agent), its agent id must be one of the host's
(``sender``), and a reject names the item: ``$.items[3].v_m_s``. A bad item is dropped and counted;
the others are used.

Checks run in that order and the first failure wins; the tracker only advances on a message that
passed everything else. The happy path is two msgspec calls and a few comparisons: every
range check is a msgspec constraint evaluated while decoding; only a rejected payload pays for
finding out *why* (it is decoded a second time, untyped, to look for non-finite numbers).

``reordered`` is dropped like a reject but counted apart (:data:`NETWORK_DROPS`, ``drop_<reason>``
in a Status, ``network_drops`` in summary.json): a message overtaken by a newer one of the same
stream is what a lossy radio link does (a best-effort state on the UDP link overtaking one that a
TCP link held back), not bad input, and it is not used (a late state is worse than a lost one).
"""

from __future__ import annotations

import logging
import math
import re
import time
from collections import Counter
from collections.abc import Callable, Container, Hashable
from operator import attrgetter
from typing import Annotated

import msgspec

from swarm.errors import MessageError
from swarm.transport.keys import Kind, ParsedKey, SwarmKeys
from swarm.transport.messages import (
    ARRAY_MESSAGES,
    MAX_BATCH,
    AgentState,
    ArrayMessage,
    BootId,
    Command,
    CommandBatch,
    HostName,
    MapMessage,
    Message,
    Pose,
    ReferenceState,
    Reshape,
    Sensing,
    SensingBatch,
    Seq,
    Status,
    Step,
    TimeS,
    Version,
    agent_who,
)

MAX_PAYLOAD_BYTES = 128 * 1024
"""Largest payload decoded at all (a Sensing with 1024 neighbours is about 40 KiB)."""

MAX_BATCH_PAYLOAD_BYTES = 8 * 1024 * 1024
"""Largest batch payload decoded at all (each of its items is held to :data:`MAX_PAYLOAD_BYTES` too)."""

REASONS = ("decode", "non_finite", "magnitude", "type", "sender", "stale", "seq", "key")
"""Every reject reason, in the order the checks run (``key`` comes from key parsing)."""

NETWORK_DROPS = frozenset({"reordered"})
"""Reasons a message is dropped that are the network's doing, not bad input: counted as
``drop_<reason>`` in a Status (:meth:`RejectCounter.as_status_counters`), not as a reject."""

log = logging.getLogger("swarm.transport")

ENCODER = msgspec.msgpack.Encoder()
"""The shared encoder (reuse it: building one per message costs more than encoding)."""

PARSED_KEYS_KEPT = 4096
"""Valid keys a :class:`Validator` remembers parsed (only keys that parsed: a bad key is parsed, and
rejected, every time)."""

ARRAY_DECODER = msgspec.msgpack.Decoder(ArrayMessage)
MAP_DECODER = msgspec.msgpack.Decoder(MapMessage)

KIND_TO_TYPE: dict[Kind, type] = {
    Kind.STATE: AgentState,
    Kind.CMD: Command,
    Kind.POSE: Pose,
    Kind.SENSING: Sensing,
    Kind.STATUS: Status,
    Kind.PROC_STATUS: Status,
    Kind.REFERENCE: ReferenceState,
    Kind.RESHAPE: Reshape,
    Kind.HOST_SENSING: SensingBatch,
    Kind.HOST_CMD: CommandBatch,
}
"""The one message type each key kind carries (liveliness keys carry none)."""

ITEM_KIND: dict[type, Kind] = {Sensing: Kind.SENSING, Command: Kind.CMD}
"""A batch item's type → the key kind whose sequence tracker it shares (an item is the per-agent message)."""


_RawItems = Annotated[tuple[msgspec.Raw, ...], msgspec.Meta(max_length=MAX_BATCH)]


class _RawBatch(msgspec.Struct, array_like=True, frozen=True, kw_only=True, tag_field="type"):
    """A batch's header with its items left as msgpack (each validated on its own: Validator.item): the
    one layout of :class:`SensingBatch` and :class:`CommandBatch`, each subclass naming its type's tag
    (msgspec puts a subclass's tag first and then the fields, as for the typed batch: the same bytes)."""

    v: Version
    host: HostName
    seq: Seq
    t_s: TimeS
    step: Step
    items: _RawItems = ()
    boot: BootId = 0


class _RawSensingBatch(_RawBatch, tag="sensing_batch"):
    """:class:`SensingBatch`, items undecoded."""


class _RawCommandBatch(_RawBatch, tag="command_batch"):
    """:class:`CommandBatch`, items undecoded."""


for _typed, _raw in ((SensingBatch, _RawSensingBatch), (CommandBatch, _RawCommandBatch)):
    assert _typed.__struct_fields__ == _raw.__struct_fields__, _raw  # one layout on the wire
RAW_BATCH_DECODERS: dict[type, msgspec.msgpack.Decoder] = {
    SensingBatch: msgspec.msgpack.Decoder(_RawSensingBatch), CommandBatch: msgspec.msgpack.Decoder(_RawCommandBatch)}
"""Batch type → a decoder of its header (bounds checked) with its items undecoded."""


_ARRAY_HEADS = frozenset([*range(0x90, 0xA0), 0xDC, 0xDD])
_MAP_HEADS = frozenset([*range(0x80, 0x90), 0xDE, 0xDF])
_BOUND_ERROR = re.compile(r"Expected `(?:float|int)` (?:>=|<=|>|<) ")


def encode(message: Message) -> bytes:
    """msgpack bytes of ``message`` (array for the high-rate structs, map for Reshape/Status)."""
    return ENCODER.encode(message)


def _has_non_finite(tree: object) -> bool:
    """Any NaN or ±inf in an untyped msgpack tree (lists, dicts, scalars), iteratively."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, float):
            if not math.isfinite(node):
                return True
        elif isinstance(node, list):
            stack.extend(node)
        elif isinstance(node, dict):
            stack.extend(node.keys())
            stack.extend(node.values())
    return False


def _classify(payload: bytes, exc: msgspec.ValidationError) -> tuple[str, str]:
    """Why a payload that is msgpack failed the schema (non_finite, magnitude or decode), and msgspec's
    text with the path named by field: ``$[6][0]`` of an array message becomes ``r_world_m[0]``."""
    try:
        tree = msgspec.msgpack.decode(payload)
    except msgspec.DecodeError:
        return "decode", str(exc)
    text = _name_path(tree, str(exc))
    if _has_non_finite(tree):
        return "non_finite", text
    if _BOUND_ERROR.match(str(exc)):
        return "magnitude", text
    return "decode", text


_TAG_FIELDS = {m.__struct_config__.tag: m.__struct_fields__ for m in ARRAY_MESSAGES}
_ARRAY_PATH = re.compile(r"`\$\[(\d+)\]")


def _name_path(tree: object, text: str) -> str:
    """msgspec's ``… - at `$[i]…``` for an array message, with element i named (element 0 is the tag)."""
    match = _ARRAY_PATH.search(text)
    if not (match and isinstance(tree, list) and tree and isinstance(tree[0], str)):
        return text
    fields = _TAG_FIELDS.get(tree[0])
    i = int(match.group(1))
    if fields is None or not 1 <= i <= len(fields):
        return text
    return f"{text} (field {fields[i - 1]} of {tree[0]})"


_ITEM_PATH = re.compile(r"`\$\[(\d+)\]([^`]*)`")


def decode_item(raw: bytes | memoryview | msgspec.Raw, index: int) -> Message:
    """Decode and range-check item ``index`` of a batch as :func:`decode_any` does a message; a failure's
    text names the item's field: ``… - at `$.items[3].v_m_s```."""
    raw = memoryview(raw)  # a msgspec.Raw, bytes: no copy
    n = len(raw)
    if n == 0 or n > MAX_PAYLOAD_BYTES or raw[0] not in _ARRAY_HEADS:
        raise MessageError("decode", f"$.items[{index}]: {n} bytes, not a message (limit {MAX_PAYLOAD_BYTES})")
    try:
        return ARRAY_DECODER.decode(raw)
    except msgspec.ValidationError as exc:
        reason, _ = _classify(bytes(raw), exc)
        text = str(exc)
        try:
            tree = msgspec.msgpack.decode(raw)
        except msgspec.DecodeError:
            tree = None
        match = _ITEM_PATH.search(text)
        fields = _TAG_FIELDS.get(tree[0]) if isinstance(tree, list) and tree and isinstance(tree[0], str) else None
        if match and fields and 1 <= int(match.group(1)) <= len(fields):
            where = f"`$.items[{index}].{fields[int(match.group(1)) - 1]}{match.group(2)}`"
            text = text[:match.start()] + where + text[match.end():]
        else:
            text = f"$.items[{index}]: {text}"
        raise MessageError(reason, text) from None
    except msgspec.DecodeError as exc:
        raise MessageError("decode", f"$.items[{index}]: {exc}") from None


def decode_any(payload: bytes) -> Message:
    """Decode and range-check a payload of any message type (no key checks).

    Raises MessageError with reason ``decode``, ``non_finite`` or ``magnitude``.
    """
    n = len(payload)
    if n == 0 or n > MAX_PAYLOAD_BYTES:
        raise MessageError("decode", f"payload of {n} bytes (limit 1..{MAX_PAYLOAD_BYTES})")
    head = payload[0]
    if head in _ARRAY_HEADS:
        decoder = ARRAY_DECODER
    elif head in _MAP_HEADS:
        decoder = MAP_DECODER
    else:
        raise MessageError("decode", f"payload starts with 0x{head:02x}, not a msgpack array or map")
    try:
        return decoder.decode(payload)
    except msgspec.ValidationError as exc:
        raise MessageError(*_classify(payload, exc)) from None
    except msgspec.DecodeError as exc:
        raise MessageError("decode", str(exc)) from None


_SENDER_FIELD: dict[type, Callable[[Message], Hashable]] = {
    AgentState: attrgetter("sender"),
    Sensing: attrgetter("agent"),
    Command: attrgetter("agent"),
    Pose: attrgetter("agent"),
    ReferenceState: lambda _message: 0,
    Reshape: attrgetter("issued_by"),
    Status: attrgetter("who"),
    SensingBatch: attrgetter("host"),
    CommandBatch: attrgetter("host"),
}


def sender_of(message: Message) -> Hashable:
    """The identity a message claims: an agent id (0 for ReferenceState), or a name (Reshape, Status)."""
    field = _SENDER_FIELD.get(type(message))
    if field is None:
        raise TypeError(f"not a wire message: {type(message).__name__}")
    return field(message)


def _check(message: Message, expected_type: type, key_sender: int | None, now_s: float | None,
           max_age_s: float | None) -> Hashable:
    """The checks of :func:`decode` after decoding (MessageError, not counted); the sender's identity."""
    if type(message) is not expected_type:
        raise MessageError("type", f"{type(message).__name__} where {expected_type.__name__} belongs")
    claimed = _SENDER_FIELD[expected_type](message)
    if key_sender is not None:
        # a Status names its sender "agent/<k>"; a reshape key carries no agent id
        expected_claim = agent_who(key_sender) if expected_type is Status else key_sender
        if claimed != expected_claim or expected_type is Reshape:
            raise MessageError("sender", f"{expected_type.__name__} from {claimed!r} on the key of {key_sender}")
    if max_age_s is not None and now_s is not None and now_s - message.t_s > max_age_s:
        raise MessageError("stale", f"t_s {message.t_s} is {now_s - message.t_s:.3g} s old")
    return claimed


MAX_RATE_HZ = 1000.0
"""Fastest a sender publishes on one stream (messages per second), for the jump bound of
:class:`SequenceTracker`: far above any tick rate (20-100 Hz), below what a forger needs."""

JUMP_SLACK = 64
"""Messages a stream may skip at once whatever the time since its last accepted message (a drained
inbox, a dropped burst)."""

REORDER_WINDOW = 64
"""Messages behind its stream's last accepted ``seq`` a message is always counted as ``reordered`` (a
network drop) rather than ``seq`` (a reject); to it the stream's own messages of the last
:data:`REORDER_WINDOW_S` are added. Farther behind, or equal (a replay), is a reject."""

REORDER_WINDOW_S = 5.0
"""Seconds of a stream's messages (at its mean rate since it began) a message may be behind and still
be ``reordered``: a multilink session reopened for its lost UDP link (``Bus.watch_links``) keeps
the old one 3 s, and its TCP link may release what it held ~1 s after the new link took over
(measured: 97 behind at 100 Hz, issue 16's acceptance, 17 Dec)."""

CONFIRM = 3
"""Consecutive consistent messages after which a rejected stream replaces the accepted one."""

TAKEOVER_QUIET_S = 0.1
"""A rejected run *behind* the accepted stream replaces it only once the stream has accepted nothing
for this long too (two periods at 20 Hz): a burst of old messages that a stalled TCP link delivers
at once, while the UDP link keeps the stream advancing, is a reordering, not the genuine stream."""

RESHAPE_SEQ_RATE_HZ = 1e6
"""``swarm reshape`` counts ``seq`` in microseconds of its clock (one message per process), so the
reshape tracker's jump bound allows 10⁶ per second."""


class _Stream:
    """One (sender, boot) sequence stream: the last accepted ``seq`` and when (tracker clock, s);
    ``candidates``: rejected streams that might be the genuine one (None until one is seen);
    ``seq0``/``at0``: where and when it began (or was last taken over), for its mean rate."""

    __slots__ = ("at", "at0", "candidates", "seq", "seq0")

    def __init__(self, seq: int, at: float) -> None:
        self.seq = self.seq0 = seq
        self.at = self.at0 = at
        self.candidates: list[_Candidate] | None = None

    def restart(self, seq: int, at: float) -> None:
        self.seq = self.seq0 = seq
        self.at = self.at0 = at
        self.candidates = None


class _Candidate:
    """A run of rejected messages with consistently increasing ``seq``; ``count``: how many of them
    arrived since the stream last accepted anything."""

    __slots__ = ("at", "count", "seq")

    def __init__(self, seq: int, at: float) -> None:
        self.seq = seq
        self.at = at
        self.count = 1


class SequenceTracker:
    """Accepted ``seq`` per (sender, boot) stream, such that no message can push a sender's accepted
    sequence out of its reach.

    - **Streams.** Each message names its sender (the id in its key, which the router's access
      control authenticates when security is on) and the boot id of the sending process
      (:func:`swarm.transport.messages.boot_id`, 0 if not given). Every (sender, boot) pair is its
      own stream; the first message of a new stream is accepted, so a restarted process (a new
      boot id) is accepted at once, and a forged message under another boot id cannot touch the
      genuine stream. A sender keeps at most ``boots_per_sender`` streams (the least recently
      accepted one is forgotten; its sender's next message then starts it afresh).
    - **Bounded jumps.** A message advances its stream only if ``last < seq ≤ last + jump_slack +
      max_rate_hz·Δt`` (Δt: time since the stream last accepted, on ``clock``). Equal is a replay,
      lower is out of order, beyond the bound is too far ahead: none of them is used. A message at
      most ``reorder_window`` + the stream's messages of ``reorder_window_s`` behind is ``reordered`` (MessageError("reordered"), a network drop:
      :data:`NETWORK_DROPS`), and so is one beyond the bound but at most that window *ahead* (the
      stream has just accepted a burst a stalled TCP link released late, so the time since its last
      accepted message says nothing of how far the sender is: measured, 84 ahead at 20 Hz after a
      ~4 s stall, issue 16's acceptance in CI, 18 Dec); it is still not used, and it starts a
      candidate run as any refused message does. A replay, farther behind or farther ahead is
      MessageError("seq"), a reject. So one forged ``seq = 2⁶³ − 1`` is refused and changes nothing.
    - **Recovery.** A rejected message starts or extends a *candidate* run (the one whose last seq
      precedes it within the same bound). A candidate that collects ``confirm`` consecutive
      messages while the stream accepts nothing else (and, for a run behind the stream, once the
      stream has accepted nothing for ``takeover_quiet_s``) replaces the stream's sequence (counted in
      :attr:`recoveries`). A forged message inside the bound is accepted once and makes the
      genuine messages look out of order, but the genuine run then takes the stream back after
      ``confirm`` messages (2 rejected at a 20 Hz tick: 100 ms), while a stream that keeps
      advancing is never displaced by a candidate.
    - **Restarts without a boot id** (revision-1 senders, boot 0): ``seq < restart_below`` (a new
      process counting from 0) is accepted when the sender's liveliness token re-appeared since
      (:meth:`note_restart`) or its stream accepted nothing for more than ``silence_s``; otherwise
      the recovery rule still takes the new count within ``confirm`` messages.
    - **Reordered, or displaced?** Nothing in a sequence tells a run that takes its stream back after
      a forgery inside the bound from the live flow of a sender whose faster path died (its last
      message via UDP, the rest ~0.5 s behind via TCP: measured, issue 16's partition run). Both
      drop a few messages as ``reordered`` and end in a takeover, counted in :attr:`recoveries`
      (``seq_recoveries`` in a Status and in summary.json), so either shows; neither is a reject.

    Memory is bounded: ``candidates_per_stream`` runs per stream (the shortest, then oldest, is
    dropped for a new one) and ``max_streams`` streams in all (beyond that the older half is
    forgotten).
    """

    def __init__(
        self,
        *,
        restart_below: int = 16,
        silence_s: float = 2.0,
        max_rate_hz: float = MAX_RATE_HZ,
        jump_slack: int = JUMP_SLACK,
        reorder_window: int = REORDER_WINDOW,
        reorder_window_s: float = REORDER_WINDOW_S,
        confirm: int = CONFIRM,
        takeover_quiet_s: float = TAKEOVER_QUIET_S,
        boots_per_sender: int = 4,
        candidates_per_stream: int = 4,
        max_streams: int = 1 << 16,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if confirm < 1 or boots_per_sender < 1 or candidates_per_stream < 1 or max_streams < 2:
            raise ValueError("confirm, boots_per_sender, candidates_per_stream must be >= 1 and max_streams >= 2")
        self.restart_below = restart_below
        self.silence_s = silence_s
        self.max_rate_hz = float(max_rate_hz)
        self.jump_slack = jump_slack
        self.reorder_window = reorder_window
        self.reorder_window_s = reorder_window_s
        self.confirm = confirm
        self.takeover_quiet_s = takeover_quiet_s
        self.boots_per_sender = boots_per_sender
        self.candidates_per_stream = candidates_per_stream
        self.max_streams = max_streams
        self.restarts = 0
        self.recoveries = 0
        self._clock = clock
        self._streams: dict[tuple[Hashable, int], _Stream] = {}
        self._boots: dict[Hashable, list[int]] = {}  # a sender's boot ids, in the order their streams began
        self._armed: set[Hashable] = set()

    def check(self, sender: Hashable, seq: int, boot: int = 0) -> None:
        """Accept ``seq`` of ``sender``'s stream ``boot`` (and remember it) or raise MessageError("seq")."""
        now = self._clock()
        stream = self._streams.get((sender, boot))
        if stream is None:
            self._begin(sender, boot, seq, now)
            return
        last = stream.seq
        if last < seq <= last + self.jump_slack + self.max_rate_hz * (now - stream.at):
            stream.seq = seq
            stream.at = now
            return
        if seq < self.restart_below and seq <= last and (sender in self._armed or now - stream.at > self.silence_s):
            self._armed.discard(sender)
            stream.restart(seq, now)
            self.restarts += 1
            return
        if self._follow(stream, seq, now):
            self.recoveries += 1
            return
        window = self._reorder_window(stream)
        if last - window <= seq < last:
            raise MessageError("reordered", f"overtaken: seq {seq} from {sender!r} (boot {boot}) after {last}")
        if last < seq <= last + window:  # the stream just took a stalled path's late burst: the fast path is this far ahead
            raise MessageError("reordered", f"ahead of a late burst: seq {seq} from {sender!r} (boot {boot}) after {last}")
        what = "replayed" if seq == last else "out of order" if seq < last else "too far ahead"
        raise MessageError("seq", f"{what}: seq {seq} from {sender!r} (boot {boot}) after {last}")

    def _follow(self, stream: _Stream, seq: int, now: float) -> bool:
        """Extend (or start) the candidate run ``seq`` continues; True if it takes the stream over."""
        candidates = stream.candidates
        if candidates is None:
            candidates = stream.candidates = []
        best = None
        for c in candidates:
            if c.seq < seq <= c.seq + self.jump_slack + self.max_rate_hz * (now - c.at) and (best is None or c.seq > best.seq):
                best = c
        if best is None:
            if len(candidates) >= self.candidates_per_stream:
                candidates.remove(min(candidates, key=lambda c: (c.count, c.at)))
            best = _Candidate(seq, now)
            candidates.append(best)
        else:
            if best.at < stream.at:  # the stream accepted something since: count again from here
                best.count = 0
            best.count += 1
            best.seq, best.at = seq, now
        if best.count < self.confirm or (seq < stream.seq and now - stream.at < self.takeover_quiet_s):
            return False
        stream.restart(seq, now)
        return True

    def _reorder_window(self, stream: _Stream) -> float:
        """How far behind ``stream``'s last ``seq`` a message is ``reordered``: ``reorder_window`` plus
        the stream's mean rate since it began times ``reorder_window_s``."""
        span = stream.at - stream.at0
        rate = (stream.seq - stream.seq0) / span if span > 0.5 else 0.0
        return self.reorder_window + min(rate, self.max_rate_hz) * self.reorder_window_s

    def _begin(self, sender: Hashable, boot: int, seq: int, now: float) -> None:
        boots = self._boots.get(sender)
        if boots is None:
            boots = self._boots[sender] = []
        elif boots:
            self.restarts += 1  # a new incarnation of a known sender
            self._armed.discard(sender)
            if len(boots) >= self.boots_per_sender:
                stalest = min(boots, key=lambda b: self._streams[sender, b].at)
                boots.remove(stalest)
                del self._streams[sender, stalest]
        boots.append(boot)
        self._streams[sender, boot] = _Stream(seq, now)
        if len(self._streams) > self.max_streams:
            self._forget_older_half()

    def _forget_older_half(self) -> None:
        by_age = sorted(self._streams.items(), key=lambda item: item[1].at)
        for (sender, boot), _ in by_age[: len(by_age) - self.max_streams // 2]:
            del self._streams[sender, boot]
            boots = self._boots[sender]
            boots.remove(boot)
            if not boots:
                del self._boots[sender]
                self._armed.discard(sender)

    def note_restart(self, sender: Hashable) -> None:
        """The sender's liveliness token (re-)appeared: its next low ``seq`` counts as a restart."""
        if sender in self._boots:
            self._armed.add(sender)

    def forget(self, sender: Hashable) -> None:
        """Drop everything known about ``sender``; its next message is accepted as a first one."""
        for boot in self._boots.pop(sender, ()):
            del self._streams[sender, boot]
        self._armed.discard(sender)

    def last(self, sender: Hashable, boot: int | None = None) -> int | None:
        """The last accepted ``seq`` of ``sender`` (of its stream ``boot``; by default of the stream
        that accepted most recently), or None."""
        if boot is not None:
            stream = self._streams.get((sender, boot))
            return None if stream is None else stream.seq
        streams = [self._streams[sender, b] for b in self._boots.get(sender, ())]
        return max(streams, key=lambda s: s.at).seq if streams else None

    def streams(self) -> int:
        """How many (sender, boot) streams are tracked."""
        return len(self._streams)


class RejectCounter(Counter[str]):
    """Dropped messages per reason (a :class:`collections.Counter`; missing reasons read 0): rejects,
    and the network's drops (:data:`NETWORK_DROPS`), which :meth:`rejects` and :meth:`drops` split."""

    def record(self, error: MessageError) -> None:
        """Count ``error`` under its reason."""
        self[error.reason] += 1

    def rejects(self) -> dict[str, int]:
        """The rejects (bad input) per reason, without the network's drops."""
        return {reason: n for reason, n in self.items() if reason not in NETWORK_DROPS and n}

    def drops(self) -> dict[str, int]:
        """The network's drops per reason (:data:`NETWORK_DROPS`)."""
        return {reason: n for reason, n in self.items() if reason in NETWORK_DROPS and n}

    def as_status_counters(self, prefix: str = "reject_") -> dict[str, int]:
        """``{"reject_<reason>": n, "drop_<reason>": n}`` for :attr:`Status.counters`."""
        return {f"{'drop_' if reason in NETWORK_DROPS else prefix}{reason}": n for reason, n in self.items()}


def split_status_counters(counters: dict[str, int]) -> tuple[dict[str, int], dict[str, int]]:
    """A Status's counters → (rejects per reason, network drops per reason), from their prefixes."""
    rejects = {key[len("reject_"):]: n for key, n in counters.items() if key.startswith("reject_")}
    drops = {key[len("drop_"):]: n for key, n in counters.items() if key.startswith("drop_")}
    return rejects, drops


def log_first_reject(key: str, error: MessageError) -> None:
    """For :class:`Validator`'s ``on_first_reject``: the first dropped message of each reason, with its
    key and why (the field and the bound), once per reason, to the process's log."""
    kind = "dropped by the network" if error.reason in NETWORK_DROPS else "rejected"
    log.warning("%s (%s) %s: %s (logged once per reason)", kind, error.reason, key, error)


def decode(
    payload: bytes,
    expected_type: type,
    key_sender: int | None,
    *,
    tracker: SequenceTracker | None = None,
    counter: RejectCounter | None = None,
    now_s: float | None = None,
    max_age_s: float | None = None,
) -> Message:
    """Decode ``payload`` received on a key that carries ``expected_type`` from ``key_sender``.

    ``key_sender``: the agent id in the key (None for keys without one). ``tracker``: the sequence
    tracker of this stream (one per key kind; None skips the seq check). ``counter``: counts the
    reason of a reject before the MessageError is raised. ``now_s``/``max_age_s``: both given,
    a message older than ``max_age_s`` (in the sender's ``t_s`` clock) is rejected as ``stale``.
    """
    try:
        message = decode_any(payload)
        sender = _check(message, expected_type, key_sender, now_s, max_age_s)
        if tracker is not None:
            tracker.check(sender, message.seq, message.boot)
    except MessageError as error:
        if counter is not None:
            counter[error.reason] += 1
        raise
    return message


class Validator:
    """Everything a subscriber needs between ``(key, payload)`` and a trusted message.

    Parses the key with ``keys``, picks the expected type, checks that the message's sender is the
    key's (the agent id; a Status's ``who``; a Reshape's ``issued_by``, the operator of its key), and
    decodes with one :class:`SequenceTracker` per key kind, counting rejects in :attr:`counter`. Feed liveliness
    events to :meth:`note_alive` so restarted agents are recognised.
    """

    def __init__(
        self,
        keys: SwarmKeys,
        counter: RejectCounter | None = None,
        *,
        restart_below: int = 16,
        silence_s: float = 2.0,
        max_age_s: float | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_first_reject: Callable[[str, MessageError], None] | None = None,
    ) -> None:
        self.keys = keys
        self.counter = RejectCounter() if counter is None else counter
        self.first_rejects: dict[str, str] = {}
        """The first reject of each reason, ``"<key>: <why>"`` (why names the field and the bound)."""
        self.on_first_reject = on_first_reject
        self.max_age_s = max_age_s
        self.trackers = {
            kind: SequenceTracker(restart_below=restart_below, silence_s=silence_s, clock=clock,
                                  max_rate_hz=RESHAPE_SEQ_RATE_HZ if kind is Kind.RESHAPE else MAX_RATE_HZ)
            for kind in KIND_TO_TYPE
        }
        self._parsed: dict[str, tuple[ParsedKey, type]] = {}  # keys seen before (a subscriber sees few)

    def __call__(self, key: str, payload: bytes, now_s: float | None = None) -> tuple[ParsedKey, Message]:
        """Validate one received sample; raise MessageError (already counted) if it is rejected."""
        known = self._parsed.get(key)
        if known is None:
            try:
                parsed = self.keys.parse(key)
                expected = KIND_TO_TYPE.get(parsed.kind)
                if expected is None:
                    raise MessageError("key", f"{key!r} carries no message")
            except MessageError as error:
                self._reject(key, error)
                raise
            if len(self._parsed) >= PARSED_KEYS_KEPT:  # a flood of distinct keys: start again
                self._parsed.clear()
            self._parsed[key] = parsed, expected
        else:
            parsed, expected = known
        try:  # decode(), with one tracker per key kind
            raw = RAW_BATCH_DECODERS.get(expected)
            message = decode_any(payload) if raw is None else self._batch(raw, payload, expected)
            if raw is not None and message.host != parsed.name:
                raise MessageError("sender", f"{expected.__name__} of host {message.host!r} on the key of {parsed.name!r}")
            sender = _check(message, expected, parsed.agent, now_s, self.max_age_s) if raw is None else message.host
            if parsed.kind is Kind.PROC_STATUS and message.who != parsed.name:
                raise MessageError("sender", f"Status from {message.who!r} on the key of {parsed.name!r}")
            if parsed.kind is Kind.RESHAPE and message.issued_by != parsed.name:
                raise MessageError("sender", f"Reshape issued by {message.issued_by!r} on the key of operator {parsed.name!r}")
            self.trackers[parsed.kind].check(sender, message.seq, message.boot)
        except MessageError as error:
            self._reject(key, error)
            raise
        return parsed, message

    @staticmethod
    def _batch(decoder: msgspec.msgpack.Decoder, payload: bytes, expected: type):
        """A batch's header, bounds checked, with its items undecoded (:meth:`item` checks each)."""
        n = len(payload)
        if n == 0 or n > MAX_BATCH_PAYLOAD_BYTES:
            raise MessageError("decode", f"batch payload of {n} bytes (limit 1..{MAX_BATCH_PAYLOAD_BYTES})")
        try:
            return decoder.decode(payload)
        except msgspec.ValidationError as exc:
            reason, text = _classify(payload, exc)
            try:
                tree = msgspec.msgpack.decode(payload)
            except msgspec.DecodeError:
                tree = None
            tag = tree[0] if isinstance(tree, list) and tree and isinstance(tree[0], str) else None
            if tag in _TAG_FIELDS and tag != expected.__struct_config__.tag:
                raise MessageError("type", f"{tag} where {expected.__name__} belongs") from None
            raise MessageError(reason, text) from None
        except msgspec.DecodeError as exc:
            raise MessageError("decode", str(exc)) from None

    def item(self, key: str, raw: bytes | memoryview | msgspec.Raw, index: int, expected: type, allowed: Container[int],
             now_s: float | None = None) -> Message:
        """Item ``index`` of a batch received on ``key`` (validated by :meth:`__call__`), checked exactly as
        the per-agent message of type ``expected`` (Sensing, Command) would be on its own key: decoded and
        bounded, of that type, its agent one of ``allowed`` (the host's: else ``sender``), its ``seq``
        in that agent's stream of the per-agent key kind (:data:`ITEM_KIND`). Raise MessageError (counted)."""
        try:
            message = decode_item(raw, index)
            if type(message) is not expected:
                raise MessageError("type", f"$.items[{index}]: {type(message).__name__} where {expected.__name__} belongs")
            sender = _check(message, expected, None, now_s, self.max_age_s)
            if sender not in allowed:
                raise MessageError("sender", f"$.items[{index}]: {expected.__name__} of agent {sender} in a batch of {key!r} "
                                             "(not one of that host's agents)")
            self.trackers[ITEM_KIND[expected]].check(sender, message.seq, message.boot)
        except MessageError as error:
            self._reject(key, error)
            raise
        return message

    def items(self, key: str, batch, expected: type, allowed: Container[int], now_s: float | None = None):
        """The good items of ``batch`` (a SensingBatch or CommandBatch received on ``key``), each checked by
        :meth:`item`, in order; a bad item is counted there and left out, the others are still given."""
        for i, raw in enumerate(batch.items):
            try:
                yield self.item(key, raw, i, expected, allowed, now_s)
            except MessageError:
                continue

    def reject(self, key: str, error: MessageError) -> None:
        """Count a reject found by the caller (e.g. a batch of a host not in the run): as :meth:`__call__`'s own."""
        self._reject(key, error)

    def _reject(self, key: str, error: MessageError) -> None:
        """Count a reject; remember (and report to ``on_first_reject``) the first of each reason."""
        self.counter[error.reason] += 1
        if error.reason not in self.first_rejects:
            self.first_rejects[error.reason] = f"{key}: {error}"
            if self.on_first_reject is not None:
                self.on_first_reject(key, error)

    def note_alive(self, key: str, alive: bool) -> None:
        """A liveliness event for ``alive/agent/<k>``: on appearance arm the restart rule for k."""
        parsed = self.keys.parse(key)
        if parsed.kind is not Kind.ALIVE or not alive:
            return
        for kind, tracker in self.trackers.items():
            tracker.note_restart(agent_who(parsed.agent) if kind is Kind.STATUS else parsed.agent)
