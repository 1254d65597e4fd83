"""Zenoh configs built in one place, sessions as context managers, and :class:`Bus`.

Topology (measured best on these machines, ``/work/shared/ARCHITECTURE.md``): the launcher opens a
session in ``mode: "router"`` listening on ``tcp/127.0.0.1:PORT`` (:func:`router_config`) and every
other process connects to it as a client (:func:`client_config`). Multicast scouting is off and
every endpoint explicit; a config always sets ``listen/endpoints``, so nothing ever binds Zenoh's
default ``tcp/[::]:7447`` (router) or ``tcp/[::]:0`` (peer) on every interface.

Threads: zenoh-python has no asyncio API. Its callbacks run on Zenoh's threads (by default each
subscriber's callback on a Python thread of its own). :class:`Bus` callbacks do only this: turn the
sample into ``(key: str, payload: bytes)`` and append it to the subscription's inbox, a bounded
deque. The first item that finds the inbox idle schedules one drain with
``loop.call_soon_threadsafe``; the drain runs on the event loop and hands up to ``batch_max`` items
to the handler, then yields (``loop.call_soon``) so timers and tasks run between batches.

Overload policy: when an inbox holds ``capacity`` items, the *oldest* is dropped to make room and
counted in :attr:`Subscription.dropped` (state messages supersede each other, so the freshest
matter most). Liveliness subscriptions are unbounded: presence changes are rare and must not be
lost. Zenoh itself, over TCP, does not drop under overload; it delivers late.

Security (docs/security.md): with :class:`TlsFiles` every endpoint is ``tls/…``, the only link
protocol accepted, with mutual authentication against the swarm CA; a router also takes the
``access_control`` block of :func:`swarm.security.acl.access_control`. A user's Zenoh config file
(``--zenoh-config``, json5, :func:`load_zenoh_config`) is the base of a config: every setting it
makes wins, and the swarm fills in only what it leaves at Zenoh's defaults; TLS and access control
set both by the file and by the swarm's security settings are a ConfigError, not a silent choice.

Consumers on their own clock: ``wake=False`` keeps the callback (which stamps each sample's arrival)
but never wakes the loop; ``poll=True`` runs no Python on Zenoh's threads at all (a Zenoh ring
channel, pulled at each drain) for inputs whose exact arrival time does not matter. See
:meth:`Bus.subscribe`.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import zenoh

from swarm.errors import ConfigError, SwarmError
from swarm.transport.codec import ENCODER
from swarm.transport.messages import Message

Mode = Literal["peer", "client", "router"]
_MODES = ("peer", "client", "router")

DEFAULT_INBOX_CAPACITY = 1024
DEFAULT_BATCH_MAX = 256


ONE_RUNTIME_THREAD = "(rx: (handover: app), tx: (handover: app), net: (handover: app), acc: (handover: app))"
"""``ZENOH_RUNTIME`` of a client process (:func:`prefer_one_runtime_thread`): Zenoh's five tokio
runtimes (app, acc, tx, rx, net: six worker threads, rx has two) handed over to one. A swarm process
moves a few dozen small messages per tick; on two cores shared by 40 such processes, the wake-ups
between Zenoh's own threads cost more than the work (bare messaging at N = 40: 12% less CPU per
tick; docs/performance.md)."""


def prefer_one_runtime_thread() -> None:
    """Run this process's Zenoh on one worker thread (:data:`ONE_RUNTIME_THREAD`) unless the
    ``ZENOH_RUNTIME`` environment variable already says otherwise. Zenoh reads the variable when its
    runtimes start, i.e. at the first session the process opens: call this before."""
    os.environ.setdefault("ZENOH_RUNTIME", ONE_RUNTIME_THREAD)


class TransportError(SwarmError, ConnectionError):
    """A Zenoh session could not be opened or an operation on it failed (``operation`` names it)."""

    def __init__(self, message: str, operation: str | None = None) -> None:
        self.operation = operation
        super().__init__(f"{operation}: {message}" if operation else message)


# ---- configs -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TlsFiles:
    """One identity's files for mutual TLS (PEM): the swarm CA's certificate ``ca``, the identity's
    certificate ``cert`` and private key ``key`` (:class:`swarm.security.keys.KeyDir` makes them)."""

    ca: Path
    cert: Path
    key: Path


TLS = "transport/link/tls/"
SECURITY_PATHS = (f"{TLS}root_ca_certificate", f"{TLS}enable_mtls", f"{TLS}listen_certificate", f"{TLS}listen_private_key",
                  f"{TLS}connect_certificate", f"{TLS}connect_private_key", f"{TLS}verify_name_on_connect",
                  f"{TLS}close_link_on_expiration", "transport/link/protocols", "access_control")
"""The Zenoh settings security makes (tests/security/test_tls.py verifies each with real sessions)."""


def endpoint(host: str, port: int, protocol: Literal["tcp", "udp", "tls"] = "tcp") -> str:
    """``<protocol>/<host>:<port>`` (IPv6 hosts bracketed)."""
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ConfigError(f"port {port!r} must be an int in 0..65535", field="port")
    if protocol not in ("tcp", "udp", "tls"):
        raise ConfigError(f"protocol {protocol!r} must be tcp, udp or tls", field="protocol")
    return f"{protocol}/[{host}]:{port}" if ":" in host else f"{protocol}/{host}:{port}"


def tcp_endpoint(host: str, port: int, protocol: Literal["tcp", "udp"] = "tcp") -> str:
    """``tcp/<host>:<port>`` (IPv6 hosts bracketed); ``protocol="udp"``: ``udp/<host>:<port>``."""
    if protocol not in ("tcp", "udp"):
        raise ConfigError(f"protocol {protocol!r} must be tcp or udp", field="protocol")
    return endpoint(host, port, protocol)


def tls_settings(mode: Mode, tls: TlsFiles) -> dict[str, Any]:
    """The Zenoh settings of mutual TLS for a session in ``mode`` holding the identity ``tls``.

    Both sides: the swarm CA as the only root (``root_ca_certificate``), ``enable_mtls`` (a
    listener demands a client certificate; a connecting side presents one: it must be set there
    too, or Zenoh sends none), TLS as the only link protocol (a plain ``tcp/`` link is refused even
    if some file adds a tcp endpoint), links closed when the peer's certificate expires, and the
    listener's name checked when connecting (the router's certificate names its hosts). A router
    listens and may connect (to other routers) with its certificate; others only connect.
    """
    for f in (tls.ca, tls.cert, tls.key):
        if not Path(f).is_file():
            raise ConfigError(f"no such file {f}", field="security.keys")
    settings: dict[str, Any] = {
        "transport/link/protocols": ["tls"],
        f"{TLS}root_ca_certificate": str(tls.ca),
        f"{TLS}enable_mtls": True,
        f"{TLS}verify_name_on_connect": True,
        f"{TLS}close_link_on_expiration": True,
        f"{TLS}connect_certificate": str(tls.cert),
        f"{TLS}connect_private_key": str(tls.key),
    }
    if mode != "client":
        settings[f"{TLS}listen_certificate"] = str(tls.cert)
        settings[f"{TLS}listen_private_key"] = str(tls.key)
    return settings


def load_zenoh_config(path: str | Path) -> zenoh.Config:
    """A user's Zenoh config file (json5, Zenoh's own schema) as a zenoh.Config (ConfigError otherwise)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"no such file {path}", field="--zenoh-config")
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises ZError (not exported consistently) for syntax and schema errors
        raise ConfigError(f"{path}: {exc}", field="--zenoh-config") from exc


