"""The transport system in one process: the plant, the coordinator and the ASVs, step by step.

This is ``cfot simulate``. The controllers are the ones the distributed processes run;
here the words and replies of the negotiation are handed over directly.
"""

from __future__ import annotations

import time as wallclock
from dataclasses import dataclass
from typing import Callable

import numpy as np

from cfot.agents.controller import AsvController
from cfot.config import Config
from cfot.coordinator.negotiation import Coordinator
from cfot.optim.avoidance import forecast
from cfot.optim.exchange import AsvReply, CoordinatorWord, positions_ahead
from cfot.plant.discrete import DiscreteModel
from cfot.plant.formation import TowGeometry
from cfot.plant.reference import Reference
from cfot.plant.simulator import Plant
from cfot.record import Progress, Recorder, residual_history
from cfot.solver_record import SolverFault, as_arrays
from cfot.world import World, arrived, build_agent, build_coordinator, build_plant, build_world, rest_offsets, step_limit
from cfot.world import initial_states as start_states


@dataclass
class Simulation:
    """Everything a one-process run needs, built from a Config."""

    config: Config
    world: World
    coordinator: Coordinator
    asvs: list[AsvController]
    plant: Plant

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


def build(config: Config) -> Simulation:
    w = build_world(config)
    asvs = [build_agent(w, i) for i in range(w.geometry.n_asv)]
    return Simulation(config, w, build_coordinator(w), asvs, build_plant(w))


def initial_states(sim: Simulation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At rest, in formation, the object on the first waypoint (heading: ``cfot.world.initial_states``)."""
    offsets = rest_offsets(sim.world)
    obj, asvs = start_states(sim.world, offsets)
    return obj, asvs, offsets


def open_step(sim: Simulation, t: float, obj: np.ndarray, asvs: np.ndarray, others: list[np.ndarray | None]) -> list[AsvReply]:
    """The coordinator's opening words of the step at time ``t`` and each ASV's first reply.

    ``others[j]``: ASV j's positions over the horizon as the others expect them (its
    applied plan of the last step, advanced); None: where ASV j is now.
    """
    coord, sc = sim.coordinator, sim.config.scenario
    H, N = sim.config.asv.horizon, sim.geometry.n_asv
    words = coord.begin(t, obj, asvs)
    fc = forecast(coord.encounters, sc.moving_obstacles, t, sc.dt, H)
    expected = [others[j] if others[j] is not None else np.repeat(asvs[j : j + 1, :2], H, 0) for j in range(N)]
    return [asv.begin(asvs[i], words[i], expected[:i] + expected[i + 1 :], fc) for i, asv in enumerate(sim.asvs)]


def negotiate(sim: Simulation, replies: list[AsvReply], faults: Callable[[int], None] | None = None) -> list[CoordinatorWord]:
    """Algorithm 1 from the ASVs' first replies until the coordinator's words are final; those words.

    The ASVs have done step 3 for them (``conclude``) and are ready for ``command``.
    ``faults(s)``, if given, is called after each iteration s (to take the solver faults).
    """
    coord, asvs = sim.coordinator, sim.asvs
    s = 1
    while True:
        words, final = coord.iterate(replies)
        if final:
            for asv, word in zip(asvs, words, strict=True):
                asv.conclude(word)
            if faults is not None:
                faults(s)
            return words
        replies = [asv.respond(word) for asv, word in zip(asvs, words, strict=True)]
        if faults is not None:
            faults(s)
        s += 1


def take_faults(sim: Simulation, step: int, iteration: int) -> list[SolverFault]:
    """The solver faults of every controller since the last call, as the record of ``step`` (``cfot.solver_record``)."""
    found = [SolverFault("coordinator", step, iteration, reason) for reason in sim.coordinator.take_faults()]
    for i, asv in enumerate(sim.asvs):
        found += [SolverFault(f"agent/{i + 1}", step, iteration, reason) for reason in asv.take_faults()]
    return found


def run(sim: Simulation, progress: Callable[[Progress], None] | None = None) -> dict[str, np.ndarray]:
    """Run the scenario to the goal (or the time limit); return results.npz's arrays.

    ``progress`` is called after every step (the fraction is that of the reference done).
    """
    cfg = sim.config
    sc = cfg.scenario
    dt = sc.dt
    N = sim.geometry.n_asv
    obj, asvs, offsets0 = initial_states(sim)
    limit_steps = step_limit(sim.world)

    recorder = Recorder(sim.world, obj, asvs, offsets0)
    faults: list[SolverFault] = []
    others_prev = [None] * N
    reached = False
    coord = sim.coordinator
    for k in range(limit_steps):
        t = k * dt
        start = wallclock.perf_counter()
        replies = open_step(sim, t, obj, asvs, others_prev)
        faults += take_faults(sim, k, 0)
        words = negotiate(sim, replies, lambda s, k=k: faults.extend(take_faults(sim, k, s)))
        record = coord.finish()
        commands = [asv.command(words[i]) for i, asv in enumerate(sim.asvs)]
        faults += take_faults(sim, k, record.iterations)  # the velocity filters'
        seconds = wallclock.perf_counter() - start
        tau = np.array([c[0] for c in commands])
        tow = np.array([c[1] for c in commands])
        for i, asv in enumerate(sim.asvs):
            others_prev[i] = positions_ahead(asv.prediction.states[:, :2])
        step = sim.plant.step(obj, asvs, record.object_force, tau, tow)
        obj, asvs = step.object_state, step.asv_states
        recorder.step(
            t + dt, step, tau, tow, record.tension, record.span, record.angle, record.offsets_next, record.iterations, seconds,
            residuals=residual_history(record.residuals),
        )
        if progress is not None:
            progress(Progress(k, coord.clock.index / max(len(sim.reference.t) - 1, 1), record.iterations, seconds, 0))
        if arrived(sim.world, t + dt, obj):
            reached = True
            break

    results = recorder.results(reached, cfg.run.damping) | as_arrays(faults)
    results["object_force_lower"], results["object_force_upper"] = sim.force_limits
    return results

