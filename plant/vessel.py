"""The 3-DOF surface-vessel model (1)-(3) of the paper, with CyberShip II's parameters.

State ``x = [north, east, yaw, u, v, r]`` (NED position in metres, yaw in radians, body
velocities in m/s and rad/s); input ``tau = [surge force, sway force, yaw moment]`` in
the body frame (N, N, N m).

    eta_dot = R(yaw) nu
    M nu_dot = -C(nu) nu - D(nu) nu + tau

M holds rigid-body and added mass, C(nu) is Fossen's skew-symmetric Coriolis-centripetal
matrix (so with D = 0 and tau = 0 the kinetic energy 1/2 nu' M nu is conserved), D is
the linear damping of the paper, or the 2004 paper's linear-plus-quadratic one.

The dynamics are written once, over scalar operations, so that the same text builds a
NumPy evaluation (vectorised over a batch of vessels) and a CasADi expression (for the
exact Jacobians of the discrete map, see ``cfot.plant.discrete``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

Damping = Literal["linear", "nonlinear"]
DAMPING_KINDS: tuple[str, ...] = ("linear", "nonlinear")


@dataclass(frozen=True)
class VesselParams:
    """Rigid-body, added-mass and damping coefficients of one hull (SI units).

    Hydrodynamic derivatives follow SNAME notation: ``X_u`` is the surge force per unit
    surge speed, ``N_abs_r_r`` the coefficient of ``|r| r`` in the yaw moment, and so on.
    """

    name: str
    length: float  # m
    width: float  # m
    mass: float  # kg
    inertia_z: float  # kg m^2, about the body origin's vertical axis
    x_g: float  # m, centre of gravity ahead of the body origin
    X_udot: float  # kg
    Y_vdot: float  # kg
    Y_rdot: float  # kg m
    N_vdot: float  # kg m
    N_rdot: float  # kg m^2
    X_u: float  # kg/s
    Y_v: float  # kg/s
    Y_r: float  # kg m/s
    N_v: float  # kg m/s
    N_r: float  # kg m^2/s
    X_abs_u_u: float = 0.0  # kg/m
    X_uuu: float = 0.0  # kg s/m^2
    Y_abs_v_v: float = 0.0  # kg/m
    Y_abs_r_v: float = 0.0  # kg
    Y_abs_v_r: float = 0.0  # kg
    Y_abs_r_r: float = 0.0  # kg m
    N_abs_v_v: float = 0.0  # kg
    N_abs_r_v: float = 0.0  # kg m
    N_abs_v_r: float = 0.0  # kg m
    N_abs_r_r: float = 0.0  # kg m^2


# Exponents (kg, m, s) of each coefficient's unit: Froude scaling by a length factor
# lam multiplies a quantity of unit kg^a m^b s^c by lam^(3a + b + c/2).
_UNITS: dict[str, tuple[int, int, int]] = {
    "length": (0, 1, 0),
    "width": (0, 1, 0),
    "mass": (1, 0, 0),
    "inertia_z": (1, 2, 0),
    "x_g": (0, 1, 0),
    "X_udot": (1, 0, 0),
    "Y_vdot": (1, 0, 0),
    "Y_rdot": (1, 1, 0),
    "N_vdot": (1, 1, 0),
    "N_rdot": (1, 2, 0),
    "X_u": (1, 0, -1),
    "Y_v": (1, 0, -1),
    "Y_r": (1, 1, -1),
    "N_v": (1, 1, -1),
    "N_r": (1, 2, -1),
    "X_abs_u_u": (1, -1, 0),
    "X_uuu": (1, -2, 1),
    "Y_abs_v_v": (1, -1, 0),
    "Y_abs_r_v": (1, 0, 0),
    "Y_abs_v_r": (1, 0, 0),
    "Y_abs_r_r": (1, 1, 0),
    "N_abs_v_v": (1, 0, 0),
    "N_abs_r_v": (1, 1, 0),
    "N_abs_v_r": (1, 1, 0),
    "N_abs_r_r": (1, 2, 0),
}

#: CyberShip II at model scale (Skjetne, Smogeli, Fossen 2004), as given in NOTES.
CYBERSHIP_II = VesselParams(
    name="CyberShip II",
    length=1.255,
    width=0.29,
    mass=23.8,
    inertia_z=1.76,
    x_g=0.046,
    X_udot=-2.0,
    Y_vdot=-10.0,
    Y_rdot=0.0,
    N_vdot=0.0,
    N_rdot=-1.0,
    X_u=-0.72253,
    Y_v=-0.88965,
    Y_r=-7.250,
    N_v=0.03130,
    N_r=-1.900,
    X_abs_u_u=-1.32742,
    X_uuu=-5.86643,
    Y_abs_v_v=-36.47287,
    Y_abs_r_v=-0.805,
    Y_abs_v_r=-0.845,
    Y_abs_r_r=-3.450,
    N_abs_v_v=3.95645,
    N_abs_r_v=0.130,
    N_abs_v_r=0.080,
    N_abs_r_r=-0.750,
)


def froude_scaled(params: VesselParams, length_factor: float, name: str | None = None) -> VesselParams:
    """The hull ``length_factor`` times larger, by Froude similarity.

    Lengths scale by lam, time by sqrt(lam), mass by lam^3; every coefficient by the
    ratio its units imply. Driven by forces scaled by lam^3 (moments lam^4), the scaled
    hull follows the original's trajectory scaled by lam in space and sqrt(lam) in time.
    """
    if not (length_factor > 0 and math.isfinite(length_factor)):
        raise ValueError(f"length_factor must be a positive finite number, got {length_factor!r}")
    changes = {}
    for key, (a, b, c) in _UNITS.items():
        changes[key] = getattr(params, key) * length_factor ** (3 * a + b + 0.5 * c)
    changes["name"] = name or f"{params.name} x{length_factor:g}"
    return dataclasses.replace(params, **changes)


def mass_matrix(p: VesselParams) -> np.ndarray:
    """M = M_RB + M_A (3x3), symmetric when Y_rdot == N_vdot."""
    m = p.mass
    return np.array(
        [
            [m - p.X_udot, 0.0, 0.0],
            [0.0, m - p.Y_vdot, m * p.x_g - p.Y_rdot],
            [0.0, m * p.x_g - p.N_vdot, p.inertia_z - p.N_rdot],
        ]
    )


def linear_damping_matrix(p: VesselParams) -> np.ndarray:
    """D_L (3x3), the paper's linear damping: D nu is the damping force."""
    return -np.array([[p.X_u, 0.0, 0.0], [0.0, p.Y_v, p.Y_r], [0.0, p.N_v, p.N_r]])