def _insert(config: zenoh.Config, path: str, value: Any, field: str) -> None:
    try:
        config.insert_json5(path, json.dumps(value))
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh refused {path} = {value!r}: {exc}", field=field) from exc


def config_for(
    mode: Mode,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    multicast_scouting: bool = False,
    gossip: bool | None = None,
    autoconnect_strategy: str | None = None,
    scouting_delay_ms: int | None = None,
    connect_timeout_ms: int | None = None,
    extra: Mapping[str, Any] | None = None,
    tls: TlsFiles | None = None,
    access_control: Mapping[str, Any] | None = None,
    base: zenoh.Config | None = None,
) -> zenoh.Config:
    """A zenoh.Config for one process.

    ``listen``/``connect``: endpoints such as ``"tcp/127.0.0.1:7447"`` (always written, so an empty
    ``listen`` means "listen nowhere", not Zenoh's default of every interface). ``gossip``: peers
    that should mesh through a hub need True (with multicast off they hear nothing from each other
    otherwise); None leaves Zenoh's default. ``autoconnect_strategy``: e.g. ``"greater-zid"`` (halves
    the links of a gossip mesh). ``scouting_delay_ms``: how long :func:`zenoh.open` waits for
    scouting before returning; None means 0 with multicast off (Zenoh's default costs a router
    500 ms at open for nothing) and Zenoh's default otherwise. ``connect_timeout_ms``: how long a
    process retries its ``connect`` endpoints at open (Zenoh's client default: one attempt, then
    fail). ``extra``: any further ``{path: value}``. ``tls``: this identity's files for mutual TLS
    (:func:`tls_settings`; the endpoints must then be ``tls/…``). ``access_control``: a router's
    ``access_control`` block (:func:`swarm.security.acl.access_control`).

    ``base``: a user's config (:func:`load_zenoh_config`), updated in place and returned. Every
    setting above is written only where ``base`` leaves Zenoh's default, so the file wins; TLS or
    access-control settings that the file makes AND ``tls``/``access_control`` make are a ConfigError.

    Raises ConfigError for an unknown mode, endpoints Zenoh cannot parse, or a combination that
    cannot work (a client listening or with nothing to connect to).
    """
    if mode not in _MODES:
        raise ConfigError(f"mode {mode!r} must be one of {', '.join(_MODES)}", field="mode")
    listen = _endpoints(listen, "listen")
    connect = _endpoints(connect, "connect")
    if mode == "client":
        if listen:
            raise ConfigError("a client does not listen; connect it to a router or peer", field="listen")
        if not connect and not multicast_scouting:
            raise ConfigError("a client without multicast scouting needs a connect endpoint", field="connect")
    elif not listen and not connect and not multicast_scouting:
        raise ConfigError(f"a {mode} without multicast scouting needs listen or connect endpoints", field="listen")

    if tls is not None:
        for e in [*listen, *connect]:
            if not e.startswith("tls/"):
                raise ConfigError(f"endpoint {e!r} must be tls/… when security is on", field="listen" if e in listen else "connect")
    config = zenoh.Config() if base is None else base
    defaults = zenoh.Config() if base is not None else None

    def put(path: str, value: Any, field: str) -> None:
        if defaults is not None and base.get_json(path) != defaults.get_json(path):
            return  # the user's file sets it: the file wins
        _insert(config, path, value, field)

    put("mode", mode, "mode")
    put("listen/endpoints", listen, "listen")
    put("connect/endpoints", connect, "connect")
    put("scouting/multicast/enabled", bool(multicast_scouting), "multicast_scouting")
    if gossip is not None:
        put("scouting/gossip/enabled", bool(gossip), "gossip")
    if autoconnect_strategy is not None:
        put("scouting/gossip/autoconnect_strategy", autoconnect_strategy, "autoconnect_strategy")
    if scouting_delay_ms is None and not multicast_scouting:
        scouting_delay_ms = 0
    if scouting_delay_ms is not None:
        put("scouting/delay", int(scouting_delay_ms), "scouting_delay_ms")
    if connect_timeout_ms is not None:
        put("connect/timeout_ms", int(connect_timeout_ms), "connect_timeout_ms")
    secure(config, mode, tls, access_control, base_is_file=base is not None)
    for path, value in (extra or {}).items():
        put(path, value, f"extra.{path}")
    return config


