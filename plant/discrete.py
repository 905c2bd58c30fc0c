"""The discrete model (4) and the successively linearised prediction model (8).

(4) integrates the nonlinear model over one sample time Ts with a zero-order hold on
the input, by classical Runge-Kutta with ``substeps`` sub-steps. The same map, built
symbolically in CasADi, gives the exact Jacobians A = d x+/d x and B = d x+/d tau of
the *discrete* map along a seed trajectory: (8) is then

    x(k+l+1) ~ x_seed(k+l+1) + A_l (x(k+l) - x_seed(k+l)) + B_l (tau(k+l) - tau_seed(k+l)).

The vessels are directionally unstable (NOTES: 0.65 /s for the ASV at 0.5 m/s), so an
open-loop seed (last step's inputs, shifted) rolled out from a state a little off the
last plan diverges from it: a yaw-rate error of 0.003 rad/s becomes 1.5 rad of heading
in ten samples, and the linearisation along that roll-out no longer describes the
motion the MPC will plan. ``linearise_tracking`` rolls the seed out with a stabilising
feedback to the last plan instead (pre-stabilised predictions, Rossiter, Kouvaritakis
and Rice 1998): the seed stays near the last plan and the model is linearised where the
vessel will go.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from cfot.plant.compiled import BufferedFunction, compiled
from cfot.plant.vessel import Hull

#: RK4 sub-steps per sample: 10 sub-steps of 0.1 s at Ts = 1 s.
DEFAULT_SUBSTEPS = 10


def rk4_step(hull: Hull, x: np.ndarray, tau: np.ndarray, dt: float, substeps: int = DEFAULT_SUBSTEPS) -> np.ndarray:
    """x(k+1) from x(k) under a held input (NumPy, any batch shape [..., 6])."""
    x = np.asarray(x, dtype=float)
    h = dt / substeps
    for _ in range(substeps):
        k1 = hull.f(x, tau)
        k2 = hull.f(x + 0.5 * h * k1, tau)
        k3 = hull.f(x + 0.5 * h * k2, tau)
        k4 = hull.f(x + h * k3, tau)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def _casadi_step(hull: Hull, x, tau, dt: float, substeps: int):
    h = dt / substeps

    def f(z):
        return ca.vertcat(*hull.derivatives([z[i] for i in range(6)], [tau[0], tau[1], tau[2]], ca.cos, ca.sin, ca.fabs))

    for _ in range(substeps):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


@dataclass
class Linearisation:
    """A seed trajectory and the discrete Jacobians along it, over H steps.

    ``states`` [H+1, 6] (states[0] is the initial state), ``inputs`` [H, 3],
    ``A`` [H, 6, 6], ``B`` [H, 6, 3].
    """

    states: np.ndarray
    inputs: np.ndarray
    A: np.ndarray
    B: np.ndarray

    def usable(self) -> bool:
        """Whether a controller can build on it: every array finite and every state within
        SEED_BOUND. A seed that diverged may still be finite (an ASV spinning after a run came
        apart: 3e148 in ten samples), and a Riccati recursion along it is then singular."""
        arrays = (self.states, self.inputs, self.A, self.B)
        return all(bool(np.isfinite(a).all()) for a in arrays) and float(np.abs(self.states).max(initial=0.0)) <= SEED_BOUND


#: m, m/s, rad, rad/s: beyond this a seed's state is not a vessel's motion but a divergence (Linearisation.usable).
SEED_BOUND = 1e6


@dataclass
class DiscreteModel:
    """The discrete map of one hull at sample time ``dt``, with its Jacobians.

    The map and the horizon roll-out with Jacobians are CasADi functions, compiled to C
    once per machine (see ``cfot.plant.compiled``); where no C compiler is found they run in
    CasADi's virtual machine, about six times slower, with a warning.
    """

    hull: Hull
    dt: float
    substeps: int = DEFAULT_SUBSTEPS
    _step: ca.Function = field(init=False, repr=False)
    _step_jac: ca.Function = field(init=False, repr=False)
    _horizons: dict = field(init=False, repr=False, default_factory=dict)
    _buffered: dict = field(init=False, repr=False, default_factory=dict)

    def __post_init__(self) -> None:
        if not self.dt > 0:
            raise ValueError(f"dt must be positive, got {self.dt!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps must be a positive integer, got {self.substeps!r}")
        x = ca.SX.sym("x", 6)
        tau = ca.SX.sym("tau", 3)
        xn = _casadi_step(self.hull, x, tau, self.dt, self.substeps)
        step = ca.Function("step", [x, tau], [xn], ["x", "tau"], ["xn"])
        step_jac = ca.Function(
            "step_jac", [x, tau], [xn, ca.jacobian(xn, x), ca.jacobian(xn, tau)], ["x", "tau"], ["xn", "A", "B"]
        )
        self._step = compiled(step)
        self._step_jac = step_jac

    def step(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """One sample of (4): x(k+1) from x(k) under the held input tau(k)."""
        return np.asarray(self._step(np.asarray(x, float), np.asarray(tau, float))).ravel()

    def step_numpy(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """The same sample integrated in NumPy (batch shapes allowed); a cross-check."""
        return rk4_step(self.hull, x, tau, self.dt, self.substeps)

    def jacobians(self, x: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x+, A, B) at one point."""
        xn, A, B = self._step_jac(np.asarray(x, float), np.asarray(tau, float))
        return np.asarray(xn).ravel(), np.asarray(A), np.asarray(B)

    def _tracking_step(self) -> ca.Function:
        """One sample of the held seed: tau = tau0 + K (target - x), heading error wrapped; x+ and its Jacobians there."""
        x, target, tau0, gain = ca.SX.sym("x", 6), ca.SX.sym("target", 6), ca.SX.sym("tau0", 3), ca.SX.sym("gain", 3, 6)
        error = target - x
        error[2] = ca.atan2(ca.sin(error[2]), ca.cos(error[2]))
        tau = tau0 + ca.mtimes(gain, error)
        xn, A, B = self._step_jac(x, tau)
        return ca.Function("tracking", [x, target, tau0, gain], [xn, tau, A, B])

    def _tracking_function(self, horizon: int) -> ca.Function:
        """The gains (Riccati recursion along the given Jacobians), the held roll-out and the
        Jacobians along it, in one compiled call: (x0, targets, tau0, A, B, q, r) -> (X, tau, A, B, K)."""
        key = ("tracking", horizon)
        fn = self._horizons.get(key)
        if fn is None:
            x0 = ca.MX.sym("x0", 6)
            targets, tau0 = ca.MX.sym("targets", 6, horizon), ca.MX.sym("tau0", 3, horizon)
            A_ahead, B_ahead = ca.MX.sym("A", 6, 6 * horizon), ca.MX.sym("B", 6, 3 * horizon)
            q, r = ca.MX.sym("q", 6), ca.MX.sym("r", 3)
            K = _riccati_function(horizon)(A_ahead, B_ahead, q, r)
            X, tau, A, B = self._tracking_step().mapaccum(horizon)(x0, targets, tau0, K)
            one = ca.Function(f"tracking{horizon}", [x0, targets, tau0, A_ahead, B_ahead, q, r], [X, tau, A, B, K])
            fn = compiled(one)
            self._horizons[key] = fn
        return fn

    def linearise_tracking(
        self,
        x0: np.ndarray,
        states: np.ndarray,
        inputs: np.ndarray,
        ahead: Linearisation,
        state_weight: np.ndarray,
        input_weight: np.ndarray,
    ) -> Linearisation:
        """Linearise along a seed held near ``states`` [H, 6] (x(0..H-1)) by feedback, from ``x0``.

        The seed's inputs are tau(l) = inputs(l) + K(l) (states(l) - x(l)) along the roll-out,
        heading error wrapped, with K the time-varying LQR gains of ``tracking_gains`` along
        ``ahead``'s Jacobians. One compiled call; the same numbers as
        ``linearise(x0, tracking_seed(x0, states, inputs, tracking_gains(ahead, ...)))``.
        """
        inputs = np.asarray(inputs, float)
        horizon = inputs.shape[0]
        # Column-major nonzeros: A_ahead [6, 6H] is A_0 .. A_(H-1) side by side, so A[l].T row after row.
        X, tau, A, B, _ = self._call(
            ("tracking", horizon),
            self._tracking_function,
            x0,
            states,
            inputs,
            np.asarray(ahead.A, float).transpose(0, 2, 1),
            np.asarray(ahead.B, float).transpose(0, 2, 1),
            state_weight,
            input_weight,
        )
        return Linearisation(
            states=np.vstack([np.asarray(x0, float)[None, :], X.reshape(horizon, 6)]),
            inputs=tau.reshape(horizon, 3),
            A=A.reshape(horizon, 6, 6).transpose(0, 2, 1),
            B=B.reshape(horizon, 3, 6).transpose(0, 2, 1),
        )

    def _call(self, key, build, *args: np.ndarray) -> list[np.ndarray]:
        """The function ``build(horizon)`` of ``key`` called through its buffer (see ``BufferedFunction``)."""
        return self._buffer(key, build)(*args)

    def _buffer(self, key, build) -> BufferedFunction:
        """The buffered function of ``key`` (kind, horizon), built by ``build(horizon)`` the first time."""
        fn = self._buffered.get(key)
        if fn is None:
            fn = self._buffered[key] = BufferedFunction(build(key[1]))
        return fn

    def tracking_seed(self, x0: np.ndarray, states: np.ndarray, inputs: np.ndarray, gains: np.ndarray) -> np.ndarray:
        """Seed inputs [H, 3] that hold the model near ``states`` [H, 6] (x(0..H-1)) from ``x0``.

        tau(l) = inputs(l) + gains(l) (states(l) - x(l)) along the roll-out, heading error
        wrapped; ``gains`` [H, 3, 6] (``tracking_gains``). Uncompiled, step by step: the
        reference that ``linearise_tracking`` is checked against.
        """
        inputs = np.asarray(inputs, float)
        step = self._tracking_step()
        x = np.asarray(x0, float)
        out = np.empty_like(inputs)
        for l in range(inputs.shape[0]):
            xn, tau, _, _ = step(x, np.asarray(states[l], float), inputs[l], np.asarray(gains[l], float))
            out[l] = np.asarray(tau).ravel()
            x = np.asarray(xn).ravel()
        return out

    def prepare(self, horizon: int, tracking: bool = True) -> None:
        """Build and load now the compiled calls ``linearise`` (and, with ``tracking``,
        ``linearise_tracking``) make for ``horizon``. Each costs some 0.1 s once, its code
        generation, which would otherwise fall in the first step that needs it: in a
        process of its own, inside a round's deadline (a controller prepares at its start)."""
        for key, build in ((("seed", horizon), self._horizon_function), (("tracking", horizon), self._tracking_function))[: 2 if tracking else 1]:
            self._buffer(key, build)

    def _horizon_function(self, horizon: int) -> ca.Function:
        fn = self._horizons.get(horizon)
        if fn is None:
            fn = compiled(self._step_jac.mapaccum(f"seed{horizon}", horizon))
            self._horizons[horizon] = fn
        return fn

    def linearise(self, x0: np.ndarray, seed_inputs: np.ndarray) -> Linearisation:
        """Roll the seed inputs [H, 3] out from x0 and linearise along the way."""
        seed_inputs = np.asarray(seed_inputs, dtype=float)
        if seed_inputs.ndim != 2 or seed_inputs.shape[1] != 3:
            raise ValueError(f"seed_inputs must be [H, 3], got shape {seed_inputs.shape}")
        horizon = seed_inputs.shape[0]
        X, A, B = self._call(("seed", horizon), self._horizon_function, x0, seed_inputs)
        states = np.vstack([np.asarray(x0, float)[None, :], X.reshape(horizon, 6)])
        return Linearisation(
            states=states, inputs=seed_inputs, A=A.reshape(horizon, 6, 6).transpose(0, 2, 1), B=B.reshape(horizon, 3, 6).transpose(0, 2, 1)
        )


