"""Measure the numbers quoted in docs/protocol.md (not collected by pytest: no ``test_`` prefix).

    .venv/bin/python tests/transport/bench_transport.py

Per message type: encode, decode + range checks (``decode_any``), the full ``decode`` with key
sender and sequence checks, and :class:`Validator` (key parse included); the cost of a reject; and
the one-way latency publish → router → client session → asyncio handler, in this process and from a
child process, at 50 Hz.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import sys
import time
import timeit
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from transport_helpers import agent_state, free_port, spawn_child, wait_until

from swarm.errors import MessageError
from swarm.transport import codec
from swarm.transport.keys import SwarmKeys
from swarm.transport.messages import Command, Message, Relative, Sensing, Status
from swarm.transport.session import Bus, client_config, open_session, router_config

N = 50_000


def per_call_us(fn, number: int = N) -> float:
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def measure_one(name: str, message: Message, key: str, sender: int, keys: SwarmKeys) -> str:
    """One row of the cost table: encode, decode_any, decode with checks, Validator."""
    payload = codec.encode(message)
    tracker = codec.SequenceTracker()
    validator = codec.Validator(keys)
    kind_tracker = validator.trackers[keys.parse(key).kind]
    who = codec.sender_of(message)

    def full() -> None:
        tracker.forget(who)
        codec.decode(payload, type(message), sender, tracker=tracker)

    def validated() -> None:
        kind_tracker.forget(who)
        validator(key, payload)

    return (
        f"| {name} | {len(payload)} | {per_call_us(lambda: codec.encode(message)):.2f} "
        f"| {per_call_us(lambda: codec.decode_any(payload)):.2f} | {per_call_us(full):.2f} "
        f"| {per_call_us(validated):.2f} |"
    )


def codec_costs() -> None:
    keys = SwarmKeys("bench")
    neighbours = tuple(Relative(id=j, r_rel=(1.0 * j, -0.5), O_rel=0.1 * j, range_m=1.0 * j) for j in range(1, 9))
    samples = {
        "AgentState (2 flows)": (agent_state(), keys.state(3), 3),
        "Sensing (8 neighbours)": (
            Sensing(
                agent=3,
                seq=0,
                t_s=1.0,
                step=20,
                psi=0.2,
                v_meas=0.5,
                omega_meas=0.0,
                neighbours=neighbours,
                reference=Relative(id=0, r_rel=(4.0, 0.0), O_rel=0.3, range_m=4.0),
                dt_s=0.05,
            ),
            keys.sensing(3),
            3,
        ),
        "Command": (Command(agent=3, seq=0, t_s=1.0, step=20, v_m_s=0.5, omega_rad_s=0.1), keys.cmd(3), 3),
        "Status (4 counters)": (
            Status(who="agent/3", seq=0, t_s=1.0, state="running", counters={f"c{i}": i for i in range(4)}),
            keys.status(3),
            3,
        ),
    }
    print("| message | bytes | encode µs | decode_any µs | decode (type, sender, seq) µs | Validator µs |")
    print("|---|---|---|---|---|---|")
    for name, (message, key, sender) in samples.items():
        print(measure_one(name, message, key, sender, keys))
    bad = codec.encode(agent_state(v_hat=math.nan))
    big = codec.encode(agent_state(v_hat=5e3))

    def reject(payload: bytes) -> None:
        with contextlib.suppress(MessageError):
            codec.decode(payload, codec.AgentState, 3)

    print(
        f"reject non_finite {per_call_us(lambda: reject(bad), 10_000):.2f} µs, "
        f"magnitude {per_call_us(lambda: reject(big), 10_000):.2f} µs, "
        f"decode (garbage) {per_call_us(lambda: reject(b'garbage'), 10_000):.2f} µs"
    )


async def latency() -> None:
    keys = SwarmKeys("bench")
    port = free_port()
    with (
        open_session(router_config(port)),
        Bus(client_config(port)) as listener,
        Bus(client_config(port)) as talker,
    ):
        ages: list[float] = []
        validator = codec.Validator(keys)

        def handle(key: str, payload: bytes) -> None:
            _, message = validator(key, payload)
            ages.append(time.monotonic() - message.t_s)

        listener.subscribe(keys.all_states(), handle)
        await wait_until(lambda: talker.matching(keys.state(1)), 5.0, "match")
        for seq in range(500):
            talker.publish(keys.state(1), agent_state(sender=1, seq=seq, t_s=time.monotonic()))
            await asyncio.sleep(0.02)
        await wait_until(lambda: len(ages) == 500, 5.0, "500")
        report("same process, client → router → client → loop, 50 Hz", ages)

        ages.clear()
        async with spawn_child("publish", port, keys.name, 2, 500, 50.0) as child:
            await child.expect("ready")
            await wait_until(lambda: len(ages) == 500, 20.0, "500 from child")
        report("child process → router → client → loop, 50 Hz", ages)


def report(what: str, ages: list[float]) -> None:
    ages = sorted(ages)
    q = lambda f: 1e3 * ages[int(f * (len(ages) - 1))]  # noqa: E731
    print(f"{what}: p50 {q(0.5):.2f} ms, p90 {q(0.9):.2f} ms, p99 {q(0.99):.2f} ms, max {q(1.0):.2f} ms")


if __name__ == "__main__":
    codec_costs()
    asyncio.run(latency())
