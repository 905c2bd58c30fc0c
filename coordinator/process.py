"""``cfot coordinator``: the object's MPC, the allocation and the negotiation, over Zenoh.

A thin shell around ``cfot.coordinator.negotiation.Coordinator``: on each PlantState it
opens the step (CoordinatorPlan, iteration 0), gathers the agents' AsvPredictions of
each iteration, and answers with the next CoordinatorPlan, until the stopping rule or
the cap makes a plan final (``stop``) and it sends the ObjectCommand to the plant. A
prediction that does not come within the round's deadline is replaced by the agent's
last broadcast prediction (shifted by the steps elapsed), and counted. With the
realtime clock the negotiation also ends when half the plant's tick is spent.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from cfot.config import Config, ProcessOptions
from cfot.link_record import LinkReport, write_link_record
from cfot.optim.admm import Residuals
from cfot.optim.exchange import AsvReply, stand_in
from cfot.optim.mpc import Plan
from cfot.protocol.errors import Interrupted, ReceiveTimeout
from cfot.protocol.keys import plant_state_key, prediction_selector
from cfot.protocol.messages import ObjectCommand
from cfot.protocol.session import ConnectionSettings, Participant, participant_session, zenoh_config
from cfot.record import residual_history
from cfot.solver_record import SolverFaults
from cfot.stopping import StopRequests
from cfot.wire import plan_payload, reply_of
from cfot.world import build_coordinator, build_world

log = logging.getLogger("cfot.coordinator")


def main(config: Config, options: ProcessOptions, connection: ConnectionSettings) -> int:
    """The coordinator of ``config`` until the plant's last word; 0 then."""
    scenario = config.scenario
    w = build_world(config)
    coordinator = build_coordinator(w)
    timeout = options.round_timeout(scenario.dt)
    # Realtime: the negotiation must end well inside the plant's tick.
    budget = 0.5 * scenario.dt / options.time_scale if options.clock == "realtime" else None
    with (
        StopRequests() as stop,
        participant_session(zenoh_config(connection, "coordinator"), "coordinator") as session,
        Participant(session, options.run, "coordinator", faults=options.fault_plan(), silence=options.silence_after(scenario.dt), best_effort=connection.best_effort) as me,
        SolverFaults(me.sender, options.link_log) as record,
    ):
        stop.on_stop(me.interrupt)
        try:
            return _negotiate(coordinator, w, options, me, timeout, budget, record)
        except Interrupted as err:
            log.warning("stopping: %s", err)
            return stop.exit_code or 1
        finally:
            write_link_record(me, options.link_log, log)


