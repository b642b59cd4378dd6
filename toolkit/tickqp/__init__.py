"""The tick QP (22) built exactly in CasADi: the paper form W z = l and the reduced convex QP.

At a state (q, t) of a problem, with the feedback (20)
``v_d = -k1 (f1(q) - X_d(t)) + dX_d/dt`` and ``v_rcm = -k2 E_rcm(q)`` (the desired RCM error
is zero), and the joint-limit box of the paper's Omega set with its signs corrected
(DESIGN §2.4): ``lb = max(-qd_max, alpha (q_min - q))``, ``ub = min(qd_max, alpha (q_max - q))``.

**Reduced convex form** (psi eliminated; what conventional solvers get), in qpsolvers'
notation::

    min 1/2 x^T P x + c^T x   s.t.  A x = b,  lb <= x <= ub,     x = q_dot (n,)
    P = h1 I + h2 J^T J + h3 J_rcm^T J_rcm
    c = -(h0 grad log mu + h2 J^T v_d + h3 J_rcm^T v_rcm)
    A = [J; J_rcm],  b = [v_d; v_rcm]

**Paper form** (eq. 25): ``z = [q_dot (n), psi (9), lambda1 (3), lambda2 (n_rcm), lambda3 (9)]``
and ``W z = l`` (no box: the paper's dynamics do not enforce Omega). With the ``paper`` RCM
form W is singular on the shaft (DESIGN §2.2).

Both are one CasADi Function of ``(q, t, qdot, p)`` where ``p`` is the parameter vector of
:func:`param_vector` (trocar, path centre, weights, alpha, limits), so one compiled Function
serves every problem with the same robot, path shape and RCM form. ``qdot`` is only used by
the total time derivatives ``W_dot = dW/dq qdot`` and ``l_dot = dl/dq qdot + dl/dt``
(forward-mode AD; l_dot needs the path's acceleration).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import casadi as ca
import numpy as np
import qpsolvers

from toolkit.core.cache import FastFunction, compiled, dense_function
from toolkit.core.exceptions import OptionError
from toolkit.core.params import WEIGHT_KEYS, RcmForm, Weights
from toolkit.model.kinematics import Kinematics
from toolkit.model.trajectories import Trajectory
from toolkit.problem import PAPER_FORM_MIN_JOINTS, Problem
from toolkit.tickqp import residuals as kkt

#: Joints of the paper's arms (LWR4+, Panda): the default of :func:`param_layout`. Every
#: size below follows the robot's own number of joints n (``robot.nq``).
NQ = 7


class ParamLayout(NamedTuple):
    """Slices of the parameter vector ``p`` (see :func:`param_vector`), for n = 7 by default."""

    r_rcm: slice = slice(0, 3)
    center: slice = slice(3, 6)
    weights: slice = slice(6, 13)  # WEIGHT_KEYS: h0, h1, h2, h3, h4, k1, k2
    alpha: slice = slice(13, 14)
    q_min: slice = slice(14, 21)
    q_max: slice = slice(21, 28)
    qd_max: slice = slice(28, 35)
    size: int = 35


def param_layout(n: int) -> ParamLayout:
    """The :class:`ParamLayout` of an n-joint robot (size 14 + 3 n)."""
    return ParamLayout(q_min=slice(14, 14 + n), q_max=slice(14 + n, 14 + 2 * n),
                       qd_max=slice(14 + 2 * n, 14 + 3 * n), size=14 + 3 * n)


LAYOUT = param_layout(NQ)


def check_rcm_form(n: int, form: RcmForm) -> None:
    """Refuse the paper (3-D) RCM form on an arm it leaves without redundancy (n < 7).

    The paper form adds 3 RCM rows to the 3 tracking rows: with n = 6 the equality system
    A q_dot = b is square (6 rows, rank 5 on the shaft, generically 6 off it), so no
    velocity is left for the manipulability objective and A is singular exactly where the
    task is met. The tangent form (2 rows) leaves n - 5 >= 1 degrees of redundancy.

    Raises:
        OptionError: ``form`` is the paper form and n < 7.
    """
    if RcmForm.parse(form) is RcmForm.PAPER and n < PAPER_FORM_MIN_JOINTS:
        raise OptionError(f"rcm_form = 'paper' needs at least 7 joints (3 tracking + 3 RCM rows "
                          f"leave no redundancy on a {n}-joint arm); use rcm_form = 'tangent'")


def param_vector(problem: Problem, weights: Weights | None = None,
                 r_rcm: np.ndarray | None = None) -> np.ndarray:
    """The parameter vector p (14 + 3 n,) of a problem for the tick Function (n joints).

    Args:
        problem: the problem (trocar, path centre, limits, alpha).
        weights: which weight set (``problem.qp_params`` by default, ``problem.rnn_params``
            for the RNN of Jin et al.).
        r_rcm: trocar point override (3,).
    """
    w = problem.qp_params if weights is None else weights
    lay = param_layout(problem.robot.nq)
    p = np.zeros(lay.size)
    p[lay.r_rcm] = problem.r_rcm if r_rcm is None else r_rcm
    p[lay.center] = problem.trajectory.center
    p[lay.weights] = w.vector()
    p[lay.alpha] = problem.alpha
    p[lay.q_min] = problem.q_min
    p[lay.q_max] = problem.q_max
    p[lay.qd_max] = problem.qd_max
    return p


class TickSymbols:
    """Symbolic tick quantities for one robot, path shape and RCM form (CasADi SX).

    Attributes are SX expressions of ``q`` (n,), ``t`` (), ``qdot`` (n,), ``p`` (14 + 3n,),
    n the robot's joints (``nq``): ``X_d, Xd_dot, Xd_ddot`` (3,), ``v_d`` (3,), ``v_rcm``
    (n_rcm,), ``P`` (n, n), ``c`` (n,), ``A`` (3 + n_rcm, n), ``b`` (3 + n_rcm,), ``lb, ub``
    (n,), ``W`` (N, N), ``l`` (N,), ``W_dot`` (N, N), ``l_dot`` (N,), ``H_paper`` (n + 9,
    n + 9) the (q_dot, psi) Hessian of (21), with N = n + 9 + 3 + n_rcm + 9.

    Raises:
        OptionError: the paper RCM form on an arm of fewer than 7 joints (:func:`check_rcm_form`).
    """

    def __init__(self, kin: Kinematics, trajectory: Trajectory,
                 rcm_form: RcmForm = RcmForm.TANGENT):
        rcm_form = RcmForm.parse(rcm_form)
        nq = kin.nq
        check_rcm_form(nq, rcm_form)
        self.kin = kin
        self.rcm_form = rcm_form
        self.nq = nq
        self.layout = lay = param_layout(nq)
        self.q = kin.q
        self.t = ca.SX.sym("t")
        self.qdot = ca.SX.sym("qdot", nq)
        self.p = ca.SX.sym("p", lay.size)
        p = self.p
        r_rcm = p[lay.r_rcm]
        center = p[lay.center]
        h0, h1, h2, h3, h4, k1, k2 = (p[lay.weights][i] for i in range(len(WEIGHT_KEYS)))
        alpha = p[lay.alpha]
        q_min, q_max, qd_max = p[lay.q_min], p[lay.q_max], p[lay.qd_max]

        # The path shape is fixed; its centre is a parameter.
        shape = Trajectory(trajectory.kind, np.zeros(3), trajectory.params)
        X_rel = shape.expr(self.t)
        self.X_d = center + X_rel
        self.Xd_dot = ca.jacobian(X_rel, self.t)
        self.Xd_ddot = ca.jacobian(self.Xd_dot, self.t)

        def subst(e: ca.SX) -> ca.SX:
            return ca.substitute(e, kin.r_rcm, r_rcm)

        self.tip = kin.tip
        self.p_flange = kin.p_flange
        J = kin.J
        self.J = J
        self.e_rcm = subst(kin.e_rcm[rcm_form])
        J_rcm = subst(kin.J_rcm[rcm_form])
        self.J_rcm = J_rcm
        self.n_rcm = int(self.e_rcm.shape[0])
        self.mu = kin.mu
        self.grad_logmu = kin.grad_logmu
        self.shaft_distance = subst(kin.shaft_distance)
        self.shaft_abscissa = subst(kin.shaft_abscissa)
        self.diamond = kin.diamond  # (n, 9)
        self.psi_star = kin.psi

        # Feedback (20)
        self.v_d = -k1 * (self.tip - self.X_d) + self.Xd_dot
        self.v_rcm = -k2 * self.e_rcm

        # Reduced convex QP
        In = ca.SX.eye(nq)
        self.P = h1 * In + h2 * (J.T @ J) + h3 * (J_rcm.T @ J_rcm)
        self.c = -(h0 * self.grad_logmu + h2 * (J.T @ self.v_d) + h3 * (J_rcm.T @ self.v_rcm))
        self.A = ca.vertcat(J, J_rcm)
        self.b = ca.vertcat(self.v_d, self.v_rcm)
        self.lb = ca.fmax(-qd_max, alpha * (q_min - self.q))
        self.ub = ca.fmin(qd_max, alpha * (q_max - self.q))

        # Paper form (25)
        n = 3
        nr = self.n_rcm
        K = ca.kron(ca.SX.eye(n), kin.JJt)  # (9, 9): I_n kron J J^T
        vecI = ca.vec(ca.SX.eye(n))
        w11 = self.P
        w12 = -h0 * self.diamond
        w22 = h4 * (K @ K)
        Z = ca.SX.zeros
        N = nq + n * n + n + nr + n * n
        self.N = N
        rows = [
            ca.horzcat(w11, w12, -J.T, -J_rcm.T, Z(nq, n * n)),
            ca.horzcat(w12.T, w22, Z(n * n, n), Z(n * n, nr), -K),
            ca.horzcat(J, Z(n, n * n), Z(n, n), Z(n, nr), Z(n, n * n)),
            ca.horzcat(J_rcm, Z(nr, n * n), Z(nr, n), Z(nr, nr), Z(nr, n * n)),
            ca.horzcat(Z(n * n, nq), K, Z(n * n, n), Z(n * n, nr), Z(n * n, n * n)),
        ]
        self.W = ca.vertcat(*rows)
        l11 = h2 * (J.T @ self.v_d) + h3 * (J_rcm.T @ self.v_rcm)
        l12 = h4 * (K @ vecI)
        self.l = ca.vertcat(l11, l12, self.v_d, self.v_rcm, vecI)
        self.H_paper = ca.vertcat(ca.horzcat(w11, w12), ca.horzcat(w12.T, w22))
        self.K = K

        # Exact total time derivatives by forward-mode AD.
        vecW = ca.vec(self.W)
        self.W_dot = ca.reshape(ca.jtimes(vecW, self.q, self.qdot), N, N)
        self.l_dot = ca.jtimes(self.l, self.q, self.qdot) + ca.jacobian(self.l, self.t)

        self._flat: dict[bool, ca.Function] = {}  # flat_qp_function's, by `compile`
        self._conditions: ca.Function | None = None  # conditions_function's

        # Index slices of z.
        self.z_slices = {
            "qdot": slice(0, nq),
            "psi": slice(nq, nq + 9),
            "lambda1": slice(nq + 9, nq + 12),
            "lambda2": slice(nq + 12, nq + 12 + nr),
            "lambda3": slice(nq + 12 + nr, N),
        }

    @property
    def inputs(self) -> list[ca.SX]:
        """The Function inputs ``[q, t, qdot, p]``."""
        return [self.q, self.t, self.qdot, self.p]

    def function(self, name: str, outputs: dict[str, ca.SX]) -> ca.Function:
        """A CasADi Function of ``(q, t, qdot, p)`` with the given named outputs."""
        return ca.Function(name, self.inputs, list(outputs.values()),
                           ["q", "t", "qdot", "p"], list(outputs))

    def outputs_qp(self) -> dict[str, ca.SX]:
        """Reduced QP and per-tick metrics."""
        return {
            "P": self.P, "c": self.c, "A": self.A, "b": self.b, "lb": self.lb, "ub": self.ub,
            "tip": self.tip, "X_d": self.X_d, "Xd_dot": self.Xd_dot, "Xd_ddot": self.Xd_ddot,
            "e_rcm": self.e_rcm, "mu": self.mu, "grad_logmu": self.grad_logmu,
            "shaft_distance": self.shaft_distance, "J": self.J, "J_rcm": self.J_rcm,
            "v_d": self.v_d, "v_rcm": self.v_rcm,
        }

    def flat_qp_function(self, compile: bool = True) -> ca.Function:
        """The reduced QP as one dense output ``qp`` of ``(q, t, p)`` (built once per ``compile``).

        ``qp = [vec P; c; vec A; b; lb; ub]`` (column-major); compiled with
        :func:`toolkit.core.cache.compiled` when ``compile``.
        """
        if compile not in self._flat:
            flat = ca.densify(ca.vertcat(ca.vec(self.P), self.c, ca.vec(self.A), self.b,
                                         self.lb, self.ub))
            f = ca.Function("tick_qp_flat", [self.q, self.t, self.p], [flat], ["q", "t", "p"],
                            ["qp"])
            if compile:
                f = compiled(f)
            self._flat[compile] = f
        return self._flat[compile]

    def conditions_function(self) -> ca.Function:
        """``(q, t, qdot, p) -> A, b, lb, ub, J`` for the per-state tick conditions (built once)."""
        if self._conditions is None:
            self._conditions = self.function("tick_conditions", {"A": self.A, "b": self.b,
                                                                 "lb": self.lb, "ub": self.ub,
                                                                 "J": self.J})
        return self._conditions

    def outputs_paper(self) -> dict[str, ca.SX]:
        """Paper form W z = l with its exact time derivatives."""
        return {"W": self.W, "l": self.l, "W_dot": self.W_dot, "l_dot": self.l_dot,
                "H_paper": self.H_paper, "psi_star": self.psi_star}


_SYMBOL_CACHE: dict[tuple, TickSymbols] = {}


def tick_symbols(problem: Problem, form: RcmForm | None = None) -> TickSymbols:
    """Cached :class:`TickSymbols` for a problem's robot, path shape and RCM form.

    ``form`` is for the toolkit's own fixed-form uses (the batched VPRNN and the per-state
    metrics are tangent-form by construction); a method reads ``problem.rcm_form``.
    """
    form = problem.rcm_form if form is None else RcmForm.parse(form)
    tr = problem.trajectory
    key = (problem.robot.cache_key, tr.kind, repr(sorted(tr.params.items())), form)
    if key not in _SYMBOL_CACHE:
        from toolkit.model.kinematics import Kinematics

        _SYMBOL_CACHE[key] = TickSymbols(Kinematics(problem.robot), tr, form)
    return _SYMBOL_CACHE[key]


# ---------------------------------------------------------------------------- numeric QP
class ReducedQP(NamedTuple):
    """The reduced tick QP with its joint-limit box: the one numeric QP type of rcmkit.

    ``min 1/2 x'Px + c'x  s.t.  Ax = b,  lb <= x <= ub`` in qpsolvers' notation (``c`` is
    qpsolvers' ``q``). A NamedTuple, so ``P, c, A, b, lb, ub = qp`` unpacks it.

    Attributes:
        P (n, n), c (n,), A (m_eq, n), b (m_eq,), lb (n,), ub (n,); n the robot's joints.
    """

    P: np.ndarray
    c: np.ndarray
    A: np.ndarray
    b: np.ndarray
    lb: np.ndarray
    ub: np.ndarray

    @classmethod
    def from_outputs(cls, d: dict[str, np.ndarray], n_eq: int | None = None) -> ReducedQP:
        """The QP from a tick Function's outputs (keys P, c, A, b, lb, ub); no copies.

        ``n_eq`` keeps only the first equality rows.
        """
        A, b = d["A"], d["b"]
        if n_eq is not None:
            A, b = A[:n_eq], b[:n_eq]
        return cls(d["P"], d["c"], A, b, d["lb"], d["ub"])

    def problem(self) -> qpsolvers.Problem:
        """The QP as a ``qpsolvers.Problem`` with the explicit joint-limit box (no G, h)."""
        return qpsolvers.Problem(self.P, self.c, None, None, self.A, self.b, self.lb, self.ub)

    def objective(self, x: np.ndarray) -> float:
        """Objective 1/2 x^T P x + c^T x."""
        return float(0.5 * x @ self.P @ x + self.c @ x)

    def residuals(self, x: np.ndarray, y: np.ndarray | None = None,
                  z_box: np.ndarray | None = None) -> tuple[float, float, float]:
        """(primal, dual, gap) at (x, y, z_box), qpsolvers definitions (:func:`toolkit.tickqp.residuals.residuals`)."""
        return kkt.residuals(self, x, y, z_box)

    def implied_residuals(self, x: np.ndarray, y: np.ndarray
                          ) -> tuple[float, float, float, np.ndarray]:
        """(primal, dual, gap, z_box) with the implied box duals (:func:`toolkit.tickqp.residuals.implied_residuals`)."""
        return kkt.implied_residuals(self, x, y)


@dataclass
class TickQP:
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
            raise OptionError("paper form not built; use build_tick_qp(..., paper=True)")
        return self.W, self.l

    def paper_hessian_min_eig(self) -> float:
        """Smallest eigenvalue of the paper form's (q_dot, psi) Hessian (< 0: not convex).

        Raises:
            OptionError: the paper form was not built (``paper=True``).
        """
        H = self.info.get("H_paper")
        if H is None:
            raise OptionError("paper form not built; use build_tick_qp(..., paper=True)")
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
    def load(cls, path: str | Path) -> TickQP:
        """Load a file written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as d:
            info = {k[5:]: d[k] for k in d.files if k.startswith("info_")}
            qp = ReducedQP(P=d["P"], c=d["q"], A=d["A"], b=d["b"], lb=d["lb"], ub=d["ub"])
            return cls(qp=qp, q=d["state_q"], t=float(d["state_t"]),
                       rcm_form=RcmForm(str(d["rcm_form"])),
                       W=d["W"] if "W" in d.files else None, l=d["l"] if "l" in d.files else None,
                       info=info)


