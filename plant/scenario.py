"""The scenario world: waypoints, static and moving obstacles, read from TOML files.

Positions are ``[north, east]`` in metres at model scale, times in seconds after the
start of the run. A scenario file::

    name = "rotterdam"
    dt = 1.0                         # s, sample time
    speed = 0.5                      # m/s, reference speed along the path
    waypoints = [[-25.0, 60.0], [40.0, 15.0], [35.0, 3.0], [0.0, 0.0]]
    [[static_obstacles]]             # zero or more
    position = [-3.0, 45.0]
    radius = 0.6
    [[moving_obstacles]]             # zero or more
    start = [26.0, 10.0]
    end = [40.0, -15.0]
    speed = 0.35
    depart = 150.0                   # optional, 0.0 by default
    radius = 0.6
    [mpc]                            # any other table: kept in Scenario.tables
    horizon = 10

Any other table is an *optional table*: its scalar or array values are kept as they are
(arrays as nested tuples) for the caller to check against its settings classes with
``override``. ``parse_scenario`` validates on the way in and reports the first error it
finds, naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cfot.plant.vessel import OBJECT_LIMITS

BUILTIN_DIR: Path = Path(__file__).parent / "scenarios"
"""Where the builtin scenarios ``<name>.toml`` live; read at each call, so a test can move it."""

_TOP_LEVEL_KEYS = ("name", "dt", "speed", "waypoints", "heading", "static_obstacles", "moving_obstacles")
_REQUIRED_KEYS = ("name", "dt", "speed", "waypoints")
_STATIC_KEYS = ("position", "radius")
_MOVING_KEYS = ("start", "end", "speed", "depart", "radius")
_MOVING_DEFAULTS: Mapping[str, float] = types.MappingProxyType({"depart": 0.0})


class ScenarioError(ValueError):
    """A scenario that cannot run; the message names the file and the key.

    For example ``"rotterdam.toml: moving_obstacles[0].speed: expected a number, got 'fast'"``.
    """


# --------------------------------------------------------------------------- the world


@dataclass(frozen=True)
class StaticObstacle:
    """A disc that does not move."""

    position: tuple[float, float]  # m, [north, east]
    radius: float  # m


@dataclass(frozen=True)
class MovingObstacle:
    """A disc that waits at ``start``, then sails a straight leg to ``end`` at constant speed.

    It is at ``start`` until ``depart``, moves for ``depart <= t < arrival`` and stays
    at ``end`` from ``arrival`` on.
    """

    start: tuple[float, float]  # m, [north, east]
    end: tuple[float, float]  # m, [north, east]
    speed: float  # m/s, along the leg
    depart: float  # s after the start of the run
    radius: float  # m

    def __post_init__(self) -> None:
        if not self.speed > 0.0:
            raise ValueError(f"speed must be positive, got {self.speed!r}")
        if self.length == 0.0:
            raise ValueError(f"start and end must differ, both are {self.start!r}")

    @property
    def length(self) -> float:
        """Length of the leg (m)."""
        return math.hypot(self.end[0] - self.start[0], self.end[1] - self.start[1])

    @property
    def arrival(self) -> float:
        """Time at which it reaches ``end`` (s)."""
        return self.depart + self.length / self.speed

    def _direction(self) -> np.ndarray:
        return (np.asarray(self.end, float) - np.asarray(self.start, float)) / self.length

    def position(self, t) -> np.ndarray:
        """Position ``[north, east]`` at time ``t``: shape ``[2]`` for a scalar, ``[T, 2]`` for ``[T]``."""
        t = np.asarray(t, dtype=float)
        travelled = np.clip((t - self.depart) * self.speed, 0.0, self.length)
        return np.asarray(self.start, float) + travelled[..., None] * self._direction()

    def velocity(self, t) -> np.ndarray:
        """Velocity in NED (m/s) at time ``t``, shaped as ``position``; zero when not moving."""
        t = np.asarray(t, dtype=float)
        moving = (t >= self.depart) & (t < self.arrival)
        return moving[..., None] * (self.speed * self._direction())


def _frozen_tables(tables: Mapping[str, Mapping[str, object]]) -> Mapping[str, Mapping[str, object]]:
    return types.MappingProxyType({name: types.MappingProxyType(dict(values)) for name, values in tables.items()})


@dataclass(frozen=True)
class Scenario:
    """Everything a run needs to know about the world.

    Built by ``parse_scenario`` (which validates); a direct construction is trusted,
    only its ``tables`` are frozen.
    """

    name: str
    dt: float  # s, sample time
    speed: float  # m/s, reference speed along the path
    waypoints: tuple[tuple[float, float], ...]  # m, [north, east], at least two
    static_obstacles: tuple[StaticObstacle, ...] = ()
    moving_obstacles: tuple[MovingObstacle, ...] = ()
    heading: float | None = None  # deg clockwise from north, [0, 360): the transport's heading at rest at the start (None: along its planned path)
    tables: Mapping[str, Mapping[str, object]] = field(
        default_factory=lambda: types.MappingProxyType({}), hash=False
    )  # optional tables, by table name, for ``override``
    source: str = "<builtin>"  # where it was read from

    def __post_init__(self) -> None:
        object.__setattr__(self, "tables", _frozen_tables(self.tables))

    def waypoints_array(self) -> np.ndarray:
        """Waypoints as ``[W, 2]`` (north, east)."""
        return np.array(self.waypoints, dtype=float).reshape(-1, 2)

    def static_array(self) -> np.ndarray:
        """Static obstacles as ``[S, 3]`` (north, east, radius); ``(0, 3)`` when none."""
        rows = [(*o.position, o.radius) for o in self.static_obstacles]
        return np.array(rows, dtype=float).reshape(-1, 3)

    def moving_positions(self, t: np.ndarray) -> np.ndarray:
        """Positions of the moving obstacles at the times ``t`` ``[T]``: ``[Q, T, 2]``."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if t.ndim != 1:
            raise ValueError(f"t must be a 1-D array of times, got shape {t.shape}")
        if not self.moving_obstacles:
            return np.zeros((0, t.size, 2))
        return np.stack([o.position(t) for o in self.moving_obstacles])


