"""The compiled ticks of the in-process simulator: both discretisations, every mode.

:func:`run_block` advances every seed and agent over ticks ``n0 .. n1−1`` on one fixed graph, in
scalar loops over (seed, agent, neighbour slot) with complex arithmetic. Per tick it does exactly
what :meth:`swarm.sim.simulator.Simulator.run` does with numpy in its distributed branch:

| step                                           | here                          | numpy reference                      | equations |
|------------------------------------------------|-------------------------------|--------------------------------------|-----------|
| sensed relative positions r_jk^k, O_kj (noise) | :func:`run_block`             | ``Simulator._view``                  | Remark 3.5 |
| flows received, partition fractions, reset draw | :func:`run_block`            | ``Simulator._split``, ``_reset``, the flow table | (4.4) |
| safety neighbours (K nearest in range)         | :func:`guard_neighbours`      | ``simulator.nearest_within``         | docs/safety.md |
| closest pair of a tick                         | :func:`closest_pair`          | ``simulator.closest_pairs``          | docs/safety.md |
| laws, safety filter, Euler step, published row | ``laws.agent_step``           | ``laws.agent_update``  | (3.19), (3.27)-(3.31), ch.4, (S4)-(S7) |
| exact unicycle step                            | :func:`unicycle_step`         | ``plant.step_unicycle_complex``      | (3.1)     |
| everyone's rows go out together                | :func:`run_block`             | the Jacobi step of ``Simulator.run`` | —         |

:func:`run_exact_block` is the ``exact`` discretisation (validation): joint RK4 of the laws and the
plant, the neighbour-derivative terms solved each stage (``Simulator._rk4_step``,
``Simulator._exact_update``, :mod:`swarm.core.coupling`; :func:`_exact_stage`, :func:`_lu_solve`).

The per-agent laws live in :mod:`swarm.compiled.laws`, which an agent process runs too;
:func:`swarm.sim.simulator.compiled_unsupported` says what the compiled code does not cover (only a
controller it does not have).

Array conventions (as in the simulator): leading axes (S, N); ``nbr``/``mask`` (S, N, M) with slot
values 0..N where 0 is the reference; ``pub`` (S, N+1, WIDTH) the rows agents published at the
previous tick in the :mod:`swarm.core.laws` layout (row 0 unused: the reference row of tick n is
``ref_rows[n]``). Vectors are complex, matrices [α, β] complex pairs (S, N, 2).

:func:`pure_python` swaps every compiled function of this module and of :mod:`swarm.compiled.laws`
for its Python original, so the same code can be run (and covered) without JIT. The simulator runs
this module through numba's JIT, or an ahead-of-time copy of it (:mod:`swarm.compiled.aot`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numba import njit

from swarm import compiled
from swarm.compiled import laws, layout
from swarm.compiled.laws import (
    R_E,
    R_PHI,
    R_THETA,
    R_W,
    WIDTH,
    agent_rates,
    agent_step,
    center_from_phase,
    law_vector,
    normal_pair,
    publish_row,
    reset_weight,
    slot_rotations,
    split_index,
    uniform_draw,
)
from swarm.compiled.layout import MODE_ROTATING_FLOWS, MODE_TRACKING, P_W_LOWER, P_W_UPPER, RANDOM_SPLIT
from swarm.core import safety as core_safety
from swarm.core.safety import N_MEMORY

__all__ = ["WIDTH", "compiled_functions", "law_vector", "pure_python", "run_block", "run_exact_block", "unicycle_step"]


@njit(cache=True, inline="always")
def unicycle_step(r, psi, v, omega, dt, e0):
    """(3.1) integrated exactly over a tick with (v, ω) held: the position moves along the arc
    r + v dt (e^{iψ1} − e^{iψ0})/(iΔ), Δ = ω dt (its series below |Δ| 1e-6). ``e0``: e^{iψ0} as
    complex(cos ψ0, sin ψ0) if the caller has it (the previous tick's e^{iψ1}), else NaN. Returns (r, ψ)
    after the tick and e^{iψ1} (NaN where the series was used: it needs no e^{iψ1})."""
    dpsi = omega * dt
    p1 = psi + dpsi
    e1 = complex(math.nan, math.nan)
    if abs(dpsi) < 1e-6:
        half = psi + 0.5 * dpsi
        arc = complex(math.cos(half), math.sin(half)) * (1.0 - dpsi * dpsi / 24.0)
    else:
        # (e1 − e0)/(iΔ), written as numpy divides by the purely imaginary iΔ
        if not math.isfinite(e0.real):
            e0 = complex(math.cos(psi), math.sin(psi))
        e1 = complex(math.cos(p1), math.sin(p1))
        diff = e1 - e0
        scale = 1.0 / dpsi
        arc = complex(diff.imag * scale, -diff.real * scale)
    return r + (v * dt) * arc, p1, e1


@njit(cache=True, inline="always")
def closest_pair(r, s, n, pair_min, pair_at):
    """Fold tick ``n``'s closest pair of seed ``s`` (world positions ``r`` (S, N) ℂ, centre to centre) into
    ``pair_min`` (S,) and ``pair_at`` (S, 3) (tick, agent a, agent b; 1-based, a < b; the first pair in
    (a, b) order on a tie), as ``Simulator._count_pairs``."""
    N = r.shape[1]
    for k in range(N):
        for j in range(k + 1, N):
            d = r[s, j] - r[s, k]
            # |d| ≥ max(|Δx|, |Δy|) (hypot rounds faithfully, and the max is a double): a pair that far is
            # not closer than the minimum, so its |d| is not needed (NaN and inf fall through to it)
            if max(abs(d.real), abs(d.imag)) >= pair_min[s]:
                continue
            dist = abs(d)
            if dist < pair_min[s]:
                pair_min[s] = dist
                pair_at[s, 0] = n
                pair_at[s, 1] = k + 1
                pair_at[s, 2] = j + 1


@njit(cache=True)
def guard_neighbours(r, psi, s, k, O_k, K, g_range, g_d, g_j, g_x, g_y, g_psi):
    """Agent k's safety neighbours in seed ``s``: the ``K`` nearest other agents within ``g_range`` (centre
    to centre, ≤), nearest first and ties by index (stable insertion; :func:`swarm.sim.simulator.nearest_within`),
    whatever the graph. Into ``g_x``, ``g_y``: r_jk^k = R(−O_k)(r_j − r_k); ``g_psi``: ψ_j − O_k (k's
    frame); ``g_d``, ``g_j`` scratch. Returns how many there are."""
    N = r.shape[1]
    r_k = r[s, k]
    count = 0
    if K <= 0:
        return 0
    for j in range(N):
        if j == k:
            continue
        dist = abs(r[s, j] - r_k)
        if dist <= g_range and (count < K or dist < g_d[K - 1]):
            pos = count if count < K else K - 1
            while pos > 0 and g_d[pos - 1] > dist:
                g_d[pos] = g_d[pos - 1]
                g_j[pos] = g_j[pos - 1]
                pos -= 1
            g_d[pos] = dist
            g_j[pos] = j
            if count < K:
                count += 1
    to_own = complex(math.cos(-O_k), math.sin(-O_k))
    for m in range(count):
        j = g_j[m]
        rel = to_own * (r[s, j] - r_k)
        g_x[m] = rel.real
        g_y[m] = rel.imag
        g_psi[m] = psi[s, j] - O_k
    return count


@njit(cache=True)
def record_state(i, r, psi, theta, w, O, mask, rec_r, rec_psi, rec_theta, rec_w, rec_nn):
    """Recording ``i`` of the state at a tick's start (both kernels): positions ``r`` and headings ``psi``
    (S, N), θ̂_k + O_k in the world frame from ``theta`` (S, N) (agent frames), w_k from ``w``, and each
    agent's number of neighbour slots in use (``mask`` (S, N, M)), into ``rec_*`` (T, S, N) at ``i``."""
    S, N = r.shape
    for s in range(S):
        for k in range(N):
            rec_r[i, s, k] = r[s, k]
            rec_psi[i, s, k] = psi[s, k]
            rec_theta[i, s, k] = theta[s, k] + O[s, k]
            rec_w[i, s, k] = w[s, k]
            count = 0
            for m in range(mask.shape[2]):
                if mask[s, k, m]:
                    count += 1
            rec_nn[i, s, k] = count


