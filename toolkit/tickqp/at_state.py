"""The tick QP at one state, numerically: inspectable, solvable, savable.

:class:`TickQPAtState` holds the reduced QP (:class:`toolkit.tickqp.reduced.ReducedQP`) at a
state (q, t), the state, the per-tick quantities and, on request, the paper form W z = l (25)
with its (q_dot, psi) Hessian. :class:`TickQPBuilder` makes them from a problem through the
clear CasADi Functions of :mod:`toolkit.tickqp.symbols` (one call each, no compilation), and
its :meth:`TickQPBuilder.reduced` fast path returns fresh copies of the compiled
:class:`toolkit.tickqp.evaluator.ReducedQPEvaluator`'s QP. A saved QP uses qpsolvers' names,
so ``qpsolvers.Problem.load`` reads it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import qpsolvers

from toolkit.core.exceptions import OptionError
from toolkit.core.params import RcmForm, Weights
from toolkit.model.kinematics import to_numpy
from toolkit.problem import Problem
from toolkit.tickqp.evaluator import ReducedQPEvaluator, symbols_for
from toolkit.tickqp.reduced import ReducedQP
from toolkit.tickqp.symbols import param_vector


@dataclass
class TickQPAtState:
    """The inspectable tick QP at one state: the :class:`ReducedQP` plus state and paper form.

    Attributes:
        qp: the reduced convex QP (also readable as ``P, c, A, b, lb, ub`` here).
        W (N, N), l (N,): the paper form (25); ``None`` when not built.
        q (n,), t: the state; rcm_form: the RCM error form of the rows of A.
        info: per-tick quantities (tip, X_d, e_rcm, mu, grad_logmu, ...), numpy arrays.
    """

    qp: ReducedQP
    q: np.ndarray
    t: float
    rcm_form: RcmForm = RcmForm.TANGENT
    W: np.ndarray | None = None
    l: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    P = property(lambda self: self.qp.P, doc="(n, n) Hessian of the reduced QP.")
    c = property(lambda self: self.qp.c, doc="(n,) linear term (qpsolvers' q).")
    A = property(lambda self: self.qp.A, doc="(m_eq, n) equality matrix.")
    b = property(lambda self: self.qp.b, doc="(m_eq,) equality right-hand side.")
    lb = property(lambda self: self.qp.lb, doc="(n,) lower bound of the box.")
    ub = property(lambda self: self.qp.ub, doc="(n,) upper bound of the box.")

    def problem(self) -> qpsolvers.Problem:
        """The reduced QP as a ``qpsolvers.Problem`` (:meth:`ReducedQP.problem`)."""
        return self.qp.problem()

    def objective(self, x: np.ndarray) -> float:
        """Reduced objective 1/2 x^T P x + c^T x."""
        return self.qp.objective(x)

    def residuals(self, x: np.ndarray, y: np.ndarray | None = None,
                  z_box: np.ndarray | None = None) -> tuple[float, float, float]:
        """KKT residuals of the reduced QP (:meth:`ReducedQP.residuals`)."""
        return self.qp.residuals(x, y, z_box)

    def _paper(self) -> tuple[np.ndarray, np.ndarray]:
        if self.W is None or self.l is None:
            raise OptionError("paper form not built; use TickQPBuilder.build(..., paper=True)")
        return self.W, self.l

    def paper_hessian_min_eig(self) -> float:
        """Smallest eigenvalue of the paper form's (q_dot, psi) Hessian (< 0: not convex).

        Raises:
            OptionError: the paper form was not built (``paper=True``).
        """
        H = self.info.get("H_paper")
        if H is None:
            raise OptionError("paper form not built; use TickQPBuilder.build(..., paper=True)")
        return float(np.linalg.eigvalsh(0.5 * (H + H.T))[0])

    def is_paper_hessian_convex(self, tol: float = 0.0) -> bool:
        """Whether the paper form's (q_dot, psi) Hessian is positive semidefinite (to ``tol``)."""
        return self.paper_hessian_min_eig() >= -tol

    def solve_paper_equations(self) -> tuple[np.ndarray, dict]:
        """Solve W z = l; a singular W (paper RCM form) gets the minimum-norm least-squares z.

        Returns:
            z (N,) and a report: ``rank``, ``cond``, ``method`` (``solve`` or ``lstsq-min-norm``),
            ``residual`` ``|W z - l|``.

        Raises:
            OptionError: the paper form was not built (``paper=True``).
        """
        W, l = self._paper()  # noqa: E741 - the paper's l
        s = np.linalg.svd(W, compute_uv=False)
        tol = s[0] * max(W.shape) * np.finfo(float).eps
        rank = int(np.sum(s > tol))
        if rank == W.shape[0]:
            z = np.linalg.solve(W, l)
            method = "solve"
        else:
            z = np.linalg.lstsq(W, l, rcond=None)[0]
            method = "lstsq-min-norm"
        return z, {"rank": rank, "cond": float(s[0] / s[-1]) if s[-1] > 0 else float("inf"),
                   "method": method, "residual": float(np.linalg.norm(W @ z - l))}

    def save(self, path: str | Path) -> None:
        """Save to ``.npz`` (qpsolvers' names, so ``qpsolvers.Problem.load`` reads it).

        The reduced QP is stored as P, q, G, h, A, b, lb, ub, plus the state and the paper form.
        """
        extra: dict[str, Any] = {}
        if self.W is not None:
            extra["W"] = self.W
            extra["l"] = self.l
        info: dict[str, Any] = {f"info_{k}": np.asarray(v) for k, v in self.info.items()}
        # G and h as qpsolvers.Problem.save writes absent ones (np.array(None)): its load
        # (allow_pickle=False) then reads them as None. Zero-row arrays would break the
        # residuals of qpsolvers.Solution (max of an empty array) and so qpbenchmark.
        np.savez(path, P=self.P, q=self.c, G=np.array(None), h=np.array(None),
                 A=self.A, b=self.b, lb=self.lb, ub=self.ub, state_q=self.q, state_t=self.t,
                 rcm_form=self.rcm_form.value, **extra, **info)

    @classmethod
    def load(cls, path: str | Path) -> TickQPAtState:
        """Load a file written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as d:
            info = {k[5:]: d[k] for k in d.files if k.startswith("info_")}
            qp = ReducedQP(P=d["P"], c=d["q"], A=d["A"], b=d["b"], lb=d["lb"], ub=d["ub"])
            return cls(qp=qp, q=d["state_q"], t=float(d["state_t"]),
                       rcm_form=RcmForm(str(d["rcm_form"])),
                       W=d["W"] if "W" in d.files else None, l=d["l"] if "l" in d.files else None,
                       info=info)


class TickQPBuilder:
    """Builds the numeric :class:`TickQPAtState` of a problem (clear, slow path: one call each).

    Args:
        problem: the scenario (its RCM form is the form of the QP's rows).
        weights: which weight set (default ``problem.qp_params``).
        compile: let the fast path :meth:`reduced` compile its Function (``toolkit.core.cache``).
    """

    def __init__(self, problem: Problem, weights: Weights | None = None, compile: bool = True):
        self.problem = problem
        self.compile = compile
        self.sym = symbols_for(problem, weights)
        self.rcm_form = self.sym.rcm_form
        self.p = param_vector(problem, weights)
        self._f_qp: ca.Function | None = None
        self._f_paper: ca.Function | None = None
        self.weights = weights
        self._evaluator: ReducedQPEvaluator | None = None  # built on first use
        self.m_eq = 3 + self.sym.n_rcm

    @property
    def f_qp(self) -> ca.Function:
        """The clear tick Function (reduced QP and per-tick metrics), built on first use."""
        if self._f_qp is None:
            self._f_qp = self.sym.function("tick_qp", self.sym.outputs_qp())
        return self._f_qp

    @property
    def f_paper(self) -> ca.Function:
        """The clear paper-form Function (W, l, W_dot, l_dot, H_paper), built on first use."""
        if self._f_paper is None:
            self._f_paper = self.sym.function("tick_paper", self.sym.outputs_paper())
        return self._f_paper

    def reduced(self, q: np.ndarray, t: float) -> ReducedQP:
        """The reduced QP's data at (q, t) only: one compiled call (fast path).

        Same numbers as :meth:`build` (P, c, A, b, lb, ub), without the per-tick metrics:
        a :class:`ReducedQPEvaluator` (compiled when ``compile``, cached on disk; CasADi VM
        fallback) on this builder's ``p``. The returned arrays are fresh copies.
        """
        if self._evaluator is None:
            self._evaluator = ReducedQPEvaluator(self.problem, self.weights, compile=self.compile)
            self._evaluator.p[:] = self.p
        return ReducedQP(*(a.copy() for a in self._evaluator.reduced_qp(q, t)))

    def build(self, q: np.ndarray, t: float, paper: bool = False,
              qdot: np.ndarray | None = None) -> TickQPAtState:
        """The tick QP at state (q, t); with ``paper=True`` also W, l, W_dot, l_dot, H_paper."""
        q = np.asarray(q, dtype=float)
        qd = np.zeros(self.sym.nq) if qdot is None else np.asarray(qdot, dtype=float)
        out = {k: to_numpy(v) for k, v in self.f_qp(q=q, t=t, qdot=qd, p=self.p).items()}
        red = ReducedQP(P=out.pop("P"), c=out.pop("c"), A=np.atleast_2d(out.pop("A")),
                        b=out.pop("b"), lb=out.pop("lb"), ub=out.pop("ub"))
        qp = TickQPAtState(qp=red, q=q, t=float(t), rcm_form=self.rcm_form, info=out)
        if paper:
            po = {k: to_numpy(v) for k, v in self.f_paper(q=q, t=t, qdot=qd, p=self.p).items()}
            qp.W = po.pop("W")
            qp.l = po.pop("l")
            qp.info.update(po)
        return qp


def tick_qp_at_state(problem: Problem, q: np.ndarray, t: float,
                     paper: bool = False) -> TickQPAtState:
    """Convenience: the tick QP of ``problem`` at (q, t)."""
    return TickQPBuilder(problem).build(q, t, paper=paper)
