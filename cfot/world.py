"""What every participant derives alike from a run's configuration: the models, the
reference, the start, the end, and the parts each process builds.

The plant, the coordinator and each agent build their parts from the same
configuration (``cfot.config``), in their own processes; this module is the one place
those shared parts are made, so that ``cfot simulate`` and the distributed processes
cannot drift apart.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from cfot.agents.controller import AsvController
from cfot.config import Config, RunSettings
from cfot.coordinator.allocation import AllocationSettings, ConstantAllocation, TowlineAllocation, lead_offset_on_line
from cfot.coordinator.negotiation import Coordinator
from cfot.coordinator.object_mpc import ObjectController
from cfot.optim.avoidance import Encounter, plan_encounters
from cfot.optim.disturbance import DisturbanceSettings
from cfot.optim.passage import Footprint, Passage, plan_route
from cfot.plant.catenary import MODEL_SCALE, Catenary
from cfot.plant.discrete import DiscreteModel
from cfot.plant.formation import TowGeometry
from cfot.plant.reference import Reference
from cfot.plant.scenario import Scenario
from cfot.plant.simulator import CoupledPlant, CoupledSettings, IdealPlant, Plant
from cfot.plant.tension_loop import TensionLoopSettings
from cfot.plant.vessel import ASV_LIMITS, CYBERSHIP_II, OBJECT_LIMITS, Hull, froude_scaled, wrap_angle

#: The allocation of each configuration (cfot.config.CONFIGURATIONS).
ALLOCATIONS = {"constant": ConstantAllocation, "towline": TowlineAllocation}


@dataclass
class World:
    """The models and the reference of a run, as every participant sees them."""

    config: Config
    asv_model: DiscreteModel
    object_model: DiscreteModel
    reference: Reference
    encounters: list[Encounter]
    geometry: TowGeometry
    passage: Passage

    @property
    def scenario(self) -> Scenario:
        return self.config.scenario

    @property
    def run(self) -> RunSettings:
        return self.config.run

    @property
    def moving_obstacles(self) -> tuple:
        return self.config.scenario.moving_obstacles


def tow_geometry(config: Config) -> TowGeometry:
    """The formation's geometry (ties, lines, the ASVs' places): the paper's, in every configuration."""
    return TowGeometry()


def footprint(config: Config) -> Footprint:
    """The transport as the passage plans for it: the object and the ASVs at rest in formation."""
    return Footprint(OBJECT_LIMITS.safety_distance, ASV_LIMITS.safety_distance, _rest_offsets(config, tow_geometry(config)))


def build_world(config: Config) -> World:
    scenario, run = config.scenario, config.run
    hull_asv = Hull(CYBERSHIP_II, run.damping)
    hull_obj = Hull(froude_scaled(CYBERSHIP_II, run.object_scale, "object"), run.damping)
    statics = scenario.static_array()
    passage = plan_route(scenario.waypoints_array(), scenario.speed, scenario.dt, statics, scenario.moving_obstacles, footprint(config), config.reference, config.passage)
    path = passage.reference
    return World(
        config=config,
        asv_model=DiscreteModel(hull_asv, scenario.dt),
        object_model=DiscreteModel(hull_obj, scenario.dt),
        reference=path,
        encounters=plan_encounters(path.path, statics[:, :2], statics[:, 2]),
        geometry=tow_geometry(config),
        passage=passage,
    )


def rest_offsets(w: World) -> np.ndarray:
    """Where the ASVs start, at rest: the constant offsets, or the side lines at their nominal span."""
    return _rest_offsets(w.config, w.geometry)


def _rest_offsets(config: Config, g: TowGeometry) -> np.ndarray:
    if config.configuration == "constant":
        return g.constant_offsets()
    settings = allocation_settings(config)
    span = settings.preferred_span
    lead = lead_offset_on_line(g, MODEL_SCALE, settings.lead_tension_min) if settings.lead_on_catenary else g.lead_offset()
    return np.array([g.side_offset_from_spans(span, span, 1), g.side_offset_from_spans(span, span, -1), lead])


def allocation_settings(config: Config) -> AllocationSettings:
    """The allocation's settings as the run uses them: on the coupled plant, towline
    configuration, whatever the table says, ASV 3 is placed on its line's catenary
    (``lead_on_catenary``) and the side lines may go slack, down to ``slack_floor``
    (0.0222 N, span 0.755 m) in place of ``taut_tension``; on the ideal plant, which has no
    lines, as the table says (by default ASV 3 at its fixed offset, the paper's, and the
    side lines kept taut). On both the preferred spans are the knee's, 0.76 m.

    Why the two plants differ in the lines: on the ideal plant a span is only where the
    formation puts an ASV, and a slack line's span moving 2 cm for 0.02 N moved ASVs where
    they could not follow (``coordinator.allocation``). On the coupled plant the span is
    the line's, and a taut line is a spring of 1210 N/m on the ASV's position error: kept
    taut there (0.1 N), Rotterdam's towline run in a current from the north lost its side
    spans (0.688-0.775 m) and its tensions peaked at 22.3 N (the line's limit is 20 N). Down
    to D_H,min's 0.011 N (0.740 m), the slack band's lower half, where 0.011 N moves a span
    by 1.5 cm, was where runs went wrong as the transport came to rest: a brake line's ASV
    crossing it within a sample and its other line catching it, the ASV astern. With the
    floor, 15 of 50 seeded harbours reach the goal on this plant, against 9 (README, "Known
    limits"). Holding taut real lines needs the line in the ASV's model (issue "The real
    towline")."""
    if config.plant == "coupled" and config.configuration == "towline":
        return dataclasses.replace(config.allocation, lead_on_catenary=True, taut_tension=config.allocation.slack_floor)
    return config.allocation


