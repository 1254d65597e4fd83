"""Helpers and fixtures of the MAVLink gateway tests: stand-in rovers as real processes, pymavlink clients
(tests import them from here, conftest.py registers the fixtures: a module named ``conftest`` is another
directory's too, and ``from conftest import`` picked whichever pytest imported first).

Every process started here is ended by the fixture (SIGTERM, then SIGKILL after a deadline); every
wait polls a condition against a deadline.
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
if str(REPO_ROOT) not in sys.path:  # `pytest` run without an installed package
    sys.path.insert(0, str(REPO_ROOT))

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

HOME = (47.397742, 8.545594, 488.0)  # lat, lon, alt
START_TIMEOUT_S = 10.0


def stop_process(process: subprocess.Popen, timeout_s: float) -> int | None:
    """SIGTERM to a process this test started, if it still runs; SIGKILL if it has not ended ``timeout_s`` later."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout_s)
    return process.returncode


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port that was free a moment ago (bind to port 0 on 127.0.0.1, read it, close)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Standin:
    """A running stand-in process."""

    process: subprocess.Popen
    port: int
    log_path: Path
    args: list[str]
    announced: dict = field(default_factory=dict)

    @property
    def pid(self) -> int:
        return self.process.pid

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else ""

    def stop(self, timeout_s: float = 5.0) -> int | None:
        stop_process(self.process, timeout_s)
        if self.process.stdout is not None:
            self.process.stdout.close()
        return self.process.returncode

    def kill(self) -> None:
        """SIGKILL by PID: the vehicle vanishes without closing anything."""
        os.kill(self.process.pid, signal.SIGKILL)
        self.process.wait(5.0)


def start_standin(
    tmp_path: Path,
    *,
    transport: str = "tcp",
    port: int = 0,
    sysid: int = 1,
    home: tuple[float, float, float, float] = (*HOME, 0.0),
    extra: list[str] | None = None,
    name: str = "standin",
    start_timeout_s: float = START_TIMEOUT_S,
) -> Standin:
    """Start ``python -m gateways.mavlink.standin`` and wait (with a deadline) for its listening line.
    ``--home=…`` in one argument: argparse reads ``--home -35.36,…`` (a southern latitude, like SITL's
    default home) as an unknown option."""
    args = [
        sys.executable,
        "-m",
        "gateways.mavlink.standin",
        f"--{transport}",
        f"127.0.0.1:{port}",
        "--sysid",
        str(sysid),
        "--home=" + ",".join(str(x) for x in home),
        "--debug-telemetry",
        *(extra or []),
    ]
    log_path = tmp_path / f"{name}-{time.monotonic_ns()}.log"
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with log_path.open("w") as log_file:
        process = subprocess.Popen(args, cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE, stderr=log_file)
    deadline = time.monotonic() + start_timeout_s
    assert process.stdout is not None
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0 or process.poll() is not None:
            process.kill()
            process.wait()
            raise AssertionError(f"stand-in did not start: {log_path.read_text()}")
        ready, _, _ = select.select([process.stdout], [], [], remaining)
        if ready:
            line = process.stdout.readline()
            if line:
                announced = json.loads(line)
                return Standin(process, int(announced["port"]), log_path, args, announced)


@pytest.fixture
def standin_factory(tmp_path: Path) -> Iterator[Callable[..., Standin]]:
    started: list[Standin] = []

    def factory(**kwargs: object) -> Standin:
        s = start_standin(tmp_path, **kwargs)
        started.append(s)
        return s

    yield factory
    for s in started:
        s.stop()


