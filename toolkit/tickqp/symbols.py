"""The symbols of the tick QP (22): one CasADi SX graph per robot, path shape and RCM form.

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

Every expression is a function of ``(q, t, qdot, p)`` where ``p`` is the parameter vector of
:func:`param_vector` (trocar, path centre, weights, alpha, limits), so one compiled Function
serves every problem with the same robot, path shape and RCM form. ``qdot`` is only used by
the total time derivatives ``W_dot = dW/dq qdot`` and ``l_dot = dl/dq qdot + dl/dt``
(forward-mode AD; l_dot needs the path's acceleration).
"""

from __future__ import annotations

from typing import NamedTuple

import casadi as ca
import numpy as np

from toolkit.core.exceptions import OptionError
from toolkit.core.params import T3_OBJECTIVES, WEIGHT_KEYS, RcmForm, Weights
from toolkit.model.kinematics import Kinematics
from toolkit.model.trajectories import Trajectory
from toolkit.problem import PAPER_FORM_MIN_JOINTS, Problem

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

#: The paper form's attributes of :class:`TickQPSymbols` (absent with ``t3 = "mu_rcm"``).
PAPER_FORM_ATTRS = frozenset({"W", "l", "W_dot", "l_dot", "H_paper", "K", "diamond", "psi_star"})
#: Why the paper form refuses ``t3 = "mu_rcm"`` (one line, as every option error).
PAPER_FORM_T3_REFUSAL = ("t3 = 'mu_rcm' is not available on the paper form W z = l (its T3 rows are "
                         "mu's <> construction); use t3 = 'mu', or a method on the reduced QP")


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


