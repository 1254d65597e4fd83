"""The fault proxy on real sockets (loopback; the proxy is its own process): what arrives, when, and in
what order, against the configured faults.

Where the faults are random the proxy's choices are replayed from the same seed (the models are
pure), so a test knows exactly which packets must arrive; the statistics of what arrived are then
checked against the configured values with 4.5 standard errors (fixed seeds: the same every run).
Timing on a shared 2-core machine: a datagram leaves the proxy no earlier than its drawn delay;
what the machine adds on top (timers, scheduling; 1-8 ms median under load) is measured on a
fixed-delay link at the same time, and the faulted link must add the same.
"""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest
from net_helpers import (
    HEADER,
    TcpSink,
    UdpSink,
    datagram,
    fault_proxy,
    free_port,
    message_times,
    tcp_sender,
    udp_sender,
    wait_until,
)

from swarm.net.faults import DatagramModel, LinkFaults, Partition


def _send_paced(port: int, n: int, sink: UdpSink, arrivals: np.ndarray, ahead: int = 1000) -> None:
    """Send datagrams 0..n-1, never more than ``ahead`` beyond what has arrived: ``arrivals[i]`` is how
    many datagrams must have arrived once every datagram before i has (the proxy, on a loaded
    machine, must not fall so far behind that the kernel drops what it has not read)."""
    tx = udp_sender()
    try:
        for i in range(n):
            tx.sendto(datagram(i), ("127.0.0.1", port))
            if i % 100 == 99 and i >= ahead:
                need = arrivals[i - ahead]
                wait_until(lambda need=need: len(sink.got) >= need, 30, f"{need} datagrams to arrive", 0.0005)
    finally:
        tx.close()


