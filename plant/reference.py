"""The object's reference trajectory (Section 3.2.2, eqs 9-11), re-timed for its yaw rate.

Positions are ``[north, east]`` in metres (NED); yaw is in radians, 0 = north, positive
towards east (``yaw = atan2(d_east, d_north)``); body velocities are ``[u, v, r]``.

Decisions (see NOTES.md, "Hazards found by a trial implementation" and "What made the
trial pass"):

1. Geometry. Straight legs join the waypoints. Each interior corner is replaced by the
   paper's kinematic interpolation (10)-(11): the connection from a start state on the
   incoming leg to an end state on the outgoing leg with acceleration linear in time
   over the window K, i.e. the cubic Hermite in time with p(0) = start, p'(0) =
   speed * d_in, p(K) = end, p'(K) = speed * d_out. Start and end lie a distance
   a = speed * K / 2 before and after the corner, so that a straight "corner" is
   traversed at exactly ``speed``. A leg too short for the corners at both of its ends
   shrinks them proportionally until they touch (never overlap); a corner keeps the
   same distance on both sides (the smaller of its two legs' factors) and its window
   shrinks with it (K = 2 a / speed). With equal distances the Hermite is a parabola
   (the linear acceleration has m = 0); its curvature steps from 0 to sin(theta)/(2a)
   where it meets the legs and peaks at sin(theta)/(2a cos^3(theta/2)) at its vertex.
   A leg that turns straight back (theta = 180 deg) has no such connection: rejected.
2. Curvature is evaluated analytically on each piece (not by differencing the sampled
   path, which is noisy at a 1 cm step) and its magnitude is max-filtered over a few
   samples, so that the speed limit already holds where the curvature steps.
3. Speed along the arc length s: v(s) <= speed, v(s) <= max_yaw_rate / |kappa(s)|,
   v = 0 at both ends; a forward pass with max_acceleration and a backward pass with
   max_deceleration in v^2 (v^2 = v0^2 + 2 a ds), vectorised as cumulative minima.
   The reference thus slows before corners and accelerates gently out of them: at a
   constant speed the object could not hold Rotterdam's 78 deg corner.
4. Time. Each dense step is at constant acceleration (v^2 linear in s), so it takes
   ds / mean(v) exactly, finite even at the v = 0 ends. The reference is sampled at
   t = k dt from rest on the first waypoint until the end is reached; the last sample
   (the first multiple of dt at or after the arrival) is at rest on the last waypoint.
   It is indexed by time: a controller reads rows k..k+H-1, not "the closest point".
5. Samples: position and yaw (tangent direction, unwrapped) interpolated on the dense
   path at s(t); u = v(s(t)); r = kappa(s(t)) u, so |r| <= max_yaw_rate by
   construction. u_dot and r_dot are central differences of the sampled u and r (mean
   values over +-dt, hence bounded): r steps where a corner meets a leg, so r_dot
   there is that step spread over 2 dt, at most max_yaw_rate / (2 dt) unless r also
   changes sign within 2 dt (an S-bend).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ReferenceSettings:
    """How the waypoints become a timed reference (defaults: Table 2 and NOTES.md)."""

    smoothing_window: float = 20.0  # s
    """K of Table 2: duration of the kinematic-interpolation corner at the reference speed."""
    max_yaw_rate: float = 0.04  # rad/s
    """Bound on the reference yaw rate |r|; the speed drops to max_yaw_rate / |curvature|."""
    max_acceleration: float = 0.02  # m/s^2
    """Bound on the along-path acceleration (starting from rest, out of corners)."""
    max_deceleration: float = 0.01  # m/s^2
    """Bound on the along-path deceleration (into corners, stopping at the end)."""
    resolution: float = 0.01  # m
    """Arc-length step of the dense geometric path."""

    def __post_init__(self) -> None:
        for name in ("smoothing_window", "max_yaw_rate", "max_acceleration", "max_deceleration", "resolution"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"ReferenceSettings.{name} must be a positive finite number, got {value!r}")


@dataclass(frozen=True, eq=False)
class Reference:
    """The object's reference sampled every dt seconds from t=0 (at rest on the first
    waypoint) to the end (at rest on the last)."""

    dt: float  # s
    t: np.ndarray  # [R] s, t[k] = k dt
    position: np.ndarray  # [R, 2] m, NED
    yaw: np.ndarray  # [R] rad, unwrapped (continuous)
    velocity: np.ndarray  # [R, 3] body frame [u, v = 0, r] (m/s, m/s, rad/s)
    acceleration: np.ndarray  # [R, 3] body frame time derivatives [u_dot, 0, r_dot]
    path: np.ndarray  # [P, 2] m, NED, the dense smoothed geometric path

    @property
    def duration(self) -> float:
        """Time of the last sample (at rest on the last waypoint), s."""
        return float(self.t[-1])

    def window(self, start: int, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Rows start..start+horizon-1 of (position, yaw, velocity, acceleration); past
        the end, the final row repeated at rest (velocity and acceleration 0)."""
        if start < 0:
            raise ValueError(f"start must be >= 0, got {start!r}")
        if horizon < 0:
            raise ValueError(f"horizon must be >= 0, got {horizon!r}")
        rows = np.arange(start, start + horizon)
        past = rows >= len(self.t)
        rows = np.minimum(rows, len(self.t) - 1)
        velocity = self.velocity[rows].copy()
        acceleration = self.acceleration[rows].copy()
        velocity[past] = 0.0
        acceleration[past] = 0.0
        return self.position[rows].copy(), self.yaw[rows].copy(), velocity, acceleration

    def closest_index(self, point, around: int | None = None, span: int = 50, tie: float = 0.01) -> int:
        """Index of the sample nearest to ``point`` [north, east] (searching only
        around-span..around+span when ``around`` is given); of samples as near to within
        ``tie`` m (a reference at rest, or creeping towards a stop), the last."""
        point = np.asarray(point, dtype=float)
        if point.shape != (2,):
            raise ValueError(f"point must have shape (2,), got {point.shape}")
        lo, hi = 0, len(self.t)
        if around is not None:
            if span < 0:
                raise ValueError(f"span must be >= 0, got {span!r}")
            lo = min(max(0, around - span), len(self.t) - 1)
            hi = max(lo + 1, min(len(self.t), around + span + 1))
        d = np.sqrt(np.sum((self.position[lo:hi] - point) ** 2, axis=1))
        return lo + int(np.flatnonzero(d <= d.min() + tie)[-1])