class TickQPBuilder:
    """Builds numeric :class:`TickQP` objects for a problem (clear, slow path: one call each).

    Args:
        problem: the scenario (its RCM form is the form of the QP's rows).
        weights: which weight set (default ``problem.qp_params``).
        compile: let the fast path :meth:`reduced` compile its Function (``toolkit.core.cache``).
    """

    def __init__(self, problem: Problem, weights: Weights | None = None, compile: bool = True):
        self.problem = problem
        self.compile = compile
        self.sym = tick_symbols(problem)
        self.rcm_form = self.sym.rcm_form
        self.p = param_vector(problem, weights)
        self._f_qp: ca.Function | None = None
        self._f_paper: ca.Function | None = None
        self._f_flat: FastFunction | None = None  # built on first use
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
        """The reduced QP's data at (q, t) only: one call of one dense output (fast path).

        Same numbers as :meth:`build` (P, c, A, b, lb, ub), without the per-tick metrics.
        The Function is compiled (``toolkit.core.cache``, cached on disk; CasADi VM fallback)
        and called through preallocated buffers. The returned arrays are fresh copies.
        """
        if self._f_flat is None:
            self._f_flat = FastFunction(self.sym.flat_qp_function(self.compile), compile=False)
        v = self._f_flat(q, t, self.p)["qp"].copy()
        n, m = self.sym.nq, self.m_eq
        i = 0
        P = v[i:i + n * n].reshape(n, n, order="F")
        i += n * n
        c = v[i:i + n]
        i += n
        A = v[i:i + m * n].reshape(m, n, order="F")
        i += m * n
        b = v[i:i + m]
        i += m
        lb = v[i:i + n]
        ub = v[i + n:i + 2 * n]
        return ReducedQP(P, c, A, b, lb, ub)

    def build(self, q: np.ndarray, t: float, paper: bool = False,
              qdot: np.ndarray | None = None) -> TickQP:
        """The tick QP at state (q, t); with ``paper=True`` also W, l, W_dot, l_dot, H_paper."""
        q = np.asarray(q, dtype=float)
        qd = np.zeros(self.sym.nq) if qdot is None else np.asarray(qdot, dtype=float)
        out = {k: _np(v) for k, v in self.f_qp(q=q, t=t, qdot=qd, p=self.p).items()}
        red = ReducedQP(P=out.pop("P"), c=out.pop("c"), A=np.atleast_2d(out.pop("A")),
                        b=out.pop("b"), lb=out.pop("lb"), ub=out.pop("ub"))
        qp = TickQP(qp=red, q=q, t=float(t), rcm_form=self.rcm_form, info=out)
        if paper:
            po = {k: _np(v) for k, v in self.f_paper(q=q, t=t, qdot=qd, p=self.p).items()}
            qp.W = po.pop("W")
            qp.l = po.pop("l")
            qp.info.update(po)
        return qp


