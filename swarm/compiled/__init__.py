"""The compiled per-agent laws (numba), which the simulator and the agent runtime both run.

- :mod:`swarm.compiled.laws`: one agent's tick, tracking or rotating, law by law (the row, parameter and
  state layouts, the neighbour view of Remark 3.5, the estimators (3.27)-(3.31), the order estimator
  and flow exchange (4.4), (4.5), (4.13) with their counter-based draws, the controller (3.19) or the
  integrator baseline, the collision filter (:mod:`swarm.compiled.safety`), the Euler step and weight
  reset, the published row), and :func:`~swarm.compiled.laws.agent_tick` for an agent process;
  :mod:`swarm.compiled.layout` the parameter vector without numba; :mod:`swarm.compiled.aot` an
  ahead-of-time copy of the simulator's kernel.
- this package: which laws the compiled code covers (:func:`compiled_laws_unsupported`,
  :func:`choose_engine`), and the helpers that run compiled code as plain Python (:func:`pure_python`)
  or key numba's cache on the sources a function inlines (:func:`key_cache_on_sources`).

The loops over a whole simulated swarm, which call these laws for every seed and agent, are
:func:`swarm.sim.kernel.run_block` and :func:`~swarm.sim.kernel.run_exact_block`. The numpy laws in :mod:`swarm.core` stay the reference (and stay
numpy-only); this code mirrors their formulas and order of operations. This package imports without
numba: only :mod:`swarm.compiled.laws` needs it.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Iterable, Iterator
from pathlib import Path

from swarm.core.state import LawParams
from swarm.errors import ConfigError

ENGINES = ("auto", "numpy", "compiled")


def compiled_laws_unsupported(p: LawParams) -> tuple[str, str] | None:
    """Why the compiled kernel cannot run the laws ``p`` (the controller), as (config field, reason);
    None if it can. An agent process's tick needs only this part of
    :func:`swarm.sim.simulator.compiled_unsupported`."""
    if p.controller not in ("thesis", "integrator"):
        return "$.baseline.controller", f"controller = '{p.controller}' is not in the compiled kernel"
    return None


def choose_engine(requested: str, why: tuple[str, str] | None, field: str, what: str) -> str:
    """``numpy`` or ``compiled`` for the ``requested`` engine, given ``why`` the compiled one cannot run
    (None if it can): ``auto`` falls back to numpy, ``compiled`` raises ConfigError naming the field.
    ``field`` names the engine setting in errors, ``what`` the thing being run ("scenario", "agent")."""
    if requested not in ENGINES:
        raise ConfigError(f"engine must be one of {', '.join(ENGINES)}, got {requested!r}", field)
    if requested == "numpy":
        return "numpy"
    if why is not None:
        if requested == "compiled":
            field_path, reason = why
            raise ConfigError(f"engine 'compiled' cannot run this {what}: {reason}; use engine auto (picks numpy here) or numpy",
                              field_path)
        return "numpy"
    return "compiled"


def compiled_functions(namespace: dict[str, object]) -> dict[str, object]:
    """The compiled functions (numba dispatchers: they have ``py_func``) of a module's ``namespace`` by name."""
    return {name: fn for name, fn in namespace.items() if hasattr(fn, "py_func")}


@contextlib.contextmanager
def pure_python(*namespaces: dict[str, object]) -> Iterator[None]:
    """Within the block, every compiled function of the module ``namespaces`` is its Python original (no JIT).

    A Python original finds the functions it calls in its own module's namespace, so every module on
    the call path must be named (:func:`swarm.sim.kernel.pure_python` names its own and the laws').
    """
    saved = [(ns, compiled_functions(ns)) for ns in namespaces]
    try:
        for ns, functions in saved:
            for name, fn in functions.items():
                ns[name] = fn.py_func  # type: ignore[attr-defined]
        yield
    finally:
        for ns, functions in saved:
            ns.update(functions)


def key_cache_on_sources(functions: Iterable[object], sources: Iterable[Path]) -> int:
    """Make numba's cache of ``functions`` stale when any of ``sources`` changes; returns how many were keyed.

    numba stamps a cached function with its own file's mtime and size only: a change in a function it
    calls from another file, or in a global it read from one, is not noticed (numba's documented
    caching limitation), and the old machine code would keep running. The digest of ``sources`` is
    added to that stamp, so such a change recompiles. Functions without a cache (``cache=False``, or
    caching unavailable) are left alone; ``tests/sim/test_kernel.py`` checks that the kernel's are keyed.
    """
    digest = hashlib.sha256()
    for path in sources:
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    keyed = 0
    for fn in functions:
        cache_file = getattr(getattr(fn, "_cache", None), "_cache_file", None)  # numba.core.caching.IndexDataCacheFile
        if cache_file is None or not hasattr(cache_file, "_source_stamp"):
            continue
        cache_file._source_stamp = (cache_file._source_stamp, digest.hexdigest())
        keyed += 1
    return keyed
