"""Figures 7-19 are written from a hand-built run, and read the map north up."""

from __future__ import annotations

import itertools

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.patches import StepPatch

from cfot import figures
from cfot.figures import Limits, _distance_to_path, hull_in_map, draw_figure, write_figures
from cfot.legible import coincidence_tolerance

FIGURE_NAMES = (
    "fig07_trajectories.png",
    "fig08_clearances.png",
    "fig09_tracking_error.png",
    "fig10_formation.png",
    "fig11_heading_difference.png",
    "fig12_towline_tension.png",
    "fig13_towline_span.png",
    "fig14_towline_angle.png",
    "fig15_iterations_time.png",
    "fig16_residuals.png",
    "fig17_velocities.png",
    "fig18_asv_forces.png",
    "fig19_object_force.png",
)
OFFSETS_IN_BODY = np.array([[0.0, 0.6275], [0.0, -0.6275], [-2.51, 0.0]])  # m, forward / starboard


def synthetic_run(n_steps: int = 30, seed: int = 0) -> dict[str, np.ndarray]:
    """The object sails north at 0.3 m/s, the ASVs hold the triangle around it."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_steps + 1, dtype=float)  # s
    object_state = np.zeros((n_steps + 1, 6))
    object_state[:, 0] = 0.3 * t  # north, m
    object_state[:, 3] = 0.3  # surge, m/s
    asv_state = np.repeat(object_state[None], 3, axis=0)
    # yaw 0: body forward is north, body starboard is east
    asv_state[:, :, :2] += OFFSETS_IN_BODY[:, None, :] + rng.normal(0, 0.02, (3, n_steps + 1, 2))
    asv_state[:, :, 2] += rng.normal(0, 0.02, (3, n_steps + 1))
    n_lines = 5
    angle = np.radians(25.0 + rng.normal(0, 2.0, (n_steps, n_lines)))
    angle[:, 4] = 0.0  # stern line
    return {
        "t": t,
        "object_state": object_state,
        "asv_state": asv_state,
        "asv_tau": rng.normal(0, 1.0, (3, n_steps, 3)),
        "asv_tow": rng.normal(0, 2.0, (3, n_steps, 3)),
        "object_tau": rng.normal(0, 3.0, (n_steps, 3)),
        "towline_tension": rng.uniform(2.0, 15.0, (n_steps, n_lines)),
        "towline_span": rng.uniform(0.74, 0.77, (n_steps, n_lines)),
        "towline_angle": angle,
        "formation_offset": np.repeat(OFFSETS_IN_BODY[:, None, :], n_steps + 1, axis=1),
        "admm_iterations": rng.integers(1, 6, n_steps).astype(float),
        "step_seconds": rng.uniform(0.01, 0.2, n_steps),
        "reference": np.column_stack((np.linspace(0.0, 10.0, 21), np.zeros(21))),
        "static_obstacles": np.array([[5.0, 4.0, 0.8]]),  # north, east, radius (m)
        "moving_obstacles": np.stack((np.full(n_steps + 1, 6.0), 6.0 - 0.35 * t), axis=1)[None],
        "moving_obstacle_radii": np.array([0.5]),
        "damping": np.array("linear"),
    }


def with_residuals(run: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    iterations = 12
    decay = np.logspace(0, -4, iterations)
    return run | {
        "residual_history_primal": 2.0 * decay,
        "residual_history_dual": 0.5 * decay,
        "residual_history_step": np.array(17),
        "primal_tolerance": np.full(iterations, 1e-3),
        "dual_tolerance": np.full(iterations, 2e-3),
    }


def assert_valid_pngs(paths, out_dir) -> None:
    assert [p.name for p in paths] == list(FIGURE_NAMES)
    for path in paths:
        assert path.parent == out_dir and path.exists(), path
        data = path.read_bytes()
        assert data.startswith(b"\x89PNG"), path
        assert len(data) > 10_000, f"{path.name} is only {len(data)} bytes"


@pytest.mark.parametrize("make_run", [synthetic_run, lambda: with_residuals(synthetic_run())],
                         ids=["no residual history", "residual history"])
def test_every_figure_is_written_as_a_png(tmp_path, make_run):
    limits = Limits(span_range=(0.74, 0.77), angle_range_deg=(20.0, 30.0),
                    object_force_min=(-15.0, -15.0, -2.0), object_force_max=(15.0, 15.0, 2.0))
    paths = write_figures(make_run(), tmp_path, limits, title="synthetic run")
    assert_valid_pngs(paths, tmp_path)


def test_default_limits_and_an_npz_round_trip(tmp_path):
    np.savez(tmp_path / "results.npz", **with_residuals(synthetic_run(n_steps=5)))
    with np.load(tmp_path / "results.npz") as results:
        paths = write_figures(results, tmp_path / "figures")
    assert_valid_pngs(paths, tmp_path / "figures")


@pytest.mark.parametrize("key", ["asv_state", "towline_angle", "moving_obstacle_radii"])
def test_a_missing_array_is_named(tmp_path, key):
    run = synthetic_run()
    del run[key]
    with pytest.raises(KeyError, match=key):
        write_figures(run, tmp_path)
    assert not list(tmp_path.iterdir()), "nothing is written for a broken run"


def test_a_mismatched_shape_is_named(tmp_path):
    run = synthetic_run()
    run["asv_tow"] = run["asv_tow"][:, :-1]  # one step short
    with pytest.raises(ValueError, match="asv_tow"):
        write_figures(run, tmp_path)


def test_distance_to_a_straight_north_path_is_the_east_offset():
    path_ne = np.array([[0.0, 0.0], [10.0, 0.0]])
    points_ne = np.array([[5.0, 0.5], [5.0, -2.0], [12.0, 0.0], [-3.0, 4.0]])
    np.testing.assert_allclose(_distance_to_path(points_ne, path_ne), [0.5, 2.0, 2.0, 5.0])


def test_hull_bow_points_along_the_heading_on_a_north_up_map():
    # vertices are (east, north); the bow is the first vertex
    bow_heading_north = hull_in_map(0.0, 0.0, 0.0, length=2.0, width=0.5)[0]
    bow_heading_east = hull_in_map(0.0, 0.0, np.pi / 2, length=2.0, width=0.5)[0]
    np.testing.assert_allclose(bow_heading_north, [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(bow_heading_east, [1.0, 0.0], atol=1e-12)


# ------------------------------------------------ what the figures show, read back
def drawn(results, name, limits=Limits()):
    """The figure laid out (canvas drawn), as it is written."""
    fig = draw_figure(results, name, limits)
    fig.canvas.draw()
    return fig


@pytest.fixture
def close_figures():
    yield
    plt.close("all")


def test_the_written_figures_are_the_drawn_ones():
    assert figures.FIGURE_NAMES == FIGURE_NAMES


def still_then_moving_obstacle(n_steps: int = 60) -> dict[str, np.ndarray]:
    """The moving obstacle waits for the first half of the run (as Rotterdam's does) then crosses."""
    run = synthetic_run(n_steps)
    t = run["t"]
    east = np.where(t < t[-1] / 2, 6.0, 6.0 - 0.35 * (t - t[-1] / 2))
    run["moving_obstacles"] = np.stack((np.full(t.size, 6.0), east), axis=1)[None]
    return run


@pytest.mark.parametrize("make_run", [synthetic_run, still_then_moving_obstacle],
                         ids=["obstacle moving", "obstacle waiting, then moving"])
def test_no_text_on_the_map_overlaps_other_text_or_leaves_it(make_run, close_figures):
    fig = drawn(make_run(), "fig07_trajectories.png")
    ax = fig.axes[0]
    renderer = fig.canvas.get_renderer()
    texts = [text for text in ax.texts + ax.get_legend().get_texts() if text.get_text()]
    assert len(ax.texts) >= figures.N_SNAPSHOTS  # a label per formation snapshot, and the obstacle's
    boxes = [(text.get_text(), text.get_window_extent(renderer)) for text in texts]
    for (a, box_a), (b, box_b) in itertools.combinations(boxes, 2):
        assert not box_a.overlaps(box_b), f"{a!r} is drawn over {b!r}"
    inside = ax.get_window_extent(renderer)
    for label, box in boxes:
        assert inside.x0 <= box.x0 and box.x1 <= inside.x1 and inside.y0 <= box.y0 and box.y1 <= inside.y1, \
            f"{label!r} sticks out of the map"


def test_an_obstacle_that_waits_is_labelled_once_with_every_snapshot_time(close_figures):
    run = still_then_moving_obstacle()
    fig = drawn(run, "fig07_trajectories.png")
    red = [text.get_text() for text in fig.axes[0].texts if not text.get_text().startswith("t = ")]
    waiting = [label for label in red if "," in label]
    assert len(waiting) == 1, red
    times = [float(value) for value in waiting[0].removesuffix(" s").split(",")]
    assert times[0] == 0.0 and all(time <= run["t"][-1] / 2 for time in times) and len(times) >= 2


def few_iterations(run: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """One or two ADMM iterations a step, two in the residual history: matplotlib's own ticks are 0.25 apart."""
    rng = np.random.default_rng(1)
    history = np.array([1e-2, 1e-4])
    return run | {
        "admm_iterations": rng.integers(1, 3, run["admm_iterations"].size).astype(float),
        "residual_history_primal": history,
        "residual_history_dual": history / 10,
        "residual_history_step": np.array(3),
        "primal_tolerance": np.full(2, 1e-3),
        "dual_tolerance": np.full(2, 1e-3),
    }


@pytest.mark.parametrize("make_run", [lambda: few_iterations(synthetic_run()), lambda: with_residuals(synthetic_run())],
                         ids=["1-2 iterations", "up to 12 iterations"])
@pytest.mark.parametrize(("name", "axis"), [("fig15_iterations_time.png", "y"), ("fig16_residuals.png", "x")])
def test_iteration_counts_have_whole_number_ticks(make_run, name, axis, close_figures):
    fig = drawn(make_run(), name)
    ax = fig.axes[0]  # fig15: the bars' axis, not the step-time twin
    low, high = ax.get_ylim() if axis == "y" else ax.get_xlim()
    ticks = np.asarray(ax.get_yticks() if axis == "y" else ax.get_xticks())
    shown = ticks[(ticks >= min(low, high) - 1e-9) & (ticks <= max(low, high) + 1e-9)]
    assert shown.size >= 2
    np.testing.assert_array_equal(shown, np.round(shown), err_msg=f"{name}: iteration ticks {shown}")


def curves(ax) -> list:
    """The data curves of an axis (not its limit lines), with their labels."""
    lines = [line for line in ax.get_lines() if len(line.get_ydata()) > 2]
    return lines + [patch for patch in ax.patches if isinstance(patch, StepPatch)]


def values(artist) -> np.ndarray:
    return np.asarray(artist.get_data().values if isinstance(artist, StepPatch) else artist.get_ydata(), float)


def style(artist) -> tuple:
    return artist.get_linewidth(), str(artist.get_linestyle())


def legend_entries(ax) -> list[str]:
    return [text.get_text().replace("\n", " ") for text in ax.get_legend().get_texts()]


def coinciding_lines_run() -> dict[str, np.ndarray]:
    """Both side-towline pairs pulled evenly (as in the constant configuration), ASV 1 and 2
    abreast, ASV 3 dead astern: many curves lie exactly on others."""
    run = synthetic_run()
    run["towline_span"][:, :4] = run["towline_span"][:, [0]]
    run["towline_angle"][:, :4] = run["towline_angle"][:, [0]]
    run["towline_tension"][:, 1] = run["towline_tension"][:, 0]
    return run


COINCIDING_FIGURES = ("fig08_clearances.png", "fig10_formation.png", "fig11_heading_difference.png",
                      "fig12_towline_tension.png", "fig13_towline_span.png", "fig14_towline_angle.png",
                      "fig17_velocities.png")


@pytest.mark.parametrize("make_run", [synthetic_run, coinciding_lines_run], ids=["noisy", "coinciding"])
@pytest.mark.parametrize("name", COINCIDING_FIGURES)
def test_a_curve_on_top_of_another_is_drawn_distinctly_and_an_equal_one_is_listed_with_it(
        make_run, name, close_figures):
    fig = drawn(make_run(), name)
    for ax in fig.axes:
        tolerance = coincidence_tolerance(ax)
        entries = legend_entries(ax) if ax.get_legend() else []
        for a, b in itertools.combinations(curves(ax), 2):
            gap = np.abs(values(a) - values(b))
            if np.mean(gap <= tolerance) >= 0.5:
                assert style(a) != style(b), f"{name}: {a.get_label()} hides {b.get_label()} ({style(a)})"
            if np.all(gap <= tolerance):
                assert any(f"{a.get_label()} = " in e and b.get_label() in e for e in entries), \
                    f"{name}: {a.get_label()} and {b.get_label()} coincide, legend: {entries}"


def test_even_side_towlines_are_listed_as_one(close_figures):
    run = coinciding_lines_run()
    for name in ("fig13_towline_span.png", "fig14_towline_angle.png"):
        entries = legend_entries(drawn(run, name).axes[0])
        assert "ASV1 fore = ASV1 aft = ASV2 fore = ASV2 aft" in entries, entries
    entries = legend_entries(drawn(run, "fig12_towline_tension.png").axes[0])
    assert "ASV1 fore = ASV1 aft" in entries and "ASV2 fore" in entries, entries


@pytest.mark.parametrize("name", [n for n in FIGURE_NAMES if n != "fig07_trajectories.png"])
def test_no_legend_covers_the_data_of_a_time_series(name, close_figures):
    fig = drawn(with_residuals(synthetic_run()), name)
    renderer = fig.canvas.get_renderer()
    legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None] + fig.legends
    if name == "fig16_residuals.png":  # its legend sits inside, where the residuals have fallen
        return
    assert legends, name
    for legend, ax in itertools.product(legends, fig.axes):
        assert not legend.get_window_extent(renderer).overlaps(ax.get_window_extent(renderer)), name
