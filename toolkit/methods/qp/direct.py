"""Active-set QP solvers called directly on the buffered tick QP: ``daqp-direct``, ``quadprog-direct``.

The reduced tick QP is written by one compiled call into persistent arrays
(:class:`toolkit.tickqp.ReducedQPEvaluator`) in the layout each solver takes, so a tick is that call, the
solver call on those arrays, and the compiled KKT residuals on the same buffers
(:class:`toolkit.methods.qp.base.QPMethod`'s buffered path). No ``qpsolvers.Problem`` or
stacked matrix is built in Python per tick. The sign conventions of the duals are
qpsolvers' (``solvers/daqp_.py``, ``solvers/quadprog_.py``), so residuals and statuses are
those of ``qp-daqp`` / ``qp-quadprog``.

* ``daqp-direct``: one persistent ``daqp.Model`` (its workspace is allocated once, at
  :meth:`reset`, on the start state's QP); each tick ``update(H, f, A, bupper, blower)``
  with ``bupper = [ub; b]``, ``blower = [lb; b]`` (the first n rows are DAQP's simple
  bounds, the last m equalities, ``sense = 5``) and ``solve()``. By default it warm-starts
  from the previous tick's active set (``warm_start=False``: every tick starts from the
  equality rows only). Tolerances: qpbenchmark's (``primal_tol = dual_tol = eps``).
* ``quadprog-direct``: ``quadprog.solve_qp(P, -c, C, b_q, meq)`` with
  ``C = [-A', I, -I]``, ``b_q = [-b; lb; -ub]`` (qpsolvers' conversion of the box),
  exact Goldfarb-Idnani, stateless.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

from toolkit.methods.base import Method
from toolkit.methods.qp.base import BackendResult, QPMethod, solver_limits, solver_settings
from toolkit.problem import Problem
from toolkit.tickqp import ReducedQP

try:
    import daqp
except ImportError:  # pragma: no cover - optional
    daqp = None
try:
    import quadprog
except ImportError:  # pragma: no cover - optional
    quadprog = None

#: DAQP constraint sense of an equality row
DAQP_EQUALITY = 5
#: DAQP exit flags that certify a solution (1 optimal, 2 soft optimal)
DAQP_OK = (1, 2)


class DaqpDirect(QPMethod):
    """``daqp-direct``: a persistent ``daqp.Model`` on the QP buffers (module docstring).

    Options (beyond :class:`~toolkit.methods.qp.base.QPMethod`):
        warm_start: start each tick from the previous active set (default True).
        solver_options: further DAQP settings (``iter_limit``, ``eps_prox``, ...).
    """

    name = "daqp-direct"
    family = "direct"
    extra_options = ("warm_start", "solver_options")
    layouts = {
        # A' (n, m) column-major is A row-major: the C-ordered (m, n) view DAQP reads
        "A_rows": lambda s: s.A.T,
        "bu": lambda s: ca.vertcat(s.ub, s.b),
        "bl": lambda s: ca.vertcat(s.lb, s.b),
    }

    def __init__(self, problem: Problem, warm_start: bool = True,
                 solver_options: dict | None = None, **options: Any):
        if daqp is None:  # pragma: no cover
            from toolkit.core.exceptions import SolverNotFound

            raise SolverNotFound("daqp-direct needs DAQP (pip install daqp)")
        super().__init__(problem, warm_start=warm_start, solver_options=solver_options,
                         **options)
        self.warm_start = bool(warm_start)
        self.settings = solver_settings("daqp", self.tolerance)
        self.settings.update(solver_limits("daqp"))
        self.settings.update(solver_options or {})
        self.sense = np.zeros(self.n + self.m_eq, dtype=np.intc)
        self.sense[self.n:] = DAQP_EQUALITY
        self._model: Any = None

    def _arrays(self) -> tuple[np.ndarray, ...]:
        buf = self._setup_buffers()
        o = buf.fast
        A = o.raw_out("A_rows").reshape(self.m_eq, self.n)  # C-ordered view of the buffer
        return buf.qp.P, buf.qp.c, A, o.raw_out("bu"), o.raw_out("bl")

    def reset(self, q0: np.ndarray) -> None:
        """Set up a fresh ``daqp.Model`` on the start state's QP (workspace allocated once).

        A start state DAQP cannot set up (e.g. a singular one: linearly dependent equality
        rows, exit flag -6) leaves the model to the first tick, where a failed set-up is that
        tick's status (``failed``, or ``infeasible`` when no q_dot in the box meets the tasks).
        """
        super().reset(q0)
        self._model = None
        data, _, reason = self._build(float(self.problem.times()[0]), np.asarray(q0, dtype=float))
        if not reason and data is not None:
            try:
                self._new_model()
            except RuntimeError:
                self._model = None

    def _new_model(self) -> None:
        P, c, A, bu, bl = self._arrays()
        model = daqp.Model()
        model.settings = dict(self.settings)
        flag = model.setup(P, c, A, bu, bl, self.sense)
        flag = flag[0] if isinstance(flag, tuple) else flag
        if flag < 0:
            raise RuntimeError(f"daqp setup failed (exitflag {flag})")
        self._model = model
        self._arrays_now = (P, c, A, bu, bl)
        self.builds += 1

    def _forget(self) -> None:
        self._model = None  # rebuilt at the next usable tick

    def _tick_extras(self) -> dict[str, Any]:
        return {"solver": "daqp"}

    def _solve(self, data: ReducedQP, extras: dict[str, Any]) -> BackendResult:
        """Update the persistent model from the buffers and solve."""
        t0 = time.perf_counter()
        if self._model is None:
            self._new_model()
        else:
            P, c, A, bu, bl = self._arrays_now
            if self.warm_start:
                self._model.update(H=P, f=c, A=A, bupper=bu, blower=bl)
            else:
                self._model.update(H=P, f=c, A=A, bupper=bu, blower=bl, sense=self.sense)
        x, _, flag, info = self._model.solve()
        st = time.perf_counter() - t0
        extras.update(solver_status=f"exitflag={flag}", iterations=int(info["iterations"]))
        if flag not in DAQP_OK:
            return BackendResult(None, None, None, certified=False,
                                 message=_daqp_message(flag), solve_time=st)
        lam = info["lam"]
        n = self.n
        return BackendResult(x, lam[n:], lam[:n], certified=True, message="optimal",
                             solve_time=st)

    def meta(self) -> dict[str, Any]:
        """Solver, version, settings, RCM form."""
        m = self._base_meta()
        m.update({"solver": "daqp (daqp.Model, persistent)", "solver_version": _version("daqp"),
                  "settings": dict(self.settings), "warm_start": self.warm_start,
                  "box_handling": "DAQP simple bounds"})
        return m


class QuadprogDirect(QPMethod):
    """``quadprog-direct``: ``quadprog.solve_qp`` on the QP buffers (module docstring)."""

    name = "quadprog-direct"
    family = "direct"
    layouts = {
        "qp_a": lambda s: -s.c,
        # C' of quadprog's C x >= b: rows -A, I, -I; C = [-A', I, -I] (n, m + 2n)
        "qp_CT": lambda s: ca.vertcat(-s.A, ca.SX.eye(s.A.shape[1]), -ca.SX.eye(s.A.shape[1])),
        "qp_b": lambda s: ca.vertcat(-s.b, s.lb, -s.ub),
    }

    def __init__(self, problem: Problem, **options: Any):
        if quadprog is None:  # pragma: no cover
            from toolkit.core.exceptions import SolverNotFound

            raise SolverNotFound("quadprog-direct needs quadprog (pip install quadprog)")
        super().__init__(problem, **options)
        self._args: tuple[np.ndarray, ...] | None = None

    def _setup_buffers(self) -> Any:
        buf = super()._setup_buffers()
        if self._args is None:
            o = buf.fast
            k = self.m_eq + 2 * self.n
            # C' (m + 2n, n) column-major is C (n, m + 2n) row-major: a C-ordered view
            C = o.raw_out("qp_CT").reshape(self.n, k)
            self._args = (buf.qp.P, o.raw_out("qp_a"), C, o.raw_out("qp_b"))
        return buf

    def _tick_extras(self) -> dict[str, Any]:
        return {"solver": "quadprog"}

    def _solve(self, data: ReducedQP, extras: dict[str, Any]) -> BackendResult:
        """One Goldfarb-Idnani solve on the buffers."""
        self._setup_buffers()
        assert self._args is not None
        G, a, C, b = self._args
        m, n = self.m_eq, self.n
        t0 = time.perf_counter()
        try:
            x, _, _, it, lagr, _ = quadprog.solve_qp(G, a, C, b, m)
        except ValueError as e:
            st = time.perf_counter() - t0
            text = str(e)
            return BackendResult(None, None, None, certified=False,
                                 message=("infeasible: " if "no solution" in text else "") + text,
                                 solve_time=st)
        st = time.perf_counter() - t0
        extras["iterations"] = int(it[0])
        return BackendResult(x, lagr[:m], lagr[m + n:] - lagr[m:m + n], certified=True,
                             message="optimal", solve_time=st)

    def meta(self) -> dict[str, Any]:
        """Solver, version, RCM form."""
        m = self._base_meta()
        m.update({"solver": "quadprog (Goldfarb-Idnani)", "solver_version": _version("quadprog"),
                  "box_handling": "2n inequality rows", "settings": {}})
        return m


def _daqp_message(flag: int) -> str:
    return {-1: "infeasible", -2: "cycling", -3: "unbounded", -4: "iteration limit",
            -5: "non-convex", -6: "initial point infeasible"}.get(flag, f"exitflag {flag}")


def _version(pkg: str) -> str | None:
    import importlib.metadata as md

    try:
        return md.version(pkg)
    except md.PackageNotFoundError:
        return None


def methods() -> dict[str, Callable[..., Method]]:
    """``daqp-direct`` and ``quadprog-direct`` when their solvers are installed."""
    out: dict[str, Callable[..., Method]] = {}
    if daqp is not None:
        out["daqp-direct"] = lambda problem, **o: DaqpDirect(problem, **o)
    if quadprog is not None:
        out["quadprog-direct"] = lambda problem, **o: QuadprogDirect(problem, **o)
    return out