def secure(config: zenoh.Config, mode: Mode, tls: TlsFiles | None, access_control: Mapping[str, Any] | None = None, *,
           base_is_file: bool = True) -> zenoh.Config:
    """Add mutual TLS (:func:`tls_settings`) and a router's ``access_control`` to ``config``, in place.

    ``base_is_file``: ``config`` came from a user's file, so a security setting it already makes is a
    ConfigError (the file and the swarm's security settings would disagree silently otherwise)."""
    secured = dict(tls_settings(mode, tls)) if tls is not None else {}
    if access_control is not None:
        secured["access_control"] = dict(access_control)
    defaults = zenoh.Config() if base_is_file else None
    for path, value in secured.items():
        if defaults is not None and config.get_json(path) != defaults.get_json(path):
            raise ConfigError(f"{path} is set both by the Zenoh config file and by the swarm's security settings: "
                              "remove it from the file", field="--zenoh-config")
        _insert(config, path, value, f"security.{path}")
    return config


def _endpoints(endpoints: Sequence[str], field: str) -> list[str]:
    if isinstance(endpoints, str) or not all(isinstance(e, str) for e in endpoints):
        raise ConfigError(f"{field} must be a list of endpoint strings, got {endpoints!r}", field=field)
    return list(endpoints)


def router_config(port: int, host: str = "127.0.0.1", *, udp_port: int | None = None, tls: TlsFiles | None = None,
                  access_control: Mapping[str, Any] | None = None, base: zenoh.Config | None = None) -> zenoh.Config:
    """The hub: a router session listening on ``tcp/<host>:<port>`` (and ``udp/<host>:<udp_port>``
    if given; ``tls/<host>:<port>`` alone with ``tls``, then admitting only clients with a
    certificate of the same CA), multicast off."""
    if tls is not None:
        if udp_port is not None:
            raise ConfigError("a secured router listens on tls/ only (udp links carry no TLS)", field="udp_port")
        return config_for("router", listen=[endpoint(host, port, "tls")], tls=tls, access_control=access_control, base=base)
    listen = [tcp_endpoint(host, port)] + ([] if udp_port is None else [tcp_endpoint(host, udp_port, "udp")])
    # with a UDP endpoint too, a session may come over both (multilink: best-effort puts on UDP, the rest on TCP)
    extra = None if udp_port is None else {"transport/unicast/max_links": 2, "transport/link/tx/lease": RADIO_LEASE_MS}
    return config_for("router", listen=listen, access_control=access_control, base=base, extra=extra)


def client_config(port: int, host: str = "127.0.0.1", *, connect_timeout_ms: int | None = None, tls: TlsFiles | None = None,
                  base: zenoh.Config | None = None) -> zenoh.Config:
    """A client of the hub at ``tcp/<host>:<port>`` (``tls/…`` with ``tls``), multicast off."""
    protocol: Literal["tcp", "tls"] = "tls" if tls is not None else "tcp"
    return config_for("client", connect=[endpoint(host, port, protocol)], connect_timeout_ms=connect_timeout_ms, tls=tls,
                      base=base)


def client_config_for(endpoint: str, *, connect_timeout_ms: int | None = None) -> zenoh.Config:
    """A client of the router at ``endpoint``, ``tcp/HOST:PORT`` or ``udp/HOST:PORT`` (multicast off);
    ConfigError naming ``--router`` for anything else."""
    text = endpoint.strip()
    if re.fullmatch(r"(tcp|udp)/(\[[^\]]+\]|[^:/\[\]]+):\d{1,5}", text) is None:
        raise ConfigError(f"router endpoint {endpoint!r} must look like tcp/127.0.0.1:7447 or udp/127.0.0.1:7447", "--router")
    return config_for("client", connect=[text], connect_timeout_ms=connect_timeout_ms)


