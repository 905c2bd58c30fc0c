"""The 3-DOF vessel model (1)-(3): CyberShip II's matrices, the energy balance of
Fossen's skew-symmetric C(nu), Froude similarity, and the NumPy evaluation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cfot.plant.discrete import DiscreteModel
from cfot.plant.vessel import (
    CYBERSHIP_II,
    DAMPING_KINDS,
    Hull,
    froude_scaled,
    linear_damping_matrix,
    mass_matrix,
    wrap_angle,
)

#: Every hydrodynamic damping derivative: the SNAME coefficients of a velocity (not of an acceleration, "dot").
DAMPING_FIELDS = [
    f.name
    for f in dataclasses.fields(CYBERSHIP_II)
    if f.name[0] in "XYN" and f.name[1] == "_" and not f.name.endswith("dot")
]
UNDAMPED = dataclasses.replace(CYBERSHIP_II, **{name: 0.0 for name in DAMPING_FIELDS})
DT = 0.1  # s
DURATION = 60.0  # s
STEPS = int(round(DURATION / DT))


def random_velocities(rng: np.random.Generator, count: int) -> np.ndarray:
    """Body velocities [count, 3] of the order of the ASV's limits (0.7 m/s, 20 deg/s)."""
    return rng.uniform(-1.0, 1.0, (count, 3)) * np.array([0.7, 0.7, math.radians(20.0)])


