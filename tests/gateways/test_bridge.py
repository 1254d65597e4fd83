"""The Zenoh side of the gateway (gateways/mavlink/bridge.py) with real processes and real bytes.

Each test runs: a Zenoh router session in this process (``tcp/127.0.0.1:<free port>``), stand-in rovers
(``python -m gateways.mavlink.standin``, real MAVLink over TCP), and ``swarm gateway mavlink`` processes
between them; the test publishes and subscribes like an agent would. What the *vehicle* received is
read from the stand-in's debug NAMED_VALUE_FLOATs through a second MAVLink connection (Observer).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import gateway_helpers
import pytest
from gateway_helpers import REPO_ROOT, Observer, Standin, free_port, stop_process, wait_until

from gateways.mavlink import convert
from gateways.mavlink.bridge import dead_reckon, home_of, parse_gateway_table, relative, resolve
from swarm.config import load_scenario
from swarm.errors import ConfigError
from swarm.transport.codec import decode_any, encode
from swarm.transport.keys import SwarmKeys
from swarm.transport.messages import Command, Pose, ReferenceState, Sensing, Status
from swarm.transport.session import Bus, client_config, router_config

CONFIG = REPO_ROOT / "configs" / "rovers5.toml"
KEYS = SwarmKeys("rovers5")
START_TIMEOUT_S = 20.0
TEST_TIMEOUT_S = 45.0


# --- processes -------------------------------------------------------------------------------------------
def start_standin(tmp_path: Path, *, sysid: int, home: tuple[float, float, float, float], name: str) -> Standin:
    """gateway_helpers.start_standin with this module's start-up deadline."""
    return gateway_helpers.start_standin(tmp_path, sysid=sysid, home=home, name=name, start_timeout_s=START_TIMEOUT_S)


