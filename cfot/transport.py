"""The transport system in one process: the plant, the coordinator and the ASVs, step by step.

This is ``cfot simulate``. The controllers are the ones the distributed processes run;
here the words and replies of the negotiation are handed over directly.
"""

from __future__ import annotations

import time as wallclock
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from cfot.agents.controller import AsvController, AsvSettings
from cfot.agents.setup import build_agent
from cfot.optim.admm import AdmmSettings
from cfot.optim.avoidance import forecast
from cfot.optim.exchange import AsvReply, CoordinatorWord, positions_ahead
from cfot.record import Recorder
from cfot.settings import RunSettings, World, arrived, build_plant, check_tables, rest_offsets, settings, step_limit, world
from cfot.settings import initial_states as start_states
from cfot.coordinator.allocation import AllocationSettings
from cfot.coordinator.negotiation import Coordinator
from cfot.coordinator.object_mpc import ObjectSettings
from cfot.coordinator.setup import build_coordinator
from cfot.plant.discrete import DiscreteModel
from cfot.plant.formation import TowGeometry
from cfot.plant.reference import Reference, ReferenceSettings
from cfot.plant.scenario import Scenario, ScenarioError
from cfot.plant.simulator import PLANT_KINDS, CoupledPlant, IdealPlant

CONFIGURATIONS = ("constant", "towline")


@dataclass(frozen=True)
class TransportConfig:
    scenario: Scenario
    configuration: str = "constant"
    plant: str = "ideal"
    run: RunSettings = field(default_factory=RunSettings)
    asv: AsvSettings = field(default_factory=AsvSettings)
    object: ObjectSettings = field(default_factory=ObjectSettings)
    admm: AdmmSettings = field(default_factory=AdmmSettings)
    allocation: AllocationSettings = field(default_factory=AllocationSettings)
    reference: ReferenceSettings = field(default_factory=ReferenceSettings)

    def __post_init__(self) -> None:
        if self.configuration not in CONFIGURATIONS:
            raise ValueError(f"configuration must be one of {CONFIGURATIONS}, got {self.configuration!r}")
        if self.plant not in PLANT_KINDS:
            raise ValueError(f"plant must be one of {PLANT_KINDS}, got {self.plant!r}")
        if self.object.horizon != self.asv.horizon:
            raise ValueError(f"the object's horizon ({self.object.horizon}) must equal the ASVs' ({self.asv.horizon})")


def config_from_scenario(scenario: Scenario, **choices) -> TransportConfig:
    """A TransportConfig from a scenario's optional tables (refusing unknown ones)."""
    check_tables(scenario)
    base = TransportConfig(scenario=scenario, **choices)
    updates = {name: settings(scenario, name, getattr(base, name)) for name in scenario.tables}
    try:
        return replace(base, **updates)
    except ValueError as err:
        raise ScenarioError(f"{scenario.source}: {err}") from err


@dataclass
class Transport:
    """Everything a run needs, built from a TransportConfig."""

    config: TransportConfig
    world: World
    coordinator: Coordinator
    asvs: list[AsvController]
    plant: IdealPlant | CoupledPlant

    @property
    def reference(self) -> Reference:
        return self.world.reference

    @property
    def geometry(self) -> TowGeometry:
        return self.world.geometry

    @property
    def object_model(self) -> DiscreteModel:
        return self.world.object_model

    @property
    def asv_model(self) -> DiscreteModel:
        return self.world.asv_model

    @property
    def force_limits(self) -> tuple[np.ndarray, np.ndarray]:
        ctrl = self.coordinator.controller
        return ctrl.force_lower, ctrl.force_upper


def build(config: TransportConfig) -> Transport:
    w = world(config.scenario, config.run, config.reference)
    coordinator = build_coordinator(w, config.configuration, config.object, config.admm, config.allocation)
    asvs = [build_agent(w, i, config.asv, config.admm) for i in range(w.geometry.n_asv)]
    return Transport(config, w, coordinator, asvs, build_plant(w, config.plant))


