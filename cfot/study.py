"""The linearisation-error study of Appendix A: how far the prediction model (8) strays.

One ASV (CyberShip II, linear damping) is steered by the successively linearised MPC of
Section 3.2.1 (``cfot.optim.mpc.build_horizon_qp``, tracking only: no consensus terms,
no half-planes, no formation boxes). At each step k the seed inputs are the previous
plan's inputs shifted by one sample with a zero appended (``shifted``), the discrete
model is linearised along them from the measured state, the QP is solved, and its
first input drives the nonlinear model (4). The step's linearisation error is

    e(k) = max_{l=1..H} |P_lin(k+l|k) - P_nl(k+l|k)|     (m, Euclidean, in NED)

with P_lin the positions the plan predicts with (8) and P_nl the positions the
*same planned inputs* give in the nonlinear model from the same state.

Scenario 1 (impact of the initial seed). The ASV starts at the origin heading north
and moving at the reference speed; the seed inputs of the first step are the steady
surge force of that speed, so the seed trajectory is the straight line north (the
thick red line of Figure A.20(a)). The reference leaves the origin at an angle alpha
from north: a straight line of length ``leg`` run at ``speed`` from t = 0 (not
``plant.reference.make_reference``, which starts and ends at rest).

Scenario 2 (impact of the turning angle). The path runs north for ``leg`` metres, turns
by alpha to starboard at a plain corner (no smoothing: the reference yaw steps there,
so that 180 deg, which ``make_reference`` rejects, is a case too), and runs ``leg``
metres further, at ``speed`` throughout. The ASV starts on the reference, moving north
at speed, a distance speed * dt * (steps // 2) before the corner (from the start of
the path if the leg is shorter), so that the reference turns half-way through the
simulated time. Its first seed is the reference's feed-forward, the same straight
line as in Scenario 1.

Both references are indexed by time, t = k dt, and rest at the path's end once they
reach it; their body velocity is [speed, 0, 0] (0 at the end) and their feed-forward
input is the steady force of that velocity (``Hull.steady_force``). At a corner and at
the start of the references of Scenario 1 the reference is not dynamically feasible:
that is the point of the study.

Outputs: ``linearization_errors.csv`` (the largest error per angle and scenario: the
first step's in Scenario 1, where it arises, the largest over the run in Scenario 2)
and Figures A.20-A.22 as PNG files.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no screen: figures are only written to files

import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)
import numpy as np  # noqa: E402

from cfot.optim.mpc import HorizonQP, Plan, build_horizon_qp, shifted  # noqa: E402
from plant.discrete import DiscreteModel  # noqa: E402
from plant.vessel import ASV_LIMITS, CYBERSHIP_II, Hull  # noqa: E402

CSV_NAME = "linearization_errors.csv"
CSV_COLUMNS = ("angle_deg", "scenario1_max_error_m", "scenario2_max_error_m")
FIGURE_NAMES = ("figA20_reference_paths.png", "figA21_scenario1.png", "figA22_scenario2.png")
DPI = 120
N_TRACES = 5  # angles whose error per step is drawn in Figures A.21(b) and A.22(b)


@dataclass(frozen=True)
class StudySettings:
    """The cases of the study and the MPC that runs them (model scale, SI units)."""

    angles_deg: tuple[float, ...] = tuple(range(0, 181, 10))
    """Angles alpha (deg): between seed and reference path (Scenario 1), turning angle (Scenario 2)."""
    dt: float = 1.0  # s
    """Sample time Ts of the MPC and of the discrete model (4)."""
    horizon: int = 10
    """Prediction horizon H_p (samples)."""
    speed: float = 0.5  # m/s
    """Reference speed along the path, and the ASV's initial surge speed."""
    steps: int = 40
    """Time steps simulated per case."""
    leg: float = 30.0  # m
    """Path length: of the straight reference (Scenario 1), of each leg either side of the turn (Scenario 2)."""
    pose_weight: tuple[float, float, float] = (10.0, 10.0, 50.0)  # 1/m^2, 1/m^2, 1/rad^2
    """alpha of (26), Table 2: weight of the pose error [north, east, yaw]."""
    velocity_weight: tuple[float, float, float] = (0.0, 0.0, 0.0)  # s^2/m^2, s^2/m^2, s^2/rad^2
    """Weight of the body-velocity error [u, v, r] (none in the paper's (26))."""
    input_weight: tuple[float, float, float] = (5.0, 5.0, 5.0)  # 1/N^2, 1/N^2, 1/(N m)^2
    """gamma of (26), Table 2: weight of the input's deviation from the feed-forward."""
    solver: str = "daqp"
    """QP solver (any name ``cfot.optim.qp.solve`` accepts)."""

    def __post_init__(self) -> None:
        if not self.angles_deg or not all(math.isfinite(a) and 0.0 <= a <= 180.0 for a in self.angles_deg):
            raise ValueError(f"angles_deg must be a non-empty tuple of angles in [0, 180] deg, got {self.angles_deg!r}")
        for name in ("dt", "speed", "leg"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"StudySettings.{name} must be a positive finite number, got {value!r}")
        for name in ("horizon", "steps"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"StudySettings.{name} must be a positive integer, got {value!r}")
        for name in ("pose_weight", "velocity_weight", "input_weight"):
            value = getattr(self, name)
            if len(value) != 3 or not all(math.isfinite(w) and w >= 0 for w in value):
                raise ValueError(f"StudySettings.{name} must be three finite weights >= 0, got {value!r}")

    def tracking_weight(self) -> np.ndarray:
        """Q over the state [north, east, yaw, u, v, r]."""
        return np.array([*self.pose_weight, *self.velocity_weight], float)


