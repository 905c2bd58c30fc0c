"""The object's velocity stays in Table 2's box whatever its plan trades against it:
the box's slack is dearer than a clearance's, the planned sideslip limit is a
preference with a clearance's price, and the first force of every plan passes a
velocity filter on the nonlinear model before it is allocated."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cfot.config import load_config
from cfot.optim.avoidance import Encounter, ObstacleForecast
from cfot.plant.vessel import ASV_LIMITS, OBJECT_LIMITS
from cfot.coordinator.object_mpc import ObjectController, ObjectSettings, formation_poses
from cfot.world import build_coordinator, build_world, rest_offsets


@pytest.fixture(scope="module")
def world():
    return build_world(load_config("rotterdam"))


@pytest.fixture(scope="module")
def coordinator(world):
    return build_coordinator(world)


@pytest.fixture(scope="module")
def coupled_world():
    """Rotterdam, towline configuration, on the coupled plant: where the turn's margin applies."""
    return build_world(load_config("rotterdam", "towline", "coupled"))


@pytest.fixture(scope="module")
def coupled_coordinator(coupled_world):
    return build_coordinator(coupled_world)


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
    ctrl.prepare(lin, reference, seed, offsets, ObstacleForecast([disc], none, none, np.zeros(0)))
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
    ctrl.prepare(lin, reference, np.zeros((H, 3)), offsets, ObstacleForecast([], none, none, np.zeros(0)))
    plan = ctrl.solve(formation_poses(reference[:, :3], offsets))
    u, r = plan.states[1:, 3], plan.states[1:, 5]
    fastest = max(float(np.max(u - r * offsets[0, i, 1])) for i in range(offsets.shape[1]))
    assert fastest <= ASV_LIMITS.velocity_max[0] + 1e-6, f"an ASV would need {fastest:.4f} m/s"


def _coming_to_rest_while_turning(world, ctrl, speed: float = 0.02):
    """Prepare ``ctrl`` for an object making way at ``speed`` and turning to port at 0.004 rad/s,
    its reference at rest 1 cm ahead and turned 0.05 rad further to port: it has to stop
    while it still turns, with ASV 2 (to port) on the inside of the turn. Returns the
    state, the ASVs' offsets [H, N, 2] and the ASVs' targets."""
    H = ctrl.horizon
    state = np.array([0.0, 0.0, 0.0, speed, 0.0, -0.004])
    lin = ctrl.linearise(state, np.zeros((H, 3)))
    reference = np.zeros((H, 6))
    reference[:, 0] = 0.01
    reference[:, 2] = -0.05
    offsets = np.broadcast_to(rest_offsets(world), (H, world.geometry.n_asv, 2))
    none = np.zeros((0, H, 2))
    ctrl.prepare(lin, reference, np.zeros((H, 3)), offsets, ObstacleForecast([], none, none, np.zeros(0)))
    return state, offsets, formation_poses(reference[:, :3], offsets)


def _inside_surge(states: np.ndarray, offsets: np.ndarray, margin: float) -> float:
    """The least u - (1 + margin) r o_y over the states [K, 6] and the ASVs at offsets [N, 2]."""
    u, r = states[:, 3], states[:, 5]
    return min(float(np.min(u - (1.0 + margin) * r * oy)) for oy in offsets[:, 1])


def test_an_object_coming_to_rest_while_turning_plans_to_stop_turning_first(coupled_world, coupled_coordinator):
    """The inside ASV's surge u - r o_y is planned at least ``turn_margin`` |r o_y| above
    zero, so that the object stops turning before it stops, and an error in its yaw rate
    does not take that ASV astern (Rotterdam's coupled plant in a current from the east:
    the lines turned the object 30 % faster than planned as it came to rest, and ASV 2
    arrived at -0.0005 m/s). Without the margin the same plan is at zero or below."""
    ctrl = coupled_coordinator.controller
    margin = ctrl.settings.turn_margin
    assert margin > 0.0
    state, offsets, targets = _coming_to_rest_while_turning(coupled_world, ctrl)
    plan = ctrl.solve(targets)
    assert _inside_surge(plan.states[1:], offsets[0], margin) >= -1e-6
    assert np.abs(plan.states[-1, 3:]).max() < 0.005, f"the object should come to rest: {plan.states[-1, 3:]}"
    bare = ObjectController(ctrl.model, ctrl.force_lower, ctrl.force_upper, replace(ctrl.settings, turn_margin=0.0))
    _, _, targets = _coming_to_rest_while_turning(coupled_world, bare)
    unguarded = bare.solve(targets)
    assert _inside_surge(unguarded.states[1:], offsets[0], margin) < -1e-4, "the case should need the margin"


