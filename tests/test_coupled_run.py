"""The coupled plant in a distributed run: ``cfot run --plant coupled`` (lockstep) repeats
``cfot simulate``, in a current, its onboard loops and snap-load records included."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from cfot.config import load_config
from cfot.outcome import Limits, judge
from cfot.simulation import build, run

SHORT_TOW = """\
name = "short_tow"
dt = 1.0
speed = 0.5
waypoints = [[0.0, 0.0], [5.0, 0.5]]
[environment]
current_speed = 0.05
current_direction = 0.0
"""


@pytest.mark.slow
def test_a_distributed_coupled_run_in_a_current_repeats_the_one_process_run(tmp_path):
    """Towline configuration, coupled plant, a 0.05 m/s current flowing north: every process
    of its own gives the one-process trajectories to within 1e-6 m, the same negotiation and
    the same tension peaks and snap loads."""
    scenario = tmp_path / "short_tow.toml"
    scenario.write_text(SHORT_TOW)
    in_process = run(build(load_config(str(scenario), "towline", "coupled")))
    out = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "cfot.cli", "run", "--scenario", str(scenario), "--config", "towline", "--plant", "coupled",
         "--out", str(out), "--no-figures", "--quiet", "--run", "coupled-eq"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    # 0 reached, 1 failed (a verdict: in a current an ASV may end astern by mm/s at rest, README), not a crash
    assert done.returncode in (0, 1), done.stderr[-2000:]
    d = np.load(out / "results.npz")
    r = in_process
    assert bool(d["reached_goal"]) and bool(r["reached_goal"])
    assert d["object_state"].shape == r["object_state"].shape
    assert np.abs(d["object_state"][:, :2] - r["object_state"][:, :2]).max() <= 1e-6
    assert np.abs(d["asv_state"][:, :, :2] - r["asv_state"][:, :, :2]).max() <= 1e-6
    np.testing.assert_array_equal(d["admm_iterations"], r["admm_iterations"])
    np.testing.assert_allclose(d["towline_tension_peak"], r["towline_tension_peak"], atol=1e-6)
    np.testing.assert_array_equal(d["towline_snaps"], r["towline_snaps"])
    config = load_config(str(scenario), "towline", "coupled")
    goal = config.scenario.waypoints_array()[-1]
    assert judge(d, goal, Limits.of(config)).violations == judge(r, goal, Limits.of(config)).violations
