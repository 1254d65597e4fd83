"""Scenario files: a typed TOML schema (msgspec), validation with field paths, and resolution into
a :class:`swarm.sim.simulator.SimSetup`. The format is documented in ``docs/config.md``.

Every error is a :class:`swarm.errors.ConfigError` whose message names the field path
(``$.limits.v_max_m_s``); formulas are parsed by :mod:`swarm.core.expr`, never evaluated as code.

Every number is finite: each float of the schema is a constrained type (:data:`Finite`, :data:`Pos`,
:data:`NonNeg`, bounded by the largest float), so TOML's ``nan``/``inf`` are refused where they are
written; every formula, with the exact derivatives the laws use, is sampled on the horizon grid and
refused where it is not finite (:func:`derive_bounds`), and so is every derived interval.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import numpy as np

from swarm.core.bounds import DerivedBounds, derive_intervals
from swarm.core.expr import Signal
from swarm.core.geometry import mat
from swarm.core.reference import ReferenceSpec, ReshapeEvent, first_non_finite, reference_on_grid
from swarm.core.safety import SafetyParams, default_range, required_margin, required_range
from swarm.core.state import EstimatorState, LawParams
from swarm.errors import ConfigError, SwarmError
from swarm.sim.comm import SimTable, check_supported
from swarm.sim.graphs import RangeGraph, SwitchingGraphs, strongly_connected
from swarm.sim.simulator import InitialConditions, SimSetup

_BIG = sys.float_info.max
MAX_DURATION_S = 1e5
"""Longest horizon accepted (about 28 h): the intervals are derived on a 0.05 s grid over it."""
MIN_DT_S = 1e-6
"""Smallest integration step accepted."""
MAX_SWITCHES = 1_000_000
"""Most switching instants a periodic switching signal may have over the horizon."""

# A float comparison with nan is false and inf exceeds the largest float, so these bounds refuse both.
Finite = Annotated[float, msgspec.Meta(ge=-_BIG, le=_BIG)]
Pos = Annotated[float, msgspec.Meta(gt=0, le=_BIG)]
NonNeg = Annotated[float, msgspec.Meta(ge=0, le=_BIG)]
Seconds = Annotated[float, msgspec.Meta(gt=0, le=MAX_DURATION_S)]
Vec2 = Annotated[list[Finite], msgspec.Meta(min_length=2, max_length=2)]
Mat4 = Annotated[list[Finite], msgspec.Meta(min_length=4, max_length=4)]


class Base(msgspec.Struct, forbid_unknown_fields=True, omit_defaults=False):
    """Every table rejects keys it does not know (a typo is an error, not a silent default)."""


class Pattern(Base):
    d_star: list[Pos]
    phi_r: list[Finite] | None = None
    phi_star: list[Finite] | None = None


class Reshape(Base):
    at_s: NonNeg
    over_s: Pos
    scale: Finite | None = None
    matrix: Mat4 | None = None


class Reference(Base):
    r0: Vec2
    psi0: Finite
    v0: str
    omega0: str
    orientation: Literal["natural", "fixed", "predefined"] = "natural"
    psi_c: str | None = None
    G0: list[str] | None = None
    G0_scale: str | None = None
    varpi0: Finite = 0.0
    reshape: list[Reshape] = []


class Gains(Base):
    alpha1: Pos = 2.0
    alpha2: Pos = 1.0
    beta1: Pos = 3.0
    beta2: Pos = 3.0
    beta3: Pos = 2.0
    beta4: Pos = 1.0
    beta5: Pos = 5.0
    gamma1: Pos = 2.0
    gamma2: Pos = 0.8
    gamma3: Pos = 1.0
    c1: Pos = 2.0
    c2: Pos = 1.0
    delta: Pos = 0.3
    eps_velocity_m_s: Pos = 1e-3


class Limits(Base):
    v_max_m_s: Pos
    omega_max_rad_s: Pos
    v_min_m_s: Finite | None = None
    omega_min_rad_s: Finite | None = None
    W_rad_s: Vec2 | None = None
    vartheta_rad_s: Pos | None = None
    W_margin: NonNeg = 0.1


class Baseline(Base):
    controller: Literal["thesis", "integrator"] = "thesis"
    saturate: bool = True
    flow_exchange: bool = True
    k_integrator: Pos = 1.0
    k_heading: Pos = 2.0


class Order(Base):
    w_lower: Pos = 1.0
    w_upper: Pos = 5.0
    w_initial: Finite | Literal["random"] = "random"
    flow_split: Literal["random", "equal"] = "random"
    split_period_s: Pos = 1.0
    zeta_eps: Pos = 1e-6


class Graph(Base):
    kind: Literal["switching", "range"] = "switching"
    graphs: list[list[list[Annotated[int, msgspec.Meta(ge=0)]]]] = []
    sequence: list[Annotated[int, msgspec.Meta(ge=1)]] = []
    period_s: Seconds | None = None
    times_s: list[NonNeg] | None = None
    r_in_m: Pos | None = None
    r_out_m: Pos | None = None
    max_neighbours: Annotated[int, msgspec.Meta(ge=1)] = 8
    pinned: list[Annotated[int, msgspec.Meta(ge=1)]] = []
    update_every_s: Annotated[float, msgspec.Meta(ge=0, le=MAX_DURATION_S)] = 0.0
    consensus: Literal["graph", "tree"] = "graph"
    """Whose data the laws use: ``"graph"`` every neighbour (the thesis's N̄_k); ``"tree"`` only the neighbours
    on a shortest path to the reference, from hop counts the agents publish (beyond the thesis, for
    delayed links: :mod:`swarm.core.tree`, docs/network.md)."""


class Initial(Base):
    positions: list[Vec2] | None = None
    box_m: Mat4 = msgspec.field(default_factory=lambda: [-10.0, 10.0, -10.0, 10.0])
    headings: list[Finite] | None = None
    frames: Literal["random", "aligned"] = "random"
    v_hat: list[Finite] | None = None
    v_hat_range_m_s: Vec2 = msgspec.field(default_factory=lambda: [0.0, 1.0])
    psi_hat: list[Finite] | None = None
    c_hat_angle: list[Finite] | None = None
    theta_hat: list[Finite] | None = None
    varpi_hat: list[Finite] | None = None
    # estimator states of (3.27)/(3.30)/(3.31), world frame; not drawn: default Ĝ = I, Ĝ̇ = 0, ê = 0, ẑ = 0
    G_hat: list[Mat4] | None = None
    G_hat_dot: list[Mat4] | None = None
    e_hat: list[Vec2] | None = None
    z_hat: list[Vec2] | None = None


class Sensing(Base):
    noise_pos_m: NonNeg = 0.0
    noise_angle_rad: NonNeg = 0.0


SAFETY_COMMIT_S = 4.0
"""``[safety] commit_s`` when the table leaves it out (docs/safety.md, (S9)); 0 in the exact discretisation."""


class Safety(Base):
    """The collision safety filter (swarm.core.safety, docs/safety.md). ``margin_m`` and ``range_m``
    default to values derived from the limits and the tick (:func:`safety_params`).

    The other defaults are the setting measured against issue 13's acceptance (docs/safety.md,
    "Defaults"): look-ahead l = 0.1 m, the formation frame (S4'), the cone (S7), the commitment (S9)
    and making room (S10) on. :class:`swarm.core.safety.SafetyParams`' own defaults are the plain
    filter of (S1)-(S8), every optional mechanism off, as its unit tests use it."""

    enabled: bool = False
    radius_m: Pos = 0.4
    margin_m: NonNeg | None = None
    lookahead_m: Pos = 0.1
    gamma: Pos = 8.0
    range_m: Pos | None = None
    max_neighbours: Annotated[int, msgspec.Meta(ge=1, le=1024)] = 8
    speed_weight: Pos = 1.0
    turn_weight_m2: Pos | None = None
    deadlock_ratio: Annotated[float, msgspec.Meta(ge=0.0, lt=1.0)] = 0.1
    deadlock_turn_rad: Annotated[float, msgspec.Meta(gt=0.0, le=math.pi / 2)] = math.pi / 2
    formation_frame: bool = True
    deadlock_cone_rad: Annotated[float, msgspec.Meta(ge=0.0, lt=math.pi / 2)] = 0.5
    commit_s: NonNeg | None = None  # None: SAFETY_COMMIT_S (0 in the exact discretisation, which has no per-tick memory)
    commit_window_s: Pos = 2.0
    commit_speed_m_s: Pos = 0.7
    commit_reach_m: NonNeg = 0.6
    commit_min_speed_m_s: NonNeg = 0.03
    commit_until_clear: bool = False
    commit_side_rad: Annotated[float, msgspec.Meta(ge=0.0, lt=math.pi / 2)] = 0.5
    yield_speed_m_s: NonNeg = 0.3
    yield_reach_m: Pos = 0.4
    yield_error_m: Pos = 0.5
    yield_turn_rad: Annotated[float, msgspec.Meta(ge=0.0, le=math.pi / 2)] = 1.2
    yield_window_s: NonNeg = 0.0
    stuck_rate_m_s: NonNeg = 0.0
    stuck_window_s: Pos = 2.0
    settled_error_m: NonNeg = 0.0  # e_set of the settled gate (S12), m (0: off)


class Scenario(Base):
    scenario: str
    mode: Literal["tracking", "rotating"]
    duration_s: Seconds
    dt_s: Annotated[float, msgspec.Meta(ge=MIN_DT_S, le=0.5)]
    pattern: Pattern
    reference: Reference
    limits: Limits
    graph: Graph
    title: str = ""
    seed: Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)] = 0
    record_dt_s: Seconds = 0.1
    discretisation: Literal["distributed", "exact"] = "distributed"
    engine: Literal["auto", "numpy", "compiled"] = "auto"
    gains: Gains = msgspec.field(default_factory=Gains)
    baseline: Baseline = msgspec.field(default_factory=Baseline)
    order: Order = msgspec.field(default_factory=Order)
    initial: Initial = msgspec.field(default_factory=Initial)
    sensing: Sensing = msgspec.field(default_factory=Sensing)
    safety: Safety = msgspec.field(default_factory=Safety)
    sim: SimTable = msgspec.field(default_factory=SimTable)  # what only `swarm sim` reads ([sim.comm]: swarm.sim.comm)
    # Tables a process-swarm run reads; ignored by `swarm sim`. Free-form here, validated by their consumers.
    runtime: dict[str, object] = {}
    gateway: dict[str, object] = {}


def _path_from_msgspec(msg: str) -> tuple[str, str | None]:
    # msgspec: "Expected `float`, got `str` - at `$.limits.v_max_m_s`"
    if " - at `" in msg:
        text, _, path = msg.rpartition(" - at `")
        return text, path.rstrip("`")
    return msg, None


def _value_at(doc: object, path: str) -> object:
    """The value at a msgspec path such as ``$.initial.positions[2][1]`` in a decoded document (None if absent)."""
    node = doc
    for name, index in re.findall(r"\.([^.\[]+)|\[(\d+)\]", path.removeprefix("$")):
        try:
            node = node[name] if name else node[int(index)]  # type: ignore[index]
        except (KeyError, IndexError, TypeError):
            return None
    return node


def load_scenario(path: str | Path) -> Scenario:
    """Read and type-check a scenario TOML file (raises ConfigError naming the field)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read scenario file {p}: {exc.strerror}") from exc
    return parse_scenario(raw, source=str(p))


def load_scenario_with(path: str | Path, overrides: list[str]) -> tuple[Scenario, str]:
    """:func:`load_scenario` with overrides; also returns the file's text for the run directory."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read scenario file {p}: {exc.strerror}") from exc
    return parse_scenario(raw, source=str(p), overrides=overrides), raw.decode(errors="replace")


def parse_scenario(raw: bytes | str, source: str = "<scenario>", overrides: list[str] | None = None) -> Scenario:
    """Decode scenario TOML, apply ``KEY=VALUE`` overrides, and type-check (ConfigError names the field)."""
    try:
        doc = msgspec.toml.decode(raw)
    except msgspec.DecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from exc
    for item in overrides or []:
        apply_override(doc, item)
    try:
        sc = msgspec.convert(doc, type=Scenario, strict=True)
    except msgspec.ValidationError as exc:
        text, field = _path_from_msgspec(str(exc))
        value = _value_at(doc, field) if field else None
        if isinstance(value, float) and not math.isfinite(value):
            text = f"{value} is not a finite number (every number in a scenario must be finite)"
        raise ConfigError(f"{source}: {text}", field) from exc
    _check(sc)
    return sc


def apply_override(doc: dict, item: str) -> None:
    """Apply one ``KEY=VALUE`` override to a decoded scenario document, in place.

    Dotted keys address tables (``limits.W_rad_s``); the value is parsed as a TOML literal
    (``[-1, 1]``, ``false``, ``0.5``, ``"text"``), and anything that is not one is taken as a string.
    Nothing is evaluated.
    """
    key, sep, value = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set needs KEY=VALUE, got {item!r}", "--set")
    try:
        parsed = msgspec.toml.decode(f"v = {value}".encode())["v"]
    except msgspec.DecodeError:
        parsed = value
    node = doc
    parts = key.split(".")
    for part in parts[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"--set {key}: '{part}' is not a table", f"$.{key}")
        node = nxt
    node[parts[-1]] = parsed


def _check(sc: Scenario) -> None:
    n = len(sc.pattern.d_star)
    if n < 1:
        raise ConfigError("a scenario needs at least one agent", "$.pattern.d_star")
    if sc.pattern.phi_r is None:
        if sc.mode == "rotating":
            raise ConfigError("rotating needs the pattern phases phi_r (they fix the desired order, sec. 4.3)", "$.pattern.phi_r")
    elif len(sc.pattern.phi_r) != n:
        raise ConfigError(f"phi_r has {len(sc.pattern.phi_r)} entries for {n} agents", "$.pattern.phi_r")
    if sc.mode == "tracking":
        if sc.pattern.phi_star is None:
            raise ConfigError("tracking needs the alignment phases phi_star (task (iii))", "$.pattern.phi_star")
        if len(sc.pattern.phi_star) != n:
            raise ConfigError(f"phi_star has {len(sc.pattern.phi_star)} entries for {n} agents", "$.pattern.phi_star")
    ref = sc.reference
    if (ref.G0 is None) == (ref.G0_scale is None):
        raise ConfigError("give exactly one of G0 (four formulas, row-major) or G0_scale (one formula)", "$.reference.G0")
    if ref.G0 is not None and len(ref.G0) != 4:
        raise ConfigError(f"G0 needs 4 formulas (row-major 2x2), got {len(ref.G0)}", "$.reference.G0")
    if ref.orientation != "natural" and ref.psi_c is None:
        raise ConfigError(f"orientation '{ref.orientation}' needs psi_c (a constant or a formula of t)", "$.reference.psi_c")
    for i, rs in enumerate(ref.reshape):
        if (rs.scale is None) == (rs.matrix is None):
            raise ConfigError("a reshape gives exactly one of scale or matrix", f"$.reference.reshape[{i}]")
    if sc.mode == "rotating" and ref.varpi0 == 0.0:
        raise ConfigError("rotating needs the rotation rate varpi0 (task (iii) of sec. 4.3)", "$.reference.varpi0")
    lim = sc.limits
    if lim.v_min_m_s is not None and lim.v_min_m_s >= 0:
        raise ConfigError("v_min_m_s must be negative (sec. 3.3: v− < 0)", "$.limits.v_min_m_s")
    if lim.omega_min_rad_s is not None and lim.omega_min_rad_s >= 0:
        raise ConfigError("omega_min_rad_s must be negative (sec. 3.3: ω− < 0)", "$.limits.omega_min_rad_s")
    od = sc.order
    if not od.w_lower < od.w_upper:
        raise ConfigError("need w_lower < w_upper", "$.order.w_upper")
    if isinstance(od.w_initial, float) and not od.w_lower <= od.w_initial < od.w_upper:
        raise ConfigError("w_initial must lie in [w_lower, w_upper)", "$.order.w_initial")
    g = sc.graph
    if g.consensus == "tree" and sc.mode == "rotating":
        raise ConfigError("consensus = \"tree\" is for tracking (chapter 3); the order estimator and flows of chapter 4 "
                          "need every neighbour", "$.graph.consensus")
    if g.kind == "switching":
        if not g.graphs:
            raise ConfigError("switching graphs need at least one graph", "$.graph.graphs")
        for gi, graph in enumerate(g.graphs):
            where = f"$.graph.graphs[{gi}]"
            if len(graph) != n:
                raise ConfigError(f"graph {gi + 1} lists neighbours for {len(graph)} agents, the pattern has {n}", where)
            for k, nk in enumerate(graph):
                for j in nk:
                    if j > n:
                        raise ConfigError(f"agent {k + 1} lists neighbour {j}, but there are only {n} agents", f"{where}[{k}]")
                    if j == k + 1:
                        raise ConfigError(f"agent {k + 1} lists itself as a neighbour", f"{where}[{k}]")
            if n > 1 and not strongly_connected(graph):
                raise ConfigError(f"graph {gi + 1} is not strongly connected (Assumption 3.1)", where)
            if not any(0 in nk for nk in graph):
                raise ConfigError(f"graph {gi + 1}: no agent hears the reference (agent 0) (Assumption 3.1)", where)
        seq = g.sequence or [1]
        for i, s in enumerate(seq):
            if s > len(g.graphs):
                raise ConfigError(f"sequence names graph {s}, only {len(g.graphs)} are defined", f"$.graph.sequence[{i}]")
        if g.times_s is not None and len(g.times_s) != len(seq):
            raise ConfigError("times_s needs one switching time per sequence entry", "$.graph.times_s")
        if g.times_s is not None and any(b <= a for a, b in zip(g.times_s, g.times_s[1:], strict=False)):
            raise ConfigError("switching times must increase (Definition 2.8)", "$.graph.times_s")
    else:
        if g.r_in_m is None or g.r_out_m is None:
            raise ConfigError("range graphs need r_in_m and r_out_m", "$.graph.r_in_m")
        if g.r_out_m < g.r_in_m:
            raise ConfigError("a range graph needs r_out_m ≥ r_in_m (equal: no hysteresis)", "$.graph.r_out_m")
        if not g.pinned:
            raise ConfigError("range graphs need at least one pinned agent that hears the reference", "$.graph.pinned")
        for i, k in enumerate(g.pinned):
            if k > n:
                raise ConfigError(f"pinned agent {k} does not exist", f"$.graph.pinned[{i}]")
    ini = sc.initial
    per_agent = ("positions", "headings", "v_hat", "psi_hat", "c_hat_angle", "theta_hat", "varpi_hat", "G_hat", "G_hat_dot", "e_hat", "z_hat")
    for name in per_agent:
        val = getattr(ini, name)
        if val is not None and len(val) != n:
            raise ConfigError(f"{name} has {len(val)} entries for {n} agents", f"$.initial.{name}")
    for name, lo, hi in (("box_m", *ini.box_m[0:2]), ("box_m", *ini.box_m[2:4]), ("v_hat_range_m_s", *ini.v_hat_range_m_s)):
        if not lo <= hi:
            raise ConfigError(f"{name}: the lower end {lo:g} is above the upper end {hi:g}", f"$.initial.{name}")
        if not math.isfinite(hi - lo):
            raise ConfigError(f"{name}: the range [{lo:g}, {hi:g}] is too wide to draw from (its width overflows)", f"$.initial.{name}")


def _signal(text: str | float, field: str, variables: tuple[str, ...], rates: dict | None = None) -> Signal:
    return Signal.from_text(str(text), variables=variables, rates=rates, field=field)


def reference_spec(sc: Scenario) -> ReferenceSpec:
    """Parse the reference formulas (exact derivatives; ``psi0`` allowed in G0 and psi_c)."""
    ref = sc.reference
    v0 = _signal(ref.v0, "$.reference.v0", ("t",))
    omega0 = _signal(ref.omega0, "$.reference.omega0", ("t",))
    rates = {"psi0": omega0.expr}
    if ref.G0_scale is not None:
        g = _signal(ref.G0_scale, "$.reference.G0_scale", ("t", "psi0"), rates)
        zero = _signal("0", "$.reference.G0_scale", ("t",))
        G0 = (g, zero, zero, g)
    else:
        assert ref.G0 is not None
        G0 = tuple(_signal(txt, f"$.reference.G0[{i}]", ("t", "psi0"), rates) for i, txt in enumerate(ref.G0))
    psi_c = _signal(ref.psi_c, "$.reference.psi_c", ("t",)) if ref.psi_c is not None else None
    if ref.orientation == "fixed" and psi_c is not None and not psi_c.expr.is_constant():
        raise ConfigError("orientation 'fixed' needs a constant psi_c; use 'predefined' for a signal", "$.reference.psi_c")
    reshapes = tuple(
        ReshapeEvent(rs.at_s, rs.over_s, tuple(rs.matrix) if rs.matrix is not None else (rs.scale, 0.0, 0.0, rs.scale)) for rs in ref.reshape
    )
    return ReferenceSpec(
        r0_0=(ref.r0[0], ref.r0[1]),
        psi0_0=ref.psi0,
        v0=v0,
        omega0=omega0,
        G0=G0,
        orientation=ref.orientation,
        psi_c=psi_c,
        varpi0=ref.varpi0,
        reshapes=reshapes,
    )


def law_phases(sc: Scenario) -> np.ndarray:
    """φ used in relative phases: φ*_k (tracking; THESIS-NOTES) or φ^r_k (rotating)."""
    if sc.mode == "tracking":
        assert sc.pattern.phi_star is not None
        return np.asarray(sc.pattern.phi_star, dtype=float)
    return np.asarray(sc.pattern.phi_r, dtype=float)


HORIZON_STEP_S = 0.05
"""Spacing of the grid on which the intervals are derived and every formula is checked to be finite."""


def check_reference_finite(spec: ReferenceSpec, ref) -> None:
    """Refuse a reference whose formulas (or the exact derivatives the laws use, or what is integrated
    from them) are not finite somewhere on the grid ``ref.t``: a ConfigError naming the formula's field
    and the first such t."""
    found = first_non_finite(spec, ref)
    if found is None:
        return
    field = found.field if found.reshape is None else f"$.reference.reshape[{found.reshape}]"
    raise ConfigError(f"{found.what} is not finite ({found.value}) at t = {found.t_s:g} s of the horizon", field)


def derive_bounds(sc: Scenario, spec: ReferenceSpec | None = None, duration_s: float | None = None) -> DerivedBounds:
    """The intervals of (3.19) for this scenario over its horizon (Assumption 3.5 / 4.5), after checking
    that every reference signal is finite on the same grid (:func:`check_reference_finite`)."""
    spec = spec or reference_spec(sc)
    T = duration_s if duration_s is not None else sc.duration_s
    t = np.linspace(0.0, T, int(T / HORIZON_STEP_S) + 1)
    with np.errstate(all="ignore"):  # a non-finite sample is refused by name just below, not warned about
        ref = reference_on_grid(spec, t)
        check_reference_finite(spec, ref)
    lim = sc.limits
    ref_cfg = sc.reference
    v_lo = lim.v_min_m_s if lim.v_min_m_s is not None else -lim.v_max_m_s
    om_lo = lim.omega_min_rad_s if lim.omega_min_rad_s is not None else -lim.omega_max_rad_s
    fields = {
        "d_star": "$.pattern.d_star",
        "G0": "$.reference.G0_scale" if ref_cfg.G0_scale is not None else "$.reference.G0",
        "v0": "$.reference.v0",
        "rate": "$.reference.psi_c" if ref_cfg.orientation == "predefined" else "$.reference.omega0",
        "varpi0": "$.reference.varpi0",
        "gamma1": "$.gains.gamma1",
        "W_margin": "$.limits.W_margin",
    }
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is refused by name in derive_intervals
        return derive_intervals(
            ref,
            np.asarray(sc.pattern.d_star),
            law_phases(sc),
            sc.mode,
            v_lo,
            lim.v_max_m_s,
            om_lo,
            lim.omega_max_rad_s,
            sc.gains.gamma1,
            varpi0=sc.reference.varpi0,
            W_override=tuple(lim.W_rad_s) if lim.W_rad_s else None,
            vartheta_override=lim.vartheta_rad_s,
            W_margin=lim.W_margin,
            fields=fields,
        )


def law_params(sc: Scenario, bounds: DerivedBounds) -> LawParams:
    g, b, o = sc.gains, sc.baseline, sc.order
    return LawParams(
        mode=sc.mode,
        alpha1=g.alpha1,
        alpha2=g.alpha2,
        beta1=g.beta1,
        beta2=g.beta2,
        beta3=g.beta3,
        beta4=g.beta4,
        beta5=g.beta5,
        gamma1=g.gamma1,
        gamma2=g.gamma2,
        gamma3=g.gamma3,
        c1=g.c1,
        c2=g.c2,
        delta=g.delta,
        varpi0=sc.reference.varpi0,
        w_lower=o.w_lower,
        w_upper=o.w_upper,
        flow_exchange=b.flow_exchange,
        saturate=b.saturate,
        controller=b.controller,
        k_integrator=b.k_integrator,
        k_heading=b.k_heading,
        eps_velocity=g.eps_velocity_m_s,
        zeta_eps=o.zeta_eps,
        intervals=bounds.intervals,
    )


def switching_schedule(sc: Scenario) -> SwitchingGraphs:
    g = sc.graph
    seq = [s - 1 for s in (g.sequence or [1])]
    if g.times_s is not None:
        times = list(g.times_s)
        order = seq
    elif g.period_s is not None:
        switches = sc.duration_s / g.period_s  # inf for a subnormal period
        if not switches < MAX_SWITCHES:
            raise ConfigError(
                f"period_s = {g.period_s:g} s switches {switches:.3g} times over the {sc.duration_s:g} s horizon; at most "
                f"{MAX_SWITCHES} are supported",
                "$.graph.period_s",
            )
        count = int(np.ceil(switches)) + 1
        times = [i * g.period_s for i in range(count)]
        order = [seq[i % len(seq)] for i in range(count)]
    else:
        times, order = [0.0], seq[:1]
    return SwitchingGraphs(graphs=[[list(nk) for nk in gr] for gr in g.graphs], times_s=times, sequence=order)


MAX_PLACEMENT_DRAWS = 100_000
"""Most redraws of one agent's drawn position before the box is declared too small for the separation."""


def _separated_positions(xs: np.ndarray, ys: np.ndarray, gx: np.random.Generator, gy: np.random.Generator,
                         box: tuple[float, float, float, float], separation_m: float) -> np.ndarray:
    """Drawn positions (n, 2) with every pair at least ``separation_m`` apart: agent k keeps its first
    draw (xs[k], ys[k]) unless it is too close to an agent placed before it; then it takes the next
    draws of the same two streams until it fits (deterministic in the seed; without a conflict the
    positions are the plain draws)."""
    x0, x1, y0, y1 = box
    placed: list[complex] = []
    for x, y in zip(xs.tolist(), ys.tolist(), strict=True):
        z = complex(x, y)
        draws = 0
        while any(abs(z - q) < separation_m for q in placed):
            draws += 1
            if draws > MAX_PLACEMENT_DRAWS:
                raise ConfigError(
                    f"cannot place agent {len(placed) + 1} of {len(xs)} at least {separation_m:.3g} m from the others in the box "
                    f"{list(box)} after {MAX_PLACEMENT_DRAWS} draws (safety: centres ≥ D + 2l apart so every pair starts outside "
                    f"the inflated disc); enlarge the box or give initial.positions", "$.initial.box_m")
            z = complex(gx.uniform(x0, x1), gy.uniform(y0, y1))
        placed.append(z)
    return np.array([[z.real, z.imag] for z in placed])


def initial_conditions(sc: Scenario, seeds: list[int], separation_m: float = 0.0) -> InitialConditions:
    """Initial values for each seed (S = len(seeds)); what the file leaves out is drawn from the seed.

    Independent random streams per quantity, so that e.g. changing only the frames O_k leaves every
    other draw as it was (the frame-invariance test relies on it). ``separation_m`` > 0 (the safety
    filter is on): drawn positions keep every pair at least that far apart
    (:func:`_separated_positions`, continuing streams 1 and 2); 0 leaves the draws as they are.
    """
    n = len(sc.pattern.d_star)
    ini = sc.initial
    S = len(seeds)
    r = np.zeros((S, n, 2))
    psi = np.zeros((S, n))
    O = np.zeros((S, n))
    c_ang = np.zeros((S, n))
    v_hat = np.zeros((S, n))
    psi_hat = np.zeros((S, n))
    theta = np.zeros((S, n))
    varpi = np.zeros((S, n))
    w = np.zeros((S, n))
    x0, x1, y0, y1 = (x + 0.0 for x in ini.box_m)  # + 0.0: numpy's uniform refuses the range [0, -0.0]
    v_range = tuple(x + 0.0 for x in ini.v_hat_range_m_s)
    for i, seed in enumerate(seeds):

        def rng(stream: int, seed: int = seed) -> np.random.Generator:
            return np.random.default_rng([seed, stream])

        if ini.positions is not None:
            r[i] = np.asarray(ini.positions)
        elif separation_m > 0.0:
            gx, gy = rng(1), rng(2)
            r[i] = _separated_positions(gx.uniform(x0, x1, n), gy.uniform(y0, y1, n), gx, gy, (x0, x1, y0, y1), separation_m)
        else:
            r[i] = np.stack((rng(1).uniform(x0, x1, n), rng(2).uniform(y0, y1, n)), -1)
        psi[i] = ini.headings if ini.headings is not None else rng(3).uniform(-np.pi, np.pi, n)
        O[i] = rng(4).uniform(-np.pi, np.pi, n) if ini.frames == "random" else 0.0
        c_ang[i] = ini.c_hat_angle if ini.c_hat_angle is not None else rng(5).uniform(-np.pi, np.pi, n)
        v_hat[i] = ini.v_hat if ini.v_hat is not None else rng(6).uniform(*v_range, n)
        psi_hat[i] = ini.psi_hat if ini.psi_hat is not None else rng(7).uniform(-np.pi, np.pi, n)
        theta[i] = ini.theta_hat if ini.theta_hat is not None else rng(8).uniform(-np.pi, np.pi, n)
        varpi[i] = ini.varpi_hat if ini.varpi_hat is not None else 0.0
        od = sc.order
        if sc.mode == "rotating" and sc.baseline.flow_exchange and od.w_initial == "random":
            w[i] = rng(9).uniform(od.w_lower, od.w_upper, n)
        else:
            w[i] = od.w_lower if od.w_initial == "random" else float(od.w_initial)
    # Not drawn (docs/config.md): Ĝ(0) = I, Ĝ̇(0) = 0, ê(0) = 0, ẑ(0) = 0 unless [initial] gives them,
    # world frame like every initial estimate (state_to_local turns them into each agent's frame).
    G_hat = np.zeros((S, n, 2), dtype=complex)
    G_hat[..., 0] = 1.0  # I as an [α, β] pair
    if ini.G_hat is not None:
        G_hat[:] = mat(np.asarray(ini.G_hat, dtype=float).reshape(n, 2, 2))
    G_hat_dot = np.zeros((S, n, 2), dtype=complex)
    if ini.G_hat_dot is not None:
        G_hat_dot[:] = mat(np.asarray(ini.G_hat_dot, dtype=float).reshape(n, 2, 2))
    e_hat = np.zeros((S, n), complex)
    if ini.e_hat is not None:
        e_hat[:] = np.asarray(ini.e_hat, dtype=float) @ np.array([1.0, 1j])
    z_hat = np.zeros((S, n), complex)
    if ini.z_hat is not None:
        z_hat[:] = np.asarray(ini.z_hat, dtype=float) @ np.array([1.0, 1j])
    state = EstimatorState(
        c_hat=np.exp(1j * c_ang),
        z_hat=z_hat,
        v_hat=v_hat,
        psi_hat=psi_hat,
        G_hat=G_hat,
        G_hat_dot=G_hat_dot,
        e_hat=e_hat,
        theta_hat=theta,
        varpi_hat=varpi,
        w=w,
    )
    return InitialConditions(r=r, psi=psi, O=O, state_world=state)


def safety_params(sc: Scenario, bounds: DerivedBounds, tick_s: float | None = None) -> SafetyParams:
    """The ``[safety]`` table resolved for a tick of ``tick_s`` (default ``dt_s``; a real-time agent
    passes its period), with the derived defaults of docs/safety.md:

    - ``margin_m``: :func:`swarm.core.safety.required_margin` for one tick of delay (τ = dt = the tick)
      at the speeds of the box, v̄ = max(|v−|, v+), ω̄ = max(|ω−|, ω+) (S8);
    - ``range_m``: :func:`swarm.core.safety.default_range` (beyond it no constraint is active).

    With the filter on, refuses (ConfigError naming the field) γ·tick > 1 (the discrete-time lemma
    needs γ dt ≤ 1), a range below :func:`swarm.core.safety.required_range`, and a controller
    without the box (``baseline.saturate = false`` or the integrator baseline)."""
    t = sc.safety
    h = sc.dt_s if tick_s is None else tick_s
    iv = bounds.intervals
    v_max, omega_max = max(-iv.v_lo, iv.v_hi), max(-iv.omega_lo, iv.omega_hi)
    margin = t.margin_m if t.margin_m is not None else required_margin(h, h, v_max, omega_max, t.lookahead_m)
    distance = 2.0 * t.radius_m + 2.0 * t.lookahead_m + margin
    range_m = t.range_m if t.range_m is not None else default_range(distance, t.gamma, v_max, omega_max, t.lookahead_m)
    out = SafetyParams(enabled=t.enabled, radius_m=t.radius_m, lookahead_m=t.lookahead_m, margin_m=margin, gamma=t.gamma,
                       speed_weight=t.speed_weight, turn_weight_m2=t.turn_weight_m2, deadlock_ratio=t.deadlock_ratio,
                       deadlock_turn_rad=t.deadlock_turn_rad, range_m=range_m, max_neighbours=t.max_neighbours,
                       formation_frame=t.formation_frame, deadlock_cone_rad=t.deadlock_cone_rad,
                       commit_s=t.commit_s if t.commit_s is not None else SAFETY_COMMIT_S,
                       commit_window_s=t.commit_window_s, commit_speed_m_s=t.commit_speed_m_s, commit_reach_m=t.commit_reach_m,
                       commit_min_speed_m_s=t.commit_min_speed_m_s, commit_until_clear=t.commit_until_clear,
                       commit_side_rad=t.commit_side_rad, yield_speed_m_s=t.yield_speed_m_s, yield_reach_m=t.yield_reach_m,
                       yield_error_m=t.yield_error_m, yield_turn_rad=t.yield_turn_rad,
                       yield_window_s=t.yield_window_s, stuck_rate_m_s=t.stuck_rate_m_s, stuck_window_s=t.stuck_window_s,
                       settled_error_m=t.settled_error_m)
    if not t.enabled:
        return out
    if t.gamma * h > 1.0:
        raise ConfigError(f"safety.gamma = {t.gamma:g}/s with a tick of {h:g} s gives γ·dt = {t.gamma * h:.3g} > 1: the barrier "
                          f"lemma (S8) needs γ·dt ≤ 1; lower gamma to at most {1.0 / h:.3g}", "$.safety.gamma")
    least = required_range(distance, h, h, v_max, omega_max, t.lookahead_m)
    if range_m < least:
        raise ConfigError(f"safety.range_m = {range_m:g} m is below the least safety sensing range {least:.3g} m (D + 2l + 2 s̄ (τ + dt), "
                          "docs/safety.md): a pair could reach the inflated disc between two samples unseen", "$.safety.range_m")
    if not sc.baseline.saturate or sc.baseline.controller != "thesis":
        raise ConfigError("the safety filter keeps the command in the box [v−, v+] × [ω−, ω+] of (3.19); it runs with the saturated "
                          "thesis controller only (baseline.saturate = true, controller = 'thesis')", "$.safety.enabled")
    return out


def check_tick_stability(sc: Scenario, dt_s: float, field: str = "$.dt_s") -> None:
    """Refuse a tick at which the distributed Jacobi step diverges on a scheduled graph (swarm.core.stability).

    Range graphs are not known in advance and are not checked here (docs/runtime.md explains the limit).
    """
    from swarm.core.stability import max_stable_dt, tick_map_radius

    if sc.graph.kind != "switching":
        return
    g = sc.gains
    gains = dict(beta1=g.beta1, beta2=g.beta2, beta3=g.beta3, beta4=g.beta4)
    if sc.mode == "tracking":
        gains.update(alpha1=g.alpha1, alpha2=g.alpha2)
    used = sorted(set(sc.graph.sequence or [1]))
    largest = max(gains, key=lambda k: gains[k])

    def too_large(why: str) -> ConfigError:
        return ConfigError(
            f"{why} for these gains (the largest is {largest} = {gains[largest]:g}); lower the gains", f"$.gains.{largest}"
        )

    for gi in used:
        graph = sc.graph.graphs[gi - 1]
        with np.errstate(all="ignore"):
            try:
                rho = tick_map_radius(graph, dt_s, **gains)
            except np.linalg.LinAlgError:
                rho = math.nan
        if not math.isfinite(rho):
            raise too_large(f"the tick map of the distributed Jacobi step on graph {gi} cannot be evaluated in floating point")
        if rho >= 1.0:
            with np.errstate(all="ignore"):
                try:
                    best = max_stable_dt(graph, gains)
                except np.linalg.LinAlgError:
                    best = 0.0
            if best <= 0.0:
                why = f"the distributed Jacobi step is unstable on graph {gi} at every tick from 1 ms to 0.2 s"
                if gains[largest] * 1e-3 >= 1.0:  # a gain that overshoots even at the smallest tick tried
                    raise too_large(why)
                raise ConfigError(f"{why} (spectral radius {rho:.4f} at {dt_s:g} s); change the graph or lower the gains",
                                  f"$.graph.graphs[{gi - 1}]")
            raise ConfigError(
                f"the distributed Jacobi step (neighbour derivatives one tick late, forward Euler) is unstable at a tick of "
                f"{dt_s:g} s on graph {gi}: its tick map has spectral radius {rho:.4f} ≥ 1. The largest stable tick for this "
                f"graph and these gains is about {best:g} s ({1.0 / best:.0f} Hz); use a smaller step or a higher rate",
                field,
            )


def _check_run_arguments(seeds: list[int], duration_s: float | None) -> None:
    """What a caller passes over the file (``--seed``/``--seeds``/``--sweep``, ``--duration``) is checked like the file."""
    if not seeds:
        raise ConfigError("no seeds to run (a sweep needs at least one seed)", "--seeds")
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int | np.integer) or not 0 <= int(s) < 2**63:
            raise ConfigError(f"seed {s!r} is not an integer in [0, 2^63)", "--seed")
    if duration_s is not None and not (math.isfinite(duration_s) and 0.0 < duration_s <= MAX_DURATION_S):
        raise ConfigError(f"the duration must be a number of seconds in (0, {MAX_DURATION_S:g}], got {duration_s}", "--duration")


