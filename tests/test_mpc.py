"""The condensed vessel MPC: against the unconstrained least-squares solution, its
constraints when they bind, the formation box, and the consensus term's vector update."""

from __future__ import annotations

import numpy as np
import pytest

from cfot.optim.mpc import (
    ConsensusTerm,
    FrameBox,
    HalfPlanes,
    SlackPenalty,
    build_horizon_qp,
    shifted,
)
from cfot.plant.discrete import DiscreteModel, prediction_matrices
from cfot.plant.vessel import CYBERSHIP_II, Hull

TS = 1.0  # s
H = 10
WIDE = 1e4
Q = np.array([10.0, 10.0, 50.0, 1.0, 1.0, 5.0])  # tracking weight per state
R = np.array([0.1, 0.1, 1.0])  # input weight


@pytest.fixture(scope="module")
def model() -> DiscreteModel:
    return DiscreteModel(Hull(CYBERSHIP_II, "linear"), TS)


@pytest.fixture(scope="module")
def lin(model):
    """Linearised along a seed from cruising at 0.3 m/s with a little steering."""
    rng = np.random.default_rng(40)
    seed = np.array([2.0, 0.0, 0.0]) + rng.normal(size=(H, 3)) * np.array([0.5, 0.2, 0.05])
    return model.linearise(np.array([0.0, 0.0, 0.2, 0.3, 0.0, 0.0]), seed)


def reference(lin, speed: float = 0.5, heading: float = 0.25) -> np.ndarray:
    """A straight reference [H, 6] at ``speed`` along ``heading``, starting at the initial position."""
    t = TS * np.arange(1, H + 1)
    ref = np.zeros((H, 6))
    ref[:, 0] = lin.states[0, 0] + speed * t * np.cos(heading)
    ref[:, 1] = lin.states[0, 1] + speed * t * np.sin(heading)
    ref[:, 2] = heading
    ref[:, 3] = speed
    return ref


def build(lin, ref, **kw):
    args = dict(
        reference_state=ref,
        tracking_weight=Q,
        input_reference=np.zeros((H, 3)),
        input_weight=R,
        input_lower=np.full((H, 3), -WIDE),
        input_upper=np.full((H, 3), WIDE),
        velocity_lower=np.full(3, -WIDE),
        velocity_upper=np.full(3, WIDE),
    )
    args.update(kw)
    return build_horizon_qp(lin, **args)


def least_squares_inputs(lin, ref, tracking_weight=Q, input_weight=R, input_reference=None) -> np.ndarray:
    """The unconstrained optimum, from the normal equations of
    1/2 sum_l |x_seed(l) + S_l d - x_ref(l)|_Q^2 + 1/2 sum_l |tau_seed(l) + d_l - tau_ff(l)|_R^2."""
    S, seed = prediction_matrices(lin)
    Sf = S.reshape(6 * H, 3 * H)
    Qf = np.tile(tracking_weight, H)
    Rf = np.tile(input_weight, H)
    tau_ff = np.zeros((H, 3)) if input_reference is None else input_reference
    e0 = (seed - ref).ravel()
    normal = Sf.T @ (Qf[:, None] * Sf) + np.diag(Rf)
    rhs = -(Sf.T @ (Qf * e0)) - Rf * (lin.inputs - tau_ff).ravel()
    return lin.inputs + np.linalg.solve(normal, rhs).reshape(H, 3)


