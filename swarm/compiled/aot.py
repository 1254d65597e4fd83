"""Ahead-of-time copies of the simulator's compiled kernel: ``swarm sim`` starts without numba.

Importing numba and loading a kernel from numba's cache cost ~1 s of CPU per process (numba's
target context imports ~250 registries, and scipy.linalg to probe for BLAS), 20× the simulation of
Sim I itself. numba's ``pycc`` compiles the same functions, with the same compiler and for this
CPU (``target_cpu = "host"``), into a C extension module that imports in under a millisecond and
needs no numba at run time. Its results are the JIT's bit for bit (``tests/sim/test_aot.py``).

The module is a cache, like numba's: it is built once per machine and source version and stands
for the sources it was built from. Its name carries a digest of every source the kernel may inline
(:func:`source_digest`: all of ``swarm/compiled`` and ``swarm/core``, ``swarm/sim/kernel.py``), of
the numba installation and of the interpreter, so a change of any of them makes it a miss (the
JIT runs, as without it) until it is rebuilt. Building takes 1-2 min of CPU (113 s on 18 Dec, cold) and a C compiler
(``pycc`` compiles its small C wrapper); ``swarm sim`` starts a build in the background, at low
priority, after a run that had to use the JIT (:func:`build_in_background`), and
``python -m swarm.compiled.aot build`` builds in the foreground. ``SWARM_AOT=0`` disables both
loading and building; ``SWARM_AOT_BUILD=0`` only the background builds (the test suite sets it).
The exported signatures are those the simulator's calls compile to (collected by running tiny
scenarios on the JIT, :func:`collect_signatures`), so they follow the kernel's arguments.

This module imports neither numba nor the kernel until it builds (nor subprocess, tempfile, shutil: loading
is on the path of every ``swarm sim``).
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.machinery
import importlib.util
import os
import sys
import sysconfig
import time
from pathlib import Path
from types import ModuleType

import swarm

PACKAGE = Path(swarm.__file__).resolve().parent
SOURCE_DIRS = ("compiled", "core")
SOURCE_FILES = ("sim/kernel.py",)

EXPORTS = {"sim": ("swarm.sim.kernel", ("run_block", "run_exact_block"))}
"""Per group: the module whose compiled functions are exported, and their names."""

LOCK_STALE_S = 1800.0
"""A build lock whose builder process is gone, or older than this, is ignored (a builder that died)."""

_loaded: dict[str, ModuleType | None] = {}


def enabled() -> bool:
    return os.environ.get("SWARM_AOT", "1") != "0"


def source_digest() -> str:
    """A digest of what an ahead-of-time module stands for: the sources the kernel may inline, the
    numba installation (its ``__init__.py`` and version file, found without importing numba), the
    interpreter and the platform."""
    h = hashlib.sha256()
    files = sorted(p for d in SOURCE_DIRS for p in (PACKAGE / d).glob("*.py"))
    files += [PACKAGE / f for f in SOURCE_FILES]
    for path in files:
        h.update(str(path.relative_to(PACKAGE)).encode() + b"\0" + path.read_bytes() + b"\0")
    spec = importlib.util.find_spec("numba")
    if spec is not None and spec.origin:
        root = Path(spec.origin).parent
        for name in ("__init__.py", "_version.py"):
            f = root / name
            if f.exists():
                h.update(name.encode() + f.read_bytes())
    h.update(f"{sys.implementation.cache_tag}|{sysconfig.get_platform()}|{sys.version}".encode())
    return h.hexdigest()[:20]


def cache_dir() -> Path:
    """Where modules are kept: ``$SWARM_AOT_DIR``, else ``swarm/compiled/__pycache__/aot`` (beside numba's
    own cache, in the sources) if writable, else ``~/.cache/swarm/aot``."""
    env = os.environ.get("SWARM_AOT_DIR")
    if env:
        return Path(env)
    here = PACKAGE / "compiled" / "__pycache__" / "aot"
    try:
        here.mkdir(parents=True, exist_ok=True)
        if os.access(here, os.W_OK):
            return here
    except OSError:
        pass
    return Path.home() / ".cache" / "swarm" / "aot"


def module_name(group: str, digest: str | None = None) -> str:
    return f"swarm_aot_{group}_{digest or source_digest()}"


def module_path(group: str, digest: str | None = None, folder: Path | None = None) -> Path:
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
    return (folder or cache_dir()) / (module_name(group, digest) + suffix)


def load(group: str = "sim", folder: Path | None = None) -> ModuleType | None:
    """The ahead-of-time module of ``group`` for the current sources, or None (none built, disabled,
    or it does not import)."""
    key = f"{group}|{folder}"
    if key in _loaded:
        return _loaded[key]
    mod = None
    if enabled():
        path = module_path(group, folder=folder)
        if path.exists():
            name = path.name.split(".")[0]
            try:
                spec = importlib.util.spec_from_file_location(name, path)
                assert spec is not None and spec.loader is not None
                mod = importlib.util.module_from_spec(spec)
                spec.loader.exec_module(mod)
            except (ImportError, OSError, AssertionError):
                mod = None
    _loaded[key] = mod
    return mod


# -- building ----------------------------------------------------------------------------------------------
def _tiny_scenarios():
    """Scenarios covering every kind of call the simulator makes to the kernel (a few ticks each)."""
    import msgspec

    from swarm.config import Scenario

    base = {
        "scenario": "aot-probe",
        "duration_s": 0.03,
        "dt_s": 0.01,
        "pattern": {"d_star": [2.0, 2.0, 2.0], "phi_r": [0.0, 2.1, 4.2], "phi_star": [0.0, 2.1, 4.2]},
        "reference": {"r0": [0.0, 0.0], "psi0": 0.0, "v0": "0.3", "omega0": "0", "G0_scale": "1"},
        "limits": {"v_max_m_s": 1.0, "omega_max_rad_s": 2.0},
        "graph": {"kind": "range", "r_in_m": 9.0, "r_out_m": 10.0, "max_neighbours": 2, "pinned": [1], "update_every_s": 0.01},
        "initial": {"positions": [[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]]},
        "seed": 1,
    }
    yield msgspec.convert({**base, "mode": "tracking"}, type=Scenario, strict=True)
    yield msgspec.convert({**base, "mode": "tracking", "discretisation": "exact"}, type=Scenario, strict=True)


def collect_signatures(group: str = "sim") -> dict[str, list]:
    """Run the tiny scenarios on the JIT kernel; the signatures each exported function compiled to."""
    import importlib

    from swarm.config import build_setup
    from swarm.sim.simulator import Simulator

    modname, names = EXPORTS[group]
    mod = importlib.import_module(modname)
    for sc in _tiny_scenarios():
        sim = Simulator(build_setup(sc, engine="compiled")[0])
        sim.kernel = mod
        sim.run()
    out = {}
    for name in names:
        fn = getattr(mod, name)
        out[name] = [fn.overloads[s].signature for s in fn.signatures]
    return out


def build(group: str = "sim", folder: Path | None = None, verbose: bool = False) -> Path:
    """Compile ``group``'s functions ahead of time into ``folder`` (default :func:`cache_dir`); returns the module's path."""
    import importlib
    import shutil
    import tempfile
    import warnings

    digest = source_digest()
    folder = folder or cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    target = module_path(group, digest, folder)
    sigs = collect_signatures(group)
    modname, names = EXPORTS[group]
    mod = importlib.import_module(modname)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba.pycc is "pending deprecation"; a build without it falls back to the JIT
        from numba.pycc import CC
    with tempfile.TemporaryDirectory(dir=folder, prefix=f"build-{digest}-") as tmp:
        cc = CC(module_name(group, digest))
        cc.output_dir = tmp
        cc.target_cpu = "host"  # as the JIT compiles: the same instructions, the same results
        cc.verbose = verbose
        for name in names:
            if len(sigs[name]) != 1:
                raise RuntimeError(f"{modname}.{name} compiled to {len(sigs[name])} signatures; the simulator must call it one way")
            cc.export(name, sigs[name][0])(getattr(mod, name).py_func)
        cc.compile()
        built = Path(tmp) / target.name
        os.replace(built, target)  # atomic: a process loading it sees the whole file or none
    for old in folder.glob(f"swarm_aot_{group}_*"):
        if digest not in old.name:
            old.unlink(missing_ok=True)  # modules, logs and marks of older sources
    for old in folder.glob("build-*"):
        if digest not in old.name:
            shutil.rmtree(old, ignore_errors=True)  # a builder of older sources that was killed
    return target


def _lock_path(group: str) -> Path:
    return cache_dir() / (module_name(group) + ".lock")


def _stale(lock: Path) -> bool:
    """A lock left by a builder that is gone (its pid, written in the lock, no longer runs) or too old."""
    try:
        if time.time() - lock.stat().st_mtime > LOCK_STALE_S:
            return True
        pid = int(lock.read_text() or "0")
    except (OSError, ValueError):
        return True
    if pid <= 0:
        return time.time() - lock.stat().st_mtime > 5.0  # being written
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def build_in_background(group: str = "sim") -> int | None:
    """Start a low-priority builder process for ``group`` unless a module is there, one is being built, a
    build of these sources failed before, or building is disabled; returns its pid or None."""
    if not enabled() or os.environ.get("SWARM_AOT_BUILD", "1") == "0" or module_path(group).exists():
        return None
    failed = cache_dir() / (module_name(group) + ".failed")
    if failed.exists():
        return None
    lock = _lock_path(group)
    try:
        if lock.exists() and _stale(lock):
            lock.unlink(missing_ok=True)
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return None
    except OSError:
        return None
    import subprocess

    log = open(cache_dir() / (module_name(group) + ".log"), "wb")  # noqa: SIM115 - handed to the child
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarm.compiled.aot", "build", "--group", group, "--lock", str(lock), "--nice"],
        stdin=subprocess.DEVNULL, stdout=log, stderr=log, start_new_session=True, close_fds=True,
    )  # fmt: skip
    os.write(fd, str(proc.pid).encode())
    os.close(fd)
    log.close()
    return proc.pid


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m swarm.compiled.aot", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="compile the kernel ahead of time for the current sources")
    b.add_argument("--group", default="sim", choices=sorted(EXPORTS))
    b.add_argument("--dir", help="output folder (default: the cache folder)")
    b.add_argument("--lock", help=argparse.SUPPRESS)
    b.add_argument("--nice", action="store_true", help=argparse.SUPPRESS)
    b.add_argument("--verbose", action="store_true")
    s = sub.add_parser("status", help="is a module built for the current sources?")
    s.add_argument("--group", default="sim", choices=sorted(EXPORTS))
    args = ap.parse_args(argv)
    if args.cmd == "status":
        path = module_path(args.group)
        print(f"{path}: {'built' if path.exists() else 'not built'}")
        return 0 if path.exists() else 1
    if args.nice:
        os.nice(10)
    folder = Path(args.dir) if args.dir else None
    try:
        t0 = time.monotonic()
        path = build(args.group, folder, verbose=args.verbose)
        print(f"built {path} in {time.monotonic() - t0:.1f} s")
        return 0
    except Exception as exc:  # recorded: the background build is not retried for these sources
        if args.lock:
            (cache_dir() / (module_name(args.group) + ".failed")).write_text(f"{type(exc).__name__}: {exc}\n")
        print(f"ahead-of-time build failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        if args.lock:
            Path(args.lock).unlink(missing_ok=True)


if __name__ == "__main__":
    sys.exit(main())
