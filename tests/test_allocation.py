"""Control allocation (19)-(23): the tensions meet the object's force within every
bound, over the force box each configuration declares it can deliver."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from scipy.optimize import linprog

from cfot.coordinator.allocation import AllocationSettings, ConstantAllocation, TowlineAllocation, force_envelope
from cfot.optim.qp import SolverError
from cfot.plant.catenary import MODEL_SCALE
from cfot.plant.formation import TowGeometry

GEOMETRY = TowGeometry()
SETTINGS = AllocationSettings()
H = 10  # the MPC horizon: the allocation solves one horizon at a time
ANGLE_TOL = 1e-9  # rad
SPAN_TOL = 1e-9  # m
TENSION_TOL = 1e-9  # N


def vertices(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The eight corners [8, 3] of the box lo..hi."""
    return np.array([[hi[i] if bit else lo[i] for i, bit in enumerate(bits)] for bits in itertools.product((0, 1), repeat=3)])


def box_cases(lo: np.ndarray, hi: np.ndarray, seed: int) -> np.ndarray:
    """A horizon of tau* [H, 3]: the box's eight vertices, then random interior points."""
    rng = np.random.default_rng(seed)
    return np.vstack([vertices(lo, hi), lo + (hi - lo) * rng.random((H - 8, 3))])


@pytest.fixture(scope="module")
def constant() -> ConstantAllocation:
    return ConstantAllocation(GEOMETRY, MODEL_SCALE, SETTINGS, H)


@pytest.fixture(scope="module")
def towline_envelope() -> tuple[np.ndarray, np.ndarray]:
    return TowlineAllocation(GEOMETRY, MODEL_SCALE, SETTINGS, H).envelope()


@pytest.fixture(scope="module")
def towline_cases(towline_envelope):
    """A fresh TowlineAllocation, the box's cases, and its first and second answers to them."""
    allocation = TowlineAllocation(GEOMETRY, MODEL_SCALE, SETTINGS, H)
    tau = box_cases(*towline_envelope, seed=51)
    first = allocation.allocate(tau)
    second = allocation.allocate(tau)
    third = allocation.allocate(tau)
    return allocation, tau, first, second, third


# ConstantAllocation.


def test_constant_envelope_is_a_box_around_zero(constant):
    """The constant configuration's force box is lo < 0 < hi on every axis, surge within the settings' range."""
    lo, hi = constant.envelope()
    assert np.all(lo < 0) and np.all(hi > 0)
    assert SETTINGS.surge_range[0] <= lo[0] and hi[0] <= SETTINGS.surge_range[1]
    np.testing.assert_allclose(hi[2] / hi[1], SETTINGS.moment_per_sway, rtol=1e-12)


def test_constant_allocation_meets_every_point_of_its_box(constant):
    """For tau* at every vertex of envelope() and at random interior points: Gamma F = tau* (residual < 1e-8 N),
    0 <= F <= F_max, and each ASV's tow force within its tow limit."""
    lo, hi = constant.envelope()
    for seed in (50, 52):
        tau = box_cases(lo, hi, seed)
        result = constant.allocate(tau)
        assert result.residual < 1e-8
        np.testing.assert_allclose(result.tension @ constant.gamma.T, tau, atol=1e-8)
        np.testing.assert_allclose(result.force, tau, atol=1e-8)
        assert np.all(result.tension >= -TENSION_TOL) and np.all(result.tension <= SETTINGS.tension_max + TENSION_TOL)
        assert np.all(np.abs(result.tow) <= np.array(SETTINGS.tow_limit) + 1e-8)


def test_constant_tow_forces_are_the_geometry_s(constant):
    """The tow forces reported are plant.formation's: TowGeometry.tow_forces of the offsets and tensions."""
    lo, hi = constant.envelope()
    result = constant.allocate(box_cases(lo, hi, 53))
    for h in range(H):
        np.testing.assert_allclose(result.tow[h], GEOMETRY.tow_forces(result.offsets[h], result.tension[h]), atol=1e-12)
        np.testing.assert_allclose(GEOMETRY.gamma(result.offsets[h]) @ result.tension[h], result.force[h], atol=1e-12)


