"""Every vessel its own process (issue "Every vessel its own process: the negotiation over Zenoh").

Real processes and real Zenoh sessions on loopback: ``cfot run`` against ``cfot
simulate``, a participant killed mid-run, and a coordinator that reuses the last
prediction of an agent that has gone quiet.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from live_run import short_leg

from cfot.config import ProcessOptions, config_from_scenario
from cfot.launch import LaunchError, commands, launch
from cfot.plant.scenario import load_scenario
from cfot.protocol import keys
from cfot.protocol.codec import decode
from cfot.protocol.keys import plant_state_key
from cfot.protocol.loopback import client_config, loopback_config, open_when_listening
from cfot.protocol.messages import PlantState
from cfot.protocol.participant import Participant
from cfot.protocol.session import open_session
from cfot.simulation import build, initial_states, run
from cfot.wire import plan_payload

pytestmark = pytest.mark.slow
CHANNEL = str(Path(__file__).parent / "scenarios" / "channel.toml")


def processes_alive(pids: list[int]) -> list[int]:
    alive = []
    for pid in pids:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        # a zombie is gone for our purposes
        try:
            state = Path(f"/proc/{pid}/stat").read_text().split()[2]
        except FileNotFoundError:
            continue
        if state != "Z":
            alive.append(pid)
    return alive


@pytest.fixture(scope="module")
def in_process(rotterdam_in_process):
    return rotterdam_in_process


def test_the_distributed_run_repeats_the_one_process_run(tmp_path, in_process):
    """Lockstep, no faults: the plant, the coordinator and each agent in a process of its own give
    cfot simulate's trajectories to within 1e-6 m, and every process is gone when cfot run returns."""
    out = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "cfot.cli", "run", "--scenario", "rotterdam", "--out", str(out), "--no-figures", "--run", "eq"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    d = np.load(out / "results.npz")
    r = in_process
    assert d["object_state"].shape == r["object_state"].shape
    assert np.abs(d["object_state"][:, :2] - r["object_state"][:, :2]).max() <= 1e-6
    assert np.abs(d["asv_state"][:, :, :2] - r["asv_state"][:, :, :2]).max() <= 1e-6
    np.testing.assert_array_equal(d["admm_iterations"], r["admm_iterations"])
    assert d["reused_predictions"].shape == (r["admm_iterations"].shape[0], 3)
    assert d["reused_predictions"].sum() == 0
    assert (out / "summary.json").exists()
    leftovers = subprocess.run(["pgrep", "-f", "--", "--run eq"], capture_output=True, text=True).stdout.split()
    assert processes_alive([int(p) for p in leftovers]) == []


