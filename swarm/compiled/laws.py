"""One agent's compiled tick (chapters 3 and 4, the Sim V and VIII baselines), law by law.

:func:`agent_rates` composes, per tick of agent k, in scalar code with complex arithmetic:

| step                                          | function                   | numpy reference (swarm.core)     | equations   |
|-----------------------------------------------|----------------------------|----------------------------------|-------------|
| neighbour rows into the receiver's frame      | :func:`neighbour_view`     | ``laws.unpack_neighbours``       | Remark 3.5  |
| per-slot consensus terms                      | :func:`consensus_terms`    | :mod:`~swarm.core.estimators`    | (3.27)-(3.31) |
| their means over N̄_k                          | :func:`estimator_rates`    | :mod:`~swarm.core.estimators`    | (3.27)-(3.30) |
| phase errors, penalty, coupling (rotating)    | :func:`phase_terms`        | ``order.phase_penalty``, ``order_rates`` | Def. 4.1, (4.5) |
| penalty flow and its random split             | :func:`penalty_flow`       | ``order.penalty_flow``           | Def. 4.2    |
| weight rate                                   | :func:`weight_rate`        | ``order.weight_rate``            | (4.4)       |
| centre vector from the phase                  | :func:`center_from_phase`  | ``order.center_from_phase``      | (4.13)      |
| the rotating part together                    | :func:`order_terms`        | ``laws.agent_update``            | (4.4), (4.5), (4.13) |
| desired velocity                              | :func:`desired_velocity`   | ``control.desired_velocity``     | sec. 3.4.3  |
| its unicycle form                             | :func:`unicycle_form`      | ``control.unicycle_form``        | Remark 3.6  |
| position-error observer                       | :func:`observer_rate`      | ``estimators.error_observer_rate`` | (3.31), (4.12) |
| constrained controller                        | :func:`constrained_control` | ``control.constrained_control`` | (3.17), (3.19), (4.14) |
| integrator baseline (Sim VIII)                | :func:`integrator_control` | ``control.integrator_control``   | [16, 17]    |
| holding (no neighbours)                       | :func:`agent_rates`        | ``laws.agent_update``            | —           |
| collision safety filter (applied v to (3.31)) | :func:`agent_rates`        | ``safety.safety_filter`` in ``laws.agent_update`` | (S4)-(S7) |
| Euler step, weight reset                      | :func:`agent_step`         | ``euler_advance``, ``order.reset_weights`` | sec. 4.4.2 |
| published row: new state, this tick's rates   | :func:`publish_row`        | ``laws.pack_published``          | —           |
| counter-based draws (splits, resets, noise)   | :func:`uniform_draw`, :func:`normal_pair` | ``order.uniform_draw``, ``order.normal_pair`` | — |

:func:`agent_step` is one distributed tick (:func:`agent_rates`, then Euler); :func:`agent_tick` is an
agent process's tick on a flat state vector (:mod:`swarm.agent.runtime`);
:func:`swarm.sim.kernel.run_block` calls :func:`agent_step` for every seed and agent of a simulated
swarm and integrates the plant, and :func:`swarm.sim.kernel.run_exact_block` calls
:func:`agent_rates` at every RK4 stage. The numpy laws in ``swarm.core`` stay the reference; this
module mirrors their formulas and their order of operations, including numpy's summation order over
the neighbour axis (:func:`_sum_real`, :func:`_sum_complex`), and draws the same random numbers bit
for bit (SplitMix64 on uint64). ``tests/agent/test_compiled_tick.py`` and ``tests/sim/test_kernel.py``
check it against them, compiled and as plain Python (:func:`pure_python`).

Vectors are complex, matrices [α, β] complex pairs; ``row`` arrays are the :mod:`swarm.core.laws`
layout (indices ``R_*``), ``par`` the float parameters of :func:`law_vector` (indices ``P_*``,
:mod:`swarm.compiled.layout`), ``mode`` one of ``MODE_*``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numba import njit

from swarm import compiled
from swarm.compiled import layout
from swarm.compiled.layout import (  # noqa: F401 (law_vector, N_PARAMS, MODE_*: re-exported)
    MODE_ROTATING,
    MODE_ROTATING_FLOWS,
    MODE_TRACKING,
    N_PARAMS,
    P_ALPHA1,
    P_ALPHA2,
    P_BETA1,
    P_BETA2,
    P_BETA3,
    P_BETA4,
    P_BETA5,
    P_C1,
    P_C2,
    P_DELTA,
    P_EPS,
    P_GAMMA1,
    P_GAMMA2,
    P_GAMMA3,
    P_K_HEAD,
    P_K_INT,
    P_OM_HI,
    P_OM_LO,
    P_TH_HI,
    P_V_HI,
    P_V_LO,
    P_VARPI0,
    P_VV_HI,
    P_VV_LO,
    P_W_HI,
    P_W_LO,
    P_W_LOWER,
    P_W_UPPER,
    P_X_HI,
    P_ZETA_EPS,
    law_vector,
)
from swarm.compiled.safety import filter_step
from swarm.core import laws
from swarm.core import safety as core_safety

# row layout of swarm.core.laws (checked at import: the compiled laws index rows by these numbers)
R_D, R_PHI, R_V, R_VD, R_PSI, R_PSID, R_THETA, R_W = range(8)
R_C, R_Z, R_ZD, R_E = 8, 10, 12, 14  # (re, im) pairs of ĉ, ẑ, ẑ̇, ê
R_G, R_GD, R_GDD = 16, 20, 24  # (α re, α im, β re, β im) of Ĝ, Ĝ̇, Ĝ̈
WIDTH = 28
if (
    laws.SCALARS != ("d_star", "phi_star", "v_hat", "v_hat_dot", "psi_hat", "psi_hat_dot", "theta_hat", "w")
    or laws.VECTORS != ("c_hat", "z_hat", "z_hat_dot", "e_hat")
    or laws.MATRICES != ("G_hat", "G_hat_dot", "G_hat_ddot")
    or (laws.VEC_BLOCK.start, laws.MAT_BLOCK.start, laws.WIDTH) != (R_C, R_G, WIDTH)
):  # pragma: no cover - a change of the row layout must be made here too
    raise ImportError("swarm.compiled.laws: the row layout of swarm.core.laws changed; update the row indices R_*")

# the flat state vector of :func:`agent_tick`: ĉ, ẑ (re, im); v̂, ψ̂; Ĝ, Ĝ̇ (α re, α im, β re, β im); ê (re, im); θ̂, w, ϖ̂
ST_C, ST_Z, ST_V, ST_PSI, ST_G, ST_GD, ST_E, ST_THETA, ST_W, ST_VARPI = 0, 2, 4, 5, 6, 10, 14, 16, 17, 18
N_STATE = 19


@njit(cache=True, inline="always")
def _sum_real(buf, m):
    """Σ buf[:m] in the order of numpy's ``add.reduce`` over a contiguous axis of float64: sequential
    below 8 terms, else 8 interleaved partial sums combined pairwise, then the tail (up to 128 terms)."""
    if m < 8:
        res = 0.0
        for i in range(m):
            res += buf[i]
        return res
    r0, r1, r2, r3, r4, r5, r6, r7 = buf[0], buf[1], buf[2], buf[3], buf[4], buf[5], buf[6], buf[7]
    i = 8
    while i < m - m % 8:
        r0 += buf[i]
        r1 += buf[i + 1]
        r2 += buf[i + 2]
        r3 += buf[i + 3]
        r4 += buf[i + 4]
        r5 += buf[i + 5]
        r6 += buf[i + 6]
        r7 += buf[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < m:
        res += buf[i]
        i += 1
    return res


@njit(cache=True, inline="always")
def _sum_complex(buf, m):
    """Σ buf[:m] in the order of numpy's ``add.reduce`` over a contiguous complex128 axis: sequential
    below 4 terms, else 4 interleaved partial sums combined pairwise, then the tail (up to 64 terms)."""
    if m < 4:
        res = 0j
        for i in range(m):
            res += buf[i]
        return res
    a0, a1, a2, a3 = buf[0], buf[1], buf[2], buf[3]
    i = 4
    while i < m - m % 4:
        a0 += buf[i]
        a1 += buf[i + 1]
        a2 += buf[i + 2]
        a3 += buf[i + 3]
        i += 4
    res = complex((a0.real + a1.real) + (a2.real + a3.real), (a0.imag + a1.imag) + (a2.imag + a3.imag))
    while i < m:
        res += buf[i]
        i += 1
    return res


# -- chapter 4 (rotating): counter-based draws, phase penalty and flow exchange, order estimator ----------
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


@njit(cache=True)
def _splitmix64(x):
    """The SplitMix64 finaliser of :func:`swarm.core.order._splitmix64` on one uint64 (wrapping)."""
    z = x + _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


@njit(cache=True)
def uniform_draw(seed, stream, agent, step, other):
    """:func:`swarm.core.order.uniform_draw` for one (seed, stream, agent, step, other): the same bits."""
    h = _splitmix64(np.uint64(seed) ^ (np.uint64(stream) << np.uint64(56)))
    h = _splitmix64(h ^ np.uint64(agent))
    h = _splitmix64(h ^ np.uint64(step))
    h = _splitmix64(h ^ np.uint64(other))
    return np.float64(h >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def normal_pair(seed, stream, agent, step, other):
    """:func:`swarm.core.order.normal_pair`: two independent standard normals (Box-Muller over two draws)."""
    u1 = uniform_draw(seed, stream, agent, step, 2 * other)
    u2 = uniform_draw(seed, stream, agent, step, 2 * other + 1)
    radius = math.sqrt(-2.0 * math.log(1.0 - u1))
    angle = 2.0 * math.pi * u2
    return radius * math.cos(angle), radius * math.sin(angle)


@njit(cache=True)
def split_index(t_s, period_s):
    """:func:`swarm.core.order.split_index`: which random flow partition holds at swarm time ``t_s``."""
    return np.int64(math.floor(t_s / period_s + 1e-9))


@njit(cache=True)
def phase_terms(rows, idx, O_rel, mask, theta_k, phi_k, w_k, t_cos, t_sin):
    """Per slot of N_k (not slot 0, the reference; 0 elsewhere): 1 − cos θ̃_kj (Def. 4.1) into ``t_cos`` and
    (w_k + w_j) sin θ̃_kj (4.5) into ``t_sin``, θ̃_kj = (θ̂_k − (θ̂_j − O_kj)) − (φ*_k − φ*_j) as
    :func:`swarm.core.order.phase_errors`. Returns ζ_k (Def. 4.1) and the coupling sum of (4.5), summed in numpy's order."""
    M = mask.shape[0]
    for m in range(M):
        if m == 0 or not mask[m]:
            t_cos[m] = 0.0
            t_sin[m] = 0.0
            continue
        row = rows[idx[m]]
        tt = (theta_k - (row[R_THETA] - O_rel[m])) - (phi_k - row[R_PHI])
        t_cos[m] = 1.0 - math.cos(tt)
        t_sin[m] = (w_k + row[R_W]) * math.sin(tt)
    return _sum_real(t_cos, M), _sum_real(t_sin, M)