def reachable(gamma: np.ndarray, tau: np.ndarray, upper: float) -> bool:
    """Whether some 0 <= F <= upper has Gamma F = tau (an LP feasibility problem, independent of the QP)."""
    res = linprog(np.zeros(gamma.shape[1]), A_eq=gamma, b_eq=tau, bounds=[(0.0, upper)] * gamma.shape[1], method="highs")
    return res.status == 0


def test_force_envelope_lies_inside_what_gamma_can_produce(constant):
    """Every vertex of the box (so, Gamma being linear, the whole box) is Gamma F for some 0 <= F <= F_max;
    and the box is not loose: scaled up by 1/margin and then by 10 % it is no longer deliverable within the
    tow limits."""
    lo, hi = constant.envelope()
    for v in vertices(lo, hi):
        assert reachable(constant.gamma, v, SETTINGS.tension_max)
    # The limiting sway (s) is where the LP stopped: beyond the box's unshrunk size it fails somewhere.
    lo2, hi2 = force_envelope(
        constant.gamma, constant.lower, constant.upper, constant.tow_rows, np.tile(SETTINGS.tow_limit, 3), SETTINGS.surge_range, SETTINGS.moment_per_sway, 1.0
    )
    np.testing.assert_allclose(lo2 * SETTINGS.envelope_margin, lo, rtol=1e-12)
    np.testing.assert_allclose(hi2 * SETTINGS.envelope_margin, hi, rtol=1e-12)
    wider = np.array([1.0, 1.1, 1.1])
    with pytest.raises(SolverError, match="infeasible"):
        constant.allocate(np.vstack([vertices(lo2 * wider, hi2 * wider), np.zeros((H - 8, 3))]))


def test_force_envelope_refuses_an_impossible_surge_range(constant):
    """A surge range the lines cannot deliver (500 N ahead) raises ValueError naming the range."""
    with pytest.raises(ValueError, match="surge range"):
        force_envelope(constant.gamma, constant.lower, constant.upper, constant.tow_rows, np.tile(SETTINGS.tow_limit, 3), (-1.0, 500.0), 1.0, 0.95)


def test_constant_allocation_at_rest_is_the_preferred_configuration(constant):
    """At tau* = 0 the tensions are f_hat: the side lines as taut as the catenary at their 0.763 m span, the lead
    line slack, which is itself in equilibrium (Gamma f_hat = 0)."""
    np.testing.assert_allclose(constant.f_hat[:4], MODEL_SCALE.tension(constant.span[:4]), rtol=1e-12)
    assert constant.f_hat[4] == 0.0
    np.testing.assert_allclose(constant.gamma @ constant.f_hat, 0.0, atol=1e-12)
    result = constant.allocate(np.zeros((H, 3)))
    np.testing.assert_allclose(result.tension, np.tile(constant.f_hat, (H, 1)), atol=1e-8)


def test_constant_allocation_checks_the_horizon(constant):
    """tau* of another length than the horizon is refused."""
    with pytest.raises(ValueError, match="steps"):
        constant.allocate(np.zeros((H - 1, 3)))


# TowlineAllocation.


def test_towline_envelope_is_a_box_around_zero(towline_envelope):
    """The towline configuration's force box is lo < 0 < hi on every axis."""
    lo, hi = towline_envelope
    assert np.all(lo < 0) and np.all(hi > 0)


def test_towline_tension_bounds_follow_the_span_range():
    """The side tensions are bounded by the catenary's tensions at D_H,min and D_H,max (so spans stay in range),
    and from below by the taut tension where that is more: 0.1 N, 0.7598 m, against 0.011 N at 0.74 m."""
    allocation = TowlineAllocation(GEOMETRY, MODEL_SCALE, SETTINGS, H)
    assert SETTINGS.taut_tension > MODEL_SCALE.tension(SETTINGS.span_min)
    np.testing.assert_allclose(allocation.lower[:4], SETTINGS.taut_tension, rtol=1e-12)
    slack = TowlineAllocation(GEOMETRY, MODEL_SCALE, dataclasses.replace(SETTINGS, taut_tension=0.0), H)
    np.testing.assert_allclose(slack.lower[:4], MODEL_SCALE.tension(SETTINGS.span_min), rtol=1e-12)
    np.testing.assert_allclose(allocation.upper[:4], min(MODEL_SCALE.tension(SETTINGS.span_max), SETTINGS.tension_max), rtol=1e-12)
    assert allocation.lower[4] == 0.0 and allocation.upper[4] == SETTINGS.tension_max


