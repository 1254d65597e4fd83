"""Sequence streams that a forgery cannot poison (issue 14): the exact attack of one forged
``seq = 2⁶³ − 1``, forged messages inside the jump bound, under the genuine or another boot id, on
every key kind, and what a genuine sender legitimately does (gaps after a pause, restarts,
duplicates). Each message goes through the real :class:`Validator` (key, msgpack, checks, tracker)
with a fake clock stepping at the sender's rate."""

from __future__ import annotations

from collections.abc import Callable

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from transport_helpers import agent_state

from swarm.errors import MessageError
from swarm.transport import codec
from swarm.transport.codec import SequenceTracker, Validator
from swarm.transport.keys import SwarmKeys
from swarm.transport.messages import MAX_SEQ, Command, Pose, ReferenceState, Reshape, Sensing, Status

KEYS = SwarmKeys("demo")
GENUINE_BOOT = 0x1234_5678_9ABC
RATE_HZ = 20.0


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def _reference(seq: int, boot: int) -> ReferenceState:
    z4 = (0.0, 0.0, 0.0, 0.0)
    return ReferenceState(seq=seq, t_s=1.0, step=-1, r0=(0.0, 0.0), psi0=0.0, v0=1.0, v0_dot=0.0, omega0=0.0,
                          omega0_dot=0.0, c0=(1.0, 0.0), c0_dot=(0.0, 0.0), c0_ddot=(0.0, 0.0), G0=(1.0, 0.0, 0.0, 1.0),
                          G0_dot=z4, G0_ddot=z4, varpi0=0.0, boot=boot)


# (key, message(seq, boot)) for every kind of key a receiver tracks
STREAMS: dict[str, tuple[str, Callable[[int, int], object]]] = {
    "state": (KEYS.state(3), lambda seq, boot: agent_state(sender=3, seq=seq, boot=boot)),
    "cmd": (KEYS.cmd(2), lambda seq, boot: Command(agent=2, seq=seq, t_s=1.0, step=-1, v_m_s=0.5, omega_rad_s=0.1, boot=boot)),
    "reference": (KEYS.reference_state(), _reference),
    "sensing": (KEYS.sensing(4), lambda seq, boot: Sensing(agent=4, seq=seq, t_s=1.0, step=-1, psi=0.0, v_meas=0.0,
                                                            omega_meas=0.0, boot=boot)),
    "pose": (KEYS.pose(4), lambda seq, boot: Pose(agent=4, seq=seq, t_s=1.0, step=-1, r_world_m=(1.0, 2.0),
                                                   psi_world_rad=0.0, boot=boot)),
    "status": (KEYS.status(5), lambda seq, boot: Status(who="agent/5", seq=seq, t_s=1.0, state="running", boot=boot)),
    "proc_status": (KEYS.proc_status("world"), lambda seq, boot: Status(who="world", seq=seq, t_s=1.0, state="running",
                                                                         boot=boot)),
    "reshape": (KEYS.reshape("alice"), lambda seq, boot: Reshape(seq=seq, t_s=1.0, G_target=(1.0, 0.0, 0.0, 1.0), over_s=1.0,
                                                           issued_by="alice", boot=boot)),
}


class Receiver:
    """One subscriber's Validator fed a genuine stream at ``rate_hz`` and whatever a forger sends."""

    def __init__(self, kind: str, rate_hz: float = RATE_HZ) -> None:
        self.clock = FakeClock()
        self.validator = Validator(KEYS, clock=self.clock)
        self.key, self.make = STREAMS[kind]
        self.period_s = 1.0 / rate_hz
        self.seq = 0  # the genuine sender's next seq

    def accepts(self, message: object) -> bool:
        try:
            self.validator(self.key, codec.encode(message))
        except MessageError as error:
            assert error.reason in ("seq", "reordered"), error
            return False
        return True

    def genuine(self) -> bool:
        """The genuine sender's next message, one period after the last."""
        self.clock.now += self.period_s
        ok = self.accepts(self.make(self.seq, GENUINE_BOOT))
        self.seq += 1
        return ok

    def forged(self, seq: int, boot: int = GENUINE_BOOT, after_s: float = 0.0) -> bool:
        self.clock.now += after_s
        return self.accepts(self.make(seq, boot))

    def silence_s(self, limit_s: float = 30.0) -> float:
        """Send genuine messages until one is accepted; how long the genuine sender went unheard
        (from the last accepted genuine message before the forgery to the next one)."""
        t_before = self.clock.now
        while not self.genuine():
            assert self.clock.now - t_before < limit_s, "the genuine stream never recovered"
        return self.clock.now - t_before


