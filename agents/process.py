"""``cfot agent --id I``: ASV I's MPC and its side of the negotiation, over Zenoh.

A thin shell around ``cfot.agents.controller.AsvController``. On each PlantState it waits
for the coordinator's opening plan, solves and broadcasts its prediction; on each
further plan it answers with the next prediction, until a plan says ``stop`` (final
words: step 3 only), when it sends its command to the plant. Separation from the other
ASVs uses the plans their commands of the previous step came from
(``AsvCommand.states``): an agent listens to the others' commands, not to every
prediction of every round. If the coordinator's word does not come in time, the ASV
keeps to its last agreed plan (shifted).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from cfot.config import Config, ProcessOptions
from cfot.link_record import LinkReport, write_link_record
from cfot.optim.avoidance import forecast
from cfot.optim.exchange import positions_ahead, shifted_word
from cfot.optim.mpc import advanced
from cfot.protocol.errors import Interrupted, ReceiveTimeout
from cfot.protocol.keys import agent_command_selector, sender_name, upstream_selector
from cfot.protocol.messages import AsvCommand, CoordinatorPlan, PlantState
from cfot.protocol.participant import Subscription
from cfot.protocol.session import ConnectionSettings, Participant, participant_session, zenoh_config
from cfot.solver_record import SolverFaults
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

    def latency(self) -> float:
        """How late the others' commands come (s)."""
        return self._commands.latency.estimate()

    def _store(self, message) -> None:
        step = message.header.step
        self._by_key[(message.payload.asv, step)] = message.payload.states[:, :2]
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
    # The first plan of a step: the coordinator sends it at once, and if it is lost the next comes
    # within a round's deadline (the coordinator waits out that much for a quiet agent).
    timeout = 2.0 * options.round_timeout(dt)
    # Once plans of the step come, the coordinator is at work: the others are waited for as long
    # as its negotiation may last (its iteration cap of rounds); the next step's state or plan ends it sooner.
    negotiation = (w.config.admm.max_iterations + 2) * options.round_timeout(dt)
    # The others' commands of the last step reach the plant and this agent at about the same
    # time; one that has not come within this grace is taken as lost (its sender is quiet).
    grace = 0.25 * options.round_timeout(dt)
    name = sender_name("agent", index)
    with (
        StopRequests() as stop,
        participant_session(zenoh_config(connection, name), name) as session,
        Participant(session, options.run, "agent", index, faults=options.fault_plan(), silence=options.silence_after(dt), best_effort=connection.best_effort) as me,
        SolverFaults(me.sender, options.link_log) as record,
    ):
        stop.on_stop(me.interrupt)
        try:
            return _follow(w, asv, options, me, index, (timeout, negotiation), grace, lambda k, iteration: _count_faults(asv, record, index, k, iteration))
        except Interrupted as err:
            log.warning("agent/%d: stopping: %s", index, err)
            return stop.exit_code or 1
        finally:
            write_link_record(me, options.link_log, log)


class _Step:
    """The step in hand: what this agent knows of it, and how far it has gone."""

    def __init__(self, k: int, time: float, x: np.ndarray, positions: np.ndarray, measured: bool) -> None:
        self.k = k
        self.time = time
        self.x = x  # this ASV's state at k: measured, or its own prediction if the plant's state was lost
        self.positions = positions  # [N, 2] where every ASV is (or was last seen)
        self.measured = measured
        self.opened = False  # solved against a word of this step
        self.answered = 0  # the iteration of the last plan solved against
        self.commanded = False


