"""One agent's whole update: estimators, order estimator, controller — the function every runtime calls.

| step                              | equations            | function                   |
|-----------------------------------|----------------------|----------------------------|
| consensus on v0, ψ0, G0           | (3.28)-(3.30)        | :func:`agent_update`       |
| center vector (tracking)          | (3.27)               | :func:`agent_update`       |
| flow exchange + order (rotating)  | (4.4), (4.5), (4.13) | :func:`agent_update`       |
| controller                        | (3.19)/(4.14)        | :func:`agent_update`       |
| observer                          | (3.31)/(4.12)        | :func:`agent_update`       |
| collision safety filter           | (S4)-(S7)            | :func:`agent_update` (:mod:`~swarm.core.safety`) |
| what neighbours need, packed      | —                    | :func:`pack_published`     |
| neighbour data into own frame     | Remark 3.5           | :func:`unpack_neighbours`  |

Discrete use by a distributed agent at tick n (a Jacobi step across ticks, ARCHITECTURE §1):
it holds each neighbour's state at t_n and the derivatives that neighbour used at t_{n−1}, calls
:func:`agent_update`, applies (v, ω), advances its state by dt (:func:`swarm.core.state.euler_advance`
then :func:`finish_step`) and publishes :func:`pack_published` of the new state with this tick's
derivatives.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from swarm.core import control, estimators, order, safety
from swarm.core.geometry import sat
from swarm.core.state import Derivatives, EstimatorState, LawParams, NeighbourView, OwnData


class Update(NamedTuple):
    """Result of :func:`agent_update` (leading shape ``...``).

    ``deriv``: state derivatives. ``v``, ``omega``: the saturated command, m/s and rad/s.
    ``c_used``, ``z_used``, ``z_dot_used``: ĉ_k, ẑ_k, ẑ̇_k the laws used (for rotating these come from
    θ̂_k by (4.13)). ``flows_out`` (..., M): f_kj handed to each neighbour slot. ``holding``: no
    neighbours, so the agent holds (v = ω = 0) and freezes its estimates. ``clamped``: the final
    [v±]×[ω±] clamp was active. ``v_check``, ``omega_check``, ``zeta``: diagnostics.
    ``safety_status``: the collision filter's status (:data:`swarm.core.safety.STATUS_NAMES`;
    :data:`~swarm.core.safety.NOMINAL` everywhere when it is off); ``safety_memory``: its memory after
    the tick (S9), when the guard carried one. ``v``, ``omega`` are the command
    after the filter, the one applied, and the observer (3.31) is fed with it.
    """

    deriv: Derivatives
    v: np.ndarray
    omega: np.ndarray
    c_used: np.ndarray
    z_used: np.ndarray
    z_dot_used: np.ndarray
    flows_out: np.ndarray
    holding: np.ndarray
    clamped: np.ndarray
    v_check: np.ndarray
    omega_check: np.ndarray
    zeta: np.ndarray
    safety_status: np.ndarray | None = None
    safety_memory: np.ndarray | None = None
    """The filter's memory after this tick (S9; :func:`swarm.core.safety.filter_step`) when the guard carried one."""


