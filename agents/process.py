"""``cfot agent --id I``: ASV I's MPC and its side of the negotiation, over Zenoh.

A thin shell around ``cfot.agents.controller.AsvController``. On each PlantState it waits
for the coordinator's opening plan, solves and broadcasts its prediction; on each
further plan it answers with the next prediction, until a plan says ``stop`` (final
words: step 3 only), when it sends its command to the plant. Separation from the other
ASVs uses the plans their commands of the previous step came from
(``AsvCommand.positions``): an agent listens to the others' commands, not to every
prediction of every round. If the coordinator's word does not come in time, the ASV
keeps to its last agreed plan (shifted).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from cfot.config import Config, ProcessOptions
from cfot.link_record import write_link_record
from cfot.optim.avoidance import forecast
from cfot.optim.exchange import positions_ahead, shifted_word
from cfot.protocol.errors import Interrupted, ReceiveTimeout
from cfot.protocol.keys import agent_command_selector, coordinator_plan_key, plant_state_key, sender_name
from cfot.protocol.messages import AsvCommand
from cfot.protocol.participant import Subscription
from cfot.protocol.session import ConnectionSettings, Participant, open_session, zenoh_config
from cfot.stopping import StopRequests
from cfot.wire import prediction_payload, words_of
from cfot.world import build_agent, build_world

log = logging.getLogger("cfot.agent")


class _Plans:
    """The other agents' applied plans (positions at k..k+H), by (agent, step k), kept for two steps.

    Read from their commands in this agent's own thread (a queue, not a callback).
    """

    def __init__(self, commands: Subscription) -> None:
        self._commands = commands
        self._by_key: dict[tuple[int, int], np.ndarray] = {}

    def _store(self, message) -> None:
        step = message.header.step
        self._by_key[(message.payload.asv, step)] = message.payload.positions
        for key in [key for key in self._by_key if key[1] < step - 1]:
            del self._by_key[key]

    def wait_for(self, asvs: list[int], step: int, timeout: float) -> dict[int, np.ndarray]:
        """The plans of ``asvs`` at ``step`` that come within ``timeout`` s (or have come).

        The plant starts a step once it has every command, but a command may reach
        this agent a little after the plant's next state does.
        """
        deadline = time.monotonic() + timeout
        for message in self._commands.drain():
            self._store(message)
        while True:
            got = {i: self._by_key[(i, step)] for i in asvs if (i, step) in self._by_key}
            remaining = deadline - time.monotonic()
            if len(got) == len(asvs) or remaining <= 0:
                return got
            try:
                self._store(self._commands.receive(remaining))
            except ReceiveTimeout:
                pass


def main(config: Config, options: ProcessOptions, connection: ConnectionSettings, index: int) -> int:
    """ASV ``index`` (1-based) of ``config`` until the plant's last word; 0 then."""
    scenario = config.scenario
    w = build_world(config)
    n = w.geometry.n_asv
    if not 1 <= index <= n:
        raise ValueError(f"--id must be 1..{n}, got {index}")
    asv = build_agent(w, index - 1)
    dt = scenario.dt
    # The coordinator may wait out a round's deadline for a quiet agent before it answers.
    timeout = 2.0 * options.round_timeout(dt)
    # The others' commands of the last step reach the plant and this agent at about the same
    # time; one that has not come within this grace is taken as lost (its sender is quiet).
    grace = 0.25 * options.round_timeout(dt)
    with StopRequests() as stop, open_session(zenoh_config(connection, sender_name("agent", index))) as session, Participant(session, options.run, "agent", index, faults=options.fault_plan()) as me:
        stop.on_stop(me.interrupt)
        try:
            return _follow(w, asv, options, me, index, timeout, grace)
        except Interrupted as err:
            log.warning("agent/%d: stopping: %s", index, err)
            return stop.exit_code or 1
        finally:
            write_link_record(me, options.link_log, log)