@njit(cache=True, inline="always")
def record_command(cmd, flags, extremes, rec_cmd, rec_flags, s, k, i, v, omega, holding, clamped):
    """Record agent k's command of this tick in seed ``s`` (both kernels): (v, ω) into ``cmd`` (2, S, N)
    and its (holding, clamped) flags into ``flags`` (2, S, N) (the plant applies them; the last tick's
    stay there), into recording ``i`` of ``rec_cmd``/``rec_flags`` (T, 2, S, N) too when the tick is
    recorded (``i`` ≥ 0), and the running extremes min v, max v, min ω, max ω into ``extremes`` (4, S, N).
    Returns 1 if the command was clamped (the block's count of clamped commands), else 0."""
    cmd[0, s, k] = v
    cmd[1, s, k] = omega
    flags[0, s, k] = holding
    flags[1, s, k] = clamped
    if i >= 0:
        rec_cmd[i, 0, s, k] = v
        rec_cmd[i, 1, s, k] = omega
        rec_flags[i, 0, s, k] = holding
        rec_flags[i, 1, s, k] = clamped
    if v < extremes[0, s, k]:
        extremes[0, s, k] = v
    if v > extremes[1, s, k]:
        extremes[1, s, k] = v
    if omega < extremes[2, s, k]:
        extremes[2, s, k] = omega
    if omega > extremes[3, s, k]:
        extremes[3, s, k] = omega
    return 1 if clamped else 0


