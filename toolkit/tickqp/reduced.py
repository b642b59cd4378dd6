"""The reduced tick QP with its joint-limit box, and its KKT residuals (qpsolvers' definitions).

The QP ``min 1/2 x'Px + c'x  s.t.  Ax = b,  lb <= x <= ub`` (:class:`ReducedQP`, the one
numeric QP type of rcmkit; its data come from :mod:`toolkit.tickqp.symbols`). With equality
duals ``y`` and box duals ``z_box`` (qpsolvers signs: stationarity ``P x + c + A'y + z_box = 0``,
``z_box > 0`` at the upper bound, ``< 0`` at the lower bound), following ``qpsolvers.Solution``:

* primal residual ``max(|Ax - b|_inf, |max(x - ub, 0)|_inf, |max(lb - x, 0)|_inf)``;
* dual residual ``|P x + c + A'y + z_box|_inf``;
* duality gap ``|x'Px + c'x + b'y + ub' max(z_box, 0) + lb' min(z_box, 0)|``.

Missing duals are taken as zero.

**Implied box duals** (methods without box multipliers: neural dynamics, projection RNN):
``z = -r`` on joints at a bound whose multiplier has the right sign, else 0, with
``r = P x + c + A'y`` the stationarity residual without the box term; a joint not at a
bound (relative tolerance :data:`IMPLIED_TOL`), or at one with a wrong-sign multiplier,
gets 0, so the dual residual shows what is not satisfied.

The formulas are written once in CasADi SX (:func:`residuals_sx`, :func:`implied_box_duals_sx`):
compiled, they are the per-tick residuals of the QP families (:func:`residuals`, one
buffered call; :class:`BoundResiduals` reading a compiled evaluator's buffers) and part of
the compiled VPRNN tick. The numpy versions (:func:`residuals_np`, :func:`implied_residuals`)
are the clear path: the neural methods use them every tick (they run without a C compiler),
and tests hold them equal to the SX ones and to ``qpsolvers.Solution``'s own residuals.
"""

from __future__ import annotations

import math
from functools import cache
from typing import Any, NamedTuple

import casadi as ca
import numpy as np
import qpsolvers

from toolkit.core.cache import FastFunction, dense_function

#: Relative tolerance of "at a bound" in the implied box duals.
IMPLIED_TOL = 1e-9


# ---------------------------------------------------------------------------- the QP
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
        """(primal, dual, gap) at (x, y, z_box), qpsolvers definitions (:func:`residuals`)."""
        return residuals(self, x, y, z_box)

    def implied_residuals(self, x: np.ndarray, y: np.ndarray
                          ) -> tuple[float, float, float, np.ndarray]:
        """(primal, dual, gap, z_box) with the implied box duals (:func:`implied_residuals`)."""
        return implied_residuals(self, x, y)


