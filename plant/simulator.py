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
tau_i + F_i^tow (what it commands), the line pulls it back with -sum T_j e_j, and
the object receives sum T_j e_j with the ties' moments. The lines are stiff
(dT/dD ~ 1200 N/m near 0.77 m), so the joint state is integrated by RK4 with many
sub-steps (default 200 per second: the fastest line mode, ASV mass 26 kg on
1200 N/m, has a period of ~0.9 s, and RK4 at 5 ms keeps it accurate).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from cfot.plant.catenary import TENSION_MAX, Catenary
from cfot.plant.discrete import DiscreteModel
from cfot.plant.formation import TowGeometry
from cfot.plant.vessel import ASV_LIMITS, VesselLimits

PLANT_KINDS = ("ideal", "coupled")


@dataclass
class PlantStep:
    object_state: np.ndarray  # [6]
    asv_states: np.ndarray  # [N, 6]
    object_force: np.ndarray  # [3] the force the object received (mean over the sample for the coupled plant)
    tension: np.ndarray | None = None  # [M] horizontal tensions at the end of the sample (coupled)
    span: np.ndarray | None = None  # [M]


class Plant(Protocol):
    """The water over one sample: what ``cfot simulate`` and ``cfot plant`` integrate (IdealPlant, CoupledPlant)."""

    kind: str  # one of PLANT_KINDS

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


class CoupledPlant:
    kind = "coupled"

    def __init__(
        self,
        object_model: DiscreteModel,
        asv_model: DiscreteModel,
        geometry: TowGeometry,
        side_line: Catenary,
        lead_line: Catenary,
        substeps: int = 200,
    ) -> None:
        self.object_model = object_model
        self.asv_model = asv_model
        self.geometry = geometry
        self.lines = [side_line] * 4 + [lead_line]
        self.substeps = substeps

    def line_forces(self, object_state: np.ndarray, asv_states: np.ndarray):
        """Tensions, spans and the forces of the lines: on the object (body, with moment) and on each ASV (NED)."""
        g = self.geometry
        c, s = np.cos(object_state[2]), np.sin(object_state[2])
        R = np.array([[c, -s], [s, c]])
        ties_ned = object_state[:2] + g.ties @ R.T
        d = asv_states[g.line_asv, :2] - ties_ned
        span = np.hypot(d[:, 0], d[:, 1])
        e = d / np.maximum(span, 1e-9)[:, None]
        tension = np.empty(span.shape[0])
        tension[:4] = self.lines[0].tension(span[:4])
        tension[4] = self.lines[4].tension(float(span[4]))
        f_ned = tension[:, None] * e  # on the object at each tie
        f_body = f_ned @ R  # R' f
        moment = g.ties[:, 0] * f_body[:, 1] - g.ties[:, 1] * f_body[:, 0]
        object_force = np.array([f_body[:, 0].sum(), f_body[:, 1].sum(), moment.sum()])
        on_asv = np.zeros((asv_states.shape[0], 2))
        np.add.at(on_asv, g.line_asv, -f_ned)
        return tension, span, object_force, on_asv

    def _derivative(self, obj, asvs, asv_tau, asv_tow):
        _, _, object_force, on_asv = self.line_forces(obj, asvs)
        c, s = np.cos(asvs[:, 2]), np.sin(asvs[:, 2])
        pull_body = np.stack([c * on_asv[:, 0] + s * on_asv[:, 1], -s * on_asv[:, 0] + c * on_asv[:, 1], np.zeros(len(asvs))], 1)
        thrust = asv_tau + asv_tow + pull_body
        return self.object_model.hull.f(obj, object_force), self.asv_model.hull.f(asvs, thrust), object_force

    def step(self, object_state, asv_states, object_force, asv_tau, asv_tow) -> PlantStep:
        """Integrate the joint state; ``object_force`` (the allocation's) is not used: the lines decide."""
        obj = np.asarray(object_state, float).copy()
        asvs = np.asarray(asv_states, float).copy()
        asv_tau, asv_tow = saturated_thrust(asv_tau, asv_tow)
        h = self.object_model.dt / self.substeps
        mean_force = np.zeros(3)
        for _ in range(self.substeps):
            k1o, k1a, f1 = self._derivative(obj, asvs, asv_tau, asv_tow)
            k2o, k2a, f2 = self._derivative(obj + 0.5 * h * k1o, asvs + 0.5 * h * k1a, asv_tau, asv_tow)
            k3o, k3a, f3 = self._derivative(obj + 0.5 * h * k2o, asvs + 0.5 * h * k2a, asv_tau, asv_tow)
            k4o, k4a, f4 = self._derivative(obj + h * k3o, asvs + h * k3a, asv_tau, asv_tow)
            obj = obj + (h / 6) * (k1o + 2 * k2o + 2 * k3o + k4o)
            asvs = asvs + (h / 6) * (k1a + 2 * k2a + 2 * k3a + k4a)
            mean_force += (f1 + 2 * f2 + 2 * f3 + f4) / (6 * self.substeps)
        tension, span, _, _ = self.line_forces(obj, asvs)
        return PlantStep(obj, asvs, mean_force, tension, span)
