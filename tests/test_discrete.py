"""The discrete model (4) and its linearisation (8): exact Jacobians of the discrete map
against finite differences, the seed roll-out, and the condensed prediction."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from cfot.plant.discrete import DiscreteModel, _riccati_function, prediction_matrices, tracking_gains
from cfot.plant.vessel import CYBERSHIP_II, DAMPING_KINDS, Hull, froude_scaled

TS = 1.0  # s, the scenario's sample time
H = 10  # the MPC horizon (NOTES: H_p = 10)
FD_STEP = 1e-5  # relative central-difference step


@pytest.fixture(scope="module", params=DAMPING_KINDS)
def asv(request) -> DiscreteModel:
    return DiscreteModel(Hull(CYBERSHIP_II, request.param), TS)


def virtual_machine_model(hull: Hull) -> DiscreteModel:
    """A DiscreteModel whose map and horizon roll-out run in CasADi's virtual machine (CFOT_NO_COMPILE), the
    path taken where no C compiler is found: the same functions, without a C compilation (seconds) per hull."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CFOT_NO_COMPILE", "1")
        model = DiscreteModel(hull, TS)
        model.linearise(np.zeros(6), np.zeros((H, 3)))  # builds the horizon function now, uncompiled
    return model


@pytest.fixture(
    scope="module",
    params=[(scale, kind) for scale in (1.0, 2.0) for kind in DAMPING_KINDS],
    ids=lambda p: f"{'asv' if p[0] == 1.0 else 'object'}-{p[1]}",
)
def vessel(request) -> DiscreteModel:
    """The ASV and the object (CyberShip II Froude-scaled by 2), both damping kinds, for the roll-out tests.

    The ASV with linear damping (the paper's) runs compiled to C; the others in CasADi's virtual machine.
    """
    scale, kind = request.param
    params = CYBERSHIP_II if scale == 1.0 else froude_scaled(CYBERSHIP_II, scale, "object")
    if (scale, kind) == (1.0, "linear"):
        return DiscreteModel(Hull(params, kind), TS)
    return virtual_machine_model(Hull(params, kind))