# --------------------------------------------------------------------------- validation


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


class _Checker:
    """Turns the values of one parsed file into checked Python values, naming the key on failure."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, problem: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {key}: {problem}" if key else f"{self.source}: {problem}")

    def number(self, value: object, key: str) -> float:
        if not _is_number(value):
            raise self.fail(key, f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise self.fail(key, f"expected a finite number, got {value!r}")
        return float(value)

    def positive(self, value: object, key: str) -> float:
        number = self.number(value, key)
        if not number > 0.0:
            raise self.fail(key, f"must be positive, got {number!r}")
        return number

    def point(self, value: object, key: str) -> tuple[float, float]:
        if not isinstance(value, list) or len(value) != 2:
            raise self.fail(key, f"expected [north, east], a list of 2 numbers, got {value!r}")
        return (self.number(value[0], f"{key}[0]"), self.number(value[1], f"{key}[1]"))

    def keys(self, table: Mapping, key: str, allowed: Sequence[str], required: Sequence[str]) -> None:
        for name in table:
            if name not in allowed:
                raise self.fail(f"{key}.{name}" if key else name, f"unknown key; valid keys are {', '.join(allowed)}")
        for name in required:
            if name not in table:
                raise self.fail(key, f"missing required key {name!r}")

    def tables(self, value: object, key: str) -> list[Mapping]:
        if not isinstance(value, list) or not all(isinstance(item, Mapping) for item in value):
            raise self.fail(key, f"expected an array of tables ([[{key}]]), got {value!r}")
        return value

    def table_value(self, value: object, key: str) -> object:
        if isinstance(value, (bool, str)):
            return value
        if _is_number(value):
            self.number(value, key)
            return value
        if isinstance(value, list):
            return tuple(self.array_item(item, f"{key}[{i}]") for i, item in enumerate(value))
        raise self.fail(key, f"expected a bool, number, string or array of numbers, got {value!r}")

    def array_item(self, value: object, key: str) -> object:
        if isinstance(value, list):
            return tuple(self.array_item(item, f"{key}[{i}]") for i, item in enumerate(value))
        self.number(value, key)
        return value


def _waypoints(check: _Checker, value: object) -> tuple[tuple[float, float], ...]:
    if not isinstance(value, list) or len(value) < 2:
        raise check.fail("waypoints", f"expected a list of at least 2 [north, east] points, got {value!r}")
    points = tuple(check.point(p, f"waypoints[{i}]") for i, p in enumerate(value))
    for i in range(1, len(points)):
        if points[i] == points[i - 1]:
            raise check.fail(f"waypoints[{i}]", f"equals the waypoint before it, {list(points[i])}")
    return points


def _static(check: _Checker, table: Mapping, key: str) -> StaticObstacle:
    check.keys(table, key, _STATIC_KEYS, _STATIC_KEYS)
    return StaticObstacle(
        position=check.point(table["position"], f"{key}.position"),
        radius=check.positive(table["radius"], f"{key}.radius"),
    )


def _moving(check: _Checker, table: Mapping, key: str) -> MovingObstacle:
    required = [name for name in _MOVING_KEYS if name not in _MOVING_DEFAULTS]
    check.keys(table, key, _MOVING_KEYS, required)
    start = check.point(table["start"], f"{key}.start")
    end = check.point(table["end"], f"{key}.end")
    speed = check.positive(table["speed"], f"{key}.speed")
    depart = check.number(table.get("depart", _MOVING_DEFAULTS["depart"]), f"{key}.depart")
    radius = check.positive(table["radius"], f"{key}.radius")
    if depart < 0.0:
        raise check.fail(f"{key}.depart", f"must be >= 0, got {depart!r}")
    if start == end:
        raise check.fail(f"{key}.end", f"equals start, {list(start)}: the leg has no direction")
    return MovingObstacle(start=start, end=end, speed=speed, depart=depart, radius=radius)


def start_overlaps(
    start: tuple[float, float], static: Sequence[StaticObstacle], moving: Sequence[MovingObstacle]
) -> list[tuple[str, float]]:
    """The obstacles that overlap the object's start disc at t = 0, as (key, gap in m).

    The start disc is centred on the first waypoint with the object's safety distance
    (``OBJECT_LIMITS.safety_distance``, 2.51 m, which also covers the object's hull) as
    its radius; a moving obstacle counts where it is at t = 0, its ``start``. The gap is
    the distance from the obstacle's edge to the first waypoint (negative: the waypoint
    is inside the disc itself).
    """
    safety = OBJECT_LIMITS.safety_distance
    here = np.asarray(start, float)
    found = []
    discs = [(f"static_obstacles[{i}]", o.position, o.radius) for i, o in enumerate(static)]
    discs += [(f"moving_obstacles[{i}]", o.position(0.0), o.radius) for i, o in enumerate(moving)]
    for key, centre, radius in discs:
        gap = float(np.hypot(*(np.asarray(centre, float) - here))) - radius
        if gap < safety:
            found.append((key, gap))
    return found


def _refuse_start_inside(
    check: _Checker, start: tuple[float, float], static: Sequence[StaticObstacle], moving: Sequence[MovingObstacle]
) -> None:
    for key, gap in start_overlaps(start, static, moving):
        raise check.fail(
            key,
            f"the transport starts inside it: its edge is {gap:.2f} m from the first waypoint {list(start)}, "
            f"less than the object's safety distance {OBJECT_LIMITS.safety_distance} m",
        )


def parse_scenario(data: Mapping, source: str) -> Scenario:
    """Validate a parsed TOML document and build its ``Scenario``.

    Raises ``ScenarioError`` for the first error found, in this order: unknown
    top-level keys, missing required keys, then the values (name, dt, speed,
    waypoints, static obstacles, moving obstacles), then an obstacle that overlaps
    the object's start disc (``start_overlaps``), then the optional tables.
    """
    check = _Checker(source)
    for key, value in data.items():
        if key not in _TOP_LEVEL_KEYS and not isinstance(value, Mapping):
            raise check.fail(key, f"unknown key; valid keys are {', '.join(_TOP_LEVEL_KEYS)} (and the optional tables)")
    check.keys({k: v for k, v in data.items() if k in _TOP_LEVEL_KEYS}, "", _TOP_LEVEL_KEYS, _REQUIRED_KEYS)

    name = data["name"]
    if not isinstance(name, str) or not name:
        raise check.fail("name", f"expected a non-empty string, got {name!r}")
    dt = check.positive(data["dt"], "dt")
    speed = check.positive(data["speed"], "speed")
    waypoints = _waypoints(check, data["waypoints"])
    heading = None
    if "heading" in data:
        heading = check.number(data["heading"], "heading")
        if not 0.0 <= heading < 360.0:
            raise check.fail("heading", f"expected degrees clockwise from north in [0, 360), got {heading!r}")
    static = tuple(
        _static(check, table, f"static_obstacles[{i}]")
        for i, table in enumerate(check.tables(data.get("static_obstacles", []), "static_obstacles"))
    )
    moving = tuple(
        _moving(check, table, f"moving_obstacles[{i}]")
        for i, table in enumerate(check.tables(data.get("moving_obstacles", []), "moving_obstacles"))
    )
    _refuse_start_inside(check, waypoints[0], static, moving)
    tables = {
        table: {key: check.table_value(value, f"{table}.{key}") for key, value in values.items()}
        for table, values in data.items()
        if table not in _TOP_LEVEL_KEYS
    }
    return Scenario(
        name=name,
        dt=dt,
        speed=speed,
        waypoints=waypoints,
        static_obstacles=static,
        moving_obstacles=moving,
        heading=heading,
        tables=tables,
        source=source,
    )


# --------------------------------------------------------------------------- loading


def builtin_scenarios() -> list[str]:
    """Names of the builtin scenarios (the ``*.toml`` files in ``BUILTIN_DIR``), sorted."""
    if not BUILTIN_DIR.is_dir():
        return []
    return sorted(path.stem for path in BUILTIN_DIR.glob("*.toml") if path.is_file())


def _read(path: Path) -> Scenario:
    source = str(path)
    try:
        with path.open("rb") as file:
            data = tomllib.load(file)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: TOML syntax error: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{source}: not UTF-8 text: {exc}") from exc
    except OSError as exc:
        raise ScenarioError(f"{source}: cannot be read: {exc}") from exc
    return parse_scenario(data, source)


def load_scenario(name_or_path: str) -> Scenario:
    """Read a scenario from a ``.toml`` file, or by the name of a builtin scenario.

    Anything ending in ``.toml`` or holding a path separator is a path; anything else is
    looked up in ``BUILTIN_DIR``.
    """
    path = Path(name_or_path)
    if path.suffix == ".toml" or len(path.parts) > 1:
        if not path.is_file():
            raise ScenarioError(f"{name_or_path}: no such scenario file")
        return _read(path)
    builtin = BUILTIN_DIR / f"{name_or_path}.toml"
    if not builtin.is_file():
        names = ", ".join(builtin_scenarios()) or "none"
        raise ScenarioError(f"unknown scenario {name_or_path!r}: not a .toml file, and the builtin ones are: {names}")
    return _read(builtin)


# --------------------------------------------------------------------------- settings


def _converted(current: object, value: object, key: str) -> object:
    """``value`` as the type of the field's ``current`` value, or a ScenarioError naming ``key``."""

    def refuse(expected: str) -> ScenarioError:
        return ScenarioError(f"{key}: expected {expected}, got {type(value).__name__} {value!r}")

    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise refuse("a bool")
        return value
    if isinstance(current, int):
        if not isinstance(value, int) or isinstance(value, bool):
            raise refuse("an int")
        return value
    if isinstance(current, float):
        if not _is_number(value) or not math.isfinite(value):
            raise refuse("a finite number")
        return float(value)
    if isinstance(current, str):
        if not isinstance(value, str):
            raise refuse("a string")
        return value
    if isinstance(current, tuple):
        expected = f"an array of {len(current)}"
        if not isinstance(value, (list, tuple)) or len(value) != len(current):
            raise refuse(expected)
        items = []
        for i, (now, new) in enumerate(zip(current, value)):
            if isinstance(now, tuple):
                items.append(_converted(now, new, f"{key}[{i}]"))
            elif _is_number(now):
                if not _is_number(new) or not math.isfinite(new):
                    raise refuse(f"{expected} finite numbers")
                items.append(float(new))
            else:
                raise ScenarioError(f"{key}: a field holding {type(now).__name__} items cannot be set from a scenario")
        return tuple(items)
    raise ScenarioError(f"{key}: a field of type {type(current).__name__} cannot be set from a scenario")


def override(settings, table: Mapping[str, object], where: str):
    """Return a copy of the frozen dataclass ``settings`` with the table's values replacing fields.

    Each value must have the type of the field's current value: a bool for a bool, an int
    (not a bool) for an int, an int or a float (finite, converted to float) for a float, a
    string for a string, an array of the same length of numbers (converted to floats) for a
    tuple. An unknown key, a wrong type, or a value the settings' own checks refuse raises
    ``ScenarioError`` naming ``[where].key``.
    """
    if not dataclasses.is_dataclass(settings) or isinstance(settings, type):
        raise TypeError(f"settings must be a dataclass instance, got {settings!r}")
    names = [f.name for f in dataclasses.fields(settings) if f.init]
    changes = {}
    for key, value in table.items():
        if key not in names:
            raise ScenarioError(f"[{where}].{key}: unknown key; valid keys are: {', '.join(names)}")
        changes[key] = _converted(getattr(settings, key), value, f"[{where}].{key}")
    try:
        return dataclasses.replace(settings, **changes)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"[{where}]: {exc}") from exc