@njit(cache=True)
def penalty_flow(w_k, zeta, w_lower, split, mask, flows_out, t_s):
    """Def. 4.2 and the exchange (:func:`swarm.core.order.penalty_flow`): Φ_k = max(w_k − w̲, 0) ζ_k,
    f_kj = Φ_k · s_j / Σ s over N_k (0 if the sum is 0) into ``flows_out``; ``t_s`` scratch. Returns Φ_k."""
    M = mask.shape[0]
    d = w_k - w_lower
    Phi = (d if not d < 0.0 else 0.0) * zeta  # np.maximum: NaN propagates
    for m in range(M):
        x = split[m]
        t_s[m] = (x if not x < 0.0 else 0.0) if (m > 0 and mask[m]) else 0.0
    total = _sum_real(t_s, M)
    for m in range(M):
        flows_out[m] = Phi * (t_s[m] / total if total > 0.0 else 0.0)
    return Phi


@njit(cache=True)
def weight_rate(zeta, Phi, flow_in, mask, delta, zeta_eps, t_s):
    """(4.4) (:func:`swarm.core.order.weight_rate`): ẇ_k = δ (Σ_{j∈N_k} f_jk − Φ_k)/ζ_k if ζ_k > ζ_eps, else 0."""
    M = mask.shape[0]
    for m in range(M):
        t_s[m] = flow_in[m] if (m > 0 and mask[m]) else 0.0
    inflow = _sum_real(t_s, M)
    if zeta > zeta_eps:
        return delta * (inflow - Phi) / zeta
    return 0.0