def _replay(f: LinkFaults, seed: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(kept, duplicated, held back) per packet, as link 1 of a proxy seeded ``seed`` decides them."""
    model = DatagramModel(f, seed, 1, 0)
    kept, dup, held = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool)
    for i in range(n):
        before = model.counters.reordered
        out = model.admit(0.0, 64)
        kept[i], dup[i], held[i] = bool(out), len(out) == 2, model.counters.reordered > before
    return kept, dup, held


def _bursts(lost: np.ndarray) -> np.ndarray:
    edges = np.diff(np.r_[0, lost.astype(np.int8), 0])
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


# ---- UDP ----------------------------------------------------------------------------------------------------
def test_udp_delay_is_the_drawn_delay_plus_the_timer_noise_of_a_fixed_delay(tmp_path):
    """Two links at once: 20 ± 5 ms and exactly 20 ms. The fixed link measures what the machine adds
    (timers, scheduling: load-dependent); the jittered link must add the same on top of its draws."""
    jittered = LinkFaults(delay_ms=20, jitter_ms=5)  # uniform on [15, 25] ms; 12 ms apart: the FIFO never binds
    fixed = LinkFaults(delay_ms=20)
    n = 300
    with UdpSink() as a, UdpSink() as b, \
            fault_proxy(tmp_path, [("jittered", "udp", a.port, jittered), ("fixed", "udp", b.port, fixed)], seed=5) as proxy:
        tx = udp_sender()
        for i in range(n):
            tx.sendto(datagram(i), ("127.0.0.1", proxy.ports["jittered"]))
            tx.sendto(datagram(i), ("127.0.0.1", proxy.ports["fixed"]))
            time.sleep(0.012)
        tx.close()
        wait_until(lambda: len(a.got) >= n and len(b.got) >= n, 10, "every datagram")
    got_j, got_f = sorted(a.got), sorted(b.got)
    assert [g[0] for g in got_j] == [g[0] for g in got_f] == list(range(n))
    model = DatagramModel(jittered, 5, 1, 0)  # link 1 of the proxy, towards the upstream
    drawn = np.array([model.delay() for _ in range(n)])
    d = np.sort(drawn * 1000)
    ks = max((np.arange(1, n + 1) / n - (d - 15) / 10).max(), ((d - 15) / 10 - np.arange(n) / n).max())
    assert ks < 1.95 / math.sqrt(n)  # the draws are uniform on [15, 25] ms (Kolmogorov-Smirnov, α = 0.001)
    noise_j = np.array([g[2] - g[1] for g in got_j]) - drawn
    noise_f = np.array([g[2] - g[1] for g in got_f]) - 0.020
    assert noise_j.min() >= -1e-6 and noise_f.min() >= -1e-6  # never before its delay
    # the same noise, to the resolution of the loop's timers (epoll: 1 ms): the jittered link adds nothing
    # else (a draw applied to the wrong packet would spread noise_j over ±10 ms)
    for q in (0.25, 0.5, 0.75):
        assert abs(np.quantile(noise_j, q) - np.quantile(noise_f, q)) < 0.0015, q
    assert np.median(noise_f) < 0.020  # a sanity bound that holds on a loaded machine (quiet: ~0.3 ms)


def test_udp_gilbert_elliott_loss_on_the_wire(tmp_path):
    f = LinkFaults(loss=0.2, loss_burst_packets=3)
    n, seed = 40_000, 9
    kept, _, _ = _replay(f, seed, n)
    with UdpSink() as sink, fault_proxy(tmp_path, [("a", "udp", sink.port, f)], seed=seed) as proxy:
        _send_paced(proxy.ports["a"], n, sink, np.cumsum(kept) - kept)
        wait_until(lambda: len(sink.got) >= kept.sum(), 30, "the kept datagrams")
        stats = proxy.stop()["a"]
    seqs = [g[0] for g in sink.got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # in order, once each
    received = np.zeros(n, bool)
    received[seqs] = True
    assert (received == kept).all()  # exactly the packets the seeded model kept: no other loss on the way
    assert stats["up"]["lost"] == n - kept.sum() and stats["up"]["packets_in"] == n
    lost = ~received
    ge = f.ge
    lam = 1 - ge.p - ge.r
    se_rate = math.sqrt(0.2 * 0.8 / n * (1 + lam) / (1 - lam))
    assert abs(lost.mean() - 0.2) < 4.5 * se_rate
    bursts = _bursts(lost)
    se_burst = math.sqrt(1 - ge.r) / ge.r / math.sqrt(bursts.size)
    assert abs(bursts.mean() - 3.0) < 4.5 * se_burst


def test_udp_duplication_and_reordering_on_the_wire(tmp_path):
    f = LinkFaults(reorder=0.1, reorder_ms=250, duplicate=0.05)  # a long hold: overtaken even if the proxy stalls
    n, seed = 6000, 11
    _, dup, held = _replay(f, seed, n)
    with UdpSink() as sink, fault_proxy(tmp_path, [("a", "udp", sink.port, f)], seed=seed) as proxy:
        copies = 1 + dup
        _send_paced(proxy.ports["a"], n, sink, np.cumsum(copies) - copies)
        wait_until(lambda: len(sink.got) >= n + dup.sum(), 30, "every datagram and copy")
    seqs = np.array([g[0] for g in sink.got])  # in order of arrival
    copies = np.bincount(seqs, minlength=n)
    assert (copies == 1 + dup).all()
    late = np.zeros(n, bool)  # arrived after a packet sent later
    highest = -1
    for seq in seqs:
        late[seq] |= seq < highest
        highest = max(highest, seq)
    sent = np.zeros(n)
    for g in sink.got:
        sent[g[0]] = g[1]
    next_free = np.full(n, np.inf)  # when the next datagram that was not held back was sent
    for i in range(n - 2, -1, -1):
        next_free[i] = next_free[i + 1] if held[i + 1] else sent[i + 1]
    followed = next_free - sent < 0.100  # the proxy would have to stall 150 ms for it not to overtake
    assert not (late & ~held).any()  # only a held-back datagram is ever overtaken...
    assert late[held & followed].all()  # ...and one is whenever the next was sent in time to overtake it
    assert followed.mean() > 0.9
    assert abs(dup.mean() - 0.05) < 4.5 * math.sqrt(0.05 * 0.95 / n)
    assert abs(late[followed].mean() - 0.1) < 4.5 * math.sqrt(0.1 * 0.9 / followed.sum())


def test_udp_rate_cap_and_tail_drop(tmp_path):
    wide = LinkFaults(rate_kbit_s=2000, queue_bytes=1_000_000)  # 250 000 B/s: a 1000 B datagram every 4 ms
    narrow = LinkFaults(rate_kbit_s=2000, queue_bytes=20_000)
    n = 250
    with UdpSink() as a, UdpSink() as b, fault_proxy(tmp_path, [("wide", "udp", a.port, wide), ("narrow", "udp", b.port, narrow)]) as proxy:
        for name in ("wide", "narrow"):
            tx = udp_sender()
            for i in range(n):
                tx.sendto(datagram(i, 1000), ("127.0.0.1", proxy.ports[name]))
            tx.close()
        wait_until(lambda: len(a.got) >= n, 10, "the wide link's datagrams")
        stats = proxy.stop()
    t = np.array([g[2] for g in sorted(a.got)])
    lag = 50  # the median spacing over 50 datagrams: a datagram held up by the loaded machine moves one pair only
    rate = 1000 / np.median((t[lag:] - t[:-lag]) / lag)
    assert abs(rate / 250_000 - 1) < 0.03
    dropped = stats["narrow"]["up"]["queue_dropped"]
    assert dropped >= n - 20_000 // 1000 - 10  # the queue holds 20 datagrams; a few drain while the burst is sent
    assert len(b.got) == n - dropped


def test_udp_partition_schedule(tmp_path):
    f = LinkFaults(partitions=[Partition(0.3, 1.0)])  # cut on [0.3, 1.3) s of the proxy's epoch
    epoch_s = time.time() + 1.0
    with UdpSink() as sink, fault_proxy(tmp_path, [("a", "udp", sink.port, f)], epoch_s=epoch_s) as proxy:
        mono_epoch = time.monotonic() - (time.time() - epoch_s)
        wait_until(lambda: time.monotonic() >= mono_epoch, 5, "the epoch", 0.001)
        tx = udp_sender()
        sent = []
        i = 0
        while (t := time.monotonic() - mono_epoch) < 1.6:
            tx.sendto(datagram(i), ("127.0.0.1", proxy.ports["a"]))
            sent.append(t)
            i += 1
            time.sleep(0.005)
        tx.close()
        stats = proxy.stop()["a"]
    wait_until(lambda: len(sink.got) >= i - stats["up"]["partitioned"], 5, "the datagrams outside the cut")
    sent = np.array(sent)
    received = np.zeros(i, bool)
    received[[g[0] for g in sink.got]] = True
    # the proxy decides at its read, a little after the send: 100 ms of margin for a loaded machine
    assert received[(sent < 0.2) | (sent >= 1.3)].all()
    assert not received[(sent >= 0.3) & (sent < 1.2)].any()
    assert stats["up"]["partitioned"] == (~received).sum()


# ---- TCP ----------------------------------------------------------------------------------------------------
def test_tcp_delay(tmp_path):
    """As the UDP test, through TCP: 20 ± 5 ms against exactly 20 ms, at the same time."""
    jittered, fixed = LinkFaults(delay_ms=20, jitter_ms=5), LinkFaults(delay_ms=20)
    n, size = 200, 64
    with TcpSink() as a, TcpSink() as b, \
            fault_proxy(tmp_path, [("jittered", "tcp", a.port, jittered), ("fixed", "tcp", b.port, fixed)]) as proxy:
        tx_j, tx_f = tcp_sender(proxy.ports["jittered"]), tcp_sender(proxy.ports["fixed"])
        for i in range(n):
            tx_j.sendall(datagram(i, size))
            tx_f.sendall(datagram(i, size))
            time.sleep(0.012)
        tx_j.close()
        tx_f.close()
        wait_until(lambda: a.closed.is_set() and b.closed.is_set(), 10, "the end of both streams")
    lags = []
    for sink in (a, b):
        times = message_times(sink.reads, size)
        assert sorted(times) == list(range(n))
        lags.append(np.array([times[i][1] - times[i][0] for i in range(n)]))
    lag_j, lag_f = lags
    assert lag_j.min() >= 0.015 and lag_f.min() >= 0.020
    # E[lag_j] = 20 ms + E[noise] = E[lag_f]: the jitter is symmetric about the delay
    se = math.sqrt(lag_j.var() / n + lag_f.var() / n)
    assert abs(lag_j.mean() - lag_f.mean()) < 4.5 * se
    assert lag_j.std() > 0.7 * 5 / math.sqrt(3) * 1e-3  # the jitter is there (its sd is 2.9 ms)
    assert np.median(lag_f) < 0.040


def test_tcp_stream_survives_loss_intact_with_retransmission_stalls(tmp_path):
    f = LinkFaults(delay_ms=5, loss=0.3, loss_burst_packets=2)
    payload = bytes(np.random.default_rng(1).integers(0, 256, 300_000, dtype=np.uint8))
    with TcpSink() as sink, fault_proxy(tmp_path, [("a", "tcp", sink.port, f)], seed=4) as proxy:
        tx = tcp_sender(proxy.ports["a"])
        for off in range(0, len(payload), 10_000):
            tx.sendall(payload[off:off + 10_000])
            time.sleep(0.01)
        tx.close()
        wait_until(sink.closed.is_set, 30, "the end of the stream")
        stats = proxy.stop()["a"]["up"]
    assert sink.data == payload  # a stream: every byte, in order, whatever was "lost"
    assert stats["retransmissions"] == stats["lost"] > 0
    transmissions = stats["packets_in"] + stats["retransmissions"]
    assert abs(stats["lost"] / transmissions - 0.3) < 4.5 * math.sqrt(0.3 * 0.7 / transmissions * 3)


def test_tcp_rate_cap(tmp_path):
    f = LinkFaults(rate_kbit_s=4000)  # 500 000 B/s
    payload = b"\x5a" * 1_000_000
    with TcpSink() as sink, fault_proxy(tmp_path, [("a", "tcp", sink.port, f)]) as proxy:
        tx = tcp_sender(proxy.ports["a"])
        threading.Thread(target=lambda: (tx.sendall(payload), tx.close()), daemon=True).start()
        wait_until(sink.closed.is_set, 20, "the end of the stream")
    assert sink.data == payload
    (t0, first), t1 = sink.reads[0], sink.reads[-1][0]
    rate = (len(payload) - len(first)) / (t1 - t0)
    assert abs(rate / 500_000 - 1) < 0.05


def test_tcp_partition_holds_the_stream_until_after_the_heal(tmp_path):
    f = LinkFaults(partitions=[Partition(0.5, 0.7)])  # cut on [0.5, 1.2); RTO 0.2 s, doubling
    epoch_s = time.time() + 1.5
    size = 64
    with TcpSink() as sink, fault_proxy(tmp_path, [("a", "tcp", sink.port, f)], epoch_s=epoch_s) as proxy:
        mono_epoch = time.monotonic() - (time.time() - epoch_s)
        tx = tcp_sender(proxy.ports["a"])
        wait_until(lambda: time.monotonic() >= mono_epoch, 5, "the epoch", 0.001)
        i = 0
        while time.monotonic() - mono_epoch < 3.0:
            tx.sendall(datagram(i, size))
            i += 1
            time.sleep(0.01)
        tx.close()
        wait_until(sink.closed.is_set, 10, "the end of the stream")
    times = message_times(sink.reads, size)
    assert sorted(times) == list(range(i))
    sent = np.array([times[k][0] for k in range(i)]) - mono_epoch
    recv = np.array([times[k][1] for k in range(i)]) - mono_epoch
    no_stall = 0.15  # below the 0.2 s RTO: flowing, not retransmitting (with room for a loaded machine)
    assert (recv[sent < 0.4] - sent[sent < 0.4] < no_stall).all()
    in_cut = (sent >= 0.5) & (sent < 1.18)
    assert in_cut.sum() >= 20 and (recv[in_cut] >= 1.2).all()  # enough sends in the cut (68 at 10 ms; fewer on a loaded machine)
    # the first attempt after the heal: from a send at s in the cut, retries at s + 0.2, s + 0.6, s + 1.4
    # (1.9 s at most), the next at s + 3.0 (3.5 s at least)
    assert (recv[in_cut] <= 1.9 + no_stall).all()
    late = sent >= 2.5
    assert (recv[late] - sent[late] < no_stall).all()


# ---- Zenoh through the proxy ------------------------------------------------------------------------------
@pytest.mark.parametrize("protocol", ["tcp", "udp"])
def test_zenoh_put_and_get_through_a_delaying_link(tmp_path, protocol):
    import zenoh

    from swarm.transport.session import config_for

    f = LinkFaults(delay_ms=30, jitter_ms=5)
    router_port = free_port(socket.SOCK_DGRAM if protocol == "udp" else socket.SOCK_STREAM)
    listen = [f"{protocol}/127.0.0.1:{router_port}"]
    with zenoh.open(config_for("router", listen=listen)) as router, \
            fault_proxy(tmp_path, [("agent1", protocol, router_port, f)]) as proxy:
        got: list[tuple[float, float]] = []
        sub = router.declare_subscriber("t/state", lambda s: got.append((time.monotonic(), HEADER.unpack(s.payload.to_bytes())[1])))
        queryable = router.declare_queryable("t/echo", lambda q: q.reply("t/echo", b"pong"))
        client_config = config_for("client", connect=[f"{protocol}/127.0.0.1:{proxy.ports['agent1']}"], connect_timeout_ms=10000)
        with zenoh.open(client_config) as client:
            pub = client.declare_publisher("t/state")
            wait_until(lambda: pub.matching_status.matching, 10, "the router's subscriber to reach the client")
            for i in range(50):
                pub.put(HEADER.pack(i, time.monotonic()))
                time.sleep(0.02)
            wait_until(lambda: len(got) >= 50, 10, "every sample")
            t0 = time.monotonic()
            replies = list(client.get("t/echo", timeout=10))
            round_trip = time.monotonic() - t0
        sub.undeclare()
        queryable.undeclare()
        stats = proxy.stop()["agent1"]
    lag = np.array([g[0] - g[1] for g in got])
    assert lag.min() >= 0.025  # at least the delay's lower edge, one way
    assert [r.ok.payload.to_bytes() for r in replies] == [b"pong"]
    assert round_trip >= 0.050  # both ways
    assert stats["up"]["delivered"] > 50 and stats["down"]["delivered"] > 0