def _follow(w, asv, options: ProcessOptions, me: Participant, index: int, timeouts: tuple[float, float], grace: float, faults) -> int:
    """Every step's side of the negotiation until the plant's last word (0), or until it goes quiet (1).

    The plant's states and the coordinator's plans come in one queue, in the order they
    arrive, so that a lost message never makes the agent wait for the wrong one: a plan
    of a later step ends the step in hand (its final plan or the next state was lost)
    and opens that step, from this ASV's own prediction of its state if the plant's was
    lost; a state of a later step ends the step in hand too. Each loss costs at most
    one round's deadline: until the first plan of a step, the agent waits ``timeouts[0]``
    for it (then keeps to its last agreed plan, as when the coordinator has lost the
    state); once plans come it waits ``timeouts[1]``, the negotiation's bound, for the
    next one, since a plan lost to it costs the coordinator a round's deadline before the
    next comes. If the final plan is lost, the plant's next state ends the step: its
    command is late then, and the vessel's autopilot has followed its last plan.
    ``faults(k, iteration)`` logs and records the controller's solver faults since its last call.
    """
    n, dt = w.geometry.n_asv, w.scenario.dt
    upstream = _Backlog(me.subscribe(upstream_selector(options.run)))
    left: set[str] = set()  # who has been seen leaving (their liveliness tokens gone), and not back: the coordinator gone is not waited for
    me.watch(lambda key, alive: (left.discard if alive else left.add)(key.rpartition("alive/")[2]))
    applied = _Plans(me.subscribe(agent_command_selector(options.run), include_own=False))
    me.declare_alive()  # after subscribing: the plant starts once everyone is alive
    log.info("agent/%d: joined run %s", index, options.run)
    peers = [j for j in range(1, n + 1) if j != index]
    word, commanded = None, -1  # the word of the last command, and its step
    expected = None  # the last plan's step and its expected poses of every ASV
    step: _Step | None = None
    positions = None  # [N, 2] the ASVs where the last state saw them
    links = LinkReport(me, options.link_log, log)
    while True:
        waiting = step is not None and not step.commanded
        try:
            # Lockstep: each wait counts from when its message is due, the link's latency on (cfot.protocol.latency).
            lag = 2.0 * max(upstream.latency.estimate(), applied.latency()) if options.clock == "lockstep" else 0.0
            wait = (timeouts[1] + (w.config.admm.max_iterations + 2) * lag if step.opened else timeouts[0] + lag) if waiting else options.startup + options.deadline
            if waiting and not step.opened and step.k == 0 and options.clock == "realtime":
                # Realtime's first step is waited for as in lockstep (it starts the plant's clock): the coordinator's
                # first plan may come a few ticks late (its one-off costs; its state lost and said again).
                wait = max(wait, options.deadline)
            if waiting and "coordinator" in left:
                wait = 0.0  # no plan will come: keep to the last one at once
            message = upstream.receive(wait)
        except ReceiveTimeout as err:
            if not waiting:
                log.error("agent/%d: the plant went quiet: %s", index, err)
                return 1
            what = "no word from the coordinator at step %d" if not step.opened else "the coordinator went quiet in step %d"
            log.warning("agent/%d: " + what + ": keeping to the last plan", index, step.k)
            word = _keep_to_plan(me, asv, word, step, index, commanded)
            faults(step.k, step.answered)
            commanded, step.commanded = step.k, True
            continue
        k = message.header.step
        if step is not None and k < step.k:
            continue  # of a step gone by (late)
        payload = message.payload
        if isinstance(payload, PlantState):
            me.set_time(payload.time)
            if payload.done:
                log.info("agent/%d: the plant's last word at step %d: done", index, k)
                if me.silence is not None:
                    me.silence.end()
                return 0
            links.step(k, payload.time)
            positions = payload.asv_states[:, :2].copy()
            if step is not None and k == step.k:
                continue  # the plan of this step came first (the state was late): already opened
        elif step is None or k > step.k:
            # The plant's state and the coordinator's plan race here: the state may be on its way still.
            state = upstream.state_of(k, grace)
            if state is not None:
                upstream.push_front(message)
                message, payload = state, state.payload
                me.set_time(payload.time)
                positions = payload.asv_states[:, :2].copy()
                if payload.done:
                    log.info("agent/%d: the plant's last word at step %d: done", index, k)
                    if me.silence is not None:
                        me.silence.end()
                    return 0
            elif asv.prediction is None:
                continue  # a plan before any state: nothing to start the step from
        if step is None or k > step.k:
            if step is not None and not step.commanded:  # its end was lost: the plant has gone on
                log.warning("agent/%d: step %d ended before its final plan came: keeping to the last plan", index, step.k)
                word = _keep_to_plan(me, asv, word, step, index, commanded)
                faults(step.k, step.answered)
                commanded = step.k
            if isinstance(payload, PlantState):
                step = _Step(k, payload.time, payload.asv_states[index - 1], positions, True)
            else:
                log.warning("agent/%d: no state for step %d: starting it from its own prediction", index, k)
                x = asv.prediction.states[min(k - commanded, asv.horizon)]
                step = _Step(k, k * dt, x, positions if positions is not None else np.zeros((n, 2)), False)
                me.set_time(step.time)
            if k == 0:
                log.info("agent/%d: first step", index)
            _prepare(w, asv, applied, step, peers, grace, index, expected)
            faults(k, 0)
            if isinstance(payload, PlantState):
                continue
        # A plan of the step in hand.
        if step.commanded or message.header.iteration < step.answered:
            continue  # the step is over for this agent, or the plan is one answered already
        word = words_of(payload)[index - 1]
        expected = (k, np.array(payload.expected))  # where the coordinator expects every ASV: for a lost command of another
        iteration = message.header.iteration
        if not step.opened:
            reply = asv.open(word)
            step.opened = True
            if payload.stop:  # the earlier plans of the step were lost: these words are final
                log.warning("agent/%d: the first plan of step %d to come is final: applying the plan solved against it", index, k)
        elif payload.stop:
            if iteration > step.answered:  # new final words: step 3 only
                asv.conclude(word)
        else:
            reply = asv.respond(word)
        faults(k, iteration)
        if payload.stop:
            _command(me, asv, word, k, index, iteration, send=step.measured)
            faults(k, iteration)  # the velocity filter's
            commanded, step.commanded = k, True
            # The others' commands come now, while the plant integrates: read them before its state.
            applied.wait_for(peers, k, grace + (applied.latency() if options.clock == "lockstep" else 0.0))
            continue
        step.answered = iteration
        me.publish(prediction_payload(index, reply), step=k, iteration=iteration + 1)


