"""Decode + validate: every reject reason from a real crafted payload, counted; sequence rules; cost."""

from __future__ import annotations

import math

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from transport_helpers import agent_state

from swarm.errors import MessageError
from swarm.transport import codec
from swarm.transport.codec import RejectCounter, SequenceTracker, Validator
from swarm.transport.keys import Kind, SwarmKeys
from swarm.transport.messages import (
    AgentState,
    Command,
    Pose,
    ReferenceState,
    Relative,
    Reshape,
    Sensing,
    Status,
)

KEYS = SwarmKeys("demo")


def reject_reason(payload: bytes, expected: type = AgentState, key_sender: int | None = 3, **kw: object) -> str:
    """Decode ``payload``; it must be rejected and counted exactly once under the returned reason."""
    counter = RejectCounter()
    with pytest.raises(MessageError) as info:
        codec.decode(payload, expected, key_sender, counter=counter, **kw)
    assert counter == {info.value.reason: 1}
    assert str(info.value).startswith(info.value.reason)
    return info.value.reason


def reference_state(**changes: object) -> ReferenceState:
    fields: dict[str, object] = {
        "seq": 1,
        "t_s": 0.5,
        "step": 10,
        "r0": (1.0, 2.0),
        "psi0": 0.1,
        "v0": 1.0,
        "v0_dot": 0.0,
        "omega0": 0.05,
        "omega0_dot": 0.0,
        "c0": (1.0, 0.0),
        "c0_dot": (0.0, 0.05),
        "c0_ddot": (-0.0025, 0.0),
        "G0": (1.0, 0.0, 0.0, 1.0),
        "G0_dot": (0.0,) * 4,
        "G0_ddot": (0.0,) * 4,
        "varpi0": 0.0,
    }
    fields.update(changes)
    return ReferenceState(**fields)


# ---- decode --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1",  # a msgpack opcode that is never used
        b"\x93\x01",  # truncated array
        b"hello world",
        b"\xff" * 40,
        b"\x00" * (codec.MAX_PAYLOAD_BYTES + 1),
    ],
)
def test_garbage_bytes_are_decode_errors(payload: bytes) -> None:
    assert reject_reason(payload) == "decode"


@settings(max_examples=500)
@given(payload=st.binary(max_size=400))
def test_random_bytes_only_ever_raise_message_error(payload: bytes) -> None:
    try:
        codec.decode(payload, AgentState, 3)
    except MessageError as error:
        assert error.reason in codec.REASONS


@pytest.mark.parametrize(
    "document",
    [
        [1, 2, 3],
        ["state", 1],  # a state missing nearly everything
        ["nonesuch", 1, 2],  # unknown tag
        {"type": "state", "v": 1},  # a map where the state is an array
        {"hello": "world"},
        ["state", 1, 3, 0, 0.0, "walking"] + [0.0] * 20,  # mode not in the Literal
        ["state", "one", 3],
    ],
)
def test_wrong_schema_is_a_decode_error(document: object) -> None:
    assert reject_reason(msgspec.msgpack.encode(document)) == "decode"


def test_wrong_vector_length_is_a_decode_error() -> None:
    raw = msgspec.msgpack.decode(codec.encode(agent_state()))
    g_index = AgentState.__struct_fields__.index("G_hat") + 1  # + 1 for the tag
    raw[g_index] = [1.0, 0.0, 0.0]
    assert reject_reason(msgspec.msgpack.encode(raw)) == "decode"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(
    "changes",
    [
        lambda x: {"v_hat": x},
        lambda x: {"t_s": x},
        lambda x: {"G_hat_ddot": (0.0, 0.0, x, 0.0)},
        lambda x: {"z_hat": (x, 1.0)},
        lambda x: {"flows": ((2, 0.1), (4, x))},
    ],
    ids=["scalar", "time", "matrix", "vector", "flows"],
)
def test_non_finite_anywhere_in_agent_state(bad: float, changes) -> None:
    assert reject_reason(codec.encode(agent_state(**changes(bad)))) == "non_finite"


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_in_nested_structs_and_map_messages(bad: float) -> None:
    sensing = Sensing(
        agent=3,
        seq=0,
        t_s=0.0,
        step=0,
        psi=0.0,
        v_meas=0.0,
        omega_meas=0.0,
        neighbours=(Relative(id=2, r_rel=(1.0, bad), O_rel=0.0, range_m=1.0),),
    )
    assert reject_reason(codec.encode(sensing), Sensing) == "non_finite"
    reference = Relative(id=0, r_rel=(1.0, 0.0), O_rel=bad, range_m=1.0)
    sensing = msgspec.structs.replace(sensing, neighbours=(), reference=reference)
    assert reject_reason(codec.encode(sensing), Sensing) == "non_finite"
    reshape = Reshape(seq=1, t_s=0.0, G_target=(1.0, 0.0, 0.0, 1.0), over_s=bad, issued_by="op")
    assert reject_reason(codec.encode(reshape), Reshape, None) == "non_finite"


