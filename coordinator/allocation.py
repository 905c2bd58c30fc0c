"""Control allocation (19)-(23): the towline tensions that produce the object's force.

    minimize   sum_l |F(l) - F_hat|^2
    subject to tau*(l) = Gamma(l) F(l),  F_min <= F(l) <= F_max,
               theta_min <= theta(l) <= theta_max,  D_H,min <= D_H(l) <= D_H,max,
               and every ASV's tow force within its share of the thrust limits.

Two configurations:
- ``ConstantAllocation``: straight massless lines at the constant offsets, Gamma fixed:
  a QP per horizon step (solved as one block-diagonal QP).
- ``TowlineAllocation``: the side lines are elastic catenaries (6); a side ASV's two
  tensions fix both spans, hence its position by the law of cosines (7), hence the
  angles and Gamma. The free variables are the five tensions; the problem is
  nonlinear and solved by SQP (a QP per iteration on the linearised equality,
  angle and tow-force rows, inside a trust region), started from the last step's
  solution, shifted, which after the first step is one or two iterations. Every call
  of a step starts there, so that within a step the allocation is a function of the
  object's force: started from the call before, an SQP left unconverged went on where
  it stopped, and the negotiation's words moved under an unchanged plan.

The last constraint is not in the paper: without it the allocation happily asks an
ASV for more tow force than it has thrust, and the object MPC then plans on forces
that cannot be delivered (NOTES, "What made the trial pass").

Nor is the towline configuration's floor on the side tensions, ``taut_tension`` (0.1 N,
span 0.7598 m), above D_H,min's 0.011 N. Below about 0.05 N the line is slack: 0.02 N
moves its span by 2 cm, 0.011 N to 0.05 N spans 0.740-0.759 m, while 0.1 N to 12 N spans
0.7598-0.770 m. With the floor at D_H,min and F_hat at the 0.755 m span (0.022 N), inside
that slack band, the allocation let a line go slack from one sample to the next whenever
the force turned, and its ASV's place jumped by 2-4 cm for a few hundredths of a newton:
more than the formation tolerance, and a move no ASV can make within a sample (its next
pose is fixed by its velocity), so the negotiation ran to its cap waiting for it
(harbour 100047: 25 % of the steps; formation error 5.9 cm). The floor keeps each side
line taut, its span within a 1 cm band over all its working tensions, and F_hat at the
knee of the catenary (0.76 m, 0.145 N). A line at the floor is not slack by DNV-RP-H103's
measure (tension below its own weight, 0.009 N), so the allocation never asks for a snap
load. It costs the force box 0.1 N of sway and moment (5.35 -> 5.25). The coupled plant's
runs have a lower floor, ``slack_floor`` (0.0222 N, span 0.755 m, ``cfot.world.allocation_settings``):
there the span is a real line's, and a taut line is a spring of 1210 N/m on the ASV's position
error; the floor still keeps the lines out of the band's lower half (0.740-0.755 m).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import casadi as ca
import numpy as np
from scipy.optimize import linprog

from cfot.optim.qp import QP, SolverError, solve
from cfot.plant.catenary import TENSION_MAX, Catenary
from cfot.plant.compiled import compiled
from cfot.plant.formation import TowGeometry


@dataclass(frozen=True)
class AllocationSettings:
    """Bounds of the allocation (model scale)."""

    tension_max: float = TENSION_MAX  # N, F_max (Table 2, 2e7 N full scale)
    span_min: float = 0.74  # m, D_H,min (74 m full scale)
    span_max: float = 0.77  # m, D_H,max (77 m full scale)
    angle_min: float = np.deg2rad(20.0)  # rad, theta_min
    angle_max: float = np.deg2rad(30.0)  # rad, theta_max
    nominal_span: float = 0.76  # m, the side spans of the preferred (tau* = 0) configuration: at the knee of the catenary, 0.145 N
    taut_tension: float = 0.1  # N, the least tension a side line is given (towline): taut, its span within 1 cm over all its working tensions; 0: down to D_H,min's. The coupled plant's runs give slack_floor instead (cfot.world.allocation_settings)
    slack_floor: float = 0.0222  # N, the least side tension on the coupled plant (towline): span 0.755 m, slack but 5 mm short of the knee, above the slack band's lower half (0.740-0.755 m for 0.011-0.022 N)
    slack_nominal_span: float = 0.755  # m, the preferred side spans where the lines are not kept taut (taut_tension 0): 0.022 N, in the slack band
    tow_limit: tuple[float, float] = (8.5, 8.5)  # N, surge and sway tow force an ASV may be asked for (1.5 N of its 10 N left for its own motion)
    surge_range: tuple[float, float] = (-3.0, 6.0)  # N, the object's surge force range: drag at 0.5 m/s is 2 N, accelerating at 0.02 m/s^2 4 N more
    moment_per_sway: float = 1.0  # m: the force box's moment half-range per N of sway half-range
    envelope_margin: float = 0.95  # the box is shrunk by this factor
    sqp_iterations: int = 10
    trust_region: float = 3.0  # N, largest tension change of one SQP iteration
    equality_weight: float = 1e6  # penalty on |Gamma F - tau*|^2 (keeps every QP feasible)
    lead_on_catenary: bool = False  # towline: ASV 3 placed at its line's span for its tension, not at its fixed offset (the coupled plant's runs: cfot.world.allocation_settings)
    lead_tension_min: float = 0.02  # N: with lead_on_catenary, the tension whose span ASV 3 keeps when its line is given less (a slack line has no span of its own)

    @property
    def preferred_span(self) -> float:
        """The side spans at tau* = 0: ``nominal_span`` with the lines kept taut, else ``slack_nominal_span``."""
        return self.nominal_span if self.taut_tension > 0 else self.slack_nominal_span


@dataclass
class Allocation:
    """Tensions and geometry over a horizon (H steps, M lines, N ASVs)."""

    tension: np.ndarray  # [H, M]
    offsets: np.ndarray  # [H, N, 2] ASV positions in the object frame
    tow: np.ndarray  # [H, N, 2] tow forces in the object frame
    span: np.ndarray  # [H, M]
    angle: np.ndarray  # [H, M]
    force: np.ndarray  # [H, 3] Gamma F, what the object receives
    residual: float  # max |Gamma F - tau*|


class Allocator(Protocol):
    """Turns the force the object needs into towline tensions and a formation (ConstantAllocation, TowlineAllocation)."""

    horizon: int

    def allocate(self, tau: np.ndarray) -> Allocation:
        """The tensions and geometry that deliver ``tau`` [H, 3] (as nearly as the bounds let them) over the horizon."""
        ...

    def shift(self) -> None:
        """Carry what the allocation keeps (its geometry, its warm start) to the next step."""
        ...

    def envelope(self) -> tuple[np.ndarray, np.ndarray]:
        """The box [lower, upper] of object forces [3] the allocation can deliver, for the object's MPC."""
        ...


