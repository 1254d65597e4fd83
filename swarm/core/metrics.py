"""How far a run is from its goal, in the world frame (evaluation only: agents never see these).

| quantity                                        | source       | function                 |
|-------------------------------------------------|--------------|--------------------------|
| e_k = r0 − r_k + d*_k G0 c*_k, max_k |e_k|        | (3.5), (3.2) | :func:`tracking_error`   |
| min_θ max_k |r0 + d*_k G0 u(θ + φ^r_k) − r_k|     | (4.2)        | :func:`rotating_error`   |
| counter-clockwise order starting at agent 1      | sec. 4.1     | :func:`ccw_order`        |
| time after which an error stays below a level    | —            | :func:`settle_time`      |
| closest pair of agents                           | —            | :func:`closest_pair`     |
"""

from __future__ import annotations

import numpy as np


def tracking_error(
    r: np.ndarray, r0: np.ndarray, G0: np.ndarray, psi_c: np.ndarray, d_star: np.ndarray, phi_star: np.ndarray
) -> np.ndarray:
    """max_k |e_k| with e_k from (3.5), c*_k = u(ψ_c + φ*_k). ``r`` (..., N, 2), ``r0`` (..., 2),
    ``G0`` (..., 2, 2), ``psi_c`` (...). Returns (...), m."""
    ang = psi_c[..., None] + phi_star
    c = np.stack((np.cos(ang), np.sin(ang)), -1)
    target = r0[..., None, :] + d_star[..., None] * np.einsum("...ij,...j->...i", G0[..., None, :, :], c)
    return np.sqrt(((target - r) ** 2).sum(-1)).max(-1)


def rotating_targets(r0: np.ndarray, G0: np.ndarray, theta: np.ndarray, d_star: np.ndarray, phi_r: np.ndarray) -> np.ndarray:
    """r0 + d*_k G0 u(θ + φ^r_k) for common phases ``theta`` (..., K) → (..., K, N, 2)."""
    ang = theta[..., :, None] + phi_r
    c = np.stack((np.cos(ang), np.sin(ang)), -1)
    return r0[..., None, None, :] + d_star[..., None] * np.einsum("...ij,...j->...i", G0[..., None, None, :, :], c)


