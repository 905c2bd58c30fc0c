"""``cfot animate DIR``: each frame shows the vessels, the towlines and the moving obstacle
where the run had them at that step; the GIF and the MP4 hold one frame per step drawn;
a directory that is not a run's is refused in one line before anything is written."""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v2 as imageio_v2
import imageio.v3 as iio
import numpy as np
import pytest
from matplotlib.colors import to_rgb

from cfot import cli
from cfot.animation import SIZE_PX, Animation, load_run
from cfot.figures import OBSTACLE_COLOUR, TOWLINE_COLOURS, asv_colour
from cfot.plant.formation import TowGeometry

# A short harbour: one leg north-east past a disc, a vessel crossing ahead from the north.
SCENARIO = """
name = "short"
dt = 1.0
speed = 0.5
waypoints = [[0.0, 0.0], [6.0, 3.0]]
[[static_obstacles]]
position = [4.0, -4.0]
radius = 0.5
[[moving_obstacles]]
start = [10.0, 8.0]
end = [0.0, 8.0]
speed = 0.4
depart = 0.0
radius = 0.5
"""
COLOUR_TOLERANCE = 40  # of 255, per channel: antialiasing and the GIF's palette


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A real run of the short harbour (cfot simulate, about 2 s)."""
    root = tmp_path_factory.mktemp("animate")
    scenario = root / "short.toml"
    scenario.write_text(SCENARIO)
    assert cli.main(["simulate", "--scenario", str(scenario), "--out", str(root / "run"), "--no-figures", "--quiet"]) == 0
    return root / "run"


def _blend(colour: str, alpha: float) -> np.ndarray:
    """The colour drawn at ``alpha`` over the white of the axes, as 0..255."""
    return 255.0 * (alpha * np.array(to_rgb(colour)) + (1.0 - alpha))


def _away_from_lines(centre: np.ndarray, yaw: float, ends: np.ndarray) -> np.ndarray:
    """A point on the hull's centre line (within 0.4 m of its centre) as far as can be from the
    towlines ending at the centre: a pixel that shows the hull, not a line over it."""
    best, far = centre, -1.0
    for x in np.linspace(-0.4, 0.4, 9):
        point = centre + x * np.array([np.cos(yaw), np.sin(yaw)])
        gap = min(_distance_to_segment(point, a, b) for a, b in ends)
        if gap > far:
            best, far = point, gap
    return best


def _distance_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    f = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-300), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + f * ab)))


def test_each_frame_shows_the_vessels_lines_and_obstacle_where_the_run_had_them(run_dir):
    """At several steps, the close-up's pixel at each ASV's hull is that ASV's colour, at the
    object's centre the object's, at a towline's midpoint that line's colour, and on the map the
    moving obstacle's colour is where the plant's record puts it at that step."""
    files = load_run(run_dir)
    run, geometry = files.results, TowGeometry()
    animation = Animation(run, geometry, title=files.title)
    try:
        for k in (0, run["t"].size // 2, run["t"].size - 1):
            image = animation.frame(k).astype(float)
            obj, asv = run["object_state"][k], run["asv_state"][:, k]
            ties = geometry.ties_in_ned(obj[:3])
            for i in range(asv.shape[0]):
                lines = [(ties[j], asv[i, :2]) for j in np.flatnonzero(geometry.line_asv == i)]
                north, east = _away_from_lines(asv[i, :2], asv[i, 2], np.array(lines))
                row, col = animation.pixel(animation.close_up, north, east)
                np.testing.assert_allclose(image[row, col], _blend(asv_colour(i), 0.85), atol=COLOUR_TOLERANCE,
                                           err_msg=f"ASV {i + 1} at step {k}")
            row, col = animation.pixel(animation.close_up, obj[0], obj[1])
            np.testing.assert_allclose(image[row, col], _blend("lightgrey", 1.0), atol=COLOUR_TOLERANCE, err_msg=f"object at step {k}")
            for j in range(geometry.n_lines):
                middle = 0.5 * (ties[j] + asv[geometry.line_asv[j], :2])
                row, col = animation.pixel(animation.close_up, *middle)
                patch = image[row - 1:row + 2, col - 1:col + 2].reshape(-1, 3)  # a 1.5 pt line: within a pixel of its middle
                want = _blend(TOWLINE_COLOURS[j], 1.0)
                assert np.min(np.max(np.abs(patch - want), axis=1)) <= COLOUR_TOLERANCE, f"line {j} at step {k}: {patch}"
            track = run["moving_obstacles"][0, -1] - run["moving_obstacles"][0, 0]
            aside = 0.5 * run["moving_obstacle_radii"][0] * np.array([-track[1], track[0]]) / np.linalg.norm(track)
            north, east = run["moving_obstacles"][0, k] + aside  # within the disc, off its dotted track
            row, col = animation.pixel(animation.map, north, east)
            np.testing.assert_allclose(image[row, col], _blend(OBSTACLE_COLOUR, 0.5), atol=COLOUR_TOLERANCE,
                                       err_msg=f"moving obstacle at step {k}")
    finally:
        animation.close()


def _drawn(steps: int, every: int) -> int:
    """Frames of every ``every``-th of ``steps`` steps, and the last."""
    return len(range(0, steps, every)) + ((steps - 1) % every != 0)


def test_cli_writes_a_gif_and_an_mp4_of_the_steps_asked_for(run_dir, capsys):
    """The GIF has a frame per 4th step and the last, each shown 1/fps s, the first the
    animation's frame 0 (to the palette's error); the MP4 (H.264) every 10th step and the last."""
    steps = int(np.load(run_dir / "results.npz")["t"].size)
    assert cli.main(["animate", str(run_dir), "--every", "4", "--fps", "5"]) == 0
    assert capsys.readouterr().out.strip() == str(run_dir / "animation.gif")
    gif = iio.imread(run_dir / "animation.gif", index=None)
    width, height = SIZE_PX["gif"]
    assert gif.shape == (_drawn(steps, 4), height, width, 3)
    assert iio.immeta(run_dir / "animation.gif", index=1)["duration"] == pytest.approx(200.0)
    files = load_run(run_dir)
    animation = Animation(files.results, TowGeometry(), title=files.title, size_px=SIZE_PX["gif"])
    try:
        first = animation.frame(0).astype(float)
    finally:
        animation.close()
    assert np.mean(np.abs(gif[0].astype(float) - first)) < 2.0
    assert np.any(np.abs(gif[-1].astype(float) - gif[0]) > 100), "the last frame is the first: nothing moved"

    assert cli.main(["animate", str(run_dir), "--format", "mp4", "--every", "10"]) == 0
    reader = imageio_v2.get_reader(run_dir / "animation.mp4", format="FFMPEG")
    try:
        assert reader.get_meta_data()["codec"] == "h264"
        assert reader.count_frames() == _drawn(steps, 10)
        assert reader.get_data(0).shape == (SIZE_PX["mp4"][1], SIZE_PX["mp4"][0], 3)
    finally:
        reader.close()


@pytest.mark.parametrize("damage", ["no results", "summary not JSON", "unknown scenario", "results lack an array"])
def test_a_directory_that_is_not_a_runs_is_refused_before_anything_is_written(run_dir, tmp_path, capsys, damage):
    broken = tmp_path / "broken"
    broken.mkdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    results = dict(np.load(run_dir / "results.npz"))
    if damage == "summary not JSON":
        (broken / "summary.json").write_text("{not json")
    elif damage == "unknown scenario":
        (broken / "summary.json").write_text(json.dumps(summary | {"source": str(tmp_path / "gone.toml"), "scenario": "gone"}))
    else:
        (broken / "summary.json").write_text(json.dumps(summary))
    if damage == "results lack an array":
        del results["asv_state"]
    if damage != "no results":
        np.savez(broken / "results.npz", **results)
    assert cli.main(["animate", str(broken)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cfot: animate: ") and "\n" not in err, err
    named = {"no results": "results.npz", "summary not JSON": "summary.json", "unknown scenario": "gone",
             "results lack an array": "asv_state"}[damage]
    assert named in err, err
    assert not list(broken.glob("animation.*"))


def test_a_missing_directory_is_refused(tmp_path, capsys):
    assert cli.main(["animate", str(tmp_path / "nowhere")]) == 2
    assert "nowhere: not a directory" in capsys.readouterr().err