def random_point(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A state and an input with u, v, r bounded away from 0 (|.| in the nonlinear damping has a kink there).

    Velocities and inputs share a sign per axis so that the velocities stay away from 0 over the sample.
    """
    signs = rng.choice([-1.0, 1.0], 3)
    nu = signs * rng.uniform(0.15, 0.5, 3) * np.array([1.0, 0.5, 0.4])
    nu[0] = abs(nu[0])
    signs[0] = 1.0
    x = np.concatenate([rng.normal(size=2) * 5.0, [rng.uniform(-3.0, 3.0)], nu])
    tau = signs * rng.uniform(0.5, 1.0, 3) * np.array([6.0, 2.0, 0.5])
    return x, tau


def central_differences(fn, z: np.ndarray) -> np.ndarray:
    """d fn / d z by central differences, columns per entry of z."""
    cols = []
    for i in range(z.size):
        h = FD_STEP * max(1.0, abs(z[i]))
        zp, zm = z.copy(), z.copy()
        zp[i] += h
        zm[i] -= h
        cols.append((fn(zp) - fn(zm)) / (2.0 * h))
    return np.stack(cols, axis=1)


def roll_out(model: DiscreteModel, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """x(1..K) [K, 6] by repeated steps of the nonlinear map."""
    out, x = [], np.asarray(x0, float)
    for tau in inputs:
        x = model.step(x, tau)
        out.append(x)
    return np.array(out)


def seed_inputs(rng: np.random.Generator) -> np.ndarray:
    """A seed input sequence [H, 3]: cruising thrust with some steering."""
    return np.array([4.0, 0.0, 0.0]) + rng.normal(size=(H, 3)) * np.array([1.0, 0.5, 0.1])


def test_jacobians_match_central_differences(asv):
    """A = d x+/d x and B = d x+/d tau of the discrete map equal central finite differences of step() (1e-6)."""
    rng = np.random.default_rng(10)
    for _ in range(4):
        x, tau = random_point(rng)
        xn, A, B = asv.jacobians(x, tau)
        np.testing.assert_allclose(xn, asv.step(x, tau), rtol=1e-12, atol=1e-12)
        A_fd = central_differences(lambda z: asv.step(z, tau), x)
        B_fd = central_differences(lambda z: asv.step(x, z), tau)
        np.testing.assert_allclose(A, A_fd, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-6)


def test_object_jacobians_match_central_differences():
    """The object's (CyberShip II x2) discrete Jacobians equal central differences too (1e-6)."""
    model = DiscreteModel(Hull(froude_scaled(CYBERSHIP_II, 2.0, "object"), "linear"), TS)
    x = np.array([3.0, -1.0, 0.8, 0.45, -0.05, 0.03])
    tau = np.array([3.0, -1.0, 0.4])
    _, A, B = model.jacobians(x, tau)
    np.testing.assert_allclose(A, central_differences(lambda z: model.step(z, tau), x), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(B, central_differences(lambda z: model.step(x, z), tau), rtol=1e-6, atol=1e-6)


def test_compiled_horizon_equals_virtual_machine():
    """The compiled seed roll-out with Jacobians equals the same CasADi function run in its virtual machine."""
    if os.environ.get("CFOT_NO_COMPILE") or not (shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")):
        pytest.skip("no C compiler (or CFOT_NO_COMPILE): nothing is compiled here to compare with the virtual machine")
    compiled_model = DiscreteModel(Hull(CYBERSHIP_II, "linear"), TS)
    vm_model = virtual_machine_model(Hull(CYBERSHIP_II, "linear"))
    assert compiled_model._horizon_function(H).class_name() == "External"  # the compiled C, not the VM
    assert vm_model._horizon_function(H).class_name() != "External"
    x0 = np.array([0.5, 1.0, 0.2, 0.4, 0.05, 0.02])
    seed = seed_inputs(np.random.default_rng(17))
    a, b = compiled_model.linearise(x0, seed), vm_model.linearise(x0, seed)
    for name in ("states", "A", "B"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-12)


def test_compiled_step_equals_numpy_step(asv):
    """The compiled CasADi map and the NumPy RK4 integrate the same sample to 1e-12."""
    rng = np.random.default_rng(11)
    for _ in range(5):
        x, tau = random_point(rng)
        np.testing.assert_allclose(asv.step(x, tau), asv.step_numpy(x, tau), rtol=1e-12, atol=1e-12)


def test_numpy_step_batch_equals_single_steps(asv):
    """step_numpy over a batch of vessels equals stepping each vessel alone."""
    rng = np.random.default_rng(12)
    points = [random_point(rng) for _ in range(4)]
    xs = np.array([p[0] for p in points])
    taus = np.array([p[1] for p in points])
    batch = asv.step_numpy(xs, taus)
    for k in range(4):
        np.testing.assert_allclose(batch[k], asv.step_numpy(xs[k], taus[k]), rtol=1e-14, atol=1e-14)


def test_linearise_rolls_out_the_seed(vessel):
    """linearise(): the seed states are repeated steps of the seed inputs, A_l and B_l are the Jacobians there."""
    rng = np.random.default_rng(13)
    x0 = np.array([0.5, 1.0, 0.2, 0.4, 0.05, 0.02])
    seed = seed_inputs(rng)
    lin = vessel.linearise(x0, seed)
    assert lin.states.shape == (H + 1, 6) and lin.A.shape == (H, 6, 6) and lin.B.shape == (H, 6, 3)
    np.testing.assert_array_equal(lin.states[0], x0)
    np.testing.assert_array_equal(lin.inputs, seed)
    np.testing.assert_allclose(lin.states[1:], roll_out(vessel, x0, seed), rtol=1e-12, atol=1e-12)
    for l in range(H):
        _, A, B = vessel.jacobians(lin.states[l], seed[l])
        np.testing.assert_allclose(lin.A[l], A, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(lin.B[l], B, rtol=1e-12, atol=1e-12)


def test_condensed_prediction_equals_stepwise_linear_model(vessel):
    """x_seed + S dU equals rolling (8) out step by step: x(l+1) = x_s(l+1) + A_l (x(l) - x_s(l)) + B_l dtau(l)."""
    rng = np.random.default_rng(14)
    x0 = np.array([0.0, 0.0, -0.4, 0.3, 0.0, 0.0])
    lin = vessel.linearise(x0, seed_inputs(rng))
    S, seed_states = prediction_matrices(lin)
    assert S.shape == (H, 6, 3 * H)
    np.testing.assert_array_equal(seed_states, lin.states[1:])
    for _ in range(3):
        dU = rng.normal(size=(H, 3)) * np.array([1.0, 0.5, 0.2])
        condensed = seed_states + S @ dU.ravel()
        x = x0.copy()  # the initial state is fixed: no deviation at l = 0
        for l in range(H):
            x = lin.states[l + 1] + lin.A[l] @ (x - lin.states[l]) + lin.B[l] @ dU[l]
            np.testing.assert_allclose(condensed[l], x, rtol=1e-11, atol=1e-11)


def test_condensed_prediction_is_causal(vessel):
    """S[l] has no columns of inputs after step l: x(l) depends only on tau(0..l-1)."""
    lin = vessel.linearise(np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0]), seed_inputs(np.random.default_rng(15)))
    S, _ = prediction_matrices(lin)
    for l in range(H):
        assert np.all(S[l, :, 3 * (l + 1) :] == 0.0)
        np.testing.assert_allclose(S[l, :, 3 * l : 3 * l + 3], lin.B[l], rtol=0, atol=0)


def test_condensed_prediction_is_second_order_accurate(vessel):
    """For an input perturbation eps d, |nonlinear roll-out - condensed prediction| = O(eps^2): halving eps
    divides the error by about 4."""
    rng = np.random.default_rng(16)
    x0 = np.array([0.0, 0.0, 0.1, 0.35, 0.02, 0.01])
    seed = seed_inputs(rng)
    lin = vessel.linearise(x0, seed)
    S, seed_states = prediction_matrices(lin)
    direction = rng.normal(size=(H, 3)) * np.array([1.0, 0.5, 0.2])
    errors = []
    for eps in (0.04, 0.02, 0.01):
        dU = eps * direction
        truth = roll_out(vessel, x0, seed + dU)
        errors.append(np.max(np.abs(seed_states + S @ dU.ravel() - truth)))
        # The linear part itself is far larger than the error: the test is not vacuous.
        assert np.max(np.abs(S @ dU.ravel())) > 20.0 * errors[-1]
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 3.5) & (ratios < 4.5)), ratios


