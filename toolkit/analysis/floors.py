"""Error floors: how small a closed loop's tracking and RCM errors can be at its tick rate.

An *error floor* is the steady error a discrete-time loop cannot go below, whatever the
method: a kinematic loop holds q_dot over a tick of length dt (zero-order hold) while the
target and the Jacobians move, and the task feedback (20) with gain k turns the in-tick
drift into a steady error. Two yardsticks:

* :func:`discretisation_error_floor`, from the path alone: ``1/2 dt max|X_dd| / k1``;
* :func:`zoh_error_floors`, along a motion, one per equality task, from the exact in-tick
  accelerations (forward-mode AD), and :func:`reference_error_floors` along the trajectory
  optimum: the same yardstick for every method on a problem.

(Not to be confused with the *timing floors* of ``rcmkit bench``: the repeated-call time of
a solver, an unrelated quantity.)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from toolkit.core.exceptions import NLPError
from toolkit.core.params import RcmForm
from toolkit.problem import Problem


def discretisation_error_floor(problem: Problem) -> float:
    """The closed loop's discretisation error floor ``1/2 dt max|X_dd| / k1`` [m].

    A kinematic loop that holds q_dot over a tick of length dt (zero-order hold) while the
    target accelerates by X_dd lags the target by about ``1/2 dt |X_dd|`` per tick; the
    feedback (20) with gain k1 turns that into a steady error ``1/2 dt |X_dd| / k1``. It is
    the yardstick of :func:`toolkit.analysis.gaps.gap_feasibility` for both equality tasks
    (Table I: k2 = k1).
    """
    acc = float(problem.trajectory.max_acceleration(problem.duration))
    return 0.5 * problem.dt * acc / float(problem.qp_params.k1)


@dataclass(frozen=True)
class ZohErrorFloors:
    """The zero-order-hold error floors of the two equality tasks [m] (:func:`zoh_error_floors`)."""

    tracking: float
    rcm: float


def zoh_error_floors(problem: Problem, t: np.ndarray, q: np.ndarray, qdot: np.ndarray,
                     after: float = 1.0) -> ZohErrorFloors:
    """The closed loop's discretisation error floors of tracking and RCM along a motion [m].

    **Derivation.** A kinematic loop holds q_dot = u over a tick of length dt; the feedback
    (20) makes ``J u = dX_d/dt - k1 e``. Over the tick the tip moves with acceleration
    ``a_tip = d/dt (J u) = (dJ/dq u) u`` while the target accelerates by ``X_dd``, so
    ``e_{k+1} = (1 - k1 dt) e_k + 1/2 dt^2 (a_tip - X_dd) + O(dt^3)``: the steady error is
    ``1/2 dt |a_tip - X_dd| / k1``. The RCM error's target is 0 and its in-tick
    acceleration ``a_rcm = (dJ_rcm/dq u) u``, so its error floor is ``1/2 dt |a_rcm| / k2``.
    ``a_tip - X_dd = -J q_ddot`` on a motion that follows the path: the error floor comes from
    the joints' acceleration, not from the path's alone, and it can be several times
    :func:`discretisation_error_floor`'s ``1/2 dt |X_dd| / k1`` (an exact method's
    tracking error on ``circle`` is about 3.6 times the latter).
    Both accelerations are exact (forward-mode AD of the tangent-form tip and RCM error).

    Args:
        problem: the scenario (dt, k1, k2, path, trocar).
        t: (M,) times [s].
        q: (M, n) joint angles [rad].
        qdot: (M, n) joint velocities [rad/s] held at those states.
        after: only times >= ``after`` [s] count (the start transient is excluded), as for
            the errors the floors are compared with.

    Returns:
        the largest error floor of each task over those times.

    Raises:
        NLPError: no time at or after ``after``.
    """
    from toolkit.core.cache import map_eval
    from toolkit.tickqp import param_vector, tick_qp_symbols

    t = np.asarray(t, dtype=float).ravel()
    keep = t >= after - 1e-12
    if not keep.any():
        raise NLPError(f"no state at or after t = {after:g} s for the discretisation error floors")
    S = tick_qp_symbols(problem, RcmForm.TANGENT)
    u = S.qdot
    a_tip = ca.jtimes(ca.jtimes(S.tip, S.q, u), S.q, u)
    X_dd = ca.jacobian(S.Xd_dot, S.t)
    a_rcm = ca.jtimes(ca.jtimes(S.e_rcm, S.q, u), S.q, u)
    f = ca.Function("zoh_accelerations", [S.q, S.t, u, S.p],
                    [ca.norm_2(a_tip - X_dd), ca.norm_2(a_rcm)])
    M = int(keep.sum())
    pv = np.tile(param_vector(problem), (M, 1))
    a, b = map_eval(f, [np.asarray(q, dtype=float)[keep].T, t[keep][None, :],
                        np.asarray(qdot, dtype=float)[keep].T, pv.T])
    w = problem.qp_params
    half = 0.5 * float(problem.dt)
    return ZohErrorFloors(tracking=half * float(np.max(a)) / float(w.k1),
                          rcm=half * float(np.max(b)) / float(w.k2 if w.k2 is not None else w.k1))


def reference_error_floors(problem: Problem, ref: Mapping[str, Any],
                           after: float = 1.0) -> ZohErrorFloors:
    """:func:`zoh_error_floors` along the trajectory optimum: the same yardstick for every method.

    The reference's q is piecewise linear on its grid (its velocity bound is written on
    ``(q_{k+1} - q_k) / dt_g``): each interval's velocity is held at the interval's midpoint
    state. A method's own motion gives an error floor within a few tens of per cent of this one
    (it follows the same path); a yardstick computed from a method's own motion would
    grow with a diverging run and excuse it.
    """
    t = np.asarray(ref["t"], dtype=float)
    q = np.asarray(ref["q"], dtype=float)
    if len(t) < 2:
        raise NLPError("the reference needs at least two grid points for the error floors")
    u = np.diff(q, axis=0) / np.diff(t)[:, None]
    return zoh_error_floors(problem, 0.5 * (t[1:] + t[:-1]), 0.5 * (q[1:] + q[:-1]), u, after)