@njit(cache=True)
def run_block(
    n0,
    n1,
    dt,
    nbr,
    mask,
    ref_rows,
    ref_r0,
    O,
    d_star,
    phi_law,
    par,
    saturate,
    integrator,
    pub,
    c_hat,
    z_hat,
    v_hat,
    psi_hat,
    G_hat,
    G_hat_dot,
    e_hat,
    r,
    psi,
    cmd,
    flags,
    extremes,
    row_limits,
    diverged,
    mode,
    seeds,
    varpi_hat,
    flows,
    flow_ids,
    sim_par,
    guard_on,
    g_par,
    g_range,
    g_max,
    safety_counts,
    g_mem,
    pair_min,
    pair_at,
    every,
    rec_r,
    rec_psi,
    rec_theta,
    rec_w,
    rec_nn,
    rec_cmd,
    rec_flags,
):
    """Advance ticks ``n0 .. n1−1`` in place; return the number of (tick, seed, agent) with the final clamp active.

    State (updated in place, agent frames): ``c_hat``, ``z_hat``, ``e_hat`` (S, N) ℂ; ``v_hat``, ``psi_hat``
    (S, N); ``G_hat``, ``G_hat_dot`` (S, N, 2) ℂ pairs; plant ``r`` (S, N) ℂ world positions and ``psi``
    (S, N) world headings; ``pub`` rows 1..N (row 0 is overwritten with each tick's reference row).
    Per tick n: ``ref_rows[n]`` the reference row and ``ref_r0[n]`` its position. ``O`` (S, N) frame
    orientations O_k. ``par``: :func:`law_vector`. ``saturate``: the sat functions of (3.19) (False:
    Sim V baseline); ``integrator``: the Sim VIII baseline controller instead of (3.19). Outputs:
    ``cmd`` (2, S, N) the (v, ω) applied at the last tick, ``flags`` (2, S, N) its (holding, clamp
    active), ``extremes`` (4, S, N) running min v, max v, min ω, max ω. Recordings, every ``every``
    ticks (n a multiple of it, recording n // every): :func:`record_state` at the tick's start into
    ``rec_r``, ``rec_psi``, ``rec_theta``, ``rec_w``, ``rec_nn`` (T, S, N), and the tick's command
    into ``rec_cmd``/``rec_flags`` (T, 2, S, N) (:func:`record_command`). Each (seed, agent) tick is
    :func:`swarm.compiled.laws.agent_step`. The divergence guard of
    :mod:`swarm.core.limits`: ``row_limits`` (WIDTH + 1,) is :data:`swarm.core.limits.ROW_LIMITS` then
    the limit of ϖ̂_k (:data:`~swarm.core.limits.SPEED_LIMIT`); ``diverged`` (S, N) int the tick each
    agent diverged at (−1: sane), updated in place. A diverged agent holds (v = ω = 0) and keeps, and
    publishes, its last sane state.

    ``mode``: :func:`swarm.compiled.layout.law_mode` (``MODE_*``), plus
    :data:`~swarm.compiled.layout.RANDOM_SPLIT` when the flow partition is drawn at random. ``seeds`` (S,) int64 (the bits
    of each seed): the counter-based draws of :mod:`swarm.core.order` (flow splits, weight resets,
    sensing noise). Chapter 4: θ̂_k and w_k live in the published rows, ``varpi_hat`` (S, N) holds
    ϖ̂_k; ``flows`` (2, S, N, M) are the flows f_kj each agent handed its slots at the previous tick
    [0] and this one [1], ``flow_ids`` (2, S, N, M) the ids of the slots' agents then. ``sim_par``:
    (split period s, position noise σ m, orientation noise σ rad); noise is added to r_jk (world
    frame, before the turn into k's frame) and to O_kj as ``Simulator._view`` adds it.

    Collision safety (docs/safety.md): at every tick each agent's safety neighbours are the
    K = min(``g_max``, N − 1) nearest other agents within ``g_range`` (:func:`guard_neighbours`, true
    positions); with ``guard_on`` the filter (``g_par``: :meth:`swarm.core.safety.SafetyParams.vector`)
    runs on them inside :func:`~swarm.compiled.laws.agent_step` and ``safety_counts`` (S, 4) counts
    its statuses; ``g_mem`` (S, N, :data:`~swarm.core.safety.N_MEMORY`) is every agent's filter memory
    (S9), updated in place. Always: ``pair_min`` (S,) the smallest centre distance of any pair at a tick's start
    and ``pair_at`` (S, 3) where (:func:`closest_pair`), updated in place.
    """
    S, N, M = nbr.shape
    K = max(0, min(g_max, N - 1))
    g_d = np.empty(max(K, 1))  # the agent being ticked's safety neighbours: distance, index, then own-frame data
    g_j = np.empty(max(K, 1), dtype=np.int64)
    g_x = np.empty(max(K, 1))
    g_y = np.empty(max(K, 1))
    g_psi = np.empty(max(K, 1))
    g_pd = np.zeros(max(K, 1))  # no neighbour velocities: every agent takes its half (S4)
    g_vel = np.zeros(max(K, 1), dtype=np.bool_)
    g_err = np.full(max(K, 1), np.inf)  # the sensed agents' |ê_j| from their rows (S12; +inf: no row)
    settled_on = guard_on and g_par[core_safety.P_SETTLED] > 0.0
    new_rows = np.empty((S, N, WIDTH))
    t_v = np.zeros(M)  # per-slot terms of the masked means, summed in numpy's order
    t_psi = np.zeros(M)
    t_c = np.zeros(M, dtype=np.complex128)
    t_e = np.zeros(M, dtype=np.complex128)
    O_buf = np.zeros(M)  # per-slot O_kj and r_jk^k of the agent being ticked
    r_buf = np.zeros(M, dtype=np.complex128)
    clamped_count = 0
    rot_mode = mode & 3
    random_split = (mode & RANDOM_SPLIT) != 0
    split_period, noise_pos, noise_ang = sim_par[0], sim_par[1], sim_par[2]
    t_rot = np.zeros((3, M))  # chapter 4: scratch, flows received, partition fractions, flows handed out
    flow_in = np.zeros(M)
    split = np.ones(M)
    split_cache = np.zeros((S, N, M))  # the random partition fractions drawn in this block, redrawn when (split draw, j) changes
    split_key = np.full((S, N, M, 2), -1, dtype=np.int64)
    flows_out = np.zeros(M)
    flow = (flow_in, split, flows_out)
    rot_rel = np.zeros(M, dtype=np.complex128)  # the slots' turns e^{−iO_kj}, e^{i(φ*_k − φ*_j)} (laws.slot_rotations)
    rot_phi = np.zeros(M, dtype=np.complex128)
    scratch = (t_v, t_psi, t_c, t_e, t_rot, rot_rel, rot_phi)
    # Turns that hold still over ticks are kept, keyed by their angle (a new angle, or NaN, computes
    # them again), so each is the same cos and sin of the same double as at every tick, bit for bit:
    # e^{−iO_k} per agent, the slots' e^{−iO_kj} and e^{i(φ*_k − φ*_j)}, and each agent's e^{iψ} (its
    # heading's, from the plant step of the previous tick).
    to_own_all = np.empty((S, N), dtype=np.complex128)
    for s in range(S):
        for k in range(N):
            to_own_all[s, k] = complex(math.cos(-O[s, k]), math.sin(-O[s, k]))
    rot_key = np.full((S, N, M), np.nan)
    rot_val = np.zeros((S, N, M), dtype=np.complex128)
    phi_key = np.full((S, N, M), np.nan)
    phi_val = np.zeros((S, N, M), dtype=np.complex128)
    heading = np.full((S, N), complex(math.nan, math.nan))  # e^{iψ} of the plant's heading (NaN: not known)

    for n in range(n0, n1):
        i_rec = n // every if n % every == 0 else -1
        if i_rec >= 0:  # θ̂_k and w_k travel in the rows
            record_state(i_rec, r, psi, pub[:, 1:, R_THETA], pub[:, 1:, R_W], O, mask, rec_r, rec_psi, rec_theta, rec_w, rec_nn)
        pos0 = complex(ref_r0[n, 0], ref_r0[n, 1])
        draw = split_index(n * dt, split_period)
        for s in range(S):
            seed = seeds[s]
            rows = pub[s]
            rows[0, :] = ref_rows[n]  # slot value 0: the reference
            closest_pair(r, s, n, pair_min, pair_at)
            for k in range(N):
                O_k = O[s, k]
                r_k = r[s, k]
                to_own = to_own_all[s, k]  # e^{−iO_k}
                phi_k = phi_law[s, k]
                for m in range(M):
                    if mask[s, k, m]:
                        j = nbr[s, k, m]
                        if j == 0:
                            O_buf[m] = O_k - 0.0
                            rel = pos0 - r_k
                        else:
                            O_buf[m] = O_k - O[s, j - 1]
                            rel = r[s, j - 1] - r_k
                        if noise_pos > 0.0:  # sensing noise, counter-based (swarm.core.order.normal_pair)
                            nx, ny = normal_pair(seed, 3, k + 1, n, j)
                            rel = complex(rel.real + noise_pos * nx, rel.imag + noise_pos * ny)
                        if noise_ang > 0.0:
                            na, _ = normal_pair(seed, 4, k + 1, n, j)
                            O_buf[m] = O_buf[m] + noise_ang * na
                        r_buf[m] = to_own * rel  # r_jk^k = R(−O_k)(r_j − r_k)
                        o = O_buf[m]
                        if o != rot_key[s, k, m]:
                            rot_key[s, k, m] = o
                            rot_val[s, k, m] = complex(math.cos(-o), math.sin(-o))
                        rot_rel[m] = rot_val[s, k, m]
                        ph = phi_k - rows[j, R_PHI]
                        if ph != phi_key[s, k, m]:
                            phi_key[s, k, m] = ph
                            phi_val[s, k, m] = complex(math.cos(ph), math.sin(ph))
                        rot_phi[m] = phi_val[s, k, m]
                        if rot_mode == MODE_ROTATING_FLOWS and m > 0:  # the flow f_jk that j handed k at the previous tick
                            flow_in[m] = 0.0
                            for i in range(M):
                                if flow_ids[0, s, j - 1, i] == k + 1:
                                    flow_in[m] = flows[0, s, j - 1, i]
                                    break
                            if random_split:  # held over a split period: drawn once per (period, neighbour) in a block
                                if split_key[s, k, m, 0] != draw or split_key[s, k, m, 1] != j:
                                    split_cache[s, k, m] = uniform_draw(seed, 1, k + 1, draw, j)
                                    split_key[s, k, m, 0] = draw
                                    split_key[s, k, m, 1] = j
                                split[m] = split_cache[s, k, m]
                            else:
                                split[m] = 1.0
                w_draw = uniform_draw(seed, 2, k + 1, n, 0) if rot_mode == MODE_ROTATING_FLOWS else 0.0
                old = pub[s, k + 1]
                x = (c_hat[s, k], z_hat[s, k], v_hat[s, k], psi_hat[s, k], G_hat[s, k, 0], G_hat[s, k, 1], G_hat_dot[s, k, 0],
                     G_hat_dot[s, k, 1], e_hat[s, k], old[R_THETA], varpi_hat[s, k], old[R_W])  # θ̂_k, w_k travel in the rows
                count = guard_neighbours(r, psi, s, k, O_k, K, g_range, g_d, g_j, g_x, g_y, g_psi) if guard_on else 0
                if settled_on:  # (S12): |ê_j| of each sensed agent that is a neighbour this tick, from its row
                    for i in range(count):
                        g_err[i] = math.inf
                        for m in range(M):
                            if mask[s, k, m] and nbr[s, k, m] == g_j[i] + 1:
                                ex = rows[g_j[i] + 1, R_E]
                                ey = rows[g_j[i] + 1, R_E + 1]
                                g_err[i] = math.sqrt(ex * ex + ey * ey)
                                break
                x_new, v, omega, holding, clamped, status = agent_step(
                    rows, nbr[s, k], O_buf, r_buf, mask[s, k], d_star[s, k], phi_law[s, k], psi[s, k] - O_k, x,
                    dt, par, saturate, integrator, rot_mode, w_draw, new_rows[s, k], flow, scratch,
                    (guard_on, g_par, g_x, g_y, g_psi, count, g_pd, g_pd, g_vel, g_mem[s, k], dt, g_err),
                )  # fmt: skip
                if guard_on:
                    safety_counts[s, status] += 1
                c_new, z_new, v_new, p_new, Ga_new, Gb_new, Gda_new, Gdb_new, e_new, _, varpi_new, _ = x_new
                if rot_mode == MODE_ROTATING_FLOWS:  # handed out whatever the guard says, as the numpy loop does
                    for m in range(M):
                        flows[1, s, k, m] = flows_out[m] if (m > 0 and mask[s, k, m]) else 0.0
                        flow_ids[1, s, k, m] = nbr[s, k, m]
                sane = diverged[s, k] < 0 and math.isfinite(v) and math.isfinite(omega) and abs(varpi_new) <= row_limits[WIDTH]
                if sane:  # the row holds the whole new state (and NaN fails every comparison)
                    for i in range(WIDTH):
                        if not abs(new_rows[s, k, i]) <= row_limits[i]:
                            sane = False
                            break
                if sane:
                    c_hat[s, k] = c_new
                    z_hat[s, k] = z_new
                    v_hat[s, k] = v_new
                    psi_hat[s, k] = p_new
                    G_hat[s, k, 0] = Ga_new
                    G_hat[s, k, 1] = Gb_new
                    G_hat_dot[s, k, 0] = Gda_new
                    G_hat_dot[s, k, 1] = Gdb_new
                    e_hat[s, k] = e_new
                    varpi_hat[s, k] = varpi_new
                else:
                    if diverged[s, k] < 0:
                        diverged[s, k] = n
                    new_rows[s, k, :] = old
                    v = 0.0
                    omega = 0.0
                    holding = True
                    clamped = False

                clamped_count += record_command(cmd, flags, extremes, rec_cmd, rec_flags, s, k, i_rec, v, omega, holding, clamped)

        # -- plant (3.1), exact over the tick with (v, ω) held; then everyone's rows go out together --
        for s in range(S):
            for k in range(N):
                r[s, k], psi[s, k], heading[s, k] = unicycle_step(r[s, k], psi[s, k], cmd[0, s, k], cmd[1, s, k], dt, heading[s, k])
                pub[s, k + 1, :] = new_rows[s, k, :]
        if rot_mode == MODE_ROTATING_FLOWS:
            flows[0, :, :, :] = flows[1, :, :, :]
            flow_ids[0, :, :, :] = flow_ids[1, :, :, :]
    return clamped_count