def test_inactive_constraints_give_the_least_squares_inputs(lin):
    """With wide velocity and input bounds and no half-planes or boxes, the QP's inputs are the unconstrained
    least-squares inputs solved from S by the normal equations; no slack is used."""
    ref = reference(lin)
    feed_forward = np.tile([1.0, 0.2, 0.0], (H, 1))
    plan = build(lin, ref, input_reference=feed_forward).solve()
    expected = least_squares_inputs(lin, ref, input_reference=feed_forward)
    np.testing.assert_allclose(plan.inputs, expected, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(plan.slack, 0.0, atol=1e-12)
    assert np.max(np.abs(expected - lin.inputs)) > 0.1  # the optimum is not the seed


def test_plan_states_are_the_condensed_prediction(lin):
    """Plan.states are x_seed + S (U - U_seed), Plan.poses their pose part after x(0), first_input tau(0)."""
    hqp = build(lin, reference(lin))
    plan = hqp.solve()
    S, seed = prediction_matrices(lin)
    np.testing.assert_allclose(plan.states[1:], seed + S @ (plan.inputs - lin.inputs).ravel(), atol=1e-12)
    np.testing.assert_array_equal(plan.states[0], lin.states[0])
    np.testing.assert_array_equal(plan.poses, plan.states[1:, :3])
    np.testing.assert_array_equal(plan.first_input, plan.inputs[0])


@pytest.mark.parametrize("solver", ["daqp", "proxqp"])
def test_constrained_qp_satisfies_its_rows(lin, solver):
    """The QP with binding input bounds and a half-plane is solved feasibly (rows and bounds) by each solver."""
    ref = reference(lin, speed=1.5)
    hp = HalfPlanes(np.arange(H), np.tile([0.0, -1.0], (H, 1)), np.full(H, -0.5))
    hqp = build(lin, ref, input_lower=np.full((H, 3), -3.0), input_upper=np.full((H, 3), 3.0), halfplanes=[hp])
    qp = hqp.qp()
    qp.check()
    plan = hqp.solve(solver=solver)
    x = np.concatenate([(plan.inputs - lin.inputs).ravel(), plan.slack])
    assert qp.kkt_residual(x) < 1e-5


def test_binding_input_bound_is_respected(lin):
    """A reference far ahead asks for more thrust than allowed: every input stays within [lower, upper]
    and the surge force sits at its bound."""
    ref = reference(lin, speed=2.0)
    lower = np.tile([-1.0, -1.0, -0.5], (H, 1))
    upper = np.tile([3.0, 1.0, 0.5], (H, 1))
    plan = build(lin, ref, input_lower=lower, input_upper=upper).solve()
    assert np.all(plan.inputs >= lower - 1e-9) and np.all(plan.inputs <= upper + 1e-9)
    assert np.sum(np.isclose(plan.inputs[:, 0], 3.0, atol=1e-9)) >= H // 2
    unconstrained = least_squares_inputs(lin, ref)
    assert unconstrained[:, 0].max() > 3.5  # without the bound it would use more


def test_position_half_plane_is_respected_when_feasible(lin):
    """A half-plane east <= 0.3 m (n = [0, -1], b = -0.3) across a reference heading east is met exactly at every
    step with zero slack, and it binds (the unconstrained plan crosses it)."""
    ref = reference(lin, speed=0.5, heading=1.0)
    hp = HalfPlanes(np.arange(H), np.tile([0.0, -1.0], (H, 1)), np.full(H, -0.3))
    free = build(lin, ref).solve()
    assert free.states[1:, 1].max() > 0.5
    plan = build(lin, ref, halfplanes=[hp]).solve()
    assert plan.slack.shape == (2,)  # velocity group, then the half-plane group
    assert np.all(plan.slack < 1e-9)
    assert plan.states[1:, 1].max() <= 0.3 + 1e-8
    assert plan.states[1:, 1].max() >= 0.3 - 1e-6  # it binds


def test_pose_half_plane_acts_on_heading(lin):
    """A three-entry normal constrains the pose: yaw <= 0.1 rad (n = [0, 0, -1]) holds along the plan."""
    ref = reference(lin, heading=0.6)
    hp = HalfPlanes(np.arange(H), np.tile([0.0, 0.0, -1.0], (H, 1)), np.full(H, -0.1))
    plan = build(lin, ref, halfplanes=[hp]).solve()
    assert plan.states[1:, 2].max() <= 0.1 + 1e-8
    assert plan.slack[1] < 1e-9


def test_infeasible_half_plane_is_softened_by_slack(lin):
    """A half-plane the vessel cannot reach in one sample (north >= 5 m at step 1) is violated by exactly the
    slack the QP reports: the QP stays feasible."""
    hp = HalfPlanes(np.array([0]), np.array([[1.0, 0.0]]), np.array([5.0]))
    plan = build(lin, reference(lin), input_lower=np.full((H, 3), -5.0), input_upper=np.full((H, 3), 5.0), halfplanes=[hp]).solve()
    assert plan.slack[1] > 1.0
    assert plan.states[1, 0] + plan.slack[1] == pytest.approx(5.0, abs=1e-7)


def body_frame_offsets(states, centre, yaw) -> np.ndarray:
    """R(yaw)' (P - centre) per step [H, 2]."""
    d = states[1:, :2] - centre
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def test_frame_box_keeps_positions_within_half_widths(lin):
    """A FrameBox around the seed positions, rotated by 0.7 rad, holds |R' (P - centre)| <= half widths on
    both axes at every step (zero slack), although the reference pulls the vessel out of it."""
    _, seed = prediction_matrices(lin)
    yaw = np.full(H, 0.7)
    half = np.array([0.05, 0.02])
    box = FrameBox(seed[:, :2].copy(), yaw, half)
    ref = reference(lin, speed=1.0, heading=-0.5)
    free = build(lin, ref).solve()
    assert np.any(np.abs(body_frame_offsets(free.states, seed[:, :2], yaw)) > 2 * half)
    plan = build(lin, ref, boxes=[box]).solve()
    offsets = body_frame_offsets(plan.states, seed[:, :2], yaw)
    assert np.all(np.abs(offsets) <= half + 1e-8)
    assert np.isclose(np.abs(offsets), half, atol=1e-7).any()  # it binds
    assert plan.slack[-1] < 1e-9


def test_moving_the_box_centre_equals_building_with_it(lin):
    """set_box_centres moves only the box rows' bounds: the QP equals one built with the new centre, and the
    re-solved plan stays within the half widths of the new centre."""
    _, seed = prediction_matrices(lin)
    yaw = np.linspace(0.2, 0.5, H)
    half = np.array([0.04, 0.03])
    ref = reference(lin, speed=0.8)
    hp = HalfPlanes(np.arange(H), np.tile([0.0, -1.0], (H, 1)), np.full(H, -5.0))
    hqp = build(lin, ref, halfplanes=[hp], boxes=[FrameBox(seed[:, :2].copy(), yaw, half)])
    first = hqp.solve()
    moved = seed[:, :2] + np.arange(1, H + 1)[:, None] * np.array([0.03, -0.02])
    hqp.set_box_centres([moved])
    fresh = build(lin, ref, halfplanes=[hp], boxes=[FrameBox(moved, yaw, half)])
    np.testing.assert_allclose(hqp.l, fresh.l, atol=1e-12)
    np.testing.assert_allclose(hqp.u, fresh.u, atol=1e-12)
    np.testing.assert_array_equal(hqp.C, fresh.C)
    plan = hqp.solve()  # warm-started from the first solve
    offsets = body_frame_offsets(plan.states, moved, yaw)
    assert np.all(np.abs(offsets) <= half + 1e-8)
    assert plan.slack[-1] < 1e-9
    np.testing.assert_allclose(plan.inputs, fresh.solve().inputs, atol=1e-8)
    assert np.max(np.abs(plan.inputs - first.inputs)) > 1e-3


def test_consensus_targets_act_as_a_pose_reference(lin):
    """With G = I and c = 0, 1/2 |eta(l) - t_l|_rho^2 is a tracking term: solving with targets t equals a fresh
    QP without consensus whose pose reference is t and pose weight rho."""
    rng = np.random.default_rng(41)
    ref = reference(lin)
    rho = np.array([10.0, 10.0, 50.0])
    targets = ref[:, :3] + rng.normal(size=(H, 3)) * np.array([0.1, 0.1, 0.05])
    term = ConsensusTerm(np.broadcast_to(np.eye(3), (H, 3, 3)).copy(), np.zeros((H, 3)), rho)
    velocity_only = Q.copy()
    velocity_only[:3] = 0.0
    with_consensus = build(lin, ref, tracking_weight=velocity_only, consensus=[term])
    tracking = ref.copy()
    tracking[:, :3] = targets
    weight = Q.copy()
    weight[:3] = rho
    fresh = build(lin, tracking, tracking_weight=weight)
    np.testing.assert_allclose(with_consensus.P, fresh.P, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(with_consensus.qp([targets]).q, fresh.qp().q, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(with_consensus.solve([targets]).inputs, fresh.solve().inputs, atol=1e-8)
    # Moving the targets changes the linear term only: a second solve follows the new targets.
    targets2 = targets + 0.2
    tracking[:, :3] = targets2
    np.testing.assert_allclose(with_consensus.solve([targets2]).inputs, build(lin, tracking, tracking_weight=weight).solve().inputs, atol=1e-8)


def test_consensus_heading_error_is_wrapped(lin):
    """A target heading 2 pi away from another is the same target: the consensus term wraps the yaw error."""
    ref = reference(lin)
    term = ConsensusTerm(np.broadcast_to(np.eye(3), (H, 3, 3)).copy(), np.zeros((H, 3)), np.array([10.0, 10.0, 50.0]))
    hqp = build(lin, ref, consensus=[term])
    targets = ref[:, :3].copy()
    turned = targets.copy()
    turned[:, 2] += 2.0 * np.pi
    np.testing.assert_allclose(hqp.qp([targets]).q, hqp.qp([turned]).q, atol=1e-9)


def test_tracking_heading_error_is_wrapped(lin):
    """A reference heading 2 pi away from another is the same reference: the tracking term wraps the yaw error."""
    ref = reference(lin)
    turned = ref.copy()
    turned[:, 2] += 2.0 * np.pi
    np.testing.assert_allclose(build(lin, ref).q0, build(lin, turned).q0, atol=1e-9)
    assert not np.allclose(build(lin, ref).q0, build(lin, ref + np.array([0, 0, 0.1, 0, 0, 0])).q0, atol=1e-9)  # yaw counts


def test_no_targets_leaves_the_base_linear_term(lin):
    """qp() without targets returns the step's fixed linear term q0 (and a copy of it)."""
    hqp = build(lin, reference(lin))
    q = hqp.qp().q
    np.testing.assert_array_equal(q, hqp.q0)
    q[0] += 1.0
    assert hqp.q0[0] != q[0]


def test_slack_penalty_weights_enter_the_cost(lin):
    """Each slack group's exact penalty w1 s + 1/2 w2 s^2 sits on its slack's diagonal and linear term."""
    hp = HalfPlanes(np.arange(2), np.tile([1.0, 0.0], (2, 1)), np.full(2, -100.0), SlackPenalty(linear=7.0, quadratic=3.0))
    hqp = build(lin, reference(lin), halfplanes=[hp], velocity_penalty=SlackPenalty(linear=11.0, quadratic=5.0))
    n_u = 3 * H
    assert hqp.n_slack == 2
    assert hqp.P[n_u, n_u] == 5.0 and hqp.q0[n_u] == 11.0
    assert hqp.P[n_u + 1, n_u + 1] == 3.0 and hqp.q0[n_u + 1] == 7.0
    np.testing.assert_array_equal(hqp.lb[n_u:], 0.0)


def test_shape_errors_name_the_argument(lin):
    """A reference of the wrong shape is refused, naming the argument."""
    with pytest.raises(ValueError, match="reference_state"):
        build(lin, np.zeros((H - 1, 6)))
    with pytest.raises(ValueError, match="input_upper"):
        build(lin, reference(lin), input_upper=np.zeros((H, 2)))


def test_shifted_drops_the_first_input_and_appends_the_tail():
    """shifted(): the next seed is the plan without its first input, then the tail (zero by default); the
    plan itself is left as it was."""
    inputs = np.arange(12.0).reshape(4, 3)
    original = inputs.copy()
    out = shifted(inputs)
    np.testing.assert_array_equal(out[:-1], inputs[1:])
    np.testing.assert_array_equal(out[-1], 0.0)
    np.testing.assert_array_equal(inputs, original)
    tail = np.array([1.0, -2.0, 0.5])
    np.testing.assert_array_equal(shifted(inputs, tail)[-1], tail)
    np.testing.assert_array_equal(shifted(inputs, tail)[:-1], inputs[1:])


def test_halfplanes_join_widens_position_rows():
    """HalfPlanes.join: position rows are padded to pose rows with a zero yaw entry, in order, one group."""
    a = HalfPlanes(np.array([0, 1]), np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([1.0, 2.0]))
    b = HalfPlanes(np.array([3]), np.array([[0.0, 0.0, 1.0]]), np.array([0.5]))
    joined = HalfPlanes.join([a, HalfPlanes.empty(), b], SlackPenalty(linear=2.0))
    np.testing.assert_array_equal(joined.step, [0, 1, 3])
    np.testing.assert_array_equal(joined.normal, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(joined.bound, [1.0, 2.0, 0.5])
    assert joined.penalty.linear == 2.0
    empty = HalfPlanes.join([HalfPlanes.empty()], SlackPenalty(linear=3.0))
    assert empty.step.shape == (0,) and empty.penalty.linear == 3.0


def test_a_consensus_weight_changed_in_place_equals_the_qp_built_with_it(lin):
    """set_consensus_weight (residual balancing's rho change) gives the Hessian and linear term
    of the QP built with the new weight from the start, for the same targets."""
    ref = reference(lin)
    rng = np.random.default_rng(41)
    G = np.broadcast_to(np.eye(3), (H, 3, 3)).copy()
    G[:, 0, 2] = 0.3  # a formation-like map: the position moves with the yaw
    c = rng.normal(size=(H, 3)) * 0.1
    target = lin.states[1:, :3] + rng.normal(size=(H, 3)) * 0.05
    before, after = np.array([10.0, 10.0, 50.0]), np.array([40.0, 40.0, 200.0])
    changed = build(lin, ref, consensus=[ConsensusTerm(G, c, before)])
    changed.set_consensus_weight(0, after)
    built = build(lin, ref, consensus=[ConsensusTerm(G, c, after)])
    a, b = changed.qp([target]), built.qp([target])
    np.testing.assert_allclose(a.P, b.P, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(a.q, b.q, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(changed.solve([target]).inputs, built.solve([target]).inputs, atol=1e-9)


def test_the_input_rate_term_is_the_least_squares_of_the_changes_from_the_last_input(lin):
    """With a rate weight W and the input applied last, the QP's inputs solve the normal equations of the
    tracking and input terms plus 1/2 sum_l |tau(l) - tau(l-1)|_W^2, tau(-1) the last input."""
    ref = reference(lin)
    W = np.array([2.0, 3.0, 5.0])
    last = np.array([0.7, -0.4, 0.1])
    plan = build(lin, ref, rate_weight=W, last_input=last).solve()
    S, seed = prediction_matrices(lin)
    Sf = S.reshape(6 * H, 3 * H)
    Qf, Rf, Wf = np.tile(Q, H), np.tile(R, H), np.tile(W, H)
    D = np.eye(3 * H) - np.eye(3 * H, k=-3)
    change = D @ lin.inputs.ravel()
    change[:3] -= last
    normal = Sf.T @ (Qf[:, None] * Sf) + np.diag(Rf) + D.T @ (Wf[:, None] * D)
    rhs = -(Sf.T @ (Qf * (seed - ref).ravel())) - Rf * lin.inputs.ravel() - D.T @ (Wf * change)
    expected = lin.inputs + np.linalg.solve(normal, rhs).reshape(H, 3)
    np.testing.assert_allclose(plan.inputs, expected, rtol=1e-8, atol=1e-8)
    without = build(lin, ref).solve()
    assert np.max(np.abs(plan.inputs - without.inputs)) > 1e-2  # the term acts
    heavy = build(lin, ref, rate_weight=np.full(3, 1e8), last_input=last).solve()
    np.testing.assert_allclose(heavy.inputs, np.tile(last, (H, 1)), atol=1e-3)  # held at the last input


def test_an_unknown_last_input_measures_the_first_change_from_the_seed(lin):
    """last_input None (not known: a restart, a command not applied) is the seed's first input."""
    ref = reference(lin)
    W = np.array([2.0, 3.0, 5.0])
    unknown = build(lin, ref, rate_weight=W).solve()
    seeded = build(lin, ref, rate_weight=W, last_input=lin.inputs[0]).solve()
    np.testing.assert_allclose(unknown.inputs, seeded.inputs, atol=1e-10)
