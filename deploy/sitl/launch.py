#!/usr/bin/env python3
"""Bring up N rovers (ArduPilot SITL or the MAVLink stand-in), their gateways, the agents and the reference.

```
swarm sitl up --config configs/rovers5.toml --standin [--count N] [--run-dir DIR] [--duration S]
swarm sitl up --config configs/rovers5.toml --ardurover ~/ardupilot/build/sitl/bin/ardurover [--sitl-preload SHIM.so]
swarm sitl down --run-dir DIR
python deploy/sitl/launch.py up …        # the same without the `swarm` entry point
```

Order (each step waits on a condition with a deadline, never a fixed sleep):

1. a Zenoh router on ``tcp/127.0.0.1:<port>`` (a child process: ``launch.py router``; no zenohd is
   needed, a Python session in ``mode: "router"`` serves);
2. N vehicles: rover i (agent k = i + 1, ``[[gateway.rovers]]`` entry k) at its home from the config,
   with the launcher's own defaults file for the model (``deploy/sitl/rover-skid.parm``) unless
   ``--defaults`` names others:
   - SITL: ``ardurover --model rover-skid --speedup 1 -I i --home LAT,LON,ALT,HDG --sysid S -w
     --defaults FILES`` in its own directory ``run/sitl-i`` (eeprom.bin, logs), TCP 5760 + 10·i,
     under ``LD_PRELOAD=--sitl-preload`` if given; a SITL listening beyond loopback is warned about;
   - stand-in: ``python -m gateways.mavlink.standin --tcp 127.0.0.1:BASE+10·i --sysid S --home=…
     --defaults FILES``;
3. N gateways ``swarm gateway mavlink --id k --take-control --epoch-stdin`` (preflight, GUIDED, arm);
   the launcher waits until every gateway printed ``{"event": "controlling"}``. A refusal stops the
   launch with the gateway's error, which carries ArduPilot's own reasons ("Arm: …", "PreArm: …");
4. the recorder (:class:`swarm.proc.launcher.BackgroundRecorder`) subscribes; the epoch t = 0 is
   chosen ``--lead`` s ahead and written to every gateway's stdin (``{"epoch": UNIX_S}``; a gateway
   publishes no Pose or Sensing before it has one, so every t_s on the bus is swarm time); once each
   gateway printed ``{"event": "epoch"}``, the reference (``swarm reference --clock realtime``) and N
   agents (``swarm agent --clock realtime``) start, all with ``--epoch`` and ``--parent-pid``; "up"
   is announced once their liveliness tokens (``alive/agent/<k>``, 0 = the reference) are all declared.

Stop: when swarm time reaches ``--duration`` (default the scenario's ``duration_s``), on SIGINT /
SIGTERM, on ``swarm sitl down``, or when any child exits. Children are stopped by PID in reverse
order (agents and reference, gateways — which send stops and set HOLD —, then the recorder drains,
vehicles, router): SIGTERM, then SIGKILL after a grace period. Every child also gets SIGTERM if the
launcher dies (PR_SET_PDEATHSIG), and the agents and the reference watch ``--parent-pid``.

Run directory: ``swarm run``'s (docs/results.md: ``config.toml``, ``config.resolved.json``,
``trajectories.npz`` from the vehicles' poses on a ``record_dt_s`` grid of swarm time,
``summary.json`` with ``messages.gateways``, the plots, ``run.mcap``), plus ``pids.json`` (updated as
children start: name, pid, argv), ``logs/<name>.log`` (stdout + stderr of each child) and
``launch.json`` (exit codes and events at the end). Exit status: 0, 1 (the launch or a child failed),
3 (diverged), 2 (bad input).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from swarm.errors import ConfigError  # noqa: E402

STOP_GRACE_S = 8.0
SITL_BASE_PORT = 5760
STANDIN_READY_TIMEOUT_S = 30.0
SITL_READY_TIMEOUT_S = 180.0  # SITL's EKF uses GPS after ~40 s
ROUTER_READY_TIMEOUT_S = 15.0
POLL_S = 0.1


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def port_open(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


DEFAULT_PARAMS = {"rover-skid": Path(__file__).resolve().parent / "rover-skid.parm"}
"""The project's own ``--defaults`` file per SITL ``--model`` (written for it: see the file)."""


