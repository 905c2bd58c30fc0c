"""Figures 7-19 are written from a hand-built run, and read the map north up."""

from __future__ import annotations

import numpy as np
import pytest

from cfot.figures import Limits, _distance_to_path, _hull_in_map, write_figures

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
    bow_heading_north = _hull_in_map(0.0, 0.0, 0.0, length=2.0, width=0.5)[0]
    bow_heading_east = _hull_in_map(0.0, 0.0, np.pi / 2, length=2.0, width=0.5)[0]
    np.testing.assert_allclose(bow_heading_north, [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(bow_heading_east, [1.0, 0.0], atol=1e-12)