def agent_update(
    p: LawParams, own: OwnData, s: EstimatorState, nbr: NeighbourView, flow_split: np.ndarray, guard: safety.SafetyInput | None = None
) -> Update:
    """Compute agent k's derivatives and saturated command from its state and neighbour view.

    ``flow_split`` (..., M): fractions used to partition Φ_k over N_k (drawn by the caller, at random
    per the thesis; ignored for tracking or without flow exchange). ``guard``: the agents sensed for
    collision safety (:class:`swarm.core.safety.SafetyInput`); when given and its params are enabled,
    the nominal command of (3.19) (0 for a holding agent) goes through
    :func:`swarm.core.safety.safety_filter` in the box [v−, v+] × [ω−, ω+], and the observer (3.31)
    uses the filtered v, the one the plant receives. The estimators (3.27)-(3.30) do not see it.
    With ``guard.memory`` the filter's memory (S9) advances by ``guard.dt`` and comes back in
    ``Update.safety_memory`` (the caller carries it to the next tick).

    Weighted neighbours (``nbr.weight``, beyond the thesis; a real-time agent fading old data,
    docs/runtime.md): slot j counts w_j ∈ [0, 1] in every sum of (3.27)-(3.31), and the means of
    (3.27)-(3.30) divide by max(Σ_j w_j, 1) instead of |N̄_k|. With every w_j ∈ {0, 1} this is the
    thesis exactly (the same floating-point operations), N̄_k being the slots of weight 1. While
    Σ_j w_j ≥ 1 it is the thesis's normalised mean with weighted terms (a weighted digraph: each row of
    the averaging matrix still sums to one); below 1 the agent leaks towards holding: its estimator
    rates and its command (v, ω) are scaled by Σ_j w_j, so an agent whose data fades out slows to the
    hold of an empty N̄_k continuously, and one whose data comes back (weights ramping up) leaves it
    continuously. Every rate and the command are continuous in the weights, which a count cannot be.
    """
    mask = nbr.mask if nbr.weight is None else nbr.weight * nbr.mask
    n = mask.sum(axis=-1)
    holding = n == 0
    inv_n = 1.0 / np.maximum(n, 1)

    v_hat_dot = estimators.speed_rate(s.v_hat, nbr.v_hat, nbr.v_hat_dot, mask, inv_n, p.beta1)
    psi_hat_dot = estimators.heading_rate(s.psi_hat, nbr.psi_hat, nbr.psi_hat_dot, mask, inv_n, p.beta2)
    G_hat_ddot = estimators.affine_accel(
        s.G_hat, s.G_hat_dot, nbr.G_hat, nbr.G_hat_dot, nbr.G_hat_ddot, mask, inv_n, p.beta3, p.beta4
    )

    zeros = np.zeros(np.shape(s.w))
    if p.mode == "rotating":
        theta_tilde = order.phase_errors(s.theta_hat, own.phi_star, nbr.theta_hat, nbr.phi_star)
        zeta = order.phase_penalty(theta_tilde, nbr.phase_mask)
        if p.flow_exchange:
            Phi, flows_out = order.penalty_flow(s.w, zeta, p.w_lower, flow_split, nbr.phase_mask)
            w_dot = order.weight_rate(zeta, Phi, nbr.flow_in, nbr.phase_mask, p.delta, p.zeta_eps)
        else:
            flows_out = np.zeros_like(nbr.flow_in)
            w_dot = zeros
        theta_dot, varpi_dot = order.order_rates(s.varpi_hat, s.w, theta_tilde, nbr.w, nbr.phase_mask, p.c1, p.c2, p.varpi0)
        c_used, z_used, z_dot = order.center_from_phase(s.theta_hat, s.varpi_hat, varpi_dot)
        c_dot = np.zeros(np.shape(s.c_hat), dtype=complex)
        z_dot_state = c_dot
    else:
        c_dot, z_dot = estimators.center_vector_rates(
            s.c_hat, s.z_hat, own.phi_star, nbr.phi_star, nbr.c_hat, nbr.z_hat, nbr.z_hat_dot, mask, inv_n, p.alpha1, p.alpha2
        )
        c_used, z_used, z_dot_state = s.c_hat, s.z_hat, z_dot
        theta_dot = varpi_dot = w_dot = zeta = zeros
        flows_out = np.zeros_like(nbr.flow_in)

    w_vec, w_vec_dot = control.desired_velocity(
        s.v_hat, v_hat_dot, s.psi_hat, psi_hat_dot, own.d_star, s.G_hat, s.G_hat_dot, G_hat_ddot, c_used, z_used, z_dot
    )
    v_check, psi_check, omega_check = control.unicycle_form(w_vec, w_vec_dot, p.eps_velocity)

    e_dot_free = estimators.error_observer_rate(
        s.e_hat,
        own.d_star,
        s.G_hat,
        s.G_hat_dot,
        c_used,
        z_used,
        s.v_hat,
        s.psi_hat,
        zeros,
        own.psi,
        nbr.e_hat,
        nbr.r_rel,
        nbr.d_star,
        nbr.G_hat,
        nbr.c_hat,
        mask,
        p.beta5,
    )
    if p.controller == "integrator":
        v, omega = control.integrator_control(
            w_vec, w_vec_dot, s.e_hat, e_dot_free, own.psi, p.k_integrator, p.k_heading, p.eps_velocity
        )
        clamped = np.zeros(np.shape(v), dtype=bool)
    else:
        x_t, y_t, psi_t = control.transformed_error(s.e_hat, own.psi, psi_check)
        v, omega, clamped = control.constrained_control(
            v_check, omega_check, x_t, y_t, psi_t, p.gamma1, p.gamma2, p.gamma3, p.intervals, p.saturate
        )
    if nbr.weight is not None:  # 0 < Σ w_j < 1: the command fades with the data (docstring); weights in {0, 1}: no-op
        fading = (n > 0) & (n < 1)
        if np.any(fading):
            iv = p.intervals
            v = np.where(fading, np.clip(v * n, iv.v_lo, iv.v_hi), v)
            omega = np.where(fading, np.clip(omega * n, iv.omega_lo, iv.omega_hi), omega)
    if np.any(holding):
        v = np.where(holding, 0.0, v)
        omega = np.where(holding, 0.0, omega)
    status = np.zeros(np.shape(v), dtype=np.int64)
    memory = None if guard is None else guard.memory
    if guard is not None and guard.params.enabled:
        iv = p.intervals
        # (S7)'s q_ref: the look-ahead velocity on the target, (sat v̌ + i l sat ω̌) e^{iψ̌} (0 while holding)
        q_ref = (sat(v_check, iv.V_lo, iv.V_hi) + 1j * guard.params.lookahead_m * sat(omega_check, iv.W_lo, iv.W_hi)) * np.exp(1j * psi_check)
        q_ref = np.where(holding, 0j, q_ref)
        res = safety.safety_filter(guard.params, v, omega, own.psi, guard.r_rel, guard.psi_nbr, guard.mask,
                                   (iv.v_lo, iv.v_hi, iv.omega_lo, iv.omega_hi), q_ref=q_ref, memory=guard.memory, dt=guard.dt,
                                   err_m=np.abs(s.e_hat), nbr_err_m=guard.nbr_err)
        v, omega, status, memory = res.v, res.omega, res.status, res.memory
    e_dot = e_dot_free - v * np.exp(1j * own.psi)

    deriv = Derivatives(
        c_hat=c_dot,
        z_hat=z_dot_state,
        v_hat=v_hat_dot,
        psi_hat=psi_hat_dot,
        G_hat=s.G_hat_dot,
        G_hat_dot=G_hat_ddot,
        e_hat=e_dot,
        theta_hat=theta_dot,
        varpi_hat=varpi_dot,
        w=w_dot,
    )
    if np.any(holding):
        hold = holding
        deriv = Derivatives(*(np.where(hold.reshape(hold.shape + (1,) * (d.ndim - hold.ndim)), 0.0, d) for d in deriv))
    return Update(deriv, v, omega, c_used, z_used, z_dot, flows_out, holding, clamped, v_check, omega_check, zeta, status, memory)


