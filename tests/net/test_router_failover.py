"""The router is not a single point of failure: a process given two routers (``--router
tcp/A,tcp/B``, :func:`swarm.proc.sessions.client_session_config`) fails over to the second when
the first goes, and its puts reach a subscriber on the second again; a session over a router's
``tcp/`` and ``udp/`` endpoints (multilink) reaches another such session through the router.
Real Zenoh sessions on loopback."""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh

from swarm.errors import ConfigError
from swarm.net.launch import free_ports
from swarm.proc.sessions import client_session_config
from swarm.transport.session import config_for, router_config


def _counter():
    got: list[float] = []
    lock = threading.Lock()

    def on_sample(_sample) -> None:
        with lock:
            got.append(time.monotonic())

    def count() -> int:
        with lock:
            return len(got)

    return on_sample, count


def _put_until(pub, count, n: int, timeout_s: float) -> bool:
    """Put every 20 ms until ``count()`` reaches ``n`` (True) or ``timeout_s`` passes (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pub.put(b"x")
        if count() >= n:
            return True
        time.sleep(0.02)  # the put rate, not a wait for an outcome
    return False


def test_a_process_fails_over_to_the_second_router():
    pa, pb = free_ports(2)
    router_b = zenoh.open(router_config(pb))
    ra_conf = router_config(pa)
    ra_conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{pb}"]))  # base station A meshed with B
    router_a = zenoh.open(ra_conf)
    sub = zenoh.open(config_for("client", connect=[f"tcp/127.0.0.1:{pb}"]))
    on_sample, count = _counter()
    sub.declare_subscriber("swarm/t/agent/1/state", on_sample)
    conf = client_session_config("agent", 1, "t", router=f"tcp/127.0.0.1:{pa},tcp/127.0.0.1:{pb}", connect_timeout_ms=5000)
    assert json.loads(conf.get_json("mode")) == "client"
    agent = zenoh.open(conf)
    try:
        pub = agent.declare_publisher("swarm/t/agent/1/state")
        assert _put_until(pub, count, 5, 20.0), "no sample through router A and B"
        routers = {str(zid) for zid in agent.info.routers_zid()}
        assert routers == {str(router_a.info.zid())}  # the first one listed
        router_a.close()  # base station A goes
        before = count()
        assert _put_until(pub, count, before + 5, 30.0), "no sample after router A went"
        assert {str(zid) for zid in agent.info.routers_zid()} == {str(router_b.info.zid())}
    finally:
        agent.close()
        sub.close()
        router_b.close()


def test_two_multilink_sessions_reach_each_other_through_the_router():
    """``tcp/…,udp/…`` of one router: a session over both links; best-effort and reliable puts of one
    such session reach another (a router does not forward between two peers: the sessions are routers)."""
    tcp_port, = free_ports(1)
    udp_port, = free_ports(1, protocol="udp")
    hub = zenoh.open(router_config(tcp_port, udp_port=udp_port))
    router = f"tcp/127.0.0.1:{tcp_port},udp/127.0.0.1:{udp_port}"
    a = zenoh.open(client_session_config("agent", 1, "t", router=router))
    b = zenoh.open(client_session_config("agent", 2, "t", router=router))
    try:
        on_be, count_be = _counter()
        on_rel, count_rel = _counter()
        b.declare_subscriber("swarm/t/agent/1/state", on_be)
        b.declare_subscriber("swarm/t/agent/1/cmd", on_rel)
        be = a.declare_publisher("swarm/t/agent/1/state", reliability=zenoh.Reliability.BEST_EFFORT)
        rel = a.declare_publisher("swarm/t/agent/1/cmd")
        assert _put_until(be, count_be, 20, 20.0)
        assert _put_until(rel, count_rel, 20, 20.0)
        deadline = time.monotonic() + 20.0
        while len(list(a.info.links())) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)  # polling for the second link, deadline above
        protocols = sorted(str(link).split("src: ")[1].split("/")[0] for link in a.info.links())
        assert protocols == ["tcp", "udp"]
    finally:
        a.close()
        b.close()
        hub.close()


def test_a_multilink_session_opens_its_tcp_link_first():
    """A multilink session's TCP link is up when ``zenoh.open`` returns, every time: its ``tcp/``
    endpoint is connected before the ``udp/`` one is tried (``TCP_FIRST``). A ``router`` session
    otherwise connects both in the background and the UDP link came first in 4 of 10 opens on
    loopback (through the fault proxy at 0 ms nearly always: agents reopened 8 times and ran on a
    session that delivered nothing, the "20 % loss at 0 ms" cell of the sweep)."""
    tcp_port, = free_ports(1)
    udp_port, = free_ports(1, protocol="udp")
    hub = zenoh.open(router_config(tcp_port, udp_port=udp_port))
    router = f"udp/127.0.0.1:{udp_port},tcp/127.0.0.1:{tcp_port}"  # the order given does not matter
    try:
        firsts = []
        for _ in range(12):
            s = zenoh.open(client_session_config("agent", 1, "t", router=router))
            try:
                firsts.append(sorted(str(link).split("src: ")[1].split("/")[0] for link in s.info.links()))
            finally:
                s.close()
        assert all("tcp" in f for f in firsts), firsts
    finally:
        hub.close()


@pytest.mark.parametrize("router", ["tcp/127.0.0.1:1,udp/127.0.0.2:2", "tcp/127.0.0.1:1,udp/127.0.0.1:2,udp/127.0.0.1:3"])
def test_bad_endpoint_lists_name_the_option(router):
    with pytest.raises(ConfigError) as exc:
        client_session_config("agent", 1, "t", router=router)
    assert exc.value.field == "--router"