@njit(cache=True, inline="always")
def center_from_phase(theta, varpi, varpi_dot):
    """(4.13) (:func:`swarm.core.order.center_from_phase`): ĉ = u(θ̂), ẑ = iϖ̂ ĉ, ẑ̇ = (iϖ̂̇ − ϖ̂²) ĉ."""
    c = complex(math.cos(theta), math.sin(theta))
    return c, complex(0.0, varpi) * c, (complex(0.0, varpi_dot) - varpi * varpi) * c


@njit(cache=True)
def order_terms(rows, idx, O_rel, mask, theta_k, phi_k, varpi_k, w_k, flow_in, split, par, flow_exchange, flows_out, t_rot):
    """The rotating part of :func:`swarm.core.laws.agent_update` for one agent: ζ_k (Def. 4.1), with
    ``flow_exchange`` the flows f_kj handed out (into ``flows_out``, Def. 4.2) and ẇ_k (4.4) (else
    none and 0), the order estimator (4.5) and the centre vector from the phase (4.13). ``t_rot``
    (3, ≥ M) scratch. Returns θ̂̇_k, ϖ̂̇_k, ẇ_k, then ĉ_k, ẑ_k, ẑ̇_k as the laws use them."""
    M = mask.shape[0]
    zeta, coupling = phase_terms(rows, idx, O_rel, mask, theta_k, phi_k, w_k, t_rot[0], t_rot[1])
    w_dot = 0.0
    if flow_exchange:
        Phi = penalty_flow(w_k, zeta, par[P_W_LOWER], split, mask, flows_out, t_rot[2])
        w_dot = weight_rate(zeta, Phi, flow_in, mask, par[P_DELTA], par[P_ZETA_EPS], t_rot[2])
    else:
        for m in range(M):
            flows_out[m] = 0.0
    varpi_dot = -par[P_C1] * (varpi_k - par[P_VARPI0]) - par[P_C2] * coupling  # (4.5)
    c_used, z_used, z_dot = center_from_phase(theta_k, varpi_k, varpi_dot)
    return varpi_k, varpi_dot, w_dot, c_used, z_used, z_dot


@njit(cache=True)
def reset_weight(w, w_lower, w_upper, draw):
    """Sec. 4.4.2 (:func:`swarm.core.order.reset_weights`): back to w̲ + draw (w̄ − w̲) at w̄, and at least w̲."""
    if w >= w_upper:
        w = w_lower + draw * (w_upper - w_lower)
    return w if not w < w_lower else w_lower  # np.maximum: NaN propagates


@njit(cache=True)
def slot_rotations(rows, idx, O_rel, mask, phi_k, rot_rel, rot_phi):
    """The two turns of each slot in use (``mask`` nonzero) that :func:`consensus_terms` applies, into
    ``rot_rel`` (M) ℂ: e^{−iO_kj} (Remark 3.5), and ``rot_phi`` (M) ℂ: e^{i(φ*_k − φ*_j)} (3.27), φ*_j
    read from ``rows[idx[m]]``. A caller whose O_kj and rows hold still over ticks (the simulator's
    kernel) may keep them instead of calling this each tick: the values are the same bit for bit."""
    M = mask.shape[0]
    for m in range(M):
        if mask[m]:
            o = O_rel[m]
            rot_rel[m] = complex(math.cos(-o), math.sin(-o))
            ph = phi_k - rows[idx[m]][R_PHI]
            rot_phi[m] = complex(math.cos(ph), math.sin(ph))


@njit(cache=True, inline="always")
def neighbour_view(row, rot):
    """Remark 3.5: neighbour j's published ``row`` (in j's frame) seen in k's frame, O_kj = O_k − O_j,
    ``rot`` = e^{−iO_kj} (:func:`slot_rotations`).

    Vectors turn by e^{−iO_kj}; a matrix [α, β] keeps α and turns β by e^{−2iO_kj}. Returns d*_j, φ*_j,
    ĉ_j, ẑ_j, ẑ̇_j, ê_j, then (α, β) of Ĝ_j, Ĝ̇_j, Ĝ̈_j.
    """
    rot2 = rot * rot  # e^{−2iO_kj}
    n_c = complex(row[R_C], row[R_C + 1]) * rot
    n_z = complex(row[R_Z], row[R_Z + 1]) * rot
    n_zd = complex(row[R_ZD], row[R_ZD + 1]) * rot
    n_e = complex(row[R_E], row[R_E + 1]) * rot
    n_Ga = complex(row[R_G], row[R_G + 1])
    n_Gb = complex(row[R_G + 2], row[R_G + 3]) * rot2
    n_Gda = complex(row[R_GD], row[R_GD + 1])
    n_Gdb = complex(row[R_GD + 2], row[R_GD + 3]) * rot2
    n_Gdda = complex(row[R_GDD], row[R_GDD + 1])
    n_Gddb = complex(row[R_GDD + 2], row[R_GDD + 3]) * rot2
    return row[R_D], row[R_PHI], n_c, n_z, n_zd, n_e, n_Ga, n_Gb, n_Gda, n_Gdb, n_Gdda, n_Gddb