def test_the_object_filter_keeps_the_inside_asv_ahead_one_sample_on(coupled_world, coupled_coordinator):
    """A braking force that keeps the object's own surge in Table 2's box but would, on the
    object's model, put the inside ASV's formation point within the turn's margin of going
    astern is changed until it does not; a force that keeps it clear is passed unchanged."""
    ctrl = coupled_coordinator.controller
    margin = ctrl.settings.turn_margin
    state, offsets, _ = _coming_to_rest_while_turning(coupled_world, ctrl, speed=0.016)
    braking = np.array([ctrl.force_lower[0], 0.0, 0.0])
    assert ctrl.model.step(state, braking)[3] > 0.0, "the object's own surge stays in its box"
    assert _inside_surge(ctrl.model.step(state, braking)[None], offsets[0], margin) < 0.0
    filtered = ctrl.filtered(state, braking)
    assert filtered.corrected and filtered.feasible
    assert _inside_surge(ctrl.model.step(state, filtered.tau)[None], offsets[0], margin) >= 0.0
    assert np.all(filtered.tau >= ctrl.force_lower - 1e-9) and np.all(filtered.tau <= ctrl.force_upper + 1e-9)
    coasting = np.zeros(3)
    assert _inside_surge(ctrl.model.step(state, coasting)[None], offsets[0], margin) > 0.0
    kept = ctrl.filtered(state, coasting)
    assert not kept.corrected
    np.testing.assert_array_equal(kept.tau, coasting)


def test_with_the_stop_eased_the_object_filter_halves_at_most_its_own_and_the_inside_asvs_surge(coupled_world, coupled_coordinator):
    """On the coupled plant (stop_easing 0.5) full braking is changed so that, one sample on, the object's
    surge and the inside ASV's formation surge (with the turn's margin) are each at least half of what
    they are now, not merely at or above zero."""
    ctrl = coupled_coordinator.controller
    margin, easing = ctrl.settings.turn_margin, ctrl.stop_easing
    assert easing == 0.5
    state, offsets, _ = _coming_to_rest_while_turning(coupled_world, ctrl, speed=0.016)
    braking = np.array([ctrl.force_lower[0], 0.0, 0.0])
    now_inside = _inside_surge(state[None], offsets[0], margin)
    assert _inside_surge(ctrl.model.step(state, braking)[None], offsets[0], margin) < easing * now_inside
    after = ctrl.model.step(state, ctrl.filtered(state, braking).tau)
    assert after[3] >= easing * state[3] - 1e-6
    assert _inside_surge(after[None], offsets[0], margin) >= easing * now_inside - 1e-6


def test_the_turns_margin_applies_on_the_plants_it_names():
    """By default on the coupled plant only: the ideal plant's object follows the controllers'
    model, so it has no yaw error for the margin to cover. A scenario's [object] table can
    name either plant, both or none; anything else is refused, naming the key."""
    assert build_coordinator(build_world(load_config("rotterdam", "towline", "coupled"))).controller.settings.turn_margin == 1.0
    assert build_coordinator(build_world(load_config("rotterdam", "towline", "ideal"))).controller.settings.turn_margin == 0.0
    settings = ObjectSettings(turn_margin=0.7, turn_margin_plants="both")
    assert settings.on_plant("ideal").turn_margin == 0.7 and settings.on_plant("coupled").turn_margin == 0.7
    assert ObjectSettings(turn_margin_plants="none").on_plant("coupled").turn_margin == 0.0
    with pytest.raises(ValueError, match="turn_margin_plants"):
        ObjectSettings(turn_margin_plants="sometimes")
    with pytest.raises(ValueError, match="turn_margin"):
        ObjectSettings(turn_margin=-1.0)