@dataclass(frozen=True, eq=False)
class TimedPath:
    """A polyline run at constant speed, sampled at t = k dt: the reference of one case."""

    waypoints: np.ndarray  # [W, 2] m, NED
    states: np.ndarray  # [R, 6] reference state [north, east, yaw, u, v = 0, r = 0]
    feed_forward: np.ndarray  # [R, 3] N, N, N m: the steady force of the reference velocity


@dataclass(frozen=True, eq=False)
class CaseResult:
    """One simulated case: the error per step and what produced it."""

    angle_deg: float
    path: TimedPath
    seed_positions: np.ndarray  # [H+1, 2] m: the first step's seed trajectory
    states: np.ndarray  # [steps+1, 6]: the ASV's (nonlinear) states
    errors: np.ndarray  # [steps] m: e(k), the linearisation error of step k

    @property
    def max_error(self) -> float:
        return float(self.errors.max())


def timed_path(waypoints: np.ndarray, speed: float, dt: float, count: int, hull: Hull, start: float = 0.0) -> TimedPath:
    """``count`` samples of the polyline run at ``speed`` from arc length ``start``.

    Yaw is the heading of the leg the sample is on (the outgoing leg at a corner
    itself), unwrapped so that a turn of 180 deg is one to starboard (+pi).
    """
    w = np.asarray(waypoints, float)
    legs = np.diff(w, axis=0)
    length = np.linalg.norm(legs, axis=1)
    if w.ndim != 2 or w.shape[1] != 2 or len(w) < 2 or np.any(length <= 0.0):
        raise ValueError(f"waypoints must be [W >= 2, 2] without repeats, got {w.tolist()!r}")
    heading = np.unwrap(np.arctan2(legs[:, 1], legs[:, 0]))
    ends = np.concatenate([[0.0], np.cumsum(length)])
    s = np.minimum(start + speed * dt * np.arange(count), ends[-1])
    leg = np.clip(np.searchsorted(ends, s, side="right") - 1, 0, len(legs) - 1)
    frac = (s - ends[leg]) / length[leg]
    position = w[leg] + frac[:, None] * legs[leg]
    u = np.where(s < ends[-1], speed, 0.0)
    zeros = np.zeros(count)
    velocity = np.column_stack([u, zeros, zeros])
    states = np.column_stack([position, heading[leg], velocity])
    return TimedPath(waypoints=w, states=states, feed_forward=hull.steady_force(velocity))


