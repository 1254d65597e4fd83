"""The vehicle link: one pymavlink connection owned by one dedicated thread, with reconnect and back-off.

pymavlink is blocking (``recv_match`` sleeps in ``select``), so it never runs on the event loop. The
thread selects on the connection's file descriptor and on a wake-up pipe: incoming messages are handed
to a callback (the gateway forwards them to its loop with ``call_soon_threadsafe``), outgoing messages
are queued by the loop and written by the thread as soon as it is woken, so a setpoint reaches the
wire within a fraction of a millisecond of ``send``.

| endpoint text              | pymavlink connection                                  |
|----------------------------|-------------------------------------------------------|
| ``tcp:HOST:PORT``          | TCP client (SITL instance i serves 5760 + 10·i)        |
| ``udp:HOST:PORT``          | UDP, bind and answer (pymavlink's legacy ``udp:``)    |
| ``udpin:HOST:PORT``        | UDP, bind and answer                                  |
| ``udpout:HOST:PORT``       | UDP, send to HOST:PORT                                |
| ``/dev/ttyUSB0,57600``     | serial device at 57600 baud (``serial:`` prefix ok)   |

Back-off between connection attempts: ``min(max, initial·2ⁿ)`` scaled by a uniform factor in
[0.5, 1] (jitter), n = failed attempts so far; reset after a successful connection.
"""

from __future__ import annotations

import contextlib
import errno
import os
import queue
import random
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarm.errors import ConfigError

# MAVLink 2 framing for mavutil's connections, whichever module imported mavutil first: set_dialect
# reads MAVLINK20 when called, not only at import.
os.environ.setdefault("MAVLINK20", "1")
mavutil.set_dialect("ardupilotmega")

COMPANION_COMPONENT_ID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
WRITE_TIMEOUT_S = 0.5


