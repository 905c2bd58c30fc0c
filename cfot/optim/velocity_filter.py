"""A one-step safety filter for the velocity box, on the nonlinear model.

The MPC bounds its *linearised* prediction's velocities; the plant integrates the
nonlinear model, and the difference (Coriolis coupling, mostly: m22 v r in surge) put
ASVs that planned u = 0 exactly at u = -0.002 m/s in the plant. Velocities have
relative degree one: the velocity one sample on is a smooth, nearly affine function of
the input held over the sample, nu(k+1) = g(x(k), tau), with d nu(k+1)/d tau = B_nu
invertible (positive definite M^-1 dt to first order). So the input can be corrected
to put nu(k+1) inside the box exactly, on the nonlinear model, by a few Newton steps of

    min |tau' - tau|^2  s.t.  lo <= g(x, tau) + B_nu (tau' - tau) <= hi,  tau' in the thrust box

each a 3-variable QP. Where the thrust box leaves no such input (the bound cannot be
held), the filter returns the input closest to it and says so: the caller counts and
logs that step. The velocity box is then forward invariant whenever the thrust left
after the tow force can overcome damping and Coriolis at the bound, which Table 2's
10 N / 2 N m can at the ASV's 0.7 m/s, 20 deg/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cfot.optim.qp import QP, QPError, solve
from cfot.plant.discrete import DiscreteModel

INSIDE = 1e-7  # m/s, rad/s: the filter aims this far inside the box, so rounding cannot leave it


@dataclass(frozen=True)
class VelocityRows:
    """Bounds on linear combinations of the next velocity: lower <= normals @ nu <= upper."""

    normals: np.ndarray  # [m, 3]
    lower: np.ndarray  # [m]
    upper: np.ndarray  # [m]

    def __add__(self, other: "VelocityRows") -> "VelocityRows":
        """Both sets of rows, held together."""
        return VelocityRows(np.vstack([self.normals, other.normals]), np.concatenate([self.lower, other.lower]), np.concatenate([self.upper, other.upper]))


def checked_easing(value: float) -> float:
    """``value`` as a stop's easing factor, refused unless it is within [0, 1) (1 would never let a speed fall)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and 0.0 <= value < 1.0):
        raise ValueError(f"stop_easing must be a number within [0, 1), got {value!r}")
    return float(value)


def easing_rows(normals: np.ndarray, velocity: np.ndarray, easing: float) -> VelocityRows:
    """A stop eased: each surge-like combination ``normals`` [m, 3] of the next velocity at least
    ``easing`` times what it is in ``velocity`` [3] now (nothing asked of one that is not positive).

    The speed then falls at most geometrically, by the factor ``easing`` per sample, never
    to zero in one: a brake released within a sample is what the coupled plant's lines do
    not deliver as the model does (README, "The coupled plant").
    """
    normals = np.atleast_2d(np.asarray(normals, float))
    now = normals @ np.asarray(velocity, float)
    return VelocityRows(normals, easing * np.maximum(now, 0.0), np.full(len(now), np.inf))


@dataclass(frozen=True)
class FilteredInput:
    tau: np.ndarray  # [3] the input to apply
    corrected: bool  # the MPC's input would have left the box and was changed
    feasible: bool  # the next velocity lies inside the box (on the model)


def filter_velocity(
    model: DiscreteModel,
    state: np.ndarray,
    tau: np.ndarray,
    tau_lower: np.ndarray,
    tau_upper: np.ndarray,
    velocity_lower: np.ndarray,
    velocity_upper: np.ndarray,
    iterations: int = 4,
    drift: np.ndarray | None = None,
    rows: VelocityRows | None = None,
) -> FilteredInput:
    """``tau`` [3] changed as little as possible so that the model's velocity one sample on stays in the box.

    ``drift`` [6], if given, is the disturbance estimate's change of the state over the
    sample (``cfot.optim.disturbance``): the model's next velocity is then g(x, tau) + drift's.
    ``rows``, if given, are further bounds on that velocity, held with the box.
    """
    offset = np.zeros(3) if drift is None else np.asarray(drift, float)[3:]
    A = np.eye(3)
    lo = np.asarray(velocity_lower, float) + INSIDE
    hi = np.asarray(velocity_upper, float) - INSIDE
    if rows is not None:
        A = np.vstack([A, rows.normals])
        lo = np.concatenate([lo, rows.lower + INSIDE])
        hi = np.concatenate([hi, rows.upper - INSIDE])
    t_lo, t_hi = np.asarray(tau_lower, float), np.asarray(tau_upper, float)
    tau0 = np.clip(np.asarray(tau, float), t_lo, t_hi)
    current = tau0
    if not np.all(np.isfinite(state)) or not np.all(np.isfinite(tau0)):
        return FilteredInput(current, False, False)
    nu = model.step(state, current)[3:] + offset
    if _inside(A @ nu, lo, hi):
        return FilteredInput(current, False, True)
    for _ in range(iterations):
        _, _, B = model.jacobians(state, current)
        Bv = A @ B[3:, :]
        # variables d = tau' - tau0; rows A Bv (tau0 + d - current) within [lo - A nu, hi - A nu]
        shift = Bv @ (tau0 - current)
        qp = QP(
            P=np.eye(3), q=np.zeros(3), C=Bv,
            l=lo - A @ nu - shift, u=hi - A @ nu - shift,
            lb=t_lo - tau0, ub=t_hi - tau0,
        )
        try:
            d = solve(qp).x
        except QPError:
            break
        current = tau0 + d
        nu = model.step(state, current)[3:] + offset
        if _inside(A @ nu, lo, hi):
            return FilteredInput(current, True, True)
    # No input in the thrust box holds the box: the one that comes closest (brake hardest).
    best = _closest(model, state, tau0, t_lo, t_hi, A, lo, hi, offset)
    return FilteredInput(best, True, False)


def _inside(values: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    return bool(np.all(values >= lo - INSIDE) and np.all(values <= hi + INSIDE))


def _closest(model, state, tau0, t_lo, t_hi, A, lo, hi, offset) -> np.ndarray:
    """The thrust-box input minimising the velocity's violation of its bounds, linearised at tau0."""
    nu = A @ (model.step(state, tau0)[3:] + offset)
    _, _, B = model.jacobians(state, tau0)
    Bv = A @ B[3:, :]
    target = np.clip(nu, lo, hi)
    # least squares |Bv d - (target - nu)| over the box, by a QP in d with a small proximal term
    qp = QP(P=Bv.T @ Bv + 1e-9 * np.eye(3), q=-Bv.T @ (target - nu), C=np.zeros((0, 3)), l=np.zeros(0), u=np.zeros(0), lb=t_lo - tau0, ub=t_hi - tau0)
    try:
        return tau0 + solve(qp).x
    except QPError:
        return tau0
