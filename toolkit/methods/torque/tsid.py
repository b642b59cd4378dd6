r"""``tsid-qp``: weighted task-space inverse dynamics, one QP per tick (a torque method).

The tick data (Pinocchio's M and h, the tip / RCM / T3 rows, the acceleration and torque
bounds) are :mod:`toolkit.methods.torque.base`'s. The QP in ``x = q̈`` (n)::

    min  w_1/2 |J_T x - b_1|^2 + w_2/2 |J_rcm x - b_2|^2 + w_3/2 |x - b_3|^2
    s.t. J_rcm x = b_2                                   (rcm = "equality" only; then no w_2 term)
         -m τ_max - h - F_v q̇ <= M x <= m τ_max - h - F_v q̇   (torque limits)
         lb <= x <= ub          (joint limits on the next plant state: the base's tick model)

i.e. ``H = w_1 J_T^T J_T + w_2 J_rcm^T J_rcm + w_3 I``, ``g = -(w_1 J_T^T b_1 + w_2 J_rcm^T b_2
+ w_3 b_3)``; ``lb``, ``ub`` from :meth:`~toolkit.methods.torque.base.TaskSpaceID.limit_bounds`,
their drift retaken at the solution while it moves (``extras["solves"]``); solved with
ProxSuite (persistent, warm-started, box API) or DAQP on the preallocated buffers of
:class:`toolkit.methods.torque.qp.DenseQP`. The command is
``τ = M x + h + F_v q̇``. The rows of ``M x`` make the torque limits exact: a certified
solution never asks for more than ``m τ_max``.

**Status.** ``optimal``: the solver certified the point and the KKT residuals recomputed from
the buffers (:func:`toolkit.methods.torque.qp.kkt_residuals`) are within ``status_tol``;
``inaccurate``: certified but the residuals are not within it; ``infeasible``: the solver
reports the QP primal infeasible (the torque limits cannot produce an acceleration inside the
joint-limit bounds, or the RCM equality cannot hold within them); ``failed``: it stopped
otherwise. Without a certified point the command is the fallback QP's: the same cost with
the torque limits only (no joint-limit bounds, the RCM as a weighted task), always feasible;
if that fails too, ``h + F_v q̇`` clipped to the limits (q̈ = 0 in the model).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from toolkit.core.exceptions import OptionError
from toolkit.methods.base import Method, Status, TickSolution
from toolkit.methods.torque.base import MAX_SOLVES, TaskSpaceID
from toolkit.methods.torque.qp import DenseQP, QPResult
from toolkit.problem import Problem

_INFEASIBLE = ("PROXQP_PRIMAL_INFEASIBLE", "daqp exitflag -1")


class TsidQP(TaskSpaceID):
    """Weighted task-space inverse dynamics (module docstring).

    Options beyond :class:`~toolkit.methods.torque.base.TaskSpaceID`'s: ``rcm`` (``task``,
    default, or ``equality``), ``w_tip``, ``w_rcm``, ``w_post`` (default 1, 1, 1e-5).
    """

    name = "tsid-qp"
    extra_defaults = {"rcm": "task", "w_tip": 1.0, "w_rcm": 1.0, "w_post": 1e-5}

    def __init__(self, problem: Problem, **options: Any):
        super().__init__(problem, **options)
        o = self.o
        if o["rcm"] not in ("task", "equality"):
            raise OptionError(f"rcm must be 'task' or 'equality', got {o['rcm']!r}")
        self.equality = o["rcm"] == "equality"
        self.w = [float(o["w_tip"]), float(o["w_rcm"]), float(o["w_post"])]
        if min(self.w) < 0 or self.w[2] <= 0:
            raise OptionError("w_tip, w_rcm must be >= 0 and w_post > 0")
        n = self.nq
        kw = {"solver": o["solver"], "eps": float(o["eps"]), "max_iter": o["max_iter"]}
        self.qp = DenseQP(n, 2 if self.equality else 0, n, **kw)
        self.fallback = DenseQP(n, 0, n, **kw)
        self._eye = np.eye(n)

    def reset(self, q0: np.ndarray) -> None:
        """Posture target q0; the persistent QPs start cold."""
        super().reset(q0)
        self.qp.forget()
        self.fallback.forget()

    def fill(self, qp: DenseQP, equality: bool, box: bool) -> None:
        """Write the tick's QP into ``qp``'s buffers (module docstring)."""
        w1, w2, w3 = self.w
        J, Jr = self.frames.J, self.frames.J_rcm
        H, g = qp.H, qp.g
        np.multiply(w3, self._eye, out=H)
        H += w1 * (J.T @ J)
        g[:] = -(w1 * (J.T @ self.b1) + w3 * self.b3)
        if equality:
            qp.A[:] = Jr
            qp.b[:] = self.b2
        elif w2:
            H += w2 * (Jr.T @ Jr)
            g -= w2 * (Jr.T @ self.b2)
        qp.C[:] = self.M
        qp.l[:] = self.tl
        qp.u[:] = self.tu
        if box:
            qp.lb[:] = self.lb
            qp.ub[:] = self.ub
        else:
            qp.lb[:] = -np.inf
            qp.ub[:] = np.inf

    def _step(self, k: int, t: float, q: np.ndarray, qdot: np.ndarray) -> TickSolution:  # type: ignore[override]
        import time

        t0 = time.perf_counter()
        q = np.asarray(q, dtype=float)
        v = np.asarray(qdot, dtype=float)
        self.tick_data(t, q, v)
        self.fill(self.qp, self.equality, True)
        build = time.perf_counter() - t0
        r = self.qp.solve()
        solves, solve_time = 1, r.solve_time
        while r.certified and solves < MAX_SOLVES and self.refine(r.x):
            self.qp.lb[:] = self.lb
            self.qp.ub[:] = self.ub
            r = self.qp.solve()
            solves += 1
            solve_time += r.solve_time
        extras: dict[str, Any] = {"solver_status": r.message, "iterations": r.iterations,
                                  "solves": solves}
        if r.certified:
            prim, dual, gap = self.qp.residuals(r)
            ok = max(prim, dual, gap) <= self.o["status_tol"]
            extras.update(self.task_extras(r.x))
            extras["qdd"] = r.x
            tau = self.torque(r.x)
            self.remember(r.x, tau)
            return TickSolution(x=tau, status=Status.OPTIMAL if ok else Status.INACCURATE,
                                y=r.y if len(r.y) else None, z_box=r.z_box, build_time=build,
                                solve_time=solve_time, primal_residual=prim, dual_residual=dual,
                                duality_gap=gap, extras=extras)
        status = Status.INFEASIBLE if r.message in _INFEASIBLE else Status.FAILED
        tau, how, st = self._fallback()
        extras["fallback"] = how
        self.remember(None, tau)
        return TickSolution(x=tau, status=status, build_time=build, solve_time=solve_time + st,
                            extras=extras)

    def _fallback(self) -> tuple[np.ndarray, str, float]:
        """The torque-limits-only QP's torque, or the clipped hold torque (module docstring)."""
        self.fill(self.fallback, False, False)
        r: QPResult = self.fallback.solve()
        if r.certified:
            return self.torque(r.x), "torque limits only (no joint-limit bounds, RCM weighted)", r.solve_time
        return self.hold_torque(), "h + F_v qdot clipped (fallback QP failed)", r.solve_time

    def meta(self) -> dict[str, Any]:
        """Base meta plus the weights and the RCM handling."""
        m = super().meta()
        m.update({"weights": {"tip": self.w[0], "rcm": self.w[1], "posture": self.w[2]},
                  "rcm_handling": "hard equality" if self.equality else "weighted task"})
        return m


def methods() -> dict[str, Callable[..., Method]]:
    """``tsid-qp`` (Pinocchio and ProxSuite are core dependencies)."""
    return {"tsid-qp": TsidQP}