@pytest.mark.parametrize("kind", sorted(STREAMS))
def test_one_forged_max_seq_is_refused_and_silences_nobody(kind: str) -> None:
    """The exact attack: a copy of the genuine message (same sender, same boot id) with
    seq = 2⁶³ − 1. It is rejected as too far ahead; every genuine message is still accepted."""
    rx = Receiver(kind)
    assert all(rx.genuine() for _ in range(100))
    with pytest.raises(MessageError, match="too far ahead"):
        rx.validator(rx.key, codec.encode(rx.make(MAX_SEQ, GENUINE_BOOT)))
    assert all(rx.genuine() for _ in range(100))
    assert rx.validator.counter == {"seq": 1}


@pytest.mark.parametrize("kind", sorted(STREAMS))
def test_a_forged_seq_inside_the_bound_silences_for_three_genuine_messages_at_most(kind: str) -> None:
    """A forgery the bound cannot tell from a genuine gap (64 ahead, just after a genuine message)
    is accepted once; the genuine stream is accepted again at its third message (100 ms at 20 Hz)."""
    rx = Receiver(kind)
    assert all(rx.genuine() for _ in range(50))
    assert rx.forged(rx.seq - 1 + codec.JUMP_SLACK, after_s=0.001)
    silence = rx.silence_s()
    assert silence <= codec.CONFIRM * rx.period_s + 1e-9
    assert all(rx.genuine() for _ in range(100))
    assert rx.validator.trackers[rx.validator.keys.parse(rx.key).kind].recoveries == 1
    # the genuine messages it made look overtaken are dropped as reordered (nothing tells them from a
    # path switch's: test_a_sender_whose_fast_path_dies_is_taken_back_by_its_slow_one); the takeover shows
    assert rx.validator.counter == {"reordered": codec.CONFIRM - 1}


@pytest.mark.parametrize("kind", sorted(STREAMS))
def test_a_forged_new_boot_starts_its_own_stream_and_leaves_the_genuine_one_alone(kind: str) -> None:
    rx = Receiver(kind)
    assert all(rx.genuine() for _ in range(20))
    assert rx.forged(MAX_SEQ, boot=GENUINE_BOOT + 1)  # a stream of its own: accepted as its first message
    assert all(rx.genuine() for _ in range(20))
    assert not rx.forged(MAX_SEQ, boot=GENUINE_BOOT + 1)  # and a replay in it is refused


@settings(max_examples=200, deadline=None)
@given(
    forged=st.lists(
        st.tuples(
            st.one_of(st.integers(0, MAX_SEQ).map(lambda seq: (False, seq)),  # an absolute seq
                      st.integers(-5, 400).map(lambda offset: (True, offset))),  # or relative to the genuine one
            st.sampled_from([GENUINE_BOOT, GENUINE_BOOT + 1, 0]),
            st.floats(0.0, 0.049),  # when, within a genuine period
        ),
        min_size=1,
        max_size=12,
    ),
    kind=st.sampled_from(sorted(STREAMS)),
    warmup=st.integers(1, 100),
)
def test_any_burst_of_forgeries_silences_the_genuine_sender_for_under_a_second(forged, kind, warmup) -> None:
    """Up to 12 forged messages (any seq, the genuine or another boot id, any phase), one genuine
    message between each two: once they stop, the genuine stream is accepted again within 1 s,
    and stays accepted."""
    rx = Receiver(kind)
    for _ in range(warmup):
        assert rx.genuine()
    for (relative, seq), boot, after_s in forged:
        rx.forged(max(0, min(MAX_SEQ, rx.seq + seq)) if relative else seq, boot, after_s)
        rx.clock.now -= after_s  # the genuine sender keeps its own period
        rx.genuine()
    assert rx.silence_s() <= 1.0
    assert all(rx.genuine() for _ in range(40))


