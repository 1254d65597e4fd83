"""The float parameter vector of the compiled laws (:func:`law_vector`, indices ``P_*``), without numba.

The compiled laws (:mod:`swarm.compiled.laws`, numba) read their gains from one float array; this
module builds it, so a caller can prepare a compiled call without importing numba (the simulator
on an ahead-of-time kernel, :mod:`swarm.compiled.aot`). numba reads ``P_*`` as constants: the
compiled laws' caches are keyed on this file (:func:`swarm.compiled.key_cache_on_sources`).
"""

from __future__ import annotations

import numpy as np

from swarm.core.state import LawParams

P_ALPHA1, P_ALPHA2, P_BETA1, P_BETA2, P_BETA3, P_BETA4, P_BETA5 = range(7)
P_GAMMA1, P_GAMMA2, P_GAMMA3, P_K_INT, P_K_HEAD, P_EPS = range(7, 13)
P_V_LO, P_V_HI, P_OM_LO, P_OM_HI, P_W_LO, P_W_HI, P_VV_LO, P_VV_HI, P_X_HI, P_TH_HI = range(13, 23)
# chapter 4: the order estimator (4.5), the flow exchange (4.4) and its weight reset (sec. 4.4.2)
P_C1, P_C2, P_DELTA, P_VARPI0, P_W_LOWER, P_W_UPPER, P_ZETA_EPS = range(23, 30)
N_PARAMS = 30

MODE_TRACKING, MODE_ROTATING, MODE_ROTATING_FLOWS = 0, 1, 2
"""``mode`` of the compiled laws: chapter 3; chapter 4 without the flow exchange (w_k constant, the Sim VII
baseline); chapter 4 with it (4.4), the weight reset of sec. 4.4.2 included."""
RANDOM_SPLIT = 4
"""Added to the simulator kernel's ``mode``: the flow partition is drawn at random (else split equally)."""


def law_mode(p: LawParams) -> int:
    """``MODE_*`` of the laws ``p``."""
    if p.mode != "rotating":
        return MODE_TRACKING
    return MODE_ROTATING_FLOWS if p.flow_exchange else MODE_ROTATING


def law_vector(p: LawParams) -> np.ndarray:
    """The float gains and saturation intervals of ``p`` as one array (indices ``P_*``)."""
    iv = p.intervals
    out = np.array(
        [
            p.alpha1, p.alpha2, p.beta1, p.beta2, p.beta3, p.beta4, p.beta5,
            p.gamma1, p.gamma2, p.gamma3, p.k_integrator, p.k_heading, p.eps_velocity,
            iv.v_lo, iv.v_hi, iv.omega_lo, iv.omega_hi, iv.W_lo, iv.W_hi, iv.V_lo, iv.V_hi, iv.X_hi, iv.vartheta_hi,
            p.c1, p.c2, p.delta, p.varpi0, p.w_lower, p.w_upper, p.zeta_eps,
        ],
        dtype=np.float64,
    )  # fmt: skip
    assert out.shape == (N_PARAMS,)
    return out