def default_params_file(model: str) -> Path:
    """The defaults file the launcher brings for ``model`` (ConfigError if it brings none)."""
    path = DEFAULT_PARAMS.get(model)
    if path is None:
        raise ConfigError(f"no defaults file for SITL model {model!r} here ({', '.join(sorted(DEFAULT_PARAMS))}): "
                          "give --defaults", "--model")
    return path


def sitl_argv(ardurover: Path, *, model: str, index: int, home: str, sysid: int, defaults: list[str],
              speedup: float = 1.0) -> list[str]:
    """``ardurover`` for SITL instance ``index`` (TCP 5760 + 10·index): its home, MAVLink system id and
    defaults files; ``-w`` wipes stored parameters so the defaults apply at every start."""
    argv = [str(ardurover), "--model", model, "--speedup", f"{speedup:g}", "-I", str(index), "--home", home,
            "--sysid", str(sysid), "-w"]
    if defaults:
        argv += ["--defaults", ",".join(defaults)]
    return argv


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    with contextlib.suppress(OSError):
        for fd in os.listdir(f"/proc/{pid}/fd"):
            with contextlib.suppress(OSError):
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
    return inodes


def listening_beyond_loopback(pid: int) -> list[str]:
    """The TCP listeners and bound UDP sockets of process ``pid`` that are not on loopback
    (``["tcp 0.0.0.0:5760", …]``), from /proc (Linux); [] when every one is on 127.0.0.0/8 or ::1."""
    inodes = _socket_inodes(pid)
    wide = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) < 10 or cols[9] not in inodes or (proto.startswith("tcp") and cols[3] != "0A"):
                continue
            addr_hex, port_hex = cols[1].split(":")
            if proto.endswith("6"):
                loopback = addr_hex == "0" * 24 + "01000000"
                shown = "[::1]" if loopback else f"[{addr_hex}]"
            else:
                octets = [int(addr_hex[i:i + 2], 16) for i in (6, 4, 2, 0)]
                loopback = octets[0] == 127
                shown = ".".join(map(str, octets))
            if not loopback:
                wide.append(f"{proto} {shown}:{int(port_hex, 16)}")
    return wide


def _child_preexec() -> None:
    from swarm.proc.common import die_with_parent

    die_with_parent()


@dataclass
class Child:
    name: str
    group: str  # "control" (agents, reference), "gateway", "vehicle", "router"
    argv: list[str]
    process: subprocess.Popen
    log_path: Path
    cwd: Path

    @property
    def pid(self) -> int:
        return self.process.pid

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""


