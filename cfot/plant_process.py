"""``cfot plant``: the water, as a process. It owns the clock of a distributed run.

A thin shell around the plant (``cfot.plant.simulator``); it lives beside the other
shells of the application, not in ``cfot.plant``, which knows nothing of the wire.

Each step it publishes the measured states (PlantState), waits for the N agents'
AsvCommands and the coordinator's ObjectCommand, and integrates one sample:
- ``lockstep``: it advances when every command of the step has arrived, or when the
  deadline passes (a missing command is replaced by that sender's last one, and
  counted), so a run is reproducible and faster than real time;
- ``realtime``: it advances every Ts / time_scale of wall time with whatever has
  arrived, as on water.
At the end (the object at rest at the goal, or the time limit) it publishes a
PlantState with ``done`` and writes results.npz into ``--out``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from cfot.config import Config, ProcessOptions
from cfot.protocol.errors import ReceiveTimeout
from cfot.protocol.keys import command_selector, sender_name
from cfot.protocol.messages import AsvCommand, PlantState
from cfot.protocol.session import ConnectionSettings, Participant, open_session, zenoh_config
from cfot.record import Recorder
from cfot.world import arrived, build_plant, build_world, initial_states, rest_offsets, step_limit

log = logging.getLogger("cfot.plant")


def main(config: Config, options: ProcessOptions, connection: ConnectionSettings) -> int:
    """The plant of ``config`` until the run's end; 0 if the object reached the goal."""
    scenario = config.scenario
    w = build_world(config)
    plant = build_plant(w)
    admm = config.admm
    n = w.geometry.n_asv
    offsets = rest_offsets(w)
    obj, asvs = initial_states(w, offsets)
    recorder = Recorder(w, obj, asvs, offsets)
    dt = scenario.dt
    period = dt / options.time_scale
    with open_session(zenoh_config(connection)) as session, Participant(session, options.run, "plant") as me:
        # The agents' and the coordinator's commands, in one queue.
        commands = me.subscribe(command_selector(options.run))
        presence = me.watch(lambda key, alive: log.warning("%s %s", key, "joined" if alive else "left"))
        me.declare_alive()
        everyone = ["coordinator"] + [sender_name("agent", i) for i in range(1, n + 1)]
        try:
            presence.wait_for(everyone, options.startup)
            me.wait_matching(PlantState, options.startup)
        except ReceiveTimeout as err:
            log.error("not every participant joined: %s", err)
            return 1
        last_tau = np.zeros((n, 3))
        last_tow = np.zeros((n, 3))
        last_object = None
        reached = False
        limit = step_limit(w)
        tick = time.monotonic()
        for k in range(limit + 1):
            t = k * dt
            done = reached or k == limit
            me.publish(
                PlantState(
                    time=t,
                    object_state=obj,
                    asv_states=asvs,
                    obstacle_positions=scenario.moving_positions(np.array([t]))[:, 0] if scenario.moving_obstacles else np.zeros((0, 2)),
                    done=done,
                ),
                step=k,
            )
            if done:
                break
            # Lockstep: the coordinator may wait out a deadline in every round of the negotiation.
            # Realtime: a tick every period; the first step, which carries every process's
            # one-off start-up costs, is waited for as in lockstep and starts the clock.
            ticking = options.clock == "realtime" and k > 0
            tick += period
            deadline = tick if ticking else time.monotonic() + options.deadline * (admm.max_iterations + 2)
            got, object_command = _gather(commands, k, n, deadline, not ticking)
            if not ticking:
                tick = time.monotonic()
            for i in range(n):
                if i in got:
                    last_tau[i], last_tow[i] = got[i].tau, got[i].tow
                else:
                    log.warning("step %d: no command from agent/%d: applying its last", k, i + 1)
            if object_command is not None:
                last_object = object_command
            elif last_object is None:
                log.error("step %d: no word from the coordinator, and none before", k)
                return 1
            else:
                log.warning("step %d: no object command: applying the last", k)
            oc = last_object
            step = plant.step(obj, asvs, oc.tau, last_tau.copy(), last_tow.copy())
            obj, asvs = step.object_state, step.asv_states
            recorder.step(
                t + dt, step, last_tau.copy(), last_tow.copy(), oc.towline_tension, oc.towline_span, oc.towline_angle,
                oc.formation_offsets, oc.iterations, oc.step_seconds, oc.reused_predictions if object_command is not None else np.zeros(n),
            )
            reached = arrived(w, t + dt, obj)
            if ticking:
                time.sleep(max(0.0, tick - time.monotonic()))
    if options.out:
        out = Path(options.out)
        out.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out / "results.npz", **recorder.results(reached, w.run.damping))
    return 0 if reached else 3


def _gather(commands, step: int, n: int, deadline: float, wait_for_all: bool):
    """The step's AsvCommand payloads by ASV (0-based) and its ObjectCommand, as they come until ``deadline``.

    Lockstep returns as soon as everything has come; realtime waits for the tick.
    """
    got: dict[int, object] = {}
    object_command = None
    while True:
        complete = len(got) == n and object_command is not None
        remaining = deadline - time.monotonic()
        if (complete and wait_for_all) or remaining <= 0:
            return got, object_command
        try:
            message = commands.receive(remaining, where=lambda m: m.header.step == step)
        except ReceiveTimeout:
            return got, object_command
        if isinstance(message.payload, AsvCommand):
            got[message.payload.asv - 1] = message.payload
        else:
            object_command = message.payload
