"""Obstacle and separation half-planes: every row keeps its disc out, static obstacles
are passed on the chosen side, and a moving obstacle's bow is never crossed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cfot.optim.avoidance import (
    Encounter,
    forecast,
    moving_halfplanes,
    plan_encounters,
    separation_halfplanes,
    starboard_of,
    tangent_halfplanes,
)
from cfot.plant.scenario import MovingObstacle

GRID = np.stack(np.meshgrid(np.linspace(-15.0, 15.0, 121), np.linspace(-15.0, 15.0, 121)), axis=-1).reshape(-1, 2)


def rows_keep_disc_out(hp, centre: np.ndarray, clearance: float, tol: float = 1e-9) -> None:
    """Each row n' P >= b, taken alone, excludes the open disc of radius ``clearance`` about ``centre``.

    Analytically: the disc's largest n' P, n' c + clearance |n|, is at most b. On a grid: every grid point in
    the row's half-plane is at least ``clearance`` from the centre.
    """
    assert hp.normal.shape[0] > 0
    for n, b in zip(hp.normal, hp.bound):
        assert n @ centre + clearance * np.linalg.norm(n) <= b + tol
        points = centre + GRID
        inside = points @ n >= b
        assert inside.any()
        assert np.all(np.hypot(*(points[inside] - centre).T) >= clearance - tol)


def straight_path(start, end, count=81) -> np.ndarray:
    return np.linspace(np.asarray(start, float), np.asarray(end, float), count)


def test_starboard_is_to_the_right_in_ned():
    """Heading north, starboard is east; heading east, starboard is south."""
    np.testing.assert_allclose(starboard_of(np.array([1.0, 0.0])), [0.0, 1.0])
    np.testing.assert_allclose(starboard_of(np.array([0.0, 1.0])), [-1.0, 0.0])


@pytest.mark.parametrize("offset, side", [(1.0, -1.0), (-1.0, 1.0), (0.0, 1.0)])
def test_plan_encounters_passes_away_from_the_offset(offset, side):
    """An obstacle to starboard of the path is passed on its port side (side -1) and vice versa; one exactly on the
    path is passed to starboard (side +1)."""
    path = straight_path((0.0, 0.0), (40.0, 0.0))
    (enc,) = plan_encounters(path, np.array([[20.0, offset]]), np.array([0.6]))
    assert enc.side == side
    np.testing.assert_allclose(enc.tangent, [1.0, 0.0])
    assert enc.radius == 0.6
    np.testing.assert_array_equal(enc.centre, [20.0, offset])
    # Where the vessels go (side * starboard) points away from the obstacle.
    if offset != 0.0:
        assert enc.side * starboard_of(enc.tangent) @ (enc.centre - path[40]) < 0


def test_plan_encounters_on_a_diagonal_path():
    """The side is decided in the path's own frame: an obstacle left of a north-east path is passed to its right."""
    path = straight_path((0.0, 0.0), (30.0, 30.0))
    left = np.array([15.0 + 1.0, 15.0 - 1.0])  # north-west of the path: to port when heading north-east
    (enc,) = plan_encounters(path, left[None], np.array([1.0]))
    assert enc.side == 1.0
    np.testing.assert_allclose(enc.tangent, [math.sqrt(0.5), math.sqrt(0.5)], rtol=1e-12)


@pytest.mark.parametrize("obstacle_east", [0.8, -0.5, 0.0])
@pytest.mark.parametrize("safety", [0.6275, 2.51])
def test_static_rows_keep_the_disc_out(obstacle_east, safety):
    """Along a straight path past a disc, each row of tangent_halfplanes excludes the disc grown by the safety
    distance, and is the separating tangent at its predicted position (its normal points from the centre there)."""
    path = straight_path((0.0, 0.0), (40.0, 0.0))
    centre = np.array([20.0, obstacle_east])
    encounters = plan_encounters(path, centre[None], np.array([0.6]))
    predicted = straight_path((5.0, 3.5), (35.0, 3.5), count=30)
    hp = tangent_halfplanes(predicted, encounters, safety)
    assert hp.step.shape[0] > 0
    rows_keep_disc_out(hp, centre, 0.6 + safety)
    toward = predicted[hp.step] - centre
    np.testing.assert_allclose(hp.normal, toward / np.hypot(*toward.T)[:, None], atol=1e-12)
    np.testing.assert_allclose(hp.bound, hp.normal @ centre + 0.6 + safety, atol=1e-12)


