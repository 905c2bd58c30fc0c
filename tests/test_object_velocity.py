"""The object's velocity stays in Table 2's box whatever its plan trades against it:
the box's slack is dearer than a clearance's, the planned sideslip limit is a
preference with a clearance's price, and the first force of every plan passes a
velocity filter on the nonlinear model before it is allocated."""

from __future__ import annotations

import numpy as np
import pytest

from cfot.config import load_config
from cfot.optim.avoidance import Encounter
from cfot.plant.vessel import ASV_LIMITS, OBJECT_LIMITS
from cfot.coordinator.object_mpc import formation_poses
from cfot.world import build_coordinator, build_world, rest_offsets


@pytest.fixture(scope="module")
def world():
    return build_world(load_config("rotterdam"))


@pytest.fixture(scope="module")
def coordinator(world):
    return build_coordinator(world)


def test_a_force_that_would_take_the_object_astern_is_changed_to_stop_it_at_zero(coordinator):
    ctrl = coordinator.controller
    state = np.array([0.0, 0.0, 0.0, 0.01, 0.0, 0.0])  # making way slowly, heading north
    braking = np.array([ctrl.force_lower[0], 0.0, 0.0])  # the hardest braking: astern within a sample
    assert ctrl.model.step(state, braking)[3] < 0.0
    filtered = ctrl.filtered(state, braking)
    assert filtered.corrected and filtered.feasible
    assert ctrl.model.step(state, filtered.tau)[3] >= 0.0
    assert np.all(filtered.tau >= ctrl.force_lower - 1e-9) and np.all(filtered.tau <= ctrl.force_upper + 1e-9)
    ahead = np.array([2.0, 0.0, 0.0])
    kept = ctrl.filtered(state, ahead)
    assert not kept.corrected
    np.testing.assert_array_equal(kept.tau, ahead)


def test_a_disc_the_object_could_clear_only_by_going_astern_is_entered_rather_than_the_velocity_box(world, coordinator):
    """A disc 1 m inside the object's clearance, dead ahead, and the object sliding sideways
    faster than the planned sideslip limit: the plan may not go astern to clear the disc
    (u >= 0, Table 2), nor may an ASV at its formation place, so the slack goes to the
    disc's rows and the sideslip's, not to the velocity box. (When one slack held the box
    and the sideslip limit together, the sideslip's excess let the surge go astern by as
    much at no further cost.)"""
    ctrl = coordinator.controller
    H = ctrl.horizon
    state = np.array([0.0, 0.0, 0.0, 0.05, 0.3, 0.0])
    seed = np.zeros((H, 3))
    lin = ctrl.linearise(state, seed)
    reference = np.tile(lin.states[:1], (H, 1))  # hold the pose
    radius = 0.5
    disc = Encounter(centre=np.array([OBJECT_LIMITS.safety_distance + radius - 1.0, 0.0]), radius=radius, tangent=np.array([1.0, 0.0]), side=1.0)
    offsets = np.broadcast_to(rest_offsets(world), (H, world.geometry.n_asv, 2))
    none = np.zeros((0, H, 2))
    ctrl.prepare(lin, reference, seed, offsets, [disc], none, none, np.zeros(0))
    targets = formation_poses(lin.states[1:, :3], offsets)  # the ASVs where the seed puts them
    plan = ctrl.solve(targets)
    velocity, discs, formation_velocity, sideslip = plan.slack[0], plan.slack[1], plan.slack[4], plan.slack[5]
    assert sideslip > 0.1, f"the sideslip rows should carry the slack: {plan.slack}"
    assert discs > 0.1, f"the disc's rows should carry the slack: {plan.slack}"
    assert velocity <= 1e-6 and formation_velocity <= 1e-6, f"the velocity rows' slack was used: {plan.slack}"
    assert plan.states[1:, 3].min() >= -1e-6, "the plan went astern"


def test_the_plan_keeps_every_asv_within_its_speed_on_the_outside_of_a_turn(world, coordinator):
    """The reference asks for the object's top speed while it turns: the ASV on the outside
    of the turn, at u - r o_y, would need more than its own top speed (Table 2), so the plan
    makes way slower (harbour 100207: ASV 2 held at 0.7 m/s, the formation 2.7 cm off)."""
    ctrl = coordinator.controller
    H = ctrl.horizon
    u_max = OBJECT_LIMITS.velocity_max[0]
    state = np.array([0.0, 0.0, 0.0, u_max - 0.02, 0.0, 0.0])
    lin = ctrl.linearise(state, np.zeros((H, 3)))
    reference = np.zeros((H, 6))
    reference[:, 0] = u_max * np.arange(1, H + 1)  # straight ahead at top speed ...
    reference[:, 2] = -0.03 * np.arange(1, H + 1)  # ... turning to port, ASVs to starboard on the outside
    reference[:, 3], reference[:, 5] = u_max, -0.03
    offsets = np.broadcast_to(rest_offsets(world), (H, world.geometry.n_asv, 2))
    none = np.zeros((0, H, 2))
    ctrl.prepare(lin, reference, np.zeros((H, 3)), offsets, [], none, none, np.zeros(0))
    plan = ctrl.solve(formation_poses(reference[:, :3], offsets))
    u, r = plan.states[1:, 3], plan.states[1:, 5]
    fastest = max(float(np.max(u - r * offsets[0, i, 1])) for i in range(offsets.shape[1]))
    assert fastest <= ASV_LIMITS.velocity_max[0] + 1e-6, f"an ASV would need {fastest:.4f} m/s"