class GatewayProc:
    """A ``swarm gateway mavlink`` process; its JSON stdout lines are read on a thread."""

    def __init__(self, k: int, vehicle_port: int, router_port: int, log_dir: Path, *extra: str, protocol: str = "tcp",
                 config: Path = CONFIG) -> None:
        self.k = k
        args = [sys.executable, "-m", "swarm", "gateway", "mavlink", "--id", str(k), "--config", str(config),
                "--connect", f"tcp:127.0.0.1:{vehicle_port}", "--router", f"{protocol}/127.0.0.1:{router_port}", *extra]
        self.log_path = log_dir / f"gateway-{k}-{time.monotonic_ns()}.log"
        env = dict(os.environ, PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        with self.log_path.open("w") as log_file:
            self.process = subprocess.Popen(args, cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE, stderr=log_file, text=True)
        self.lines: list[dict] = []
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            try:
                item = json.loads(line)
            except json.JSONDecodeError:
                continue
            with self._lock:
                self.lines.append(item)

    def event(self, name: str) -> dict | None:
        with self._lock:
            return next((x for x in self.lines if x.get("event") == name), None)

    def wait_event(self, name: str, timeout_s: float = START_TIMEOUT_S) -> dict:
        got = wait_until(lambda: self.event(name) or self.process.poll() is not None, timeout_s)
        item = self.event(name)
        if item is None:
            raise AssertionError(f"gateway {self.k}: no {name!r} line ({got}); log:\n{self.log_path.read_text()}")
        return item

    def stop(self, timeout_s: float = 10.0) -> int | None:
        stop_process(self.process, timeout_s)
        self._thread.join(2.0)
        return self.process.returncode


class Rig:
    """Router + stand-ins + gateways + observers of one test, all stopped by :meth:`close`."""

    def __init__(self, tmp_path: Path, keys=None, config: Path = CONFIG) -> None:
        """``keys``: a :class:`swarm.security.keys.KeyDir` of swarm rovers5: the router, the gateways and
        :meth:`client` then use mutual TLS and the directory's generated access control. ``config``:
        the scenario of the gateways (rovers5 by default)."""
        self.tmp_path = tmp_path
        self.config = config
        self.router_port = free_port()
        self.keys = keys
        if keys is None:
            self.router = Bus(router_config(self.router_port))
        else:
            from swarm.proc.sessions import router_session_config

            self.router = Bus(router_session_config(KEYS.name, self.router_port, keys=keys.path)[0])
        self.table = parse_gateway_table(dict(load_scenario(config).gateway), 5)
        self.standins: dict[int, object] = {}
        self.clients: list[Client] = []
        self.gateways: dict[int, GatewayProc] = {}
        self.observers: dict[int, Observer] = {}

    def home(self, k: int):
        return home_of(self.table, next(r for r in self.table.rovers if r.id == k))

    def rover(self, k: int, *gateway_args: str, observe: bool = False) -> GatewayProc:
        h = self.home(k)
        s = start_standin(self.tmp_path, sysid=k, home=(h.lat_deg, h.lon_deg, h.alt_m, h.heading_compass_deg), name=f"standin-{k}")
        self.standins[k] = s
        if observe:
            obs = Observer(s.port)
            obs.client.target_system = k
            self.observers[k] = obs
        secured = ("--keys", str(self.keys.path)) if self.keys is not None else ()
        # these tests check that commands pass through exactly: the motion trim (gateway/trim.py, its own
        # tests in test_trim.py and test_gateway.py) would scale them by its estimate of about 1
        trim_off = ("--set", "gateway.motion_trim_tau_s=0")
        g = GatewayProc(k, s.port, self.router_port, self.tmp_path, *trim_off, *gateway_args, *secured,
                        protocol="tcp" if self.keys is None else "tls", config=self.config)
        self.gateways[k] = g
        return g

    def client(self, principal: str | None = None) -> Client:
        """A client of the router; secured, holding the certificate ``<principal>.rovers5``."""
        tls = self.keys.tls_files(f"{principal}.{KEYS.name}") if self.keys is not None else None
        client = Client(self.router_port, tls=tls)
        self.clients.append(client)  # closed by close() even when the test fails (a Zenoh session left
        return client                # open keeps the interpreter from exiting)

    def close(self) -> dict[int, int | None]:
        codes = {k: g.stop() for k, g in self.gateways.items()}
        for c in self.clients:
            c.bus.close()  # idempotent: the tests close theirs too
        for o in self.observers.values():
            o.close()
        for s in self.standins.values():
            s.stop()
        self.router.close()
        return codes


@pytest.fixture
def rig(tmp_path: Path):
    r = Rig(tmp_path)
    yield r
    codes = r.close()
    assert all(c == 0 for c in codes.values()), f"gateway exit codes {codes}"


class Client:
    """The test's own Zenoh client: records what it subscribed to, publishes commands."""

    def __init__(self, router_port: int, tls=None) -> None:
        self.bus = Bus(client_config(router_port, tls=tls))
        self.got: dict[str, list[tuple[float, object]]] = {}

    def record(self, key: str) -> None:
        def handler(k: str, payload: bytes) -> None:
            self.got.setdefault(key, []).append((time.monotonic(), decode_any(payload)))

        self.bus.subscribe(key, handler)

    def latest(self, key: str):
        items = self.got.get(key)
        return items[-1][1] if items else None

    def since(self, key: str, t0: float) -> list:
        return [m for t, m in self.got.get(key, []) if t >= t0]


async def until(predicate: Callable[[], object], timeout_s: float, what: str) -> object:
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.02)  # a polling interval against the deadline above, not a synchronisation


class Commander:
    """Publishes agent k's Command at ``rate_hz`` like an agent would (seq increasing) until stopped."""

    def __init__(self, client: Client, k: int, v_m_s: float, omega_rad_s: float, rate_hz: float = 20.0, boot: int = 0) -> None:
        self.client, self.k, self.v, self.omega, self.period = client, k, v_m_s, omega_rad_s, 1.0 / rate_hz
        self.boot = boot  # the agent process's boot id (0: a revision-1 sender)
        self.seq = 0
        self.last_sent_s = 0.0
        self.task: asyncio.Task | None = None

    def send_one(self, **fields: object) -> None:
        msg = Command(agent=self.k, seq=self.seq, t_s=1.0 + self.seq * self.period, step=-1,
                      v_m_s=self.v, omega_rad_s=self.omega, boot=self.boot, **fields)
        self.seq += 1
        self.client.bus.put(KEYS.cmd(self.k), encode(msg))
        self.last_sent_s = time.monotonic()

    async def _run(self) -> None:
        while True:
            self.send_one()
            await asyncio.sleep(self.period)  # the command cadence itself

    def start(self) -> Commander:
        self.task = asyncio.get_running_loop().create_task(self._run())
        return self

    async def stop(self) -> None:
        assert self.task is not None
        self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self.task


def run(coro) -> object:
    async def bounded():
        async with asyncio.timeout(TEST_TIMEOUT_S):
            return await coro

    return asyncio.run(bounded())


def status_of(client: Client, k: int) -> Status | None:
    return client.latest(KEYS.proc_status(f"gateway-{k}"))


