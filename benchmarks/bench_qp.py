"""Solve time of a QP the size of the controllers' (34 variables, 170 rows) by each way of solving it.

    python benchmarks/bench_qp.py

Prints the median over 200 solves of: a fresh proxsuite dense solver (build and
solve), a kept proxsuite solver with only q updated (warm start), DAQP cold, and DAQP
warm-started from the previous active set (what ``cfot.optim.qp.solve`` does).
"""

from __future__ import annotations

import time

import numpy as np
import proxsuite

from cfot.optim.qp import QP, solve

N_VARIABLES, N_ROWS, REPEATS = 34, 170, 200


def median_us(fn) -> float:
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e6 * float(np.median(times))


def main() -> None:
    rng = np.random.default_rng(0)
    A = rng.standard_normal((N_VARIABLES, N_VARIABLES))
    P = A @ A.T + np.eye(N_VARIABLES)
    q = rng.standard_normal(N_VARIABLES)
    C = rng.standard_normal((N_ROWS, N_VARIABLES))
    u = np.abs(rng.standard_normal(N_ROWS)) + 1.0
    qp = QP(P, q, C, -u, u, np.full(N_VARIABLES, -np.inf), np.full(N_VARIABLES, np.inf))

    def proxsuite_fresh():
        solver = proxsuite.proxqp.dense.QP(N_VARIABLES, 0, N_ROWS)
        solver.init(P, q, None, None, C, -u, u)
        solver.solve()

    kept = proxsuite.proxqp.dense.QP(N_VARIABLES, 0, N_ROWS)
    kept.init(P, q, None, None, C, -u, u)
    kept.solve()
    # Only after a first solve: proxsuite 0.8 segfaults when asked to warm start from a result it has not got.
    kept.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT

    def proxsuite_kept():
        kept.update(g=q + 0.01 * rng.standard_normal(N_VARIABLES))
        kept.solve()

    warm = solve(qp)

    def daqp_warm():
        solve(QP(P, q + 0.01 * rng.standard_normal(N_VARIABLES), C, -u, u, qp.lb, qp.ub), warm=warm)

    rows = [
        ("proxsuite, fresh solver", median_us(proxsuite_fresh)),
        ("proxsuite, kept, q updated", median_us(proxsuite_kept)),
        ("daqp, cold", median_us(lambda: solve(qp))),
        ("daqp, warm active set", median_us(daqp_warm)),
    ]
    print(f"QP of {N_VARIABLES} variables and {N_ROWS} two-sided rows, median of {REPEATS} solves:")
    for name, us in rows:
        print(f"  {name:<28} {us:9.1f} us")


if __name__ == "__main__":
    main()
