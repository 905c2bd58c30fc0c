"""An ASV's controller: the MPC (26)-(33) and its side of the ADMM negotiation (Algorithm 1).

Plain data in, plain data out: no clock, no socket. Each time step:

    begin(state, plan, others, obstacles)   linearise, build the QP, solve iteration 1
    respond(plan) -> AsvReply               step 3 for the coordinator's plan s
                                            (dual update, residuals), then step 1 for s+1
    conclude(plan)                          step 3 alone, for the final plan
    command(plan) -> (tau, tow)             what to apply once the negotiation stops

The model is linearised along a seed that follows the last applied plan under a
stabilising feedback (``DiscreteModel.tracking_seed``), not along the plan's inputs
played open-loop: the ASV is directionally unstable, and after it was pushed off its
plan the open-loop seed diverged, the QP built on it planned against a model of motion
the ASV would not make, and the negotiation stayed at its iteration cap for good.

The ASV tracks w_i = h_i(the coordinator's last plan), not the fixed path: tracking the
path put the ASVs at the edge of their formation box and stalled the negotiation
(NOTES). Its input is penalised relative to the feed-forward that moving with the
object's plan at its formation point takes. Constraints: velocity (27) soft, thrust
(28)-(29) hard with the tow force inside the limits, formation box (30)-(31) around
the coordinator's expected pose, separation (32) from the other ASVs' latest
broadcast predictions and (33) obstacles, the last three soft with penalised slack.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from cfot.optim.admm import AdmmSettings, Residuals, balanced_penalty, residuals
from cfot.optim.avoidance import Clearances, ObstacleForecast, carried, separation_rows
from cfot.optim.disturbance import DisturbanceEstimate, DisturbanceSettings, disturbed
from cfot.optim.exchange import AsvReply, CoordinatorWord
from cfot.optim.velocity_filter import FilteredInput, checked_easing, easing_rows, filter_velocity
from cfot.optim.qp import FaultCount, QPError
from cfot.optim.mpc import ConsensusTerm, FrameBox, HalfPlanes, HorizonQP, HorizonStructure, Plan, SlackPenalty, advanced, complete, horizon_structure, shifted
from cfot.plant.discrete import DiscreteModel, Linearisation, tracking_gains
from cfot.plant.kinds import applies_on, check_plant_choice
from cfot.plant.vessel import ASV_LIMITS, VesselLimits


SEPARATION = 2  # the separation rows' place among an ASV's half-plane sets (after the static and the moving discs')


@dataclass(frozen=True)
class AsvSettings:
    """Weights and tolerances of an ASV's MPC (model scale)."""

    horizon: int = 10  # H_p, Table 2
    pose_scale: tuple[float, float, float] = (0.01, 0.01, 0.005)  # m, m, rad: Bryson scales of the pose tracking
    velocity_scale: tuple[float, float, float] = (0.1, 0.1, 0.05)  # m/s, m/s, rad/s: velocity tracking
    input_scale: float = 1.0  # the input weight is input_scale / force_max^2 (relative to feed-forward)
    input_rate_scale: float = 10.0  # the weight of the input's change per sample is input_rate_scale / force_max^2 (0: none)
    input_rate_plants: str = "coupled"  # on which plants it applies (0 on the others): one of cfot.plant.kinds.PLANT_CHOICES
    formation_tolerance: tuple[float, float] = (0.01, 0.01)  # m, eps_con (surge, sway axes of the object)
    separation_distance: float = 1.255 / 2  # m, d_ij,safe: centre to centre
    obstacle_reach: float = 25.0  # m: half-planes only where the prediction comes this close to a static disc
    moving_reach: float = 6.0  # m: and to a moving one (ObjectSettings.moving_reach)
    bow_time: float = 12.0  # s: ObjectSettings.bow_time
    clearance_margin: float = 0.1  # m added to the safety distance in the plan, for the linearisation's error
    slack: SlackPenalty = field(default_factory=SlackPenalty)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.input_rate_scale) and self.input_rate_scale >= 0):
            raise ValueError(f"AsvSettings.input_rate_scale must be a finite number >= 0, got {self.input_rate_scale!r}")
        check_plant_choice("AsvSettings.input_rate_plants", self.input_rate_plants)
        if not self.bow_time > 0.0:
            raise ValueError(f"AsvSettings.bow_time must be positive (s), got {self.bow_time!r}")

    def on_plant(self, plant: str) -> "AsvSettings":
        """These settings as a run on ``plant`` ("ideal" or "coupled") uses them: ``input_rate_scale``
        0 where ``input_rate_plants`` does not name it.

        The rate weight damps the ASV's thrust ringing against its towline on the coupled
        plant (at W = 10 Rotterdam's side spans stay within [0.74, 0.77] m in every current,
        where without it the span from the east fell to 0.7386 m). On the ideal plant the
        line delivers the allocated force exactly, nothing rings, and the weight only slows
        the negotiation."""
        if applies_on(self.input_rate_plants, plant):
            return self
        return dataclasses.replace(self, input_rate_scale=0.0)

    def weights(self) -> np.ndarray:
        """The tracking weight of the pose [north, east, yaw]."""
        return 1.0 / np.asarray(self.pose_scale, float) ** 2

    def velocity_weights(self) -> np.ndarray:
        return 1.0 / np.asarray(self.velocity_scale, float) ** 2

    def clearances(self) -> Clearances:
        """How this ASV's plan keeps off the obstacles; the object's MPC keeps the ASV's formation point off them alike."""
        return Clearances(self.clearance_margin, self.obstacle_reach, self.moving_reach, self.bow_time)

    def rate_weights(self, force_max) -> np.ndarray | None:
        """The weight [3] of the input's change per sample, or None where it has none."""
        return self.input_rate_scale / np.asarray(force_max, float) ** 2 if self.input_rate_scale > 0 else None


