"""The poles of an ASV's MPC in closed loop on its own model, at rest: does it ring?

    python benchmarks/asv_loop_poles.py [--velocity-scale U V R] [--input-rate-scale W]

An analysis, not a timing. The ASV's model linearised at rest (``DiscreteModel``, 1 s,
CyberShip II, linear damping), its MPC's weights as ``AsvController`` builds them (the
pose towards the word at Q + rho, the velocity at ``AsvSettings.velocity_weights``, the
input at input_scale / force_max^2), H = 10, without constraints and with a fixed
target: the receding-horizon feedback tau = K x and the eigenvalues of A + B K. A real
pole near -1 is a period-2 ringing (the command alternating in sign every sample),
damped on this model by its magnitude each sample. With an input rate weight
(``AsvSettings.input_rate_scale``) the input applied last is part of the loop's state,
tau = K x + K_u tau_last. Prints the poles, the most negative first, for the default
weights or those given.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from cfot.agents.controller import AsvSettings
from cfot.optim.admm import AdmmSettings
from cfot.plant.discrete import DiscreteModel
from cfot.plant.vessel import ASV_LIMITS, CYBERSHIP_II, Hull


def closed_loop_poles(settings: AsvSettings, admm: AdmmSettings = AdmmSettings(), dt: float = 1.0) -> np.ndarray:
    """Eigenvalues [6] of the unconstrained receding-horizon MPC's closed loop at rest."""
    H = settings.horizon
    model = DiscreteModel(Hull(CYBERSHIP_II, "linear"), dt)
    lin = model.linearise(np.zeros(6), np.zeros((H, 3)))
    A, B = lin.A[0], lin.B[0]  # at rest every step's Jacobians are the same
    weight = np.diag(np.concatenate([settings.weights() + np.asarray(admm.rho, float), settings.velocity_weights()]))
    R = np.diag(settings.input_scale / np.asarray(ASV_LIMITS.force_max, float) ** 2)
    W = np.diag(settings.input_rate_scale / np.asarray(ASV_LIMITS.force_max, float) ** 2)
    # x(l) = A^l x0 + sum_j A^(l-1-j) B tau(j), l = 1..H
    Phi = np.vstack([np.linalg.matrix_power(A, l) for l in range(1, H + 1)])
    Gamma = np.zeros((6 * H, 3 * H))
    for l in range(H):
        for j in range(l + 1):
            Gamma[6 * l : 6 * l + 6, 3 * j : 3 * j + 3] = np.linalg.matrix_power(A, l - j) @ B
    Qb = np.kron(np.eye(H), weight)
    Rb = np.kron(np.eye(H), R)
    D = np.eye(3 * H) - np.eye(3 * H, k=-3)  # (D U)(l) = tau(l) - tau(l-1); tau(-1) = tau_last enters row 0
    Wb = np.kron(np.eye(H), W)
    hessian = Gamma.T @ Qb @ Gamma + Rb + D.T @ Wb @ D
    K = -np.linalg.solve(hessian, Gamma.T @ Qb @ Phi)[:3]
    K_last = np.linalg.solve(hessian, D.T @ Wb[:, :3])[:3]
    if settings.input_rate_scale == 0:
        poles = np.linalg.eigvals(A + B @ K)
    else:
        poles = np.linalg.eigvals(np.block([[A + B @ K, B @ K_last], [K, K_last]]))
    return poles[np.argsort(poles.real)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--velocity-scale", type=float, nargs=3, metavar=("U", "V", "R"), help="AsvSettings.velocity_scale (m/s, m/s, rad/s)")
    parser.add_argument("--input-rate-scale", type=float, metavar="W", help="AsvSettings.input_rate_scale (the rate weight is W / force_max^2)")
    args = parser.parse_args()
    settings = AsvSettings()
    if args.velocity_scale is not None:
        settings = replace(settings, velocity_scale=tuple(args.velocity_scale))
    if args.input_rate_scale is not None:
        settings = replace(settings, input_rate_scale=args.input_rate_scale)
    poles = closed_loop_poles(settings)
    print(f"pose_scale {settings.pose_scale}, velocity_scale {settings.velocity_scale}, input_rate_scale {settings.input_rate_scale:g}, rho {AdmmSettings().rho}")
    print("closed-loop poles:", ", ".join(f"{p.real:+.3f}{p.imag:+.3f}j" if abs(p.imag) > 1e-9 else f"{p.real:+.3f}" for p in poles))


if __name__ == "__main__":
    main()