class ConstantAllocation:
    """Straight massless lines at the constant configuration (a QP)."""

    def __init__(self, geometry: TowGeometry, catenary: Catenary, settings: AllocationSettings, horizon: int) -> None:
        self.geometry = geometry
        self.settings = settings
        self.horizon = horizon
        self.offsets = geometry.constant_offsets()
        self.gamma = geometry.gamma(self.offsets)
        e, span = geometry.lines(self.offsets)
        self.span = span
        self.angle = geometry.angles(self.offsets)
        # Preferred tensions: the side lines as taut as the catenary is at these spans,
        # so that the coupled plant starts in equilibrium; no lead-line pull at rest.
        f_hat = np.asarray(catenary.tension(span), float)
        f_hat[4] = 0.0
        self.f_hat = f_hat
        M = geometry.n_lines
        # Tow-force rows: for ASV i, sum_j F_j e_j over its lines.
        tow_rows = np.zeros((2 * geometry.n_asv, M))
        for j, i in enumerate(geometry.line_asv):
            tow_rows[2 * i : 2 * i + 2, j] = e[j]
        self.tow_rows = tow_rows
        lim = np.tile(settings.tow_limit, geometry.n_asv)
        self.lower = np.zeros(M)
        self.upper = np.full(M, settings.tension_max)
        H = horizon
        self._P = np.eye(M * H)
        self._q = -np.tile(f_hat, H)
        C_eq = np.kron(np.eye(H), self.gamma)
        C_tow = np.kron(np.eye(H), tow_rows)
        self._C = np.vstack([C_eq, C_tow])
        self._tow_l = np.tile(-lim, H)
        self._tow_u = np.tile(lim, H)
        self._warm = None

    def allocate(self, tau: np.ndarray) -> Allocation:
        tau = np.asarray(tau, float)
        H, M = tau.shape[0], self.geometry.n_lines
        if H != self.horizon:
            raise ValueError(f"tau has {H} steps, the allocation was built for {self.horizon}")
        rhs = tau.ravel()
        qp = QP(
            self._P,
            self._q,
            self._C,
            np.concatenate([rhs, self._tow_l]),
            np.concatenate([rhs, self._tow_u]),
            np.tile(self.lower, H),
            np.tile(self.upper, H),
        )
        try:
            sol = solve(qp, warm=self._warm)
        except SolverError as err:
            raise SolverError(f"constant allocation infeasible for tau* in [{tau.min():.2f}, {tau.max():.2f}]: {err}", qp, err.status) from err
        self._warm = sol
        F = sol.x.reshape(H, M)
        force = F @ self.gamma.T
        return Allocation(
            tension=F,
            offsets=np.broadcast_to(self.offsets, (H, 3, 2)).copy(),
            tow=np.einsum("rm,hm->hr", self.tow_rows, F).reshape(H, 3, 2),
            span=np.broadcast_to(self.span, (H, M)).copy(),
            angle=np.broadcast_to(self.angle, (H, M)).copy(),
            force=force,
            residual=float(np.abs(force - tau).max()),
        )

    def shift(self) -> None:
        """Nothing to carry to the next step: the geometry is fixed (the QP warm start stays)."""

    def envelope(self) -> tuple[np.ndarray, np.ndarray]:
        """The object's force limits: a box inside {Gamma F} that the allocation can always meet."""
        s = self.settings
        return force_envelope(self.gamma, self.lower, self.upper, self.tow_rows, np.tile(s.tow_limit, 3), s.surge_range, s.moment_per_sway, s.envelope_margin)


