"""Forged messages sent to a live plain-mode run (no certificates): each is refused, or ridden
out, and counted by its reason; none costs the run (issue 12).

In plain mode anyone who reaches a port can speak for anyone: a valid message claiming to be
agent/2 with the next sequence number is taken, as the real one would be (only secure mode,
tests/test_secure.py, keeps it out). What plain mode must not let a single message do is what
the issue measured: lock a sender out for the rest of the run by a seq far ahead, end the run
with a silent hang by a forged ``done``, or put the plant's state beyond the vessels' limits by
a thrust no thruster gives. Each test joins a real ``cfot run`` (lockstep, peer to
peer on loopback) as one more peer, forges from the newest real messages, and checks the run's
own record: its results, summary.json and the participants' logs. The run is the short leg
past an anchored vessel (49 steps): the forgeries fit in it, and nothing here needs Rotterdam.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from cfot.plant.vessel import ASV_LIMITS
from cfot.protocol.codec import decode
from cfot.protocol.inbox import SEQ_SKEW
from cfot.protocol.session import ConnectionSettings, zenoh_config
from cfot.config import config_from_scenario
from cfot.plant.scenario import load_scenario
from cfot.simulation import build, run as simulate
from live_run import Monitor, cfot_run, deviation, endpoints, finished, forge, short_leg

pytestmark = pytest.mark.slow

PARTICIPANTS = {"plant", "coordinator", "agent/1", "agent/2", "agent/3"}
COMMAND_READERS = ("plant", "agent/1", "agent/3")  # who takes agent/2's commands (not agent/2 itself)
RUN_S = 60.0  # s a whole attacked run may take (the short leg: 7-10 s here, attack included)
STOP_S = 5.0  # s within which cfot run must end after a forged 'done'
MAX_DEVIATION = 1e-6  # m from the plain run's positions


@pytest.fixture(scope="module")
def leg(tmp_path_factory) -> Path:
    """The short leg's scenario file, which every attacked run here runs."""
    return short_leg(tmp_path_factory.mktemp("leg"))


@pytest.fixture(scope="module")
def plain_run(leg) -> dict[str, np.ndarray]:
    """The run unattacked: cfot simulate's, which a plain lockstep cfot run repeats (tests/test_launch.py)."""
    return simulate(build(config_from_scenario(load_scenario(str(leg)))))


@contextlib.contextmanager
def attacked(out: Path, run: str, leg: Path, *extra: str) -> Iterator[tuple[subprocess.Popen, zenoh.Session, Monitor]]:
    """A plain ``cfot run`` of the scenario ``leg`` (``extra`` its flags), and the attacker's session: a peer linked to
    every participant, with a monitor of every sample. The run is killed if it is still going at the end."""
    proc = cfot_run(out, run, "--scenario", str(leg), *extra)
    try:
        listen = endpoints(proc, PARTICIPANTS)
        config = zenoh_config(ConnectionSettings(mode="peer", connect=tuple(sorted(listen.values())), multicast_scouting=False))
        with zenoh.open(config) as session:
            yield proc, session, Monitor(session, run)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _link(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())["link"]["by_participant"]


def _log(out: Path, name: str) -> str:
    return (out / "logs" / f"{name.replace('/', '')}.log").read_text()


def _now_us() -> int:
    return time.time_ns() // 1000


SLOWED_S = 0.05  # s agent/2's states are held around each forging step


def _slowed(directory: Path, steps) -> str:
    """A faults file holding the plant's states on their way to agent/2 for a moment around
    each of ``steps``: the attacker, which sees each state at once, forges before agent/2 has
    answered it (the plant is then still gathering that step, and agent/2's newest command the
    attacker copies is the one before). No deadline is near: the run is the plain run."""
    path = directory / "slowed.toml"
    rules = [f'[[rule]]\nreceiver = "agent/2"\ntopic = "state"\nfrom = {k - 1}.0\nuntil = {k + 3}.0\ndelay = {SLOWED_S}\n' for k in steps]
    path.write_text("".join(rules))
    return str(path)