# --- pure parts ------------------------------------------------------------------------------------------
def test_relative_rotates_into_agent_frame_and_dead_reckoning_follows_the_unicycle():
    rel = relative(2, complex(3.0, 4.0), 0j, math.pi / 2, 0.25)
    assert rel.r_rel == pytest.approx((4.0, -3.0))  # R(−π/2)(3, 4)
    assert rel.O_rel == pytest.approx(math.pi / 2 - 0.25)
    assert rel.range_m == pytest.approx(5.0)
    # a quarter circle of radius 1 at ω = 1: from (0, 0) heading east to (1, 1)
    p = dead_reckon(0j, 0.0, 1.0, 1.0, 0.4)
    assert p == pytest.approx(complex(math.sin(0.4), 1.0 - math.cos(0.4)))
    assert dead_reckon(0j, 0.0, 1.0, 0.0, 10.0) == pytest.approx(0.5)  # clipped to MAX_EXTRAPOLATION_S


def test_rovers5_homes_are_the_initial_positions_and_8_to_15_m_apart():
    sc = load_scenario(CONFIG)
    table = parse_gateway_table(dict(sc.gateway), 5)
    homes = [home_of(table, r) for r in table.rovers]
    assert [r.id for r in table.rovers] == [1, 2, 3, 4, 5]
    for h, p, psi in zip(homes, sc.initial.positions, sc.initial.headings, strict=True):
        assert (h.east_m, h.north_m) == pytest.approx(tuple(p), abs=1e-6)
        assert math.radians(90.0 - h.heading_compass_deg) == pytest.approx(psi, abs=1e-3)
        back = convert.geodetic_to_enu(h.lat_deg, h.lon_deg, h.alt_m, table.anchor_lat_deg, table.anchor_lon_deg, table.anchor_alt_m)
        assert back[:2] == pytest.approx(tuple(p), abs=1e-3)
    nearest = [min(math.dist((a.east_m, a.north_m), (b.east_m, b.north_m)) for b in homes if b is not a) for a in homes]
    assert all(8.0 <= d <= 15.0 for d in nearest), nearest


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("gateway.anchor_lat_deg=95.0", "$.gateway.anchor_lat_deg"),
        ("gateway.stale_after_s=5.0", "$.gateway.stale_after_s"),
        ("gateway.setpoint_rate_hz=2.0", "$.gateway.setpoint_rate_hz"),
        ("gateway.limit_policy=\"maybe\"", "$.gateway.limit_policy"),
        ("gateway.sensing_rang_m=3.0", "$.gateway"),
        ("runtime.clock=\"sundial\"", "$.runtime.clock"),
    ],
)
def test_bad_gateway_tables_name_the_field(override, field):
    with pytest.raises(ConfigError) as info:
        resolve(CONFIG, 1, connect="tcp:127.0.0.1:5760", overrides=[override])
    assert info.value.field is not None and info.value.field.startswith(field), str(info.value)


def test_cli_bad_input_exits_2_naming_the_field():
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    cases = [
        (["--id", "1", "--connect", "tcp:127.0.0.1:notaport"], "--connect"),
        (["--id", "7", "--connect", "tcp:127.0.0.1:5760"], "--id"),
        (["--id", "1", "--connect", "tcp:127.0.0.1:5760", "--router", "udp/1.2.3.4"], "--router"),
        (["--id", "1", "--connect", "tcp:127.0.0.1:5760", "--zenoh-config", "/nonexistent.json5"], "--zenoh-config"),
    ]
    for extra, field in cases:
        p = subprocess.run([sys.executable, "-m", "swarm", "gateway", "mavlink", "--config", str(CONFIG), *extra],
                           cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=30)
        assert p.returncode == 2, (extra, p.stderr)
        assert field in p.stderr and "Traceback" not in p.stderr, p.stderr


