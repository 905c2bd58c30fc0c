"""Harbours of the kinds a user met that the transport does not yet pass (issue "Safe in
any harbour"): each run is judged as every run is (cfot.outcome) and must be reached,
with no violation. They fail today, with the violations measured below, and are marked
as expected failures (strict: the mark must go, and the harbour join test_runs.py's
cases, when one passes). Passing harbours of other kinds are in test_runs.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cfot.config import load_config
from cfot.outcome import Limits, judge
from cfot.simulation import build, run

pytestmark = pytest.mark.slow

HERE = Path(__file__).parent / "scenarios"
FAILING = {
    # measured at b7130b0, both configurations (cfot simulate on the file, summary.json)
    "on_route": "the object comes 0.06 m inside its 2.51 m safety distance of the anchored vessel on the route",
    "inside_bend": "the object comes 0.05 m (constant) and 0.02 m (towline) inside its safety distance of the "
    "obstacle in the bend, and its yaw rate reaches 0.24 rad/s, over Table 2's 10 deg/s",
    "head_on": "the object comes 0.20 m inside its safety distance of the vessel met head-on, which it passes "
    "starboard to starboard (2.9 m to its starboard at the closest approach), not port to port",
}


@pytest.fixture(scope="module")
def runs():
    return {}


def _run(runs, name: str, configuration: str):
    if (name, configuration) not in runs:
        config = load_config(HERE / f"{name}.toml", configuration)
        results = run(build(config))
        runs[(name, configuration)] = (config, results, judge(results, config.scenario.waypoints_array()[-1], Limits.of(config)))
    return runs[(name, configuration)]


@pytest.mark.parametrize("configuration", ["constant", "towline"])
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=why)) for n, why in FAILING.items()])
def test_the_harbour_is_reached_with_no_violation(runs, name, configuration):
    _, _, verdict = _run(runs, name, configuration)
    assert verdict.outcome == "reached", f"{verdict.outcome}: {', '.join(verdict.violations)}"


@pytest.mark.xfail(strict=True, reason=FAILING["head_on"])
def test_a_vessel_met_head_on_is_passed_port_to_port_clear_of_the_safety_distance(runs):
    """COLREG rule 14: the transport alters to starboard; at the closest approach the other vessel is on its port side."""
    config, r, verdict = _run(runs, "head_on", "constant")
    track = r["moving_obstacles"][0]
    obj = r["object_state"]
    rel = track - obj[:, :2]
    k = int(np.argmin(np.hypot(*rel.T)))
    c, s = np.cos(obj[k, 2]), np.sin(obj[k, 2])
    starboard = -s * rel[k, 0] + c * rel[k, 1]  # the other vessel's body-frame y: > 0 to starboard
    assert starboard < 0.0, "the vessel met head-on was passed starboard to starboard"
    assert "object_moving_clearance" not in verdict.violations and "asv_moving_clearance" not in verdict.violations