RADIO_LEASE_MS = 30000
"""Zenoh's lease (default 10 s) on the radio sessions (tcp+udp): a partition shorter than this keeps
the transport, so nothing has to be opened again (and race again, :func:`_open`) after the heal."""
TCP_FIRST = "#exit_on_failure=true"
"""The config suffix of a multilink session's ``tcp/`` endpoint: Zenoh then opens it, retrying,
before it starts on the next endpoint (a ``router`` session otherwise connects its endpoints in the
background, concurrently), so the TCP link is always the first (:func:`_open`). Measured on
loopback without it: the UDP link first in 4 of 10 opens, and in most of them through the fault
proxy at 0 ms (agents reopening 8 times and then left without a working session). Like a client,
such a session then fails to open (ZError "Unable to connect", after ``connect/timeout_ms``) when
the router is not reachable in time; before, it opened at once and connected in the background."""
MULTILINK_FIRST_LINK_S = 30.0
"""How long a multilink session waits for its first link before it is used anyway."""
MULTILINK_ATTEMPTS = 8
UDP_CHECK_S = 0.5
"""How often :meth:`Bus.watch_links` looks at a running multilink session's links."""
UDP_MISSING_S = 5.0
"""How long a running multilink session may have its TCP link without its UDP one before it is reopened
(:meth:`Bus.watch_links`); its UDP handshake through 100 ms and 20% loss takes a few retries of ~1 s."""
UDP_MISSING_MAX_S = 60.0
TOKEN_GRACE_S = 3.0
"""A reopened session's old liveliness tokens live this long after the new ones are declared (through
100 ms and 20% loss a declaration may take a few retransmissions): without it, measured once, the world
saw the agent go and come back at the same instant, and held its vehicle for that tick."""
MULTILINK_PROBE_S = 15.0
"""How long a multilink session with a probe key waits to hear the swarm before it is reopened."""


def _multilink(config: zenoh.Config) -> bool:
    """A session over one router's ``tcp/`` and ``udp/`` endpoints (``--router tcp/…,udp/…``)."""
    connect = json.loads(config.get_json("connect/endpoints")) or []
    return {str(e).split("/", 1)[0] for e in connect} == {"tcp", "udp"}


def _tcp_connected_first(config: zenoh.Config) -> bool:
    """Whether the config's ``tcp/`` endpoint carries :data:`TCP_FIRST` (its link is then the first)."""
    connect = json.loads(config.get_json("connect/endpoints")) or []
    return any(str(e).startswith("tcp/") and str(e).endswith(TCP_FIRST) for e in connect)


def _link_protocols(session: zenoh.Session) -> set[str]:
    return {str(link).split("src: ", 1)[1].split("/", 1)[0] for link in session.info.links()}


def _hears(session: zenoh.Session, key_expr: str, timeout_s: float) -> bool:
    """Whether a sample on ``key_expr`` from another session arrives within ``timeout_s``."""
    heard = threading.Event()
    sub = session.declare_subscriber(key_expr, lambda _sample: heard.set())
    try:
        return heard.wait(timeout_s)
    finally:
        sub.undeclare()


def _open(config: zenoh.Config, probe_key: str | None = None) -> zenoh.Session:
    """``zenoh.open``; a multilink session (:func:`_multilink`) is reopened until it works.

    Measured (docs/network.md, "Transport choices"): through lossy links a multilink transport now and
    then carries no declarations either way (the session hears nobody and nobody hears it, for good):
    every time its UDP link came up first, and sometimes when a UDP handshake was half lost. So the
    session is reopened (at most :data:`MULTILINK_ATTEMPTS` times) until its first link is the TCP one
    and, with ``probe_key`` (a key some other process of the swarm puts on all the time, e.g. the
    reference's state), until it hears a sample there within :data:`MULTILINK_PROBE_S`. A config
    whose ``tcp/`` endpoint carries :data:`TCP_FIRST` (``swarm.proc.sessions``) opens the TCP link
    first by construction: both links seen at the first look then count as TCP first."""
    attempts = MULTILINK_ATTEMPTS if _multilink(config) else 1
    ordered = _tcp_connected_first(config)
    for attempt in range(attempts):
        try:
            session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise TransportError(str(exc), "zenoh.open()") from exc
        last = attempt == attempts - 1
        if attempts == 1:
            return session
        deadline = time.monotonic() + MULTILINK_FIRST_LINK_S
        first: set[str] = set()
        while not first and time.monotonic() < deadline:
            first = _link_protocols(session)
            if not first:
                time.sleep(0.005)  # polling for the first link, bounded by the deadline above
        tcp_first = "tcp" in first if ordered else first == {"tcp"}  # unordered, both seen at once: unknown, so again
        if last or (tcp_first and (probe_key is None or _hears(session, probe_key, MULTILINK_PROBE_S))):
            return session
        print(f"{_wall()} multilink session: first links {sorted(first)}, reopening ({attempt + 1}/{attempts})", file=sys.stderr, flush=True)
        session.close()
    raise AssertionError("unreachable")


@contextmanager
def open_session(config: zenoh.Config) -> Iterator[zenoh.Session]:
    """``with open_session(config) as session:`` — opened, and closed on exit whatever happens.

    Raises TransportError if Zenoh cannot open it (e.g. a client whose router is not up).
    """
    session = _open(config)
    try:
        yield session
    finally:
        session.close()


