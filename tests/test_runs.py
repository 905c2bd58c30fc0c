"""The physical claims of whole runs (issue: "The transport system in one process").

Rotterdam and harbours of other kinds (a channel, a vessel crossing from starboard, a
gate, a hairpin), each in both configurations, are run once per test session (3-20 s
each) and every claim is checked on the recorded results.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cfot.config import config_from_scenario
from cfot.plant.reference import cross_track_error
from cfot.plant.scenario import load_scenario
from cfot.plant.vessel import ASV_LIMITS, OBJECT_LIMITS, wrap_angle
from cfot.simulation import build, run
from cfot.summary import body_offsets, clearances, hull_gap, planned_path, summarise

pytestmark = pytest.mark.slow

HERE = Path(__file__).parent / "scenarios"
TOL = 1e-6  # numerical slack on limits that the plant's states meet to rounding
#: Rotterdam, and harbours of other kinds (tests/scenarios), in both configurations: an
#: obstacle on the route, inside a bend, a crossing vessel, a head-on one, a gate, a hairpin,
#: a head-on one in a gate (waited for before it).
HARBOURS = ("rotterdam",) + tuple(str(HERE / f"{name}.toml") for name in ("channel", "crossing", "gate", "hairpin", "on_route", "inside_bend", "head_on", "narrows_head_on", "slow_head_on_through_a_cluster"))
CASES = [(name, configuration) for name in HARBOURS for configuration in ("constant", "towline")]


@pytest.fixture(scope="module", params=CASES, ids=lambda case: f"{Path(case[0]).stem}-{case[1]}")
def outcome(request):
    name, configuration = request.param
    scenario = load_scenario(name)
    sim = build(config_from_scenario(scenario, configuration=configuration))
    results = run(sim)
    return configuration, sim, results


def waypoints(sim):
    return sim.config.scenario.waypoints_array()


def test_the_object_reaches_the_last_waypoint(outcome):
    """The run ends with the object within 0.5 m of the last waypoint, at rest."""
    _, sim, r = outcome
    assert bool(r["reached_goal"])
    assert np.hypot(*(r["object_state"][-1, :2] - waypoints(sim)[-1])) < 0.5


def test_every_clearance_holds_at_every_step(outcome):
    """Object 2.51 m and ASVs 0.6275 m from every obstacle's edge; ASVs 0.6275 m apart."""
    _, sim, r = outcome
    c = clearances(r)
    scenario = sim.config.scenario
    present = {"static": len(scenario.static_array()) > 0, "moving": bool(scenario.moving_obstacles)}
    for who, limit in (("object", OBJECT_LIMITS.safety_distance), ("asv", ASV_LIMITS.safety_distance)):
        for kind in ("static", "moving"):
            value = c[f"{who}_{kind}"]
            if not present[kind]:
                assert value is None, f"a {kind} clearance without {kind} obstacles"
                continue
            assert value is not None, f"the {kind} obstacles are missing from the results"
            assert value >= limit, f"{who} came {value:.3f} m from a {kind} obstacle's edge"
    summary = summarise(r, waypoints(sim))
    assert summary["asv_separation_min_m"] >= ASV_LIMITS.safety_distance


def test_the_transport_gives_way_to_the_agv(outcome):
    """The AGV has right of way: at their closest approach the object is astern of it, never ahead of its bow."""
    _, sim, r = outcome
    if not sim.config.scenario.moving_obstacles:
        assert sim.config.scenario.name != "rotterdam", "Rotterdam lost its AGV"
        pytest.skip("this scenario has no moving obstacle, so there is no traffic to give way to")
    agv = sim.config.scenario.moving_obstacles[0]
    course = (np.asarray(agv.end) - np.asarray(agv.start)) / np.hypot(*(np.asarray(agv.end) - np.asarray(agv.start)))
    legs = np.diff(waypoints(sim), axis=0)
    track = r["moving_obstacles"][0]
    moving = (r["t"] >= agv.depart) & (r["t"] < agv.arrival)
    rel = r["object_state"][:, :2] - track
    d = np.hypot(*rel.T)
    k = int(np.argmin(np.where(moving, d, np.inf)))
    if np.max(-(legs / np.hypot(*legs.T)[:, None]) @ course) > np.cos(np.radians(30.0)):
        if "by its timing alone" not in str(r["passage_notes"]):
            # Rule 14: passed port to port, the vessel on the object's port side at the closest approach.
            k_all = int(np.argmin(d))
            c, s = np.cos(r["object_state"][k_all, 2]), np.sin(r["object_state"][k_all, 2])
            assert -s * rel[k_all, 0] + c * rel[k_all, 1] > 0.0, "the vessel met head-on was passed starboard to starboard"
            return
        # Met in a narrows (narrows_head_on): waited for, at rest short of it, as it comes by.
        assert abs(float(r["object_state"][k, 3])) < 0.02, f"the object was not waiting at the closest approach (surge {r['object_state'][k, 3]:.3f} m/s)"
        return
    heading = (np.asarray(agv.end) - np.asarray(agv.start)) / np.hypot(*(np.asarray(agv.end) - np.asarray(agv.start)))
    assert d[k] < 6.0, "the transport never met the AGV"
    assert rel[k] @ heading < 0.0, "the object passed ahead of the AGV"