def rollout(model: DiscreteModel, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """States x(0..H) [H+1, 6] of the nonlinear model (4) under the inputs [H, 3]."""
    states = [np.asarray(x0, float)]
    for tau in np.asarray(inputs, float):
        states.append(model.step(states[-1], tau))
    return np.vstack(states)


def linearisation_error(model: DiscreteModel, plan: Plan) -> float:
    """max_l |P_lin(l) - P_nl(l)| (m): the plan's positions from (8) against the nonlinear
    model's under the same inputs, from the same initial state ``plan.states[0]``."""
    nonlinear = rollout(model, plan.states[0], plan.inputs)
    return float(np.max(np.linalg.norm(plan.states[1:, :2] - nonlinear[1:, :2], axis=1)))


def tracking_qp(model: DiscreteModel, x: np.ndarray, seed_inputs: np.ndarray, path: TimedPath, k: int, settings: StudySettings) -> HorizonQP:
    """Step k's MPC: linearise along the seed from the state x, track rows k+1..k+H."""
    H = settings.horizon
    lim = ASV_LIMITS
    force_max = np.asarray(lim.force_max, float)
    lin = model.linearise(x, seed_inputs)
    return build_horizon_qp(
        lin,
        reference_state=path.states[k + 1 : k + 1 + H],
        tracking_weight=settings.tracking_weight(),
        input_reference=path.feed_forward[k : k + H],
        input_weight=np.asarray(settings.input_weight, float),
        input_lower=np.tile(-force_max, (H, 1)),
        input_upper=np.tile(force_max, (H, 1)),
        velocity_lower=np.asarray(lim.velocity_min, float),
        velocity_upper=np.asarray(lim.velocity_max, float),
    )


def simulate_case(model: DiscreteModel, path: TimedPath, x0: np.ndarray, seed_inputs: np.ndarray, settings: StudySettings, angle_deg: float) -> CaseResult:
    """Run the successively linearised MPC for ``settings.steps`` steps; e(k) per step."""
    if path.states.shape[0] < settings.steps + settings.horizon + 1:
        raise ValueError(f"path has {path.states.shape[0]} samples, the case needs steps + horizon + 1 = {settings.steps + settings.horizon + 1}")
    x = np.asarray(x0, float)
    inputs = np.asarray(seed_inputs, float)
    states, errors = [x], np.empty(settings.steps)
    seed_positions = rollout(model, x, inputs)[:, :2]
    warm = None
    for k in range(settings.steps):
        qp = tracking_qp(model, x, inputs, path, k, settings)
        qp.warm = warm
        plan = qp.solve(solver=settings.solver)
        warm = qp.warm
        errors[k] = linearisation_error(model, plan)
        x = model.step(x, plan.first_input)
        states.append(x)
        inputs = shifted(plan.inputs)  # the paper's seed: the plan shifted, a zero appended
    return CaseResult(angle_deg, path, seed_positions, np.vstack(states), errors)


def scenario1_case(model: DiscreteModel, angle_deg: float, settings: StudySettings = StudySettings()) -> CaseResult:
    """Seed north, reference at ``angle_deg`` from north, both from the origin."""
    a = math.radians(angle_deg)
    count = settings.steps + settings.horizon + 1
    path = timed_path([[0.0, 0.0], [settings.leg * math.cos(a), settings.leg * math.sin(a)]], settings.speed, settings.dt, count, model.hull)
    x0 = np.array([0.0, 0.0, 0.0, settings.speed, 0.0, 0.0])
    seed = np.tile(model.hull.steady_force(x0[3:]), (settings.horizon, 1))
    return simulate_case(model, path, x0, seed, settings, angle_deg)


def scenario2_case(model: DiscreteModel, angle_deg: float, settings: StudySettings = StudySettings()) -> CaseResult:
    """North for ``leg``, a plain corner turning ``angle_deg`` to starboard, ``leg`` more."""
    a = math.radians(angle_deg)
    corner = np.array([settings.leg, 0.0])
    waypoints = np.array([[0.0, 0.0], corner, corner + settings.leg * np.array([math.cos(a), math.sin(a)])])
    start = max(0.0, settings.leg - settings.speed * settings.dt * (settings.steps // 2))
    count = settings.steps + settings.horizon + 1
    path = timed_path(waypoints, settings.speed, settings.dt, count, model.hull, start=start)
    x0 = path.states[0].copy()
    return simulate_case(model, path, x0, path.feed_forward[: settings.horizon], settings, angle_deg)


def run_linearization_study(
    out_dir: Path, settings: StudySettings = StudySettings(), progress: Callable[[int, int], None] | None = None
) -> dict:
    """Run both scenarios over ``settings.angles_deg``; write the CSV and Figures A.20-A.22.

    ``progress(done, total)`` is called after each case. Returns the table as
    ``{"angles_deg": [...], "scenario1": [...], "scenario2": [...]}`` (errors in m).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model = DiscreteModel(Hull(CYBERSHIP_II), settings.dt)
    total = 2 * len(settings.angles_deg)
    cases: dict[str, list[CaseResult]] = {"scenario1": [], "scenario2": []}
    for name, run in (("scenario1", scenario1_case), ("scenario2", scenario2_case)):
        for angle in settings.angles_deg:
            cases[name].append(run(model, angle, settings))
            if progress is not None:
                progress(len(cases["scenario1"]) + len(cases["scenario2"]), total)
    table = {
        "angles_deg": [float(a) for a in settings.angles_deg],
        "scenario1": [c.max_error for c in cases["scenario1"]],
        "scenario2": [c.max_error for c in cases["scenario2"]],
    }
    _write_csv(out_dir / CSV_NAME, table)
    _plot_paths(out_dir / FIGURE_NAMES[0], cases)
    _plot_errors(out_dir / FIGURE_NAMES[1], cases["scenario1"], "Scenario 1", "angle between seed and reference path (deg)")
    _plot_errors(out_dir / FIGURE_NAMES[2], cases["scenario2"], "Scenario 2", "turning angle (deg)")
    return table


def _write_csv(path: Path, table: dict) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(CSV_COLUMNS)
        for row in zip(table["angles_deg"], table["scenario1"], table["scenario2"]):
            writer.writerow([f"{row[0]:g}", f"{row[1]:.6e}", f"{row[2]:.6e}"])


def _plot_paths(path: Path, cases: dict[str, list[CaseResult]]) -> None:
    """Figure A.20: the reference paths, north up (x axis east); the first seed thick red."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5))
    colours = plt.cm.viridis(np.linspace(0.0, 1.0, len(cases["scenario1"])))
    for ax, name, title in zip(axes, ("scenario1", "scenario2"), ("(a) Scenario 1", "(b) Scenario 2")):
        for case, colour in zip(cases[name], colours):
            w = case.path.waypoints
            ax.plot(w[:, 1], w[:, 0], color=colour, lw=1.0, label=f"{case.angle_deg:g} deg")
            ax.plot(case.states[:, 1], case.states[:, 0], color=colour, lw=0.6, ls=":")
        seed = cases[name][0].seed_positions
        ax.plot(seed[:, 1], seed[:, 0], color="tab:red", lw=4.0, label="seed, first step")
        ax.plot(case.states[0, 1], case.states[0, 0], "k^", label="ASV start")
        ax.set_aspect("equal")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
    axes[1].legend(fontsize=6, ncol=2, loc="best")
    fig.suptitle("Reference paths (solid), ASV tracks (dotted)")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def _plot_errors(path: Path, cases: list[CaseResult], title: str, xlabel: str) -> None:
    """Figures A.21/A.22: (a) the largest error per angle, (b) the error per step."""
    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(11, 4.5))
    angles = [c.angle_deg for c in cases]
    ax_a.plot(angles, [1e3 * c.max_error for c in cases], "o-")
    ax_a.set_xlabel(xlabel)
    ax_a.set_ylabel("max linearisation error (mm)")
    ax_a.set_title(f"(a) Maximum linearisation error, {title}")
    ax_a.grid(True, alpha=0.3)
    picks = sorted(set(np.linspace(0, len(cases) - 1, min(N_TRACES, len(cases))).round().astype(int)))
    for i in picks:
        ax_b.plot(np.arange(len(cases[i].errors)), 1e3 * cases[i].errors, ".-", label=f"{cases[i].angle_deg:g} deg")
    ax_b.set_xlabel("time step k")
    ax_b.set_ylabel("linearisation error (mm)")
    ax_b.set_title(f"(b) Linearisation error per step, {title}")
    ax_b.grid(True, alpha=0.3)
    ax_b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
