"""The passage planned before the run (cfot.optim.passage): where the path goes round the
discs, when the time law gives way, and where it holds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cfot.agents.controller import AsvSettings
from cfot.config import config_from_scenario, load_config
from cfot.coordinator.object_mpc import ObjectSettings
from cfot.optim.passage import Footprint, PassageSettings, plan_passage, plan_route
from cfot.outcome import Limits, judge
from cfot.plant.formation import TowGeometry
from cfot.plant.reference import ReferenceSettings, make_reference, smoothed_path
from cfot.plant.scenario import MovingObstacle, Scenario, StaticObstacle, load_scenario
from cfot.plant.vessel import ASV_LIMITS, OBJECT_LIMITS
from cfot.simulation import build, run
from cfot.world import arrived, build_world, footprint

FOOTPRINT = Footprint(OBJECT_LIMITS.safety_distance, ASV_LIMITS.safety_distance, TowGeometry().constant_offsets())
SETTINGS = PassageSettings()
STRAIGHT = np.array([[0.0, 0.0], [80.0, 0.0]])
SPEED = 0.4


def plan(waypoints, statics=(), movings=()):
    base = smoothed_path(np.asarray(waypoints, float), SPEED, ReferenceSettings())
    statics = np.array(statics, float).reshape(-1, 3)
    return plan_passage(base, SPEED, 1.0, statics, list(movings), FOOTPRINT)


def clearance(points: np.ndarray, disc) -> float:
    return float(np.min(np.hypot(*(points - np.asarray(disc[:2])).T)) - disc[2])


def test_open_water_keeps_the_paper_reference_exactly():
    passage = plan(STRAIGHT)
    nominal = make_reference(STRAIGHT, SPEED, 1.0)
    assert passage.held_reason == "" and passage.detours == [] and passage.give_way == []
    np.testing.assert_array_equal(passage.reference.position, nominal.position)
    np.testing.assert_array_equal(passage.reference.velocity, nominal.velocity)


@pytest.mark.parametrize("offset", [0.0, 0.8, -1.5])
def test_an_obstacle_on_the_route_is_passed_with_the_transport_clear(offset):
    disc = (40.0, offset, 1.2)
    passage = plan(STRAIGHT, [disc])
    path = passage.reference.path
    need = FOOTPRINT.half_width + SETTINGS.margin
    assert passage.held_reason == ""
    assert clearance(path, disc) >= need - 0.02
    # on the side away from the disc; one on the route is left to port (the path goes to starboard)
    k = int(np.argmin(np.hypot(*(path - disc[:2]).T)))
    assert np.sign(path[k, 1] - disc[1]) == (-np.sign(offset) if offset else 1.0)
    # the path rejoins the route, and the reference's yaw rate stays within its bound
    np.testing.assert_allclose(path[-1], STRAIGHT[-1], atol=1e-9)
    assert np.max(np.abs(passage.reference.velocity[:, 2])) <= ReferenceSettings().max_yaw_rate + 1e-6


def test_two_discs_too_close_to_pass_between_are_passed_on_one_side():
    # 3 m between edges, where the transport needs 5.02 m: both are left to port
    discs = [(40.0, 1.5, 0.8), (40.0, -2.3, 0.8)]
    passage = plan(STRAIGHT, discs)
    assert passage.held_reason == ""
    need = FOOTPRINT.half_width + SETTINGS.margin
    for disc in discs:
        assert clearance(passage.reference.path, disc) >= need - 0.02


def test_the_reference_keeps_to_the_narrows_speed_where_the_water_is_narrow_and_only_there():
    # A gate with 5.6 m of water (the transport needs 5.02 m plus 0.4 m of margin), on a fast route.
    speed = 0.6
    gate = np.array([(40.0, 4.2, 1.4), (40.0, -4.2, 1.4)])
    base = smoothed_path(STRAIGHT, speed, ReferenceSettings())
    passage = plan_passage(base, speed, 1.0, gate, [], FOOTPRINT)
    ref = passage.reference
    edges = np.hypot(*(ref.position[:, None, :] - gate[None, :, :2]).transpose(2, 0, 1)) - gate[None, :, 2]  # [K, 2]: to starboard, to port
    narrow = edges.sum(axis=1) - 2.0 * (FOOTPRINT.half_width + SETTINGS.margin) < SETTINGS.narrows_spare
    assert narrow.any() and np.all(ref.velocity[narrow, 0] <= SETTINGS.narrows_speed + 1e-6)
    assert ref.velocity[:, 0].max() > speed - 1e-3  # at the route's speed elsewhere
    free = plan_passage(base, speed, 1.0, gate, [], FOOTPRINT, settings=PassageSettings(narrows_speed=speed))
    assert free.reference.duration < ref.duration
    # One of the two discs alone, passed as close: open water on the other side, no cap.
    alone = plan_passage(base, speed, 1.0, gate[:1], [], FOOTPRINT)
    assert alone.reference.velocity[:, 0].max() > speed - 1e-3 and alone.reference.duration < ref.duration


def test_a_wall_with_a_gate_too_narrow_is_held_short_of_it():
    gate = [(40.0, 3.0, 1.0), (40.0, -3.0, 1.0)]  # 4 m between edges
    walls = [(40.0, 3.0 + 2.0 * k, 1.0) for k in range(1, 30)] + [(40.0, -3.0 - 2.0 * k, 1.0) for k in range(1, 30)]
    passage = plan(STRAIGHT, gate + walls)
    assert passage.held_reason.startswith("no passage near")
    ref = passage.reference
    assert ref.velocity[-1, 0] == 0.0 and ref.position[-1, 0] < 40.0 - 1.0 - FOOTPRINT.half_width
    pts = FOOTPRINT.points(ref.position, ref.yaw)
    for disc in gate + walls:
        gaps = np.hypot(*(pts - np.asarray(disc[:2])).transpose(2, 0, 1)) - disc[2]
        assert np.all(gaps >= FOOTPRINT.safeties), "the held transport must stay clear of every disc"


def _crossing(from_starboard: bool, depart: float) -> MovingObstacle:
    east = 25.0 if from_starboard else -25.0
    return MovingObstacle(start=(40.0, east), end=(40.0, -east), speed=0.3, depart=depart, radius=0.6)


def test_a_vessel_crossing_from_starboard_is_given_way_to_astern():
    vessel = _crossing(True, 25.0)  # on the nominal timing both would be at the crossing at about 110 s
    passage = plan(STRAIGHT, movings=[vessel])
    ref = passage.reference
    assert passage.give_way and passage.unresolved == []
    # the transport reaches the vessel's track only after the vessel has crossed the route
    k = int(np.argmax(ref.position[:, 0] + FOOTPRINT.offsets[:, 0].max() >= 40.0 - vessel.radius))
    assert vessel.position(ref.t[k])[1] < 0.0, "the transport crossed ahead of a vessel coming from starboard"
    pts = FOOTPRINT.points(ref.position, ref.yaw)
    gaps = np.hypot(*(pts - vessel.position(ref.t)[:, None, :]).transpose(2, 0, 1)) - vessel.radius
    assert np.all(gaps >= FOOTPRINT.safeties)


def test_a_vessel_met_head_on_is_passed_port_to_port():
    vessel = MovingObstacle(start=(80.0, 0.3), end=(0.0, -0.3), speed=0.3, depart=20.0, radius=0.6)
    passage = plan(STRAIGHT, movings=[vessel])
    ref = passage.reference
    rel = vessel.position(ref.t) - ref.position
    k = int(np.argmin(np.hypot(*rel.T)))
    assert rel[k, 1] < 0.0, "the vessel met head on must be on the transport's port side (west of a northbound route)"
    pts = FOOTPRINT.points(ref.position, ref.yaw)
    gaps = np.hypot(*(pts - vessel.position(ref.t)[:, None, :]).transpose(2, 0, 1)) - vessel.radius
    assert np.all(gaps >= FOOTPRINT.safeties)
    assert passage.unresolved == []


def _gaps(passage, vessel) -> np.ndarray:
    """[R, 1 + N]: each of the transport's points' distance beyond its safety distance from the vessel's edge."""
    ref = passage.reference
    pts = FOOTPRINT.points(ref.position, ref.yaw)
    return np.hypot(*(pts - vessel.position(ref.t)[:, None, :]).transpose(2, 0, 1)) - vessel.radius - FOOTPRINT.safeties