@pytest.mark.parametrize("bad", [0.0, -1.0])
def test_nonpositive_sample_time_is_rejected(bad):
    """A sample time that is not positive is refused, naming dt."""
    with pytest.raises(ValueError, match="dt"):
        DiscreteModel(Hull(CYBERSHIP_II), bad)


@pytest.mark.parametrize("bad", [0, 2.5])
def test_bad_substeps_are_rejected(bad):
    """Sub-steps that are not a positive integer are refused, naming substeps."""
    with pytest.raises(ValueError, match="substeps"):
        DiscreteModel(Hull(CYBERSHIP_II), TS, substeps=bad)


def test_seed_inputs_shape_is_checked(asv):
    """linearise() refuses seed inputs that are not [H, 3], naming seed_inputs."""
    with pytest.raises(ValueError, match="seed_inputs"):
        asv.linearise(np.zeros(6), np.zeros((H, 2)))


def lqr_weights() -> tuple[np.ndarray, np.ndarray]:
    """The ASV controller's: pose 1/(0.01 m, 0.01 m, 0.005 rad)^2, velocity 1/(0.1, 0.1, 0.05)^2, input 1/force_max^2."""
    return np.array([1e4, 1e4, 4e4, 100.0, 100.0, 400.0]), np.array([1.0, 1.0, 4.0])


