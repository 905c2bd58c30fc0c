"""The successively linearised vessel MPC as a condensed QP, shared by the ASVs and the object.

Over the horizon l = 1..H the prediction (8) is affine in the input deviation
delta = U - U_seed:  x(l) = x_seed(l) + S_l delta.  The decision vector is
``[delta (3H), slack (one per soft-constraint group)]`` and the cost is

    1/2 sum_l |x(l) - x_ref(l)|_Q^2 + 1/2 sum_l |tau(l-1) - tau_ff(l-1)|_R^2
  + 1/2 sum_l |tau(l-1) - tau(l-2)|_W^2                         (input rate; tau(-1) applied last)
  + 1/2 sum_terms sum_l |G_l eta(l) + c_l - t_l|_rho^2          (ADMM consensus terms)
  + sum_groups (w1 s + 1/2 w2 s^2)                                (penalised slack)

Build once per time step (the linearisation, the constraints and the Hessian are
fixed within a step); each ADMM iteration only moves the consensus targets t, which
changes the linear term alone: ``HorizonQP.qp(targets)`` is a vector update.

Soft constraints share one slack per group over the whole horizon (an L-infinity
penalty): velocity bounds, obstacle and separation half-planes, formation boxes. The
input box is hard: it is always feasible by construction (the callers keep the tow
force inside the thrust limits).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cfot.optim.qp import QP, QPSolution, solve
from cfot.plant.discrete import Linearisation, prediction_matrices
from cfot.plant.vessel import wrap_angle

INF = np.inf


@dataclass(frozen=True)
class SlackPenalty:
    """Exact-penalty weights of a slack group: w1 s + 1/2 w2 s^2 with s >= 0."""

    linear: float = 1e4
    quadratic: float = 1e4


@dataclass
class ConsensusTerm:
    """1/2 sum_l |G_l eta(l) + c_l - t_l|^2_W: a pose map h(eta) ~ G eta + c, linearised.

    For an ASV, G = I and c = 0 (its own pose against the coordinator's expected pose);
    for the object, G_l eta + c_l is an ASV's formation pose h_i(eta*(l)).
    """

    G: np.ndarray  # [H, 3, 3]
    c: np.ndarray  # [H, 3]
    weight: np.ndarray  # [3], rho per component


@dataclass
class ConsensusMap:
    """A consensus term as the condensed QP holds it: M [3H, 3H] maps the input deviation to
    G eta, ``base`` [H, 3] is its value at the seed, ``weight`` [3] the current rho."""

    M: np.ndarray
    base: np.ndarray
    weight: np.ndarray
    MtW: np.ndarray  # [n, 3H]: M' W padded to the decision vector


@dataclass
class HalfPlanes:
    """Rows n' P(l) >= b on predicted positions P(l) (l = 1..H), softened by one slack.

    A normal of three entries acts on the pose [north, east, yaw] instead: that is how
    the object's QP keeps its ASVs' formation points off an obstacle.
    """

    step: np.ndarray  # [r] int, l - 1
    normal: np.ndarray  # [r, 2] or [r, 3]
    bound: np.ndarray  # [r]
    penalty: SlackPenalty = field(default_factory=SlackPenalty)

    @staticmethod
    def empty() -> "HalfPlanes":
        return HalfPlanes(np.zeros(0, dtype=int), np.zeros((0, 2)), np.zeros(0))

    @staticmethod
    def join(parts: list["HalfPlanes"], penalty: SlackPenalty) -> "HalfPlanes":
        """One slack group of several sets of rows (position rows are widened to pose rows)."""
        parts = [p for p in parts if p.step.shape[0]]
        if not parts:
            hp = HalfPlanes.empty()
            hp.penalty = penalty
            return hp
        width = max(p.normal.shape[1] for p in parts)
        normals = [np.hstack([p.normal, np.zeros((p.normal.shape[0], width - p.normal.shape[1]))]) for p in parts]
        return HalfPlanes(np.concatenate([p.step for p in parts]), np.vstack(normals), np.concatenate([p.bound for p in parts]), penalty)


@dataclass
class FrameBox:
    """|R(yaw_l)' (P(l) - centre_l)| <= half_width per axis, softened by one slack."""

    centre: np.ndarray  # [H, 2]
    yaw: np.ndarray  # [H]
    half_width: np.ndarray  # [2]
    penalty: SlackPenalty = field(default_factory=SlackPenalty)


@dataclass
class Plan:
    """A solved horizon: predicted states x(0..H), inputs tau(0..H-1), slack per group."""

    states: np.ndarray  # [H+1, 6]
    inputs: np.ndarray  # [H, 3]
    slack: np.ndarray  # [groups]

    @property
    def poses(self) -> np.ndarray:
        """eta(1..H) [H, 3]."""
        return self.states[1:, :3]

    @property
    def first_input(self) -> np.ndarray:
        return self.inputs[0]


@dataclass
class HorizonQP:
    """One time step's MPC as a QP whose linear term follows the consensus targets."""

    lin: Linearisation
    S: np.ndarray  # [H, 6, 3H]
    P: np.ndarray
    q0: np.ndarray
    C: np.ndarray
    l: np.ndarray
    u: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    consensus_maps: list[ConsensusMap]
    n_slack: int
    box_maps: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)  # (first row, axes, seed positions, half widths)
    halfplane_rows: list[tuple[int, int, np.ndarray]] = field(default_factory=list)  # (first row, count, bounds as built) of each half-plane set
    warm: QPSolution | None = None

    def move_halfplanes(self, index: int, shift: np.ndarray) -> None:
        """Raise the bounds of half-plane set ``index`` by ``shift`` [r] from those it was built
        with (the rows' normals stay): n' P(l) >= b + shift."""
        start, count, base = self.halfplane_rows[index]
        shift = np.asarray(shift, float)
        if shift.shape != (count,):
            raise ValueError(f"half-plane set {index} has {count} rows, got a shift of shape {shift.shape}")
        self.l[start : start + count] = base + shift

    def set_box_centres(self, centres: list[np.ndarray]) -> None:
        """Move the formation boxes' centres [H, 2] (the rows stay, only their bounds move)."""
        for (row, axes, seed_xy, hw), centre in zip(self.box_maps, centres):
            offset = np.einsum("hai,hi->ha", axes, seed_xy - centre).ravel()
            k = offset.shape[0]
            self.u[row : row + k] = hw - offset
            self.l[row + k : row + 2 * k] = -hw - offset

    @property
    def horizon(self) -> int:
        return self.S.shape[0]

    def set_consensus_weight(self, index: int, weight: np.ndarray) -> None:
        """Give consensus term ``index`` the weight ``weight`` [3] (an ADMM penalty change):
        its Hessian block and its map to the linear term follow; the rest of the QP stays."""
        term = self.consensus_maps[index]
        weight = np.asarray(weight, float)
        H = self.horizon
        M = term.M
        n_u = M.shape[1]
        change = np.tile(weight - term.weight, H)
        P = self.P.copy()
        P[:n_u, :n_u] += M.T @ (M * change[:, None])
        self.P = P
        MtW = np.zeros_like(term.MtW)
        MtW[:n_u] = (M * np.tile(weight, H)[:, None]).T
        self.consensus_maps[index] = ConsensusMap(M=M, base=term.base, weight=weight, MtW=MtW)

    def qp(self, targets: list[np.ndarray] | None = None) -> QP:
        q = self.q0.copy()
        for term, target in zip(self.consensus_maps, targets or []):
            a = term.base - target
            a[:, 2] = wrap_angle(a[:, 2])
            q += term.MtW @ a.ravel()
        return QP(self.P, q, self.C, self.l, self.u, self.lb, self.ub)

    def solve(self, targets: list[np.ndarray] | None = None, solver: str = "daqp") -> Plan:
        qp = self.qp(targets)
        solution = solve(qp, solver=solver, warm=self.warm)
        self.warm = solution
        return self.plan(solution.x)

    def plan(self, x: np.ndarray) -> Plan:
        H = self.horizon
        delta = x[: 3 * H]
        states = np.empty((H + 1, 6))
        states[0] = self.lin.states[0]
        states[1:] = self.lin.states[1:] + self.S @ delta
        inputs = self.lin.inputs + delta.reshape(H, 3)
        return Plan(states=states, inputs=inputs, slack=x[3 * H :].copy())


