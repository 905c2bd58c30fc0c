"""The QP interface: the same cases on every installed solver, checked by optimality
conditions (KKT), not by comparing solvers with each other."""

from __future__ import annotations

import re

import numpy as np
import pytest
import qpsolvers
from scipy.optimize import nnls

from cfot.optim.qp import QP, ProblemError, QPError, SolverError, solve

SOLVERS = ["daqp", "proxqp", "osqp", "quadprog", "cvxopt", "highs", "clarabel", "piqp"]
#: Accuracy to expect of each solver at its qpsolvers defaults: the active-set solvers are exact to
#: rounding; the first-order and interior-point ones stop at their default tolerances (~1e-6 .. 1e-9).
ACCURACY = {"daqp": 1e-9, "quadprog": 1e-9}
DEFAULT_ACCURACY = 2e-5


REQUIRED = ("daqp", "proxqp")  # the project's dependencies (pyproject.toml): never skipped


def installed(solver: str) -> str:
    if solver not in qpsolvers.available_solvers:
        assert solver not in REQUIRED, f"{solver} is a dependency of the project, yet qpsolvers does not find it"
        pytest.skip(f"solver {solver} not installed (an optional qpsolvers backend; the project needs daqp and proxqp)")
    return solver


@pytest.fixture(params=SOLVERS)
def solver(request) -> str:
    return installed(request.param)


def random_qp(seed: int, n: int = 8, m: int = 12) -> QP:
    """random_case's QP."""
    return random_case(seed, n, m)[0]


def random_case(seed: int, n: int = 8, m: int = 12) -> tuple[QP, np.ndarray]:
    """A strictly convex QP and a feasible point x0 of it.

    One-sided, two-sided and equality rows and partly infinite bounds, feasible by construction (every
    inequality holds at x0 with a margin), its unconstrained minimum far outside (active constraints).
    """
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    P = A @ A.T + n * np.eye(n)
    q = rng.normal(size=n) * 30.0
    C = rng.normal(size=(m, n))
    x0 = rng.normal(size=n)
    l = C @ x0 - rng.uniform(0.1, 1.0, m)
    u = C @ x0 + rng.uniform(0.1, 1.0, m)
    l[:3] = -np.inf
    u[3:5] = np.inf
    l[5] = u[5] = C[5] @ x0  # an equality row
    lb = x0 - rng.uniform(0.1, 1.0, n)
    ub = x0 + rng.uniform(0.1, 1.0, n)
    lb[0] = -np.inf
    ub[1] = np.inf
    qp = QP(P, q, C, l, u, lb, ub)
    qp.check()
    return qp, x0


def stationarity_residual(qp: QP, x: np.ndarray, tol: float) -> tuple[float, int]:
    """min over multipliers of the right sign on the active set of |P x + q + sum_i mu_i a_i|.

    A row active at its upper bound contributes +a_i mu_i, at its lower bound -a_i mu_i, mu_i >= 0 (an
    equality both). For a convex QP, a feasible x with residual 0 is optimal (KKT are sufficient).
    Returns the residual and the number of active rows.
    """
    n = x.size
    rows = np.vstack([qp.C, np.eye(n)])
    value = rows @ x
    upper = np.concatenate([qp.u, qp.ub])
    lower = np.concatenate([qp.l, qp.lb])
    scale = 1.0 + np.abs(value)
    columns = []
    for i in range(rows.shape[0]):
        if np.isfinite(upper[i]) and abs(value[i] - upper[i]) <= tol * scale[i]:
            columns.append(rows[i])
        if np.isfinite(lower[i]) and abs(value[i] - lower[i]) <= tol * scale[i]:
            columns.append(-rows[i])
    gradient = qp.P @ x + qp.q
    if not columns:
        return float(np.linalg.norm(gradient)), 0
    _, residual = nnls(np.array(columns).T, -gradient)
    return float(residual), len(columns)


