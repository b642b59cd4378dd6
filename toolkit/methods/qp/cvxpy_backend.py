"""``cvxpy-<SOLVER>``: the reduced tick QP as one DPP-parametrised cvxpy problem, compiled once.

The problem is built once per method instance with parameters for every piece of tick data::

    minimise   1/2 || F x ||^2 + c^T x      F = L^T with P = L L^T  (Cholesky of P)
    subject to A x == b,  x >= lb,  x <= ub

``F`` (7, 7) is the parameter, not ``P``: ``quad_form(x, P)`` with a parameter ``P`` is not
DPP, ``sum_squares(F @ x)`` is, so cvxpy canonicalises once (first solve) and later ticks
only set parameter values. A ``P`` that is not numerically positive definite (never the case
with ``h1 > 0``) gets ``F = diag(sqrt(max(w, 0))) V^T`` from its eigen-decomposition.

Duals: cvxpy's ``dual_value`` of ``A x == b`` is qpsolvers' ``y`` (same sign: stationarity
``P x + c + A^T y + z_box = 0``, checked by the tests through the dual residual), and
``z_box = dual(x <= ub) - dual(x >= lb)`` (> 0 at the upper bound), so the KKT residuals are
the same quantities as for ``qp-*``. Tolerance profiles are mapped to each solver's own option
names (:func:`cvxpy_settings`). This module only translates; status rules, residuals and
fallback are :class:`toolkit.methods.qp.base.QPMethod`'s, with cvxpy's own status as
evidence.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from toolkit.core.exceptions import SolverNotFound
from toolkit.methods.base import Method
from toolkit.methods.qp.base import TOLERANCES, BackendResult, QPMethod, check_profile
from toolkit.problem import Problem
from toolkit.tickqp import ReducedQP

try:
    import cvxpy as cp
except ImportError:  # cvxpy is a core dependency, but stay importable without it
    cp = None  # type: ignore[assignment]

#: cvxpy solvers that take this QP (QP solvers, and conic solvers with second-order cones).
CANDIDATES = ("CLARABEL", "OSQP", "PROXQP", "PIQP", "DAQP", "HIGHS", "SCS", "ECOS", "CVXOPT",
              "QPALM", "GUROBI", "MOSEK", "COPT", "XPRESS", "CPLEX")


#: Bounds on every call through cvxpy (its interfaces pass these names to the solver): time
#: limits, cvxpy's own iteration defaults kept (OSQP 10000), ProxQP's 10000 outer iterations
#: capped as in :data:`toolkit.methods.qp.base.SOLVER_LIMITS`. ECOS, CVXOPT, PIQP and DAQP
#: cap themselves (100, 100, 250, 1000 iterations).
CVXPY_LIMITS: dict[str, dict[str, Any]] = {
    "CLARABEL": {"time_limit": 0.5},
    "OSQP": {"max_iter": 10000, "time_limit": 0.5},
    "SCS": {"time_limit_secs": 0.5},
    "PROXQP": {"max_iter": 64},
    "HIGHS": {"time_limit": 0.5},
}


def cvxpy_settings(solver: str, profile: str) -> dict[str, Any]:
    """Cvxpy ``solve`` keyword arguments of ``solver`` for a tolerance profile.

    The same absolute tolerance as qpbenchmark's settings (relative ones at 0), under the
    option names of cvxpy's interface to each solver. ``default`` keeps cvxpy's defaults.

    Raises:
        OptionError: unknown profile.
    """
    check_profile(profile)
    if profile == "default":
        return {}
    eps = TOLERANCES[profile]
    table: dict[str, dict[str, Any]] = {
        "CLARABEL": {"tol_feas": eps, "tol_gap_abs": eps, "tol_gap_rel": 0.0},
        "OSQP": {"eps_abs": eps, "eps_rel": 0.0},
        # cvxpy's ProxQP interface only forwards eps_abs, eps_rel, max_iter, rho, mu_eq, mu_in.
        "PROXQP": {"eps_abs": eps, "eps_rel": 0.0},
        "PIQP": {"eps_abs": eps, "eps_rel": 0.0, "eps_duality_gap_abs": eps,
                 "eps_duality_gap_rel": 0.0, "check_duality_gap": True},
        "DAQP": {"primal_tol": eps, "dual_tol": eps},
        "HIGHS": {"dual_feasibility_tolerance": eps, "primal_feasibility_tolerance": eps},
        "SCS": {"eps_abs": eps, "eps_rel": 0.0},
        "ECOS": {"feastol": eps, "abstol": eps, "reltol": 0.0},
        "CVXOPT": {"feastol": eps, "abstol": eps, "reltol": 0.0},
        "QPALM": {"eps_abs": eps, "eps_rel": 0.0},
    }
    return dict(table.get(solver, {}))


def sqrt_factor(P: np.ndarray) -> tuple[np.ndarray, str]:
    """``F`` with ``F^T F = P``: ``L^T`` of the Cholesky factor, else an eigen square root."""
    Ps = 0.5 * (P + P.T)
    try:
        return np.linalg.cholesky(Ps).T, "cholesky"
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(Ps)
        return (np.sqrt(np.maximum(w, 0.0))[:, None] * V.T), "eigh"


class CvxpyMethod(QPMethod):
    """``cvxpy-<SOLVER>``: DPP-parametrised reduced QP, only parameter values change per tick.

    Options (beyond :class:`~toolkit.methods.qp.base.QPMethod`):
        solver_options: extra keyword arguments for ``Problem.solve``.
    """

    family = "cvxpy"
    extra_options = ("solver_options",)
    buffered = False  # parameter values may keep a reference to the arrays they are given

    def __init__(self, problem: Problem, solver: str, solver_options: dict | None = None,
                 **options: Any):
        if cp is None or solver not in cp.installed_solvers():
            raise SolverNotFound(f"cvxpy solver '{solver}' is not installed (pip install cvxpy "
                                 f"and the solver's package)")
        super().__init__(problem, solver_options=solver_options, **options)
        self.solver = solver
        self.name = f"cvxpy-{solver.lower()}"  # type: ignore[misc]
        self.settings = cvxpy_settings(solver, self.tolerance)
        self.settings.update(CVXPY_LIMITS.get(solver, {}))  # every call bounded
        self.settings.update(solver_options or {})
        n, m = self.n, self.m_eq
        self.x = cp.Variable(n, name="qdot")
        self.F = cp.Parameter((n, n), name="F")
        self.c = cp.Parameter(n, name="c")
        self.A = cp.Parameter((m, n), name="A")
        self.b = cp.Parameter(m, name="b")
        self.lb = cp.Parameter(n, name="lb")
        self.ub = cp.Parameter(n, name="ub")
        self.cons = [self.A @ self.x == self.b, self.x >= self.lb, self.x <= self.ub]
        obj = cp.Minimize(0.5 * cp.sum_squares(self.F @ self.x) + self.c @ self.x)
        self.prob = cp.Problem(obj, self.cons)
        if not self.prob.is_dpp():  # pragma: no cover - guarded by construction
            raise RuntimeError("the cvxpy tick problem is not DPP")
        self.n_solves = 0

    def _tick_extras(self) -> dict[str, Any]:
        return {"solver": self.solver}

    def _solve(self, data: ReducedQP, extras: dict[str, Any]) -> BackendResult:
        """Set the parameters to the tick's data and solve."""
        t0 = time.perf_counter()
        F, how = sqrt_factor(data.P)
        if how != "cholesky":
            extras["factor"] = how
        self.F.value = F
        self.c.value = data.c
        self.A.value = data.A
        self.b.value = data.b
        self.lb.value = data.lb
        self.ub.value = data.ub
        t1 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.prob.solve(solver=self.solver, verbose=False, **self.settings)
        st = time.perf_counter() - t1
        self.n_solves += 1
        cstat = str(self.prob.status)
        extras["solver_status"] = cstat
        x = self.x.value
        y = self.cons[0].dual_value
        dl, du = self.cons[1].dual_value, self.cons[2].dual_value
        z_box = None if (dl is None or du is None) else np.asarray(du) - np.asarray(dl)
        x = None if x is None else np.asarray(x, dtype=float)
        y = None if y is None else np.atleast_1d(np.asarray(y, dtype=float))
        return BackendResult(x, y, z_box, certified=cstat == "optimal", message=cstat,
                             solve_time=st, setup_time=t1 - t0)

    def meta(self) -> dict[str, Any]:
        """Solver, versions, settings, parametrisation, RCM form."""
        m = self._base_meta()
        m.update({"solver": self.solver, "cvxpy_version": cp.__version__,
                  "settings": dict(self.settings),
                  "parametrisation": "DPP: F = chol(P)^T, c, A, b, lb, ub parameters; "
                                     "compiled once, parameter values per tick"})
        return m


def methods() -> dict[str, Callable[..., Method]]:
    """``cvxpy-<solver>`` for every installed cvxpy solver that takes this QP."""
    if cp is None:
        return {}
    installed = set(cp.installed_solvers())
    out: dict[str, Callable[..., Method]] = {}
    for s in CANDIDATES:
        if s in installed:
            out[f"cvxpy-{s.lower()}"] = (lambda solver: (lambda problem, **o: CvxpyMethod(
                problem, solver, **o)))(s)
    return out
