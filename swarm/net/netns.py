"""Several "hosts" on one machine: Linux network namespaces joined by veth pairs to a bridge.

::

    ns <run>-hub:  br0 10.77.0.254/24 ── veth1 ─┬─ eth0 10.77.0.1/24  ns <run>-h1
                                     ── veth2 ─┼─ eth0 10.77.0.2/24  ns <run>-h2
                                     ── …      └─ …

Every interface is created inside a namespace this module made (``ip -n NS link add … peer … netns
OTHER``), so nothing is ever added to, or changed in, the machine's own network namespace: not its
interfaces, addresses, routes or firewall. Each run's namespaces are named
``swn-<pid>-<token>-<role>``: parallel runs never collide (the same 10.77.0.0/24 in each is
invisible to the others), and :func:`cleanup_stale` removes the namespaces of runs whose process
is gone (a killed test). :class:`Netns` removes its own on exit, on an exception, and at
interpreter exit (``atexit``); processes it started inside are stopped first (SIGTERM, then
SIGKILL), then any other process still in one of its namespaces.

Needs root (CAP_SYS_ADMIN, CAP_NET_ADMIN) and iproute2's ``ip``; :func:`unavailable` says why not.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import re
import secrets
import shutil
import signal
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass

PREFIX = "swn"
"""Namespaces of this module are ``swn-<pid>-<token>-…``; nothing else is ever touched."""

_NAME = re.compile(rf"^{PREFIX}-(\d+)-([0-9a-f]{{6}})-")
SUBNET = "10.77.0"
HUB_HOST = 254
STOP_GRACE_S = 3.0


class NetnsError(RuntimeError):
    """An ``ip`` command failed (``command`` and its stderr in the message)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    ip = shutil.which("ip") or "/usr/sbin/ip"
    done = subprocess.run([ip, *args], capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=30)
    if check and done.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {done.stderr.strip() or done.returncode}")
    return done


def list_namespaces() -> list[str]:
    """Names of the machine's named network namespaces (``ip netns list``)."""
    return [line.split()[0] for line in _ip("netns", "list").stdout.splitlines() if line.strip()]


def _pids_in(ns: str) -> list[int]:
    done = _ip("netns", "pids", ns, check=False)
    return [int(p) for p in done.stdout.split() if p.isdigit()] if done.returncode == 0 else []


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _delete(namespaces: Sequence[str]) -> None:
    """Stop whatever still runs in ``namespaces`` (only ever ours; never this process, which may have
    entered one: :meth:`Netns.enter`) and delete them; veth pairs and the bridge go with their namespace."""
    pids = {pid for ns in namespaces for pid in _pids_in(ns)} - {os.getpid()}
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        deadline = time.monotonic() + STOP_GRACE_S
        while (pids := {p for p in pids if _alive(p)}) and time.monotonic() < deadline:
            time.sleep(0.02)
        if not pids:
            break
    for ns in namespaces:
        _ip("netns", "del", ns, check=False)


def cleanup_stale() -> list[str]:
    """Delete the namespaces of earlier runs whose process no longer exists; their names."""
    stale = [ns for ns in list_namespaces() if (m := _NAME.match(ns)) and not _alive(int(m.group(1)))]
    if stale:
        _delete(stale)
    return stale


_unavailable: str | bool | None = False


def unavailable() -> str | None:
    """Why this machine cannot run :class:`Netns` (None: it can). Probes once: creates and deletes a
    namespace with a bridge and a veth pair."""
    global _unavailable
    if _unavailable is not False:
        return _unavailable
    reason = None
    if os.geteuid() != 0:
        reason = "network namespaces need root"
    elif shutil.which("ip") is None and not os.path.exists("/usr/sbin/ip"):
        reason = "iproute2's `ip` is not installed"
    else:
        probe = f"{PREFIX}-{os.getpid()}-{secrets.token_hex(3)}-probe"
        try:
            _ip("netns", "add", probe)
            _ip("-n", probe, "link", "add", "br0", "type", "bridge")
            _ip("-n", probe, "link", "add", "va", "type", "veth", "peer", "name", "vb")
            _ip("-n", probe, "link", "set", "va", "master", "br0")
        except (NetnsError, OSError, subprocess.SubprocessError) as exc:
            reason = f"cannot make network namespaces, bridges and veth pairs here: {exc}"
        finally:
            _ip("netns", "del", probe, check=False)
    _unavailable = reason
    return reason


CLONE_NEWNET = 0x40000000


