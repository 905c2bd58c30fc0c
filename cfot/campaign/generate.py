"""Seeded harbours: a route, static obstacles about it, traffic across it, from one seed.

``generate(seed)`` draws everything from ``numpy.random.default_rng(seed)`` in a fixed
order, so a scenario is rebuilt from its seed (and the ``GeneratorSettings``) alone.
A campaign gives scenario ``i`` of campaign seed ``S`` the seed ``S * 100000 + i``
(``scenario_seed``).

What is drawn (positions ``[north, east]``, m; rounded to the centimetre, speeds and
times to the millimetre per second and the tenth of a second):

- The route: 2-6 waypoints from a random start and heading, legs of 10-80 m, each
  turn of 0-150 deg to either side; a reference speed of 0.2-0.6 m/s.
- 0-4 static encounters, each of a kind (``STATIC_KINDS``), radius 0.3-1.5 m:
  ``on_path`` (mid-leg, within 0.5 m of the leg), ``beside`` (its edge 0-4 m from the
  leg), ``inside_bend`` / ``outside_bend`` (0.5-8 m from a corner along its bisector,
  on the side the route turns to / away from), ``after_corner`` (3-15 m down the leg
  after a corner, within 1.5 m of it), ``gate`` (two obstacles either side of a leg
  whose gap is 0.5-6 m wider than the transport needs, ``TransportNeeds.gate_width``,
  the route inside the spare room). The corner kinds need a corner: on a route of
  two waypoints another kind is drawn.
- 0, 1 or 2 moving obstacles (probabilities 0.3, 0.5, 0.2), each of a kind
  (``MOVING_KINDS``), speed 0.1-0.5 m/s, radius 0.3-1.0 m, meeting the route at a
  point 25-75 % along a leg: ``crossing`` (30-150 deg to the leg, from either side),
  ``head_on`` (within 15 deg of the reciprocal course), ``astern`` (within 15 deg of the
  leg's course, faster than the reference, overtaking; a crossing instead when the
  reference is too fast for that). It reaches the meeting point within 40 s of the
  reference (the time is the reference's own, ``make_reference``), sails 15-40 m to it
  and 15-40 m beyond. Where it waits before departing and where it stays after
  arriving must be clear of the reference by its radius, the object's safety distance
  and 3 m while the transport could be there; up to 10 draws, else it is left out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cfot.campaign.feasibility import TransportNeeds
from cfot.plant.reference import make_reference
from cfot.plant.scenario import MovingObstacle, Scenario, StaticObstacle

STATIC_KINDS = ("on_path", "beside", "inside_bend", "outside_bend", "after_corner", "gate")
MOVING_KINDS = ("crossing", "head_on", "astern")
CORNER_KINDS = ("inside_bend", "outside_bend", "after_corner")
SEED_STRIDE = 100_000  # scenario seeds of one campaign: S * SEED_STRIDE + i


def scenario_seed(campaign_seed: int, index: int) -> int:
    """The seed of scenario ``index`` of the campaign ``campaign_seed``."""
    if not 0 <= index < SEED_STRIDE:
        raise ValueError(f"index must be in [0, {SEED_STRIDE}), got {index}")
    return campaign_seed * SEED_STRIDE + index


@dataclass(frozen=True)
class GeneratorSettings:
    """The ranges scenarios are drawn from (closed intervals)."""

    waypoints: tuple[int, int] = (2, 6)
    leg_length: tuple[float, float] = (10.0, 80.0)  # m
    max_turn_deg: float = 150.0  # deg, at each corner, to either side
    speed: tuple[float, float] = (0.2, 0.6)  # m/s, the reference speed
    static_encounters: tuple[int, int] = (0, 4)  # a gate is one encounter of two obstacles
    static_radius: tuple[float, float] = (0.3, 1.5)  # m
    gate_spare: tuple[float, float] = (0.5, 6.0)  # m wider than the transport needs
    moving_count_weights: tuple[float, ...] = (0.3, 0.5, 0.2)  # P(0, 1, 2, ... moving obstacles)
    moving_speed: tuple[float, float] = (0.1, 0.5)  # m/s
    moving_radius: tuple[float, float] = (0.3, 1.0)  # m
    timing_jitter: float = 40.0  # s, its arrival at the meeting point against the reference's
    dt: float = 1.0  # s

    def __post_init__(self) -> None:
        if not 2 <= self.waypoints[0] <= self.waypoints[1]:
            raise ValueError(f"GeneratorSettings.waypoints must be 2 <= low <= high, got {self.waypoints}")
        for name in ("leg_length", "speed", "static_radius", "gate_spare", "moving_speed", "moving_radius", "static_encounters"):
            low, high = getattr(self, name)
            if not 0 <= low <= high:
                raise ValueError(f"GeneratorSettings.{name} must be 0 <= low <= high, got {(low, high)}")
        if not 0 <= self.max_turn_deg < 180:
            raise ValueError(f"GeneratorSettings.max_turn_deg must be in [0, 180), got {self.max_turn_deg}")


@dataclass(frozen=True)
class Drawn:
    """A drawn scenario and what was meant by each obstacle (the encounter kinds, in file order)."""

    seed: int
    scenario: Scenario
    static_kinds: tuple[str, ...]  # per static obstacle (both of a gate say "gate")
    moving_kinds: tuple[str, ...]  # per moving obstacle

    @property
    def encounters(self) -> str:
        """The kinds of encounter, ';'-joined, each once in the order drawn; 'none' without obstacles."""
        kinds = list(dict.fromkeys(self.static_kinds + self.moving_kinds))
        return ";".join(kinds) or "none"


def _unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def _starboard(d: np.ndarray) -> np.ndarray:
    return np.array([-d[1], d[0]])


def _rotate(d: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])


def _round(p: np.ndarray, digits: int = 2) -> tuple[float, float]:
    return (round(float(p[0]), digits), round(float(p[1]), digits))


def _route(rng: np.random.Generator, s: GeneratorSettings) -> np.ndarray:
    n = int(rng.integers(s.waypoints[0], s.waypoints[1] + 1))
    point = rng.uniform(-50.0, 50.0, 2)
    heading = rng.uniform(-math.pi, math.pi)
    points = [point]
    for leg in range(n - 1):
        if leg > 0:
            heading += rng.choice([-1.0, 1.0]) * math.radians(rng.uniform(0.0, s.max_turn_deg))
        point = point + rng.uniform(*s.leg_length) * _unit(heading)
        points.append(point)
    return np.array([_round(p) for p in points])


class _Route:
    """The legs of a route: their starts, unit directions and lengths."""

    def __init__(self, w: np.ndarray) -> None:
        self.w = w
        d = np.diff(w, axis=0)
        self.length = np.hypot(d[:, 0], d[:, 1])
        self.direction = d / self.length[:, None]

    def nearest_leg(self, points: np.ndarray) -> np.ndarray:
        """The index of the leg nearest to each point [P, 2]: [P]."""
        rel = points[:, None, :] - self.w[None, :-1, :]  # [P, L, 2]
        along = np.clip(np.einsum("pld,ld->pl", rel, self.direction), 0.0, self.length)
        gap = rel - along[..., None] * self.direction
        return np.argmin(np.hypot(gap[..., 0], gap[..., 1]), axis=1)

    def point(self, leg: int, fraction: float, lateral: float = 0.0) -> np.ndarray:
        """A point ``fraction`` along ``leg``, ``lateral`` m to its starboard."""
        d = self.direction[leg]
        return self.w[leg] + fraction * self.length[leg] * d + lateral * _starboard(d)


def _static(rng: np.random.Generator, s: GeneratorSettings, route: _Route, kind: str, needs: TransportNeeds) -> list[StaticObstacle]:
    legs = len(route.length)
    radius = lambda: round(float(rng.uniform(*s.static_radius)), 2)  # noqa: E731
    side = lambda: float(rng.choice([-1.0, 1.0]))  # noqa: E731
    if kind == "on_path":
        r = radius()
        return [StaticObstacle(_round(route.point(int(rng.integers(legs)), rng.uniform(0.3, 0.7), rng.uniform(-0.5, 0.5))), r)]
    if kind == "beside":
        r = radius()
        return [StaticObstacle(_round(route.point(int(rng.integers(legs)), rng.uniform(0.2, 0.8), side() * (r + rng.uniform(0.0, 4.0)))), r)]
    if kind == "gate":
        r1, r2 = radius(), radius()
        spare = rng.uniform(*s.gate_spare)
        gap = needs.gate_width + spare
        middle = rng.uniform(-0.5, 0.5) * spare  # the route stays inside the spare room
        leg, fraction = int(rng.integers(legs)), rng.uniform(0.3, 0.7)
        return [
            StaticObstacle(_round(route.point(leg, fraction, middle + gap / 2 + r1)), r1),
            StaticObstacle(_round(route.point(leg, fraction, middle - gap / 2 - r2)), r2),
        ]
    corner = int(rng.integers(1, legs))  # the waypoint index of an interior corner
    d_in, d_out = route.direction[corner - 1], route.direction[corner]
    r = radius()
    if kind == "after_corner":
        along = min(rng.uniform(3.0, 15.0), 0.8 * route.length[corner])
        return [StaticObstacle(_round(route.point(corner, along / route.length[corner], rng.uniform(-1.5, 1.5))), r)]
    inside = d_out - d_in
    if np.hypot(*inside) < 1e-6:  # a straight corner: either side is "inside"
        inside = _starboard(d_in) * side()
    inside = inside / np.hypot(*inside)
    sign = 1.0 if kind == "inside_bend" else -1.0
    return [StaticObstacle(_round(route.w[corner] + sign * rng.uniform(0.5, 8.0) * inside), r)]


def _clear_of(reference, point: np.ndarray, clearance: float, times: np.ndarray) -> bool:
    if not times.any():
        return True
    d = np.hypot(*(reference.position[times] - point).T)
    return bool(d.min() >= clearance)


def _moving(rng: np.random.Generator, s: GeneratorSettings, route: _Route, speed: float, reference, kind: str, needs: TransportNeeds):
    """One moving obstacle of ``kind`` (or a crossing, see the module docstring); None after 10 failed draws."""
    legs = len(route.length)
    for _ in range(10):
        this = kind
        v = round(float(rng.uniform(*s.moving_speed)), 3)
        if this == "astern":
            if speed + 0.05 > s.moving_speed[1]:
                this = "crossing"
            else:
                v = round(float(rng.uniform(speed + 0.05, s.moving_speed[1])), 3)
        radius = round(float(rng.uniform(*s.moving_radius)), 2)
        leg = int(rng.integers(legs))
        meet = route.point(leg, rng.uniform(0.25, 0.75))
        if this == "crossing":
            angle = rng.choice([-1.0, 1.0]) * math.radians(rng.uniform(30.0, 150.0))
        elif this == "head_on":
            angle = math.pi + math.radians(rng.uniform(-15.0, 15.0))
        else:
            angle = math.radians(rng.uniform(-15.0, 15.0))
        course = _rotate(route.direction[leg], angle)
        # When the reference passes the meeting point (on this leg, not another pass near it).
        on_leg = np.nonzero(route.nearest_leg(reference.position) == leg)[0]
        if on_leg.size == 0:
            continue
        k = on_leg[np.argmin(np.hypot(*(reference.position[on_leg] - meet).T))]
        arrive = max(float(reference.t[k]) + rng.uniform(-s.timing_jitter, s.timing_jitter), 0.0)
        before, after = rng.uniform(15.0, 40.0), rng.uniform(15.0, 40.0)
        depart = round(arrive - before / v, 1)
        if depart < 0.0:
            depart, before = 0.0, v * arrive
        if before < 1.0:
            continue
        start, end = _round(meet - before * course), _round(meet + after * course)
        try:
            obstacle = MovingObstacle(start=start, end=end, speed=v, depart=depart, radius=radius)
        except ValueError:
            continue
        clearance = radius + needs.object_safety + 3.0
        waiting = reference.t <= obstacle.depart
        staying = reference.t >= obstacle.arrival - 60.0  # the transport may lag the reference
        if _clear_of(reference, np.asarray(start), clearance, waiting) and _clear_of(reference, np.asarray(end), clearance, staying):
            return obstacle, this
    return None


def generate(seed: int, settings: GeneratorSettings = GeneratorSettings(), needs: TransportNeeds = TransportNeeds()) -> Drawn:
    """The scenario of ``seed``; the same seed and settings always give the same scenario."""
    rng = np.random.default_rng(seed)
    s = settings
    w = _route(rng, s)
    route = _Route(w)
    speed = round(float(rng.uniform(*s.speed)), 3)
    statics, static_kinds = [], []
    kinds = STATIC_KINDS if len(w) > 2 else tuple(k for k in STATIC_KINDS if k not in CORNER_KINDS)
    for _ in range(int(rng.integers(s.static_encounters[0], s.static_encounters[1] + 1))):
        kind = str(rng.choice(kinds))
        drawn = _static(rng, s, route, kind, needs)
        statics += drawn
        static_kinds += [kind] * len(drawn)
    reference = make_reference(w, speed, s.dt)
    weights = np.asarray(s.moving_count_weights, float)
    moving, moving_kinds = [], []
    for _ in range(int(rng.choice(len(weights), p=weights / weights.sum()))):
        placed = _moving(rng, s, route, speed, reference, str(rng.choice(MOVING_KINDS)), needs)
        if placed is not None:
            moving.append(placed[0])
            moving_kinds.append(placed[1])
    scenario = Scenario(
        name=f"campaign-{seed}",
        dt=s.dt,
        speed=speed,
        waypoints=tuple(tuple(p) for p in w.tolist()),
        static_obstacles=tuple(statics),
        moving_obstacles=tuple(moving),
        source=f"campaign-{seed}.toml",
    )
    return Drawn(seed, scenario, tuple(static_kinds), tuple(moving_kinds))
