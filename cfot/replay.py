"""A run rebuilt from its recording alone: ``cfot replay`` and ``cfot inspect``.

``replay`` reads the scenario and the settings from the recording's metadata, builds the
world every participant built (the reference, the passage, the plant's model), and walks
the plant's loop over the recorded messages: the ``PlantState`` of each step, the
``AsvCommand`` of each ASV and the ``ObjectCommand`` of the step. It integrates the step
with the plant's model (for the force the object received and, coupled, the lines) and
keeps the states the plant then published, into the same :class:`cfot.record.Recorder` the
plant writes results.npz with. A recording of a run in which the plant had every command
the recorder heard (every lockstep run without message faults) so gives the plant's own
arrays. With faults the plant may have missed one (they are injected where each
participant receives); where an ASV's command is missing from a step its last one stands
in (the plant's autopilot is not replayed). The replay says at how many steps
(``missing_commands``, ``state_mismatches``). The solver faults (``solver_fault_*`` of a
run's results.npz) are logged by each controller process, not sent: a replay has none.

``inspect`` feeds a :class:`cfot.traffic.Traffic` with the recording, as the live monitor
is fed, and checks each message against its channel: that it decodes and passes the
protocol's checks, and that its channel names its kind's schema.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass

import numpy as np

from cfot.config import Config, config_from_scenario
from cfot.plant.scenario import ScenarioError, parse_scenario
from cfot.protocol.codec import decode
from cfot.protocol.errors import RejectedMessage
from cfot.protocol.json_schema import schema_name
from cfot.protocol.messages import AsvCommand, Message, ObjectCommand, PlantState
from cfot.recording import JSON, LIVELINESS, MESSAGE_ENCODING, REFUSED, Recording, RecordingError, special_topic
from cfot.traffic import Traffic


def config_of(recording: Recording) -> Config:
    """The run's configuration from the recording's metadata (RecordingError if it is refused)."""
    source = f"{recording.path}:cfot.scenario"
    try:
        scenario = parse_scenario(tomllib.loads(recording.scenario_text), source)
        return config_from_scenario(scenario, recording.settings["configuration"], recording.settings["plant"])
    except tomllib.TOMLDecodeError as err:
        raise RecordingError(f"{source}: TOML syntax error: {err}") from None
    except (ScenarioError, ValueError) as err:
        raise RecordingError(str(err)) from None


def messages_of(recording: Recording) -> list[Message]:
    """Every protocol message of the recording, in the order it was received (RecordingError on one that does not decode)."""
    out = []
    for entry in recording.entries:
        if entry.encoding != MESSAGE_ENCODING:
            continue
        try:
            out.append(decode(entry.data, entry.topic))
        except RejectedMessage as err:
            raise RecordingError(f"{recording.path}: a message on {entry.topic} at {entry.log_time} ns is refused: {err}") from None
    return out


@dataclass(frozen=True)
class Replay:
    """What a recording replays into."""

    config: Config
    results: dict[str, np.ndarray]
    steps: int
    missing_commands: int  # steps at which some ASV's or the coordinator's command was not recorded
    state_mismatches: int  # steps whose recorded next state is not what the plant's model gives


def replay(recording: Recording) -> Replay:
    """The run's results, rebuilt from the recording (RecordingError if it holds no run)."""
    from cfot.plant_process import _within_limits
    from cfot.record import Recorder
    from cfot.simulation import build
    from cfot.world import arrived, build_plant, build_world, rest_offsets, step_limit

    config = config_of(recording)
    w = build_world(config)
    plant = build_plant(w)
    n = w.geometry.n_asv
    states: dict[int, PlantState] = {}
    done_at: int | None = None
    asv_commands: dict[int, dict[int, AsvCommand]] = {}
    object_commands: dict[int, ObjectCommand] = {}
    for message in messages_of(recording):
        k, payload = message.header.step, message.payload
        if isinstance(payload, PlantState):
            states.setdefault(k, payload)
            if payload.done and done_at is None:
                done_at = k
        elif isinstance(payload, AsvCommand) and _within_limits(payload):
            asv_commands.setdefault(k, {})[payload.asv - 1] = payload
        elif isinstance(payload, ObjectCommand):
            object_commands[k] = payload
    if 0 not in states:
        raise RecordingError(f"{recording.path}: no PlantState of step 0: the recording does not hold the run's start")
    first = states[0]
    recorder = Recorder(w, first.object_state, first.asv_states, rest_offsets(w))
    obj, asvs = np.array(first.object_state), np.array(first.asv_states)
    last_tau, last_tow = np.zeros((n, 3)), np.zeros((n, 3))
    last_object: ObjectCommand | None = None
    missing = mismatches = 0
    dt = w.scenario.dt
    end = done_at if done_at is not None else max(states)
    reached = False
    k = 0
    for k in range(end):
        got = asv_commands.get(k, {})
        oc = object_commands.get(k)
        if len(got) < n or oc is None:
            missing += 1
        for i, command in got.items():
            last_tau[i], last_tow[i] = command.tau, command.tow
        fresh = oc is not None
        if fresh:
            last_object = oc
        if last_object is None:
            raise RecordingError(f"{recording.path}: no ObjectCommand up to step {k}: nothing to replay the object's force from")
        step = plant.step(obj, asvs, last_object.tau, last_tau.copy(), last_tow.copy())
        recorded = states.get(k + 1)
        if recorded is not None:
            if not (np.array_equal(recorded.object_state, step.object_state) and np.array_equal(recorded.asv_states, step.asv_states)):
                mismatches += 1
            step.object_state, step.asv_states = np.array(recorded.object_state), np.array(recorded.asv_states)
        obj, asvs = step.object_state, step.asv_states
        lo = last_object
        recorder.step(
            (k + 1) * dt, step, last_tau.copy(), last_tow.copy(), lo.towline_tension, lo.towline_span, lo.towline_angle,
            lo.formation_offsets, lo.iterations, lo.step_seconds, lo.reused_predictions if fresh else np.zeros(n),
            residuals=(lo.primal_residuals, lo.dual_residuals, lo.primal_tolerances, lo.dual_tolerances) if fresh else None,
        )
        reached = arrived(w, (k + 1) * dt, obj)
    if done_at is None:
        reason = f"the recording ends at step {end} without the plant's last word"
    elif reached or done_at == step_limit(w):
        reason = ""
    else:
        reason = f"stopped at step {done_at} (the plant's reason is not on the wire)"
    results = recorder.results(reached, w.run.damping, reason)
    results["object_force_lower"], results["object_force_upper"] = build(config).force_limits
    return Replay(config, results, recorder.steps, missing, mismatches)