# --- a pymavlink client --------------------------------------------------------------------------------
class Client:
    """A blocking pymavlink connection used by the tests as a GCS or as "the pilot"."""

    def __init__(self, device: str, sysid: int = 255, compid: int = mavlink2.MAV_COMP_ID_MISSIONPLANNER) -> None:
        self.conn = mavutil.mavlink_connection(device, source_system=sysid, source_component=compid)
        self.target_system = 1
        self.statustexts: list[mavlink2.MAVLink_message] = []  # every STATUSTEXT seen by recv()

    def close(self) -> None:
        self.conn.close()

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        self.conn.mav.send(msg)

    def recv(
        self, types: str | list[str], timeout_s: float, predicate: Callable[[mavlink2.MAVLink_message], bool] | None = None
    ) -> mavlink2.MAVLink_message | None:
        """The first message of ``types`` satisfying ``predicate`` before the deadline, else None."""
        wanted = {types} if isinstance(types, str) else set(types)
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            msg = self.conn.recv_match(blocking=True, timeout=remaining)
            if msg is None:
                return None
            if msg.get_srcSystem() != self.target_system:
                continue
            if msg.get_type() == "STATUSTEXT":
                self.statustexts.append(msg)
            if msg.get_type() in wanted and (predicate is None or predicate(msg)):
                return msg

    def named_value(self, name: str, timeout_s: float, predicate: Callable[[float], bool] = lambda v: True) -> float | None:
        msg = self.recv("NAMED_VALUE_FLOAT", timeout_s, lambda m: m.name == name and predicate(m.value))
        return None if msg is None else msg.value

    def command(self, command: int, *params: float, timeout_s: float = 3.0) -> int | None:
        padded = (list(params) + [0.0] * 7)[:7]
        self.send(mavlink2.MAVLink_command_long_message(self.target_system, 1, command, 0, *padded))
        ack = self.recv("COMMAND_ACK", timeout_s, lambda m: m.command == command)
        return None if ack is None else ack.result

    def set_mode(self, mode: int) -> int | None:
        return self.command(mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def arm(self, force: bool = False) -> int | None:
        return self.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 21196.0 if force else 0.0)

    def wait_ekf_ready(self, timeout_s: float = 10.0) -> bool:
        flags = mavlink2.EKF_POS_HORIZ_ABS
        msg = self.recv("EKF_STATUS_REPORT", timeout_s, lambda m: m.flags & flags and not m.flags & mavlink2.EKF_CONST_POS_MODE)
        return msg is not None

    def velocity_setpoint(self, vx_m_s: float, yaw_rate_rad_s: float, *, frame: int = mavlink2.MAV_FRAME_BODY_NED, type_mask: int = 0x5C7) -> None:
        self.send(
            mavlink2.MAVLink_set_position_target_local_ned_message(
                0, self.target_system, 1, frame, type_mask, 0, 0, 0, vx_m_s, 0, 0, 0, 0, 0, 0, yaw_rate_rad_s
            )
        )


@pytest.fixture
def client_factory() -> Iterator[Callable[..., Client]]:
    clients: list[Client] = []

    def factory(device: str, **kwargs: object) -> Client:
        c = Client(device, **kwargs)
        clients.append(c)
        return c

    yield factory
    for c in clients:
        c.close()


# --- an observer for asyncio tests ---------------------------------------------------------------------
class Observer:
    """A second TCP connection to a stand-in, read on its own thread; records debug values and heartbeats.

    Used by the gateway tests to see what the *vehicle* received while the gateway runs on the loop.
    """

    def __init__(self, port: int) -> None:
        self.client = Client(f"tcp:127.0.0.1:{port}", sysid=250)
        self.values: dict[str, list[tuple[float, float]]] = {}
        self.heartbeats: list[tuple[float, int, bool]] = []
        self.statustexts: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="observer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        conn = self.client.conn
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([conn.fd], [], [], 0.05)
                if not ready:
                    continue
                with self._lock:
                    msgs = []
                    while (m := conn.recv_msg()) is not None:
                        msgs.append(m)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            with self._lock:
                for m in msgs:
                    if m.get_srcSystem() != 1:
                        continue
                    kind = m.get_type()
                    if kind == "NAMED_VALUE_FLOAT":
                        self.values.setdefault(m.name, []).append((now, m.value))
                    elif kind == "HEARTBEAT":
                        self.heartbeats.append((now, m.custom_mode, bool(m.base_mode & 128)))
                    elif kind == "STATUSTEXT":
                        self.statustexts.append((now, m.text))

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        with self._lock:
            self.client.send(msg)

    def latest(self, name: str) -> tuple[float, float] | None:
        with self._lock:
            series = self.values.get(name)
            return series[-1] if series else None

    def series(self, name: str) -> list[tuple[float, float]]:
        with self._lock:
            return list(self.values.get(name, []))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.client.close()


@pytest.fixture
def observer_factory() -> Iterator[Callable[[int], Observer]]:
    observers: list[Observer] = []

    def factory(port: int) -> Observer:
        o = Observer(port)
        observers.append(o)
        return o

    yield factory
    for o in observers:
        o.close()


def wait_until(predicate: Callable[[], object], timeout_s: float, interval_s: float = 0.02) -> object:
    """Poll ``predicate`` until truthy or the deadline passes; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(interval_s)