def _check_waypoints(waypoints) -> np.ndarray:
    w = np.asarray(waypoints, dtype=float)
    if w.ndim != 2 or w.shape[1] != 2 or w.shape[0] < 2:
        raise ValueError(f"waypoints must have shape [W >= 2, 2], got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ValueError("waypoints must be finite")
    if np.any(np.all(np.diff(w, axis=0) == 0.0, axis=1)):
        raise ValueError("waypoints must not repeat: two consecutive waypoints are equal")
    return w


def _check_positive(name: str, value) -> float:
    if not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


def _hermite(p0, m0, p1, m1, n: int):
    """Position, heading and signed curvature of a cubic Hermite at n values of tau in [0, 1]."""
    tau = np.linspace(0.0, 1.0, n)[:, None]
    t2, t3 = tau**2, tau**3
    p = (2 * t3 - 3 * t2 + 1) * p0 + (t3 - 2 * t2 + tau) * m0 + (-2 * t3 + 3 * t2) * p1 + (t3 - t2) * m1
    dp = (6 * t2 - 6 * tau) * (p0 - p1) + (3 * t2 - 4 * tau + 1) * m0 + (3 * t2 - 2 * tau) * m1
    ddp = (12 * tau - 6) * (p0 - p1) + (6 * tau - 4) * m0 + (6 * tau - 2) * m1
    heading = np.arctan2(dp[:, 1], dp[:, 0])
    cross = dp[:, 0] * ddp[:, 1] - dp[:, 1] * ddp[:, 0]
    curvature = cross / np.sum(dp**2, axis=1) ** 1.5
    return p, heading, curvature


def _geometry(w: np.ndarray, speed: float, settings: ReferenceSettings):
    """Fine polyline of the smoothed path: position [F, 2], heading [F] at its points,
    signed curvature [F - 1] on its segments (0 on a straight leg, so it steps exactly
    where a corner meets a leg)."""
    legs = np.diff(w, axis=0)
    length = np.linalg.norm(legs, axis=1)
    d = legs / length[:, None]
    n_legs = len(legs)
    if n_legs > 1 and np.any(np.sum(d[:-1] * d[1:], axis=1) <= -1.0 + 1e-12):
        raise ValueError("waypoints must not turn straight back (a 180 deg corner has no smooth connection)")
    half = 0.5 * speed * settings.smoothing_window
    # Corners a leg must hold: one at each end that is an interior waypoint.
    need = half * ((np.arange(n_legs) > 0).astype(float) + (np.arange(n_legs) < n_legs - 1))
    factor = np.minimum(1.0, length / np.maximum(need, 1e-300))
    a = np.zeros(len(w))  # corner distance at each waypoint (0 at the ends)
    a[1:-1] = half * np.minimum(factor[:-1], factor[1:])

    points, headings, curvatures = [w[:1]], [np.array([math.atan2(d[0, 1], d[0, 0])])], []
    for i in range(n_legs):
        yaw_i = math.atan2(d[i, 1], d[i, 0])
        start, end = w[i] + a[i] * d[i], w[i + 1] - a[i + 1] * d[i]
        if np.linalg.norm(end - start) > 0.0:  # straight leg (the start is already in)
            points.append(end[None])
            headings.append(np.array([yaw_i]))
            curvatures.append(np.zeros(1))
        if i + 1 < n_legs:  # corner at waypoint i + 1, a window K = 2 a / speed
            ai = a[i + 1]
            n = max(64, int(math.ceil(8.0 * 2.0 * ai / settings.resolution)))
            p, h, k = _hermite(end, 2 * ai * d[i], w[i + 1] + ai * d[i + 1], 2 * ai * d[i + 1], n)
            points.append(p[1:])
            headings.append(h[1:])
            curvatures.append(0.5 * (k[1:] + k[:-1]))
    return np.concatenate(points), np.unwrap(np.concatenate(headings)), np.concatenate(curvatures)


def _speed_profile(s: np.ndarray, curvature: np.ndarray, speed: float, settings: ReferenceSettings, cap: np.ndarray | None = None) -> np.ndarray:
    """v(s) [P]: the largest speed within the speed, yaw-rate and acceleration bounds (and ``cap`` [P], if given)."""
    window = 2  # samples each side: the bound already holds where the curvature steps
    padded = np.pad(np.abs(curvature), window, mode="edge")
    envelope = np.lib.stride_tricks.sliding_window_view(padded, 2 * window + 1).max(axis=1)
    limit = np.minimum(speed, settings.max_yaw_rate / np.maximum(envelope, 1e-300))
    if cap is not None:
        limit = np.minimum(limit, cap)
    limit = limit**2
    limit[0] = limit[-1] = 0.0
    a, b = settings.max_acceleration, settings.max_deceleration
    forward = np.minimum(limit, 2 * a * s + np.minimum.accumulate(limit - 2 * a * s))
    sr = s[-1] - s  # distance to go
    backward = 2 * b * sr + np.minimum.accumulate((forward - 2 * b * sr)[::-1])[::-1]
    return np.sqrt(np.maximum(np.minimum(forward, backward), 0.0))


@dataclass(frozen=True, eq=False)
class Path:
    """A dense geometric path by arc length: what a reference is timed along."""

    s: np.ndarray  # [P] m, arc length from the start, evenly spaced
    position: np.ndarray  # [P, 2] m, NED
    heading: np.ndarray  # [P] rad, unwrapped
    curvature: np.ndarray  # [P] 1/m, signed (positive turning to starboard)
    speed_cap: np.ndarray | None = None  # [P] m/s, a speed bound of the path's own (narrow water), or none

    @property
    def length(self) -> float:
        return float(self.s[-1])


def path_from_polyline(fine: np.ndarray, heading: np.ndarray, curvature: np.ndarray, resolution: float, end=None) -> Path:
    """The path through the fine polyline [F, 2] with ``heading`` [F] at its points and
    ``curvature`` [F - 1] on its segments, resampled every ``resolution`` m of arc."""
    fine_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(fine, axis=0), axis=1))])
    total = fine_s[-1]
    s = np.linspace(0.0, total, int(math.ceil(total / resolution)) + 1)
    position = np.column_stack([np.interp(s, fine_s, fine[:, 0]), np.interp(s, fine_s, fine[:, 1])])
    position[-1] = fine[-1] if end is None else end
    dense_heading = np.interp(s, fine_s, heading)
    dense_curvature = curvature[np.clip(np.searchsorted(fine_s, s, side="right") - 1, 0, len(curvature) - 1)]
    return Path(s=s, position=position, heading=dense_heading, curvature=dense_curvature)


