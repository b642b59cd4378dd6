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
is inside RK4's stability region. The returned q_dot is x at the tick instant. Status
``ok``; the reduced QP's KKT residuals are filled with y_qp = -y and the implied box duals.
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

_DEFAULTS = {"beta": None, "lam": None, "substep_factor": 2.0,
             "kkt": True, "compile": True}


class ProjectionRNN(Method):
    """Projection recurrent network on the reduced QP (see the module docstring).

    Options: ``beta`` (default ``problem.rnn_params.beta``), ``lam`` (projection step,
    default ``problem.rnn_params.lam``), ``substep_factor``
    (RK4 sub-step ``h = substep_factor / rho``, default 2), ``kkt``, ``compile``.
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
            nsub = max(1, math.ceil(G / hmax))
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
        extras = {"substeps": nsub, "fixed_point_residual": float(np.max(np.abs(fx))),
                  "eq_residual": float(np.max(np.abs(A @ x - b)))}
        sol = TickSolution(x=x.copy(), status=Status.OK, build_time=t1 - t0, solve_time=t2 - t1,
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
        })
        return m


class ProjectionRNNRcm(ProjectionRNN):
    """:class:`ProjectionRNN` with the RCM equality and tracking term (h3 = h2, k2 = k1)."""

    name = "rnn-jin-rcm"
    with_rcm = True


def methods() -> dict[str, Callable[..., Method]]:
    """Jin et al.'s RNN with and without the RCM task."""
    return {"rnn-jin": ProjectionRNN, "rnn-jin-rcm": ProjectionRNNRcm}
