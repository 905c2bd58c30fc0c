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
PlantState with ``done`` and writes results.npz into ``--out``. Until then it appends
every step to ``--out``/results.journal, flushed, so that even if it is killed the
steps recorded are on disk (``cfot run`` builds results.npz from them). Stopped before the end
(SIGINT, SIGTERM, SIGHUP, its launcher gone, a participant that never joined or a
coordinator never heard from) it does the same with what it has: the last state with
``done``, so that the others stop too, and the steps recorded so far, marked
incomplete (``complete`` false, ``stop_reason``).
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from cfot.config import Config, ProcessOptions
from cfot.link_record import LinkReport, write_link_record
from cfot.protocol.codec import message_key
from cfot.protocol.errors import Interrupted, ReceiveTimeout, Reject
from cfot.protocol.keys import command_selector, coordinator_plan_key, sender_name
from cfot.protocol.messages import AsvCommand, ObjectCommand, PlantState
from cfot.plant.autopilot import Autopilot
from cfot.plant.simulator import saturated_thrust
from cfot.plant.vessel import ASV_LIMITS
from cfot.protocol.session import ConnectionSettings, Participant, participant_session, zenoh_config
from cfot.record import JOURNAL, PROGRESS_PREFIX, Recorder
from cfot.stopping import StopRequests
from cfot.world import arrived, build_plant, build_world, initial_states, rest_offsets, step_limit

log = logging.getLogger("cfot.plant")

LOG_EVERY = 50  # steps between two INFO lines of progress
HOLD = 0.3  # s the plant pauses at a process fault's time (--hold), several of the launcher's looks at it


class _Stop(Exception):
    """The run cannot go on: the reason, and the exit code."""

    def __init__(self, reason: str, code: int) -> None:
        super().__init__(reason)
        self.code = code


def main(config: Config, options: ProcessOptions, connection: ConnectionSettings) -> int:
    """The plant of ``config`` until the run's end; 0 if the object reached the goal, 3 if not.

    Stopped early (a signal, its launcher gone, a participant that never joined or went
    quiet), it still writes what it recorded, marked incomplete, and exits non-zero.
    """
    w = build_world(config)
    offsets = rest_offsets(w)
    obj, asvs = initial_states(w, offsets)
    out = Path(options.out) if options.out else None
    journal = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        journal = open(out / JOURNAL, "wb")  # every step, flushed: a crash loses at most the step in progress
    recorder = Recorder(w, obj, asvs, offsets, journal)
    reached, reason, code, held = False, "", 0, ""
    # A close of the session that times out after the run (seen on lossy UDP links) is logged by
    # participant_session: the results are written all the same.
    with StopRequests() as stop, participant_session(zenoh_config(connection, "plant"), "plant") as session, Participant(session, options.run, "plant", faults=options.fault_plan(), silence=options.silence_after(w.scenario.dt), best_effort=connection.best_effort) as me:
        stop.on_stop(me.interrupt)
        try:
            reached, held = _run(w, options, me, recorder, obj, asvs)
            code = 0 if reached else 3
        except Interrupted as err:
            reason, code = str(err), stop.exit_code or 1
            log.warning("stopping at step %d: %s", recorder.steps, reason)
            _last_word(me, w, recorder, options)
        except _Stop as err:
            reason, code = str(err), err.code
            log.error("stopping at step %d: %s", recorder.steps, reason)
            _last_word(me, w, recorder, options)
        finally:
            write_link_record(me, options.link_log, log)
    if out is not None:
        np.savez_compressed(out / "results.npz", **recorder.results(reached, w.run.damping, reason, gone=held))
        journal.close()
        (out / JOURNAL).unlink()  # results.npz holds all of it now
        log.info("results of %d steps%s written to %s", recorder.steps, "" if not reason else " (incomplete)", out / "results.npz")
    return code


