"""What every participant derives alike from a scenario: the run's settings, the models, the reference.

The plant, the coordinator and each agent build their parts from the same scenario
file, in their own processes; this module is the one place those shared parts are
made, so that ``cfot simulate`` and the distributed processes cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cfot.optim.avoidance import Encounter, plan_encounters
from cfot.plant.catenary import MODEL_SCALE, Catenary
from cfot.plant.discrete import DiscreteModel
from cfot.plant.formation import TowGeometry
from cfot.plant.reference import Reference, ReferenceSettings, make_reference
from cfot.plant.scenario import Scenario, ScenarioError, override
from cfot.plant.simulator import PLANT_KINDS, CoupledPlant, IdealPlant
from cfot.plant.vessel import CYBERSHIP_II, DAMPING_KINDS, Hull, froude_scaled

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


def scenario_world(scenario: Scenario) -> World:
    """The world of ``scenario`` with its own [run] and [reference] tables: what each process builds."""
    return world(scenario, settings(scenario, "run", RunSettings()), settings(scenario, "reference", ReferenceSettings()))


def initial_states(w: World, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """At rest, in formation at ``offsets`` [N, 2], the object on the first waypoint heading along the first leg."""
    ref = w.reference
    obj = np.array([ref.position[0, 0], ref.position[0, 1], ref.yaw[0], 0.0, 0.0, 0.0])
    c, s = np.cos(obj[2]), np.sin(obj[2])
    asvs = np.array([[obj[0] + c * o[0] - s * o[1], obj[1] + s * o[0] + c * o[1], obj[2], 0, 0, 0] for o in offsets])
    return obj, asvs


def rest_offsets(w: World, configuration: str, nominal_span: float) -> np.ndarray:
    """Where the ASVs start, at rest: the constant offsets, or the side lines at their nominal span."""
    g = w.geometry
    if configuration == "constant":
        return g.constant_offsets()
    return np.array([g.side_offset_from_spans(nominal_span, nominal_span, 1), g.side_offset_from_spans(nominal_span, nominal_span, -1), g.lead_offset()])


def arrived(w: World, time: float, object_state: np.ndarray) -> bool:
    """The run's end: the reference is over and the object is at rest near the last waypoint."""
    goal = w.scenario.waypoints_array()[-1]
    return (
        time >= w.reference.duration
        and np.hypot(*(object_state[:2] - goal)) <= w.run.goal_tolerance
        and np.hypot(object_state[3], object_state[4]) <= w.run.goal_speed
    )


def step_limit(w: World) -> int:
    """Steps after which a run that has not arrived fails."""
    return int(np.ceil((w.reference.duration + w.run.extra_time) / w.scenario.dt))


def lead_line(geometry: TowGeometry, side: Catenary) -> Catenary:
    """ASV 3's line: the side lines' make, long enough to span its 1.255 m without sagging much."""
    return Catenary(length=geometry.lead_distance - 0.004, weight_per_length=side.weight_per_length, axial_stiffness=side.axial_stiffness)


def build_plant(w: World, kind: str) -> IdealPlant | CoupledPlant:
    if kind == "ideal":
        return IdealPlant(w.object_model, w.asv_model)
    if kind == "coupled":
        return CoupledPlant(w.object_model, w.asv_model, w.geometry, MODEL_SCALE, lead_line(w.geometry, MODEL_SCALE), w.run.coupled_substeps)
    raise ValueError(f"plant must be one of {PLANT_KINDS}, got {kind!r}")


@dataclass(frozen=True)
class ProcessOptions:
    """What each process of a distributed run is told on its command line."""

    run: str = "cfot"  # run id: the key namespace cfot/<run>/...
    scenario: str = "rotterdam"  # builtin name or TOML file
    configuration: str = "constant"  # "constant" or "towline"
    plant: str = "ideal"  # "ideal" or "coupled" (the plant process only)
    clock: str = "lockstep"  # "lockstep" or "realtime"
    time_scale: float = 1.0  # realtime: simulated seconds per wall second
    deadline: float = 10.0  # s: the longest a lockstep wait lasts before a message is taken as lost
    startup: float = 60.0  # s: how long the plant waits for every participant to join
    out: str | None = None  # the plant writes results.npz here

    def __post_init__(self) -> None:
        if self.clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be lockstep or realtime, got {self.clock!r}")
        if not (self.time_scale > 0 and self.deadline > 0 and self.startup > 0):
            raise ValueError("time_scale, deadline and startup must be positive")

    def round_timeout(self, dt: float) -> float:
        """How long a participant waits for one message of a negotiation round."""
        if self.clock == "lockstep":
            return self.deadline
        return 0.25 * dt / self.time_scale
