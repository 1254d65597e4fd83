"""Helpers of the in-process agent tests (tests import them from here: a module named ``conftest`` is
another directory's too, and ``from conftest import`` picked whichever pytest imported first)."""

from __future__ import annotations

import time


class FrozenMonotonic:
    """The ``time`` module with ``monotonic()`` stopped at ``t`` (the test moves it) and ``time()``
    moving with it: agents compared with each other then see the same ages of neighbour data, which
    real time moves rows by (:func:`swarm.core.laws.advance_rows`), and the same swarm time, which
    picks the random flow partition (:func:`swarm.core.order.split_index`)."""

    def __init__(self, t: float) -> None:
        self.t = t
        self._t0 = t
        self._wall0 = time.time()

    def monotonic(self) -> float:
        return self.t

    def time(self) -> float:
        return self._wall0 + (self.t - self._t0)

    def __getattr__(self, name: str):
        return getattr(time, name)


class RecordingBus:
    """Stands in for :class:`swarm.transport.session.Bus` where no Zenoh is wanted: keeps the latest
    message published on each key."""

    def __init__(self) -> None:
        self.out: dict[str, object] = {}

    def publish(self, key: str, message: object) -> None:
        self.out[key] = message

    def publisher(self, key: str) -> None:
        return None


def record_signatures(monkeypatch, module, name: str) -> list[tuple]:
    """Wrap the compiled function ``module.name`` so that each call appends its argument-type signature
    (numba's ``typeof_pyval`` of every argument) to the returned list, then calls it."""
    real = getattr(module, name)
    calls: list[tuple] = []

    def recording(*args):
        calls.append(tuple(real.typeof_pyval(a) for a in args))
        return real(*args)

    monkeypatch.setattr(module, name, recording)
    return calls