def test_a_consistent_forged_run_does_not_displace_a_stream_that_keeps_advancing() -> None:
    """Forged runs interleaved with the genuine stream, below and above it, never take it over: the
    genuine messages keep being accepted and the forged ones keep being refused."""
    rx = Receiver("state")
    assert all(rx.genuine() for _ in range(10))
    low, high = 2, 10**12
    for i in range(200):
        assert not rx.forged(low + i)
        assert not rx.forged(high + i)
        assert rx.genuine()
    assert rx.validator.trackers[rx.validator.keys.parse(rx.key).kind].recoveries == 0


def test_duplicated_delivery_never_takes_the_stream_over() -> None:
    rx = Receiver("state")
    for _ in range(300):
        assert rx.genuine()
        assert not rx.forged(rx.seq - 1)  # the same message delivered twice (two matching subscriptions)
    assert rx.validator.counter == {"seq": 300}
    assert rx.validator.trackers[rx.validator.keys.parse(rx.key).kind].recoveries == 0


def test_a_genuine_gap_after_a_pause_is_accepted_at_once() -> None:
    """A neighbour unsubscribed for 10 s and subscribed again at 100 Hz: 1000 seq ahead, accepted."""
    tracker = SequenceTracker(clock=(clock := FakeClock()))
    tracker.check(3, 10, GENUINE_BOOT)
    clock.now += 10.0
    tracker.check(3, 1010, GENUINE_BOOT)
    clock.now += 0.01
    tracker.check(3, 1010 + codec.JUMP_SLACK, GENUINE_BOOT)  # a dropped burst of 63 in 10 ms
    assert tracker.last(3) == 1010 + codec.JUMP_SLACK


def test_a_gap_beyond_the_bound_is_taken_after_confirmation() -> None:
    """A legitimate jump the bound refuses (a drained burst faster than 1000/s) costs two messages."""
    tracker = SequenceTracker(clock=(clock := FakeClock()))
    tracker.check(3, 0, GENUINE_BOOT)
    for i, accepted in enumerate((False, False, True, True)):
        clock.now += 0.001
        if accepted:
            tracker.check(3, 5000 + i, GENUINE_BOOT)
        else:
            with pytest.raises(MessageError, match="too far ahead"):
                tracker.check(3, 5000 + i, GENUINE_BOOT)
    assert tracker.last(3) == 5003 and tracker.recoveries == 1


def test_a_restart_under_a_new_boot_id_is_accepted_at_once() -> None:
    tracker = SequenceTracker(clock=FakeClock())
    for seq in range(500, 600):
        tracker.check(3, seq, GENUINE_BOOT)
    tracker.check(3, 0, GENUINE_BOOT + 7)  # the restarted process: counts from 0 under its new boot id
    tracker.check(3, 1, GENUINE_BOOT + 7)
    tracker.check(3, 600, GENUINE_BOOT)  # a late message of the old one is still in order in its own stream
    assert tracker.restarts == 1 and tracker.last(3, GENUINE_BOOT + 7) == 1