def _negotiate(coordinator, w, options: ProcessOptions, me: Participant, timeout: float, budget: float | None, record: SolverFaults) -> int:
    """Every step's negotiation until the plant's last word (0), or until it goes quiet (1); each solver fault
    logged and recorded (``record``)."""
    n = w.geometry.n_asv
    left: set[int] = set()  # the agents seen leaving (their liveliness tokens gone) and not back: not waited for

    def changed(key: str, alive: bool) -> None:
        name = key.rpartition("alive/")[2]  # logged by the silence watch, with the times
        if name.startswith("agent/"):
            (left.discard if alive else left.add)(int(name.split("/")[1]) - 1)

    me.watch(changed)
    states = me.subscribe(plant_state_key(options.run))
    predictions = me.subscribe(prediction_selector(options.run))
    me.declare_alive()  # after subscribing: the plant starts once everyone is alive
    last: list[tuple[int, AsvReply] | None] = [None] * n
    links = LinkReport(me, options.link_log, log)
    negotiated = -1  # the last step negotiated: a state said again (its first saying was lost to a peer), or late, is not
    while True:
        try:
            message = states.receive_latest(options.startup + options.deadline)
        except ReceiveTimeout as err:
            log.error("the plant went quiet: %s", err)
            return 1
        state = message.payload
        if state.done:
            me.set_time(state.time)
            log.info("the plant's last word at step %d: done", message.header.step)
            if me.silence is not None:
                me.silence.end()
            return 0
        k = message.header.step
        if k <= negotiated:
            continue
        negotiated = k
        me.set_time(state.time)
        links.step(k, state.time)
        started = time.perf_counter()
        words = coordinator.begin(state.time, state.object_state, state.asv_states)
        me.publish(plan_payload(words, False), step=k, iteration=0, computing_next=True)
        _faults(coordinator, record, k, 0)
        coordinator.prepare()  # the object QP, while the agents solve against the opening words
        reused = np.zeros(n)
        s = 1
        while True:
            if budget is not None and time.perf_counter() - started > budget and s > 1:
                # Realtime: the tick will not wait. The latest plan, answered already, is final.
                me.publish(plan_payload(words, True), step=k, iteration=s - 1)
                break
            # Lockstep: the deadline counts from when the predictions are due, a round trip of the link's latency on.
            # (Estimated from every link into the coordinator: the plant's state of step 0 tells it before any prediction.)
            lag = 2.0 * max(states.latency.estimate(), predictions.latency.estimate()) if options.clock == "lockstep" else 0.0
            got = _gather(predictions, k, s, set(range(n)) - left, timeout + lag)
            replies = []
            for i in range(n):
                if i in got:
                    reply = reply_of(got[i], first=(s == 1))
                    last[i] = (k, reply)
                else:
                    reused[i] += 1
                    reply = stand_in(last[i][1], k - last[i][0]) if last[i] else _from_word(words[i], state.asv_states[i])
                    log.warning("step %d iteration %d: no prediction from agent/%d, reusing its last", k, s, i + 1)
                replies.append(reply)
            words, final = coordinator.iterate(replies)
            _faults(coordinator, record, k, s)
            if final:  # z^s: the agents do step 3 only and apply their plan
                me.publish(plan_payload(words, True), step=k, iteration=s)
                break
            me.publish(plan_payload(words, False), step=k, iteration=s)
            s += 1
        record = coordinator.finish()
        primal, dual, primal_tol, dual_tol = residual_history(record.residuals)
        if k == 0:
            log.info("first step negotiated: %d ADMM iterations", record.iterations)
        me.publish(
            ObjectCommand(
                tau=record.object_force,
                forces=record.forces,
                towline_tension=record.tension,
                towline_span=record.span,
                towline_angle=record.angle,
                formation_offsets=record.offsets_next,
                iterations=record.iterations,
                step_seconds=time.perf_counter() - started,
                reused_predictions=reused,
                primal_residuals=primal,
                dual_residuals=dual,
                primal_tolerances=primal_tol,
                dual_tolerances=dual_tol,
            ),
            step=k,
            iteration=record.iterations,
        )


def _faults(coordinator, record: SolverFaults, k: int, s: int) -> None:
    """Log and record the coordinator's solver faults since the last call (each fell back to the last plan)."""
    for fault in coordinator.take_faults():
        record.add(k, s, fault)
        log.warning("step %d iteration %d: %s: fell back to the last plan (%d so far)", k, s, fault, coordinator.solver_faults)


def _gather(subscription, step: int, iteration: int, present: set[int], timeout: float) -> dict:
    """The AsvPrediction payloads of (step, iteration) from each agent that sends one in time;
    the agents ``present`` (0-based) are waited for, not one that has left."""
    got: dict[int, object] = {}
    deadline = time.monotonic() + timeout
    while not present <= got.keys():
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        try:
            message = subscription.receive(remaining, where=lambda m: m.header.step == step and m.header.iteration == iteration)
        except ReceiveTimeout:
            break
        got[message.payload.asv - 1] = message.payload
    return got


def _from_word(word, state: np.ndarray) -> AsvReply:
    """A stand-in for an agent never heard from: at the coordinator's expected poses."""
    H = word.expected.shape[0]
    states = np.vstack([state, np.column_stack([word.expected, np.zeros((H, 3))])])
    return AsvReply(Plan(states=states, inputs=np.zeros((H, 3)), slack=np.zeros(0)), np.zeros((H, 3)), Residuals(0.0, 0.0, 0.0, 0.0), stand_in=True)
