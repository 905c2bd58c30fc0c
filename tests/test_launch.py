"""cfot run as a user meets it: stopped by a signal or by losing its launcher, it leaves
no participant behind and keeps what was recorded; a participant that dies is named at
once; it writes what cfot simulate writes; a bad argument is one line and exit code 2,
with nothing created."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from live_run import short_leg

pytestmark = pytest.mark.slow

CLI = [sys.executable, "-m", "cfot.cli"]


def participants(run: str) -> list[int]:
    """The pids of the live (not zombie) processes of run ``run`` (each has ``--run <run>`` on its command line)."""
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
            state = (proc / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except (FileNotFoundError, ProcessLookupError, IndexError):
            continue
        if state != "Z" and b"--run" in argv and argv[argv.index(b"--run") + 1 : argv.index(b"--run") + 2] == [run.encode()]:
            found.append(int(proc.name))
    return found


def start(tmp_path: Path, run: str, *extra: str) -> tuple[subprocess.Popen, Path]:
    """cfot run as a process group of its own, realtime x20 (Rotterdam lasts 16 s), until its plant has done a step."""
    out = tmp_path / run
    proc = subprocess.Popen(
        [*CLI, "run", "--out", str(out), "--no-figures", "--run", run, "--clock", "realtime", "--time-scale", "20", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    log = out / "logs" / "plant.log"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if log.exists() and "first step done" in log.read_text():
            return proc, out
        if proc.poll() is not None:
            pytest.fail(f"cfot run ended before its first step: {proc.communicate()}")
        time.sleep(0.1)
    proc.kill()
    pytest.fail("the run never reached its first step")


def gone_within(run: str, seconds: float) -> list[int]:
    deadline = time.monotonic() + seconds
    while (left := participants(run)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP], ids=lambda s: s.name)
def test_a_signal_to_the_run_stops_every_participant_and_keeps_what_was_recorded(tmp_path, sig):
    run = f"sig{sig.value}"
    proc, out = start(tmp_path, run)
    time.sleep(1.0)
    os.killpg(proc.pid, sig)  # as a terminal, a container engine or systemd would
    signalled = time.monotonic()
    left = gone_within(run, 5.0)
    assert left == [], f"{len(left)} participants still running {time.monotonic() - signalled:.1f} s after {sig.name}"
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 128 + sig.value, stderr
    assert f"stopped by {sig.name}" in stderr and "Traceback" not in stderr
    results = np.load(out / "results.npz")
    assert not results["complete"] and str(results["stop_reason"]) == f"stopped by {sig.name}"
    steps = results["admm_iterations"].shape[0]
    assert 0 < steps < 320 and results["object_state"].shape[0] == steps + 1
    assert f"stopped after {steps} steps" in stdout, stdout


def test_participants_whose_launcher_is_killed_stop_by_themselves(tmp_path):
    proc, out = start(tmp_path, "orphans")
    assert len(participants("orphans")) == 6  # the launcher and its five children
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    left = gone_within("orphans", 10.0)
    assert left == [], f"{len(left)} participants outlived their launcher by 10 s"
    results = np.load(out / "results.npz")  # the plant kept what it had
    assert not results["complete"] and "launcher" in str(results["stop_reason"])


def test_a_plant_killed_mid_run_is_named_at_once(tmp_path):
    proc, out = start(tmp_path, "deadplant")
    plant = next(pid for pid in participants("deadplant") if b"plant" in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[3:4])
    os.kill(plant, signal.SIGKILL)
    killed = time.monotonic()
    first = proc.stderr.readline()  # said before the others are stopped, which takes a moment more
    named = time.monotonic() - killed
    rest = proc.communicate(timeout=30)[1]
    stderr = first + rest
    assert named < 2.0, f"the death was named {named:.1f} s later"
    assert time.monotonic() - killed < 10.0, "cfot run took 10 s to stop the others"
    assert proc.returncode != 0
    assert "every process it started is stopped" in rest, stderr
    assert first.startswith(f"cfot run: plant (pid {plant}) was killed by SIGKILL"), stderr
    assert "coordinator" not in first
    assert gone_within("deadplant", 5.0) == []
    results = np.load(out / "results.npz")  # built from the plant's journal: the steps it had done
    steps = results["admm_iterations"].shape[0]
    assert not results["complete"] and "the plant died" in str(results["stop_reason"]) and steps > 0
    assert np.all(np.isfinite(results["object_state"])) and results["object_state"].shape[0] == steps + 1


def test_run_and_simulate_write_the_same_files_and_arrays(tmp_path):
    sim, run, scenario = tmp_path / "sim", tmp_path / "run", short_leg(tmp_path)  # Rotterdam's equality: tests/test_distributed.py
    for argv in (["simulate", "--quiet", "--scenario", str(scenario), "--out", str(sim)],
                 ["run", "--quiet", "--scenario", str(scenario), "--out", str(run), "--run", "same"]):
        done = subprocess.run([*CLI, *argv], capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr[-2000:]
    files = {p.name for p in sim.iterdir()}
    assert {"results.npz", "summary.json", "fig07_trajectories.png", "fig16_residuals.png"} <= files
    assert {p.name for p in run.iterdir()} == files | {"logs"}
    a, b = np.load(sim / "results.npz"), np.load(run / "results.npz")
    assert set(a.files) == set(b.files)
    for key in ("residual_history_primal", "object_force_lower", "object_force_upper", "reused_predictions"):
        assert b[key].size > 0, key
    np.testing.assert_allclose(b["object_state"], a["object_state"], atol=1e-9)  # lockstep repeats simulate


def _file(tmp_path: Path) -> str:
    path = tmp_path / "a-file"
    path.write_text("not a directory")
    return str(path)


BAD = [
    ("time scale zero", ["run", "--time-scale", "0"], "--time-scale"),
    ("time scale negative", ["run", "--time-scale", "-1"], "--time-scale"),
    ("time scale nan", ["run", "--clock", "lockstep", "--time-scale", "nan"], "--time-scale"),
    ("deadline infinite", ["run", "--deadline", "inf"], "--deadline"),
    ("startup zero", ["plant", "--startup", "0"], "--startup"),
    ("unknown configuration", ["simulate", "--config", "loose"], "--config"),
    ("out is a file (run)", ["run", "--out", "{file}"], "--out"),
    ("out is a file (simulate)", ["simulate", "--out", "{file}"], "--out"),
    ("out under a file", ["run", "--out", "{file}/sub"], "--out"),
    ("out where nothing can be written", ["run", "--out", "/proc/cfot-cannot-write-here"], "--out"),
    ("agent outside the formation", ["agent", "--id", "7"], "--id"),
    ("malformed endpoint", ["coordinator", "--connect", "nonsense"], "--connect"),
    ("missing scenario file", ["run", "--scenario", "no-such-harbour.toml"], "no-such-harbour.toml"),
    ("unknown subcommand", ["sail"], "sail"),
]


@pytest.mark.parametrize("argv,named", [(argv, named) for _, argv, named in BAD], ids=[name for name, _, _ in BAD])
def test_a_bad_argument_is_one_line_naming_it_and_nothing_is_created(tmp_path, argv, named):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    argv = [a.replace("{file}", _file(tmp_path)) for a in argv]
    before = sorted(tmp_path.rglob("*"))
    done = subprocess.run([*CLI, *argv], capture_output=True, text=True, timeout=60, cwd=cwd)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and lines[0].startswith("cfot: ") and named in lines[0], done.stderr
    assert sorted(tmp_path.rglob("*")) == before, "something was created"


def test_an_unknown_key_names_the_file_and_the_valid_keys_at_every_level(tmp_path):
    base = 'name = "x"\ndt = 1.0\nspeed = 0.5\nwaypoints = [[0.0, 0.0], [20.0, 0.0]]\n'
    cases = {
        "colour": (base + 'colour = "red"\n', "valid keys are name, dt, speed, waypoints"),
        "static_obstacles[0].size": (base + "[[static_obstacles]]\nposition = [10.0, 8.0]\nradius = 0.5\nsize = 2\n", "valid keys are position, radius"),
        "[admm].rho_max": (base + "[admm]\nrho_max = 1.0\n", "valid keys are"),
        "[lines]": (base + "[lines]\nlength = 1.0\n", "valid tables are run, asv"),
    }
    for key, (text, valid) in cases.items():
        path = tmp_path / "harbour.toml"
        path.write_text(text)
        done = subprocess.run([*CLI, "simulate", "--scenario", str(path), "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and str(path) in done.stderr and key in done.stderr and valid in done.stderr, (key, done.stderr)


def test_every_subcommand_has_a_description():
    from cfot.cli import parser

    sub = next(a for a in parser()._actions if a.dest == "command")  # argparse has no public accessor
    for name, p in sub.choices.items():
        assert p.description and len(p.description) > 40, name


def test_the_launcher_passes_every_fault_flag_to_every_participant_and_each_accepts_them(tmp_path):
    """commands(): each participant's command line carries --drop, --delay, --duplicate, --reorder,
    --seed, --faults and --link-log, and each subcommand parses them back to the same options."""
    from cfot.cli import _options, parser
    from cfot.config import ProcessOptions
    from cfot.launch import commands

    faults = tmp_path / "link.toml"
    faults.write_text('[[rule]]\nreceiver = "coordinator"\ndrop = 0.5\n')
    options = ProcessOptions(run="flags", drop=0.1, delay=0.2, jitter=0.05, duplicate=0.3, reorder=0.4, seed=9, faults=str(faults), link_log=str(tmp_path / "logs"))
    argvs = commands(options, 3)
    assert set(argvs) == {"plant", "coordinator", "agent/1", "agent/2", "agent/3"}
    for name, argv in argvs.items():
        args = parser().parse_args(argv[3:])  # after python -m cfot.cli
        told = _options(args)
        for field in ("drop", "delay", "jitter", "duplicate", "reorder", "seed", "faults", "link_log"):
            assert getattr(told, field) == getattr(options, field), (name, field)
        assert told.fault_plan() == options.fault_plan()


def _fake_run(monkeypatch, tmp_path, plant: str, agent: str, coordinator: str = "import time; time.sleep(0.6)"):
    """launch() over stand-in participants (real processes): a plant, an agent and a coordinator given as Python code."""
    import cfot.launch
    from cfot.config import ProcessOptions

    py = [sys.executable, "-c"]
    monkeypatch.setattr(cfot.launch, "commands", lambda *a, **k: {"coordinator": py + [coordinator], "agent/1": py + [agent], "plant": py + [plant]})
    return lambda: cfot.launch.launch(ProcessOptions(run="fake", out=str(tmp_path)), 1, log_dir=tmp_path / "logs")


def test_a_participant_that_exits_before_the_plant_ends_the_run_is_named_at_once(monkeypatch, tmp_path):
    """As after a forged 'done': an agent exits 0 while the plant runs on. cfot run names it and stops the rest."""
    from cfot.launch import LaunchError

    launch = _fake_run(monkeypatch, tmp_path, plant="import time; time.sleep(60)", agent="import sys; print('last words of the agent', file=sys.stderr)")
    started = time.monotonic()
    with pytest.raises(LaunchError, match=r"agent/1 \(pid \d+\) exited with code 0 before the plant ended the run") as raised:
        launch()
    assert time.monotonic() - started < 10.0
    # The reason, which cfot run records as why the results are incomplete, without the log's end; the message with it.
    assert "last words" not in raised.value.reason and "last words" in raised.value.tail
    assert str(raised.value) == raised.value.reason + raised.value.tail


def test_every_participant_that_exits_before_the_plant_ends_the_run_is_named(monkeypatch, tmp_path):
    """As after a forged 'done', which every agent and the coordinator take: both are named, not the first seen only."""
    from cfot.launch import LaunchError

    launch = _fake_run(monkeypatch, tmp_path, plant="import time; time.sleep(60)", agent="import time; time.sleep(0.2)", coordinator="pass")
    with pytest.raises(LaunchError, match=r"^coordinator \(pid \d+\) and agent/1 \(pid \d+\) exited with code 0 before the plant ended the run"):
        launch()


def test_participants_that_exit_after_the_plants_last_word_end_the_run_well(monkeypatch, tmp_path):
    words = 'import time; print("cfot-progress {\\"done\\": true}", flush=True); time.sleep(1.0)'
    launch = _fake_run(monkeypatch, tmp_path, plant=words, agent="import time; time.sleep(0.3)")
    outcome = launch()
    assert outcome.plant_code == 0 and outcome.stopped is None


def test_participants_the_plant_says_had_left_before_its_last_word_are_named_though_their_exits_are_seen_after_it(monkeypatch, tmp_path):
    """As after a forged 'done' that everyone took: the plant, seeing them gone, ends the run at once,
    before their processes have closed their sessions. Its word lists who had left; they are named."""
    from cfot.launch import LaunchError

    words = 'import time; print("cfot-progress {\\"done\\": true, \\"left\\": [\\"agent/1\\"]}", flush=True); time.sleep(0.3)'
    launch = _fake_run(monkeypatch, tmp_path, plant=words, agent="import time; time.sleep(0.2)", coordinator="import time; time.sleep(0.6)")
    with pytest.raises(LaunchError, match=r"^agent/1 \(pid \d+\) exited with code 0 before the plant ended the run"):
        launch()


def test_a_lost_command_costs_one_round_and_a_loss_at_step_0_does_not_end_the_run(tmp_path):
    """The coordinator's command lost at step 0 and agent/2's at step 20, on their way to the plant (a short leg)."""
    faults = tmp_path / "faults.toml"
    faults.write_text(
        '[[rule]]\nsender = "coordinator"\nreceiver = "plant"\ntopic = "command"\nfrom = 0.0\nuntil = 0.5\ndrop = 1.0\n'
        '[[rule]]\nsender = "agent/2"\nreceiver = "plant"\ntopic = "command"\nfrom = 20.0\nuntil = 20.5\ndrop = 1.0\n'
    )
    out = tmp_path / "lossy"
    started = time.monotonic()
    done = subprocess.run(
        [*CLI, "run", "--scenario", str(short_leg(tmp_path)), "--out", str(out), "--no-figures", "--run", "lossy", "--deadline", "2",
         "--faults", str(faults), "--seed", "1"],
        capture_output=True, text=True, timeout=300,
    )
    took = time.monotonic() - started
    assert done.returncode == 0, done.stderr[-2000:]
    log = (out / "logs" / "plant.log").read_text()
    assert "step 0: no word from the coordinator, and none before: no towline force" in log
    assert "step 20: no command from agent/2: its autopilot keeps its place in the formation" in log
    results = np.load(out / "results.npz")
    assert bool(results["complete"]) and bool(results["reached_goal"]) and results["admm_iterations"].shape[0] >= 45
    assert took < 30.0, f"the run took {took:.0f} s: a lost command cost more than a round's deadline (2 s)"


def test_links_udp_gives_each_pair_one_tcp_and_one_udp_link_samples_best_effort_and_is_refused_with_secure(tmp_path):
    """cfot run --links udp: every participant listens on a tcp/ and a udp/ endpoint of one port,
    connects only to those started before it (each pair one link of each), publishes best
    effort (two links a transport) and parses back the --silence it is given; with --secure it
    is refused in one line before anything starts."""
    from cfot.cli import _options, parser
    from cfot.config import ProcessOptions
    from cfot.launch import commands, participants
    from cfot.protocol.session import ConnectionSettings, zenoh_config

    options = ProcessOptions(run="udp", silence=1.5)
    argvs = commands(options, 3, links="udp")
    names = participants(3)
    listen = {}
    for name in names:
        args = parser().parse_args(argvs[name][3:])
        assert args.best_effort and _options(args).silence == 1.5
        (tcp, udp) = args.listen
        assert tcp.startswith("tcp/127.0.0.1:") and tcp.endswith("?rel=1") and udp == tcp.replace("tcp/", "udp/").replace("rel=1", "rel=0")
        listen[name] = args.listen
        config = zenoh_config(ConnectionSettings.from_args(args))
        assert json.loads(config.get_json("transport/unicast/max_links")) == 2
    for n, name in enumerate(names):
        connect = parser().parse_args(argvs[name][3:]).connect or []
        assert connect == [e for other in names[:n] for e in listen[other]], name
    from cfot.protocol.errors import ConfigError

    with pytest.raises(ConfigError, match="--best-effort: secure mode's links are tls/ only"):
        zenoh_config(ConnectionSettings(best_effort=True, secure=str(tmp_path)), "plant")
    done = subprocess.run([*CLI, "run", "--links", "udp", "--secure", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stderr.strip() == "cfot: run: --links udp is for plain runs: secure mode's links are tls/ only"
    done = subprocess.run([*CLI, "run", "--links", "udp", "--router"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stderr.strip().startswith("cfot: run: --links udp is peer to peer only: Zenoh 1.10 keeps one link per client")