@njit(cache=True, inline="always")
def consensus_terms(rows, idx, O_rel, r_rel, mask, rot_rel, rot_phi, phi_k, c_k, z_k, v_k, p_k, Ga_k, Gb_k, Gda_k, Gdb_k, par, t_v,
                    t_psi, t_c, t_e):  # fmt: skip
    """The per-neighbour terms of (3.27)-(3.31) into ``t_v``, ``t_psi``, ``t_c``, ``t_e`` (0 where masked out).

    Slot m (of M = ``mask.size``) reads ``rows[idx[m]]`` (in the sender's frame, :func:`neighbour_view`),
    ``O_rel[m]`` = O_kj, ``r_rel[m]`` = r_jk^k (own frame) and the slot's turns ``rot_rel[m]`` =
    e^{−iO_kj}, ``rot_phi[m]`` = e^{i(φ*_k − φ*_j)} (:func:`slot_rotations`); masked-out slots are not read. The terms
    of (3.30) are summed here, in slot order. Returns |N̄_k| and the two sums of (3.30).

    ``mask`` may hold weights in [0, 1] instead (a float array; ``swarm.core.laws.agent_update``'s
    ``nbr.weight``): each slot's terms are then scaled by its weight, and the count is Σ_j w_j. A
    weight of exactly 1 leaves a term as it is, so weights in {0, 1} compute what the mask does.
    """
    M = mask.shape[0]
    a1, a2 = par[P_ALPHA1], par[P_ALPHA2]
    b1, b2, b3, b4 = par[P_BETA1], par[P_BETA2], par[P_BETA3], par[P_BETA4]
    own_c = a1 * z_k + a2 * c_k
    own_G_a = b3 * Gda_k + b4 * Ga_k
    own_G_b = b3 * Gdb_k + b4 * Gb_k
    count = 0
    sum_G_a = 0j
    sum_G_b = 0j
    for m in range(M):
        wgt = mask[m]
        if not wgt:
            t_v[m] = 0.0
            t_psi[m] = 0.0
            t_c[m] = 0j
            t_e[m] = 0j
            continue
        count += wgt
        row = rows[idx[m]]
        O_kj = O_rel[m]
        n_d, _, n_c, n_z, n_zd, n_e, n_Ga, n_Gb, n_Gda, n_Gdb, n_Gdda, n_Gddb = neighbour_view(row, rot_rel[m])  # φ*_j: in rot_phi
        # (3.28), (3.29): v̂̇_j + β1 (v̂_j − v̂_k), ψ̂̇_j + β2 (ψ̂_j − ψ̂_k), ψ̂_j already shifted by −O_kj
        t_v[m] = row[R_VD] + b1 * (row[R_V] - v_k)
        t_psi[m] = row[R_PSID] + b2 * ((row[R_PSI] - O_kj) - p_k)
        # (3.27): R(φ*_kj)(ẑ̇_j + α1 ẑ_j + α2 ĉ_j) − (α1 ẑ_k + α2 ĉ_k)
        t_c[m] = rot_phi[m] * (n_zd + a1 * n_z + a2 * n_c) - own_c  # rot_phi[m] = e^{i(φ*_k − φ*_j)}
        # (3.30): Ĝ̈_j + β3 Ĝ̇_j + β4 Ĝ_j − (β3 Ĝ̇_k + β4 Ĝ_k), summed in slot order
        term_G_a = n_Gdda + b3 * n_Gda + b4 * n_Ga - own_G_a
        term_G_b = n_Gddb + b3 * n_Gdb + b4 * n_Gb - own_G_b
        # (3.31): ê_j + r_jk − d*_j Ĝ_j ĉ_j
        t_e[m] = n_e + r_rel[m] - n_d * (n_Ga * n_c + n_Gb * n_c.conjugate())
        if wgt != 1.0:  # a weighted slot (never a mask's: True == 1.0)
            t_v[m] *= wgt
            t_psi[m] *= wgt
            t_c[m] *= wgt
            t_e[m] *= wgt
            term_G_a *= wgt
            term_G_b *= wgt
        sum_G_a += term_G_a
        sum_G_b += term_G_b
    return count, sum_G_a, sum_G_b


@njit(cache=True, inline="always")
def estimator_rates(count, sum_G_a, sum_G_b, t_v, t_psi, t_c, M):
    """The means over N̄_k of (3.27)-(3.30): v̂̇_k (3.28), ψ̂̇_k (3.29), Ĝ̈_k (α, β) (3.30) and the ẑ̇_k of
    the center vector (3.27). With no neighbour (``count`` 0) the sums are 0 and so are the rates."""
    inv_n = 1.0 / max(count, 1)
    v_dot = _sum_real(t_v, M) * inv_n
    psi_dot = _sum_real(t_psi, M) * inv_n
    Gdd_a = sum_G_a * inv_n
    Gdd_b = sum_G_b * inv_n
    z_dot = _sum_complex(t_c, M) * inv_n
    return v_dot, psi_dot, Gdd_a, Gdd_b, z_dot


@njit(cache=True, inline="always")
def desired_velocity(d_k, c_k, z_k, v_k, p_k, Ga_k, Gb_k, Gda_k, Gdb_k, z_dot, v_dot, psi_dot, Gdd_a, Gdd_b):
    """Sec. 3.4.3: w_k = v̂_k u(ψ̂_k) + d*_k (Ĝ_k ẑ_k + Ĝ̇_k ĉ_k) and its derivative ẇ_k.

    Returns w_k, ẇ_k, u(ψ̂_k) and the feed-forward d*_k (Ĝ_k ẑ_k + Ĝ̇_k ĉ_k), which the observer reuses.
    """
    u = complex(math.cos(p_k), math.sin(p_k))  # u(ψ̂_k)
    Gz = Ga_k * z_k + Gb_k * z_k.conjugate()
    Gdc = Gda_k * c_k + Gdb_k * c_k.conjugate()
    feed_fwd = d_k * (Gz + Gdc)  # d*_k (Ĝ_k ẑ_k + Ĝ̇_k ĉ_k)
    w = v_k * u + feed_fwd
    Gzd = Ga_k * z_dot + Gb_k * z_dot.conjugate()
    Gdz = Gda_k * z_k + Gdb_k * z_k.conjugate()
    Gddc = Gdd_a * c_k + Gdd_b * c_k.conjugate()
    w_dot = complex(v_dot, v_k * psi_dot) * u + d_k * (Gzd + 2.0 * Gdz + Gddc)
    return w, w_dot, u, feed_fwd