def finish_step(p: LawParams, s: EstimatorState, w_reset_draw: np.ndarray | None) -> EstimatorState:
    """After integrating: the weight reset of sec. 4.4.2 (rotating with flow exchange), else unchanged."""
    if p.mode == "rotating" and p.flow_exchange:
        return s._replace(w=order.reset_weights(s.w, p.w_lower, p.w_upper, w_reset_draw))
    return s


# Packed layout of what a neighbour needs, one float row per agent. Scalars first; then the complex
# vectors (ĉ, ẑ, ẑ̇, ê); then the matrices (Ĝ, Ĝ̇, Ĝ̈) as [α, β] pairs. Complex values are
# consecutive (re, im) floats, so a block is viewed as complex and rotated in one multiply.
SCALARS = ("d_star", "phi_star", "v_hat", "v_hat_dot", "psi_hat", "psi_hat_dot", "theta_hat", "w")
VECTORS = ("c_hat", "z_hat", "z_hat_dot", "e_hat")
MATRICES = ("G_hat", "G_hat_dot", "G_hat_ddot")
_NS = len(SCALARS)
VEC_BLOCK = slice(_NS, _NS + 2 * len(VECTORS))
MAT_BLOCK = slice(VEC_BLOCK.stop, VEC_BLOCK.stop + 4 * len(MATRICES))
WIDTH = MAT_BLOCK.stop
ANGLES = ("psi_hat", "theta_hat")  # shifted by −O_kj into the receiver's frame