@dataclass
class HorizonStructure:
    """The part of a step's QP that needs no references, input bounds or boxes.

    :func:`horizon_structure` builds it from the linearisation and the half-planes,
    :func:`complete` adds the rest: a controller can build it before the
    coordinator's word arrives.
    """

    lin: Linearisation
    S: np.ndarray  # [H, 6, 3H]
    seed: np.ndarray  # [H, 6]
    SQ: np.ndarray  # [6H, 3H]: S scaled by the tracking weight, row by row
    input_weight: np.ndarray  # [3H]
    P: np.ndarray  # [n, n], not yet symmetrised
    q: np.ndarray  # [n]: the slack terms only
    rows_C: list[np.ndarray]
    rows_l: list[np.ndarray]
    rows_u: list[np.ndarray]
    n_rows: int
    groups: int
    first_box_group: int
    consensus_maps: list[ConsensusMap]
    halfplane_rows: list[tuple[int, int]] = field(default_factory=list)  # (first row, count) of each half-plane set
    rate_weight: np.ndarray | None = None  # [3H]: W of the input's change per step, tiled (None: no rate term)


def _rate_matrix(H: int) -> np.ndarray:
    """[3H, 3H]: D with (D U)(l) = tau(l) - tau(l-1), the first row's tau(-1) left out (it is a constant)."""
    n = 3 * H
    return np.eye(n) - np.eye(n, k=-3)