# --- with processes --------------------------------------------------------------------------------------
@pytest.mark.processes
def test_a_command_moves_the_rover_ccw_and_sensing_carries_the_own_heading(rig):
    gw = rig.rover(1, "--take-control", observe=True)
    gw.wait_event("controlling")
    obs = rig.observers[1]

    async def scenario():
        client = Client(rig.router_port)
        for key in (KEYS.pose(1), KEYS.sensing(1), KEYS.proc_status("gateway-1")):
            client.record(key)
        await until(lambda: client.latest(KEYS.sensing(1)) and client.latest(KEYS.pose(1)), 10.0, "agent 1's sensing and pose")
        first: Pose = client.latest(KEYS.pose(1))
        cmd = Commander(client, 1, 0.5, 0.3).start()
        await until(lambda: (p := client.latest(KEYS.pose(1))) and p.v_m_s > 0.45, 10.0, "cruising at 0.5 m/s")
        t_turn = time.monotonic()
        start: Pose = client.latest(KEYS.pose(1))
        await until(lambda: time.monotonic() - t_turn > 2.0, 5.0, "two seconds of driving")
        end: Pose = client.latest(KEYS.pose(1))
        sensing: Sensing = client.latest(KEYS.sensing(1))
        await until(lambda: (s := status_of(client, 1)) and s.counters.get("latency_samples", 0) > 20, 5.0, "a status")
        status = status_of(client, 1)
        await cmd.stop()
        # the vehicle received a clockwise-NED (negative) yaw rate for a counter-clockwise ω
        assert obs.latest("SP_YAWR")[1] == pytest.approx(-0.3, abs=1e-3)
        assert obs.latest("SP_SPD")[1] == pytest.approx(0.5, abs=1e-3)
        turn = math.remainder(end.psi_world_rad - start.psi_world_rad, 2 * math.pi)
        assert turn / (end.t_s - start.t_s) == pytest.approx(0.3, abs=0.05)  # ψ increases: CCW
        assert end.omega_rad_s == pytest.approx(0.3, abs=0.05)
        moved = math.dist(end.r_world_m, first.r_world_m)
        assert moved > 1.0
        # own heading in agent 1's (ENU-aligned) frame, and the measured inputs
        assert math.remainder(sensing.psi - end.psi_world_rad, 2 * math.pi) == pytest.approx(0.0, abs=0.1)
        assert sensing.v_meas == pytest.approx(0.5, abs=0.05)
        assert sensing.omega_meas == pytest.approx(0.3, abs=0.05)
        c = status.counters
        print(f"\nbridge: setpoint rate {c['setpoint_rate_mhz'] / 1000:.1f} Hz, command→bytes latency p50 "
              f"{c['latency_p50_us'] / 1000:.2f} ms, p95 {c['latency_p95_us'] / 1000:.2f} ms, max "
              f"{c['latency_max_us'] / 1000:.2f} ms over {c['latency_samples']} commands; link drops {c['link_drops']}")
        assert c["setpoint_rate_mhz"] >= 18_000
        assert c["latency_p95_us"] < 20_000
        assert c["link_drops"] == 0 and c["commands_rejected"] == 0
        client.bus.close()

    run(scenario())


@pytest.mark.processes
def test_two_rovers_sense_each_other_at_the_geodetic_difference(rig):
    g1 = rig.rover(1)
    g2 = rig.rover(2)
    g1.wait_event("preflight")
    g2.wait_event("preflight")
    h1, h2 = rig.home(1), rig.home(2)
    # independent of the ECEF path in the bridge: an equirectangular difference with WGS-84 radii
    a, e2 = 6378137.0, 6.69437999014e-3
    lat = math.radians((h1.lat_deg + h2.lat_deg) / 2)
    m_radius = a * (1 - e2) / (1 - e2 * math.sin(lat) ** 2) ** 1.5
    n_radius = a / math.sqrt(1 - e2 * math.sin(lat) ** 2)
    expected = (math.radians(h2.lon_deg - h1.lon_deg) * n_radius * math.cos(lat), math.radians(h2.lat_deg - h1.lat_deg) * m_radius)
    r0 = (1.0, -4.0)

    async def scenario():
        client = Client(rig.router_port)
        client.record(KEYS.sensing(1))
        client.record(KEYS.sensing(2))
        ref_seq = 0

        def neighbour(k: int, j: int):
            s = client.latest(KEYS.sensing(k))
            return next((r for r in s.neighbours if r.id == j), None) if s else None

        deadline = time.monotonic() + 15.0
        while not (neighbour(1, 2) and (s := client.latest(KEYS.sensing(1))) and s.reference is not None):
            assert time.monotonic() < deadline, "agent 1 never sensed rover 2 and the reference"
            client.bus.put(KEYS.reference_state(), encode(ReferenceState(
                seq=ref_seq, t_s=0.0, step=-1, r0=r0, psi0=0.0, v0=0.0, v0_dot=0.0, omega0=0.0, omega0_dot=0.0,
                c0=(1.0, 0.0), c0_dot=(0.0, 0.0), c0_ddot=(0.0, 0.0), G0=(1.0, 0.0, 0.0, 1.0),
                G0_dot=(0.0,) * 4, G0_ddot=(0.0,) * 4, varpi0=0.0)))
            ref_seq += 1
            await asyncio.sleep(0.05)  # the reference's publishing cadence
        rel12, rel21 = neighbour(1, 2), await until(lambda: neighbour(2, 1), 5.0, "agent 2 senses rover 1")
        s1: Sensing = client.latest(KEYS.sensing(1))
        s2: Sensing = client.latest(KEYS.sensing(2))
        assert rel12.r_rel == pytest.approx(expected, abs=0.1)
        assert rel21.r_rel == pytest.approx((-expected[0], -expected[1]), abs=0.1)
        assert rel12.range_m == pytest.approx(math.hypot(*expected), abs=0.1)
        assert rel12.O_rel == 0.0 and rel21.O_rel == 0.0  # ENU-aligned frames
        # both heading north at home: ψ = π/2 in the math convention
        assert s1.psi == pytest.approx(math.pi / 2, abs=0.02) and s2.psi == pytest.approx(math.pi / 2, abs=0.02)
        # agent 1 is pinned (graph.pinned = [1, 3]): it senses the reference at r0 − p1; agent 2 does not
        assert s1.reference.r_rel == pytest.approx((r0[0] - h1.east_m, r0[1] - h1.north_m), abs=0.1)
        assert s2.reference is None
        client.bus.close()

    run(scenario())


