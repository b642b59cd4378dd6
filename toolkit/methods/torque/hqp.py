r"""``hqp``: strict-priority task-space inverse dynamics, a cascade of QPs per tick (a torque method).

The tick data are :mod:`toolkit.methods.torque.base`'s (Pinocchio's M, h; tip, RCM, T3 rows;
acceleration and torque bounds, the same as ``tsid-qp``'s). With ``x = q̈`` (n) and the
constraint set ``S = {x : l <= M x <= u (torque limits), lb <= x <= ub (joint limits)}``,
level by level (Kanoun et al., "Kinematic control of redundant manipulators: generalizing the
task-priority framework to inequality tasks", 2011; Escande et al., "Hierarchical quadratic
programming", 2014)::

    x_1 = argmin_{x in S}                                  1/2 |J_T x - b_1|^2   + reg/2 |x|^2
    x_2 = argmin_{x in S, J_T x = J_T x_1}                 1/2 |J_rcm x - b_2|^2 + reg/2 |x|^2
    x_3 = argmin_{x in S, J_T x = J_T x_1, J_rcm x = J_rcm x_2}   1/2 |x - b_3|^2

Each level's optimum becomes an equality for the next: its achieved task value
``J x_k = b_k + r_k``, which is ``b_k`` when the level is feasible and its least-squares
residual ``r_k`` when it is not (an acceleration the limits forbid), so a lower level can
never degrade a higher one. ``reg`` (default 1e-9) only makes levels 1 and 2 strictly convex;
the achieved task value of a least-squares level is unique anyway. The command is
``τ = M x_3 + h + F_v q̇``. Each level is a persistent ProxSuite (or DAQP) QP on preallocated
buffers (:class:`toolkit.methods.torque.qp.DenseQP`).

**Status.** ``optimal`` when every level is certified by its solver with KKT residuals
(recomputed from its buffers) within ``status_tol``; ``inaccurate`` when all are certified
but some residual is above it; ``infeasible`` / ``failed`` as ``tsid-qp`` (the first level that
is not certified says which), with the last certified level's point as the command, or
``tsid-qp``'s fallback when even level 1 has none. ``extras`` holds each level's task residual
``|J_k x_k - b_k|`` (``level_residuals``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from toolkit.core.exceptions import OptionError
from toolkit.methods.base import Method, Status, TickSolution
from toolkit.methods.torque.base import TaskSpaceID
from toolkit.methods.torque.qp import DenseQP
from toolkit.problem import Problem

_INFEASIBLE = ("PROXQP_PRIMAL_INFEASIBLE", "daqp exitflag -1")


class Hqp(TaskSpaceID):
    """Strict-priority cascade tip > RCM > T3 (module docstring).

    Options beyond :class:`~toolkit.methods.torque.base.TaskSpaceID`'s: ``reg`` (default 1e-9).
    """

    name = "hqp"
    extra_defaults = {"reg": 1e-9}

    def __init__(self, problem: Problem, **options: Any):
        super().__init__(problem, **options)
        reg = float(self.o["reg"])
        if not np.isfinite(reg) or reg < 0:
            raise OptionError(f"reg must be >= 0, got {self.o['reg']!r}")
        self.reg = reg
        n = self.nq
        kw = {"solver": self.o["solver"], "eps": float(self.o["eps"]), "max_iter": self.o["max_iter"]}
        self.levels = [DenseQP(n, 0, n, **kw), DenseQP(n, 3, n, **kw), DenseQP(n, 5, n, **kw)]
        self.fallback = DenseQP(n, 0, n, **kw)
        self._eye = np.eye(n)

    def reset(self, q0: np.ndarray) -> None:
        """Posture target q0; every level starts cold."""
        super().reset(q0)
        for qp in (*self.levels, self.fallback):
            qp.forget()

    def _bounds(self, qp: DenseQP) -> None:
        qp.C[:] = self.M
        qp.l[:] = self.tl
        qp.u[:] = self.tu
        qp.lb[:] = self.lb
        qp.ub[:] = self.ub

    def fill_level(self, i: int, prev: list[np.ndarray]) -> DenseQP:
        """Write level ``i`` (0, 1, 2) into its buffers, given the earlier levels' points."""
        qp = self.levels[i]
        J, Jr = self.frames.J, self.frames.J_rcm
        rows = (J, Jr)
        if i < 2:
            Ji, bi = rows[i], (self.b1, self.b2)[i]
            np.multiply(self.reg, self._eye, out=qp.H)
            qp.H += Ji.T @ Ji
            qp.g[:] = -(Ji.T @ bi)
        else:
            qp.H[:] = self._eye
            qp.g[:] = -self.b3
        r = 0
        for j in range(i):
            m = rows[j].shape[0]
            qp.A[r:r + m] = rows[j]
            qp.b[r:r + m] = rows[j] @ prev[j]  # the achieved task value of level j
            r += m
        self._bounds(qp)
        return qp

    def _step(self, k: int, t: float, q: np.ndarray, qdot: np.ndarray) -> TickSolution:  # type: ignore[override]
        t0 = time.perf_counter()
        q = np.asarray(q, dtype=float)
        v = np.asarray(qdot, dtype=float)
        self.tick_data(t, q, v)
        build = time.perf_counter() - t0
        points: list[np.ndarray] = []
        worst = [0.0, 0.0, 0.0]
        solve = 0.0
        level_res = []
        extras: dict[str, Any] = {"level_status": [], "iterations": []}
        failed_at: int | None = None
        message = ""
        for i in range(3):
            tb = time.perf_counter()
            qp = self.fill_level(i, points)
            build += time.perf_counter() - tb
            r = qp.solve()
            solve += r.solve_time
            extras["level_status"].append(r.message)
            extras["iterations"].append(r.iterations)
            if not r.certified:
                failed_at, message = i, r.message
                break
            res = qp.residuals(r)
            worst = [max(a, b) for a, b in zip(worst, res)]
            points.append(r.x)
            level_res.append(float(np.linalg.norm((self.frames.J @ r.x - self.b1) if i == 0 else
                                                  (self.frames.J_rcm @ r.x - self.b2) if i == 1 else
                                                  (r.x - self.b3))))
        extras["level_residuals"] = level_res
        if failed_at is None:
            x = points[-1]
            ok = max(worst) <= self.o["status_tol"]
            extras.update(self.task_extras(x))
            extras["qdd"] = x
            return TickSolution(x=self.torque(x), status=Status.OPTIMAL if ok else Status.INACCURATE,
                                build_time=build, solve_time=solve, primal_residual=worst[0],
                                dual_residual=worst[1], duality_gap=worst[2], extras=extras)
        status = Status.INFEASIBLE if message in _INFEASIBLE else Status.FAILED
        extras["failed_level"] = failed_at + 1
        if points:
            extras["fallback"] = f"level {failed_at} point (levels 1..{failed_at} held)"
            return TickSolution(x=self.torque(points[-1]), status=status, build_time=build,
                                solve_time=solve, extras=extras)
        f = self.fallback
        np.multiply(1e-6, self._eye, out=f.H)
        f.H += self.frames.J.T @ self.frames.J
        f.g[:] = -(self.frames.J.T @ self.b1)
        self._bounds(f)
        f.lb[:] = -np.inf
        f.ub[:] = np.inf
        r = f.solve()
        solve += r.solve_time
        if r.certified:
            extras["fallback"] = "tip task with the torque limits only (no joint-limit bounds)"
            tau = self.torque(r.x)
        else:
            extras["fallback"] = "h + F_v qdot clipped (fallback QP failed)"
            tau = self.hold_torque()
        return TickSolution(x=tau, status=status, build_time=build, solve_time=solve, extras=extras)

    def meta(self) -> dict[str, Any]:
        """Base meta plus the priority order."""
        m = super().meta()
        m.update({"priority": ["tip (PD acceleration)", "RCM (PD acceleration)",
                               "T3 (k_mu grad log mu velocity, posture)"], "reg": self.reg})
        return m


def methods() -> dict[str, Callable[..., Method]]:
    """``hqp`` (Pinocchio and ProxSuite are core dependencies)."""
    return {"hqp": Hqp}
