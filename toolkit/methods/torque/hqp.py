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
never degrade a higher one. The bounds active at a level's optimum with a nonzero
multiplier (above :data:`ACTIVE_DUAL`) are held too: every optimal point of a convex QP has
the same multipliers, so they stay active on the level's whole optimal set (this is the
lexicographic cascade of Kanoun et al. and Escande et al.). The held rows are eliminated, not
passed to the solver: level 2 solves for ``x = x_1 + Z z`` with ``Z`` the right singular
vectors of the held rows ``[J_T; active bounds]`` beyond their rank (so they keep their values
exactly), level 3 likewise with ``[J_T; J_rcm; the active bounds of levels 1 and 2]``; the
torque and joint-limit bounds become general rows ``C Z z`` in z, and a level whose held rows
have rank n has no freedom left (its point is the previous level's; ``extras["level_status"]``
says so). (Kept as equality rows, the cascade failed: on a tick whose torque limits bind, 3
equalities and 5 active bounds on 7 unknowns left level 2 a feasible set so thin that ProxSuite
and DAQP both reported it primal infeasible, although ``x_1`` met it.) Levels 2 and 3 widen the
bounds by ``bound_slack`` and twice it (1e-7 N m and rad/s²) so that ``z = 0`` (the earlier
point, which meets its bounds to the solver's tolerance only) is strictly feasible; the
torque then exceeds the limits by at most twice that slack. ``reg`` (default 1e-9) makes
levels 1 and 2 strictly convex (the achieved task value of a least-squares level is unique
anyway; the term pulls each level's point towards small accelerations by O(reg)). The
command is ``τ = M x_3 + h + F_v q̇``. Each level is a DAQP (default) or persistent ProxSuite
QP on preallocated buffers (:class:`toolkit.methods.torque.qp.DenseQP`), one per level and
number of free dimensions.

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
from toolkit.methods.torque.base import MAX_SOLVES, TaskSpaceID
from toolkit.methods.torque.qp import DenseQP
from toolkit.problem import Problem

_INFEASIBLE = ("PROXQP_PRIMAL_INFEASIBLE", "daqp exitflag -1")
#: A bound whose multiplier exceeds this at a level's optimum stays active for the lower levels.
ACTIVE_DUAL = 1e-9


class Hqp(TaskSpaceID):
    """Strict-priority cascade tip > RCM > T3 (module docstring).

    Options beyond :class:`~toolkit.methods.torque.base.TaskSpaceID`'s (whose ``solver`` here
    defaults to ``daqp``): ``reg`` (default 1e-9),
    ``bound_slack`` (default 1e-7, in N m and rad/s²: how much levels 2 and 3 widen the torque
    and acceleration bounds so that the earlier level's point stays feasible).
    """

    name = "hqp"
    # DAQP by default: ProxSuite's levels 2 and 3 (reg-sized curvature in some directions of z)
    # hit its iteration cap on limit_velocity (18 of 1000 ticks, up to 177080 iterations) where
    # DAQP solved every tick at a quarter of the time
    extra_defaults = {"reg": 1e-9, "bound_slack": 1e-7, "solver": "daqp"}

    def __init__(self, problem: Problem, **options: Any):
        super().__init__(problem, **options)
        reg = float(self.o["reg"])
        if not np.isfinite(reg) or reg < 0:
            raise OptionError(f"reg must be >= 0, got {self.o['reg']!r}")
        self.reg = reg
        self.slack = float(self.o["bound_slack"])
        if not np.isfinite(self.slack) or self.slack < 0:
            raise OptionError(f"bound_slack must be >= 0, got {self.o['bound_slack']!r}")
        n = self.nq
        self._kw = {"solver": self.o["solver"], "eps": float(self.o["eps"]),
                    "max_iter": self.o["max_iter"]}
        # level 1 in x (n) with the box; levels 2, 3 in z (the free dimensions left), the
        # bounds as 2n rows; one persistent QP per (level, dimension), made when first needed
        self.levels: dict[tuple[int, int], DenseQP] = {(0, n): DenseQP(n, 0, n, **self._kw)}
        self.fallback = DenseQP(n, 0, n, **self._kw)
        self._eye = np.eye(n)
        self.Z: list[np.ndarray] = [self._eye, self._eye, self._eye]

    def reset(self, q0: np.ndarray) -> None:
        """Posture target q0; every level starts cold."""
        super().reset(q0)
        for qp in (*self.levels.values(), self.fallback):
            qp.forget()

    def _objective(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Level i's cost in x: (H, g) of ``1/2 |A_i x - b_i|^2 (+ reg/2 |x|^2)``."""
        if i == 2:
            return self._eye, -self.b3
        Ji, bi = ((self.frames.J, self.b1), (self.frames.J_rcm, self.b2))[i]
        return Ji.T @ Ji + self.reg * self._eye, -(Ji.T @ bi)

    def _qp(self, i: int, nz: int) -> DenseQP:
        qp = self.levels.get((i, nz))
        if qp is None:
            qp = self.levels[(i, nz)] = DenseQP(nz, 0, 2 * self.nq, **self._kw)
            qp.lb[:] = -np.inf
            qp.ub[:] = np.inf
        return qp

    def fill_level(self, i: int, prev: list[np.ndarray], fixed: np.ndarray | None = None
                   ) -> DenseQP | None:
        """Write level ``i`` (0, 1, 2) into its buffers; None when no freedom is left.

        ``prev``: the earlier levels' points; ``fixed``: the rows (m, n) held at their value at
        ``prev[-1]`` (the earlier tasks and the bounds active with a nonzero multiplier there).
        """
        H, g = self._objective(i)
        if i == 0:
            qp = self.levels[(0, self.nq)]
            qp.H[:] = H
            qp.g[:] = g
            qp.C[:] = self.M
            qp.l[:] = self.tl
            qp.u[:] = self.tu
            qp.lb[:] = self.lb
            qp.ub[:] = self.ub
            self.Z[0] = self._eye
            return qp
        assert fixed is not None
        _, sv, Vt = np.linalg.svd(fixed)
        rank = int(np.sum(sv > 1e-10 * max(1.0, sv[0]))) if len(sv) else 0
        nz = self.nq - rank
        if nz == 0:
            return None
        Z = Vt[rank:].T  # (n, nz): fixed @ Z = 0 to rounding
        self.Z[i] = Z
        qp = self._qp(i, nz)
        x0 = prev[-1]
        qp.H[:] = Z.T @ H @ Z
        qp.g[:] = Z.T @ (H @ x0 + g)
        n, d = self.nq, i * self.slack  # level 2 widens by the slack, level 3 by twice it
        Mx = self.M @ x0
        qp.C[:n] = self.M @ Z
        qp.C[n:] = Z
        qp.l[:n] = self.tl - Mx - d
        qp.u[:n] = self.tu - Mx + d
        qp.l[n:] = self.lb - x0 - d
        qp.u[n:] = self.ub - x0 + d
        return qp

    def _active_rows(self, i: int, r: Any) -> np.ndarray:
        """The x-space rows of the bounds active with a nonzero multiplier at level i's point."""
        n = self.nq
        if i == 0:
            rows = [self.M[j] for j in np.nonzero(np.abs(r.z) > ACTIVE_DUAL)[0]]
            rows += [self._eye[j] for j in np.nonzero(np.abs(r.z_box) > ACTIVE_DUAL)[0]]
        else:
            act = np.nonzero(np.abs(r.z) > ACTIVE_DUAL)[0]
            rows = [self.M[j] if j < n else self._eye[j - n] for j in act]
        return np.array(rows).reshape(-1, n)

    def _cascade(self) -> tuple[list[np.ndarray], list[float], float, float, list[float],
                                dict[str, Any], int | None, str]:
        """The three levels on the tick's buffers.

        Returns the points, the worst KKT residuals, solve and build times, the task
        residuals, the extras, the first level not certified (None: all) and its message.
        """
        points: list[np.ndarray] = []
        worst = [0.0, 0.0, 0.0]
        solve = build = 0.0
        level_res: list[float] = []
        extras: dict[str, Any] = {"level_status": [], "iterations": []}
        failed_at: int | None = None
        message = ""
        rows = (self.frames.J, self.frames.J_rcm, self._eye)
        targets = (self.b1, self.b2, self.b3)
        fixed = np.zeros((0, self.nq))
        for i in range(3):
            tb = time.perf_counter()
            qp = self.fill_level(i, points, fixed)
            build += time.perf_counter() - tb
            if qp is None:  # the earlier levels leave no freedom: their point stands
                extras["level_status"].append("no freedom left")
                extras["iterations"].append(0)
                x = points[-1]
            else:
                r = qp.solve()
                solve += r.solve_time
                extras["level_status"].append(r.message)
                extras["iterations"].append(r.iterations)
                if not r.certified:
                    failed_at, message = i, r.message
                    break
                worst = [max(a, b) for a, b in zip(worst, qp.residuals(r))]
                x = r.x if i == 0 else points[-1] + self.Z[i] @ r.x
                if i < 2:
                    fixed = np.vstack([fixed, rows[i], self._active_rows(i, r)])
            if qp is None and i < 2:
                fixed = np.vstack([fixed, rows[i]])
            points.append(x)
            level_res.append(float(np.linalg.norm(rows[i] @ x - targets[i])))
        return points, worst, solve, build, level_res, extras, failed_at, message

    def _step(self, k: int, t: float, q: np.ndarray, qdot: np.ndarray) -> TickSolution:  # type: ignore[override]
        t0 = time.perf_counter()
        q = np.asarray(q, dtype=float)
        v = np.asarray(qdot, dtype=float)
        self.tick_data(t, q, v)
        build = time.perf_counter() - t0
        solves, solve = 0, 0.0
        while True:
            points, worst, st, bt, level_res, extras, failed_at, message = self._cascade()
            solves += 1
            solve += st
            build += bt
            if failed_at is not None or solves >= MAX_SOLVES or not self.refine(points[-1]):
                break
        extras["solves"] = solves
        extras["level_residuals"] = level_res
        if failed_at is None:
            x = points[-1]
            ok = max(worst) <= self.o["status_tol"]
            extras.update(self.task_extras(x))
            extras["qdd"] = x
            tau = self.torque(x)
            self.remember(x, tau)
            return TickSolution(x=tau, status=Status.OPTIMAL if ok else Status.INACCURATE,
                                build_time=build, solve_time=solve, primal_residual=worst[0],
                                dual_residual=worst[1], duality_gap=worst[2], extras=extras)
        status = Status.INFEASIBLE if message in _INFEASIBLE else Status.FAILED
        extras["failed_level"] = failed_at + 1
        if points:
            extras["fallback"] = f"level {failed_at} point (levels 1..{failed_at} held)"
            tau = self.torque(points[-1])
            self.remember(points[-1], tau)
            return TickSolution(x=tau, status=status, build_time=build,
                                solve_time=solve, extras=extras)
        f = self.fallback
        np.multiply(1e-6, self._eye, out=f.H)
        f.H += self.frames.J.T @ self.frames.J
        f.g[:] = -(self.frames.J.T @ self.b1)
        f.C[:] = self.M
        f.l[:] = self.tl
        f.u[:] = self.tu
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
        self.remember(None, tau)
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