@njit(cache=True, inline="always")
def unicycle_form(w, w_dot, eps2):
    """Remark 3.6: v̌ = |w|, ω̌ = (w × ẇ)/|w|² (|w|² floored at ε²), ψ̌ = ∠w."""
    speed2 = w.real * w.real + w.imag * w.imag
    omega_check = (w.conjugate() * w_dot).imag / max(speed2, eps2)
    v_check = math.sqrt(speed2)
    psi_check = math.atan2(w.imag, w.real)
    return v_check, omega_check, psi_check


@njit(cache=True, inline="always")
def observer_rate(t_e, M, count, d_k, Ga_k, Gb_k, c_k, e_k, v_k, u, feed_fwd, b5):
    """(3.31) without its −v_k u(ψ_k) term (the controller's v is not known yet):
    β5 Σ_j (ê_j + r_jk − d*_j Ĝ_j ĉ_j + d*_k Ĝ_k ĉ_k − ê_k) + v̂_k u(ψ̂_k) + d*_k (Ĝ_k ẑ_k + Ĝ̇_k ĉ_k)."""
    own_e = d_k * (Ga_k * c_k + Gb_k * c_k.conjugate()) - e_k
    consensus = _sum_complex(t_e, M) + count * own_e
    return b5 * consensus + v_k * u + feed_fwd


@njit(cache=True, inline="always")
def constrained_control(e_k, psi_own, u_own, v_check, omega_check, psi_check, par, saturate):
    """(3.17) and the constrained controller (3.19), then the final clamp to [v−, v+] × [ω−, ω+].

    x̃ + iỹ = e^{−iψ_k} ê_k (``u_own`` = u(ψ_k) = e^{iψ_k}, so e^{−iψ_k} is its conjugate: cos and sin of
    −ψ_k are those of ψ_k, the sine negated, bit for bit), ψ̃ = ψ̌ − ψ_k wrapped to (−π, π]; ``saturate``
    False drops every sat (the Sim V baseline). Returns v, ω and whether the final clamp changed either.
    """
    g1, g2, g3 = par[P_GAMMA1], par[P_GAMMA2], par[P_GAMMA3]
    pi = math.pi
    tau = 2.0 * math.pi
    # (3.17)
    body = u_own.conjugate() * e_k
    x_t = body.real
    y_t = body.imag
    psi_t = (psi_check - psi_own + pi) % tau - pi
    if psi_t == -pi:
        psi_t = pi
    cos_t = math.cos(psi_t)
    sin_t = math.sin(psi_t)
    # (3.19)
    if saturate:
        sv = min(max(v_check, par[P_VV_LO]), par[P_VV_HI])
        sw = min(max(omega_check, par[P_W_LO]), par[P_W_HI])
        turn = min(max(g2 * sin_t, -par[P_TH_HI]), par[P_TH_HI])
        push = min(max(g3 * x_t, -par[P_X_HI]), par[P_X_HI])
    else:
        sv = v_check
        sw = omega_check
        turn = g2 * sin_t
        push = g3 * x_t
    omega = sw + sv * y_t * (2.0 - cos_t) / (g1 + 0.5 * (x_t * x_t + y_t * y_t)) + turn
    v = sv * cos_t + push
    clamped = False
    if saturate:
        v_out = min(max(v, par[P_V_LO]), par[P_V_HI])
        om_out = min(max(omega, par[P_OM_LO]), par[P_OM_HI])
        clamped = (v_out != v) or (om_out != omega)
        v = v_out
        omega = om_out
    return v, omega, clamped


@njit(cache=True)
def integrator_control(w, w_dot, e_k, e_dot_free, psi_own, u_own, par, eps2):
    """The Sim VIII baseline [16, 17]: μ = w + k_p ê, v = μ·u(ψ), ω = (μ × μ̇)/|μ|² + k_ψ sin(∠μ − ψ);
    ``u_own`` = u(ψ_k)."""
    k_int, k_head = par[P_K_INT], par[P_K_HEAD]
    mu = w + k_int * e_k
    v = (u_own.conjugate() * mu).real
    mu_dot = w_dot + k_int * (e_dot_free - v * u_own)
    speed2_mu = mu.real * mu.real + mu.imag * mu.imag
    omega = (mu.conjugate() * mu_dot).imag / max(speed2_mu, eps2) + k_head * math.sin(math.atan2(mu.imag, mu.real) - psi_own)
    return v, omega


@njit(cache=True, inline="always")
def publish_row(out, d_k, phi_k, theta_k, w_k, c, z, z_dot, v, v_dot, p, psi_dot, e, Ga, Gb, Gda, Gdb, Gdd_a, Gdd_b):
    """What k publishes for tick n+1 into ``out`` (WIDTH,), as :func:`swarm.core.laws.pack_published`
    packs it: the new state with ẑ̇ as used and the other rates as applied (θ̂, w unchanged in tracking)."""
    out[R_D] = d_k
    out[R_PHI] = phi_k
    out[R_V] = v
    out[R_VD] = v_dot
    out[R_PSI] = p
    out[R_PSID] = psi_dot
    out[R_THETA] = theta_k
    out[R_W] = w_k
    out[R_C], out[R_C + 1] = c.real, c.imag
    out[R_Z], out[R_Z + 1] = z.real, z.imag
    out[R_ZD], out[R_ZD + 1] = z_dot.real, z_dot.imag
    out[R_E], out[R_E + 1] = e.real, e.imag
    out[R_G], out[R_G + 1], out[R_G + 2], out[R_G + 3] = Ga.real, Ga.imag, Gb.real, Gb.imag
    out[R_GD], out[R_GD + 1], out[R_GD + 2], out[R_GD + 3] = Gda.real, Gda.imag, Gdb.real, Gdb.imag
    out[R_GDD], out[R_GDD + 1], out[R_GDD + 2], out[R_GDD + 3] = Gdd_a.real, Gdd_a.imag, Gdd_b.real, Gdd_b.imag