@pytest.mark.parametrize(
    ("expected", "message"),
    [
        (AgentState, agent_state(z_hat=(2e6, 0.0))),  # a position beyond 1e6 m
        (AgentState, agent_state(v_hat=-1.5e3)),  # a speed beyond 1e3 m/s
        (AgentState, agent_state(psi_hat=2e6)),  # an angle beyond 1e6 rad
        (AgentState, agent_state(G_hat=(1.0, 2e4, 0.0, 1.0))),  # a matrix entry beyond 1e4
        (AgentState, agent_state(d_star=-1.0)),  # a negative distance
        (AgentState, agent_state(t_s=-5.0)),  # a negative clock
        (AgentState, agent_state(seq=-1)),  # a negative sequence number
        (AgentState, agent_state(sender=200_000)),  # an id beyond 100000
        (AgentState, agent_state(step=-2)),
        (AgentState, agent_state(flows=((2, 5e4),))),
        (Reshape, Reshape(seq=1, t_s=0.0, G_target=(1.0, 0.0, 0.0, 1.0), over_s=0.0, issued_by="op")),
        (ReferenceState, reference_state(r0=(0.0, -3e6))),
        (ReferenceState, reference_state(omega0_dot=1e5)),
    ],
)
def test_absurd_magnitudes(expected: type, message: msgspec.Struct) -> None:
    key_sender = None if expected in (Reshape, ReferenceState) else 3
    assert reject_reason(codec.encode(message), expected, key_sender) == "magnitude"


def test_too_many_neighbours_is_a_decode_error() -> None:
    many = tuple(Relative(id=1, r_rel=(1.0, 0.0), O_rel=0.0, range_m=1.0) for _ in range(1025))
    sensing = Sensing(agent=3, seq=0, t_s=0.0, step=0, psi=0.0, v_meas=0.0, omega_meas=0.0, neighbours=many)
    assert reject_reason(codec.encode(sensing), Sensing) == "decode"


# ---- key agreement -------------------------------------------------------------------------------
def test_valid_message_of_the_wrong_type_for_the_key() -> None:
    command = Command(agent=3, seq=0, t_s=0.0, step=0, v_m_s=0.1, omega_rad_s=0.0)
    assert reject_reason(codec.encode(command), AgentState) == "type"
    assert reject_reason(codec.encode(agent_state()), Command) == "type"
    status = Status(who="agent/3", seq=0, t_s=0.0, state="running")
    assert reject_reason(codec.encode(status), AgentState) == "type"


def test_sender_disagreeing_with_the_key() -> None:
    assert reject_reason(codec.encode(agent_state(sender=4)), AgentState, 3) == "sender"
    command = Command(agent=5, seq=0, t_s=0.0, step=0, v_m_s=0.1, omega_rad_s=0.0)
    assert reject_reason(codec.encode(command), Command, 3) == "sender"
    status = Status(who="agent/4", seq=0, t_s=0.0, state="running")
    assert reject_reason(codec.encode(status), Status, 3) == "sender"
    assert codec.decode(codec.encode(msgspec.structs.replace(status, who="agent/3")), Status, 3).who == "agent/3"


def test_stale_is_optional_and_uses_the_senders_clock() -> None:
    payload = codec.encode(agent_state(t_s=10.0))
    assert codec.decode(payload, AgentState, 3, now_s=100.0).t_s == 10.0  # no max_age_s: no check
    assert codec.decode(payload, AgentState, 3, now_s=10.4, max_age_s=0.5).t_s == 10.0
    assert reject_reason(payload, now_s=10.6, max_age_s=0.5) == "stale"


