"""The scenario world and its TOML files: what a valid file says is what the run sees,
and every kind of bad file is refused with a message that names the file and the key."""

from __future__ import annotations

import copy
import math
import re
from dataclasses import dataclass

import numpy as np
import pytest

from cfot.plant import scenario as scenario_module
from cfot.plant.scenario import (
    MovingObstacle,
    Scenario,
    ScenarioError,
    StaticObstacle,
    builtin_scenarios,
    load_scenario,
    override,
    parse_scenario,
)

FULL_TOML = """\
name = "harbour"
dt = 1.0
speed = 0.5
waypoints = [[-25, 60.0], [40.0, 15.0], [35.0, 3.0], [0.0, 0.0]]

[[static_obstacles]]
position = [-3.0, 45.0]
radius = 0.6

[[static_obstacles]]
position = [10, 20.5]
radius = 1

[[moving_obstacles]]
start = [26.0, 10.0]
end = [40.0, -15.0]
speed = 0.35
depart = 150.0
radius = 0.6

[mpc]
horizon = 10
warm_start = true
solver = "daqp"
weight = 2.5
weights = [1, 2.0, 3.0]
matrix = [[1.0, 0.0], [0.0, 1.0]]
"""


def valid_data() -> dict:
    """The parsed form of a valid file, to be spoilt one key at a time."""
    return {
        "name": "harbour",
        "dt": 1.0,
        "speed": 0.5,
        "waypoints": [[-25.0, 60.0], [40.0, 15.0], [0.0, 0.0]],
        "static_obstacles": [
            {"position": [-3.0, 45.0], "radius": 0.6},
            {"position": [10.0, 20.0], "radius": 1.0},
        ],
        "moving_obstacles": [
            {"start": [26.0, 10.0], "end": [40.0, -15.0], "speed": 0.35, "depart": 150.0, "radius": 0.6}
        ],
        "mpc": {"horizon": 10},
    }