def convex_cost(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A random strictly convex cost 1/2 x'Px + q'x (P = AA' + I)."""
    A = rng.normal(size=(n, n))
    return A @ A.T + np.eye(n), rng.normal(size=n)


def test_inactive_constraints_give_the_unconstrained_minimum(solver):
    """With every bound and row far from the unconstrained minimiser, the solution is -P^-1 q."""
    rng = np.random.default_rng(30)
    n = 6
    P, q = convex_cost(rng, n)
    x_star = -np.linalg.solve(P, q)
    C = rng.normal(size=(4, n))
    qp = QP(P, q, C, C @ x_star - 50.0, C @ x_star + 50.0, x_star - 50.0, x_star + 50.0)
    solution = solve(qp, solver=solver)
    tol = ACCURACY.get(solver, DEFAULT_ACCURACY)
    np.testing.assert_allclose(solution.x, x_star, atol=tol)
    assert solution.objective == pytest.approx(-0.5 * q @ np.linalg.solve(P, q), rel=tol, abs=tol)


def test_unbounded_box_is_accepted(solver):
    """Infinite bounds (written +-inf) with no rows give the unconstrained minimum."""
    rng = np.random.default_rng(31)
    n = 5
    P, q = convex_cost(rng, n)
    qp = QP(P, q, np.zeros((0, n)), np.zeros(0), np.zeros(0), np.full(n, -np.inf), np.full(n, np.inf))
    np.testing.assert_allclose(solve(qp, solver=solver).x, -np.linalg.solve(P, q), atol=ACCURACY.get(solver, DEFAULT_ACCURACY))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_active_constraints_satisfy_kkt(solver, seed):
    """On a QP with active rows and bounds, the solution is feasible and stationary: P x + q is balanced by
    multipliers of the right sign on the active set (KKT, sufficient for a convex QP)."""
    qp = random_qp(seed)
    tol = ACCURACY.get(solver, DEFAULT_ACCURACY)
    solution = solve(qp, solver=solver)
    assert qp.kkt_residual(solution.x) < tol
    residual, n_active = stationarity_residual(qp, solution.x, tol=max(10 * tol, 1e-8))
    assert n_active >= 2  # the case is not the unconstrained one
    assert residual < 100 * tol * (1.0 + np.linalg.norm(qp.q))
    assert solution.objective == pytest.approx(0.5 * solution.x @ qp.P @ solution.x + qp.q @ solution.x, rel=1e-9, abs=1e-9)


def feasible_points(qp: QP, start: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Random points of the feasible set by hit-and-run from a feasible ``start``: each step moves along a
    random direction (kept in the null space of the equality rows) to a uniform point of the feasible chord,
    which is an interval computed exactly from the rows and bounds."""
    n = start.size
    rows = np.vstack([qp.C, np.eye(n)])
    upper = np.concatenate([qp.u, qp.ub])
    lower = np.concatenate([qp.l, qp.lb])
    equality = np.isfinite(upper) & (upper == lower)
    E = rows[equality]
    null = np.linalg.svd(E)[2][E.shape[0] :].T if E.size else np.eye(n)
    x = start.copy()
    out = []
    for _ in range(count):
        d = null @ rng.normal(size=null.shape[1])
        rate = rows[~equality] @ d
        value = rows[~equality] @ x
        hi_gap = upper[~equality] - value
        lo_gap = lower[~equality] - value
        with np.errstate(divide="ignore", invalid="ignore"):
            t_hi = np.min(np.concatenate([(hi_gap / rate)[rate > 0], (lo_gap / rate)[rate < 0], [np.inf]]))
            t_lo = np.max(np.concatenate([(hi_gap / rate)[rate < 0], (lo_gap / rate)[rate > 0], [-np.inf]]))
        x = x + rng.uniform(t_lo, t_hi) * d
        out.append(x.copy())
    return np.array(out)


def test_objective_is_no_larger_than_at_feasible_points(solver):
    """No feasible point does better than the solution: 200 random feasible points, and points a little way
    from the solution towards each of them (feasible by convexity), all have an objective at least as large."""
    qp, x0 = random_case(3)  # x0: strictly inside every inequality, on the equality row
    tol = ACCURACY.get(solver, DEFAULT_ACCURACY)
    x = solve(qp, solver=solver).x

    def objective(z):
        return 0.5 * z @ qp.P @ z + qp.q @ z

    assert qp.kkt_residual(x0) < 1e-12
    points = feasible_points(qp, x0, 200, np.random.default_rng(34))
    assert max(qp.kkt_residual(p) for p in points) < 1e-10
    floor = objective(x) - tol * (1.0 + abs(objective(x)))
    for p in points:
        assert objective(p) >= floor
        for t in (1e-3, 1e-2, 1e-1):
            assert objective(x + t * (p - x)) >= floor


def test_daqp_warm_start_gives_the_cold_answer():
    """DAQP warm-started from the previous solution's working set, after q changes, finds the cold-start
    optimum (the warm start changes the path, not the answer)."""
    qp = random_qp(4)
    first = solve(qp, solver="daqp")
    assert first.active is not None and np.any(first.active != 0)
    rng = np.random.default_rng(33)
    for _ in range(5):
        qp = QP(qp.P, qp.q + rng.normal(size=qp.q.size) * 5.0, qp.C, qp.l, qp.u, qp.lb, qp.ub)
        warm = solve(qp, solver="daqp", warm=first)
        cold = solve(qp, solver="daqp")
        np.testing.assert_allclose(warm.x, cold.x, atol=1e-9)
        assert qp.kkt_residual(warm.x) < 1e-9
        residual, _ = stationarity_residual(qp, warm.x, tol=1e-8)
        assert residual < 1e-7
        first = warm


def test_daqp_warm_start_on_the_same_problem_is_immediate():
    """Warm-started on an unchanged QP, DAQP needs no more iterations than cold and returns the same x."""
    qp = random_qp(5)
    cold = solve(qp, solver="daqp")
    warm = solve(qp, solver="daqp", warm=cold)
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-12)
    assert warm.iterations <= cold.iterations


def test_warm_start_of_another_size_is_ignored():
    """A warm start from a QP of other dimensions is not used (and does not break the solve)."""
    small = solve(random_qp(6, n=4, m=6), solver="daqp")
    qp = random_qp(7)
    np.testing.assert_allclose(solve(qp, solver="daqp", warm=small).x, solve(qp, solver="daqp").x, atol=1e-12)


def infeasible_qp() -> QP:
    """x1 >= 1 and x1 + x2 <= -1 inside the box |x| <= 0.5: no point satisfies all."""
    return QP(
        np.eye(2),
        np.zeros(2),
        np.array([[1.0, 0.0], [1.0, 1.0]]),
        np.array([1.0, -np.inf]),
        np.array([np.inf, -1.0]),
        np.full(2, -0.5),
        np.full(2, 0.5),
    )


def test_infeasible_qp_raises_solver_error_with_the_problem(solver):
    """An infeasible QP raises SolverError (a QPError) carrying the very problem and the solver's status."""
    qp = infeasible_qp()
    with pytest.raises(SolverError) as err:
        solve(qp, solver=solver)
    assert isinstance(err.value, QPError)
    assert err.value.problem is qp
    assert err.value.status is not None
    assert solver in str(err.value).lower()


@pytest.mark.parametrize(
    "field, value, shape",
    [
        ("P", np.eye(3), "(3, 3)"),
        ("C", np.zeros((2, 3)), "(2, 3)"),
        ("l", np.zeros(3), "(3,)"),
        ("u", np.zeros(1), "(1,)"),
        ("lb", np.zeros(3), "(3,)"),
        ("ub", np.zeros(5), "(5,)"),
    ],
)
def test_check_names_the_mismatched_array(field, value, shape):
    """QP.check() reports a shape mismatch naming the array and its shape."""
    n, m = 2, 2
    arrays = dict(P=np.eye(n), q=np.zeros(n), C=np.zeros((m, n)), l=np.zeros(m), u=np.ones(m), lb=-np.ones(n), ub=np.ones(n))
    arrays[field] = value
    with pytest.raises(ProblemError, match=re.escape(f"QP.{field} has shape {shape}")):
        QP(**arrays).check()


@pytest.mark.parametrize("field", ["P", "q", "C"])
def test_check_names_non_finite_arrays(field):
    """QP.check() refuses NaN or inf in P, q or C, naming the array."""
    arrays = dict(P=np.eye(2), q=np.zeros(2), C=np.ones((1, 2)), l=np.zeros(1), u=np.ones(1), lb=-np.ones(2), ub=np.ones(2))
    arrays[field] = arrays[field].copy()
    arrays[field].flat[0] = np.nan
    with pytest.raises(ProblemError, match=rf"QP\.{field}"):
        QP(**arrays).check()


def test_check_refuses_crossed_bounds():
    """QP.check() refuses a lower bound above its upper bound (a ProblemError is also a ValueError)."""
    qp = QP(np.eye(2), np.zeros(2), np.ones((1, 2)), np.array([2.0]), np.array([1.0]), -np.ones(2), np.ones(2))
    with pytest.raises(ValueError, match="lower bound above"):
        qp.check()


def test_kkt_residual_is_the_largest_violation():
    """kkt_residual(x) is the largest violation of any row or bound, 0 inside."""
    qp = QP(np.eye(2), np.zeros(2), np.array([[1.0, 1.0]]), np.array([-1.0]), np.array([1.0]), np.array([-2.0, -2.0]), np.array([2.0, 2.0]))
    assert qp.kkt_residual(np.array([0.2, 0.3])) == 0.0
    assert qp.kkt_residual(np.array([1.0, 1.5])) == pytest.approx(1.5)  # row: 2.5 > 1
    assert qp.kkt_residual(np.array([-2.0, -3.0])) == pytest.approx(4.0)  # row: -5 < -1 by 4; bound by 1
