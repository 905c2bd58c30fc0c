"""Every run ends reached, held or failed: a violation on the way fails it, and the
command says so and exits non-zero, whatever the object's distance to the goal."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from cfot.config import load_config
from cfot.outcome import Limits, judge
from cfot.simulation import build, run


@pytest.fixture(scope="module")
def rotterdam():
    config = load_config("rotterdam")
    return config, run(build(config))


def test_rotterdam_is_reached_with_no_violation(rotterdam):
    config, results = rotterdam
    verdict = judge(results, config.scenario.waypoints_array()[-1], Limits.of(config))
    assert verdict.outcome == "reached" and verdict.violations == ()


def _spoiled(results, **changes):
    spoiled = {k: np.array(v, copy=True) for k, v in results.items()}
    for key, edit in changes.items():
        edit(spoiled[key])
    return spoiled


def _onto_the_obstacle(obj):
    obj[150, :2] = [-3.0, 45.0 + 1.0]  # 1 m from the centre of Rotterdam's static obstacle of radius 0.6


def _astern(asv):
    asv[1, 200, 3] = -0.05


def _apart(asv):
    asv[1, 100, :2] = asv[0, 100, :2] + [0.1, 0.0]


def _overloaded(tension):
    tension[120, 0] = 20.5  # over F_max = 20 N


@pytest.mark.parametrize(
    "changes,violation",
    [
        ({"object_state": _onto_the_obstacle}, "object_static_clearance"),
        ({"asv_state": _astern}, "asv_surge_negative"),
        ({"asv_state": _apart}, "asv_separation"),
        ({"towline_tension": _overloaded}, "towline_tension"),
    ],
    ids=["object inside the safety distance", "an ASV astern", "two ASVs touching", "a line over its limit"],
)
def test_a_violation_on_the_way_fails_a_run_that_reached_the_goal(rotterdam, changes, violation):
    config, results = rotterdam
    verdict = judge(_spoiled(results, **changes), config.scenario.waypoints_array()[-1], Limits.of(config))
    assert verdict.outcome == "failed" and violation in verdict.violations


def test_a_run_that_stopped_safely_with_a_reason_is_held(rotterdam):
    config, results = rotterdam
    held = dict(results, reached_goal=np.array(False), held_reason=np.array("a gate narrower than the formation"))
    verdict = judge(held, config.scenario.waypoints_array()[-1], Limits.of(config))
    assert verdict == type(verdict)("held", ("not_arrived",), "a gate narrower than the formation")


def test_the_command_writes_the_verdict_and_exits_non_zero_on_failed(rotterdam, tmp_path, capsys):
    from cfot import cli

    config, results = rotterdam
    args = argparse.Namespace(no_figures=True)
    assert cli._report(results, config, tmp_path, args) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["outcome"] == "reached"
    code = cli._report(_spoiled(results, object_state=_onto_the_obstacle), config, tmp_path, args)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert code == 1 and summary["outcome"] == "failed" and "object_static_clearance" in summary["violations"]
    out = capsys.readouterr().out.splitlines()[-1]
    assert out.startswith("FAILED (") and "object_static_clearance" in out


def test_the_formation_bound_is_the_agents_and_not_judged_where_a_vessels_autopilot_drove_it(rotterdam):
    """ASV 2 pushed 5 cm off its formation point at step 120: failed (formation); the same with the plant's
    record that ASV 2's autopilot drove it over step 119 (its agent's command missing): not a violation.
    A clearance broken there still is one."""
    config, results = rotterdam
    goal = config.scenario.waypoints_array()[-1]

    def _off(asv):
        asv[1, 120, 1] += 0.05

    assert "formation" in judge(_spoiled(results, asv_state=_off), goal, Limits.of(config)).violations
    autopilot = np.zeros_like(results["reused_predictions"], dtype=bool)
    autopilot[119, 1] = True
    driven = _spoiled(results, asv_state=_off) | {"autopilot": autopilot}
    assert judge(driven, goal, Limits.of(config)).outcome == "reached"

    def _onto_another(asv):
        asv[1, 120, :2] = asv[0, 120, :2] + [0.1, 0.0]

    assert "asv_separation" in judge(_spoiled(results, asv_state=_onto_another) | {"autopilot": autopilot}, goal, Limits.of(config)).violations
