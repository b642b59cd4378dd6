"""KKT residuals of the reduced tick QP, as qpsolvers / qpbenchmark define them: one place.

For ``min 1/2 x'Px + c'x  s.t.  Ax = b,  lb <= x <= ub`` with equality duals ``y`` and box
duals ``z_box`` (qpsolvers signs: stationarity ``P x + c + A'y + z_box = 0``, ``z_box > 0``
at the upper bound, ``< 0`` at the lower bound), following ``qpsolvers.Solution``:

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
buffered call) and part of the compiled VPRNN tick. The numpy versions
(:func:`residuals_np`, :func:`implied_residuals`) are the clear path: the neural methods use
them every tick (they run without a C compiler), and tests hold them equal to the SX ones
and to ``qpsolvers.Solution``'s own residuals.
"""

from __future__ import annotations

from functools import cache
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

if TYPE_CHECKING:
    from toolkit.fastpath import FastFunction
    from toolkit.qp import ReducedQP

#: Relative tolerance of "at a bound" in the implied box duals.
IMPLIED_TOL = 1e-9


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
    from toolkit.fastpath import FastFunction, dense_function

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

    ``qp`` is a :class:`toolkit.qp.ReducedQP` (or any ``(P, c, A, b, lb, ub)`` sequence).
    """
    P, c, A, b, lb, ub = qp
    z = implied_box_duals(x, P @ x + c + A.T @ y, lb, ub)
    return (*residuals_np(P, c, A, b, lb, ub, x, y, z), z)
