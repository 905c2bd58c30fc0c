"""The linearisation-error study of Appendix A: the error function, and the paper's
claims about how the error depends on the seed and on the turning angle."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from cfot.plant.discrete import DiscreteModel
from cfot.plant.vessel import CYBERSHIP_II, Hull
from cfot.study import (
    CSV_COLUMNS,
    CSV_NAME,
    FIGURE_NAMES,
    Polyline,
    StudySettings,
    linearisation_error,
    reference_window,
    run_linearization_study,
    scenario1_case,
    scenario2_case,
    tracking_qp,
)

ANGLES = (0.0, 90.0, 180.0)
SETTINGS = StudySettings(angles_deg=ANGLES)
# 0 deg: the ASV moves straight at the reference speed with v = r = 0, where the model
# with linear damping is exactly linear (no Coriolis or rotation terms act), so the plan
# keeps the seed and (8) is exact; what is left is rounding, measured at ~5e-13 m.
EXACT = 1e-9  # m


@pytest.fixture(scope="module")
def model() -> DiscreteModel:
    return DiscreteModel(Hull(CYBERSHIP_II), SETTINGS.dt)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    calls = []
    table = run_linearization_study(out, SETTINGS, progress=lambda done, total: calls.append((done, total)))
    return out, table, calls


def turning_qp(model: DiscreteModel):
    """A QP linearised along a seed that turns and slips, where the model is nonlinear."""
    H = SETTINGS.horizon
    x0 = np.array([1.0, -2.0, 0.3, 0.4, 0.1, 0.05])
    seed = np.tile([3.0, 1.0, 0.5], (H, 1))
    path = Polyline(np.array([[0.0, 0.0], [30.0, 0.0]]))
    reference, feed_forward = reference_window(path, 0.0, SETTINGS, model.hull)
    return tracking_qp(model, x0, seed, reference, feed_forward, SETTINGS)


def test_error_vanishes_when_the_plan_keeps_the_seed(model):
    """(8) is exact at its seed: a plan whose inputs are the seed inputs predicts the
    nonlinear model's positions."""
    qp = turning_qp(model)
    plan = qp.plan(np.zeros(qp.q0.shape[0]))
    np.testing.assert_array_equal(plan.inputs, qp.lin.inputs)
    assert linearisation_error(model, plan) < EXACT


def test_error_is_second_order_in_the_input_deviation(model):
    """Taylor: halving the deviation from the seed quarters the linearisation error."""
    qp = turning_qp(model)
    H = SETTINGS.horizon
    direction = np.random.default_rng(3).uniform(-1.0, 1.0, 3 * H) * np.tile([2.0, 2.0, 0.4], H)
    slack = np.zeros(qp.n_slack)
    errors = [linearisation_error(model, qp.plan(np.concatenate([eps * direction, slack]))) for eps in (0.004, 0.002, 0.001)]
    assert errors[2] > 1e3 * EXACT
    for big, small in zip(errors, errors[1:]):
        assert 3.6 < big / small < 4.4


