"""``swarm run``, ``agent``, ``agents``, ``reference``, ``world``, ``reshape``: the verbs of the process swarm.

| command           | process                                                                 |
|-------------------|-------------------------------------------------------------------------|
| ``swarm run``     | launcher: router + world + reference + N agents, recorder, run directory |
| ``swarm agent``   | one agent (:mod:`swarm.agent.runtime`)                                    |
| ``swarm agents``  | many agents in one process on one session (:mod:`swarm.agent.host`)      |
| ``swarm reference`` | agent 0 (:mod:`swarm.proc.reference`)                                  |
| ``swarm world``   | the embedded plant and lockstep clock (:mod:`swarm.proc.world`)          |
| ``swarm reshape`` | publish an operator Reshape to a running swarm                           |

Protocol, deadlines and failure handling: ``docs/runtime.md``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from swarm.cli.common import non_negative_number, positive_number, print_summary, run_exit_code, stderr_console
from swarm.errors import ConfigError

SWITCH_INTERVAL_S = 0.0002
"""GIL switch interval of the swarm processes: Zenoh delivers on its own threads, and Python's default
(5 ms) would let a busy event loop hold a delivery back that long."""


def _common(p: argparse.ArgumentParser, *, config_flag: bool = True) -> None:
    if config_flag:
        p.add_argument("--config", required=True, help="scenario TOML file")
    _zenoh_flags(p)
    p.add_argument("--seed", type=int, help="the seed swarm sim would use (default: the file's)")
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    p.add_argument("--duration", type=positive_number("--duration"), help="override duration_s")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value (repeatable)")
    p.add_argument("--name", help="swarm name in the keys (default: runtime.name or the scenario id)")
    p.add_argument("--epoch", type=float, help="wall-clock time (Unix s) of t = 0 in real time (default: start)")
    p.add_argument("--parent-pid", type=int, help="exit when this process is no longer our parent (the launcher)")


def _zenoh_flags(p: argparse.ArgumentParser, *, router: bool = True) -> None:
    """--router, --zenoh-config, --keys: how a process reaches the swarm (swarm/proc/sessions.py, docs/security.md)."""
    if router:
        p.add_argument("--router", help="Zenoh router endpoint, tcp/HOST:PORT or tls/HOST:PORT when secured "
                                        "(default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="a Zenoh json5 config as the base: what it sets wins; without --router it alone says where to connect")
    p.add_argument("--keys", metavar="DIR", help="key directory (swarm keys): security on, with this process's own certificate "
                                                 "(default: [runtime.security] of the scenario)")


_NO_PREDICT_HELP = "real time: use neighbour states as published, not moved to the time of use (docs/runtime.md)"
"""``--no-predict`` of ``swarm run``, ``swarm agent`` and ``swarm agents`` (AgentOptions.predict)."""


def _session_config(args: argparse.Namespace, loaded, role: str, ident: str | int | None):
    """This process's Zenoh config: --router, --zenoh-config, --keys and the scenario's [runtime.security]."""
    from swarm.proc.common import swarm_name
    from swarm.proc.sessions import client_session_config

    name = args.name or swarm_name(loaded.scenario)
    return client_session_config(role, ident, name, router=args.router, runtime=loaded.scenario.runtime,
                                 scenario_dir=Path(args.config).resolve().parent, zenoh_config=args.zenoh_config, keys=args.keys)


def _serve(args: argparse.Namespace, make, role: str, ident: str | int | None = None) -> int:
    sys.setswitchinterval(SWITCH_INTERVAL_S if getattr(args, "clock", "lockstep") == "lockstep" else 0.005)
    from swarm.proc.common import Lifecycle, freeze_heap, load

    loaded = load(args.config, args.seed, args.duration, args.set)
    n_agents = loaded.setup.d_star.shape[0]
    if getattr(args, "id", None) is not None and not 1 <= args.id <= n_agents:
        raise ConfigError(f"agent id {args.id} is not in 1..{n_agents} of this scenario", "--id")
    if getattr(args, "hosted", None):  # `swarm world --hosted`: the partition within this scenario's agents, before connecting
        from swarm.proc.world import parse_hosted

        parse_hosted(args.hosted, n_agents)
    if getattr(args, "engine", None) is not None:  # `swarm agent --engine`: refuse before connecting
        from swarm.agent.runtime import pick_engine

        pick_engine(loaded.setup.params, args.engine)
    from swarm.transport.session import Bus, prefer_one_runtime_thread

    zconf = _session_config(args, loaded, role, ident)  # a ConfigError (exit 2) before anything starts
    prefer_one_runtime_thread()

    import asyncio

    async def main() -> None:
        life = Lifecycle(args.parent_pid)
        life.install()
        from swarm.proc.common import swarm_name
        from swarm.transport.keys import SwarmKeys

        # a multilink (tcp+udp) session is reopened until it hears the reference (swarm.transport.session._open)
        probe = SwarmKeys(args.name or swarm_name(loaded.scenario)).reference_state() if role != "reference" else None
        with Bus(zconf, direct_callbacks=True, probe_key=probe) as bus:
            proc = make(loaded, bus, life)
            freeze_heap()
            watch = asyncio.create_task(bus.watch_links(), name="session-links")  # multilink only (Bus.watch_links)
            try:
                await proc.run()
            finally:
                watch.cancel()

    asyncio.run(main())
    return 0


def tick_rate(args: argparse.Namespace, scenario) -> float:
    """The real-time tick rate: ``--rate-hz`` or 1/dt_s of the scenario; refused where the Jacobi step diverges.

    swarm.core.stability: with neighbour derivatives one tick late, the tick map of the consensus laws
    is unstable above a graph-dependent tick (Simulation I's path graph: 0.016 s for the chapter-5 gains).
    """
    from swarm.config import check_tick_stability

    rate = args.rate_hz if args.rate_hz is not None else 1.0 / scenario.dt_s
    if getattr(args, "clock", "realtime") == "realtime":
        check_tick_stability(scenario, 1.0 / rate, field="--rate-hz")
    return rate


def _scenario_of(args: argparse.Namespace):
    from swarm.config import load_scenario_with

    return load_scenario_with(args.config, args.set)[0]


def cmd_agent(args: argparse.Namespace) -> int:
    from swarm.agent.runtime import AgentOptions, AgentProcess

    args.rate_hz = tick_rate(args, _scenario_of(args))
    opts = AgentOptions(k=args.id, clock=args.clock, rate_hz=args.rate_hz, deadline_s=args.deadline, stale_s=args.stale,
                        epoch=args.epoch, name=args.name, engine=args.engine, tick_phases=args.tick_phases,
                        predict=not args.no_predict)
    return _serve(args, lambda loaded, bus, life: AgentProcess(loaded, opts, bus, life), "agent", args.id)


def cmd_agents(args: argparse.Namespace) -> int:
    from swarm.agent.host import AgentHost, parse_ids
    from swarm.agent.runtime import AgentOptions

    ids = parse_ids(args.ids)
    args.rate_hz = tick_rate(args, _scenario_of(args))
    opts = AgentOptions(k=ids[0], clock=args.clock, rate_hz=args.rate_hz, deadline_s=args.deadline, stale_s=args.stale,
                        epoch=args.epoch, name=args.name, predict=not args.no_predict)
    return _serve(args, lambda loaded, bus, life: AgentHost(loaded, ids, opts, bus, life, batch=args.batch),
                  "agents", f"{min(ids)}-{max(ids)}")


def cmd_reference(args: argparse.Namespace) -> int:
    from swarm.proc.reference import ReferenceProcess

    return _serve(args, lambda loaded, bus, life: ReferenceProcess(loaded, bus, life, clock=args.clock, rate_hz=args.rate_hz,
                                                                  epoch=args.epoch, name=args.name), "reference")


def cmd_world(args: argparse.Namespace) -> int:
    from swarm.proc.world import WorldProcess

    if args.rate_hz is None:
        args.rate_hz = 1.0 / _scenario_of(args).dt_s
    make, which, extra = WorldProcess, (), {}
    if args.hosted:
        from swarm.proc.world import parse_hosted

        if args.share is not None:
            raise ConfigError("--hosted is the whole world's partition; a share (--share) has no hosts", "--hosted")
        from swarm.transport.keys import MAX_AGENT_ID

        extra["hosted"] = parse_hosted(args.hosted, MAX_AGENT_ID)  # the syntax now; within 1..N: WorldProcess
    if args.share is not None:  # one vehicle's share of the world, on its rover's host (swarm.proc.share)
        from swarm.proc.share import WorldShare

        make, which = WorldShare, (args.share,)
    return _serve(args, lambda loaded, bus, life: make(loaded, bus, life, *which, clock=args.clock, rate_hz=args.rate_hz,
                                                      physics_hz=args.physics_hz, epoch=args.epoch, name=args.name,
                                                      deadline_s=args.deadline, cmd_timeout_s=args.cmd_timeout, **extra), "world")


def _run_hosted(text: str | None) -> list[tuple[int, int]] | None:
    """``swarm run --hosted LO-HI,...``: the ranges' syntax (within the scenario's agents: the Launcher)."""
    if text is None:
        return None
    from swarm.proc.world import parse_hosted
    from swarm.transport.keys import MAX_AGENT_ID

    return parse_hosted(text, MAX_AGENT_ID)


def cmd_run(args: argparse.Namespace) -> int:
    import asyncio
    import json

    from swarm.net.faults import faults_overrides
    from swarm.proc.common import load
    from swarm.proc.launcher import Launcher

    args.set = [*args.set, *faults_overrides(args.faults)]
    loaded = load(args.config, args.seed, args.duration, args.set)
    args.rate_hz = tick_rate(args, loaded.scenario)
    out = Path(args.out) if args.out else Path("runs") / f"{loaded.scenario.scenario}-{args.clock}"
    launcher = Launcher(loaded, args.config, args.set, out, clock=args.clock, duration=args.duration,
                        console=None if args.json else stderr_console(), rate_hz=args.rate_hz, deadline_s=args.deadline, hosts=args.hosts,
                        tick_phases=args.tick_phases, predict=not args.no_predict, live=args.live, keys_dir=args.keys,
                        zenoh_config=args.zenoh_config, netns=args.netns, lead_s=args.lead, world_shares=args.world_shares,
                        host_link=not args.no_host_link, hosted=_run_hosted(args.hosted))
    if args.live is not None:
        from swarm.record.live import parse_live

        host, port = parse_live(args.live)
        print(f"live view for Foxglove on ws://{host}:{port} (RUN_DIR/live.txt has the address bound)", file=sys.stderr)
    summary = asyncio.run(launcher.run())
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print_summary(summary, out)
        pr = summary["process_run"]
        tot = summary["messages"]["total"]
        rate, p99 = pr["sim_seconds_per_wall_second"], tot["age_at_use_p99_ms_max_over_agents"]
        print(f"  processes: {pr['clock']}, {'?' if rate is None else f'{rate:.2f}'} sim s per wall s; "
              f"rejects {tot['rejects'] or 0}; network drops {tot.get('network_drops') or 0}; missed ticks {tot['missed_ticks']}; "
              f"age at use p99 ≤ {'?' if p99 is None else f'{p99:.2f}'} ms")
        for e in pr["events"]:
            print(f"  event: {e}")
    code = run_exit_code(summary)
    return code if code else (130 if summary["process_run"]["interrupted"] else 0)


def cmd_reshape(args: argparse.Namespace) -> int:
    from swarm.proc.reference import check_reshape
    from swarm.proc.sessions import client_session_config
    from swarm.transport.keys import OPERATOR_NAME, SwarmKeys
    from swarm.transport.messages import Reshape, boot_id
    from swarm.transport.session import Bus

    target = check_reshape(args.scale, args.matrix, args.over)
    endpoint = args.router
    name = args.name
    if args.run_dir:
        rd = Path(args.run_dir)
        try:
            endpoint = endpoint or (rd / "router.txt").read_text().strip()
        except OSError as exc:
            raise ConfigError(f"no router.txt in {rd} (is it a running swarm's run directory?)", "--run-dir") from exc
        if name is None:
            import json

            try:
                resolved = json.loads((rd / "config.resolved.json").read_text()) if (rd / "config.resolved.json").exists() else None
            except (OSError, ValueError):
                resolved = None
            name = (resolved or {}).get("swarm_name")
            if name is None and (rd / "swarm_name.txt").exists():
                name = (rd / "swarm_name.txt").read_text().strip()
    if name is None:
        raise ConfigError("give --name (the swarm name) or a --run-dir of a running swarm", "--name")
    keys_dir = args.keys
    if keys_dir is None and args.run_dir and (endpoint or "").startswith("tls/") and (Path(args.run_dir) / "keys" / "ca.pem").is_file():
        keys_dir = str(Path(args.run_dir) / "keys")  # a secured run: its operator-cli certificate
    if args.operator is not None and args.issued_by is not None and args.operator != args.issued_by:
        raise ConfigError(f"--operator {args.operator!r} and --issued-by {args.issued_by!r} differ: a reshape goes on its "
                          "operator's own key, under that operator's name (give one of them)", "--operator")
    issuer = args.operator or args.issued_by or "cli"
    if OPERATOR_NAME.fullmatch(issuer) is None:
        raise ConfigError(f"operator name {issuer!r} must be 1-32 of [a-z0-9_-], starting with a letter or digit (it is "
                          "part of the reshape's key)", "--issued-by" if args.operator is None else "--operator")
    reshape_key = SwarmKeys(name).reshape(issuer)
    zconf = client_session_config("operator", issuer, name, router=endpoint,
                                  zenoh_config=args.zenoh_config, keys=keys_dir, connect_timeout_ms=3000)
    msg = Reshape(seq=time.time_ns() // 1000, t_s=time.time(), G_target=target, over_s=float(args.over), issued_by=issuer,
                  boot=boot_id())
    with Bus(zconf) as bus:
        pub = bus.publisher(reshape_key)
        deadline = time.monotonic() + 3.0
        while not bus.matching(reshape_key) and time.monotonic() < deadline:
            time.sleep(0.02)
        if not bus.matching(reshape_key):
            print("error: no reference process is listening for reshapes on this router", file=sys.stderr)
            return 1
        pub.put(__import__("swarm.transport.codec", fromlist=["encode"]).encode(msg))
        time.sleep(0.2)  # let Zenoh flush before the session closes
    print(f"reshape to {list(target)} over {args.over} s sent to swarm {name!r} at {endpoint}")
    return 0


def add_subcommands(sub) -> None:
    """Register the process swarm's verbs on the ``swarm`` parser's subparsers."""
    run = sub.add_parser("run", help="run a scenario as a swarm of processes over Zenoh (router, world, reference, agents)")
    run.add_argument("config", help="scenario TOML file")
    run.add_argument("--out", help="run directory (default runs/<scenario>-<clock>)")
    run.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    run.add_argument("--seed", type=int)
    run.add_argument("--duration", type=positive_number("--duration"))
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    run.add_argument("--rate-hz", type=positive_number("--rate-hz"), default=None,
                     help="real time: agent tick and sensing rate (default 1/dt_s of the scenario)")
    run.add_argument("--deadline", type=positive_number("--deadline"), default=2.0, help="lockstep: per-step wait deadline, s")
    run.add_argument("--hosts", type=int, default=0, metavar="K",
                     help="spread the agents over K `swarm agents` host processes (default 0: one process per agent)")
    run.add_argument("--hosted", default=None, metavar="LO-HI,...",
                     help="these agent ranges a `swarm agents` host each (e.g. 1-3), every other agent a `swarm agent` process "
                          "of its own (instead of --hosts K)")
    run.add_argument("--no-host-link", action="store_true",
                     help="with --hosts: the world is not told the partition (no `swarm world --hosted`), so it sends every Sensing on "
                          "agent/K/sensing and each host answers per agent on agent/K/cmd, as with a world started by hand "
                          "(the hosts' fallback, docs/runtime.md)")
    run.add_argument("--tick-phases", choices=["spread", "none"], default="spread",
                     help="real time, one process per agent: neighbours tick apart in the period (docs/runtime.md)")
    run.add_argument("--no-predict", action="store_true",
                     help=_NO_PREDICT_HELP)
    run.add_argument("--faults", metavar="KEY=VALUE,...",
                     help="faults on every child's Zenoh link: KEY=VALUE,... of [runtime.faults], e.g. delay_ms=100,jitter_ms=20,loss=0.2 "
                          "(docs/network.md)")
    run.add_argument("--live", nargs="?", const="", metavar="[HOST:]PORT",
                     help="serve the run live to Foxglove over its WebSocket protocol (default 127.0.0.1:8765; docs/results.md)")
    run.add_argument("--json", action="store_true")
    run.add_argument("--netns", action="store_true",
                     help="real hosts on one machine (root): each agent (or --hosts host) process in a network namespace of its own, "
                          "the router, world, reference and fault proxy in a hub namespace, joined by veth pairs (docs/network.md)")
    run.add_argument("--world-shares", action="store_true",
                     help="real time, one process per agent: the world as one share per vehicle (`swarm world --share K`), each "
                          "beside its agent (with --netns in its namespace, through its link), sensing the others from their poses")
    run.add_argument("--lead", type=non_negative_number("--lead"), default=0.0, metavar="S",
                     help="real time: put t = 0 (the vehicles' start) S seconds after the launch, so that times on the run's clock "
                          "(e.g. [runtime.faults] partitions) are times since the start when start-up takes less than S")
    run.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh json5 config as the base of the router's (what it sets wins)")
    run.add_argument("--keys", metavar="DIR", help="secure the run with this key directory (missing certificates are issued "
                                                   "where its CA key is); [runtime.security] without keys: a fresh CA in <out>/keys")
    run.set_defaults(func=cmd_run)

    ag = sub.add_parser("agent", help="one agent process")
    ag.add_argument("--id", type=int, required=True)
    _common(ag)
    ag.add_argument("--rate-hz", type=positive_number("--rate-hz"), default=None, help="real time: tick rate (default 1/dt_s)")
    ag.add_argument("--deadline", type=positive_number("--deadline"), default=2.0, help="lockstep: wait for a step's data, s")
    ag.add_argument("--stale", type=positive_number("--stale"), default=0.5, help="neighbour data older than this is not used, s")
    ag.add_argument("--engine", choices=["auto", "numpy", "compiled"], default="auto",
                    help="the tick's laws: compiled kernel (tracking), numpy, or auto (compiled where it applies)")
    ag.add_argument("--tick-phases", choices=["spread", "none"], default="spread",
                    help="real time: tick at this agent's phase of the period, apart from its neighbours' (docs/runtime.md)")
    ag.add_argument("--no-predict", action="store_true",
                    help=_NO_PREDICT_HELP)
    ag.set_defaults(func=cmd_agent)

    ags = sub.add_parser("agents", help="many agents in one process on one shared Zenoh session")
    ags.add_argument("--ids", required=True, help="agent ids, e.g. 1-200 or 1,3,5-9")
    _common(ags)
    ags.add_argument("--rate-hz", type=positive_number("--rate-hz"), default=None, help="real time: tick rate (default 1/dt_s)")
    ags.add_argument("--deadline", type=positive_number("--deadline"), default=2.0, help="lockstep: wait for a step's data, s")
    ags.add_argument("--stale", type=positive_number("--stale"), default=0.5, help="neighbour data older than this is not used, s")
    ags.add_argument("--no-predict", action="store_true",
                     help=_NO_PREDICT_HELP)
    ags.add_argument("--batch", type=int, default=64,
                     help="agents whose laws run in one call: real time, vectorised; lockstep, the compiled kernel over "
                          "them (1: each agent's own tick)")
    ags.set_defaults(func=cmd_agents)

    rf = sub.add_parser("reference", help="agent 0: the reference signals")
    _common(rf)
    rf.add_argument("--rate-hz", type=positive_number("--rate-hz"), default=50.0)
    rf.set_defaults(func=cmd_reference)

    wd = sub.add_parser("world", help="the embedded plant: unicycles, sensing, poses, lockstep clock")
    _common(wd)
    wd.add_argument("--rate-hz", type=positive_number("--rate-hz"), default=None, help="real time: sensing rate (default 1/dt_s)")
    wd.add_argument("--physics-hz", type=positive_number("--physics-hz"), default=50.0)
    wd.add_argument("--deadline", type=positive_number("--deadline"), default=2.0)
    wd.add_argument("--cmd-timeout", type=positive_number("--cmd-timeout"), default=0.5,
                    help="a vehicle holds once its latest command is older than this (s)")
    wd.add_argument("--share", type=int, default=None, metavar="K",
                    help="real time: only vehicle K, sensing the others from their poses (one share per rover's host; docs/network.md)")
    wd.add_argument("--hosted", default=None, metavar="LO-HI,...",
                    help="the agents' hosts (swarm agents --ids LO-HI), e.g. 1-100,101-200: each host's agents get one "
                         "SensingBatch per step on host/LO-HI/sensing and answer with one CommandBatch (docs/protocol.md)")
    wd.set_defaults(func=cmd_world)

    rs = sub.add_parser("reshape", help="publish a Reshape (G0 multiplier blend) to a running swarm")
    rs.add_argument("--scale", type=float)
    rs.add_argument("--matrix", help="a,b,c,d row-major")
    rs.add_argument("--over", type=float, default=10.0, help="blend duration, s (> 0)")
    rs.add_argument("--router")
    rs.add_argument("--run-dir")
    rs.add_argument("--name")
    rs.add_argument("--issued-by", metavar="NAME", help="the operator's name (default cli): the reshape goes on its key "
                                                         "reference/reshape/NAME")
    rs.add_argument("--operator", metavar="NAME", help="the same as --issued-by; secured, the certificate operator-NAME is used")
    _zenoh_flags(rs, router=False)
    rs.set_defaults(func=cmd_reshape)
