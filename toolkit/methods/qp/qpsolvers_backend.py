"""Conventional QP solvers through qpsolvers: one method ``qp-<solver>`` per installed backend.

Each tick hands the reduced tick QP to ``qpsolvers.solve_problem`` (cold start unless
``warm_start=True``) with the settings of the run's tolerance profile
(:func:`toolkit.methods.qp.base.solver_settings`, copied from qpbenchmark) and the bounds
on every call (:data:`toolkit.methods.qp.base.SOLVER_LIMITS`: iterations, seconds). This module only
translates; the tick (build, status classification, residuals, fallback) is
:class:`toolkit.methods.qp.base.QPMethod`'s.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse as spa

from toolkit.methods.base import Method
from toolkit.methods.qp.base import BackendResult, QPMethod, solver_limits, solver_settings
from toolkit.problem import Problem
from toolkit.tickqp import ReducedQP


class QpsolversMethod(QPMethod):
    """``qp-<solver>``: each tick a cold ``qpsolvers.solve_problem`` of the reduced QP.

    Options (beyond :class:`~toolkit.methods.qp.base.QPMethod`):
        solver_options: extra keyword arguments for the solver (override the profile's).
        warm_start: pass the previous command as ``initvals`` (default False: cold).
    """

    family = "qpsolvers"
    extra_options = ("solver_options", "warm_start")

    def __init__(self, problem: Problem, solver: str, solver_options: dict | None = None,
                 warm_start: bool = False, **options: Any):
        if solver not in qpsolvers.available_solvers:
            from toolkit.core.exceptions import SolverNotFound

            raise SolverNotFound(f"qpsolvers backend '{solver}' is not installed "
                                 f"(pip install 'qpsolvers[{solver}]')")
        super().__init__(problem, solver_options=solver_options, warm_start=warm_start,
                         **options)
        self.solver = solver
        self.name = f"qp-{solver}"  # type: ignore[misc]
        self.settings = solver_settings(solver, self.tolerance)
        self.settings.update(solver_limits(solver))  # every call bounded (SOLVER_LIMITS)
        self.settings.update(solver_options or {})
        self.warm_start = bool(warm_start)
        self.sparse = solver not in qpsolvers.dense_solvers

    def _tick_extras(self) -> dict[str, Any]:
        return {"solver": self.solver}

    def _solve(self, data: ReducedQP, extras: dict[str, Any]) -> BackendResult:
        """One ``qpsolvers.solve_problem`` of the tick's QP."""
        t0 = time.perf_counter()
        if self.sparse:
            P, A = spa.csc_matrix(data.P), spa.csc_matrix(data.A)
        else:
            P, A = data.P, data.A
        prob = qpsolvers.Problem(P, data.c, None, None, A, data.b, data.lb, data.ub)
        initvals = self._prev if self.warm_start else None
        t1 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = qpsolvers.solve_problem(prob, solver=self.solver, initvals=initvals,
                                          verbose=False, **self.settings)
        st = time.perf_counter() - t1
        extras["solver_found"] = bool(sol.found)
        message = _solver_message(sol.extras)
        if message:
            extras["solver_status"] = message[:200]
        x = None if sol.x is None else np.asarray(sol.x, dtype=float)
        return BackendResult(x, sol.y, sol.z_box, certified=bool(sol.found), message=message,
                             solve_time=st, setup_time=t1 - t0)

    def meta(self) -> dict[str, Any]:
        """Solver, version, settings, RCM form."""
        m = self._base_meta()
        m.update({"solver": self.solver, "solver_version": _version(self.solver),
                  "qpsolvers_version": qpsolvers.__version__, "settings": dict(self.settings),
                  "matrices": "csc" if self.sparse else "dense", "warm_start": self.warm_start})
        return m


def _solver_message(extras: Any) -> str:
    """A short text of the backend's status from ``Solution.extras`` (for evidence)."""
    if not isinstance(extras, dict):
        return ""
    parts = []
    for key in ("status", "exitflag", "info", "model_status", "status_val"):
        if key in extras:
            v = extras[key]
            for attr in ("status", "status_val"):
                if hasattr(v, attr):
                    v = getattr(v, attr)
            parts.append(f"{key}={v}")
    return "; ".join(parts)


_PKG = {"clarabel": "clarabel", "daqp": "daqp", "highs": "highspy", "osqp": "osqp",
        "piqp": "piqp", "proxqp": "proxsuite", "quadprog": "quadprog", "scs": "scs",
        "ecos": "ecos", "cvxopt": "cvxopt", "qpalm": "qpalm", "gurobi": "gurobipy",
        "mosek": "mosek", "hpipm": "hpipm_python", "qpoases": "qpoases", "qpswift": "qpSWIFT",
        "kvxopt": "kvxopt", "sip": "sip_python", "jaxopt_osqp": "jaxopt", "qpax": "qpax"}


def _version(solver: str) -> str | None:
    import importlib.metadata as md

    try:
        return md.version(_PKG.get(solver, solver))
    except md.PackageNotFoundError:
        return None


def methods() -> dict[str, Callable[..., Method]]:
    """``qp-<solver>`` for every installed qpsolvers backend."""
    out: dict[str, Callable[..., Method]] = {}
    for s in qpsolvers.available_solvers:
        out[f"qp-{s}"] = (lambda solver: (lambda problem, **o: QpsolversMethod(
            problem, solver, **o)))(s)
    return out
