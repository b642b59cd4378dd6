"""Projection-type recurrent neural network in the style of Jin et al. [11], with the Omega box.

Jin et al. optimise manipulability while tracking, under the joint limits Omega, with a
projection-type recurrent network. rcmkit writes their problem as the reduced tick QP of
:mod:`toolkit.tickqp` with Table I's RNN weights (``problem.rnn_params``: h0 = 0.01, h1 = 0.01,
h2 = 1, k1 = 5, beta = 1e3, lambda = 0.5; h4 has no role in the reduced form)::

    min 1/2 x^T P x + c^T x  s.t.  A x = b,  lb <= x <= ub        (x = q_dot)

* ``rnn-jin``: tracking + manipulability, **no RCM** (A = J_T, b = v_d; h3 = k2 = 0);
* ``rnn-jin-rcm``: the same with the RCM equality and its tracking term added. Table I gives
  no h3 or k2 for the RNN, so h3 = h2 and k2 = k1 unless the problem's ``[params.rnn]``
  sets them; the metadata states the values used.

The network is the projection neural network of Xia, Leung & Wang (2002) for a convex QP
with equality constraints and a box, on the state u = (x, y)::

    r  = x - lambda (P x + c - A^T y),      p = P_Omega(r)  (clip to [lb, ub])
    dx/dt = beta (p - x),                   dy/dt = beta lambda (b - A p)

Its equilibria are exactly the KKT points of the QP (x = P_Omega(x - lambda grad L), A x = b),
it is globally convergent for convex QPs, and x stays (asymptotically) in Omega.
**Use of lambda:** Table I's lambda = 0.5 is taken as the projection step (the scale of the
gradient inside P_Omega); **beta** is the network gain (1/epsilon), constant.

Integration: over each tick the QP data are held at the tick's values (the freshest, at the
tick instant t_k) and the network is integrated over the integrated gain ``G = beta dt`` by
classical RK4 sub-steps of size ``h <= substep_factor / rho`` where rho bounds the
Lipschitz constant of the right-hand side (Frobenius norms of P and A), so every sub-step
is inside RK4's stability region, at most ``max_substeps`` of them (default 1000, 500 times
the 2 sub-steps a tick of the shipped problems takes): a tick that would need more is not
integrated and gets status ``timeout`` (q_dot = 0, the network state kept). The returned
q_dot is x at the tick instant.

**Status** (backed by the network's own task, as for every method): ``ok`` when the command
meets the network's equality tasks, ``|A x - b|_inf <= ok_tol`` (default
:data:`RNN_OK_TOL` = 1e-4 m/s, i.e. at most 0.1 um of task drift over a 1 ms tick) and lies
in the box; otherwise ``infeasible`` when no q_dot in the box meets ``A x = b``
(:func:`toolkit.tickqp.feasibility.is_feasible`), else ``inaccurate``. The network starts
from x = 0, so its first ticks, before it has converged, are ``inaccurate``. The reduced
QP's KKT residuals are filled with y_qp = -y and the implied box duals.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from toolkit.core.exceptions import OptionError
from toolkit.core.params import WEIGHT_KEYS
from toolkit.methods.base import Method, Status, TickSolution, check_options
from toolkit.problem import Problem
from toolkit.tickqp import ReducedQP, ReducedQPEvaluator

#: [m/s] Default ``ok_tol``: the task residual |A x - b|_inf up to which a tick is ``ok``.
RNN_OK_TOL = 1e-4
#: Default ``max_substeps``: RK4 sub-steps a tick may take before it is a ``timeout``.
RNN_MAX_SUBSTEPS = 1000

_DEFAULTS = {"beta": None, "lam": None, "substep_factor": 2.0,
             "kkt": True, "compile": True, "ok_tol": RNN_OK_TOL,
             "max_substeps": RNN_MAX_SUBSTEPS}


class ProjectionRNN(Method):
    """Projection recurrent network on the reduced QP (see the module docstring).

    Options: ``beta`` (default ``problem.rnn_params.beta``), ``lam`` (projection step,
    default ``problem.rnn_params.lam``), ``substep_factor``
    (RK4 sub-step ``h = substep_factor / rho``, default 2), ``kkt``, ``compile``, ``ok_tol``
    (task residual of an ``ok`` tick [m/s]), ``max_substeps``.
    Extras: ``substeps``, ``fixed_point_residual`` ``|P_Omega(r) - x|_inf``, ``eq_residual``.
    """

    dry_tick = True  # prepare() runs one tick before t = 0 (compiled code built or loaded)

    name = "rnn-jin"
    has_kkt = True
    with_rcm = False

    def __init__(self, problem: Problem, **options: Any):
        opts = check_options(self.name, options, _DEFAULTS)
        super().__init__(problem, **options)
        self.opts = opts
        rp = problem.rnn_params
        self.beta = float(rp.beta if opts["beta"] is None else opts["beta"])
        lam = rp.lam if rp.lam is not None else 0.5
        self.lam = float(lam if opts["lam"] is None else opts["lam"])
        if not (self.beta > 0 and self.lam > 0):
            raise OptionError("beta and lam must be positive")
        self.ok_tol = float(opts["ok_tol"])
        self.max_substeps = int(opts["max_substeps"])
        if not (self.ok_tol > 0 and self.max_substeps >= 1):
            raise OptionError("ok_tol must be positive and max_substeps at least 1")
        self.rcm_form = problem.rcm_form
        if self.with_rcm:
            w = rp.replace(h3=rp.h2 if rp.h3 is None else rp.h3,
                           k2=rp.k1 if rp.k2 is None else rp.k2)
            self._h3_note = ("h3, k2 from [params.rnn]" if rp.h3 is not None
                             else "Table I gives no h3/k2 for the RNN: h3 = h2, k2 = k1")
        else:
            w = rp.replace(h3=0.0, k2=0.0)
            self._h3_note = "no RCM task: h3 = k2 = 0"
        self.weights = w
        self.tick = ReducedQPEvaluator(problem, w, task=True, compile=opts["compile"])
        self.n_eq = 3 + self.tick.sym.n_rcm if self.with_rcm else 3
        self.dt = problem.dt
        self.reset(problem.q0)

    def reset(self, q0: np.ndarray) -> None:
        """Network state u = (x, y) = 0."""
        self.x = np.zeros(self.nq)
        self.y = np.zeros(self.n_eq)
        self.t_prev: float | None = None

    def _field(self, x: np.ndarray, y: np.ndarray, P: np.ndarray, c: np.ndarray, A: np.ndarray,
               b: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lam = self.lam
        p = np.minimum(np.maximum(x - lam * (P @ x + c - A.T @ y), lb), ub)
        return p - x, lam * (b - A @ p)

    def _step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        t0 = time.perf_counter()
        d = self.tick(q, t)
        n = self.n_eq
        P, c, A, b, lb, ub = (d["P"], d["c"], d["A"][:n], d["b"][:n], d["lb"], d["ub"])
        t1 = time.perf_counter()
        x, y = self.x, self.y
        nsub = 0
        if self.t_prev is not None and t > self.t_prev:
            G = self.beta * (t - self.t_prev)
            nP = float(np.linalg.norm(P))
            nA = float(np.linalg.norm(A))
            lam = self.lam
            rho = lam * nP + lam * nA + lam * nA * (1.0 + lam * nP) + lam * lam * nA * nA
            hmax = float(self.opts["substep_factor"]) / max(rho, 1e-12)
            need = G / hmax
            if not need <= self.max_substeps:  # NaN too: a bound on every tick's work
                self.t_prev = t
                return TickSolution(x=np.zeros(self.nq), status=Status.TIMEOUT,
                                    build_time=t1 - t0,
                                    extras={"error": f"the network needs {need:.3g} RK4 "
                                            f"sub-steps this tick (max_substeps "
                                            f"{self.max_substeps})"})
            nsub = max(1, math.ceil(need))
            h = G / nsub
            f = self._field
            for _ in range(nsub):
                k1x, k1y = f(x, y, P, c, A, b, lb, ub)
                k2x, k2y = f(x + 0.5 * h * k1x, y + 0.5 * h * k1y, P, c, A, b, lb, ub)
                k3x, k3y = f(x + 0.5 * h * k2x, y + 0.5 * h * k2y, P, c, A, b, lb, ub)
                k4x, k4y = f(x + h * k3x, y + h * k3y, P, c, A, b, lb, ub)
                x = x + (h / 6.0) * (k1x + 2 * k2x + 2 * k3x + k4x)
                y = y + (h / 6.0) * (k1y + 2 * k2y + 2 * k3y + k4y)
        self.x, self.y, self.t_prev = x, y, t
        t2 = time.perf_counter()
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            return TickSolution(x=np.zeros(self.nq), status=Status.NAN,
                                extras={"error": "network state not finite"})
        fx, _ = self._field(x, y, P, c, A, b, lb, ub)
        eq = float(np.max(np.abs(A @ x - b)))
        extras: dict[str, Any] = {"substeps": nsub, "fixed_point_residual": float(np.max(np.abs(fx))),
                                  "eq_residual": eq}
        status = Status.OK
        if not eq <= self.ok_tol:
            status = Status.INACCURATE
            extras["reason"] = f"task residual {eq:.3g} m/s above ok_tol {self.ok_tol:g}"
            if _tasks_infeasible(A, b, lb, ub):
                status = Status.INFEASIBLE
                extras["reason"] = "tasks infeasible within the box"
        sol = TickSolution(x=x.copy(), status=status, build_time=t1 - t0, solve_time=t2 - t1,
                           extras=extras)
        if self.opts["kkt"]:
            yq = -y
            pr, du, gap, zb = ReducedQP(P, c, A, b, lb, ub).implied_residuals(x, yq)
            sol.y, sol.z_box = yq, zb
            sol.primal_residual, sol.dual_residual, sol.duality_gap = pr, du, gap
        return sol

    def meta(self) -> dict[str, Any]:
        """Weights, gains, network and integration."""
        m = super().meta()
        m.update({
            "rcm_form": self.rcm_form.value if self.with_rcm else None,
            "rcm_task": bool(self.with_rcm),
            "weights": {k: getattr(self.weights, k) for k in WEIGHT_KEYS},
            "weights_note": self._h3_note,
            "beta": self.beta,
            "lambda": self.lam,
            "lambda_use": "projection step inside P_Omega(x - lambda (P x + c - A^T y)) "
                          "and dual gain",
            "network": "projection neural network (Xia, Leung & Wang 2002) on the reduced QP",
            "integration": "RK4 sub-steps over G = beta dt per tick, QP data held at the tick, "
                           f"h <= {self.opts['substep_factor']} / rho",
            "enforces_limits": True,
            "kkt": "reduced QP (its own equalities) at x with y_qp = -y and implied box duals",
            "status": f"ok when |A x - b|_inf <= ok_tol = {self.ok_tol:g} m/s; else infeasible "
                      "when no q_dot in the box meets A x = b, else inaccurate",
            "max_substeps": self.max_substeps,
        })
        return m


class ProjectionRNNRcm(ProjectionRNN):
    """:class:`ProjectionRNN` with the RCM equality and tracking term (h3 = h2, k2 = k1)."""

    name = "rnn-jin-rcm"
    with_rcm = True


def _tasks_infeasible(A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> bool:
    """Whether no q_dot in ``[lb, ub]`` meets ``A x = b`` (:mod:`toolkit.tickqp.feasibility`)."""
    from toolkit.tickqp.feasibility import is_feasible

    try:
        return not is_feasible(A, b, lb, ub)
    except Exception:  # noqa: BLE001 - no verdict: the tick stays inaccurate
        return False


def methods() -> dict[str, Callable[..., Method]]:
    """Jin et al.'s RNN with and without the RCM task."""
    return {"rnn-jin": ProjectionRNN, "rnn-jin-rcm": ProjectionRNNRcm}