# ---------------------------------------------------------------------------- QP buffers
class QPBuffers:
    """The reduced QP of a tick written by one compiled call into persistent arrays.

    One CasADi Function of ``(q, t, p)`` (compiled and cached, :class:`toolkit.core.cache.
    FastFunction`) whose outputs are the reduced QP (P, c, A, b, lb, ub), a check vector
    ``[sum of every entry, min(ub - lb)]`` (so finiteness and an empty box are two scalar
    tests) and any solver-specific layouts ``extra`` (e.g. DAQP's stacked bounds, quadprog's
    constraint matrix), so a solver is called on these arrays as they are. ``qp`` is a
    :class:`ReducedQP` of views into the buffers: every call overwrites it (copy what you
    keep). Nothing is allocated per call; ``p`` is written once.

    Args:
        problem: the scenario (robot, path, RCM form).
        weights: weight set (default ``problem.qp_params``).
        extra: name -> function of the :class:`TickSymbols` giving a further SX output.
        compile: compile the Function (cached) when a C compiler exists.
    """

    def __init__(self, problem: Problem, weights: Weights | None = None,
                 extra: dict[str, Callable[[TickSymbols], ca.SX]] | None = None,
                 compile: bool = True):
        sym = tick_symbols(problem)
        self.n = problem.robot.nq
        self.m_eq = int(sym.A.shape[0])
        allv = ca.vertcat(ca.vec(sym.P), sym.c, ca.vec(sym.A), sym.b, sym.lb, sym.ub)
        outs: dict[str, ca.SX] = {"P": sym.P, "c": sym.c, "A": sym.A, "b": sym.b,
                                  "lb": sym.lb, "ub": sym.ub,
                                  "check": ca.vertcat(ca.sum1(allv), ca.mmin(sym.ub - sym.lb))}
        for k, fn in (extra or {}).items():
            outs[k] = fn(sym)
        name = f"tick_qp_buf_{sym.rcm_form}" + "".join(f"_{k}" for k in sorted(extra or {}))
        f = dense_function(name, [sym.q, sym.t, sym.p], outs, ["q", "t", "p"])
        self.fast = FastFunction(f, compile=compile)
        self.fast.inputs[2][:] = param_vector(problem, weights)
        self._q, self._t = self.fast.inputs[0], self.fast.inputs[1]
        self._eval = self.fast._eval
        o = self.fast.out
        self.out = o
        self.qp = ReducedQP(o["P"], o["c"], o["A"], o["b"], o["lb"], o["ub"])
        self.check = o["check"]

    def __call__(self, q: np.ndarray, t: float) -> ReducedQP:
        """Write the QP at (q, t) into the buffers; returns :attr:`qp` (views)."""
        self._q[:] = q
        self._t[0] = t
        self._eval()
        return self.qp

    def usable(self) -> str:
        """'' when the last call's data are finite with a non-empty box, else the reason."""
        s, gap = self.check[0], self.check[1]
        if math.isfinite(s) and gap >= 0.0:
            return ""
        d = self.qp
        if (d.lb > d.ub).any():
            return "empty joint-limit box (lb > ub)"
        bad = [k for k, v in d._asdict().items() if not np.isfinite(v).all()]
        return f"non-finite QP data ({', '.join(bad)})" if bad else ""


