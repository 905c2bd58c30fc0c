"""PNG figures of one run, after Figures 7-19 of the paper (Section 4.2).

Input is the run's ``results.npz`` read as a mapping of arrays: model-scale SI
units, angles in radians, states ``[north, east, yaw, u, v, r]``. Maps are drawn
north up and east to the right (x axis = east, y axis = north, equal aspect).
Angles and yaw rates are shown in degrees.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no screen: figures are only written to files

import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle, Patch, Polygon  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from cfot.legible import LABEL_BOX, curve_legend, legend_outside, place_labels, same_place, show_coinciding  # noqa: E402

DPI = 120
ASV_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown")
OBJECT_COLOUR = "black"
OBSTACLE_COLOUR = "tab:red"
TRIANGLE_LINE_NAMES = ("ASV1 fore", "ASV1 aft", "ASV2 fore", "ASV2 aft", "ASV3 stern")
# each line in a shade of its ASV's colour, and none red: red is for limits
TOWLINE_COLOURS = ("tab:blue", "tab:cyan", "tab:orange", "tab:brown", "tab:green", "tab:purple",
                   "tab:olive", "tab:pink", "tab:grey")
N_SNAPSHOTS = 6


@dataclass(frozen=True)
class Limits:
    """The limit lines drawn on the figures; a ``None`` range is not drawn."""

    asv_thrust: tuple[float, float, float] = (10.0, 10.0, 2.0)
    """Bound on |asv_tau + asv_tow| per ASV: surge (N), sway (N), moment (N m)."""
    asv_velocity_max: tuple[float, float, float] = (0.7, 0.7, 0.349)
    """Upper ASV velocity: u (m/s), v (m/s), r (rad/s)."""
    asv_velocity_min: tuple[float, float, float] = (0.0, -0.7, -0.349)
    """Lower ASV velocity: u (m/s), v (m/s), r (rad/s)."""
    object_velocity_max: tuple[float, float, float] = (0.7, 0.7, 0.1745)
    """Upper object velocity: u (m/s), v (m/s), r (rad/s)."""
    object_velocity_min: tuple[float, float, float] = (0.0, -0.7, -0.1745)
    """Lower object velocity: u (m/s), v (m/s), r (rad/s)."""
    object_force_min: tuple[float, float, float] | None = None
    """Lower object force: surge (N), sway (N), moment (N m); None: not drawn."""
    object_force_max: tuple[float, float, float] | None = None
    """Upper object force: surge (N), sway (N), moment (N m); None: not drawn."""
    tension_max: float = 20.0
    """Largest towline tension (N)."""
    span_range: tuple[float, float] | None = None
    """Allowed horizontal towline span (m), e.g. (0.74, 0.77); None: not drawn."""
    angle_range_deg: tuple[float, float] | None = None
    """Allowed side-towline angle (deg), e.g. (20, 30); None: not drawn."""
    object_safety: float = 2.51
    """Safety distance of the object to an obstacle's edge (m)."""
    asv_safety: float = 0.6275
    """Safety distance of an ASV to an obstacle's edge (m)."""
    asv_length: float = 1.255
    """ASV hull length (m)."""
    asv_width: float = 0.29
    """ASV hull width (m)."""
    object_length: float = 2.51
    """Object hull length (m)."""
    object_width: float = 0.58
    """Object hull width (m)."""


# Expected shape of each required array; letters are sizes shared between arrays
# (K steps, N ASVs, M towlines), "*" is a free size, a number must match exactly.
_SHAPES: dict[str, tuple[str | int, ...]] = {
    "t": ("K+1",),
    "object_state": ("K+1", 6),
    "asv_state": ("N", "K+1", 6),
    "asv_tau": ("N", "K", 3),
    "asv_tow": ("N", "K", 3),
    "object_tau": ("K", 3),
    "towline_tension": ("K", "M"),
    "towline_span": ("K", "M"),
    "towline_angle": ("K", "M"),
    "formation_offset": ("N", "K+1", 2),
    "admm_iterations": ("K",),
    "step_seconds": ("K",),
    "reference": ("*", 2),
    "static_obstacles": ("*", 3),
    "moving_obstacles": ("Q", "K+1", 2),
    "moving_obstacle_radii": ("Q",),
}
# Drawn when present: ADMM residual norms per iteration at the hardest step.
_OPTIONAL_KEYS = ("towline_tension_peak", "towline_snaps",  # the coupled plant's: peaks within each sample, snap loads
                  "residual_history_primal", "residual_history_dual", "residual_history_step",
                  "primal_tolerance", "dual_tolerance")


