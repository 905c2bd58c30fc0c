"""The figures of a run (summary.json): what the issue's "done" claims are checked against."""

from __future__ import annotations

from typing import Mapping

import numpy as np

from cfot.plant.formation import TowGeometry, hull_polygon, polygon_distance
from cfot.plant.reference import cross_track_error
from cfot.plant.vessel import ASV_LIMITS, CYBERSHIP_II, OBJECT_LIMITS, wrap_angle
from cfot.solver_record import of_results, summary_of


def body_offsets(object_state: np.ndarray, asv_state: np.ndarray) -> np.ndarray:
    """Each ASV's position in the object's body frame [N, K+1, 2]."""
    c, s = np.cos(object_state[:, 2]), np.sin(object_state[:, 2])
    d = asv_state[:, :, :2] - object_state[None, :, :2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def clearances(results: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Smallest distance from an obstacle's edge to the object's and to the ASVs' centres (m)."""
    obj = results["object_state"][:, :2]
    asv = results["asv_state"][:, :, :2]
    out = {"object_static": np.inf, "asv_static": np.inf, "object_moving": np.inf, "asv_moving": np.inf}
    for n, e, r in results["static_obstacles"]:
        c = np.array([n, e])
        out["object_static"] = min(out["object_static"], float(np.min(np.hypot(*(obj - c).T)) - r))
        out["asv_static"] = min(out["asv_static"], float(np.min(np.hypot(asv[..., 0] - n, asv[..., 1] - e)) - r))
    for track, r in zip(results["moving_obstacles"], results["moving_obstacle_radii"]):
        out["object_moving"] = min(out["object_moving"], float(np.min(np.hypot(*(obj - track).T)) - r))
        d = np.hypot(asv[..., 0] - track[None, :, 0], asv[..., 1] - track[None, :, 1])
        out["asv_moving"] = min(out["asv_moving"], float(d.min() - r))
    return {k: (None if np.isinf(v) else v) for k, v in out.items()}


def asv_separation(results: Mapping[str, np.ndarray]) -> float:
    asv = results["asv_state"][:, :, :2]
    best = np.inf
    for i in range(asv.shape[0]):
        for j in range(i + 1, asv.shape[0]):
            best = min(best, float(np.min(np.hypot(*(asv[i] - asv[j]).T))))
    return best


def hull_gap(results: Mapping[str, np.ndarray], geometry: TowGeometry = TowGeometry()) -> float:
    """Smallest distance between an ASV's hull and the object's hull over the run (m)."""
    obj = results["object_state"]
    asv = results["asv_state"]
    best = np.inf
    for k in range(obj.shape[0]):
        o = hull_polygon(obj[k], geometry.object_length, geometry.object_width)
        for i in range(asv.shape[0]):
            a = hull_polygon(asv[i, k], CYBERSHIP_II.length, CYBERSHIP_II.width)
            best = min(best, polygon_distance(o, a))
    return best


def planned_path(results: Mapping[str, np.ndarray]) -> np.ndarray:
    """The object's reference path as the run planned it (the passage, round the obstacles): its samples, repeats dropped."""
    ref = np.asarray(results["reference"], float)
    keep = np.concatenate([[True], np.any(np.diff(ref, axis=0) != 0.0, axis=1)])
    path = ref[keep]
    return path if len(path) >= 2 else np.vstack([path, path + 1e-9])


def summarise(results: Mapping[str, np.ndarray], waypoints: np.ndarray, meta: Mapping[str, object] | None = None) -> dict:
    obj = results["object_state"]
    asv = results["asv_state"]
    thrust = results["asv_tau"] + results["asv_tow"]
    offsets = body_offsets(obj, asv)
    formation_error = np.hypot(*(offsets - results["formation_offset"]).transpose(2, 0, 1))
    heading = wrap_angle(asv[:, :, 2] - obj[None, :, 2])
    side = [0, 1, 2, 3]
    ct = cross_track_error(obj[:, :2], planned_path(results))  # from the path planned, not the waypoints' polyline
    steps = results["step_seconds"]
    iters = results["admm_iterations"]
    lo = results.get("object_force_lower")
    hi = results.get("object_force_upper")
    summary = {
        "steps": int(iters.shape[0]),
        "duration_s": float(results["t"][-1]),
        "reached_goal": bool(results.get("reached_goal", False)),
        "final_distance_to_goal_m": float(np.hypot(*(obj[-1, :2] - waypoints[-1]))),
        "cross_track_error_m": {"median": float(np.median(ct)), "max": float(ct.max())},
        "clearance_m": clearances(results),
        "safety_distance_m": {"object": OBJECT_LIMITS.safety_distance, "asv": ASV_LIMITS.safety_distance},
        "asv_separation_min_m": asv_separation(results),
        "hull_gap_min_m": hull_gap(results),
        "formation_error_m": {"max": float(formation_error[:, 1:].max()), "median": float(np.median(formation_error[:, 1:]))},
        "heading_difference_deg": {"max": float(np.degrees(np.abs(heading).max()))},
        "asv_thrust_max_abs": np.abs(thrust).max(axis=(0, 1)).tolist(),
        "asv_thrust_limit": list(ASV_LIMITS.force_max),
        "asv_velocity_min": asv[:, :, 3:].min(axis=(0, 1)).tolist(),
        "asv_velocity_max": asv[:, :, 3:].max(axis=(0, 1)).tolist(),
        "object_velocity_min": obj[:, 3:].min(axis=0).tolist(),
        "object_velocity_max": obj[:, 3:].max(axis=0).tolist(),
        "object_force_min": results["object_tau"].min(axis=0).tolist(),
        "object_force_max": results["object_tau"].max(axis=0).tolist(),
        "object_force_limits": [None if lo is None else np.asarray(lo).tolist(), None if hi is None else np.asarray(hi).tolist()],
        "towline_tension_max_n": float(results["towline_tension"].max()),
        "towline_tension_min_n": float(results["towline_tension"].min()),
        "side_span_m": [float(results["towline_span"][:, side].min()), float(results["towline_span"][:, side].max())],
        "side_angle_deg": [float(np.degrees(results["towline_angle"][:, side].min())), float(np.degrees(results["towline_angle"][:, side].max()))],
        "admm_iterations": {
            "median": float(np.median(iters)),
            "p90": float(np.percentile(iters, 90)),
            "max": int(iters.max()),
            "histogram": {str(int(v)): int(c) for v, c in zip(*np.unique(iters, return_counts=True))},
        },
        "step_ms": {
            "median": float(1e3 * np.median(steps)),
            "p90": float(1e3 * np.percentile(steps, 90)),
            "p99": float(1e3 * np.percentile(steps, 99)),
        },
        "damping": str(results["damping"]),
    }
    if "towline_snaps" in results:  # the coupled plant's lines
        summary["towline_tension_peak_n"] = float(np.max(results["towline_tension_peak"]))
        summary["snap_loads"] = np.sum(results["towline_snaps"], axis=0).astype(int).tolist()
    summary["complete"] = bool(results.get("complete", True))
    summary["stop_reason"] = str(results.get("stop_reason", ""))
    if "reused_predictions" in results:
        summary["reused_predictions"] = int(np.sum(results["reused_predictions"]))
    summary["solver_faults"] = summary_of(of_results(results))
    if "autopilot" in results:  # the steps each ASV's autopilot drove, and the formation error on the others
        autopilot = np.asarray(results["autopilot"], bool).T  # [N, K]
        by_agents = formation_error[:, 1:][~autopilot]
        summary["autopilot_steps"] = autopilot.sum(axis=1).tolist()
        summary["formation_error_commanded_m"] = {"max": float(by_agents.max()) if by_agents.size else 0.0}
    if meta:
        summary.update(meta)
    return summary
