"""Task-priority (null-space) controller: tracking, then RCM, then manipulability.

The classical two-task priority law (Nakamura; Siciliano & Slotine) with the feedback (20)::

    q_dot = J1# v1 + N1 (J2 N1)# (v2 - J2 J1# v1) + N12 k0 grad mu

* task 1 tracking: ``J1 = J_T`` (3, 7), ``v1 = v_d = -k1 (f1(q) - X_d) + dX_d/dt``;
* task 2 RCM: ``J2 = J_rcm`` (tangent form by default, (2, 7)), ``v2 = v_rcm = -k2 E_rcm``;
* ``N1 = I - J1+ J1`` and ``N12 = N1 - (J2 N1)+ (J2 N1)``, the projectors onto null(J1) and
  null(J1) ∩ null(J2) (exact Moore-Penrose pseudo-inverses);
* ``grad mu = max(mu, MU_EPS) grad log mu`` (exact AD of the regularised log mu of
  :mod:`toolkit.model.kinematics`), gain ``k0`` (default 1.0; the paper gives none).

**Manipulability term at singularities.** ``mu grad log mu`` is ``grad mu`` times
``mu^2 / (mu^2 + MU_EPS^2)``: it vanishes quadratically as mu -> 0, so from a (numerically)
exact singularity (mu ~ 1e-8) the term that should push the arm out is ~1e-4 of its size
elsewhere. The factor ``max(mu, mu_floor)`` with ``mu_floor = MU_EPS`` (1e-6) makes the term
``MU_EPS mu grad mu / (mu^2 + MU_EPS^2)`` below the floor: linear in mu (the arm leaves
exponentially, at a rate ~ |grad mu|^2 / MU_EPS), never larger than ``|grad mu| / 2``, and
continuous at mu = MU_EPS. For mu >= MU_EPS it is the previous term bit for bit (every
shipped problem: mu >= 0.02). With the damped projectors below, the arm leaves the exact
singularity of near_singular with q4 = q6 = 0 in 0.019 s (mu > 1e-3; before: mu 1e-8 ->
7e-6 in 0.3 s), with tracking / RCM errors of 0.85 / 0.62 mm in the first 0.3 s.

**Damping near singularities:** the inverses ``J1#`` and ``(J2 N1)#`` are damped least-squares
inverses ``J^T (J J^T + rho^2 I)^-1`` with the variable damping of Maciejewski & Klein:
``rho^2 = (1 - (s_min / eps)^2) rho_max^2`` when the smallest singular value s_min < eps,
else 0 (defaults eps = 0.02, rho_max = 0.05). Away from singularities the law is the exact
task-priority solution (both tasks held exactly when compatible).

**Damped projectors at a singularity.** With exact projectors the manipulability term can
never leave a singularity of J1: the direction that leaves it (the right singular vector
v of J1's smallest singular value s) is excluded from null(J1) as soon as s > 0, and it is
the damped task 1 that should move along it, by ``s / (s^2 + rho^2) -> 0``. So when s is
below ``projector_eps`` (default 0.01, below ``damping_eps``; every shipped problem stays
above it: smallest 0.0136 on near_singular) the projector uses the damped inverse,
``N1 = I - J1#_p J1`` with ``rho_p^2 = (1 - (s / projector_eps)^2) rho_max^2``, which keeps
v in the projector's range in proportion to ``rho_p^2 / (s^2 + rho_p^2)`` and equals the exact
projector at ``s = projector_eps`` (continuous). While N1 is damped, ``N12`` uses the same
law on ``J2 N1`` (damped below ``projector_eps``); otherwise both are exact, whatever the
conditioning of ``J2 N1`` (near_singular has it below 0.01 with J1 regular: unchanged).
(Keeping N12 exact with a damped N1 was tried: the escape took 0.095 s instead of 0.02 s
and left 1.5 cm tracking and 1.3 cm RCM errors after 1 s instead of 2.2 / 3.1 mm.) Near the
singularity the manipulability term then also disturbs the tasks (by ``s`` times itself):
these ticks are ``inaccurate``.

**Limits: uniform scaling.** If q_dot leaves the joint-limit box Omega
``max(-qd_max, alpha (q_min - q)) <= q_dot <= min(qd_max, alpha (q_max - q))``, the whole
vector is scaled by the largest ``s in (0, 1]`` that brings it inside, which keeps its
direction (the tasks are then executed more slowly, not distorted). If 0 is itself outside
the box (q already beyond a position limit) scaling cannot help and q_dot is clipped; the
extras say so. Weights k1, k2 come from ``problem.qp_params``.

**Status.** ``ok`` when the command meets both tasks, ``max(|J1 x - v1|, |J2 x - v2|) <=``
:data:`toolkit.methods.base.TASK_TOL` (1e-7 m/s); ``inaccurate`` when it does not: the box
scaling slowed the tasks down (an infeasible tick: the tracking then lags, by centimetres on
``infeasible_limits``), the damping near a singularity or incompatible tasks left a residual.
A clipped command (0 outside the box) is flagged by :meth:`Method.step` like any other.

No KKT residuals: this law does not solve the tick QP (has_kkt = False).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from toolkit.core.exceptions import OptionError
from toolkit.methods.base import TASK_TOL, Method, Status, TickSolution, check_options
from toolkit.model.kinematics import MU_EPS
from toolkit.problem import Problem
from toolkit.tickqp import ReducedQPEvaluator

_DEFAULTS = {"k0": 1.0, "damping_eps": 0.02, "damping_max": 0.05, "projector_eps": 0.01,
             "limits": "scale", "compile": True}


def damped_pinv(J: np.ndarray, eps: float, rho_max: float,
                rtol: float = 1e-10) -> tuple[np.ndarray, float, float]:
    """Damped least-squares inverse with variable damping; returns (J#, s_min, rho^2).

    Singular values below ``rtol * s_max`` are a structural rank deficiency (e.g. the paper
    RCM form's rank-2 Jacobian, or J2 N1 when task 2 has fewer independent rows than
    components) and are dropped, as the Moore-Penrose inverse does; the damping acts on the
    smallest remaining singular value s_min.
    """
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    keep = s > rtol * (s[0] if s.size else 0.0)
    smin = float(s[keep][-1]) if keep.any() else 0.0
    rho2 = (1.0 - (smin / eps) ** 2) * rho_max**2 if smin < eps else 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(keep, s / (s**2 + rho2), 0.0)
    return (Vt.T * inv) @ U.T, smin, rho2


def scale_into_box(x: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, float, bool]:
    """Scale x uniformly into [lb, ub]; returns (x', scale, clipped)."""
    if np.all(x <= ub) and np.all(x >= lb):
        return x, 1.0, False
    if np.any(lb > 0) or np.any(ub < 0):  # 0 outside the box: scaling cannot reach it
        return np.minimum(np.maximum(x, lb), ub), float("nan"), True
    s = 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        up = x > ub
        if np.any(up):
            s = min(s, float(np.min(ub[up] / x[up])))
        dn = x < lb
        if np.any(dn):
            s = min(s, float(np.min(lb[dn] / x[dn])))
    s = max(s, 0.0)
    return np.minimum(np.maximum(s * x, lb), ub), s, False


class NullSpace(Method):
    """Task-priority controller (see the module docstring).

    Options: ``k0`` manipulability gain (1.0), ``damping_eps``
    (0.02), ``damping_max`` (0.05), ``projector_eps`` (0.01: projectors damped below it),
    ``limits`` (``scale`` or ``none``), ``compile``.
    Extras: ``scale``, ``clipped``, ``s_min_1``, ``s_min_2`` (smallest singular values of J1
    and J2 N1), ``task1_residual``, ``task2_residual``.
    """

    dry_tick = True  # prepare() runs one tick before t = 0 (compiled code built or loaded)

    name = "nullspace"
    has_kkt = False

    def __init__(self, problem: Problem, **options: Any):
        opts = check_options(self.name, options, _DEFAULTS)
        super().__init__(problem, **options)
        if opts["limits"] not in ("scale", "none"):
            raise OptionError("limits must be 'scale' or 'none'")
        self.opts = opts
        self.rcm_form = problem.rcm_form
        self.tick = ReducedQPEvaluator(problem, problem.qp_params, task=True,
                                       compile=opts["compile"])

    @staticmethod
    def _proj_inv(J: np.ndarray, smin: float, peps: float, rmax: float) -> np.ndarray:
        """The inverse of a null-space projector ``I - J# J``: exact above ``peps``, damped below."""
        if smin < peps:
            return damped_pinv(J, peps, rmax)[0]
        return np.linalg.pinv(J)

    def _step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        t0 = time.perf_counter()
        d = self.tick(q, t)
        J1, J2, v1, v2 = d["J"], d["J_rcm"], d["v_d"], d["v_rcm"]
        # max(mu, MU_EPS): the manipulability term does not vanish at a singularity (module doc);
        # mu is the T3 objective of problem.qp_params.t3 (mu itself, or mu_rcm)
        grad_mu = max(float(d["mu_t3"]), MU_EPS) * d["grad_logmu_t3"]
        lb, ub = d["lb"], d["ub"]
        t1 = time.perf_counter()
        eps, rmax = float(self.opts["damping_eps"]), float(self.opts["damping_max"])
        In = np.eye(self.nq)
        peps = float(self.opts["projector_eps"])
        J1d, s1, _ = damped_pinv(J1, eps, rmax)
        near = s1 < peps  # J1 near a singularity: damped projectors (module doc)
        N1 = In - (damped_pinv(J1, peps, rmax)[0] if near else np.linalg.pinv(J1)) @ J1
        J2N1 = J2 @ N1
        J2d, s2, _ = damped_pinv(J2N1, eps, rmax)
        N12 = N1 - (self._proj_inv(J2N1, s2, peps, rmax) if near
                    else np.linalg.pinv(J2N1)) @ J2N1
        x1 = J1d @ v1
        x = x1 + N1 @ (J2d @ (v2 - J2 @ x1)) + N12 @ (float(self.opts["k0"]) * grad_mu)
        scale, clipped = 1.0, False
        if self.opts["limits"] == "scale":
            x, scale, clipped = scale_into_box(x, lb, ub)
        t2 = time.perf_counter()
        extras = {"scale": scale, "clipped": clipped, "s_min_1": s1, "s_min_2": s2,
                  "task1_residual": float(np.max(np.abs(J1 @ x - v1))),
                  "task2_residual": float(np.max(np.abs(J2 @ x - v2)))}
        if not np.all(np.isfinite(x)):
            return TickSolution(x=np.zeros(self.nq), status=Status.NAN, extras=extras)
        met = max(extras["task1_residual"], extras["task2_residual"]) <= TASK_TOL
        return TickSolution(x=x.copy(), status=Status.OK if met else Status.INACCURATE,
                            build_time=t1 - t0, solve_time=t2 - t1, extras=extras)

    def meta(self) -> dict[str, Any]:
        """Gains, damping and the limits policy."""
        m = super().meta()
        m.update({
            "rcm_form": self.rcm_form.value,
            "k0": self.opts["k0"], "k1": self.problem.qp_params.k1,
            "k2": self.problem.qp_params.k2,
            "manipulability_term": "k0 N12 max(mu, MU_EPS) grad log mu (regularised log mu; "
                                   f"MU_EPS = {MU_EPS:g})",
            "damping": {"eps": self.opts["damping_eps"], "rho_max": self.opts["damping_max"],
                        "law": "rho^2 = (1 - (s_min/eps)^2) rho_max^2 if s_min < eps "
                               "(J1#, (J2 N1)#)",
                        "projector_eps": self.opts["projector_eps"],
                        "projectors": "exact I - J+ J; while s_min(J1) < projector_eps "
                                      "N1 and N12 damped (same law with projector_eps)"},
            "limits_policy": "uniform scaling of the whole q_dot into Omega (keeps direction); "
                             "clip only if 0 is outside Omega" if self.opts["limits"] == "scale"
            else "none (limits not enforced)",
            "enforces_limits": self.opts["limits"] == "scale",
        })
        return m


def methods() -> dict[str, Callable[..., Method]]:
    """The task-priority controller."""
    return {"nullspace": NullSpace}
