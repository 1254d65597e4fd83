"""Helpers shared by the security tests (a module of its own: every test directory has a conftest)."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

import pytest

SWARM = "sec"
N_AGENTS = 3


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def repeat_until(action: Callable[[], object], condition: Callable[[], object], what: str, timeout_s: float = 10.0) -> None:
    """Do ``action`` every 10 ms until ``condition`` holds; fail with ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        action()
        if condition():
            return
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)  # the poll interval of an action repeated until its effect shows
