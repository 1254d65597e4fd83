"""Inputs for timing one call of the safety filter (docs/safety.md, "Cost"), 8 neighbours on a ring:

    python -m timeit -s "from benchmarks.safety_call import filter_one, MODIFIED" "filter_one(*MODIFIED)"
    python -m timeit -s "from benchmarks.safety_call import compiled, MODIFIED; f = compiled()" "f(*MODIFIED)"

``NOMINAL``: every neighbour 6 m away (the nominal passes: one feasibility check). ``MODIFIED``: 2 m away
(one QP by enumeration). ``DEADLOCK``: 1.6 m (two QPs, the right-hand rule). ``INFEASIBLE``: 1 m, inside
the inflated discs (a QP that finds nothing, then the max-min LP).
"""

from __future__ import annotations

import math

import numpy as np

from swarm.core import safety
from swarm.core.safety import filter_one

M = 8
_PAR = safety.SafetyParams(enabled=True).vector()
_ANGLES = 2 * np.pi * np.arange(M) / M + 0.3


def case(radius_m: float) -> tuple:
    """Arguments of :func:`filter_one`: nominal (1 m/s, 0.3 rad/s), neighbours at ``radius_m`` facing this agent."""
    rx, ry = radius_m * np.cos(_ANGLES), radius_m * np.sin(_ANGLES)
    z = np.zeros(M)
    return (1.0, 0.3, 0.1, rx, ry, _ANGLES + math.pi, z, z.copy(), np.zeros(M, bool), M, _PAR, -2.0, 2.0, -2.0, 2.0, 0.0, 0.0)


NOMINAL, MODIFIED, DEADLOCK, INFEASIBLE = case(6.0), case(2.0), case(1.6), case(1.0)


def compiled():
    """:func:`filter_one` compiled by numba (helpers registered with ``register_jitable``), warmed on every case."""
    from numba import njit
    from numba.extending import register_jitable

    for f in safety.SCALAR_HELPERS:
        register_jitable(f)
    fn = njit(filter_one)
    for c, status in ((NOMINAL, safety.NOMINAL), (MODIFIED, safety.MODIFIED), (DEADLOCK, safety.DEADLOCK_BREAK), (INFEASIBLE, safety.INFEASIBLE)):
        assert fn(*c)[2] == status
    return fn
