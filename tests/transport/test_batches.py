"""The host link's batches (issue 18): SensingBatch / CommandBatch on ``host/<lo>-<hi>/...``, each item
checked exactly as the per-agent message on its own key would be, a bad item dropped and named."""

from __future__ import annotations

import msgspec
import pytest

from swarm.errors import ConfigError, MessageError
from swarm.proc.world import parse_hosted
from swarm.transport.codec import Validator, decode_any, encode
from swarm.transport.keys import Kind, SwarmKeys
from swarm.transport.messages import Command, CommandBatch, Relative, Sensing, SensingBatch

KEYS = SwarmKeys("batch")


def cmd(k: int, seq: int = 0, v: float = 0.5) -> Command:
    return Command(agent=k, seq=seq, t_s=1.0, step=3, v_m_s=v, omega_rad_s=0.1, boot=7)


def sensing(k: int, seq: int = 0) -> Sensing:
    return Sensing(agent=k, seq=seq, t_s=1.0, step=3, psi=0.2, v_meas=0.1, omega_meas=0.0, boot=9,
                   neighbours=(Relative(id=k + 1, r_rel=(1.0, -2.0), O_rel=0.3, range_m=2.2),))


def items_of(validator: Validator, key: str, payload: bytes, expected: type, allowed) -> tuple[list, list[MessageError]]:
    _, batch = validator(key, payload)
    good, bad = [], []
    for i, raw in enumerate(batch.items):
        try:
            good.append(validator.item(key, raw, i, expected, allowed))
        except MessageError as e:
            bad.append(e)
    return good, bad


def test_host_keys_build_and_parse_and_malformed_ones_are_refused():
    assert KEYS.host_sensing(1, 100) == "swarm/batch/host/1-100/sensing"
    assert KEYS.parse(KEYS.host_cmd(101, 200)) == (Kind.HOST_CMD, None, None, "101-200")
    assert KEYS.parse(KEYS.host_sensing(7, 7)).kind is Kind.HOST_SENSING
    for bad in ("host/2-1/cmd", "host/01-2/cmd", "host/0-2/cmd", "host/1-2/state", "host/1/cmd", "host/1-2-3/cmd", "host/-1-2/cmd",
                "host/1-200001/cmd"):
        with pytest.raises(MessageError, match="key"):
            KEYS.parse(KEYS.prefix + bad)
    with pytest.raises(ConfigError):
        KEYS.host_cmd(3, 2)


def test_a_batch_round_trips_item_for_item():
    items = tuple(sensing(k) for k in (3, 4, 5))
    payload = encode(SensingBatch(host="3-5", seq=0, t_s=1.0, step=3, items=items, boot=11))
    assert decode_any(payload).items == items  # the typed decode: every item a Sensing
    good, bad = items_of(Validator(KEYS), KEYS.host_sensing(3, 5), payload, Sensing, range(3, 6))
    assert good == list(items) and not bad


def test_a_bad_item_is_rejected_naming_its_field_and_the_others_are_used():
    v = Validator(KEYS)
    key = KEYS.host_cmd(1, 4)
    tree = msgspec.msgpack.decode(encode(CommandBatch(host="1-4", seq=0, t_s=1.0, step=3, items=tuple(cmd(k) for k in (1, 2, 3, 4)))))
    tree[6][3][6] = 1e9  # items[3].v_m_s beyond its bound
    tree[6][1][7] = float("nan")  # items[1].omega_rad_s not finite
    good, bad = items_of(v, key, msgspec.msgpack.encode(tree), Command, range(1, 5))
    assert [c.agent for c in good] == [1, 3]
    assert [(e.reason, "$.items[3].v_m_s" in str(e)) for e in bad if e.reason == "magnitude"] == [("magnitude", True)]
    assert [(e.reason, "$.items[1].omega_rad_s" in str(e)) for e in bad if e.reason == "non_finite"] == [("non_finite", True)]
    assert v.counter["magnitude"] == 1 and v.counter["non_finite"] == 1
    assert "$.items[3].v_m_s" in v.first_rejects["magnitude"]


def test_an_item_of_another_hosts_agent_or_of_the_wrong_type_is_rejected():
    v = Validator(KEYS)
    key = KEYS.host_cmd(1, 2)
    payload = encode(CommandBatch(host="1-2", seq=0, t_s=1.0, step=3, items=(cmd(1), cmd(3), cmd(2))))
    good, bad = items_of(v, key, payload, Command, range(1, 3))
    assert [c.agent for c in good] == [1, 2]
    assert [e.reason for e in bad] == ["sender"] and "$.items[1]" in str(bad[0])
    # a Sensing smuggled into a command batch (msgspec's typed decode would refuse the whole batch; the raw items are checked one by one)
    tree = msgspec.msgpack.decode(encode(CommandBatch(host="1-2", seq=1, t_s=1.0, step=3, items=(cmd(1, seq=1),))))
    tree[6].append(msgspec.msgpack.decode(encode(sensing(2))))
    good, bad = items_of(v, key, msgspec.msgpack.encode(tree), Command, range(1, 3))
    assert [c.agent for c in good] == [1] and [e.reason for e in bad] == ["type"]


def test_a_batch_on_another_hosts_key_is_rejected_whole():
    v = Validator(KEYS)
    payload = encode(CommandBatch(host="1-2", seq=0, t_s=1.0, step=3, items=(cmd(1),)))
    with pytest.raises(MessageError, match="sender"):
        v(KEYS.host_cmd(3, 5), payload)
    with pytest.raises(MessageError, match="type"):  # a command batch on a sensing key
        v(KEYS.host_sensing(1, 2), payload)


def test_items_keep_each_agents_own_sequence_and_batches_the_hosts():
    v = Validator(KEYS)
    key = KEYS.host_cmd(1, 2)

    def batch(seq: int, *items: Command) -> bytes:
        return encode(CommandBatch(host="1-2", seq=seq, t_s=1.0, step=3, items=items, boot=5))

    good, bad = items_of(v, key, batch(0, cmd(1, 10), cmd(2, 20)), Command, range(1, 3))
    assert len(good) == 2 and not bad
    good, bad = items_of(v, key, batch(1, cmd(1, 10), cmd(2, 21)), Command, range(1, 3))  # agent 1's item replayed
    assert [c.agent for c in good] == [2] and [e.reason for e in bad] == ["seq"]
    with pytest.raises(MessageError, match="seq"):  # the batch itself replayed
        v(key, batch(1, cmd(1, 11)))


def test_the_partition_is_checked():
    assert parse_hosted("1-2,3-5", 5) == [(1, 2), (3, 5)]
    assert parse_hosted(None, 5) == []
    for text, what in (("1-3,3-5", "overlap"), ("1-6", "within"), ("2-1", "LO-HI"), ("a-b", "LO-HI"), ("0-2", "LO-HI")):
        with pytest.raises(ConfigError, match=what) as err:
            parse_hosted(text, 5)
        assert err.value.field == "--hosted"
