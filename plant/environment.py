"""The water the vessels float in: a steady, uniform current (the scenario's ``[environment]``).

A current is the water's velocity over the ground. It is given as a speed and the
direction the water flows *towards*, in degrees clockwise from north (the oceanographic
convention; a "northerly" wind blows from the north, a "northerly" current flows to it).
In the project's NED frame (x north, y east) its velocity is

    V_c = current_speed * [cos(direction), sin(direction)].

It acts on every hull through the hull's velocity relative to the water
(``cfot.plant.vessel.Hull``, Fossen 2011, sec. 10.3): the plant knows it, the
controllers are not told it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: m/s, model scale: the largest current a scenario may set, the ASV's largest surge speed
#: (Table 2, 0.7 m/s): in a faster current no ASV could hold station.
CURRENT_SPEED_MAX = 0.7


@dataclass(frozen=True)
class EnvironmentSettings:
    """The scenario's ``[environment]`` table: the steady current (none by default)."""

    current_speed: float = 0.0
    """m/s at model scale, >= 0 and at most CURRENT_SPEED_MAX; 0.05 m/s is about one knot at full scale (x sqrt(100))."""
    current_direction: float = 0.0
    """deg clockwise from north, in [0, 360): the direction the water flows towards (90: to the east)."""

    def __post_init__(self) -> None:
        speed, direction = self.current_speed, self.current_direction
        if not (math.isfinite(speed) and 0.0 <= speed <= CURRENT_SPEED_MAX):
            raise ValueError(f"current_speed must be a number of m/s within [0, {CURRENT_SPEED_MAX}], got {speed!r}")
        if not (math.isfinite(direction) and 0.0 <= direction < 360.0):
            raise ValueError(f"current_direction must be in degrees clockwise from north within [0, 360), got {direction!r}")

    @property
    def current_ned(self) -> tuple[float, float]:
        """The water's velocity over the ground, (north, east) in m/s; exactly (0.0, 0.0) without a current."""
        if self.current_speed == 0.0:
            return (0.0, 0.0)
        angle = math.radians(self.current_direction)
        return (self.current_speed * math.cos(angle), self.current_speed * math.sin(angle))