def _last_word(me: Participant, w, recorder: Recorder, options: ProcessOptions) -> None:
    """Tell the others the run is over (a PlantState with ``done``, at the last state recorded)."""
    _announce_done(options)
    t = recorder.t[-1]
    scenario = w.scenario
    try:
        me.publish(
            PlantState(
                time=t,
                object_state=recorder.obj[-1],
                asv_states=recorder.asv[-1],
                obstacle_positions=scenario.moving_positions(np.array([t]))[:, 0] if scenario.moving_obstacles else np.zeros((0, 2)),
                done=True,
            ),
            step=recorder.steps,
        )
    except Exception as err:  # the others stop by their own timeouts
        log.warning("could not tell the others the run is over: %s", err)


def _run(w, options: ProcessOptions, me: Participant, recorder: Recorder, obj: np.ndarray, asvs: np.ndarray) -> tuple[bool, str]:
    """The run's steps until its end; whether the object reached the goal, and why the transport was
    stopped short of it ("" if it was not: see ``_gone``)."""
    scenario, plant, admm = w.scenario, build_plant(w), w.config.admm
    n = w.geometry.n_asv
    dt = scenario.dt
    period = dt / options.time_scale
    # The agents' and the coordinator's commands, in one queue.
    commands = me.subscribe(command_selector(options.run))
    # The steps the coordinator has opened (its plans): a state it has not answered within a deadline is said again.
    opened = _Opened()
    me.subscribe(coordinator_plan_key(options.run), callback=opened.heard)  # the participant keeps it
    presence = me.watch()  # who joins and leaves is logged by the silence watch, with the times
    me.declare_alive()
    everyone = ["coordinator"] + [sender_name("agent", i) for i in range(1, n + 1)]
    try:
        presence.wait_for(everyone, options.startup)
        me.wait_matching(PlantState, options.startup)
    except ReceiveTimeout as err:
        raise _Stop(f"not every participant joined: {err}", 1) from None
    log.info("everyone joined: %s; %s clock, %d steps at most", ", ".join(everyone), options.clock, step_limit(w))
    last_tau = np.zeros((n, 3))
    last_tow = np.zeros((n, 3))
    # Each vessel's own autopilot: while its agent's command does not come, it keeps its place in the
    # formation about the object (cfot.plant.autopilot); before any word of the coordinator, its last plan.
    autopilots = [Autopilot(w.asv_model) for _ in range(n)]
    silent = np.zeros(n, dtype=int)  # steps since each ASV's last command
    object_silent = 0  # steps since the coordinator's last command
    last_object = None
    reached = False
    limit = step_limit(w)
    tick = time.monotonic()
    tick_lateness: list[float] = []  # realtime: by how much each tick was passed late (s, 0 if on time)
    slipped = 0.0  # realtime: s of wall time the clock gave up, ticks passed more than a tick late
    expected = sorted(options.expect, key=lambda e: e[1])  # restarted participants to wait for, and when
    holds = sorted(options.hold)
    links = LinkReport(me, options.link_log, log)
    for k in range(limit + 1):
        t = k * dt
        me.set_time(t)
        links.step(k, t)
        if holds and holds[0] <= t + 1e-9 and options.clock == "lockstep":
            while holds and holds[0] <= t + 1e-9:
                holds.pop(0)
            time.sleep(HOLD)  # the launcher reads the last progress line and carries out the fault now
        while expected and expected[0][1] <= t + 1e-9 and options.clock == "lockstep":
            name, _ = expected.pop(0)
            log.info("step %d: waiting for %s to be back", k, name)
            try:
                presence.wait_for([name], options.startup)
            except ReceiveTimeout as err:
                log.warning("step %d: %s; going on without it", k, err)
        held = _gone(silent, object_silent if last_object is not None else 0, w.config.asv.horizon, presence.alive(), t, dt)
        done = reached or k == limit or bool(held)
        if held:
            log.warning("step %d: %s", k, held)
        if done:
            _announce_done(options, [name for name in everyone if name not in presence.alive()])
            if me.silence is not None:
                me.silence.end()
        last_word = PlantState(
            time=t,
            object_state=obj,
            asv_states=asvs,
            obstacle_positions=scenario.moving_positions(np.array([t]))[:, 0] if scenario.moving_obstacles else np.zeros((0, 2)),
            done=done,
        )
        me.publish(last_word, step=k)
        if done:
            _until_everyone_left(presence, everyone, lambda: me.publish(last_word, step=k))
            log.info("done at step %d: %s", k, "the object reached the goal" if reached else held or "the time limit, the goal not reached")
            return reached, held
        # Lockstep: the coordinator may wait out a deadline in every round of the negotiation.
        # Realtime: a tick every period; the first step, which carries every process's
        # one-off start-up costs, is waited for as in lockstep and starts the clock.
        ticking = options.clock == "realtime" and k > 0
        tick += period
        # Lockstep: each wait counts from when its message is due, the links' latency on (cfot.protocol.latency).
        lag = 0.0 if ticking else commands.latency.estimate()
        deadline = tick if ticking else time.monotonic() + (options.deadline + 2.0 * lag) * (admm.max_iterations + 2)
        # A straggler's wait, once the negotiation's end is heard: lockstep, a deadline; realtime's first step, a tick.
        wait = period if options.clock == "realtime" else options.deadline
        straggler = options.deadline if ticking else lambda: wait + commands.latency.estimate()  # learnt as they come
        # Un-ticked, the coordinator's word is waited for: if it has not opened the step a deadline on (realtime's
        # first step: a tick), its state was lost to it or is late, and the state is said again (each step is
        # negotiated once: the others skip a step said twice).
        again = (lambda: period) if options.clock == "realtime" else (lambda: options.deadline + 2.0 * commands.latency.estimate())
        resend = None if ticking else (again, _resender(me, last_word, k, opened))
        got, object_command, late = _gather(commands, k, n, deadline, not ticking, straggler, presence.alive, resend)
        if not ticking:
            tick = time.monotonic()
        for i in range(n):
            if i not in got and i in late and late[i][0] > k - 1 - silent[i]:
                # A command of an earlier step came after its step was integrated: newer than the plan the
                # autopilot follows, so it follows this one, as far along as the steps since.
                j, command = late[i]
                autopilots[i].give(command.states, command.inputs, elapsed=k - j - 1)
                log.info("step %d: agent/%d's command of step %d came late: its autopilot follows its plan", k, i + 1, j)
                silent[i] = k - j - 1
            if i in got:
                last_tau[i], last_tow[i] = got[i].tau, got[i].tow
                autopilots[i].give(got[i].states, got[i].inputs)
                if silent[i] > 1:
                    log.info("step %d: agent/%d heard again after %d steps", k, i + 1, silent[i])
                silent[i] = 0
                continue
            else:
                log.warning("step %d: no command from agent/%d: its autopilot keeps its place in the formation", k, i + 1)
            silent[i] += 1
            # Within the thrust left beside the tow force, as the agent's own commands are.
            formation = object_command if object_command is not None else last_object  # this step's, or the last
            if formation is not None and formation.iterations > 0:  # its place in the formation is known
                accel = (obj[3:] - recorder.obj[-2][3:]) / dt if recorder.steps else None  # the object's, over the last step
                wanted = autopilots[i].keep_formation(asvs[i], obj, formation.formation_offsets[i], accel)
            elif autopilots[i].engaged:  # before the coordinator's word: the plan of its last command
                wanted = autopilots[i].input(asvs[i])
            else:
                continue  # nothing known to steer by: its last thrust (none at the start)
            tau, _ = saturated_thrust(wanted[None], last_tow[i][None])
            last_tau[i] = tau[0]
        if object_command is not None:
            last_object, object_silent = object_command, 0
            force = last_object.tau
        elif last_object is None:  # lost at the start: the lines hold nothing until the coordinator is heard
            log.warning("step %d: no word from the coordinator, and none before: no towline force on the object", k)
            last_object = _no_tow(w.geometry.n_lines, recorder.offsets[-1], n)
            force = last_object.tau
        else:
            object_silent += 1
            # The ASVs follow their agreed plans, whose tow forces are the allocation's: its force for now, none past it.
            ahead = last_object.forces
            force = ahead[object_silent] if object_silent < ahead.shape[0] else np.zeros(3)
            log.warning("step %d: no object command: the lines give the last allocation's force for now%s", k,
                        "" if object_silent < ahead.shape[0] else " (past its end: none)")
        oc = last_object
        step = plant.step(obj, asvs, force, last_tau.copy(), last_tow.copy())
        obj, asvs = step.object_state, step.asv_states
        fresh = object_command is not None
        recorder.step(
            t + dt, step, last_tau.copy(), last_tow.copy(), oc.towline_tension, oc.towline_span, oc.towline_angle,
            oc.formation_offsets, oc.iterations, oc.step_seconds, oc.reused_predictions if fresh else np.zeros(n),
            residuals=(oc.primal_residuals, oc.dual_residuals, oc.primal_tolerances, oc.dual_tolerances) if fresh else None,
            autopilot=np.array([i not in got for i in range(n)]),
        )
        reused = int(oc.reused_predictions.sum()) if fresh else 0
        _report(options, k, t + dt, w.reference.duration, oc.iterations, oc.step_seconds, reused, recorder)
        reached = arrived(w, t + dt, obj)
        if ticking:
            now = time.monotonic()
            behind = now - tick
            tick_lateness.append(max(behind, 0.0))
            if behind < 0:
                time.sleep(-behind)
            if behind > period:
                # A whole tick behind (the host starved it of CPU): the next ticks would be past
                # before they began, every command of them missed. The clock starts again from
                # now instead, the simulated time slipping behind the wall's by the time lost.
                slipped += behind
                tick = now
                log.warning("step %d: the tick passed %.0f ms late: the clock starts again from now (%.1f s slipped so far)", k, 1e3 * behind, slipped)
            if (k + 1) % LOG_EVERY == 0:
                _log_late(k, tick_lateness, period, slipped)
    return reached, ""