def test_a_vessel_through_the_start_is_escaped_to_where_the_next_one_passes_clear(monkeypatch):
    # Two vessels cross the route from port: the first through the start area at about 80 s,
    # the second 25 m on at about 110 s. Waiting at the start would be run over by the first;
    # running on at full speed meets the second. The way out: on to the water between their
    # tracks, and wait there.
    first = MovingObstacle(start=(1.0, -24.0), end=(1.0, 40.0), speed=0.3, depart=0.0, radius=0.6)
    second = MovingObstacle(start=(25.0, -33.0), end=(25.0, 40.0), speed=0.3, depart=0.0, radius=0.6)
    passage = plan(STRAIGHT, movings=[first, second])
    ref = passage.reference
    assert passage.unresolved == [] and passage.give_way
    assert np.all(_gaps(passage, first) >= 0.0) and np.all(_gaps(passage, second) >= 0.0)
    waiting = ref.velocity[:, 0] < 1e-3
    assert np.any(waiting & (ref.position[:, 0] > 10.0) & (ref.position[:, 0] < 25.0)), "it waits between the tracks"
    # Without the way out (nor running on when trapped) the time law brakes at the start, and
    # the first vessel runs it down.
    from cfot.optim import passage as module

    monkeypatch.setattr(module._Grid, "escape", lambda self, *args, **kwargs: None)
    monkeypatch.setattr(module._Grid, "worst_going", lambda self, *args, **kwargs: -np.inf)
    assert np.min(_gaps(plan(STRAIGHT, movings=[first, second]), first)) < -1.0