@pytest.mark.processes
def test_invalid_commands_are_counted_and_never_change_the_setpoint(rig):
    gw = rig.rover(1, "--take-control", observe=True)
    gw.wait_event("controlling")
    obs = rig.observers[1]

    async def scenario():
        client = Client(rig.router_port)
        client.record(KEYS.proc_status("gateway-1"))
        cmd = Commander(client, 1, 0.4, 0.2).start()
        await until(lambda: (x := obs.latest("SP_SPD")) and x[1] == pytest.approx(0.4), 5.0, "the valid setpoint")
        t_bad = time.monotonic()
        key = KEYS.cmd(1)
        bad = 0
        for i in range(10):
            nan = Command(agent=1, seq=10_000 + i, t_s=1.0, step=-1, v_m_s=math.nan, omega_rad_s=0.0)
            wrong_sender = Command(agent=2, seq=20_000 + i, t_s=1.0, step=-1, v_m_s=0.9, omega_rad_s=-0.9)
            huge = Command(agent=1, seq=30_000 + i, t_s=1.0, step=-1, v_m_s=1e9, omega_rad_s=0.0)
            for payload in (encode(nan), encode(wrong_sender), encode(huge), os.urandom(40), b"\x93\x01\x02"):
                client.bus.put(key, payload)
                bad += 1
            await asyncio.sleep(0.03)  # interleave with the valid stream
        await until(lambda: (s := status_of(client, 1)) and s.counters.get("commands_rejected", 0) >= bad, 5.0,
                    f"{bad} rejects counted")
        await until(lambda: obs.series("SP_SPD") and obs.series("SP_SPD")[-1][0] > t_bad + 1.0, 5.0, "a second of setpoints")
        await cmd.stop()
        c = status_of(client, 1).counters
        assert c["reject_non_finite"] >= 10 and c["reject_sender"] >= 10 and c["reject_magnitude"] >= 10
        assert c["reject_decode"] >= 10
        assert c["commands_rejected"] == bad
        after = [v for t, v in obs.series("SP_SPD") if t >= t_bad]
        yaw = [v for t, v in obs.series("SP_YAWR") if t >= t_bad]
        assert after and all(v == pytest.approx(0.4) for v in after), after
        assert yaw and all(v == pytest.approx(-0.2) for v in yaw), yaw
        client.bus.close()

    run(scenario())


