"""Helpers shared by the transport tests: free ports, deadline polling, child processes, messages."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import sys
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CHILD = Path(__file__).with_name("child_bus.py")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0, read it, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


async def wait_until(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll ``condition`` on the loop every millisecond until it holds; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.001)


def wait_until_blocking(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    """:func:`wait_until` for code that must hold the thread (e.g. to saturate the event loop)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.001)


class Child:
    """A child OS process running ``child_bus.py``; speaks one line per event on stdout."""

    def __init__(self, process: asyncio.subprocess.Process) -> None:
        self.process = process
        self.pid = process.pid

    async def expect(self, prefix: str, timeout_s: float = 15.0) -> str:
        """The next stdout line, which must start with ``prefix``."""
        assert self.process.stdout is not None
        async with asyncio.timeout(timeout_s):
            line = (await self.process.stdout.readline()).decode().strip()
        if not line.startswith(prefix):
            stderr = b""
            if self.process.returncode is not None and self.process.stderr is not None:
                stderr = await self.process.stderr.read()
            raise AssertionError(f"child said {line!r}, expected {prefix!r}; stderr: {stderr.decode()[-2000:]}")
        return line

    def kill(self) -> None:
        """SIGKILL by PID: no chance to close its session cleanly."""
        if self.process.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)


@contextlib.asynccontextmanager
async def spawn_child(*args: str | int) -> AsyncIterator[Child]:
    """Start ``python child_bus.py args…``; killed by PID and reaped on exit, whatever happens."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    process = await asyncio.create_subprocess_exec(
        sys.executable,
        str(CHILD),
        *map(str, args),
        stdin=asyncio.subprocess.PIPE,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env=env,
    )
    child = Child(process)
    try:
        yield child
    finally:
        child.kill()
        async with asyncio.timeout(10):
            await process.wait()


def agent_state(sender: int = 3, seq: int = 0, t_s: float = 0.0, **changes: object):
    """A plausible AgentState (world-scale numbers), with ``changes`` applied without validation."""
    from swarm.transport.messages import AgentState

    fields: dict[str, object] = {
        "sender": sender,
        "seq": seq,
        "t_s": t_s,
        "mode": "tracking",
        "holding": False,
        "d_star": 2.0,
        "phi_star": 0.5,
        "c_hat": (1.0, 0.0),
        "z_hat": (1.0, 2.0),
        "z_hat_dot": (0.1, 0.2),
        "v_hat": 1.0,
        "v_hat_dot": 0.1,
        "psi_hat": 0.3,
        "psi_hat_dot": 0.01,
        "G_hat": (1.0, 0.0, 0.0, 1.0),
        "G_hat_dot": (0.0, 0.0, 0.0, 0.0),
        "G_hat_ddot": (0.0, 0.0, 0.0, 0.0),
        "e_hat": (0.1, -0.1),
        "theta_hat": 0.2,
        "varpi_hat": 0.1,
        "w": 1.0,
        "flows": ((2, 0.1), (4, -0.2)),
        "step": -1,
    }
    fields.update(changes)
    return AgentState(**fields)
