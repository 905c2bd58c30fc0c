"""A moving picture of one run: Figure 7 of the paper, step by step (``cfot animate DIR``).

Each frame is one step k of the run in DIR (its ``results.npz``, its ``summary.json`` and
the scenario that names): on the left the whole harbour as Figure 7 draws it (the reference
path, the static obstacles with the object's safety ring, the moving obstacles' tracks),
with the hulls at step k, the towlines, the moving obstacles where they are, the tracks
sailed so far and the time; on the right a close-up that follows the object, in which the
hulls and the lines can be told apart. Maps are north up, east to the right, as in
``cfot.figures``, whose drawing this reuses.

Written with imageio: a GIF by Pillow (which holds every frame until it writes the file: one
byte a pixel, so a long run is better as an MP4 or drawn ``every`` N steps), an MP4 (H.264)
streamed to the ffmpeg that imageio-ffmpeg ships.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.transforms import Affine2D

from cfot import figures
from cfot.config import Config, load_config
from cfot.figures import OBJECT_COLOUR, OBSTACLE_COLOUR, TOWLINE_COLOURS, Limits, asv_colour, hull_in_map
from cfot.plant.formation import TowGeometry
from cfot.plant.scenario import ScenarioError, builtin_scenarios
from cfot.plant.vessel import ASV_LIMITS, OBJECT_LIMITS
from cfot.world import tow_geometry

FORMATS = ("gif", "mp4")
FPS = 10.0  # frames per second of the picture: 10 simulated steps a second at dt = 1 s
SIZE_PX = {"gif": (960, 540), "mp4": (1280, 720)}  # width, height; both multiples of 16 for H.264
FIGURE_INCHES = (12.8, 7.2)  # the layout's size, drawn at the dpi that gives SIZE_PX
CLOSE_UP_M = 12.0  # m, the width and height of the close-up's window about the object
TRAIL_LW = 1.0


class AnimationError(Exception):
    """A run directory that cannot be animated: what is missing or wrong, naming the file."""


@dataclass(frozen=True)
class RunFiles:
    """What a run directory holds that the animation needs."""

    results: dict[str, np.ndarray]
    config: Config
    title: str


def load_run(directory: Path) -> RunFiles:
    """The results, summary and scenario of the run in ``directory`` (AnimationError if any is unusable).

    The scenario is the file ``summary.json`` names (``source``), else the builtin of its name.
    """
    directory = Path(directory)
    results_path, summary_path = directory / "results.npz", directory / "summary.json"
    for path in (results_path, summary_path):
        if not path.is_file():
            raise AnimationError(f"{path}: no such file (is {directory} the --out of a cfot run or simulate?)")
    try:
        with np.load(results_path) as data:
            results = {key: data[key] for key in data.files}
    except (OSError, ValueError) as err:
        raise AnimationError(f"{results_path}: not a results file ({err})") from None
    try:
        summary = json.loads(summary_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise AnimationError(f"{summary_path}: not JSON ({err})") from None
    if not isinstance(summary, dict):
        raise AnimationError(f"{summary_path}: not a summary (a JSON object)")
    name, source = summary.get("scenario"), summary.get("source")
    configuration, plant = summary.get("configuration", "constant"), summary.get("plant", "ideal")
    if isinstance(source, str) and Path(source).is_file():
        scenario = source
    elif isinstance(name, str) and name in builtin_scenarios():
        scenario = name
    else:
        raise AnimationError(f"{summary_path}: its scenario ({source!r}, named {name!r}) is neither a file nor a builtin scenario")
    try:
        config = load_config(scenario, configuration, plant)
    except (ScenarioError, ValueError) as err:
        raise AnimationError(f"{summary_path}: scenario {scenario}: {err}") from None
    try:
        figures.validated(results)
    except (KeyError, ValueError) as err:
        raise AnimationError(f"{results_path}: {err.args[0] if err.args else err}") from None
    title = f"{config.scenario.name}, {configuration} configuration, {plant} plant"
    return RunFiles(results, config, title)


def limits_of(config: Config) -> Limits:
    """The safety distances drawn: Table 2's, which every run keeps (plant.vessel)."""
    return Limits(object_safety=OBJECT_LIMITS.safety_distance, asv_safety=ASV_LIMITS.safety_distance)