# ---- Zenoh threads → asyncio -----------------------------------------------------------------------------
def _report_handler_error(loop: asyncio.AbstractEventLoop, name: str, exc: Exception) -> None:
    loop.call_exception_handler({"message": f"handler of subscription {name!r} raised", "exception": exc})


class _Inbox:
    """Items from Zenoh's threads, drained in batches on one event loop (see the module docstring)."""

    __slots__ = (
        "_batch_max",
        "_capacity",
        "_handler",
        "_items",
        "_lock",
        "_loop",
        "_scheduled",
        "_wake",
        "arrived",
        "closed",
        "delivered",
        "dropped",
        "handler_errors",
        "name",
    )

    def __init__(
        self,
        name: str,
        loop: asyncio.AbstractEventLoop,
        handler: Callable[..., object],
        capacity: int | None,
        batch_max: int,
        wake: bool = True,
    ) -> None:
        self.name = name
        self._wake = wake
        self._loop = loop
        self._handler = handler
        self._capacity = capacity
        self._batch_max = batch_max
        self._items: deque[tuple[Any, ...]] = deque()
        self._lock = threading.Lock()
        self._scheduled = False
        self.closed = False
        self.arrived = 0
        self.delivered = 0
        self.dropped = 0
        self.handler_errors = 0

    def push(self, item: tuple[Any, ...]) -> None:
        """Called on a Zenoh thread."""
        with self._lock:
            if self.closed:
                return
            self.arrived += 1
            if self._capacity is not None and len(self._items) >= self._capacity:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            if self._scheduled or not self._wake:
                return
            self._scheduled = True
        try:
            self._loop.call_soon_threadsafe(self._drain)
        except RuntimeError:  # the loop is closed: nobody will ever drain this inbox
            with self._lock:
                self.dropped += len(self._items)
                self._items.clear()
                self._scheduled = False
                self.closed = True

    def _drain(self) -> None:
        """Called on the event loop."""
        with self._lock:
            n = min(len(self._items), self._batch_max)
            batch = [self._items.popleft() for _ in range(n)]
            more = bool(self._items)
            if not more:
                self._scheduled = False
        try:
            self._deliver(batch)
        finally:
            if more and not self.closed:
                self._loop.call_soon(self._drain)

    def drain_now(self) -> int:
        """Hand every waiting item to the handler now, on the calling (event-loop) thread; the count."""
        with self._lock:
            batch = list(self._items)
            self._items.clear()
        self._deliver(batch)
        return len(batch)

    def _deliver(self, batch: list[tuple[Any, ...]]) -> None:
        for item in batch:
            if self.closed:
                return
            self.delivered += 1
            try:
                self._handler(*item)
            except Exception as exc:  # a handler bug must not stall the inbox; report it to the loop
                self.handler_errors += 1
                _report_handler_error(self._loop, self.name, exc)

    overflows = 0  # an inbox counts each dropped item in ``dropped`` instead

    @property
    def pending(self) -> int:
        return len(self._items)


class _Ring:
    """A ``poll=True`` subscription's samples: held by Zenoh in a ring channel (no Python runs on
    Zenoh's threads), pulled on the consumer's thread by :meth:`drain_now`."""

    __slots__ = ("_handler", "_key", "_loop", "_subscriber", "arrived", "capacity", "closed", "delivered", "handler_errors",
                 "name", "overflows")

    dropped = 0  # Zenoh drops a full ring's oldest sample without telling: see ``overflows``
    pending = 0  # unknown until drained

    def __init__(self, name: str, loop: asyncio.AbstractEventLoop, handler: Callable[..., object], capacity: int) -> None:
        self.name = name
        # a key expression without wildcards matches exactly itself: its samples' key is known
        # (saves a call into Zenoh and a string per sample)
        self._key = name if "*" not in name else ""
        self._loop = loop
        self._handler = handler
        self.capacity = capacity
        self._subscriber: Any = None
        self.closed = False
        self.arrived = 0
        self.delivered = 0
        self.handler_errors = 0
        self.overflows = 0

    def drain_now(self) -> int:
        subscriber = self._subscriber
        if subscriber is None or self.closed:
            return 0
        now = time.monotonic()
        handler, key = self._handler, self._key
        delete = zenoh.SampleKind.DELETE
        n = 0
        while (sample := subscriber.try_recv()) is not None:
            n += 1
            if sample.kind == delete:
                continue
            self.delivered += 1
            try:
                handler(key or str(sample.key_expr), sample.payload.to_bytes(), now)
            except Exception as exc:  # as _Inbox._deliver: a handler bug must not stall the drain
                self.handler_errors += 1
                _report_handler_error(self._loop, self.name, exc)
        self.arrived += n
        if n >= self.capacity:
            self.overflows += 1
        return n