def test_streams_stay_bounded_under_a_flood_of_boot_ids_and_senders() -> None:
    clock = FakeClock()
    tracker = SequenceTracker(clock=clock, max_streams=1000)
    for i in range(5000):
        clock.now += 0.0001
        tracker.check(3, MAX_SEQ, 10**9 + i)  # forged boots for agent 3
        if i % 10 == 0:
            clock.now += 0.0001
            tracker.check(3, i // 10, GENUINE_BOOT)  # the genuine stream, 10x slower than the flood, never refused
    assert len(tracker._boots[3]) <= tracker.boots_per_sender
    for i in range(10_000):
        tracker.check(f"proc-{i}", 0, 1)  # a flood of distinct names (proc status keys)
    assert tracker.streams() <= 1000


def test_a_new_boot_is_not_confused_with_a_forged_boot_0_message() -> None:
    """A revision-1 forgery (boot 0) against a revision-2 sender is a stream of its own."""
    rx = Receiver("cmd")
    assert all(rx.genuine() for _ in range(5))
    legacy = msgspec.msgpack.encode(["command", 1, 2, MAX_SEQ, 1.0, -1, 0.0, 0.0])  # no boot field at all
    _, message = rx.validator(rx.key, legacy)
    assert message.boot == 0
    assert all(rx.genuine() for _ in range(5))


def test_a_burst_of_overtaken_messages_is_the_networks_doing_and_takes_nothing_over() -> None:
    """A radio link's reordering (issue 16): the UDP link keeps the stream advancing while a stalled TCP
    link delivers five older messages at once, twice. They are dropped, counted as ``reordered`` (a
    network drop, not a reject), and do not take the stream over: the next genuine message is accepted."""
    rx = Receiver("state")
    assert all(rx.genuine() for _ in range(50))
    for _ in range(2):
        behind = rx.seq - 12
        for i in range(5):
            assert not rx.forged(behind + i, after_s=0.001)
        rx.clock.now -= 0.005
        assert all(rx.genuine() for _ in range(10))
    assert rx.validator.counter == {"reordered": 10}
    assert rx.validator.counter.rejects() == {}
    assert rx.validator.trackers[rx.validator.keys.parse(rx.key).kind].recoveries == 0


def test_a_sender_whose_fast_path_dies_is_taken_back_by_its_slow_one() -> None:
    """The partition run of issue 16: a sender's states came by UDP until that link died; the same
    stream then arrives by TCP half a second behind. Its first messages are dropped as reordered,
    and at its third message (0.1 s without an accepted one by then) the run takes the stream over (a recovery, not a reject)."""
    rx = Receiver("state")
    assert all(rx.genuine() for _ in range(50))
    rx.seq -= 10  # from here on every message is the TCP path's: 10 periods (0.5 s) behind the last accepted
    accepted = [rx.genuine() for _ in range(10)]
    assert accepted[:2] == [False, False] and all(accepted[2:])  # the third one, 0.15 s after the last accepted
    assert rx.validator.counter == {"reordered": 2} and rx.validator.counter.rejects() == {}
    assert rx.validator.trackers[rx.validator.keys.parse(rx.key).kind].recoveries == 1


def test_the_fast_path_ahead_of_a_late_burst_is_the_networks_doing_and_takes_the_stream_back() -> None:
    """Issue 16's acceptance in CI (18 Dec): a sender's TCP link stalls ~4 s while its UDP link carries
    the stream; the stalled link releases its messages in a burst, which the stream accepts (each is
    newer than the last), and the next UDP message is then far beyond the jump bound of "a few ms
    since the last accepted". It is dropped as ``reordered`` (a network drop), not a ``seq`` reject,
    and the live run takes the stream back; a message farther ahead than the window stays a reject."""
    tracker = SequenceTracker(clock=(clock := FakeClock()))
    seq = 0
    for _ in range(200):  # 10 s at 20 Hz
        tracker.check(3, seq, GENUINE_BOOT)
        seq += 1
        clock.now += 0.05
    last_udp = seq - 1
    live = seq + 80  # the UDP path's next message, 4 s of stream ahead of what TCP holds
    for old in range(last_udp + 1, last_udp + 5):  # the stalled TCP link's burst, 1 ms apart
        clock.now += 0.001
        tracker.check(3, old, GENUINE_BOOT)
    counts = {}
    for i in range(4):  # the live stream through UDP: the first right behind the burst, then 50 ms apart
        clock.now += 0.002 if i == 0 else 0.05
        try:
            tracker.check(3, live + i, GENUINE_BOOT)
        except MessageError as exc:
            counts[exc.reason] = counts.get(exc.reason, 0) + 1
    assert counts.get("seq", 0) == 0 and tracker.last(3) == live + 3, counts
    with pytest.raises(MessageError, match="too far ahead"):  # beyond the window: a reject
        tracker.check(3, live + 3 + 64 + 100 + 1000, GENUINE_BOOT)