@dataclass(frozen=True)
class Hull:
    """A vessel's dynamics: its parameters, the damping model, the water's current and the derived matrices.

    With a current V_c (NED, steady and uniform, ``cfot.plant.environment``) the state's
    velocities stay those over the ground, nu; the hull meets the water with
    nu_r = nu - nu_c, nu_c = R(yaw)' V_c, and (Fossen 2011, eq. 10.138 and Property 10.1,
    which hold for a constant irrotational current)

        M nu_r_dot + C(nu_r) nu_r + D(nu_r) nu_r = tau,    nu_dot = nu_r_dot + nu_c_dot,

    where nu_c_dot = [r v_c, -r u_c, 0] is the body frame turning under the fixed current.
    A hull at rest in the water (nu_r = 0) with no thrust drifts with it exactly. Without a
    current (the default) the expressions are the current-free ones, operation for operation.
    """

    params: VesselParams
    damping: Damping = "linear"
    current: tuple[float, float] = (0.0, 0.0)  # m/s, the water's velocity over the ground (north, east)
    M: np.ndarray = field(init=False, repr=False, compare=False)
    M_inv: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.damping not in DAMPING_KINDS:
            raise ValueError(f"damping must be one of {DAMPING_KINDS}, got {self.damping!r}")
        current = tuple(float(c) for c in self.current)
        if len(current) != 2 or not all(math.isfinite(c) for c in current):
            raise ValueError(f"current must be a finite (north, east) velocity in m/s, got {self.current!r}")
        object.__setattr__(self, "current", current)
        M = mass_matrix(self.params)
        object.__setattr__(self, "M", M)
        object.__setattr__(self, "M_inv", np.linalg.inv(M))

    # The dynamics over scalar operations, shared by NumPy and CasADi.
    def coriolis_times_nu(self, u, v, r):
        """C(nu) nu, with Fossen's skew-symmetric C parametrised by M."""
        M = self.M
        m11, m22 = M[0, 0], M[1, 1]
        m23 = 0.5 * (M[1, 2] + M[2, 1])
        c13 = -m22 * v - m23 * r
        c23 = m11 * u
        return (c13 * r, c23 * r, -c13 * u - c23 * v)

    def damping_times_nu(self, u, v, r, fabs):
        """D(nu) nu: linear, or linear plus the 2004 paper's quadratic and cubic terms."""
        p = self.params
        d11 = -p.X_u
        d22, d23 = -p.Y_v, -p.Y_r
        d32, d33 = -p.N_v, -p.N_r
        if self.damping == "nonlinear":
            au, av, ar = fabs(u), fabs(v), fabs(r)
            d11 = d11 - p.X_abs_u_u * au - p.X_uuu * u * u
            d22 = d22 - p.Y_abs_v_v * av - p.Y_abs_r_v * ar
            d23 = d23 - p.Y_abs_v_r * av - p.Y_abs_r_r * ar
            d32 = d32 - p.N_abs_v_v * av - p.N_abs_r_v * ar
            d33 = d33 - p.N_abs_v_r * av - p.N_abs_r_r * ar
        return (d11 * u, d22 * v + d23 * r, d32 * v + d33 * r)

    def derivatives(self, x, tau, cos, sin, fabs):
        """x_dot = f(x, tau) as a tuple of six expressions (any array-like backend)."""
        _, _, yaw, u, v, r = x
        c, s = cos(yaw), sin(yaw)
        drifting = self.current[0] != 0.0 or self.current[1] != 0.0
        if drifting:  # the body-frame current nu_c = R' V_c; the hydrodynamics see nu_r = nu - nu_c
            uc = c * self.current[0] + s * self.current[1]
            vc = -s * self.current[0] + c * self.current[1]
            ur, vr = u - uc, v - vc
        else:
            ur, vr = u, v
        cu, cv, cr = self.coriolis_times_nu(ur, vr, r)
        du, dv, dr = self.damping_times_nu(ur, vr, r, fabs)
        rhs = (tau[0] - cu - du, tau[1] - cv - dv, tau[2] - cr - dr)
        Mi = self.M_inv
        acc = tuple(Mi[i, 0] * rhs[0] + Mi[i, 1] * rhs[1] + Mi[i, 2] * rhs[2] for i in range(3))
        if drifting:
            acc = (acc[0] + r * vc, acc[1] - r * uc, acc[2])
        return (c * u - s * v, s * u + c * v, r, acc[0], acc[1], acc[2])

    def f(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """x_dot for states ``x`` [..., 6] and inputs ``tau`` [..., 3] (NumPy)."""
        x = np.asarray(x, dtype=float)
        tau = np.asarray(tau, dtype=float)
        out = self.derivatives(np.moveaxis(x, -1, 0), np.moveaxis(tau, -1, 0), np.cos, np.sin, np.abs)
        return np.stack(np.broadcast_arrays(*out), axis=-1)

    def kinetic_energy(self, nu: np.ndarray) -> float:
        nu = np.asarray(nu, dtype=float)
        return 0.5 * float(nu @ self.M @ nu)

    def steady_force(self, nu: np.ndarray, nu_dot: np.ndarray | None = None) -> np.ndarray:
        """tau = M nu_dot + C(nu) nu + D(nu) nu: what it takes to move as (nu, nu_dot).

        ``nu`` may be a batch [..., 3]. Used as the feed-forward along a reference.
        """
        nu = np.asarray(nu, dtype=float)
        u, v, r = np.moveaxis(nu, -1, 0)
        c = self.coriolis_times_nu(u, v, r)
        d = self.damping_times_nu(u, v, r, np.abs)
        out = np.stack(np.broadcast_arrays(*(c[i] + d[i] for i in range(3))), axis=-1)
        if nu_dot is not None:
            out = out + np.asarray(nu_dot, dtype=float) @ self.M.T
        return out


def rotation(yaw: float) -> np.ndarray:
    """R(yaw) for the position part: body-frame vector -> NED vector (2x2)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def wrap_angle(angle):
    """Map angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(angle), 2.0 * np.pi)