# ---- sequence numbers ----------------------------------------------------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_replayed_and_out_of_order_seq_are_rejected() -> None:
    tracker = SequenceTracker(clock=(clock := FakeClock()), reorder_window_s=0.0)  # the window in messages alone
    counter = RejectCounter()
    for seq in (0, 1, 5, 100):
        clock.now += 1.0
        codec.decode(codec.encode(agent_state(seq=seq)), AgentState, 3, tracker=tracker, counter=counter)
    # a replay and anything farther behind than the reorder window are rejects
    for seq, what in ((100, "replayed"), (100 - codec.REORDER_WINDOW - 1, "out of order"), (0, "out of order")):
        with pytest.raises(MessageError, match=what) as info:
            codec.decode(codec.encode(agent_state(seq=seq)), AgentState, 3, tracker=tracker, counter=counter)
        assert info.value.reason == "seq"
    # overtaken by a newer message, at most the window behind: dropped as the network's doing, not a reject
    for seq in (99, 100 - codec.REORDER_WINDOW):
        with pytest.raises(MessageError, match="overtaken") as info:
            codec.decode(codec.encode(agent_state(seq=seq)), AgentState, 3, tracker=tracker, counter=counter)
        assert info.value.reason == "reordered"
    assert counter == {"seq": 3, "reordered": 2}
    assert counter.rejects() == {"seq": 3} and counter.drops() == {"reordered": 2}
    assert counter.as_status_counters() == {"reject_seq": 3, "drop_reordered": 2}
    assert codec.split_status_counters(counter.as_status_counters()) == ({"seq": 3}, {"reordered": 2})
    assert tracker.last(3) == 100
    # Another sender has its own sequence.
    codec.decode(codec.encode(agent_state(sender=4, seq=0)), AgentState, 4, tracker=tracker)


def test_the_reorder_window_spans_seconds_of_the_streams_own_rate() -> None:
    """A 100 Hz stream: a message ~1 s late (what a reopened session's old TCP link released in issue
    16's acceptance: 97 behind) is the network's; one more than REORDER_WINDOW_S behind is a reject."""
    tracker = SequenceTracker(clock=(clock := FakeClock()))
    for seq in range(1000):
        tracker.check(3, seq)
        clock.now += 0.01
    with pytest.raises(MessageError, match="overtaken"):
        tracker.check(3, 999 - 97)
    window = codec.REORDER_WINDOW + 100 * codec.REORDER_WINDOW_S
    with pytest.raises(MessageError, match="overtaken"):
        tracker.check(3, int(999 - window + 2))
    with pytest.raises(MessageError, match="out of order") as info:
        tracker.check(3, int(999 - window - 2))
    assert info.value.reason == "seq"


def test_a_rejected_message_does_not_advance_the_tracker() -> None:
    tracker = SequenceTracker()
    codec.decode(codec.encode(agent_state(seq=1)), AgentState, 3, tracker=tracker)
    with pytest.raises(MessageError, match="sender"):
        codec.decode(codec.encode(agent_state(sender=4, seq=100)), AgentState, 3, tracker=tracker)
    assert tracker.last(3) == 1 and tracker.last(4) is None


def test_restart_after_liveliness_reappeared() -> None:
    clock = FakeClock()
    tracker = SequenceTracker(restart_below=16, silence_s=2.0, clock=clock)
    for seq in range(100, 110):
        tracker.check(3, seq)
    with pytest.raises(MessageError):
        tracker.check(3, 0)  # no token event, no silence: a replay of an old message
    tracker.note_restart(3)
    tracker.check(3, 110)  # a late message of the old incarnation is still accepted as newer
    tracker.check(3, 0)  # the new incarnation counting from 0
    assert tracker.restarts == 1 and tracker.last(3) == 0
    tracker.check(3, 1)
    with pytest.raises(MessageError):
        tracker.check(3, 0)  # the restart rule is spent


def test_restart_after_long_silence() -> None:
    clock = FakeClock()
    tracker = SequenceTracker(restart_below=16, silence_s=2.0, clock=clock)
    tracker.check(7, 5000)
    clock.now += 1.0
    with pytest.raises(MessageError):
        tracker.check(7, 3)
    clock.now += 1.5  # 2.5 s since the last accepted message
    tracker.check(7, 3)
    assert tracker.restarts == 1
    clock.now += 6.0
    tracker.check(7, 6000)  # 5997 ahead after 6 s: within the jump bound 64 + 1000/s · 6 s
    clock.now += 10.0
    with pytest.raises(MessageError):
        tracker.check(7, 16)  # silence alone does not excuse a seq that is not 0-ish


def test_note_restart_of_an_unknown_sender_is_harmless() -> None:
    tracker = SequenceTracker()
    tracker.note_restart(9)
    tracker.check(9, 42)
    tracker.forget(9)
    tracker.check(9, 1)