def initial_states(transport: Transport) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At rest, in formation, the object on the first waypoint heading along the first leg."""
    offsets = rest_offsets(transport.world, transport.config.configuration, transport.config.allocation.nominal_span)
    obj, asvs = start_states(transport.world, offsets)
    return obj, asvs, offsets


def open_step(transport: Transport, t: float, obj: np.ndarray, asvs: np.ndarray, others: list[np.ndarray | None]) -> list[AsvReply]:
    """The coordinator's opening words of the step at time ``t`` and each ASV's first reply.

    ``others[j]``: ASV j's positions over the horizon as the others expect them (its
    applied plan of the last step, advanced); None: where ASV j is now.
    """
    coord, sc = transport.coordinator, transport.config.scenario
    H, N = transport.config.asv.horizon, transport.geometry.n_asv
    words = coord.begin(t, obj, asvs)
    fc = forecast(coord.encounters, sc.moving_obstacles, t, sc.dt, H)
    expected = [others[j] if others[j] is not None else np.repeat(asvs[j : j + 1, :2], H, 0) for j in range(N)]
    return [asv.begin(asvs[i], words[i], expected[:i] + expected[i + 1 :], fc) for i, asv in enumerate(transport.asvs)]


def negotiate(transport: Transport, replies: list[AsvReply]) -> list[CoordinatorWord]:
    """Algorithm 1 from the ASVs' first replies until the coordinator's words are final; those words.

    The ASVs have done step 3 for them (``conclude``) and are ready for ``command``.
    """
    coord, asvs = transport.coordinator, transport.asvs
    while True:
        words, final = coord.iterate(replies)
        if final:
            for asv, word in zip(asvs, words, strict=True):
                asv.conclude(word)
            return words
        replies = [asv.respond(word) for asv, word in zip(asvs, words, strict=True)]


def run(transport: Transport, progress: Callable[[int, float], None] | None = None) -> dict[str, np.ndarray]:
    """Run the scenario to the goal (or the time limit); return results.npz's arrays.

    ``progress(k, fraction)`` is called after every step with the fraction of the reference done.
    """
    cfg = transport.config
    sc = cfg.scenario
    dt = sc.dt
    N = transport.geometry.n_asv
    obj, asvs, offsets0 = initial_states(transport)
    limit_steps = step_limit(transport.world)

    recorder = Recorder(transport.world, obj, asvs, offsets0)
    hardest = (-1, -1, None)
    others_prev = [None] * N
    reached = False
    coord = transport.coordinator
    for k in range(limit_steps):
        t = k * dt
        start = wallclock.perf_counter()
        words = negotiate(transport, open_step(transport, t, obj, asvs, others_prev))
        record = coord.finish()
        commands = [asv.command(words[i]) for i, asv in enumerate(transport.asvs)]
        seconds = wallclock.perf_counter() - start
        tau = np.array([c[0] for c in commands])
        tow = np.array([c[1] for c in commands])
        for i, asv in enumerate(transport.asvs):
            others_prev[i] = positions_ahead(asv.prediction.states[:, :2])
        if record.iterations > hardest[1]:
            hardest = (k, record.iterations, record.residuals)
        step = transport.plant.step(obj, asvs, record.object_force, tau, tow)
        obj, asvs = step.object_state, step.asv_states
        recorder.step(t + dt, step, tau, tow, record.tension, record.span, record.angle, record.offsets_next, record.iterations, seconds)
        if progress is not None:
            progress(k, coord.clock.index / max(len(transport.reference.t) - 1, 1))
        if arrived(transport.world, t + dt, obj):
            reached = True
            break

    results = recorder.results(reached, cfg.run.damping)
    results["object_force_lower"], results["object_force_upper"] = transport.force_limits
    k_hard, _, history = hardest
    if history:
        results["residual_history_step"] = np.array(k_hard)
        results["residual_history_primal"] = np.array([max(r.primal for r in it) for it in history])
        results["residual_history_dual"] = np.array([max(r.dual for r in it) for it in history])
        results["primal_tolerance"] = np.array([min(r.primal_tolerance for r in it) for it in history])
        results["dual_tolerance"] = np.array([min(r.dual_tolerance for r in it) for it in history])
    return results