def test_where_braking_keeps_the_clearances_the_transport_brakes(monkeypatch):
    # Rotterdam gives way to the AGV crossing from starboard by braking into its margins at
    # about 200 s, where nothing keeps them whole; the clearances are kept, so no way out is
    # run for (running on, judged on the clearances alone, would cross closer ahead of the AGV).
    config = load_config(Path(__file__).resolve().parents[1] / "plant" / "scenarios" / "rotterdam.toml", "towline")
    with_escape = build_world(config).passage.reference
    from cfot.optim import passage as module

    monkeypatch.setattr(module._Grid, "escape", lambda self, *args, **kwargs: None)
    without = build_world(config).passage.reference
    np.testing.assert_array_equal(with_escape.position, without.position)
    np.testing.assert_array_equal(with_escape.velocity, without.velocity)


def test_a_slow_route_runs_above_its_speed_to_get_out_of_the_way():
    # At the route's 0.15 m/s the transport cannot leave the first vessel's track before it
    # comes (about 40 s); the way out runs at up to escape_speed, then slows back to 0.15 m/s
    # within the reference's acceleration bounds.
    first = MovingObstacle(start=(1.0, -12.0), end=(1.0, 40.0), speed=0.3, depart=0.0, radius=0.6)
    second = MovingObstacle(start=(25.0, -33.0), end=(25.0, 40.0), speed=0.3, depart=0.0, radius=0.6)
    speed, reference = 0.15, ReferenceSettings()
    base = smoothed_path(STRAIGHT, speed, reference)

    def planned(escape_speed):
        settings = PassageSettings(escape_speed=escape_speed)
        return plan_passage(base, speed, 1.0, np.zeros((0, 3)), [first, second], FOOTPRINT, reference, settings)

    passage = planned(0.4)
    u = passage.reference.velocity[:, 0]
    assert speed + 0.1 < u.max() <= 0.4 + 1e-6 and u[-1] == 0.0
    assert np.all(np.diff(u) <= reference.max_acceleration + 1e-6)
    top = int(np.argmax(u))
    back = top + int(np.argmax(u[top:] <= speed + 1e-3))  # back at the route's speed
    assert back > top and np.all(np.diff(u[top : back + 1]) >= -reference.max_deceleration - 1e-4)
    assert np.min(_gaps(passage, first)) > 1.0 and np.min(_gaps(passage, second)) > 1.0
    slow = planned(0.0)  # no faster than the route: trapped, it runs on and only just clears the first
    assert slow.reference.velocity[:, 0].max() <= speed + 1e-3 and np.min(_gaps(slow, first)) < 1.0