class Subscription:
    """One subscriber declared by :class:`Bus`, with its inbox counters.

    ``arrived``: samples Zenoh handed over; ``delivered``: handed to the handler; ``dropped``: lost
    to the overload policy; ``pending``: waiting for the loop. Once idle,
    ``arrived == delivered + dropped``. A ``poll=True`` subscription cannot count what Zenoh's ring
    drops (``dropped`` stays 0); ``overflows`` counts its drains that found the ring full, when
    older samples were probably lost (0 for the other kinds).
    """

    __slots__ = ("_declare", "_inbox", "_subscriber", "key_expr")

    def __init__(self, key_expr: str, inbox: _Inbox | _Ring, subscriber: Any,
                 declare: Callable[[zenoh.Session], Any] | None = None) -> None:
        self.key_expr = key_expr
        self._inbox = inbox
        self._subscriber = subscriber
        self._declare = declare  # declares the same subscriber on another session (Bus.reopen)

    arrived = property(lambda self: self._inbox.arrived)
    delivered = property(lambda self: self._inbox.delivered)
    dropped = property(lambda self: self._inbox.dropped)
    handler_errors = property(lambda self: self._inbox.handler_errors)
    pending = property(lambda self: self._inbox.pending)
    overflows = property(lambda self: self._inbox.overflows)

    def drain(self) -> int:
        """Deliver the waiting items now (a ``wake=False`` subscription's only way to deliver); the count."""
        return self._inbox.drain_now()

    def undeclare(self) -> None:
        """Stop delivering (idempotent). Items still in the inbox are discarded."""
        self._inbox.closed = True
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None

    def move_to(self, session: zenoh.Session) -> None:
        """Declare this subscriber on ``session`` instead of its current one (:meth:`Bus.reopen`): the old
        one is undeclared first, so nothing is delivered twice; the inbox and its counters carry on."""
        if self._subscriber is None or self._declare is None:
            return
        self._subscriber.undeclare()
        self._subscriber = None
        self._subscriber = self._declare(session)
        if isinstance(self._inbox, _Ring):
            self._inbox._subscriber = self._subscriber

    def __repr__(self) -> str:
        return f"Subscription({self.key_expr!r}, arrived={self.arrived}, delivered={self.delivered}, dropped={self.dropped})"


def _wall() -> str:
    """The wall clock for a line in a process's log (UTC, ms): lines of several processes line up."""
    now = time.time()
    return time.strftime("%H:%M:%S", time.gmtime(now)) + f".{int(now % 1 * 1000):03d}Z"


