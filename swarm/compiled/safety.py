"""The collision safety filter compiled: :func:`swarm.core.safety.filter_one` jitted unchanged.

swarm/core stays free of numba, so its scalar helpers (:data:`swarm.core.safety.SCALAR_HELPERS`) are
registered here with ``numba.extending.register_jitable`` and :func:`filter_one` is compiled from the
same Python source the numpy filter is tested against (docs/safety.md, "Cost of one call"). The
compiled laws (:func:`swarm.compiled.laws.agent_step`) call it between the controller (3.19) and the
observer (3.31).
"""

from __future__ import annotations

from numba import njit
from numba.extending import register_jitable

from swarm.core import safety as _core

_REGISTERED = getattr(_core, "_numba_registered", False)
if not _REGISTERED:  # once per process: numba keeps one overload per function
    for _helper in _core.SCALAR_HELPERS:
        register_jitable(_helper)
    _core._numba_registered = True  # type: ignore[attr-defined]

filter_one = njit(cache=True)(_core.filter_one)
"""(v_nom, ω_nom, ψ, rel_x, rel_y, psi_nbr, pdot_x, pdot_y, vel_known, count, par, v−, v+, ω−, ω+, q_ref x, y) →
(v, ω, status): :func:`swarm.core.safety.filter_one`, compiled."""

filter_step = njit(cache=True)(_core.filter_step)
""":func:`swarm.core.safety.filter_step` compiled: :data:`filter_one`'s arguments, then the agent's memory
(updated in place) and the tick dt (S9)."""
