"""The coordinator built from a scenario's world and settings (no I/O)."""

from __future__ import annotations

from cfot.optim.admm import AdmmSettings
from cfot.settings import World
from cfot.coordinator.allocation import AllocationSettings, ConstantAllocation, TowlineAllocation
from cfot.coordinator.negotiation import Coordinator
from cfot.coordinator.object_mpc import ObjectController, ObjectSettings
from cfot.plant.catenary import MODEL_SCALE
from cfot.plant.vessel import OBJECT_LIMITS

CONFIGURATIONS = ("constant", "towline")


def build_coordinator(
    w: World,
    configuration: str,
    settings: ObjectSettings,
    admm: AdmmSettings,
    allocation_settings: AllocationSettings,
) -> Coordinator:
    if configuration not in CONFIGURATIONS:
        raise ValueError(f"configuration must be one of {CONFIGURATIONS}, got {configuration!r}")
    H = settings.horizon
    kind = ConstantAllocation if configuration == "constant" else TowlineAllocation
    allocation = kind(w.geometry, MODEL_SCALE, allocation_settings, H)
    lo, hi = allocation.envelope()
    controller = ObjectController(w.object_model, lo, hi, settings, admm, OBJECT_LIMITS)
    return Coordinator(controller, allocation, w.reference, w.encounters, w.moving_obstacles, admm, w.geometry.n_asv)