@njit(cache=True, inline="always")
def agent_rates(rows, idx, O_rel, r_rel, mask, d_k, phi_k, psi_own, x, par, saturate, integrator, mode, flow, scratch, guard):
    """One agent's laws, as :func:`swarm.core.laws.agent_update`: every state derivative and the command.

    Slots as in :func:`consensus_terms`; ``psi_own``: own heading in own frame; ``x``: the agent's state
    (ĉ, ẑ, v̂, ψ̂, Ĝ α, Ĝ β, Ĝ̇ α, Ĝ̇ β, ê, θ̂, ϖ̂, w); ``integrator``: the Sim VIII baseline instead of
    (3.19); ``mode``: ``MODE_*``; ``flow`` (chapter 4; tracking reads none): the flows f_jk received
    (M), the fractions partitioning Φ_k (M), and where the f_kj handed out go (M), (4.4)-(4.5),
    (4.13); ``scratch``: ``t_v``, ``t_psi`` (M), ``t_c``, ``t_e`` (M) ℂ, ``t_rot`` (3, M), then the slots'
    turns ``rot_rel``, ``rot_phi`` (M) ℂ, filled by the caller (:func:`slot_rotations`). A holding
    agent (no neighbours) has every rate 0 and a nominal v = ω = 0. ``guard``: (``guard_on``,
    ``g_par``, ``g_x``, ``g_y``, ``g_psi``, ``g_count``, ``g_pdx``, ``g_pdy``, ``g_vel``, ``g_mem``, ``g_dt``, ``g_err``): with
    ``guard_on`` the collision filter :func:`swarm.core.safety.filter_step` with ``g_par``
    (:meth:`swarm.core.safety.SafetyParams.vector`) on the first ``g_count`` sensed agents: r_jk^k
    (``g_x``, ``g_y``, m), their headings in own frame ``g_psi``, look-ahead velocities ``g_pdx``,
    ``g_pdy`` where ``g_vel``, the agent's filter memory ``g_mem`` (updated in place, (S9)) and the tick
    ``g_dt`` it is held for, each sensed agent's |ê_j| ``g_err`` (S12, +inf: no row); the observer (3.31) then uses the filtered v, as
    :func:`swarm.core.laws.agent_update` does. Returns the rates of v̂, ψ̂, Ĝ (α, β), Ĝ̇ (α, β), ĉ, ẑ,
    ê, θ̂, ϖ̂, w, then ẑ̇_k as the laws used it (published), v, ω, holding, clamp active, the filter's
    status (0 when off).

    Arguments come in tuples: a call of more than 30 arguments is compiled by CPython as a call
    with ``*args`` (CALL_FUNCTION_EX), which numba executes by building and unpacking a tuple,
    array references and all, at every call (measured: a quarter more instructions per tick).
    """
    c_k, z_k, v_k, p_k, Ga_k, Gb_k, Gda_k, Gdb_k, e_k, theta_k, varpi_k, w_k = x
    flow_in, split, flows_out = flow
    t_v, t_psi, t_c, t_e, t_rot, rot_rel, rot_phi = scratch
    guard_on, g_par, g_x, g_y, g_psi, g_count, g_pdx, g_pdy, g_vel, g_mem, g_dt, g_err = guard
    M = mask.shape[0]
    eps = par[P_EPS]
    eps2 = eps * eps
    count, sum_G_a, sum_G_b = consensus_terms(rows, idx, O_rel, r_rel, mask, rot_rel, rot_phi, phi_k, c_k, z_k, v_k, p_k, Ga_k, Gb_k,
                                              Gda_k, Gdb_k, par, t_v, t_psi, t_c, t_e)
    holding = count == 0
    v_dot, psi_dot, Gdd_a, Gdd_b, z_dot = estimator_rates(count, sum_G_a, sum_G_b, t_v, t_psi, t_c, M)
    c_use, z_use = c_k, z_k  # tracking: the estimates of (3.27)
    th_dot = 0.0
    vp_dot = 0.0
    wt_dot = 0.0
    if mode != MODE_TRACKING:  # chapter 4: ĉ, ẑ, ẑ̇ from the phase (4.13), not integrated
        th_dot, vp_dot, wt_dot, c_use, z_use, z_dot = order_terms(rows, idx, O_rel, mask, theta_k, phi_k, varpi_k, w_k, flow_in, split,
                                                                  par, mode == MODE_ROTATING_FLOWS, flows_out, t_rot)
    w, w_dot, u, feed_fwd = desired_velocity(d_k, c_use, z_use, v_k, p_k, Ga_k, Gb_k, Gda_k, Gdb_k, z_dot, v_dot, psi_dot, Gdd_a, Gdd_b)
    v_check, omega_check, psi_check = unicycle_form(w, w_dot, eps2)
    e_dot_free = observer_rate(t_e, M, count, d_k, Ga_k, Gb_k, c_use, e_k, v_k, u, feed_fwd, par[P_BETA5])
    u_own = complex(math.cos(psi_own), math.sin(psi_own))  # u(ψ_k)
    clamped = False
    if integrator:
        v, omega = integrator_control(w, w_dot, e_k, e_dot_free, psi_own, u_own, par, eps2)
    else:
        v, omega, clamped = constrained_control(e_k, psi_own, u_own, v_check, omega_check, psi_check, par, saturate)
    if 0 < count < 1:  # weights summing below 1: the command fades with the data (laws.agent_update)
        v = min(max(v * count, par[P_V_LO]), par[P_V_HI])
        omega = min(max(omega * count, par[P_OM_LO]), par[P_OM_HI])
    if holding:  # no neighbours: the nominal is to stand still
        v = 0.0
        omega = 0.0
    status = 0
    if guard_on:  # (S4)-(S7) in the box of (3.19); the observer below sees the command applied
        q_ref = 0j  # (S7): the look-ahead velocity on the target, (sat v̌ + i l sat ω̌) e^{iψ̌} (0 while holding)
        if not holding:
            sv = min(max(v_check, par[P_VV_LO]), par[P_VV_HI])
            sw = min(max(omega_check, par[P_W_LO]), par[P_W_HI])
            q_ref = complex(sv, g_par[core_safety.P_LOOK] * sw) * complex(math.cos(psi_check), math.sin(psi_check))
        v, omega, status = filter_step(v, omega, psi_own, g_x, g_y, g_psi, g_pdx, g_pdy, g_vel, g_count, g_par,
                                       par[P_V_LO], par[P_V_HI], par[P_OM_LO], par[P_OM_HI], q_ref.real, q_ref.imag, g_mem, g_dt,
                                       abs(e_k), g_err)
    e_dot = e_dot_free - v * u_own  # (3.31): its −v_k u(ψ_k) term

    # -- holding: no neighbours ⇒ frozen estimates --
    c_dot = z_k
    z_dot_state = z_dot
    if mode != MODE_TRACKING:
        c_dot = 0j
        z_dot_state = 0j
    Gd_a, Gd_b = Gda_k, Gdb_k
    if holding:
        c_dot = 0j
        z_dot_state = 0j
        v_dot = 0.0
        psi_dot = 0.0
        Gd_a = 0j
        Gd_b = 0j
        Gdd_a = 0j
        Gdd_b = 0j
        e_dot = 0j
        th_dot = 0.0
        vp_dot = 0.0
        wt_dot = 0.0
    return (v_dot, psi_dot, Gd_a, Gd_b, Gdd_a, Gdd_b, c_dot, z_dot_state, e_dot, th_dot, vp_dot, wt_dot, z_dot, v, omega,
            holding, clamped, status)