# Campaign harbour 100122 (--seed 1): the route, and a vessel crossing its first leg's end and
# one overtaking along it from 11.4 m astern at 0.5 m/s through the start.
OVERTAKEN_AT_THE_START = (
    ((-7.82, 46.76), (2.84, 44.05), (61.33, 98.3)),
    (
        MovingObstacle(start=(2.29, 41.74), end=(-18.83, 63.01), speed=0.381, depart=0.0, radius=0.4),
        MovingObstacle(start=(-18.75, 49.91), end=(15.79, 40.45), speed=0.5, depart=0.0, radius=0.72),
    ),
)


def test_trapped_on_the_track_of_a_vessel_from_astern_the_transport_runs_on_rather_than_waits(monkeypatch):
    # Campaign harbour 100122: a vessel from astern overtakes along the first leg through the
    # start (0.15 m off it) at 0.5 m/s, faster than the route, and another crosses its end.
    # No run keeps even the clearances: from rest the transport cannot be off the track in
    # time. Braking and waiting at the start is run down; running on to the refuge clears it.
    route, vessels = np.array(OVERTAKEN_AT_THE_START[0]), list(OVERTAKEN_AT_THE_START[1])

    def planned():
        return plan_route(route, 0.449, 1.0, np.zeros((0, 3)), vessels, FOOTPRINT)

    passage = planned()
    assert passage.refuge and passage.held_reason == ""
    assert min(np.min(_gaps(passage, v)) for v in vessels) > 0.0
    from cfot.optim import passage as module

    monkeypatch.setattr(module._Grid, "worst_going", lambda self, *args, **kwargs: -np.inf)
    assert np.min(_gaps(planned(), vessels[1])) < -1.0


@pytest.mark.parametrize("start, end", [((12.0, 0.5), (-30.0, 1.5)), ((11.0, -0.7), (-13.0, 4.4))])
def test_a_vessel_coming_down_the_route_through_the_start_is_waited_for_in_a_refuge(start, end):
    # Met head on within the transport's first metres (campaign harbour 100105's geometry):
    # no time law on the route avoids it, and the route steps off its track first.
    vessel = MovingObstacle(start=start, end=end, speed=0.24, depart=0.0, radius=0.7)
    route = np.array([[0.0, 0.0], [60.0, 0.0]])

    def planned(settings):
        return plan_route(route, SPEED, 1.0, np.zeros((0, 3)), [vessel], FOOTPRINT, ReferenceSettings(), settings)

    passage = planned(SETTINGS)
    assert passage.refuge and passage.held_reason == ""
    assert np.min(_gaps(passage, vessel)) > 1.0  # every point beyond its safety distance, by a metre
    np.testing.assert_allclose(passage.reference.position[-1], route[-1], atol=1e-6)
    without = planned(PassageSettings(refuge_ahead=()))
    assert without.refuge == "" and np.min(_gaps(without, vessel)) < 0.0


