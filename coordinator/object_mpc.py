"""The object's MPC (12)-(17): the object as a virtual vessel, driven by tau*.

The object tracks its reference w*(k+l), indexed by time but held back when the object
falls behind (``ReferenceClock``), with the force penalised relative to the
feed-forward M nu_dot + C(nu) nu + D(nu) nu along the reference; tau* lies in a box
inside what the towlines can deliver (``cfot.coordinator.allocation.force_envelope``), not
in Table 2's [15, 15, 2] (NOTES). (16)-(17) are half-planes around the obstacles.
In the negotiation the QP carries, per ASV, the consensus term
rho/2 |eta_i + u_i - h_i(eta*)|^2 with the formation map h_i linearised in yaw.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from cfot.optim.admm import AdmmSettings
from cfot.optim.avoidance import Clearances, ObstacleForecast
from cfot.optim.disturbance import DisturbanceEstimate, DisturbanceSettings, disturbed
from cfot.optim.mpc import ConsensusTerm, HalfPlanes, HorizonQP, Plan, SlackPenalty, build_horizon_qp
from cfot.optim.velocity_filter import FilteredInput, VelocityRows, checked_easing, easing_rows, filter_velocity
from cfot.plant.discrete import DiscreteModel, Linearisation, tracking_gains
from cfot.plant.kinds import applies_on, check_plant_choice
from cfot.plant.reference import Reference
from cfot.plant.vessel import ASV_LIMITS, OBJECT_LIMITS, VesselLimits


@dataclass(frozen=True)
class ObjectSettings:
    """Weights of the object's MPC (model scale)."""

    horizon: int = 10  # H_p, Table 2
    pose_scale: tuple[float, float, float] = (0.05, 0.05, 0.1)  # m, m, rad: Bryson scales, weight 1/scale^2
    velocity_scale: tuple[float, float, float] = (0.1, 0.02, 0.02)  # m/s, m/s, rad/s: sideslip and yaw rate held tight
    input_scale: float = 1.0  # input weight = input_scale / (force range / 2)^2, relative to feed-forward
    lead: int = 3  # steps the reference may run ahead of the point nearest the object
    obstacle_reach: float = 25.0  # m: static discs' half-planes only where the prediction comes this close
    moving_reach: float = 6.0  # m: a moving vessel's only this close (its rule "never ahead of its bow" holds across its whole track: from afar it herded the object off a planned passage)
    bow_time: float = 12.0  # s: the rule holds ahead of a vessel's bow only as far as it sails in this time (within moving_reach; PassageSettings.bow_time)
    clearance_margin: float = 0.15  # m added to the object's safety distance in the plan, for the linearisation's error (its ASVs' formation points get theirs: asv_clearances)
    velocity_margin: float = 0.01  # m/s kept inside the ASVs' sway limits at their formation points
    sideslip_limit: float = 0.05  # m/s of sway the object may plan (ObjectController._sideslip_rows)
    turn_margin: float = 1.0  # an inside ASV's surge u - r o_y kept >= turn_margin |r o_y| (ObjectController._formation_velocity_rows)
    turn_margin_plants: str = "coupled"  # on which plants it applies (0 on the others): one of cfot.plant.kinds.PLANT_CHOICES
    slack: SlackPenalty = field(default_factory=SlackPenalty)
    # Table 2's velocity box: its slack a hundred times dearer than a clearance's, so that a plan
    # breaks it only where nothing else gives (its rows' multipliers stay under 1e6 here).
    velocity_slack: SlackPenalty = field(default_factory=lambda: SlackPenalty(1e6, 1e6))
    sideslip_slack: SlackPenalty = field(default_factory=SlackPenalty)  # the sideslip limit's rows

    def __post_init__(self) -> None:
        if not (math.isfinite(self.turn_margin) and self.turn_margin >= 0.0):
            raise ValueError(f"object.turn_margin must be a finite number >= 0, got {self.turn_margin!r}")
        check_plant_choice("object.turn_margin_plants", self.turn_margin_plants)
        if not self.bow_time > 0.0:
            raise ValueError(f"object.bow_time must be positive (s), got {self.bow_time!r}")

    def clearances(self) -> Clearances:
        """How the object's plan keeps the object itself off the obstacles."""
        return Clearances(self.clearance_margin, self.obstacle_reach, self.moving_reach, self.bow_time)

    def weights(self) -> np.ndarray:
        """The tracking weight of the state [north, east, yaw, u, v, r]."""
        return 1.0 / np.asarray(self.pose_scale + self.velocity_scale, float) ** 2

    def on_plant(self, plant: str) -> "ObjectSettings":
        """These settings as a run on ``plant`` ("ideal" or "coupled") uses them: ``turn_margin`` 0
        where ``turn_margin_plants`` does not name it.

        The margin covers the object's yaw rate differing from its model's. On the ideal
        plant it does not (the object receives the allocated force, and its plant is the
        controllers' model), so there the margin only costs room: harbour 100108 (a hairpin
        turn beside a disc, towline configuration) stalled at rest against the disc's rows,
        unable (as far as its geometry shows) to turn without first making way towards it,
        where without the margin it reached the goal."""
        if applies_on(self.turn_margin_plants, plant):
            return self
        return dataclasses.replace(self, turn_margin=0.0)


