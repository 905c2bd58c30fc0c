"""The reference trajectory: geometry of the smoothed corners, the re-timed speed
profile, and the consistency of positions, headings and body velocities."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cfot.plant.reference import (
    Reference,
    ReferenceSettings,
    cross_track_error,
    make_reference,
    offset_reference,
)

ROTTERDAM = np.array([[-25.0, 60.0], [40.0, 15.0], [35.0, 3.0], [0.0, 0.0]])
SPEED = 0.5  # m/s
SETTINGS = ReferenceSettings()


@pytest.fixture(scope="module")
def rotterdam() -> Reference:
    return make_reference(ROTTERDAM, SPEED, 1.0)


@pytest.fixture(scope="module")
def rotterdam_fine() -> Reference:
    return make_reference(ROTTERDAM, SPEED, 0.25)


def corner_angles(waypoints: np.ndarray) -> np.ndarray:
    d = np.diff(waypoints, axis=0)
    d /= np.linalg.norm(d, axis=1)[:, None]
    return np.arccos(np.clip(np.sum(d[:-1] * d[1:], axis=1), -1.0, 1.0))


def body_from_ned(yaw: np.ndarray, vec: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack([c * vec[:, 0] + s * vec[:, 1], -s * vec[:, 0] + c * vec[:, 1]])


def test_rotterdam_duration_and_silence(capsys):
    """About 127 m at up to 0.5 m/s, slowed for two corners: 250-400 s, and quietly."""
    ref = make_reference(ROTTERDAM, SPEED, 1.0)
    assert 250.0 <= ref.duration <= 400.0
    assert ref.duration == pytest.approx(ref.t[-1])
    assert np.allclose(np.diff(ref.t), 1.0)
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""


@pytest.mark.parametrize("fixture", ["rotterdam", "rotterdam_fine"])
def test_starts_and_ends_at_rest_on_the_waypoints(fixture, request):
    ref = request.getfixturevalue(fixture)
    assert ref.t[0] == 0.0
    assert np.allclose(ref.position[0], ROTTERDAM[0], atol=1e-12)
    assert np.allclose(ref.position[-1], ROTTERDAM[-1], atol=1e-12)
    assert np.allclose(ref.velocity[0], 0.0) and np.allclose(ref.velocity[-1], 0.0)
    assert np.allclose(ref.path[0], ROTTERDAM[0]) and np.allclose(ref.path[-1], ROTTERDAM[-1])
    # Heading at rest: along the first leg at the start, along the last at the end.
    first, last = ROTTERDAM[1] - ROTTERDAM[0], ROTTERDAM[-1] - ROTTERDAM[-2]
    assert ref.yaw[0] == pytest.approx(math.atan2(first[1], first[0]))
    assert math.remainder(ref.yaw[-1] - math.atan2(last[1], last[0]), 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("fixture", ["rotterdam", "rotterdam_fine"])
def test_never_faster_than_the_reference_speed(fixture, request):
    """Consecutive samples are at most speed * dt apart (u <= speed along the path)."""
    ref = request.getfixturevalue(fixture)
    step = np.linalg.norm(np.diff(ref.position, axis=0), axis=1)
    assert step.max() <= SPEED * ref.dt * 1.01
    assert np.all(ref.velocity[:, 0] >= 0.0) and ref.velocity[:, 0].max() <= SPEED + 1e-12
    assert ref.velocity[:, 0].max() == pytest.approx(SPEED)  # the long first leg reaches cruise


@pytest.mark.parametrize(
    "speed, settings",
    [
        (SPEED, SETTINGS),
        (1.0, ReferenceSettings(max_yaw_rate=0.02, max_acceleration=0.05, max_deceleration=0.03)),
        (0.3, ReferenceSettings(smoothing_window=10.0)),
    ],
)
def test_yaw_rate_and_accelerations_within_their_bounds(speed, settings):
    """The re-timed reference turns no faster than max_yaw_rate and accelerates gently."""
    ref = make_reference(ROTTERDAM, speed, 1.0, settings)
    r, yaw_steps = ref.velocity[:, 2], np.diff(ref.yaw) / ref.dt
    assert np.abs(r).max() <= settings.max_yaw_rate * 1.05
    assert np.abs(yaw_steps).max() <= settings.max_yaw_rate * 1.05
    assert np.abs(r).max() >= 0.9 * settings.max_yaw_rate  # the bound is what slows the corners
    u_dot = ref.acceleration[:, 0]
    assert u_dot.max() <= settings.max_acceleration * (1 + 1e-6)
    assert -u_dot.min() <= settings.max_deceleration * (1 + 1e-6)
    # Both Rotterdam corners turn the same way, so r never changes sign: its central
    # difference over 2 dt is at most max_yaw_rate / (2 dt), even where r steps.
    assert np.abs(ref.acceleration[:, 2]).max() <= settings.max_yaw_rate / (2 * ref.dt) * 1.05
    assert np.all(ref.velocity[:, 1] == 0.0) and np.all(ref.acceleration[:, 1] == 0.0)


@pytest.mark.parametrize("length, dt", [(40.0, 1.0), (40.0, 0.3), (3.0, 1.0)])
def test_straight_leg_trapezoidal_profile(length, dt):
    """Two waypoints: on the line, constant yaw, no turning, and the time of a
    trapezoidal (or, when short, triangular) speed profile."""
    start = np.array([3.0, -2.0])
    heading = 0.7
    end = start + length * np.array([math.cos(heading), math.sin(heading)])
    settings = ReferenceSettings(max_acceleration=0.02, max_deceleration=0.04)
    ref = make_reference(np.array([start, end]), SPEED, dt, settings)
    assert np.allclose(cross_track_error(ref.position, np.array([start, end])), 0.0, atol=1e-9)
    assert np.allclose(ref.yaw, heading, atol=1e-12)
    assert np.allclose(ref.velocity[:, 2], 0.0) and np.allclose(ref.acceleration[:, 2], 0.0)
    a, b = settings.max_acceleration, settings.max_deceleration
    if length >= SPEED**2 / (2 * a) + SPEED**2 / (2 * b):
        arrival = length / SPEED + SPEED / (2 * a) + SPEED / (2 * b)
    else:
        peak = math.sqrt(2 * length * a * b / (a + b))
        arrival = peak / a + peak / b
    assert ref.duration == pytest.approx(math.ceil(arrival / dt - 1e-6) * dt)
    assert ref.duration - dt < arrival + 1e-3


def test_path_follows_legs_and_cuts_corners_as_the_parabola_predicts(rotterdam):
    """With equal start/end distances a = speed K / 2 the kinematic interpolation is a
    parabola: it misses the waypoint by a/2 sin(theta/2), and cuts at most a sin(theta)/4
    from the legs; elsewhere the path lies on the legs."""
    path, res = rotterdam.path, SETTINGS.resolution
    a = SPEED * SETTINGS.smoothing_window / 2
    cte = cross_track_error(path, ROTTERDAM)
    far = np.ones(len(path), dtype=bool)
    for corner, theta in zip(ROTTERDAM[1:-1], corner_angles(ROTTERDAM)):
        distance = np.linalg.norm(path - corner, axis=1)
        near = distance < a + res
        far &= ~near
        assert distance.min() == pytest.approx(a / 2 * math.sin(theta / 2), abs=res)
        assert cte[near].max() == pytest.approx(a * math.sin(theta) / 4, abs=res)
        assert cte[near].max() < a * math.sin(theta / 2)  # the brief's looser bound
    assert cte[far].max() < 1e-6
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() <= res * (1 + 1e-6)


def test_short_leg_shrinks_its_corners_until_they_touch():
    """A 6 m leg between two corners that would each want 5 m: both shrink to 3 m, so
    the path reaches the leg only at its midpoint and misses each waypoint by
    (3/2) sin(theta/2)."""
    waypoints = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 6.0], [60.0, 6.0]])
    ref = make_reference(waypoints, SPEED, 1.0)
    theta = math.pi / 2
    for corner in waypoints[1:3]:
        distance = np.linalg.norm(ref.path - corner, axis=1).min()
        assert distance == pytest.approx(1.5 * math.sin(theta / 2), abs=0.01)
    assert np.linalg.norm(ref.path - [30.0, 3.0], axis=1).min() < 0.01
    assert np.abs(ref.velocity[:, 2]).max() <= SETTINGS.max_yaw_rate * 1.05


def test_velocity_is_the_derivative_of_position(rotterdam_fine):
    """Position differences, rotated into the body frame at the mean heading, are
    [mean u, 0]: the reference moves along its heading at speed u. Where the
    acceleration switches within a step (from +a to -b at worst), the mean of u at its
    ends and its mean over the step differ by up to (a + b) dt / 8."""
    ref = rotterdam_fine
    mid_yaw = 0.5 * (ref.yaw[1:] + ref.yaw[:-1])
    body = body_from_ned(mid_yaw, np.diff(ref.position, axis=0) / ref.dt)
    mean_u = 0.5 * (ref.velocity[1:, 0] + ref.velocity[:-1, 0])
    kink = (SETTINGS.max_acceleration + SETTINGS.max_deceleration) * ref.dt / 8
    assert np.abs(body[:, 0] - mean_u).max() < kink * 1.05
    assert np.median(np.abs(body[:, 0] - mean_u)) < 1e-6
    assert np.abs(body[:, 1]).max() < 2e-3


def test_yaw_rate_is_the_derivative_of_yaw(rotterdam_fine):
    """Integrating r (trapezoid) gives back the yaw. r steps where a corner meets a leg
    (four times here), each step costing at most max_yaw_rate * dt / 2 of yaw."""
    ref = rotterdam_fine
    r = ref.velocity[:, 2]
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * ref.dt)])
    assert np.abs(integral - (ref.yaw - ref.yaw[0])).max() < 4 * SETTINGS.max_yaw_rate * ref.dt / 2
    pointwise = np.abs(np.diff(ref.yaw) / ref.dt - 0.5 * (r[1:] + r[:-1]))
    assert np.median(pointwise) < 1e-4
    assert pointwise.max() <= SETTINGS.max_yaw_rate / 2 * 1.05
    total_turn = -np.sum(corner_angles(ROTTERDAM))  # both corners turn to port
    assert ref.yaw[-1] - ref.yaw[0] == pytest.approx(total_turn, abs=1e-6)


def test_offset_point_moves_with_the_body_velocity_of_eq_9(rotterdam_fine):
    """The NED velocity of a point fixed in the body (finite differences of its
    position) is R(yaw) times its body velocity [u - r o_y, r o_x]."""
    ref = rotterdam_fine
    o = np.array([0.6275, -0.8])
    position, yaw, velocity, acceleration = offset_reference(ref, o)
    assert np.allclose(np.linalg.norm(position - ref.position, axis=1), np.linalg.norm(o))
    assert np.array_equal(yaw, ref.yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    ned = np.column_stack([c * velocity[:, 0] - s * velocity[:, 1], s * velocity[:, 0] + c * velocity[:, 1]])
    fd = np.diff(position, axis=0) / ref.dt
    error = np.linalg.norm(fd - 0.5 * (ned[1:] + ned[:-1]), axis=1)
    assert np.median(error) < 1e-4
    # Where r steps, the mean of its ends differs from its mean over the step by up to
    # max_yaw_rate / 2, which moves the offset point by |o| times that.
    assert error.max() < np.linalg.norm(o) * SETTINGS.max_yaw_rate / 2 * 1.05 + 2e-3
    assert np.allclose(velocity[:, 2], ref.velocity[:, 2])
    # Accelerations are the time derivatives of the body velocity components.
    assert np.allclose(np.gradient(velocity, ref.dt, axis=0), acceleration, atol=1e-12)
    at_origin = offset_reference(ref, np.zeros(2))
    for got, want in zip(at_origin, (ref.position, ref.yaw, ref.velocity, ref.acceleration)):
        assert np.allclose(got, want)


def test_window_reads_rows_by_time_and_rests_past_the_end(rotterdam):
    ref = rotterdam
    position, yaw, velocity, acceleration = ref.window(10, 5)
    assert np.array_equal(position, ref.position[10:15]) and np.array_equal(yaw, ref.yaw[10:15])
    assert np.array_equal(velocity, ref.velocity[10:15])
    assert np.array_equal(acceleration, ref.acceleration[10:15])
    n = len(ref.t)
    position, yaw, velocity, acceleration = ref.window(n - 2, 6)
    assert position.shape == (6, 2) and yaw.shape == (6,) and velocity.shape == (6, 3)
    assert np.array_equal(position[1:], np.repeat(ref.position[-1:], 5, axis=0))
    assert np.all(yaw[1:] == ref.yaw[-1])
    assert np.all(velocity[1:] == 0.0) and np.all(acceleration[2:] == 0.0)
    with pytest.raises(ValueError, match="start"):
        ref.window(-1, 3)


def test_closest_index(rotterdam):
    ref = rotterdam
    assert ref.closest_index(ref.position[123] + [0.01, -0.01]) == 123
    # The end rests at the last waypoint, so the search around the start cannot see it.
    assert ref.closest_index(ROTTERDAM[-1], around=0, span=20) == 20
    assert ref.closest_index(ROTTERDAM[-1]) >= len(ref.t) - 3
    with pytest.raises(ValueError, match="point"):
        ref.closest_index([1.0, 2.0, 3.0])


def test_cross_track_error_against_hand_computed_distances():
    waypoints = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    points = np.array([[5.0, 3.0], [-3.0, -4.0], [12.0, 5.0], [13.0, 14.0], [5.0, 0.0], [9.0, 1.0], [5.0, -2.0]])
    expected = np.array([3.0, 5.0, 2.0, 5.0, 0.0, 1.0, 2.0])
    assert np.allclose(cross_track_error(points, waypoints), expected)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"waypoints": np.zeros((1, 2))}, "waypoints"),
        ({"waypoints": np.zeros((3, 3))}, "waypoints"),
        ({"waypoints": np.array([[0.0, 0.0], [np.nan, 1.0]])}, "waypoints"),
        ({"waypoints": np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 1.0]])}, "waypoints"),
        ({"waypoints": np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 0.0]])}, "waypoints"),
        ({"speed": 0.0}, "speed"),
        ({"speed": math.inf}, "speed"),
        ({"dt": -1.0}, "dt"),
    ],
)
def test_make_reference_validation(kwargs, name):
    args = {"waypoints": ROTTERDAM, "speed": SPEED, "dt": 1.0} | kwargs
    with pytest.raises(ValueError, match=name):
        make_reference(**args)


@pytest.mark.parametrize(
    "field", ["smoothing_window", "max_yaw_rate", "max_acceleration", "max_deceleration", "resolution"]
)
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf])
def test_settings_validation(field, value):
    with pytest.raises(ValueError, match=field):
        ReferenceSettings(**{field: value})


def test_other_arguments_validation(rotterdam):
    with pytest.raises(ValueError, match="offset_in_body"):
        offset_reference(rotterdam, np.zeros(3))
    with pytest.raises(ValueError, match="points"):
        cross_track_error(np.zeros((4, 3)), ROTTERDAM)
    with pytest.raises(ValueError, match="waypoints"):
        cross_track_error(np.zeros((4, 2)), np.zeros((1, 2)))