def test_tracking_gains_are_the_first_input_of_the_condensed_lqr():
    """tracking_gains: -K(0) x0 is the first input of the least-squares solution of the
    finite-horizon LQR (|x(l)|_Q^2 for l = 0..H, |u(l)|_R^2 for l = 0..H-1) condensed by
    prediction_matrices, along a linearisation of the ASV."""
    model = DiscreteModel(Hull(CYBERSHIP_II, "linear"), TS)
    lin = model.linearise(np.array([0.5, 1.0, 0.2, 0.4, 0.05, 0.02]), seed_inputs(np.random.default_rng(21)))
    q, r = lqr_weights()
    K = tracking_gains(lin, q, r)
    S, _ = prediction_matrices(lin)
    free = np.zeros((H, 6, 6))  # x(l) = Phi(l) x0 + S(l) U
    phi = np.eye(6)
    for l in range(H):
        phi = lin.A[l] @ phi
        free[l] = phi
    rows = np.vstack([np.sqrt(q)[:, None] * S[l] for l in range(H)] + [np.diag(np.sqrt(np.tile(r, H)))])
    rng = np.random.default_rng(22)
    for _ in range(3):
        x0 = rng.normal(size=6) * np.array([0.01, 0.01, 0.01, 0.01, 0.01, 0.005])
        rhs = -np.concatenate([np.sqrt(q) * (free[l] @ x0) for l in range(H)] + [np.zeros(3 * H)])
        U = np.linalg.lstsq(rows, rhs, rcond=None)[0]
        np.testing.assert_allclose(-K[0] @ x0, U[:3], rtol=1e-7, atol=1e-12)


def test_compiled_riccati_equals_numpy_gains():
    """The CasADi Riccati recursion (the one inside linearise_tracking) equals tracking_gains to 1e-10 (relative)."""
    model = DiscreteModel(Hull(CYBERSHIP_II, "linear"), TS)
    lin = model.linearise(np.array([0.5, 1.0, 0.2, 0.4, 0.05, 0.02]), seed_inputs(np.random.default_rng(23)))
    q, r = lqr_weights()
    A = lin.A.transpose(1, 0, 2).reshape(6, 6 * H)
    B = lin.B.transpose(1, 0, 2).reshape(6, 3 * H)
    K = np.asarray(_riccati_function(H)(A, B, q, r)).reshape(3, H, 6).transpose(1, 0, 2)
    expected = tracking_gains(lin, q, r)
    np.testing.assert_allclose(K, expected, rtol=0, atol=1e-10 * np.abs(expected).max())


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "virtual-machine"])
def test_linearise_tracking_equals_its_steps(compiled):
    """linearise_tracking (one call: gains, held roll-out, Jacobians) equals linearise along the
    seed of tracking_seed with tracking_gains, from a state off the plan, in C and in the VM."""
    hull = Hull(CYBERSHIP_II, "linear")
    model = DiscreteModel(hull, TS) if compiled else virtual_machine_model(hull)
    plan = model.linearise(np.array([0.5, 1.0, 0.2, 0.4, 0.05, 0.02]), seed_inputs(np.random.default_rng(24)))
    q, r = lqr_weights()
    x0 = plan.states[0] + np.array([0.02, -0.01, 0.05, 0.01, 0.01, 0.005])  # pushed off the plan
    got = model.linearise_tracking(x0, plan.states[:H], plan.inputs, plan, q, r)
    seed = model.tracking_seed(x0, plan.states[:H], plan.inputs, tracking_gains(plan, q, r))
    expected = model.linearise(x0, seed)
    for name in ("states", "inputs", "A", "B"):
        np.testing.assert_allclose(getattr(got, name), getattr(expected, name), rtol=1e-9, atol=1e-12)
    # The feedback holds the seed near the plan where the open-loop inputs drift away.
    drift_open = np.abs(model.linearise(x0, plan.inputs).states[1:, 2] - plan.states[1:, 2]).max()
    drift_held = np.abs(got.states[1:, 2] - plan.states[1:, 2]).max()
    assert drift_held < drift_open


def test_a_prepared_model_builds_nothing_in_its_first_steps(monkeypatch):
    """prepare(H) builds the compiled calls of linearise and linearise_tracking for H up front: in a
    process of its own each took some 0.1 s at the first step that needed it (steps 0 and 1), and
    the predictions of those steps came near a 0.3 s deadline (0.2-0.36 s steps measured)."""
    import cfot.plant.discrete as discrete

    model = DiscreteModel(Hull(CYBERSHIP_II, "linear"), TS)
    H = 10
    model.prepare(H)

    def built(*_args, **_kw):
        raise AssertionError("a compiled call was built after prepare()")

    monkeypatch.setattr(discrete, "compiled", built)
    lin = model.linearise(np.zeros(6), np.zeros((H, 3)))
    weights = np.ones(6)
    model.linearise_tracking(np.zeros(6), lin.states[:-1], lin.inputs, lin, weights, np.ones(3))
