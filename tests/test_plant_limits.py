"""The plant applies only what the vessels can physically do, whatever it is told: a
thrust beyond Table 2 is saturated as a real thruster saturates, a towline force
beyond what the lines can carry likewise, and the plant process refuses such a
command on receipt."""

from __future__ import annotations

import numpy as np
import pytest

from cfot.config import load_config
from cfot.plant.catenary import TENSION_MAX
from cfot.plant.simulator import saturated_thrust, towline_capacity
from cfot.plant.vessel import ASV_LIMITS
from cfot.plant_process import _within_limits
from cfot.protocol.messages import AsvCommand
from cfot.world import build_plant, build_world, initial_states, rest_offsets


@pytest.mark.parametrize("kind", ["ideal", "coupled"])
def test_a_huge_thrust_moves_an_asv_no_more_than_its_largest(kind):
    w = build_world(load_config("rotterdam", plant=kind))
    plant = build_plant(w)
    obj, asvs = initial_states(w, rest_offsets(w))
    tow = np.zeros((3, 3))
    huge = np.zeros((3, 3))
    huge[1] = [1e6, -1e6, 1e5]
    largest = np.zeros((3, 3))
    largest[1] = ASV_LIMITS.force_max * np.array([1, -1, 1])
    pushed = plant.step(obj, asvs, np.zeros(3), huge, tow)
    limited = plant.step(obj, asvs, np.zeros(3), largest, tow)
    assert np.all(np.isfinite(pushed.asv_states))
    np.testing.assert_allclose(pushed.asv_states, limited.asv_states, atol=1e-12)


def test_the_own_motion_is_what_the_thrusters_have_left_after_the_tow_force():
    tau, tow = saturated_thrust(np.array([[8.0, 0.0, 0.0]]), np.array([[7.0, 20.0, 0.0]]))
    np.testing.assert_allclose(tow, [[7.0, 10.0, 0.0]])
    np.testing.assert_allclose(tau + tow, [[10.0, 10.0, 0.0]])
    tau, _ = saturated_thrust(np.array([[np.nan, 1.0, 0.0]]), np.zeros((1, 3)))
    assert tau[0, 0] == 0.0, "a thruster told NaN does nothing"


def test_the_object_receives_no_more_than_the_lines_can_carry():
    w = build_world(load_config("rotterdam"))
    plant = build_plant(w)
    obj, asvs = initial_states(w, rest_offsets(w))
    capacity = towline_capacity(w.geometry)
    assert capacity[0] == w.geometry.n_lines * TENSION_MAX
    step = plant.step(obj, asvs, np.array([1e9, -1e9, 1e9]), np.zeros((3, 3)), np.zeros((3, 3)))
    np.testing.assert_allclose(step.object_force, capacity * np.array([1, -1, 1]))
    assert np.all(np.isfinite(step.object_state))


def test_the_plant_process_refuses_a_command_beyond_the_limits():
    def command(tau, tow):
        return AsvCommand(asv=2, tau=np.array(tau, float), tow=np.array(tow, float), states=np.zeros((11, 6)), inputs=np.zeros((10, 3)))

    assert _within_limits(command([1.5, 0.0, 0.1], [8.5, 8.5, 0.0]))
    assert not _within_limits(command([1e6, 0.0, 0.0], [0.0, 0.0, 0.0]))
    assert not _within_limits(command([-5.0, 0.0, 0.0], [12.0, 0.0, 0.0]))  # a tow force beyond, even if the sum is not
