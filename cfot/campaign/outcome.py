"""A campaign run's features, figures and outcome, from the scenario and the run's results arrays.

Outcomes (``OUTCOMES``):

- ``reached``: the object arrived within the goal tolerance, at rest, with no violation;
- ``failed``: it did not arrive, or anything in ``VIOLATIONS`` happened on the way;
- ``held``: it stopped safely and said why. Nothing produces this yet: a run whose
  results hold the key ``held_reason`` (a string array) and that has no violation
  other than not arriving is ``held``, with that reason.

Limits are the code's: the safety distances, the velocity and thrust limits of
Table 2 in ``plant.vessel`` (``ASV_LIMITS``, ``OBJECT_LIMITS``), the formation
tolerance eps_con of ``AsvSettings``, the ADMM cap of ``AdmmSettings``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from cfot.plant.reference import cross_track_error
from cfot.plant.scenario import Scenario
from cfot.plant.vessel import ASV_LIMITS, OBJECT_LIMITS
from cfot.summary import asv_separation, body_offsets, clearances, hull_gap

OUTCOMES = ("reached", "failed", "held")
VIOLATIONS = (
    "not_arrived",
    "object_static_clearance",
    "asv_static_clearance",
    "object_moving_clearance",
    "asv_moving_clearance",
    "asv_separation",
    "hull_contact",
    "asv_surge_negative",
    "asv_velocity",
    "asv_thrust",
    "object_velocity",
    "formation",
)
TOL = 1e-6  # numerical slack on limits the plant's states meet to rounding (as tests/test_runs.py)
FREE_WATER = 10.0  # m: the cross-track error is measured where no obstacle's edge is this close to the object


@dataclass(frozen=True)
class Limits:
    """What a run is judged against."""

    configuration: str = "constant"
    goal_tolerance: float = 0.5  # m, RunSettings.goal_tolerance
    eps_con: float = 0.01  # m, the larger of AsvSettings.formation_tolerance
    max_iterations: int = 20  # AdmmSettings.max_iterations

    @classmethod
    def of(cls, config) -> "Limits":
        """The limits of a ``Config``."""
        return cls(config.configuration, config.run.goal_tolerance, float(max(config.asv.formation_tolerance)), config.admm.max_iterations)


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
    nu = asv[:, :, 3:]
    thrust = results["asv_tau"] + results["asv_tow"]
    formation = np.hypot(*(body_offsets(obj, asv) - results["formation_offset"]).transpose(2, 0, 1))[:, 1:]
    formation_max = float(formation.max()) if formation.size else 0.0

    found = []
    if not (bool(results.get("reached_goal", False)) and final <= limits.goal_tolerance):
        found.append("not_arrived")
    for key in ("object_static", "asv_static", "object_moving", "asv_moving"):
        if margins[key] is not None and margins[key] < -TOL:
            found.append(f"{key}_clearance")
    if separation < ASV_LIMITS.safety_distance - TOL:
        found.append("asv_separation")
    if gap <= 0.0:
        found.append("hull_contact")
    if np.any(nu[..., 0] < -TOL):
        found.append("asv_surge_negative")
    if np.any(nu < np.asarray(ASV_LIMITS.velocity_min) - TOL) or np.any(nu > np.asarray(ASV_LIMITS.velocity_max) + TOL):
        found.append("asv_velocity")
    if np.any(np.abs(thrust) > np.asarray(ASV_LIMITS.force_max) + TOL):
        found.append("asv_thrust")
    nu_obj = obj[:, 3:]
    if np.any(nu_obj < np.asarray(OBJECT_LIMITS.velocity_min) - TOL) or np.any(nu_obj > np.asarray(OBJECT_LIMITS.velocity_max) + TOL):
        found.append("object_velocity")
    if limits.configuration == "constant" and formation_max > 2 * limits.eps_con:
        found.append("formation")

    held = str(np.asarray(results["held_reason"])) if "held_reason" in results else ""
    if found and found != ["not_arrived"]:
        outcome = "failed"
    elif held:
        outcome = "held"
    else:
        outcome = "failed" if found else "reached"

    free = _obstacle_edges(results) > FREE_WATER
    ct = cross_track_error(obj[free, :2], scenario.waypoints_array()) if free.any() else np.zeros(0)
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
        "cross_track_free_median_m": float(np.median(ct)) if ct.size else math.nan,
        "iterations_median": _percentile(iterations, 50),
        "iterations_p99": _percentile(iterations, 99),
        "iterations_max": int(iterations.max()) if iterations.size else 0,
        "at_cap_fraction": float(np.mean(iterations >= limits.max_iterations)) if iterations.size else 0.0,
        "step_ms_median": _percentile(steps_ms, 50),
        "step_ms_p99": _percentile(steps_ms, 99),
    }
    return row
