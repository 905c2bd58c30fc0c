"""An ASV keeps off the others where the formation carries them: within a step the
coordinator's plan may swerve, and the others, told the same swerve, keep their places
about the object; the separation rows follow them (``AsvController._carry_others``)
instead of holding the ASV off where they would have been, which stalled the
negotiation at its cap."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from cfot.campaign.generate import GeneratorSettings, generate
from cfot.campaign.toml import scenario_toml
from cfot.config import config_from_scenario
from cfot.optim.avoidance import carried, separation_rows
from cfot.optim.mpc import HalfPlanes
from cfot.plant.scenario import parse_scenario
from cfot.simulation import build, run


def test_positions_keep_their_place_in_the_object_frame_of_each_step():
    old = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    positions = np.array([[-1.0, 0.5], [0.0, 0.5], [1.0, 0.5]])  # 1 m astern, 0.5 m to starboard
    np.testing.assert_allclose(carried(positions, old, old), positions)
    moved = old + np.array([0.0, 2.0, 0.0])  # the object 2 m to the east, heading north still
    np.testing.assert_allclose(carried(positions, old, moved), positions + [0.0, 2.0])
    turned = old.copy()
    turned[:, 2] = np.pi / 2  # heading east: astern is west, starboard is south
    np.testing.assert_allclose(carried(positions, old, turned), old[:, :2] + [-0.5, -1.0], atol=1e-12)


def test_each_separation_row_names_the_vessel_it_keeps_off():
    me = np.array([[0.0, 0.0], [1.0, 0.0]])
    near = np.array([[0.0, 0.8], [1.0, 0.8]])
    far = np.array([[50.0, 0.0], [51.0, 0.0]])
    also_near = np.array([[0.0, -0.9], [1.0, -0.9]])
    rows, whose = separation_rows(me, [near, far, also_near], 0.6275)
    assert isinstance(rows, HalfPlanes)
    assert whose.tolist() == [0, 0, 2, 2]
    assert rows.step.tolist() == [0, 1, 0, 1]


def _harbour(seed: int):
    drawn = generate(seed, GeneratorSettings())
    return parse_scenario(tomllib.loads(scenario_toml(drawn.scenario)), f"{seed}.toml")


@pytest.mark.parametrize("configuration", ["constant"])  # towline: the same at step 24 (10 s more of the suite)
def test_a_swerve_for_a_vessel_met_head_on_is_agreed_without_running_to_the_cap(configuration):
    """Campaign harbour 100148: the object's plan swerves to port at step 24 as the vessel's
    rows come within reach. ASV 1 was held off where ASV 3 would have been had the object gone
    straight on (0.67 m of separation slack) and the step ran to the 20-iteration cap."""
    scenario = _harbour(100148)
    results = run(build(config_from_scenario(scenario, configuration=configuration)))
    assert bool(results["reached_goal"])
    swerve = results["admm_iterations"][20:30]  # (the towline configuration has later steps at the
    # cap where a residual stalls just above its tolerance with no row in the way: not this)
    assert swerve.max() < 20, f"steps at the cap: {(20 + np.nonzero(swerve >= 20)[0]).tolist()}"