def _gone(silent: np.ndarray, object_silent: int, horizon: int, alive: frozenset[str], t: float, dt: float) -> str:
    """Why the transport must stop now ("" if it need not): a participant gone too long.

    Gone too long: no command from it for a whole plan's horizon (``horizon`` steps), and its
    liveliness token gone (its process or its host is gone, or its session's lease ran out: a
    participant that is only slow keeps its token, and a busy host can make a live agent miss
    ten realtime ticks in a row, measured). By then the last plan it agreed has run out: its
    vessel's autopilot holds station at the plan's end while the others would tow on (an
    agent), or the lines have no allocation left to give (the coordinator). The plant then
    ends the run, ``held``, as where the passage holds: every vessel is told to stop.
    """
    quiet = {f"agent/{i + 1}": int(q) for i, q in enumerate(silent)} | {"coordinator": int(object_silent)}
    gone = [name for name, q in quiet.items() if q >= horizon and name not in alive]
    if not gone:
        return ""
    since = ", ".join(f"{name} since t = {t - quiet[name] * dt:g} s" for name in gone)
    return f"{' and '.join(gone)} gone for a plan's horizon ({since}, its last plan run out): the transport stopped"


def _log_late(k: int, late: list[float], period: float, slipped: float) -> None:
    """Realtime: how late the plant has passed its ticks so far (it gathers commands until the
    tick, then integrates: a few ms late is its own work)."""
    over = sum(1 for b in late if b > 0.25 * period)
    log.info("step %d: ticks passed late by a median %.1f ms, the worst by %.1f ms, %d of %d by more than a quarter tick (a tick is %.0f ms); %.1f s of wall time slipped",
             k + 1, 1e3 * float(np.median(late)), 1e3 * max(late), over, len(late), 1e3 * period, slipped)


