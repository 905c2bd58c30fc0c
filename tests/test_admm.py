"""ADMM bookkeeping (Algorithm 1, step 3): residuals against hand-computed norms, a
stopping rule that does not depend on where the origin is, and the settings' checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cfot.optim.admm import AdmmSettings, Residuals, balanced_penalty, pose_difference, residuals

H = 10
SETTINGS = AdmmSettings()


def case(seed: int = 70):
    """Poses [H, 3] of an ASV's prediction, the coordinator's expected and previous expected poses, a scaled
    dual and the ASV's pose at the start of the step, all near (12, -7) and heading ~1 rad."""
    rng = np.random.default_rng(seed)
    origin = np.array([12.0, -7.0, 1.0])
    path = origin + np.cumsum(np.tile([0.5 * math.cos(1.0), 0.5 * math.sin(1.0), 0.0], (H, 1)), axis=0)
    prediction = path + rng.normal(size=(H, 3)) * np.array([0.01, 0.01, 0.005])
    expected = path + rng.normal(size=(H, 3)) * np.array([0.01, 0.01, 0.005])
    previous = expected + rng.normal(size=(H, 3)) * np.array([0.002, 0.002, 0.001])
    dual = rng.normal(size=(H, 3)) * 0.01
    return prediction, expected, previous, dual, origin


def test_residuals_are_the_norms_of_the_differences():
    """primal = |eta - z|, dual = |z - z_prev| (Frobenius over the horizon), tolerances sqrt(3H) eps_abs +
    eps_rel max(|eta - o|, |z - o|) and sqrt(3H) eps_abs + eps_rel |u|, each computed here entry by entry."""
    prediction, expected, previous, dual, origin = case()
    res = residuals(prediction, expected, previous, dual, origin, SETTINGS)

    def norm(a):
        return math.sqrt(sum(float(x) ** 2 for x in np.ravel(a)))

    root = math.sqrt(3 * H) * SETTINGS.eps_abs
    assert res.primal == pytest.approx(norm(prediction - expected), rel=1e-14)
    assert res.dual == pytest.approx(norm(expected - previous), rel=1e-14)
    scale = max(norm(prediction - origin), norm(expected - origin))
    assert res.primal_tolerance == pytest.approx(root + SETTINGS.eps_rel * scale, rel=1e-14)
    assert res.dual_tolerance == pytest.approx(root + SETTINGS.eps_rel * norm(dual), rel=1e-14)


def test_residuals_of_a_tiny_case_by_hand():
    """One step: eta = (3, 4, 0), z = (0, 0, 0), z_prev = (0, 0, 0.5), u = (0.3, 0.4, 0), o = (0, 0, 0),
    eps_abs = 0.1, eps_rel = 0.5: primal 5, dual 0.5, tolerances sqrt(3)/10 + 2.5 and sqrt(3)/10 + 0.25."""
    settings = AdmmSettings(eps_abs=0.1, eps_rel=0.5)
    res = residuals(
        np.array([[3.0, 4.0, 0.0]]),
        np.zeros((1, 3)),
        np.array([[0.0, 0.0, 0.5]]),
        np.array([[0.3, 0.4, 0.0]]),
        np.zeros(3),
        settings,
    )
    assert res.primal == pytest.approx(5.0, rel=1e-15)
    assert res.dual == pytest.approx(0.5, rel=1e-15)
    assert res.primal_tolerance == pytest.approx(math.sqrt(3) / 10 + 2.5, rel=1e-15)
    assert res.dual_tolerance == pytest.approx(math.sqrt(3) / 10 + 0.25, rel=1e-15)


def test_heading_differences_are_wrapped():
    """Headings 3.1 and -3.1 rad are 0.083 rad apart, not 6.2: both residuals wrap the yaw difference."""
    eta = np.array([[0.0, 0.0, 3.1]])
    z = np.array([[0.0, 0.0, -3.1]])
    res = residuals(eta, z, z, np.zeros((1, 3)), np.array([0.0, 0.0, 3.1]), SETTINGS)
    assert res.primal == pytest.approx(2 * math.pi - 6.2, rel=1e-12)
    np.testing.assert_allclose(pose_difference(eta, z), [[0.0, 0.0, 6.2 - 2 * math.pi]], atol=1e-12)
    # The scale is measured from the start pose the same way: eta - o = 0, z - o = 0.083.
    assert res.primal_tolerance == pytest.approx(math.sqrt(3) * SETTINGS.eps_abs + SETTINGS.eps_rel * (2 * math.pi - 6.2), rel=1e-9)
    # The dual residual wraps too: the expected heading moved from -3.1 to 3.1 rad, 0.083 rad.
    moved = residuals(eta, np.array([[0.0, 0.0, 3.1]]), z, np.zeros((1, 3)), np.array([0.0, 0.0, 3.1]), SETTINGS)
    assert moved.dual == pytest.approx(2 * math.pi - 6.2, rel=1e-12)


def test_pose_difference_does_not_modify_its_arguments():
    """pose_difference returns a new array and leaves its inputs as they were."""
    a = np.array([[1.0, 2.0, 3.0]])
    b = np.array([[0.0, 0.0, -3.0]])
    a0, b0 = a.copy(), b.copy()
    pose_difference(a, b)
    np.testing.assert_array_equal(a, a0)
    np.testing.assert_array_equal(b, b0)


