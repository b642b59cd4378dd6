"""Feasibility of a tick's tasks within the joint-limit box, and the relaxed fallback.

A tick is *feasible* when some joint velocity satisfies both equality tasks (tracking and
RCM, ``A x = b``) inside the box ``lb <= x <= ub``. When it is not (velocity limits too
tight for the path, a position limit reached), rcmkit's documented fallback is the
**least-squares relaxation of the equality tasks within the box**::

    x_relax = argmin_{lb <= x <= ub} |A x - b|^2 + eps |x|^2

solved as the box-constrained QP ``1/2 x'(A'A + eps I)x - (A'b)'x`` by DAQP through
qpsolvers (~70 us), with ``scipy.optimize.lsq_linear`` (bounded-variable least squares) as
the fallback when DAQP is missing or fails; the tiny ``eps`` picks the smallest such
velocity when the tasks leave directions free. It is the closest the arm
can come to the commanded task velocities without leaving its limits.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import lsq_linear

#: |A x - b|_inf above this [m/s] (after the relaxation) means the tick is infeasible.
FEASIBILITY_TOL = 1e-7
#: Regularisation of the relaxation (selects the minimum-norm velocity among the minimisers).
RELAX_EPS = 1e-10


def relaxed_velocity(A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                     eps: float = RELAX_EPS) -> tuple[np.ndarray, float]:
    """The least-squares relaxation of ``A x = b`` within ``lb <= x <= ub``.

    An empty box (some lb > ub, e.g. q already beyond a position limit) is first repaired
    to the nearest non-empty box ``[min(lb, ub), max(lb, ub)]``.

    Returns:
        ``(x, residual)``: the velocity (7,) and ``|A x - b|_inf`` at it.
    """
    lo = np.minimum(lb, ub)
    hi = np.maximum(lb, ub)
    n = A.shape[1]
    try:
        import qpsolvers

        x = qpsolvers.solve_qp(A.T @ A + eps * np.eye(n), -(A.T @ b), lb=lo, ub=hi, solver="daqp")
    except Exception:  # noqa: BLE001 - any backend fault falls back to BVLS below
        x = None
    if x is not None and np.all(np.isfinite(x)):
        x = np.clip(x, lo, hi)
        return x, float(np.max(np.abs(A @ x - b))) if A.size else 0.0
    M = np.vstack([A, np.sqrt(eps) * np.eye(n)])
    r = np.concatenate([b, np.zeros(n)])
    same = hi - lo <= 0.0
    if np.any(same):  # lsq_linear needs lb < ub: a pinned joint is fixed at its bound
        hi = np.where(same, lo + 1e-15 * (1 + np.abs(lo)), hi)
    res = lsq_linear(M, r, bounds=(lo, hi), method="bvls", tol=1e-14, lsq_solver="exact")
    x = np.clip(res.x, lo, hi)
    return x, float(np.max(np.abs(A @ x - b))) if A.size else 0.0


def is_feasible(A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                x: np.ndarray | None = None, tol: float = FEASIBILITY_TOL) -> bool:
    """Whether some x in the box satisfies A x = b to ``tol`` [m/s].

    A candidate ``x`` (e.g. the method's own command) that already satisfies both is a
    certificate and skips the least-squares solve.
    """
    if np.any(lb > ub + 1e-12):
        return False
    if x is not None and np.all(x >= lb - 1e-12) and np.all(x <= ub + 1e-12):
        if float(np.max(np.abs(A @ x - b))) <= tol:
            return True
    return relaxed_velocity(A, b, lb, ub)[1] <= tol


#: Weight of the previous command in the anchored relaxation (:func:`proximal_relaxation`).
RELAX_PROX = 1e-4


def proximal_relaxation(A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                        prev: np.ndarray | None, mu: float = RELAX_PROX) -> np.ndarray | None:
    """The least-squares relaxation of ``A x = b`` in the box, anchored at the last command.

    ``argmin_{lb <= x <= ub} |A x - b|^2 + mu |x - x_prev|^2`` (DAQP). The plain relaxation
    (``mu`` -> 0) leaves directions the tasks barely see to the solver's tolerance and to
    the sign of a small residual: on an infeasible stretch a joint that moves the tasks by a
    millimetre per radian (a tool roll) is driven to ``+qd_max``, then ``-qd_max``, tick after
    tick. The proximal term makes the command continuous in time: a direction the optimum
    keeps is approached tick by tick (the fixed point is the relaxation itself), one whose
    sign flips every tick is filtered out. None when the solve fails.

    A kept direction can still be a full-speed one: the tangent RCM rows see a roll about
    the shaft through the rotation of their axes (``|E_rcm|`` per radian, a change of the
    error's coordinates, not of its size), and where the tasks are far out of reach the
    relaxation uses that roll up to ``qd_max``, smoothly (its sign follows the infeasible
    stretch, not the tick).
    """
    n = A.shape[1]
    x0 = prev if prev is not None and prev.shape == (n,) and np.all(np.isfinite(prev)) \
        else np.zeros(n)
    lo, hi = np.minimum(lb, ub), np.maximum(lb, ub)
    try:
        import qpsolvers

        x = qpsolvers.solve_qp(A.T @ A + mu * np.eye(n), -(A.T @ b + mu * x0), lb=lo, ub=hi,
                               solver="daqp")
    except Exception:  # noqa: BLE001 - the caller keeps its own command instead
        return None
    if x is None or not np.all(np.isfinite(x)):
        return None
    return np.clip(x, lo, hi)
