"""Collision safety filter: a distributed, reciprocal barrier on look-ahead points that keeps (3.19)'s box.

Each agent k, in its own frame, minimally changes its nominal command (v_k, ω_k) of (3.19)/(4.14) so
that no pair of bodies (discs of radius R) overlaps, and the result stays in [v−, v+] × [ω−, ω+].

| step                                             | equation (below)  | function                        |
|--------------------------------------------------|-------------------|---------------------------------|
| look-ahead point and its velocity                | (S1), (S2)        | :func:`lookahead_velocity`      |
| pair barrier, agent k's half of its rate         | (S3), (S4), (S4') | :func:`barrier_rows`, :func:`filter_one` |
| the filter: weighted QP in (v, ω), exact         | (S5)              | :func:`filter_one` (scalar), :func:`safety_filter` (batched) |
| 2-D QP over half-planes, closed form             | (S5)              | :func:`qp_on_lines`             |
| infeasible: max-min barrier slack over the box   | (S6)              | :func:`maxmin_on_box`           |
| deadlock tie-break (right-hand rule)             | (S7)              | :func:`filter_one`              |
| memory: a committed detour after blocked progress | (S9)             | :func:`filter_step`, :func:`safety_filter` (``memory=``) |
| a settled agent makes room                       | (S10)             | :func:`make_room`, :func:`filter_step`, :func:`safety_filter` (``err_m=``) |
| stuck gate: cone and commitment only without progress | (S11)        | :func:`filter_step`, :func:`safety_filter` (``memory=``, ``err_m=``) |
| settled gate: cone and commitment on a settled neighbour | (S12)     | :func:`filter_step` (``nbr_err``), :func:`safety_filter` (``nbr_err_m=``) |
| margin for one sampled, delayed tick             | (S8)              | :func:`required_margin`         |

**Construction.** The unicycle (3.1) cannot move sideways, so the barrier is put on the look-ahead
point a distance l ahead of the axle (Olfati-Saber's near-identity diffeomorphism, ACC 2002; the
Robotarium's ``create_si_to_uni_mapping`` "projection distance", Pickem et al., ICRA 2017):

    p_k = r_k + l u(ψ_k)                                                     (S1)
    ṗ_k = v_k u(ψ_k) + l ω_k R(π/2) u(ψ_k) = (v_k + i l ω_k) e^{iψ_k}          (S2)

an invertible linear map of (v_k, ω_k) for l > 0, so the non-holonomy is handled exactly. With
D = 2R + 2l + m, |p_k − p_j| ≥ D implies |r_k − r_j| ≥ |p_k − p_j| − 2l ≥ 2R + m: the disc of radius
R + l about p_k covers the body. The pair barrier (a control barrier function, Ames et al., IEEE TAC
2017; Ames et al., ECC 2019) is

    h_kj = |p_k − p_j|² − D²,   ḣ_kj = 2 (p_k − p_j)·(ṗ_k − ṗ_j).                 (S3)

Responsibility is shared without messages (reciprocal barrier certificates, Wang, Ames, Egerstedt,
IEEE T-RO 2017; the reciprocity of ORCA, van den Berg et al., ISRR 2011): agent k enforces its half

    2 (p_k − p_j)·ṗ_k ≥ b_kj,  b_kj = −(γ/2) h_kj                                (S4)

so when both agents do, ḣ_kj ≥ −γ h_kj and {h ≥ 0} is forward invariant. Where k has an estimate
of ṗ_j it takes b_kj = max(−(γ/2) h_kj, −γ h_kj + 2 (p_k − p_j)·ṗ_j): its half, or all of it if j
is seen not to do its own (never less than its half, so two agents that both estimate never both
relax). (S4) is linear in (v_k, ω_k): a_v v + a_ω ω ≥ b with a_v = 2 d·u(ψ_k),
a_ω = 2 l d·R(π/2)u(ψ_k), d = p_k − p_j.

The halves act on world-frame velocities, so a formation's common motion is charged to the agent
behind: of two agents moving with the formation, the one ahead may close on the one behind at |d̂·c|
in the formation's frame, and a passing agent drags a settled one off its slot. With
``formation_frame`` each agent also keeps its half relative to its formation velocity q_ref of (S7):

    2 d·ṗ_k ≥ max(b_kj, −(γ/2) h_kj + 2 d·q_ref)                                          (S4')

which binds only for the agent ahead (d·q_ref > 0). It is never looser than (S4), for any q_ref, so
the pair sum and forward invariance are those of (S4), and the two agents need not agree on q_ref.
When the tightened rows admit no command, the plain rows (S4) are solved instead.

**Stopping is always feasible while h ≥ 0.** (v, ω) = (0, 0) gives ṗ_k = 0, and 0 ≥ −(γ/2) h_kj holds
for every neighbour with h_kj ≥ 0; (0, 0) lies in the box since v− < 0 < v+ and ω− < 0 < ω+
(sec. 3.3). So (S5) is feasible whenever no pair has entered its inflated disc, unless an estimated
neighbour velocity demands more than k's half (a neighbour charging at k: then k may have to flee).

**The QP** (what is new here: the (v, ω) box of (3.19) is a hard constraint of the filter, not a clip
applied after it, as the Robotarium's unicycle certificates do):

    min  w_v (v − v_nom)² + w_ω (ω − ω_nom)²  s.t. (S4) for every sensed j, v− ≤ v ≤ v+, ω− ≤ ω ≤ ω+   (S5)

Two variables, so the exact optimum is found by enumeration: for a strictly convex QP the optimum is
the projection of the nominal onto the affine hull of its active set (rank 0, 1 or 2 in the plane),
i.e. the nominal itself, its projection onto one constraint line, or the intersection of two lines;
the optimum is the feasible candidate of least cost (:func:`qp_on_lines`). The weights default to
w_v = 1, w_ω = l² (m²): then the cost is |Δṗ_k|², the change of the look-ahead velocity, and (S5) is
the single-integrator barrier QP of Wang et al. on ṗ_k in k's body frame with the rectangular box
[v−, v+] × [l ω−, l ω+]. Other weights trade turning against braking (``turn_weight_m2``).

**Infeasible** (only when some h < 0 already: a start inside the inflated disc, noise, delay, a
non-cooperating neighbour): the input in the box that maximises the smallest barrier slack,
normalised to m/s, (a·x − b)/(2|d|) (an LP in (v, ω, t), solved exactly by vertex enumeration,
:func:`maxmin_on_box`), status :data:`INFEASIBLE`.                                         (S6)

**Deadlock** (two agents head-on, a ring pushing through its centre: the half-planes cancel the
nominal exactly and everyone stops): the test and the turn act on the nominal's motion *relative to
the formation*, ρ_nom = q_nom − q_ref, where q_ref is the look-ahead velocity k would have exactly
on its target (:func:`swarm.core.laws.agent_update` passes (sat v̌ + i l sat ω̌) e^{iψ̌} of (3.19);
0 for a fixed goal). When the filter has cut ρ_nom to less than ``deadlock_ratio`` of its length
along itself, and a neighbour ahead of ρ_nom is one that cut it, agent k rotates ρ_nom to its right
by ``deadlock_turn_rad``, adds q_ref back and solves (S5) again (status :data:`DEADLOCK_BREAK`).
The rule also fires when ρ_nom points within ``deadlock_cone_rad`` of a neighbour whose look-ahead
point is closer than D + l, whatever the progress (an agent held at a stand-off behind a settled one
with a weak nominal; tested on the violated row only, it fired for one tick and chattered).
Deterministic in k's own frame, no messages: every agent keeps right, so a head-on pair passes left
side to left side and a ring turns into a roundabout (the right-hand rule of Zhou, Wang,
Bandyopadhyay, Schwager, IEEE RA-L 2017). Relative to the formation, because two agents that swap
places inside a moving formation both keep its velocity: measured on q_nom the cut is small (only
the part toward each other goes), so no deadlock would be seen while the pair drives side by side
for good (configs/crossing.toml did, with q_ref = 0).                                      (S7)

**Memory** (:func:`filter_step`, off unless ``commit_s`` > 0): the rules above are memoryless, so an
agent held at a stand-off, or two agents aimed through each other, are let go and caught again tick
after tick. Each agent keeps a running mean of "blocked" (the filter changed its nominal while a
neighbour in contact lies ahead of ρ_nom); when it reaches 1/2 the agent commits for T = ``commit_s``
to the nominal q_ref + σ s_c i d̂ (d = p_k − p_j, j the nearest neighbour in contact): it drives round
j at s_c relative to the formation, counter-clockwise (σ = +1) or, with ``commit_side_rad``, on the
side of j that ρ_nom points to. Only the nominal entering (S5) changes, never the rows, so every
guarantee above holds with it. With σ = +1 on both sides a committed pair turns about its midpoint
and cannot push along the same direction (the lock of range20 seed 29).                     (S9)

**Making room** (:func:`make_room`, off unless ``yield_speed_m_s`` > 0): the rules above move only the
agent that presses, and an agent pressed into a gap between two settled agents barely wider than 2D
cannot pass on its own: the gap must open. An agent within ``yield_error_m`` of its slot (by its own
|ê_k| of (3.31)) adds to its nominal a push away from the neighbours closer than D + ``yield_reach_m``,
turned counter-clockwise by ``yield_turn_rad`` (it steps to the presser's left, the side (S9)'s detour
passes on); the gate closes as its own error grows. Only the nominal changes, never the rows.   (S10)

**Stuck gate** (off unless ``stuck_rate_m_s`` > 0): the cone of (S7) and the blocked ticks of (S9)
fire on ordinary passing encounters too, where they only perturb agents that are closing on their
slots anyway. With the gate they act only while ē − |ê_k| < u_s W_s, ē the agent's own |ê_k| of (3.31)
low-passed with time constant W_s = ``stuck_window_s``, u_s = ``stuck_rate_m_s``: evidence, from k's own
estimator and nothing else, that its error has stopped falling at u_s (:func:`filter_step`).       (S11)

**Settled gate** (off unless ``settled_error_m`` > 0): the other side of the pair. Each neighbour's
published row carries its own ê_j of (3.31) (|ê_j| is frame invariant), so the cone of (S7) and the
blocked ticks of (S9) also act on a neighbour j with |ê_j| < e_set = ``settled_error_m``: for the pair
(k, j) they act when

    stuck_k (S11)  or  |ê_j| < e_set;   a sensed body with no row this tick: |ê_j| = +inf (not settled)   (S12)

(without (S11), ``stuck_rate_m_s`` = 0, only the second clause). An agent pressed against a settled ring
gets them at once; two agents that meet while both converge do not. Only the nominal changes, never the rows.

**Discrete time** (:func:`required_margin`, docs/safety.md): with data τ old and the command held
for dt, a tick whose sample has h ≥ 0 keeps |p_k − p_j| ≥ D − m_req over its whole application when
γ dt ≤ 1, with

    m_req = 2 s τ + s ω̄ dt (2τ + dt),   s = sqrt(v̄² + l² ω̄²),  v̄ = max(|v−|, v+), ω̄ = max(|ω−|, ω+)   (S8)

(each look-ahead point moves at most s τ while the sample ages; the heading turns at most ω̄(τ + dt)
while the command is held). With m ≥ m_req the bodies stay ≥ 2R apart.

Conventions: everything in agent k's own frame (Remark 3.5): own position is the origin, ``psi`` is
k's heading, ``r_rel`` (…, M) complex the sensed r_jk^k, ``psi_nbr`` (…, M) the neighbours' headings
in k's frame (ψ_j^j − O_kj), ``p_dot_nbr`` (…, M) complex their look-ahead velocities in k's frame.
The output depends only on frame-invariant quantities (dot products), so rotating k's frame leaves
it unchanged. :func:`filter_one` and its helpers use scalar loops, ``math`` and 1-D float arrays only,
so numba can compile them unchanged (register the helpers in :data:`SCALAR_HELPERS` with
``numba.extending.register_jitable`` before jitting :func:`filter_one`); :func:`safety_filter` is the
same algorithm vectorised over any leading shape, and the tests hold the two equal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from swarm.errors import ConfigError

# statuses of one call (counted by the runtimes)
NOMINAL = 0  # the nominal command satisfied every constraint: returned unchanged
MODIFIED = 1  # the QP moved the command (a barrier or the box was active)
INFEASIBLE = 2  # no command in the box keeps every barrier: the max-min slack command (S6)
DEADLOCK_BREAK = 3  # the right-hand rule rotated the nominal before the QP (S7)
STATUS_NAMES = ("nominal", "modified", "infeasible", "deadlock_break")

# indices of the float vector the scalar functions read (:meth:`SafetyParams.vector`)
(P_DIST, P_LOOK, P_GAMMA, P_SQRT_WV, P_SQRT_WW, P_DEAD_RATIO, P_DEAD_COS, P_DEAD_SIN, P_FRAME, P_DEAD_CONE,
 P_COMMIT_S, P_COMMIT_WINDOW, P_COMMIT_SPEED, P_COMMIT_REACH, P_COMMIT_MIN, P_COMMIT_CLEAR, P_COMMIT_SIDE,
 P_YIELD_SPEED, P_YIELD_REACH, P_YIELD_ERROR, P_YIELD_COS, P_YIELD_SIN, P_YIELD_WINDOW,
 P_STUCK_RATE, P_STUCK_WINDOW, P_SETTLED) = range(26)
N_PARAMS = 26

# the filter's per-agent memory of (S9) (:func:`filter_step`): float vector, carried from tick to tick
MEM_BLOCKED = 0  # running mean (time constant commit_window_s) of "blocked by a neighbour in contact ahead"
MEM_COMMIT = 1  # seconds of the committed detour left (0: none)
MEM_SENSE = 2  # the detour's sense about the neighbour: +1 counter-clockwise (or 0, not yet set), −1 clockwise
MEM_PRESSED = 3  # running mean (time constant yield_window_s) of "a neighbour within D + yield_reach_m" (S10)
MEM_ERR_LP = 4  # |ê_k| low-passed (time constant stuck_window_s), m, for the stuck gate (S11)
MEM_SEEN = 5  # 1 once the stuck gate has seen a tick (MEM_ERR_LP set), 0 before
N_MEMORY = 6
COMMIT_TRIGGER = 0.5  # the running mean at which the agent commits

_REL_TOL = 1e-9  # feasibility tolerance, relative to the magnitude of a constraint's terms
_ABS_TOL = 1e-12
_TINY = 1e-24  # squared norms below this are a vanishing constraint normal
_MIN_SPEED = 1e-6  # m/s: a nominal look-ahead speed below this is "standing still" (no deadlock test)


@dataclass(frozen=True, slots=True)
class SafetyParams:
    """Parameters of the filter (``[safety]`` of a scenario).

    ``enabled``: run the filter. ``radius_m``: R, each body's radius (pairs keep centres ≥ 2R apart).
    ``lookahead_m``: l > 0, distance of the look-ahead point ahead of the axle (S1); larger l gives
    more sideways authority (l ω̄) and a larger inflation 2l of the pair distance. ``margin_m``: m ≥ 0,
    what discrete time and delay may eat (S8). ``gamma``: γ > 0, barrier rate, 1/s (a pair may close
    its barrier h at most at rate γh). ``speed_weight``: w_v, ``turn_weight_m2``: w_ω in m² (None: l²,
    the look-ahead metric). ``deadlock_ratio``: progress below which a cut counts as a deadlock (0: no tie-break),
    ``deadlock_turn_rad``: how far the right-hand rule rotates the nominal (S7). ``range_m``: the
    safety sensing range, m: every agent within it (centre to centre) is a safety neighbour, whatever
    the communication graph (:func:`required_range` is the least that keeps (S8) meaningful).
    ``max_neighbours``: at most this many of them, the nearest, enter the filter.
    ``formation_frame``: the agent ahead keeps its half relative to q_ref too (S4').
    ``deadlock_cone_rad``: a nominal aimed within this of a neighbour in contact is a deadlock (S7; 0: off).
    ``commit_s``: T, how long a committed detour (S9) lasts, s (0: no memory, the filter is stateless);
    ``commit_window_s``: W, the time constant of the blocked-progress mean that triggers it, s;
    ``commit_speed_m_s``: the detour's speed about the neighbour, relative to the formation, m/s;
    ``commit_reach_m``: a neighbour is in contact for (S9) when the look-ahead points are closer than D + this;
    ``commit_min_speed_m_s``: a tick counts as blocked only if |ρ0| is at least this (a settled agent does not commit);
    ``commit_until_clear``: the commitment also ends once no neighbour in contact lies ahead of ρ0;
    ``commit_side_rad``: > 0: the detour goes round on the side of ρ0 unless ρ0 is aimed within this of
    the neighbour (then counter-clockwise); 0: always counter-clockwise.
    ``stuck_rate_m_s``: > 0: the stuck gate (S11): the cone of (S7) and the commitment (S9) act only while
    the agent's own |ê_k|, low-passed over ``stuck_window_s``, falls slower than this, m/s (0: off).
    ``settled_error_m``: e_set > 0: the settled gate (S12): the cone and the commitment also act on a
    neighbour whose published |ê_j| is below this, m (0: off); with ``stuck_rate_m_s`` = 0 they act only then.
    """

    enabled: bool = False
    radius_m: float = 0.4
    lookahead_m: float = 0.2
    margin_m: float = 0.1
    gamma: float = 8.0
    speed_weight: float = 1.0
    turn_weight_m2: float | None = None
    deadlock_ratio: float = 0.1
    deadlock_turn_rad: float = math.pi / 2
    range_m: float = 6.0
    max_neighbours: int = 8
    formation_frame: bool = False
    deadlock_cone_rad: float = 0.0
    commit_s: float = 0.0
    commit_window_s: float = 2.0
    commit_speed_m_s: float = 0.5
    commit_reach_m: float = 0.6
    commit_min_speed_m_s: float = 0.03
    commit_until_clear: bool = False
    commit_side_rad: float = 0.0
    yield_speed_m_s: float = 0.0
    yield_reach_m: float = 0.2
    yield_error_m: float = 0.3
    yield_turn_rad: float = 0.0
    yield_window_s: float = 0.0
    stuck_rate_m_s: float = 0.0
    stuck_window_s: float = 2.0
    settled_error_m: float = 0.0

    def __post_init__(self) -> None:
        checks = (
            ("radius_m", self.radius_m > 0.0, "must be > 0"),
            ("lookahead_m", self.lookahead_m > 0.0, "must be > 0 (the look-ahead map (S2) is singular at l = 0)"),
            ("margin_m", self.margin_m >= 0.0, "must be ≥ 0"),
            ("gamma", self.gamma > 0.0, "must be > 0"),
            ("speed_weight", self.speed_weight > 0.0, "must be > 0"),
            ("turn_weight_m2", self.turn_weight_m2 is None or self.turn_weight_m2 > 0.0, "must be > 0"),
            ("deadlock_ratio", 0.0 <= self.deadlock_ratio < 1.0, "must be in [0, 1)"),
            ("deadlock_turn_rad", 0.0 < self.deadlock_turn_rad <= math.pi / 2, "must be in (0, π/2]"),
            ("deadlock_cone_rad", 0.0 <= self.deadlock_cone_rad < math.pi / 2, "must be in [0, π/2)"),
            ("commit_s", self.commit_s >= 0.0, "must be ≥ 0"),
            ("commit_window_s", self.commit_window_s > 0.0, "must be > 0"),
            ("commit_speed_m_s", self.commit_speed_m_s > 0.0, "must be > 0"),
            ("commit_reach_m", self.commit_reach_m >= 0.0, "must be ≥ 0"),
            ("commit_min_speed_m_s", self.commit_min_speed_m_s >= 0.0, "must be ≥ 0"),
            ("commit_side_rad", 0.0 <= self.commit_side_rad < math.pi / 2, "must be in [0, π/2)"),
            ("yield_speed_m_s", self.yield_speed_m_s >= 0.0, "must be ≥ 0"),
            ("yield_reach_m", self.yield_reach_m > 0.0, "must be > 0"),
            ("yield_error_m", self.yield_error_m > 0.0, "must be > 0"),
            ("yield_turn_rad", 0.0 <= self.yield_turn_rad <= math.pi / 2, "must be in [0, π/2]"),
            ("yield_window_s", self.yield_window_s >= 0.0, "must be ≥ 0"),
            ("stuck_rate_m_s", self.stuck_rate_m_s >= 0.0, "must be ≥ 0"),
            ("stuck_window_s", self.stuck_window_s > 0.0, "must be > 0"),
            ("settled_error_m", self.settled_error_m >= 0.0, "must be ≥ 0"),
            ("range_m", self.range_m > 0.0, "must be > 0"),
            ("max_neighbours", self.max_neighbours >= 1, "must be ≥ 1"),
        )
        for name, ok, why in checks:
            value = getattr(self, name)
            if not (ok and (value is None or math.isfinite(value))):
                raise ConfigError(f"safety.{name} {why}, got {value!r}", f"$.safety.{name}")

    @property
    def distance_m(self) -> float:
        """D = 2R + 2l + m: the look-ahead points' keep-out distance (S3)."""
        return 2.0 * self.radius_m + 2.0 * self.lookahead_m + self.margin_m

    @property
    def omega_weight(self) -> float:
        """w_ω, m² (l² unless ``turn_weight_m2`` is given)."""
        return self.lookahead_m**2 if self.turn_weight_m2 is None else self.turn_weight_m2

    def vector(self) -> np.ndarray:
        """The floats :func:`filter_one` reads, indices ``P_*``."""
        beta = self.deadlock_turn_rad
        out = np.empty(N_PARAMS)
        out[P_DIST] = self.distance_m
        out[P_LOOK] = self.lookahead_m
        out[P_GAMMA] = self.gamma
        out[P_SQRT_WV] = math.sqrt(self.speed_weight)
        out[P_SQRT_WW] = math.sqrt(self.omega_weight)
        out[P_DEAD_RATIO] = self.deadlock_ratio
        out[P_DEAD_COS] = math.cos(beta)
        out[P_DEAD_SIN] = math.sin(beta)
        out[P_FRAME] = 1.0 if self.formation_frame else 0.0
        out[P_DEAD_CONE] = math.cos(self.deadlock_cone_rad) if self.deadlock_cone_rad > 0.0 else 2.0  # 2: never
        out[P_COMMIT_S] = self.commit_s
        out[P_COMMIT_WINDOW] = self.commit_window_s
        out[P_COMMIT_SPEED] = self.commit_speed_m_s
        out[P_COMMIT_REACH] = self.commit_reach_m
        out[P_COMMIT_MIN] = self.commit_min_speed_m_s
        out[P_COMMIT_CLEAR] = 1.0 if self.commit_until_clear else 0.0
        out[P_COMMIT_SIDE] = math.cos(self.commit_side_rad) if self.commit_side_rad > 0.0 else -2.0  # −2: always counter-clockwise
        out[P_YIELD_SPEED] = self.yield_speed_m_s
        out[P_YIELD_REACH] = self.yield_reach_m
        out[P_YIELD_ERROR] = self.yield_error_m
        out[P_YIELD_COS] = math.cos(self.yield_turn_rad)
        out[P_YIELD_SIN] = math.sin(self.yield_turn_rad)
        out[P_YIELD_WINDOW] = self.yield_window_s
        out[P_STUCK_RATE] = self.stuck_rate_m_s
        out[P_STUCK_WINDOW] = self.stuck_window_s
        out[P_SETTLED] = self.settled_error_m
        return out


def required_margin(dt: float, age_s: float, v_max: float, omega_max: float, lookahead_m: float) -> float:
    """m_req of (S8), m: what one tick of ``dt`` held, on data ``age_s`` old, can eat of the distance.

    ``v_max`` = max(|v−|, v+), m/s; ``omega_max`` = max(|ω−|, ω+), rad/s. Derivation (docs/safety.md):
    for s ∈ [0, dt] into the tick, d(s) = d̃ + (ε_k − ε_j) + s (ṗ̃_k − ṗ̃_j) + (ρ_k − ρ_j), where d̃ is
    the sampled p_k − p_j, ε the look-ahead displacement while the sample aged (|ε| ≤ s_max τ), ṗ̃ the
    look-ahead velocity (S2) the filter computed with the sampled heading, and ρ the effect of the
    heading having turned since the sample (|ρ| ≤ s_max ω̄ (τ s + s²/2)). |d̃ + x|² ≥ |d̃|² + 2 d̃·x for
    any x, so with (S4) for both agents |d̃ + s(ṗ̃_k − ṗ̃_j)|² ≥ |d̃|² − γ s h̃ ≥ D² whenever h̃ ≥ 0 and
    γ s ≤ 1; by the triangle inequality |d(s)| ≥ D − 2 s_max τ − s_max ω̄ dt (2τ + dt).
    """
    s_max = math.hypot(v_max, lookahead_m * omega_max)
    return 2.0 * s_max * age_s + s_max * omega_max * dt * (2.0 * age_s + dt)


def required_range(distance_m: float, dt: float, age_s: float, v_max: float, omega_max: float, lookahead_m: float) -> float:
    """The least safety sensing range, m (centre to centre): D + 2l + 2 s_max (τ + dt).

    A pair farther apart than this cannot reach the inflated disc within one sample's age and one
    held tick (each look-ahead point moves at most s_max = sqrt(v̄² + l² ω̄²) per second, and the
    look-ahead points are within l of the centres), so an agent that senses every other agent
    within it has every constraint of (S4) that can become active before its next sample.
    """
    s_max = math.hypot(v_max, lookahead_m * omega_max)
    return distance_m + 2.0 * lookahead_m + 2.0 * s_max * (age_s + dt)


def default_range(distance_m: float, gamma: float, v_max: float, omega_max: float, lookahead_m: float) -> float:
    """The default safety sensing range, m: D + 2l + 4 s_max/γ (docs/safety.md).

    Beyond it the half-constraint (S4) lets the pair close at full speed (2 (p_k − p_j)·ṗ_k ≥
    −(γ/2) h is slack for |ṗ_k| ≤ s_max once |d| ≥ D + 4 s_max/γ), so sensing a neighbour only there
    changes no command: a neighbour entering the range never cuts the command abruptly.
    """
    return distance_m + 2.0 * lookahead_m + 4.0 * math.hypot(v_max, lookahead_m * omega_max) / gamma


class SafetyInput(NamedTuple):
    """What the filter senses (leading shape …, K slots): ``r_rel`` complex r_jk^k, m, k's frame;
    ``psi_nbr`` the neighbours' headings in k's frame (ψ_j − O_k), rad; ``mask`` bool, which slots
    are sensed agents. :func:`swarm.core.laws.agent_update` runs the filter with ``params`` on it.
    ``memory`` (…, :data:`N_MEMORY`): the agents' filter memory before this tick (S9), and ``dt`` the
    tick, s; None: no memory (the filter as :func:`filter_one`). ``nbr_err`` (…, K): each slot's |ê_j|, m,
    from j's row this tick (+inf: a sensed body with no row), for the settled gate (S12); None: none known."""

    params: SafetyParams
    r_rel: np.ndarray
    psi_nbr: np.ndarray
    mask: np.ndarray
    memory: np.ndarray | None = None
    dt: float | np.ndarray = 0.0
    nbr_err: np.ndarray | None = None


def lookahead_velocity(v: np.ndarray, omega: np.ndarray, psi: np.ndarray, lookahead_m: float) -> np.ndarray:
    """(S2): ṗ = (v + i l ω) e^{iψ}, complex, m/s, in the frame ψ is measured in."""
    return (np.asarray(v) + 1j * lookahead_m * np.asarray(omega)) * np.exp(1j * np.asarray(psi))


class BarrierRows(NamedTuple):
    """Agent k's constraints (S4) a_v v + a_ω ω ≥ b, one per neighbour slot (…, M).

    ``d_x``, ``d_y``: d = p_k − p_j, m, k's frame. ``h``: h_kj, m² (+inf in masked slots, whose rows
    are 0 ≥ −1). ``a_v`` m, ``a_omega`` m², ``b`` m²/s.
    """

    a_v: np.ndarray
    a_omega: np.ndarray
    b: np.ndarray
    h: np.ndarray
    d_x: np.ndarray
    d_y: np.ndarray


def barrier_rows(
    distance_m: float,
    lookahead_m: float,
    gamma: float,
    psi: np.ndarray,
    r_rel: np.ndarray,
    psi_nbr: np.ndarray,
    mask: np.ndarray,
    p_dot_nbr: np.ndarray | None = None,
    vel_mask: np.ndarray | None = None,
) -> BarrierRows:
    """(S3)-(S4) for every neighbour slot. ``psi`` (…); ``r_rel``, ``p_dot_nbr`` (…, M) complex;
    ``psi_nbr``, ``mask``, ``vel_mask`` (…, M). Same arithmetic as :func:`filter_one`."""
    psi = np.asarray(psi, dtype=float)[..., None]
    c, s = np.cos(psi), np.sin(psi)
    r_rel = np.asarray(r_rel, dtype=complex)
    psi_nbr = np.asarray(psi_nbr, dtype=float)
    d_x = lookahead_m * c - (r_rel.real + lookahead_m * np.cos(psi_nbr))
    d_y = lookahead_m * s - (r_rel.imag + lookahead_m * np.sin(psi_nbr))
    h = d_x * d_x + d_y * d_y - distance_m * distance_m
    a_v = 2.0 * (d_x * c + d_y * s)
    a_omega = 2.0 * lookahead_m * (d_y * c - d_x * s)
    b = -0.5 * gamma * h
    if p_dot_nbr is not None and vel_mask is not None:
        p_dot_nbr = np.asarray(p_dot_nbr, dtype=complex)
        full = -gamma * h + 2.0 * (d_x * p_dot_nbr.real + d_y * p_dot_nbr.imag)
        b = np.where(vel_mask, np.maximum(b, full), b)
    mask = np.asarray(mask, dtype=bool)
    return BarrierRows(
        a_v=np.where(mask, a_v, 0.0),
        a_omega=np.where(mask, a_omega, 0.0),
        b=np.where(mask, b, -1.0),
        h=np.where(mask, h, np.inf),
        d_x=np.where(mask, d_x, 0.0),
        d_y=np.where(mask, d_y, 0.0),
    )


# ---- scalar functions (numba-compilable: scalar loops, math, 1-D float arrays) ---------------------------


def satisfies(nx: np.ndarray, ny: np.ndarray, nb: np.ndarray, count: int, x: float, y: float) -> bool:
    """nx[i] x + ny[i] y ≥ nb[i] for every i < count, up to a relative tolerance of 1e-9."""
    for i in range(count):
        tx = nx[i] * x
        ty = ny[i] * y
        if tx + ty < nb[i] - (_REL_TOL * (abs(tx) + abs(ty) + abs(nb[i])) + _ABS_TOL):
            return False
    return True


def qp_on_lines(nx: np.ndarray, ny: np.ndarray, nb: np.ndarray, count: int, x0: float, y0: float) -> tuple[float, float, bool]:
    """min (x − x0)² + (y − y0)² s.t. nx[i] x + ny[i] y ≥ nb[i], i < count: exact, by enumeration (S5).

    Candidates: (x0, y0); its projection onto each line it violates (the only single-active-set KKT
    points: the multiplier (nb − n·x0)/|n|² must be > 0); the intersection of each pair of
    non-parallel lines. The optimum of a strictly convex QP is one of them, so the feasible candidate of
    least cost is it. Returns (x, y, feasible); infeasible: (x0, y0, False).
    """
    if satisfies(nx, ny, nb, count, x0, y0):
        return x0, y0, True
    best = math.inf
    bx = x0
    by = y0
    for i in range(count):
        nn = nx[i] * nx[i] + ny[i] * ny[i]
        if nn <= _TINY:
            continue
        lam = (nb[i] - (nx[i] * x0 + ny[i] * y0)) / nn
        if lam <= 0.0:
            continue
        cx = x0 + lam * nx[i]
        cy = y0 + lam * ny[i]
        cost = (cx - x0) * (cx - x0) + (cy - y0) * (cy - y0)
        if cost < best and satisfies(nx, ny, nb, count, cx, cy):
            best = cost
            bx = cx
            by = cy
    for i in range(count):
        ni = nx[i] * nx[i] + ny[i] * ny[i]
        if ni <= _TINY:
            continue
        for j in range(i + 1, count):
            nj = nx[j] * nx[j] + ny[j] * ny[j]
            det = nx[i] * ny[j] - ny[i] * nx[j]
            if nj <= _TINY or abs(det) <= 1e-12 * math.sqrt(ni * nj):
                continue
            cx = (nb[i] * ny[j] - nb[j] * ny[i]) / det
            cy = (nx[i] * nb[j] - nx[j] * nb[i]) / det
            cost = (cx - x0) * (cx - x0) + (cy - y0) * (cy - y0)
            if cost < best and satisfies(nx, ny, nb, count, cx, cy):
                best = cost
                bx = cx
                by = cy
    return bx, by, best < math.inf


def min_slack(gv: np.ndarray, gw: np.ndarray, gc: np.ndarray, count: int, v: float, w: float) -> float:
    """min over i < count of gv[i] v + gw[i] w − gc[i] (the normalised barrier slacks of (S6), m/s)."""
    t = math.inf
    for i in range(count):
        si = gv[i] * v + gw[i] * w - gc[i]
        if si < t:
            t = si
    return t


def maxmin_on_box(
    gv: np.ndarray, gw: np.ndarray, gc: np.ndarray, count: int,
    v_lo: float, v_hi: float, w_lo: float, w_hi: float, v0: float, w0: float, sqrt_wv: float, sqrt_ww: float,
) -> tuple[float, float]:
    """(S6): argmax over the box of min_i (gv[i] v + gw[i] w − gc[i]), exactly (count ≥ 1).

    An LP in (v, w, t); its optimum is attained at a vertex, where three of its constraints are
    active: two box sides (a box corner), one box side and two equal slacks, or three equal slacks.
    Every such point in the box is a candidate; of those within 1e-9 of the best worst slack the one
    nearest the nominal (v0, w0) in the weighted metric is returned, so the choice is deterministic.
    """
    best = -math.inf
    best_cost = math.inf
    bv = v0
    bw = w0
    # the same candidates in the same order as maxmin_on_box_batch: corners, (side, pair), triples.
    # Sweep 0 finds the best worst slack, sweep 1 the first candidate nearest the nominal that reaches it.
    for sweep in range(2):
        for cand in range(4 + 4 * count * count + count * count * count):
            if cand < 4:
                v = v_lo if cand < 2 else v_hi
                w = w_lo if cand % 2 == 0 else w_hi
            elif cand < 4 + 4 * count * count:
                side = (cand - 4) // (count * count)
                i = ((cand - 4) % (count * count)) // count
                j = (cand - 4) % count
                if j <= i:
                    continue
                dv = gv[i] - gv[j]
                dw = gw[i] - gw[j]
                dc = gc[i] - gc[j]
                if side < 2:  # v at a box side: solve dv v + dw w = dc for w
                    v = v_lo if side == 0 else v_hi
                    if abs(dw) <= 1e-15 * (abs(dv) + abs(dc) + 1.0):
                        continue
                    w = (dc - dv * v) / dw
                    if w < w_lo or w > w_hi:
                        continue
                else:
                    w = w_lo if side == 2 else w_hi
                    if abs(dv) <= 1e-15 * (abs(dw) + abs(dc) + 1.0):
                        continue
                    v = (dc - dw * w) / dv
                    if v < v_lo or v > v_hi:
                        continue
            else:
                rest = cand - 4 - 4 * count * count
                i = rest // (count * count)
                j = (rest // count) % count
                k = rest % count
                if not (i < j < k):
                    continue
                dv = gv[i] - gv[j]
                dw = gw[i] - gw[j]
                dc = gc[i] - gc[j]
                ev = gv[i] - gv[k]
                ew = gw[i] - gw[k]
                ec = gc[i] - gc[k]
                det = dv * ew - dw * ev
                if abs(det) <= 1e-12 * (abs(dv) + abs(dw)) * (abs(ev) + abs(ew)):
                    continue
                v = (dc * ew - dw * ec) / det
                w = (dv * ec - ev * dc) / det
                if v < v_lo or v > v_hi or w < w_lo or w > w_hi:
                    continue
            t = min_slack(gv, gw, gc, count, v, w)
            if sweep == 0:
                best = max(best, t)
            elif t >= best - (_REL_TOL * abs(best) + _ABS_TOL):
                cost = (sqrt_wv * (v - v0)) ** 2 + (sqrt_ww * (w - w0)) ** 2
                if cost < best_cost:
                    best_cost = cost
                    bv = v
                    bw = w
    return bv, bw


def filter_one(
    v_nom: float, omega_nom: float, psi: float,
    rel_x: np.ndarray, rel_y: np.ndarray, psi_nbr: np.ndarray,
    pdot_x: np.ndarray, pdot_y: np.ndarray, vel_known: np.ndarray, count: int,
    par: np.ndarray, v_lo: float, v_hi: float, omega_lo: float, omega_hi: float,
    ref_x: float, ref_y: float,
) -> tuple[float, float, int]:
    """The filter for one agent: (S4)-(S7), without memory (``commit_s`` ignored). Returns (v, ω, status).

    ``v_nom`` m/s, ``omega_nom`` rad/s: the nominal command of (3.19). ``psi``: own heading, own frame.
    ``rel_x``, ``rel_y`` (≥ count,): sensed r_jk^k, m; ``psi_nbr``: neighbours' headings in k's frame;
    ``pdot_x``, ``pdot_y``: their look-ahead velocities ṗ_j in k's frame, m/s, used where
    ``vel_known`` (bool). ``count``: the first ``count`` slots are neighbours. ``par``:
    :meth:`SafetyParams.vector`. [v_lo, v_hi] × [omega_lo, omega_hi]: the box of (3.19).
    ``ref_x``, ``ref_y``: q_ref of (S7), the formation's look-ahead velocity at k, own frame, m/s
    (0, 0 for a fixed goal: then the tie-break acts on the nominal itself).
    """
    return filter_solve(v_nom, omega_nom, psi, rel_x, rel_y, psi_nbr, pdot_x, pdot_y, vel_known, count, par,
                        v_lo, v_hi, omega_lo, omega_hi, ref_x, ref_y, True, True, rel_x, 0.0)


def filter_solve(
    v_nom: float, omega_nom: float, psi: float,
    rel_x: np.ndarray, rel_y: np.ndarray, psi_nbr: np.ndarray,
    pdot_x: np.ndarray, pdot_y: np.ndarray, vel_known: np.ndarray, count: int,
    par: np.ndarray, v_lo: float, v_hi: float, omega_lo: float, omega_hi: float,
    ref_x: float, ref_y: float, tie_break: bool, cone_on: bool, nbr_err: np.ndarray, settled: float,
) -> tuple[float, float, int]:
    """:func:`filter_one`'s (S4)-(S6), then with ``tie_break`` the right-hand rule (S7); arguments as there.
    ``cone_on``: the cone test of (S7) (``deadlock_cone_rad``) may fire on every neighbour (False: the stuck
    gate (S11) is closed); with ``settled`` = e_set > 0 it also fires on a neighbour j with ``nbr_err[j]`` < e_set
    (the settled gate, S12; ``nbr_err`` is read only then)."""
    dist = par[P_DIST]
    look = par[P_LOOK]
    gamma = par[P_GAMMA]
    swv = par[P_SQRT_WV]
    sww = par[P_SQRT_WW]
    c = math.cos(psi)
    s = math.sin(psi)
    n_lines = count + 4
    # lines in the scaled coordinates (x, y) = (√w_v v, √w_ω ω): the QP's cost is Euclidean there
    nx = np.empty(n_lines)
    ny = np.empty(n_lines)
    nb = np.empty(n_lines)
    nbp = np.empty(n_lines)  # the plain halves (S4), without the formation-frame tightening
    frame_on = par[P_FRAME] > 0.0
    gv = np.empty(max(count, 1))  # barrier rows normalised by 2|d|, for (S6)
    gw = np.empty(max(count, 1))
    gc = np.empty(max(count, 1))
    dxs = np.empty(max(count, 1))
    dys = np.empty(max(count, 1))
    for j in range(count):
        dx = look * c - (rel_x[j] + look * math.cos(psi_nbr[j]))
        dy = look * s - (rel_y[j] + look * math.sin(psi_nbr[j]))
        h = dx * dx + dy * dy - dist * dist
        a_v = 2.0 * (dx * c + dy * s)
        a_w = 2.0 * look * (dy * c - dx * s)
        b = -0.5 * gamma * h
        if vel_known[j]:
            full = -gamma * h + 2.0 * (dx * pdot_x[j] + dy * pdot_y[j])
            b = max(b, full)
        norm = 2.0 * max(math.sqrt(dx * dx + dy * dy), 1e-9)
        gv[j] = a_v / norm
        gw[j] = a_w / norm
        gc[j] = b / norm
        nbp[j] = b
        if frame_on:
            b = max(b, -0.5 * gamma * h + 2.0 * (dx * ref_x + dy * ref_y))
        nx[j] = a_v / swv
        ny[j] = a_w / sww
        nb[j] = b
        dxs[j] = dx
        dys[j] = dy
    # the box: v ≥ v_lo, −v ≥ −v_hi, ω ≥ ω_lo, −ω ≥ −ω_hi
    nx[count], ny[count], nb[count] = 1.0, 0.0, swv * v_lo
    nx[count + 1], ny[count + 1], nb[count + 1] = -1.0, 0.0, -swv * v_hi
    nx[count + 2], ny[count + 2], nb[count + 2] = 0.0, 1.0, sww * omega_lo
    nx[count + 3], ny[count + 3], nb[count + 3] = 0.0, -1.0, -sww * omega_hi
    for i in range(count, n_lines):
        nbp[i] = nb[i]

    x0 = swv * v_nom
    y0 = sww * omega_nom
    x, y, ok = qp_on_lines(nx, ny, nb, n_lines, x0, y0)
    if not ok and frame_on:  # the tightened rows admit nothing: the plain halves (feasible while h ≥ 0)
        for i in range(count):
            nb[i] = nbp[i]
        x, y, ok = qp_on_lines(nx, ny, nb, n_lines, x0, y0)
    if not ok:
        v, w = maxmin_on_box(gv, gw, gc, count, v_lo, v_hi, omega_lo, omega_hi, v_nom, omega_nom, swv, sww)
        return v, w, INFEASIBLE
    if x == x0 and y == y0:
        v = v_nom
        w = omega_nom
        status = NOMINAL
    else:  # back from the scaled coordinates; the clamp only removes the rounding of that division (≤ 1 ulp)
        v = min(max(x / swv, v_lo), v_hi)
        w = min(max(y / sww, omega_lo), omega_hi)
        status = MODIFIED
    # (S7): the nominal's look-ahead velocity relative to the formation, ρ0 = q_nom − q_ref (body
    # frame: q = v + i l ω), against the filtered one's, ρ = q − q_ref
    qrx = ref_x * c + ref_y * s  # q_ref in the body frame
    qry = ref_y * c - ref_x * s
    q0x = v_nom - qrx
    q0y = look * omega_nom - qry
    q0n = q0x * q0x + q0y * q0y
    ratio = par[P_DEAD_RATIO]
    cone = par[P_DEAD_CONE]
    if tie_break and ratio > 0.0 and q0n > _MIN_SPEED * _MIN_SPEED:
        slow = (v - qrx) * q0x + (look * w - qry) * q0y < ratio * q0n
        q0wx = q0x * c - q0y * s  # ρ0 in k's frame
        q0wy = q0x * s + q0y * c
        q0abs = math.sqrt(q0n)
        blocked = False
        for j in range(count):
            along = -(dxs[j] * q0wx + dys[j] * q0wy)  # (p_j − p_k)·ρ0: j has a component along ρ0
            # ρ0 cut to (almost) nothing by a row it violates, or aimed within the cone at a neighbour in contact
            dn = math.sqrt(dxs[j] * dxs[j] + dys[j] * dys[j])
            gate = cone_on or (settled > 0.0 and nbr_err[j] < settled)  # (S11) or (S12)
            aimed = gate and along > cone * q0abs * dn and dn < dist + look
            if along > 0.0 and (aimed or (slow and not satisfies(nx[j:], ny[j:], nb[j:], 1, x0, y0))):
                blocked = True
                break
        if blocked:
            cb = par[P_DEAD_COS]
            sb = par[P_DEAD_SIN]
            v_rot = qrx + (q0x * cb + q0y * sb)  # q_ref + ρ0 e^{−iβ}: the relative motion turned right
            w_rot = (qry + (q0y * cb - q0x * sb)) / look
            x, y, ok = qp_on_lines(nx, ny, nb, n_lines, swv * v_rot, sww * w_rot)  # feasible: same constraints
            return min(max(x / swv, v_lo), v_hi), min(max(y / sww, omega_lo), omega_hi), DEADLOCK_BREAK
    return v, w, status


def make_room(
    v_nom: float, omega_nom: float, psi: float,
    rel_x: np.ndarray, rel_y: np.ndarray, psi_nbr: np.ndarray, count: int, par: np.ndarray, err_m: float, pressed: float,
) -> tuple[float, float, bool]:
    """(S10): an agent at its slot makes room for a neighbour pressed against it. Returns (v, ω, active).

    With g = max(0, 1 − |ê_k|/e_y) (``err_m`` = |ê_k| of (3.31), e_y = ``yield_error_m``) and, for each
    sensed j with |d_j| < D + r_y (d_j = p_k − p_j, r_y = ``yield_reach_m``), w_j = (D + r_y − |d_j|)/r_y,
    the nominal's look-ahead velocity gains

        q_y = g s_y e^{iθ_y} Σ_j w_j d̂_j, capped at |q_y| ≤ g s_y,   s_y = ``yield_speed_m_s``       (S10)

    (k moves away from the neighbours inside D + r_y, turned counter-clockwise by θ_y = ``yield_turn_rad``,
    by (S2)'s inverse: Δv = q_y·u(ψ), Δω = q_y·iu(ψ)/l). The turn is (S9)'s sense: a neighbour aimed
    straight at k pushes it along its own line unless k steps aside, and stepping to the neighbour's
    left lets it pass on its right, which is the way its counter-clockwise detour goes round k.
    It changes only the nominal that enters (S5), never the rows. It vanishes for an agent farther than
    e_y from its slot (the one that is pressing) and wherever every neighbour is beyond D + r_y (a
    formation whose slots are ≥ D + r_y apart is not disturbed once settled).
    """
    ey = par[P_YIELD_ERROR]
    sy = par[P_YIELD_SPEED]
    if par[P_YIELD_WINDOW] > 0.0:  # the persistence gate: p = min(1, max(0, 2 b_p − 1)) of the pressed mean
        sy *= min(1.0, max(0.0, 2.0 * pressed - 1.0))
    if sy <= 0.0 or count == 0 or err_m >= ey:
        return v_nom, omega_nom, False
    dist = par[P_DIST]
    look = par[P_LOOK]
    reach = par[P_YIELD_REACH]
    c = math.cos(psi)
    s = math.sin(psi)
    qx = 0.0
    qy = 0.0
    for j in range(count):
        dx = look * c - (rel_x[j] + look * math.cos(psi_nbr[j]))
        dy = look * s - (rel_y[j] + look * math.sin(psi_nbr[j]))
        dn = math.sqrt(dx * dx + dy * dy)
        if dn < dist + reach and dn > 0.0:
            wj = (dist + reach - dn) / reach
            if wj > 1.0:
                wj = 1.0
            qx += wj * dx / dn
            qy += wj * dy / dn
    qn = math.sqrt(qx * qx + qy * qy)
    if qn <= 0.0:
        return v_nom, omega_nom, False
    scale = sy * (1.0 - err_m / ey)
    if qn > 1.0:
        scale = scale / qn
    tx = scale * (par[P_YIELD_COS] * qx - par[P_YIELD_SIN] * qy)
    ty = scale * (par[P_YIELD_SIN] * qx + par[P_YIELD_COS] * qy)
    qx = tx
    qy = ty
    return v_nom + (qx * c + qy * s), omega_nom + (qy * c - qx * s) / look, True


def filter_step(
    v_nom: float, omega_nom: float, psi: float,
    rel_x: np.ndarray, rel_y: np.ndarray, psi_nbr: np.ndarray,
    pdot_x: np.ndarray, pdot_y: np.ndarray, vel_known: np.ndarray, count: int,
    par: np.ndarray, v_lo: float, v_hi: float, omega_lo: float, omega_hi: float,
    ref_x: float, ref_y: float, mem: np.ndarray, dt: float, err_m: float, nbr_err: np.ndarray,
) -> tuple[float, float, int]:
    """One tick of the filter with its memory: :func:`filter_one`, then the committed detour (S9).

    ``mem`` (:data:`N_MEMORY`,): the agent's own memory, updated in place (zeros at the start of a
    run); ``dt``: the tick it is held for, s; ``err_m``: |ê_k|, the agent's estimated distance from its
    slot (3.31), m, for (S10) :func:`make_room` (applied first, to the nominal; the memory's ρ0 is
    the law's). Other arguments as :func:`filter_one`. With ``commit_s``, ``yield_speed_m_s`` and
    ``stuck_rate_m_s`` all 0 this is :func:`filter_one` exactly and ``mem`` is left alone. A tick where
    (S10) moved the nominal and (S5) returned it reads :data:`MODIFIED`.

    A tick is *blocked* when the filter changed the nominal, |ρ0| ≥ ``commit_min_speed_m_s`` and a
    neighbour in contact (look-ahead points closer than D + ``commit_reach_m``) lies ahead of
    ρ0 = q_nom − q_ref of (S7). ``mem[MEM_BLOCKED]`` is the
    running mean of that, b ← b + min(dt/W, 1) (blocked − b). When it reaches
    :data:`COMMIT_TRIGGER` the agent commits for T = ``commit_s``: on each of the next ticks, while a
    neighbour is in contact, its nominal becomes

        q_c = q_ref + s_c i d̂,   d = p_k − p_j of the nearest neighbour j in contact          (S9)

    (q_ref and s_c = ``commit_speed_m_s`` as above): it drives about j counter-clockwise, keeping j
    on its left, at s_c relative to the formation, and (S5) is solved on q_c (status
    :data:`DEADLOCK_BREAK`). i d̂ is perpendicular to d, so (S9) alone does not change |d| to first
    order, and both agents of a pair that commit turn the same way about their midpoint: they cannot
    lock on each other. The commitment ends after T, or on the first tick with no neighbour in
    contact (with ``commit_until_clear``, also on the first with none ahead of ρ0); b restarts from 0.

    With ``stuck_rate_m_s`` = u_s > 0 (the stuck gate, S11) the agent also keeps ē, its |ê_k| low-passed
    with time constant W_s = ``stuck_window_s`` (``mem[MEM_ERR_LP]``; on the first tick ē = |ê_k| + 2 u_s W_s,
    the prior "closing at 2 u_s", and ``mem[MEM_SEEN]`` = 1). ē lags a ramp falling at rate u by about u W_s,
    so ē − |ê_k| < u_s W_s reads "over the last few W_s, |ê_k| fell slower than u_s": stuck. While it is
    not, the cone of (S7) does not fire and no tick counts as blocked, so an agent that is closing on its
    slot, however a neighbour cuts its command, neither turns aside on the cone nor commits; the
    right-hand rule on a violated row (S7) and (S10) are not gated.

    With ``settled_error_m`` = e_set > 0 (the settled gate, S12) the cone and the blocked test also act on
    each neighbour j whose |ê_j| (``nbr_err[j]``, m, from j's published row; +inf for a sensed body with no
    row this tick) is below e_set, whatever (S11) says: an agent pressed against a settled one gets (S7)'s
    cone and (S9) at once, an encounter of two converging agents does not. Without (S11)
    (``stuck_rate_m_s`` = 0) they then act only on settled neighbours. ``nbr_err`` is read only when e_set > 0.
    """
    if par[P_YIELD_SPEED] > 0.0 and par[P_YIELD_WINDOW] > 0.0:  # (S10)'s pressed mean, before it is used
        reach_y = par[P_DIST] + par[P_YIELD_REACH]
        cy = math.cos(psi)
        sy = math.sin(psi)
        near = 0.0
        for j in range(count):
            dx = par[P_LOOK] * cy - (rel_x[j] + par[P_LOOK] * math.cos(psi_nbr[j]))
            dy = par[P_LOOK] * sy - (rel_y[j] + par[P_LOOK] * math.sin(psi_nbr[j]))
            if dx * dx + dy * dy < reach_y * reach_y:
                near = 1.0
        mem[MEM_PRESSED] += min(dt / par[P_YIELD_WINDOW], 1.0) * (near - mem[MEM_PRESSED])
    v_y, w_y, yielded = make_room(v_nom, omega_nom, psi, rel_x, rel_y, psi_nbr, count, par, err_m, mem[MEM_PRESSED])
    settled = par[P_SETTLED]  # (S12): and on a neighbour that is itself settled (e_set > 0)
    stuck = not (settled > 0.0)  # (S11): the cone and the commitment act only on an agent that has stopped closing on its slot
    if par[P_STUCK_RATE] > 0.0:
        lag = par[P_STUCK_RATE] * par[P_STUCK_WINDOW]  # u_s W_s: the low-pass's lag behind a ramp falling at u_s
        if mem[MEM_SEEN] > 0.0:
            mem[MEM_ERR_LP] += min(dt / par[P_STUCK_WINDOW], 1.0) * (err_m - mem[MEM_ERR_LP])
        else:  # the first tick: the prior "closing at 2 u_s"
            mem[MEM_ERR_LP] = err_m + 2.0 * lag
            mem[MEM_SEEN] = 1.0
        stuck = mem[MEM_ERR_LP] - err_m < lag
    commit = par[P_COMMIT_S]
    if commit <= 0.0:
        v, w, status = filter_solve(v_y, w_y, psi, rel_x, rel_y, psi_nbr, pdot_x, pdot_y, vel_known, count, par,
                                    v_lo, v_hi, omega_lo, omega_hi, ref_x, ref_y, True, stuck, nbr_err, settled)
        if yielded and status == NOMINAL:
            status = MODIFIED
        return v, w, status
    reach = par[P_DIST] + par[P_COMMIT_REACH]
    look = par[P_LOOK]
    c = math.cos(psi)
    s = math.sin(psi)
    # ρ0 = q_nom − q_ref in k's frame (q = (v + i l ω) e^{iψ})
    r0x = (v_nom * c - look * omega_nom * s) - ref_x
    r0y = (v_nom * s + look * omega_nom * c) - ref_y
    least = max(par[P_COMMIT_MIN], _MIN_SPEED)
    moving = r0x * r0x + r0y * r0y > least * least
    near_d = math.inf
    near_x = 0.0
    near_y = 0.0
    ahead = False
    ahead_gated = False  # a neighbour in contact ahead that (S11) or (S12) lets count
    for j in range(count):
        dx = look * c - (rel_x[j] + look * math.cos(psi_nbr[j]))
        dy = look * s - (rel_y[j] + look * math.sin(psi_nbr[j]))
        dn = math.sqrt(dx * dx + dy * dy)
        if dn < reach:
            if dn < near_d:
                near_d = dn
                near_x = dx
                near_y = dy
            if moving and dx * r0x + dy * r0y < 0.0:  # (p_j − p_k)·ρ0 > 0
                ahead = True
                if stuck or (settled > 0.0 and nbr_err[j] < settled):
                    ahead_gated = True
    clear = par[P_COMMIT_CLEAR] > 0.0 and not ahead
    if mem[MEM_COMMIT] > 0.0 and near_d < math.inf and near_d > 0.0 and not clear:
        sc = par[P_COMMIT_SPEED] / near_d
        if mem[MEM_SENSE] < 0.0:
            sc = -sc
        qx = ref_x - sc * near_y  # q_ref ± s_c i d̂, k's frame
        qy = ref_y + sc * near_x
        v_c = qx * c + qy * s  # back to (v, ω) through (S2)
        w_c = (qy * c - qx * s) / look
        v, w, status = filter_solve(v_c, w_c, psi, rel_x, rel_y, psi_nbr, pdot_x, pdot_y, vel_known, count, par,
                                    v_lo, v_hi, omega_lo, omega_hi, ref_x, ref_y, False, False, nbr_err, 0.0)
        mem[MEM_COMMIT] = max(mem[MEM_COMMIT] - dt, 0.0)
        if status != INFEASIBLE:
            status = DEADLOCK_BREAK
        return v, w, status
    mem[MEM_COMMIT] = 0.0
    v, w, status = filter_solve(v_y, w_y, psi, rel_x, rel_y, psi_nbr, pdot_x, pdot_y, vel_known, count, par,
                                v_lo, v_hi, omega_lo, omega_hi, ref_x, ref_y, True, stuck, nbr_err, settled)
    blocked = 1.0 if (status != NOMINAL and ahead_gated) else 0.0
    if yielded and status == NOMINAL:
        status = MODIFIED
    mem[MEM_BLOCKED] += min(dt / par[P_COMMIT_WINDOW], 1.0) * (blocked - mem[MEM_BLOCKED])
    if mem[MEM_BLOCKED] >= COMMIT_TRIGGER:
        mem[MEM_COMMIT] = commit
        mem[MEM_BLOCKED] = 0.0
        # the sense: counter-clockwise, or towards ρ0's side of the neighbour when ρ0 is not aimed at it
        toward = -(near_x * r0x + near_y * r0y)  # (p_j − p_k)·ρ0
        side = near_x * r0y - near_y * r0x  # (i d̂)·ρ0 |d|
        mem[MEM_SENSE] = 1.0
        if toward < par[P_COMMIT_SIDE] * near_d * math.sqrt(r0x * r0x + r0y * r0y) and side < 0.0:
            mem[MEM_SENSE] = -1.0
    return v, w, status


SCALAR_HELPERS = (satisfies, qp_on_lines, min_slack, maxmin_on_box, filter_solve, make_room)
"""The functions :func:`filter_one` calls: register them with ``numba.extending.register_jitable`` (in this
order) before ``numba.njit(filter_one)``, so swarm/core stays free of numba."""


# ---- vectorised over a leading shape (the numpy engine) ---------------------------------------------------


class SafetyResult(NamedTuple):
    """Result of :func:`safety_filter` (leading shape …): ``v`` m/s, ``omega`` rad/s, ``status``
    (int, :data:`STATUS_NAMES`), ``h_min`` the smallest barrier h_kj over sensed neighbours, m² (inf: none)."""

    v: np.ndarray
    omega: np.ndarray
    status: np.ndarray
    h_min: np.ndarray
    memory: np.ndarray | None = None
    """(…, :data:`N_MEMORY`): the filter's memory after this tick (S9), when it was given one."""


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    i, j = np.triu_indices(n, 1)
    return i, j


def _satisfied_all(nx, ny, nb, x, y):
    """Feasibility of candidates (…, C) against lines (…, L): (…, C) bool, the tolerance of :func:`satisfies`."""
    tx = nx[..., None, :] * x[..., :, None]
    ty = ny[..., None, :] * y[..., :, None]
    b = nb[..., None, :]
    ok = tx + ty >= b - (_REL_TOL * (np.abs(tx) + np.abs(ty) + np.abs(b)) + _ABS_TOL)
    return ok.all(-1)


def qp_on_lines_batch(nx, ny, nb, x0, y0):
    """:func:`qp_on_lines` over a leading shape: lines (…, L), nominal (…). Returns (x, y, feasible)."""
    nn = nx * nx + ny * ny
    lam = (nb - (nx * x0[..., None] + ny * y0[..., None])) / np.where(nn > _TINY, nn, 1.0)
    proj_ok = (nn > _TINY) & (lam > 0.0)
    px = x0[..., None] + lam * nx
    py = y0[..., None] + lam * ny
    i, j = _pairs(nx.shape[-1])
    det = nx[..., i] * ny[..., j] - ny[..., i] * nx[..., j]
    pair_ok = (nn[..., i] > _TINY) & (nn[..., j] > _TINY) & (np.abs(det) > 1e-12 * np.sqrt(nn[..., i] * nn[..., j]))
    safe = np.where(pair_ok, det, 1.0)
    vx = (nb[..., i] * ny[..., j] - nb[..., j] * ny[..., i]) / safe
    vy = (nx[..., i] * nb[..., j] - nx[..., j] * nb[..., i]) / safe
    cx = np.concatenate((x0[..., None], px, vx), -1)
    cy = np.concatenate((y0[..., None], py, vy), -1)
    valid = np.concatenate((np.ones((*x0.shape, 1), bool), proj_ok, pair_ok), -1)
    cx = np.where(valid, cx, 0.0)
    cy = np.where(valid, cy, 0.0)
    cost = (cx - x0[..., None]) ** 2 + (cy - y0[..., None]) ** 2
    feasible = valid & _satisfied_all(nx, ny, nb, cx, cy)
    cost = np.where(feasible, cost, np.inf)
    k = np.argmin(cost, -1)[..., None]
    ok = np.take_along_axis(feasible, k, -1)[..., 0]
    x = np.where(ok, np.take_along_axis(cx, k, -1)[..., 0], x0)
    y = np.where(ok, np.take_along_axis(cy, k, -1)[..., 0], y0)
    return x, y, ok


def maxmin_on_box_batch(gv, gw, gc, valid_rows, v_lo, v_hi, w_lo, w_hi, v0, w0, sqrt_wv, sqrt_ww):
    """:func:`maxmin_on_box` over a leading shape: rows (…, M) with ``valid_rows`` marking real ones."""
    lead = v0.shape
    cand_v = [np.broadcast_to(np.array([v_lo, v_lo, v_hi, v_hi]), (*lead, 4))]
    cand_w = [np.broadcast_to(np.array([w_lo, w_hi, w_lo, w_hi]), (*lead, 4))]
    cand_ok = [np.ones((*lead, 4), bool)]
    M = gv.shape[-1]
    if M >= 2:
        i, j = _pairs(M)
        pv = valid_rows[..., i] & valid_rows[..., j]
        dv, dw, dc = gv[..., i] - gv[..., j], gw[..., i] - gw[..., j], gc[..., i] - gc[..., j]
        for side in range(4):
            if side < 2:
                v = np.full(dv.shape, v_lo if side == 0 else v_hi)
                good = pv & (np.abs(dw) > 1e-15 * (np.abs(dv) + np.abs(dc) + 1.0))
                w = (dc - dv * v) / np.where(good, dw, 1.0)
                good &= (w >= w_lo) & (w <= w_hi)
            else:
                w = np.full(dv.shape, w_lo if side == 2 else w_hi)
                good = pv & (np.abs(dv) > 1e-15 * (np.abs(dw) + np.abs(dc) + 1.0))
                v = (dc - dw * w) / np.where(good, dv, 1.0)
                good &= (v >= v_lo) & (v <= v_hi)
            cand_v.append(v)
            cand_w.append(w)
            cand_ok.append(good)
    if M >= 3:
        a, b, c = np.array([(x, y, z) for x in range(M) for y in range(x + 1, M) for z in range(y + 1, M)]).T
        tv = valid_rows[..., a] & valid_rows[..., b] & valid_rows[..., c]
        dv, dw, dc = gv[..., a] - gv[..., b], gw[..., a] - gw[..., b], gc[..., a] - gc[..., b]
        ev, ew, ec = gv[..., a] - gv[..., c], gw[..., a] - gw[..., c], gc[..., a] - gc[..., c]
        det = dv * ew - dw * ev
        good = tv & (np.abs(det) > 1e-12 * (np.abs(dv) + np.abs(dw)) * (np.abs(ev) + np.abs(ew)))
        safe = np.where(good, det, 1.0)
        v = (dc * ew - dw * ec) / safe
        w = (dv * ec - ev * dc) / safe
        good &= (v >= v_lo) & (v <= v_hi) & (w >= w_lo) & (w <= w_hi)
        cand_v.append(v)
        cand_w.append(w)
        cand_ok.append(good)
    cv = np.concatenate(cand_v, -1)
    cw = np.concatenate(cand_w, -1)
    ok = np.concatenate(cand_ok, -1)
    cv = np.where(ok, cv, 0.0)
    cw = np.where(ok, cw, 0.0)
    slack = gv[..., None, :] * cv[..., :, None] + gw[..., None, :] * cw[..., :, None] - gc[..., None, :]
    t = np.where(valid_rows[..., None, :], slack, np.inf).min(-1)
    t = np.where(ok, t, -np.inf)
    best = t.max(-1, keepdims=True)
    best = np.where(np.isfinite(best), best, 0.0)  # agents without neighbours (never infeasible, result unused)
    near = ok & (t >= best - (_REL_TOL * np.abs(best) + _ABS_TOL))
    cost = np.where(near, (sqrt_wv * (cv - v0[..., None])) ** 2 + (sqrt_ww * (cw - w0[..., None])) ** 2, np.inf)
    k = np.argmin(cost, -1)[..., None]
    return np.take_along_axis(cv, k, -1)[..., 0], np.take_along_axis(cw, k, -1)[..., 0]


def safety_filter(
    p: SafetyParams,
    v_nom: np.ndarray,
    omega_nom: np.ndarray,
    psi: np.ndarray,
    r_rel: np.ndarray,
    psi_nbr: np.ndarray,
    mask: np.ndarray,
    limits: tuple[float, float, float, float],
    p_dot_nbr: np.ndarray | None = None,
    vel_mask: np.ndarray | None = None,
    q_ref: np.ndarray | None = None,
    memory: np.ndarray | None = None,
    dt: float | np.ndarray = 0.0,
    err_m: np.ndarray | None = None,
    nbr_err_m: np.ndarray | None = None,
) -> SafetyResult:
    """The filter (S4)-(S7) for every agent of a leading shape (…): :func:`filter_one`, vectorised.

    ``v_nom``, ``omega_nom``, ``psi`` (…); ``r_rel`` (…, M) complex r_jk^k; ``psi_nbr`` (…, M)
    neighbours' headings in k's frame; ``mask`` (…, M) which slots are sensed neighbours; ``limits``
    (v−, v+, ω−, ω+) of (3.19); ``p_dot_nbr`` (…, M) complex, ``vel_mask`` (…, M): estimated ṗ_j;
    ``q_ref`` (…) complex, own frame: the formation's look-ahead velocity of (S7) (None: 0).
    ``memory`` (…, :data:`N_MEMORY`), ``dt`` (s, or (…)): the filter's memory and the tick, as :func:`filter_step`
    (S9); the new memory is returned (not changed in place). None: no memory (:func:`filter_one`).
    ``err_m`` (…): |ê_k| of (3.31), m, for (S10) :func:`make_room` (None: no room made) and the stuck gate
    (S11; None reads 0: never stuck), as :func:`filter_step`. ``nbr_err_m`` (…, M): each slot's |ê_j|, m, for
    the settled gate (S12; +inf: no row; None: no neighbour is known settled), read only with ``memory``.
    """
    v_lo, v_hi, w_lo, w_hi = (float(x) for x in limits)
    v_nom = np.asarray(v_nom, dtype=float)
    lead = v_nom.shape
    omega_nom = np.broadcast_to(np.asarray(omega_nom, dtype=float), lead)
    psi = np.broadcast_to(np.asarray(psi, dtype=float), lead)
    mask = np.asarray(mask, dtype=bool)
    rows = barrier_rows(p.distance_m, p.lookahead_m, p.gamma, psi, r_rel, psi_nbr, mask, p_dot_nbr, vel_mask)
    h_min = rows.h.min(-1) if rows.h.shape[-1] else np.full(lead, np.inf)
    # flatten the leading shape: every stage below runs only on the agents that reach it
    K, n_slots = int(np.prod(lead)), mask.shape[-1]
    flat = BarrierRows(*(np.broadcast_to(x, (*lead, n_slots)).reshape(K, n_slots) for x in rows))
    fmask = np.broadcast_to(mask, (*lead, n_slots)).reshape(K, n_slots)
    v0, w0, c_psi = v_nom.reshape(K), omega_nom.reshape(K), psi.reshape(K)
    swv, sww = math.sqrt(p.speed_weight), math.sqrt(p.omega_weight)
    box = np.array([[1.0, 0.0, swv * v_lo], [-1.0, 0.0, -swv * v_hi], [0.0, 1.0, sww * w_lo], [0.0, -1.0, -sww * w_hi]])
    nx = np.concatenate((flat.a_v / swv, np.broadcast_to(box[:, 0], (K, 4))), -1)
    ny = np.concatenate((flat.a_omega / sww, np.broadcast_to(box[:, 1], (K, 4))), -1)
    nb = np.concatenate((flat.b, np.broadcast_to(box[:, 2], (K, 4))), -1)
    # (S10): an agent at its slot makes room for the neighbours inside D + r_y (make_room)
    v_law, w_law = v0, w0
    yielded = np.zeros(K, bool)
    pressed_new = None
    if p.yield_speed_m_s > 0.0 and p.yield_window_s > 0.0 and memory is not None:  # (S10)'s pressed mean
        reach_y = p.distance_m + p.yield_reach_m
        near_y = (fmask & (flat.d_x * flat.d_x + flat.d_y * flat.d_y < reach_y * reach_y)).any(-1)
        old = np.broadcast_to(np.asarray(memory, dtype=float), (*lead, N_MEMORY)).reshape(K, N_MEMORY)[:, MEM_PRESSED]
        dt_y = np.broadcast_to(np.asarray(dt, dtype=float), lead).reshape(K)
        pressed_new = old + np.minimum(dt_y / p.yield_window_s, 1.0) * (np.where(near_y, 1.0, 0.0) - old)
    if p.yield_speed_m_s > 0.0 and err_m is not None and n_slots > 0 and (p.yield_window_s <= 0.0 or pressed_new is not None):
        err = np.broadcast_to(np.asarray(err_m, dtype=float), lead).reshape(K)
        dn = np.sqrt(flat.d_x * flat.d_x + flat.d_y * flat.d_y)
        reach = p.distance_m + p.yield_reach_m
        inside = fmask & (dn < reach) & (dn > 0.0)
        wj = np.where(inside, np.minimum((reach - dn) / p.yield_reach_m, 1.0) / np.where(inside, dn, 1.0), 0.0)
        qx, qy = (wj * flat.d_x).sum(-1), (wj * flat.d_y).sum(-1)
        qn = np.sqrt(qx * qx + qy * qy)
        yielded = (err < p.yield_error_m) & (qn > 0.0)
        if np.any(yielded):
            speed = p.yield_speed_m_s if pressed_new is None else p.yield_speed_m_s * np.clip(2.0 * pressed_new - 1.0, 0.0, 1.0)
            yielded &= speed > 0.0
            scale = np.where(yielded, speed * (1.0 - err / p.yield_error_m), 0.0)
            scale = np.where(qn > 1.0, scale / np.where(qn > 0.0, qn, 1.0), scale)
            ct, st = math.cos(p.yield_turn_rad), math.sin(p.yield_turn_rad)
            qx, qy = scale * (ct * qx - st * qy), scale * (st * qx + ct * qy)
            cy, sy = np.cos(c_psi), np.sin(c_psi)
            v0 = np.where(yielded, v0 + (qx * cy + qy * sy), v0)
            w0 = np.where(yielded, w0 + (qy * cy - qx * sy) / p.lookahead_m, w0)
    # (S11): the stuck gate, from |ê_k| and the memory (filter_step); open everywhere without memory
    settled_on = p.settled_error_m > 0.0 and memory is not None  # (S12), as filter_step (which always has a memory)
    stuck = np.full(K, not settled_on)
    settled_j = np.zeros((K, n_slots), bool)
    if settled_on and nbr_err_m is not None:
        settled_j = fmask & (np.broadcast_to(np.asarray(nbr_err_m, dtype=float), (*lead, n_slots)).reshape(K, n_slots)
                             < p.settled_error_m)
    stuck_new = None
    if p.stuck_rate_m_s > 0.0 and memory is not None:
        mem_s = np.broadcast_to(np.asarray(memory, dtype=float), (*lead, N_MEMORY)).reshape(K, N_MEMORY)
        err_s = np.zeros(K) if err_m is None else np.broadcast_to(np.asarray(err_m, dtype=float), lead).reshape(K)
        dt_s = np.broadcast_to(np.asarray(dt, dtype=float), lead).reshape(K)
        lag = p.stuck_rate_m_s * p.stuck_window_s
        seen = mem_s[:, MEM_SEEN] > 0.0
        stuck_new = np.where(seen, mem_s[:, MEM_ERR_LP] + np.minimum(dt_s / p.stuck_window_s, 1.0) * (err_s - mem_s[:, MEM_ERR_LP]),
                             err_s + 2.0 * lag)
        stuck = stuck_new - err_s < lag
    # (S9): the committed detour replaces the nominal where the memory says so (filter_step)
    commit_on = p.commit_s > 0.0 and memory is not None
    committed = np.zeros(K, bool)
    if commit_on:
        mem = np.broadcast_to(np.asarray(memory, dtype=float), (*lead, N_MEMORY)).reshape(K, N_MEMORY)
        look = p.lookahead_m
        ref_c = np.zeros(K, complex) if q_ref is None else np.broadcast_to(np.asarray(q_ref, dtype=complex), lead).reshape(K)
        cc, ss = np.cos(c_psi), np.sin(c_psi)
        r0x = (v_law * cc - look * w_law * ss) - ref_c.real
        r0y = (v_law * ss + look * w_law * cc) - ref_c.imag
        least = max(p.commit_min_speed_m_s, _MIN_SPEED)
        moving = r0x * r0x + r0y * r0y > least * least
        dn = np.sqrt(flat.d_x * flat.d_x + flat.d_y * flat.d_y)
        contact = fmask & (dn < p.distance_m + p.commit_reach_m)
        ahead_j = contact & moving[:, None] & (flat.d_x * r0x[:, None] + flat.d_y * r0y[:, None] < 0.0)
        ahead = ahead_j.any(-1)
        ahead_gated = (ahead_j & (stuck[:, None] | settled_j)).any(-1)  # (S11) or (S12)
        if n_slots:
            near = np.argmin(np.where(contact, dn, np.inf), -1)[:, None]
            near_d = np.take_along_axis(np.where(contact, dn, np.inf), near, -1)[:, 0]
        else:  # no body sensed: nobody to commit about (argmin of nothing raised, 18 Dec: a numpy-engine agent alone)
            near = np.zeros((K, 1), np.intp)
            near_d = np.full(K, np.inf)
        committed = (mem[:, MEM_COMMIT] > 0.0) & np.isfinite(near_d) & (near_d > 0.0) & (ahead | (not p.commit_until_clear))
        if np.any(committed):
            cm = np.flatnonzero(committed)
            sc = p.commit_speed_m_s / near_d[cm]
            nxd = np.take_along_axis(flat.d_x, near, -1)[cm, 0]
            nyd = np.take_along_axis(flat.d_y, near, -1)[cm, 0]
            sc = np.where(mem[cm, MEM_SENSE] < 0.0, -sc, sc)
            qx = ref_c.real[cm] - sc * nyd  # q_ref ± s_c i d̂
            qy = ref_c.imag[cm] + sc * nxd
            v0, w0 = v0.copy(), w0.copy()
            v0[cm] = qx * cc[cm] + qy * ss[cm]
            w0[cm] = (qy * cc[cm] - qx * ss[cm]) / look
    x0, y0 = swv * v0, sww * w0
    v, w = v0.copy(), w0.copy()
    status = np.full(K, NOMINAL, dtype=np.int64)
    # the nominal where it satisfies everything (candidate 0 of the enumeration); the QP elsewhere
    nb_plain = nb
    if p.formation_frame:  # the front agent's half, relative to the formation (S4'): never looser than (S4)
        ref_all = np.zeros(K, complex) if q_ref is None else np.broadcast_to(np.asarray(q_ref, dtype=complex), lead).reshape(K)
        tight = np.maximum(flat.b, -0.5 * p.gamma * np.where(fmask, flat.h, 0.0)
                           + 2.0 * (flat.d_x * ref_all.real[:, None] + flat.d_y * ref_all.imag[:, None]))
        nb = np.concatenate((np.where(fmask, tight, flat.b), nb[:, n_slots:]), -1)
    cut = ~_satisfied_all(nx, ny, nb, x0[:, None], y0[:, None])[:, 0]
    solved = np.ones(K, bool)  # the nominal or the QP's optimum (not infeasible)
    if np.any(cut):
        q = np.flatnonzero(cut)
        x, y, ok = qp_on_lines_batch(nx[q], ny[q], nb[q], x0[q], y0[q])
        if p.formation_frame and not np.all(ok):  # tightened rows admit nothing: the plain halves there
            bad = np.flatnonzero(~ok)
            nb = nb.copy()
            nb[q[bad]] = nb_plain[q[bad]]
            xb, yb, okb = qp_on_lines_batch(nx[q[bad]], ny[q[bad]], nb[q[bad]], x0[q[bad]], y0[q[bad]])
            x[bad], y[bad], ok[bad] = xb, yb, okb
        v[q] = np.clip(x / swv, v_lo, v_hi)  # the clip only removes the rounding of the division
        w[q] = np.clip(y / sww, w_lo, w_hi)
        status[q] = np.where(ok, MODIFIED, INFEASIBLE)
        solved[q] = ok

    # (S7) deadlock: progress of the motion relative to the formation, blocked by a violated row ahead,
    # or aimed within the cone at a neighbour in contact (nominal commands included)
    if p.deadlock_ratio > 0.0 and (np.any(cut) or p.deadlock_cone_rad > 0.0):
        q = np.flatnonzero(solved & ~committed)
        look = p.lookahead_m
        c, s = np.cos(c_psi[q]), np.sin(c_psi[q])
        if q_ref is None:
            qrx = qry = np.zeros(q.size)
        else:
            ref = np.broadcast_to(np.asarray(q_ref, dtype=complex), lead).reshape(K)[q]
            qrx, qry = ref.real * c + ref.imag * s, ref.imag * c - ref.real * s  # body frame
        q0x, q0y = v0[q] - qrx, look * w0[q] - qry
        q0n = q0x * q0x + q0y * q0y
        test = q0n > _MIN_SPEED * _MIN_SPEED
        slow = (v[q] - qrx) * q0x + (look * w[q] - qry) * q0y < p.deadlock_ratio * q0n
        q0wx, q0wy = q0x * c - q0y * s, q0x * s + q0y * c
        along = -(flat.d_x[q] * q0wx[:, None] + flat.d_y[q] * q0wy[:, None])
        cone = math.cos(p.deadlock_cone_rad) if p.deadlock_cone_rad > 0.0 else 2.0
        dn = np.sqrt(flat.d_x[q] ** 2 + flat.d_y[q] ** 2)
        aimed = (along > cone * np.sqrt(q0n)[:, None] * dn) & (dn < p.distance_m + look) & (stuck[q, None] | settled_j[q])
        tx, ty, b = nx[q, :n_slots] * x0[q, None], ny[q, :n_slots] * y0[q, None], nb[q, :n_slots]
        violated = tx + ty < b - (_REL_TOL * (np.abs(tx) + np.abs(ty) + np.abs(b)) + _ABS_TOL)
        dead = test & (fmask[q] & (along > 0.0) & (aimed | (slow[:, None] & violated))).any(-1)
        if np.any(dead):
            d, qd = np.flatnonzero(dead), q[dead]
            cb, sb = math.cos(p.deadlock_turn_rad), math.sin(p.deadlock_turn_rad)
            v_rot = qrx[d] + (q0x[d] * cb + q0y[d] * sb)
            w_rot = (qry[d] + (q0y[d] * cb - q0x[d] * sb)) / look
            xr, yr, _ = qp_on_lines_batch(nx[qd], ny[qd], nb[qd], swv * v_rot, sww * w_rot)
            v[qd] = np.clip(xr / swv, v_lo, v_hi)
            w[qd] = np.clip(yr / sww, w_lo, w_hi)
            status[qd] = DEADLOCK_BREAK
    if not np.all(solved):
        qi = np.flatnonzero(~solved)
        norm = 2.0 * np.maximum(np.sqrt(flat.d_x[qi] ** 2 + flat.d_y[qi] ** 2), 1e-9)
        v[qi], w[qi] = maxmin_on_box_batch(
            flat.a_v[qi] / norm, flat.a_omega[qi] / norm, flat.b[qi] / norm, fmask[qi], v_lo, v_hi, w_lo, w_hi, v0[qi], w0[qi], swv, sww
        )
    if np.any(yielded):  # (S10) moved the nominal: the command is not the law's (MODIFIED where it read NOMINAL)
        status_law = status.copy()
        status = np.where(yielded & ~committed & (status == NOMINAL), MODIFIED, status)
    else:
        status_law = status
    new_mem = None
    if memory is not None:
        new_mem = np.array(np.broadcast_to(np.asarray(memory, dtype=float), (*lead, N_MEMORY)).reshape(K, N_MEMORY))
        if pressed_new is not None:
            new_mem[:, MEM_PRESSED] = pressed_new
        if stuck_new is not None:
            new_mem[:, MEM_ERR_LP] = stuck_new
            new_mem[:, MEM_SEEN] = 1.0
        if commit_on:
            status = np.where(committed & solved, DEADLOCK_BREAK, status)
            blocked = np.where((status_law != NOMINAL) & ahead_gated, 1.0, 0.0)
            dt = np.broadcast_to(np.asarray(dt, dtype=float), lead).reshape(K)
            b = new_mem[:, MEM_BLOCKED] + np.minimum(dt / p.commit_window_s, 1.0) * (blocked - new_mem[:, MEM_BLOCKED])
            trig = b >= COMMIT_TRIGGER
            left = np.where(trig, p.commit_s, 0.0)
            new_mem[:, MEM_BLOCKED] = np.where(committed, new_mem[:, MEM_BLOCKED], np.where(trig, 0.0, b))
            new_mem[:, MEM_COMMIT] = np.where(committed, np.maximum(new_mem[:, MEM_COMMIT] - dt, 0.0), left)
            trig &= ~committed
            if np.any(trig):
                nx_all = np.take_along_axis(flat.d_x, near, -1)[:, 0]
                ny_all = np.take_along_axis(flat.d_y, near, -1)[:, 0]
                toward = -(nx_all * r0x + ny_all * r0y)
                side = nx_all * r0y - ny_all * r0x
                cos_side = math.cos(p.commit_side_rad) if p.commit_side_rad > 0.0 else -2.0
                cw = np.isfinite(near_d) & (toward < cos_side * near_d * np.sqrt(r0x * r0x + r0y * r0y)) & (side < 0.0)
                new_mem[:, MEM_SENSE] = np.where(trig, np.where(cw, -1.0, 1.0), new_mem[:, MEM_SENSE])
        new_mem = new_mem.reshape(*lead, N_MEMORY)
    return SafetyResult(v=v.reshape(lead), omega=w.reshape(lead), status=status.reshape(lead), h_min=h_min, memory=new_mem)