def _follow(w, asv, options: ProcessOptions, me: Participant, index: int, timeout: float, grace: float) -> int:
    """Every step's side of the negotiation until the plant's last word (0), or until it goes quiet (1)."""
    n, H, dt = w.geometry.n_asv, asv.horizon, w.scenario.dt
    states = me.subscribe(plant_state_key(options.run))
    plans = me.subscribe(coordinator_plan_key(options.run))
    applied = _Plans(me.subscribe(agent_command_selector(options.run), include_own=False))
    me.declare_alive()  # after subscribing: the plant starts once everyone is alive
    log.info("agent/%d: joined run %s", index, options.run)
    word, commanded = None, -1  # the word of the last command, and its step
    while True:
        try:
            message = states.receive_latest(options.startup + options.deadline)
        except ReceiveTimeout as err:
            log.error("agent/%d: the plant went quiet: %s", index, err)
            return 1
        state = message.payload
        me.set_time(state.time)
        if state.done:
            log.info("agent/%d: the plant's last word at step %d: done", index, message.header.step)
            return 0
        k = message.header.step
        if k == 0:
            log.info("agent/%d: first step", index)
        x = state.asv_states[index - 1]
        # Everything that needs no word first, while the coordinator computes its opening plan.
        peers = [j for j in range(1, n + 1) if j != index]
        plans_before = applied.wait_for(peers, k - 1, grace) if k > 0 else {}
        others = []
        for j in peers:
            p = plans_before.get(j)
            if p is None and k > 0:
                log.warning("agent/%d: no command from agent/%d for step %d: keeping clear of where it is", index, j, k - 1)
            others.append(positions_ahead(p) if p is not None else np.repeat(state.asv_states[j - 1 : j, :2], H, 0))
        asv.prepare(x, others, forecast(w.encounters, w.moving_obstacles, state.time, dt, H))
        try:
            plan = plans.receive(timeout, where=lambda m: m.header.step == k)
        except ReceiveTimeout:
            log.warning("agent/%d: no word from the coordinator at step %d: keeping to the last plan", index, k)
            elapsed = k - commanded
            word = shifted_word(word, elapsed) if word is not None else None
            _keep_to_plan(me, asv, word, k, index, x, elapsed)
            commanded = k
            continue
        word = words_of(plan.payload)[index - 1]
        reply = asv.open(word)
        if plan.payload.stop:  # the earlier plans of the step were lost: these words are final
            log.warning("agent/%d: the first plan of step %d to come is final: applying the plan solved against it", index, k)
            _command(me, asv, word, k, index, plan.header.iteration)
            commanded = k
            applied.wait_for(peers, k, grace)
            continue
        answered = 0  # the iteration of the last plan solved against
        me.publish(prediction_payload(index, reply), step=k, iteration=1)
        while True:
            try:
                plan = plans.receive(timeout, where=lambda m: m.header.step == k)
            except ReceiveTimeout:
                log.warning("agent/%d: the coordinator went quiet in step %d: applying the last plan", index, k)
                _keep_to_plan(me, asv, word, k, index, x, 0)
                commanded = k
                break
            word = words_of(plan.payload)[index - 1]
            if plan.payload.stop:
                if plan.header.iteration > answered:  # new final words: step 3 only
                    asv.conclude(word)
                _command(me, asv, word, k, index, plan.header.iteration)
                commanded = k
                # The others' commands come now, while the plant integrates: read them before its state.
                applied.wait_for(peers, k, grace)
                break
            reply = asv.respond(word)
            answered = plan.header.iteration
            me.publish(prediction_payload(index, reply), step=k, iteration=plan.header.iteration + 1)


def _command(me: Participant, asv, word, step: int, index: int, iteration: int = 0, elapsed: int = 0) -> None:
    """Send the command of the agreed plan for ``word`` (``elapsed`` steps on: see ``AsvController.command``)."""
    tau, tow = asv.command(word, elapsed)
    me.publish(AsvCommand(asv=index, tau=tau, tow=tow, positions=asv.prediction.states[:, :2]), step=step, iteration=iteration)


def _keep_to_plan(me: Participant, asv, word, step: int, index: int, state: np.ndarray, elapsed: int) -> None:
    """No agreement this step: apply the input the last agreed plan has for now, ``elapsed`` steps on."""
    if word is None:  # never heard from the coordinator: stay put
        positions = np.repeat(state[None, :2], asv.horizon + 1, 0)
        me.publish(AsvCommand(asv=index, tau=np.zeros(3), tow=np.zeros(3), positions=positions), step=step)
        return
    _command(me, asv, word, step, index, elapsed=elapsed)