def pack_rows(
    p: LawParams,
    own: OwnData,
    s: EstimatorState,
    z_hat_dot: np.ndarray,
    v_hat_dot: np.ndarray,
    psi_hat_dot: np.ndarray,
    G_hat_ddot: np.ndarray,
) -> np.ndarray:
    """The row (..., WIDTH) neighbours need: state ``s`` with the given derivatives, own frame.
    Rotating agents publish ĉ, ẑ derived from θ̂, ϖ̂ by (4.13); tracking agents their integrated ĉ, ẑ."""
    lead = np.shape(s.v_hat)
    if p.mode == "rotating":
        c_hat, z_hat, _ = order.center_from_phase(s.theta_hat, s.varpi_hat, np.zeros(lead))
    else:
        c_hat, z_hat = s.c_hat, s.z_hat
    out = np.empty((*lead, WIDTH))
    for i, x in enumerate((own.d_star, own.phi_star, s.v_hat, v_hat_dot, s.psi_hat, psi_hat_dot, s.theta_hat, s.w)):
        out[..., i] = x
    vecs = out[..., VEC_BLOCK].view(complex)
    for i, x in enumerate((c_hat, z_hat, z_hat_dot, s.e_hat)):
        vecs[..., i] = x
    mats = out[..., MAT_BLOCK].view(complex)
    for i, G in enumerate((s.G_hat, s.G_hat_dot, G_hat_ddot)):
        mats[..., 2 * i : 2 * i + 2] = G
    return out


_E = _NS + 2 * VECTORS.index("e_hat")  # ê's (re, im) columns


def row_error(rows: np.ndarray) -> np.ndarray:
    """|ê_j| = sqrt(x² + y²) of packed rows (..., WIDTH), m: frame invariant (the settled gate (S12) of
    :mod:`swarm.core.safety` reads it from each sensed neighbour's row; the compiled runtimes do the same sums)."""
    x, y = rows[..., _E], rows[..., _E + 1]
    return np.sqrt(x * x + y * y)


# advance_rows: each estimate and the derivative it is moved along (columns of the packed row)
_V, _PSI = SCALARS.index("v_hat"), SCALARS.index("psi_hat")
_VDOT, _PSIDOT = SCALARS.index("v_hat_dot"), SCALARS.index("psi_hat_dot")
_Z = slice(_NS + 2 * VECTORS.index("z_hat"), _NS + 2 * VECTORS.index("z_hat") + 2)
_ZDOT = slice(_NS + 2 * VECTORS.index("z_hat_dot"), _NS + 2 * VECTORS.index("z_hat_dot") + 2)
_G, _GDOT, _GDDOT = (slice(MAT_BLOCK.start + 4 * i, MAT_BLOCK.start + 4 * i + 4) for i in range(3))