DONE_REPEAT = 0.2  # s between two sayings of the last word to participants still there
DONE_PATIENCE = 5.0  # s the last word is said again at most


def _until_everyone_left(presence, everyone: list[str], say) -> None:
    """Say the last word again (``say()``) until every participant has left: on a lossy link it may be lost."""
    for _ in range(int(DONE_PATIENCE / DONE_REPEAT)):
        try:
            presence.wait_for(everyone, DONE_REPEAT, alive=False)
            return
        except ReceiveTimeout:
            say()
    log.warning("%s still there %.0f s after the last word", ", ".join(sorted(set(everyone) & presence.alive())), DONE_PATIENCE)


def _progress_line(line: dict) -> None:
    """One line for the launcher on standard output."""
    try:
        sys.stdout.write(PROGRESS_PREFIX + json.dumps(line) + "\n")
        sys.stdout.flush()
    except OSError:  # the reader (the launcher) is gone: the run goes on, unreported
        sys.stdout = open(os.devnull, "w")


def _announce_done(options: ProcessOptions, left: list[str] = ()) -> None:
    """Tell the launcher, before the others hear it, that the plant ends the run: a
    participant that exits after this has followed the plant's last word; one that exits
    before has ended early (a forged ``done``, a crash that exited 0). ``left``: those whose
    liveliness tokens went before the plant's word (whenever their exits are seen)."""
    if options.progress:
        _progress_line({"done": True, "left": list(left)})