class AsvController(FaultCount):
    """One ASV's MPC and ADMM state."""

    def __init__(
        self,
        index: int,
        model: DiscreteModel,
        settings: AsvSettings = AsvSettings(),
        admm: AdmmSettings = AdmmSettings(),
        limits: VesselLimits = ASV_LIMITS,
        disturbance: DisturbanceSettings = DisturbanceSettings(),
        stop_easing: float = 0.0,
    ) -> None:
        self.index = index
        self.stop_easing = checked_easing(stop_easing)  # the velocity filter's easing of a stop (cfot.optim.velocity_filter.easing_rows; 0: none)
        self.model = model
        self.settings = settings
        self.admm = admm
        self.limits = limits
        H = settings.horizon
        self.Q = settings.weights()
        self.R = settings.input_scale / np.asarray(limits.force_max, float) ** 2
        self.rho = np.asarray(admm.rho, float)
        self._inputs = np.zeros((H, 3))  # the last plan's inputs, the seed of the next step
        self._last_tau: np.ndarray | None = np.zeros(3)  # the input applied last, from rest (the rate term's start; None: not known)
        self._seed_states: np.ndarray | None = None  # [H, 6] the last plan's states x(0..H-1) of the next step
        self._seed_model: Linearisation | None = None  # its Jacobians give the feedback that holds the seed to them
        self._dual = np.zeros((H, 3))
        self._penalty = 1.0  # this step's rho is self.rho times this (residual balancing)
        self._qp: HorizonQP | None = None
        self._word: CoordinatorWord | None = None
        self._origin = np.zeros(3)
        self._prediction: Plan | None = None
        self._applied: Plan | None = None
        self._structure: HorizonStructure | None = None  # built by prepare() (by open() before any plan), completed by open()
        self._pending: tuple | None = None  # prepare()'s linearisation, its seed's positions and the obstacles, for open()
        self.last_filter: FilteredInput | None = None  # what the velocity filter did to the last command
        # The separation rows of this step, whose other vessel each keeps off, the others' broadcast
        # positions and the object's planned poses they were placed about (_carry_others).
        self._separation = HalfPlanes.empty()
        self._separation_whose = np.zeros(0, dtype=int)
        self._others: list[np.ndarray] = []
        self._others_frame: np.ndarray | None = None
        self.solver_faults = 0  # solves (or linearisations) that failed, each replaced by the shifted previous plan
        self.faults: list[str] = []  # what failed, since the process last took them (take_faults)
        self._fallback: Plan | None = None  # the plan a failed solve of this step is replaced by
        # The current (and whatever else the model lacks), estimated from each sample's prediction error.
        self.disturbance = DisturbanceEstimate(model.hull, disturbance)
        self._drift_force: np.ndarray | None = None  # [H, 3] the estimate's force along this step's seed
        self._drift_now: np.ndarray | None = None  # [6] its change of the state over this sample
        model.prepare(H)  # its compiled calls, now rather than in the first steps

    @property
    def horizon(self) -> int:
        return self.settings.horizon

    @property
    def prediction(self) -> Plan | None:
        """The plan this ASV broadcasts last (after ``command``: the one it applies)."""
        return self._prediction

    def begin(
        self,
        state: np.ndarray,
        word: CoordinatorWord,
        others: list[np.ndarray],
        obstacles: ObstacleForecast,
    ) -> AsvReply:
        """Start a time step from the measured state and the coordinator's opening word."""
        self.prepare(state, others, obstacles)
        return self.open(word)

    def prepare(self, state: np.ndarray, others: list[np.ndarray], obstacles: ObstacleForecast, measured: bool = True) -> None:
        """The part of :meth:`begin` that needs no word: linearise, and the half-planes.

        A process calls it as soon as the state is measured, while the coordinator
        computes its opening word; :meth:`open` then finishes the step's start. Not
        ``measured`` (the state is this ASV's own prediction): the disturbance estimate
        is not updated from it.
        """
        s = self.settings
        state = np.asarray(state, float)
        if measured:
            self.disturbance.update(state)
        else:
            self.disturbance.forget()
        if self._seed_states is None:
            lin = self.model.linearise(state, self._inputs)
        else:
            weights = np.concatenate([self.Q, s.velocity_weights()])
            lin = self.model.linearise_tracking(state, self._seed_states, self._inputs, self._seed_model, weights, self.R)
        if not lin.usable():
            # The seed diverged: linearise along the last inputs played open loop, or along none.
            self._fail("the tracking seed diverged (not finite, or beyond SEED_BOUND)")
            self._inputs = np.nan_to_num(self._inputs, nan=0.0, posinf=0.0, neginf=0.0)
            lin = self.model.linearise(state, self._inputs)
            if not lin.usable():
                self._inputs = np.zeros_like(self._inputs)
                lin = self.model.linearise(state, self._inputs)
        seed_xy = lin.states[1:, :2]
        self._drift_force = self._drift_now = None
        if self.disturbance.active:  # the seed moved by the estimate (the affine term of the prediction)
            self._drift_force = self.disturbance.force(lin.states[:-1])
            increments = np.einsum("hij,hj->hi", lin.B, self._drift_force)
            gains = tracking_gains(lin, np.concatenate([self.Q, s.velocity_weights()]), self.R)
            lin = disturbed(lin, increments, gains)
            self._drift_now = increments[0]
        self._others = [np.asarray(o, float) for o in others]
        self._pending = (lin, seed_xy, obstacles)
        self._structure = None
        if self._prediction is not None:
            # The last plan, shifted, is a better guess of where the ASV will be. Before any
            # plan, the rows wait for the opening word (open).
            self._structure = self._structure_about(np.vstack([self._prediction.states[2:, :2], self._prediction.states[-1:, :2]]))
        self._origin = state[:3].copy()

    def _structure_about(self, predicted_xy: np.ndarray) -> HorizonStructure:
        """The step's QP structure (from :meth:`prepare`'s linearisation) with the obstacle and
        separation rows made about the positions ``predicted_xy`` [H, 2]."""
        s, lim = self.settings, self.limits
        lin, _, obstacles = self._pending
        H = self.horizon
        halfplanes = list(s.clearances().rows(predicted_xy, obstacles, lim.safety_distance, s.slack))
        self._separation, self._separation_whose = separation_rows(predicted_xy, self._others, s.separation_distance, penalty=s.slack)
        halfplanes.insert(SEPARATION, self._separation)
        eye = np.broadcast_to(np.eye(3), (H, 3, 3))
        return horizon_structure(
            lin,
            tracking_weight=np.concatenate([np.zeros(3), s.velocity_weights()]),
            input_weight=self.R,
            velocity_lower=np.asarray(lim.velocity_min),
            velocity_upper=np.asarray(lim.velocity_max),
            velocity_penalty=s.slack,
            # J_i tracks the coordinator's latest expected pose z (weight Q), the ADMM term pulls to
            # z - u (weight rho): one term of weight Q + rho towards their weighted mean (see _target).
            consensus=[ConsensusTerm(eye, np.zeros((H, 3)), self.Q + self.rho)],
            halfplanes=halfplanes,
            box_penalties=[s.slack],
            rate_weight=s.rate_weights(lim.force_max),
        )

    def open(self, word: CoordinatorWord) -> AsvReply:
        """Step 1 of iteration 1 against the coordinator's opening word (after :meth:`prepare`)."""
        assert self._pending is not None, "prepare() first"
        s, lim = self.settings, self.limits
        structure, self._structure = self._structure, None
        if structure is None:
            # No plan yet (the first step): the rows about the poses the word expects, where
            # the coordinator's MPC made this ASV's formation point's rows; they then agree
            # (harbour 100122: made about the ASV's seed, at rest, its moving vessel's rows and
            # the object's for its formation point differed by 1.3 m, and the first step ran
            # to the iteration cap).
            about = word.expected[:, :2]
            structure = self._structure_about(about if _finite(about) else self._pending[1])
        self._pending = None
        tau_ff, nu_ff = self._feed_forward(word)
        if self._drift_force is not None:  # the steady input with the disturbance (offset-free target)
            tau_ff = tau_ff - self._drift_force
        tow = word.tow
        tau_min = np.asarray(lim.force_min) - tow
        tau_max = np.asarray(lim.force_max) - tow
        tau_min = np.minimum(tau_min, tau_max)
        box = FrameBox(
            centre=word.expected[:, :2].copy(),
            yaw=word.object_states[1:, 2].copy(),
            half_width=np.asarray(s.formation_tolerance, float),
            penalty=s.slack,
        )
        warm = self._qp.warm if self._qp is not None else None
        self._qp = complete(
            structure,
            reference_state=np.column_stack([word.expected, nu_ff]),
            input_reference=tau_ff,
            input_lower=tau_min,
            input_upper=tau_max,
            boxes=[box],
            last_input=self._last_tau,
        )
        self._qp.warm = warm
        self._others_frame = np.asarray(word.object_states[1:, :3], float).copy()
        self._dual = self.admm.dual_decay * shifted(self._dual)
        self._penalty = 1.0
        self._word = word
        # Should the solve fail: the last plan applied, shifted to start at the measured state.
        self._fallback = self._shifted_previous(structure.lin)
        self._prediction = self._solve(self._target(word))
        return AsvReply(self._prediction, self._dual.copy(), None)

    def respond(self, word: CoordinatorWord) -> AsvReply:
        """Step 3 for the coordinator's word at iteration s, then step 1 for s+1."""
        res = self.conclude(word)
        penalty = balanced_penalty(self._penalty, res, self.admm)
        if penalty != self._penalty:  # the coordinator makes the same change on its side
            self._dual *= self._penalty / penalty
            self._penalty = penalty
            self._qp.set_consensus_weight(0, self.Q + self.rho * penalty)
        self._qp.set_box_centres([word.expected[:, :2]])
        self._carry_others(word)
        self._fallback = self._prediction  # should the solve fail: this step's last plan
        self._prediction = self._solve(self._target(word))
        return AsvReply(self._prediction, self._dual.copy(), res)

    def _carry_others(self, word: CoordinatorWord) -> None:
        """Move the separation rows with the formation: the others' broadcast positions are kept
        where the object's plan in ``word`` carries them, each in the object's frame as the opening
        word had it.

        The others broadcast their plans once a step, made against the last step's word; within
        a step the coordinator's plan may swerve (a vessel's rows coming within reach), and this
        ASV, told to swerve with it, was held off where the others would have been had the
        object gone on: its separation rows took the slack, its plan stalled short of the word,
        and the negotiation ran to its cap (harbour 100148 at step 24, 0.67 m of slack, 20
        iterations). The others are told the same swerve, so each keeps its place about the
        object: that is where to keep off them.
        """
        rows = self._separation
        if rows.step.shape[0] == 0 or self._others_frame is None:
            return
        new = np.asarray(word.object_states[1:, :3], float)
        if not (_finite(new) and new.shape == self._others_frame.shape):
            return
        shift = np.empty(rows.step.shape[0])
        for j, other in enumerate(self._others):
            mine = self._separation_whose == j
            if mine.any():
                moved = carried(other, self._others_frame, new)
                steps = rows.step[mine]
                shift[mine] = np.einsum("ij,ij->i", rows.normal[mine], moved[steps] - other[steps])
        self._qp.move_halfplanes(SEPARATION, shift)

    def _solve(self, target: np.ndarray) -> Plan:
        """The QP's plan for ``target``; if the solver fails or its plan is not finite, the fallback plan (counted)."""
        try:
            plan = self._qp.solve([target])
        except QPError as err:
            self._fail(f"the QP failed ({err})")
        else:
            if _finite(plan.states, plan.inputs):
                return plan
            self._fail("the QP's plan is not finite")
        if self._qp.warm is not None and not _finite(self._qp.warm.x):
            self._qp.warm = None
        return self._fallback

    def _shifted_previous(self, lin: Linearisation) -> Plan:
        """The last plan applied, one step on, from the measured state (its last input held);
        before any plan, or if it is not finite, the seed the step was linearised along."""
        previous = self._prediction
        if previous is not None and _finite(previous.states, previous.inputs):
            states = advanced(previous.states, 1)
            states[0] = lin.states[0]
            return Plan(states=states, inputs=shifted(previous.inputs, previous.inputs[-1]), slack=np.zeros(0))
        return Plan(states=lin.states.copy(), inputs=lin.inputs.copy(), slack=np.zeros(0))

    def conclude(self, word: CoordinatorWord) -> Residuals:
        """Step 3 alone for the coordinator's word at iteration s: the dual update, the residuals.

        For a final word (the coordinator found the stopping rule met): the plan to apply
        is then the prediction that the word answered (:meth:`command`).
        """
        assert self._qp is not None and self._prediction is not None and self._word is not None
        eta = self._prediction.poses
        self._dual = self._dual + (eta - word.expected)
        res = residuals(eta, word.expected, self._word.expected, self._dual, self._origin, self.admm)
        self._applied = self._prediction
        self._word = word
        return res

    def command(self, word: CoordinatorWord, elapsed: int = 0, applied: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The input to apply now (body frame) and the tow force delivered with it.

        The plan is the one whose residuals ended the negotiation (or the latest one
        at the iteration cap); its first input is kept inside the thrust limits with
        the coordinator's final tow force. Without an agreement this step, ``elapsed``
        is the number of steps since the last command: the plan kept since then is
        advanced by as many steps (its last input held), and ``word`` must be the word
        of that command advanced alike (``exchange.shifted_word``). Not ``applied`` (the
        process does not send it): the disturbance estimate takes no prediction from it.
        """
        plan = self._applied if self._applied is not None else self._prediction
        assert plan is not None
        if elapsed:
            plan = Plan(states=advanced(plan.states, elapsed), inputs=advanced(plan.inputs, elapsed), slack=plan.slack)
        self._prediction = plan
        self._inputs = shifted(plan.inputs, plan.inputs[-1])
        self._seed_states = advanced(plan.states, 1)[: self.horizon]
        # The gains along these Jacobians are computed in the next prepare(), off the path to the thrusters.
        lin = self._qp.lin
        self._seed_model = Linearisation(states=lin.states, inputs=lin.inputs, A=advanced(lin.A, elapsed + 1), B=advanced(lin.B, elapsed + 1))
        tow = word.tow[0]
        lo = np.asarray(self.limits.force_min) - tow
        hi = np.asarray(self.limits.force_max) - tow
        lo = np.minimum(lo, hi)
        # The plan bounds the linearised prediction's velocities; the filter holds the box
        # on the nonlinear model one sample on (surge u >= 0 included, Table 2), and with
        # stop_easing the surge at least that fraction of what it is now.
        state = self._qp.lin.states[0]
        eased = easing_rows(np.array([[1.0, 0.0, 0.0]]), state[3:], self.stop_easing) if self.stop_easing > 0.0 else None
        self.last_filter = filter_velocity(
            self.model, state, plan.first_input, lo, hi, self.limits.velocity_min, self.limits.velocity_max, drift=self._drift_now, rows=eased
        )
        tau = self.last_filter.tau
        if not _finite(tau):  # the filter's model step failed: the plan's input, within the thrust limits
            self._fail("the velocity filter's input is not finite")
            tau = np.clip(np.nan_to_num(plan.first_input, nan=0.0), lo, hi)
        self._applied = None
        # Not applied, or replayed from a kept plan: the vessel's autopilot or an earlier command drove it.
        self._last_tau = np.asarray(tau, float).copy() if applied and not elapsed else None
        if applied and not elapsed:
            _, _, B = self.model.jacobians(state, tau)
            self.disturbance.remember(self.model.step(state, tau), B, state)
        else:
            self.disturbance.forget()
        return tau, tow.copy()

    def _target(self, word: CoordinatorWord) -> np.ndarray:
        """|eta - z|_Q^2 + |eta - z + u|_rho^2 = |eta - (z - rho u / (Q + rho))|_(Q + rho)^2 + const."""
        rho = self.rho * self._penalty
        return word.expected - self._dual * (rho / (self.Q + rho))

    def _feed_forward(self, word: CoordinatorWord) -> tuple[np.ndarray, np.ndarray]:
        """tau_ff(l), l = 0..H-1, and nu(l), l = 1..H, of moving with the object's plan at the formation point."""
        dt = self.model.dt
        obj = word.object_states  # [H+1, 6]
        offset = np.vstack([word.offset[:1], word.offset])  # [H+1, 2]
        u, v, r = obj[:, 3], obj[:, 4], obj[:, 5]
        nu = np.stack([u - r * offset[:, 1], v + r * offset[:, 0], r], axis=1)
        nu_mid = 0.5 * (nu[:-1] + nu[1:])
        nu_dot = (nu[1:] - nu[:-1]) / dt
        return self.model.hull.steady_force(nu_mid, nu_dot), nu[1:]


def _finite(*arrays: np.ndarray) -> bool:
    return all(bool(np.isfinite(a).all()) for a in arrays)
