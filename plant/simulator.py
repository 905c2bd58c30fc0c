"""The water: integrates the object and the ASVs over one sample, in two fidelities.

Whatever it is told, the plant applies only what the vessels can physically do, as a
real thruster and a real towline do: each ASV's thrust (own motion plus tow force) is
saturated at Table 2's force limits, and the force the towlines put on the object at
what five lines at their largest tension could give (``towline_capacity``).

``ideal`` (the paper's): each ASV moves by its own-motion input tau_i alone (the tow
force it delivers cancels the line's pull exactly); the object moves by the towline
forces the allocation assigned, Gamma F.

``coupled`` (beyond the paper): the lines are elastic catenaries between their ties
and the ASVs' actual positions; their tensions act on both ends. An ASV's thrust is
tau_i + F_i^tow (what it commands) plus what its onboard tension loop asks
(``cfot.plant.tension_loop``: a damper on its lines' tension rate, part of the vessel),
saturated together at Table 2; the line pulls it back with -sum T_j e_j, and the object
receives sum T_j e_j with the ties' moments. The lines are stiff (dT/dD up to EA/L =
1210 N/m, an ASV-object mode of ~0.85 s) and switch between slack and taut, so the joint
state is integrated over each sample by LSODA (scipy's ``odeint``: Adams while the motion
is smooth, BDF where it turns stiff, the step chosen to a relative tolerance of 1e-8),
with each line's tension solved from its span at every evaluation (``ScalarTension``).
The tensions are read 50 times a sample for their peaks and the snap loads
(``cfot.plant.snap_loads``). The mean force on the object over the sample is integrated
with the state. Tightening the tolerance a hundredfold moved the trajectory of eight
seconds of towing with a jerk by 4e-9 m (``tests/test_coupled.py`` bounds it at 1e-4 m).

Both plants move the hulls in the scenario's current, if it has one (``[environment]``):
their models are the controllers' with the current added (``cfot.world.plant_models``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.integrate import odeint

from cfot.plant.catenary import TENSION_MAX, Catenary, ScalarTension
from cfot.plant.discrete import DiscreteModel
from cfot.plant.formation import TowGeometry
from cfot.plant.snap_loads import SnapCounter
from cfot.plant.tension_loop import TensionLoopSettings
from cfot.plant.vessel import ASV_LIMITS, VesselLimits



@dataclass
class PlantStep:
    object_state: np.ndarray  # [6]
    asv_states: np.ndarray  # [N, 6]
    object_force: np.ndarray  # [3] the force the object received (mean over the sample for the coupled plant)
    tension: np.ndarray | None = None  # [M] horizontal tensions at the end of the sample (coupled)
    span: np.ndarray | None = None  # [M]
    tension_peak: np.ndarray | None = None  # [M] the largest tension of each line during the sample (coupled)
    snaps: np.ndarray | None = None  # [M] snap loads of each line during the sample (coupled, cfot.plant.snap_loads)


class Plant(Protocol):
    """The water over one sample: what ``cfot simulate`` and ``cfot plant`` integrate (IdealPlant, CoupledPlant)."""

    kind: str  # one of cfot.plant.kinds.PLANT_KINDS

    def step(self, object_state: np.ndarray, asv_states: np.ndarray, object_force: np.ndarray, asv_tau: np.ndarray, asv_tow: np.ndarray) -> PlantStep:
        """The states one sample on, from the object's allocated force [3] and each ASV's own-motion input and tow force [N, 3]."""
        ...


def saturated(value: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """``value`` clipped to [-limit, limit] (a NaN becomes 0: a thruster told nothing sensible does nothing)."""
    value = np.nan_to_num(np.asarray(value, float), nan=0.0)
    return np.clip(value, -np.asarray(limit, float), np.asarray(limit, float))


def saturated_thrust(asv_tau: np.ndarray, asv_tow: np.ndarray, limits: VesselLimits = ASV_LIMITS) -> tuple[np.ndarray, np.ndarray]:
    """Each ASV's own-motion input and tow force [N, 3] as its thrusters deliver them: the tow
    force and the total thrust tau + tow within ``limits.force_max``, the own motion what is left."""
    tau = np.nan_to_num(np.asarray(asv_tau, float), nan=0.0)
    tow = saturated(asv_tow, limits.force_max)
    total = saturated(tau + tow, limits.force_max)
    within = total == tau + tow  # what is within the limits is applied exactly as it was sent
    return np.where(within, tau, total - tow), tow


def towline_capacity(geometry: TowGeometry, tension_max: float = TENSION_MAX) -> np.ndarray:
    """The largest surge, sway force and moment [3] the lines could put on the object, each at
    ``tension_max`` and pulling whichever way: a bound no allocation can exceed."""
    lever = np.hypot(geometry.ties[:, 0], geometry.ties[:, 1])
    n = geometry.n_lines
    return np.array([n * tension_max, n * tension_max, tension_max * lever.sum()])


class IdealPlant:
    kind = "ideal"

    def __init__(self, object_model: DiscreteModel, asv_model: DiscreteModel, geometry: TowGeometry | None = None) -> None:
        self.object_model = object_model
        self.asv_model = asv_model
        self.capacity = towline_capacity(geometry or TowGeometry())

    def step(self, object_state, asv_states, object_force, asv_tau, asv_tow) -> PlantStep:
        force = saturated(object_force, self.capacity)
        tau, _ = saturated_thrust(asv_tau, asv_tow)
        obj = self.object_model.step(object_state, force)
        asvs = np.stack([self.asv_model.step(x, u) for x, u in zip(asv_states, tau)])
        return PlantStep(obj, asvs, force)


@dataclass(frozen=True)
class CoupledSettings:
    """How the coupled plant integrates a sample."""

    rtol: float = 1e-8  # LSODA's relative tolerance on the joint state
    atol: float = 1e-10  # its absolute tolerance (m, rad, m/s, rad/s)
    samples: int = 50  # points per sample at which the tensions are read (peaks, snap loads): every 20 ms at Ts = 1 s

    def __post_init__(self) -> None:
        for name in ("rtol", "atol"):
            value = getattr(self, name)
            if not (np.isfinite(value) and 0.0 < value < 1.0):
                raise ValueError(f"{name} must be a tolerance within (0, 1), got {value!r}")
        if not (isinstance(self.samples, int) and self.samples >= 2):
            raise ValueError(f"samples must be an integer >= 2, got {self.samples!r}")


class CoupledPlant:
    """The lines between the real vessel positions, integrated with the hulls (module docstring)."""

    kind = "coupled"

    def __init__(
        self,
        object_model: DiscreteModel,
        asv_model: DiscreteModel,
        geometry: TowGeometry,
        side_line: Catenary,
        lead_line: Catenary,
        settings: CoupledSettings = CoupledSettings(),
        loop: TensionLoopSettings = TensionLoopSettings(),
    ) -> None:
        self.object_model = object_model
        self.asv_model = asv_model
        self.geometry = geometry
        self.lines = [side_line] * 4 + [lead_line]
        self.settings = settings
        self.loop = loop
        self._tension = [ScalarTension(line) for line in self.lines]
        self._rate_gain = np.array([loop.rate_gain(line.length, line.axial_stiffness) for line in self.lines])
        self._force_max = np.asarray(ASV_LIMITS.force_max, float)
        self.snaps = SnapCounter(np.array([line.weight_per_length * line.length for line in self.lines]))
        n_asv = int(np.max(geometry.line_asv)) + 1
        self._owner = np.zeros((n_asv, len(self.lines)))  # [N, M]: 1 where line j is ASV i's
        self._owner[geometry.line_asv, np.arange(len(self.lines))] = 1.0
        self.evaluations = 0  # right-hand sides evaluated, for the benchmark

    def _lines(self, obj: np.ndarray, asvs: np.ndarray):
        """Tensions, slopes dT/dD, spans, unit vectors (tie to ASV, NED), tension rates and the ties' lever arms (NED)."""
        g = self.geometry
        c, s = np.cos(obj[2]), np.sin(obj[2])
        arm = g.ties @ np.array([[c, s], [-s, c]])  # R tie
        d = asvs[g.line_asv, :2] - obj[:2] - arm
        span = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)
        e = d / np.maximum(span, 1e-9)[:, None]
        ts = [f(x) for f, x in zip(self._tension, span.tolist())]
        tension = np.array([t for t, _ in ts])
        slope = np.array([k for _, k in ts])
        # Velocities over the ground (NED): the ASV's, and the tie's, v_obj + r x (R tie).
        ca, sa = np.cos(asvs[:, 2]), np.sin(asvs[:, 2])
        v_asv = np.stack([ca * asvs[:, 3] - sa * asvs[:, 4], sa * asvs[:, 3] + ca * asvs[:, 4]], 1)[g.line_asv]
        v_obj = np.array([c * obj[3] - s * obj[4], s * obj[3] + c * obj[4]])
        v_tie = v_obj + obj[5] * np.stack([-arm[:, 1], arm[:, 0]], 1)
        rate = slope * np.einsum("ij,ij->i", e, v_asv - v_tie)
        return tension, slope, span, e, rate, arm, ca, sa

    def _forces(self, obj, asvs, command):
        """The object's body force [3] and each ASV's applied body thrust and line pull [N, 3] at a state."""
        tension, _, _, e, rate, arm, ca, sa = self._lines(obj, asvs)
        f_ned = tension[:, None] * e  # on the object at each tie
        c, s = np.cos(obj[2]), np.sin(obj[2])
        fx, fy = f_ned.sum(0)
        moment = float(np.sum(arm[:, 0] * f_ned[:, 1] - arm[:, 1] * f_ned[:, 0]))
        object_force = np.array([c * fx + s * fy, -s * fx + c * fy, moment])
        pull = -(self._owner @ f_ned)  # [N, 2] NED, on each ASV
        loop = -(self._owner @ ((self._rate_gain * rate)[:, None] * e))  # the onboard loop's thrust, NED
        body = lambda v: np.stack([ca * v[:, 0] + sa * v[:, 1], -sa * v[:, 0] + ca * v[:, 1], np.zeros(len(v))], 1)  # noqa: E731
        thrust = np.clip(command + body(loop), -self._force_max, self._force_max)
        return object_force, thrust, body(pull), tension

    def _rhs(self, y: np.ndarray, t: float, command: np.ndarray) -> np.ndarray:
        self.evaluations += 1
        n = command.shape[0]
        obj, asvs = y[:6], y[6 : 6 + 6 * n].reshape(n, 6)
        object_force, thrust, pull, _ = self._forces(obj, asvs, command)
        out = np.empty_like(y)
        out[:6] = self.object_model.hull.f(obj, object_force)
        out[6 : 6 + 6 * n] = self.asv_model.hull.f(asvs, thrust + pull).ravel()
        out[6 + 6 * n :] = object_force  # its integral: the mean force over the sample
        return out

    def line_forces(self, object_state: np.ndarray, asv_states: np.ndarray):
        """Tensions, spans and the forces of the lines: on the object (body, with moment) and on each ASV (NED)."""
        obj, asvs = np.asarray(object_state, float), np.asarray(asv_states, float)
        tension, _, span, e, _, arm, _, _ = self._lines(obj, asvs)
        f_ned = tension[:, None] * e
        c, s = np.cos(obj[2]), np.sin(obj[2])
        fx, fy = f_ned.sum(0)
        moment = float(np.sum(arm[:, 0] * f_ned[:, 1] - arm[:, 1] * f_ned[:, 0]))
        return tension, span, np.array([c * fx + s * fy, -s * fx + c * fy, moment]), -(self._owner @ f_ned)

    def step(self, object_state, asv_states, object_force, asv_tau, asv_tow) -> PlantStep:
        """Integrate the joint state over one sample by LSODA; ``object_force`` (the allocation's) is not used: the lines decide."""
        obj = np.asarray(object_state, float)
        asvs = np.asarray(asv_states, float)
        tau, tow = saturated_thrust(asv_tau, asv_tow)
        command = tau + tow
        n = asvs.shape[0]
        y0 = np.concatenate([obj, asvs.ravel(), np.zeros(3)])
        dt = self.object_model.dt
        times = np.linspace(0.0, dt, self.settings.samples + 1)
        ys, info = odeint(self._rhs, y0, times, args=(command,), rtol=self.settings.rtol, atol=self.settings.atol, full_output=True, mxstep=100_000)
        if info["message"] != "Integration successful.":
            raise RuntimeError(f"the coupled plant's integration failed over a sample: {info['message']}")
        tensions = np.array([self._lines(y[:6], y[6 : 6 + 6 * n].reshape(n, 6))[0] for y in ys])
        end = ys[-1]
        obj_n, asvs_n = end[:6], end[6 : 6 + 6 * n].reshape(n, 6)
        _, span, _, _ = self.line_forces(obj_n, asvs_n)
        snaps = self.snaps.observe(tensions[1:])
        return PlantStep(obj_n, asvs_n, end[6 + 6 * n :] / dt, tensions[-1], span, tensions.max(axis=0), snaps)