def build_setup(
    sc: Scenario,
    seeds: list[int] | None = None,
    duration_s: float | None = None,
    discretisation: str | None = None,
    frames: str | None = None,
    engine: str | None = None,
) -> tuple[SimSetup, DerivedBounds]:
    """Resolve a scenario into a runnable :class:`SimSetup` (plus the derived saturation bounds).
    ``engine`` overrides the scenario's ``engine`` (``swarm sim --engine``)."""
    seeds = seeds if seeds is not None else [sc.seed]
    _check_run_arguments(seeds, duration_s)
    if frames is not None:
        sc = msgspec.structs.replace(sc, initial=msgspec.structs.replace(sc.initial, frames=frames))
    duration = duration_s if duration_s is not None else sc.duration_s
    if (discretisation or sc.discretisation) == "distributed":
        check_tick_stability(sc, sc.dt_s)
    spec = reference_spec(sc)
    bounds = derive_bounds(sc, spec, duration)
    params = law_params(sc, bounds)
    if sc.graph.kind == "switching":
        graph: SwitchingGraphs | RangeGraph = switching_schedule(msgspec.structs.replace(sc, duration_s=duration))
    else:
        g = sc.graph
        assert g.r_in_m is not None and g.r_out_m is not None
        graph = RangeGraph(len(sc.pattern.d_star), g.r_in_m, g.r_out_m, g.max_neighbours, list(g.pinned))
    every = max(1, round(sc.graph.update_every_s / sc.dt_s)) if sc.graph.kind == "range" else 1
    phi_r = sc.pattern.phi_r if sc.pattern.phi_r is not None else sc.pattern.phi_star  # tracking: unused, φ* stands in
    guard = safety_params(sc, bounds)
    if guard.enabled and guard.commit_s > 0.0 and (discretisation or sc.discretisation) == "exact":
        if sc.safety.commit_s is not None:
            raise ConfigError("safety.commit_s > 0 (the filter's memory, S9) is held per tick; the exact discretisation's RK4 "
                              "stages have none: set it to 0 for --exact", "$.safety.commit_s")
        guard = dataclasses.replace(guard, commit_s=0.0)  # the derived default there: no memory
    if guard.enabled and guard.yield_speed_m_s > 0.0 and guard.yield_window_s > 0.0 and (discretisation or sc.discretisation) == "exact":
        raise ConfigError("safety.yield_window_s > 0 (the pressed mean of S10, in the filter's memory) is held per tick; the exact "
                          "discretisation's RK4 stages have none: set it to 0 for --exact", "$.safety.yield_window_s")
    if guard.enabled and guard.stuck_rate_m_s > 0.0 and (discretisation or sc.discretisation) == "exact":
        raise ConfigError("safety.stuck_rate_m_s > 0 (the stuck gate of S11, in the filter's memory) is held per tick; the exact "
                          "discretisation's RK4 stages have none: set it to 0 for --exact", "$.safety.stuck_rate_m_s")
    if guard.enabled and guard.settled_error_m > 0.0 and (discretisation or sc.discretisation) == "exact":
        raise ConfigError("safety.settled_error_m > 0 (the settled gate of S12) reads the neighbours' rows once per tick; the "
                          "exact discretisation's RK4 stages have none: set it to 0 for --exact", "$.safety.settled_error_m")
    if guard.enabled and guard.settled_error_m > 0.0 and sc.sim.comm.enabled:
        raise ConfigError("safety.settled_error_m > 0 (the settled gate of S12) is not supported with [sim.comm] (it reads "
                          "the undelayed rows): set it to 0", "$.safety.settled_error_m")
    # with the filter on, every pair starts outside its inflated disc whatever the headings: centres ≥ D + 2l
    separation = guard.distance_m + 2.0 * guard.lookahead_m if guard.enabled else 0.0
    initial = initial_conditions(sc, seeds, separation)
    if guard.enabled and sc.initial.positions is not None:
        _warn_close_start(np.asarray(sc.initial.positions, dtype=float), separation, bounds)
    setup = SimSetup(
        params=params,
        reference=spec,
        d_star=np.asarray(sc.pattern.d_star, dtype=float),
        phi_law=law_phases(sc),
        phi_r=np.asarray(phi_r, dtype=float),
        graph=graph,
        dt=sc.dt_s,
        duration=duration,
        initial=initial,
        record_dt=sc.record_dt_s,
        discretisation=discretisation or sc.discretisation,
        graph_update_every=every,
        sensing_noise_pos_m=sc.sensing.noise_pos_m,
        sensing_noise_angle_rad=sc.sensing.noise_angle_rad,
        rng_seed=seeds[0],
        flow_split=sc.order.flow_split,
        split_period_s=sc.order.split_period_s,
        seeds=list(seeds),
        engine=engine or sc.engine,
        safety=guard,
        consensus=sc.graph.consensus,
    )
    if setup.consensus == "tree" and setup.discretisation == "exact":
        raise ConfigError("consensus = \"tree\" is per tick (hop counts published tick by tick); use the distributed "
                          "discretisation", "$.graph.consensus")
    if sc.sim.comm.enabled:  # [runtime.delay] says how the agents use aged data, in the sim as in real time
        why = check_supported(sc.sim.comm, sc.mode, params.mode == "rotating" and params.flow_exchange, setup.discretisation,
                              guard.enabled)
        if why is not None:
            raise ConfigError(why[1], why[0])
        from swarm.agent.delay import delay_settings  # only then: a plain swarm sim imports no agent layer

        setup.comm = sc.sim.comm
        setup.delay = delay_settings(sc.runtime)
    return setup, bounds


def _warn_close_start(positions: np.ndarray, separation_m: float, bounds: DerivedBounds) -> None:
    """A warning (in the summary's ``warnings``) for given initial positions closer than D + 2l: such a
    pair may start inside its inflated disc, where the filter can only push apart (status infeasible)."""
    z = positions[:, 0] + 1j * positions[:, 1]
    d = np.abs(z[:, None] - z[None, :])
    np.fill_diagonal(d, np.inf)
    if d.size and float(d.min()) < separation_m:
        a, b = np.unravel_index(int(np.argmin(d)), d.shape)
        bounds.warnings.append(f"safety: agents {int(a) + 1} and {int(b) + 1} start {float(d.min()):.3g} m apart, closer than "
                               f"D + 2l = {separation_m:.3g} m: the pair may start inside its inflated disc (the filter's status "
                               "is then infeasible until it is out)")


__all__ = ["ConfigError", "Scenario", "SwarmError", "build_setup", "derive_bounds", "load_scenario", "parse_scenario"]