def check_towline_bounds(result) -> None:
    """Spans within [D_H,min, D_H,max], side angles within [theta_min, theta_max], tensions within bounds, tow
    forces within the tow limits."""
    side = GEOMETRY.side_lines
    assert np.all(result.span[:, side] >= SETTINGS.span_min - SPAN_TOL)
    assert np.all(result.span[:, side] <= SETTINGS.span_max + SPAN_TOL)
    assert np.all(result.angle[:, side] >= SETTINGS.angle_min - ANGLE_TOL)
    assert np.all(result.angle[:, side] <= SETTINGS.angle_max + ANGLE_TOL)
    assert np.all(result.tension >= -TENSION_TOL) and np.all(result.tension <= SETTINGS.tension_max + TENSION_TOL)
    assert np.all(np.abs(result.tow) <= np.array(SETTINGS.tow_limit) + 1e-6)


def test_towline_allocation_stays_within_bounds(towline_cases):
    """Over the box's vertices and interior points, on the first call and once warm: every span in
    [0.74, 0.77] m, every side angle in [20, 30] deg, tensions and tow forces within their bounds."""
    _, _, first, second, _ = towline_cases
    check_towline_bounds(first)
    check_towline_bounds(second)


def test_towline_geometry_is_consistent_with_plant_formation(towline_cases):
    """The allocation's offsets are plant.formation's geometry: TowGeometry.gamma(offsets) @ tension is the
    force reported, lines() gives the spans reported, angles() the angles, tow_forces() the tow forces, and the
    spans are the catenary's spans at the tensions."""
    _, _, first, _, _ = towline_cases
    for h in range(H):
        offsets, tension = first.offsets[h], first.tension[h]
        np.testing.assert_allclose(GEOMETRY.gamma(offsets) @ tension, first.force[h], atol=1e-12)
        _, span = GEOMETRY.lines(offsets)
        np.testing.assert_allclose(span, first.span[h], atol=1e-12)
        np.testing.assert_allclose(GEOMETRY.angles(offsets), first.angle[h], atol=1e-12)
        np.testing.assert_allclose(GEOMETRY.tow_forces(offsets, tension), first.tow[h], atol=1e-12)
        np.testing.assert_allclose(MODEL_SCALE.span(tension[:4]), span[:4], rtol=1e-12)
        np.testing.assert_allclose(offsets[2], GEOMETRY.lead_offset(), atol=0)


def test_towline_vertices_are_reachable_exactly():
    """The box's vertices are exactly reachable within every bound (the allocation problem is feasible):
    a tension vector found here by an equality-constrained solve meets Gamma(F) F = tau* to 1e-9 N."""
    from scipy.optimize import minimize

    allocation = TowlineAllocation(GEOMETRY, MODEL_SCALE, SETTINGS, H)
    lo, hi = allocation.envelope()

    def force(F):
        return allocation.terms(np.tile(F, (H, 1)))["force"][0]

    for v in vertices(lo, hi)[[0, 3, 5, 6]]:
        res = minimize(
            lambda F: 0.5 * np.sum((F - allocation.f_hat) ** 2),
            np.full(5, 5.0),
            jac=lambda F: F - allocation.f_hat,
            constraints=[{"type": "eq", "fun": lambda F, v=v: force(F) - v}],
            bounds=list(zip(allocation.lower, allocation.upper)),
            method="SLSQP",
            options={"ftol": 1e-14, "maxiter": 200},
        )
        assert np.max(np.abs(force(res.x) - v)) < 1e-9
        t = allocation.terms(np.tile(res.x, (H, 1)))
        assert np.all((t["angle"][0] >= SETTINGS.angle_min) & (t["angle"][0] <= SETTINGS.angle_max))