def force_envelope(
    gamma: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    tow_rows: np.ndarray,
    tow_limit: np.ndarray,
    surge: tuple[float, float],
    moment_per_sway: float,
    margin: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The object's force box: surge in ``surge``, sway +-s, moment +-k s, with s largest.

    Every one of the box's eight vertices must be produced by some feasible tension
    vector: one LP in the eight vertex tensions and s together (exact for a linear
    Gamma, whose reachable set is convex, so the whole box is then reachable). The
    box is finally shrunk by ``margin``. Raises ValueError when even s = 0 does not fit.
    """
    M = gamma.shape[1]
    n = 8 * M + 1  # eight tension vectors, then s
    A_eq, b_eq, A_ub, b_ub = [], [], [], []
    for v, (bu, bs, bm) in enumerate(np.ndindex(2, 2, 2)):
        cols = slice(v * M, (v + 1) * M)
        target_u = surge[1] if bu else surge[0]
        for axis, coefficient in ((0, 0.0), (1, 1.0 if bs else -1.0), (2, (1.0 if bm else -1.0) * moment_per_sway)):
            row = np.zeros(n)
            row[cols] = gamma[axis]
            row[-1] = -coefficient
            A_eq.append(row)
            b_eq.append(target_u if axis == 0 else 0.0)
        for sign in (1.0, -1.0):
            for r in range(tow_rows.shape[0]):
                row = np.zeros(n)
                row[cols] = sign * tow_rows[r]
                A_ub.append(row)
                b_ub.append(tow_limit[r])
    c = np.zeros(n)
    c[-1] = -1.0
    bounds = [(lo, hi) for lo, hi in zip(lower, upper)] * 8 + [(0.0, None)]
    res = linprog(c, A_ub=np.array(A_ub), b_ub=b_ub, A_eq=np.array(A_eq), b_eq=b_eq, bounds=bounds, method="highs")
    if res.status != 0:
        raise ValueError(f"the towlines cannot deliver the surge range {surge} N with these limits ({res.message})")
    s = float(res.x[-1])
    lo = np.array([surge[0], -s, -moment_per_sway * s]) * margin
    hi = np.array([surge[1], s, moment_per_sway * s]) * margin
    return lo, hi


class TowlineAllocation:
    """Elastic catenary side lines: time-varying configuration, solved by SQP."""

    def __init__(self, geometry: TowGeometry, catenary: Catenary, settings: AllocationSettings, horizon: int) -> None:
        self.geometry = geometry
        self.catenary = catenary
        self.settings = settings
        self.horizon = horizon
        s = settings
        t_lo = max(float(catenary.tension(s.span_min)), s.taut_tension)
        t_hi = min(float(catenary.tension(s.span_max)), s.tension_max)
        M = geometry.n_lines
        self.lower = np.array([t_lo] * 4 + [0.0])
        self.upper = np.array([t_hi] * 4 + [s.tension_max])
        t_nom = max(float(catenary.tension(s.preferred_span)), t_lo)
        self.f_hat = np.array([t_nom] * 4 + [0.0])
        lead = (geometry.lead_line(catenary), s.lead_tension_min) if s.lead_on_catenary else None
        self._terms = compiled(_towline_terms(geometry, catenary, lead).map(horizon))
        self._F = np.tile(self.f_hat, (horizon, 1))
        self._start = self._F.copy()  # where every SQP of the step starts: the last step's solution, shifted
        self._warm = None
        self.M = M

    def terms(self, F: np.ndarray) -> dict[str, np.ndarray]:
        """Geometry and its Jacobians at tensions F [H, 5] (see ``_towline_terms``)."""
        out = self._terms(F.T)
        H = F.shape[0]
        names = ("force", "J_force", "angle", "J_angle", "tow", "J_tow", "span", "offsets")
        shapes = ((3,), (3, 5), (4,), (4, 5), (6,), (6, 5), (5,), (6,))
        result = {}
        for name, value, shape in zip(names, out, shapes):
            arr = np.asarray(value)  # stacked horizontally: [rows, H * cols]
            rows = shape[0]
            cols = shape[1] if len(shape) == 2 else 1
            result[name] = arr.reshape(rows, H, cols).transpose(1, 0, 2).reshape((H,) + shape)
        return result

    def allocate(self, tau: np.ndarray) -> Allocation:
        tau = np.asarray(tau, float)
        H, M = tau.shape[0], self.M
        if H != self.horizon:
            raise ValueError(f"tau has {H} steps, the allocation was built for {self.horizon}")
        s = self.settings
        F = self._start.copy()
        lim = np.tile(s.tow_limit, 3)
        mu = s.equality_weight
        for _ in range(s.sqp_iterations):
            t = self.terms(F)
            # QP in dF (block diagonal over the horizon):
            #   min 1/2 |F + dF - F_hat|^2  s.t.  force + J dF = tau, linearised angle and tow rows,
            # inside a trust region; where that is infeasible, the equality becomes a penalty
            # mu/2 |force + J dF - tau|^2 (every QP then has a solution).
            J = t["J_force"]  # [H, 3, 5]
            r = tau - t["force"]  # [H, 3]
            C_rows = np.vstack([_block_diag(t["J_angle"]), _block_diag(t["J_tow"])])
            l = np.concatenate([(s.angle_min - t["angle"]).ravel(), (-lim[None] - t["tow"]).ravel()])
            u = np.concatenate([(s.angle_max - t["angle"]).ravel(), (lim[None] - t["tow"]).ravel()])
            # A linearised angle or tow row may not fit the trust region: relax it there.
            l = np.minimum(l, 0.0)
            u = np.maximum(u, 0.0)
            lb = np.maximum(self.lower[None] - F, -s.trust_region).ravel()
            ub = np.minimum(self.upper[None] - F, s.trust_region).ravel()
            q0 = (F - self.f_hat).ravel()
            J_all = _block_diag(J)
            try:
                sol = solve(
                    QP(np.eye(H * M), q0, np.vstack([J_all, C_rows]), np.concatenate([r.ravel(), l]), np.concatenate([r.ravel(), u]), lb, ub),
                    warm=self._warm,
                )
                self._warm = sol
            except SolverError:
                self._warm = None
                P = _block_diag(np.eye(M)[None] + mu * np.einsum("hai,haj->hij", J, J))
                q = q0 - mu * np.einsum("hai,ha->hi", J, r).ravel()
                try:
                    sol = solve(QP(P, q, C_rows, l, u, lb, ub))
                except SolverError:
                    sol = solve(QP(P, q, np.zeros((0, H * M)), np.zeros(0), np.zeros(0), lb, ub))
            dF = sol.x.reshape(H, M)
            F = np.clip(F + dF, self.lower, self.upper)
            if np.abs(dF).max() < 1e-7:
                break
        self._F = F
        t = self.terms(F)
        offsets = t["offsets"].reshape(H, 3, 2)
        angle = np.concatenate([t["angle"], np.zeros((H, 1))], axis=1)
        return Allocation(
            tension=F,
            offsets=offsets,
            tow=t["tow"].reshape(H, 3, 2),
            span=t["span"],
            angle=angle,
            force=t["force"],
            residual=float(np.abs(t["force"] - tau).max()),
        )

    def shift(self) -> None:
        """Start the next step from this step's solution shifted by one sample."""
        self._F = np.vstack([self._F[1:], self._F[-1:]])
        self._start = self._F.copy()

    def envelope(self) -> tuple[np.ndarray, np.ndarray]:
        """Force limits from the nominal geometry's linearisation, with the side tension range.

        The towline configuration's reach is not convex; this box is checked against
        the nonlinear allocation in the tests (every vertex met to 1e-6 N).
        """
        t = self.terms(np.tile(self.f_hat, (self.horizon, 1)))
        # Gamma at the nominal geometry (the ASVs where the lines have the nominal span).
        geometry = self.geometry
        offsets = t["offsets"][0].reshape(3, 2)
        gamma = geometry.gamma(offsets)
        e, _ = geometry.lines(offsets)
        tow_rows = np.zeros((6, self.M))
        for j, i in enumerate(geometry.line_asv):
            tow_rows[2 * i : 2 * i + 2, j] = e[j]
        s = self.settings
        return force_envelope(gamma, self.lower, self.upper, tow_rows, np.tile(s.tow_limit, 3), s.surge_range, s.moment_per_sway, s.envelope_margin)


def _block_diag(blocks: np.ndarray) -> np.ndarray:
    H, r, c = blocks.shape
    out = np.zeros((H * r, H * c))
    for h in range(H):
        out[h * r : (h + 1) * r, h * c : (h + 1) * c] = blocks[h]
    return out


def lead_offset_on_line(geometry: TowGeometry, catenary: Catenary, tension: float) -> np.ndarray:
    """ASV 3's place in the object frame when its line (``TowGeometry.lead_line``) holds ``tension`` N."""
    return np.array([geometry.bow[0] + float(geometry.lead_line(catenary).span(tension)), 0.0])


def _towline_terms(geometry: TowGeometry, catenary: Catenary, lead: tuple[Catenary, float] | None = None) -> ca.Function:
    """CasADi: tensions F[5] -> Gamma F, angles, tow forces, spans, offsets, with Jacobians.

    ``lead``: (ASV 3's line, the least tension whose span it keeps): ASV 3 is placed ahead of
    the bow at its line's span for max(F[4], that tension); None: at its fixed offset.
    """
    F = ca.SX.sym("F", 5)
    w, L, EA = catenary.weight_per_length, catenary.length, catenary.axial_stiffness

    def span(T):
        return (2 * T / w) * ca.asinh(w * L / (2 * T)) + T * L / EA

    xt = geometry.tie_x
    yb = geometry.object_width / 2
    angles, tows, spans, offsets = [], [], [], []
    total = ca.SX.zeros(3)
    for side, (jf, ja) in ((1.0, (0, 1)), (-1.0, (2, 3))):
        df, da = span(F[jf]), span(F[ja])
        x = (da**2 - df**2) / (4 * xt)
        h = ca.sqrt(ca.fmax(df**2 - (x - xt) ** 2, 1e-12))
        pos = ca.vertcat(x, side * (yb + h))
        offsets.append(pos)
        tow = ca.SX.zeros(2)
        for j, tie_x in ((jf, xt), (ja, -xt)):
            tie = ca.vertcat(tie_x, side * yb)
            d = pos - tie
            dn = ca.sqrt(ca.dot(d, d))
            e = d / dn
            force = F[j] * e
            total += ca.vertcat(force[0], force[1], tie[0] * force[1] - tie[1] * force[0])
            tow += force
            angles.append(ca.atan2(ca.fabs(e[1]), ca.fabs(e[0])))
        spans += [df, da]
        tows.append(tow)
    if lead is None:
        fixed = geometry.lead_offset()
        offsets.append(ca.DM(fixed))
        spans.append(ca.DM(fixed[0] - geometry.bow[0]))
    else:
        line, floor = lead
        t_lead = ca.fmax(F[4], floor)
        d_lead = (2 * t_lead / line.weight_per_length) * ca.asinh(line.weight_per_length * line.length / (2 * t_lead)) + t_lead * line.length / line.axial_stiffness
        offsets.append(ca.vertcat(geometry.bow[0] + d_lead, 0.0))
        spans.append(d_lead)
    total += ca.vertcat(F[4], 0, 0)
    tows.append(ca.vertcat(F[4], 0))
    force = total
    angle = ca.vertcat(*angles)
    tow = ca.vertcat(*tows)
    return ca.Function(
        "towline_terms",
        [F],
        [force, ca.jacobian(force, F), angle, ca.jacobian(angle, F), tow, ca.jacobian(tow, F), ca.vertcat(*spans), ca.vertcat(*offsets)],
    )
