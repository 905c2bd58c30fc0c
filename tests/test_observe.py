"""Watching, recording and replaying a live run from outside (issue 13, items 1, 2, 3 and 5).

One Rotterdam ``cfot run --listen ... --record FILE`` (lockstep, peer to peer on loopback)
with a ``cfot monitor --json`` attached through the door it prints, and a session of the
test's own behind the same door that sends known malformed samples during the run. The
claims are checked against the run's own record: what each participant says it
published (``logs/<name>.link.json``: count, first and last seq per key) and
``results.npz``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest
import zenoh

from cfot.cli import main
from cfot.launch import free_ports
from cfot.protocol.codec import decode, to_wire
from cfot.protocol.json_schema import json_view, schema_name
from cfot.protocol.messages import Kind
from cfot.protocol.samples import sample_messages
from cfot.plant.scenario import BUILTIN_DIR
from live_run import cfot_run, short_leg

pytestmark = pytest.mark.slow

CLI = [sys.executable, "-m", "cfot.cli"]
RUN = "observed"
RUN_S = 120.0  # s the observed run may take (about 16 s here)
PARTICIPANTS = {"plant", "coordinator", "agent/1", "agent/2", "agent/3"}


def _now_us() -> int:
    return time.time_ns() // 1000


def _valid(kind: Kind, run: str = RUN, **header) -> tuple[str, dict]:
    """A valid message of ``kind`` of this run (a sample's payload, its sender's key), as a wire map."""
    message = sample_messages()[kind]
    raw = to_wire(message)
    raw |= {"run": run, "seq": _now_us(), "sent_at": time.time()} | header
    sender = raw["sender"]
    topic = {Kind.PLANT_STATE: "state", Kind.COORDINATOR_PLAN: "plan", Kind.ASV_COMMAND: "command"}[kind]
    return f"cfot/{RUN}/{sender}/{topic}", raw


def malformed() -> list[tuple[str, str, bytes]]:
    """(reason the protocol refuses it for, key, bytes) of every sample the test sends."""
    out = []
    for _ in range(3):
        out.append(("not_msgpack", f"cfot/{RUN}/plant/state", b"\xc1\x00garbage"))
    for _ in range(2):
        key, raw = _valid(Kind.PLANT_STATE, schema=99)
        out.append(("wrong_schema", key, msgpack.packb(raw)))
    for _ in range(2):
        key, raw = _valid(Kind.COORDINATOR_PLAN, run="another-run")
        out.append(("run_mismatch", key, msgpack.packb(raw)))
    key, raw = _valid(Kind.ASV_COMMAND)
    out.append(("sender_mismatch", key.replace(raw["sender"], "agent/3"), msgpack.packb(raw)))
    for _ in range(2):
        key, raw = _valid(Kind.PLANT_STATE)
        out.append(("bad_key", f"cfot/{RUN}/plant/weather", msgpack.packb(raw)))
    key, raw = _valid(Kind.PLANT_STATE)
    del raw["payload"]
    out.append(("missing_field", key, msgpack.packb(raw)))
    return out


def _client(endpoint: str) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("connect/timeout_ms", "30000")
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


@pytest.fixture(scope="module")
def observed(tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("observed")
    out, mcap = base / "run", base / "run.mcap"
    endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    # Rotterdam, not the short leg: a run of 5 s filled one chunk of the recording with its start, and
    # the recording cut in half (below) then held no step 0. The observers are told the scenario: it is not on the wire.
    scenario = ["--scenario", "rotterdam"]
    monitor = subprocess.Popen([*CLI, "monitor", *scenario, "--connect", endpoint, "--run", RUN, "--json", "--duration", str(RUN_S)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    recorder = subprocess.Popen([*CLI, "record", str(base / "standalone.mcap"), *scenario, "--connect", endpoint, "--run", RUN, "--duration", str(RUN_S)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc = cfot_run(out, RUN, *scenario, "--listen", endpoint, "--record", str(mcap))
    sent = malformed()
    try:
        with zenoh.open(_client(endpoint)) as session:
            tokens = []
            watcher = session.liveliness().declare_subscriber(f"cfot/{RUN}/alive/**", lambda s: tokens.append(str(s.key_expr)), history=True)
            deadline = time.monotonic() + 60
            while not any(t.endswith("alive/plant") for t in tokens) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert any(t.endswith("alive/plant") for t in tokens), "the plant's token never came through the door"
            # The monitor and the recorder join read-only, with no token to wait for; once the run's
            # first state has come through the door they are attached (the monitor sees every
            # message of the run, test below). Sent after a fixed second instead, the samples once
            # reached the recorder and not the monitor, on a loaded machine.
            first_state = threading.Event()
            states = session.declare_subscriber(f"cfot/{RUN}/plant/state", lambda _sample: first_state.set())
            assert first_state.wait(60), "the run's first state never came through the door"
            states.undeclare()
            time.sleep(0.5)
            for _, key, data in sent:
                session.put(key, data)
            watcher.undeclare()
        stdout, stderr = proc.communicate(timeout=RUN_S)
        monitor_out, monitor_err = monitor.communicate(timeout=30)
        _, recorder_err = recorder.communicate(timeout=30)
    finally:
        for p in (proc, monitor, recorder):
            if p.poll() is None:
                p.kill()
                p.wait()
    assert proc.returncode == 0, stderr[-3000:]
    assert monitor.returncode == 0, monitor_err[-3000:]
    assert recorder.returncode == 0 and "the run ended" in recorder_err, recorder_err[-3000:]
    assert "does not fit" not in recorder_err + monitor_err  # told the run's own scenario
    published = {}
    for path in (out / "logs").glob("*.link.json"):
        published |= json.loads(path.read_text())["published"]
    return {
        "out": out, "mcap": mcap, "standalone": base / "standalone.mcap", "endpoint": endpoint, "stderr": stderr, "monitor": json.loads(monitor_out),
        "published": published, "results": dict(np.load(out / "results.npz")), "sent": Counter(reason for reason, _, _ in sent), "samples": sent,
    }


def test_the_run_says_how_to_attach_to_it(observed):
    assert f"cfot monitor --connect {observed['endpoint']} --run {RUN}" in observed["stderr"]


def test_the_monitor_sees_every_participant_and_every_message_each_sent(observed):
    seen = observed["monitor"]
    assert seen["ended"] and seen["ended_by"] == "the run ended"
    assert set(seen["participants"]) == PARTICIPANTS
    assert all(p["joined_s"] is not None and p["last_heard_s"] is not None and not p["alive"] for p in seen["participants"].values())
    assert {key: k["count"] for key, k in seen["keys"].items() if k["count"]} == {key: p["count"] for key, p in observed["published"].items()}
    for key, k in seen["keys"].items():
        if k["count"]:
            assert k["gaps"] == 0, key
            assert k["rate_hz"] > 0 and k["bytes_per_s"] > 0
            assert 0 < k["latency_ms"]["median"] <= k["latency_ms"]["p99"] < 1e3, key


def test_the_monitor_reports_the_negotiation_of_every_step_as_the_run_recorded_it(observed):
    steps, results = observed["monitor"]["steps"], observed["results"]
    assert steps["step"] == list(range(len(results["admm_iterations"])))
    assert steps["iterations"] == results["admm_iterations"].tolist()
    assert np.allclose(steps["step_ms"], 1e3 * results["step_seconds"])
    assert steps["reused_predictions"] == results["reused_predictions"].sum(axis=1).astype(int).tolist()
    assert all(r is not None and r >= 0 for r in steps["primal_residual"] + steps["dual_residual"])
    assert max(steps["tracking_error_m"]) < 0.1  # m off the planned path: Rotterdam is tracked closely
    assert steps["summary"]["iterations_median"] == float(np.median(results["admm_iterations"]))


def test_the_monitor_counts_the_malformed_samples_by_their_reason(observed):
    refused = observed["monitor"]["refused"]
    assert refused["by_reason"] == dict(observed["sent"])
    assert refused["total"] == sum(observed["sent"].values())


def _recording(path: Path):
    from mcap.reader import make_reader

    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        messages = [(schema, channel, message) for schema, channel, message in reader.iter_messages(log_time_order=True)]
    return summary, metadata, messages


def test_the_recording_opens_with_the_mcap_library_one_channel_per_key_and_every_message_validates(observed):
    summary, metadata, messages = _recording(observed["mcap"])
    topics = {c.topic for c in summary.channels.values()}
    assert topics == set(observed["published"]) | {f"cfot/{RUN}/@liveliness", f"cfot/{RUN}/@refused"}
    assert len(topics) == len(summary.channels)
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        assert schema.encoding == "jsonschema"
        jsonschema.Draft202012Validator.check_schema(json.loads(schema.data))
        assert channel.message_encoding == ("json" if "@" in channel.topic else "msgpack")
    by_kind = {}
    counts = Counter()
    for schema, channel, message in messages:
        validator = by_kind.setdefault(schema.name, jsonschema.Draft202012Validator(json.loads(schema.data)))
        if channel.message_encoding == "json":
            validator.validate(json.loads(message.data))
            continue
        decoded = decode(message.data, channel.topic)  # the exact wire bytes: the protocol's own checks pass
        assert schema.name == schema_name(decoded.kind)
        validator.validate(json_view(msgpack.unpackb(message.data)))
        assert message.publish_time == int(decoded.header.sent_at * 1e9)
        assert message.log_time >= message.publish_time - 10**9  # received after it was sent (clocks of one host)
        counts[channel.topic] += 1
    names = {s.name for s in summary.schemas.values()}
    assert {f"cfot.{kind}" for kind in ("PlantState", "AsvPrediction", "CoordinatorPlan", "AsvCommand", "ObjectCommand")} <= names
    assert metadata["cfot.scenario"]["toml"] == (BUILTIN_DIR / "rotterdam.toml").read_text()
    settings = {name: json.loads(text) for name, text in metadata["cfot.settings"].items()}
    assert settings["run"] == RUN and settings["configuration"] == "constant" and settings["plant"] == "ideal"
    assert settings["table.admm"]["max_iterations"] == 20


def test_the_recorder_loses_no_message_against_the_senders_seq(observed):
    _, _, messages = _recording(observed["mcap"])
    seqs: dict[str, list[int]] = {}
    for _, channel, message in messages:
        if channel.message_encoding == "msgpack":
            seqs.setdefault(channel.topic, []).append(decode(message.data, channel.topic).header.seq)
    for key, sent in observed["published"].items():
        got = sorted(seqs[key])
        assert len(got) == len(set(got)) == sent["count"], key
        assert (got[0], got[-1]) == (sent["first_seq"], sent["last_seq"]), key


def test_the_recording_holds_the_liveliness_changes_and_the_refused_samples(observed):
    _, _, messages = _recording(observed["mcap"])
    changes = [json.loads(m.data) for _, c, m in messages if c.topic.endswith("@liveliness")]
    refused = [json.loads(m.data) for _, c, m in messages if c.topic.endswith("@refused")]
    for name in PARTICIPANTS:
        key = f"cfot/{RUN}/alive/{name}"
        assert [c["kind"] for c in changes if c["key"] == key] == ["put", "delete"], name
    assert Counter(r["reason"] for r in refused) == observed["sent"]
    assert Counter((r["key"], bytes.fromhex(r["bytes_hex"])) for r in refused) == Counter((key, data) for _, key, data in observed["samples"])


def test_a_replay_of_the_recording_is_the_runs_results_array_for_array(observed, tmp_path):
    assert main(["replay", str(observed["mcap"]), "--out", str(tmp_path / "replay"), "--no-figures"]) == 0
    replayed = dict(np.load(tmp_path / "replay" / "results.npz"))
    # the solver faults are logged by each controller process, not sent: not in a recording
    run = {name: array for name, array in observed["results"].items() if not name.startswith("solver_fault_")}
    assert set(replayed) == set(run)
    for name, array in run.items():
        assert replayed[name].dtype == array.dtype and np.array_equal(replayed[name], array), name
    summary = json.loads((tmp_path / "replay" / "summary.json").read_text())
    own = json.loads((observed["out"] / "summary.json").read_text())
    assert summary["outcome"] == own["outcome"] == "reached"
    assert summary["missing_commands"] == 0 and summary["state_mismatches"] == 0


def test_inspect_counts_what_the_monitor_counted(observed, capsys):
    assert main(["inspect", str(observed["mcap"]), "--json"]) == 0
    found = json.loads(capsys.readouterr().out)
    assert found["invalid"] == {}
    live = observed["monitor"]
    for key, k in live["keys"].items():
        assert (found["keys"][key]["count"], found["keys"][key]["gaps"], found["keys"][key]["refused"]) == (k["count"], k["gaps"], k["refused"]), key
    assert found["refused"] == live["refused"]
    assert found["steps"]["iterations"] == live["steps"]["iterations"]
    assert main(["inspect", str(observed["mcap"])]) == 0
    text = capsys.readouterr().out
    assert "coordinator/plan" in text and "latency" in text and "0 messages that do not fit" in text


def test_a_recorder_started_before_the_run_records_what_the_launchers_recorded(observed):
    """cfot record FILE --connect ENDPOINT, a process of its own attached through the door."""
    from cfot.recording import open_recording

    mine, launchers = open_recording(observed["standalone"]), open_recording(observed["mcap"])
    assert mine.complete and mine.settings["run"] == RUN and mine.scenario_text == launchers.scenario_text
    for recording in (mine, launchers):
        counts = Counter(e.topic for e in recording.entries if e.encoding == "msgpack")
        assert counts == {key: p["count"] for key, p in observed["published"].items()}
    assert sorted(e.data for e in mine.entries if e.encoding == "msgpack") == sorted(e.data for e in launchers.entries if e.encoding == "msgpack")


def test_a_recording_cut_short_replays_the_steps_it_holds(observed, tmp_path):
    """A recorder killed mid-run leaves a file without its summary: what its whole chunks
    hold (one is finished every second) is read, and replays into the run's first steps."""
    from cfot.recording import open_recording

    data = observed["mcap"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    recording = open_recording(cut)
    assert not recording.complete and len(recording.entries) > 0
    assert main(["replay", str(cut), "--out", str(tmp_path / "replay"), "--no-figures"]) == 1  # judged: it did not arrive
    replayed, run = dict(np.load(tmp_path / "replay" / "results.npz")), observed["results"]
    k = len(replayed["admm_iterations"])
    assert 0 < k < len(run["admm_iterations"]) and not bool(replayed["complete"])
    assert np.array_equal(replayed["object_state"], run["object_state"][: k + 1])
    assert np.array_equal(replayed["asv_tau"], run["asv_tau"][:, :k])


def test_an_observer_told_another_scenario_says_so_once(tmp_path, capsys):
    """The scenario is not on the wire: a monitor or recorder told another one (Rotterdam, by
    default) would show and record the wrong harbour. The first plant state says where the run
    does not fit: its moving vessels, counted and placed at the state's time, and at step 0 the
    object on the first waypoint."""
    from cfot.observe import ScenarioFit, scenario_misfit
    from cfot.plant.scenario import load_scenario
    from cfot.protocol.messages import Message, PlantState

    rotterdam, leg = load_scenario("rotterdam"), load_scenario(str(short_leg(tmp_path)))
    t = 40.0
    vessels = np.array([o.position(np.array([t]))[0] for o in rotterdam.moving_obstacles]).reshape(-1, 2)
    state = PlantState(time=t, object_state=np.zeros(6), asv_states=np.zeros((3, 6)), obstacle_positions=vessels, done=False)
    assert scenario_misfit(rotterdam, 3, state) is None
    assert scenario_misfit(leg, 3, state) == f"moving vessels on the wire: {len(vessels)}, in the scenario: 0"
    assert scenario_misfit(rotterdam, 4, state) == "ASVs on the wire: 3, in the formation: 4"
    moved = PlantState(time=t, object_state=np.zeros(6), asv_states=np.zeros((3, 6)), obstacle_positions=vessels + [0.0, 2.0], done=False)
    assert scenario_misfit(rotterdam, 3, moved).startswith("moving_obstacles[0] is 2.00 m from where the scenario has it at t = 40 s")
    first = PlantState(time=0.0, object_state=np.array([*leg.waypoints[0], 0, 0, 0, 0]), asv_states=np.zeros((3, 6)), obstacle_positions=np.zeros((0, 2)), done=False)
    assert scenario_misfit(leg, 3, first, step=0) is None
    moved_start = PlantState(time=0.0, object_state=np.array([1.0, 0.5, 0, 0, 0, 0]), asv_states=np.zeros((3, 6)), obstacle_positions=np.zeros((0, 2)), done=False)
    assert scenario_misfit(leg, 3, moved_start, step=0) == "the object starts 1.12 m from the scenario's first waypoint"
    assert scenario_misfit(leg, 3, moved_start, step=3) is None  # under way, where it is says nothing
    fit = ScenarioFit("record", leg, 3)
    message = Message.create(state, run="r", sender="plant", step=40, seq=1)
    fit.message("cfot/r/plant/state", b"", 0, message)
    fit.message("cfot/r/plant/state", b"", 0, message)
    said = capsys.readouterr().err
    assert said.count("does not fit the scenario 'short_leg'") == 1 and "give --scenario" in said