class Animation:
    """The frames of a run, drawn once as a figure and then moved step by step."""

    def __init__(self, results: Mapping[str, np.ndarray], geometry: TowGeometry, limits: Limits = Limits(),
                 title: str = "", size_px: tuple[int, int] = SIZE_PX["mp4"]) -> None:
        import matplotlib.pyplot as plt  # cfot.figures has chosen the Agg backend

        self.run = figures.validated(results)
        self.geometry, self.limits = geometry, limits
        self.steps = self.run["t"].size  # frames: steps 0..K
        dpi = size_px[0] / FIGURE_INCHES[0]  # one layout at every size, scaled
        self.figure = plt.figure(figsize=(FIGURE_INCHES[0], size_px[1] / dpi), dpi=dpi)
        self.map = self.figure.add_axes((0.05, 0.08, 0.5, 0.8))
        self.close_up = self.figure.add_axes((0.6, 0.08, 0.38, 0.8))
        if title:
            self.figure.suptitle(title, fontsize=11, y=0.985)
        self._artists = {ax: self._draw_still(ax) for ax in (self.map, self.close_up)}
        obj, asv = self.run["object_state"], self.run["asv_state"]
        self._trails = [self.map.plot([], [], color=OBJECT_COLOUR, lw=TRAIL_LW)[0]]
        self._trails += [self.map.plot([], [], color=asv_colour(i), lw=TRAIL_LW)[0] for i in range(asv.shape[0])]
        self._time = self.figure.text(0.05, 0.94, "", va="top", fontsize=10, family="monospace")
        self._legend()
        east = np.concatenate([obj[:, 1], asv[:, :, 1].ravel(), self.run["reference"][:, 1]])
        north = np.concatenate([obj[:, 0], asv[:, :, 0].ravel(), self.run["reference"][:, 0]])
        movers = self.run["moving_obstacles"]
        east, north = np.concatenate([east, movers[..., 1].ravel()]), np.concatenate([north, movers[..., 0].ravel()])
        for (n, e, r) in self.run["static_obstacles"]:
            east, north = np.append(east, [e - r, e + r]), np.append(north, [n - r, n + r])
        margin = 3.0  # m about everything that moves or is planned
        self.map.set_xlim(east.min() - margin, east.max() + margin)
        self.map.set_ylim(north.min() - margin, north.max() + margin)
        for ax, name in ((self.map, "harbour"), (self.close_up, f"close-up, {CLOSE_UP_M:g} m about the object")):
            ax.set_aspect("equal", adjustable="box")
            ax.set_title(name, fontsize=10)
            ax.grid(alpha=0.3)
        self.map.set_xlabel("east (m)")
        self.map.set_ylabel("north (m)")
        # The close-up is drawn relative to the object (its axes stand still, the harbour moves
        # under it): every artist in it goes through a shift that each frame sets.
        self._shift = Affine2D()
        self.close_up.set_xlim(-CLOSE_UP_M / 2, CLOSE_UP_M / 2)
        self.close_up.set_ylim(-CLOSE_UP_M / 2, CLOSE_UP_M / 2)
        self.close_up.set_xlabel("east of the object (m)")
        self.close_up.set_ylabel("north of the object (m)")
        for artist in (*self.close_up.lines, *self.close_up.patches):
            artist.set_transform(self._shift + self.close_up.transData)
        # What stands still is drawn once (the axes, the harbour map, the legend); each frame
        # restores it and draws what moves over it.
        self._moving = [*self._artists[self.map]["hulls"], *self._artists[self.map]["lines"],
                        *self._artists[self.map]["movers"], *self._trails, *self.close_up.lines, *self.close_up.patches]
        for artist in (*self._moving, self._time):
            artist.set_animated(True)
        self.figure.canvas.draw()
        self._background = self.figure.canvas.copy_from_bbox(self.figure.bbox)

    def _legend(self) -> None:
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch

        handles = [Patch(fc="lightgrey", ec=OBJECT_COLOUR, label="object")]
        handles += [Patch(fc=asv_colour(i), ec="black", label=figures.asv_label(i)) for i in range(self.run["asv_state"].shape[0])]
        handles += [
            Line2D([], [], color="grey", ls="--", label="reference path"),
            Patch(fc="dimgrey", alpha=0.6, label="static obstacle"),
            Line2D([], [], color="dimgrey", ls="--", label="object safety ring"),
            Patch(fc=OBSTACLE_COLOUR, alpha=0.5, label="moving obstacle"),
            Line2D([], [], color=OBSTACLE_COLOUR, ls=":", label="its track"),
        ]
        self.map.legend(handles=handles, fontsize=7, loc="lower left", framealpha=0.9)

    def _draw_still(self, ax) -> dict:
        """The harbour, then the artists each frame moves: hulls, towlines, moving obstacles."""
        from matplotlib.patches import Circle, Polygon

        figures.draw_harbour(ax, self.run, self.limits)
        hulls = [ax.add_patch(Polygon(np.zeros((5, 2)), fc="lightgrey", ec=OBJECT_COLOUR, lw=0.8, zorder=4))]
        hulls += [ax.add_patch(Polygon(np.zeros((5, 2)), fc=asv_colour(i), ec="black", lw=0.5, alpha=0.85, zorder=4))
                  for i in range(self.run["asv_state"].shape[0])]
        lines = [ax.plot([], [], color=TOWLINE_COLOURS[j % len(TOWLINE_COLOURS)], lw=1.5, zorder=5)[0]
                 for j in range(self.geometry.n_lines)]
        movers = [ax.add_patch(Circle((0.0, 0.0), radius, fc=OBSTACLE_COLOUR, alpha=0.5, zorder=3))
                  for radius in self.run["moving_obstacle_radii"]]
        return {"hulls": hulls, "lines": lines, "movers": movers}

    def _place(self, k: int) -> None:
        run, limits = self.run, self.limits
        obj, asv = run["object_state"][k], run["asv_state"][:, k]
        ties = self.geometry.ties_in_ned(obj[:3])
        for artists in self._artists.values():
            artists["hulls"][0].set_xy(hull_in_map(*obj[:3], limits.object_length, limits.object_width))
            for i, hull in enumerate(artists["hulls"][1:]):
                hull.set_xy(hull_in_map(*asv[i, :3], limits.asv_length, limits.asv_width))
            for j, line in enumerate(artists["lines"]):
                end = asv[self.geometry.line_asv[j]]
                line.set_data([ties[j, 1], end[1]], [ties[j, 0], end[0]])
            for q, disc in enumerate(artists["movers"]):
                disc.center = (run["moving_obstacles"][q, k, 1], run["moving_obstacles"][q, k, 0])
        self._trails[0].set_data(run["object_state"][: k + 1, 1], run["object_state"][: k + 1, 0])
        for i, trail in enumerate(self._trails[1:]):
            trail.set_data(run["asv_state"][i, : k + 1, 1], run["asv_state"][i, : k + 1, 0])
        self._shift.clear().translate(-obj[1], -obj[0])
        said = f"t = {run['t'][k]:5.0f} s    step {k}"
        if k < run["admm_iterations"].size:  # the negotiation of step k (the last state has none)
            said += f"    ADMM iterations {run['admm_iterations'][k]:.0f}    negotiation {1e3 * run['step_seconds'][k]:.1f} ms"
        self._time.set_text(said)

    def frame(self, k: int) -> np.ndarray:
        """Step ``k`` drawn: an RGB image [height, width, 3] of uint8."""
        if not 0 <= k < self.steps:
            raise IndexError(f"step {k} is not one of the run's 0..{self.steps - 1}")
        self._place(k)
        canvas = self.figure.canvas
        canvas.restore_region(self._background)
        for artist in self._moving:
            artist.axes.draw_artist(artist)
        self.figure.draw_artist(self._time)
        return np.asarray(self.figure.canvas.buffer_rgba())[..., :3].copy()

    def pixel(self, ax, north: float, east: float) -> tuple[int, int]:
        """The (row, column) of a frame at which ``ax`` (self.map or self.close_up) shows that
        place, as the last frame drawn placed the axes."""
        to_pixels = self._shift + ax.transData if ax is self.close_up else ax.transData
        x, y = to_pixels.transform((east, north))
        height = self.figure.canvas.get_width_height()[1]
        return int(round(height - y)), int(round(x))

    def frames(self, every: int = 1) -> Iterator[np.ndarray]:
        """Every ``every``-th step's frame, from step 0, and the last step's."""
        steps = list(range(0, self.steps, every))
        if steps[-1] != self.steps - 1:
            steps.append(self.steps - 1)
        for k in steps:
            yield self.frame(k)

    def close(self) -> None:
        import matplotlib.pyplot as plt

        plt.close(self.figure)


