"""One agent's compiled tick in tracking mode (``distributed`` discretisation), law by law.

:func:`agent_step` composes, per tick of agent k, in scalar code with complex arithmetic:

| step                                          | function                   | numpy reference (swarm.core)     | equations   |
|-----------------------------------------------|----------------------------|----------------------------------|-------------|
| neighbour rows into the receiver's frame      | :func:`neighbour_view`     | ``laws.unpack_neighbours``       | Remark 3.5  |
| per-slot consensus terms                      | :func:`consensus_terms`    | :mod:`~swarm.core.estimators`    | (3.27)-(3.31) |
| their means over N̄_k                          | :func:`estimator_rates`    | :mod:`~swarm.core.estimators`    | (3.27)-(3.30) |
| desired velocity                              | :func:`desired_velocity`   | ``control.desired_velocity``     | sec. 3.4.3  |
| its unicycle form                             | :func:`unicycle_form`      | ``control.unicycle_form``        | Remark 3.6  |
| position-error observer                       | :func:`observer_rate`      | ``estimators.error_observer_rate`` | (3.31)    |
| constrained controller                        | :func:`constrained_control` | ``control.constrained_control`` | (3.17), (3.19) |
| integrator baseline (Sim VIII)                | :func:`integrator_control` | ``control.integrator_control``   | [16, 17]    |
| holding (no neighbours), Euler step           | :func:`agent_step`         | ``laws.agent_update``, ``state.euler_advance`` | — |
| published row: new state, this tick's rates   | :func:`publish_row`        | ``laws.pack_published``          | —           |
| collision safety filter (applied v to (3.31)) | :func:`agent_step`         | ``safety.safety_filter`` in ``laws.agent_update`` | (S4)-(S7) |

:func:`agent_tick` is an agent process's tick on a flat state vector (:mod:`swarm.agent.runtime`);
:func:`swarm.sim.kernel.run_block` calls :func:`agent_step` for every seed and agent of a simulated
swarm and integrates the plant. The numpy laws in ``swarm.core`` stay the reference; this module
mirrors their formulas and their order of operations, including numpy's summation order over the
neighbour axis (:func:`_sum_real`, :func:`_sum_complex`). ``tests/agent/test_compiled_tick.py`` and
``tests/sim/test_kernel.py`` check it against them, compiled and as plain Python (:func:`pure_python`).

Vectors are complex, matrices [α, β] complex pairs; ``row`` arrays are the :mod:`swarm.core.laws`
layout (indices ``R_*``), ``par`` the float parameters of :func:`law_vector` (indices ``P_*``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numba import njit

from swarm import compiled
from swarm.compiled.safety import filter_one
from swarm.core import laws
from swarm.core import safety as core_safety
from swarm.core.state import LawParams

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

# the float parameters of the laws, in the order of :func:`law_vector`
P_ALPHA1, P_ALPHA2, P_BETA1, P_BETA2, P_BETA3, P_BETA4, P_BETA5 = range(7)
P_GAMMA1, P_GAMMA2, P_GAMMA3, P_K_INT, P_K_HEAD, P_EPS = range(7, 13)
P_V_LO, P_V_HI, P_OM_LO, P_OM_HI, P_W_LO, P_W_HI, P_VV_LO, P_VV_HI, P_X_HI, P_TH_HI = range(13, 23)
N_PARAMS = 23

# the flat state vector of :func:`agent_tick`: ĉ, ẑ (re, im); v̂, ψ̂; Ĝ, Ĝ̇ (α re, α im, β re, β im); ê (re, im); θ̂, w
ST_C, ST_Z, ST_V, ST_PSI, ST_G, ST_GD, ST_E, ST_THETA, ST_W = 0, 2, 4, 5, 6, 10, 14, 16, 17
N_STATE = 18


def law_vector(p: LawParams) -> np.ndarray:
    """The float gains and saturation intervals of ``p`` as one array (indices ``P_*``)."""
    iv = p.intervals
    out = np.array(
        [
            p.alpha1, p.alpha2, p.beta1, p.beta2, p.beta3, p.beta4, p.beta5,
            p.gamma1, p.gamma2, p.gamma3, p.k_integrator, p.k_heading, p.eps_velocity,
            iv.v_lo, iv.v_hi, iv.omega_lo, iv.omega_hi, iv.W_lo, iv.W_hi, iv.V_lo, iv.V_hi, iv.X_hi, iv.vartheta_hi,
        ],
        dtype=np.float64,
    )  # fmt: skip
    assert out.shape == (N_PARAMS,)
    return out


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def neighbour_view(row, O_kj):
    """Remark 3.5: neighbour j's published ``row`` (in j's frame) seen in k's frame, O_kj = O_k − O_j.

    Vectors turn by e^{−iO_kj}; a matrix [α, β] keeps α and turns β by e^{−2iO_kj}. Returns d*_j, φ*_j,
    ĉ_j, ẑ_j, ẑ̇_j, ê_j, then (α, β) of Ĝ_j, Ĝ̇_j, Ĝ̈_j.
    """
    rot = complex(math.cos(-O_kj), math.sin(-O_kj))  # e^{−iO_kj}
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


@njit(cache=True)
def consensus_terms(rows, idx, O_rel, r_rel, mask, phi_k, c_k, z_k, v_k, p_k, Ga_k, Gb_k, Gda_k, Gdb_k, par, t_v, t_psi, t_c, t_e):
    """The per-neighbour terms of (3.27)-(3.31) into ``t_v``, ``t_psi``, ``t_c``, ``t_e`` (0 where masked out).

    Slot m (of M = ``mask.size``) reads ``rows[idx[m]]`` (in the sender's frame, :func:`neighbour_view`),
    ``O_rel[m]`` = O_kj and ``r_rel[m]`` = r_jk^k (own frame); masked-out slots are not read. The terms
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
        n_d, n_phi, n_c, n_z, n_zd, n_e, n_Ga, n_Gb, n_Gda, n_Gdb, n_Gdda, n_Gddb = neighbour_view(row, O_kj)
        # (3.28), (3.29): v̂̇_j + β1 (v̂_j − v̂_k), ψ̂̇_j + β2 (ψ̂_j − ψ̂_k), ψ̂_j already shifted by −O_kj
        t_v[m] = row[R_VD] + b1 * (row[R_V] - v_k)
        t_psi[m] = row[R_PSID] + b2 * ((row[R_PSI] - O_kj) - p_k)
        # (3.27): R(φ*_kj)(ẑ̇_j + α1 ẑ_j + α2 ĉ_j) − (α1 ẑ_k + α2 ĉ_k)
        phi_kj = phi_k - n_phi
        rot_phi = complex(math.cos(phi_kj), math.sin(phi_kj))
        t_c[m] = rot_phi * (n_zd + a1 * n_z + a2 * n_c) - own_c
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


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def unicycle_form(w, w_dot, eps2):
    """Remark 3.6: v̌ = |w|, ω̌ = (w × ẇ)/|w|² (|w|² floored at ε²), ψ̌ = ∠w."""
    speed2 = w.real * w.real + w.imag * w.imag
    omega_check = (w.conjugate() * w_dot).imag / max(speed2, eps2)
    v_check = math.sqrt(speed2)
    psi_check = math.atan2(w.imag, w.real)
    return v_check, omega_check, psi_check


@njit(cache=True)
def observer_rate(t_e, M, count, d_k, Ga_k, Gb_k, c_k, e_k, v_k, u, feed_fwd, b5):
    """(3.31) without its −v_k u(ψ_k) term (the controller's v is not known yet):
    β5 Σ_j (ê_j + r_jk − d*_j Ĝ_j ĉ_j + d*_k Ĝ_k ĉ_k − ê_k) + v̂_k u(ψ̂_k) + d*_k (Ĝ_k ẑ_k + Ĝ̇_k ĉ_k)."""
    own_e = d_k * (Ga_k * c_k + Gb_k * c_k.conjugate()) - e_k
    consensus = _sum_complex(t_e, M) + count * own_e
    return b5 * consensus + v_k * u + feed_fwd


@njit(cache=True)
def constrained_control(e_k, psi_own, v_check, omega_check, psi_check, par, saturate):
    """(3.17) and the constrained controller (3.19), then the final clamp to [v−, v+] × [ω−, ω+].

    x̃ + iỹ = e^{−iψ_k} ê_k, ψ̃ = ψ̌ − ψ_k wrapped to (−π, π]; ``saturate`` False drops every sat (the
    Sim V baseline). Returns v, ω and whether the final clamp changed either.
    """
    g1, g2, g3 = par[P_GAMMA1], par[P_GAMMA2], par[P_GAMMA3]
    pi = math.pi
    tau = 2.0 * math.pi
    # (3.17)
    body = complex(math.cos(-psi_own), math.sin(-psi_own)) * e_k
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


@njit(cache=True)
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


@njit(cache=True)
def agent_step(
    rows, idx, O_rel, r_rel, mask, d_k, phi_k, psi_own, c_k, z_k, v_k, p_k, Ga_k, Gb_k, Gda_k, Gdb_k, e_k, theta_k, w_k,
    dt, par, saturate, integrator, out, t_v, t_psi, t_c, t_e,
    guard_on, g_par, g_x, g_y, g_psi, g_count, g_pdx, g_pdy, g_vel,
):  # fmt: skip
    """One agent's tick (tracking): laws, holding, the safety filter, Euler step; the published row into ``out`` (WIDTH,).

    Slots as in :func:`consensus_terms`; ``psi_own``: own heading in own frame; ``integrator``: the Sim
    VIII baseline instead of (3.19). ``t_v`` .. ``t_e`` (≥ M): scratch for the per-slot terms.
    ``guard_on``: run the collision filter :func:`swarm.core.safety.filter_one` with ``g_par``
    (:meth:`swarm.core.safety.SafetyParams.vector`) on the first ``g_count`` sensed agents: r_jk^k
    (``g_x``, ``g_y``, m), their headings in own frame ``g_psi``, look-ahead velocities ``g_pdx``,
    ``g_pdy`` where ``g_vel``; the observer (3.31) then uses the filtered v, as
    :func:`swarm.core.laws.agent_update` does. Returns the new ĉ, ẑ, v̂, ψ̂, Ĝ (α, β), Ĝ̇ (α, β), ê,
    then v, ω, holding, clamp active, the filter's status (0 when off).
    """
    M = mask.shape[0]
    eps = par[P_EPS]
    eps2 = eps * eps
    count, sum_G_a, sum_G_b = consensus_terms(rows, idx, O_rel, r_rel, mask, phi_k, c_k, z_k, v_k, p_k, Ga_k, Gb_k, Gda_k, Gdb_k,
                                              par, t_v, t_psi, t_c, t_e)
    holding = count == 0
    v_dot, psi_dot, Gdd_a, Gdd_b, z_dot = estimator_rates(count, sum_G_a, sum_G_b, t_v, t_psi, t_c, M)
    w, w_dot, u, feed_fwd = desired_velocity(d_k, c_k, z_k, v_k, p_k, Ga_k, Gb_k, Gda_k, Gdb_k, z_dot, v_dot, psi_dot, Gdd_a, Gdd_b)
    v_check, omega_check, psi_check = unicycle_form(w, w_dot, eps2)
    e_dot_free = observer_rate(t_e, M, count, d_k, Ga_k, Gb_k, c_k, e_k, v_k, u, feed_fwd, par[P_BETA5])
    u_own = complex(math.cos(psi_own), math.sin(psi_own))  # u(ψ_k)
    clamped = False
    if integrator:
        v, omega = integrator_control(w, w_dot, e_k, e_dot_free, psi_own, u_own, par, eps2)
    else:
        v, omega, clamped = constrained_control(e_k, psi_own, v_check, omega_check, psi_check, par, saturate)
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
        v, omega, status = filter_one(v, omega, psi_own, g_x, g_y, g_psi, g_pdx, g_pdy, g_vel, g_count, g_par,
                                      par[P_V_LO], par[P_V_HI], par[P_OM_LO], par[P_OM_HI], q_ref.real, q_ref.imag)
    e_dot = e_dot_free - v * u_own  # (3.31): its −v_k u(ψ_k) term

    # -- holding: no neighbours ⇒ frozen estimates --
    c_dot = z_k
    z_dot_state = z_dot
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

    # -- Euler step of the estimates (θ̂, ϖ̂, w have zero rates in tracking) --
    c_new = c_k + dt * c_dot
    z_new = z_k + dt * z_dot_state
    v_new = v_k + dt * v_dot
    p_new = p_k + dt * psi_dot
    Ga_new = Ga_k + dt * Gd_a
    Gb_new = Gb_k + dt * Gd_b
    Gda_new = Gda_k + dt * Gdd_a
    Gdb_new = Gdb_k + dt * Gdd_b
    e_new = e_k + dt * e_dot

    publish_row(out, d_k, phi_k, theta_k, w_k, c_new, z_new, z_dot, v_new, v_dot, p_new, psi_dot, e_new,
                Ga_new, Gb_new, Gda_new, Gdb_new, Gdd_a, Gdd_b)
    return c_new, z_new, v_new, p_new, Ga_new, Gb_new, Gda_new, Gdb_new, e_new, v, omega, holding, clamped, status


@njit(cache=True)
def agent_tick(rows, O_rel, r_rel, mask, d_star, phi_star, psi, state, dt, par, saturate, integrator, guard_on, g_par, g_rel, g_psi):
    """One agent process's tick (tracking), as :meth:`swarm.agent.runtime.AgentProcess.tick` runs it on numpy.

    ``rows`` (M, WIDTH): the packed rows of the slots, each in its sender's frame; ``O_rel`` (M) O_kj;
    ``r_rel`` (M) ℂ sensed relative positions in own frame; ``mask`` (M) bool, or float weights in [0, 1]
    (:func:`consensus_terms`). ``d_star``, ``phi_star``:
    own pattern values; ``psi``: own heading in own frame; ``state`` (N_STATE,): the flat state
    (indices ``ST_*``). ``guard_on``: the collision filter with ``g_par`` on the sensed agents
    ``g_rel`` (K) ℂ r_jk^k and ``g_psi`` (K) their headings in own frame. Returns (new state
    (N_STATE,), published row (WIDTH,) as :func:`swarm.core.laws.pack_published` packs it, v, ω,
    holding, clamp active, new state finite, the filter's status).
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
    x = state
    row = np.empty(WIDTH)
    c, z, vh, ph, Ga, Gb, Gda, Gdb, e, v, omega, holding, clamped, status = agent_step(
        rows, idx, O_rel, r_rel, mask, d_star, phi_star, psi,
        complex(x[ST_C], x[ST_C + 1]), complex(x[ST_Z], x[ST_Z + 1]), x[ST_V], x[ST_PSI],
        complex(x[ST_G], x[ST_G + 1]), complex(x[ST_G + 2], x[ST_G + 3]),
        complex(x[ST_GD], x[ST_GD + 1]), complex(x[ST_GD + 2], x[ST_GD + 3]),
        complex(x[ST_E], x[ST_E + 1]), x[ST_THETA], x[ST_W],
        dt, par, saturate, integrator, row, t_v, t_psi, t_c, t_e,
        guard_on, g_par, g_x, g_y, g_psi, K, g_pd, g_pd, g_vel,
    )  # fmt: skip
    new = np.empty(N_STATE)
    new[ST_C], new[ST_C + 1], new[ST_Z], new[ST_Z + 1] = c.real, c.imag, z.real, z.imag
    new[ST_V], new[ST_PSI] = vh, ph
    new[ST_G], new[ST_G + 1], new[ST_G + 2], new[ST_G + 3] = Ga.real, Ga.imag, Gb.real, Gb.imag
    new[ST_GD], new[ST_GD + 1], new[ST_GD + 2], new[ST_GD + 3] = Gda.real, Gda.imag, Gdb.real, Gdb.imag
    new[ST_E], new[ST_E + 1] = e.real, e.imag
    new[ST_THETA], new[ST_W] = x[ST_THETA], x[ST_W]  # zero rates in tracking
    finite = True
    for i in range(N_STATE):
        if not math.isfinite(new[i]):
            finite = False
    return new, row, v, omega, holding, clamped, finite, status


def compiled_functions() -> dict[str, object]:
    """The compiled functions of this module by name (what :func:`pure_python` swaps)."""
    return compiled.compiled_functions(globals())


def pure_python():
    """A context manager: within it, every compiled function of this module is its Python original (no JIT)."""
    return compiled.pure_python(globals())


# agent_step inlines the collision filter of swarm/core/safety.py: numba's cache must notice when it changes
compiled.key_cache_on_sources(compiled_functions().values(), (Path(core_safety.__file__),))