def _upstream(message) -> bool:
    """The messages an agent acts on, of those on ``upstream_selector``."""
    return isinstance(message.payload, (PlantState, CoordinatorPlan))


class _Backlog:
    """The upstream messages in the order they came, skipping the steps a late reader has
    fallen behind on (after a freeze, or a slow step): of what is queued, only the newest
    state's step and later are read."""

    def __init__(self, subscription) -> None:
        self._subscription = subscription
        self._unread: list = []

    def receive(self, timeout: float):
        if not self._unread:
            first = self._subscription.receive(timeout, where=_upstream)
            queued = [first] + [m for m in self._subscription.drain() if _upstream(m)]
            newest = max((m.header.step for m in queued if isinstance(m.payload, PlantState)), default=-1)
            self._unread = [m for m in queued if m.header.step >= newest or (isinstance(m.payload, PlantState) and m.payload.done)]
        return self._unread.pop(0)

    @property
    def latency(self):
        """How late the upstream messages come (``LinkLatency``)."""
        return self._subscription.latency

    def push_front(self, message) -> None:
        """Read ``message`` next."""
        self._unread.insert(0, message)

    def state_of(self, step: int, timeout: float):
        """The PlantState of ``step`` if it comes within ``timeout`` s (the others kept for reading), or None."""
        for i, m in enumerate(self._unread):
            if isinstance(m.payload, PlantState) and m.header.step == step:
                return self._unread.pop(i)
        deadline = time.monotonic() + timeout
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                m = self._subscription.receive(remaining, where=_upstream)
            except ReceiveTimeout:
                return None
            if isinstance(m.payload, PlantState) and m.header.step == step:
                return m
            self._unread.append(m)
        return None