def build_horizon_qp(
    lin: Linearisation,
    reference_state: np.ndarray,
    tracking_weight: np.ndarray,
    input_reference: np.ndarray,
    input_weight: np.ndarray,
    input_lower: np.ndarray,
    input_upper: np.ndarray,
    velocity_lower: np.ndarray,
    velocity_upper: np.ndarray,
    velocity_penalty: SlackPenalty = SlackPenalty(),
    consensus: list[ConsensusTerm] = (),
    halfplanes: list[HalfPlanes] = (),
    boxes: list[FrameBox] = (),
    rate_weight: np.ndarray | None = None,
    last_input: np.ndarray | None = None,
) -> HorizonQP:
    """Assemble the condensed QP of one vessel over one horizon (see the module doc)."""
    structure = horizon_structure(
        lin, tracking_weight, input_weight, velocity_lower, velocity_upper, velocity_penalty,
        consensus, halfplanes, [box.penalty for box in boxes], rate_weight,
    )
    return complete(structure, reference_state, input_reference, input_lower, input_upper, boxes, last_input)


def horizon_structure(
    lin: Linearisation,
    tracking_weight: np.ndarray,
    input_weight: np.ndarray,
    velocity_lower: np.ndarray,
    velocity_upper: np.ndarray,
    velocity_penalty: SlackPenalty = SlackPenalty(),
    consensus: list[ConsensusTerm] = (),
    halfplanes: list[HalfPlanes] = (),
    box_penalties: list[SlackPenalty] = (),
    rate_weight: np.ndarray | None = None,
) -> HorizonStructure:
    """The Hessian, the velocity and half-plane rows, the consensus maps (``boxes`` come in :func:`complete`).

    ``rate_weight`` [3]: W of the input rate term, whose first step is measured from the
    input applied last (given to :func:`complete`); None, no such term.
    """
    H = lin.inputs.shape[0]
    n_u = 3 * H
    _check("tracking_weight", np.asarray(tracking_weight), (6,))
    S, seed = prediction_matrices(lin)
    S_pose = S[:, :3, :]  # [H, 3, n_u]
    S_vel = S[:, 3:, :]

    groups = 1 + len(halfplanes) + len(box_penalties)  # velocity, then each half-plane set, each box
    n = n_u + groups
    P = np.zeros((n, n))
    q = np.zeros(n)

    # Tracking: 1/2 |x_seed - x_ref + S delta|_Q^2 over the full state (pose and velocity).
    Q = np.asarray(tracking_weight, float)
    S_flat = S.reshape(6 * H, n_u)
    SQ = S_flat * np.tile(Q, H)[:, None]
    P[:n_u, :n_u] += S_flat.T @ SQ

    # Input: 1/2 |tau_seed + delta - tau_ff|_R^2.
    R = np.tile(np.asarray(input_weight, float), H)
    P[np.arange(n_u), np.arange(n_u)] += R

    # Input rate: 1/2 |D (tau_seed + delta) - e tau_last|_W^2.
    W = None
    if rate_weight is not None:
        _check("rate_weight", np.asarray(rate_weight), (3,))
        W = np.tile(np.asarray(rate_weight, float), H)
        D = _rate_matrix(H)
        P[:n_u, :n_u] += D.T @ (D * W[:, None])

    # Consensus terms: fixed Hessian part now, the linear part per iteration.
    maps = []
    for term in consensus:
        _check("consensus.G", term.G, (H, 3, 3))
        M = np.matmul(term.G, S_pose).reshape(3 * H, n_u)  # [3H, n_u]
        base = np.einsum("hij,hj->hi", term.G, seed[:, :3]) + term.c
        MW = M * np.tile(np.asarray(term.weight, float), H)[:, None]
        P[:n_u, :n_u] += M.T @ MW
        MtW = np.zeros((n, 3 * H))
        MtW[:n_u] = MW.T
        maps.append(ConsensusMap(M=M, base=base, weight=np.asarray(term.weight, float), MtW=MtW))

    # Velocity bounds (soft): l - seed <= S_vel delta (+/- s) <= u - seed.
    A_vel = S_vel.reshape(3 * H, n_u)
    v_seed = seed[:, 3:].ravel()
    v_lo = np.tile(np.asarray(velocity_lower, float), H) - v_seed
    v_hi = np.tile(np.asarray(velocity_upper, float), H) - v_seed
    ones = np.ones(3 * H)
    rows_C = [np.hstack([A_vel, _slack_column(groups, 0, -ones)]), np.hstack([A_vel, _slack_column(groups, 0, ones)])]
    rows_l = [np.full(3 * H, -INF), v_lo]
    rows_u = [v_hi, np.full(3 * H, INF)]
    n_rows = 6 * H
    penalties = [velocity_penalty]

    halfplane_rows = []
    for g, hp in enumerate(halfplanes, start=1):
        r = hp.step.shape[0]
        halfplane_rows.append((n_rows, r))
        if r:
            d = hp.normal.shape[1]
            A = np.einsum("ri,rik->rk", hp.normal, S[hp.step, :d, :])
            b = hp.bound - np.einsum("ri,ri->r", hp.normal, seed[hp.step, :d])
            rows_C.append(np.hstack([A, _slack_column(groups, g, np.ones(r))]))
            rows_l.append(b)
            rows_u.append(np.full(r, INF))
            n_rows += r
        penalties.append(hp.penalty)

    for g, pen in enumerate([*penalties, *box_penalties]):
        P[n_u + g, n_u + g] += pen.quadratic
        q[n_u + g] += pen.linear

    return HorizonStructure(
        lin=lin, S=S, seed=seed, SQ=SQ, input_weight=R, P=P, q=q,
        rows_C=rows_C, rows_l=rows_l, rows_u=rows_u, n_rows=n_rows, groups=groups,
        first_box_group=1 + len(halfplanes), consensus_maps=maps, halfplane_rows=halfplane_rows, rate_weight=W,
    )