def write_animation(directory: Path, fmt: str = "gif", fps: float = FPS, every: int = 1) -> Path:
    """Render the run in ``directory`` into ``directory/animation.<fmt>``; return its path.

    Refuses (AnimationError) an unusable directory or format before anything is written.
    """
    if fmt not in FORMATS:
        raise AnimationError(f"--format {fmt!r}: must be one of {', '.join(FORMATS)}")
    if not (np.isfinite(fps) and fps > 0) or every < 1:
        raise AnimationError(f"fps must be positive and every at least 1, got {fps} and {every}")
    files = load_run(Path(directory))
    out = Path(directory) / f"animation.{fmt}"
    animation = Animation(files.results, tow_geometry(files.config), limits_of(files.config), files.title, SIZE_PX[fmt])
    try:
        if fmt == "gif":
            _write_gif(out, animation.frames(every), fps)
        else:
            _write_mp4(out, animation.frames(every), fps)
    finally:
        animation.close()
    return out


def _write_gif(out: Path, frames: Iterator[np.ndarray], fps: float) -> None:
    """A looping GIF, every frame mapped to one palette (256 colours, those of the first frame):
    the colours stay put from frame to frame, and each frame is held as one byte per pixel."""
    import imageio.v3 as iio
    from PIL import Image

    first = next(frames)
    palette = _distinct(Image.fromarray(first).quantize(colors=256, method=Image.Quantize.MAXCOVERAGE).getpalette() or [])
    mapper = Image.new("P", (1, 1))
    mapper.putpalette(palette)
    with iio.imopen(out, "w", plugin="pillow", extension=".gif") as file:
        for frame in _chain(first, frames):
            indices = np.asarray(Image.fromarray(frame).quantize(palette=mapper, dither=Image.Dither.NONE))
            # indices with their palette: Pillow keeps it as it is when no entry repeats (_distinct)
            file.write(indices, palette=palette, duration=1000.0 / fps, loop=0, optimize=False)


def _distinct(palette: list[int]) -> bytes:
    """256 RGB entries, none repeated (an unused entry gets a colour no other has)."""
    colours = [tuple(palette[i:i + 3]) for i in range(0, min(len(palette), 768), 3)]
    seen: set[tuple] = set()
    spare = ((r, g, 255 - r) for r in range(256) for g in range(256))
    out = []
    for colour in colours + [(0, 0, 0)] * (256 - len(colours)):
        while colour in seen:
            colour = next(spare)
        seen.add(colour)
        out.append(colour)
    return bytes(v for colour in out for v in colour)


def _chain(first: np.ndarray, rest: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
    yield first
    yield from rest


def _write_mp4(out: Path, frames: Iterator[np.ndarray], fps: float) -> None:
    """An H.264 MP4 (yuv420p, which every player plays), written frame by frame."""
    import imageio.v2 as imageio

    with imageio.get_writer(out, format="FFMPEG", fps=fps, codec="libx264", pixelformat="yuv420p",
                            quality=7, macro_block_size=16, ffmpeg_params=["-preset", "veryfast"]) as writer:
        for frame in frames:
            writer.append_data(frame)