@pytest.mark.processes
def test_when_commands_stop_the_rover_is_stopped_within_stale_after(rig):
    stale_after_s = rig.table.stale_after_s
    margin_s = 0.3  # 20 Hz stream (50 ms) + the stand-in's 10 Hz debug report (100 ms) + scheduling
    gw = rig.rover(1, "--take-control", observe=True)
    gw.wait_event("controlling")
    obs = rig.observers[1]

    async def scenario():
        client = Client(rig.router_port)
        client.record(KEYS.proc_status("gateway-1"))
        cmd = Commander(client, 1, 0.6, 0.0).start()
        await until(lambda: (x := obs.latest("SP_SPD")) and x[1] == pytest.approx(0.6), 5.0, "driving")
        await cmd.stop()
        t_last = cmd.last_sent_s
        stopped = await until(lambda: next((t for t, v in obs.series("SP_SPD") if t > t_last and v == 0.0), None),
                              stale_after_s + 2.0, "a stop setpoint")
        delay = stopped - t_last
        print(f"\nlast command → stop setpoint seen at the vehicle: {delay * 1000:.0f} ms (stale_after_s {stale_after_s} s)")
        assert delay <= stale_after_s + margin_s
        # then the agent's silence is declared a lost link (agent_lost_after_s) and counted
        await until(lambda: (s := status_of(client, 1)) and s.counters.get("agent_lost", 0) >= 1, 5.0, "agent lost")
        # a new command resumes motion; the agent's liveliness token vanishing stops it at once
        agent_session = Bus(client_config(rig.router_port))  # the "agent process": its token lives with its session
        agent_session.declare_token(KEYS.alive(1))
        cmd2 = Commander(client, 1, 0.6, 0.0).start()
        await until(lambda: (x := obs.latest("SP_SPD")) and x[1] == pytest.approx(0.6) and x[0] > t_last + 1.0, 5.0, "driving again")
        agent_session.close()
        t_gone = time.monotonic()
        await until(lambda: (s := status_of(client, 1)) and s.counters.get("agent_token_lost", 0) >= 1, 5.0, "token lost")
        stopped = await until(lambda: next((t for t, v in obs.series("SP_SPD") if t > t_gone and v == 0.0), None),
                              3.0, "a stop after the token vanished")
        await until(lambda: (s := status_of(client, 1)) and s.counters.get("commands_while_agent_absent", 0) >= 5, 3.0,
                    "commands refused while the token is gone")
        still = [v for t, v in obs.series("SP_SPD") if t > stopped]
        await cmd2.stop()  # commands kept flowing: only the vanished token stopped the rover
        assert stopped - t_gone < 1.0
        assert still and all(v == 0.0 for v in still)
        client.bus.close()

    run(scenario())



# --- spoofed command streams (issue 14) ---------------------------------------------------------------------
GENUINE_BOOT = 0x5EED_0001  # the real agent process's boot id
SPOOF_S = 5.0  # the spoofer drove the rover at its bounds for 5 s
RECOVERY_LIMIT_S = 1.0
OBSERVER_PERIOD_S = 0.1  # the stand-in's debug report (10 Hz): when a setpoint is seen, at most this late


async def _spoof(spoofer: Client, real: Commander) -> tuple[float, float, int]:
    """Issue 14's command spoof on agent 1's key: one copy of the real agent's stream (same sender,
    same boot) with seq = 2⁶³ − 1, then SPOOF_S s at 50 Hz of v = 999 m/s, ω = −999 rad/s (valid
    messages, far beyond the vehicle's bounds) under the real stream's own boot, 40 ahead of its seq:
    inside the jump bound, so with security off they take the stream over while they last.
    Returns (start, end, messages sent), monotonic."""
    from swarm.transport.messages import MAX_SEQ

    def cmd(seq: int) -> bytes:
        return encode(Command(agent=1, seq=seq, t_s=1.0 + real.seq * real.period, step=-1, v_m_s=999.0, omega_rad_s=-999.0,
                              boot=real.boot))

    t_start = time.monotonic()
    spoofer.bus.put(KEYS.cmd(1), cmd(MAX_SEQ))
    sent, seq = 1, real.seq + 40
    while time.monotonic() - t_start < SPOOF_S:
        spoofer.bus.put(KEYS.cmd(1), cmd(seq))
        seq += 1
        sent += 1
        await asyncio.sleep(0.02)  # the spoofer's pace
    return t_start, time.monotonic(), sent