class ReferenceClock:
    """Which reference sample the object should be at: time, held back when it lags.

    p(k) = min(p(k-1) + 1, nearest(P*(k)) + lead): on the reference this is the time
    index; when the object is held up (giving way), the reference waits for it.
    """

    def __init__(self, reference: Reference, lead: int) -> None:
        self.reference = reference
        self.lead = lead
        self.index = 0

    def resume(self, position: np.ndarray, time_index: int) -> int:
        """Where a coordinator that starts (again) in the middle of a run picks the reference up:
        at the time's sample, or held back to where the object is if it lags (as ``advance``)."""
        time_index = min(max(time_index, 0), len(self.reference.t) - 1)
        nearest = self.reference.closest_index(position, around=time_index, span=len(self.reference.t))
        self.index = min(time_index, nearest + self.lead)
        return self.index

    def advance(self, position: np.ndarray, first: bool = False) -> int:
        if not first:
            nearest = self.reference.closest_index(position, around=self.index, span=50)
            self.index = min(self.index + 1, nearest + self.lead, len(self.reference.t) - 1)
        return self.index


def formation_velocity_normals(offsets: np.ndarray, turn_margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normals [..., 3] on the object's body velocity [u, v, r] for ASVs at body offsets [..., 2]:
    the surge u - r o_y, the same with the turn's margin u - (1 + turn_margin) r o_y (the row
    its lower bound is held on), and the sway v + r o_x."""
    ox, oy = offsets[..., 0], offsets[..., 1]
    one, zero = np.ones_like(ox), np.zeros_like(ox)
    surge = np.stack([one, zero, -oy], axis=-1)
    inside = np.stack([one, zero, -(1.0 + turn_margin) * oy], axis=-1)
    sway = np.stack([zero, one, ox], axis=-1)
    return surge, inside, sway


def formation_poses(poses: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """h_i: the ASV poses [N, H, 3] at body offsets [H, N, 2] of object poses [H, 3]."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    ox, oy = offsets[..., 0].T, offsets[..., 1].T  # [N, H]
    north = poses[None, :, 0] + c * ox - s * oy
    east = poses[None, :, 1] + s * ox + c * oy
    yaw = np.broadcast_to(poses[None, :, 2], north.shape)
    return np.stack([north, east, yaw], axis=-1)


