"""An ASV's controller built from a scenario's world and settings (no I/O)."""

from __future__ import annotations

from cfot.agents.controller import AsvController, AsvSettings
from cfot.optim.admm import AdmmSettings
from cfot.settings import World
from cfot.plant.vessel import ASV_LIMITS


def build_agent(w: World, index: int, settings: AsvSettings, admm: AdmmSettings) -> AsvController:
    """ASV ``index`` (0-based) of the formation."""
    if not 0 <= index < w.geometry.n_asv:
        raise ValueError(f"ASV index {index} is outside the formation of {w.geometry.n_asv}")
    return AsvController(index, w.asv_model, settings, admm, ASV_LIMITS)
