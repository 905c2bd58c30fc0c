"""A stop eased on the coupled plant (``RunSettings.stop_easing``): the velocity filters keep each
surge one sample on at least that fraction of what it is now, and the short tow that ended with its
vessels astern by a fraction of a mm/s in its last sample now comes to rest without going astern."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cfot.config import RunSettings, config_from_scenario, load_config
from cfot.optim.velocity_filter import easing_rows, filter_velocity
from cfot.outcome import Limits, judge
from cfot.plant.discrete import DiscreteModel
from cfot.plant.scenario import load_scenario
from cfot.plant.vessel import ASV_LIMITS, CYBERSHIP_II, Hull
from cfot.simulation import build, run
from cfot.world import build_agent, build_coordinator, build_world

LO, HI = -np.asarray(ASV_LIMITS.force_max, float), np.asarray(ASV_LIMITS.force_max, float)


@pytest.fixture(scope="module")
def model() -> DiscreteModel:
    return DiscreteModel(Hull(CYBERSHIP_II, "linear"), 1.0)


def test_a_brake_that_would_stop_the_vessel_within_a_sample_is_eased(model):
    """Moving at 0.1 m/s, full astern thrust would take the surge below half of it in one sample: with an
    easing of 0.5 the filter changes the input so that the model's next surge is 0.05 m/s; without it,
    only u >= 0 is held."""
    state = np.array([0.0, 0.0, 0.0, 0.1, 0.0, 0.0])
    brake = np.array([-10.0, 0.0, 0.0])
    assert model.step(state, brake)[3] < 0.05
    rows = easing_rows(np.array([[1.0, 0.0, 0.0]]), state[3:], 0.5)
    eased = filter_velocity(model, state, brake, LO, HI, ASV_LIMITS.velocity_min, ASV_LIMITS.velocity_max, rows=rows)
    assert eased.corrected and eased.feasible
    assert model.step(state, eased.tau)[3] == pytest.approx(0.05, abs=1e-5)
    plain = filter_velocity(model, state, brake, LO, HI, ASV_LIMITS.velocity_min, ASV_LIMITS.velocity_max)
    assert model.step(state, plain.tau)[3] < 0.01


def test_a_gentle_brake_and_a_vessel_at_rest_are_left_alone(model):
    """An input whose next surge is above the eased bound passes unchanged; at rest or astern the rows ask
    nothing (their bound is zero times the speed)."""
    state = np.array([0.0, 0.0, 0.0, 0.1, 0.0, 0.0])
    gentle = np.array([-0.5, 0.0, 0.0])
    assert model.step(state, gentle)[3] > 0.06
    rows = easing_rows(np.array([[1.0, 0.0, 0.0]]), state[3:], 0.5)
    out = filter_velocity(model, state, gentle, LO, HI, ASV_LIMITS.velocity_min, ASV_LIMITS.velocity_max, rows=rows)
    assert not out.corrected
    np.testing.assert_array_equal(out.tau, gentle)
    np.testing.assert_array_equal(easing_rows(np.array([[1.0, 0.0, 0.0], [1.0, 0.0, -0.6]]), np.array([-0.01, 0.0, 0.1]), 0.5).lower, [0.0, 0.0])


def test_the_easing_applies_on_the_plants_it_names():
    assert RunSettings().stop_easing_on("coupled") == 0.5
    assert RunSettings().stop_easing_on("ideal") == 0.0
    assert RunSettings(stop_easing_plants="both").stop_easing_on("ideal") == 0.5
    assert RunSettings(stop_easing_plants="none").stop_easing_on("coupled") == 0.0
    for key, value in (("stop_easing", 1.0), ("stop_easing", -0.1), ("stop_easing", float("nan")), ("stop_easing_plants", "sometimes")):
        with pytest.raises(ValueError, match=key):
            RunSettings(**{key: value})


@pytest.mark.parametrize("plant, easing", [("coupled", 0.5), ("ideal", 0.0)])
def test_the_controllers_are_given_the_plants_easing(plant, easing):
    w = build_world(config_from_scenario(load_scenario("rotterdam"), "towline", plant))
    assert build_coordinator(w).controller.stop_easing == easing
    assert build_agent(w, 0).stop_easing == easing


# Campaign harbour 100000 (cfot.campaign.generate.generate(100000)): one leg of 10.9 m, nothing in the way.
SHORT_TOW = """\
name = "short_tow"
dt = 1.0
speed = 0.429
waypoints = [[-3.15, 49.75], [-7.79, 59.6]]
"""


def test_a_short_tow_on_the_coupled_plant_comes_to_rest_without_going_astern(tmp_path):
    """Towline configuration, coupled plant: with the stop eased the run is reached, no ASV and not the object
    astern in any sample; with the easing off the same tow ends with ASV 3 and the object astern in its last
    sample (-0.8 and -1.0 mm/s)."""
    scenario = tmp_path / "short_tow.toml"
    scenario.write_text(SHORT_TOW)
    config = load_config(str(scenario), "towline", "coupled")
    goal = config.scenario.waypoints_array()[-1]
    eased = run(build(config))
    verdict = judge(eased, goal, Limits.of(config))
    assert verdict.outcome == "reached", verdict
    assert eased["asv_state"][:, :, 3].min() >= -1e-6 and eased["object_state"][:, 3].min() >= -1e-6
    off = dataclasses.replace(config, run=dataclasses.replace(config.run, stop_easing_plants="none"))
    cut = run(build(off))
    assert {"asv_surge_negative", "object_velocity"} <= set(judge(cut, goal, Limits.of(off)).violations)
