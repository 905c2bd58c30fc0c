"""Keeping a figure legible: curves that lie on each other shown and named as such, labels
placed where they overlap no other text, legends beside the data they would cover.

Used by ``cfot.figures``; each helper takes matplotlib artists and moves or restyles
them, after the data are drawn and before the figure is saved.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from matplotlib.legend_handler import HandlerTuple
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon, StepPatch


def legend_outside(ax, **kwargs) -> None:
    """The axis' legend to the right of it, where it covers no data."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kwargs)


# ------------------------------------------------- lines drawn on top of each other
COINCIDENCE_FRACTION = 0.005
"""Two lines closer than this fraction of their axis' y span look like one line."""
OVERLAP_SHARE = 0.05
"""A line that lies on another for this share of its samples gets its own dash and width."""
_DASHES = ((0, (5.0, 3.0)), (0, (1.5, 1.5)), (0, (6.0, 2.0, 1.5, 2.0)), (0, (2.5, 4.0)))


def _curve_values(artist) -> np.ndarray:
    """The y values a Line2D or a stairs StepPatch draws, one per sample."""
    if isinstance(artist, StepPatch):
        return np.asarray(artist.get_data().values, dtype=float)
    return np.asarray(artist.get_ydata(), dtype=float)


def coincidence_tolerance(ax) -> float:
    """How close (in data units) two lines of ``ax`` must be to be drawn as one."""
    low, high = ax.get_ylim()
    return COINCIDENCE_FRACTION * abs(high - low)


def _overlap_share(a: np.ndarray, b: np.ndarray, tolerance: float) -> float:
    """Share of samples at which curves a and b lie within ``tolerance`` of each other."""
    if a.shape != b.shape or a.size == 0:
        return 0.0
    return float(np.mean(np.abs(a - b) <= tolerance))


def show_coinciding(ax, artists: list) -> None:
    """Make every curve in ``artists`` (in drawing order) visible, or say it coincides.

    Curves equal within the tolerance over the whole run share one legend entry,
    "A = B"; every curve that lies on another for a fair share of the run is drawn
    wider the lower it lies, and dashed if it is not the lowest, so that each shows.
    """
    ax.autoscale_view()
    tolerance = coincidence_tolerance(ax)
    values = [_curve_values(a) for a in artists]
    n = len(artists)
    share = np.array([[_overlap_share(values[i], values[j], tolerance) if i != j else 0.0
                       for j in range(n)] for i in range(n)])
    # groups of curves equal over the whole run, and clusters that overlap for a while
    group = list(range(n))
    cluster = list(range(n))

    def root(parents: list[int], i: int) -> int:
        while parents[i] != i:
            i = parents[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            if share[i, j] >= 1.0:
                group[root(group, j)] = root(group, i)
            if share[i, j] >= OVERLAP_SHARE:
                cluster[root(cluster, j)] = root(cluster, i)
    for members in _components(cluster, root):
        if len(members) < 2:
            continue
        base = max(artists[m].get_linewidth() for m in members)
        for rank, m in enumerate(members):  # lowest first: widest, solid
            artists[m].set_linewidth(base + 0.8 * (len(members) - 1 - rank))
            if rank > 0:
                artists[m].set_linestyle(_DASHES[(rank - 1) % len(_DASHES)])
    handles, labels = [], []
    for members in _components(group, root):
        names = [artists[m].get_label() for m in members]
        handles.append(tuple(_proxy(artists[m]) for m in members) if len(members) > 1 else artists[members[0]])
        labels.append(_joined(names))
    ax._cfot_curve_legend = (handles, labels)  # read by curve_legend
    ax._cfot_curves = list(artists)


def _proxy(artist) -> Line2D:
    """A legend sample styled like a curve (a Line2D, which a tuple handle draws reliably)."""
    colour = artist.get_edgecolor() if isinstance(artist, StepPatch) else artist.get_color()
    return Line2D([], [], color=colour, lw=artist.get_linewidth(), ls=artist.get_linestyle())


def _joined(names: list[str], width: int = 26) -> str:
    """ "A = B = C", broken into lines of about ``width`` characters after an "=". """
    lines = [names[0]]
    for name in names[1:]:
        if len(lines[-1]) + 3 + len(name) > width:
            lines[-1] += " ="
            lines.append(name)
        else:
            lines[-1] += f" = {name}"
    return "\n".join(lines)


def _components(parents: list[int], root: Callable) -> list[list[int]]:
    by_root: dict[int, list[int]] = {}
    for i in range(len(parents)):
        by_root.setdefault(root(parents, i), []).append(i)
    return sorted(by_root.values(), key=lambda members: members[0])


def curve_legend(ax, outside: bool = True, **kwargs) -> None:
    """Legend of the curves (coinciding ones in one entry) and then of the limit lines."""
    handles, labels = getattr(ax, "_cfot_curve_legend", ([], []))
    curves = set(getattr(ax, "_cfot_curves", ()))
    for handle, label in zip(*ax.get_legend_handles_labels()):
        if handle not in curves:
            handles, labels = [*handles, handle], [*labels, label]
    kwargs.setdefault("handler_map", {tuple: HandlerTuple(ndivide=None, pad=0.3)})
    widest = max((len(h) for h in handles if isinstance(h, tuple)), default=1)
    kwargs.setdefault("handlelength", max(2.0, 1.2 * widest))  # room for each merged curve's sample
    if outside:
        legend_outside(ax, handles=handles, labels=labels, **kwargs)
    else:
        ax.legend(handles=handles, labels=labels, **kwargs)


LABEL_BOX = dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.75)
_LABEL_DIRECTIONS = [(np.cos(a), np.sin(a)) for a in np.radians([0, 180, 90, 270, 45, 135, 225, 315,
                                                                  22.5, 157.5, 202.5, 337.5])]