def test_towline_allocation_meets_the_force_when_warm(towline_cases):
    """The third call on the same tau* (within a step every call starts where the step's first did), Gamma F = tau*
    to 1e-6 N at every vertex and interior point."""
    _, tau, _, _, third = towline_cases
    assert third.residual < 1e-6
    np.testing.assert_allclose(third.force, tau, atol=1e-6)


def test_towline_allocation_meets_the_force_on_the_first_call(towline_cases):
    """On its first call (from F_hat), Gamma F = tau* to 1e-6 N at every vertex and interior point."""
    _, tau, first, _, _ = towline_cases
    assert first.residual < 1e-6


def test_towline_allocation_residual_is_small(towline_cases):
    """What the allocation does achieve: warm, |Gamma F - tau*| < 1e-4 N (the penalty's 1e-5 N level), far below
    the ASVs' force resolution."""
    _, tau, _, _, third = towline_cases
    assert third.residual < 1e-4


def test_towline_warm_start_is_a_fixed_point(towline_cases):
    """Once converged, calling again on the same tau* returns the same tensions (the warm start is a fixed point)."""
    _, _, _, second, third = towline_cases
    np.testing.assert_allclose(third.tension, second.tension, atol=1e-6)


def test_towline_second_call_repeats_the_first(towline_cases):
    """Warm start across calls: a second call on the same tau* gives the same result as the first."""
    _, _, first, second, _ = towline_cases
    np.testing.assert_allclose(second.tension, first.tension, atol=1e-6)


def test_the_towline_allocation_keeps_every_side_line_taut_and_its_asv_steady_over_the_whole_force_box():
    """Over the force box's vertices and interior points, every side span lies in [span(taut tension), D_H,max]:
    0.7598-0.7688 m, a 9 mm band, and each side ASV stays within 2 cm of its place at rest. With the floor at
    D_H,min's 0.011 N instead, a line let go slack moved its span from 0.769 to 0.740 m and its ASV 3.7 cm, for
    a few hundredths of a newton: more than the formation tolerance, and what an ASV cannot follow within a
    sample (the negotiation then ran at its cap, harbour 100047 in 25 % of its steps)."""
    allocation = TowlineAllocation(GEOMETRY, MODEL_SCALE, SETTINGS, H)
    rest = allocation.allocate(np.zeros((H, 3))).offsets[0, :2]
    lo, hi = allocation.envelope()
    side = GEOMETRY.side_lines
    for seed in (50, 51, 52, 53):
        result = allocation.allocate(box_cases(lo, hi, seed))
        assert result.residual < 1e-6
        assert np.all(result.span[:, side] >= MODEL_SCALE.span(SETTINGS.taut_tension) - SPAN_TOL)
        assert np.all(result.span[:, side] <= SETTINGS.span_max + SPAN_TOL)
        assert np.abs(result.offsets[:, :2] - rest).max() < 0.02


def test_towline_allocation_at_rest_is_the_preferred_configuration():
    """At tau* = 0 the towline allocation keeps the preferred tensions F_hat (nominal 0.76 m spans): Gamma F_hat
    = 0 by symmetry, so F_hat is already optimal."""
    allocation = TowlineAllocation(GEOMETRY, MODEL_SCALE, SETTINGS, H)
    result = allocation.allocate(np.zeros((H, 3)))
    np.testing.assert_allclose(result.tension, np.tile(allocation.f_hat, (H, 1)), atol=1e-6)
    np.testing.assert_allclose(result.span[:, :4], SETTINGS.nominal_span, atol=1e-9)
    assert result.residual < 1e-9


def test_towline_allocation_checks_the_horizon():
    """tau* of another length than the horizon is refused."""
    allocation = TowlineAllocation(GEOMETRY, MODEL_SCALE, SETTINGS, H)
    with pytest.raises(ValueError, match="steps"):
        allocation.allocate(np.zeros((H + 1, 3)))


