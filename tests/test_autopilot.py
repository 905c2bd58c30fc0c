"""The vessel's own autopilot (plant/autopilot.py): it follows the last plan, then holds station."""

from __future__ import annotations

import numpy as np
import pytest

from cfot.plant.autopilot import Autopilot
from cfot.plant.discrete import DiscreteModel
from cfot.plant.simulator import saturated_thrust
from cfot.plant.vessel import CYBERSHIP_II, Hull

MODEL = DiscreteModel(Hull(CYBERSHIP_II, "linear"), 1.0)
CYBERSHIP_II_STEADY = Hull(CYBERSHIP_II, "linear").steady_force(np.array([0.5, 0.0, 0.0]))  # cruising at 0.5 m/s


def sail(pilot: Autopilot, x: np.ndarray, steps: int) -> np.ndarray:
    """The states [steps+1, 6] of an ASV driven by ``pilot`` alone, its thrust saturated as the plant does."""
    out = [x]
    for _ in range(steps):
        tau, _ = saturated_thrust(pilot.input(out[-1])[None], np.zeros((1, 3)))
        out.append(MODEL.step(out[-1], tau[0]))
    return np.array(out)


def plan_from(x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    states = [x0]
    for u in inputs:
        states.append(MODEL.step(states[-1], u))
    return np.array(states)


def test_it_follows_the_plan_it_was_given_from_a_vessel_pushed_off_it():
    """A plan that accelerates ahead and turns (10 s), the vessel starting 0.2 m and 0.1 rad off it:
    the vessel ends within 5 cm of the plan's end, where played open loop it would drift farther off."""
    x0 = np.array([0.0, 0.0, 0.0, 0.2, 0.0, 0.0])
    inputs = np.column_stack([np.full(10, 1.0), np.zeros(10), np.full(10, 0.05)])
    plan = plan_from(x0, inputs)
    pilot = Autopilot(MODEL)
    pilot.give(plan, inputs)
    start = x0 + np.array([0.2, -0.1, 0.1, 0.0, 0.0, 0.0])
    followed = sail(pilot, MODEL.step(start, inputs[0]), 8)  # its command of step 0 applied, then silence
    open_loop = plan_from(start, inputs)
    miss = np.hypot(*(followed[-1, :2] - plan[9, :2]))
    assert miss < 0.05
    assert miss < 0.5 * np.hypot(*(open_loop[9, :2] - plan[9, :2]))


def test_past_the_plan_it_holds_station_at_the_plans_end():
    """A plan that ends moving at 0.3 m/s: 60 s after it ran out, the vessel is at rest within 0.2 m and
    0.05 rad of the plan's last pose."""
    x0 = np.array([5.0, -3.0, 0.4, 0.3, 0.0, 0.0])
    inputs = np.tile([0.6, 0.0, 0.0], (10, 1))
    plan = plan_from(x0, inputs)
    pilot = Autopilot(MODEL)
    pilot.give(plan, inputs)
    path = sail(pilot, x0, 70)
    assert np.hypot(*(path[-1, :2] - plan[-1, :2])) < 0.2
    assert abs(path[-1, 2] - plan[-1, 2]) < 0.05
    assert np.abs(path[-1, 3:]).max() < 0.02


def test_without_a_plan_it_gives_nothing_and_a_plan_that_is_not_finite_is_not_taken():
    pilot = Autopilot(MODEL)
    assert not pilot.engaged and np.array_equal(pilot.input(np.zeros(6)), np.zeros(3))
    states, inputs = np.zeros((11, 6)), np.zeros((10, 3))
    pilot.give(states, inputs)
    bad = states.copy()
    bad[3, 0] = np.nan
    pilot.give(bad, inputs)
    assert np.isfinite(pilot.input(np.zeros(6))).all()


def test_a_plan_that_came_late_is_followed_from_where_the_vessel_is_along_it():
    """A command of step j read at step j+3: the autopilot's next input is the plan's input 3 (with feedback
    about the plan's state 3), as if the plan had been given on time and followed since."""
    x0 = np.array([0.0, 0.0, 0.0, 0.2, 0.0, 0.0])
    inputs = np.column_stack([np.linspace(0.2, 1.0, 10), np.zeros(10), np.full(10, 0.02)])
    plan = plan_from(x0, inputs)
    on_time, late = Autopilot(MODEL), Autopilot(MODEL)
    on_time.give(plan, inputs)
    for _ in range(2):
        on_time.input(plan[1])
    late.give(plan, inputs, elapsed=2)
    assert np.allclose(late.input(plan[3]), on_time.input(plan[3]))
    assert np.allclose(late.input(plan[4]), inputs[4], atol=1e-6)  # on the plan: its input, no correction
    with pytest.raises(ValueError, match="ahead"):
        late.give(plan, inputs, elapsed=-1)


def test_it_keeps_its_place_in_the_formation_while_the_object_brakes_where_a_stale_plan_would_run_on():
    """The object at 0.5 m/s braking at 0.02 m/s^2, the ASV abeam at its offset (0, -0.6275): over 8 steps
    without a command the autopilot keeps it within 3 cm of its formation point; following the plan it was
    given before the object began to brake (on at 0.5 m/s) it ends more than 0.25 m ahead of it."""
    offset = np.array([0.0, -0.6275])
    obj = np.array([[0.0, 0.0, 0.0, 0.5 - 0.02 * k, 0.0, 0.0] for k in range(10)])
    obj[:, 0] = np.concatenate([[0.0], np.cumsum(0.5 * (obj[:-1, 3] + obj[1:, 3]))])
    x0 = np.array([0.0, -0.6275, 0.0, 0.5, 0.0, 0.0])
    cruise = np.tile(CYBERSHIP_II_STEADY, (10, 1))
    stale = plan_from(x0, cruise)
    keeping, following = Autopilot(MODEL), Autopilot(MODEL)
    for pilot in (keeping, following):
        pilot.give(stale, cruise)
    x_keep, x_follow = x0.copy(), x0.copy()
    for k in range(1, 9):
        x_keep = MODEL.step(x_keep, saturated_thrust(keeping.keep_formation(x_keep, obj[k - 1], offset, np.array([-0.02, 0.0, 0.0]))[None], np.zeros((1, 3)))[0][0])
        x_follow = MODEL.step(x_follow, saturated_thrust(following.input(x_follow)[None], np.zeros((1, 3)))[0][0])
    point = obj[8, :2] + offset
    assert np.hypot(*(x_keep[:2] - point)) < 0.03
    assert x_follow[0] - point[0] > 0.25
    assert keeping.elapsed == following.elapsed == 8  # a plan that comes late is placed alike
