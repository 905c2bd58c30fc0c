"""``cfot agent --id I``: ASV I's MPC and its side of the negotiation, over Zenoh.

A thin shell around ``agents.controller.AsvController``. On each PlantState it waits
for the coordinator's opening plan, solves and broadcasts its prediction; on each
further plan it answers with the next prediction, until a plan says ``stop``, when
it sends its command to the plant. Separation from the other ASVs uses their
predictions of the iteration that ended the previous step. If the coordinator's word
does not come in time, the ASV keeps to its last agreed plan (shifted).
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from agents.controller import AsvSettings
from agents.setup import build_agent
from cfot.optim.admm import AdmmSettings
from cfot.optim.avoidance import forecast
from cfot.optim.exchange import prediction_payload, words_of
from cfot.settings import ProcessOptions, RunSettings, settings, world
from plant.reference import ReferenceSettings
from plant.scenario import load_scenario
from protocol.errors import ReceiveTimeout
from protocol.keys import coordinator_plan_key, plant_state_key, prediction_selector
from protocol.messages import AsvCommand
from protocol.session import ConnectionSettings, Participant, open_session, zenoh_config

log = logging.getLogger("cfot.agent")


class _Broadcasts:
    """The other agents' predictions, by (agent, step, iteration), kept for two steps."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._by_key: dict[tuple[int, int, int], np.ndarray] = {}

    def store(self, message) -> None:
        h = message.header
        with self._lock:
            self._by_key[(message.payload.asv, h.step, h.iteration)] = np.array(message.payload.states[:, :2])
            for key in [key for key in self._by_key if key[1] < h.step - 1]:
                del self._by_key[key]

    def get(self, asv: int, step: int, iteration: int) -> np.ndarray | None:
        with self._lock:
            return self._by_key.get((asv, step, iteration))


def main(options: ProcessOptions, connection: ConnectionSettings, index: int) -> int:
    scenario = load_scenario(options.scenario)
    w = world(scenario, settings(scenario, "run", RunSettings()), settings(scenario, "reference", ReferenceSettings()))
    n = w.geometry.n_asv
    if not 1 <= index <= n:
        raise ValueError(f"--id must be 1..{n}, got {index}")
    asv = build_agent(w, index - 1, settings(scenario, "asv", AsvSettings()), settings(scenario, "admm", AdmmSettings()))
    H, dt = asv.horizon, scenario.dt
    # The coordinator may wait out a round's deadline for a quiet agent before it answers.
    timeout = 2.0 * options.round_timeout(dt)
    with open_session(zenoh_config(connection)) as session, Participant(session, options.run, "agent", index) as me:
        states = me.subscribe(plant_state_key(options.run))
        plans = me.subscribe(coordinator_plan_key(options.run))
        broadcasts = _Broadcasts()
        me.subscribe(prediction_selector(options.run), callback=broadcasts.store)
        me.declare_alive()  # after subscribing: the plant starts once everyone is alive
        final: dict[int, int] = {}
        word = None
        while True:
            try:
                message = states.receive_latest(options.startup + options.deadline)
            except ReceiveTimeout as err:
                log.error("agent/%d: the plant went quiet: %s", index, err)
                return 1
            state = message.payload
            if state.done:
                return 0
            k = message.header.step
            x = state.asv_states[index - 1]
            try:
                plan = plans.receive(timeout, where=lambda m: m.header.step == k)
            except ReceiveTimeout:
                log.warning("agent/%d: no word from the coordinator at step %d: keeping to the last plan", index, k)
                _keep_to_plan(me, asv, word, k, index)
                continue
            others = []
            for j in range(1, n + 1):
                if j == index:
                    continue
                p = broadcasts.get(j, k - 1, final.get(k - 1, -1))
                others.append(np.vstack([p[2:], p[-1:]]) if p is not None else np.repeat(state.asv_states[j - 1 : j, :2], H, 0))
            fc = forecast(w.encounters, w.moving_obstacles, state.time, dt, H)
            word = words_of(plan.payload)[index - 1]
            reply = asv.begin(x, word, others, fc)
            me.publish(prediction_payload(index, reply), step=k, iteration=1)
            while True:
                try:
                    plan = plans.receive(timeout, where=lambda m: m.header.step == k)
                except ReceiveTimeout:
                    log.warning("agent/%d: the coordinator went quiet in step %d: applying the last plan", index, k)
                    _keep_to_plan(me, asv, word, k, index)
                    break
                word = words_of(plan.payload)[index - 1]
                if plan.payload.stop:
                    tau, tow = asv.command(word)
                    me.publish(AsvCommand(asv=index, tau=tau, tow=tow), step=k, iteration=plan.header.iteration)
                    final[k] = plan.header.iteration
                    break
                reply = asv.respond(word)
                me.publish(prediction_payload(index, reply), step=k, iteration=plan.header.iteration + 1)


def _keep_to_plan(me: Participant, asv, word, step: int, index: int) -> None:
    """No agreement this step: apply the next input of the last agreed plan."""
    if word is None:
        me.publish(AsvCommand(asv=index, tau=np.zeros(3), tow=np.zeros(3)), step=step)
        return
    tau, tow = asv.command(word)
    me.publish(AsvCommand(asv=index, tau=tau, tow=tow), step=step)