@dataclass(frozen=True)
class VesselLimits:
    """Velocity and force limits and the safety distance of a vessel (Table 2, model scale)."""

    velocity_min: tuple[float, float, float]  # (m/s, m/s, rad/s)
    velocity_max: tuple[float, float, float]
    force_max: tuple[float, float, float]  # (N, N, N m); the minimum is its negative
    safety_distance: float  # m, from an obstacle's edge to the vessel's centre

    @property
    def force_min(self) -> tuple[float, float, float]:
        return tuple(-f for f in self.force_max)


#: Table 2, ASV.
ASV_LIMITS = VesselLimits(
    velocity_min=(0.0, -0.7, -math.radians(20.0)),
    velocity_max=(0.7, 0.7, math.radians(20.0)),
    force_max=(10.0, 10.0, 2.0),
    safety_distance=1.255 / 2,
)

#: Table 2, object. Its force limits [15, 15, 2] are *not* used: what the towlines can
#: deliver bounds the object's force instead (coordinator.allocation.force_envelope).
OBJECT_LIMITS = VesselLimits(
    velocity_min=(0.0, -0.7, -math.radians(10.0)),
    velocity_max=(0.7, 0.7, math.radians(10.0)),
    force_max=(15.0, 15.0, 2.0),
    safety_distance=1.255 * 2,
)