def _report(options: ProcessOptions, k: int, t: float, duration: float, iterations: int, seconds: float, reused: int, recorder: Recorder) -> None:
    """The step's progress: a JSON line on standard output for the launcher's bar, and a log line now and then."""
    if options.progress:
        _progress_line({"step": k, "fraction": min(1.0, t / duration) if duration > 0 else 1.0, "iterations": int(iterations), "step_seconds": float(seconds), "reused": reused, "time": t})
    if k == 0:
        log.info("first step done: %d ADMM iterations, %.1f ms", iterations, 1e3 * seconds)
    elif (k + 1) % LOG_EVERY == 0:
        last = recorder.iterations[-LOG_EVERY:]
        ms = 1e3 * np.array(recorder.seconds[-LOG_EVERY:])
        log.info(
            "step %d (t = %.0f s): ADMM iterations median %.0f, max %d; step median %.1f ms, max %.1f ms over the last %d steps",
            k + 1, t, np.median(last), max(last), np.median(ms), ms.max(), len(last),
        )


def _no_tow(m: int, offsets: np.ndarray, n: int) -> ObjectCommand:
    """The object's command when none has ever come: no force, the formation where it is."""
    zeros = np.zeros(0)
    return ObjectCommand(
        tau=np.zeros(3), forces=np.zeros((1, 3)), towline_tension=np.zeros(m), towline_span=np.zeros(m), towline_angle=np.zeros(m),
        formation_offsets=np.asarray(offsets, float), iterations=0, step_seconds=0.0, reused_predictions=np.zeros(n),
        primal_residuals=zeros, dual_residuals=zeros, primal_tolerances=zeros, dual_tolerances=zeros,
    )


def _within_limits(command: AsvCommand) -> bool:
    """Whether an ASV's command asks only for what its thrusters can give (Table 2, to rounding).

    A command beyond is refused on receipt (``over_limits``, counted by the commands'
    inbox), so that it neither stands for its ASV's command of the step nor displaces the
    real one: no controller of ours sends one. Whatever is applied is saturated by the
    plant all the same (cfot.plant.simulator)."""
    limit = np.asarray(ASV_LIMITS.force_max) * (1 + 1e-9)
    return bool(np.all(np.abs(command.tow) <= limit) and np.all(np.abs(command.tau + command.tow) <= limit))


class _Opened:
    """The newest step of which a CoordinatorPlan has come (-1: none), fed from the plan subscription's callback."""

    def __init__(self) -> None:
        self.step = -1

    def heard(self, message) -> None:
        self.step = max(self.step, message.header.step)


