"""What no controller could pass: the scenarios a campaign discards before running them.

A harbour is discarded only when the task itself is impossible, never because a
controller might find it hard:

- ``start``: an obstacle (static, or a moving one where it waits at t = 0) overlaps the
  object's start disc (the rule ``load_scenario`` refuses, ``start_overlaps``) or an
  ASV's: the formation at rest on the first waypoint, heading as the scenario says or along the first leg,
  each ASV with its own safety distance.
- ``goal``: no point within the goal tolerance of the last waypoint is outside an
  obstacle's disc plus the object's safety distance (a static obstacle, or a moving
  one where it stays after its leg), so the run can never end both safe and arrived.
- ``gate``: the route threads two static obstacles (the segment between their centres
  crosses it, and neither disc reaches the route itself) whose edges are closer than
  the transport's width: twice the larger of the object's safety distance and an ASV's
  distance from the centre line plus its safety distance. The route is taken as the
  fairway: a controller is not expected to leave it to go round the pair. A disc that
  covers the route has to be passed on one side or the other anyway; a narrow gap on
  one side of it is not a discard (the other side may be free).
- ``enclosed``: no way at all, on open water, leads from the start to the goal keeping
  the object's centre its safety distance off every static obstacle's edge
  (``cfot.optim.passage.water_connects``, on a grid that errs towards a way): the start
  or the goal is walled in.

The numbers come from the code: the safety distances from ``plant.vessel`` (the ones
the avoidance rows of ``cfot.optim.avoidance`` are given), the ASVs' places from
``TowGeometry.constant_offsets``, the goal tolerance from ``RunSettings``. The
controllers' planning margins (``clearance_margin``) are not added: they are this
controller's, not the task's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cfot.config import RunSettings
from cfot.optim.passage import water_connects
from cfot.plant.formation import TowGeometry
from cfot.plant.reference import cross_track_error
from cfot.plant.scenario import Scenario, start_overlaps
from cfot.plant.vessel import ASV_LIMITS, OBJECT_LIMITS

REASONS = ("start", "goal", "gate", "enclosed")


@dataclass(frozen=True)
class TransportNeeds:
    """The room the transport needs, from the code's own numbers (m)."""

    object_safety: float = OBJECT_LIMITS.safety_distance
    asv_safety: float = ASV_LIMITS.safety_distance
    goal_tolerance: float = RunSettings().goal_tolerance
    offsets: np.ndarray = field(default_factory=lambda: TowGeometry().constant_offsets(), compare=False)  # [3, 2], object frame

    @property
    def gate_width(self) -> float:
        """The narrowest gap between two obstacles' edges the formation passes through safely."""
        asv_half_width = float(np.max(np.abs(self.offsets[:, 1]))) + self.asv_safety
        return 2.0 * max(self.object_safety, asv_half_width)


@dataclass(frozen=True)
class Discard:
    """Why a scenario is impossible: one of ``REASONS`` and what was found."""

    reason: str
    detail: str


def _legs(waypoints: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(waypoints[i], waypoints[i + 1]) for i in range(len(waypoints) - 1)]


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def segments_cross(p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether segment p-q meets segment a-b (touching counts)."""
    d1, d2 = _cross(b - a, p - a), _cross(b - a, q - a)
    d3, d4 = _cross(q - p, a - p), _cross(q - p, b - p)
    if d1 * d2 > 0 or d3 * d4 > 0:
        return False
    if d1 == d2 == 0:  # collinear: do the projections overlap?
        axis = b - a
        t = sorted([float((p - a) @ axis / (axis @ axis)), float((q - a) @ axis / (axis @ axis))])
        return t[1] >= 0.0 and t[0] <= 1.0
    return True


def start_positions(scenario: Scenario, needs: TransportNeeds) -> tuple[np.ndarray, np.ndarray]:
    """The object's and the ASVs' start positions [2], [3, 2]: at rest on the first waypoint, heading
    as the scenario's ``heading`` says, or along the first leg (before any plan: a passage that steps
    off the first leg from the start turns the transport its way, ``cfot.world.initial_states``)."""
    w = scenario.waypoints_array()
    d = w[1] - w[0]
    yaw = math.atan2(d[1], d[0]) if scenario.heading is None else math.radians(scenario.heading)
    c, s = math.cos(yaw), math.sin(yaw)
    rotation = np.array([[c, -s], [s, c]])
    return w[0], w[0] + needs.offsets @ rotation.T


def _discs(scenario: Scenario, when: str) -> list[tuple[str, np.ndarray, float]]:
    """The obstacles as (key, centre, radius): moving ones where they wait (``start``) or stay (``end``)."""
    out = [(f"static_obstacles[{i}]", np.asarray(o.position, float), o.radius) for i, o in enumerate(scenario.static_obstacles)]
    for i, o in enumerate(scenario.moving_obstacles):
        centre = o.position(0.0) if when == "start" else np.asarray(o.end, float)
        out.append((f"moving_obstacles[{i}]", centre, o.radius))
    return out


def discards(scenario: Scenario, needs: TransportNeeds = TransportNeeds()) -> list[Discard]:
    """Every reason why no controller could run ``scenario`` safely to its goal; [] if none."""
    found = []
    w = scenario.waypoints_array()
    for key, gap in start_overlaps(scenario.waypoints[0], scenario.static_obstacles, scenario.moving_obstacles):
        found.append(Discard("start", f"{key}: its edge is {gap:.2f} m from the object's start, within {needs.object_safety} m"))
    _, asvs = start_positions(scenario, needs)
    for key, centre, radius in _discs(scenario, "start"):
        for i, p in enumerate(asvs):
            gap = float(np.hypot(*(p - centre))) - radius
            if gap < needs.asv_safety:
                found.append(Discard("start", f"{key}: its edge is {gap:.2f} m from ASV {i + 1}'s start, within {needs.asv_safety} m"))
    for key, centre, radius in _discs(scenario, "end"):
        reach = float(np.hypot(*(w[-1] - centre))) + needs.goal_tolerance
        if reach < radius + needs.object_safety:
            found.append(Discard("goal", f"{key}: every point within {needs.goal_tolerance} m of the goal is within {needs.object_safety} m of its edge"))
    statics = scenario.static_obstacles
    for i in range(len(statics)):
        for j in range(i + 1, len(statics)):
            p, q = np.asarray(statics[i].position, float), np.asarray(statics[j].position, float)
            if not any(segments_cross(p, q, a, b) for a, b in _legs(w)):
                continue
            if np.any(cross_track_error(np.array([p, q]), w) <= [statics[i].radius, statics[j].radius]):
                continue  # one of them covers the route: not a gate but an obstacle to pass on a side
            gap = float(np.hypot(*(p - q))) - statics[i].radius - statics[j].radius
            if gap < needs.gate_width:
                found.append(Discard("gate", f"static_obstacles[{i}] and [{j}]: the route goes between them through {gap:.2f} m, the transport needs {needs.gate_width:.2f} m"))
    if not found and statics and not water_connects(w[0], w[-1], scenario.static_array(), needs.object_safety):
        found.append(Discard("enclosed", f"no way from the start to the goal keeps the object {needs.object_safety} m off every static obstacle's edge"))
    return found