def test_static_rows_only_near_the_obstacle():
    """Steps whose predicted position is beyond reach of the disc get no row; no encounters, no rows."""
    enc = Encounter(centre=np.array([0.0, 0.0]), radius=1.0, tangent=np.array([1.0, 0.0]), side=1.0)
    predicted = np.array([[-100.0, 0.0], [-5.0, 0.0], [100.0, 0.0]])
    hp = tangent_halfplanes(predicted, [enc], safety=1.0, reach=10.0)
    np.testing.assert_array_equal(hp.step, [1])
    assert tangent_halfplanes(predicted, [], safety=1.0).step.shape == (0,)


def moving_case():
    """An obstacle sailing east at 0.35 m/s from (0, -3), and predicted positions all round it: ahead on its track,
    ahead to either side, abeam, astern."""
    H = 8
    t = np.arange(1, H + 1)
    velocity = np.array([0.0, 0.35])
    centres = np.array([0.0, -3.0]) + t[:, None] * velocity
    offsets = np.array([[0.0, 2.0], [1.0, 1.5], [-1.0, 1.5], [2.0, 0.0], [-2.0, 0.0], [0.5, -2.0], [-0.5, -2.0], [0.0, -2.5]])
    predicted = centres + offsets
    return predicted, centres[None], np.broadcast_to(velocity, (1, H, 2)).copy(), np.array([0.5])


def test_moving_rows_never_point_ahead_of_the_obstacle():
    """No row's normal has a component along a moving obstacle's velocity (n . v <= 1e-9): the vessel may stay on
    its side of the track or pass astern, never be pushed across the bow."""
    predicted, centres, velocities, radii = moving_case()
    hp = moving_halfplanes(predicted, centres, velocities, radii, safety=0.6275)
    assert hp.step.shape[0] == predicted.shape[0]
    for step, n in zip(hp.step, hp.normal):
        assert n @ velocities[0, step] <= 1e-9
    np.testing.assert_allclose(np.hypot(hp.normal[:, 0], hp.normal[:, 1]), 1.0, rtol=1e-12)


def test_moving_rows_keep_the_disc_out():
    """Each moving-obstacle row excludes the disc (radius + safety) about the obstacle's centre at that step."""
    predicted, centres, velocities, radii = moving_case()
    hp = moving_halfplanes(predicted, centres, velocities, radii, safety=0.6275)
    for step, n, b in zip(hp.step, hp.normal, hp.bound):
        row = type(hp)(np.array([step]), n[None], np.array([b]))
        rows_keep_disc_out(row, centres[0, step], 0.5 + 0.6275)


def test_moving_row_dead_ahead_steps_to_the_obstacles_starboard():
    """A vessel exactly ahead on the obstacle's track is sent to the obstacle's starboard (south for an eastbound one)."""
    predicted, centres, velocities, radii = moving_case()
    hp = moving_halfplanes(predicted[:1], centres[:, :1], velocities[:, :1], radii, safety=0.6275)
    np.testing.assert_allclose(hp.normal[0], [-1.0, 0.0], atol=1e-12)


def test_ahead_of_a_slow_vessel_beyond_its_bow_time_the_row_is_the_plain_tangent():
    """The rule 'never ahead of its bow' holds only as far ahead as the vessel sails in bow_time (within reach):
    a 0.1 m/s eastbound vessel of clearance 1.1 m, bow_time 12 s, so 1.2 m beyond its clearance."""
    centres = np.array([[[0.0, 0.0], [0.0, 0.0]]])
    velocities = np.array([[[0.0, 0.1], [0.0, 0.1]]])
    predicted = np.array([[0.5, 5.0], [0.3, 2.0]])  # 5 m and 2 m ahead of its bow, a little north of the track
    for bow_time, far_normal in ((np.inf, [1.0, 0.0]), (12.0, np.array([0.5, 5.0]) / np.hypot(0.5, 5.0))):
        hp = moving_halfplanes(predicted, centres, velocities, np.array([0.5]), safety=0.6, bow_time=bow_time)
        np.testing.assert_allclose(hp.normal[0], far_normal, atol=1e-12)  # across the track, or the plain tangent
        np.testing.assert_allclose(hp.normal[1], [1.0, 0.0], atol=1e-12)  # 2 m ahead is within 1.1 + 1.2 m: across
        rows_keep_disc_out(type(hp)(hp.step[:1], hp.normal[:1], hp.bound[:1]), centres[0, 0], 1.1)


