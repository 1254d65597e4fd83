"""Encode, decode and validate wire messages; count what is rejected and why.

| check          | reason        | where                                                               |
|----------------|---------------|---------------------------------------------------------------------|
| size, msgpack  | ``decode``    | empty, > :data:`MAX_PAYLOAD_BYTES`, not msgpack, not the schema      |
| NaN / ±inf     | ``non_finite`` | any float anywhere (bounds in :mod:`.messages` fail on NaN, in C) |
| out of range   | ``magnitude`` | any number outside its bound (table in ``docs/protocol.md``)         |
| tag vs key     | ``type``      | a valid message of another type than the key carries                 |
| sender vs key  | ``sender``    | the id in the message is not the id in the key                       |
| age            | ``stale``     | optional: ``now_s − t_s > max_age_s``                                |
| sequence       | ``seq``       | replayed or out-of-order ``seq`` (:class:`SequenceTracker`)          |
| key            | ``key``       | the key itself is malformed (:meth:`SwarmKeys.parse`)                |

Checks run in that order and the first failure wins; the tracker only advances on a message that
passed everything else. The happy path is two msgspec calls and a few comparisons: every
range check is a msgspec constraint evaluated while decoding; only a rejected payload pays for
finding out *why* (it is decoded a second time, untyped, to look for non-finite numbers).
"""

from __future__ import annotations

import math
import re
import time
from collections import Counter
from collections.abc import Callable, Hashable
from operator import attrgetter

import msgspec

from swarm.errors import MessageError
from swarm.transport.keys import Kind, ParsedKey, SwarmKeys
from swarm.transport.messages import (
    ARRAY_MESSAGES,
    AgentState,
    ArrayMessage,
    Command,
    MapMessage,
    Message,
    Pose,
    ReferenceState,
    Reshape,
    Sensing,
    Status,
    agent_who,
)

MAX_PAYLOAD_BYTES = 128 * 1024
"""Largest payload decoded at all (a Sensing with 1024 neighbours is about 40 KiB)."""

REASONS = ("decode", "non_finite", "magnitude", "type", "sender", "stale", "seq", "key")
"""Every reject reason, in the order the checks run (``key`` comes from key parsing)."""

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
}
"""The one message type each key kind carries (liveliness keys carry none)."""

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


class SequenceTracker:
    """The last accepted ``seq`` per sender, with a restart rule.

    A message is accepted if its ``seq`` is greater than the sender's last accepted one. A ``seq``
    that does not advance is a replay (equal) or out of order (lower) and raises MessageError("seq"),
    unless it is a *restart*: ``seq < restart_below`` (a new process counting from 0) and either
    the sender's liveliness token re-appeared since its last accepted message (:meth:`note_restart`)
    or nothing was accepted from it for more than ``silence_s`` seconds of ``clock``.
    """

    def __init__(
        self,
        *,
        restart_below: int = 16,
        silence_s: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.restart_below = restart_below
        self.silence_s = silence_s
        self.restarts = 0
        self._clock = clock
        self._last: dict[Hashable, tuple[int, float]] = {}
        self._armed: set[Hashable] = set()

    def check(self, sender: Hashable, seq: int) -> None:
        """Accept ``seq`` from ``sender`` (and remember it) or raise MessageError("seq")."""
        now = self._clock()
        last = self._last.get(sender)
        if last is None or seq > last[0]:
            self._last[sender] = (seq, now)
            return
        if seq < self.restart_below and (sender in self._armed or now - last[1] > self.silence_s):
            self._armed.discard(sender)
            self._last[sender] = (seq, now)
            self.restarts += 1
            return
        what = "replayed" if seq == last[0] else "out of order"
        raise MessageError("seq", f"{what}: seq {seq} from {sender!r} after {last[0]}")

    def note_restart(self, sender: Hashable) -> None:
        """The sender's liveliness token (re-)appeared: its next low ``seq`` counts as a restart."""
        if sender in self._last:
            self._armed.add(sender)

    def forget(self, sender: Hashable) -> None:
        """Drop everything known about ``sender``; its next message is accepted as a first one."""
        self._last.pop(sender, None)
        self._armed.discard(sender)

    def last(self, sender: Hashable) -> int | None:
        """The last accepted ``seq`` of ``sender``, or None."""
        entry = self._last.get(sender)
        return None if entry is None else entry[0]


class RejectCounter(Counter[str]):
    """Rejected messages per reason (a :class:`collections.Counter`; missing reasons read 0)."""

    def record(self, error: MessageError) -> None:
        """Count ``error`` under its reason."""
        self[error.reason] += 1

    def as_status_counters(self, prefix: str = "reject_") -> dict[str, int]:
        """``{"reject_<reason>": n}`` for :attr:`Status.counters`."""
        return {f"{prefix}{reason}": n for reason, n in self.items()}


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
            tracker.check(sender, message.seq)
    except MessageError as error:
        if counter is not None:
            counter[error.reason] += 1
        raise
    return message


class Validator:
    """Everything a subscriber needs between ``(key, payload)`` and a trusted message.

    Parses the key with ``keys``, picks the expected type, and decodes with one
    :class:`SequenceTracker` per key kind, counting rejects in :attr:`counter`. Feed liveliness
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
            kind: SequenceTracker(restart_below=restart_below, silence_s=silence_s, clock=clock) for kind in KIND_TO_TYPE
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
            message = decode_any(payload)
            sender = _check(message, expected, parsed.agent, now_s, self.max_age_s)
            if parsed.kind is Kind.PROC_STATUS and message.who != parsed.name:
                raise MessageError("sender", f"Status from {message.who!r} on the key of {parsed.name!r}")
            self.trackers[parsed.kind].check(sender, message.seq)
        except MessageError as error:
            self._reject(key, error)
            raise
        return parsed, message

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
