"""Message schemas: random valid messages round-trip; every float is bounded; schema evolution."""

from __future__ import annotations

import math

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from msgspec import inspect as mi
from transport_helpers import agent_state

from swarm.errors import MessageError
from swarm.transport import codec
from swarm.transport.messages import (
    ALL_MESSAGES,
    ARRAY_MESSAGES,
    MAP_MESSAGES,
    AgentState,
    Command,
    CommandBatch,
    Relative,
    Reshape,
    Sensing,
    SensingBatch,
    Status,
)


def strategy_for(info: mi.Type) -> st.SearchStrategy:
    """Values valid for a msgspec type, derived from its constraints (so the tests follow the schema)."""
    match info:
        case mi.Metadata():
            return strategy_for(info.type)
        case mi.FloatType():
            lo = info.ge if info.ge is not None else info.gt
            hi = info.le if info.le is not None else info.lt
            return st.floats(
                lo,
                hi,
                allow_nan=False,
                allow_infinity=False,
                exclude_min=info.gt is not None,
                exclude_max=info.lt is not None,
            )
        case mi.BoolType():
            return st.booleans()
        case mi.IntType():
            return st.integers(info.ge, info.le)
        case mi.StrType():
            return st.text(max_size=min(info.max_length or 64, 16))
        case mi.LiteralType():
            return st.sampled_from(info.values)
        case mi.NoneType():
            return st.none()
        case mi.TupleType():
            return st.tuples(*map(strategy_for, info.item_types))
        case mi.VarTupleType():
            return st.lists(strategy_for(info.item_type), max_size=min(info.max_length or 8, 8)).map(tuple)
        case mi.DictType():
            return st.dictionaries(strategy_for(info.key_type), strategy_for(info.value_type), max_size=4)
        case mi.UnionType():
            return st.one_of(*map(strategy_for, info.types))
        case mi.StructType():
            return st.builds(info.cls, **{f.name: strategy_for(f.type) for f in info.fields})
    raise TypeError(f"no strategy for {info!r}")


any_message = st.one_of(*(strategy_for(mi.type_info(t)) for t in ALL_MESSAGES))


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(message=any_message)
def test_random_valid_messages_round_trip(message: msgspec.Struct) -> None:
    payload = codec.encode(message)
    assert codec.decode_any(payload) == message
    decoded = codec.decode(payload, type(message), None)
    assert decoded == message and type(decoded) is type(message)


@settings(max_examples=100)
@given(message=strategy_for(mi.type_info(AgentState)))
def test_agent_state_round_trips_with_its_key_sender(message: AgentState) -> None:
    assert codec.decode(codec.encode(message), AgentState, message.sender) == message


def _float_types(info: mi.Type, path: str) -> list[tuple[str, mi.FloatType]]:
    match info:
        case mi.Metadata():
            return _float_types(info.type, path)
        case mi.FloatType():
            return [(path, info)]
        case mi.TupleType():
            return [x for i, t in enumerate(info.item_types) for x in _float_types(t, f"{path}[{i}]")]
        case mi.VarTupleType() | mi.ListType():
            return _float_types(info.item_type, f"{path}[]")
        case mi.DictType():
            return _float_types(info.value_type, f"{path}{{}}")
        case mi.UnionType():
            return [x for t in info.types for x in _float_types(t, path)]
        case mi.StructType():
            return [x for f in info.fields for x in _float_types(f.type, f"{path}.{f.name}")]
    return []


@pytest.mark.parametrize("cls", ALL_MESSAGES, ids=lambda c: c.__name__)
def test_every_float_is_bounded_on_both_sides(cls: type) -> None:
    """msgspec's bounds reject NaN and ±inf, so a float without both bounds would let them through."""
    floats = _float_types(mi.type_info(cls), cls.__name__)
    assert floats
    for path, info in floats:
        low = info.ge if info.ge is not None else info.gt
        high = info.le if info.le is not None else info.lt
        assert low is not None and high is not None, f"{path} is unbounded"
        assert math.isfinite(low) and math.isfinite(high), path


REVISIONS = {Sensing: 3, AgentState: 4, SensingBatch: 1, CommandBatch: 1}  # revision 2 appended `boot` to every message;
# Sensing's 3 `safety` (and Relative.psi_rel_rad), AgentState's 3 `ff` and 4 `hop`; the host link's batches (issue 18)
# began at revision 1 with `boot` last