class TickQPSymbols:
    """Symbolic tick quantities for one robot, path shape and RCM form (CasADi SX).

    Attributes are SX expressions of ``q`` (n,), ``t`` (), ``qdot`` (n,), ``p`` (14 + 3n,),
    n the robot's joints (``nq``): ``X_d, Xd_dot, Xd_ddot`` (3,), ``v_d`` (3,), ``v_rcm``
    (n_rcm,), ``P`` (n, n), ``c`` (n,), ``A`` (3 + n_rcm, n), ``b`` (3 + n_rcm,), ``lb, ub``
    (n,), ``W`` (N, N), ``l`` (N,), ``W_dot`` (N, N), ``l_dot`` (N,), ``H_paper`` (n + 9,
    n + 9) the (q_dot, psi) Hessian of (21), with N = n + 9 + 3 + n_rcm + 9.

    ``t3`` selects what T3 maximises (:data:`toolkit.core.params.T3_OBJECTIVES`): ``mu`` (the
    paper's) or ``mu_rcm`` (:attr:`toolkit.model.kinematics.Kinematics.mu_rcm`, the
    manipulability left under the RCM constraint); ``mu_t3`` is that value and
    ``grad_logmu_t3`` its log-gradient, the one in ``c``. The paper form builds T3 from mu's
    ``<>`` construction (``W``'s block ``-h0 J <> h``, psi = vec((J J^T)^-1)), so with
    ``t3 = "mu_rcm"`` it is not built and reading any of its attributes raises.

    Raises:
        OptionError: the paper RCM form on an arm of fewer than 7 joints (:func:`check_rcm_form`);
            a paper-form attribute read with ``t3 = "mu_rcm"``.
    """

    def __init__(self, kin: Kinematics, trajectory: Trajectory,
                 rcm_form: RcmForm = RcmForm.TANGENT, t3: str = "mu"):
        rcm_form = RcmForm.parse(rcm_form)
        nq = kin.nq
        check_rcm_form(nq, rcm_form)
        if t3 not in T3_OBJECTIVES:
            raise OptionError(f"unknown T3 objective '{t3}'; allowed: {', '.join(T3_OBJECTIVES)}")
        self.kin = kin
        self.rcm_form = rcm_form
        self.t3 = t3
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
        if t3 == "mu":
            self.mu_t3, self.grad_logmu_t3 = self.mu, self.grad_logmu
        else:
            self.mu_rcm = subst(kin.mu_rcm)
            self.grad_logmu_rcm = subst(kin.grad_logmu_rcm)
            self.mu_t3, self.grad_logmu_t3 = self.mu_rcm, self.grad_logmu_rcm

        # Feedback (20)
        self.v_d = -k1 * (self.tip - self.X_d) + self.Xd_dot
        self.v_rcm = -k2 * self.e_rcm

        # Reduced convex QP
        In = ca.SX.eye(nq)
        self.P = h1 * In + h2 * (J.T @ J) + h3 * (J_rcm.T @ J_rcm)
        self.c = -(h0 * self.grad_logmu_t3 + h2 * (J.T @ self.v_d) + h3 * (J_rcm.T @ self.v_rcm))
        self.A = ca.vertcat(J, J_rcm)
        self.b = ca.vertcat(self.v_d, self.v_rcm)
        self.lb = ca.fmax(-qd_max, alpha * (q_min - self.q))
        self.ub = ca.fmin(qd_max, alpha * (q_max - self.q))

        n = 3
        nr = self.n_rcm
        N = nq + n * n + n + nr + n * n
        self.N = N
        self._conditions: ca.Function | None = None  # conditions_function's
        # Index slices of z.
        self.z_slices = {
            "qdot": slice(0, nq),
            "psi": slice(nq, nq + 9),
            "lambda1": slice(nq + 9, nq + 12),
            "lambda2": slice(nq + 12, nq + 12 + nr),
            "lambda3": slice(nq + 12 + nr, N),
        }
        if t3 != "mu":
            return

        # Paper form (25)
        self.diamond = kin.diamond  # (n, 9)
        self.psi_star = kin.psi
        K = ca.kron(ca.SX.eye(n), kin.JJt)  # (9, 9): I_n kron J J^T
        vecI = ca.vec(ca.SX.eye(n))
        w11 = self.P
        w12 = -h0 * self.diamond
        w22 = h4 * (K @ K)
        Z = ca.SX.zeros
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

    def __getattr__(self, name: str) -> ca.SX:
        # Only reached when the attribute is missing: the paper form under t3 = "mu_rcm".
        if name in PAPER_FORM_ATTRS:
            raise OptionError(PAPER_FORM_T3_REFUSAL)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def inputs(self) -> list[ca.SX]:
        """The Function inputs ``[q, t, qdot, p]``."""
        return [self.q, self.t, self.qdot, self.p]

    def function(self, name: str, outputs: dict[str, ca.SX]) -> ca.Function:
        """A CasADi Function of ``(q, t, qdot, p)`` with the given named outputs."""
        return ca.Function(name, self.inputs, list(outputs.values()),
                           ["q", "t", "qdot", "p"], list(outputs))

    def outputs_qp(self) -> dict[str, ca.SX]:
        """Reduced QP and per-tick metrics (with ``t3 = "mu_rcm"`` also mu_rcm and its gradient)."""
        extra = ({} if self.t3 == "mu" else
                 {"mu_rcm": self.mu_rcm, "grad_logmu_rcm": self.grad_logmu_rcm})
        return {
            "P": self.P, "c": self.c, "A": self.A, "b": self.b, "lb": self.lb, "ub": self.ub,
            "tip": self.tip, "X_d": self.X_d, "Xd_dot": self.Xd_dot, "Xd_ddot": self.Xd_ddot,
            "e_rcm": self.e_rcm, "mu": self.mu, "grad_logmu": self.grad_logmu,
            "shaft_distance": self.shaft_distance, "J": self.J, "J_rcm": self.J_rcm,
            "v_d": self.v_d, "v_rcm": self.v_rcm, **extra,
        }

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


_SYMBOL_CACHE: dict[tuple, TickQPSymbols] = {}


def tick_qp_symbols(problem: Problem, form: RcmForm | None = None,
                    t3: str | None = None) -> TickQPSymbols:
    """Cached :class:`TickQPSymbols` for a problem's robot, path shape, RCM form and T3 objective.

    ``form`` is for the toolkit's own fixed-form uses (the batched VPRNN and the per-state
    metrics are tangent-form by construction); a method reads ``problem.rcm_form``. ``t3``
    defaults to ``problem.qp_params.t3`` (a method on another weight set passes that set's).
    """
    form = problem.rcm_form if form is None else RcmForm.parse(form)
    t3 = problem.qp_params.t3 if t3 is None else t3
    tr = problem.trajectory
    key = (problem.robot.cache_key, tr.kind, repr(sorted(tr.params.items())), form, t3)
    if key not in _SYMBOL_CACHE:
        _SYMBOL_CACHE[key] = TickQPSymbols(Kinematics(problem.robot), tr, form, t3)
    return _SYMBOL_CACHE[key]