# Campaign harbour 808000067: a vessel crosses 0.4 m ahead of the forward ASV's place at the
# start and is there in about 19 s; the object is at its clearance (2.89 of 2.91 m). Off
# the track is astern of the start: a refuge ahead leaves the forward ASV on it.
CROSSED_AHEAD_AT_THE_START = (
    ((26.72, -11.25), (35.98, -16.65), (31.91, -47.54), (90.01, -29.85), (91.98, -76.03)),
    ((87.18, -33.85, 0.35), (32.35, -18.43, 0.46)),
    (
        MovingObstacle(start=(25.97, -17.68), end=(41.0, 5.28), speed=0.314, depart=0.0, radius=0.4),
        MovingObstacle(start=(95.81, -71.83), end=(81.41, -19.64), speed=0.32, depart=563.2, radius=0.69),
    ),
)


def test_a_vessel_crossing_just_ahead_of_the_start_is_waited_for_in_a_refuge_astern():
    route, statics, vessels = (np.array(x, float) if i < 2 else list(x) for i, x in enumerate(CROSSED_AHEAD_AT_THE_START))

    def planned(settings):
        return plan_route(route, 0.226, 1.0, statics, vessels, FOOTPRINT, ReferenceSettings(), settings)

    passage = planned(SETTINGS)
    assert "astern" in passage.refuge and passage.held_reason == "", passage.refuge
    assert np.min(_gaps(passage, vessels[0])) > 0.4  # every point of the transport clear of the crossing vessel
    np.testing.assert_allclose(passage.reference.position[-1], route[-1], atol=1e-6)
    ahead_only = planned(PassageSettings(refuge_ahead=(4.0,)))
    assert "astern" not in ahead_only.refuge and np.min(_gaps(ahead_only, vessels[0])) < 0.0


def test_a_vessel_met_head_on_in_a_gate_too_narrow_to_pass_beside_it_is_waited_for_before_the_gate():
    # The gate has 6.8 m of water (the transport needs 5.4 m), the vessel is in it when the
    # transport would arrive: stepping aside of it there leaves no way (campaign harbours
    # 3133700009 and 3133700030 were held so), waiting before the gate for it does.
    scenario = load_scenario(str(Path(__file__).parent / "scenarios" / "narrows_head_on.toml"))
    vessel = scenario.moving_obstacles[0]
    statics = scenario.static_array()
    passage = plan(STRAIGHT, statics, [vessel])
    assert passage.held_reason == "" and passage.meetings == 0 and passage.unresolved == []
    assert any("by its timing alone" in note and "no passage near" in note for note in passage.give_way), passage.give_way
    assert np.min(_gaps(passage, vessel)) > 0.0
    path = passage.reference.path
    assert min(clearance(path, disc) for disc in statics) >= FOOTPRINT.half_width + SETTINGS.margin - 0.02
    # It waits short of the gate (x = 30 m) while the vessel is within its clearance of the gate.
    gate_x = 30.0
    in_gate = np.abs(vessel.position(passage.reference.t)[:, 0] - gate_x) < vessel.radius + FOOTPRINT.half_width
    assert in_gate.any() and np.all(passage.reference.position[in_gate, 0] < gate_x - FOOTPRINT.half_width)
    np.testing.assert_allclose(passage.reference.position[-1], STRAIGHT[-1], atol=1e-6)


def test_settings_refuse_what_cannot_plan():
    with pytest.raises(ValueError, match="spacing"):
        PassageSettings(spacing=0.0)
    with pytest.raises(ValueError, match="margin"):
        PassageSettings(margin=-0.1)
    with pytest.raises(ValueError, match="refuge_aside"):
        PassageSettings(refuge_aside=(4.0, -1.0))
    with pytest.raises(ValueError, match="refuge_ahead"):
        PassageSettings(refuge_ahead=(4.0, float("nan")))
    with pytest.raises(ValueError, match="refuge_ahead"):
        PassageSettings(refuge_ahead=[4.0])
    assert PassageSettings(refuge_ahead=(4.0, -4.0, 0.0)).refuge_ahead == (4.0, -4.0, 0.0)  # astern and abeam refuges
    with pytest.raises(ValueError, match="escape_speed"):
        PassageSettings(escape_speed=-0.1)
    with pytest.raises(ValueError, match="narrows_speed"):
        PassageSettings(narrows_speed=0.0)


