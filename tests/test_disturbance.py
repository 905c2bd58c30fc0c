"""Offset-free MPC (cfot.optim.disturbance): the controllers are not told the current, they
estimate it from their own prediction errors and hold station against the water."""

from __future__ import annotations

import numpy as np
import pytest

from cfot.agents.controller import AsvController
from cfot.optim.avoidance import ObstacleForecast
from cfot.optim.disturbance import DisturbanceEstimate, DisturbanceSettings, disturbed, force_map
from cfot.optim.exchange import CoordinatorWord
from cfot.plant.discrete import DiscreteModel, rk4_step, tracking_gains
from cfot.plant.vessel import CYBERSHIP_II, Hull

DT = 1.0
STILL = Hull(CYBERSHIP_II)


@pytest.fixture(scope="module")
def model() -> DiscreteModel:
    return DiscreteModel(STILL, DT)


def water(current: tuple[float, float]):
    """The plant: the same hull in the current, integrated as the controller's model is (RK4, 10 sub-steps)."""
    hull = Hull(CYBERSHIP_II, current=current)
    return lambda x, tau: rk4_step(hull, x, tau, DT)


def drive(model: DiscreteModel, estimate: DisturbanceEstimate, plant, steps: int) -> np.ndarray:
    """Sail the hull on varying inputs (turning, so that the body sees the current from every side)."""
    x = np.zeros(6)
    rng = np.random.default_rng(3)
    for k in range(steps):
        tau = np.array([0.1 + 0.03 * np.sin(0.1 * k), 0.02 * rng.standard_normal(), 0.01 * np.cos(0.05 * k)])
        _, _, B = model.jacobians(x, tau)
        estimate.remember(model.step(x, tau), B, x)
        x = plant(x, tau)
        estimate.update(x)
    return x


@pytest.mark.parametrize("current", [(0.05, 0.0), (0.0, -0.05), (-0.035, 0.035)])
def test_the_estimate_converges_to_the_waters_velocity_on_a_model_only_plant(model, current):
    """The estimator knows nothing of the current; from its prediction errors alone it finds it."""
    estimate = DisturbanceEstimate(STILL)
    drive(model, estimate, water(current), 150)
    np.testing.assert_allclose(estimate.value[:2], current, atol=1e-3)  # m/s, 2 % of the current
    assert estimate.value[2] == 0.0  # no yaw moment estimated by default


def test_without_a_current_the_estimate_stays_exactly_zero(model):
    """The plant is the controller's model: every prediction is exact and nothing is estimated."""
    estimate = DisturbanceEstimate(STILL)
    drive(model, estimate, model.step, 60)
    assert not estimate.active and np.all(estimate.value == 0.0)


def test_a_jump_no_current_could_make_is_gated_out(model):
    """One sample pushed by 1 N for a second (a line gone taut) is not taken as a current."""
    estimate = DisturbanceEstimate(STILL, DisturbanceSettings(gate=0.1))
    x = np.zeros(6)
    tau = np.array([1.0, 0.0, 0.0])
    _, _, B = model.jacobians(x, tau)
    estimate.remember(model.step(x, tau), B, x)
    estimate.update(model.step(x, tau + np.array([1.0, 0.0, 0.0])))
    assert estimate.rejected == 1 and not estimate.active


def test_the_disturbed_seed_is_the_linear_model_with_the_disturbance(model):
    """x_d(l+1) = A x_d + B tau_d + w with tau_d = -K x_d: the moved seed satisfies the linearised disturbed model."""
    lin = model.linearise(np.array([0.0, 0.0, 0.3, 0.4, 0.0, 0.0]), np.tile([3.0, 0.0, 0.0], (10, 1)))
    estimate = DisturbanceEstimate(STILL)
    estimate.value = np.array([0.04, -0.02, 0.0])
    w = estimate.increments(lin.states[:-1], lin.B)
    moved = disturbed(lin, w, tracking_gains(lin, np.ones(6), np.ones(3)))
    for l in range(10):
        step = lin.states[l + 1] + lin.A[l] @ (moved.states[l] - lin.states[l]) + lin.B[l] @ (moved.inputs[l] - lin.inputs[l]) + w[l]
        np.testing.assert_allclose(moved.states[l + 1], step, atol=1e-12)


def test_the_force_map_is_the_currents_force(model):
    """E(V) V against the hull's own force with the current, by difference, at a vessel making way and
    turning: exact for linear damping (the map is quadratic, its gradient at the midpoint is its secant)."""
    x = np.array([0.0, 0.0, 0.7, 0.3, 0.02, 0.05])
    V = np.array([0.01, -0.02])
    with_current = Hull(CYBERSHIP_II, current=tuple(V))
    # M nu_dot = tau + f_d: the difference of the accelerations times M is the force of the current.
    force = STILL.M @ (with_current.f(x, np.zeros(3))[3:] - STILL.f(x, np.zeros(3))[3:])
    np.testing.assert_allclose(force_map(STILL, x, V)[:, :2] @ V, force, atol=1e-10)
    assert np.abs(force_map(STILL, x)[:, :2] @ V - force).max() > 1e-4  # at nu itself it is first order only


