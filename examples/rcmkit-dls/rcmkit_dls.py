"""Damped-least-squares controller for rcmkit: an example method plugin.

One stacked task, tracking (3 rows) and the problem's RCM task (tangent form: 2 rows)::

    J = [J_T; J_rcm],  v = [v_d; v_rcm]
    q_dot = J^T (J J^T + lam^2 I)^-1 v  +  k0 (I - J^+ J) grad mu

then clipped into the joint-limit box Omega of the tick (position and velocity limits).
v_d, v_rcm are rcmkit's task velocities with the feedback (20) (gains k1, k2 of the
problem). No optimality certificate: status ``ok`` when the command is inside Omega,
``infeasible`` when Omega is empty (a joint's lower bound above its upper bound).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from toolkit import Method, Problem, ReducedQPEvaluator, Status, TickSolution, check_options


class DLS(Method):
    """Damped least squares on the stacked tracking + RCM task.

    Options: ``damping`` lam (0.001), ``k0`` manipulability gain in the null space (0: none).
    Extras: ``clipped`` (joints moved onto a bound), ``task_residual`` |J q_dot - v|_inf.
    """

    name = "dls"
    has_kkt = False
    defaults: dict[str, float] = {"damping": 0.001, "k0": 0.0}

    def __init__(self, problem: Problem, **options: Any):
        super().__init__(problem, **options)
        self.opts = check_options(self.name, options, self.defaults)
        self.tick = ReducedQPEvaluator(problem, problem.qp_params, task=True)

    def _step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        d = self.tick(q, t)
        J = np.vstack([d["J"], d["J_rcm"]])
        v = np.concatenate([d["v_d"], d["v_rcm"]])
        lam2 = float(self.opts["damping"]) ** 2
        x = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(J.shape[0]), v)
        if self.opts["k0"]:
            N = np.eye(J.shape[1]) - np.linalg.pinv(J) @ J
            x = x + float(self.opts["k0"]) * float(d["mu"]) * (N @ d["grad_logmu"])
        lb, ub = d["lb"], d["ub"]
        xc = np.clip(x, lb, ub)
        extras = {"clipped": int(np.count_nonzero(xc != x)),
                  "task_residual": float(np.max(np.abs(J @ xc - v)))}
        status = Status.INFEASIBLE if np.any(lb > ub) else Status.OK
        return TickSolution(x=xc, status=status, extras=extras)

    def meta(self) -> dict[str, Any]:
        """Damping, gain and the limits policy (go into every run file)."""
        m = super().meta()
        m.update({"damping": self.opts["damping"], "k0": self.opts["k0"],
                  "rcm_form": self.problem.rcm_form.value,
                  "limits_policy": "clip into the joint-limit box", "enforces_limits": True})
        return m


class DLSMu(DLS):
    """The same with the manipulability term on by default (k0 = 1)."""

    name = "dls-mu"
    defaults = {"damping": 0.001, "k0": 1.0}