# ---------------------------------------------------------------------------- fused ticks
class QPTick:
    """The reduced QP and the task quantities of a tick as one fused, compiled call.

    One CasADi Function of ``(q, t, qdot, p)`` (:class:`toolkit.core.cache.FastFunction`,
    compiled and cached when a C compiler is available). Outputs: the reduced QP P, c, A, b,
    lb, ub and J, J_rcm, v_d, v_rcm, mu, grad_logmu. Used by the null-space controller and the
    projection RNN.

    Args:
        problem: the scenario (its RCM form is the form of the QP's rows).
        weights: the weight set of the QP rows.
        compile: compile the Function (cached) when a C compiler exists.
    """

    def __init__(self, problem: Problem, weights: Weights, compile: bool = True):
        self.sym = sym = tick_symbols(problem)
        self.p = param_vector(problem, weights)
        outs = {"P": sym.P, "c": sym.c, "A": sym.A, "b": sym.b, "lb": sym.lb, "ub": sym.ub,
                "J": sym.J, "J_rcm": sym.J_rcm, "v_d": sym.v_d, "v_rcm": sym.v_rcm,
                "mu": sym.mu, "grad_logmu": sym.grad_logmu}
        f = dense_function(f"qp_tick_{sym.rcm_form}", sym.inputs, outs, ["q", "t", "qdot", "p"])
        self.fast = FastFunction(f, compile=compile)
        self._zero = np.zeros(sym.nq)

    def __call__(self, q: np.ndarray, t: float) -> dict[str, np.ndarray]:
        """Evaluate at (q, t); returns views overwritten by the next call."""
        return self.fast(q, t, self._zero, self.p)


