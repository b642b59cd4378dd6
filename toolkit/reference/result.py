"""The offline reference's result: :class:`ReferenceResult`, its constraint check and its file.

A reference is written as a run-like time series (:func:`save_reference`, the layout of
``rcmkit run --out``) so that every tool that reads a run reads a reference. The constraint
violation is recomputed from q with the CasADi kinematics (:func:`constraint_violation`),
independently of what the solver reported.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from toolkit.problem import Problem
from toolkit.reference.transcription import StageFunctions


@dataclass
class ReferenceResult:
    """An offline reference on a time grid.

    Attributes:
        kind: ``trajectory`` or ``pointwise``.
        objective: ``mu`` or ``logmu``.
        t: (N+1,) grid times [s]; grid_dt: grid step [s].
        q: (N+1, 7) joint angles [rad] (q[0] = problem.q0 for the trajectory reference).
        tip, tip_des: (N+1, 3) achieved and desired tip positions [m].
        rcm_point: (3,) trocar point [m].
        manipulability: (N+1,) mu(q_k) [m^3].
        tracking_error, rcm_error: (N+1,) |tip - X_d| and trocar-to-shaft distance [m].
        status: IPOPT's return status (pointwise: ``Solve_Succeeded`` if every tick
            succeeded, else a summary such as ``failed at 3/101 ticks``).
        success: status in {Solve_Succeeded, Solved_To_Acceptable_Level} (every tick).
        iterations: IPOPT iterations (pointwise: total over all solves).
        timings: ``t_build``, ``t_warm_start``, ``t_solve`` (wall), ``t_wall_total``,
            ``t_proc`` (process CPU) [s], and ``t_eval_functions`` (CasADi
            function evaluations inside IPOPT; trajectory only).
        violation: constraint violation recomputed from q (see :func:`constraint_violation`).
        objective_value: sum of phi(q_k) over k = 0..N (not scaled).
        tick_status: (N+1,) per-tick IPOPT status (pointwise only).
        tick_feasible_starts: (N+1,) number of feasible solutions found per tick (pointwise).
        info: anything else (options, warm-start source, solver stats).
    """

    kind: str
    objective: str
    t: np.ndarray
    grid_dt: float
    q: np.ndarray
    tip: np.ndarray
    tip_des: np.ndarray
    rcm_point: np.ndarray
    manipulability: np.ndarray
    tracking_error: np.ndarray
    rcm_error: np.ndarray
    status: str
    success: bool
    iterations: int
    timings: dict[str, float]
    violation: dict[str, float]
    objective_value: float
    tick_status: np.ndarray | None = None
    tick_feasible_starts: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def mu_sum(self) -> float:
        """Sum of mu over the grid (k = 0..N)."""
        return float(np.sum(self.manipulability))

    def series(self) -> dict[str, np.ndarray]:
        """The time series in the layout of ``rcmkit run --out`` (qdot: finite differences)."""
        qdot = np.diff(self.q, axis=0) / self.grid_dt
        s: dict[str, np.ndarray] = {
            "t": self.t, "q": self.q, "qdot": qdot, "tip": self.tip, "tip_des": self.tip_des,
            "rcm_point": self.rcm_point, "tracking_error": self.tracking_error,
            "rcm_error": self.rcm_error, "manipulability": self.manipulability,
        }
        if self.tick_status is not None:
            s["ipopt_status"] = np.asarray(self.tick_status).astype(str)
        if self.tick_feasible_starts is not None:
            s["feasible_starts"] = np.asarray(self.tick_feasible_starts)
        return s

    def summary(self) -> dict[str, Any]:
        """JSON-serialisable summary (status, iterations, timings, mu figures, violation)."""
        return {
            "kind": self.kind,
            "objective": self.objective,
            "status": self.status,
            "success": self.success,
            "iterations": self.iterations,
            "grid_dt": self.grid_dt,
            "points": int(len(self.t)),
            "duration": float(self.t[-1]),
            "objective_value": self.objective_value,
            "manipulability_sum": self.mu_sum,
            "manipulability_mean": float(np.mean(self.manipulability)),
            "manipulability_min": float(np.min(self.manipulability)),
            "tracking_error_max_m": float(np.max(self.tracking_error)),
            "rcm_error_max_m": float(np.max(self.rcm_error)),
            "constraint_violation": self.violation,
            "timings": self.timings,
            **({"status_counts": self.info.get("status_counts", {})}
               if self.kind == "pointwise" else {}),
        }


def constraint_violation(problem: Problem, q: np.ndarray, times: np.ndarray,
                         stages: StageFunctions | None = None, grid_dt: float | None = None,
                         first: int = 1) -> dict[str, float]:
    """Constraint violation of a reference recomputed from q with the CasADi kinematics.

    Args:
        problem: the scenario.
        q: (N+1, 7) joint angles [rad].
        times: (N+1,) grid times [s].
        stages: reuse these stage Functions.
        grid_dt: step of the velocity bound (None: skip the velocity check).
        first: first index where the equalities are imposed (1 for the trajectory
            reference, whose q_0 is fixed; 0 for the pointwise one).

    Returns:
        ``tip`` (max |tip - X_d|_inf), ``rcm`` (max |e_rcm|_inf) [m], ``position`` [rad],
        ``velocity`` [rad] (excess of |q_{k+1} - q_k| over qd_max dt_g), and ``max`` of all.
    """
    st = stages or StageFunctions(problem)
    n = len(times)
    Xd = problem.trajectory.sample(times)
    res = np.asarray(st.eq.map(n)(np.asarray(q).T, Xd.T))  # (5, n)
    res = res[:, first:]
    tip = float(np.max(np.abs(res[:3]))) if res.size else 0.0
    rcm = float(np.max(np.abs(res[3:]))) if res.size else 0.0
    pos = float(max(0.0, np.max(q - problem.q_max), np.max(problem.q_min - q)))
    vel = 0.0
    if grid_dt is not None and n > 1:
        vel = float(max(0.0, np.max(np.abs(np.diff(q, axis=0)) - problem.qd_max * grid_dt)))
    out = {"tip": tip, "rcm": rcm, "position": pos, "velocity": vel}
    out["max"] = max(out.values())
    return out


def reference_metrics(problem: Problem, stages: StageFunctions, q: np.ndarray,
                      times: np.ndarray) -> dict[str, np.ndarray]:
    """Tip, desired tip, tracking and RCM errors and mu along q (``state_metrics``)."""
    from toolkit.model.metrics import state_metrics

    tip_des = problem.trajectory.sample(times)
    met = state_metrics(stages.kin, q, problem.r_rcm, tip_des)
    met["tip_des"] = tip_des
    return met


def phi_sum(stages: StageFunctions, q: np.ndarray) -> float:
    """The objective's value: sum of phi(q_k) over the rows of q (not scaled)."""
    return float(np.sum(np.asarray(stages.phi.map(q.shape[0])(q.T))))