@njit(cache=True, inline="always")
def agent_step(rows, idx, O_rel, r_rel, mask, d_k, phi_k, psi_own, x, dt, par, saturate, integrator, mode, w_draw, out, flow, scratch,
               guard):  # fmt: skip
    """One agent's tick: :func:`agent_rates`, the Euler step, the weight reset (chapter 4 with flows,
    ``w_draw`` its draw), and the published row into ``out`` (WIDTH,).

    Arguments as in :func:`agent_rates`. Returns the new state (the layout of ``x``), then v, ω,
    holding, clamp active, the filter's status.
    """
    c_k, z_k, v_k, p_k, Ga_k, Gb_k, Gda_k, Gdb_k, e_k, theta_k, varpi_k, w_k = x
    (v_dot, psi_dot, Gd_a, Gd_b, Gdd_a, Gdd_b, c_dot, z_dot_state, e_dot, th_dot, vp_dot, wt_dot, z_dot, v, omega,
     holding, clamped, status) = agent_rates(rows, idx, O_rel, r_rel, mask, d_k, phi_k, psi_own, x, par, saturate, integrator, mode,
                                             flow, scratch, guard)  # fmt: skip

    # -- Euler step of the estimates --
    c_new = c_k + dt * c_dot
    z_new = z_k + dt * z_dot_state
    v_new = v_k + dt * v_dot
    p_new = p_k + dt * psi_dot
    Ga_new = Ga_k + dt * Gd_a
    Gb_new = Gb_k + dt * Gd_b
    Gda_new = Gda_k + dt * Gdd_a
    Gdb_new = Gdb_k + dt * Gdd_b
    e_new = e_k + dt * e_dot
    theta_new = theta_k + dt * th_dot
    varpi_new = varpi_k + dt * vp_dot
    w_new = w_k + dt * wt_dot
    c_pub, z_pub = c_new, z_new
    if mode == MODE_ROTATING_FLOWS:
        w_new = reset_weight(w_new, par[P_W_LOWER], par[P_W_UPPER], w_draw)
    if mode != MODE_TRACKING:  # what a rotating agent publishes: ĉ, ẑ of its new phase (4.13)
        c_pub, z_pub, _ = center_from_phase(theta_new, varpi_new, 0.0)

    publish_row(out, d_k, phi_k, theta_new, w_new, c_pub, z_pub, z_dot, v_new, v_dot, p_new, psi_dot, e_new,
                Ga_new, Gb_new, Gda_new, Gdb_new, Gdd_a, Gdd_b)
    x_new = (c_new, z_new, v_new, p_new, Ga_new, Gb_new, Gda_new, Gdb_new, e_new, theta_new, varpi_new, w_new)
    return x_new, v, omega, holding, clamped, status