@dataclass(frozen=True, slots=True)
class LinkEndpoint:
    """A parsed connection string. ``kind`` is tcp, udpin, udpout or serial."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @classmethod
    def parse(cls, text: str, field: str = "endpoint") -> LinkEndpoint:
        """Parse ``tcp:H:P``, ``udp:H:P``, ``udpin:H:P``, ``udpout:H:P`` or ``DEVICE,BAUD``."""
        if not isinstance(text, str) or not text.strip():
            raise ConfigError("endpoint must be a non-empty string", field=field)
        text = text.strip()
        for prefix, kind in (("tcp:", "tcp"), ("udpin:", "udpin"), ("udpout:", "udpout"), ("udp:", "udpin")):
            if text.startswith(prefix):
                host, sep, port_text = text[len(prefix) :].rpartition(":")
                if not sep or not host:
                    raise ConfigError(f"expected {prefix}HOST:PORT, got {text!r}", field=field)
                try:
                    port = int(port_text)
                except ValueError:
                    raise ConfigError(f"port must be an integer in {text!r}", field=field) from None
                if not 0 < port <= 65535:
                    raise ConfigError(f"port must be in [1, 65535], got {port}", field=field)
                return cls(kind=kind, host=host, port=port)
        device = text.removeprefix("serial:")
        name, sep, baud_text = device.rpartition(",")
        if not sep:
            name, sep, baud_text = device.rpartition(":")
        if not sep or not name:
            raise ConfigError(
                f"unknown endpoint {text!r}: use tcp:/udp:/udpin:/udpout:HOST:PORT or DEVICE,BAUD",
                field=field,
            )
        try:
            baud = int(baud_text)
        except ValueError:
            raise ConfigError(f"baud must be an integer in {text!r}", field=field) from None
        if baud <= 0:
            raise ConfigError(f"baud must be positive, got {baud}", field=field)
        return cls(kind="serial", device=name, baud=baud)

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def backoff_delay_s(failures: int, initial_s: float, max_s: float, rng: random.Random) -> float:
    """Jittered exponential back-off: ``min(max_s, initial_s·2^(failures−1))·U(0.5, 1)``."""
    if failures <= 0:
        return 0.0
    base = min(max_s, initial_s * (2.0 ** min(failures - 1, 30)))
    return base * rng.uniform(0.5, 1.0)


class _TcpConnection(mavutil.mavtcp):
    """pymavlink's TCP client with a connect timeout, no prints, and errors raised instead of hidden.

    ``mavtcp`` connects with a blocking socket (an unreachable host would hang the thread for minutes),
    prints on EOF, and swallows send errors; a link that must notice a dead vehicle cannot use those.
    """

    def __init__(self, device: str, connect_timeout_s: float, **kwargs: object) -> None:
        self._connect_timeout_s = connect_timeout_s
        super().__init__(device, autoreconnect=False, retries=0, **kwargs)

    def do_connect(self) -> None:
        self.port = socket.create_connection(self.destination_addr, timeout=self._connect_timeout_s)
        self.port.setblocking(False)
        mavutil.set_close_on_exec(self.port.fileno())
        self.port.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def handle_eof(self) -> None:
        raise ConnectionResetError(errno.ECONNRESET, "EOF: the vehicle closed the TCP connection")

    def handle_disconnect(self) -> None:
        raise ConnectionResetError(errno.ECONNRESET, "the vehicle reset the TCP connection")

    def write(self, buf: bytes) -> None:
        view = memoryview(buf)
        deadline = time.monotonic() + WRITE_TIMEOUT_S
        while view:
            try:
                sent = self.port.send(view)
            except BlockingIOError:
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    raise TimeoutError("TCP send buffer stayed full") from None
                select.select([], [self.port], [], remaining)
                continue
            view = view[sent:]


@dataclass(frozen=True, slots=True)
class Outgoing:
    """A message to write, with an optional tag the write callback receives (e.g. a submit time)."""

    msg: mavlink2.MAVLink_message
    tag: object = None


class MavlinkLink:
    """Runs the connection in a thread named ``mavlink-link``; thread-safe ``send`` from anywhere.

    Callbacks run **on the link thread**: ``on_message(msg, rx_monotonic_s)``,
    ``on_state(connected, detail)`` and ``on_written(outgoing, written_monotonic_s)``. Keep them short
    (hand over to an event loop with ``call_soon_threadsafe``).
    """

    def __init__(
        self,
        endpoint: LinkEndpoint,
        source_system: int,
        *,
        on_message: Callable[[mavlink2.MAVLink_message, float], None],
        on_state: Callable[[bool, str], None],
        on_written: Callable[[Outgoing, float], None] | None = None,
        source_component: int = COMPANION_COMPONENT_ID,
        backoff_initial_s: float = 0.1,
        backoff_max_s: float = 5.0,
        connect_timeout_s: float = 2.0,
        rng: random.Random | None = None,
    ) -> None:
        self.endpoint = endpoint
        self._source_system = source_system
        self._source_component = source_component
        self._on_message = on_message
        self._on_state = on_state
        self._on_written = on_written
        self._backoff_initial_s = backoff_initial_s
        self._backoff_max_s = backoff_max_s
        self._connect_timeout_s = connect_timeout_s
        self._rng = rng or random.Random()
        self._outgoing: queue.SimpleQueue[Outgoing] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._reconnect = threading.Event()
        self._connected = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._thread = threading.Thread(target=self._run, name="mavlink-link", daemon=True)
        self._lock = threading.Lock()
        self.connect_failures = 0
        self.connections = 0
        self.backoff_history_s: list[float] = []

    # --- control, from any thread ---
    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Ask the thread to finish and wait for it (call off the event loop, e.g. via to_thread)."""
        self._stop.set()
        self._wake()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        self._wake_r.close()
        self._wake_w.close()

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def send(self, msg: mavlink2.MAVLink_message, tag: object = None) -> bool:
        """Queue ``msg`` for the wire; False (dropped) while disconnected."""
        if not self._connected.is_set():
            return False
        self._outgoing.put(Outgoing(msg, tag))
        self._wake()
        return True

    def request_reconnect(self) -> None:
        """Drop the current connection and connect again (e.g. after a heartbeat timeout)."""
        self._reconnect.set()
        self._wake()

    def _wake(self) -> None:
        # a full pipe means the thread is already being woken; a closed one, that it stopped
        with contextlib.suppress(OSError):
            self._wake_w.send(b"\0")

    # --- the thread ---
    def _open(self) -> mavutil.mavfile:
        ep = self.endpoint
        common = {"source_system": self._source_system, "source_component": self._source_component}
        if ep.kind == "tcp":
            return _TcpConnection(f"{ep.host}:{ep.port}", self._connect_timeout_s, **common)
        if ep.kind == "udpin":
            return mavutil.mavlink_connection(f"udpin:{ep.host}:{ep.port}", **common)
        if ep.kind == "udpout":
            return mavutil.mavlink_connection(f"udpout:{ep.host}:{ep.port}", **common)
        return mavutil.mavlink_connection(ep.device, baud=ep.baud, **common)

    def _run(self) -> None:
        failures = 0
        while not self._stop.is_set():
            try:
                conn = self._open()
            except (OSError, ValueError, ImportError) as exc:  # ImportError: no pyserial
                failures += 1
                with self._lock:
                    self.connect_failures += 1
                self._wait_backoff(failures, f"connect to {self.endpoint} failed: {exc}")
                continue
            failures = 0
            self._reconnect.clear()
            self._drain_outgoing()  # nothing queued before this connection is still meant for it
            with self._lock:
                self.connections += 1
            self._connected.set()
            self._on_state(True, f"connected to {self.endpoint}")
            reason = "stopped"
            try:
                self._serve(conn)
            except (OSError, ValueError) as exc:
                reason = str(exc) or type(exc).__name__
            finally:
                self._connected.clear()
                with contextlib.suppress(OSError):
                    conn.close()
            if self._stop.is_set():
                break
            self._on_state(False, reason)
            failures += 1
            self._wait_backoff(failures, reason)

    def _wait_backoff(self, failures: int, reason: str) -> None:
        delay = backoff_delay_s(failures, self._backoff_initial_s, self._backoff_max_s, self._rng)
        with self._lock:
            self.backoff_history_s.append(delay)
            del self.backoff_history_s[:-50]
        self._stop.wait(delay)

    def _drain_outgoing(self) -> None:
        while True:
            try:
                self._outgoing.get_nowait()
            except queue.Empty:
                return

    def _serve(self, conn: mavutil.mavfile) -> None:
        wake_fd = self._wake_r.fileno()
        while not self._stop.is_set():
            if self._reconnect.is_set():
                raise ConnectionResetError(errno.ECONNRESET, "reconnect requested (vehicle silent)")
            readable, _, _ = select.select([conn.fd, wake_fd], [], [], 0.2)
            if wake_fd in readable:
                try:
                    while self._wake_r.recv(4096):
                        pass
                except BlockingIOError:
                    pass
            if conn.fd in readable:
                for _ in range(1000):
                    msg = conn.recv_msg()
                    if msg is None:
                        break
                    if msg.get_type() != "BAD_DATA":
                        self._on_message(msg, time.monotonic())
            self._write_pending(conn)

    def _write_pending(self, conn: mavutil.mavfile) -> None:
        while True:
            try:
                item = self._outgoing.get_nowait()
            except queue.Empty:
                return
            conn.mav.send(item.msg)
            if self._on_written is not None:
                self._on_written(item, time.monotonic())
