"""A steady current ([environment]): it acts on every hull through the hull's velocity
relative to the water, in both plants, and only the plant knows it."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from cfot.config import config_from_scenario, load_config
from cfot.plant.discrete import DiscreteModel
from cfot.plant.environment import EnvironmentSettings
from cfot.plant.scenario import ScenarioError, parse_scenario
from cfot.plant.vessel import CYBERSHIP_II, Hull, froude_scaled
from cfot.world import build_plant, build_world, initial_states, plant_models, rest_offsets

ROTTERDAM = Path(__file__).resolve().parents[1] / "plant" / "scenarios" / "rotterdam.toml"


def rotterdam_with(environment: dict, tmp_path: Path, plant: str = "ideal", configuration: str = "towline"):
    import tomllib

    data = tomllib.loads(ROTTERDAM.read_text())
    data["environment"] = environment
    return config_from_scenario(parse_scenario(data, str(tmp_path / "current.toml")), configuration, plant)


def body_current(yaw: float, current: tuple[float, float]) -> np.ndarray:
    """nu_c = R(yaw)' V_c: the water's velocity in the body frame (surge, sway, 0)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * current[0] + s * current[1], -s * current[0] + c * current[1], 0.0])


@pytest.mark.parametrize(
    "direction, expected", [(0.0, (1.0, 0.0)), (90.0, (0.0, 1.0)), (180.0, (-1.0, 0.0)), (270.0, (0.0, -1.0))]
)
def test_the_direction_is_where_the_water_flows_clockwise_from_north(direction, expected):
    """NED: x north, y east; 90 deg is a current flowing to the east."""
    np.testing.assert_allclose(EnvironmentSettings(0.05, direction).current_ned, 0.05 * np.array(expected), atol=1e-15)


@pytest.mark.parametrize(
    "table, message",
    [
        ({"current_speed": -0.01}, "current_speed must be"),
        ({"current_speed": 2.0}, "current_speed must be"),
        ({"current_direction": 360.0}, "current_direction must be"),
        ({"current_direction": "north"}, r"\[environment\].current_direction: expected a finite number"),
        ({"current_knots": 1.0}, r"\[environment\].current_knots: unknown key"),
    ],
)
def test_a_bad_environment_is_refused_naming_the_file_and_the_key(table, message, tmp_path):
    with pytest.raises(ScenarioError, match=message) as err:
        rotterdam_with(table, tmp_path)
    assert "current.toml" in str(err.value)


def test_without_a_current_the_plant_moves_the_hulls_exactly_as_before(tmp_path):
    """A zero current is no current: the plant's models are the controllers' own, and a
    step of each plant is the same to the last bit as with no [environment] table."""
    for kind in ("ideal", "coupled"):
        plain = build_world(load_config("rotterdam", "towline", kind))
        zero = build_world(rotterdam_with({"current_speed": 0.0, "current_direction": 45.0}, tmp_path, kind))
        assert plant_models(zero) == (zero.object_model, zero.asv_model)
        obj, asvs = initial_states(plain, rest_offsets(plain))
        tau = np.array([[1.0, 0.5, 0.1], [2.0, -0.5, 0.0], [0.5, 0.0, -0.1]])
        tow = np.array([[2.0, 1.0, 0.0], [2.0, -1.0, 0.0], [4.0, 0.0, 0.0]])
        a = build_plant(plain).step(obj, asvs, np.array([5.0, 0.0, 0.0]), tau, tow)
        b = build_plant(zero).step(obj, asvs, np.array([5.0, 0.0, 0.0]), tau, tow)
        assert np.array_equal(a.object_state, b.object_state) and np.array_equal(a.asv_states, b.asv_states)


@pytest.mark.parametrize("hull", [Hull(CYBERSHIP_II), Hull(froude_scaled(CYBERSHIP_II, 2.0, "object"), "nonlinear")], ids=["asv", "object"])
def test_a_hull_at_rest_in_the_water_drifts_with_it(hull):
    """No thrust, at rest relative to the water: the hull moves with the current over the
    ground, its heading unchanged, for a minute, whatever its heading."""
    current = EnvironmentSettings(0.05, 200.0).current_ned
    model = DiscreteModel(dataclasses.replace(hull, current=current), 1.0)
    yaw = 0.7
    x = np.concatenate([[3.0, -2.0, yaw], body_current(yaw, current)])
    for _ in range(60):
        x = model.step(x, np.zeros(3))
    np.testing.assert_allclose(x[:2], [3.0 + 60 * current[0], -2.0 + 60 * current[1]], atol=1e-9)
    np.testing.assert_allclose(x[2:], np.concatenate([[yaw], body_current(yaw, current)]), atol=1e-12)


def test_a_hull_at_rest_over_the_ground_is_carried_up_to_the_waters_speed():
    """Released at rest over the ground, the water's drag brings the hull to the current's velocity (surge time constant 36 s)."""
    current = EnvironmentSettings(0.05, 90.0).current_ned
    model = DiscreteModel(Hull(CYBERSHIP_II, current=current), 1.0)
    x = np.zeros(6)
    for _ in range(400):
        x = model.step(x, np.zeros(3))
    c, s = math.cos(x[2]), math.sin(x[2])
    velocity_ned = np.array([c * x[3] - s * x[4], s * x[3] + c * x[4]])
    np.testing.assert_allclose(velocity_ned, current, atol=2e-4)


@pytest.mark.parametrize("kind", ["ideal", "coupled"])
def test_each_plant_in_a_current_is_the_still_water_plant_seen_from_the_drifting_water(kind, tmp_path):
    """Galilean invariance: the plant in a current V_c, started with every velocity plus
    V_c, is the still-water plant from the same state, displaced by V_c t, its body
    velocities plus R' V_c: the lines and the onboard loop see only relative motion."""
    still = build_world(load_config("rotterdam", "towline", kind))
    current_config = rotterdam_with({"current_speed": 0.05, "current_direction": 90.0}, tmp_path, kind)
    current = current_config.environment.current_ned
    drifting = build_world(current_config)
    obj, asvs = initial_states(still, rest_offsets(still))
    obj[3:5] = [0.2, 0.01]
    asvs[:, 3] = 0.2
    obj_c, asvs_c = obj.copy(), asvs.copy()
    obj_c[3:] += body_current(obj[2], current)
    for a in asvs_c:
        a[3:] += body_current(a[2], current)
    tau = np.array([[0.5, 0.2, 0.05], [0.5, -0.2, 0.0], [0.3, 0.0, -0.05]])
    tow = np.array([[3.0, 2.5, 0.0], [3.0, -2.5, 0.0], [4.0, 0.0, 0.0]])
    plants = build_plant(still), build_plant(drifting)
    for k in range(1, 6):
        a = plants[0].step(obj, asvs, np.array([8.0, 0.0, 0.0]), tau, tow)
        b = plants[1].step(obj_c, asvs_c, np.array([8.0, 0.0, 0.0]), tau, tow)
        obj, asvs, obj_c, asvs_c = a.object_state, a.asv_states, b.object_state, b.asv_states
        shifted = obj.copy()
        shifted[:2] += k * np.asarray(current)
        shifted[3:] += body_current(obj[2], current)
        np.testing.assert_allclose(obj_c, shifted, atol=1e-7)
        for x, y in zip(asvs, asvs_c):
            np.testing.assert_allclose(y[:2], x[:2] + k * np.asarray(current), atol=1e-7)
            np.testing.assert_allclose(y[3:], x[3:] + body_current(x[2], current), atol=1e-7)