def test_median_cross_track_error_is_small(outcome):
    """From the path the passage planned (round the obstacles), not the waypoints' polyline."""
    _, sim, r = outcome
    assert np.median(cross_track_error(r["object_state"][:, :2], planned_path(r))) < 0.2


def test_asv_thrust_velocities_and_tensions_within_table_2(outcome):
    _, _, r = outcome
    thrust = r["asv_tau"] + r["asv_tow"]
    assert np.all(np.abs(thrust) <= np.asarray(ASV_LIMITS.force_max) + TOL)
    nu = r["asv_state"][:, :, 3:]
    assert np.all(nu >= np.asarray(ASV_LIMITS.velocity_min) - TOL)
    assert np.all(nu <= np.asarray(ASV_LIMITS.velocity_max) + TOL)
    obj = r["object_state"][:, 3:]
    assert np.all(obj >= np.asarray(OBJECT_LIMITS.velocity_min) - TOL)
    assert np.all(obj <= np.asarray(OBJECT_LIMITS.velocity_max) + TOL)
    assert np.all(r["towline_tension"] >= -TOL)
    assert np.all(r["towline_tension"] <= 20.0 + TOL)


def test_object_force_within_what_the_towlines_deliver(outcome):
    """The force the object receives (Gamma F) stays in the box derived from the towlines.

    The towline allocation meets Gamma F = tau* through a penalty of weight 1e6, to a
    few micronewtons: 1e-4 N of slack, not more.
    """
    _, sim, r = outcome
    lo, hi = sim.force_limits
    assert np.all(r["object_tau"] >= lo - 1e-4)
    assert np.all(r["object_tau"] <= hi + 1e-4)


def test_no_asv_touches_the_hull(outcome):
    _, _, r = outcome
    assert hull_gap(r) > 0.0


def test_formation_and_iterations(outcome):
    """Constant: every ASV within 2 eps_con of its offset, median <= 3 iterations; towline: spans and angles in range."""
    config, sim, r = outcome
    if config == "constant":
        error = np.hypot(*(body_offsets(r["object_state"], r["asv_state"]) - r["formation_offset"]).transpose(2, 0, 1))
        assert error[:, 1:].max() <= 2 * 0.01
        assert np.median(r["admm_iterations"]) <= 3
    else:
        side = r["towline_span"][:, :4]
        assert side.min() >= 0.74 - 1e-6 and side.max() <= 0.77 + 1e-6
        angle = np.degrees(r["towline_angle"][:, :4])
        assert angle.min() >= 20.0 - 1e-6 and angle.max() <= 30.0 + 1e-6


def test_recorded_states_follow_the_plant_model(outcome):
    """Integrating the ideal plant's model from the recorded state and input gives the next recorded state."""
    _, sim, r = outcome
    K = r["admm_iterations"].shape[0]
    for k in range(0, K, 7):
        nxt = sim.object_model.step(r["object_state"][k], r["object_tau"][k])
        np.testing.assert_allclose(nxt, r["object_state"][k + 1], atol=1e-9)
        for i in range(r["asv_state"].shape[0]):
            nxt = sim.asv_model.step(r["asv_state"][i, k], r["asv_tau"][i, k])
            np.testing.assert_allclose(nxt, r["asv_state"][i, k + 1], atol=1e-9)


def test_tow_forces_add_up_to_the_force_on_the_object(outcome):
    """Through massless lines, the ASVs' tow forces (rotated to NED) sum to the object's force (in NED)."""
    _, _, r = outcome
    K = r["admm_iterations"].shape[0]
    for k in range(K):
        total = np.zeros(2)
        for i in range(r["asv_state"].shape[0]):
            yaw = r["asv_state"][i, k, 2]
            c, s = np.cos(yaw), np.sin(yaw)
            fx, fy = r["asv_tow"][i, k, :2]
            total += [c * fx - s * fy, s * fx + c * fy]
        yaw = r["object_state"][k, 2]
        c, s = np.cos(yaw), np.sin(yaw)
        fx, fy = r["object_tau"][k, :2]
        np.testing.assert_allclose(total, [c * fx - s * fy, s * fx + c * fy], atol=1e-6)


def test_heading_of_the_asvs_follows_the_object(outcome):
    _, _, r = outcome
    diff = wrap_angle(r["asv_state"][:, :, 2] - r["object_state"][None, :, 2])
    assert np.degrees(np.abs(diff)).max() < 10.0


def test_an_obstacle_just_past_a_corner_is_passed():
    """An anchored vessel 13 m past a corner, another mid-leg: the transport reaches the goal, clear of both.

    (This scenario once deadlocked: the object came wide out of the corner into the next
    obstacle's ramp rows, which were drawn about the route, and stopped dead.)
    """
    scenario = load_scenario(str(HERE / "corner_obstacle.toml"))
    results = run(build(config_from_scenario(scenario)))
    assert bool(results["reached_goal"])
    assert np.hypot(*(results["object_state"][-1, :2] - scenario.waypoints_array()[-1])) < 0.5
    c = clearances(results)
    assert c["object_static"] >= OBJECT_LIMITS.safety_distance
    assert c["asv_static"] >= ASV_LIMITS.safety_distance
    error = np.hypot(*(body_offsets(results["object_state"], results["asv_state"]) - results["formation_offset"]).transpose(2, 0, 1))
    assert error[:, 1:].max() <= 2 * 0.01