class Bus:
    """A thin owner of one Zenoh session: publish messages, subscribe into an asyncio loop, liveliness.

    ``with Bus(client_config(port)) as bus:`` opens the session (TransportError if it cannot) and
    closes it, with everything declared on it, on exit. ``loop``: the event loop handlers run on
    (default: the running loop at :meth:`subscribe` time). ``inbox_capacity``: default bound of a
    subscription's inbox; ``batch_max``: items handled per loop callback. ``direct_callbacks``: run
    the (tiny, non-blocking) sample callbacks on Zenoh's network thread instead of one Python
    thread per subscriber (zenoh-python's default; ``Callback(indirect=False)`` is marked unstable
    there). Worth it for processes with many subscribers, e.g. one per spatial cell.
    """

    def __init__(
        self,
        config: zenoh.Config,
        *,
        loop: asyncio.AbstractEventLoop | None = None,
        inbox_capacity: int = DEFAULT_INBOX_CAPACITY,
        batch_max: int = DEFAULT_BATCH_MAX,
        direct_callbacks: bool = False,
        probe_key: str | None = None,
    ) -> None:
        """``probe_key``: for a multilink session, a key another process puts on continuously (:func:`_open`)."""
        if inbox_capacity < 1 or batch_max < 1:
            raise ConfigError("inbox_capacity and batch_max must be >= 1", field="inbox_capacity")
        self._loop = loop
        self._inbox_capacity = inbox_capacity
        self._batch_max = batch_max
        self._direct_callbacks = direct_callbacks
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._publisher_options: dict[str, dict[str, Any]] = {}
        self._subscriptions: list[Subscription] = []
        self._tokens: list[zenoh.LivelinessToken] = []
        self._token_keys: list[str] = []
        self._retiring: list[zenoh.LivelinessToken] = []  # the tokens of a session being replaced (reopen)
        self._closed = False
        self._config = config
        self._probe_key = probe_key
        self.multilink = _multilink(config)
        self.reopens = 0
        """Times :meth:`watch_links` reopened the session (a multilink session that lost its UDP link)."""
        self.retired = 0
        """Old sessions :meth:`watch_links` has closed after a reopen."""
        self.session = _open(config, probe_key)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for subscription in self._subscriptions:
            subscription.undeclare()
        for token in self._tokens:
            token.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()
        self._subscriptions.clear()
        self._tokens.clear()
        self._publishers.clear()
        self.session.close()

    def reopen(self, session: zenoh.Session) -> zenoh.Session:
        """Carry everything declared on this bus over to ``session`` (an open session of the same config)
        and make it the bus's; returns the old session, for the caller to close. On the event loop's
        thread, between two of its callbacks: every subscriber is undeclared on the old session before
        it is declared on the new one (no sample delivered twice; the inboxes and their counters carry
        on), publishers are swapped key by key, and each liveliness token is declared on the new session
        before it is undeclared on the old (Zenoh keeps one token alive while another with the same key
        is: measured, no DELETE reaches a liveliness subscriber). The old session's tokens are left to
        its close: close it once the new declarations have had time to reach the router
        (:data:`TOKEN_GRACE_S`), or a liveliness subscriber may see this process go and come back."""
        if self._closed:
            raise TransportError("the bus is closed", "reopen()")
        old = self.session
        for subscription in self._subscriptions:
            subscription.move_to(session)
        for key, options in self._publisher_options.items():
            stale = self._publishers[key]
            self._publishers[key] = session.declare_publisher(key, **options)
            stale.undeclare()
        self._retiring = self._tokens  # kept referenced: a dropped token object undeclares itself (measured: a DELETE)
        self._tokens = [session.liveliness().declare_token(key) for key in self._token_keys]
        self.session = session
        self.reopens += 1
        return old

    async def watch_links(self, *, check_s: float = UDP_CHECK_S, missing_s: float = UDP_MISSING_S,
                          token_grace_s: float = TOKEN_GRACE_S) -> None:
        """Keep a multilink (tcp+udp) session whole while it runs (returns at once for any other).

        Measured through lossy links (docs/network.md, "Transport choices"): a UDP handshake half lost
        leaves the router holding a UDP link this session does not have; the router keeps sending the
        best-effort data (states, sensing, the reference) down it, nothing arrives, and the session's
        own retries are refused while the stale link lives (its lease: 30 s on radio links). From here
        that shows as links to the router over TCP only. When that lasts ``missing_s``, the session is
        reopened (:func:`_open` on a thread, then :meth:`reopen`): the old one's Close, sent over its
        TCP link, drops the router's stale link with it. A partition (no link at all, or both kept
        through the lease) is left to Zenoh's own reconnection. A failed open is retried; the wait
        doubles after each reopen that does not bring the UDP link (up to 60 s), and is reset by one
        that does. Counted in :attr:`reopens`; each one said on stderr."""
        if not self.multilink:
            return
        loop = asyncio.get_running_loop()
        wait_s, since = missing_s, None
        while not self._closed:
            await asyncio.sleep(check_s)
            if self._closed:
                return
            links = _link_protocols(self.session)
            if "udp" in links or "tcp" not in links:
                since = None
                if "udp" in links:
                    wait_s = missing_s
                continue
            now = time.monotonic()
            since = now if since is None else since
            if now - since < wait_s:
                continue
            print(f"{_wall()} multilink session: links {sorted(links)} for {now - since:.1f} s (no UDP link): reopening", file=sys.stderr,
                  flush=True)
            try:
                session = await loop.run_in_executor(None, _open, self._config, self._probe_key)
            except TransportError as exc:
                print(f"{_wall()} multilink session: reopening failed ({exc}); keeping the old one", file=sys.stderr, flush=True)
                since = time.monotonic()
                continue
            if self._closed:
                session.close()
                return
            old = self.reopen(session)
            await asyncio.sleep(token_grace_s)  # the new tokens reach the router before the old ones go with their session
            await loop.run_in_executor(None, old.close)
            self._retiring = []
            self.retired += 1
            since, wait_s = None, min(2.0 * wait_s, UDP_MISSING_MAX_S)

    # ---- publishing ----------------------------------------------------------------------------------------
    def publisher(
        self,
        key: str,
        *,
        priority: zenoh.Priority | None = None,
        congestion_control: zenoh.CongestionControl | None = None,
        express: bool | None = None,
        reliability: zenoh.Reliability | None = None,
    ) -> zenoh.Publisher:
        """The publisher of ``key``, declared on first use (options apply only then). ``reliability``
        ``BEST_EFFORT`` sends its puts on a session's UDP link when it has one besides TCP (multilink:
        :func:`swarm.proc.sessions.client_session_config`); on a single link it changes nothing."""
        publisher = self._publishers.get(key)
        if publisher is None:
            options = {"priority": priority, "congestion_control": congestion_control, "express": express, "reliability": reliability}
            try:
                publisher = self.session.declare_publisher(key, **options)
            except zenoh.ZError as exc:
                raise TransportError(str(exc), f"declare_publisher({key!r})") from exc
            self._publishers[key] = publisher
            self._publisher_options[key] = options
        return publisher

    def publish(self, key: str, message: Message) -> None:
        """Encode ``message`` (msgpack) and put it on ``key``."""
        self.put(key, ENCODER.encode(message))

    def put(self, key: str, payload: bytes) -> None:
        """Put raw bytes on ``key`` (through its cached publisher)."""
        try:
            self.publisher(key).put(payload)
        except zenoh.ZError as exc:
            raise TransportError(str(exc), f"put({key!r})") from exc

    def matching(self, key: str) -> bool:
        """Whether some subscriber matches the publisher of ``key`` right now."""
        status = self.publisher(key).matching_status
        # zenoh 1.10 returns a MatchingStatus (its .pyi says bool): accept either.
        return bool(getattr(status, "matching", status))

    # ---- subscribing ---------------------------------------------------------------------------------------
    def subscribe(
        self,
        key_expr: str,
        handler: Callable[[str, bytes], object],
        *,
        capacity: int | None = None,
        loop: asyncio.AbstractEventLoop | None = None,
        wake: bool = True,
        poll: bool = False,
    ) -> Subscription:
        """Call ``handler(key, payload)`` on the event loop for every sample matching ``key_expr``.

        ``capacity``: inbox bound (the oldest item is dropped beyond it), by default the Bus's
        ``inbox_capacity``. ``wake=False``: samples wait in the inbox until :meth:`Subscription.drain`
        (a consumer that reads on its own clock, e.g. a real-time tick, saves one event-loop wake-up
        and one self-pipe write per sample), and the handler is called as
        ``handler(key, payload, arrived_s)`` with the ``time.monotonic()`` of the sample's arrival on
        Zenoh's thread, so ages are not hidden by the wait. Delete samples are ignored.

        ``poll=True``: like ``wake=False``, but no Python runs on Zenoh's threads at all: Zenoh keeps
        the samples in a ring channel of ``capacity`` (its oldest sample dropped when full) and
        :meth:`Subscription.drain` pulls them. That saves, per sample, a GIL hand-over to a Zenoh
        thread (measured: docs/performance.md), at two costs: the handler's third argument is the
        time of the *drain* (the sample arrived after the previous drain and before this one), so
        it cannot measure ages; and what the ring drops is not counted, only
        :attr:`Subscription.overflows`. For inputs whose arrival time only feeds a timeout.
        """
        if poll:
            return self._poll(key_expr, handler, self._inbox_capacity if capacity is None else capacity, loop)
        inbox = self._inbox(key_expr, handler, self._inbox_capacity if capacity is None else capacity, loop, wake)
        push = inbox.push
        delete = zenoh.SampleKind.DELETE

        if wake:

            def on_sample(sample: zenoh.Sample) -> None:  # on a Zenoh thread
                if sample.kind != delete:
                    push((str(sample.key_expr), sample.payload.to_bytes()))

        else:
            monotonic = time.monotonic

            def on_sample(sample: zenoh.Sample) -> None:  # on a Zenoh thread
                if sample.kind != delete:
                    push((str(sample.key_expr), sample.payload.to_bytes(), monotonic()))

        return self._declare(key_expr, inbox, lambda session, cb: session.declare_subscriber(key_expr, cb), on_sample)

    def _poll(self, key_expr: str, handler: Callable[..., object], capacity: int,
              loop: asyncio.AbstractEventLoop | None) -> Subscription:
        ring = _Ring(key_expr, self._loop_for(key_expr, capacity, loop), handler, capacity)

        def declare(session: zenoh.Session) -> Any:
            return session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(capacity))

        try:
            ring._subscriber = declare(self.session)
        except zenoh.ZError as exc:
            raise TransportError(str(exc), f"declare_subscriber({key_expr!r})") from exc
        subscription = Subscription(key_expr, ring, ring._subscriber, declare)
        self._subscriptions.append(subscription)
        return subscription

    def declare_token(self, key: str) -> zenoh.LivelinessToken:
        """Declare a liveliness token on ``key``; it lives until undeclared or the session ends."""
        try:
            token = self.session.liveliness().declare_token(key)
        except zenoh.ZError as exc:
            raise TransportError(str(exc), f"declare_token({key!r})") from exc
        self._tokens.append(token)
        self._token_keys.append(key)
        return token

    def subscribe_liveliness(
        self,
        key_expr: str,
        handler: Callable[[str, bool], object],
        *,
        history: bool = True,
        loop: asyncio.AbstractEventLoop | None = None,
    ) -> Subscription:
        """Call ``handler(key, alive)`` on the event loop when a token matching ``key_expr`` appears
        (True) or disappears (False: undeclared, session closed, or its process died). ``history``:
        also report tokens already alive. Unbounded: presence events are never dropped."""
        inbox = self._inbox(key_expr, handler, None, loop)
        push = inbox.push
        put = zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:  # on a Zenoh thread
            push((str(sample.key_expr), sample.kind == put))

        def declare(session: zenoh.Session, callback: Any) -> Any:
            return session.liveliness().declare_subscriber(key_expr, callback, history=history)

        return self._declare(key_expr, inbox, declare, on_sample)

    def _inbox(
        self,
        key_expr: str,
        handler: Callable[..., object],
        capacity: int | None,
        loop: asyncio.AbstractEventLoop | None,
        wake: bool = True,
    ) -> _Inbox:
        return _Inbox(key_expr, self._loop_for(key_expr, capacity, loop), handler, capacity, self._batch_max, wake)

    def _loop_for(self, key_expr: str, capacity: int | None, loop: asyncio.AbstractEventLoop | None) -> asyncio.AbstractEventLoop:
        """The loop a new subscription delivers on, once the bus and ``capacity`` are checked."""
        if self._closed:
            raise TransportError("the bus is closed", f"subscribe({key_expr!r})")
        if capacity is not None and capacity < 1:
            raise ConfigError(f"inbox capacity {capacity!r} must be >= 1 or None", field="capacity")
        return loop or self._loop or asyncio.get_running_loop()

    def _declare(
        self,
        key_expr: str,
        inbox: _Inbox,
        declare: Callable[[zenoh.Session, Any], Any],
        on_sample: Callable[[zenoh.Sample], None],
    ) -> Subscription:
        direct = self._direct_callbacks

        def declare_on(session: zenoh.Session) -> Any:
            return declare(session, zenoh.handlers.Callback(on_sample, indirect=False) if direct else on_sample)

        try:
            subscriber = declare_on(self.session)
        except zenoh.ZError as exc:
            raise TransportError(str(exc), f"declare_subscriber({key_expr!r})") from exc
        subscription = Subscription(key_expr, inbox, subscriber, declare_on)
        self._subscriptions.append(subscription)
        return subscription
