"""Helpers shared by the process-swarm tests: real processes, real Zenoh on loopback, deadlines not sleeps."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"


def swarm(*args: str) -> list[str]:
    return [sys.executable, "-m", "swarm", *args]


def run_ok(args: list[str], timeout_s: float) -> subprocess.CompletedProcess:
    proc = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    assert proc.returncode == 0, f"{args} exited {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    return proc


def start(args: list[str], log: Path) -> subprocess.Popen:
    f = open(log, "wb")  # noqa: SIM115 - the child owns it
    try:
        return subprocess.Popen(args, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    finally:
        f.close()


def wait_until(condition: Callable[[], object], timeout_s: float, what: str, poll_s: float = 0.05) -> object:
    """Poll ``condition`` until it returns something truthy; fail with ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = condition()
        if got:
            return got
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)  # a poll interval, not a wait for an outcome


def pid_gone(pid: int) -> bool:
    """No such process, or only a zombie left for its (dead) parent to reap."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return True
    state = next((line.split()[1] for line in status.splitlines() if line.startswith("State:")), "?")
    return state in ("Z", "X")


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def trajectories(out: Path) -> dict[str, np.ndarray]:
    with np.load(out / "trajectories.npz") as z:
        return {k: z[k] for k in z.files}


def router_port(out: Path) -> int:
    text = wait_until(lambda: (out / "router.txt").exists() and (out / "router.txt").read_text().strip(), 30, "router.txt")
    return int(str(text).rsplit(":", 1)[1])


def pids(out: Path) -> dict[str, int]:
    return json.loads(wait_until(lambda: (out / "pids.json").exists() and (out / "pids.json").read_text(), 30, "pids.json"))


class Probe:
    """A client session of the test on the swarm's router, pumping a private event loop in a thread."""

    def __init__(self, port: int, tls=None) -> None:
        """``tls``: a :class:`swarm.transport.session.TlsFiles` (e.g. the run's recorder) for a secured swarm."""
        import asyncio
        import threading

        from swarm.transport.session import Bus, client_config

        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.bus = Bus(client_config(port, connect_timeout_ms=10000, tls=tls), loop=self.loop)

    def subscribe(self, key: str, handler) -> None:
        self.bus.subscribe(key, handler)

    def close(self) -> None:
        self.bus.close()
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)

    def __enter__(self) -> Probe:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