def formation_linearisation(yaw: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """h_i(eta) ~ G eta + c around yaw [H] for one ASV's offsets [H, 2]."""
    H = yaw.shape[0]
    c, s = np.cos(yaw), np.sin(yaw)
    ox, oy = offset[:, 0], offset[:, 1]
    d_north = -s * ox - c * oy
    d_east = c * ox - s * oy
    G = np.zeros((H, 3, 3))
    G[:, 0, 0] = G[:, 1, 1] = G[:, 2, 2] = 1.0
    G[:, 0, 2] = d_north
    G[:, 1, 2] = d_east
    const = np.zeros((H, 3))
    const[:, 0] = c * ox - s * oy - d_north * yaw
    const[:, 1] = s * ox + c * oy - d_east * yaw
    return G, const


class ObjectController:
    """The object's MPC, built each step and re-solved each ADMM iteration."""

    def __init__(
        self,
        model: DiscreteModel,
        force_lower: np.ndarray,
        force_upper: np.ndarray,
        settings: ObjectSettings = ObjectSettings(),
        admm: AdmmSettings = AdmmSettings(),
        limits: VesselLimits = OBJECT_LIMITS,
        asv_limits: VesselLimits = ASV_LIMITS,
        disturbance: DisturbanceSettings = DisturbanceSettings(),
        stop_easing: float = 0.0,
        asv_clearances: Clearances | None = None,
    ) -> None:
        self.asv_limits = asv_limits
        # The ASVs' own rows (AsvSettings.clearances), for their formation points; by default the object's margin and reaches.
        self.asv_clearances = asv_clearances or settings.clearances()
        self.stop_easing = checked_easing(stop_easing)  # the filter's easing of a stop (cfot.optim.velocity_filter.easing_rows; 0: none)
        self.asv_safety = asv_limits.safety_distance
        self.model = model
        self.settings = settings
        self.limits = limits
        self.force_lower = np.asarray(force_lower, float)
        self.force_upper = np.asarray(force_upper, float)
        self.Q = settings.weights()
        half_range = 0.5 * (self.force_upper - self.force_lower)
        self.R = settings.input_scale / half_range**2
        self.rho = np.asarray(admm.rho, float)
        self._qp: HorizonQP | None = None
        self.lin: Linearisation | None = None
        # The current on the object (and the lines' errors on the coupled plant), from each sample's prediction error.
        self.disturbance = DisturbanceEstimate(model.hull, disturbance)
        self._drift_now: np.ndarray | None = None  # [6] the disturbance estimate's change of the state over this sample
        self._formation_rows: VelocityRows | None = None  # the ASVs' formation points one sample on, in their box
        self._surges = np.array([[1.0, 0.0, 0.0]])  # the object's surge and the formation points' (with the turn's margin) whose stop is eased
        model.prepare(settings.horizon, tracking=False)  # its compiled call, now rather than in the first step

    @property
    def horizon(self) -> int:
        return self.settings.horizon

    def feed_forward(self, velocity: np.ndarray, acceleration: np.ndarray, states: np.ndarray | None = None) -> np.ndarray:
        """tau_ff(l), l = 0..H-1, from reference body velocities and accelerations [H+1, 3].

        With the reference's states [H+1, 6] and a disturbance estimate, less the estimate's force
        along them: the steady input with the disturbance (the offset-free target).
        """
        nu_mid = 0.5 * (velocity[:-1] + velocity[1:])
        nu_dot = 0.5 * (acceleration[:-1] + acceleration[1:])
        tau = self.model.hull.steady_force(nu_mid, nu_dot)
        if states is not None and self.disturbance.active:
            tau = tau - self.disturbance.force(np.asarray(states, float)[:-1])
        return np.clip(tau, self.force_lower, self.force_upper)

    def linearise(self, state: np.ndarray, seed_inputs: np.ndarray) -> Linearisation:
        """The seed rollout of this step from ``state`` (the opening plan) and its linearisation,
        moved by the disturbance estimate (the affine term of the prediction, ``disturbance.disturbed``)."""
        lin = self.model.linearise(np.asarray(state, float), seed_inputs)
        self._drift_now = None
        if self.disturbance.active and lin.usable():
            gains = tracking_gains(lin, self.Q, self.R)
            increments = self.disturbance.increments(lin.states[:-1], lin.B)
            lin = disturbed(lin, increments, gains)
            self._drift_now = increments[0]
        return lin

    def filtered(self, state: np.ndarray, force: np.ndarray) -> FilteredInput:
        """The first force of a plan changed as little as possible so that the object's velocity
        one sample on, on the nonlinear model (and the disturbance estimate), stays in Table 2's
        box (``cfot.optim.velocity_filter``): the plan bounds its linearised prediction only,
        and a plan that stops the object at u = 0 put it at u = -0.0006 m/s in the plant.

        Once :meth:`prepare` has placed the ASVs, the velocities of their formation points
        one sample on, nu_i = [u - r o_y, v + r o_x], are held in the ASVs' surge and sway
        limits too (the rows of :meth:`_formation_velocity_rows`, the turn's margin included,
        without ``velocity_margin``): an object that comes to rest while it still turns takes
        the ASV on the inside of the turn astern with it. Measured on Rotterdam's coupled
        plant in a current from the east: the object arrived at u = 0.0013 m/s turning at
        -0.0028 rad/s, and ASV 2, 0.62 m to port, at -0.0005 m/s.

        With ``stop_easing`` (the coupled plant's, ``RunSettings.stop_easing_on``) the
        object's surge and those formation points' surges are kept one sample on at least
        that fraction of what they are now: a stop eases geometrically rather than ending
        within a sample.
        """
        rows = self._formation_rows
        if self.stop_easing > 0.0:
            eased = easing_rows(self._surges, np.asarray(state, float)[3:], self.stop_easing)
            rows = eased if rows is None else rows + eased
        return filter_velocity(
            self.model, state, force, self.force_lower, self.force_upper,
            self.limits.velocity_min, self.limits.velocity_max, drift=self._drift_now, rows=rows,
        )

    def _formation_velocity_bounds(self, surge: np.ndarray, inside: np.ndarray, sway: np.ndarray) -> VelocityRows:
        """The rows of :meth:`_formation_velocity_rows` for the ASVs' normals [N, 3] (``formation_velocity_normals``),
        on the object's velocity one sample on, in Table 2's limits (without ``velocity_margin``)."""
        lo = np.asarray(self.asv_limits.velocity_min, float)
        hi = np.asarray(self.asv_limits.velocity_max, float)
        n = len(surge)
        return VelocityRows(
            np.vstack([inside, surge, sway]),
            np.concatenate([np.full(n, lo[0]), np.full(n, -np.inf), np.full(n, lo[1])]),
            np.concatenate([np.full(n, np.inf), np.full(n, hi[0]), np.full(n, hi[1])]),
        )

    def observe(self, state: np.ndarray) -> None:
        """The object's measured state: the disturbance estimate learns from the last sample's prediction error."""
        self.disturbance.update(state)

    def applied(self, state: np.ndarray, force: np.ndarray) -> None:
        """The force the lines were allocated to give the object at ``state`` this sample (body frame)."""
        _, _, B = self.model.jacobians(state, force)
        self.disturbance.remember(self.model.step(state, force), B, state)

    def prepare(
        self,
        lin: Linearisation,
        reference_state: np.ndarray,
        input_reference: np.ndarray,
        offsets: np.ndarray,
        obstacles: ObstacleForecast,
        predicted_xy: np.ndarray | None = None,
    ) -> None:
        """Build this step's QP about ``lin`` (from :meth:`linearise`). ``offsets`` [H, N, 2] place the ASVs for h_i."""
        normals = formation_velocity_normals(np.asarray(offsets[0], float), self.settings.turn_margin)
        self._formation_rows = self._formation_velocity_bounds(*normals)
        self._surges = np.vstack([[1.0, 0.0, 0.0], normals[1]])  # the object's and the inside rows' surges
        H, s, lim = self.horizon, self.settings, self.limits
        asv_safety = self.asv_safety
        xy = lin.states[1:, :2] if predicted_xy is None else predicted_xy
        yaw = lin.states[1:, 2]
        halfplanes = list(s.clearances().rows(xy, obstacles, lim.safety_distance, s.slack))
        # The formation points too, with the rows each ASV makes for itself: rows on the pose through h_i(eta) ~ G eta + c.
        formation_rows = []
        for i in range(offsets.shape[1]):
            G, c = formation_linearisation(yaw, offsets[:, i])
            point = formation_poses(np.column_stack([xy, yaw]), offsets[:, i : i + 1])[0, :, :2]
            for hp in self.asv_clearances.rows(point, obstacles, asv_safety, s.slack):
                if hp.step.shape[0]:
                    Gs = G[hp.step, :2, :]  # [r, 2, 3]
                    normal = np.einsum("ri,rij->rj", hp.normal, Gs)
                    bound = hp.bound - np.einsum("ri,ri->r", hp.normal, c[hp.step, :2])
                    formation_rows.append(HalfPlanes(hp.step, normal, bound))
        halfplanes.append(HalfPlanes.join(formation_rows, s.slack))
        halfplanes.append(self._formation_velocity_rows(offsets))
        halfplanes.append(self._sideslip_rows())
        consensus = []
        for i in range(offsets.shape[1]):
            G, c = formation_linearisation(yaw, offsets[:, i])
            consensus.append(ConsensusTerm(G, c, self.rho))
        warm = self._qp.warm if self._qp is not None else None
        self._qp = build_horizon_qp(
            lin,
            reference_state=reference_state,
            tracking_weight=self.Q,
            input_reference=input_reference,
            input_weight=self.R,
            input_lower=np.broadcast_to(self.force_lower, (H, 3)),
            input_upper=np.broadcast_to(self.force_upper, (H, 3)),
            # Table 2's box, at its own price; the sway is held tighter, softly, by _sideslip_rows.
            velocity_lower=np.asarray(lim.velocity_min, float),
            velocity_upper=np.asarray(lim.velocity_max, float),
            velocity_penalty=s.velocity_slack,
            consensus=consensus,
            halfplanes=halfplanes,
        )
        self._qp.warm = warm
        self.lin = lin

    def _sideslip_rows(self) -> HalfPlanes:
        """The object's planned sway held to ``sideslip_limit``, with the obstacles' slack.

        A hull that sideslips at v while it makes way at u feels the Munk moment
        (m22 - m11) u v, which turns it further across its course: for the object
        (m22 - m11 = 64 kg) at 0.6 m/s and 0.05 m/s of sway it is 1.9 N m, all of the
        2 N m of yaw moment its ASVs may give it (Table 2). Planned past that, the object
        was carried round broadside in a sharp corner (harbour 100043: sway 0.6 m/s,
        heading 1.1 rad off the path) and the negotiation ran at its cap. It is a
        planning choice, not a bound of Table 2: where it and a clearance cannot both be
        met, it gives way as the clearances' rows do, not at the velocity box's price.
        """
        H, limit = self.horizon, self.settings.sideslip_limit
        sway = np.zeros((H, 6))
        sway[:, 4] = 1.0
        return HalfPlanes(np.tile(np.arange(H), 2), np.vstack([sway, -sway]), np.full(2 * H, -limit), self.settings.sideslip_slack)

    def _formation_velocity_rows(self, offsets: np.ndarray) -> HalfPlanes:
        """Keep the ASVs' formation points within the ASVs' surge and sway limits.

        An ASV at body offset o moves with nu_i = [u - r o_y, v + r o_x, r]: when the
        object turns slowly, an ASV abeam on the inside of the turn would have to go
        astern, which it cannot (u_min = 0, Table 2); one on the outside of a turn made at
        speed would have to go faster than it can (u_max = 0.7 m/s: harbour 100207, the
        object catching up with its reference at 0.7 m/s round a corner, ASV 2 held at its
        bound, the formation 2.7 cm off and the negotiation at its cap for 25 steps). Rows
        on the object's state: u - r o_y within [u_min, u_max - ``velocity_margin``], and
        v + r o_x within the sway limits less ``velocity_margin``, all at the velocity box's
        price. The lower surge row has no fixed margin: with u_min = 0 a margin would forbid the transport to
        stop (it crept on at the margin's speed past every point where its reference
        waited, and stopped dead when the reference went on without it). It has one in
        proportion to the turn, u - (1 + ``turn_margin``) r o_y >= u_min, which vanishes
        with r: the object stops turning before it stops, so that an error in its yaw rate
        of up to ``turn_margin`` times the planned one leaves the inside ASV ahead (on the
        outside ASV the row is implied by u >= 0). Without it, Rotterdam's coupled plant in
        a current from the east or west planned the inside ASV's row at zero as the object
        came to rest still turning at 0.002 rad/s; the lines turned it 30 % faster than its
        model (0.0025 against 0.0019 rad/s), and that ASV arrived at -0.0005 m/s. At
        ``turn_margin`` 0.5 it arrived at -0.0001 m/s, at 1.0 ahead. The ASVs' own velocity
        filter holds u >= 0 in the plant, and the object's filter holds these rows (without
        ``velocity_margin``) one sample on.
        """
        H = self.horizon
        lo = np.asarray(self.asv_limits.velocity_min)
        hi = np.asarray(self.asv_limits.velocity_max)
        margin = self.settings.velocity_margin
        steps, normals, bounds = [], [], []
        on_state = lambda n: np.concatenate([np.zeros((H, 3)), n], axis=1)  # noqa: E731  [H, 3] on nu -> [H, 6] on the state
        for i in range(offsets.shape[1]):
            surge, inside, sway = map(on_state, formation_velocity_normals(offsets[:, i], self.settings.turn_margin))
            for normal, bound in ((inside, lo[0]), (-surge, -hi[0] + margin), (sway, lo[1] + margin), (-sway, -hi[1] + margin)):
                steps.append(np.arange(H))
                normals.append(normal)
                bounds.append(np.full(H, bound))
        return HalfPlanes(np.concatenate(steps), np.vstack(normals), np.concatenate(bounds), self.settings.velocity_slack)

    def set_penalty(self, index: int, scale: float) -> None:
        """ASV ``index``'s consensus term with rho times ``scale`` (residual balancing), from the next solve on."""
        assert self._qp is not None, "prepare() first"
        self._qp.set_consensus_weight(index, self.rho * scale)

    def solve(self, targets: np.ndarray) -> Plan:
        """The object's plan given each ASV's eta_i + u_i [N, H, 3]."""
        assert self._qp is not None, "prepare() first"
        return self._qp.solve(list(targets))