def _prepare(w, asv, applied: "_Plans", step: _Step, peers: list[int], grace: float, index: int, expected: tuple[int, np.ndarray] | None = None) -> None:
    """Everything that needs no word, while the coordinator computes its opening plan.

    The others are kept clear of along their applied plans of the last step (their commands);
    one whose command was lost, along where the coordinator's last plan expected it
    (``expected``: that plan's step and its expected poses of every ASV [N, H, 3]), advanced
    to now: a moving vessel taken as standing where it was seen would be a wall across this
    one's path within the horizon (it brakes and swerves for it, then not, step after step,
    measured: two hulls touched under --drop 0.2). Only without any plan, where it is.
    """
    H, k = asv.horizon, step.k
    plans_before = applied.wait_for(peers, k - 1, grace) if k > 0 else {}
    others = []
    for j in peers:
        p = plans_before.get(j)
        if p is not None:
            others.append(positions_ahead(p))
        elif expected is not None and k - expected[0] < H:
            log.warning("agent/%d: no command from agent/%d for step %d: keeping clear of where the coordinator expects it", index, j, k - 1)
            others.append(advanced(expected[1][j - 1, :, :2], k - expected[0]))
        else:
            if k > 0:
                log.warning("agent/%d: no command from agent/%d for step %d: keeping clear of where it is", index, j, k - 1)
            others.append(np.repeat(step.positions[j - 1 : j], H, 0))
    asv.prepare(step.x, others, forecast(w.encounters, w.moving_obstacles, step.time, w.scenario.dt, H), measured=step.measured)


def _count_faults(asv, record: SolverFaults, index: int, k: int, iteration: int) -> None:
    """Log and record each solver fault of the controller (it fell back to its shifted previous plan)."""
    for fault in asv.take_faults():
        record.add(k, iteration, fault)
        log.warning("agent/%d: step %d: %s: fell back to the shifted previous plan (%d so far)", index, k, fault, asv.solver_faults)


def _command(me: Participant, asv, word, step: int, index: int, iteration: int = 0, elapsed: int = 0, send: bool = True) -> None:
    """Send the command of the agreed plan for ``word`` (``elapsed`` steps on: see ``AsvController.command``).

    Not ``send``: the plan is taken as applied but not sent, and the vessel's own autopilot, which
    knows where the vessel is, keeps its place in the formation (``cfot.plant.autopilot``). So when
    the command would be open loop: computed from this ASV's own prediction of its state (the
    plant's state lost; if its last command was lost too the vessel is elsewhere, and measured, a
    command for where it is not was full astern for a vessel in fact behind), or an old plan's
    input replayed without a word of this step (the coordinator silent for steps on end: the replay
    drifted and swung +-6 N step by step, measured).
    """
    tau, tow = asv.command(word, elapsed, applied=send)
    if not send:
        log.warning("agent/%d: step %d: no command sent: the vessel's autopilot keeps its place in the formation", index, step)
        return
    plan = asv.prediction
    me.publish(AsvCommand(asv=index, tau=tau, tow=tow, states=plan.states, inputs=plan.inputs), step=step, iteration=iteration)


def _keep_to_plan(me: Participant, asv, word, step: _Step, index: int, commanded: int):
    """No agreement in ``step``: keep to the last agreed plan; the word kept to.

    If this step was opened, its latest word and prediction (solved from the measured state)
    are the plan, and its command is sent; if not, the plan and word of the last command,
    advanced by the steps since, are kept to by the vessel's autopilot (nothing is sent).
    """
    if step.opened:
        _command(me, asv, word, step.k, index, send=step.measured)
        return word
    if word is None:  # never heard from the coordinator: stay put
        H = asv.horizon
        at_rest = np.concatenate([step.x[:3], np.zeros(3)])
        states, inputs = np.repeat(at_rest[None], H + 1, 0), np.zeros((H, 3))
        me.publish(AsvCommand(asv=index, tau=np.zeros(3), tow=np.zeros(3), states=states, inputs=inputs), step=step.k)
        return None
    elapsed = step.k - commanded
    word = shifted_word(word, elapsed)
    _command(me, asv, word, step.k, index, elapsed=elapsed, send=False)  # no word of this step: open loop
    return word
