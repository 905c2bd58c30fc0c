"""The linearisation-error study of Appendix A: how far the prediction model (8) strays.

One ASV (CyberShip II, linear damping) is steered by the successively linearised MPC of
Section 3.2.1 (``cfot.optim.mpc.build_horizon_qp``, tracking only: no consensus terms,
no half-planes, no formation boxes). At each step k the seed inputs are the previous
plan's inputs shifted by one sample with a zero appended (``shifted``), the discrete
model is linearised along them from the measured state, the QP is solved, and its
first input drives the nonlinear model (4). The step's linearisation error is

    e(k) = max_{l=1..H} |P_lin(k+l|k) - P_nl(k+l|k)|     (m, Euclidean, in NED)

with P_lin the positions the plan predicts with (8) and P_nl the positions the *same
planned inputs* give in the nonlinear model from the same state.

Scenario 1 (impact of the initial seed). The ASV starts at the origin heading north
and moving at the reference speed; the seed inputs of the first step are the steady
surge force of that speed (``Hull.steady_force``), so the seed trajectory is the
straight line north (the thick red line of Figure A.20(a)). The reference path leaves
the origin at an angle alpha from north: a straight line of length ``leg``.

Scenario 2 (impact of the turning angle). The path runs north for ``leg`` metres, turns
by alpha to starboard at a plain corner, and runs ``leg`` metres further. The ASV
starts on the path, moving north at speed, speed * dt * (steps // 2) before the corner
(at the path's start if the leg is shorter), so that the reference turns half-way
through the simulated time; its first seed is the same straight line as in Scenario 1.

Decisions:

1. Weights: alpha = diag[10, 10, 50] on the pose and gamma = 5 on the input, Table 2,
   as the paper runs this study with "the proposed MPC controller"; no velocity
   tracking, as in (26). The input is penalised relative to the feed-forward (the
   steady force of the reference velocity, 0.36 N of surge at 0.5 m/s) rather than
   absolutely as in (26), so that following the path at speed costs nothing: the
   0 deg cases then keep the seed, and their error is that of the seed (zero).
2. The reference is indexed by time, as everywhere in this project (see
   ``cfot.plant.reference``): step k tracks the path points at arc lengths
   s0 + speed dt (k + l), l = 1..H, with yaw the leg's heading, body velocity
   [speed, 0, 0], at rest once past the end. ``reference="closest"`` starts the
   window at the path point closest to the ASV instead (Section 3.2.2).
3. Plain corners, not ``cfot.plant.reference.make_reference``: that one starts and ends at
   rest and rejects a 180 deg turn, which the study needs. The reference yaw steps at
   the corner (+alpha, so 180 deg turns to starboard), and the references of Scenario 1
   leave at full speed in a direction the ASV is not heading: neither is dynamically
   feasible, which is what the study probes.
4. The table's error per angle is the largest e(k) over the run in both scenarios. The
   paper finds Scenario 1's largest error at the first step; ``CaseResult.errors``
   keeps e(k) per step (and per lead l) to check that, and Figure A.21(a) draws both.

Outputs: ``linearization_errors.csv`` and Figures A.20-A.22 as PNG files.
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

from cfot.optim.mpc import HorizonQP, Plan, SlackPenalty, build_horizon_qp, shifted  # noqa: E402
from cfot.plant.discrete import DiscreteModel  # noqa: E402
from cfot.plant.vessel import ASV_LIMITS, CYBERSHIP_II, Hull, wrap_angle  # noqa: E402

CSV_NAME = "linearization_errors.csv"
CSV_COLUMNS = ("angle_deg", "scenario1_max_error_m", "scenario2_max_error_m")
FIGURE_NAMES = ("figA20_reference_paths.png", "figA21_scenario1.png", "figA22_scenario2.png")
DPI = 120
REFERENCE_MODES = ("time", "closest")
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
    velocity_penalty: SlackPenalty = SlackPenalty()
    """Exact-penalty weights of the soft velocity bounds (the project's MPC default)."""
    reference: str = "time"
    """Where step k's reference window starts: "time", at speed * k * dt along the path
    from the start; "closest", at the path point closest to the ASV (Section 3.2.2)."""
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
        if not all(w > 0 for w in self.input_weight):
            raise ValueError(f"StudySettings.input_weight must be positive (it keeps the QP strictly convex), got {self.input_weight!r}")
        if self.reference not in REFERENCE_MODES:
            raise ValueError(f"StudySettings.reference must be one of {REFERENCE_MODES}, got {self.reference!r}")

    def tracking_weight(self) -> np.ndarray:
        """Q over the state [north, east, yaw, u, v, r]."""
        return np.array([*self.pose_weight, *self.velocity_weight], float)


@dataclass(frozen=True, eq=False)
class Polyline:
    """Straight legs through ``waypoints`` [W, 2] (m, NED), parametrised by arc length s (m).

    The heading of a leg is its direction (0 = north, positive towards east), unwrapped
    along the path so that a turn straight back is one of +180 deg (to starboard).
    """

    waypoints: np.ndarray
    ends: np.ndarray = field(init=False, repr=False)  # [W] arc length at each waypoint
    headings: np.ndarray = field(init=False, repr=False)  # [W - 1] rad

    def __post_init__(self) -> None:
        w = np.asarray(self.waypoints, float)
        if w.ndim != 2 or w.shape[1] != 2 or len(w) < 2:
            raise ValueError(f"waypoints must have shape [W >= 2, 2], got {w.shape}")
        legs = np.diff(w, axis=0)
        length = np.linalg.norm(legs, axis=1)
        if np.any(length <= 0.0):
            raise ValueError("waypoints must not repeat: two consecutive waypoints are equal")
        object.__setattr__(self, "waypoints", w)
        object.__setattr__(self, "ends", np.concatenate([[0.0], np.cumsum(length)]))
        directions = np.arctan2(legs[:, 1], legs[:, 0])
        # Each turn in (-pi, pi]: a turn straight back is +pi whichever way the path goes (np.unwrap
        # leaves a difference of exactly -pi as it is: a turn to port).
        turns = wrap_angle(np.diff(directions))
        object.__setattr__(self, "headings", directions[0] + np.concatenate([[0.0], np.cumsum(turns)]))

    @property
    def length(self) -> float:
        return float(self.ends[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position [n, 2] and yaw [n] at arc lengths s (clipped to the path; at a corner
        itself, the outgoing leg's heading)."""
        s = np.clip(np.asarray(s, float), 0.0, self.length)
        leg = np.clip(np.searchsorted(self.ends, s, side="right") - 1, 0, len(self.headings) - 1)
        frac = (s - self.ends[leg]) / (self.ends[leg + 1] - self.ends[leg])
        w = self.waypoints
        return w[leg] + frac[:, None] * (w[leg + 1] - w[leg]), self.headings[leg]

    def project(self, point: np.ndarray, lo: float, hi: float) -> float:
        """The arc length in [lo, hi] of the path point closest to ``point`` (the
        smallest such s on a tie, so that a path doubling back is followed in order)."""
        point = np.asarray(point, float)
        best_s, best_d = lo, np.inf
        for i in range(len(self.headings)):
            a, b = max(lo, self.ends[i]), min(hi, self.ends[i + 1])
            if a > b:
                continue
            p0, p1 = self.waypoints[i], self.waypoints[i + 1]
            direction = (p1 - p0) / (self.ends[i + 1] - self.ends[i])
            s = float(np.clip(self.ends[i] + direction @ (point - p0), a, b))
            d = float(np.linalg.norm(p0 + (s - self.ends[i]) * direction - point))
            if d < best_d - 1e-12:
                best_s, best_d = s, d
        return best_s


@dataclass(frozen=True, eq=False)
class CaseResult:
    """One simulated case: the linearisation error per step and what produced it."""

    angle_deg: float
    path: Polyline
    seed_positions: np.ndarray  # [H+1, 2] m: the first step's seed trajectory
    states: np.ndarray  # [steps+1, 6]: the ASV's states (nonlinear model)
    arc_length: np.ndarray  # [steps] m: where on the path step k's reference starts
    errors_by_lead: np.ndarray  # [steps, H] m: |P_lin(k+l|k) - P_nl(k+l|k)|, l = 1..H

    @property
    def errors(self) -> np.ndarray:
        """e(k) [steps] (m): the largest error over the horizon, per step."""
        return self.errors_by_lead.max(axis=1)

    @property
    def max_error(self) -> float:
        return float(self.errors.max())


def reference_window(path: Polyline, s: float, settings: StudySettings, hull: Hull) -> tuple[np.ndarray, np.ndarray]:
    """x_ref(l) [H, 6] at arc lengths s + speed dt l (l = 1..H), and the feed-forward
    tau_ff(l) [H, 3] (l = 0..H-1): the steady force of [speed, 0, 0], 0 past the end."""
    H, step = settings.horizon, settings.speed * settings.dt
    along = s + step * np.arange(0, H + 1)
    position, yaw = path.at(along[1:])
    u = np.where(along < path.length, settings.speed, 0.0)
    zeros = np.zeros(H + 1)
    velocity = np.column_stack([u, zeros, zeros])
    return np.column_stack([position, yaw, velocity[1:]]), hull.steady_force(velocity[:-1])


def rollout(model: DiscreteModel, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """States x(0..H) [H+1, 6] of the nonlinear model (4) under the inputs [H, 3]."""
    states = [np.asarray(x0, float)]
    for tau in np.asarray(inputs, float):
        states.append(model.step(states[-1], tau))
    return np.vstack(states)


def prediction_errors(model: DiscreteModel, plan: Plan) -> np.ndarray:
    """|P_lin(l) - P_nl(l)| [H] (m), l = 1..H: the plan's positions from (8) against the
    nonlinear model's under the same inputs, from the same initial state ``plan.states[0]``."""
    nonlinear = rollout(model, plan.states[0], plan.inputs)
    return np.linalg.norm(plan.states[1:, :2] - nonlinear[1:, :2], axis=1)


def linearisation_error(model: DiscreteModel, plan: Plan) -> float:
    """e = max_l |P_lin(l) - P_nl(l)| (m): the largest of ``prediction_errors``."""
    return float(prediction_errors(model, plan).max())


def tracking_qp(
    model: DiscreteModel, x: np.ndarray, seed_inputs: np.ndarray, reference: np.ndarray, feed_forward: np.ndarray, settings: StudySettings
) -> HorizonQP:
    """One step's MPC: linearise along the seed inputs from the state x, track the
    reference states [H, 6], penalise the input's deviation from the feed-forward [H, 3]."""
    H = settings.horizon
    lim = ASV_LIMITS
    force_max = np.asarray(lim.force_max, float)
    lin = model.linearise(x, seed_inputs)
    return build_horizon_qp(
        lin,
        reference_state=reference,
        tracking_weight=settings.tracking_weight(),
        input_reference=feed_forward,
        input_weight=np.asarray(settings.input_weight, float),
        input_lower=np.tile(-force_max, (H, 1)),
        input_upper=np.tile(force_max, (H, 1)),
        velocity_lower=np.asarray(lim.velocity_min, float),
        velocity_upper=np.asarray(lim.velocity_max, float),
        velocity_penalty=settings.velocity_penalty,
    )


def simulate_case(model: DiscreteModel, path: Polyline, x0: np.ndarray, start: float, settings: StudySettings, angle_deg: float) -> CaseResult:
    """Run the successively linearised MPC for ``settings.steps`` steps from x0.

    The first seed is the steady surge force of ``speed`` held over the horizon (the
    straight line along the initial heading when x0 moves at ``speed``); each later
    seed is the last plan shifted with a zero appended. The reference of step k starts
    at arc length s_k: the point of the path closest to the ASV, searched forward of
    s_(k-1) over one horizon's length (``reference="closest"``), or start + speed k dt
    (``reference="time"``).
    """
    H, step = settings.horizon, settings.speed * settings.dt
    x = np.asarray(x0, float)
    inputs = np.tile(model.hull.steady_force(np.array([settings.speed, 0.0, 0.0])), (H, 1))
    seed_positions = rollout(model, x, inputs)[:, :2]
    states, arc, errors = [x], np.empty(settings.steps), np.empty((settings.steps, H))
    s, warm = start, None
    for k in range(settings.steps):
        if settings.reference == "closest":
            s = path.project(x[:2], s, s + step * H)
        else:
            s = start + step * k
        reference, feed_forward = reference_window(path, s, settings, model.hull)
        qp = tracking_qp(model, x, inputs, reference, feed_forward, settings)
        qp.warm = warm
        plan = qp.solve(solver=settings.solver)
        warm = qp.warm
        arc[k], errors[k] = s, prediction_errors(model, plan)
        x = model.step(x, plan.first_input)
        states.append(x)
        inputs = shifted(plan.inputs)  # the paper's seed: the plan shifted, a zero appended
    return CaseResult(angle_deg, path, seed_positions, np.vstack(states), arc, errors)


def scenario1_case(model: DiscreteModel, angle_deg: float, settings: StudySettings = StudySettings()) -> CaseResult:
    """Seed line north, reference path at ``angle_deg`` from north, both from the origin."""
    a = math.radians(angle_deg)
    path = Polyline(np.array([[0.0, 0.0], [settings.leg * math.cos(a), settings.leg * math.sin(a)]]))
    x0 = np.array([0.0, 0.0, 0.0, settings.speed, 0.0, 0.0])
    return simulate_case(model, path, x0, 0.0, settings, angle_deg)


def scenario2_case(model: DiscreteModel, angle_deg: float, settings: StudySettings = StudySettings()) -> CaseResult:
    """North for ``leg``, a plain corner turning ``angle_deg`` to starboard, ``leg`` more;
    the ASV starts on the path, moving north at ``speed``."""
    a = math.radians(angle_deg)
    corner = np.array([settings.leg, 0.0])
    path = Polyline(np.array([[0.0, 0.0], corner, corner + settings.leg * np.array([math.cos(a), math.sin(a)])]))
    start = max(0.0, settings.leg - settings.speed * settings.dt * (settings.steps // 2))
    x0 = np.array([start, 0.0, 0.0, settings.speed, 0.0, 0.0])
    return simulate_case(model, path, x0, start, settings, angle_deg)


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
    done = 0
    for name, run in (("scenario1", scenario1_case), ("scenario2", scenario2_case)):
        for angle in settings.angles_deg:
            cases[name].append(run(model, angle, settings))
            done += 1
            if progress is not None:
                progress(done, total)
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
    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
    colours = plt.cm.viridis(np.linspace(0.0, 1.0, len(cases["scenario1"])))
    for ax, name, title in zip(axes, ("scenario1", "scenario2"), ("(a) Scenario 1", "(b) Scenario 2")):
        for case, colour in zip(cases[name], colours):
            w = case.path.waypoints
            ax.plot(w[:, 1], w[:, 0], color=colour, lw=1.0, label=f"{case.angle_deg:g} deg")
            ax.plot(case.states[:, 1], case.states[:, 0], color=colour, lw=0.6, ls=":")
        first = cases[name][0]  # every case of a scenario starts from the same state and seed
        ax.plot(first.seed_positions[:, 1], first.seed_positions[:, 0], color="tab:red", lw=4.0, label="seed, first step")
        ax.plot(first.states[0, 1], first.states[0, 0], "k^", label="ASV start")
        ax.set_aspect("equal")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
    axes[1].legend(fontsize=6, ncol=1, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.suptitle("Reference paths (solid), ASV tracks (dotted)")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def _plot_errors(path: Path, cases: list[CaseResult], title: str, xlabel: str) -> None:
    """Figures A.21/A.22: (a) the largest error per angle (and the first step's), (b) the
    error per step for a few angles."""
    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(11, 4.5))
    angles = [c.angle_deg for c in cases]
    ax_a.plot(angles, [1e3 * c.max_error for c in cases], "o-", label="largest over the run")
    ax_a.plot(angles, [1e3 * c.errors[0] for c in cases], "s--", ms=4, label="first step")
    ax_a.legend(fontsize=8)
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