def _hold_here(H: int = 10) -> tuple[CoordinatorWord, ObstacleForecast]:
    """The word to an ASV at the origin to hold its place there, heading north, the object at rest 2 m
    ahead; and no obstacles."""
    word = CoordinatorWord(
        expected=np.zeros((H, 3)),
        tow=np.zeros((H, 3)),
        object_states=np.tile([2.0, 0.0, 0.0, 0.0, 0.0, 0.0], (H + 1, 1)),
        offset=np.tile([-2.0, 0.0], (H, 1)),
    )
    return word, ObstacleForecast([], np.zeros((0, H, 2)), np.zeros((0, H, 2)), np.zeros(0))


def held(model: DiscreteModel, plant, steps: int, settings: DisturbanceSettings) -> np.ndarray:
    """An ASV told to hold its place at the origin, heading north, object at rest ahead: its states [steps+1, 6]."""
    asv = AsvController(0, model, disturbance=settings)
    word, none = _hold_here()
    x = np.zeros(6)
    states = [x]
    for _ in range(steps):
        asv.begin(x, word, [], none)
        asv.conclude(word)
        tau, _ = asv.command(word)
        x = plant(x, tau)
        states.append(x)
    return np.array(states)


def test_a_held_asv_in_a_current_from_ahead_holds_its_place_where_it_was_set_astern_before(model):
    """0.05 m/s from ahead (flowing south onto a hull heading north), 80 s: without the estimate
    (gain 0) the ASV settles 1.3 mm astern of its place, the MPC's offset; with it, offset-free:
    at its place to 10 micrometres, at rest over the ground, its surge astern only in the first
    sample (1.4 mm/s, before any prediction error was seen)."""
    plant = water((-0.05, 0.0))
    before = held(model, plant, 80, DisturbanceSettings(gain=0.0))
    after = held(model, plant, 80, DisturbanceSettings())
    assert before[-1, 0] < -1e-3  # m: set astern, and held there
    assert abs(after[-1, 0]) < 1e-5 and abs(after[-1, 1]) < 1e-5  # m
    assert after[2:, 3].min() >= -1e-6  # m/s: no surge astern (the judge's bound) once a sample has shown it the water
    assert np.abs(after[-20:, 3:5]).max() < 1e-5  # m/s over the ground: at rest


def test_the_controllers_estimate_on_the_plants_the_run_says_and_a_bad_choice_is_refused():
    """[run] current_estimate: on the ideal plant by default, not on the coupled (README: measured worse there)."""
    from cfot.config import RunSettings, config_from_scenario
    from cfot.plant.scenario import load_scenario
    from cfot.world import disturbance_settings

    scenario = load_scenario("rotterdam")
    assert disturbance_settings(config_from_scenario(scenario, "towline", "ideal")).gain == 0.1
    assert disturbance_settings(config_from_scenario(scenario, "towline", "coupled")).gain == 0.0
    assert RunSettings(current_estimate="both").estimates_current("coupled")
    assert not RunSettings(current_estimate="none").estimates_current("ideal")
    with pytest.raises(ValueError, match="run.current_estimate must be one of"):
        RunSettings(current_estimate="coupled only")


def test_an_asv_whose_seed_diverged_finite_counts_a_fault_and_plans_on(model, monkeypatch):
    """A tracking seed that diverged may still be finite: in a run that had come apart (constant
    configuration, coupled plant, the estimate on, the current from S) an ASV's seed reached 3e148
    in ten samples, the estimate's Riccati recursion along it was singular and the run died of a
    LinAlgError. Now such a seed counts as diverged (Linearisation.usable): the fault is counted,
    the step is linearised along its inputs open loop (or none), and the plan is finite."""
    from cfot.plant.discrete import Linearisation

    asv = AsvController(0, model, disturbance=DisturbanceSettings(gain=0.1))
    word, none = _hold_here()
    asv.begin(np.zeros(6), word, [], none)
    asv.conclude(word)
    asv.command(word)
    real = model.linearise_tracking

    def diverged(*args, **kw):
        lin = real(*args, **kw)
        return Linearisation(states=lin.states * 1e150, inputs=lin.inputs, A=lin.A * 1e100, B=lin.B * 1e100)  # Jacobians along it too

    monkeypatch.setattr(model, "linearise_tracking", diverged)
    asv.disturbance.value = np.array([0.01, 0.0, 0.0])  # an estimate to roll out: its gains are computed along the seed
    faults = asv.solver_faults
    asv.begin(np.array([0.0, 0.0, 0.2, 0.1, 0.4, 0.2]), word, [], none)
    asv.conclude(word)
    tau, tow = asv.command(word)
    assert asv.solver_faults == faults + 1 and "diverged" in asv.take_faults()[-1]
    assert np.isfinite(tau).all() and np.isfinite(asv.prediction.states).all()