@pytest.mark.parametrize("cls", ALL_MESSAGES, ids=lambda c: c.__name__)
def test_version_comes_first_and_defaults_to_the_current_revision(cls: type) -> None:
    first = mi.type_info(cls).fields[0]
    assert first.name == "v" and first.default == REVISIONS.get(cls, 2)


@pytest.mark.parametrize("cls", ALL_MESSAGES, ids=lambda c: c.__name__)
def test_the_boot_id_is_the_field_revision_2_appended_and_defaults_to_0(cls: type) -> None:
    """Revision 2 appended ``boot``: last of the revision-2 fields, so a revision-1 array decodes with
    boot 0 (Sensing's revision 3 appended ``safety`` after it, AgentState's 3 and 4 ``ff`` and ``hop``)."""
    names = [f.name for f in mi.type_info(cls).fields]
    later = ["safety"] if cls is Sensing else ["ff", "hop"] if cls is AgentState else []
    assert names[len(names) - 1 - len(later):] == ["boot", *later]
    assert mi.type_info(cls).fields[names.index("boot")].default == 0


def test_tags_are_unique_across_both_encodings() -> None:
    tags = [mi.type_info(cls).tag for cls in ALL_MESSAGES]
    assert len(set(tags)) == len(tags)
    assert all(mi.type_info(cls).tag_field == "type" for cls in ALL_MESSAGES)
    assert all(mi.type_info(cls).array_like for cls in ARRAY_MESSAGES)
    assert not any(mi.type_info(cls).array_like for cls in MAP_MESSAGES)


def test_array_messages_encode_as_arrays_with_the_tag_first() -> None:
    raw = msgspec.msgpack.decode(codec.encode(agent_state()))
    assert isinstance(raw, list) and raw[:3] == ["state", 4, 3]
    raw = msgspec.msgpack.decode(codec.encode(Status(who="world", seq=1, t_s=2.0, state="running")))
    assert raw["type"] == "status" and raw["v"] == 2


def test_a_newer_senders_appended_fields_are_ignored() -> None:
    """Forward compatibility: v4 of AgentState appends fields; a v3 receiver still decodes it."""
    raw = msgspec.msgpack.decode(codec.encode(agent_state()))
    raw[1] = 4
    raw += [1.5, "new-field"]
    message = codec.decode(msgspec.msgpack.encode(raw), AgentState, 3)
    assert message.v == 4 and message.sender == 3


def test_an_older_senders_missing_trailing_fields_take_defaults() -> None:
    """Backward compatibility: fields with defaults at the end may be absent."""
    raw = msgspec.msgpack.decode(codec.encode(Command(agent=2, seq=1, t_s=0.5, step=3, v_m_s=0.4, omega_rad_s=0.1,
                                                      holding=True, boot=77)))
    message = codec.decode(msgspec.msgpack.encode(raw[:-3]), Command, 2)
    assert message.holding is False and message.reason == "" and message.boot == 0
    raw = msgspec.msgpack.decode(codec.encode(agent_state(boot=5)))
    older = codec.decode(msgspec.msgpack.encode(raw[:-5]), AgentState, 3)  # without flows, step, boot, ff and hop
    assert older.flows == () and older.step == -1 and older.boot == 0


def test_reshape_refuses_fields_it_does_not_know() -> None:
    reshape = Reshape(seq=1, t_s=3.0, G_target=(2.0, 0.0, 0.0, 1.0), over_s=5.0, issued_by="console")
    raw = msgspec.msgpack.decode(codec.encode(reshape))
    assert codec.decode(msgspec.msgpack.encode(raw), Reshape, None) == reshape
    raw["shear_rate"] = 0.1
    with pytest.raises(MessageError) as info:
        codec.decode(msgspec.msgpack.encode(raw), Reshape, None)
    assert info.value.reason == "decode"


