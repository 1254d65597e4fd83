"""A running multilink session that has its TCP link but not its UDP one is reopened
(:meth:`swarm.transport.session.Bus.watch_links`), and everything declared on the bus carries over:
subscribers (pushed and polled) deliver each sample once, publishers reach the others, and the
liveliness token never goes (no DELETE). The half-open UDP link seen through lossy links (the
router holding a UDP link the session does not, docs/network.md) is stood in for by a ``udp/``
endpoint nobody listens on: from the session's side the same links, TCP only. Real Zenoh on loopback."""

from __future__ import annotations

import asyncio
import threading
import time

import zenoh

from swarm.net.launch import free_ports
from swarm.proc.sessions import client_session_config
from swarm.transport.session import Bus, config_for, router_config


async def _until(cond, timeout_s: float, what: str, step=None) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, what
        if step is not None:
            step()
        await asyncio.sleep(0.02)


def test_a_session_without_its_udp_link_is_reopened_and_keeps_everything_declared():
    tcp_port, = free_ports(1)
    udp_port, dead_udp = free_ports(2, protocol="udp")
    hub = zenoh.open(router_config(tcp_port, udp_port=udp_port))
    other = zenoh.open(config_for("client", connect=[f"tcp/127.0.0.1:{tcp_port}"]))
    events: list[str] = []
    lock = threading.Lock()

    def on_alive(sample) -> None:
        with lock:
            events.append(str(sample.kind))

    other.liveliness().declare_subscriber("swarm/t/agent/1/alive", on_alive, history=True)
    heard: list[bytes] = []
    other.declare_subscriber("swarm/t/agent/1/state", lambda s: heard.append(s.payload.to_bytes()))

    async def main() -> None:
        conf = client_session_config("agent", 1, "t", router=f"tcp/127.0.0.1:{tcp_port},udp/127.0.0.1:{dead_udp}")
        with Bus(conf) as bus:
            assert bus.multilink
            pushed: list[bytes] = []
            polled: list[bytes] = []
            bus.subscribe("swarm/t/agent/2/state", lambda _k, p: pushed.append(p))
            ring = bus.subscribe("swarm/t/agent/3/state", lambda _k, p, _t: polled.append(p), poll=True, capacity=64)
            bus.declare_token("swarm/t/agent/1/alive")
            await _until(lambda: events == ["SampleKind.PUT"], 10.0, "the token seen")
            watch = asyncio.create_task(bus.watch_links(check_s=0.05, missing_s=0.5, token_grace_s=0.5))
            try:
                await _until(lambda: bus.retired >= 1, 30.0, "no reopen and retirement of the old session")
                assert bus.reopens >= 1
                pub2 = other.declare_publisher("swarm/t/agent/2/state")
                pub3 = other.declare_publisher("swarm/t/agent/3/state")


                def warm() -> None:  # until the new session's subscribers are known to the router
                    pub2.put(b"w")
                    pub3.put(b"w")
                    ring.drain()

                await _until(lambda: b"w" in pushed and b"w" in polled, 10.0, "nothing after the reopen", step=warm)
                await asyncio.sleep(0.1)  # the last warm-up puts in flight land before the count starts
                ring.drain()
                pushed.clear()
                polled.clear()
                for i in range(20):
                    pub2.put(b"%d" % i)
                    pub3.put(b"%d" % i)
                await _until(lambda: len(pushed) >= 20 and len(polled) >= 20, 10.0, f"{len(pushed)}, {len(polled)} of 20",
                             step=ring.drain)
                await asyncio.sleep(0.3)  # any duplicate would arrive within this
                ring.drain()
                assert sorted(pushed, key=int) == [b"%d" % i for i in range(20)]  # each once
                assert sorted(polled, key=int) == [b"%d" % i for i in range(20)]
                n0 = len(heard)
                await _until(lambda: len(heard) > n0, 10.0, "the bus's puts after the reopen",
                             step=lambda: bus.put("swarm/t/agent/1/state", b"s"))
            finally:
                watch.cancel()
            with lock:
                assert events == ["SampleKind.PUT"], events  # the token never went through the reopen

    try:
        asyncio.run(main())
    finally:
        other.close()
        hub.close()