def test_stopped_obstacle_gets_the_separating_tangent():
    """An obstacle at rest gets the plain separating half-plane: n = (P - c) / |P - c|, b = n' c + clearance."""
    c = np.array([[[1.0, 2.0], [1.0, 2.0]]])
    predicted = np.array([[3.0, 2.0], [1.0, 0.5]])
    hp = moving_halfplanes(predicted, c, np.zeros((1, 2, 2)), np.array([0.5]), safety=0.5)
    np.testing.assert_allclose(hp.normal, [[1.0, 0.0], [0.0, -1.0]], atol=1e-15)
    np.testing.assert_allclose(hp.bound, [2.0, -1.0], atol=1e-15)  # n . c + 1.0


def test_separation_rows_keep_the_other_vessel_at_distance():
    """separation_halfplanes: any position meeting a row is at least ``distance`` from the other vessel's broadcast
    position at that step; rows exist only where the vessels are within 2 d + 1 m."""
    rng = np.random.default_rng(60)
    H = 10
    other = np.cumsum(rng.normal(size=(H, 2)) * 0.3, axis=0)
    predicted = other + rng.normal(size=(H, 2)) * 1.5
    predicted[-1] = other[-1] + [10.0, 0.0]  # far: no row
    d = 1.255
    hp = separation_halfplanes(predicted, [other], d)
    assert H - 1 not in hp.step
    assert hp.step.shape[0] >= 5
    for step, n, b in zip(hp.step, hp.normal, hp.bound):
        row = type(hp)(np.array([step]), n[None], np.array([b]))
        rows_keep_disc_out(row, other[step], d)
        # The predicted position's side: the normal points from the other vessel towards it.
        assert n @ (predicted[step] - other[step]) > 0


def test_forecast_positions_are_the_obstacles_future_positions():
    """forecast(): the centres over k+1..k+H are MovingObstacle.position at time + dt, ..., time + H dt (through
    its departure and arrival), the velocities MovingObstacle.velocity there, the radii the obstacles'."""
    agv = MovingObstacle(start=(26.0, 10.0), end=(40.0, -15.0), speed=0.35, depart=30.0, radius=0.6)
    other = MovingObstacle(start=(0.0, 0.0), end=(3.0, 4.0), speed=1.0, depart=0.0, radius=0.3)
    H, dt = 12, 1.0
    for time in (25.0, 60.0, agv.arrival - 5.0):
        fc = forecast([], [agv, other], time, dt, H)
        assert fc.moving_centres.shape == (2, H, 2)
        for q, obstacle in enumerate((agv, other)):
            for k in range(H):
                t = time + dt * (k + 1)
                np.testing.assert_allclose(fc.moving_centres[q, k], obstacle.position(t), atol=1e-12)
                np.testing.assert_allclose(fc.moving_velocities[q, k], obstacle.velocity(t), atol=1e-12)
        np.testing.assert_array_equal(fc.moving_radii, [0.6, 0.3])
    # Before departure the AGV waits at its start; after arrival it stays at its end.
    fc = forecast([], [agv], 0.0, dt, H)
    np.testing.assert_allclose(fc.moving_centres[0], np.tile(agv.start, (H, 1)))
    fc = forecast([], [agv], agv.arrival + 1.0, dt, H)
    np.testing.assert_allclose(fc.moving_centres[0], np.tile(agv.end, (H, 1)), atol=1e-12)
    np.testing.assert_allclose(fc.moving_velocities[0], 0.0)


def test_forecast_without_moving_obstacles_has_empty_arrays():
    """With no moving obstacles the forecast's arrays are empty with the horizon's shape; encounters pass through."""
    enc = Encounter(centre=np.zeros(2), radius=1.0, tangent=np.array([1.0, 0.0]), side=1.0)
    fc = forecast([enc], (), 0.0, 1.0, 7)
    assert fc.encounters == [enc]
    assert fc.moving_centres.shape == (0, 7, 2) and fc.moving_velocities.shape == (0, 7, 2) and fc.moving_radii.shape == (0,)