@pytest.mark.processes
def test_a_spoofed_burst_is_clipped_to_the_bounds_and_the_real_agent_is_back_within_a_second(rig):
    """Security off: a stranger's valid commands beyond the vehicle's limits reach the rover clipped to
    the gateway's effective bounds, never beyond; when the spoofer stops, the real agent's stream
    (which it had displaced) is accepted again within a second (before issue 14: never, until the
    agent restarted)."""
    gw = rig.rover(1, "--take-control", observe=True)
    gw.wait_event("controlling")
    bounds = gw.event("preflight")["effective_bounds"]
    obs = rig.observers[1]

    async def scenario():
        agent = rig.client()
        agent.record(KEYS.proc_status("gateway-1"))
        real = Commander(agent, 1, 0.4, 0.2, boot=GENUINE_BOOT).start()
        await until(lambda: (x := obs.latest("SP_SPD")) and x[1] == pytest.approx(0.4), 10.0, "the real agent's setpoint")
        before = (await until(lambda: status_of(agent, 1), 5.0, "the gateway's status")).counters
        spoofer = rig.client()
        t_start, t_stop, sent = await _spoof(spoofer, real)
        back = await until(lambda: next((t for t, v in obs.series("SP_SPD") if t > t_stop and v == pytest.approx(0.4)), None),
                           10.0, "the real agent's setpoint again")
        await until(lambda: obs.series("SP_SPD")[-1][0] > back + 2.0, 5.0, "two seconds more of setpoints")
        await until(lambda: (s := status_of(agent, 1)) and s.t_s > 0 and s.counters.get("commands_received", 0)
                    >= before.get("commands_received", 0) + sent, 5.0, "a status after the spoof")
        await real.stop()
        c = status_of(agent, 1).counters
        during = [(t, v) for t, v in obs.series("SP_SPD") if t_start + OBSERVER_PERIOD_S < t <= t_stop]
        yaw = [v for t, v in obs.series("SP_YAWR") if t_start + OBSERVER_PERIOD_S < t <= t_stop]
        print(f"\nspoof: {sent} commands over {t_stop - t_start:.1f} s; the real agent's setpoint back {1e3 * (back - t_stop):.0f} ms "
              f"after the spoofer stopped; commands clipped {c['commands_clipped'] - before.get('commands_clipped', 0)}")
        # clipped to the bounds at the vehicle, never beyond; and the spoof did drive it there
        assert during and all(v <= bounds["v_max_m_s"] + 1e-6 for _, v in during), during
        assert yaw and all(abs(v) <= max(-bounds["omega_min_rad_s"], bounds["omega_max_rad_s"]) + 1e-6 for v in yaw), yaw
        assert sum(v == pytest.approx(bounds["v_max_m_s"]) for _, v in during) >= 0.8 * len(during)
        assert c["commands_clipped"] - before.get("commands_clipped", 0) >= sent - 2
        assert c["reject_seq"] >= 1  # the forged 2⁶³ − 1 at least
        # the real agent's stream is back within a second (seen within the observer's period), and stays
        assert back - t_stop <= RECOVERY_LIMIT_S + OBSERVER_PERIOD_S
        after = [v for t, v in obs.series("SP_SPD") if t >= back]
        assert after and all(v == pytest.approx(0.4) for v in after), after
        agent.bus.close()
        spoofer.bus.close()

    run(scenario())


@pytest.mark.processes
def test_with_security_on_a_spoofers_commands_never_reach_the_gateway(tmp_path):
    """The same spoof through a secured router (mutual TLS, generated ACL) by a member that may not put
    on agent/1/cmd (rover 2's key): nothing is delivered; the vehicle holds the real agent's setpoint
    throughout, the gateway receives, and rejects, nothing but the real agent's commands."""
    from swarm.security.acl import swarm_identities
    from swarm.security.keys import KeyDir

    kd = KeyDir.init(tmp_path / "keys", KEYS.name)
    kd.ensure(swarm_identities(KEYS.name, 5, gateways=True))
    secured = Rig(tmp_path, keys=kd)
    try:
        gw = secured.rover(1, "--take-control", observe=True)
        gw.wait_event("controlling")
        obs = secured.observers[1]

        async def scenario():
            agent = secured.client("agent-1")
            watcher = secured.client("recorder")
            watcher.record(KEYS.proc_status("gateway-1"))
            watcher.record(KEYS.cmd(1))
            real = Commander(agent, 1, 0.4, 0.2, boot=GENUINE_BOOT).start()
            await until(lambda: (x := obs.latest("SP_SPD")) and x[1] == pytest.approx(0.4), 10.0, "the real agent's setpoint")
            spoofer = secured.client("agent-2")
            t_start, t_stop, sent = await _spoof(spoofer, real)
            await until(lambda: (s := status_of(watcher, 1)) and s.counters.get("commands_received", 0) > 0
                        and watcher.got[KEYS.proc_status("gateway-1")][-1][0] > t_stop + 1.0, 5.0, "a status after the spoof")
            await real.stop()
            c = status_of(watcher, 1).counters
            setpoints = [v for t, v in obs.series("SP_SPD") if t > t_start]
            assert setpoints and all(v == pytest.approx(0.4) for v in setpoints), setpoints
            assert c["commands_rejected"] == 0 and c["commands_clipped"] == 0, c
            assert c["commands_received"] == c["commands_forwarded"] <= real.seq, c  # the real agent's, only
            assert all(m.v_m_s == 0.4 for _, m in watcher.got[KEYS.cmd(1)])  # nor did any other member see the spoof
            print(f"\nsecured: {sent} spoofed commands, none delivered; the gateway received {c['commands_received']} "
                  f"(the real agent sent {real.seq})")
            for client in (agent, watcher, spoofer):
                client.bus.close()

        run(scenario())
    finally:
        codes = secured.close()
    assert all(c == 0 for c in codes.values()), f"gateway exit codes {codes}"