def test_killing_an_agent_stops_every_process_and_names_it(tmp_path):
    """An agent killed mid-run: cfot run exits non-zero naming agent/2, and nothing it started is left running."""
    out = tmp_path / "kill"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cfot.cli", "run", "--scenario", CHANNEL, "--out", str(out), "--no-figures", "--run", "kill"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    victim = None
    deadline = time.monotonic() + 120
    while victim is None and time.monotonic() < deadline:
        # wait until the run is under way: the plant has published some steps (its log grows)
        found = subprocess.run(["pgrep", "-f", "--", "agent --id 2 .*--run kill"], capture_output=True, text=True).stdout.split()
        log = out / "logs" / "coordinator.log"
        if found and log.exists():
            time.sleep(3.0)
            victim = int(found[0])
        else:
            time.sleep(0.2)
    assert victim is not None, "the agent never started"
    os.kill(victim, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert "agent/2" in stderr
    leftovers = subprocess.run(["pgrep", "-f", "--", "--run kill"], capture_output=True, text=True).stdout.split()
    assert processes_alive([int(p) for p in leftovers]) == []


QUIET_AFTER = 5  # plant states before agent 3 goes quiet ("after a few steps"), the run under way


def test_a_quiet_agent_is_stood_in_for_by_its_last_prediction(tmp_path):
    """Agent 3 stops answering after a few steps (SIGSTOP): within each round's deadline the coordinator
    replaces its prediction with its last broadcast one, counts it in reused_predictions, and the run goes on."""
    options = ProcessOptions(run="quiet", scenario=CHANNEL, deadline=0.3, startup=60.0, out=str(tmp_path))
    argv = commands(options, 3)
    children = {name: subprocess.Popen(a, stdin=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True) for name, a in argv.items()}
    stepping, states = threading.Event(), []

    def heard(sample) -> None:
        states.append(sample)
        if len(states) >= QUIET_AFTER:
            stepping.set()

    try:
        # A client of the plant alone tells when the steps are under way (it joins no peer mesh).
        with open_when_listening(client_config(argv["plant"][argv["plant"].index("--listen") + 1])) as session:
            listener = session.declare_subscriber(plant_state_key(options.run), heard)
            assert stepping.wait(90), f"the plant sent {len(states)} states, not {QUIET_AFTER}"
            listener.undeclare()
        # then freeze agent 3 again and again (0.5 s stopped, longer than a round's 0.3 s
        # deadline; 0.3 s running) until the run ends
        deadline = time.monotonic() + 400
        while children["plant"].poll() is None and time.monotonic() < deadline:
            os.killpg(children["agent/3"].pid, signal.SIGSTOP)
            time.sleep(0.5)
            os.killpg(children["agent/3"].pid, signal.SIGCONT)
            time.sleep(0.3)
        children["plant"].wait(timeout=60)
    finally:
        for child in children.values():
            if child.poll() is None:
                os.killpg(child.pid, signal.SIGKILL)
                child.wait()
    d = np.load(tmp_path / "results.npz")
    reused = d["reused_predictions"]
    assert reused[:, 2].sum() > 0, "the frozen agent's predictions were never reused"
    assert reused[:, :2].sum() == 0, f"agent/1's or agent/2's predictions reused at steps {np.flatnonzero(reused[:, :2].sum(axis=1)).tolist()}"
    assert d["admm_iterations"].shape[0] > 10


def test_launch_refuses_nothing_silently_when_a_participant_cannot_start(tmp_path):
    """A participant that dies at once (an unknown scenario) makes launch() raise, naming a participant."""
    options = ProcessOptions(run="bad", scenario=str(tmp_path / "missing.toml"), startup=5.0, out=str(tmp_path))
    with pytest.raises(LaunchError, match="coordinator|agent|plant"):
        launch(options, 3)


def _completed_safely(out: Path, done: subprocess.CompletedProcess) -> dict:
    """The run's summary.json, having checked that it completed within 0.5 m of the goal with every clearance
    above its safety distance, the ASVs apart and no hull touching another."""
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"], done.stderr[-2000:]
    assert summary["final_distance_to_goal_m"] <= 0.5
    safety = summary["safety_distance_m"]
    for key, value in summary["clearance_m"].items():
        assert value is None or value >= safety[key.split("_")[0]], (key, value)
    assert summary["asv_separation_min_m"] >= safety["asv"] and summary["hull_gap_min_m"] > 0
    return summary


@pytest.mark.slow
def test_a_realtime_run_losing_a_tenth_of_every_links_messages_and_its_first_state_holds_every_clearance(tmp_path):
    """--clock realtime --time-scale 10 --drop 0.1 (seed 34, run rtdrop: its draws lose the coordinator's first
    PlantState). The plant ticks every 0.1 s whatever has arrived. It says the first state again, a tick on, until
    the coordinator has opened the step (it hears the plans for that), so the loss at step 0 costs a tick, not the
    run; the rest of the way lost messages are stood in for by the last broadcast predictions. The short leg past
    an anchored vessel completes at the goal, every clearance above its safety distance, no hull touching the
    object's."""
    import json

    out = tmp_path / "rtdrop"
    scenario = short_leg(tmp_path)
    started = time.monotonic()
    done = subprocess.run(
        [sys.executable, "-m", "cfot.cli", "run", "--scenario", str(scenario), "--clock", "realtime", "--time-scale", "10",
         "--drop", "0.1", "--seed", "34", "--out", str(out), "--no-figures", "--quiet", "--run", "rtdrop"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    events = [json.loads(line) for line in (out / "logs" / "coordinator.faults.jsonl").read_text().splitlines()]
    assert {"fault": "drop", "key": "cfot/rtdrop/plant/state", "n": 0}.items() <= events[0].items(), events[0]
    plant_log = (out / "logs" / "plant.log").read_text()
    assert "step 0: the coordinator has not opened the step: its state is said again" in plant_log
    # Step 0 was negotiated (before, the plant went on without the coordinator's word, and the agents stayed put).
    assert "no word from the coordinator, and none before" not in plant_log
    assert int(np.load(out / "results.npz")["admm_iterations"][0]) >= 1
    summary = _completed_safely(out, done)
    assert summary["link"]["injected"]["drop"] > 100
    # Every step after the first waited for its tick: the run took at least its simulated time over ten.
    wall = time.monotonic() - started
    d = np.load(out / "results.npz")
    steps, dt = len(d["admm_iterations"]), float(d["t"][1] - d["t"][0])
    assert bool(d["reached_goal"]) and d["t"][-1] > 40.0
    assert wall >= 0.9 * (steps - 1) * dt / 10, f"{steps} steps of {dt} s at x10 in {wall:.1f} s of wall time"


def test_a_twentieth_of_a_sample_of_delay_on_every_link_costs_time_not_messages(tmp_path):
    """Lockstep, --delay 0.05 (0.05 Ts on every link, more than the --deadline of 0.04 s): each wait adds its link's
    measured latency to its deadline, so no message counts as lost, no prediction is stood in for, and the run
    is the one-process run's, exactly (benchmarks/bench_lossy.py --delay 0.1 runs Rotterdam on five seeds)."""
    import json

    scenario = short_leg(tmp_path)
    alone = run(build(config_from_scenario(load_scenario(str(scenario)))))
    out = tmp_path / "delayed"
    done = subprocess.run(
        [sys.executable, "-m", "cfot.cli", "run", "--scenario", str(scenario), "--delay", "0.05", "--deadline", "0.04",
         "--out", str(out), "--no-figures", "--quiet", "--run", "delayed"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "reached" and summary["final_distance_to_goal_m"] <= 0.5
    assert summary["link"]["injected"]["delay"] > 1000 and summary["link"]["injected"]["drop"] == 0
    assert summary["reused_predictions"] == 0
    d = np.load(out / "results.npz")
    np.testing.assert_array_equal(d["object_state"], alone["object_state"])
    np.testing.assert_array_equal(d["asv_state"], alone["asv_state"])


def test_in_realtime_a_command_lost_in_the_first_step_costs_a_tick_not_a_deadline(tmp_path):
    """Realtime x10 with --deadline 30: agent/1's commands of the first step are lost to the plant (a faults
    file). The first step is waited for as in lockstep (it starts the clock), but once the negotiation's end is
    heard a straggler is waited for a tick, not a deadline: the first step ends well inside the 30 s, the
    vessel's autopilot standing in, and the run completes."""
    import re
    from datetime import datetime

    scenario, faults = short_leg(tmp_path), tmp_path / "first.toml"
    faults.write_text('[[rule]]\nsender = "agent/1"\nreceiver = "plant"\ntopic = "command"\nuntil = 0.5\ndrop = 1.0\n')
    out = tmp_path / "first"
    done = subprocess.run(
        [sys.executable, "-m", "cfot.cli", "run", "--scenario", str(scenario), "--clock", "realtime", "--time-scale", "10",
         "--deadline", "30", "--faults", str(faults), "--out", str(out), "--no-figures", "--quiet", "--run", "firstlost"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    log = (out / "logs" / "plant.log").read_text()
    assert "step 0: no command from agent/1: its autopilot keeps its place in the formation" in log

    def when(text: str) -> datetime:
        (stamp,) = re.findall(r"^(\S+ \S+) \S+ cfot\.plant: " + text, log, re.M)
        return datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S,%f")

    waited = (when("first step done") - when("everyone joined")).total_seconds()
    assert waited < 15.0, f"the first step took {waited:.1f} s: a straggler was waited for a deadline (30 s)"


def test_with_a_router_the_participants_join_it_as_clients(tmp_path):
    """cfot run --router: a Zenoh router process, everyone else a client of it; the one-process run's
    trajectories (the short leg). Joinable at --listen (the router listens there too) and recorded by a
    client of the router that loses no message of any sender (issue 13)."""
    from cfot.launch import free_ports
    from cfot.recording import MESSAGE_ENCODING, open_recording

    scenario = short_leg(tmp_path)
    in_process = run(build(config_from_scenario(load_scenario(str(scenario)))))
    out, mcap = tmp_path / "router", tmp_path / "router.mcap"
    door = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    done = subprocess.run(
        [sys.executable, "-m", "cfot.cli", "run", "--router", "--scenario", str(scenario), "--out", str(out), "--no-figures", "--run", "rtr",
         "--listen", door, "--record", str(mcap)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    d = np.load(out / "results.npz")
    assert np.abs(d["object_state"][:, :2] - in_process["object_state"][:, :2]).max() <= 1e-6
    assert f"can be joined at {door}: cfot monitor --connect {door} --run rtr" in done.stderr
    recorded: dict[str, set[int]] = {}
    for entry in open_recording(mcap).entries:
        if entry.encoding == MESSAGE_ENCODING:
            recorded.setdefault(entry.topic, set()).add(decode(entry.data, entry.topic).header.seq)
    published = {}
    for path in (out / "logs").glob("*.link.json"):
        published |= json.loads(path.read_text())["published"]
    assert set(recorded) == set(published)
    for key, sent in published.items():
        assert (len(recorded[key]), min(recorded[key]), max(recorded[key])) == (sent["count"], sent["first_seq"], sent["last_seq"]), key
    leftovers = subprocess.run(["pgrep", "-f", "--", "--run rtr|cfot.cli router"], capture_output=True, text=True).stdout.split()
    assert processes_alive([int(p) for p in leftovers]) == []


@contextlib.contextmanager
def lone_agent(tmp_path, run: str):
    """Agent 1 as a process, and this test's one session standing for the plant and the coordinator.

    Yields (plant, coordinator, everything heard in the run, the opening words of
    Rotterdam's first step, its PlantState); the agent has been sent step 0's state.
    """
    options = ProcessOptions(run=run, deadline=10.0, startup=60.0, out=str(tmp_path))
    argv = commands(options, 3)
    port = int(argv["coordinator"][argv["coordinator"].index("--listen") + 1].rsplit(":", 1)[1])
    sim = build(config_from_scenario(load_scenario("rotterdam")))
    obj, asvs, _ = initial_states(sim)
    words = sim.coordinator.begin(0.0, obj, asvs)
    agent = subprocess.Popen(argv["agent/1"], stdin=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        with open_session(loopback_config(port)) as session, Participant(session, run, "plant") as plant, \
                Participant(session, run, "coordinator") as coordinator:
            heard = plant.subscribe(keys.run_selector(run))
            plant.watch().wait_for(["agent/1"], 60.0)
            state = PlantState(time=0.0, object_state=obj, asv_states=asvs, obstacle_positions=np.zeros((0, 2)), done=False)
            plant.wait_matching(PlantState, 10.0)
            plant.publish(state, step=0)
            yield plant, coordinator, heard, words, state
            plant.publish(dataclasses.replace(state, done=True), step=1)
            assert agent.wait(timeout=30) == 0
    finally:
        if agent.poll() is None:
            os.killpg(agent.pid, signal.SIGKILL)
            agent.wait()


def next_from_agent(heard, kind: str, timeout: float = 5.0):
    """The agent's next message of ``kind`` (others skipped); 5 s is well inside the agent's own waits."""
    deadline = time.monotonic() + timeout
    while True:
        message = heard.receive(max(deadline - time.monotonic(), 0.0))
        if message.header.sender == "agent/1" and message.kind.name == kind:
            return message
        assert message.header.sender != "agent/1", f"agent/1 sent a {message.kind.name}, not a {kind}"


def test_an_agent_whose_first_plan_of_a_step_is_final_applies_it_at_once(tmp_path):
    """The plans before it lost: the agent solves against the final words and sends its command, no prediction."""
    with lone_agent(tmp_path, "final-first") as (plant, coordinator, heard, words, state):
        coordinator.publish(plan_payload(words, True), step=0, iteration=1)
        command = next_from_agent(heard, "ASV_COMMAND")
        assert (command.header.step, command.header.iteration) == (0, 1)


def test_a_final_plan_that_repeats_the_words_answered_applies_the_plan_they_were_checked_against(tmp_path):
    """Realtime, out of budget: the coordinator sends the words of iteration 1 again, final. The agent
    answered them already, so it applies its prediction of iteration 1 (not the one it solved since)."""
    with lone_agent(tmp_path, "final-again") as (plant, coordinator, heard, words, state):
        coordinator.publish(plan_payload(words, False), step=0, iteration=0)
        first = next_from_agent(heard, "ASV_PREDICTION")
        coordinator.publish(plan_payload(words, False), step=0, iteration=1)
        second = next_from_agent(heard, "ASV_PREDICTION")
        coordinator.publish(plan_payload(words, True), step=0, iteration=1)
        command = next_from_agent(heard, "ASV_COMMAND")
        assert [first.header.iteration, second.header.iteration, command.header.iteration] == [1, 2, 1]
        assert np.array_equal(command.payload.states, first.payload.states)
        assert not np.array_equal(command.payload.states, second.payload.states)


def test_a_run_that_loses_predictions_on_the_way_completes_and_records_what_was_lost(tmp_path):
    """cfot run on a short leg, lockstep, --seed 1, a faults file that loses 20 % of the predictions on their
    way to the coordinator (--deadline 0.05): the run completes; the coordinator's fault log lists each
    prediction lost, summary.json adds them up, and each lost prediction was stood in for (reused)."""
    import json

    scenario, faults = short_leg(tmp_path), tmp_path / "lossy.toml"
    faults.write_text('[[rule]]\nsender = "agent/*"\nreceiver = "coordinator"\ntopic = "prediction"\ndrop = 0.2\n')
    out = tmp_path / "lossy"
    done = subprocess.run(
        [sys.executable, "-m", "cfot.cli", "run", "--scenario", str(scenario), "--out", str(out), "--no-figures", "--run", "lossy",
         "--deadline", "0.05", "--faults", str(faults), "--seed", "1"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"]
    events = [json.loads(line) for line in (out / "logs" / "coordinator.faults.jsonl").read_text().splitlines()]
    assert len(events) > 10
    assert {(e["fault"], e["receiver"], e["key"].rsplit("/", 1)[1]) for e in events} == {("drop", "coordinator", "prediction")}
    link = summary["link"]
    assert link["seed"] == 1 and link["injected"]["drop"] == len(events)
    assert set(link["by_participant"]) == {"plant", "coordinator", "agent/1", "agent/2", "agent/3"}
    assert all(p["injected"]["drop"] == 0 for name, p in link["by_participant"].items() if name != "coordinator")
    assert summary["reused_predictions"] >= len(events)
    assert link["accepted"] > 0 and isinstance(link["refused"], dict)


@pytest.mark.slow
def test_a_run_losing_a_fifth_of_every_links_messages_completes_with_every_clearance_held(tmp_path):
    """cfot run on the short leg past an anchored vessel, lockstep, --drop 0.2 on every link (--seed 2, --deadline 0.05): each lost
    message costs at most a round's deadline, the participants reuse the last broadcast predictions,
    each vessel's autopilot keeps its place in the formation while its command is lost. The run completes,
    the object within 0.5 m of the goal, every clearance above its safety distance, no hull touching the
    object's (they touched here before the autopilot kept formation) and no solver fault ends a process
    (benchmarks/bench_lossy.py sweeps five seeds on Rotterdam)."""
    out = tmp_path / "drop20"
    done = subprocess.run(
        [sys.executable, "-m", "cfot.cli", "run", "--scenario", str(short_leg(tmp_path)), "--out", str(out), "--no-figures", "--quiet", "--run", "drop20",
         "--deadline", "0.05", "--drop", "0.2", "--seed", "2"],
        capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    summary = _completed_safely(out, done)
    assert summary["link"]["injected"]["drop"] > 300 and summary["reused_predictions"] > 50, (summary["link"]["injected"]["drop"], summary["reused_predictions"])