@pytest.mark.slow
def test_a_run_into_a_gate_too_narrow_ends_held_with_no_violation():
    scenario = Scenario(
        name="narrow",
        dt=1.0,
        speed=0.4,
        waypoints=((0.0, 0.0), (30.0, 0.0)),
        static_obstacles=tuple(StaticObstacle(position=(22.0, sign * (3.0 + 2.0 * k)), radius=1.0) for k in range(25) for sign in (1, -1)),
    )
    config = config_from_scenario(scenario)
    results = run(build(config))
    verdict = judge(results, scenario.waypoints_array()[-1], Limits.of(config))
    assert verdict.outcome == "held", verdict
    assert verdict.violations == ("not_arrived",)
    assert verdict.held_reason.startswith("no passage near")


def route_plan(waypoints, statics=(), settings=SETTINGS):
    return plan_route(np.asarray(waypoints, float), SPEED, 1.0, np.array(statics, float).reshape(-1, 3), [], FOOTPRINT, ReferenceSettings(), settings)


@pytest.mark.parametrize("where", [30.0, 54.0])
def test_a_cluster_across_the_route_is_gone_round(where):
    """Three touching discs across the route, 8.4 m wide, mid-route or 6 m before the goal: the sideways
    deviation alone cannot pass them (the goal is fixed, the curvature bounded), the route is taken round
    them, and the object's centre keeps the transport's half-width and margin off every edge."""
    cluster = [(where, -3.0, 1.2), (where, 0.0, 1.2), (where, 3.0, 1.2)]
    route = np.array([[0.0, 0.0], [60.0, 0.0]])
    alone = plan(route, cluster)
    passage = route_plan(route, cluster)
    assert passage.held_reason == "", passage.held_reason
    if where > 50.0:
        assert alone.held_reason.startswith("no passage near"), "the deviation alone was expected to hold"
    assert bool(passage.rerouted) == bool(alone.held_reason)
    for disc in cluster:
        assert clearance(passage.reference.position, disc) >= FOOTPRINT.half_width + SETTINGS.margin - 0.05
    np.testing.assert_allclose(passage.reference.position[-1], route[-1], atol=1e-9)


def test_a_vessel_come_to_rest_across_the_route_with_discs_either_side_is_gone_round():
    # It arrives (at 72 s) long before the transport gets there and stays: a disc for good,
    # gone round with the static ones (campaign harbour 808000037; it was held short of it).
    route = np.array([[0.0, 0.0], [60.0, 0.0]])
    statics = [(54.0, -3.0, 1.2), (54.0, 3.0, 1.2)]
    vessel = MovingObstacle(start=(34.0, -30.0), end=(54.0, 0.0), speed=0.5, depart=0.0, radius=1.2)
    passage = plan_route(route, SPEED, 1.0, np.array(statics), [vessel], FOOTPRINT, ReferenceSettings(), SETTINGS)
    assert passage.held_reason == "" and any("moving_obstacles[0] (where it stays)" in r for r in passage.rerouted), passage.rerouted
    for disc in statics + [(54.0, 0.0, 1.2)]:
        assert clearance(passage.reference.position, disc) >= FOOTPRINT.half_width + SETTINGS.margin - 0.05
    assert passage.meetings == 0 and np.min(_gaps(passage, vessel)) > 0.0
    np.testing.assert_allclose(passage.reference.position[-1], route[-1], atol=1e-9)


BY_THE_START = (3.6, -2.1, 1.37)  # 2.80 m of water at the start (2.51 m of safety distance), none a knot on (campaign harbour 246800032)