def _setns_fd(fd: int) -> None:
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.setns(fd, CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise NetnsError(f"setns: {os.strerror(err)}")


def _setns_path(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        _setns_fd(fd)
    finally:
        os.close(fd)


@dataclass(frozen=True)
class Host:
    """One namespace: its name and its address on the bridge."""

    ns: str
    address: str

    def endpoint(self, port: int, protocol: str = "tcp") -> str:
        return f"{protocol}/{self.address}:{port}"


class Netns:
    """``with Netns(5) as net:`` five hosts (``net.hosts[i]``, 10.77.0.<i+1>) and ``net.hub`` (the
    bridge's namespace, 10.77.0.254, e.g. a base station), all reachable from each other; removed on
    exit. :meth:`popen` / :meth:`run` start a command inside a host's namespace."""

    def __init__(self, hosts: int) -> None:
        if not 1 <= hosts <= 250:
            raise ValueError(f"hosts must be in 1..250, got {hosts}")
        self.run_id = f"{PREFIX}-{os.getpid()}-{secrets.token_hex(3)}"
        self.hub = Host(f"{self.run_id}-hub", f"{SUBNET}.{HUB_HOST}")
        self.hosts = [Host(f"{self.run_id}-h{i}", f"{SUBNET}.{i}") for i in range(1, hosts + 1)]
        self.processes: list[subprocess.Popen] = []
        self._made: list[str] = []
        self._closed = False
        self._home: int | None = None  # fd of the namespace this thread was in before enter()

    @property
    def namespaces(self) -> list[str]:
        return [self.hub.ns, *(h.ns for h in self.hosts)]

    def __enter__(self) -> Netns:
        reason = unavailable()
        if reason is not None:
            raise NetnsError(reason)
        cleanup_stale()
        atexit.register(self.close)
        try:
            self._build()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _build(self) -> None:
        hub = self.hub.ns
        _ip("netns", "add", hub)
        self._made.append(hub)
        _ip("-n", hub, "link", "set", "lo", "up")
        _ip("-n", hub, "link", "add", "br0", "type", "bridge")
        _ip("-n", hub, "addr", "add", f"{self.hub.address}/24", "dev", "br0")
        _ip("-n", hub, "link", "set", "br0", "up")
        for i, host in enumerate(self.hosts, start=1):
            _ip("netns", "add", host.ns)
            self._made.append(host.ns)
            _ip("-n", host.ns, "link", "set", "lo", "up")
            _ip("-n", hub, "link", "add", f"veth{i}", "type", "veth", "peer", "name", "eth0", "netns", host.ns)
            _ip("-n", hub, "link", "set", f"veth{i}", "master", "br0", "up")
            _ip("-n", host.ns, "addr", "add", f"{host.address}/24", "dev", "eth0")
            _ip("-n", host.ns, "link", "set", "eth0", "up")

    def popen(self, host: Host, argv: Sequence[str], **kwargs) -> subprocess.Popen:
        """Start ``argv`` inside ``host``'s namespace (``ip netns exec``, which execs it: the Popen's pid
        is the command's). Stopped at :meth:`close` if still running; it also dies with this process."""
        if self._closed:
            raise NetnsError("the namespaces are gone")
        from swarm.proc.common import die_with_parent

        kwargs.setdefault("stdin", subprocess.DEVNULL)
        ip = shutil.which("ip") or "/usr/sbin/ip"
        proc = subprocess.Popen([ip, "netns", "exec", host.ns, *argv], preexec_fn=die_with_parent, **kwargs)
        self.processes.append(proc)
        return proc

    def run(self, host: Host, argv: Sequence[str], timeout_s: float = 60.0, **kwargs) -> subprocess.CompletedProcess:
        """Run ``argv`` inside ``host``'s namespace to its end (output captured as text)."""
        proc = self.popen(host, argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
            raise
        return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)

    def enter(self, host: Host) -> None:
        """Move the calling thread into ``host``'s namespace (``setns``): what it binds, connects and
        starts from then on (threads, child processes) is there; a launcher in the hub is the base
        station. :meth:`leave` (and :meth:`close`) bring it back."""
        if self._closed:
            raise NetnsError("the namespaces are gone")
        if self._home is None:
            self._home = os.open("/proc/self/ns/net", os.O_RDONLY)
        _setns_path(f"/var/run/netns/{host.ns}")

    def leave(self) -> None:
        """Back to the namespace the thread was in before :meth:`enter` (no-op if it never entered)."""
        if self._home is not None:
            _setns_fd(self._home)
            os.close(self._home)
            self._home = None

    def close(self) -> None:
        """Stop the processes started here, then delete every namespace of this run (idempotent)."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        self.leave()
        for proc in self.processes:
            if proc.poll() is None:
                proc.terminate()
        deadline = time.monotonic() + STOP_GRACE_S
        for proc in self.processes:
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        _delete(self._made)
        self._made.clear()
