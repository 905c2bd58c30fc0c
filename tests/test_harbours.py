"""The rules of the road in the harbours a user met (issue "Safe in any harbour"). The
harbours themselves (an obstacle on the route, inside a bend, a vessel head-on) pass
every claim of test_runs.py, where they are run; here, what only they show."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cfot.config import load_config
from cfot.outcome import Limits, judge
from cfot.simulation import build, run

pytestmark = pytest.mark.slow

HERE = Path(__file__).parent / "scenarios"


@pytest.fixture(scope="module")
def runs():
    return {}


def _run(runs, name: str, configuration: str):
    if (name, configuration) not in runs:
        config = load_config(HERE / f"{name}.toml", configuration)
        results = run(build(config))
        runs[(name, configuration)] = (config, results, judge(results, config.scenario.waypoints_array()[-1], Limits.of(config)))
    return runs[(name, configuration)]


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


CLEARANCES = ("object_static_clearance", "asv_static_clearance", "object_moving_clearance", "asv_moving_clearance", "asv_separation", "hull_contact")


def test_a_slow_vessel_is_not_crossed_just_ahead_of_its_bow(runs):
    """A vessel crossing from port at 40 deg, slow enough that the transport could cross ahead of it:
    the run reaches the goal or holds, and neither the object nor an ASV comes within its safety
    distance of the vessel (the controllers never cross a sailing vessel's bow within their reach,
    so the passage must not plan to)."""
    config, r, verdict = _run(runs, "bow_crossing", "constant")
    assert verdict.outcome in ("reached", "held"), verdict.violations
    assert not set(verdict.violations) & set(CLEARANCES), verdict.violations