def complete(
    structure: HorizonStructure,
    reference_state: np.ndarray,
    input_reference: np.ndarray,
    input_lower: np.ndarray,
    input_upper: np.ndarray,
    boxes: list[FrameBox] = (),
    last_input: np.ndarray | None = None,
) -> HorizonQP:
    """The QP of ``structure`` with its references, input bounds and formation boxes;
    ``last_input`` [3], the input applied last, for a structure with a rate term (None: not
    known, and the first change is measured from the seed's first input instead)."""
    st, lin = structure, structure.lin
    H = lin.inputs.shape[0]
    n_u = 3 * H
    if len(boxes) != st.groups - st.first_box_group:
        raise ValueError(f"the structure was built for {st.groups - st.first_box_group} boxes, got {len(boxes)}")
    _check("reference_state", reference_state, (H, 6))
    _check("input_reference", input_reference, (H, 3))
    _check("input_lower", input_lower, (H, 3))
    _check("input_upper", input_upper, (H, 3))
    S, seed = st.S, st.seed
    q = st.q.copy()
    e0 = seed - reference_state
    e0[:, 2] = wrap_angle(e0[:, 2])
    q[:n_u] += st.SQ.T @ e0.ravel()
    q[:n_u] += st.input_weight * (lin.inputs - input_reference).ravel()
    if st.rate_weight is not None:
        D = _rate_matrix(H)
        change = D @ lin.inputs.ravel()
        change[:3] -= lin.inputs[0] if last_input is None else np.asarray(last_input, float)
        q[:n_u] += D.T @ (st.rate_weight * change)

    rows_C, rows_l, rows_u = list(st.rows_C), list(st.rows_l), list(st.rows_u)
    n_rows = st.n_rows
    box_maps = []
    S_pos = S[:, :2, :]
    for g, box in enumerate(boxes, start=st.first_box_group):
        _check("box.centre", box.centre, (H, 2))
        c, s = np.cos(box.yaw), np.sin(box.yaw)
        axes = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], 1)  # [H, 2, 2]: rows = body axes in NED
        A = np.einsum("hai,hik->hak", axes, S_pos).reshape(2 * H, n_u)
        offset = np.einsum("hai,hi->ha", axes, seed[:, :2] - box.centre).ravel()
        hw = np.tile(np.asarray(box.half_width, float), H)
        ones = np.ones(2 * H)
        rows_C += [np.hstack([A, _slack_column(st.groups, g, -ones)]), np.hstack([A, _slack_column(st.groups, g, ones)])]
        rows_l += [np.full(2 * H, -INF), -hw - offset]
        rows_u += [hw - offset, np.full(2 * H, INF)]
        box_maps.append((n_rows, axes, seed[:, :2].copy(), hw))
        n_rows += 4 * H

    l = np.concatenate(rows_l)
    lb = np.concatenate([(np.asarray(input_lower, float) - lin.inputs).ravel(), np.zeros(st.groups)])
    ub = np.concatenate([(np.asarray(input_upper, float) - lin.inputs).ravel(), np.full(st.groups, INF)])
    return HorizonQP(
        lin=lin,
        S=S,
        P=0.5 * (st.P + st.P.T),
        q0=q,
        C=np.vstack(rows_C),
        l=l,
        u=np.concatenate(rows_u),
        lb=lb,
        ub=ub,
        consensus_maps=list(st.consensus_maps),
        n_slack=st.groups,
        box_maps=box_maps,
        halfplane_rows=[(start, count, l[start : start + count].copy()) for start, count in st.halfplane_rows],
    )


