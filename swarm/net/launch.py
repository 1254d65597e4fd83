"""``swarm run`` with ``[runtime.faults]``: one fault proxy process, one link per child process.

Each faulted child (``links = "agents"``: every ``agent<k>`` or ``host<h>``; ``"all"``: also
``world`` and ``reference``) is given ``--router`` of its own proxy port instead of the router's, so
everything that child sends or receives crosses its link, in both directions. Two agents' states
therefore cross two links (sender → router, router → receiver), as over a base station's radio.
Link indices (the seed streams): agent k → k, host h → 200000 + h, world 100000, reference 100001.
"""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from swarm.errors import ConfigError, SwarmError
from swarm.net.faults import Faults
from swarm.net.proxy import LinkSpec, ProxySpec
from swarm.transport.session import tcp_endpoint

CHILDREN_ACCEPT_UDP = False
"""Whether ``swarm agent/agents/world/reference --router udp/…`` works (their session built with
:func:`swarm.transport.session.client_config_for`): the CLI's change after issue 19. Until then
``transport = "udp"`` is refused."""

UDP_SUFFIX = "/udp"
"""``"tcp+udp"``: the name of a child's UDP link is its TCP link's name + this."""
UDP_INDEX = 1_000_000
"""``"tcp+udp"``: the seed stream index of a child's UDP link is its TCP link's + this."""

READY_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 5.0


def free_ports(n: int, host: str = "127.0.0.1", protocol: str = "tcp") -> list[int]:
    """``n`` distinct free TCP (or UDP) ports on ``host`` (all held open until all are chosen)."""
    socks = []
    try:
        for _ in range(n):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM if protocol == "udp" else socket.SOCK_STREAM)
            socks.append(sock)
            sock.bind((host, 0))
        return [sock.getsockname()[1] for sock in socks]
    finally:
        for sock in socks:
            sock.close()


def link_index(name: str) -> int:
    """The seed stream of the link of child ``name`` (module docstring)."""
    if name == "world":
        return 100000
    if name == "reference":
        return 100001
    for prefix, base in (("agent", 0), ("host", 200000)):
        if name.startswith(prefix) and name[len(prefix):].isdigit():
            return base + int(name[len(prefix):])
    raise ConfigError(f"no link is named {name!r}", "$.runtime.faults.link")


def faulted(faults: Faults, names: Sequence[str]) -> list[str]:
    """The children among ``names`` whose link passes through the fault layer."""
    return [n for n in names if faults.links == "all" or n.startswith(("agent", "host"))]


def check_links(faults: Faults, names: Sequence[str]) -> list[str]:
    """The faulted links among the children ``names``; ConfigError for an override of a link this run
    does not have, or a transport the children cannot use yet."""
    links = faulted(faults, names)
    for name in faults.link:
        if name not in links:
            raise ConfigError(f"this run has no faulted link {name!r} (its links: {', '.join(links)})",
                              f"$.runtime.faults.link.{name}")
    if faults.transport == "udp" and not CHILDREN_ACCEPT_UDP:
        raise ConfigError("the children reach a router over tcp/ only until the CLI accepts --router udp/… "
                          "(docs/network.md, 'Not done yet')", "$.runtime.faults.transport")
    return links


class FaultLinks:
    """The proxy process of one run: :meth:`start`, :meth:`endpoint` per child, :meth:`stop` → stats."""

    def __init__(self, faults: Faults, names: Sequence[str], router_port: int, seed: int, epoch_s: float, out: Path,
                 ports: Sequence[int], host: str = "127.0.0.1", udp_router_port: int | None = None,
                 udp_ports: Sequence[int] = ()) -> None:
        """``router_port``: where the router listens on ``faults.transport`` (its TCP port for
        ``"tcp+udp"``, ``udp_router_port`` its UDP port); ``ports`` (and ``udp_ports`` for ``"tcp+udp"``):
        free ports of that protocol, one per link; ``host``: the address of all of them (the hub's with
        ``swarm run --netns``). ``"tcp+udp"`` gives each child two links with the same profile and
        their own draws (seed stream index + :data:`UDP_INDEX`): a TCP link to the router's TCP port and
        a UDP link to its UDP port, and the child a session over both (Zenoh multilink:
        :func:`swarm.proc.sessions.client_session_config`)."""
        links = check_links(faults, names)
        both = faults.transport == "tcp+udp"
        if len(ports) < len(links) or (both and (len(udp_ports) < len(links) or udp_router_port is None)):
            raise SwarmError(f"{len(links)} links need {len(links)} ports of each protocol and the router's, got {len(ports)}")
        self.out = out
        specs = [LinkSpec(name=n, protocol="tcp" if both else faults.transport, listen=(host, p), upstream=(host, router_port),
                          index=link_index(n), faults=faults.profile(n)) for n, p in zip(links, ports, strict=False)]
        if both:
            specs += [LinkSpec(name=f"{n}{UDP_SUFFIX}", protocol="udp", listen=(host, p), upstream=(host, udp_router_port),
                               index=UDP_INDEX + link_index(n), faults=faults.profile(n)) for n, p in zip(links, udp_ports, strict=False)]
        self.spec = ProxySpec(links=specs, seed=faults.seed if faults.seed is not None else seed, epoch_s=epoch_s,
                              stats_path=str(out / "faults.json"))
        self.ports = {link.name: link.listen[1] for link in self.spec.links}
        self.protocol = faults.transport
        self.host = host
        self.proc: subprocess.Popen | None = None

    def endpoint(self, name: str, default: str) -> str:
        """``--router`` for child ``name``: its proxy port (``tcp/…,udp/…`` for ``"tcp+udp"``), or
        ``default`` (the router) if not faulted."""
        port = self.ports.get(name)
        if port is None:
            return default
        if self.protocol == "tcp+udp":
            return f"{tcp_endpoint(self.host, port)},{tcp_endpoint(self.host, self.ports[name + UDP_SUFFIX], 'udp')}"
        return tcp_endpoint(self.host, port, self.protocol)

    async def start(self) -> None:
        """Start the proxy and wait until every link listens (SwarmError with its log if it cannot)."""
        import msgspec

        from swarm.proc.common import die_with_parent

        spec_path = self.out / "faults_spec.json"
        spec_path.write_bytes(msgspec.json.encode(self.spec))
        log = open(self.out / "logs" / "faults.log", "wb")  # noqa: SIM115 - owned by the child
        self.proc = subprocess.Popen([sys.executable, "-m", "swarm.net.proxy", str(spec_path)], stdout=subprocess.PIPE,
                                     stderr=log, stdin=subprocess.DEVNULL, preexec_fn=die_with_parent)
        log.close()
        assert self.proc.stdout is not None
        try:
            line = await asyncio.wait_for(asyncio.to_thread(self.proc.stdout.readline), READY_TIMEOUT_S)
        except TimeoutError:
            line = b""
        if not line.startswith(b"ready"):
            self.proc.kill()
            self.proc.wait()
            text = (self.out / "logs" / "faults.log").read_text(errors="replace").strip()
            raise SwarmError(f"the fault proxy did not start: {text[-800:] or 'no output'}")

    def stop(self) -> dict:
        """Stop the proxy (after the children: they talk through it to the end); its per-link counters."""
        if self.proc is None:
            return {}
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        try:
            links = json.loads((self.out / "faults.json").read_text())
        except (OSError, ValueError):
            links = None
        return {"transport": self.protocol, "seed": self.spec.seed, "exit_code": self.proc.returncode, "links": links}