def reference_meta(problem: Problem, res: ReferenceResult, extra: dict[str, Any]) -> dict[str, Any]:
    """The meta of a reference file: problem, robot, grid, solver status, versions, machine."""
    from toolkit.core.provenance import machine, versions

    return {
        "kind": "reference",
        "reference": res.kind,
        "problem": problem.meta(),
        "robot": problem.robot.record(),
        "tool_length": problem.robot.tool_length,
        "rcm_form": "tangent",
        "objective": res.objective,
        "grid": {"dt": res.grid_dt, "points": int(len(res.t)), "duration": float(res.t[-1])},
        "ipopt_status": res.status,
        "success": res.success,
        "iterations": res.iterations,
        "timings": res.timings,
        "constraint_violation": res.violation,
        "objective_value": res.objective_value,
        "info": res.info,
        "versions": {**versions(), "ipopt": f"bundled with casadi {ca.__version__}",
                     "linear_solver": "mumps"},
        "machine": machine(),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **extra,
    }


def save_reference(path: str | Path, problem: Problem, res: ReferenceResult,
                   extra_meta: dict[str, Any] | None = None) -> None:
    """Write a reference as a run-like time series (:func:`toolkit.core.runfile.save_series`)."""
    from toolkit.core.runfile import save_series

    save_series(path, res.series(), reference_meta(problem, res, extra_meta or {}), res.summary())
