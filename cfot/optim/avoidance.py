"""Obstacle and separation constraints, convexified around the latest predicted trajectory.

A circular keep-out disc (centre c, radius R) becomes, at each predicted step, the
half-plane n' P >= n' c + R with n a unit normal chosen from the predicted position
P_bar: for a separating tangent, n = (P_bar - c)/|P_bar - c|. That plain choice
makes a vessel that approaches head on stop dead in front of a static obstacle (its
half-plane only says "go no further"). The passage (cfot.optim.passage) plans a path
that clears every static disc on a side chosen once for the encounter
(``plan_encounters``), so the controllers' static rows are the separating tangents
about the predicted positions (``tangent_halfplanes``), which the planned path meets
without being fenced off. For a moving
obstacle with right of way the normal is kept from pointing ahead of it: the vessel
may stay on its side of the obstacle's track or pass astern, never cross its bow.

Rows are only made for steps whose predicted position lies within ``reach`` of the
disc: the others are far from binding and would only cost solver time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cfot.optim.mpc import HalfPlanes, SlackPenalty


@dataclass
class ObstacleForecast:
    """What a controller knows of the obstacles over its horizon (steps k+1..k+H)."""

    encounters: list["Encounter"]
    moving_centres: np.ndarray  # [Q, H, 2]
    moving_velocities: np.ndarray  # [Q, H, 2]
    moving_radii: np.ndarray  # [Q]


def forecast(encounters: list["Encounter"], moving_obstacles, time: float, dt: float, horizon: int) -> ObstacleForecast:
    """The obstacles over k+1..k+H from their published routes (start, end, speed, departure)."""
    t = time + dt * np.arange(1, horizon + 1)
    if moving_obstacles:
        centres = np.stack([m.position(t) for m in moving_obstacles])
        velocities = np.stack([m.velocity(t) for m in moving_obstacles])
        radii = np.array([m.radius for m in moving_obstacles])
    else:
        centres = np.zeros((0, horizon, 2))
        velocities = np.zeros((0, horizon, 2))
        radii = np.zeros(0)
    return ObstacleForecast(encounters, centres, velocities, radii)


@dataclass(frozen=True)
class Clearances:
    """How a vessel's plan keeps off the obstacles: the margin on its safety distance, and how
    near a disc (static, moving) its prediction must come for rows to be made; ahead of a
    moving disc's bow, how many seconds of its sailing the across-track rule covers.

    An ASV plans its own rows with these (``AsvSettings.clearances``), and the object's
    MPC keeps each ASV's formation point off the obstacles with the same ones
    (``ObjectController``'s ``asv_clearances``): a row the object planned and the ASV did not
    have, or the other way, left them no pose to agree on.
    """

    margin: float  # m added to the safety distance
    obstacle_reach: float  # m
    moving_reach: float  # m
    bow_time: float  # s

    def rows(self, predicted: np.ndarray, obstacles: ObstacleForecast, safety: float, penalty: SlackPenalty) -> tuple[HalfPlanes, HalfPlanes]:
        """The static and the moving discs' rows about ``predicted`` [H, 2] for a vessel of safety distance ``safety``."""
        clearance = safety + self.margin
        return (
            tangent_halfplanes(predicted, obstacles.encounters, clearance, self.obstacle_reach, penalty=penalty),
            moving_halfplanes(
                predicted, obstacles.moving_centres, obstacles.moving_velocities, obstacles.moving_radii,
                clearance, self.moving_reach, penalty=penalty, bow_time=self.bow_time,
            ),
        )  # fmt: skip


@dataclass(frozen=True)
class Encounter:
    """A static obstacle and the side the transport passes it on."""

    centre: np.ndarray  # [2]
    radius: float  # m, the obstacle's own radius
    tangent: np.ndarray  # [2], unit direction of travel of the reference past it
    side: float  # +1: the vessels pass with the obstacle to port (they go to starboard of it); -1 the other way


def starboard_of(tangent: np.ndarray) -> np.ndarray:
    """The unit vector to starboard of a NED direction (north, east)."""
    return np.array([-tangent[1], tangent[0]])


def plan_encounters(path: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> list[Encounter]:
    """Choose, for each static obstacle, the side of the path to pass it on.

    The vessels pass on the side away from the obstacle's offset from the reference
    path; an obstacle exactly on the path is passed to starboard (leaving it to port).
    """
    out = []
    for c, r in zip(np.asarray(centres, float).reshape(-1, 2), np.asarray(radii, float).ravel()):
        d = np.hypot(*(path - c).T)
        k = int(np.argmin(d))
        a, b = path[max(k - 1, 0)], path[min(k + 1, len(path) - 1)]
        tangent = (b - a) / np.linalg.norm(b - a)
        offset = float((c - path[k]) @ starboard_of(tangent))
        side = -1.0 if offset > 0 else 1.0
        out.append(Encounter(centre=c.copy(), radius=float(r), tangent=tangent, side=side))
    return out


def moving_halfplanes(
    predicted: np.ndarray,
    centres: np.ndarray,
    velocities: np.ndarray,
    radii: np.ndarray,
    safety: float,
    reach: float = 6.0,
    penalty: SlackPenalty = SlackPenalty(),
    bow_time: float = np.inf,
) -> HalfPlanes:
    """Half-planes against moving obstacles with right of way.

    ``centres`` and ``velocities`` are [Q, H, 2]: each obstacle's predicted centre and
    velocity at the steps of ``predicted`` [H, 2]. Ahead of a moving obstacle's bow, within
    the lesser of ``reach`` and the distance it sails in ``bow_time`` beyond its clearance,
    the normal is kept across its track; farther ahead it is the plain separating one, so
    that a slow vessel's track may be crossed well ahead of it.
    """
    steps, normals, bounds = [], [], []
    for c, v, r in zip(centres, velocities, np.ravel(radii)):
        clearance = float(r) + safety
        rel = predicted - c
        dist = np.hypot(rel[:, 0], rel[:, 1])
        near = np.nonzero(dist < clearance + reach)[0]
        if near.size == 0:
            continue
        n = rel[near] / np.maximum(dist[near], 1e-9)[:, None]
        speed = np.hypot(v[near, 0], v[near, 1])
        moving = speed > 1e-6
        if moving.any():
            ahead = np.zeros_like(n)
            ahead[moving] = v[near][moving] / speed[moving, None]
            along = np.einsum("ij,ij->i", n, ahead)
            # A normal pointing ahead of the obstacle would let the vessel cross its bow:
            # keep only the part across its track.
            fix = moving & (along > 0) & (dist[near] < clearance + np.minimum(reach, speed * bow_time))
            if fix.any():
                n[fix] = n[fix] - along[fix, None] * ahead[fix]
                norm = np.hypot(n[fix, 0], n[fix, 1])
                # exactly ahead on its track: step aside to its starboard
                degenerate = norm < 1e-6
                n_fix = np.where(degenerate[:, None], np.stack([-ahead[fix, 1], ahead[fix, 0]], 1), n[fix] / np.maximum(norm, 1e-9)[:, None])
                n[fix] = n_fix
        steps.append(near)
        normals.append(n)
        bounds.append(np.einsum("ij,ij->i", n, c[near]) + clearance)
    return _rows(steps, normals, bounds, penalty)


def separation_halfplanes(
    predicted: np.ndarray,
    others: list[np.ndarray],
    distance: float,
    penalty: SlackPenalty = SlackPenalty(),
) -> HalfPlanes:
    """Keep predicted positions [H, 2] at least ``distance`` from each other vessel's broadcast positions [H, 2]."""
    return separation_rows(predicted, others, distance, penalty)[0]


def separation_rows(
    predicted: np.ndarray,
    others: list[np.ndarray],
    distance: float,
    penalty: SlackPenalty = SlackPenalty(),
) -> tuple[HalfPlanes, np.ndarray]:
    """``separation_halfplanes`` and, for each row, the index in ``others`` of the vessel it keeps off
    (so that a row can follow that vessel when it is expected elsewhere: ``carried``)."""
    steps, normals, bounds, whose = [], [], [], []
    for j, other in enumerate(others):
        rel = predicted - other
        dist = np.hypot(rel[:, 0], rel[:, 1])
        near = np.nonzero(dist < 2.0 * distance + 1.0)[0]
        if near.size == 0:
            continue
        n = rel[near] / np.maximum(dist[near], 1e-9)[:, None]
        steps.append(near)
        normals.append(n)
        bounds.append(np.einsum("ij,ij->i", n, other[near]) + distance)
        whose.append(np.full(near.size, j))
    return _rows(steps, normals, bounds, penalty), (np.concatenate(whose) if whose else np.zeros(0, dtype=int))


def carried(positions: np.ndarray, old_poses: np.ndarray, new_poses: np.ndarray) -> np.ndarray:
    """Positions [H, 2] as a vessel keeping its place about the object would have them when the
    object's planned poses [H, 3] (north, east, yaw) go from ``old_poses`` to ``new_poses``: each
    position kept in the object's frame of its step."""
    c0, s0 = np.cos(old_poses[:, 2]), np.sin(old_poses[:, 2])
    d = positions - old_poses[:, :2]
    forward, starboard = c0 * d[:, 0] + s0 * d[:, 1], -s0 * d[:, 0] + c0 * d[:, 1]
    c1, s1 = np.cos(new_poses[:, 2]), np.sin(new_poses[:, 2])
    return new_poses[:, :2] + np.column_stack([c1 * forward - s1 * starboard, s1 * forward + c1 * starboard])


def _rows(steps, normals, bounds, penalty) -> HalfPlanes:
    if not steps:
        hp = HalfPlanes.empty()
        hp.penalty = penalty
        return hp
    return HalfPlanes(np.concatenate(steps), np.vstack(normals), np.concatenate(bounds), penalty)


def tangent_halfplanes(
    predicted: np.ndarray,
    encounters: list[Encounter],
    safety: float,
    reach: float = 25.0,
    penalty: SlackPenalty = SlackPenalty(),
) -> HalfPlanes:
    """The separating tangents of the static discs at the predicted positions [H, 2].

    What the controllers use since the reference is planned round the discs
    (``cfot.optim.passage``): the planned path already passes each disc on its side
    with room to spare, so the rows need only keep out what tracking adds, and must not
    ask the vessel to be anywhere else (a trapezoid of rows drawn about the route, used
    before the passage existed, fenced the planned path off in places and stopped the
    object dead).
    """
    H = predicted.shape[0]
    if not encounters:
        return _rows([], [], [], penalty)
    centres = np.stack([np.broadcast_to(e.centre, (H, 2)) for e in encounters])
    radii = np.array([e.radius for e in encounters])
    return moving_halfplanes(predicted, centres, np.zeros_like(centres), radii, safety, reach, penalty)