def test_the_epoch_line_on_stdin_is_parsed_never_evaluated():
    """``swarm gateway mavlink --epoch-stdin``: one JSON line ``{"epoch": UNIX_S}`` (issue 12, item 7)."""
    from gateways.mavlink.process import parse_epoch_line

    now = 1.8e9
    assert parse_epoch_line('{"epoch": 1800000012.5}\n', now) == 1800000012.5
    for bad in ('{"epoch": "1800000000"}', '{"epoch": NaN}', '{"epoch": true}', "1800000000", '{"t": 1}', "__import__('os')",
                '{"epoch": 1.0}'):
        with pytest.raises(ValueError):
            parse_epoch_line(bad, now)


def close_pair_config(tmp_path: Path) -> Path:
    """rovers5 with rover 2's home 2.5 m east of rover 1's and a fixed switching graph in which 1 and 2
    are not neighbours (everyone else is): bodies that do not talk."""
    text = CONFIG.read_text()
    graph = text[text.index("\n[graph]"):text.index("\n[initial]")]
    text = text.replace(graph, '\n[graph]\nkind = "switching"\ngraphs = [[[0, 3, 4, 5], [3, 4, 5], [1, 2, 4, 5], [1, 2, 3, 5], [1, 2, 3, 4]]]\n')
    text = text.replace("[5.0, -13.0], [-5.0, -13.0]", "[2.5, 2.0], [-5.0, -13.0]")  # initial.positions of rover 2
    text = text.replace("id = 2\nsysid = 2\neast_m = 5.0\nnorth_m = -13.0", "id = 2\nsysid = 2\neast_m = 2.5\nnorth_m = 2.0")
    text = text.replace("\n[safety]", "\n[safety]\nrange_m = 5.0", 1)
    path = tmp_path / "close_pair.toml"
    path.write_text(text)
    sc = load_scenario(path)  # the edits took
    assert sc.graph.kind == "switching" and sc.initial.positions[1] == [2.5, 2.0] and sc.safety.range_m == 5.0
    assert next(r for r in sc.gateway["rovers"] if r["id"] == 2)["east_m"] == 2.5
    return path


@pytest.mark.processes
def test_sensing_safety_lists_every_rover_in_range_whatever_the_graph(tmp_path):
    """Two stand-in rovers 2.5 m apart that are not neighbours in the communication graph: each one's
    Sensing leaves the other out of ``neighbours`` (the schedule) and lists it in ``safety`` (the
    collision filter's range), at the geodetic difference, with its heading in the agent's frame."""
    rig = Rig(tmp_path, config=close_pair_config(tmp_path))
    try:
        g1, g2 = rig.rover(1), rig.rover(2)
        g1.wait_event("preflight")
        g2.wait_event("preflight")

        async def scenario():
            client = Client(rig.router_port)
            for k in (1, 2):
                client.record(KEYS.sensing(k))

            def body(k: int, j: int):
                m = client.latest(KEYS.sensing(k))
                return next((r for r in m.safety if r.id == j), None) if m else None

            b12 = await until(lambda: body(1, 2), 15.0, "agent 1 senses rover 2's body")
            b21 = await until(lambda: body(2, 1), 5.0, "agent 2 senses rover 1's body")
            s1, s2 = client.latest(KEYS.sensing(1)), client.latest(KEYS.sensing(2))
            assert s1.v == 3 and s2.v == 3
            assert all(r.id != 2 for r in s1.neighbours) and all(r.id != 1 for r in s2.neighbours)  # not scheduled
            assert b12.r_rel == pytest.approx((2.5, 0.0), abs=0.1) and b21.r_rel == pytest.approx((-2.5, 0.0), abs=0.1)
            assert b12.range_m == pytest.approx(2.5, abs=0.1)
            # both head north (ψ = π/2), ENU-aligned frames (O = 0): the other's heading in own frame
            assert b12.psi_rel_rad == pytest.approx(math.pi / 2, abs=0.02) and b21.psi_rel_rad == pytest.approx(math.pi / 2, abs=0.02)
            client.bus.close()

        run(scenario())
    finally:
        codes = rig.close()
    assert all(c == 0 for c in codes.values()), f"gateway exit codes {codes}"
