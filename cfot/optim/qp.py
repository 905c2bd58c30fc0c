"""Dense quadratic programs and the one interface through which every controller solves them.

    minimize    1/2 x' P x + q' x
    subject to  lb <= x <= ub,   l <= C x <= u

Infinite bounds are written ``±inf``. The hot path solves with DAQP (a dual active-set
solver, warm-started from the previous active set), which on the controllers' QPs of
30-60 variables and 100-200 rows takes tens of microseconds where a freshly built
proxsuite solver takes milliseconds (``python benchmarks/bench_qp.py``). Any solver that
qpsolvers knows can be named instead, so tests can run the same case on every solver.
"""

from __future__ import annotations

from ctypes import c_int
from dataclasses import dataclass, field

import numpy as np

#: Exit flags of DAQP that mean a solution was found (optimal, soft-optimal).
_DAQP_OK = (1, 2)
_DAQP_FLAGS = {
    -1: "primal infeasible",
    -2: "cycling detected",
    -3: "unbounded",
    -4: "iteration limit reached",
    -5: "non-convex problem",
    -6: "initial working set overdetermined",
}


class QPError(Exception):
    """Root of the optimisation errors."""


class ProblemError(QPError, ValueError):
    """A QP whose matrices do not fit together."""


class SolverError(QPError):
    """The solver found no solution; carries the problem and the solver's word."""

    def __init__(self, message: str, problem: "QP", status: object) -> None:
        super().__init__(message)
        self.problem = problem
        self.status = status


class FaultCount:
    """A controller's solver faults: counted, and what failed kept until its process takes them.

    Mixed into the ASV controller and the coordinator, which set ``solver_faults = 0`` and
    ``faults = []`` in their ``__init__`` and call ``_fail`` where a solve falls back."""

    solver_faults: int
    faults: list[str]

    def take_faults(self) -> list[str]:
        """The solver faults since the last call, oldest first (for the process's log and record)."""
        faults, self.faults = self.faults, []
        return faults

    def _fail(self, reason: str) -> None:
        self.solver_faults += 1
        self.faults.append(reason)


@dataclass
class QP:
    P: np.ndarray  # [n, n], symmetric positive definite
    q: np.ndarray  # [n]
    C: np.ndarray  # [m, n]
    l: np.ndarray  # [m]
    u: np.ndarray  # [m]
    lb: np.ndarray  # [n]
    ub: np.ndarray  # [n]

    def check(self) -> None:
        n = self.q.shape[0]
        m = self.C.shape[0]
        for name, arr, shape in (
            ("P", self.P, (n, n)),
            ("C", self.C, (m, n)),
            ("l", self.l, (m,)),
            ("u", self.u, (m,)),
            ("lb", self.lb, (n,)),
            ("ub", self.ub, (n,)),
        ):
            if arr.shape != shape:
                raise ProblemError(f"QP.{name} has shape {arr.shape}, expected {shape}")
        for name, arr in (("P", self.P), ("q", self.q), ("C", self.C)):
            if not np.all(np.isfinite(arr)):
                raise ProblemError(f"QP.{name} has non-finite entries")
        if np.any(self.l > self.u) or np.any(self.lb > self.ub):
            raise ProblemError("QP has a lower bound above its upper bound")

    def kkt_residual(self, x: np.ndarray) -> float:
        """The largest constraint violation of x (0 for a feasible point)."""
        Cx = self.C @ x
        viol = [
            np.maximum(self.l - Cx, 0.0),
            np.maximum(Cx - self.u, 0.0),
            np.maximum(self.lb - x, 0.0),
            np.maximum(x - self.ub, 0.0),
        ]
        return float(max((v.max(initial=0.0) for v in viol)))


@dataclass
class QPSolution:
    x: np.ndarray
    objective: float
    iterations: int = 0
    active: np.ndarray | None = field(default=None, repr=False)  # DAQP working set, for warm starts


def solve(qp: QP, solver: str = "daqp", warm: QPSolution | None = None) -> QPSolution:
    """Solve ``qp``; raise SolverError when no solution is found."""
    if solver == "daqp":
        return _solve_daqp(qp, warm)
    return _solve_qpsolvers(qp, solver, warm)


def _solve_daqp(qp: QP, warm: QPSolution | None) -> QPSolution:
    import daqp

    bupper = np.concatenate([qp.ub, qp.u])
    blower = np.concatenate([qp.lb, qp.l])
    if warm is not None and warm.active is not None and warm.active.shape == bupper.shape:
        sense = warm.active.copy()
    else:
        sense = np.zeros(bupper.shape[0], dtype=c_int)
    x, fval, flag, info = daqp.solve(qp.P, qp.q, qp.C, bupper, blower, sense)
    if flag not in _DAQP_OK:
        raise SolverError(f"DAQP: {_DAQP_FLAGS.get(flag, f'exit flag {flag}')}", qp, flag)
    # DAQP's working-set flags: 1 = active, 2 = at the lower bound (lam < 0 there).
    lam = np.asarray(info["lam"])
    active = np.where(lam > 0.0, 1, np.where(lam < 0.0, 3, 0)).astype(c_int)
    return QPSolution(x=np.asarray(x), objective=float(fval), iterations=int(info["iterations"]), active=active)


def _solve_qpsolvers(qp: QP, solver: str, warm: QPSolution | None) -> QPSolution:
    import qpsolvers

    finite_u = np.isfinite(qp.u)
    finite_l = np.isfinite(qp.l)
    eq = finite_u & finite_l & (qp.u == qp.l)
    G = np.vstack([qp.C[finite_u & ~eq], -qp.C[finite_l & ~eq]])
    h = np.concatenate([qp.u[finite_u & ~eq], -qp.l[finite_l & ~eq]])
    A = qp.C[eq] if eq.any() else None
    b = qp.u[eq] if eq.any() else None
    problem = qpsolvers.Problem(qp.P, qp.q, G if G.size else None, h if h.size else None, A, b, qp.lb, qp.ub)
    initvals = warm.x if warm is not None else None
    solution = qpsolvers.solve_problem(problem, solver=solver, initvals=initvals)
    if not solution.found or solution.x is None:
        raise SolverError(f"{solver}: no solution found", qp, solution)
    x = np.asarray(solution.x)
    return QPSolution(x=x, objective=float(0.5 * x @ qp.P @ x + qp.q @ x))
