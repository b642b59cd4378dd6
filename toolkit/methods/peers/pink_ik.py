r"""``pink``: differential IK with pin-pink (Caron et al.), the peer of the velocity-level methods.

Each tick builds pink's IK QP with pink's own machinery (``pink.Configuration``,
``pink.build_ik``) and solves it with pink's qpsolvers backend (``qpsolvers.solve_problem``,
the call inside ``pink.solve_ik``; called here directly to keep the solution's duals and
KKT residuals). The QP is pink's: in the displacement ``Δq = dt q̇``,

.. math::

    \min_{\Delta q}\ \tfrac12 \sum_{\text{cost tasks}} \| J_i \Delta q + g_i e_i \|^2_{W_i}
    + \tfrac{d}{2} \|\Delta q\|^2
    \quad \text{s.t.}\quad J_c \Delta q = -g_c e_c \text{ (constraint tasks)},\quad
    G \Delta q \le h \text{ (limits)}

with the tasks

* **tip** (``tip_task``): ``point`` (default), a pink :class:`pink.tasks.Task` on the tool-tip
  frame's position (pink has no position-only frame task), as a hard constraint whose
  displacement meets the toolkit's feedback (20): ``J_T Δq = dt (Ẋ_d - k1 (f1(q) - X_d))``,
  i.e. pink gain ``k1 dt`` and error ``f1(q) - X_d - Ẋ_d / k1``; or ``frame``: pink's own
  :class:`pink.tasks.FrameTask` on the tip (position cost ``tip_cost``, orientation cost 0),
  in the cost (a frame task's six rows cannot all be constraints on a 7-joint arm with an RCM);
* **RCM** (``rcm``): a pink Task on the tangent RCM error of :mod:`toolkit.methods.torque.frames`,
  gain ``k2 dt`` (``J_rcm Δq = -k2 dt e_rcm``), a constraint (default) or a cost (``rcm_cost``);
* **posture**: :class:`pink.tasks.PostureTask` towards q0, cost ``posture_cost``;
* **manipulability**: pink's :class:`pink.tasks.ManipulabilityTask` on the tip frame, mask
  ``position`` (so its index is the toolkit's ``μ = sqrt(det(J_T J_T^T))``), cost
  ``manipulability_cost``, rate ``manipulability_rate`` [1/s]; pink's gradient is pink's own.
  Pink's task asks ``J_m Δq = rate`` of one IK step (a displacement, not a velocity), so the
  wrapper passes ``rate dt``: with pink's default 0.1 passed as is, the null space ran at the
  joint-velocity limits (joints 3 and 7 at 2.23 and 3.21 rad/s on ``paper_sinusoid``);
* **limits**: :class:`pink.limits.ConfigurationLimit` with gain ``alpha dt`` and
  :class:`pink.limits.VelocityLimit` on a model carrying the problem's limits: together the
  toolkit's joint-limit box ``max(-qd_max, alpha (q_min - q)) <= q̇ <= min(qd_max, alpha (q_max - q))``.

k1, k2 are the problem's (``qp_params``); the posture, manipulability and damping terms are
pink's and are not matched to the toolkit's T3 gain (the run reports μ).

**Status.** ``optimal`` when qpsolvers finds a solution whose KKT residuals (qpsolvers'
definitions, on pink's QP, whose unknown is the displacement) are within ``eps dt``;
``inaccurate`` when found but not within it; ``infeasible`` when pink's QP has no solution,
then the command is the same QP with the constraint tasks moved into the cost
(``fallback``), or zero when that fails too.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from toolkit.core.exceptions import OptionError, SolverNotFound
from toolkit.methods.base import Method, Status, TickSolution, check_options
from toolkit.methods.torque.frames import rcm_rows, require_tangent, tip_rows
from toolkit.model.robot import TOOL_BASE_FRAME, TOOL_TIP_FRAME
from toolkit.problem import Problem

try:
    import pink
    import pink.limits
    import pink.tasks
    import qpsolvers
except ImportError:  # the extra rcmkit[peers]
    pink = None

INSTALL_HINT = "pip install 'rcmkit[peers]' (pin-pink>=4.4)"

_DEFAULTS: dict[str, Any] = {
    "solver": "daqp", "tip_task": "point", "rcm": "constraint", "tip_cost": 1.0, "rcm_cost": 1.0,
    "posture_cost": 1e-3, "manipulability_cost": 1.0, "manipulability_rate": 0.1,
    "damping": 1e-12, "eps": 1e-9}

_TaskBase: Any = pink.tasks.Task if pink is not None else object


class PointTask(_TaskBase):
    """A pink Task on a frame's position (world axes): error ``x - X_d - Ẋ_d dt / gain``.

    With pink's first-order task dynamics ``J Δq = -gain e`` this is
    ``J Δq = dt Ẋ_d + gain (X_d - x)``; a gain of 0 tracks the feed-forward only.
    """

    def __init__(self, frame_id: int, dt: float, gain: float, cost: float = 1.0):
        super().__init__(cost=cost, gain=gain if gain > 0 else 1.0)
        self.frame_id = frame_id
        self.dt = float(dt)
        self.feedback = gain > 0
        self.target = np.zeros(3)
        self.target_velocity = np.zeros(3)

    def set_target(self, x_d: np.ndarray, xd_d: np.ndarray) -> None:
        """The desired position (3,) and velocity (3,) of this tick."""
        self.target = np.asarray(x_d, dtype=float)
        self.target_velocity = np.asarray(xd_d, dtype=float)

    def compute_error(self, configuration: Any) -> np.ndarray:
        """``x - X_d - Ẋ_d dt / gain`` (``-Ẋ_d dt`` without feedback)."""
        ff = self.dt * self.target_velocity / self.gain
        if not self.feedback:
            return -ff
        x = configuration.data.oMf[self.frame_id].translation
        return x - self.target - ff

    def compute_jacobian(self, configuration: Any) -> np.ndarray:
        """World-aligned linear Jacobian (3, nv) of the frame."""
        return tip_rows(configuration.model, configuration.data, self.frame_id)[1]

    def __repr__(self) -> str:
        return f"PointTask(frame_id={self.frame_id}, gain={self.gain}, cost={self.cost})"


class RcmTask(_TaskBase):
    """A pink Task on the tangent RCM error (2,) of :func:`toolkit.methods.torque.frames.rcm_rows`."""

    def __init__(self, frame_id: int, r_rcm: np.ndarray, axes: np.ndarray, gain: float,
                 cost: float = 1.0):
        super().__init__(cost=cost, gain=gain)
        self.frame_id = frame_id
        self.r_rcm = np.asarray(r_rcm, dtype=float)
        self.axes = np.asarray(axes, dtype=float)

    def compute_error(self, configuration: Any) -> np.ndarray:
        """The tangent RCM error e (2,) [m]."""
        return rcm_rows(configuration.model, configuration.data, self.frame_id, self.r_rcm,
                        self.axes)[0]

    def compute_jacobian(self, configuration: Any) -> np.ndarray:
        """Its Jacobian (2, nv)."""
        return rcm_rows(configuration.model, configuration.data, self.frame_id, self.r_rcm,
                        self.axes)[1]

    def __repr__(self) -> str:
        return f"RcmTask(frame_id={self.frame_id}, gain={self.gain}, cost={self.cost})"


class PinkIK(Method):
    """Differential IK by pin-pink (see the module docstring).

    Options:
        solver: qpsolvers backend pink solves with (default ``daqp``).
        tip_task: ``point`` (constraint, default) or ``frame`` (pink FrameTask, cost).
        rcm: ``constraint`` (default) or ``cost``.
        tip_cost, rcm_cost: costs of the tasks when they are in the cost [1/m].
        posture_cost: PostureTask cost [1/rad] (default 1e-3).
        manipulability_cost: ManipulabilityTask cost (default 1.0; 0 drops the task).
        manipulability_rate: its desired rate [1/s] (default 0.1; pink's task gets rate * dt).
        damping: pink's Tikhonov damping (default 1e-12, pink's).
        eps: KKT tolerance of ``optimal`` on pink's QP, in velocity units (default 1e-9; the
            QP is in displacements Δq = dt q̇, so the solver's tolerance is ``eps dt``).
    """

    name = "pink"
    has_kkt = True

    def __init__(self, problem: Problem, **options: Any):
        if pink is None:
            raise SolverNotFound(f"method 'pink' needs pin-pink ({INSTALL_HINT})")
        o = check_options(self.name, options, _DEFAULTS)
        super().__init__(problem, **options)
        solver, tip_task, rcm = o["solver"], o["tip_task"], o["rcm"]
        tip_cost, rcm_cost, posture_cost = o["tip_cost"], o["rcm_cost"], o["posture_cost"]
        manipulability_cost, manipulability_rate = o["manipulability_cost"], o["manipulability_rate"]
        damping, eps = o["damping"], o["eps"]
        require_tangent(self.name, problem.rcm_form)
        if solver not in qpsolvers.available_solvers:
            raise SolverNotFound(f"qpsolvers backend '{solver}' is not installed; available: "
                                 f"{', '.join(qpsolvers.available_solvers)}")
        if tip_task not in ("point", "frame"):
            raise OptionError(f"tip_task must be 'point' or 'frame', got {tip_task!r}")
        if rcm not in ("constraint", "cost"):
            raise OptionError(f"rcm must be 'constraint' or 'cost', got {rcm!r}")
        import pinocchio as pin

        self.solver = solver
        self.eps = float(eps) * float(problem.dt)  # pink's QP is in displacements
        # the backend's tolerance at that scale (qpbenchmark's names for these solvers)
        from toolkit.methods.qp.base import solver_settings

        self.settings = solver_settings(solver, "high_accuracy")
        for key in list(self.settings):
            if isinstance(self.settings[key], float) and self.settings[key] > 0:
                self.settings[key] = self.eps
        self.damping = float(damping)
        self.dt = float(problem.dt)
        robot = problem.robot
        model = pin.Model(robot.pin_model)
        # the problem's limits on pink's model (continuous joints keep pink's unbounded [cos, sin])
        for i in range(robot.nq):
            j = i + 1
            iq = model.idx_qs[j]
            if model.nqs[j] == 1:
                model.lowerPositionLimit[iq] = problem.q_min[i]
                model.upperPositionLimit[iq] = problem.q_max[i]
        model.velocityLimit[:] = problem.qd_max
        self.model = model
        self.configuration = pink.Configuration(model, model.createData(),
                                                robot.pin_configuration(problem.q0))
        w = problem.qp_params
        k1, k2 = float(w.k1), float(w.k2 or 0.0)
        self.k1, self.k2 = k1, k2
        fid_tip = model.getFrameId(TOOL_TIP_FRAME)
        fid_shaft = model.getFrameId(TOOL_BASE_FRAME)
        self.fid_tip, self.fid_shaft = fid_tip, fid_shaft
        self.tip_kind = tip_task
        if tip_task == "point":
            self.tip = PointTask(fid_tip, self.dt, k1 * self.dt, cost=float(tip_cost))
        else:
            self.tip = pink.tasks.FrameTask(TOOL_TIP_FRAME, position_cost=float(tip_cost),
                                            orientation_cost=0.0, gain=min(1.0, k1 * self.dt))
        self.rcm = RcmTask(fid_shaft, problem.r_rcm, np.vstack(robot.tangent_axes),
                           k2 * self.dt, cost=float(rcm_cost))
        self.posture = pink.tasks.PostureTask(cost=float(posture_cost))
        self.manip = None
        if manipulability_cost > 0:
            self.manip = pink.tasks.ManipulabilityTask(
                TOOL_TIP_FRAME, model, cost=float(manipulability_cost),
                manipulability_rate=float(manipulability_rate) * self.dt, mask="position")
        self.rcm_kind = rcm
        gain = float(problem.alpha) * self.dt
        if not 0 < gain <= 1:
            raise OptionError(f"pink's configuration-limit gain alpha dt = {gain:g} must be in (0, 1]")
        self.limits = [pink.limits.ConfigurationLimit(model, config_limit_gain=gain),
                       pink.limits.VelocityLimit(model)]
        self.constraints: list[Any] = []
        self.costs: list[Any] = [self.posture] + ([self.manip] if self.manip is not None else [])
        if tip_task == "point":
            self.constraints.append(self.tip)
        else:
            self.costs.append(self.tip)
        (self.constraints if rcm == "constraint" else self.costs).append(self.rcm)

    def reset(self, q0: np.ndarray) -> None:
        """Posture target q0; pink's configuration at q0."""
        x0 = self.problem.robot.pin_configuration(q0)
        self.configuration.update(x0)
        self.posture.set_target(x0)

    def _set_tip(self, t: float) -> None:
        X, Xd, _ = self.problem.trajectory.evaluate(t)
        if self.tip_kind == "point":
            self.tip.set_target(X, Xd)
            return
        import pinocchio as pin

        # pink's FrameTask: the target translation that makes its first-order law the feedback (20)
        R = self.configuration.data.oMf[self.fid_tip].rotation
        k1dt = self.k1 * self.dt
        target = X + (self.dt * Xd / k1dt if k1dt > 0 else Xd * self.dt)
        self.tip.set_target(pin.SE3(R.copy(), np.asarray(target, dtype=float)))

    def _solve(self, constraints: list[Any], costs: list[Any]) -> tuple[Any, Any, float, float]:
        t0 = time.perf_counter()
        qp = pink.build_ik(self.configuration, costs, self.dt, damping=self.damping,
                           limits=self.limits, constraints=constraints or None)
        t1 = time.perf_counter()
        sol = qpsolvers.solve_problem(qp, solver=self.solver, **self.settings)
        return qp, sol, t1 - t0, time.perf_counter() - t1

    def _step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        t_build = time.perf_counter()
        self.configuration.update(self.problem.robot.pin_configuration(q))
        self._set_tip(t)
        pre = time.perf_counter() - t_build
        qp, sol, build, solve = self._solve(self.constraints, self.costs)
        extras: dict[str, Any] = {"solver": self.solver}
        if sol.found and sol.x is not None:
            x = np.asarray(sol.x, dtype=float) / self.dt
            res = (sol.primal_residual(), sol.dual_residual(), sol.duality_gap())
            ok = all(np.isfinite(r) and abs(r) <= self.eps for r in res)
            return TickSolution(x=x, status=Status.OPTIMAL if ok else Status.INACCURATE,
                                y=None if sol.y is None else np.asarray(sol.y),
                                build_time=pre + build, solve_time=solve,
                                primal_residual=float(res[0]), dual_residual=float(res[1]),
                                duality_gap=float(res[2]), extras=extras)
        # pink's QP has no solution: the constraint tasks move into the cost
        extras["fallback"] = "constraint tasks as costs"
        _, sol2, build2, solve2 = self._solve([], self.costs + self.constraints)
        x = (np.asarray(sol2.x, dtype=float) / self.dt if sol2.found and sol2.x is not None
             else np.zeros(self.nq))
        return TickSolution(x=x, status=Status.INFEASIBLE, build_time=pre + build + build2,
                            solve_time=solve + solve2, extras=extras)

    def meta(self) -> dict[str, Any]:
        """Pink version, backend, tasks and their gains/costs."""
        m = super().meta()
        m.update({"library": "pin-pink", "library_version": getattr(pink, "__version__", None),
                  "solver": self.solver,
                  "tasks": {"constraints": [repr(t) for t in self.constraints],
                            "costs": [repr(t) for t in self.costs]},
                  "limits": ["ConfigurationLimit(gain=alpha*dt)", "VelocityLimit"],
                  "k1": self.k1, "k2": self.k2})
        return m


def methods() -> dict[str, Callable[..., Method]]:
    """``pink`` when pin-pink is installed."""
    if pink is None:
        return {}
    return {"pink": PinkIK}


def unavailable() -> dict[str, str]:
    """The methods of this module that cannot run here, with the install hint."""
    return {} if pink is not None else {"pink": INSTALL_HINT}