def test_study_writes_the_table_and_the_figures(study):
    out, table, calls = study
    assert set(table) == {"angles_deg", "scenario1", "scenario2"}
    assert table["angles_deg"] == list(ANGLES)
    with open(out / CSV_NAME, newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == CSV_COLUMNS == ("angle_deg", "scenario1_max_error_m", "scenario2_max_error_m")
    assert len(rows) == 1 + len(ANGLES)
    for row, angle, e1, e2 in zip(rows[1:], ANGLES, table["scenario1"], table["scenario2"]):
        assert float(row[0]) == angle
        assert float(row[1]) == pytest.approx(e1, rel=1e-6, abs=1e-18)
        assert float(row[2]) == pytest.approx(e2, rel=1e-6, abs=1e-18)
    for name in FIGURE_NAMES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert calls[-1] == (2 * len(ANGLES), 2 * len(ANGLES)) and len(calls) == 2 * len(ANGLES)


def test_a_seed_on_the_reference_gives_no_error(study):
    """Scenario 1 at 0 deg and Scenario 2 without a turn: the seed is the reference."""
    _, table, _ = study
    assert table["scenario1"][0] < EXACT
    assert table["scenario2"][0] < EXACT


def test_scenario1_error_grows_with_the_angle_between_seed_and_path(study, model):
    """Appendix A: the maximum error increases with the angle (0 < 90 < 180 deg), in the
    largest error over the run and in the first step's."""
    _, table, _ = study
    e = table["scenario1"]
    assert e[0] < e[1] < e[2]
    first = [scenario1_case(model, a, SETTINGS).errors[0] for a in ANGLES]
    assert first[0] < first[1] < first[2]


def test_scenario1_first_step_error_is_second_order_in_a_small_angle(model):
    """For small angles the plan departs from the seed in proportion to the angle (no
    bound is active), so the Taylor remainder, and the error, go with its square."""
    e5, e10 = (scenario1_case(model, a, SETTINGS).errors[0] for a in (5.0, 10.0))
    assert 3.5 < e10 / e5 < 5.0


def test_scenario1_error_collapses_at_the_second_step_for_a_small_angle(model):
    """Appendix A: the successive linearisation adapts to the first plan, so the error
    'reduces dramatically in the second time step' (here: 54 mm -> 1.7 mm at 10 deg)."""
    e = scenario1_case(model, 10.0, SETTINGS).errors
    assert int(np.argmax(e)) == 0
    assert e[1] < e[0] / 10.0


@pytest.mark.xfail(
    strict=True,
    reason="Not reproduced for large angles: at 180 deg the first plan's inputs, rolled out in the "
    "nonlinear model, leave the velocity bounds (|r| > 1 rad/s), so the second plan departs further "
    "from its seed (1.7 m at step 0, 5.3 m at step 1)",
)
def test_scenario1_error_collapses_at_the_second_step_for_a_large_angle(model):
    e = scenario1_case(model, 180.0, SETTINGS).errors
    assert e[1] < e[0] / 10.0


def test_scenario2_error_grows_with_the_turning_angle(study):
    """Appendix A: the maximum error increases with the turning angle (0 < 90 < 180 deg)."""
    _, table, _ = study
    e = table["scenario2"]
    assert e[0] < e[1] < e[2]


def test_scenario2_error_arises_at_the_turn(model):
    """Large errors arise when the ASV takes turning actions: before the corner enters
    the horizon the seed is the reference and the error is nil."""
    case = scenario2_case(model, 90.0, SETTINGS)
    corner_step = SETTINGS.steps // 2  # the reference reaches the corner here
    quiet = corner_step - SETTINGS.horizon  # ... and the horizon sees it from here on
    assert case.errors[:quiet].max() < EXACT
    assert case.errors[quiet:].max() > 1e-3


def test_closest_point_reference_runs_the_same_cases(model):
    """The paper's alternative (Section 3.2.2): the window starts at the closest path point."""
    settings = StudySettings(angles_deg=ANGLES, reference="closest")
    assert scenario1_case(model, 0.0, settings).max_error < EXACT
    assert scenario2_case(model, 90.0, settings).max_error > 1e-3


def test_polyline_turns_straight_back_to_starboard_and_is_followed_in_order():
    path = Polyline(np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 0.0]]))
    position, yaw = path.at(np.array([5.0, 10.0, 15.0]))
    np.testing.assert_allclose(position, [[5.0, 0.0], [10.0, 0.0], [5.0, 0.0]])
    np.testing.assert_allclose(yaw, [0.0, math.pi, math.pi])
    assert path.project(np.array([5.0, 0.0]), 0.0, 20.0) == pytest.approx(5.0)  # the first pass
    assert path.project(np.array([5.0, 0.0]), 10.0, 20.0) == pytest.approx(15.0)  # searched forward
    # east-going, the turn straight back is to starboard as well: heading pi/2 -> 3 pi/2
    east = Polyline(np.array([[0.0, 0.0], [0.0, 10.0], [0.0, 0.0]]))
    np.testing.assert_allclose(east.headings, [math.pi / 2, 3 * math.pi / 2])


@pytest.mark.parametrize(
    "change",
    [{"angles_deg": ()}, {"angles_deg": (200.0,)}, {"horizon": 0}, {"speed": -1.0}, {"input_weight": (1.0, 1.0)}, {"input_weight": (1.0, 0.0, 1.0)}, {"reference": "nearest"}],
)
def test_settings_reject_bad_values(change):
    with pytest.raises(ValueError):
        StudySettings(**change)