def test_a_disc_by_the_start_that_no_deviation_clears_is_gone_round_from_the_start():
    passage = route_plan([[0.0, 0.0], [40.0, 0.0]], [BY_THE_START])
    assert passage.held_reason == "" and passage.rerouted == ["static_obstacles[0]"]
    assert clearance(passage.reference.path, BY_THE_START) >= FOOTPRINT.half_width + SETTINGS.margin - 0.02
    np.testing.assert_allclose(passage.reference.position[-1], [40.0, 0.0], atol=1e-6)


@pytest.mark.slow
def test_a_start_with_no_clear_knot_ahead_is_held_where_it_starts_and_the_run_ends_held():
    # Not gone round (no reroutes): the hold is within the goal tolerance of the start, where
    # the transport stands clear, not a metre on inside the disc's safety distance (the run
    # had gone on to its step limit, judged failed).
    scenario = Scenario(name="by_the_start", dt=1.0, speed=0.4, waypoints=((0.0, 0.0), (40.0, 0.0)),
                        static_obstacles=(StaticObstacle(position=BY_THE_START[:2], radius=BY_THE_START[2]),),
                        tables={"passage": {"reroutes": 0}})
    config = config_from_scenario(scenario)
    passage = build_world(config).passage
    assert passage.held_reason.startswith("no passage near (0.5, 0.0) by static_obstacles[0]")
    assert np.hypot(*passage.reference.position[-1]) <= config.run.goal_tolerance
    results = run(build(config))
    verdict = judge(results, scenario.waypoints_array()[-1], Limits.of(config))
    assert verdict.outcome == "held" and verdict.violations == ("not_arrived",), verdict


def test_a_held_transport_carried_past_its_hold_has_arrived_there():
    """At rest, the reference over, nearest to the hold: arrived (it does not go astern to the hold);
    nearer an earlier point of the reference, or where the passage does not hold, not."""
    held = Scenario(name="by_the_goal", dt=1.0, speed=0.4, waypoints=((0.0, 0.0), (40.0, 0.0)),
                    static_obstacles=(StaticObstacle(position=(40.0, 2.2), radius=0.5),))
    w = build_world(config_from_scenario(held))
    assert w.passage.held_reason.startswith("no passage near")
    hold, end = w.reference.position[-1], w.reference.duration
    assert hold[0] < 38.0  # held short of the goal
    at_rest = lambda north, east: np.array([north, east, 0.0, 0.0, 0.0, 0.0])  # noqa: E731
    assert arrived(w, end, at_rest(*hold))
    assert arrived(w, end, at_rest(hold[0] + 1.5, hold[1] - 1.0))  # carried past it, and aside
    assert not arrived(w, end - 1.0, at_rest(hold[0] + 1.5, hold[1] - 1.0))  # the reference not over
    assert not arrived(w, end, at_rest(hold[0] - 3.0, hold[1]))  # short of it
    moving = at_rest(hold[0] + 1.5, hold[1])
    moving[3] = 0.1
    assert not arrived(w, end, moving)
    free = build_world(config_from_scenario(Scenario(name="free", dt=1.0, speed=0.4, waypoints=((0.0, 0.0), (40.0, 0.0)))))
    assert free.passage.held_reason == ""
    assert arrived(free, free.reference.duration, at_rest(40.2, 0.0))
    assert not arrived(free, free.reference.duration, at_rest(41.5, 0.0))  # past the goal is not at it


def test_a_wall_beyond_the_reroute_reach_still_holds():
    """A wall of discs 100 m long across the route with a gap narrower than the transport: no way round
    within reroute_reach of the route, so the passage holds before it, naming the gate's discs."""
    wall = [(22.0, sign * (3.0 + 2.0 * k), 1.0) for k in range(25) for sign in (1, -1)]
    passage = route_plan([[0.0, 0.0], [30.0, 0.0]], wall)
    assert passage.held_reason.startswith("no passage near"), passage.held_reason
    assert passage.rerouted == []
    wider = route_plan([[0.0, 0.0], [30.0, 0.0]], wall, PassageSettings(reroute_reach=80.0))
    assert wider.held_reason == "" and len(wider.rerouted) == 1