# ---- Validator -----------------------------------------------------------------------------------
def test_validator_checks_key_type_sender_and_seq() -> None:
    validator = Validator(KEYS)
    parsed, message = validator(KEYS.state(3), codec.encode(agent_state(seq=1)))
    assert parsed.kind is Kind.STATE and message.seq == 1
    parsed, message = validator(KEYS.cell_state(3, (1, -1)), codec.encode(agent_state(seq=2)))
    assert parsed.cell == (1, -1) and message.seq == 2
    cases = [
        (KEYS.state(3), codec.encode(agent_state(seq=2)), "seq"),
        (KEYS.state(4), codec.encode(agent_state(seq=3)), "sender"),
        (KEYS.cmd(3), codec.encode(agent_state(seq=3)), "type"),
        ("swarm/demo/agent/3/odometry", codec.encode(agent_state(seq=3)), "key"),
        (KEYS.alive(3), codec.encode(agent_state(seq=3)), "key"),
        (KEYS.proc_status("world"), codec.encode(Status(who="launcher", seq=0, t_s=0, state="up")), "sender"),
        # a reshape goes on its operator's own key: one signed by another name is refused
        (KEYS.reshape("mallory"), codec.encode(Reshape(seq=1, t_s=1.0, G_target=(2.0, 0.0, 0.0, 2.0), over_s=1.0,
                                                       issued_by="operator")), "sender"),
        (KEYS.state(3), b"\x00junk", "decode"),
    ]
    for key, payload, reason in cases:
        with pytest.raises(MessageError) as info:
            validator(key, payload)
        assert info.value.reason == reason, key
    assert validator.counter == {"seq": 1, "sender": 3, "type": 1, "key": 2, "decode": 1}
    assert validator.counter.as_status_counters()["reject_key"] == 2
    parsed, message = validator(KEYS.proc_status("world"), codec.encode(Status(who="world", seq=0, t_s=0, state="up")))
    assert parsed.name == "world"
    parsed, message = validator(KEYS.reshape("alice"), codec.encode(Reshape(seq=1, t_s=1.0, G_target=(2.0, 0.0, 0.0, 2.0),
                                                                            over_s=1.0, issued_by="alice")))
    assert parsed.kind is Kind.RESHAPE and parsed.name == "alice" and message.issued_by == "alice"


def test_validator_remembers_only_good_keys_and_stays_bounded() -> None:
    validator = Validator(KEYS)
    for _ in range(2):  # a bad key is parsed, and rejected, every time
        with pytest.raises(MessageError, match="malformed"):
            validator("swarm/demo/agent/03/state", codec.encode(agent_state(seq=1)))
    assert validator.counter["key"] == 2
    payload = codec.encode(agent_state(seq=1))  # from agent 3
    for k in range(4, codec.PARSED_KEYS_KEPT + 100):  # a flood of distinct valid keys, each checked in full
        with pytest.raises(MessageError, match="on the key of"):
            validator(KEYS.state(k), payload)
    assert validator.counter["sender"] == codec.PARSED_KEYS_KEPT + 96
    assert len(validator._parsed) <= codec.PARSED_KEYS_KEPT
    assert validator(KEYS.state(3), payload)[1].seq == 1
    with pytest.raises(MessageError, match="replayed"):
        validator(KEYS.state(3), payload)


def test_validator_liveliness_arms_the_restart_rule() -> None:
    validator = Validator(KEYS)
    validator(KEYS.state(3), codec.encode(agent_state(seq=500)))
    validator(KEYS.status(3), codec.encode(Status(who="agent/3", seq=40, t_s=0.0, state="running")))
    with pytest.raises(MessageError, match="seq"):
        validator(KEYS.state(3), codec.encode(agent_state(seq=0)))
    validator.note_alive(KEYS.alive(3), alive=False)  # gone: nothing to do yet
    validator.note_alive(KEYS.alive(3), alive=True)  # back: it may count from 0 again
    validator(KEYS.state(3), codec.encode(agent_state(seq=0)))
    validator(KEYS.status(3), codec.encode(Status(who="agent/3", seq=0, t_s=0.0, state="starting")))


def test_a_reject_names_the_field_and_the_first_of_each_reason_is_kept() -> None:
    """Issue 12, item 8: "750 reject_magnitude" must say what was rejected. msgspec reports an array
    message's element by index; the error names the field, and the Validator keeps (and reports once)
    the first reject of each reason with its key."""
    keys = SwarmKeys("s")
    seen: list[tuple[str, str]] = []
    v = codec.Validator(keys, on_first_reject=lambda key, error: seen.append((key, str(error))))
    far = Pose(agent=1, seq=0, t_s=1.0, step=-1, r_world_m=(-1.4e7, 0.0), psi_world_rad=0.0)  # lat = lon = 0 about an anchor
    for seq in range(3):
        with pytest.raises(MessageError, match=r"field r_world_m of pose"):
            v(keys.pose(1), codec.encode(msgspec.structs.replace(far, seq=seq)))
    assert v.counter["magnitude"] == 3
    assert seen == [(keys.pose(1), v.first_rejects["magnitude"].split(": ", 1)[1])]
    assert "r_world_m" in v.first_rejects["magnitude"] and v.first_rejects["magnitude"].startswith(keys.pose(1))