_LABEL_DISTANCES = (10.0, 18.0, 30.0, 45.0, 65.0)  # points from the labelled place


def same_place(points_ne: np.ndarray, snapshots: np.ndarray, tolerance: float) -> list[list[int]]:
    """Snapshots grouped by place: consecutive ones within ``tolerance`` (m) of the first."""
    groups: list[list[int]] = []
    start = None
    for point, k in zip(points_ne, snapshots):
        if start is not None and np.linalg.norm(point - start) <= tolerance:
            groups[-1].append(int(k))
        else:
            groups.append([int(k)])
            start = point
    return groups


def place_labels(ax, labels: list, renderer) -> None:
    """Move each label beside its point where it overlaps no other text, stays in the axes
    and covers as little of the drawing as can be: tried outwards from the point."""
    inside = ax.get_window_extent(renderer).padded(-2.0)
    legend = ax.get_legend()
    taken = []
    if legend is not None:  # fix the legend where it is, lest it move onto a label
        box = legend.get_window_extent(renderer)
        legend.set_loc(tuple(ax.transAxes.inverted().transform((box.x0, box.y0))))
        taken.append(box.padded(2.0))
    drawn = np.vstack([np.empty((0, 2))] + [
        line.get_transform().transform(line.get_xydata()) for line in ax.get_lines()] + [
        patch.get_verts() for patch in ax.patches])
    hulls = [patch.get_window_extent(renderer) for patch in ax.patches if isinstance(patch, Polygon)]
    for label in labels:
        best = None
        for distance in _LABEL_DISTANCES:
            for dx, dy in _LABEL_DIRECTIONS:
                label.set_ha("left" if dx > 0.3 else "right" if dx < -0.3 else "center")
                label.set_va("bottom" if dy > 0.3 else "top" if dy < -0.3 else "center")
                label.xyann = (distance * dx, distance * dy)
                box = label.get_window_extent(renderer).padded(2.0)
                cost = (1e6 * sum(box.overlaps(other) for other in taken)
                        + 1e4 * (box.x0 < inside.x0 or box.x1 > inside.x1 or box.y0 < inside.y0 or box.y1 > inside.y1)
                        + 50.0 * sum(box.overlaps(hull) for hull in hulls)
                        + box.count_contains(drawn)  # drawn points the label would cover
                        + 0.05 * distance)
                if best is None or cost < best[0]:
                    best = (cost, label.xyann, label.get_ha(), label.get_va())
        _, label.xyann, ha, va = best
        label.set_ha(ha)
        label.set_va(va)
        taken.append(label.get_window_extent(renderer).padded(2.0))
