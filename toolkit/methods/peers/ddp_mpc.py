r"""``ddp-mpc``, ``ddp-mpc-rti``: torque-level MPC with Crocoddyl (DDP), a torque method.

At every solve tick, with the measured state ``x0 = (q, q̇)``, the optimal-control problem
over ``N`` stages of length ``h`` (``stage_dt``)::

    min  sum_{i<N} h l(x_i, u_i, t + i h) + l_N(x_N, t + N h)
    s.t. x_{i+1} = f_h(x_i, u_i)      (crocoddyl.IntegratedActionModelEuler of
                                       crocoddyl.DifferentialActionModelFreeFwdDynamics)
         -τ_max <= u_i <= τ_max       (torque limits)

    l   = w_tip/2 |f1(q) - X_d|^2 + w_rcm/2 |e_rcm(q)|^2 + w_v/2 |q̇|^2 + w_u/2 |u - g(q0)|^2
    l_N = w_N (w_tip/2 |f1(q) - X_d|^2 + w_rcm/2 |e_rcm(q)|^2) + w_v/2 |q̇|^2

is solved by Crocoddyl and the command is ``τ = u_0 + F_v q̇`` (the viscous friction fed
forward, ``friction``; the model has none). ``f_h`` is Crocoddyl's free forward dynamics
(ABA on the method's model: the dynamic regime's chain + tool, the problem's armature and
mass scale) and its symplectic Euler step ``v+ = v + h a``, ``q+ = q + h v+``.

**Solvers** (``solver``): ``box-fddp`` (default; Crocoddyl's ``SolverBoxFDDP``, the torque
limits as its control box) or ``csqp`` (mim-solvers' ``SolverCSQP``, the torque limits as
``ConstraintModelResidual`` rows on the control; with ``rcm = "constraint"`` the RCM error
is an equality constraint at every node after the first (x_0 is the measured state) instead
of a cost; CSQP then converges slowly: from a state 1.3 mm off the RCM its KKT measure was
still about 1 after 100 iterations, with the plan's RCM error at 1-8 um).

**Modes** (``mode``): ``converged`` (``ddp-mpc``: iterate to the solver's stopping threshold
``tol``, at most ``max_iter`` iterations) or ``rti`` (``ddp-mpc-rti``: one iteration per solve
tick from the shifted previous solution, as a real-time iteration; the first plan is
converged at ``reset``, before t = 0).

**Warm start (shift).** The previous solution, made ``s`` control ticks earlier, is
interpolated at the new stage times (linear in the stages, the last stage repeated past the
end), and its first state is replaced by the measured one. **Replanning** every
``replan`` ticks (default 1); in between, ``u = u_j - K_j (x - x_j)`` with the solver's
Riccati feedback gains ``K`` (Crocoddyl's sign convention) on the stage j that contains
the elapsed time.

**The tip and RCM residual is written in Python** (one 5-row
``crocoddyl.ResidualModelAbstract`` per node: tip position and the tangent RCM error, with
their Jacobians, by the formulas of :mod:`toolkit.methods.torque.frames` on Pinocchio's
shaft-start frame, with its own ``pin.Data``). Crocoddyl's own frame residuals cannot be used
with the pin 4.1 wheel installed beside crocoddyl 3.2.1: ``ResidualModelFrameTranslation``
segfaults at its first ``calc`` (also on example-robot-data's panda) and
``ResidualModelControlGrav`` raises ``MemoryError`` at construction, which is why the torque
regularisation is about ``g(q0)`` (the gravity torque at the measured state, one reference for
the whole horizon) rather than ``g(q_i)``. For the same reason the model's armature is given
to Crocoddyl through ``DifferentialActionModelFreeFwdDynamics.armature`` on a copy of the
model with zero armature: with the armature in the Pinocchio model, Crocoddyl's ABA ignored it
(a 13 rad/s² difference against ``pin.aba``); this way its accelerations and derivatives equal
Pinocchio's (``pin.computeABADerivatives``) to 1e-12 (the tests check both).

**Status.** ``converged``: ``optimal`` when the solver reports convergence, ``inaccurate``
when it stops at ``max_iter``; ``rti``: ``optimal`` when the one iteration already meets the
stopping threshold, else ``inaccurate``; ``failed`` when the solve raises or returns a
non-finite control (then the command is ``g(q) + F_v q̇`` clipped to the limits). No KKT
residuals (``has_kkt = False``): the extras give the solver's stopping value, iterations,
cost and (CSQP) primal/dual norms.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from toolkit.core.exceptions import OptionError, SolverNotFound
from toolkit.methods.base import Method, Status, TickSolution, check_options
from toolkit.methods.torque.base import TORQUE
from toolkit.methods.torque.frames import require_tangent, skew
from toolkit.model.rigid_body import GRAVITY, build_dynamics_model
from toolkit.model.robot import TOOL_BASE_FRAME, TOOL_TIP_FRAME
from toolkit.problem import Problem

try:
    import crocoddyl
except ImportError:  # the extra rcmkit[peers]
    crocoddyl = None
try:
    import mim_solvers
except ImportError:  # the extra rcmkit[peers]
    mim_solvers = None

INSTALL_HINT = "pip install 'rcmkit[peers]' (crocoddyl>=3.2, mim-solvers>=0.3)"

_DEFAULTS: dict[str, Any] = {
    "N": 10, "stage_dt": 0.01, "mode": "converged", "solver": "box-fddp", "rcm": "cost",
    "w_tip": 1e5, "w_rcm": 1e6, "w_v": 1.0, "w_u": 1e-3, "w_terminal": 10.0,
    "max_iter": 50, "tol": 1e-9, "replan": 1, "friction": True,
}

_ResidualBase: Any = crocoddyl.ResidualModelAbstract if crocoddyl is not None else object
_ResidualDataBase: Any = crocoddyl.ResidualDataAbstract if crocoddyl is not None else object


class TaskResidualData(_ResidualDataBase):
    """Data of :class:`TaskResidual`: its own Pinocchio data."""

    def __init__(self, model: Any, collector: Any):
        _ResidualDataBase.__init__(self, model, collector)
        self.pin_data = model.pin_model.createData()


class TaskResidual(_ResidualBase):
    """Tip position minus its target (3) and the tangent RCM error (2), on q only (RCM only: ``tip=False``).

    Args:
        state: Crocoddyl's ``StateMultibody``; nu: control dimension.
        pin_model: the Pinocchio model (Python) the rows are computed on.
        r_rcm: (3,) trocar; axes: (2, 3) tangent axes in the shaft-start frame.
    """

    def __init__(self, state: Any, nu: int, pin_model: Any, r_rcm: np.ndarray, axes: np.ndarray,
                 tip: bool = True):
        _ResidualBase.__init__(self, state, 5 if tip else 2, nu, True, False, False)
        self.tip = tip
        import pinocchio as pin

        self._pin = pin
        self.pin_model = pin_model
        self.fid_tip = pin_model.getFrameId(TOOL_TIP_FRAME)
        self.fid_shaft = pin_model.getFrameId(TOOL_BASE_FRAME)
        self.r_rcm = np.asarray(r_rcm, dtype=float)
        self.axes = np.asarray(axes, dtype=float)
        self.target = np.zeros(3)
        self.nq_pin = pin_model.nq
        self.nv_pin = pin_model.nv

    def calc(self, data: Any, x: np.ndarray, u: np.ndarray | None = None) -> None:
        """The residual ``(tip - target, e_rcm)`` (or ``e_rcm``) into ``data.r``."""
        pin, m, d = self._pin, self.pin_model, data.pin_data
        pin.forwardKinematics(m, d, x[:self.nq_pin])
        M = pin.updateFramePlacement(m, d, self.fid_shaft)
        e = (self.axes @ M.rotation.T) @ (self.r_rcm - M.translation)
        if self.tip:
            data.r[:3] = pin.updateFramePlacement(m, d, self.fid_tip).translation - self.target
            data.r[3:] = e
        else:
            data.r[:] = e

    def calcDiff(self, data: Any, x: np.ndarray, u: np.ndarray | None = None) -> None:
        """Rx[:, :nv] = (J_T; J_rcm), both from the shaft-start frame's Jacobian.

        The tip is on the same body: ``J_T = J_v - [tip - p]_x J_w`` (world-aligned axes).
        """
        pin, m, d = self._pin, self.pin_model, data.pin_data
        pin.computeJointJacobians(m, d, x[:self.nq_pin])
        M = pin.updateFramePlacement(m, d, self.fid_shaft)
        J6 = pin.getFrameJacobian(m, d, self.fid_shaft, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        W = self.axes @ M.rotation.T
        a = self.r_rcm - M.translation
        nv = self.nv_pin
        Jr = (W @ skew(a)) @ J6[3:] - W @ J6[:3]
        if self.tip:
            tip = pin.updateFramePlacement(m, d, self.fid_tip).translation
            data.Rx[:3, :nv] = J6[:3] - skew(tip - M.translation) @ J6[3:]
            data.Rx[3:, :nv] = Jr
        else:
            data.Rx[:, :nv] = Jr

    def createData(self, collector: Any) -> TaskResidualData:
        """Its data (own ``pin.Data``)."""
        return TaskResidualData(self, collector)


class DdpMpc(Method):
    """Torque-level DDP MPC with Crocoddyl (module docstring).

    Options: ``N`` (stages, default 10: a 0.1 s horizon), ``stage_dt`` [s] (default 0.01, a multiple of dt),
    ``mode`` (``converged`` / ``rti``), ``solver`` (``box-fddp`` / ``csqp``), ``rcm``
    (``cost`` / ``constraint``, the latter with ``csqp``), weights ``w_tip`` [1/m²],
    ``w_rcm`` [1/m²], ``w_v``, ``w_u``, ``w_terminal`` (factor on the task terms of the
    terminal cost), ``max_iter``, ``tol`` (stopping threshold), ``replan`` (ticks), ``friction``.
    """

    name = "ddp-mpc"
    command = TORQUE
    has_kkt = False

    def __init__(self, problem: Problem, **options: Any):
        if crocoddyl is None:
            raise SolverNotFound(f"method '{self.name}' needs Crocoddyl ({INSTALL_HINT})")
        o = check_options(self.name, options, _DEFAULTS)
        super().__init__(problem, **options)
        require_tangent(self.name, problem.rcm_form)
        import pinocchio as pin

        self._pin = pin
        if o["mode"] not in ("converged", "rti"):
            raise OptionError(f"mode must be 'converged' or 'rti', got {o['mode']!r}")
        if o["solver"] not in ("box-fddp", "csqp"):
            raise OptionError(f"solver must be 'box-fddp' or 'csqp', got {o['solver']!r}")
        if o["rcm"] not in ("cost", "constraint"):
            raise OptionError(f"rcm must be 'cost' or 'constraint', got {o['rcm']!r}")
        if o["rcm"] == "constraint" and o["solver"] != "csqp":
            raise OptionError("rcm = 'constraint' needs solver = 'csqp' (mim-solvers)")
        if o["solver"] == "csqp" and mim_solvers is None:
            raise SolverNotFound(f"solver 'csqp' needs mim-solvers ({INSTALL_HINT})")
        N = int(o["N"])
        if N < 1:
            raise OptionError(f"N must be >= 1, got {o['N']!r}")
        h = float(o["stage_dt"])
        ratio = h / problem.dt
        if not (h > 0 and abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1):
            raise OptionError(f"stage_dt must be a positive multiple of dt = {problem.dt:g} s, got {h!r}")
        replan = int(o["replan"])
        if replan < 1:
            raise OptionError(f"replan must be >= 1, got {o['replan']!r}")
        self.o, self.N, self.h, self.replan = o, N, h, replan
        d = problem.dynamics
        dyn = build_dynamics_model(problem.robot, tool_mass=d.tool_mass, armature=tuple(d.armature))
        ms = d.disturbances.mass_scale
        self.dyn = dyn if ms == 1.0 else dyn.scaled(ms)
        model = pin.Model(self.dyn.model)
        model.gravity = pin.Motion(np.array(GRAVITY if d.gravity else (0.0, 0.0, 0.0)), np.zeros(3))
        self.armature = np.asarray(model.armature, dtype=float).copy()
        model.armature[:] = 0.0  # given to Crocoddyl's DAM instead (module docstring)
        self.model = model
        self.data = model.createData()
        self.continuous = bool(model.nq != model.nv)
        self.tau_max = np.asarray(self.dyn.tau_max, dtype=float)
        self.fv = np.asarray(d.friction_viscous, dtype=float) if o["friction"] else np.zeros(self.nq)
        self._build()
        self.xs: list[np.ndarray] | None = None
        self.us: list[np.ndarray] | None = None
        self._plan_tick = 0
        self._K: list[np.ndarray] = []
        self._last_status = Status.OK

    # ------------------------------------------------------------------ the problem
    def _node(self, terminal: bool, first: bool = False) -> tuple[Any, Any]:
        o, nv = self.o, self.model.nv
        state = self.state
        costs = crocoddyl.CostModelSum(state, nv)
        res = TaskResidual(state, nv, self.model, self.problem.r_rcm,
                           np.vstack(self.problem.robot.tangent_axes))
        f = o["w_terminal"] if terminal else 1.0
        rcm_w = 0.0 if o["rcm"] == "constraint" else f * o["w_rcm"]
        act = crocoddyl.ActivationModelWeightedQuad(np.r_[np.full(3, f * o["w_tip"]), np.full(2, rcm_w)])
        costs.addCost("task", crocoddyl.CostModelResidual(state, act, res), 1.0)
        vel = crocoddyl.ActivationModelWeightedQuad(np.r_[np.zeros(state.ndx - nv), np.ones(nv)])
        costs.addCost("v", crocoddyl.CostModelResidual(
            state, vel, crocoddyl.ResidualModelState(state, state.zero(), nv)), float(o["w_v"]))
        if not terminal:
            costs.addCost("u", crocoddyl.CostModelResidual(
                state, crocoddyl.ResidualModelControl(state, np.zeros(nv))), float(o["w_u"]))
        constraints = None
        if o["solver"] == "csqp":
            constraints = crocoddyl.ConstraintModelManager(state, nv)
            if not terminal:
                constraints.addConstraint("tau", crocoddyl.ConstraintModelResidual(
                    state, crocoddyl.ResidualModelControl(state, nv), -self.tau_max, self.tau_max))
            if o["rcm"] == "constraint" and not first:  # x_0 is the measured state: no row on it
                rc = TaskResidual(state, nv, self.model, self.problem.r_rcm,
                                  np.vstack(self.problem.robot.tangent_axes), tip=False)
                constraints.addConstraint("rcm", crocoddyl.ConstraintModelResidual(
                    state, rc, np.zeros(2), np.zeros(2)))
        actuation = crocoddyl.ActuationModelFull(state)
        if constraints is None:
            dam = crocoddyl.DifferentialActionModelFreeFwdDynamics(state, actuation, costs)
        else:
            dam = crocoddyl.DifferentialActionModelFreeFwdDynamics(state, actuation, costs, constraints)
        dam.armature = self.armature
        iam = crocoddyl.IntegratedActionModelEuler(dam, 0.0 if terminal else self.h)
        if not terminal:
            iam.u_lb = -self.tau_max
            iam.u_ub = self.tau_max
        return iam, res

    def _build(self) -> None:
        self.state = crocoddyl.StateMultibody(self.model)
        nodes = [self._node(False, i == 0) for i in range(self.N)]
        term, res_t = self._node(True)
        self.running = [n[0] for n in nodes]
        self.terminal = term
        self.task_res = [n[1] for n in nodes] + [res_t]
        self.u_res = [m.differential.costs.costs["u"].cost.residual for m in self.running]
        x0 = np.zeros(self.state.nx)
        self.ocp = crocoddyl.ShootingProblem(x0, self.running, self.terminal)
        if self.o["solver"] == "csqp":
            s = mim_solvers.SolverCSQP(self.ocp)
            s.termination_tolerance = float(self.o["tol"])
            s.eps_abs = 1e-8
            s.eps_rel = 0.0
        else:
            s = crocoddyl.SolverBoxFDDP(self.ocp)
            s.th_stop = float(self.o["tol"])
        self.solver = s

    def state_vector(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Crocoddyl's state (Pinocchio configuration of q, v)."""
        x = self.problem.robot.pin_configuration(q) if self.continuous else np.asarray(q, dtype=float)
        return np.concatenate([x, np.asarray(v, dtype=float)])

    def set_references(self, t: float, q: np.ndarray) -> None:
        """Tip targets X_d(t + i h) (i = 0..N) and the torque reference g(q) of this solve."""
        times = t + self.h * np.arange(self.N + 1)
        span = self.problem.trajectory.span
        X = self.problem.trajectory.sample(np.minimum(times, span))
        for r, x in zip(self.task_res, X):
            r.target = x
        g = self._pin.computeGeneralizedGravity(self.model, self.data,
                                                self.state_vector(q, np.zeros(self.nq))[:self.model.nq])
        for r in self.u_res:
            r.reference = g

    # ------------------------------------------------------------------ solving
    def solve(self, t: float, q: np.ndarray, v: np.ndarray, maxiter: int,
              warm: tuple[list[np.ndarray], list[np.ndarray]] | None = None) -> bool:
        """Solve the horizon from the measured (q, v) at t; True if the solver converged."""
        x0 = self.state_vector(q, v)
        self.ocp.x0 = x0
        self.set_references(t, q)
        if warm is None:
            g = self.u_res[0].reference
            xs = [x0.copy() for _ in range(self.N + 1)]
            us = [g.copy() for _ in range(self.N)]
        else:
            xs, us = warm
            xs[0] = x0
        return bool(self.solver.solve(xs, us, int(maxiter), False))

    def _shifted(self, ticks: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The previous solution interpolated ``ticks`` control ticks later (module docstring)."""
        assert self.xs is not None and self.us is not None
        s = ticks * self.problem.dt / self.h
        X = np.asarray(self.xs)
        U = np.asarray(self.us)
        idx = np.arange(self.N + 1) + s
        lo = np.minimum(np.floor(idx).astype(int), self.N)
        hi = np.minimum(lo + 1, self.N)
        w = (idx - np.floor(idx))[:, None]
        xs = (1 - w) * X[lo] + w * X[hi]
        iu = idx[:-1]
        lu = np.minimum(np.floor(iu).astype(int), self.N - 1)
        hu = np.minimum(lu + 1, self.N - 1)
        wu = (iu - np.floor(iu))[:, None]
        us = (1 - wu) * U[lu] + wu * U[hu]
        return [x.copy() for x in xs], [u.copy() for u in us]

    def reset(self, q0: np.ndarray) -> None:
        """Converge the first plan at the start state (before t = 0); RTI then iterates from it."""
        self.xs = self.us = None
        t0 = float(self.problem.times()[0])
        ok = self.solve(t0, q0, np.zeros(self.nq), int(self.o["max_iter"]))
        self._keep(0)
        self._last_status = Status.OPTIMAL if ok else Status.INACCURATE

    def _keep(self, k: int, xs: list[np.ndarray] | None = None, us: list[np.ndarray] | None = None) -> None:
        s = self.solver
        self.xs = xs if xs is not None else [np.array(x) for x in s.xs]
        self.us = us if us is not None else [np.array(u) for u in s.us]
        self._K = [np.array(K) for K in s.K]
        self._plan_tick = k

    def _stop_value(self) -> float:
        """The solver's own convergence measure: FDDP's stopping criterion, CSQP's KKT norm."""
        s = self.solver
        return float(s.KKT) if self.o["solver"] == "csqp" else float(s.stop)

    def _fallback(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        x = self.state_vector(q, v)[:self.model.nq]
        g = self._pin.computeGeneralizedGravity(self.model, self.data, x)
        return np.clip(g + self.fv * v, -self.tau_max, self.tau_max)

    def _step(self, k: int, t: float, q: np.ndarray, qdot: np.ndarray) -> TickSolution:  # type: ignore[override]
        q = np.asarray(q, dtype=float)
        v = np.asarray(qdot, dtype=float)
        since = k - self._plan_tick
        if self.xs is not None and k > 0 and since < self.replan:
            j = min(int(since * self.problem.dt / self.h), self.N - 1)
            dx = self.state.diff(self.xs[j], self.state_vector(q, v))
            u = self.us[j] - self._K[j] @ dx  # type: ignore[index]
            return TickSolution(x=u + self.fv * v, status=self._last_status,
                                extras={"replanned": False})
        t0 = time.perf_counter()
        warm = self._shifted(since) if self.xs is not None else None
        rti = self.o["mode"] == "rti"
        try:
            ok = self.solve(t, q, v, 1 if rti else int(self.o["max_iter"]), warm)
        except Exception as e:  # noqa: BLE001 - a solver fault is a failed tick
            return TickSolution(x=self._fallback(q, v), status=Status.FAILED,
                                extras={"error": f"{type(e).__name__}: {e}", "replanned": True})
        st = time.perf_counter() - t0
        s = self.solver
        # copy the solution out now: an element of the solver's xs/us properties is a view
        # into a temporary vector (reading it after the statement reads freed memory)
        xs = [np.array(x) for x in s.xs]
        us = [np.array(u) for u in s.us]
        u0 = us[0]
        extras: dict[str, Any] = {"replanned": True, "iterations": int(s.iter), "cost": float(s.cost),
                                  "stop": self._stop_value(), "solver": self.o["solver"]}
        if self.o["solver"] == "csqp":
            extras.update(norm_primal=float(s.norm_primal), norm_dual=float(s.norm_dual))
        if not (np.all(np.isfinite(u0)) and all(np.all(np.isfinite(x)) for x in xs)):
            self.xs = None
            return TickSolution(x=self._fallback(q, v), status=Status.FAILED, solve_time=st,
                                extras={**extras, "error": "non-finite solution"})
        self._keep(k, xs, us)
        if rti:
            ok = self._stop_value() <= float(self.o["tol"])
        status = Status.OPTIMAL if ok else Status.INACCURATE
        self._last_status = status
        return TickSolution(x=u0 + self.fv * v, status=status, solve_time=st, extras=extras)

    def meta(self) -> dict[str, Any]:
        """Library versions, solver, horizon, weights, the model."""
        m = super().meta()
        m.update({"command": "torque", "library": "crocoddyl",
                  "library_version": getattr(crocoddyl, "__version__", None),
                  "mim_solvers": mim_solvers is not None and self.o["solver"] == "csqp",
                  "horizon": {"N": self.N, "stage_dt": self.h}, "mode": self.o["mode"],
                  "solver": self.o["solver"], "rcm": self.o["rcm"],
                  "model": {"mass_scale": self.dyn.mass_scale, "armature": self.armature.tolist(),
                            "friction_fed_forward": self.fv.tolist(),
                            "tau_limit": self.tau_max.tolist()}})
        return m


class DdpMpcRti(DdpMpc):
    """``ddp-mpc-rti``: :class:`DdpMpc` with ``mode = "rti"`` by default."""

    name = "ddp-mpc-rti"

    def __init__(self, problem: Problem, **options: Any):
        options.setdefault("mode", "rti")
        super().__init__(problem, **options)


def methods() -> dict[str, Callable[..., Method]]:
    """``ddp-mpc`` and ``ddp-mpc-rti`` when Crocoddyl is installed."""
    if crocoddyl is None:
        return {}
    return {"ddp-mpc": DdpMpc, "ddp-mpc-rti": DdpMpcRti}


def unavailable() -> dict[str, str]:
    """The methods of this module that cannot run here, with the install hint."""
    return {} if crocoddyl is not None else {"ddp-mpc": INSTALL_HINT, "ddp-mpc-rti": INSTALL_HINT}
