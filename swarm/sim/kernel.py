"""The compiled tick of the in-process simulator: tracking mode, ``distributed`` discretisation.

:func:`run_block` advances every seed and agent over ticks ``n0 .. n1−1`` on one fixed graph, in
scalar loops over (seed, agent, neighbour slot) with complex arithmetic. Per tick it does exactly
what :meth:`swarm.sim.simulator.Simulator.run` does with numpy in its distributed branch:

| step                                           | here                          | numpy reference                      | equations |
|------------------------------------------------|-------------------------------|--------------------------------------|-----------|
| sensed relative positions r_jk^k, O_kj         | :func:`run_block`             | ``Simulator._view``                  | Remark 3.5 |
| safety neighbours (K nearest in range), closest pair | :func:`run_block` | ``simulator.nearest_within`` | docs/safety.md |
| laws, safety filter, Euler step, published row | :func:`~swarm.compiled.laws.agent_step` | ``laws.agent_update`` | (3.19), (3.27)-(3.31), (S4)-(S7)|
| exact unicycle step                            | :func:`unicycle_step`         | ``plant.step_unicycle_complex``      | (3.1)     |
| everyone's rows go out together                | :func:`run_block`             | the Jacobi step of ``Simulator.run`` | —         |

The per-agent laws live in :mod:`swarm.compiled.laws`, which an agent process runs too. What the
compiled code does not cover (rotating mode, sensing noise, the ``exact`` discretisation) runs on
numpy; :func:`swarm.sim.simulator.compiled_unsupported` says why for a given setup.

Array conventions (as in the simulator): leading axes (S, N); ``nbr``/``mask`` (S, N, M) with slot
values 0..N where 0 is the reference; ``pub`` (S, N+1, WIDTH) the rows agents published at the
previous tick in the :mod:`swarm.core.laws` layout (row 0 unused: the reference row of tick n is
``ref_rows[n]``). Vectors are complex, matrices [α, β] complex pairs (S, N, 2).

:func:`pure_python` swaps every compiled function of this module and of :mod:`swarm.compiled.laws`
for its Python original, so the same code can be run (and covered) without JIT.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numba import njit

from swarm import compiled
from swarm.compiled import laws
from swarm.compiled.laws import R_THETA, R_W, WIDTH, agent_step, law_vector
from swarm.core import safety as core_safety

__all__ = ["WIDTH", "compiled_functions", "law_vector", "pure_python", "run_block", "unicycle_step"]


@njit(cache=True)
def unicycle_step(r, psi, v, omega, dt):
    """(3.1) integrated exactly over a tick with (v, ω) held: the position moves along the arc
    r + v dt (e^{iψ1} − e^{iψ0})/(iΔ), Δ = ω dt (its series below |Δ| 1e-6). Returns (r, ψ) after it."""
    dpsi = omega * dt
    p1 = psi + dpsi
    if abs(dpsi) < 1e-6:
        half = psi + 0.5 * dpsi
        arc = complex(math.cos(half), math.sin(half)) * (1.0 - dpsi * dpsi / 24.0)
    else:
        # (e1 − e0)/(iΔ), written as numpy divides by the purely imaginary iΔ
        diff = complex(math.cos(p1), math.sin(p1)) - complex(math.cos(psi), math.sin(psi))
        scale = 1.0 / dpsi
        arc = complex(diff.imag * scale, -diff.real * scale)
    return r + (v * dt) * arc, p1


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
    guard_on,
    g_par,
    g_range,
    g_max,
    safety_counts,
    pair_min,
    pair_at,
):
    """Advance ticks ``n0 .. n1−1`` in place; return the number of (tick, seed, agent) with the final clamp active.

    State (updated in place, agent frames): ``c_hat``, ``z_hat``, ``e_hat`` (S, N) ℂ; ``v_hat``, ``psi_hat``
    (S, N); ``G_hat``, ``G_hat_dot`` (S, N, 2) ℂ pairs; plant ``r`` (S, N) ℂ world positions and ``psi``
    (S, N) world headings; ``pub`` rows 1..N (row 0 is overwritten with each tick's reference row).
    Per tick n: ``ref_rows[n]`` the reference row and ``ref_r0[n]`` its position. ``O`` (S, N) frame
    orientations O_k. ``par``: :func:`law_vector`. ``saturate``: the sat functions of (3.19) (False:
    Sim V baseline); ``integrator``: the Sim VIII baseline controller instead of (3.19). Outputs:
    ``cmd`` (2, 2, S, N) the (v, ω) applied at the first [0] and last [1] tick of the block, ``flags``
    (2, 2, S, N) their (holding, clamp active), ``extremes`` (4, S, N) running min v, max v, min ω,
    max ω. Each (seed, agent) tick is :func:`swarm.compiled.laws.agent_step`. The divergence guard of
    :mod:`swarm.core.limits`: ``row_limits`` (WIDTH,) is :data:`swarm.core.limits.ROW_LIMITS`;
    ``diverged`` (S, N) int the tick each agent diverged at (−1: sane), updated in place. A diverged
    agent holds (v = ω = 0) and keeps, and publishes, its last sane state.

    Collision safety (docs/safety.md): at every tick each agent's safety neighbours are the
    K = min(``g_max``, N − 1) nearest other agents within ``g_range`` (centre to centre), nearest first
    and ties by index, whatever the graph (:func:`swarm.sim.simulator.nearest_within`); with
    ``guard_on`` the filter (``g_par``: :meth:`swarm.core.safety.SafetyParams.vector`) runs on them
    inside :func:`~swarm.compiled.laws.agent_step` and ``safety_counts`` (S, 4) counts its statuses.
    Always: ``pair_min`` (S,) the smallest centre distance of any pair at a tick's start and
    ``pair_at`` (S, 3) where (tick, agent a, agent b; 1-based, a < b), updated in place.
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
    new_rows = np.empty((S, N, WIDTH))
    t_v = np.zeros(M)  # per-slot terms of the masked means, summed in numpy's order
    t_psi = np.zeros(M)
    t_c = np.zeros(M, dtype=np.complex128)
    t_e = np.zeros(M, dtype=np.complex128)
    O_buf = np.zeros(M)  # per-slot O_kj and r_jk^k of the agent being ticked
    r_buf = np.zeros(M, dtype=np.complex128)
    clamped_count = 0

    for n in range(n0, n1):
        pos0 = complex(ref_r0[n, 0], ref_r0[n, 1])
        for s in range(S):
            rows = pub[s]
            rows[0, :] = ref_rows[n]  # slot value 0: the reference
            for k in range(N):
                O_k = O[s, k]
                r_k = r[s, k]
                to_own = complex(math.cos(-O_k), math.sin(-O_k))  # e^{−iO_k}
                for m in range(M):
                    if mask[s, k, m]:
                        j = nbr[s, k, m]
                        if j == 0:
                            O_buf[m] = O_k - 0.0
                            r_buf[m] = to_own * (pos0 - r_k)  # r_jk^k = R(−O_k)(r_j − r_k)
                        else:
                            O_buf[m] = O_k - O[s, j - 1]
                            r_buf[m] = to_own * (r[s, j - 1] - r_k)
                # every other agent: the closest pair, and the K nearest within range (stable insertion by distance)
                count = 0
                for j in range(N):
                    if j == k:
                        continue
                    dz = r[s, j] - r_k
                    dist = abs(dz)
                    if j > k and dist < pair_min[s]:
                        pair_min[s] = dist
                        pair_at[s, 0] = n
                        pair_at[s, 1] = k + 1
                        pair_at[s, 2] = j + 1
                    if guard_on and K > 0 and dist <= g_range and (count < K or dist < g_d[K - 1]):
                        pos = count if count < K else K - 1
                        while pos > 0 and g_d[pos - 1] > dist:
                            g_d[pos] = g_d[pos - 1]
                            g_j[pos] = g_j[pos - 1]
                            pos -= 1
                        g_d[pos] = dist
                        g_j[pos] = j
                        if count < K:
                            count += 1
                for m in range(count):
                    j = g_j[m]
                    rel = to_own * (r[s, j] - r_k)  # r_jk^k = R(−O_k)(r_j − r_k)
                    g_x[m] = rel.real
                    g_y[m] = rel.imag
                    g_psi[m] = psi[s, j] - O_k  # ψ_j in k's frame
                old = pub[s, k + 1]
                c_new, z_new, v_new, p_new, Ga_new, Gb_new, Gda_new, Gdb_new, e_new, v, omega, holding, clamped, status = agent_step(
                    rows, nbr[s, k], O_buf, r_buf, mask[s, k], d_star[s, k], phi_law[s, k], psi[s, k] - O_k,
                    c_hat[s, k], z_hat[s, k], v_hat[s, k], psi_hat[s, k],
                    G_hat[s, k, 0], G_hat[s, k, 1], G_hat_dot[s, k, 0], G_hat_dot[s, k, 1], e_hat[s, k],
                    old[R_THETA], old[R_W], dt, par, saturate, integrator, new_rows[s, k], t_v, t_psi, t_c, t_e,
                    guard_on, g_par, g_x, g_y, g_psi, count, g_pd, g_pd, g_vel,
                )  # fmt: skip
                if guard_on:
                    safety_counts[s, status] += 1
                sane = diverged[s, k] < 0 and math.isfinite(v) and math.isfinite(omega)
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
                else:
                    if diverged[s, k] < 0:
                        diverged[s, k] = n
                    new_rows[s, k, :] = old
                    v = 0.0
                    omega = 0.0
                    holding = True
                    clamped = False

                cmd[1, 0, s, k] = v
                cmd[1, 1, s, k] = omega
                flags[1, 0, s, k] = holding
                flags[1, 1, s, k] = clamped
                if n == n0:
                    cmd[0, 0, s, k] = v
                    cmd[0, 1, s, k] = omega
                    flags[0, 0, s, k] = holding
                    flags[0, 1, s, k] = clamped
                if clamped:
                    clamped_count += 1
                if v < extremes[0, s, k]:
                    extremes[0, s, k] = v
                if v > extremes[1, s, k]:
                    extremes[1, s, k] = v
                if omega < extremes[2, s, k]:
                    extremes[2, s, k] = omega
                if omega > extremes[3, s, k]:
                    extremes[3, s, k] = omega

        # -- plant (3.1), exact over the tick with (v, ω) held; then everyone's rows go out together --
        for s in range(S):
            for k in range(N):
                r[s, k], psi[s, k] = unicycle_step(r[s, k], psi[s, k], cmd[1, 0, s, k], cmd[1, 1, s, k], dt)
                pub[s, k + 1, :] = new_rows[s, k, :]
    return clamped_count


def compiled_functions() -> dict[str, object]:
    """The compiled functions of this module by name, the laws it calls included (what :func:`pure_python` swaps here)."""
    return compiled.compiled_functions(globals())


def pure_python():
    """A context manager: within it, every compiled function of this module and of :mod:`swarm.compiled.laws`
    is its Python original (no JIT)."""
    return compiled.pure_python(globals(), vars(laws))


# run_block inlines the laws of swarm/compiled/laws.py and the filter of swarm/core/safety.py: numba's
# cache must notice when they change
compiled.key_cache_on_sources((run_block, unicycle_step), (Path(laws.__file__), Path(core_safety.__file__)))
