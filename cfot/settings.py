"""What every participant derives alike from a scenario: the run's settings, the models, the reference.

The plant, the coordinator and each agent build their parts from the same scenario
file, in their own processes; this module is the one place those shared parts are
made, so that ``cfot simulate`` and the distributed processes cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cfot.optim.avoidance import Encounter, plan_encounters
from plant.discrete import DiscreteModel
from plant.formation import TowGeometry
from plant.reference import Reference, ReferenceSettings, make_reference
from plant.scenario import Scenario, ScenarioError, override
from plant.vessel import CYBERSHIP_II, DAMPING_KINDS, Hull, froude_scaled

#: The optional tables a scenario file may hold; each overrides one settings class.
TABLES = ("run", "asv", "object", "admm", "allocation", "reference")


@dataclass(frozen=True)
class RunSettings:
    """How a run starts and ends, and what the water is."""

    goal_tolerance: float = 0.5  # m: the run ends when the object is this close to the last waypoint, at rest
    goal_speed: float = 0.05  # m/s: "at rest"
    extra_time: float = 200.0  # s beyond the reference's duration before the run fails
    object_scale: float = 2.0  # the object is CyberShip II Froude-scaled by this length factor
    damping: str = "linear"  # "linear" (the paper's) or "nonlinear" (Skjetne et al. 2004)
    coupled_substeps: int = 200  # RK4 sub-steps per sample of the coupled plant

    def __post_init__(self) -> None:
        if self.damping not in DAMPING_KINDS:
            raise ValueError(f"run.damping must be one of {DAMPING_KINDS}, got {self.damping!r}")


def check_tables(scenario: Scenario) -> None:
    """Refuse a scenario with an optional table no settings class reads."""
    for name in scenario.tables:
        if name not in TABLES:
            raise ScenarioError(f"{scenario.source}: [{name}]: unknown table; valid tables are {', '.join(TABLES)}")


def settings(scenario: Scenario, name: str, default):
    """``default`` with the scenario's table ``name`` applied (refused, naming the key, if ill-typed)."""
    table = scenario.tables.get(name)
    if table is None:
        return default
    return override(default, table, name)


@dataclass
class World:
    """The models and the reference of a scenario, as every participant sees them."""

    scenario: Scenario
    run: RunSettings
    asv_model: DiscreteModel
    object_model: DiscreteModel
    reference: Reference
    encounters: list[Encounter]
    geometry: TowGeometry

    @property
    def moving_obstacles(self) -> tuple:
        return self.scenario.moving_obstacles


def world(scenario: Scenario, run: RunSettings, reference: ReferenceSettings) -> World:
    check_tables(scenario)
    hull_asv = Hull(CYBERSHIP_II, run.damping)
    hull_obj = Hull(froude_scaled(CYBERSHIP_II, run.object_scale, "object"), run.damping)
    path = make_reference(scenario.waypoints_array(), scenario.speed, scenario.dt, reference)
    statics = scenario.static_array()
    return World(
        scenario=scenario,
        run=run,
        asv_model=DiscreteModel(hull_asv, scenario.dt),
        object_model=DiscreteModel(hull_obj, scenario.dt),
        reference=path,
        encounters=plan_encounters(path.path, statics[:, :2], statics[:, 2]),
        geometry=TowGeometry(),
    )


def initial_states(w: World, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """At rest, in formation at ``offsets`` [N, 2], the object on the first waypoint heading along the first leg."""
    ref = w.reference
    obj = np.array([ref.position[0, 0], ref.position[0, 1], ref.yaw[0], 0.0, 0.0, 0.0])
    c, s = np.cos(obj[2]), np.sin(obj[2])
    asvs = np.array([[obj[0] + c * o[0] - s * o[1], obj[1] + s * o[0] + c * o[1], obj[2], 0, 0, 0] for o in offsets])
    return obj, asvs