def test_the_passage_keeps_out_of_every_bow_box_the_controllers_close():
    """The controllers keep a vessel ahead of a moving one's bow on its side of the track within
    moving_reach of its clearance; the passage must keep the transport out of at least that box."""
    assert PassageSettings().bow_reach >= max(ObjectSettings().moving_reach, AsvSettings().moving_reach)


def _planned_gaps(config, passage) -> np.ndarray:
    """[V]: over the planned passage and the rest at its end until every vessel has arrived, the least
    gap of the object or an ASV (at its formation place) to each vessel's edge, less its safety distance."""
    fp = footprint(config)
    ref = passage.reference
    movings = config.scenario.moving_obstacles
    t = np.arange(0.0, max([ref.t[-1]] + [o.arrival for o in movings]) + 30.0, 0.25)
    position = np.column_stack([np.interp(t, ref.t, ref.position[:, 0]), np.interp(t, ref.t, ref.position[:, 1])])
    pts = fp.points(position, np.interp(t, ref.t, np.unwrap(ref.yaw)))
    return np.array([np.min(np.hypot(*(pts - o.position(t)[:, None, :]).transpose(2, 0, 1)) - o.radius - fp.safeties) for o in movings])


def test_a_vessel_overtaking_across_the_route_past_a_corner_is_stepped_aside_of():
    """Campaign harbour 424200011: the planned formation keeps every safety distance to both vessels."""
    config = load_config(Path(__file__).parent / "scenarios" / "overtaken_at_a_corner.toml")
    passage = build_world(config).passage
    assert passage.held_reason == "" and passage.unresolved == []
    assert np.all(_planned_gaps(config, passage) >= 0.0), _planned_gaps(config, passage)


def test_a_vessel_at_rest_where_the_delayed_transport_passes_is_kept_clear_of():
    """Campaign harbour 100071: the planned formation keeps every safety distance to both vessels,
    the one it gave way to and the one lying at rest beside the route when it passes, later than planned."""
    config = load_config(Path(__file__).parent / "scenarios" / "resting_place.toml")
    passage = build_world(config).passage
    assert passage.give_way and passage.held_reason == ""
    assert np.all(_planned_gaps(config, passage) >= 0.0), _planned_gaps(config, passage)


def test_the_transport_starts_as_the_scenario_heads_it_or_else_along_its_planned_path():
    # 100122's geometry: the passage steps to a refuge 6 m to port of the first leg from the
    # start, so without a heading the transport lies that way at rest; with one, as it says.
    from cfot.campaign.feasibility import TransportNeeds, start_positions
    from cfot.world import initial_states, rest_offsets

    route, vessels = OVERTAKEN_AT_THE_START
    leg = np.arctan2(route[1][1] - route[0][1], route[1][0] - route[0][0])
    for heading in (None, 100.0):
        scenario = Scenario(name="start", dt=1.0, speed=0.449, waypoints=route, moving_obstacles=vessels, heading=heading)
        world = build_world(config_from_scenario(scenario))
        obj, asvs = initial_states(world, rest_offsets(world))
        if heading is None:
            assert world.passage.refuge and obj[2] == world.passage.reference.yaw[0]
            assert abs(obj[2] - leg) > np.radians(30.0)  # the refuge's way, not the first leg's
        else:
            assert obj[2] == pytest.approx(np.radians(heading))
        np.testing.assert_allclose(asvs[:, 2], obj[2])
        _, places = start_positions(scenario, TransportNeeds())
        yaw = leg if heading is None else np.radians(heading)  # the filter, before any plan
        np.testing.assert_allclose(places[2], np.array(route[0]) + TransportNeeds().offsets[2, 0] * np.array([np.cos(yaw), np.sin(yaw)]), atol=1e-9)