def _at_step(monitor: Monitor, key: str, step: int) -> int:
    """Wait until the plant's state of ``step`` (or later) has come; its step."""
    deadline = time.monotonic() + RUN_S
    while True:
        data = monitor.last(key)
        if data is not None and decode(data, key).header.step >= step:
            return decode(data, key).header.step
        assert time.monotonic() < deadline, f"the plant's state of step {step} did not come within {RUN_S:g} s"
        time.sleep(0.002)


# The forged seqs, each sent once as a copy of agent/2's newest command: (the plant's step
# when; what; the seq; whether the inboxes refuse it).
SKEW_US = int(SEQ_SKEW * 1e6)
FORGED_SEQS = (
    (12, "10^18", lambda real: 10**18, True),
    (18, "1 s beyond the clocks' skew", lambda real: _now_us() + SKEW_US + 1_000_000, True),
    (24, "half the clocks' skew ahead", lambda real: _now_us() + SKEW_US // 2, False),
    (30, "the clock's", lambda real: _now_us(), False),  # above any seq the real agent/2 has sent
    (36, "the real one's + 1", lambda real: real + 1, False),
)


def test_a_command_with_a_seq_far_ahead_is_refused_and_the_real_agent_2_keeps_working(plain_run, leg, tmp_path):
    """Agent/2's newest command, copied with seq 10^18, then with a seq 1 s beyond the clocks'
    skew: every reader of agent/2's commands refuses each (seq_ahead), counts it and logs it.
    Then with seqs no receiver can tell from the real agent/2's (half the skew ahead of the
    clock, as a sender's clock may run; the clock's; the real one's + 1): each is taken (a copy
    of the real command, it changes nothing) and must not lock the real agent/2 out, not even
    for its next command. Agent/2 is heard at every step, and the run is the plain run."""
    run, out = "forged-seq", tmp_path / "run"
    key, state = f"cfot/{run}/agent/2/command", f"cfot/{run}/plant/state"
    with attacked(out, run, leg, "--faults", _slowed(tmp_path, [s for s, *_ in FORGED_SEQS])) as (proc, session, monitor):
        for step, _, seq, _ in FORGED_SEQS:
            _at_step(monitor, state, step)
            real = monitor.last(key)
            session.put(key, forge(real, key, {}, seq=seq(decode(real, key).header.seq)))
        results = finished(proc, out, RUN_S)
    refused = sum(1 for *_, refuse in FORGED_SEQS if refuse)
    link = _link(out)
    for name in COMMAND_READERS:
        assert link[name]["refused"] == {"seq_ahead": refused}, f"{name}'s inbox: {link[name]['refused']}"
        assert f"seq_ahead: seq {10**18} from agent/2" in _log(out, name), f"{name} did not log the refusal"
    plant_log = _log(out, "plant")
    assert "no command from agent/2" not in plant_log, "the real agent/2's commands were lost after the forgeries"
    left = deviation(results, plain_run)
    assert left <= MAX_DEVIATION, f"the run left the plain run's trajectories by {left:.3g} m"


def test_a_forged_done_ends_cfot_run_at_once_naming_the_participants_that_ended_early(leg, tmp_path):
    """The plant's newest state, copied with ``done`` true: the agents take it and exit (the
    coordinator too, unless a newer real state has come before it reads), the plant runs on.
    cfot run must stop within a few seconds, fail, and name every participant that ended on
    the forged word (as their logs say), not hang or pass."""
    run, out = "forged-done", tmp_path / "run"
    state = f"cfot/{run}/plant/state"
    with attacked(out, run, leg) as (proc, session, monitor):
        monitor.wait_for(state, 30, timeout=RUN_S)
        # seq: the clock, above the plant's newest whichever state the monitor last saw
        session.put(state, forge(monitor.last(state), state, {"done": True}, seq=_now_us()))
        sent = time.monotonic()
        try:
            _, stderr = proc.communicate(timeout=STOP_S + 10)
        except subprocess.TimeoutExpired:
            pytest.fail(f"cfot run still running {STOP_S + 10:g} s after a forged 'done': a silent hang")
        took = time.monotonic() - sent
    assert proc.returncode == 3, stderr[-2000:]
    assert took <= STOP_S, f"cfot run took {took:.1f} s to stop after a forged 'done'"
    said = next((line for line in stderr.splitlines() if line.startswith("cfot run: ")), "")
    assert "before the plant ended the run" in said, stderr[-2000:]
    named = {name for name in PARTICIPANTS if f"{name} (pid " in said}
    took = {name for name in PARTICIPANTS - {"plant"} if "the plant's last word at step" in _log(out, name)}
    assert took, "no participant took the forged 'done'"  # the agents at least (the coordinator skips a state a newer one has followed)
    assert named == took, f"named as ended early: {sorted(named)}, ended on the forged 'done': {sorted(took)}: {said}"
    results = np.load(out / "results.npz")
    assert not bool(results["complete"]), "the run was recorded as complete"


# Agent/2's newest command, copied with a thrust no thruster of Table 2 gives, for the step the
# plant is gathering: (that step; tau; tow).
OVER_LIMITS = (
    (12, [1e6, 0.0, 0.0], None),  # the issue's: 1e6 N made the plant's state infinite
    (18, [0.0, -1e4, 0.0], None),
    (24, [0.0, 0.0, 50.0], None),  # a yaw moment
    (30, [-5.0, 0.0, 0.0], [12.0, 0.0, 0.0]),  # a tow force beyond, the sum within
)


def test_a_command_over_the_thrust_limits_is_refused_on_receipt_and_the_plant_applies_only_what_the_thrusters_give(plain_run, leg, tmp_path):
    """Each forged command is refused by the plant as it comes (over_limits), counted and
    logged; agent/2's real command of that step is applied. Every thrust applied is within
    Table 2's, and the run is the plain run. (That the plant saturates whatever it applies,
    even a thrust it did not refuse, is tests/test_plant_limits.py's, in process.)"""
    run, out = "forged-thrust", tmp_path / "run"
    key, state = f"cfot/{run}/agent/2/command", f"cfot/{run}/plant/state"
    with attacked(out, run, leg, "--faults", _slowed(tmp_path, [s for s, *_ in OVER_LIMITS])) as (proc, session, monitor):
        for step, tau, tow in OVER_LIMITS:
            step = _at_step(monitor, state, step)  # the plant gathers this step's commands now
            changes = {"tau": np.array(tau)} | ({"tow": np.array(tow)} if tow is not None else {})
            session.put(key, forge(monitor.last(key), key, changes, step=step))
        results = finished(proc, out, RUN_S)
    link = _link(out)
    assert link["plant"]["refused"] == {"over_limits": len(OVER_LIMITS)}, f"the plant's inbox: {link['plant']['refused']}"
    assert "over_limits" in _log(out, "plant") and "agent/2" in _log(out, "plant")
    applied = results["asv_tau"] + results["asv_tow"]
    assert np.all(np.abs(results["asv_tow"]) <= ASV_LIMITS.force_max) and np.all(np.abs(applied) <= ASV_LIMITS.force_max)
    assert np.all(np.isfinite(results["asv_state"])) and np.all(np.isfinite(results["object_state"]))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "reached" and summary["violations"] == [], (summary["outcome"], summary["violations"])
    assert "no command from agent/2" not in _log(out, "plant"), "agent/2's real command was lost to a forged one"
    left = deviation(results, plain_run)
    assert left <= MAX_DEVIATION, f"the run left the plain run's trajectories by {left:.3g} m"
