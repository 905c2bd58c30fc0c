"""The ADMM bookkeeping of Algorithm 1, step 3: dual update, residuals, stopping rule.

Residuals and tolerances follow Boyd et al. (2011, section 3.3.1) in the scaled form:
with u = lambda / rho the scaled dual (a pose, metres and radians),

    r = eta^s - z^s                 eps_pri  = sqrt(n) eps_abs + eps_rel max(|eta^s - o|, |z^s - o|)
    d = z^s - z^(s-1)               eps_dual = sqrt(n) eps_abs + eps_rel |u^s|

over the n = 3H entries of the horizon. The paper measures |eta| in absolute NED
coordinates, which gives Rotterdam a tolerance of 0.15-0.22 m, ten times the formation
tolerance (NOTES). Here every pose is taken relative to o, the vessel's pose at the
start of the step, so the rule does not depend on where the origin is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cfot.plant.vessel import wrap_angle


@dataclass(frozen=True)
class AdmmSettings:
    """The negotiation's stopping rule and iteration cap."""

    eps_abs: float = 1e-3  # Table 2
    eps_rel: float = 1e-3  # Table 2
    max_iterations: int = 20
    rho: tuple[float, float, float] = (10.0, 10.0, 50.0)  # penalty per pose component (north, east, yaw); both sides use it
    dual_decay: float = 0.0  # scaled duals carried to the next step, shifted, times this (0: reset)
    balance_ratio: float = 10.0  # mu of residual balancing: rho moves when one residual (over its tolerance) is this many times the other
    balance_step: float = 2.0  # tau of residual balancing: the factor rho moves by
    balance_max: float = 1000.0  # rho is kept within [1, balance_max] times its base value

    def __post_init__(self) -> None:
        if not (self.eps_abs > 0 and self.eps_rel >= 0):
            raise ValueError("AdmmSettings: eps_abs must be positive and eps_rel non-negative")
        if len(self.rho) != 3 or not all(np.isfinite(r) and r > 0 for r in self.rho):
            raise ValueError(f"AdmmSettings.rho must be three positive numbers, got {self.rho!r}")
        if isinstance(self.max_iterations, bool) or not (isinstance(self.max_iterations, int) and self.max_iterations >= 1):
            raise ValueError(f"AdmmSettings.max_iterations must be a positive integer, got {self.max_iterations!r}")
        if not (self.balance_ratio > 1.0 and self.balance_step >= 1.0 and self.balance_max >= 1.0):
            raise ValueError("AdmmSettings: balance_ratio must exceed 1, balance_step and balance_max be at least 1")
        if not 0.0 <= self.dual_decay <= 1.0:
            raise ValueError(f"AdmmSettings.dual_decay must be in [0, 1], got {self.dual_decay!r}")


@dataclass(frozen=True)
class Residuals:
    primal: float
    dual: float
    primal_tolerance: float
    dual_tolerance: float

    @property
    def converged(self) -> bool:
        return self.primal <= self.primal_tolerance and self.dual <= self.dual_tolerance


def pose_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a - b for poses [..., 3], the heading difference wrapped to (-pi, pi]."""
    d = np.asarray(a, float) - np.asarray(b, float)
    d[..., 2] = wrap_angle(d[..., 2])
    return d


def residuals(
    prediction: np.ndarray,
    expected: np.ndarray,
    expected_previous: np.ndarray,
    scaled_dual: np.ndarray,
    origin: np.ndarray,
    settings: AdmmSettings,
) -> Residuals:
    """Residuals and tolerances of one ASV at one iteration (all poses [H, 3])."""
    n = prediction.size
    r = np.linalg.norm(pose_difference(prediction, expected))
    d = np.linalg.norm(pose_difference(expected, expected_previous))
    scale = max(np.linalg.norm(pose_difference(prediction, origin)), np.linalg.norm(pose_difference(expected, origin)))
    root = np.sqrt(n) * settings.eps_abs
    return Residuals(
        primal=float(r),
        dual=float(d),
        primal_tolerance=float(root + settings.eps_rel * scale),
        dual_tolerance=float(root + settings.eps_rel * np.linalg.norm(scaled_dual)),
    )


def balanced_penalty(scale: float, res: Residuals, settings: AdmmSettings) -> float:
    """The factor on rho for the next iteration: residual balancing (Boyd et al. 2011, section 3.4.1).

    rho is doubled (``balance_step``) while the primal residual, over its tolerance, is more
    than ``balance_ratio`` times the dual residual over its own, and halved in the opposite
    case, within [1, ``balance_max``] times its base value. Each ASV and the coordinator
    apply the rule to the same residuals, so both sides of a consensus term keep the same
    rho; whoever holds the scaled dual u = lambda / rho rescales it by old / new.
    """
    if res.converged:
        return scale
    primal = res.primal / res.primal_tolerance
    dual = res.dual / res.dual_tolerance
    if primal > settings.balance_ratio * dual:
        return min(scale * settings.balance_step, settings.balance_max)
    if dual > settings.balance_ratio * primal:
        return max(scale / settings.balance_step, 1.0)
    return scale