def tracking_gains(lin: Linearisation, state_weight: np.ndarray, input_weight: np.ndarray) -> np.ndarray:
    """Time-varying LQR gains K(l) [H, 3, 6] along ``lin`` (the Riccati recursion backwards over its horizon).

    tau(l) = tau_seed(l) - K(l) (x(l) - x_seed(l)) minimises the sum over the horizon of
    |x - x_seed|^2 (``state_weight`` [6]) and |tau - tau_seed|^2 (``input_weight`` [3]).
    """
    A, B = lin.A, lin.B
    Q, R = np.diag(np.asarray(state_weight, float)), np.diag(np.asarray(input_weight, float))
    H = A.shape[0]
    K = np.empty((H, B.shape[2], A.shape[1]))
    P = Q
    for l in range(H - 1, -1, -1):
        BtP = B[l].T @ P
        K[l] = np.linalg.solve(R + BtP @ B[l], BtP @ A[l])
        P = Q + A[l].T @ P @ (A[l] - B[l] @ K[l])
        P = 0.5 * (P + P.T)
    return K


def _riccati_function(horizon: int) -> ca.Function:
    """``tracking_gains`` as a CasADi function of (A [6, 6H], B [6, 3H], q [6], r [3]) -> K [3, 6H]."""
    A, B = ca.SX.sym("A", 6, 6 * horizon), ca.SX.sym("B", 6, 3 * horizon)
    q, r = ca.SX.sym("q", 6), ca.SX.sym("r", 3)
    Q, R = ca.diag(q), ca.diag(r)
    P = Q
    gains = [None] * horizon
    for l in range(horizon - 1, -1, -1):
        A_l, B_l = A[:, 6 * l : 6 * l + 6], B[:, 3 * l : 3 * l + 3]
        BtP = ca.mtimes(B_l.T, P)
        K_l = ca.solve(R + ca.mtimes(BtP, B_l), ca.mtimes(BtP, A_l))
        P = Q + ca.mtimes([A_l.T, P, A_l - ca.mtimes(B_l, K_l)])
        P = 0.5 * (P + P.T)
        gains[l] = K_l
    return ca.Function(f"riccati{horizon}", [A, B, q, r], [ca.horzcat(*gains)])


def prediction_matrices(lin: Linearisation) -> tuple[np.ndarray, np.ndarray]:
    """Condense (8): x(l) = x_seed(l) + S[l] (U - U_seed) for l = 1..H.

    Returns S [H, 6, 3H] with S[l-1] mapping the stacked input deviation to x(l), and
    the seed states x_seed(1..H) [H, 6].
    """
    A, B = lin.A, lin.B
    H = B.shape[0]
    S = np.zeros((H, 6, 3 * H))
    prev = np.zeros((6, 3 * H))
    for l in range(H):
        cur = A[l] @ prev
        cur[:, 3 * l : 3 * l + 3] += B[l]
        S[l] = cur
        prev = cur
    return S, lin.states[1:]
