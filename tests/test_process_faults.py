"""Process faults of cfot run (--kill, --freeze): the run rides them out, or says what happened."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from cfot.process_faults import ProcessFaultError, expect_flags, parse_faults
from live_run import short_leg


def cfot_run(tmp_path, name: str, *flags: str, timeout: float = 600) -> tuple[subprocess.CompletedProcess, object]:
    """``cfot run`` with ``flags``, of the short leg past an anchored vessel (49 steps) unless they name a scenario."""
    out = tmp_path / name
    scenario = [] if "--scenario" in flags else ["--scenario", str(short_leg(tmp_path))]
    done = subprocess.run(
        [sys.executable, "-m", "cfot.cli", "run", *scenario, "--out", str(out), "--no-figures", "--quiet", "--run", name, "--deadline", "0.2", *flags],
        capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip
    return done, out


def assert_ridden_out(done, out) -> None:
    """Completed, at the goal, every clearance held, and no step missing from results.npz."""
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["reached_goal"], done.stderr[-2000:]
    safety = summary["safety_distance_m"]
    for key, value in summary["clearance_m"].items():
        assert value is None or value >= safety[key.split("_")[0]], (key, value)
    assert summary["asv_separation_min_m"] >= safety["asv"] and summary["hull_gap_min_m"] > 0
    results = np.load(out / "results.npz")
    steps = results["admm_iterations"].shape[0]
    assert steps == summary["steps"] and np.allclose(np.diff(results["t"]), 1.0)  # every step, one second apart
    assert np.all(np.isfinite(results["asv_state"])) and results["asv_state"].shape[1] == steps + 1


def test_process_faults_are_parsed_and_bad_ones_refused_in_one_line():
    faults = parse_faults(["agent/2@120:5", "plant@300"], ["coordinator@50:5"], 3)
    assert [(f.action, f.name, f.at, f.back_at) for f in faults] == [
        ("freeze", "coordinator", 50.0, 55.0), ("kill", "agent/2", 120.0, 125.0), ("kill", "plant", 300.0, None)]
    assert expect_flags(faults) == ["--expect", "agent/2@125.0", "--hold", "50.0", "--hold", "55.0", "--hold", "120.0", "--hold", "300.0"]
    for kills, freezes, word in [(["agent/4@1"], [], "agent/4"), (["agent/1"], [], "NAME@T"), ([], ["agent/1@3"], "DURATION"),
                                 (["plant@3:2"], [], "restarted"), (["agent/1@-1"], [], "T must"),
                                 (["agent/1@10:20", "agent/1@15"], [], "still gone")]:
        with pytest.raises(ProcessFaultError, match=word):
            parse_faults(kills, freezes, 3)
    done = subprocess.run([sys.executable, "-m", "cfot.cli", "run", "--kill", "agent/7@3"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stderr.strip().count("\n") == 0 and done.stderr.startswith("cfot: run: 'agent/7@3'")


@pytest.mark.slow
def test_an_agent_killed_and_restarted_5_s_later_rejoins_and_the_run_completes(tmp_path):
    """agent/2 SIGKILLed at 20 s: its vessel's autopilot follows its last plan, the others reuse its last
    prediction; restarted 5 s later it rejoins from the plant's state and the latest plans."""
    done, out = cfot_run(tmp_path, "kill-agent", "--kill", "agent/2@20:5")
    assert "agent/2 killed" in done.stderr and "agent/2 restarted" in done.stderr
    assert_ridden_out(done, out)
    plant_log = (out / "logs" / "plant.log").read_text()
    assert "waiting for agent/2 to be back" in plant_log and "agent/2 heard again" in plant_log


@pytest.mark.slow
def test_a_coordinator_killed_and_restarted_5_s_later_resumes_the_negotiation(tmp_path):
    done, out = cfot_run(tmp_path, "kill-coordinator", "--kill", "coordinator@20:5")
    assert "coordinator restarted" in done.stderr
    assert_ridden_out(done, out)


@pytest.mark.slow
def test_an_agent_frozen_for_5_s_catches_up_and_the_run_completes(tmp_path):
    done, out = cfot_run(tmp_path, "freeze-agent", "--freeze", "agent/1@20:5")
    assert "agent/1 frozen" in done.stderr and "agent/1 thawed" in done.stderr
    assert_ridden_out(done, out)


@pytest.mark.slow
def test_the_plant_killed_at_20_s_leaves_its_steps_on_disk_and_cfot_run_says_so(tmp_path):
    done, out = cfot_run(tmp_path, "kill-plant", "--kill", "plant@20")
    assert done.returncode == 3
    assert "plant (pid" in done.stderr and "SIGKILL" in done.stderr and "--kill plant@20" in done.stderr
    results = np.load(out / "results.npz")  # built from the journal
    steps = results["admm_iterations"].shape[0]
    assert not results["complete"] and 20 <= steps < 49
    assert np.all(np.isfinite(results["object_state"])) and results["object_state"].shape[0] == steps + 1


SHORT = 'name = "short"\ndt = 1.0\nspeed = 0.4\nwaypoints = [[0.0, 0.0], [5.0, 0.0]]\n'  # 39 s to the goal


@pytest.mark.parametrize("name", ["agent/2", "coordinator"])
def test_a_participant_killed_and_not_restarted_stops_the_transport_when_its_last_plan_runs_out(tmp_path, name):
    """Killed at 10 s and never back: its vessel's autopilot (an agent), or every vessel's (the coordinator: no
    word to agree on), keeps its place in the formation, and a plan's horizon (10 s) on, the plant stops the transport:
    the run ends ``held``, naming who was gone and since when, every clearance held, every step recorded."""
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT)
    done, out = cfot_run(tmp_path, f"gone-{name.replace('/', '')}", "--scenario", str(scenario), "--kill", f"{name}@10", timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"{name} killed" in done.stderr and "held (" in done.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "held" and summary["violations"] == ["not_arrived"]
    # Killed when the plant reported 10 s (a step later on a busy host); stopped a horizon on, short of the goal (39 s).
    gone_at = int(summary["steps"]) - 10
    assert summary["complete"] and gone_at in (10, 11)
    assert summary["held_reason"].startswith(f"{name} gone for a plan's horizon ({name} since t = {gone_at} s")
    assert summary["hull_gap_min_m"] > 0 and summary["asv_separation_min_m"] >= summary["safety_distance_m"]["asv"]
    results = np.load(out / "results.npz")
    assert np.allclose(np.diff(results["t"]), 1.0) and str(results["held_reason"]) == summary["held_reason"]
    autopilot = results["autopilot"]  # [K, N]: the steps each vessel's autopilot drove (a command late on a busy host too)
    if name == "agent/2":
        assert autopilot[gone_at:, 1].all() and autopilot[:gone_at].sum() + autopilot[gone_at:, [0, 2]].sum() <= 6
    else:  # no word to agree on: every agent leaves its vessel to its autopilot, in formation about the object
        assert autopilot[gone_at + 1 :].all() and autopilot[:gone_at].sum() <= 6
    assert "the transport stopped" in (out / "logs" / "plant.log").read_text()