def roll_out(model: DiscreteModel, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """States x(0..K) [K+1, 6] under the held inputs [K, 3]."""
    states = [np.asarray(x0, float)]
    for tau in inputs:
        states.append(model.step(states[-1], tau))
    return np.array(states)


def test_damping_fields_cover_every_damping_coefficient():
    """The undamped hull used below has every damping derivative (linear and nonlinear) at zero, and only those."""
    assert set(DAMPING_FIELDS) == {
        "X_u", "Y_v", "Y_r", "N_v", "N_r",
        "X_abs_u_u", "X_uuu", "Y_abs_v_v", "Y_abs_r_v", "Y_abs_v_r", "Y_abs_r_r",
        "N_abs_v_v", "N_abs_r_v", "N_abs_v_r", "N_abs_r_r",
    }  # fmt: skip
    for kind in DAMPING_KINDS:
        hull = Hull(UNDAMPED, kind)
        nu = np.array([0.4, -0.3, 0.2])
        np.testing.assert_array_equal(hull.damping_times_nu(*nu, np.abs), (0.0, 0.0, 0.0))


def test_mass_and_damping_matrices_match_notes():
    """M = M_RB + M_A and the linear D of CyberShip II equal the matrices printed in NOTES (model section)."""
    M = np.array([[25.8, 0.0, 0.0], [0.0, 33.8, 1.0948], [0.0, 1.0948, 2.76]])
    D = np.array([[0.72253, 0.0, 0.0], [0.0, 0.88965, 7.25], [0.0, -0.0313, 1.9]])
    np.testing.assert_allclose(mass_matrix(CYBERSHIP_II), M, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Hull(CYBERSHIP_II).M, M, rtol=0, atol=1e-12)
    np.testing.assert_allclose(linear_damping_matrix(CYBERSHIP_II), D, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Hull(CYBERSHIP_II).M_inv @ M, np.eye(3), atol=1e-12)


def test_linear_damping_force_is_d_times_nu():
    """With linear damping, D(nu) nu is the constant matrix D times nu."""
    hull = Hull(CYBERSHIP_II, "linear")
    D = linear_damping_matrix(CYBERSHIP_II)
    for nu in random_velocities(np.random.default_rng(3), 5):
        np.testing.assert_allclose(hull.damping_times_nu(*nu, np.abs), D @ nu, rtol=1e-14, atol=1e-15)


def test_coriolis_does_no_work():
    """C(nu) is skew-symmetric: the Coriolis-centripetal force does no work, nu' C(nu) nu = 0."""
    hull = Hull(CYBERSHIP_II)
    for nu in random_velocities(np.random.default_rng(0), 20):
        power = float(np.dot(hull.coriolis_times_nu(*nu), nu))
        assert abs(power) < 1e-13


@pytest.mark.parametrize("kind", DAMPING_KINDS)
def test_undamped_unforced_motion_conserves_kinetic_energy(kind):
    """With D = 0 and tau = 0, 1/2 nu' M nu stays constant over 60 s (relative drift < 1e-6)."""
    model = DiscreteModel(Hull(UNDAMPED, kind), DT)
    rng = np.random.default_rng(1)
    for nu in random_velocities(rng, 3):
        x0 = np.concatenate([rng.normal(size=2), [rng.uniform(-math.pi, math.pi)], nu])
        states = roll_out(model, x0, np.zeros((STEPS, 3)))
        energy = np.array([model.hull.kinetic_energy(x[3:]) for x in states])
        assert np.max(np.abs(energy / energy[0] - 1.0)) < 1e-6
        # The motion is not trivial: the velocities did change direction.
        assert np.linalg.norm(states[-1, 3:] - nu) > 1e-3


@pytest.mark.parametrize("kind", DAMPING_KINDS)
def test_energy_balance_with_damping(kind):
    """With tau = 0 the kinetic energy changes only by the damping power: E(t) - E(0) = -int_0^t nu' D(nu) nu."""
    hull = Hull(CYBERSHIP_II, kind)
    # Fine samples: a Simpson quadrature of the power at 0.01 s is exact to far below the tolerance.
    model = DiscreteModel(hull, 0.01, substeps=1)
    rng = np.random.default_rng(2)
    for nu in random_velocities(rng, 3):
        states = roll_out(model, np.concatenate([[0.0, 0.0, 0.3], nu]), np.zeros((1000, 3)))
        nus = states[:, 3:]
        energy = 0.5 * np.einsum("ki,ij,kj->k", nus, hull.M, nus)
        power = np.array([np.dot(hull.damping_times_nu(*v, np.abs), v) for v in nus])
        dissipated = (0.01 / 3.0) * (power[0] + power[-1] + 4.0 * power[1:-1:2].sum() + 2.0 * power[2:-1:2].sum())
        assert energy[-1] - energy[0] == pytest.approx(-dissipated, rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("kind", DAMPING_KINDS)
def test_surge_motion_loses_energy_monotonically(kind):
    """Coasting straight ahead (v = r = 0, tau = 0) the hull stays in pure surge and its energy falls at every step."""
    model = DiscreteModel(Hull(CYBERSHIP_II, kind), DT)
    for u0 in (0.7, 0.2, -0.4):
        states = roll_out(model, np.array([0.0, 0.0, 0.5, u0, 0.0, 0.0]), np.zeros((STEPS, 3)))
        assert np.max(np.abs(states[:, 4:])) < 1e-14
        energy = np.array([model.hull.kinetic_energy(x[3:]) for x in states])
        assert np.all(np.diff(energy) < 0.0)


@pytest.mark.parametrize("kind", DAMPING_KINDS)
def test_random_coasting_energy_decays(kind):
    """Coasting from random velocities with tau = 0, the energy after 60 s is a small fraction of the initial one."""
    model = DiscreteModel(Hull(CYBERSHIP_II, kind), DT)
    for nu in random_velocities(np.random.default_rng(4), 4):
        states = roll_out(model, np.concatenate([[0.0, 0.0, 0.0], nu]), np.zeros((STEPS, 3)))
        e0 = model.hull.kinetic_energy(nu)
        assert model.hull.kinetic_energy(states[-1, 3:]) < 0.2 * e0


@pytest.mark.parametrize("kind", DAMPING_KINDS)
def test_sway_yaw_damping_is_not_passive(kind):
    """CyberShip II's sway-yaw damping is not dissipative everywhere (D + D' is indefinite, NOTES' directional
    instability): coasting from nu = [0, 0.01, -0.003] with tau = 0 the kinetic energy first *increases*.
    So "energy decreases monotonically" holds along pure surge, not for every initial velocity."""
    D = linear_damping_matrix(CYBERSHIP_II)
    assert np.linalg.eigvalsh(D + D.T).min() < 0.0
    model = DiscreteModel(Hull(CYBERSHIP_II, kind), DT)
    nu = np.array([0.0, 0.01, -0.003])
    x1 = model.step(np.concatenate([[0.0, 0.0, 0.0], nu]), np.zeros(3))
    assert model.hull.kinetic_energy(x1[3:]) > model.hull.kinetic_energy(nu)


@pytest.mark.parametrize("kind", DAMPING_KINDS)
@pytest.mark.parametrize("lam", [2.0, 3.7])
def test_froude_scaled_hull_reproduces_scaled_trajectory(kind, lam):
    """Froude similarity: the hull scaled by lam, driven by forces x lam^3 and moments x lam^4 and sampled at
    dt sqrt(lam), follows the original trajectory with positions x lam, u, v x sqrt(lam), r / sqrt(lam)."""
    rng = np.random.default_rng(5)
    steps = 80
    inputs = rng.uniform(-1.0, 1.0, (steps, 3)) * np.array([6.0, 3.0, 1.0])
    x0 = np.array([1.0, -2.0, 0.4, 0.3, 0.05, -0.1])
    original = roll_out(DiscreteModel(Hull(CYBERSHIP_II, kind), DT), x0, inputs)
    state_scale = np.array([lam, lam, 1.0, math.sqrt(lam), math.sqrt(lam), 1.0 / math.sqrt(lam)])
    input_scale = np.array([lam**3, lam**3, lam**4])
    scaled_model = DiscreteModel(Hull(froude_scaled(CYBERSHIP_II, lam), kind), DT * math.sqrt(lam))
    scaled = roll_out(scaled_model, x0 * state_scale, inputs * input_scale)
    expected = original * state_scale
    scale = np.max(np.abs(expected), axis=0)
    assert np.max(np.abs(scaled - expected) / scale) < 1e-9
    # The trajectory was not trivial: it moved by several lengths and turned.
    assert np.ptp(original[:, 0]) + np.ptp(original[:, 1]) > 1.0
    assert np.ptp(original[:, 2]) > 0.1


def test_froude_scaling_by_one_is_identity_and_composes():
    """Scaling by 1 changes no coefficient; scaling by 2 then by 1.5 equals scaling by 3."""
    same = froude_scaled(CYBERSHIP_II, 1.0)
    twice = froude_scaled(froude_scaled(CYBERSHIP_II, 2.0), 1.5)
    thrice = froude_scaled(CYBERSHIP_II, 3.0)
    for f in dataclasses.fields(CYBERSHIP_II):
        if f.name == "name":
            continue
        assert getattr(same, f.name) == pytest.approx(getattr(CYBERSHIP_II, f.name), rel=1e-15)
        assert getattr(twice, f.name) == pytest.approx(getattr(thrice, f.name), rel=1e-12)


@pytest.mark.parametrize("kind", DAMPING_KINDS)
def test_batch_derivatives_equal_rowwise(kind):
    """Hull.f over a batch [K, 6] x [K, 3] equals f evaluated row by row (and broadcasts one input)."""
    hull = Hull(CYBERSHIP_II, kind)
    rng = np.random.default_rng(6)
    x = np.hstack([rng.normal(size=(7, 3)), random_velocities(rng, 7)])
    tau = rng.normal(size=(7, 3)) * 4.0
    batch = hull.f(x, tau)
    assert batch.shape == (7, 6)
    for k in range(7):
        np.testing.assert_array_equal(batch[k], hull.f(x[k], tau[k]))
    shared = hull.f(x, tau[0])
    for k in range(7):
        np.testing.assert_array_equal(shared[k], hull.f(x[k], tau[0]))


@pytest.mark.parametrize("kind", DAMPING_KINDS)
def test_kinematics_rotate_body_velocity(kind):
    """eta_dot = R(yaw) nu: the position derivative is the body velocity rotated by the heading."""
    hull = Hull(CYBERSHIP_II, kind)
    yaw = 0.7
    nu = np.array([0.5, -0.2, 0.1])
    xdot = hull.f(np.concatenate([[3.0, 4.0, yaw], nu]), np.zeros(3))
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    np.testing.assert_allclose(xdot[:2], R @ nu[:2], rtol=1e-15)
    assert xdot[2] == nu[2]


@pytest.mark.parametrize("kind", DAMPING_KINDS)
def test_steady_force_holds_velocity(kind):
    """tau = steady_force(nu, 0) = C(nu) nu + D(nu) nu balances the hull: the body accelerations vanish."""
    hull = Hull(CYBERSHIP_II, kind)
    rng = np.random.default_rng(7)
    nus = random_velocities(rng, 6)
    taus = hull.steady_force(nus, np.zeros(3))
    assert taus.shape == (6, 3)
    for nu, tau in zip(nus, taus):
        np.testing.assert_allclose(hull.steady_force(nu), tau, rtol=1e-15)
        acc = hull.f(np.concatenate([[0.0, 0.0, 0.2], nu]), tau)[3:]
        assert np.max(np.abs(acc)) < 1e-12


@pytest.mark.parametrize("kind", DAMPING_KINDS)
def test_steady_force_with_acceleration(kind):
    """tau = M nu_dot + C(nu) nu + D(nu) nu makes the hull accelerate at exactly nu_dot."""
    hull = Hull(CYBERSHIP_II, kind)
    nu = np.array([0.4, 0.1, -0.05])
    nu_dot = np.array([0.02, -0.01, 0.003])
    acc = hull.f(np.concatenate([[0.0, 0.0, 0.0], nu]), hull.steady_force(nu, nu_dot))[3:]
    np.testing.assert_allclose(acc, nu_dot, rtol=1e-10, atol=1e-14)


def test_unknown_damping_kind_is_rejected_by_name():
    """An unknown damping model is refused, and the message names the argument and the accepted kinds."""
    with pytest.raises(ValueError, match="damping") as err:
        Hull(CYBERSHIP_II, "quadratic")
    assert "linear" in str(err.value) and "nonlinear" in str(err.value) and "quadratic" in str(err.value)


@pytest.mark.parametrize("factor", [0.0, -2.0, math.inf, math.nan])
def test_bad_froude_factor_is_rejected_by_name(factor):
    """A length factor that is not a positive finite number is refused, naming length_factor."""
    with pytest.raises(ValueError, match="length_factor"):
        froude_scaled(CYBERSHIP_II, factor)


def test_wrap_angle_keeps_the_direction():
    """wrap_angle returns the same direction (equal modulo 2 pi) within [-pi, pi]."""
    angles = np.linspace(-20.0, 20.0, 401)
    wrapped = wrap_angle(angles)
    assert np.all(np.abs(wrapped) <= math.pi)
    np.testing.assert_allclose(np.cos(wrapped), np.cos(angles), atol=1e-12)
    np.testing.assert_allclose(np.sin(wrapped), np.sin(angles), atol=1e-12)
    np.testing.assert_allclose(wrap_angle(np.array([0.1, -0.1, 3.0])), [0.1, -0.1, 3.0], atol=1e-15)


def test_wrap_angle_interval_is_the_documented_one():
    """wrap_angle maps to (-pi, pi] as documented: pi stays pi, and -pi becomes pi."""
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