class PaperTick:
    """The paper form and the reduced QP of a tick as one fused, compiled call.

    One CasADi Function of ``(q, t, qdot, p)``. Outputs: the paper form W, l (optionally
    W_dot, l_dot) and the reduced QP P, c, A, b, lb, ub. Called through
    :class:`toolkit.core.cache.FastFunction` (compiled and cached when a C compiler is
    available; ``RCMKIT_COMPILE=0`` disables that). Returned arrays are views overwritten by
    the next call. Used by the neural networks on the paper form.

    Args:
        problem: the scenario (its RCM form is the form of W).
        weights: weight set (default ``problem.qp_params``).
        derivatives: include ``W_dot`` and ``l_dot``.
        extra: further named SX outputs of the tick symbols.
        compile: compile the Function.
    """

    def __init__(self, problem: Problem, weights: Weights | None = None,
                 derivatives: bool = False, extra: dict[str, Callable] | None = None,
                 compile: bool = True):
        self.sym = sym = tick_symbols(problem)
        self.N = sym.N
        self.n_eq = 3 + sym.n_rcm
        self.p = param_vector(problem, weights)
        outs: dict[str, ca.SX] = {"W": sym.W, "l": sym.l, "P": sym.P, "c": sym.c, "A": sym.A,
                                  "b": sym.b, "lb": sym.lb, "ub": sym.ub}
        if derivatives:
            outs["W_dot"] = sym.W_dot
            outs["l_dot"] = sym.l_dot
        for k, fn in (extra or {}).items():
            outs[k] = fn(sym)
        name = f"paper_tick_{sym.rcm_form}{'_d' if derivatives else ''}"
        f = dense_function(name, sym.inputs, outs, ["q", "t", "qdot", "p"])
        self.fast = FastFunction(f, compile=compile)
        self._zero = np.zeros(sym.nq)

    def __call__(self, q: np.ndarray, t: float,
                 qdot: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Evaluate at (q, t, qdot) (qdot only enters W_dot, l_dot)."""
        return self.fast(q, t, self._zero if qdot is None else qdot, self.p)


def build_tick_qp(problem: Problem, q: np.ndarray, t: float, paper: bool = False) -> TickQP:
    """Convenience: the tick QP of ``problem`` at (q, t)."""
    return TickQPBuilder(problem).build(q, t, paper=paper)


def _np(v: ca.DM) -> np.ndarray:
    a = np.array(v.full())
    if a.shape == (1, 1):
        return a.reshape(())
    if a.shape[1] == 1:
        return a[:, 0]
    return a