def advance_rows(rows: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Published rows (..., M, WIDTH) moved ``s`` (..., M) seconds along the derivatives they carry:
    v̂ += s·v̂̇, ψ̂ += s·ψ̂̇, ẑ += s·ẑ̇, Ĝ += s·Ĝ̇ + s²/2·Ĝ̈, Ĝ̇ += s·Ĝ̈ (a new array; ĉ, ê, θ̂ and the
    frame-free pattern values, which carry no derivative, unchanged).

    Real time: a row holds its sender's estimates at its next tick t_j + h (:func:`pack_published`),
    used at t_k, when the published derivatives of (3.27)-(3.30) are the sender's at t_j. The
    discrete Jacobi step the estimators are stable for (:mod:`swarm.core.stability`) reads values
    at the time of use; moving each row by s = t_k − (t_j + h) gives it that, to first order (Ĝ:
    second). Without it, values that run up to a period ahead of their derivatives destabilise the
    consensus loops (docs/runtime.md, "Neighbour data moved to the time of use"). Linear in the
    row, so it commutes with the frame rotation of :func:`unpack_neighbours`.
    """
    out = np.array(rows, dtype=float)
    s = np.asarray(s, dtype=float)
    s1 = s[..., None]
    out[..., _V] += s * out[..., _VDOT]
    out[..., _PSI] += s * out[..., _PSIDOT]
    out[..., _Z] += s1 * out[..., _ZDOT]
    out[..., _G] += s1 * (out[..., _GDOT] + 0.5 * s1 * out[..., _GDDOT])
    out[..., _GDOT] += s1 * out[..., _GDDOT]
    return out


def pack_published(p: LawParams, own: OwnData, s: EstimatorState, u: Update) -> np.ndarray:
    """What an agent publishes after advancing to t_{n+1}: the new state with tick n's derivatives."""
    return pack_rows(p, own, s, u.z_dot_used, u.deriv.v_hat, u.deriv.psi_hat, u.deriv.G_hat_dot)


def unpack_neighbours(
    rows: np.ndarray,
    O_rel: np.ndarray,
    r_rel: np.ndarray,
    mask: np.ndarray,
    phase_mask: np.ndarray,
    flow_in: np.ndarray,
    weight: np.ndarray | None = None,
) -> NeighbourView:
    """Build the :class:`NeighbourView` from published rows (..., M, WIDTH) in each sender's frame.

    ``O_rel`` (..., M): relative orientation O_kj = O_k − O_j (sensed); ``r_rel`` (..., M) complex:
    sensed relative positions in k's frame. Remark 3.5: vectors x ↦ R(−O_kj) x = e^{−iO_kj} x,
    angles ψ ↦ ψ − O_kj, matrices (α, β) ↦ (α, e^{−2iO_kj} β); frame-free scalars unchanged.
    ``weight`` (..., M): the slots' weights in [0, 1] (:func:`agent_update`), None for the thesis's.
    """
    rows = np.ascontiguousarray(rows)
    rot = np.exp(-1j * O_rel)
    vecs = rows[..., VEC_BLOCK].view(complex) * rot[..., None]
    factor = np.ones((*O_rel.shape, 1, 2), dtype=complex)
    factor[..., 0, 1] = rot * rot
    mats = rows[..., MAT_BLOCK].view(complex).reshape(*O_rel.shape, len(MATRICES), 2) * factor
    return NeighbourView(
        mask=mask,
        phase_mask=phase_mask,
        r_rel=r_rel,
        flow_in=flow_in,
        d_star=rows[..., 0],
        phi_star=rows[..., 1],
        v_hat=rows[..., 2],
        v_hat_dot=rows[..., 3],
        psi_hat=rows[..., 4] - O_rel,
        psi_hat_dot=rows[..., 5],
        theta_hat=rows[..., 6] - O_rel,
        w=rows[..., 7],
        c_hat=vecs[..., 0],
        z_hat=vecs[..., 1],
        z_hat_dot=vecs[..., 2],
        e_hat=vecs[..., 3],
        G_hat=mats[..., 0, :],
        G_hat_dot=mats[..., 1, :],
        G_hat_ddot=mats[..., 2, :],
        weight=weight,
    )