def smoothed_path(waypoints: np.ndarray, speed: float, settings: ReferenceSettings = ReferenceSettings()) -> Path:
    """Decision 1: the legs through ``waypoints`` [W, 2] with the corners of (10)-(11)."""
    w = _check_waypoints(waypoints)
    speed = _check_positive("speed", speed)
    fine, fine_heading, fine_curvature = _geometry(w, speed, settings)
    return path_from_polyline(fine, fine_heading, fine_curvature, settings.resolution, end=w[-1])


def speed_limit(path: Path, speed: float, settings: ReferenceSettings = ReferenceSettings()) -> np.ndarray:
    """Decision 3: v(s) [P], the largest speed within the speed, yaw-rate and acceleration bounds."""
    return _speed_profile(path.s, path.curvature, speed, settings, path.speed_cap)


def timed_reference(path: Path, speed: float, dt: float, settings: ReferenceSettings = ReferenceSettings()) -> Reference:
    """Decisions 3-5: ``path`` timed at the largest speed within the bounds, sampled every ``dt`` s."""
    dt = _check_positive("dt", dt)
    s = path.s
    v = speed_limit(path, speed, settings)
    ds = np.diff(s)
    step_time = 2.0 * ds / (v[:-1] + v[1:])
    time = np.concatenate([[0.0], np.cumsum(step_time)])
    accel = (v[1:] ** 2 - v[:-1] ** 2) / (2.0 * ds)

    # Samples at multiples of dt until the end is reached.
    count = int(math.ceil(time[-1] / dt - 1e-9)) + 1
    t = dt * np.arange(count)
    i = np.clip(np.searchsorted(time, t, side="right") - 1, 0, len(s) - 2)
    tau = np.clip(t - time[i], 0.0, step_time[i])
    u = np.clip(v[i] + accel[i] * tau, 0.0, None)
    s_t = np.minimum(s[i] + v[i] * tau + 0.5 * accel[i] * tau**2, s[i + 1])
    arrived = t >= time[-1]
    s_t[arrived], u[arrived] = path.length, 0.0
    return reference_along(path, s_t, u, dt)