def test_with_the_lead_on_its_catenary_asv3_sits_at_its_lines_span_for_its_tension(towline_envelope):
    """lead_on_catenary (the coupled plant's runs): ASV 3 is placed ahead of the bow at its
    line's span for its tension (the least tension's span below ``lead_tension_min``), so
    that where the coupled plant's line pulls with the allocated tension is where ASV 3 is told to be."""
    import dataclasses

    settings = dataclasses.replace(SETTINGS, lead_on_catenary=True)
    allocation = TowlineAllocation(GEOMETRY, MODEL_SCALE, settings, H)
    result = allocation.allocate(box_cases(*towline_envelope, seed=52))
    lead = GEOMETRY.lead_line(MODEL_SCALE)
    assert result.tension[:, 4].min() < settings.lead_tension_min < result.tension[:, 4].max()
    expected = GEOMETRY.bow[0] + lead.span(np.maximum(result.tension[:, 4], settings.lead_tension_min))
    np.testing.assert_allclose(result.offsets[:, 2, 0], expected, rtol=1e-12)
    np.testing.assert_allclose(result.span[:, 4], expected - GEOMETRY.bow[0], rtol=1e-12)
    np.testing.assert_allclose(result.offsets[:, 2, 1], 0.0, atol=0)
    for h in range(H):
        np.testing.assert_allclose(GEOMETRY.gamma(result.offsets[h]) @ result.tension[h], result.force[h], atol=1e-9)


def test_within_a_step_the_towline_allocation_is_a_function_of_tau():
    """Every call of a step starts its SQP from the last step's solution, shifted, not from the call before: the
    same tau* gets the same tensions and formation whatever was asked in between (the negotiation's words are
    then a function of the object's plan). Started from the call before, an SQP left unconverged after its ten
    iterations went on from there, and an unchanged plan got offsets 2.4 cm apart call after call (a period-3
    cycle of the negotiation at its cap, seen in a campaign harbour)."""
    rng = np.random.default_rng(0)
    for _ in range(10):
        allocation = TowlineAllocation(GEOMETRY, MODEL_SCALE, SETTINGS, H)
        tau = np.tile([rng.uniform(-4, 8), rng.uniform(-7, 7), rng.uniform(-7, 7)], (H, 1))
        first = allocation.allocate(tau)
        allocation.allocate(np.zeros((H, 3)))
        again = allocation.allocate(tau)
        np.testing.assert_array_equal(again.tension, first.tension)
        np.testing.assert_array_equal(again.offsets, first.offsets)


@pytest.mark.parametrize("plant", ["ideal", "coupled"])
def test_the_side_lines_are_kept_taut_on_the_ideal_plant_and_just_slack_at_least_on_the_coupled_one(plant):
    """cfot.world.allocation_settings: on the ideal plant (no lines: a span is only where an ASV is put) the side
    tensions keep above taut_tension (0.1 N, taut); on the coupled plant (a taut real line is a spring of 1210 N/m
    on the ASV's position error) above slack_floor (0.0222 N, span 0.755 m: slack, but not down to D_H,min's
    0.011 N at 0.740 m: from 0.011 to 0.022 N a span moves 1.5 cm); on both the ASVs start at the knee's 0.76 m spans."""
    from cfot.config import load_config
    from cfot.world import allocation_settings, build_world, rest_offsets

    config = load_config("rotterdam", "towline", plant)
    settings = allocation_settings(config)
    allocation = TowlineAllocation(GEOMETRY, MODEL_SCALE, settings, H)
    floor = SETTINGS.taut_tension if plant == "ideal" else SETTINGS.slack_floor
    np.testing.assert_allclose(allocation.lower[:4], floor, rtol=1e-12)
    if plant == "coupled":
        assert 0.754 < MODEL_SCALE.span(floor) < 0.756 < SETTINGS.nominal_span
        assert floor > MODEL_SCALE.tension(SETTINGS.span_min)
    span = SETTINGS.nominal_span
    offsets = rest_offsets(build_world(config))
    np.testing.assert_allclose(offsets[0], GEOMETRY.side_offset_from_spans(span, span, 1), atol=1e-12)
