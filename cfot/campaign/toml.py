"""A ``Scenario`` as the text of a scenario file (README "Scenario files"), read back by ``load_scenario``.

Floats are written with ``repr``, which round-trips exactly, so the file re-loads to
the same ``Scenario`` (apart from its ``source``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable

from cfot.plant.scenario import Scenario


def _value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"a scenario file holds finite numbers only, got {value!r}")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string: JSON's escapes are TOML's
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_value(item) for item in value) + "]"
    raise TypeError(f"a scenario file cannot hold {type(value).__name__} {value!r}")


def scenario_toml(scenario: Scenario, comments: Iterable[str] = ()) -> str:
    """The file text of ``scenario``, with ``comments`` as ``#`` lines at its top."""
    lines = [f"# {line}".rstrip() for line in comments]
    lines += [
        f"name = {_value(scenario.name)}",
        f"dt = {_value(float(scenario.dt))}",
        f"speed = {_value(float(scenario.speed))}",
        f"waypoints = {_value([list(map(float, p)) for p in scenario.waypoints])}",
    ]
    if scenario.heading is not None:
        lines.append(f"heading = {_value(float(scenario.heading))}")
    for o in scenario.static_obstacles:
        lines += ["", "[[static_obstacles]]", f"position = {_value(list(map(float, o.position)))}", f"radius = {_value(float(o.radius))}"]
    for o in scenario.moving_obstacles:
        lines += [
            "",
            "[[moving_obstacles]]",
            f"start = {_value(list(map(float, o.start)))}",
            f"end = {_value(list(map(float, o.end)))}",
            f"speed = {_value(float(o.speed))}",
            f"depart = {_value(float(o.depart))}",
            f"radius = {_value(float(o.radius))}",
        ]
    for table, values in scenario.tables.items():
        lines += ["", f"[{table}]"] + [f"{key} = {_value(value)}" for key, value in values.items()]
    return "\n".join(lines) + "\n"
