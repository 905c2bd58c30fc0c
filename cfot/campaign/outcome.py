"""A campaign run's features, figures and outcome, from the scenario and the run's results arrays.

The outcome and its violations are every run's (``cfot.outcome``); this module adds
what a campaign's table needs beside them: the scenario's features, the margins, the
cross-track error in free water, the iterations and the step times.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from cfot.outcome import Limits, judge
from cfot.plant.reference import cross_track_error
from cfot.plant.scenario import Scenario
from cfot.plant.vessel import ASV_LIMITS, OBJECT_LIMITS
from cfot.summary import asv_separation, body_offsets, clearances, hull_gap, planned_path

FREE_WATER = 10.0  # m: the cross-track error is measured where no obstacle's edge is this close to the object


def features(scenario: Scenario) -> dict[str, float | int]:
    """What a scenario is: waypoints, route length (m), largest turn (deg), speed, obstacle counts."""
    w = scenario.waypoints_array()
    d = np.diff(w, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    turns = np.abs((np.diff(heading) + np.pi) % (2 * np.pi) - np.pi)
    return {
        "n_waypoints": len(w),
        "length_m": float(np.hypot(d[:, 0], d[:, 1]).sum()),
        "max_turn_deg": float(np.degrees(turns.max())) if turns.size else 0.0,
        "speed_mps": float(scenario.speed),
        "n_static": len(scenario.static_obstacles),
        "n_moving": len(scenario.moving_obstacles),
    }


def _obstacle_edges(results: Mapping[str, np.ndarray]) -> np.ndarray:
    """Distance from the object's centre to the nearest obstacle's edge at each recorded time [K+1]."""
    obj = results["object_state"][:, :2]
    nearest = np.full(obj.shape[0], np.inf)
    for n, e, r in results["static_obstacles"]:
        nearest = np.minimum(nearest, np.hypot(obj[:, 0] - n, obj[:, 1] - e) - r)
    for track, r in zip(results["moving_obstacles"], results["moving_obstacle_radii"]):
        nearest = np.minimum(nearest, np.hypot(*(obj - track).T) - r)
    return nearest


def _percentile(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if np.size(values) else math.nan


def assess(results: Mapping[str, np.ndarray], scenario: Scenario, limits: Limits = Limits()) -> dict[str, object]:
    """The outcome, the violations (';'-joined) and the figures of one run."""
    obj, asv = results["object_state"], results["asv_state"]
    goal = scenario.waypoints_array()[-1]
    final = float(np.hypot(*(obj[-1, :2] - goal)))
    c = clearances(results)
    margins = {
        key: (None if value is None else value - (OBJECT_LIMITS if key.startswith("object") else ASV_LIMITS).safety_distance)
        for key, value in c.items()
    }
    separation = asv_separation(results)
    gap = hull_gap(results)
    formation = np.hypot(*(body_offsets(obj, asv) - results["formation_offset"]).transpose(2, 0, 1))[:, 1:]
    formation_max = float(formation.max()) if formation.size else 0.0

    verdict = judge(results, scenario.waypoints_array()[-1], limits)
    outcome, found, held = verdict.outcome, list(verdict.violations), verdict.held_reason

    free = _obstacle_edges(results) > FREE_WATER
    ct = cross_track_error(obj[free, :2], planned_path(results)) if free.any() else np.zeros(0)
    iterations = np.asarray(results["admm_iterations"])
    steps_ms = 1e3 * np.asarray(results["step_seconds"])
    row: dict[str, object] = {
        "outcome": outcome,
        "violations": ";".join(found),
        "held_reason": held,
        "duration_s": float(results["t"][-1]),
        "final_distance_m": final,
    }
    for key in ("object_static", "asv_static", "object_moving", "asv_moving"):
        row[f"{key}_clearance_m"] = c[key]
        row[f"{key}_margin_m"] = margins[key]
    row |= {
        "asv_separation_m": separation,
        "asv_separation_margin_m": separation - ASV_LIMITS.safety_distance,
        "hull_gap_m": gap,
        "formation_error_max_m": formation_max,
        "tension_max_n": float(np.max(tension)) if (tension := np.asarray(results.get("towline_tension", ()), float)).size else math.nan,
        "cross_track_free_median_m": float(np.median(ct)) if ct.size else math.nan,
        "iterations_median": _percentile(iterations, 50),
        "iterations_p99": _percentile(iterations, 99),
        "iterations_max": int(iterations.max()) if iterations.size else 0,
        "at_cap_fraction": float(np.mean(iterations >= limits.max_iterations)) if iterations.size else 0.0,
        "step_ms_median": _percentile(steps_ms, 50),
        "step_ms_p99": _percentile(steps_ms, 99),
    }
    return row