def _slack_column(groups: int, index: int, coefficient: np.ndarray) -> np.ndarray:
    col = np.zeros((coefficient.shape[0], groups))
    col[:, index] = coefficient
    return col


def shifted(inputs: np.ndarray, tail: np.ndarray | None = None) -> np.ndarray:
    """The seed input of the next step: the plan shifted by one, ``tail`` (or zero) appended."""
    return advanced(inputs, 1, np.zeros(inputs.shape[1:]) if tail is None else tail)


def advanced(rows: np.ndarray, steps: int, tail: np.ndarray | None = None) -> np.ndarray:
    """``rows`` [n, ...] as they stand ``steps`` samples later: the first ``steps`` dropped and
    ``tail`` (by default the last row, held) appended as often; a new array."""
    steps = min(max(steps, 0), rows.shape[0])
    end = rows[-1] if tail is None else np.broadcast_to(tail, rows.shape[1:])
    out = np.empty_like(rows)
    out[: rows.shape[0] - steps] = rows[steps:]
    out[rows.shape[0] - steps :] = end
    return out


def _check(name: str, arr: np.ndarray, shape: tuple[int, ...]) -> None:
    if np.shape(arr) != shape:
        raise ValueError(f"{name} has shape {np.shape(arr)}, expected {shape}")
