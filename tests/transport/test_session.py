"""Zenoh configs and Bus over real sessions on 127.0.0.1: in-process, child processes, liveliness, floods."""

from __future__ import annotations

import asyncio
import json
import statistics
import time

import pytest
import zenoh
from transport_helpers import agent_state, free_port, spawn_child, wait_until, wait_until_blocking

from swarm.errors import ConfigError, MessageError
from swarm.transport import codec
from swarm.transport.codec import Validator
from swarm.transport.keys import Kind, SwarmKeys
from swarm.transport.messages import AgentState
from swarm.transport.session import (
    Bus,
    TransportError,
    client_config,
    client_config_for,
    config_for,
    open_session,
    router_config,
    tcp_endpoint,
)

KEYS = SwarmKeys("t")


# ---- configs -------------------------------------------------------------------------------------
def test_config_for_writes_every_endpoint_explicitly() -> None:
    config = config_for("router", listen=["tcp/127.0.0.1:7000"])
    assert json.loads(config.get_json("mode")) == "router"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7000"]
    assert json.loads(config.get_json("connect/endpoints")) == []
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("scouting/delay")) == 0
    client = client_config(7000)
    assert json.loads(client.get_json("listen/endpoints")) == []  # not Zenoh's default of every interface
    assert json.loads(client.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7000"]
    peer = config_for(
        "peer",
        listen=["tcp/127.0.0.1:7001"],
        connect=["tcp/127.0.0.1:7000"],
        gossip=True,
        autoconnect_strategy="greater-zid",
    )
    assert json.loads(peer.get_json("scouting/gossip/enabled")) is True
    assert json.loads(peer.get_json("scouting/gossip/autoconnect_strategy")) == "greater-zid"
    assert tcp_endpoint("::1", 7447) == "tcp/[::1]:7447"


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"mode": "hub", "listen": ["tcp/127.0.0.1:1"]}, "mode"),
        ({"mode": "router", "listen": ["127.0.0.1:7447"]}, "listen"),
        ({"mode": "router", "listen": "tcp/127.0.0.1:7447"}, "listen"),
        ({"mode": "client", "listen": ["tcp/127.0.0.1:1"], "connect": ["tcp/127.0.0.1:2"]}, "listen"),
        ({"mode": "client"}, "connect"),
        ({"mode": "peer"}, "listen"),
        (
            {"mode": "client", "connect": ["tcp/127.0.0.1:1"], "extra": {"transport/unicast/max_links": "x"}},
            "extra.transport/unicast/max_links",
        ),
    ],
)
def test_config_for_rejects_what_cannot_work(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        config_for(**kwargs)
    assert info.value.field == field


def test_client_config_for_takes_tcp_and_udp_endpoints_and_the_router_can_listen_on_both() -> None:
    assert tcp_endpoint("127.0.0.1", 7447, "udp") == "udp/127.0.0.1:7447"
    router = router_config(7000, udp_port=7001)
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7000", "udp/127.0.0.1:7001"]
    for endpoint in ("tcp/127.0.0.1:7000", "udp/127.0.0.1:7001", "tcp/[::1]:7000"):
        assert json.loads(client_config_for(endpoint).get_json("connect/endpoints")) == [endpoint]
    for bad in ("quic/127.0.0.1:7000", "127.0.0.1:7000", "udp/127.0.0.1", "tcp/a:b:7000"):
        with pytest.raises(ConfigError) as info:
            client_config_for(bad)
        assert info.value.field == "--router"
    port = free_port()
    with open_session(router_config(free_port(), udp_port=port)) as _, open_session(client_config_for(f"udp/127.0.0.1:{port}")) as c:
        assert len(list(c.info.routers_zid())) == 1  # a real session over UDP


def test_a_client_without_its_router_fails_fast() -> None:
    start = time.monotonic()
    with pytest.raises(TransportError, match=r"zenoh\.open"), open_session(client_config(free_port())):
        pass
    assert time.monotonic() - start < 5.0


# ---- in-process ----------------------------------------------------------------------------------
@pytest.mark.parametrize("direct_callbacks", [False, True], ids=["python-thread", "zenoh-thread"])
def test_agent_state_through_bus_into_the_loop(router_port: int, direct_callbacks: bool) -> None:
    """Router session (fixture) + two client Buses in this process, one publishing, one subscribed."""

    async def main() -> None:
        received: list[tuple[object, AgentState]] = []
        validator = Validator(KEYS)
        listener = Bus(client_config(router_port), direct_callbacks=direct_callbacks)
        with listener, Bus(client_config(router_port)) as talker:
            loop = asyncio.get_running_loop()
            threads: set[bool] = set()

            def handle(key: str, payload: bytes) -> None:
                threads.add(asyncio.get_running_loop() is loop)  # handlers run on the loop thread
                received.append(validator(key, payload))

            subscription = listener.subscribe(KEYS.all_states(), handle)
            await wait_until(lambda: talker.matching(KEYS.state(3)), 5.0, "the subscriber to match")
            sent = [agent_state(sender=3, seq=seq, t_s=0.05 * seq) for seq in range(5)]
            for message in sent:
                talker.publish(KEYS.state(3), message)
            talker.put(KEYS.state(3), b"\x92garbage")  # counted, not delivered as a message
            await wait_until(lambda: subscription.delivered == 6, 5.0, "6 samples")
        assert [m for _, m in received] == sent
        assert all(parsed.kind is Kind.STATE and parsed.agent == 3 for parsed, _ in received)
        assert validator.counter == {"decode": 1}
        assert threads == {True}
        assert subscription.arrived == 6 and subscription.dropped == 0

    asyncio.run(main())


def test_handler_errors_are_reported_and_do_not_stall_the_inbox(router_port: int) -> None:
    async def main() -> None:
        seen: list[bytes] = []
        reported: list[dict] = []
        loop = asyncio.get_running_loop()
        loop.set_exception_handler(lambda _loop, context: reported.append(context))

        def handle(_key: str, payload: bytes) -> None:
            seen.append(payload)
            if payload == b"boom":
                raise MessageError("decode", "a handler that lets an error escape")

        with Bus(client_config(router_port)) as listener, Bus(client_config(router_port)) as talker:
            subscription = listener.subscribe(KEYS.reshape("cli"), handle)
            await wait_until(lambda: talker.matching(KEYS.reshape("cli")), 5.0, "the subscriber to match")
            for payload in (b"a", b"boom", b"b"):
                talker.put(KEYS.reshape("cli"), payload)
            await wait_until(lambda: len(seen) == 3, 5.0, "3 payloads")
        assert seen == [b"a", b"boom", b"b"]
        assert subscription.handler_errors == 1
        assert len(reported) == 1 and isinstance(reported[0]["exception"], MessageError)

    asyncio.run(main())


def test_a_saturated_loop_drops_the_oldest_and_counts_them(router_port: int) -> None:
    """The loop is held busy while 300 samples arrive into an inbox of 50: 250 dropped, newest kept."""

    async def main() -> None:
        seqs: list[int] = []
        with (
            Bus(client_config(router_port), inbox_capacity=50) as listener,
            Bus(client_config(router_port)) as talker,
        ):
            subscription = listener.subscribe(KEYS.all_states(), lambda _k, p: seqs.append(codec.decode(p, AgentState, 3).seq))
            await wait_until(lambda: talker.matching(KEYS.state(3)), 5.0, "the subscriber to match")
            for seq in range(300):
                talker.publish(KEYS.state(3), agent_state(seq=seq))
            # Hold the loop (no await) until Zenoh has handed over everything.
            wait_until_blocking(lambda: subscription.arrived == 300, 10.0, "300 samples to arrive")
            await wait_until(lambda: subscription.pending == 0, 5.0, "the inbox to drain")
        assert subscription.dropped == 250 and subscription.delivered == 50
        assert subscription.arrived == subscription.delivered + subscription.dropped
        assert seqs == list(range(250, 300))

    asyncio.run(main())


@pytest.mark.parametrize("direct_callbacks", [False, True], ids=["python-thread", "zenoh-thread"])
def test_a_no_wake_subscription_waits_for_drain_and_stamps_arrival(router_port: int, direct_callbacks: bool) -> None:
    """wake=False: samples stay in the inbox (the loop is free to run) until drain(); each carries
    the monotonic time it arrived on Zenoh's thread, not the time it was drained."""

    async def main() -> None:
        got: list[tuple[int, float]] = []
        with Bus(client_config(router_port), direct_callbacks=direct_callbacks) as listener, Bus(client_config(router_port)) as talker:
            subscription = listener.subscribe(
                KEYS.all_states(), lambda _k, p, at: got.append((codec.decode(p, AgentState, 3).seq, at)), wake=False
            )
            await wait_until(lambda: talker.matching(KEYS.state(3)), 5.0, "the subscriber to match")
            t_sent = time.monotonic()
            for seq in range(5):
                talker.publish(KEYS.state(3), agent_state(seq=seq))
            await wait_until(lambda: subscription.arrived == 5, 5.0, "5 samples to arrive")
            await asyncio.sleep(0)  # the loop ran, and nothing was handed over
            assert got == [] and subscription.pending == 5
            time.sleep(0.05)
            t_drain = time.monotonic()
            assert subscription.drain() == 5
            assert subscription.drain() == 0
        assert [seq for seq, _ in got] == list(range(5))
        stamps = [at for _, at in got]
        assert stamps == sorted(stamps)
        assert t_sent <= stamps[0] and stamps[-1] <= t_drain - 0.04  # arrival, not drain, time
        assert subscription.delivered == 5 and subscription.pending == 0

    asyncio.run(main())


def test_a_poll_subscription_keeps_samples_in_zenoh_until_drain(router_port: int) -> None:
    """poll=True: nothing reaches Python until drain(); the handler gets the drain's time; the ring
    keeps the newest ``capacity`` samples and a drain that finds it full counts an overflow."""

    async def main() -> None:
        got: list[tuple[int, float]] = []
        marks: list[int] = []
        with Bus(client_config(router_port), direct_callbacks=True) as listener, Bus(client_config(router_port)) as talker:
            keys_got: set[str] = set()
            sub = listener.subscribe(KEYS.state(3), lambda k, p, at: (keys_got.add(k), got.append((codec.decode(p, AgentState, 3).seq, at))),
                                     poll=True, capacity=4)
            # a wildcard ring hands each sample its own key (an exact one, its key without asking Zenoh)
            every: list[str] = []
            wild = listener.subscribe(KEYS.all_states(), lambda k, _p, _at: every.append(k), poll=True, capacity=16)
            # a stamped subscription on the same session, behind which the state samples queue up
            mark = listener.subscribe(KEYS.state(4), lambda _k, p, _at: marks.append(codec.decode(p, AgentState, 4).seq), wake=False)
            await wait_until(lambda: talker.matching(KEYS.state(3)) and talker.matching(KEYS.state(4)), 5.0, "the subscribers to match")
            t_sent = time.monotonic()
            for seq in range(3):
                talker.publish(KEYS.state(3), agent_state(seq=seq))
            talker.publish(KEYS.state(4), agent_state(seq=0, sender=4))
            await wait_until(lambda: (mark.drain(), len(marks) == 1)[1], 5.0, "the marker to arrive")
            assert got == [] and sub.pending == 0 and sub.arrived == 0  # still in Zenoh's ring
            assert sub.drain() == 3 and sub.drain() == 0
            assert [seq for seq, _ in got] == [0, 1, 2]
            assert len({at for _, at in got}) == 1 and got[0][1] >= t_sent  # one drain, one time
            assert sub.delivered == sub.arrived == 3 and sub.overflows == 0 and sub.dropped == 0
            assert keys_got == {KEYS.state(3)}
            assert wild.drain() == 4 and sorted(every) == [KEYS.state(3)] * 3 + [KEYS.state(4)]
            got.clear()
            for seq in range(3, 13):  # 10 more into a ring of 4
                talker.publish(KEYS.state(3), agent_state(seq=seq))
            talker.publish(KEYS.state(4), agent_state(seq=1, sender=4))
            await wait_until(lambda: (mark.drain(), len(marks) == 2)[1], 5.0, "the second marker")
            assert sub.drain() == 4
            assert [seq for seq, _ in got] == [9, 10, 11, 12]  # the newest kept, the oldest dropped
            assert sub.overflows == 1
            sub.undeclare()
            assert sub.drain() == 0

    asyncio.run(main())


def test_a_closed_bus_refuses_new_work(router_port: int) -> None:
    bus = Bus(client_config(router_port))
    bus.close()
    bus.close()  # idempotent
    with pytest.raises(TransportError):
        bus.put(KEYS.state(1), b"x")
    with pytest.raises(TransportError, match="closed"):
        bus.subscribe(KEYS.all_states(), lambda _k, _p: None, loop=asyncio.new_event_loop())


# ---- child OS processes --------------------------------------------------------------------------
@pytest.mark.processes
def test_agent_state_from_a_child_process_with_latency(router_port: int) -> None:
    """A child process publishes 100 AgentStates at 50 Hz; they arrive in order, each within its age."""

    async def main() -> None:
        ages: list[float] = []
        messages: list[AgentState] = []
        validator = Validator(KEYS)

        def handle(key: str, payload: bytes) -> None:
            _, message = validator(key, payload)
            ages.append(time.monotonic() - message.t_s)  # CLOCK_MONOTONIC is system-wide on Linux
            messages.append(message)

        with Bus(client_config(router_port)) as bus:
            bus.subscribe(KEYS.all_states(), handle)
            async with spawn_child("publish", router_port, KEYS.name, 7, 100, 50.0) as child:
                await child.expect("ready")
                await wait_until(lambda: len(messages) == 100, 10.0, "100 states from the child")
                await child.expect("done")
        assert [m.seq for m in messages] == list(range(100))
        assert all(m.sender == 7 for m in messages)
        assert not validator.counter
        ages.sort()
        p50, p99 = ages[50] * 1e3, ages[98] * 1e3
        print(f"\nchild → router → client → loop at 50 Hz: p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {ages[-1] * 1e3:.2f} ms")
        assert p50 < 50.0

    asyncio.run(main())


@pytest.mark.processes
def test_liveliness_token_of_a_killed_child_disappears(router_port: int) -> None:
    async def main() -> None:
        events: list[tuple[str, bool]] = []
        validator = Validator(KEYS)

        def on_alive(key: str, alive: bool) -> None:
            events.append((key, alive))
            validator.note_alive(key, alive)

        with Bus(client_config(router_port)) as bus:
            bus.subscribe_liveliness(KEYS.all_alive(), on_alive)
            async with spawn_child("token", router_port, KEYS.name, 5) as child:
                await child.expect("ready")
                await wait_until(lambda: (KEYS.alive(5), True) in events, 5.0, "the token to appear")
                child.kill()
                start = time.monotonic()
                await wait_until(lambda: (KEYS.alive(5), False) in events, 10.0, "the token to disappear")
                print(f"\ntoken gone {1e3 * (time.monotonic() - start):.1f} ms after SIGKILL")
                assert child.process.returncode is not None or await child.process.wait() != 0
        assert events == [(KEYS.alive(5), True), (KEYS.alive(5), False)]

    asyncio.run(main())


@pytest.mark.processes
def test_liveliness_history_reports_tokens_already_alive(router_port: int) -> None:
    async def main() -> None:
        with Bus(client_config(router_port)) as bus:
            async with spawn_child("token", router_port, KEYS.name, 9) as child:
                await child.expect("ready")
                events: list[tuple[str, bool]] = []
                bus.subscribe_liveliness(KEYS.all_alive(), lambda k, a: events.append((k, a)), history=True)
                await wait_until(lambda: events == [(KEYS.alive(9), True)], 5.0, "the token from history")

    asyncio.run(main())


@pytest.mark.processes
def test_flood_of_1000_per_second_keeps_the_loop_responsive(router_port: int) -> None:
    """A child floods 1000 AgentStates/s for 1 s; a 5 ms ticker on the loop measures its lag."""
    count = 1000

    async def main() -> None:
        validator = Validator(KEYS)
        lags: list[float] = []
        flooding = True

        async def ticker() -> None:
            period = 0.005
            while flooding:
                start = time.monotonic()
                await asyncio.sleep(period)
                lags.append(time.monotonic() - start - period)

        with Bus(client_config(router_port)) as bus:
            subscription = bus.subscribe(KEYS.all_states(), validator)
            async with (
                asyncio.TaskGroup() as tasks,
                spawn_child("publish", router_port, KEYS.name, 11, count, 1000.0) as child,
            ):
                await child.expect("ready")
                tasks.create_task(ticker(), name="lag-ticker")
                start = time.monotonic()
                await wait_until(lambda: subscription.arrived == count, 15.0, f"{count} states")
                await wait_until(lambda: subscription.pending == 0, 5.0, "the inbox to drain")
                elapsed = time.monotonic() - start
                flooding = False
                await child.expect("done")
        lags.sort()
        p50, p99, worst = (1e3 * lags[int(q * (len(lags) - 1))] for q in (0.5, 0.99, 1.0))
        print(
            f"\nflood {count} in {elapsed:.2f} s: delivered {subscription.delivered}, "
            f"dropped {subscription.dropped}; "
            f"loop lag p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {worst:.2f} ms over {len(lags)} ticks; "
            f"rejects {dict(validator.counter)}"
        )
        assert subscription.arrived == subscription.delivered + subscription.dropped
        assert subscription.dropped == 0  # the default inbox is far from full at 1000/s
        assert not validator.counter
        assert len(lags) > 100  # the ticker ran throughout
        assert statistics.median(lags) < 0.010 and worst < 250.0  # ms; a blocked loop would show seconds

    asyncio.run(main())


def test_zenoh_api_facts_this_module_relies_on(router_port: int) -> None:
    """Pins the zenoh-python behaviour that surprised us, so an upgrade that changes it is noticed."""
    with open_session(client_config(router_port)) as session:
        publisher = session.declare_publisher(KEYS.state(1))
        status = publisher.matching_status  # a property returning MatchingStatus (the .pyi says bool)
        assert isinstance(status.matching, bool)
        assert isinstance(zenoh.ZError("x"), Exception)
