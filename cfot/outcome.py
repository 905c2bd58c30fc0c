"""How a run ended: ``reached``, ``held`` or ``failed``, with the violations that make it fail.

Every way of running judges alike (``cfot simulate``, ``cfot run``, the campaign):

- ``reached``: the object arrived within the goal tolerance, at rest, with no violation;
- ``failed``: it did not arrive, or anything in ``VIOLATIONS`` happened on the way;
- ``held``: it stopped safely and said why: its results hold ``held_reason`` (a string)
  and it has no violation other than not arriving.

Limits are the code's: the safety distances, the velocity and thrust limits of
Table 2 in ``cfot.plant.vessel`` (``ASV_LIMITS``, ``OBJECT_LIMITS``), the line's F_max
(``AllocationSettings.tension_max``: every towline's tension in [0, F_max]), the formation
tolerance eps_con of ``AsvSettings``, the ADMM cap of ``AdmmSettings``. The formation bound
(2 eps_con, constant configuration) is the agents' to hold: a step in which an ASV's own
autopilot drove it, its agent's command missing (``autopilot`` in results.npz), is not
judged against it; every clearance, the hull gap and the limits are judged on every step.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from cfot.plant.catenary import TENSION_MAX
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
    "towline_tension",
    "object_velocity",
    "formation",
)
TOL = 1e-6  # numerical slack on limits the plant's states meet to rounding (as tests/test_runs.py)


@dataclass(frozen=True)
class Limits:
    """What a run is judged against."""

    configuration: str = "constant"
    goal_tolerance: float = 0.5  # m, RunSettings.goal_tolerance
    eps_con: float = 0.01  # m, the larger of AsvSettings.formation_tolerance
    max_iterations: int = 20  # AdmmSettings.max_iterations
    tension_max: float = TENSION_MAX  # N, AllocationSettings.tension_max (F_max, Table 2)

    @classmethod
    def of(cls, config) -> "Limits":
        """The limits of a ``Config``."""
        return cls(config.configuration, config.run.goal_tolerance, float(max(config.asv.formation_tolerance)), config.admm.max_iterations, config.allocation.tension_max)


@dataclass(frozen=True)
class Verdict:
    """A run's outcome (one of OUTCOMES), its violations (of VIOLATIONS) and why it held."""

    outcome: str
    violations: tuple[str, ...]
    held_reason: str = ""


def judge(results: Mapping[str, np.ndarray], goal: np.ndarray, limits: Limits = Limits()) -> Verdict:
    """The verdict on a run from its results arrays and the goal (the last waypoint)."""
    obj, asv = results["object_state"], results["asv_state"]
    final = float(np.hypot(*(obj[-1, :2] - np.asarray(goal, float))))
    c = clearances(results)
    found = []
    if not (bool(results.get("reached_goal", False)) and final <= limits.goal_tolerance):
        found.append("not_arrived")
    for key in ("object_static", "asv_static", "object_moving", "asv_moving"):
        safety = (OBJECT_LIMITS if key.startswith("object") else ASV_LIMITS).safety_distance
        if c[key] is not None and c[key] - safety < -TOL:
            found.append(f"{key}_clearance")
    if asv_separation(results) < ASV_LIMITS.safety_distance - TOL:
        found.append("asv_separation")
    if hull_gap(results) <= 0.0:
        found.append("hull_contact")
    nu = asv[:, :, 3:]
    if np.any(nu[..., 0] < -TOL):
        found.append("asv_surge_negative")
    if np.any(nu < np.asarray(ASV_LIMITS.velocity_min) - TOL) or np.any(nu > np.asarray(ASV_LIMITS.velocity_max) + TOL):
        found.append("asv_velocity")
    thrust = results["asv_tau"] + results["asv_tow"]
    if np.any(np.abs(thrust) > np.asarray(ASV_LIMITS.force_max) + TOL):
        found.append("asv_thrust")
    tension = np.asarray(results.get("towline_tension", np.zeros(0)), float)
    if tension.size and (float(tension.min()) < -TOL or float(tension.max()) > limits.tension_max + TOL):
        found.append("towline_tension")
    nu_obj = obj[:, 3:]
    if np.any(nu_obj < np.asarray(OBJECT_LIMITS.velocity_min) - TOL) or np.any(nu_obj > np.asarray(OBJECT_LIMITS.velocity_max) + TOL):
        found.append("object_velocity")
    formation = np.hypot(*(body_offsets(obj, asv) - results["formation_offset"]).transpose(2, 0, 1))[:, 1:]
    if "autopilot" in results:  # an ASV its autopilot drove (its agent silent) is not held to the agents' bound
        formation = formation[~np.asarray(results["autopilot"], bool).T]
    if limits.configuration == "constant" and formation.size and float(formation.max()) > 2 * limits.eps_con:
        found.append("formation")
    held = str(np.asarray(results["held_reason"])) if "held_reason" in results else ""
    if found and found != ["not_arrived"]:
        outcome = "failed"
    elif held:
        outcome = "held"
    else:
        outcome = "failed" if found else "reached"
    return Verdict(outcome, tuple(found), held)