# -- the exact discretisation (validation): joint RK4, neighbour-derivative terms solved each stage ---------
@njit(cache=True)
def _lu_solve(A, B):
    """Solve A X = B in place (X into ``B`` (N, K), ``A`` (N, N) overwritten): Gaussian elimination with
    partial pivoting on |Re| + |Im| (LAPACK's choice for complex matrices, |a| for real ones)."""
    N = A.shape[0]
    K = B.shape[1]
    for col in range(N):
        piv = col
        best = abs(A[col, col].real) + abs(A[col, col].imag)
        for i in range(col + 1, N):
            mag = abs(A[i, col].real) + abs(A[i, col].imag)
            if mag > best:
                best = mag
                piv = i
        if piv != col:
            for c in range(N):
                A[col, c], A[piv, c] = A[piv, c], A[col, c]
            for c in range(K):
                B[col, c], B[piv, c] = B[piv, c], B[col, c]
        d = A[col, col]
        for i in range(col + 1, N):
            f = A[i, col] / d
            if f != 0:
                for c in range(col + 1, N):
                    A[i, c] -= f * A[col, c]
                for c in range(K):
                    B[i, c] -= f * B[col, c]
    for col in range(N - 1, -1, -1):
        d = A[col, col]
        for c in range(K):
            acc = B[col, c]
            for j in range(col + 1, N):
                acc -= A[col, j] * B[j, c]
            B[col, c] = acc / d