# ---------------------------------------------------------------------------- CasADi SX
def residuals_sx(P: ca.SX, c: ca.SX, A: ca.SX, b: ca.SX, lb: ca.SX, ub: ca.SX, x: ca.SX,
                 y: ca.SX, z: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """(primal, dual, gap) of the module docstring as CasADi expressions."""
    Px = P @ x
    primal = ca.fmax(ca.fmax(ca.mmax(ca.fabs(A @ x - b)), ca.mmax(x - ub)),
                     ca.fmax(ca.mmax(lb - x), 0.0))
    dual = ca.mmax(ca.fabs(Px + c + A.T @ y + z))
    gap = ca.fabs(ca.dot(x, Px) + ca.dot(c, x) + ca.dot(b, y) + ca.dot(ub, ca.fmax(z, 0.0))
                  + ca.dot(lb, ca.fmin(z, 0.0)))
    return primal, dual, gap


def implied_box_duals_sx(x: ca.SX, r: ca.SX, lb: ca.SX, ub: ca.SX,
                         tol: float = IMPLIED_TOL) -> ca.SX:
    """The implied box duals (module docstring) as a CasADi expression."""
    zu = -r
    at_ub = ca.logic_and(x >= ub - tol * ca.fmax(1.0, ca.fabs(ub)), zu > 0)
    at_lb = ca.logic_and(x <= lb + tol * ca.fmax(1.0, ca.fabs(lb)), zu < 0)
    return ca.if_else(ca.logic_or(at_ub, at_lb), zu, 0.0)


def implied_residuals_sx(P: ca.SX, c: ca.SX, A: ca.SX, b: ca.SX, lb: ca.SX, ub: ca.SX,
                         x: ca.SX, y: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """(primal, dual, gap, z_box) at (x, y) with the implied box duals, as CasADi expressions."""
    z = implied_box_duals_sx(x, P @ x + c + A.T @ y, lb, ub)
    return (*residuals_sx(P, c, A, b, lb, ub, x, y, z), z)


@cache
def residuals_function(n: int, m: int) -> FastFunction:
    """:func:`residuals_sx` for n variables and m equalities as one compiled, buffered call.

    Inputs ``(P, c, A, b, lb, ub, x, y, z)`` (matrices as column-major vectors); outputs
    ``primal``, ``dual``, ``gap``. Built once per shape (the cache key is the shape).
    """
    P = ca.SX.sym("P", n, n)
    c = ca.SX.sym("c", n)
    A = ca.SX.sym("A", m, n)
    b = ca.SX.sym("b", m)
    lb = ca.SX.sym("lb", n)
    ub = ca.SX.sym("ub", n)
    x = ca.SX.sym("x", n)
    y = ca.SX.sym("y", m)
    z = ca.SX.sym("z", n)
    primal, dual, gap = residuals_sx(P, c, A, b, lb, ub, x, y, z)
    f = dense_function(f"qp_kkt_{n}_{m}", [P, c, A, b, lb, ub, x, y, z],
                       {"primal": primal, "dual": dual, "gap": gap},
                       ["P", "c", "A", "b", "lb", "ub", "x", "y", "z"])
    return FastFunction(f)


def residuals(qp: ReducedQP, x: np.ndarray, y: np.ndarray | None = None,
              z_box: np.ndarray | None = None) -> tuple[float, float, float]:
    """(primal, dual, gap) of ``qp`` at (x, y, z_box) by the compiled :func:`residuals_sx`.

    Missing duals are zero. A QP without equality rows uses :func:`residuals_np`.
    """
    P, c, A, b, lb, ub = qp
    n, m = P.shape[0], A.shape[0]
    if m == 0:
        return residuals_np(P, c, A, b, lb, ub, x, y, z_box)
    o = residuals_function(n, m)(P.ravel(order="F"), c, A.ravel(order="F"), b, lb, ub, x,
                                 0.0 if y is None else y, 0.0 if z_box is None else z_box)
    return float(o["primal"]), float(o["dual"]), float(o["gap"])


class BoundResiduals:
    """The compiled residuals reading the QP from persistent buffers (no copies of the QP).

    ``fast`` is the :class:`toolkit.core.cache.FastFunction` of a
    :class:`toolkit.tickqp.evaluator.ReducedQPEvaluator` (outputs P, c, A, b, lb, ub); this
    Function's QP inputs are bound to those output buffers, so a call copies only (x, y, z)
    in and runs :func:`residuals_sx` compiled, plus ``sum(x) + sum(y) + sum(z)`` (finite
    exactly when every entry is: NaN and inf propagate through a sum) so that one scalar
    test replaces the per-vector finiteness checks, and how far x lies outside the buffered
    box ``[lb, ub]`` (the joint-limit box of the tick, :func:`toolkit.methods.base.box_violation`'s
    formula): after a :meth:`checked` call with finite arguments it is :attr:`box_violation`,
    else None.
    """

    #: [rad/s] box violation of the x of the last :meth:`checked` call (None: not finite)
    box_violation: float | None = None

    def __init__(self, fast: FastFunction, n: int, m: int):
        P, A = ca.SX.sym("P", n, n), ca.SX.sym("A", m, n)
        c, lb, ub, x, z = (ca.SX.sym(k, n) for k in ("c", "lb", "ub", "x", "z"))
        b, y = ca.SX.sym("b", m), ca.SX.sym("y", m)
        primal, dual, gap = residuals_sx(P, c, A, b, lb, ub, x, y, z)
        f = dense_function(f"qp_kkt_bound_{n}_{m}", [P, c, A, b, lb, ub, x, y, z],
                           {"primal": primal, "dual": dual, "gap": gap,
                            "finite": ca.sum1(x) + ca.sum1(y) + ca.sum1(z),
                            "box_viol": ca.fmax(0, ca.fmax(ca.mmax(x - ub), ca.mmax(lb - x)))},
                           ["P", "c", "A", "b", "lb", "ub", "x", "y", "z"])
        self.fast = FastFunction(f)
        for i, k in enumerate(("P", "c", "A", "b", "lb", "ub")):
            self.fast.bind_input(i, fast.raw_out(k))
        self._x, self._y, self._z = self.fast.inputs[6:9]
        self._eval = self.fast._eval
        o = self.fast.out
        self._p, self._d, self._g, self._f = o["primal"], o["dual"], o["gap"], o["finite"]
        self._bv = o["box_viol"]

    def __call__(self, x: np.ndarray, y: np.ndarray | None,
                 z_box: np.ndarray | None) -> tuple[float, float, float]:
        """(primal, dual, gap) of the buffered QP at (x, y, z_box); missing duals are zero."""
        self._x[:] = x
        self._y[:] = 0.0 if y is None else y
        self._z[:] = 0.0 if z_box is None else z_box
        self._eval()
        return float(self._p), float(self._d), float(self._g)

    def checked(self, x: np.ndarray, y: np.ndarray,
                z_box: np.ndarray) -> tuple[float, float, float] | None:
        """As ``__call__`` when x, y, z_box are all finite; None when any entry is not.

        Also sets :attr:`box_violation` (None when an entry is not finite).
        """
        r = self(x, y, z_box)
        if math.isfinite(self._f):
            self.box_violation = float(self._bv)
            return r
        self.box_violation = None
        return None


# ---------------------------------------------------------------------------- numpy
def residuals_np(P: np.ndarray, c: np.ndarray, A: np.ndarray, b: np.ndarray, lb: np.ndarray,
                 ub: np.ndarray, x: np.ndarray, y: np.ndarray | None,
                 z_box: np.ndarray | None) -> tuple[float, float, float]:
    """(primal, dual, gap) of the module docstring in numpy (missing duals are zero)."""
    y = np.zeros(A.shape[0]) if y is None else y
    z = np.zeros_like(x) if z_box is None else z_box
    Px = P @ x
    with np.errstate(all="ignore"):
        primal = max(float(np.max(np.abs(A @ x - b))) if A.size else 0.0,
                     float(np.max(x - ub)), float(np.max(lb - x)), 0.0)
        dual = float(np.max(np.abs(Px + c + A.T @ y + z)))
        gap = abs(float(x @ Px + c @ x + b @ y + ub @ np.maximum(z, 0.0)
                        + lb @ np.minimum(z, 0.0)))
    return primal, dual, gap


def implied_box_duals(x: np.ndarray, r: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                      tol: float = IMPLIED_TOL) -> np.ndarray:
    """The implied box duals (module docstring); ``r = P x + c + A'y``."""
    zu = -r
    at_ub = (x >= ub - tol * np.maximum(1.0, np.abs(ub))) & (zu > 0)
    at_lb = (x <= lb + tol * np.maximum(1.0, np.abs(lb))) & (zu < 0)
    return np.where(at_ub | at_lb, zu, 0.0)


def implied_residuals(qp: Any, x: np.ndarray, y: np.ndarray
                      ) -> tuple[float, float, float, np.ndarray]:
    """(primal, dual, gap, z_box) of ``qp`` at (x, y) with the implied box duals (numpy).

    ``qp`` is a :class:`ReducedQP` (or any ``(P, c, A, b, lb, ub)`` sequence).
    """
    P, c, A, b, lb, ub = qp
    z = implied_box_duals(x, P @ x + c + A.T @ y, lb, ub)
    return (*residuals_np(P, c, A, b, lb, ub, x, y, z), z)
