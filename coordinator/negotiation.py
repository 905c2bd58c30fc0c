"""The coordinator's side of the negotiation (Algorithm 1, step 2 and the stopping rule).

Each time step:

    words = begin(time, object_state, asv_states)      the opening word z^0 per ASV
    loop:  words, final = iterate(replies)             replies carry eta_i^s and u_i
    record = finish()                                  what the object receives, the lines

``iterate`` solves the object's QP against eta_i^s + u_i (2a-2b), allocates the plan's
forces to the towlines and derives each ASV's expected pose and tow force (2c): the
words z^s. Then it applies the stopping rule (step 4) to the residuals each ASV will
find in step 3 for z^s, which it computes from what the ASVs broadcast (eta_i^s, u_i)
and its own words (z^s, z^(s-1)) exactly as the ASVs do (``cfot.optim.admm``). When
every ASV has converged (or the iteration cap is reached) z^s is final: the ASVs do
step 3 only and apply their plan, without solving for an iteration s+1 that nobody
would use (the paper's order: step 1 comes again only if step 4 says so). No clock and
no socket: the process shell (or ``cfot.simulation`` in one process) moves the words and
replies.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cfot.coordinator.allocation import Allocation, Allocator
from cfot.coordinator.object_mpc import ObjectController, ReferenceClock, formation_poses
from cfot.optim.admm import AdmmSettings, Residuals, balanced_penalty, residuals
from cfot.optim.avoidance import Encounter, forecast
from cfot.optim.exchange import AsvReply, CoordinatorWord
from cfot.optim.mpc import Plan, shifted
from cfot.optim.qp import FaultCount, QPError
from cfot.optim.velocity_filter import FilteredInput
from cfot.plant.reference import Reference


@dataclass
class StepRecord:
    """The outcome of one negotiation."""

    object_force: np.ndarray  # [3] Gamma F at k, body frame
    forces: np.ndarray  # [H, 3] Gamma F over k..k+H-1 (row 0 is object_force)
    tension: np.ndarray  # [M]
    span: np.ndarray  # [M]
    angle: np.ndarray  # [M]
    offsets_next: np.ndarray  # [N, 2] commanded ASV positions for k+1, object frame
    iterations: int
    plan: Plan
    residuals: list[list[Residuals]] = field(default_factory=list)  # per iteration, per ASV
    allocation_residual: float = 0.0


class Coordinator(FaultCount):
    """The object's MPC, the allocation and the negotiation state."""

    def __init__(
        self,
        controller: ObjectController,
        allocation: Allocator,
        reference: Reference,
        encounters: list[Encounter],
        moving_obstacles: tuple = (),
        admm: AdmmSettings = AdmmSettings(),
        n_asv: int = 3,
    ) -> None:
        self.controller = controller
        self.allocation = allocation
        self.reference = reference
        self.clock = ReferenceClock(reference, controller.settings.lead)
        self.encounters = encounters
        self.moving_obstacles = tuple(moving_obstacles)
        self.admm = admm  # the ASVs' too: the stopping rule is theirs
        self.max_iterations = admm.max_iterations
        self.n_asv = n_asv
        self.dt = controller.model.dt
        H = controller.horizon
        self._inputs: np.ndarray | None = None
        self._plan: Plan | None = None
        self._alloc: Allocation | None = None
        self._words: list[CoordinatorWord] = []
        self._asv_states: np.ndarray | None = None
        self._iteration = 0
        self._pending: tuple | None = None  # the object QP to build: set by begin, built by prepare
        self._history: list[list[Residuals]] = []
        self._penalty = np.ones(n_asv)  # rho per ASV is admm.rho times this (residual balancing)
        self._first = True
        self.horizon = H
        self._opening: Plan | None = None  # this step's seed plan: the previous plan, shifted
        self.last_filter: FilteredInput | None = None  # what the object's velocity filter did to the last plan's first force
        self.solver_faults = 0  # object QPs or allocations that failed, replaced by the last plan or allocation
        self.faults: list[str] = []  # what failed, since the process last took them (take_faults)

    # ------------------------------------------------------------------ step
    def begin(self, time: float, object_state: np.ndarray, asv_states: np.ndarray) -> list[CoordinatorWord]:
        H = self.horizon
        object_state = np.asarray(object_state, float)
        self._asv_states = np.asarray(asv_states, float)
        self.controller.observe(object_state)
        if self._first and time > 0:  # started (again) in the middle of a run: resume where the object is
            index = self.clock.resume(object_state[:2], int(round(time / self.dt)))
        else:
            index = self.clock.advance(object_state[:2], first=self._first)
        self._first = False
        position, yaw, velocity, acceleration = self.reference.window(index, H + 1)
        reference_states = np.column_stack([position, yaw, velocity])
        reference_state = reference_states[1:]
        tau_ff = self.controller.feed_forward(velocity, acceleration, reference_states)
        seed = tau_ff.copy() if self._inputs is None else shifted(self._inputs, tau_ff[-1])
        if self._alloc is None:
            self._alloc = self.allocation.allocate(seed)
        lin = self.controller.linearise(object_state, seed)
        if not np.isfinite(lin.states).all():  # the seed diverged: the feed-forward along the reference
            self._fail("the object's seed is not finite")
            seed = tau_ff.copy()
            lin = self.controller.linearise(object_state, seed)
        # The QP is built by prepare(): a process sends the opening words first.
        self._pending = (lin, reference_state, tau_ff, time)
        opening = Plan(states=lin.states.copy(), inputs=lin.inputs.copy(), slack=np.zeros(0))
        self._opening = opening
        self._iteration = 0
        self._history = []
        self._penalty = np.ones(self.n_asv)  # rho per ASV is admm.rho times this (residual balancing)
        self._words = self._words_for(opening, self._allocate(seed), asv_yaw=None)
        return self._words

    def _solve(self, targets: np.ndarray) -> Plan:
        """The object QP's plan; if it fails or is not finite, this step's last plan (the shifted previous one at first), counted."""
        try:
            plan = self.controller.solve(targets)
        except QPError as err:
            self._fail(f"the object QP failed ({err})")
        else:
            if np.isfinite(plan.states).all() and np.isfinite(plan.inputs).all():
                return plan
            self._fail("the object QP's plan is not finite")
        return self._plan if self._iteration > 0 and self._plan is not None else self._opening

    def _within_velocity_box(self, plan: Plan) -> Plan:
        """``plan`` with its first force through the object's velocity filter (``ObjectController.filtered``):
        the force the lines are allocated, and the object receives, keeps its velocity in Table 2's box."""
        assert self._opening is not None
        self.last_filter = self.controller.filtered(self._opening.states[0], plan.inputs[0])
        if not self.last_filter.corrected:
            return plan
        if not np.isfinite(self.last_filter.tau).all():
            self._fail("the object's velocity filter's force is not finite")
            return plan
        inputs = plan.inputs.copy()
        inputs[0] = self.last_filter.tau
        return Plan(states=plan.states, inputs=inputs, slack=plan.slack)

    def _allocate(self, inputs: np.ndarray) -> Allocation:
        """The allocation of ``inputs``; if it fails, the last one (counted)."""
        try:
            alloc = self.allocation.allocate(inputs)
        except (QPError, ValueError) as err:
            if self._alloc is None:
                raise
            self._fail(f"the allocation failed ({err})")
            return self._alloc
        if not np.isfinite(alloc.tow).all() or not np.isfinite(alloc.offsets).all():
            if self._alloc is None:
                raise ValueError("the allocation is not finite")
            self._fail("the allocation is not finite")
            return self._alloc
        return alloc

    def prepare(self) -> None:
        """Build the step's object QP (once per step, after begin).

        ``iterate`` calls it when needed; a process calls it itself right after sending
        the opening words, so that the build overlaps with the ASVs' first solves.
        """
        if self._pending is None:
            return
        (lin, reference_state, tau_ff, time), self._pending = self._pending, None
        # The last allocation and plan are still the previous step's: iterate replaces them after this.
        offsets = self._offsets_ahead(self._alloc)
        obstacles = forecast(self.encounters, self.moving_obstacles, time, self.dt, self.horizon)
        predicted_xy = None
        if self._plan is not None:
            predicted_xy = np.vstack([self._plan.states[2:, :2], self._plan.states[-1:, :2]])
        self.controller.prepare(
            lin,
            reference_state,
            tau_ff,
            offsets,
            obstacles,
            predicted_xy,
        )

    def iterate(self, replies: list[AsvReply]) -> tuple[list[CoordinatorWord], bool]:
        """Step 2 for the ASVs' replies, then the stopping rule: ``True`` when the words are final."""
        if len(replies) != self.n_asv:
            raise ValueError(f"expected {self.n_asv} replies, got {len(replies)}")
        targets = np.stack([r.prediction.poses + r.scaled_dual for r in replies])
        self.prepare()
        plan = self._within_velocity_box(self._solve(targets))
        alloc = self._allocate(plan.inputs)
        asv_yaw = np.stack([r.prediction.states[:, 2] for r in replies])  # [N, H+1]
        self._plan = plan
        self._alloc = alloc
        self._iteration += 1
        previous, self._words = self._words, self._words_for(plan, alloc, asv_yaw)
        res = [self._residuals(reply, word, before, i) for i, (reply, word, before) in enumerate(zip(replies, self._words, previous))]
        self._history.append(res)
        final = all(r.converged for r in res) or self._iteration >= self.max_iterations
        if not final:
            # Each ASV applies the same rule to the same residuals in its step 3.
            for i, r in enumerate(res):
                penalty = balanced_penalty(self._penalty[i], r, self.admm)
                if penalty != self._penalty[i]:
                    self._penalty[i] = penalty
                    self.controller.set_penalty(i, penalty)
        return self._words, final

    def _residuals(self, reply: AsvReply, word: CoordinatorWord, before: CoordinatorWord, i: int) -> Residuals:
        """ASV i's residuals of ``word`` as it computes them in step 3 (``AsvController.respond``).

        Its prediction and scaled dual are in its reply, its origin in the step's
        measured state. A stand-in reply (the ASV's prediction missing) does not hold up
        the rule: it is assumed to follow its last broadcast plan (paper, Section 4.2).
        """
        if reply.stand_in:
            return Residuals(0.0, 0.0, 0.0, 0.0)
        eta = reply.prediction.poses
        dual = reply.scaled_dual + (eta - word.expected)
        return residuals(eta, word.expected, before.expected, dual, self._asv_states[i, :3], self.admm)

    def finish(self) -> StepRecord:
        assert self._plan is not None and self._alloc is not None
        alloc = self._alloc
        self._inputs = self._plan.inputs.copy()
        self.controller.applied(self._opening.states[0], alloc.force[0])
        self.allocation.shift()
        record = StepRecord(
            object_force=alloc.force[0].copy(),
            forces=alloc.force.copy(),
            tension=alloc.tension[0].copy(),
            span=alloc.span[0].copy(),
            angle=alloc.angle[0].copy(),
            offsets_next=self._offsets_ahead(alloc)[0].copy(),
            iterations=self._iteration,
            plan=self._plan,
            residuals=self._history,
            allocation_residual=alloc.residual,
        )
        return record

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _offsets_ahead(alloc: Allocation) -> np.ndarray:
        """ASV offsets for the poses k+1..k+H [H, N, 2] from an allocation over k..k+H-1."""
        return np.concatenate([alloc.offsets[1:], alloc.offsets[-1:]], axis=0)

    def _words_for(self, plan: Plan, alloc: Allocation, asv_yaw: np.ndarray | None) -> list[CoordinatorWord]:
        H = self.horizon
        offsets = self._offsets_ahead(alloc)
        expected = formation_poses(plan.poses, offsets)  # [N, H, 3]
        object_yaw = plan.states[:H, 2]  # over k..k+H-1, where the tow forces act
        words = []
        for i in range(self.n_asv):
            if asv_yaw is None:
                asv = np.concatenate([[self._asv_states[i, 2]], expected[i, : H - 1, 2]])
            else:
                asv = np.concatenate([[self._asv_states[i, 2]], asv_yaw[i, 1:H]])
            dpsi = asv - object_yaw
            dpsi[0] = self._asv_states[i, 2] - plan.states[0, 2]
            c, s = np.cos(dpsi), np.sin(dpsi)
            fx, fy = alloc.tow[:, i, 0], alloc.tow[:, i, 1]
            tow = np.stack([c * fx + s * fy, -s * fx + c * fy, np.zeros(H)], axis=1)  # R(dpsi)' F
            words.append(
                CoordinatorWord(
                    expected=expected[i].copy(),
                    tow=tow,
                    object_states=plan.states.copy(),
                    offset=offsets[:, i].copy(),
                )
            )
        return words