@njit(cache=True)
def _zero_rate_row(out, d_k, phi_k, mode, c, z, v, p, Ga, Gb, Gda, Gdb, e, theta, varpi, w, z_dot, v_dot, psi_dot, Gdd_a, Gdd_b):
    """:func:`swarm.core.laws.pack_rows` of one agent's state with the given derivatives (rotating: ĉ, ẑ of its phase)."""
    if mode != MODE_TRACKING:
        c, z, _ = center_from_phase(theta, varpi, 0.0)
    publish_row(out, d_k, phi_k, theta, w, c, z, z_dot, v, v_dot, p, psi_dot, e, Ga, Gb, Gda, Gdb, Gdd_a, Gdd_b)


@njit(cache=True)
def _exact_stage(
    n, i, dt, nbr, mask, ref_rows, ref_r0, O, d_star, phi_law, par, saturate, integrator, mode, seeds, sim_par,
    X, Y, rr, pp, KX, KY, Kr, Kp, u_out, guard_on, g_par, g_range, g_max,
):  # fmt: skip
    """Every agent's rates at one RK4 stage, as ``Simulator._exact_update``: the laws on neighbour rows with
    zero derivatives, the joint solve of v̂̇, ψ̂̇, Ĝ̈ (and ẑ̇ in tracking) (:mod:`swarm.core.coupling`),
    then the laws again on rows carrying the solved derivatives and the flows of the first pass.

    Stage state ``X`` (S, N, 7) ℂ: ĉ, ẑ, ê, Ĝ (α, β), Ĝ̇ (α, β); ``Y`` (S, N, 5): v̂, ψ̂, θ̂, ϖ̂, w;
    positions ``rr`` (S, N) ℂ and headings ``pp``; grid index ``i`` of ``ref_rows`` (half ticks); tick
    ``n`` (draws and noise, held over the tick). Rates into ``KX``, ``KY`` (same layouts), ``Kr`` (ṙ,
    world frame) and ``Kp`` (ψ̇); ``u_out`` (S, N, 9): v, ω, holding, clamp active, ẑ̇ used (re, im),
    then the derivatives published: v̂̇, ψ̂̇ (the rest are in ``KX``), and the collision filter's status.
    With ``guard_on`` both passes filter the command on the stage's safety neighbours
    (:func:`guard_neighbours` of ``rr``, ``pp``), as ``Simulator._exact_update`` does.
    """
    S, N, M = nbr.shape
    rot_mode = mode & 3
    random_split = (mode & RANDOM_SPLIT) != 0
    split_period, noise_pos, noise_ang = sim_par[0], sim_par[1], sim_par[2]
    draw = split_index(n * dt, split_period)
    table = np.empty((N + 1, WIDTH))
    t_v = np.zeros(M)
    t_psi = np.zeros(M)
    t_c = np.zeros(M, dtype=np.complex128)
    t_e = np.zeros(M, dtype=np.complex128)
    t_rot = np.zeros((3, M))
    rot_rel = np.zeros(M, dtype=np.complex128)
    rot_phi = np.zeros(M, dtype=np.complex128)
    scratch = (t_v, t_psi, t_c, t_e, t_rot, rot_rel, rot_phi)
    no_flow = np.zeros(M)
    flow_in = np.zeros(M)
    flows_unused = np.zeros(M)  # the second pass's flows: not handed on (numpy's are not either)
    O_rel = np.zeros((N, M))
    r_rel = np.zeros((N, M), dtype=np.complex128)
    split = np.ones((N, M))
    flows0 = np.zeros((N, M))
    g_real = np.zeros((N, 4))  # v̂̇, ψ̂̇, Re/Im of Ĝ̈ α: the systems with factor 1
    g_b = np.zeros((N, 1), dtype=np.complex128)
    g_z = np.zeros((N, 1), dtype=np.complex128)
    zd_used = np.zeros(N, dtype=np.complex128)
    A1 = np.zeros((N, N))
    A2 = np.zeros((N, N), dtype=np.complex128)
    A3 = np.zeros((N, N), dtype=np.complex128)
    K = max(0, min(g_max, N - 1))
    g_d = np.empty(max(K, 1))
    g_j = np.empty(max(K, 1), dtype=np.int64)
    g_x = np.zeros((N, max(K, 1)))  # every agent's safety neighbours at this stage (both passes use them)
    g_y = np.zeros((N, max(K, 1)))
    g_psi = np.zeros((N, max(K, 1)))
    g_cnt = np.zeros(N, dtype=np.int64)
    g_pd = np.zeros(max(K, 1))
    g_vel = np.zeros(max(K, 1), dtype=np.bool_)
    g_nomem = np.zeros(N_MEMORY)  # no filter memory in the exact mode (S9 is refused there: commit_s = 0)
    g_noerr = np.full(max(K, 1), np.inf)  # nor the settled gate (S12 is refused there)
    for s in range(S):
        seed = seeds[s]
        pos0 = complex(ref_r0[i, 0], ref_r0[i, 1])
        table[0, :] = ref_rows[i]
        for k in range(N):
            x, y = X[s, k], Y[s, k]
            _zero_rate_row(table[k + 1], d_star[s, k], phi_law[s, k], rot_mode, x[0], x[1], y[0], y[1], x[3], x[4], x[5], x[6], x[2],
                           y[2], y[3], y[4], 0j, 0.0, 0.0, 0j, 0j)
        # -- first pass: the laws on rows without neighbour derivatives (g of x = W x + g) --
        for k in range(N):
            O_k = O[s, k]
            r_k = rr[s, k]
            to_own = complex(math.cos(-O_k), math.sin(-O_k))
            for m in range(M):
                if mask[s, k, m]:
                    j = nbr[s, k, m]
                    if j == 0:
                        O_rel[k, m] = O_k - 0.0
                        rel = pos0 - r_k
                    else:
                        O_rel[k, m] = O_k - O[s, j - 1]
                        rel = rr[s, j - 1] - r_k
                    if noise_pos > 0.0:
                        nx, ny = normal_pair(seed, 3, k + 1, n, j)
                        rel = complex(rel.real + noise_pos * nx, rel.imag + noise_pos * ny)
                    if noise_ang > 0.0:
                        na, _ = normal_pair(seed, 4, k + 1, n, j)
                        O_rel[k, m] = O_rel[k, m] + noise_ang * na
                    r_rel[k, m] = to_own * rel
                    if random_split and m > 0:
                        split[k, m] = uniform_draw(seed, 1, k + 1, draw, j)
            x, y = X[s, k], Y[s, k]
            own = (x[0], x[1], y[0], y[1], x[3], x[4], x[5], x[6], x[2], y[2], y[3], y[4])
            g_cnt[k] = guard_neighbours(rr, pp, s, k, O_k, K, g_range, g_d, g_j, g_x[k], g_y[k], g_psi[k]) if guard_on else 0
            slot_rotations(table, nbr[s, k], O_rel[k], mask[s, k], phi_law[s, k], rot_rel, rot_phi)
            rates = agent_rates(table, nbr[s, k], O_rel[k], r_rel[k], mask[s, k], d_star[s, k], phi_law[s, k], pp[s, k] - O_k, own,
                                par, saturate, integrator, rot_mode, (no_flow, split[k], flows0[k]), scratch,
                                (guard_on, g_par, g_x[k], g_y[k], g_psi[k], g_cnt[k], g_pd, g_pd, g_vel, g_nomem, dt, g_noerr))
            g_real[k, 0] = rates[0]
            g_real[k, 1] = rates[1]
            g_real[k, 2] = rates[4].real
            g_real[k, 3] = rates[4].imag
            g_b[k, 0] = rates[5]
            g_z[k, 0] = rates[7]  # ẑ̇ as integrated (tracking; 0 for a holding agent)
            zd_used[k] = rates[12]  # ẑ̇ as used (rotating: from the phase, (4.13))
        # -- the joint solve: x_k = Σ_m (1/|N̄_k|) T_kj x_j + g_k, the reference slot's terms already in g --
        A1[:, :] = 0.0
        A2[:, :] = 0.0
        A3[:, :] = 0.0
        for k in range(N):
            cnt = 0
            for m in range(M):
                if mask[s, k, m]:
                    cnt += 1
            wgt = 1.0 / max(cnt, 1)
            for m in range(1, M):
                j = nbr[s, k, m]
                if mask[s, k, m] and j >= 1:
                    o = O_rel[k, m]
                    A1[k, j - 1] += -wgt * 1.0
                    A2[k, j - 1] += -wgt * complex(math.cos(-2.0 * o), math.sin(-2.0 * o))
                    ph = (phi_law[s, k] - phi_law[s, j - 1]) - o
                    A3[k, j - 1] += -wgt * complex(math.cos(ph), math.sin(ph))
            A1[k, k] += 1.0
            A2[k, k] += 1.0
            A3[k, k] += 1.0
        _lu_solve(A1, g_real)
        _lu_solve(A2, g_b)
        if rot_mode == MODE_TRACKING:
            _lu_solve(A3, g_z)
        for k in range(N):
            x, y = X[s, k], Y[s, k]
            zd = g_z[k, 0] if rot_mode == MODE_TRACKING else zd_used[k]
            _zero_rate_row(table[k + 1], d_star[s, k], phi_law[s, k], rot_mode, x[0], x[1], y[0], y[1], x[3], x[4], x[5], x[6], x[2],
                           y[2], y[3], y[4], zd, g_real[k, 0], g_real[k, 1], complex(g_real[k, 2], g_real[k, 3]), g_b[k, 0])
        # -- second pass: the laws on rows with the solved derivatives, and the first pass's flows --
        for k in range(N):
            O_k = O[s, k]
            if rot_mode == MODE_ROTATING_FLOWS:
                for m in range(M):
                    flow_in[m] = 0.0
                    j = nbr[s, k, m]
                    if m > 0 and mask[s, k, m] and j >= 1:
                        for q in range(1, M):
                            if mask[s, j - 1, q] and nbr[s, j - 1, q] == k + 1:
                                flow_in[m] = flows0[j - 1, q]
                                break
            x, y = X[s, k], Y[s, k]
            own = (x[0], x[1], y[0], y[1], x[3], x[4], x[5], x[6], x[2], y[2], y[3], y[4])
            slot_rotations(table, nbr[s, k], O_rel[k], mask[s, k], phi_law[s, k], rot_rel, rot_phi)
            (v_dot, psi_dot, Gd_a, Gd_b, Gdd_a, Gdd_b, c_dot, z_dot_state, e_dot, th_dot, vp_dot, wt_dot, z_dot, v, omega,
             holding, clamped, status) = agent_rates(
                table, nbr[s, k], O_rel[k], r_rel[k], mask[s, k], d_star[s, k], phi_law[s, k], pp[s, k] - O_k, own, par, saturate,
                integrator, rot_mode, (flow_in, split[k], flows_unused), scratch,
                (guard_on, g_par, g_x[k], g_y[k], g_psi[k], g_cnt[k], g_pd, g_pd, g_vel, g_nomem, dt, g_noerr),
            )  # fmt: skip
            kx, ky = KX[s, k], KY[s, k]
            kx[0], kx[1], kx[2], kx[3], kx[4], kx[5], kx[6] = c_dot, z_dot_state, e_dot, Gd_a, Gd_b, Gdd_a, Gdd_b
            ky[0], ky[1], ky[2], ky[3], ky[4] = v_dot, psi_dot, th_dot, vp_dot, wt_dot
            Kr[s, k] = v * complex(math.cos(pp[s, k]), math.sin(pp[s, k]))  # (3.1), world frame
            Kp[s, k] = omega
            uo = u_out[s, k]
            uo[0], uo[1], uo[2], uo[3], uo[4], uo[5], uo[6], uo[7] = v, omega, holding, clamped, z_dot.real, z_dot.imag, v_dot, psi_dot
            uo[8] = status


