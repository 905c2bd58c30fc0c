"""The object's MPC keeps each ASV's formation point off the obstacles with the rows the ASV makes for itself.

Where the two differed, the negotiation had no pose to agree on: harbour 100122 (a vessel
overtaking through the start area) ran 4 of its 275 steps to the iteration cap (0, 2, 6,
7). The object planned its ASVs with its own margin (0.15 m, the ASVs' is 0.1 m), and a
moving vessel's across-track row, which starts where the prediction comes within the
clearance plus ``moving_reach``, existed for one and not for the other (at step 7, 0.3 m
inside what ASV 0 had); planned with the ASVs' margin, steps 2, 6 and 7 converge. At the
first step the ASV made its rows about its seed at rest, the object about its moving
plan (1.3 m apart).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cfot.config import config_from_scenario
from cfot.optim.avoidance import Clearances
from cfot.plant.scenario import MovingObstacle, Scenario
from cfot.simulation import build, initial_states, open_step

# Harbour 100122 of ``cfot study campaign --seed 1``: a vessel overtakes along the first leg
# from 11.4 m astern and another crosses ahead (tests/test_passage.py's OVERTAKEN_AT_THE_START).
ROUTE = ((-7.82, 46.76), (2.84, 44.05), (61.33, 98.3))
VESSELS = (
    MovingObstacle(start=(2.29, 41.74), end=(-18.83, 63.01), speed=0.381, depart=0.0, radius=0.4),
    MovingObstacle(start=(-18.75, 49.91), end=(15.79, 40.45), speed=0.5, depart=0.0, radius=0.72),
)


def overtaken(asv_changes: dict | None = None):
    scenario = Scenario(name="overtaken", dt=1.0, speed=0.449, waypoints=ROUTE, moving_obstacles=VESSELS)
    config = config_from_scenario(scenario)
    if asv_changes:
        config = dataclasses.replace(config, asv=dataclasses.replace(config.asv, **asv_changes))
    return build(config)


@pytest.fixture
def calls(monkeypatch):
    """Every ``Clearances.rows`` call: (clearances, positions, safety, (static rows, moving rows))."""
    made = []
    rows = Clearances.rows

    def spy(self, predicted, obstacles, safety, penalty):
        out = rows(self, predicted, obstacles, safety, penalty)
        made.append((self, np.array(predicted), safety, out))
        return out

    monkeypatch.setattr(Clearances, "rows", spy)
    return made


@pytest.mark.parametrize("asv_changes", [None, {"clearance_margin": 0.25, "moving_reach": 4.0, "bow_time": 8.0}])
def test_the_coordinator_plans_the_asvs_with_their_own_clearances(asv_changes):
    sim = overtaken(asv_changes)
    assert sim.coordinator.controller.asv_clearances == sim.config.asv.clearances()
    assert all(asv.settings.clearances() == sim.config.asv.clearances() for asv in sim.asvs)


@pytest.mark.parametrize("asv_changes", [None, {"clearance_margin": 0.25}])
def test_at_the_first_step_each_asv_has_the_rows_the_object_planned_for_it(calls, asv_changes):
    sim = overtaken(asv_changes)
    obj, asvs, _ = initial_states(sim)
    open_step(sim, 0.0, obj, asvs, [None] * len(asvs))
    sim.coordinator.prepare()  # the object's QP (its first iteration would build it)
    asv_safety = sim.asvs[0].limits.safety_distance
    made = [c for c in calls if c[2] == asv_safety]
    assert len(made) == 2 * len(asvs)  # each ASV's own, then the object's for each formation point
    own, planned = made[: len(asvs)], made[len(asvs) :]
    moving_rows = 0
    for (c_obj, at_obj, _, rows_obj), (c_asv, at_asv, _, rows_asv) in zip(planned, own):
        assert c_obj == c_asv
        assert np.allclose(at_obj, at_asv, atol=1e-9)  # about the poses the opening word expects
        for a, b in zip(rows_obj, rows_asv):
            assert np.array_equal(a.step, b.step)
            assert np.allclose(a.normal, b.normal) and np.allclose(a.bound, b.bound)
        moving_rows += rows_asv[1].step.shape[0]
    assert moving_rows > 0  # the overtaking vessel is within reach of some formation point: the rows are not vacuous
