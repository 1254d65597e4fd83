"""swarm/core stays pure: numpy and the standard library only — no I/O, clocks, zenoh, pymavlink, asyncio."""

import ast
import sys
from pathlib import Path

import swarm.core

FORBIDDEN = {"zenoh", "asyncio", "pymavlink", "time", "socket", "msgspec", "threading", "subprocess", "os", "datetime"}
ALLOWED_TOP = ({"numpy", "swarm"} | set(sys.stdlib_module_names)) - FORBIDDEN


def test_core_imports_only_numpy_and_the_standard_library():
    offenders = []
    for path in Path(swarm.core.__file__).parent.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for name in names:
                top = name.split(".")[0]
                if (
                    top in FORBIDDEN
                    or top not in ALLOWED_TOP
                    or (top == "swarm" and not (name.startswith("swarm.core") or name == "swarm.errors"))
                ):
                    offenders.append(f"{path.name}: {name}")
    assert offenders == []