@pytest.mark.parametrize("shift", [(1000.0, -2000.0, 0.0), (-3.0e4, 5.0e4, 0.0), (10.0, 10.0, 2 * math.pi), (0.0, 0.0, -4 * math.pi)])
def test_residuals_are_translation_invariant(shift):
    """Shifting every pose and the start pose by the same vector (and the headings by whole turns) leaves the
    residuals and the tolerances unchanged: the stopping rule does not depend on where the origin is."""
    prediction, expected, previous, dual, origin = case()
    base = residuals(prediction, expected, previous, dual, origin, SETTINGS)
    shift = np.array(shift)
    moved = residuals(prediction + shift, expected + shift, previous + shift, dual, origin + shift, SETTINGS)
    for field in ("primal", "dual", "primal_tolerance", "dual_tolerance"):
        assert getattr(moved, field) == pytest.approx(getattr(base, field), rel=1e-7, abs=1e-12)


def test_tolerance_is_set_by_the_motion_within_the_step():
    """The relative part of the primal tolerance grows with how far the horizon reaches from the start pose
    (about eps_rel times the 5 m path here), not with the distance from the NED origin."""
    prediction, expected, previous, dual, origin = case()
    res = residuals(prediction, expected, previous, dual, origin, SETTINGS)
    relative = res.primal_tolerance - math.sqrt(3 * H) * SETTINGS.eps_abs
    reach = np.linalg.norm(pose_difference(expected, origin))
    assert relative == pytest.approx(SETTINGS.eps_rel * reach, rel=0.05)
    assert relative < SETTINGS.eps_rel * np.linalg.norm(expected)


def test_converged_needs_both_residuals_within_tolerance():
    """converged: primal <= eps_pri and dual <= eps_dual; equality counts; either one above means not converged."""
    assert Residuals(1.0, 1.0, 1.0, 1.0).converged
    assert Residuals(0.5, 0.1, 1.0, 0.2).converged
    assert not Residuals(1.0 + 1e-12, 0.1, 1.0, 1.0).converged
    assert not Residuals(0.1, 2.0, 1.0, 1.0).converged
    assert not Residuals(2.0, 2.0, 1.0, 1.0).converged


def test_agreement_converges_and_disagreement_does_not():
    """An ASV whose prediction equals the expected poses, which did not move, has converged; 5 cm apart it has not."""
    prediction, _, _, dual, origin = case()
    assert residuals(prediction, prediction, prediction, dual, origin, SETTINGS).converged
    apart = prediction + np.array([0.05, 0.0, 0.0])
    res = residuals(prediction, apart, apart, dual, origin, SETTINGS)
    assert res.dual == 0.0 and not res.converged


def test_default_settings_are_the_papers():
    """Defaults: eps_abs = eps_rel = 1e-3 (Table 2), rho = (10, 10, 50), duals reset each step."""
    assert SETTINGS.eps_abs == 1e-3 and SETTINGS.eps_rel == 1e-3
    assert SETTINGS.rho == (10.0, 10.0, 50.0)
    assert SETTINGS.dual_decay == 0.0
    assert SETTINGS.max_iterations >= 1


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"eps_abs": 0.0}, "eps_abs"),
        ({"eps_abs": -1e-3}, "eps_abs"),
        ({"eps_abs": math.nan}, "eps_abs"),
        ({"eps_rel": -1e-3}, "eps_rel"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"max_iterations": 2.0}, "max_iterations"),
        ({"dual_decay": -0.1}, "dual_decay"),
        ({"dual_decay": 1.5}, "dual_decay"),
        ({"dual_decay": math.nan}, "dual_decay"),
    ],
)
def test_settings_validation_names_the_field(kwargs, name):
    """Out-of-range settings are refused with a message naming the field."""
    with pytest.raises(ValueError, match=name):
        AdmmSettings(**kwargs)


def test_settings_accept_the_edges():
    """eps_rel = 0 (absolute tolerance only), one iteration, and dual_decay at 0 and 1 are valid."""
    AdmmSettings(eps_rel=0.0)
    AdmmSettings(max_iterations=1)
    AdmmSettings(dual_decay=0.0)
    AdmmSettings(dual_decay=1.0)


@pytest.mark.parametrize(
    "primal, dual, expected",
    [
        (0.2, 0.001, 2.0),  # primal 20x its tolerance, dual 0.1x: rho doubles (Boyd et al. 2011, 3.4.1)
        (0.02, 0.5, 1.0),  # dual dominates: rho would halve, but never below its base value
        (0.05, 0.05, 1.0),  # within balance_ratio of each other: rho stays
        (0.005, 0.005, 1.0),  # converged: rho stays
    ],
)
def test_residual_balancing_moves_rho_towards_the_larger_residual(primal, dual, expected):
    """balanced_penalty: the factor on rho from one ASV's residuals against their tolerances (0.01 each)."""
    res = Residuals(primal=primal, dual=dual, primal_tolerance=0.01, dual_tolerance=0.01)
    assert balanced_penalty(1.0, res, SETTINGS) == expected


def test_residual_balancing_halves_rho_and_stops_at_its_bounds():
    """From 4 x rho, a dominant dual halves it; a dominant primal never takes it past balance_max."""
    dual_heavy = Residuals(primal=0.02, dual=0.5, primal_tolerance=0.01, dual_tolerance=0.01)
    primal_heavy = Residuals(primal=0.5, dual=0.0, primal_tolerance=0.01, dual_tolerance=0.01)
    assert balanced_penalty(4.0, dual_heavy, SETTINGS) == 2.0
    assert balanced_penalty(SETTINGS.balance_max, primal_heavy, SETTINGS) == SETTINGS.balance_max


def test_balancing_settings_are_checked():
    with pytest.raises(ValueError, match="balance_ratio"):
        AdmmSettings(balance_ratio=1.0)