@dataclass
class Launch:
    """One ``up``: the children, the run directory, and why it stopped."""

    run_dir: Path
    children: list[Child] = field(default_factory=list)
    events: list[str] = field(default_factory=list)
    stop_requested: threading.Event = field(default_factory=threading.Event)
    stop_reason: str = ""

    def spawn(self, name: str, group: str, argv: list[str], *, cwd: Path | None = None, stdin_pipe: bool = False,
              env: dict[str, str] | None = None) -> Child:
        log_path = self.run_dir / "logs" / f"{name}.log"
        env = dict(os.environ, PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   PYTHONUNBUFFERED="1", **(env or {}))
        cwd = cwd or REPO_ROOT
        cwd.mkdir(parents=True, exist_ok=True)
        with log_path.open("ab") as log_file:
            process = subprocess.Popen(argv, cwd=cwd, env=env, stdin=subprocess.PIPE if stdin_pipe else subprocess.DEVNULL,
                                       stdout=log_file, stderr=subprocess.STDOUT, preexec_fn=_child_preexec)
        child = Child(name, group, argv, process, log_path, cwd)
        self.children.append(child)
        self.write_pids()
        return child

    def write_pids(self) -> None:
        doc = {"launcher": os.getpid(), "children": [
            {"name": c.name, "group": c.group, "pid": c.pid, "argv": c.argv} for c in self.children]}
        tmp = self.run_dir / "pids.json.tmp"
        tmp.write_text(json.dumps(doc, indent=2))
        tmp.replace(self.run_dir / "pids.json")

    def request_stop(self, reason: str) -> None:
        if not self.stop_requested.is_set():
            self.stop_reason = reason
            self.stop_requested.set()

    def first_exited(self) -> Child | None:
        return next((c for c in self.children if c.process.poll() is not None), None)

    def wait_for(self, what: str, predicate, timeout_s: float) -> None:
        """Poll ``predicate`` until true; ConfigError-free RuntimeError on timeout, stop or a child's exit."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            dead = self.first_exited()
            if dead is not None:
                why = _error_event(dead)
                raise LaunchError(f"{dead.name} exited ({dead.process.returncode}) while waiting for {what}"
                                  + (f": {why}" if why else "") + "\n" + _tail(dead.log_text()))
            if self.stop_requested.is_set():
                raise LaunchError(f"stopped ({self.stop_reason}) while waiting for {what}")
            if time.monotonic() >= deadline:
                raise LaunchError(f"timed out after {timeout_s:g} s waiting for {what}")
            self.stop_requested.wait(POLL_S)

    def stop_all(self, after: dict | None = None) -> dict[str, int | None]:
        """Stop every child by PID, group by group (reverse start order): SIGTERM, then SIGKILL.
        ``after``: group → a callable run once that group has stopped (the recorder after the gateways)."""
        for group in ("control", "gateway", "vehicle", "router"):
            members = [c for c in self.children if c.group == group and c.process.poll() is None]
            for c in members:
                with contextlib.suppress(ProcessLookupError):
                    c.process.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + STOP_GRACE_S
            for c in members:
                try:
                    c.process.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.events.append(f"{c.name} (pid {c.pid}) ignored SIGTERM for {STOP_GRACE_S:g} s: SIGKILL")
                    c.process.kill()
                    c.process.wait()
            if after and group in after:
                after[group]()
        return {c.name: c.process.returncode for c in self.children}


class LaunchError(RuntimeError):
    """The launch could not complete (a child died, a deadline passed, or a stop was requested)."""


def _tail(text: str, lines: int = 15) -> str:
    return "\n".join(text.splitlines()[-lines:])


@contextlib.contextmanager
def _liveliness(router_port: int, tls=None):
    """A short-lived Zenoh client of the router (``tls``: the recorder's files of a secured run);
    yields ``present(name)`` → the agent ids whose ``alive/agent/<k>`` tokens are declared now
    (0 = the reference)."""
    from swarm.transport.keys import Kind, SwarmKeys
    from swarm.transport.session import client_config, open_session

    with open_session(client_config(router_port, tls=tls)) as session:
        def present(name: str) -> set[int]:
            keys = SwarmKeys(name)
            ids = set()
            for reply in session.liveliness().get(keys.all_alive(), timeout=1.0):
                with contextlib.suppress(Exception):
                    parsed = keys.parse(str(reply.ok.key_expr))
                    if parsed.kind is Kind.ALIVE and parsed.agent is not None:
                        ids.add(parsed.agent)
            return ids

        yield present


def _gateway_event(child: Child, name: str) -> bool:
    return any(line.startswith("{") and f'"event": "{name}"' in line for line in child.log_text().splitlines())


def _error_event(child: Child) -> str | None:
    """The detail of a child's ``{"event": "error", "detail": …}`` line (a gateway's GatewayError:
    a refused arm or mode change with ArduPilot's own reasons), or None."""
    for line in reversed(child.log_text().splitlines()):
        if line.startswith("{") and '"event": "error"' in line:
            with contextlib.suppress(ValueError, AttributeError):
                return str(json.loads(line).get("detail"))
    return None


# --- the plan ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Vehicle:
    k: int
    index: int
    sysid: int
    home: str  # LAT,LON,ALT,HDG
    port: int


def plan_vehicles(config: Path, count: int | None, base_port: int, sitl: bool) -> tuple[list[Vehicle], object]:
    from gateways.mavlink.bridge import home_of, parse_gateway_table, parse_runtime_table
    from swarm.config import load_scenario

    sc = load_scenario(config)
    n = len(sc.pattern.d_star)
    table = parse_gateway_table(dict(sc.gateway), n)
    runtime = parse_runtime_table(dict(sc.runtime))
    rovers = sorted(table.rovers, key=lambda r: r.id)
    if not rovers:
        raise ConfigError("no [[gateway.rovers]] entries: nothing to launch", "$.gateway.rovers")
    if count is None:
        count = len(rovers)
    if not 1 <= count <= len(rovers):
        raise ConfigError(f"--count must be in 1..{len(rovers)} (the [[gateway.rovers]] entries), got {count}", "--count")
    if not (base_port == 0 or 1 <= base_port <= 65535 - 10 * count):
        raise ConfigError(f"--base-port {base_port} leaves no room for {count} vehicles (0: free ports)", "--base-port")
    port0 = SITL_BASE_PORT if sitl else base_port
    ports = [free_port() if port0 == 0 else port0 + 10 * i for i in range(count)]
    vehicles = [Vehicle(r.id, i, r.sysid, home_of(table, r).sitl_home(), ports[i]) for i, r in enumerate(rovers[:count])]
    return vehicles, (sc, runtime)


def _secure(args: argparse.Namespace, runtime, config: Path, run_dir: Path, name: str, n_agents: int):
    """With security on (``--keys`` or [runtime.security]): the key directory (the given one, with
    what is missing issued where its CA key is, or a fresh CA in ``RUN/keys``) and the recorder's
    files for the launcher's own liveliness client; (None, None) otherwise."""
    from swarm.security.acl import swarm_identities
    from swarm.security.identity import Role, make_identity
    from swarm.security.keys import KeyDir
    from swarm.security.settings import parse_security, run_keys

    table = parse_security({"security": runtime.security or {}}, config.parent)
    if not (table.enabled or args.keys):
        return None, None
    path = args.keys or table.keys
    if path is None:
        kd = run_keys(run_dir / "keys", name, n_agents, gateways=True)
    else:
        kd = KeyDir(path)
        kd.ensure(swarm_identities(name, n_agents, gateways=True, operators=["cli"]))
    return str(kd.path.resolve()), kd.tls_files(kd.current(make_identity(Role.RECORDER, name)))


def _parse_defaults(args: argparse.Namespace) -> list[str]:
    """The ``--defaults`` files (ConfigError naming the option), or the launcher's own for ``--model``."""
    if not args.defaults:
        return [str(default_params_file(args.model))]
    files = []
    for item in args.defaults.split(","):
        path = Path(os.path.expanduser(item.strip()))
        if not path.is_file():
            raise ConfigError(f"no such parameter file {path}", "--defaults")
        files.append(str(path.resolve()))
    return files


def up(args: argparse.Namespace) -> int:
    from swarm.proc.common import load, swarm_name

    config = Path(args.config).resolve()
    if not config.is_file():
        raise ConfigError(f"no such file {config}", "--config")
    sitl = not args.standin
    if sitl:
        ardurover = Path(os.path.expanduser(args.ardurover))
        if not (ardurover.is_file() and os.access(ardurover, os.X_OK)):
            raise ConfigError(f"{ardurover} is not an executable ardurover binary", "--ardurover")
        if args.base_port != SITL_BASE_PORT:
            raise ConfigError("SITL instance i always listens on 5760 + 10·i; --base-port is for --standin", "--base-port")
    defaults = _parse_defaults(args)
    preload = {}
    if args.sitl_preload:
        shim = Path(os.path.expanduser(args.sitl_preload)).resolve()
        if not shim.is_file():
            raise ConfigError(f"no such library {shim}", "--sitl-preload")
        preload = {"LD_PRELOAD": str(shim)}
    vehicles, (sc, runtime) = plan_vehicles(config, args.count, args.base_port, sitl)
    if args.router_port and not 0 < args.router_port <= 65535:
        raise ConfigError(f"port {args.router_port} must be in 1..65535", "--router-port")
    if args.live is not None:
        from swarm.record.live import parse_live

        parse_live(args.live)  # a bad --live is refused before anything starts (ConfigError naming it)
    loaded = load(str(config))  # the scenario as `swarm sim` builds it: the record is analysed against it
    duration = args.duration if args.duration is not None else float(sc.duration_s)
    n_agents = len(sc.pattern.d_star)
    ready_timeout = args.ready_timeout or (SITL_READY_TIMEOUT_S if sitl else STANDIN_READY_TIMEOUT_S)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = Path(args.run_dir) if args.run_dir else REPO_ROOT / "runs" / f"sitl-{sc.scenario}-{stamp}"
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(config, run_dir / "config.toml")
    launch = Launch(run_dir)
    launch.write_pids()

    def on_signal(signum: int, _frame: object) -> None:
        launch.request_stop(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    py = sys.executable
    router_port = args.router_port or free_port()
    name = runtime.name or swarm_name(sc)
    keys_dir, recorder_tls = _secure(args, runtime, config, run_dir, name, n_agents)
    router = f"{'tls' if keys_dir else 'tcp'}/127.0.0.1:{router_port}"
    secured = ["--keys", keys_dir] if keys_dir else []
    rate_hz = args.rate_hz or runtime.rate_hz
    started_at = time.time()
    status = 0
    failure = None
    t_control = None
    epoch = None
    recorder = None
    recorded = None
    try:
        launch.spawn("router", "router", [py, str(Path(__file__).resolve()), "router", "--listen", router, "--name", name,
                                          *secured])
        launch.wait_for(f"the Zenoh router on {router}", lambda: port_open(router_port), ROUTER_READY_TIMEOUT_S)
        (run_dir / "router.txt").write_text(router + "\n")  # for `swarm reshape --run-dir` and observers
        (run_dir / "swarm_name.txt").write_text(name + "\n")
        for v in vehicles:
            if sitl:
                argv = sitl_argv(ardurover, model=args.model, index=v.index, home=v.home, sysid=v.sysid, defaults=defaults,
                                 speedup=args.speedup)
                launch.spawn(f"sitl-{v.k}", "vehicle", argv, cwd=run_dir / f"sitl-{v.index}", env=preload)
            else:
                launch.spawn(f"standin-{v.k}", "vehicle", [py, "-m", "gateways.mavlink.standin", "--tcp", f"127.0.0.1:{v.port}",
                                                           "--sysid", str(v.sysid), f"--home={v.home}", "--defaults",
                                                           ",".join(defaults), *args.standin_arg])
        for v in vehicles:
            launch.wait_for(f"vehicle {v.k} on TCP {v.port}", lambda v=v: port_open(v.port), ready_timeout)
        if sitl:
            for child in launch.children:
                wide = listening_beyond_loopback(child.pid) if child.group == "vehicle" else []
                if wide:
                    note = (f"warning: {child.name} listens beyond loopback ({', '.join(wide)}): run it in a network "
                            "namespace or with --sitl-preload LIB (a shim that binds 127.0.0.1)")
                    launch.events.append(note)
                    print(note, file=sys.stderr, flush=True)
        gateways = []
        for v in vehicles:
            argv = [py, "-m", "swarm", "gateway", "mavlink", "--id", str(v.k), "--config", str(config),
                    "--connect", f"tcp:127.0.0.1:{v.port}", "--router", router, "--take-control", "--name", name,
                    "--epoch-stdin", *secured]
            if args.limits:
                argv += ["--limits", args.limits]
            gateways.append(launch.spawn(f"gateway-{v.k}", "gateway", argv, stdin_pipe=True))
        from swarm.agent.runtime import pick_engine, warm_compiled_tick

        if pick_engine(loaded.setup.params, "auto") == "compiled":  # while the vehicles start: the agents then load it
            warm_compiled_tick(loaded.setup.params, loaded.setup.dt)
        launch.wait_for("every gateway to take control",
                        lambda: all(_gateway_event(g, "controlling") for g in gateways), ready_timeout)
        t_control = time.monotonic()
        # the recorder listens before anything carries swarm time
        from swarm.proc.launcher import BackgroundRecorder
        from swarm.transport.keys import SwarmKeys
        from swarm.transport.session import client_config

        recorder = BackgroundRecorder(loaded, SwarmKeys(name), client_config(router_port, tls=recorder_tls), pose_grid_s=loaded.setup.record_dt)
        recorder.start()
        # t = 0 a little ahead, so the reference does not run away while the agents start (it holds
        # r0(0) until the epoch); every gateway gets it on stdin (no Pose/Sensing before it) and says so
        epoch = time.time() + args.lead
        recorder.recorder.epoch = epoch  # when the reshapes it sees arrived, in swarm time
        if args.live is not None:  # the same channels as run.mcap, served to Foxglove while the rovers drive
            from swarm.record.live import LiveView, parse_live

            view = LiveView(loaded, "realtime", epoch, *parse_live(args.live))
            (run_dir / "live.txt").write_text(view.url + "\n")
            launch.events.append(f"live view for Foxglove on {view.url}")
            print(f"live view for Foxglove on {view.url}", file=sys.stderr, flush=True)
            recorder.view = view
        launch.events.append(f"all {len(gateways)} gateways in control after {time.time() - started_at:.1f} s; "
                             f"epoch {epoch:.3f} (+{args.lead:g} s)")
        line = (json.dumps({"epoch": epoch}) + "\n").encode()
        for g in gateways:
            assert g.process.stdin is not None
            g.process.stdin.write(line)
            g.process.stdin.flush()
        launch.wait_for("every gateway to take the epoch", lambda: all(_gateway_event(g, "epoch") for g in gateways),
                        ROUTER_READY_TIMEOUT_S)
        common = ["--config", str(config), "--router", router, "--clock", "realtime", "--epoch", f"{epoch:.6f}",
                  "--parent-pid", str(os.getpid()), "--name", name, *secured]
        launch.spawn("reference", "control", [py, "-m", "swarm", "reference", *common])
        for v in vehicles:
            launch.spawn(f"agent-{v.k}", "control", [py, "-m", "swarm", "agent", "--id", str(v.k), *common,
                                                      "--rate-hz", f"{rate_hz:g}"])
        wanted = {0, *(v.k for v in vehicles)}
        with _liveliness(router_port, recorder_tls) as present:
            launch.wait_for(f"the reference and agents {sorted(wanted - {0})} to be alive (liveliness)",
                            lambda: wanted <= present(name), ready_timeout)
        late = time.time() - epoch
        if late > 0:
            launch.events.append(f"the agents were alive {late:.1f} s after the epoch (raise --lead)")
        else:
            launch.stop_requested.wait(-late)  # hold "up" until t = 0 (or a stop request)
        if len(vehicles) < n_agents:
            launch.events.append(f"only agents 1..{len(vehicles)} of {n_agents} run (--count)")
        print(json.dumps({"event": "up", "run_dir": str(run_dir), "router": router, "epoch": epoch,
                          "pids": {c.name: c.pid for c in launch.children}}), flush=True)
        deadline = time.monotonic() + (epoch + duration - time.time())  # swarm time t = duration
        while not launch.stop_requested.is_set():
            dead = launch.first_exited()
            if dead is not None:
                failure = f"{dead.name} exited with {dead.process.returncode} (logs/{dead.name}.log)"
                launch.request_stop(failure)
                status = 1
                break
            if time.monotonic() >= deadline:
                recorder.recorder.t_end_s = duration  # the record ends at t = duration, as `swarm sim`'s does
                launch.request_stop(f"duration {duration:g} s reached")
                break
            launch.stop_requested.wait(POLL_S)
    except LaunchError as exc:
        failure = f"launch failed: {exc}"
        launch.events.append(failure)
        print(f"error: {exc}", file=sys.stderr)
        status = 1
    finally:
        def stop_recorder() -> None:
            nonlocal recorded
            if recorder is not None:
                recorded = recorder.stop()
                if recorder.view is not None:
                    recorder.view.close()

        codes = launch.stop_all(after={"gateway": stop_recorder})
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        summary = {
            "run_dir": str(run_dir),
            "vehicles": "sitl" if sitl else "standin",
            "count": len(vehicles),
            "router": router,
            "defaults": defaults,
            "epoch": epoch,
            "stop_reason": launch.stop_reason,
            "controlled_s": None if t_control is None else time.monotonic() - t_control,
            "events": launch.events,
            "exit_codes": codes,
            "pids": {c.name: c.pid for c in launch.children},
        }
        (run_dir / "launch.json").write_text(json.dumps(summary, indent=2))
        result = _write_record(run_dir, loaded, recorded, recorder, epoch, failure, summary, sitl)
        if args.json:
            print(json.dumps({"event": "down", **summary, "summary": result}, default=str), flush=True)
        else:
            from swarm.cli.common import print_summary

            print_summary(result, run_dir)
            print(f"stopped ({launch.stop_reason or 'error'}); run directory {run_dir}", flush=True)
    if status == 0 and result.get("diverged"):
        return 3
    return status


def _write_record(run_dir: Path, loaded, recorded, recorder, epoch: float | None, failure: str | None, launch_summary: dict,
                  sitl: bool) -> dict:
    """The run directory of ``swarm run`` (docs/results.md) from what the recorder gathered; a launch
    that never reached the epoch leaves summary.json with ``failure`` saying why."""
    from swarm.proc.launcher import write_failure, write_recorded_run

    wall = 0.0 if epoch is None else max(0.0, time.time() - epoch)
    extra = {
        "failure": failure,
        "process_run": {
            "clock": "realtime",
            "vehicles": "sitl" if sitl else "standin",
            "router": launch_summary["router"],
            "interrupted": launch_summary["stop_reason"] in ("SIGINT", "SIGTERM"),
            "wall_time_s": wall,
            "sim_seconds_per_wall_second": None,
            "events": launch_summary["events"],
            "liveliness": recorded.alive_events if recorded is not None else [],
            "exit_codes": launch_summary["exit_codes"],
            "defaults": launch_summary["defaults"],
        },
    }
    from swarm.errors import SwarmError

    if recorded is None or epoch is None:
        return write_failure(run_dir, loaded, SwarmError("nothing was recorded (the launch did not reach t = 0)"), extra)
    if launch_summary["count"] < recorded.N:
        extra["messages"] = recorded.message_stats(wall, recorder.dropped)
        return write_failure(run_dir, loaded, SwarmError(f"only agents 1..{launch_summary['count']} of {recorded.N} ran (--count): "
                                                         "the formation is not recorded"), extra)
    extra["messages"] = recorded.message_stats(wall, recorder.dropped)
    return write_recorded_run(run_dir, loaded, recorded, "realtime", False, wall, extra, [], epoch=epoch, source="sitl")


def down(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir)
    pids_file = run_dir / "pids.json"
    if not pids_file.is_file():
        raise ConfigError(f"{pids_file} not found: not a `swarm sitl up` run directory", "--run-dir")
    doc = json.loads(pids_file.read_text())
    launcher = int(doc["launcher"])
    if not _alive_as(launcher, "launch"):
        print(f"launcher {launcher} is not running", file=sys.stderr)
    else:
        os.kill(launcher, signal.SIGTERM)
        deadline = time.monotonic() + 4 * STOP_GRACE_S + 5.0
        while _alive_as(launcher, "launch") and time.monotonic() < deadline:
            time.sleep(POLL_S)  # waiting for another process's exit: no handle to wait on
    left = []
    for c in doc["children"]:
        if _alive_as(int(c["pid"]), Path(c["argv"][0]).name):
            os.kill(int(c["pid"]), signal.SIGKILL)
            left.append(c["name"])
    if left:
        print(f"killed leftover children: {', '.join(left)}", file=sys.stderr)
    return 0


def _alive_as(pid: int, needle: str) -> bool:
    """True if ``pid`` runs and its command line mentions ``needle`` (guards against PID reuse)."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return False
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        if stat.rsplit(")", 1)[1].split()[0] == "Z":
            return False
    except (OSError, IndexError):
        pass
    return needle in cmdline


# --- the router child ---------------------------------------------------------------------------------------
def router(args: argparse.Namespace) -> int:
    """A Zenoh session in router mode listening on ``--listen`` until SIGINT/SIGTERM (with ``--keys``:
    mutual TLS and the access control of the key directory)."""
    from swarm.proc.common import router_endpoint
    from swarm.proc.sessions import router_session_config
    from swarm.transport.session import open_session

    host, port = router_endpoint(args.listen)
    conf, _ = router_session_config(args.name, port, host=host, keys=args.keys)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with open_session(conf):
        print(json.dumps({"event": "router", "listen": args.listen}), flush=True)
        stop.wait()
    return 0


def run_from_args(args: argparse.Namespace) -> int:
    """Entry of ``swarm sitl up|down`` (swarm/cli/sitl.py) and of this script."""
    command = getattr(args, "sitl_command", None)
    if command == "up":
        return up(args)
    if command == "down":
        return down(args)
    if command == "router":
        return router(args)
    raise ConfigError(f"unknown sitl command {command!r}", "sitl")


def main(argv: list[str] | None = None) -> int:
    from swarm.cli import gateway, sitl

    ap = argparse.ArgumentParser(prog="deploy/sitl/launch.py")
    sub = ap.add_subparsers(dest="top", required=True)
    gateway.add_subcommands(sub)
    sitl.add_subcommands(sub)
    rt = sub.add_parser("router", help="(internal) a Zenoh router session")
    rt.add_argument("--listen", required=True)
    rt.add_argument("--name", required=True)
    rt.add_argument("--keys")
    rt.set_defaults(func=None, sitl_command="router")
    raw = list(sys.argv[1:] if argv is None else argv)
    if raw and raw[0] in ("up", "down"):
        raw = ["sitl", *raw]
    args = ap.parse_args(raw)
    try:
        if args.top == "router":
            return router(args)
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

