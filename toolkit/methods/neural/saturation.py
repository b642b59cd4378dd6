"""Saturation in the null space: ``vprnn-bounded``'s correction of a q_dot outside the box.

Flacco, De Luca & Khatib (2012), "Motion control of redundant robots under joint
constraints: saturation in the null space" (ICRA), for the reduced QP of DESIGN §2.4
``min 1/2 x'P x + c'x  s.t.  A x = b,  lb <= x <= ub``: the most violating joint is clamped
to its bound and the equality tasks with the QP objective are re-solved exactly over the
free joints (the KKT system restricted to them, ``lstsq``), repeated until x is inside the
box or ``max_clamps`` joints are clamped. Clamps are never released.

**Infeasible ticks.** When no x in the box meets ``A x = b`` (the least-squares relaxation
of :func:`toolkit.tickqp.feasibility.relaxed_velocity` leaves a residual above
``FEASIBILITY_TOL``), the clamp sequence ends with unsatisfiable tasks, and its last exact
re-solves go through a nearly singular KKT matrix: a joint the tasks barely see (a tool
rolling about its own shaft, which the tangent RCM rows see only through the rotation of
their axes, by ``|E_rcm|`` per radian) is asked for a huge velocity of either sign and
clamped at ``+qd_max`` or ``-qd_max`` by the sign of a rounding-level term, tick after tick.
There the command is instead the least-squares relaxation anchored at the previous command
(:func:`toolkit.tickqp.feasibility.proximal_relaxation`, the QP families' fallback), which
is continuous in time; ``vprnn-bounded`` then reports its task residual as the primal
residual and no dual residual or gap (no multipliers belong to it).
"""

from __future__ import annotations

import numpy as np

#: [m/s] The clamped system's equality residual above which its tasks count as unmet.
EQ_TOL = 1e-8


def saturate_in_null_space(P: np.ndarray, c: np.ndarray, A: np.ndarray, b: np.ndarray,
                           lb: np.ndarray, ub: np.ndarray, x: np.ndarray, y: np.ndarray,
                           max_clamps: int, prev: np.ndarray | None,
                           tol: float = 1e-12) -> tuple[np.ndarray, np.ndarray, int, float, bool]:
    """The corrected command of a q_dot ``x`` (with equality duals ``y``) outside the box.

    Args:
        P: the reduced QP's Hessian.
        c: its linear cost (``vprnn-bounded`` passes the network's current ``c_eff``).
        A: the equality tasks' matrix.
        b: their right-hand side (``vprnn-bounded``: ``b_eff``).
        lb: the box's lower bound.
        ub: its upper bound.
        x: the unbounded point.
        y: its equality multipliers.
        max_clamps: most joints clamped.
        prev: the previous command (the anchor of the relaxation on an infeasible tick).
        tol: a bound violation above this is corrected.

    Returns:
        ``(x, y, n_clamped, eq_residual, relaxed)``: the command inside the box, the equality
        multipliers of the last re-solve, how many joints were clamped, ``|A x - b|_inf``, and
        whether the tick was infeasible and the anchored relaxation was commanded.
    """
    n, m_eq = x.size, A.shape[0]
    clamped = np.zeros(n, dtype=bool)
    xc, y = x.copy(), y.copy()
    for _ in range(max_clamps):
        viol = np.maximum(xc - ub, lb - xc)
        viol[clamped] = -np.inf
        j = int(np.argmax(viol))
        if viol[j] <= tol:
            break
        clamped[j] = True
        xc[j] = ub[j] if xc[j] > ub[j] else lb[j]
        free = ~clamped
        nf = int(free.sum())
        if nf == 0:
            break
        Af = A[:, free]
        rhs_b = b - A[:, clamped] @ xc[clamped]
        rhs_c = -(c[free] + P[np.ix_(free, clamped)] @ xc[clamped])
        K = np.block([[P[np.ix_(free, free)], Af.T], [Af, np.zeros((m_eq, m_eq))]])
        sol_f = np.linalg.lstsq(K, np.concatenate([rhs_c, rhs_b]), rcond=None)[0]
        xc[free] = sol_f[:nf]
        y = sol_f[nf:]
    xc = np.minimum(np.maximum(xc, lb), ub)
    eq_res = float(np.max(np.abs(A @ xc - b)))
    relaxed = False
    if eq_res > EQ_TOL:
        from toolkit.tickqp.feasibility import (
            FEASIBILITY_TOL,
            proximal_relaxation,
            relaxed_velocity,
        )

        if relaxed_velocity(A, b, lb, ub)[1] > FEASIBILITY_TOL:
            xr = proximal_relaxation(A, b, lb, ub, prev)
            if xr is not None:
                xc, relaxed = xr, True
                eq_res = float(np.max(np.abs(A @ xc - b)))
    return xc, y, int(clamped.sum()), eq_res, relaxed