def write(tmp_path, text: str, name: str = "harbour.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


# --------------------------------------------------------------------------- reading


def test_full_file_reads_every_field(tmp_path):
    path = write(tmp_path, FULL_TOML)
    s = load_scenario(str(path))
    assert s.name == "harbour"
    assert s.source == str(path)
    assert s.dt == 1.0 and s.speed == 0.5
    assert s.waypoints == ((-25.0, 60.0), (40.0, 15.0), (35.0, 3.0), (0.0, 0.0))
    assert all(isinstance(c, float) for p in s.waypoints for c in p)
    assert s.static_obstacles == (
        StaticObstacle(position=(-3.0, 45.0), radius=0.6),
        StaticObstacle(position=(10.0, 20.5), radius=1.0),
    )
    assert isinstance(s.static_obstacles[1].radius, float)
    assert s.moving_obstacles == (
        MovingObstacle(start=(26.0, 10.0), end=(40.0, -15.0), speed=0.35, depart=150.0, radius=0.6),
    )
    assert set(s.tables) == {"mpc"}
    mpc = s.tables["mpc"]
    assert mpc["horizon"] == 10 and type(mpc["horizon"]) is int
    assert mpc["warm_start"] is True and mpc["solver"] == "daqp" and mpc["weight"] == 2.5
    assert mpc["weights"] == (1, 2.0, 3.0)
    assert mpc["matrix"] == ((1.0, 0.0), (0.0, 1.0))
    with pytest.raises(TypeError):
        mpc["horizon"] = 5  # the tables are read-only

    np.testing.assert_array_equal(s.waypoints_array(), np.array(s.waypoints))
    np.testing.assert_array_equal(s.static_array(), [[-3.0, 45.0, 0.6], [10.0, 20.5, 1.0]])
    t = np.array([0.0, 150.0, 1000.0])
    positions = s.moving_positions(t)
    assert positions.shape == (1, 3, 2)
    np.testing.assert_allclose(positions[0, 0], [26.0, 10.0])
    np.testing.assert_allclose(positions[0, 2], [40.0, -15.0])


def test_obstacles_are_optional_and_depart_defaults_to_zero():
    data = valid_data()
    del data["static_obstacles"], data["mpc"]
    del data["moving_obstacles"][0]["depart"]
    s = parse_scenario(data, "x.toml")
    assert s.static_obstacles == () and s.tables == {}
    assert s.static_array().shape == (0, 3)
    assert s.moving_obstacles[0].depart == 0.0
    del data["moving_obstacles"]
    s = parse_scenario(data, "x.toml")
    assert s.moving_positions(np.arange(4.0)).shape == (0, 4, 2)


def test_the_start_heading_is_optional():
    data = valid_data()
    assert parse_scenario(data, "x.toml").heading is None
    data["heading"] = 270
    assert parse_scenario(data, "x.toml").heading == 270.0


def spoil(path: str, value):
    """A mutation of valid_data() setting (or, for value DELETE, removing) the key at path."""

    def apply(data):
        *parents, last = path
        node = data
        for p in parents:
            node = node[p]
        if value is DELETE:
            del node[last]
        else:
            node[last] = value

    return apply


DELETE = object()

BAD_INPUTS = [
    ("missing key", spoil(["speed"], DELETE), "x.toml: missing required key 'speed'"),
    ("missing obstacle key", spoil(["static_obstacles", 0, "radius"], DELETE),
     "static_obstacles[0]: missing required key 'radius'"),
    ("unknown top-level key", spoil(["colour"], "red"), "colour: unknown key"),
    ("unknown top-level array of tables", spoil(["buoys"], [{"a": 1}]), "buoys: unknown key"),
    ("unknown obstacle key", spoil(["static_obstacles", 1, "colour"], "red"),
     "static_obstacles[1].colour: unknown key"),
    ("unknown moving obstacle key", spoil(["moving_obstacles", 0, "heading"], 1.0),
     "moving_obstacles[0].heading: unknown key"),
    ("string for number", spoil(["moving_obstacles", 0, "speed"], "fast"),
     "x.toml: moving_obstacles[0].speed: expected a number, got 'fast'"),
    ("bool for number", spoil(["dt"], True), "dt: expected a number, got True"),
    ("bool in a position", spoil(["static_obstacles", 0, "position"], [1.0, False]),
     "static_obstacles[0].position[1]: expected a number"),
    ("wrong-length position", spoil(["static_obstacles", 0, "position"], [1.0, 2.0, 3.0]),
     "static_obstacles[0].position: expected [north, east]"),
    ("scalar for position", spoil(["moving_obstacles", 0, "end"], 3.0), "moving_obstacles[0].end: expected"),
    ("non-finite number", spoil(["speed"], math.inf), "speed: expected a finite number"),
    ("non-finite waypoint", spoil(["waypoints", 1], [math.nan, 0.0]), "waypoints[1][0]: expected a finite"),
    ("negative radius", spoil(["static_obstacles", 0, "radius"], -0.6),
     "static_obstacles[0].radius: must be positive"),
    ("zero dt", spoil(["dt"], 0), "dt: must be positive"),
    ("zero obstacle speed", spoil(["moving_obstacles", 0, "speed"], 0.0),
     "moving_obstacles[0].speed: must be positive"),
    ("negative depart", spoil(["moving_obstacles", 0, "depart"], -1.0), "moving_obstacles[0].depart: must be >= 0"),
    ("start equals end", spoil(["moving_obstacles", 0, "end"], [26, 10]), "moving_obstacles[0].end: equals start"),
    ("consecutive equal waypoints", spoil(["waypoints"], [[0.0, 0.0], [1.0, 1.0], [1.0, 1.0]]),
     "waypoints[2]: equals the waypoint before it"),
    ("single waypoint", spoil(["waypoints"], [[0.0, 0.0]]), "waypoints: expected a list of at least 2"),
    ("name not a string", spoil(["name"], 3), "name: expected a non-empty string"),
    ("obstacles as one table", spoil(["static_obstacles"], {"position": [0, 0], "radius": 1}),
     "static_obstacles: expected an array of tables"),
    ("sub-table in an optional table", spoil(["mpc", "weights"], {"q": 1.0}), "mpc.weights: expected a bool"),
    ("strings in an optional array", spoil(["mpc", "names"], ["a", "b"]), "mpc.names[0]: expected a number"),
    ("non-finite in an optional table", spoil(["mpc", "rho"], math.inf), "mpc.rho: expected a finite number"),
    ("heading out of range", spoil(["heading"], 360.0), "heading: expected degrees clockwise from north in [0, 360), got 360.0"),
    ("negative heading", spoil(["heading"], -10.0), "heading: expected degrees clockwise from north in [0, 360)"),
    ("heading as text", spoil(["heading"], "north"), "heading: expected a number, got 'north'"),
]


@pytest.mark.parametrize("mutate, message", [c[1:] for c in BAD_INPUTS], ids=[c[0] for c in BAD_INPUTS])
def test_bad_input_is_refused_naming_the_key(mutate, message):
    data = copy.deepcopy(valid_data())
    parse_scenario(data, "x.toml")  # valid before it is spoilt
    mutate(data)
    with pytest.raises(ScenarioError) as info:
        parse_scenario(data, "x.toml")
    assert str(info.value).startswith("x.toml: ")
    assert message in str(info.value)


def test_bad_file_names_the_file_and_the_key(tmp_path):
    path = write(tmp_path, FULL_TOML.replace("speed = 0.35", 'speed = "fast"'), "rotterdam.toml")
    expected = r"rotterdam\.toml: moving_obstacles\[0\]\.speed: expected a number, got 'fast'"
    with pytest.raises(ScenarioError, match=expected):
        load_scenario(str(path))


def test_toml_syntax_error_names_the_file(tmp_path):
    path = write(tmp_path, 'name = "x"\ndt = = 1.0\n', "broken.toml")
    with pytest.raises(ScenarioError, match=r"broken\.toml: TOML syntax error: .*line 2"):
        load_scenario(str(path))


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(str(tmp_path / "nowhere.toml"))


def test_builtins_are_found_by_name(tmp_path, monkeypatch):
    monkeypatch.setattr(scenario_module, "BUILTIN_DIR", tmp_path)
    write(tmp_path, FULL_TOML, "harbour.toml")
    write(tmp_path, FULL_TOML.replace('"harbour"', '"canal"'), "canal.toml")
    (tmp_path / "notes.txt").write_text("not a scenario")
    assert builtin_scenarios() == ["canal", "harbour"]
    assert load_scenario("canal").name == "canal"
    with pytest.raises(ScenarioError, match="unknown scenario 'atlantis'.*canal, harbour"):
        load_scenario("atlantis")


def test_no_builtin_directory_means_no_builtins(tmp_path, monkeypatch):
    monkeypatch.setattr(scenario_module, "BUILTIN_DIR", tmp_path / "absent")
    assert builtin_scenarios() == []
    with pytest.raises(ScenarioError, match="builtin ones are: none"):
        load_scenario("rotterdam")


# --------------------------------------------------------------------------- moving obstacles

# A 3-4-5 leg: 5 m at 0.5 m/s, leaving at 10 s, so it arrives at 20 s.
LEG = MovingObstacle(start=(1.0, 2.0), end=(4.0, 6.0), speed=0.5, depart=10.0, radius=0.6)


def test_obstacle_waits_then_sails_the_leg_then_stays():
    assert LEG.arrival == pytest.approx(20.0)
    np.testing.assert_allclose(LEG.position(0.0), [1.0, 2.0])
    np.testing.assert_allclose(LEG.position(10.0), [1.0, 2.0])
    # 4 s after departure it has sailed 2 m of the 5: 0.4 of (3, 4) from the start.
    np.testing.assert_allclose(LEG.position(14.0), [2.2, 3.6])
    np.testing.assert_allclose(LEG.position(20.0), [4.0, 6.0])
    np.testing.assert_allclose(LEG.position(1e6), [4.0, 6.0])
    t = np.array([0.0, 14.0, 30.0])
    assert LEG.position(14.0).shape == (2,)
    assert LEG.position(t).shape == (3, 2)
    np.testing.assert_allclose(LEG.position(t), [[1.0, 2.0], [2.2, 3.6], [4.0, 6.0]])


def test_obstacle_velocity_is_its_speed_while_moving_and_zero_otherwise():
    t = np.linspace(0.0, 30.0, 301)
    v = LEG.velocity(t)
    assert v.shape == (301, 2)
    moving = (t >= LEG.depart) & (t < LEG.arrival)
    np.testing.assert_allclose(np.linalg.norm(v[moving], axis=1), LEG.speed)
    np.testing.assert_array_equal(v[~moving], 0.0)
    np.testing.assert_allclose(LEG.velocity(15.0), [0.3, 0.4])
    # The velocity is the derivative of the position (central differences inside the leg).
    inside = np.linspace(10.5, 19.5, 10)
    h = 1e-4
    np.testing.assert_allclose((LEG.position(inside + h) - LEG.position(inside - h)) / (2 * h), LEG.velocity(inside))


def test_degenerate_moving_obstacle_cannot_be_built():
    with pytest.raises(ValueError, match="start and end"):
        MovingObstacle(start=(1.0, 1.0), end=(1.0, 1.0), speed=1.0, depart=0.0, radius=1.0)
    with pytest.raises(ValueError, match="speed"):
        MovingObstacle(start=(0.0, 0.0), end=(1.0, 1.0), speed=0.0, depart=0.0, radius=1.0)


# --------------------------------------------------------------------------- override


class OddThing:
    pass


@dataclass(frozen=True)
class Settings:
    """Stands in for a caller's settings class."""

    horizon: int = 10
    rho: float = 1.0
    warm_start: bool = True
    solver: str = "daqp"
    weights: tuple[float, ...] = (1.0, 1.0, 1.0)
    matrix: tuple[tuple[float, float], ...] = ((1.0, 0.0), (0.0, 1.0))
    thing: OddThing = OddThing()

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be at least 1, got {self.horizon}")


def test_override_replaces_the_given_fields_only():
    base = Settings()
    new = override(base, {"horizon": 20, "rho": 3, "warm_start": False, "solver": "proxqp",
                          "weights": [1, 2.5, 3], "matrix": [[2, 0], [0, 2]]}, "mpc")
    assert new == Settings(horizon=20, rho=3.0, warm_start=False, solver="proxqp",
                           weights=(1.0, 2.5, 3.0), matrix=((2.0, 0.0), (0.0, 2.0)), thing=base.thing)
    assert type(new.rho) is float and all(type(w) is float for w in new.weights)
    assert base == Settings(thing=base.thing)  # the original is untouched
    assert override(base, {}, "mpc") == base


def test_override_takes_a_table_read_from_a_file(tmp_path):
    s = load_scenario(str(write(tmp_path, FULL_TOML)))
    mpc = dict(s.tables["mpc"])
    del mpc["weight"]
    new = override(Settings(), mpc, "mpc")
    assert new.horizon == 10 and new.weights == (1.0, 2.0, 3.0) and new.solver == "daqp"


OVERRIDE_REFUSALS = [
    ("unknown key", {"horizn": 5}, r"\[mpc\]\.horizn: unknown key; valid keys are: horizon, rho, warm_start"),
    ("bool for int", {"horizon": True}, r"\[mpc\]\.horizon: expected an int, got bool True"),
    ("float for int", {"horizon": 10.0}, r"\[mpc\]\.horizon: expected an int, got float 10.0"),
    ("bool for float", {"rho": False}, r"\[mpc\]\.rho: expected a finite number, got bool False"),
    ("string for float", {"rho": "big"}, r"\[mpc\]\.rho: expected a finite number, got str 'big'"),
    ("non-finite float", {"rho": math.inf}, r"\[mpc\]\.rho: expected a finite number, got float inf"),
    ("int for bool", {"warm_start": 1}, r"\[mpc\]\.warm_start: expected a bool, got int 1"),
    ("number for str", {"solver": 3}, r"\[mpc\]\.solver: expected a string, got int 3"),
    ("wrong-length tuple", {"weights": [1.0, 2.0]}, r"\[mpc\]\.weights: expected an array of 3, got list"),
    ("scalar for tuple", {"weights": 1.0}, r"\[mpc\]\.weights: expected an array of 3, got float"),
    ("strings in tuple", {"weights": ["a", "b", "c"]}, r"\[mpc\]\.weights: expected an array of 3 finite numbers"),
    ("ragged nested tuple", {"matrix": [[1.0], [0.0, 1.0]]}, r"\[mpc\]\.matrix\[0\]: expected an array of 2"),
    ("unsupported field type", {"thing": 1}, r"\[mpc\]\.thing: a field of type OddThing cannot be set"),
    ("refused by the settings", {"horizon": 0}, r"\[mpc\]: horizon must be at least 1, got 0"),
]


@pytest.mark.parametrize("table, message", [c[1:] for c in OVERRIDE_REFUSALS], ids=[c[0] for c in OVERRIDE_REFUSALS])
def test_override_refuses_naming_the_key(table, message):
    with pytest.raises(ScenarioError, match=message):
        override(Settings(), table, "mpc")


def test_override_needs_a_dataclass_instance():
    with pytest.raises(TypeError):
        override({"horizon": 1}, {}, "mpc")
    with pytest.raises(TypeError):
        override(Settings, {}, "mpc")


def test_scenario_built_in_code_freezes_its_tables():
    s = Scenario(name="x", dt=1.0, speed=1.0, waypoints=((0.0, 0.0), (1.0, 0.0)), tables={"mpc": {"horizon": 3}})
    with pytest.raises(TypeError):
        s.tables["mpc"]["horizon"] = 4
    assert s.source == "<builtin>" and s.static_array().shape == (0, 3)


# The object's start disc: the first waypoint and the object's safety distance, 2.51 m.
START_INSIDE = [
    ("static on the waypoint", ["static_obstacles", 1], {"position": [-25.0, 60.0], "radius": 0.6}, "static_obstacles[1]"),
    ("static edge 2.4 m away", ["static_obstacles", 0], {"position": [-25.0, 63.0], "radius": 0.6}, "static_obstacles[0]"),
    ("moving waiting there at t=0", ["moving_obstacles", 0],
     {"start": [-23.0, 61.0], "end": [40.0, -15.0], "speed": 0.35, "depart": 150.0, "radius": 0.6}, "moving_obstacles[0]"),
]


@pytest.mark.parametrize("path, table, key", [c[1:] for c in START_INSIDE], ids=[c[0] for c in START_INSIDE])
def test_a_transport_starting_inside_an_obstacle_is_refused(path, table, key):
    """An obstacle that overlaps the object's start disc at t = 0 is refused, by its key."""
    data = copy.deepcopy(valid_data())
    data[path[0]][path[1]] = table
    with pytest.raises(ScenarioError, match=rf"x\.toml: {re.escape(key)}: the transport starts inside it"):
        parse_scenario(data, "x.toml")


def test_an_obstacle_just_outside_the_start_disc_is_accepted():
    """Edge 2.52 m from the first waypoint (safety 2.51 m); a moving obstacle that only passes the start later."""
    data = copy.deepcopy(valid_data())
    data["static_obstacles"][0] = {"position": [-25.0, 63.12], "radius": 0.6}
    data["moving_obstacles"][0] = {"start": [-40.0, 60.0], "end": [-10.0, 60.0], "speed": 0.35, "depart": 0.0, "radius": 0.6}
    parse_scenario(data, "x.toml")