@njit(cache=True)
def run_exact_block(
    n0, n1, dt, nbr, mask, ref_rows, ref_r0, O, d_star, phi_law, par, saturate, integrator, mode, seeds, sim_par,
    X, Y, r, psi, cmd, flags, extremes, row_limits, diverged, guard_on, g_par, g_range, g_max, safety_counts, pair_min, pair_at,
    every, rec_r, rec_psi, rec_theta, rec_w, rec_nn, rec_cmd, rec_flags,
):  # fmt: skip
    """The ``exact`` discretisation (``Simulator._rk4_step``) over ticks ``n0 .. n1−1`` in place; returns the
    number of (tick, seed, agent) with the final clamp active.

    State ``X`` (S, N, 7) ℂ (ĉ, ẑ, ê, Ĝ α, Ĝ β, Ĝ̇ α, Ĝ̇ β) and ``Y`` (S, N, 5) (v̂, ψ̂, θ̂, ϖ̂, w), agent
    frames; ``ref_rows``/``ref_r0`` on the half-tick grid (index 2n at tick n). Each tick: four stages
    of :func:`_exact_stage`, the RK4 combination of every state and of the plant (3.1), the weight
    reset (chapter 4 with flows), then the divergence guard on the row the first stage's derivatives
    publish; the command (and the collision filter's status, counted in ``safety_counts``) is the first
    stage's; the closest pair is taken at each tick's start. Other arguments as in :func:`run_block`.
    """
    S, N = nbr.shape[0], nbr.shape[1]
    h = dt
    rot_mode = mode & 3
    KX = np.zeros((4, S, N, 7), dtype=np.complex128)
    KY = np.zeros((4, S, N, 5))
    Kr = np.zeros((4, S, N), dtype=np.complex128)
    Kp = np.zeros((4, S, N))
    u1 = np.zeros((S, N, 9))
    u_tmp = np.zeros((S, N, 9))
    Xs = np.empty_like(X)
    Ys = np.empty_like(Y)
    rs = np.empty_like(r)
    ps = np.empty_like(psi)
    row = np.empty(WIDTH)
    clamped_count = 0
    for n in range(n0, n1):
        i_rec = n // every if n % every == 0 else -1
        if i_rec >= 0:
            record_state(i_rec, r, psi, Y[:, :, 2], Y[:, :, 4], O, mask, rec_r, rec_psi, rec_theta, rec_w, rec_nn)
        i = 2 * n
        for s in range(S):
            closest_pair(r, s, n, pair_min, pair_at)
        _exact_stage(n, i, dt, nbr, mask, ref_rows, ref_r0, O, d_star, phi_law, par, saturate, integrator, mode, seeds, sim_par,
                     X, Y, r, psi, KX[0], KY[0], Kr[0], Kp[0], u1, guard_on, g_par, g_range, g_max)
        for st in range(1, 4):
            a = h / 2 if st < 3 else h
            for s in range(S):
                for k in range(N):
                    for q in range(7):
                        Xs[s, k, q] = X[s, k, q] + a * KX[st - 1, s, k, q]
                    for q in range(5):
                        Ys[s, k, q] = Y[s, k, q] + a * KY[st - 1, s, k, q]
                    rs[s, k] = r[s, k] + a * Kr[st - 1, s, k]
                    ps[s, k] = psi[s, k] + a * Kp[st - 1, s, k]
            _exact_stage(n, i + (1 if st < 3 else 2), dt, nbr, mask, ref_rows, ref_r0, O, d_star, phi_law, par, saturate, integrator,
                         mode, seeds, sim_par, Xs, Ys, rs, ps, KX[st], KY[st], Kr[st], Kp[st], u_tmp, guard_on, g_par, g_range, g_max)
        for s in range(S):
            seed = seeds[s]
            for k in range(N):
                # the RK4 combination: (a + 2b + 2c + d)/6
                for q in range(7):
                    Xs[s, k, q] = X[s, k, q] + h * ((KX[0, s, k, q] + 2 * KX[1, s, k, q] + 2 * KX[2, s, k, q] + KX[3, s, k, q]) / 6.0)
                for q in range(5):
                    Ys[s, k, q] = Y[s, k, q] + h * ((KY[0, s, k, q] + 2 * KY[1, s, k, q] + 2 * KY[2, s, k, q] + KY[3, s, k, q]) / 6.0)
                if rot_mode == MODE_ROTATING_FLOWS:
                    Ys[s, k, 4] = reset_weight(Ys[s, k, 4], par[P_W_LOWER], par[P_W_UPPER], uniform_draw(seed, 2, k + 1, n, 0))
                rs[s, k] = r[s, k] + h / 6.0 * (Kr[0, s, k] + 2 * Kr[1, s, k] + 2 * Kr[2, s, k] + Kr[3, s, k])
                ps[s, k] = psi[s, k] + h / 6.0 * (Kp[0, s, k] + 2 * Kp[1, s, k] + 2 * Kp[2, s, k] + Kp[3, s, k])
                xn, yn, uo, kx = Xs[s, k], Ys[s, k], u1[s, k], KX[0, s, k]
                _zero_rate_row(row, d_star[s, k], phi_law[s, k], rot_mode, xn[0], xn[1], yn[0], yn[1], xn[3], xn[4], xn[5], xn[6], xn[2],
                               yn[2], yn[3], yn[4], complex(uo[4], uo[5]), uo[6], uo[7], kx[5], kx[6])
                v, omega, holding, clamped = uo[0], uo[1], uo[2] != 0.0, uo[3] != 0.0
                if guard_on:
                    safety_counts[s, int(uo[8])] += 1
                sane = diverged[s, k] < 0 and math.isfinite(v) and math.isfinite(omega) and abs(yn[3]) <= row_limits[WIDTH]
                if sane:
                    for q in range(WIDTH):
                        if not abs(row[q]) <= row_limits[q]:
                            sane = False
                            break
                if sane:
                    X[s, k, :] = Xs[s, k, :]
                    Y[s, k, :] = Ys[s, k, :]
                    r[s, k] = rs[s, k]
                    psi[s, k] = ps[s, k]
                else:  # diverged: holds where it is with its last sane state
                    if diverged[s, k] < 0:
                        diverged[s, k] = n
                    v = 0.0
                    omega = 0.0
                    holding = True
                    clamped = False
                clamped_count += record_command(cmd, flags, extremes, rec_cmd, rec_flags, s, k, i_rec, v, omega, holding, clamped)
    return clamped_count


def compiled_functions() -> dict[str, object]:
    """The compiled functions of this module by name, the laws it calls included (what :func:`pure_python` swaps here)."""
    return compiled.compiled_functions(globals())


def pure_python():
    """A context manager: within it, every compiled function of this module and of :mod:`swarm.compiled.laws`
    is its Python original (no JIT)."""
    return compiled.pure_python(globals(), vars(laws))


# run_block inlines the laws from swarm/compiled/laws.py (and their parameter indices, layout.py) and the
# collision filter of swarm/core/safety.py: numba's cache must notice when they change
SOURCES = (Path(laws.__file__), Path(layout.__file__), Path(core_safety.__file__))
# (only this module's own functions: the laws' are keyed in laws.py, and keying them again here would
# give them another stamp in processes that import the kernel, so each kind of process would recompile)
compiled.key_cache_on_sources([f for f in compiled_functions().values() if f.py_func.__module__ == __name__], SOURCES)