def _trig2_max(c0: np.ndarray, C1: np.ndarray, C2: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """max over agents of c0 + Re(C1 e^{iθ}) + Re(C2 e^{2iθ}) for coefficients (N, n) and phases ``theta``
    (K,) → (n, K): one matrix product, then an elementwise maximum over the agents' slabs."""
    N, n = c0.shape
    coef = np.stack((c0, C1.real, C1.imag, C2.real, C2.imag), -1).reshape(N * n, 5)
    basis = np.stack((np.ones(theta.size), np.cos(theta), -np.sin(theta), np.cos(2 * theta), -np.sin(2 * theta)))
    return np.maximum.reduce((coef @ basis).reshape(N, n, theta.size), axis=0)


def rotating_error(
    r: np.ndarray, r0: np.ndarray, G0: np.ndarray, d_star: np.ndarray, phi_r: np.ndarray, grid: int = 180, chunk: int = 4096
) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the best-fitting rotating target: min over θ of max_k |r0 + d*_k G0 u(θ + φ^r_k) − r_k|.

    A grid of ``grid`` phases followed by four refinements around the best one, each 20 times finer
    (the objective is Lipschitz in θ with constant max d*_k σ(G0), so the refined minimum is within
    about 1e-6 m of exact for the thesis's patterns). Returns (error (...), best θ (...)).

    In the complex plane G0 z = α z + β z̄, α = ((a + d) + i(c − b))/2, β = ((a − d) + i(c + b))/2 for
    G0 = [[a, b], [c, d]], so agent k's miss at phase θ is z_k = o_k + A_k e^{iθ} + B_k e^{−iθ}
    (o_k = r0 − r_k, A_k = d*_k α e^{iφ^r_k}, B_k = d*_k β e^{−iφ^r_k}) and
    |z_k|² = |o_k|² + |A_k|² + |B_k|² + Re(2(ō_k A_k + o_k B̄_k) e^{iθ}) + Re(2 A_k B̄_k e^{2iθ}):
    a trigonometric polynomial of degree 2, evaluated on each grid as one matrix product. It picks
    the best phase; the error returned is max_k |z_k| there, computed directly (no cancellation).
    ``chunk`` leading entries at a time (bounded memory for long sweeps).
    """
    lead = r.shape[:-2]
    N = r.shape[-2]
    rz = (r[..., 0] + 1j * r[..., 1]).reshape(-1, N)
    L = rz.shape[0]
    r0b = np.broadcast_to(r0, (*lead, 2)).reshape(L, 2)
    Gb = np.broadcast_to(G0, (*lead, 2, 2)).reshape(L, 2, 2)
    ga, gb, gc, gd = Gb[:, 0, 0], Gb[:, 0, 1], Gb[:, 1, 0], Gb[:, 1, 1]
    alpha = 0.5 * ((ga + gd) + 1j * (gc - gb))
    beta = 0.5 * ((ga - gd) + 1j * (gc + gb))
    dk = np.broadcast_to(d_star, (*lead, N)).reshape(L, N)
    phase = np.broadcast_to(np.exp(1j * np.asarray(phi_r, dtype=float)), (*lead, N)).reshape(L, N)
    err_out = np.empty(L)
    theta_out = np.empty(L)
    base = np.linspace(0.0, 2.0 * np.pi, grid, endpoint=False)
    fine = np.linspace(-1.0, 1.0, 41)
    for i0 in range(0, L, chunk):
        sl = slice(i0, min(L, i0 + chunk))
        A = (dk[sl] * alpha[sl, None]) * phase[sl]  # (n, N)
        B = (dk[sl] * beta[sl, None]) * np.conj(phase[sl])
        o = (r0b[sl, 0] + 1j * r0b[sl, 1])[:, None] - rz[sl]
        C1 = 2.0 * (np.conj(o) * A + o * np.conj(B))
        C2 = 2.0 * A * np.conj(B)
        c0 = o.real**2 + o.imag**2 + A.real**2 + A.imag**2 + B.real**2 + B.imag**2
        c0, C1, C2 = c0.T.copy(), C1.T.copy(), C2.T.copy()  # agent-major: the maximum over agents is over slabs
        sq = _trig2_max(c0, C1, C2, base)  # (n, grid): max_k |z_k|²
        best = base[sq.argmin(-1)]
        step = 2.0 * np.pi / grid
        for _ in range(4):  # around θ_b: the same polynomial in δ = θ − θ_b, coefficients turned by e^{iθ_b}, e^{2iθ_b}
            turn = np.exp(1j * best)
            delta = step * fine
            sq = _trig2_max(c0, C1 * turn, C2 * (turn * turn), delta)
            best = best + delta[sq.argmin(-1)]
            step = step / 20.0
        e = np.exp(1j * best)[:, None]
        err_out[sl] = np.abs(o + A * e + B * np.conj(e)).max(-1)
        theta_out[sl] = best
    return err_out.reshape(lead), theta_out.reshape(lead)


def ccw_order(r: np.ndarray, r0: np.ndarray, G0: np.ndarray) -> list[int]:
    """Agent ids (1-based) in counter-clockwise order around the reference, starting at agent 1.

    The affine distortion is undone first (G0⁻¹ (r_k − r0)) so that a sheared or scaled pattern
    keeps its order. ``r`` (N, 2), ``r0`` (2,), ``G0`` (2, 2).
    """
    local = np.linalg.solve(G0, (r - r0).T).T
    ang = np.arctan2(local[:, 1], local[:, 0])
    ids = list(np.argsort(ang) + 1)
    i = ids.index(1)
    return [int(x) for x in ids[i:] + ids[:i]]


def desired_order(phi_r: np.ndarray) -> list[int]:
    """The counter-clockwise order the pattern phases φ^r_k prescribe, starting at agent 1."""
    ids = list(np.argsort(np.mod(np.asarray(phi_r) - phi_r[0], 2.0 * np.pi)) + 1)
    return [int(x) for x in ids]


def settle_time(t: np.ndarray, error: np.ndarray, level: float) -> float | None:
    """The time after which ``error`` stays below ``level`` until the end; None if it never does.
    A non-finite error is never below any level."""
    above = np.nonzero(~(error < level))[0]  # NaN fails the comparison: it counts as above
    if above.size == 0:
        return float(t[0])
    last = int(above[-1])
    if last == t.size - 1:
        return None
    return float(t[last + 1])


def closest_pair(r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closest pair of agents at each instant: ``r`` (..., N, 2) positions, N ≥ 2. Returns
    (distance (...) m, first agent (...), second agent (...)), agents as 0-based indices, first < second."""
    N = r.shape[-2]
    i, j = np.triu_indices(N, 1)
    d = np.sqrt(((r[..., i, :] - r[..., j, :]) ** 2).sum(-1))  # (..., pairs)
    best = np.argmin(np.where(np.isnan(d), np.inf, d), axis=-1)
    return np.take_along_axis(d, best[..., None], -1)[..., 0], i[best], j[best]