def validated(results: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Float copies of the required (and present optional) arrays, shapes checked."""
    missing = [key for key in _SHAPES if key not in results]
    if missing:
        raise KeyError(f"results lack the required array(s) {', '.join(missing)}")
    run = {key: np.asarray(results[key], dtype=float) for key in _SHAPES}
    n_steps = run["t"].shape[0] - 1 if run["t"].ndim == 1 else 0
    sizes: dict[str, int] = {"K+1": n_steps + 1, "K": n_steps}
    for key, expected in _SHAPES.items():
        shape = run[key].shape
        fits = n_steps >= 1 and len(shape) == len(expected) and all(
            want == "*" or (size == want if isinstance(want, int) else sizes.setdefault(want, size) == size)
            for size, want in zip(shape, expected)
        )
        if not fits:
            raise ValueError(
                f"results[{key!r}] has shape {shape}, expected {expected} "
                f"with K = {n_steps} steps (from 't', at least 1) and sizes {sizes}"
            )
    run.update({key: np.asarray(results[key], dtype=float) for key in _OPTIONAL_KEYS if key in results})
    return run


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angle wrapped into [-pi, pi)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def asv_label(i: int) -> str:
    return f"ASV {i + 1}"


def asv_colour(i: int) -> str:
    return ASV_COLOURS[i % len(ASV_COLOURS)]


def _line_names(n_lines: int) -> tuple[str, ...]:
    if n_lines == len(TRIANGLE_LINE_NAMES):
        return TRIANGLE_LINE_NAMES
    return tuple(f"line {j + 1}" for j in range(n_lines))


def hull_in_map(north: float, east: float, yaw: float, length: float, width: float) -> np.ndarray:
    """Pointed-bow hull outline as (east, north) vertices, for a map plot."""
    x_body = np.array([0.5, 0.25, -0.5, -0.5, 0.25]) * length  # forward
    y_body = np.array([0.0, 0.5, 0.5, -0.5, -0.5]) * width  # starboard
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack((east + x_body * s + y_body * c, north + x_body * c - y_body * s))


def _distance_to_path(points_ne: np.ndarray, path_ne: np.ndarray) -> np.ndarray:
    """Distance of each point [P,2] to the polyline [R,2] (to its point if R = 1)."""
    if path_ne.shape[0] == 0:
        return np.full(points_ne.shape[0], np.nan)
    if path_ne.shape[0] == 1:
        return np.linalg.norm(points_ne - path_ne[0], axis=1)
    start, segment = path_ne[:-1], np.diff(path_ne, axis=0)  # [R-1,2]
    length_sq = np.maximum(np.sum(segment**2, axis=1), 1e-300)
    rel = points_ne[:, None, :] - start[None, :, :]  # [P,R-1,2]
    fraction = np.clip(np.sum(rel * segment, axis=2) / length_sq, 0.0, 1.0)
    gap = rel - fraction[..., None] * segment
    return np.min(np.linalg.norm(gap, axis=2), axis=1)


def _limit_lines(ax, low: float | None, high: float | None, label: str, style: str = "--") -> None:
    for k, value in enumerate(v for v in (low, high) if v is not None):
        ax.axhline(value, color="tab:red", ls=style, lw=1.0, label=label if k == 0 else None)


# ---------------------------------------------------------------- the figures
def draw_harbour(ax, run, limits: Limits) -> None:
    """What stands still on the map: the reference path, the static obstacles with the
    object's safety ring about each, and the moving obstacles' tracks (Figure 7, the animation)."""
    ref, statics, movers = run["reference"], run["static_obstacles"], run["moving_obstacles"]
    ax.plot(ref[:, 1], ref[:, 0], color="grey", ls="--", lw=1.2, label="reference path")
    for north, east, radius in statics:
        ax.add_patch(Circle((east, north), radius, color="dimgrey", alpha=0.6))
        ax.add_patch(Circle((east, north), radius + limits.object_safety, fill=False, ls="--", ec="dimgrey"))
    for q in range(movers.shape[0]):
        ax.plot(movers[q, :, 1], movers[q, :, 0], color=OBSTACLE_COLOUR, ls=":", lw=1.2)


def _fig07_trajectories(run, limits: Limits, ax) -> None:
    t, obj, asv = run["t"], run["object_state"], run["asv_state"]
    movers, radii = run["moving_obstacles"], run["moving_obstacle_radii"]
    draw_harbour(ax, run, limits)
    ax.plot(obj[:, 1], obj[:, 0], color=OBJECT_COLOUR, lw=1.5, label="object", zorder=3)
    for i in range(asv.shape[0]):
        ax.plot(asv[i, :, 1], asv[i, :, 0], color=asv_colour(i), lw=1.0, label=asv_label(i), zorder=3)
    snapshots = np.unique(np.linspace(0, t.size - 1, N_SNAPSHOTS).round().astype(int))
    labels = []  # placed once the layout is known, by place_labels
    for k in snapshots:
        north, east, yaw = obj[k, :3]
        ax.add_patch(Polygon(hull_in_map(north, east, yaw, limits.object_length, limits.object_width),
                             fc="lightgrey", ec=OBJECT_COLOUR, lw=0.8))
        for i in range(asv.shape[0]):
            hull = hull_in_map(*asv[i, k, :3], limits.asv_length, limits.asv_width)
            ax.add_patch(Polygon(hull, fc=asv_colour(i), ec="black", lw=0.5, alpha=0.6))
        labels.append(ax.annotate(f"t = {t[k]:.0f} s", (east, north), xytext=(0, 0), textcoords="offset points",
                                  fontsize=8, bbox=LABEL_BOX))
    for q in range(movers.shape[0]):
        # an obstacle that has not moved between snapshots is drawn, and labelled, once
        for ks in same_place(movers[q, snapshots], snapshots, 0.5 * radii[q]):
            centre_en = (movers[q, ks[0], 1], movers[q, ks[0], 0])
            ax.add_patch(Circle(centre_en, radii[q], fc=OBSTACLE_COLOUR, alpha=0.35))
            when = ", ".join(f"{t[k]:.0f}" for k in ks)
            labels.append(ax.annotate(f"{when} s", centre_en, xytext=(0, 0), textcoords="offset points",
                                      fontsize=7, color=OBSTACLE_COLOUR, bbox=LABEL_BOX))
    handles, _ = ax.get_legend_handles_labels()
    handles += [
        Patch(fc="dimgrey", alpha=0.6, label="static obstacle"),
        Line2D([], [], color="dimgrey", ls="--", label="object safety ring"),
        Line2D([], [], color=OBSTACLE_COLOUR, ls=":", label="moving obstacle track"),
        Patch(fc=OBSTACLE_COLOUR, alpha=0.35, label="moving obstacle at snapshot"),
        Patch(fc="lightgrey", ec=OBJECT_COLOUR, label="hulls at snapshot times"),
    ]
    ax.legend(handles=handles, fontsize=7, loc="best")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.grid(alpha=0.3)
    return lambda renderer: place_labels(ax, labels, renderer)


def _obstacle_tracks(run) -> list[tuple[str, np.ndarray, float]]:
    """(label, centre north-east [K+1,2], radius) for every static and moving obstacle."""
    steps = run["t"].size
    tracks = [(f"static obstacle {s + 1}", np.tile(o[:2], (steps, 1)), o[2])
              for s, o in enumerate(run["static_obstacles"])]
    tracks += [(f"moving obstacle {q + 1}", run["moving_obstacles"][q], run["moving_obstacle_radii"][q])
               for q in range(run["moving_obstacles"].shape[0])]
    return tracks


def _fig08_clearances(run, limits: Limits, fig) -> None:
    t, tracks = run["t"], _obstacle_tracks(run)
    if not tracks:
        ax = fig.add_subplot()
        ax.text(0.5, 0.5, "no obstacles in this run", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
        return
    axes = fig.subplots(len(tracks), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (label, centre_ne, radius) in zip(axes, tracks):
        edge = np.linalg.norm(run["object_state"][:, :2] - centre_ne, axis=1) - radius
        curves = [ax.plot(t, edge, color=OBJECT_COLOUR, label="object")[0]]
        for i, states in enumerate(run["asv_state"]):
            curves += ax.plot(t, np.linalg.norm(states[:, :2] - centre_ne, axis=1) - radius,
                              color=asv_colour(i), label=asv_label(i))
        ax.axhline(limits.object_safety, color=OBJECT_COLOUR, ls="--", lw=1.0, label="object safety")
        ax.axhline(limits.asv_safety, color="tab:red", ls="-.", lw=1.0, label="ASV safety")
        show_coinciding(ax, curves)
        ax.set_ylabel(f"to {label}\n(m)")
        curve_legend(ax, fontsize=7)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")


def _fig09_tracking_error(run, limits: Limits, ax) -> None:
    error = _distance_to_path(run["object_state"][:, :2], run["reference"])
    ax.plot(run["t"], error, color=OBJECT_COLOUR, label="object to reference path")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance to reference path (m)")
    legend_outside(ax, fontsize=8)
    ax.grid(alpha=0.3)


def _fig10_formation(run, limits: Limits, fig) -> None:
    t, obj, asv, offset = run["t"], run["object_state"], run["asv_state"], run["formation_offset"]
    ax_error, ax_distance = fig.subplots(2, 1, sharex=True)
    rel_ne = asv[:, :, :2] - obj[None, :, :2]  # [N,K+1,2]
    c, s = np.cos(obj[:, 2]), np.sin(obj[:, 2])
    rel_in_body = np.stack((c * rel_ne[..., 0] + s * rel_ne[..., 1], -s * rel_ne[..., 0] + c * rel_ne[..., 1]), -1)
    errors, distances = [], []
    for i in range(asv.shape[0]):
        colour = asv_colour(i)
        errors += ax_error.plot(t, np.linalg.norm(rel_in_body[i] - offset[i], axis=1), color=colour,
                                label=asv_label(i))
        distances += ax_distance.plot(t, np.linalg.norm(rel_ne[i], axis=1), color=colour,
                                      label=f"{asv_label(i)} actual")
        distances += ax_distance.plot(t, np.linalg.norm(offset[i], axis=1), color=colour, ls="--",
                                      label=f"{asv_label(i)} required")
    ax_error.set_ylabel("formation error (m)")
    ax_distance.set_ylabel("ASV-object distance (m)")
    ax_distance.set_xlabel("time (s)")
    for ax, curves in ((ax_error, errors), (ax_distance, distances)):
        show_coinciding(ax, curves)
        curve_legend(ax, fontsize=7)
        ax.grid(alpha=0.3)


def _fig11_heading_difference(run, limits: Limits, ax) -> None:
    curves = []
    for i, states in enumerate(run["asv_state"]):
        difference = np.degrees(_wrap(states[:, 2] - run["object_state"][:, 2]))
        curves += ax.plot(run["t"], difference, color=asv_colour(i), label=asv_label(i))
    show_coinciding(ax, curves)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("ASV yaw - object yaw (deg)")
    curve_legend(ax, fontsize=8)
    ax.grid(alpha=0.3)


def _towline_plot(run, ax, key: str, scale: float, lines: list[int]) -> list:
    names = _line_names(run[key].shape[1])
    curves = [ax.stairs(run[key][:, j] * scale, run["t"], baseline=None, label=names[j],
                        color=TOWLINE_COLOURS[j % len(TOWLINE_COLOURS)], lw=1.2) for j in lines]
    ax.set_xlabel("time (s)")
    ax.grid(alpha=0.3)
    return curves


def _no_towlines(run, ax) -> bool:
    if run["towline_tension"].shape[1] > 0:
        return False
    ax.text(0.5, 0.5, "no towlines in this run", ha="center", va="center", transform=ax.transAxes)
    return True


def _fig12_towline_tension(run, limits: Limits, ax) -> None:
    if _no_towlines(run, ax):
        return
    curves = _towline_plot(run, ax, "towline_tension", 1.0, list(range(run["towline_tension"].shape[1])))
    _limit_lines(ax, None, limits.tension_max, "tension limit")
    peak = run.get("towline_tension_peak")
    if peak is not None and peak.shape == run["towline_tension"].shape:  # the coupled plant: the peak within each sample, thin
        names = _line_names(peak.shape[1])
        snaps = run.get("towline_snaps", np.zeros_like(peak))
        for j in range(peak.shape[1]):
            colour = TOWLINE_COLOURS[j % len(TOWLINE_COLOURS)]
            ax.stairs(peak[:, j], run["t"], baseline=None, color=colour, lw=0.5, alpha=0.6)
            at = np.flatnonzero(snaps[:, j] > 0)
            if at.size:
                ax.plot(run["t"][at + 1], peak[at, j], "v", color=colour, ms=5, label=f"{names[j]}: {int(snaps[:, j].sum())} snap loads")
        ax.set_title("thick: at each sample's end; thin: the peak within it; markers: snap loads (slack, then taut)", fontsize=8)
    show_coinciding(ax, curves)
    ax.set_ylabel("tension (N)")
    curve_legend(ax, fontsize=8)


def _fig13_towline_span(run, limits: Limits, ax) -> None:
    if _no_towlines(run, ax):
        return
    curves = _towline_plot(run, ax, "towline_span", 1.0, list(range(run["towline_span"].shape[1])))
    if limits.span_range is not None:
        _limit_lines(ax, *limits.span_range, "span range")
    show_coinciding(ax, curves)
    ax.set_ylabel("horizontal span (m)")
    curve_legend(ax, fontsize=8)


def _fig14_towline_angle(run, limits: Limits, ax) -> None:
    if _no_towlines(run, ax):
        return
    angle = run["towline_angle"]
    if angle.shape[1] == len(TRIANGLE_LINE_NAMES):
        side = list(range(4))  # the fifth, stern line has no angle
    else:
        side = [j for j in range(angle.shape[1]) if np.any(angle[:, j] != 0.0)]
    curves = _towline_plot(run, ax, "towline_angle", np.degrees(1.0), side)
    if limits.angle_range_deg is not None:
        _limit_lines(ax, *limits.angle_range_deg, "angle range")
    show_coinciding(ax, curves)
    ax.set_ylabel("towline angle to object\ncentre line (deg)")
    curve_legend(ax, fontsize=8)


def _fig15_iterations_time(run, limits: Limits, ax) -> None:
    t = run["t"][:-1]
    width = np.median(np.diff(t)) * 0.8 if t.size > 1 else 0.8
    ax.bar(t, run["admm_iterations"], width=width, align="edge", color="tab:blue", alpha=0.6, label="ADMM iterations")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("ADMM iterations per step (-)")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))  # a count: whole numbers only
    ax_time = ax.twinx()
    ax_time.plot(t + width / 2, run["step_seconds"] * 1e3, color="tab:red", marker=".", lw=1.0, label="step time")
    ax_time.set_ylabel("step time (ms)")
    handles = ax.get_legend_handles_labels()[0] + ax_time.get_legend_handles_labels()[0]
    # above the axes, where it hides neither a bar nor the step-time line
    ax.legend(handles=handles, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2, fontsize=8,
              borderaxespad=0.2)


def _fig16_residuals(run, limits: Limits, ax) -> None:
    primal, dual = run.get("residual_history_primal"), run.get("residual_history_dual")
    if primal is None and dual is None:
        ax.text(0.5, 0.5, "no residual history was recorded in this run",
                ha="center", va="center", fontsize=12, transform=ax.transAxes)
        ax.set_axis_off()
        return
    tiny = np.finfo(float).tiny  # a zero residual would vanish from a log axis
    for values, key, colour, label in (
        (primal, "primal_tolerance", "tab:blue", "primal"),
        (dual, "dual_tolerance", "tab:orange", "dual"),
    ):
        if values is not None:
            ax.semilogy(np.arange(1, values.size + 1), np.maximum(values, tiny), color=colour,
                        marker="o", label=f"{label} residual")
        tolerance = run.get(key)
        if tolerance is not None:
            ax.semilogy(np.arange(1, tolerance.size + 1), np.maximum(tolerance, tiny), color=colour,
                        ls="--", label=f"{label} tolerance")
    step = run.get("residual_history_step")
    if step is not None:
        k = int(step)
        when = f", t = {run['t'][k]:.1f} s" if 0 <= k < run["t"].size else ""
        ax.set_title(f"hardest step k = {k}{when}", fontsize=10)
    ax.set_xlabel("ADMM iteration (-)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # a count: whole numbers only
    ax.set_ylabel("residual norm (m, rad)")
    ax.legend()
    ax.grid(alpha=0.3, which="both")


def _fig17_velocities(run, limits: Limits, fig) -> None:
    axes = fig.subplots(3, 1, sharex=True)
    t = run["t"]
    for c, (ax, name, unit) in enumerate(zip(axes, ("u", "v", "r"), ("m/s", "m/s", "deg/s"))):
        scale = np.degrees(1.0) if c == 2 else 1.0
        curves = ax.plot(t, run["object_state"][:, 3 + c] * scale, color=OBJECT_COLOUR, lw=1.5, label="object")
        for i, states in enumerate(run["asv_state"]):
            curves += ax.plot(t, states[:, 3 + c] * scale, color=asv_colour(i), lw=1.0, label=asv_label(i))
        _limit_lines(ax, limits.asv_velocity_min[c] * scale, limits.asv_velocity_max[c] * scale, "ASV limits")
        _limit_lines(ax, limits.object_velocity_min[c] * scale, limits.object_velocity_max[c] * scale,
                     "object limits", style=":")
        show_coinciding(ax, curves)
        ax.set_ylabel(f"{name} ({unit})")
        curve_legend(ax, fontsize=7)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")


def _fig18_asv_forces(run, limits: Limits, fig) -> None:
    tau, tow = run["asv_tau"], run["asv_tow"]
    axes = fig.subplots(tau.shape[0], 3, sharex=True, squeeze=False)
    t = run["t"]  # edges: input k acts over [t_k, t_k+1)
    names = (("surge", "N"), ("sway", "N"), ("moment", "N m"))
    for i in range(tau.shape[0]):
        for c, (name, unit) in enumerate(names):
            ax = axes[i, c]
            ax.stairs(tau[i, :, c] + tow[i, :, c], t, baseline=None, color="tab:red", label="total thrust")
            ax.stairs(tow[i, :, c], t, baseline=None, color="tab:blue", ls=":", label="tow part")
            _limit_lines(ax, -limits.asv_thrust[c], limits.asv_thrust[c], "limits")
            ax.set_ylabel(f"{asv_label(i)} {name} ({unit})", fontsize=8)
            ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()  # the same in every panel
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")


def _fig19_object_force(run, limits: Limits, fig) -> None:
    axes = fig.subplots(3, 1, sharex=True)
    names = (("surge force", "N"), ("sway force", "N"), ("moment", "N m"))
    for c, (ax, (name, unit)) in enumerate(zip(axes, names)):
        ax.stairs(run["object_tau"][:, c], run["t"], baseline=None, color=OBJECT_COLOUR,
                  label=f"object {name}")
        low = None if limits.object_force_min is None else limits.object_force_min[c]
        high = None if limits.object_force_max is None else limits.object_force_max[c]
        _limit_lines(ax, low, high, "limits")
        ax.set_ylabel(f"{name} ({unit})")
        legend_outside(ax, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")


# name -> (caption, size in inches, drawer, whether the drawer takes the figure or one axis)
_FIGURES: dict[str, tuple[str, tuple[float, float], Callable, bool]] = {
    "fig07_trajectories.png": ("Trajectories of the ASVs and the object", (9, 9), _fig07_trajectories, False),
    "fig08_clearances.png": ("Distances to the obstacles' edges", (9, 7), _fig08_clearances, True),
    "fig09_tracking_error.png": ("Tracking error of the object", (9, 4), _fig09_tracking_error, False),
    "fig10_formation.png": ("Formation keeping: ASV positions", (9, 7), _fig10_formation, True),
    "fig11_heading_difference.png": ("Heading differences", (9, 4), _fig11_heading_difference, False),
    "fig12_towline_tension.png": ("Forces along the towlines", (9, 4), _fig12_towline_tension, False),
    "fig13_towline_span.png": ("Horizontal towline spans", (9, 4), _fig13_towline_span, False),
    "fig14_towline_angle.png": ("Angles of the side towlines", (9, 4), _fig14_towline_angle, False),
    "fig15_iterations_time.png": ("ADMM iterations and step time", (9, 4), _fig15_iterations_time, False),
    "fig16_residuals.png": ("ADMM primal and dual residuals", (9, 5), _fig16_residuals, False),
    "fig17_velocities.png": ("Velocities of the ASVs and the object", (9, 8), _fig17_velocities, True),
    "fig18_asv_forces.png": ("Forces and moment of each ASV", (12, 8), _fig18_asv_forces, True),
    "fig19_object_force.png": ("Virtual forces on the object", (9, 7), _fig19_object_force, True),
}


FIGURE_NAMES = tuple(_FIGURES)


def _suffix(results: Mapping[str, np.ndarray], title: str) -> str:
    damping = f" [damping: {np.asarray(results['damping']).item()}]" if "damping" in results else ""
    return f"\n{title}{damping}" if title or damping else ""


def _draw(run: dict[str, np.ndarray], name: str, limits: Limits, suffix: str):
    caption, size, draw, takes_figure = _FIGURES[name]
    fig = plt.figure(figsize=size, dpi=DPI, layout="constrained")
    try:
        finish = draw(run, limits, fig if takes_figure else fig.add_subplot())
        fig.suptitle(caption + suffix)
        if finish is not None:  # labels that need the final layout to be placed
            fig.canvas.draw()
            finish(fig.canvas.get_renderer())
    except BaseException:
        plt.close(fig)
        raise
    return fig


def draw_figure(results: Mapping[str, np.ndarray], name: str, limits: Limits = Limits(), title: str = ""):
    """One of FIGURE_NAMES drawn as a matplotlib Figure, for the caller to close.

    Raises KeyError for an unknown name or a missing array, ValueError if shapes disagree.
    """
    if name not in _FIGURES:
        raise KeyError(f"no figure {name!r}; the figures are {', '.join(FIGURE_NAMES)}")
    return _draw(validated(results), name, limits, _suffix(results, title))


def write_figures(
    results: Mapping[str, np.ndarray], out_dir: Path, limits: Limits = Limits(), title: str = ""
) -> list[Path]:
    """Write Figures 7-19 of a run into ``out_dir`` as PNGs; return their paths.

    Raises KeyError if a required array is missing, ValueError if shapes disagree,
    both naming the array, before anything is written.
    """
    run = validated(results)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    suffix = _suffix(results, title)
    written: list[Path] = []
    for name in _FIGURES:
        fig = _draw(run, name, limits, suffix)
        try:
            fig.savefig(out_dir / name, dpi=DPI)
        finally:
            plt.close(fig)
        written.append(out_dir / name)
    return written