@njit(cache=True)
def agent_tick(rows, O_rel, r_rel, mask, d_star, phi_star, psi, state, dt, par, saturate, integrator, mode, flow_in, split, w_draw,
               guard_on, g_par, g_rel, g_psi, g_mem, g_err):  # fmt: skip
    """One agent process's tick, as :meth:`swarm.agent.runtime.AgentProcess.tick` runs it on numpy.

    ``rows`` (M, WIDTH): the packed rows of the slots, each in its sender's frame; ``O_rel`` (M) O_kj;
    ``r_rel`` (M) ℂ sensed relative positions in own frame; ``mask`` (M) bool, or float weights in [0, 1]
    (:func:`consensus_terms`). ``d_star``, ``phi_star``:
    own pattern values; ``psi``: own heading in own frame; ``state`` (N_STATE,): the flat state
    (indices ``ST_*``). ``mode``: ``MODE_*``; chapter 4 with flows: ``flow_in`` (M) the f_jk received,
    ``split`` (M) the partition fractions, ``w_draw`` the reset draw (:func:`swarm.core.order.reset_draw`).
    ``guard_on``: the collision filter with ``g_par`` on the sensed agents ``g_rel`` (K) ℂ r_jk^k and
    ``g_psi`` (K) their headings in own frame, ``g_mem`` (:data:`swarm.core.safety.N_MEMORY`,) the
    filter's memory, updated in place (S9), ``g_err`` (K) each sensed body's |ê_j| from its row this tick
    (+inf: none), for the settled gate (S12). Returns (new state (N_STATE,), published row (WIDTH,)
    as :func:`swarm.core.laws.pack_published` packs it, v, ω, holding, clamp active, new state
    finite, the flows f_kj handed out (M), the filter's status).
    """
    M = mask.shape[0]
    K = g_rel.shape[0]
    g_x = np.empty(max(K, 1))
    g_y = np.empty(max(K, 1))
    for i in range(K):
        g_x[i] = g_rel[i].real
        g_y[i] = g_rel[i].imag
    g_pd = np.zeros(max(K, 1))
    g_vel = np.zeros(max(K, 1), dtype=np.bool_)
    idx = np.arange(M)
    t_v = np.zeros(M)
    t_psi = np.zeros(M)
    t_c = np.zeros(M, dtype=np.complex128)
    t_e = np.zeros(M, dtype=np.complex128)
    t_rot = np.zeros((3, M))
    rot_rel = np.zeros(M, dtype=np.complex128)
    rot_phi = np.zeros(M, dtype=np.complex128)
    slot_rotations(rows, idx, O_rel, mask, phi_star, rot_rel, rot_phi)
    flows_out = np.zeros(M)
    x = state
    row = np.empty(WIDTH)
    own = (complex(x[ST_C], x[ST_C + 1]), complex(x[ST_Z], x[ST_Z + 1]), x[ST_V], x[ST_PSI],
           complex(x[ST_G], x[ST_G + 1]), complex(x[ST_G + 2], x[ST_G + 3]),
           complex(x[ST_GD], x[ST_GD + 1]), complex(x[ST_GD + 2], x[ST_GD + 3]),
           complex(x[ST_E], x[ST_E + 1]), x[ST_THETA], x[ST_VARPI], x[ST_W])  # fmt: skip
    x_new, v, omega, holding, clamped, status = agent_step(
        rows, idx, O_rel, r_rel, mask, d_star, phi_star, psi, own, dt, par, saturate, integrator, mode, w_draw, row,
        (flow_in, split, flows_out), (t_v, t_psi, t_c, t_e, t_rot, rot_rel, rot_phi),
        (guard_on, g_par, g_x, g_y, g_psi, K, g_pd, g_pd, g_vel, g_mem, dt, g_err),
    )  # fmt: skip
    c, z, vh, ph, Ga, Gb, Gda, Gdb, e, th, vp, wt = x_new
    new = np.empty(N_STATE)
    new[ST_C], new[ST_C + 1], new[ST_Z], new[ST_Z + 1] = c.real, c.imag, z.real, z.imag
    new[ST_V], new[ST_PSI] = vh, ph
    new[ST_G], new[ST_G + 1], new[ST_G + 2], new[ST_G + 3] = Ga.real, Ga.imag, Gb.real, Gb.imag
    new[ST_GD], new[ST_GD + 1], new[ST_GD + 2], new[ST_GD + 3] = Gda.real, Gda.imag, Gdb.real, Gdb.imag
    new[ST_E], new[ST_E + 1] = e.real, e.imag
    new[ST_THETA], new[ST_W], new[ST_VARPI] = th, wt, vp
    finite = True
    for i in range(N_STATE):
        if not math.isfinite(new[i]):
            finite = False
    return new, row, v, omega, holding, clamped, finite, flows_out, status


@njit(cache=True)
def agents_tick(rows, counts, O_rel, r_rel, mask, d_star, phi_star, psi, state, dt, par, saturate, integrator, mode, flow_in, split,
                w_draw, guard_on, g_par, g_rel, g_counts, g_psi, g_mem, g_err):  # fmt: skip
    """:func:`agent_tick` of n agents in ONE call (a host's lockstep step, :meth:`swarm.agent.host.AgentHost.lockstep`):
    agent i's inputs are row i of each argument, its first ``counts[i]`` slots (``rows`` (n, W, WIDTH),
    ``O_rel``, ``r_rel``, ``mask``, ``flow_in``, ``split`` (n, W)) and its first ``g_counts[i]`` sensed
    bodies (``g_rel``, ``g_psi``, ``g_err`` (n, K)); ``d_star``, ``phi_star``, ``psi``, ``dt``, ``w_draw``
    (n,), ``state`` (n, N_STATE), ``g_mem`` (n, N_MEMORY) updated in place. Each agent's arithmetic is
    :func:`agent_tick`'s on its slices, so every float is the one n separate calls give (tested); the
    padding is never read. Returns (new states (n, N_STATE), published rows (n, WIDTH), v, ω, holding,
    clamp active, finite (n,), the flows handed out (n, W), the filter's status (n,))."""
    n = counts.shape[0]
    W = rows.shape[1]
    new = np.empty((n, N_STATE))
    row = np.empty((n, WIDTH))
    v = np.empty(n)
    omega = np.empty(n)
    holding = np.empty(n, dtype=np.bool_)
    clamped = np.empty(n, dtype=np.bool_)
    finite = np.empty(n, dtype=np.bool_)
    flows_out = np.zeros((n, W))
    status = np.zeros(n, dtype=np.int64)
    for i in range(n):
        m = counts[i]
        kk = g_counts[i]
        x_i, row_i, v_i, om_i, hold_i, clamp_i, fin_i, flows_i, st_i = agent_tick(
            rows[i, :m], O_rel[i, :m], r_rel[i, :m], mask[i, :m], d_star[i], phi_star[i], psi[i], state[i], dt[i], par, saturate,
            integrator, mode, flow_in[i, :m], split[i, :m], w_draw[i], guard_on, g_par, g_rel[i, :kk], g_psi[i, :kk], g_mem[i],
            g_err[i, :kk])  # fmt: skip
        new[i] = x_i
        row[i] = row_i
        v[i], omega[i], holding[i], clamped[i], finite[i], status[i] = v_i, om_i, hold_i, clamp_i, fin_i, st_i
        flows_out[i, :m] = flows_i
    return new, row, v, omega, holding, clamped, finite, flows_out, status


def compiled_functions() -> dict[str, object]:
    """The compiled functions of this module by name (what :func:`pure_python` swaps)."""
    return compiled.compiled_functions(globals())


def pure_python():
    """A context manager: within it, every compiled function of this module is its Python original (no JIT)."""
    return compiled.pure_python(globals())


# the laws read the parameter indices of swarm/compiled/layout.py as constants and inline the collision
# filter of swarm/core/safety.py: numba's cache must notice when they change
compiled.key_cache_on_sources(compiled_functions().values(), (Path(layout.__file__), Path(core_safety.__file__)))
