"""numba's cache and the compiled laws in another file: a caller's cached machine code must not
outlive a change of the laws it inlined (swarm.compiled.key_cache_on_sources)."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

from swarm.compiled import laws, layout
from swarm.core import safety
from swarm.sim import kernel

CALLEE = "from numba import njit\n\n\n@njit(cache=True)\ndef f(x):\n    return x + {k}\n"
CALLER = (
    "import sys\nfrom pathlib import Path\n\nfrom numba import njit\n\nfrom swarm.compiled import key_cache_on_sources\n"
    "from a import f\n\n\n@njit(cache=True)\ndef g(x):\n    return 2.0 * f(x)\n\n\n"
    "if 'key' in sys.argv:\n    key_cache_on_sources((g,), (Path(__file__).with_name('a.py'),))\n"
    "print(g(1.0))\n"
)


def _run(folder: Path, *args: str) -> float:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(folder), str(Path(__file__).resolve().parents[2])])}
    env.pop("NUMBA_CACHE_DIR", None)
    done = subprocess.run([sys.executable, str(folder / "b.py"), *args], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return float(done.stdout)


def test_a_keyed_caller_recompiles_when_its_callee_file_changes(tmp_path: Path) -> None:
    for name, key in (("plain", ()), ("keyed", ("key",))):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "b.py").write_text(CALLER)
        (folder / "a.py").write_text(CALLEE.format(k=1.0))
        assert _run(folder, *key) == 4.0
        (folder / "a.py").write_text(CALLEE.format(k=2.0) + "# changed\n")  # other size: the callee's own cache is stale
        got = _run(folder, *key)
        if key:
            assert got == 6.0  # recompiled with the new callee
        else:
            assert got == 4.0  # numba's own stamp: the caller's old machine code still runs (why the key exists)


def _digest(*paths: Path) -> str:
    h = hashlib.sha256()
    for path in paths:
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def test_the_kernel_cache_is_keyed_on_the_laws_and_the_filter() -> None:
    digest = _digest(Path(laws.__file__), Path(layout.__file__), Path(safety.__file__))
    for fn in (kernel.run_block, kernel.run_exact_block, kernel.unicycle_step, kernel.guard_neighbours):
        stamp = fn._cache._cache_file._source_stamp  # numba.core.caching internals: what key_cache_on_sources sets
        assert isinstance(stamp, tuple) and stamp[1] == digest
    # the laws themselves read their parameter indices from layout.py and inline the filter of core/safety.py,
    # keyed once (by laws.py alone, whether or not the kernel is imported: one stamp in every kind of process)
    stamp = laws.agent_step._cache._cache_file._source_stamp
    assert isinstance(stamp, tuple) and not isinstance(stamp[0], tuple)
    assert stamp[-1] == _digest(Path(layout.__file__), Path(safety.__file__))