def test_sensing_with_reference_round_trips() -> None:
    sensing = Sensing(
        agent=4,
        seq=9,
        t_s=1.25,
        step=25,
        psi=0.3,
        v_meas=0.5,
        omega_meas=-0.1,
        neighbours=(Relative(id=2, r_rel=(1.0, -2.0), O_rel=0.4, range_m=math.hypot(1.0, 2.0)),),
        reference=Relative(id=0, r_rel=(5.0, 0.0), O_rel=-0.2, range_m=5.0),
        dt_s=0.05,
    )
    assert codec.decode(codec.encode(sensing), Sensing, 4) == sensing


def test_the_boot_id_is_random_per_process_and_stable_within_it() -> None:
    import os

    from swarm.transport.messages import MAX_SEQ, boot_id

    mine = boot_id()
    assert 0 < mine <= MAX_SEQ and boot_id() == mine
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: a new process, a new boot id
        os.write(write, str(boot_id()).encode())
        os._exit(0)
    os.close(write)
    child = int(os.read(read, 64))
    os.close(read)
    os.waitpid(pid, 0)
    assert child != mine and 0 < child <= MAX_SEQ and boot_id() == mine


def test_sensing_revision_3_carries_the_safety_neighbours_and_a_revision_1_sender_still_decodes() -> None:
    near = Relative(id=3, r_rel=(0.5, 1.0), O_rel=0.2, range_m=math.hypot(0.5, 1.0), psi_rel_rad=-2.5)
    sensing = Sensing(agent=4, seq=1, t_s=0.5, step=5, psi=0.3, v_meas=0.0, omega_meas=0.0, dt_s=0.01, safety=(near,))
    got = codec.decode(codec.encode(sensing), Sensing, 4)
    assert got == sensing and got.v == 3 and got.safety[0].psi_rel_rad == -2.5
    # a revision-1 sender: no `boot` nor `safety`, Relatives of four elements
    raw = msgspec.msgpack.decode(codec.encode(Sensing(agent=4, seq=1, t_s=0.5, step=5, psi=0.3, v_meas=0.0, omega_meas=0.0,
                                                      neighbours=(Relative(id=2, r_rel=(1.0, 0.0), O_rel=0.0, range_m=1.0),))))
    raw[1] = 1
    raw = raw[:-2]
    raw[9] = [r[:4] for r in raw[9]]
    old = codec.decode(msgspec.msgpack.encode(raw), Sensing, 4)
    assert old.v == 1 and old.safety == () and old.neighbours[0].psi_rel_rad == 0.0


def test_agent_state_revision_3_carries_the_feedforward_and_a_revision_2_sender_still_decodes() -> None:
    import numpy as np

    from swarm.proc.common import ff_columns, row_from_state, state_message

    row = np.linspace(-0.5, 0.5, 28)
    row[0] = 4.0  # d*
    ff_row = np.linspace(0.1, 0.9, 28)
    msg = state_message(3, 7, 1.0, -1, "tracking", row, 0.0, (), False, ff_row)
    got = codec.decode(codec.encode(msg), AgentState, 3)
    assert got == msg and got.v == 4
    from swarm.agent.delay import derivative_columns

    np.testing.assert_allclose(ff_columns(got), ff_row[derivative_columns()])  # the row's derivative columns, back
    np.testing.assert_allclose(row_from_state(got), row)
    raw = msgspec.msgpack.decode(codec.encode(state_message(3, 7, 1.0, -1, "tracking", row, 0.0, (), False)))
    raw[1] = 2
    raw = raw[:-2]  # a revision-2 sender: no `ff`, no `hop`
    old = codec.decode(msgspec.msgpack.encode(raw), AgentState, 3)
    assert old.v == 2 and old.ff is None and ff_columns(old) is None and old.hop is None
    with pytest.raises(codec.MessageError):  # bounded like every float
        codec.decode(codec.encode(msgspec.structs.replace(msg, ff=(float("nan"),) * 8)), AgentState, 3)
    from swarm.transport.messages import MAX_HOP

    with_hop = state_message(3, 7, 1.0, -1, "tracking", row, 0.0, (), False, None, 2)
    assert codec.decode(codec.encode(with_hop), AgentState, 3).hop == 2  # revision 4: the hop count (swarm.core.tree)
    for bad in (0, -1, MAX_HOP + 1):  # an agent is at least one hop from the reference; the count is bounded
        with pytest.raises(codec.MessageError, match="hop"):
            codec.decode(codec.encode(msgspec.structs.replace(with_hop, hop=bad)), AgentState, 3)