def reference_along(path: Path, s_t: np.ndarray, u: np.ndarray, dt: float) -> Reference:
    """The reference at arc lengths ``s_t`` [R] and speeds ``u`` [R] at t = k dt along ``path``."""
    s = path.s
    count = len(s_t)
    t = dt * np.arange(count)
    position = np.column_stack([np.interp(s_t, s, path.position[:, 0]), np.interp(s_t, s, path.position[:, 1])])
    yaw = np.interp(s_t, s, path.heading)
    r = np.interp(s_t, s, path.curvature) * u
    zeros = np.zeros(count)
    velocity = np.column_stack([u, zeros, r])
    if count > 1:
        acceleration = np.column_stack([np.gradient(u, dt), zeros, np.gradient(r, dt)])
    else:
        acceleration = np.zeros((1, 3))
    return Reference(dt=dt, t=t, position=position, yaw=yaw, velocity=velocity, acceleration=acceleration, path=path.position)


def make_reference(
    waypoints: np.ndarray, speed: float, dt: float, settings: ReferenceSettings = ReferenceSettings()
) -> Reference:
    """The timed reference through ``waypoints`` [W, 2] at cruising ``speed`` (m/s),
    sampled every ``dt`` seconds (see the module docstring for the method)."""
    w = _check_waypoints(waypoints)
    speed = _check_positive("speed", speed)
    dt = _check_positive("dt", dt)
    if not isinstance(settings, ReferenceSettings):
        raise ValueError(f"settings must be a ReferenceSettings, got {type(settings).__name__}")
    return timed_reference(smoothed_path(w, speed, settings), speed, dt, settings)


def offset_reference(ref: Reference, offset_in_body: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Eq. (9): the reference of a point fixed at ``offset_in_body`` [x forward, y
    starboard] in the object's body frame, with the object's heading.

    Returns (position [R, 2] = P + R(yaw) o, yaw [R], body velocity [R, 3] =
    [u - r o_y, v + r o_x, r], body acceleration [R, 3] = [u_dot - r_dot o_y,
    v_dot + r_dot o_x, r_dot]).
    """
    o = np.asarray(offset_in_body, dtype=float)
    if o.shape != (2,) or not np.all(np.isfinite(o)):
        raise ValueError(f"offset_in_body must be a finite vector of shape (2,), got {o!r}")
    c, s = np.cos(ref.yaw), np.sin(ref.yaw)
    position = ref.position + np.column_stack([c * o[0] - s * o[1], s * o[0] + c * o[1]])
    u, v, r = ref.velocity.T
    du, dv, dr = ref.acceleration.T
    velocity = np.column_stack([u - r * o[1], v + r * o[0], r])
    acceleration = np.column_stack([du - dr * o[1], dv + dr * o[0], dr])
    return position, ref.yaw.copy(), velocity, acceleration


def cross_track_error(points: np.ndarray, waypoints: np.ndarray) -> np.ndarray:
    """Distance (m) of each point [N, 2] to the polyline through ``waypoints`` [W, 2]."""
    w = _check_waypoints(waypoints)
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must have shape [N, 2], got {p.shape}")
    a, seg = w[:-1], np.diff(w, axis=0)  # [S, 2]
    rel = p[:, None, :] - a[None, :, :]  # [N, S, 2]
    frac = np.clip(np.sum(rel * seg, axis=2) / np.sum(seg**2, axis=1), 0.0, 1.0)
    gap = rel - frac[..., None] * seg
    return np.sqrt(np.min(np.sum(gap**2, axis=2), axis=1))