def _resender(me: Participant, state: PlantState, k: int, opened: _Opened):
    """What to do when the coordinator's word of step ``k`` is overdue: say the state again unless it has opened the step."""

    def resend() -> None:
        if opened.step >= k:
            return
        log.warning("step %d: the coordinator has not opened the step: its state is said again", k)
        me.publish(state, step=k)

    return resend


def _gather(commands, step: int, n: int, deadline: float, wait_for_all: bool, straggler=math.inf, alive=None, resend=None):
    """The step's AsvCommand payloads by ASV (0-based), its ObjectCommand, and the AsvCommands of earlier
    steps that came late (by ASV: the newest, with its step), as they come until ``deadline``.

    Lockstep returns as soon as everything has come; realtime waits for the tick. The
    commands that end a negotiation follow the same final plan, within milliseconds of
    each other: once the first of them has come (the ObjectCommand, or an AsvCommand of
    iteration >= 1, sent on a final plan), or every agent's, the others are waited for
    ``straggler`` seconds more at most (one round's deadline; a function: what it says as they come),
    so a lost command costs one round, not the whole negotiation's bound. An AsvCommand of iteration 0 was sent
    without an agreement (its agent lost the coordinator's word) while the negotiation
    may go on: it does not start that wait. ``alive()``, if given, names the participants
    there: one that has left (its process gone) is not waited for. An AsvCommand over the
    vessel's limits is refused as it comes (``over_limits``): its ASV's command is still waited for.
    ``resend``, if given, is ``(interval, say)``: while the ObjectCommand has not come, ``say()`` is called
    every ``interval()`` seconds (the plant's state lost to the coordinator costs a deadline, not the run).
    """
    got: dict[int, object] = {}
    late: dict[int, tuple[int, object]] = {}
    object_command = None
    first: float | None = None  # when the first command that ends the negotiation came
    nudge: float | None = None  # when the state is said again (``resend``)
    if alive is not None and "coordinator" not in alive():
        first = time.monotonic()  # no negotiation without it: an agent's command is a straggler's at most
    while True:
        if alive is None:
            complete = len(got) == n and object_command is not None
        else:
            there = alive()
            complete = all(i in got for i in range(n) if f"agent/{i + 1}" in there) and (object_command is not None or "coordinator" not in there)
        if first is not None:
            deadline = min(deadline, first + (straggler() if callable(straggler) else straggler))
        now = time.monotonic()
        remaining = deadline - now
        if (complete and wait_for_all) or remaining <= 0:
            return got, object_command, late
        if resend is not None and object_command is None:
            if nudge is None:
                nudge = now + resend[0]()
            elif now >= nudge:
                resend[1]()
                nudge = now + resend[0]()
            remaining = min(remaining, max(nudge - now, 0.0))
        try:
            message = commands.receive(remaining, where=lambda m: m.header.step <= step)
        except ReceiveTimeout:
            if resend is not None and object_command is None and time.monotonic() < deadline:
                continue  # time to say the state again
            return got, object_command, late
        if isinstance(message.payload, AsvCommand):
            if message.header.step < step:  # of a step gone by: a plan for the autopilot, if the newest
                i = message.payload.asv - 1
                if _within_limits(message.payload) and (i not in late or late[i][0] < message.header.step):
                    late[i] = (message.header.step, message.payload)
                continue
            if not _within_limits(message.payload):
                thrust = np.round(message.payload.tau + message.payload.tow, 3).tolist()
                commands.inbox.count_drop(Reject.OVER_LIMITS, message_key(message), f"step {step}: thrust {thrust}, tow {np.round(message.payload.tow, 3).tolist()} "
                                          f"from {message.header.sender}, over Table 2's {list(ASV_LIMITS.force_max)}")
                continue
            got[message.payload.asv - 1] = message.payload
            ends = message.header.iteration > 0 or len(got) == n
        elif message.header.step < step:
            continue  # the lines' force of a step gone by: the last allocation's stands for now
        else:
            object_command = message.payload
            ends = True
        if first is None and ends:
            first = time.monotonic()