def initial_states(w: World, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """At rest, in formation at ``offsets`` [N, 2], the object on the first waypoint heading as
    the scenario's ``heading`` says, or, without one, along its planned path: the first leg, or
    where the passage steps to a refuge or goes round a disc from the start, that way (the
    transport is taken to lie as it will leave; README, "Decisions where the paper is silent")."""
    ref = w.reference
    yaw = ref.yaw[0] if w.scenario.heading is None else wrap_angle(math.radians(w.scenario.heading))
    obj = np.array([ref.position[0, 0], ref.position[0, 1], yaw, 0.0, 0.0, 0.0])
    c, s = np.cos(obj[2]), np.sin(obj[2])
    asvs = np.array([[obj[0] + c * o[0] - s * o[1], obj[1] + s * o[0] + c * o[1], obj[2], 0, 0, 0] for o in offsets])
    return obj, asvs


def arrived(w: World, time: float, object_state: np.ndarray) -> bool:
    """The run's end: the reference is over and the object is at rest near its end (the
    last waypoint, or where the passage holds).

    Where the passage holds, the object at rest anywhere its nearest point of the reference
    is the hold has arrived too: carried past the hold while it kept off a vessel, it
    cannot go back (it does not go astern, Table 2), and it is as far as it was to go.
    Harbour 808000056 (a goal 2.1 m from a disc's edge) stopped so, 2.7 m past its hold,
    and waited out the run's time there, judged as not arriving.
    """
    if time < w.reference.duration or np.hypot(object_state[3], object_state[4]) > w.run.goal_speed:
        return False
    goal = w.reference.position[-1]
    if np.hypot(*(object_state[:2] - goal)) <= w.run.goal_tolerance:
        return True
    if not w.passage.held_reason:
        return False
    nearest = w.reference.position[w.reference.closest_index(object_state[:2])]
    return bool(np.hypot(*(nearest - goal)) <= w.run.goal_tolerance)


def step_limit(w: World) -> int:
    """Steps after which a run that has not arrived fails."""
    return int(np.ceil((w.reference.duration + w.run.extra_time) / w.scenario.dt))


def lead_line(geometry: TowGeometry, side: Catenary) -> Catenary:
    """ASV 3's line (``TowGeometry.lead_line``)."""
    return geometry.lead_line(side)


def plant_models(w: World) -> tuple[DiscreteModel, DiscreteModel]:
    """The object's and the ASVs' models as the water moves them: the controllers' own, with
    the scenario's current (``[environment]``) where there is one, which only the plant knows."""
    current = w.config.environment.current_ned
    if current == (0.0, 0.0):
        return w.object_model, w.asv_model
    return tuple(
        DiscreteModel(dataclasses.replace(model.hull, current=current), model.dt, model.substeps) for model in (w.object_model, w.asv_model)
    )


def build_plant(w: World) -> Plant:
    """The plant the configuration names (``Config.plant``, one of PLANT_KINDS)."""
    object_model, asv_model = plant_models(w)
    if w.config.plant == "ideal":
        return IdealPlant(object_model, asv_model, w.geometry)
    settings = CoupledSettings(rtol=w.run.coupled_rtol)
    loop = TensionLoopSettings(damping=w.run.tension_loop)
    return CoupledPlant(object_model, asv_model, w.geometry, MODEL_SCALE, lead_line(w.geometry, MODEL_SCALE), settings, loop)


def build_coordinator(w: World) -> Coordinator:
    """The coordinator: the object's MPC, the configuration's allocation and the negotiation."""
    config = w.config
    allocation = ALLOCATIONS[config.configuration](w.geometry, MODEL_SCALE, allocation_settings(config), config.object.horizon)
    lo, hi = allocation.envelope()
    settings = config.object.on_plant(config.plant)
    controller = ObjectController(
        w.object_model, lo, hi, settings, config.admm, OBJECT_LIMITS,
        disturbance=disturbance_settings(config), stop_easing=config.run.stop_easing_on(config.plant),
        asv_clearances=config.asv.clearances(),
    )  # fmt: skip
    return Coordinator(controller, allocation, w.reference, w.encounters, w.moving_obstacles, config.admm, w.geometry.n_asv)


def build_agent(w: World, index: int) -> AsvController:
    """ASV ``index`` (0-based) of the formation."""
    if not 0 <= index < w.geometry.n_asv:
        raise ValueError(f"ASV index {index} is outside the formation of {w.geometry.n_asv}")
    config = w.config
    return AsvController(
        index, w.asv_model, config.asv.on_plant(config.plant), config.admm, ASV_LIMITS, disturbance_settings(config), stop_easing=config.run.stop_easing_on(config.plant)
    )


def disturbance_settings(config: Config) -> DisturbanceSettings:
    """The controllers' disturbance filter: the run's gain, or none (gain 0: the estimate stays zero) where they do not estimate."""
    run = config.run
    return DisturbanceSettings(gain=run.current_gain if run.estimates_current(config.plant) else 0.0)