@dataclass(frozen=True)
class Inspection:
    """What ``cfot inspect`` found: the traffic's figures, and the messages that do not fit their channel."""

    traffic: Traffic
    invalid: dict[str, int]  # topic -> messages that do not decode, or whose channel names another schema


def inspect(recording: Recording) -> Inspection:
    """Feed a Traffic with the recording, as the live monitor is fed (the tracking error from the recorded scenario's path)."""
    from cfot.summary import planned_path
    from cfot.tap import _Gate
    from cfot.world import build_world

    traffic = Traffic(recording.run, planned_path({"reference": build_world(config_of(recording)).reference.position}))
    gate = _Gate()
    invalid: dict[str, int] = {}
    liveliness, refused = special_topic(recording.run, LIVELINESS), special_topic(recording.run, REFUSED)
    for entry in recording.entries:
        if entry.encoding == JSON and entry.topic == liveliness:
            change = json.loads(entry.data)
            traffic.liveliness(change["key"], change["kind"] == "put", entry.log_time)
        elif entry.encoding == JSON and entry.topic == refused:
            sample = json.loads(entry.data)
            traffic.message(sample["key"], bytes.fromhex(sample["bytes_hex"]), entry.log_time, None, sample["reason"])
        elif entry.encoding == MESSAGE_ENCODING:
            message, reason, _ = gate.check(entry.topic, entry.data)
            if message is None or entry.schema != schema_name(message.kind):
                invalid[entry.topic] = invalid.get(entry.topic, 0) + 1
            traffic.message(entry.topic, entry.data, entry.log_time, message, reason)
    return Inspection(traffic, invalid)
