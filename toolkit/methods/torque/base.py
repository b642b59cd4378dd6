r"""The tick data of task-space inverse dynamics: Pinocchio's M, h, the task rows and the bounds.

Shared by :mod:`toolkit.methods.torque.tsid` (one weighted QP) and :mod:`toolkit.methods.torque.hqp`
(a strict-priority cascade). Both are **torque methods** (``Method.command = torque``): at tick
k, with the measured joint angles ``q`` and velocity ``q̇`` (the plant's), they choose a joint
acceleration ``q̈`` and command the inverse-dynamics torque

.. math::  \tau = M(q) \ddot q + h(q, \dot q) + F_v \dot q,

``M`` from ``pin.crba`` (armature included), ``h`` = Coriolis, centrifugal and gravity torques
from ``pin.nonLinearEffects``, on the method's model of the arm: the dynamic regime's chain +
tool body (:func:`toolkit.model.rigid_body.build_dynamics_model` with the problem's tool mass
and armature; every mass times the problem's ``mass_scale`` under model mismatch, as the
compliance controller's model), and ``F_v`` the problem's viscous friction (``friction``
option; the plant's assumed value, as the compliance controller's friction feed-forward).
The decision variable is ``q̈`` alone (n); ``τ`` follows from it, so the torque limits are
rows on ``q̈``. The incision spring is not in the model: it acts as a disturbance.

**Tasks** (rows of :mod:`toolkit.methods.torque.frames`, accelerations):

* T1, tip, PD on the path: ``J_T q̈ = b_1``,
  ``b_1 = Ẍ_d + K_d (Ẋ_d - J_T q̇) + K_p (X_d - f_1(q)) - J̇_T q̇``;
* T2, RCM (tangent form): ``J_rcm q̈ = b_2``, ``b_2 = -K_{d,r} J_rcm q̇ - K_{p,r} e_rcm - J̇_rcm q̇``;
* T3, posture and manipulability: ``q̈ = b_3``, ``b_3 = K_{d,3} (k_μ ∇log μ - q̇) + K_{p,3} (q_0 - q)``:
  the joint velocity is driven to the velocity-level T3 direction ``k_μ ∇log μ``
  (``k_μ`` default ``h0 / h1`` of the problem's weights, the matched T3 gain of DESIGN §9;
  ``∇log μ`` by CasADi AD of the toolkit's kinematics), with an optional posture spring.

**Bounds.** Joint positions and velocities become bounds on ``q̈`` through a model of the
tick (:meth:`TaskSpaceID.predict`): the torque ``τ(q̈)`` held over ``dt`` and integrated as the
problem's plant integrates it (``physics_dt`` sub-steps of its integrator, the effort limits,
the viscous friction ``F_v`` assumed), on the method's model, from the measured (q, q̇). It
gives the next velocity and the tick-mean velocity ``w = (q⁺ - q) / dt`` as

.. math::  \dot q^+ = \dot q + dt\, \ddot q + d_v, \qquad
           w = \dot q + \kappa\, dt\, \ddot q + d_q / dt,

``κ = (n_s + 1) / (2 n_s)`` for semi-implicit Euler with ``n_s`` sub-steps (1/2 for RK4) and the
drifts ``d_v``, ``d_q`` what the held torque adds beyond a constant acceleration (the change of
M, h and the friction over the tick), taken at a guess of ``q̈`` (the previous tick's) and
retaken at the solution, with a new solve, while they move by more than :data:`DRIFT_TOL` at a
solution on or near a bound (:meth:`TaskSpaceID.refine`, at most :data:`MAX_SOLVES` solves).
The bounds, per joint, with ``ρ = 1 - dt / T`` (``T`` = ``limit_horizon``, default ``10 dt``):

* the velocity limit on the next velocity: ``q̇⁺ <= q̇_max + ρ max(0, q̇ - q̇_max)`` (and the
  mirror bound below): from inside the limit, the next velocity stays inside it; a velocity
  already beyond it (after a disturbance) keeps at most ``ρ`` of its excess, so it is brought
  back with the time constant ``T`` instead of in one tick, which would ask for more torque
  than the limits give as soon as the excess is a few tenths of a rad/s;
* the position limits on the tick-mean velocity: the toolkit's joint-limit barrier
  ``w <= α (q_max - q)`` (relaxed as above when ``q̇`` is beyond it), and the limit itself,
  ``q⁺ <= q_max`` (a state already beyond it keeps at most ``ρ`` of its excess). As in the
  kinematic regime (q⁺ = q + dt q̇), the barrier gives ``q_max - q⁺ >= (1 - α dt)(q_max - q)``.

What the tick model missed on the previous tick (the measured velocity minus the one it
expected from the torque it sent: the incision spring, a mass mismatch, a delay) is added to
``d_v`` (and ``κ dt`` times it to ``d_q``), a one-tick-old estimate of an unmodelled
generalised force (``dist_v``; only when the previous call was the tick just before). A tick
whose bounds cannot be met within the torque limits is infeasible (the status says so and the
fallback acts); what the estimate cannot follow (a disturbance that changes within a tick,
sensor noise, a delay) can still move the plant beyond a limit, which the run's statuses then
record (:func:`toolkit.sim.dynamics.run.dynamic_series`). Torque limits:
``-m τ_max - h - F_v q̇ <= M q̈ <= m τ_max - h - F_v q̇`` (``m`` = ``torque_margin``, τ_max
the URDF effort).
"""

from __future__ import annotations

from typing import Any, ClassVar

import casadi as ca
import numpy as np

from toolkit.core.exceptions import OptionError
from toolkit.methods.base import CommandKind, Method
from toolkit.methods.torque.frames import FrameTasks, require_tangent
from toolkit.model.rigid_body import GRAVITY, build_dynamics_model
from toolkit.problem import Problem
from toolkit.problem.dynamics import Integrator

TORQUE = CommandKind.TORQUE
#: [rad/s] Largest error of the tick model's drift at a solution on or near a joint-limit
#: bound before the bounds are retaken there (:meth:`TaskSpaceID.refine`): 1 % of the
#: hard-limit tolerance, so that a held bound stays held to it.
DRIFT_TOL = 1e-8
#: [rad/s] A solution whose next velocities are farther than this from every bound is not
#: re-predicted (the drift's change over one tick is of order dt^2/2 |da/dq̇| |Δq̈|: 1e-2 rad/s
#: would take a change of q̈ of hundreds of rad/s² between guess and solution).
FAR_FROM_BOUNDS = 1e-2
#: Most solves per tick (the first plus the refinements of :meth:`TaskSpaceID.refine`).
MAX_SOLVES = 4

#: Options every task-space inverse-dynamics method takes (see :class:`TaskSpaceID`).
COMMON_DEFAULTS: dict[str, Any] = {
    "kp_tip": 900.0, "kd_tip": 60.0, "kp_rcm": 900.0, "kd_rcm": 60.0,
    "kd_post": 10.0, "kp_post": 0.0, "k_mu": None, "limit_horizon": None,
    "torque_margin": 1.0, "friction": True, "solver": "proxqp", "eps": 1e-9,
    "status_tol": 1e-6, "max_iter": None, "compile": True,
}


def _positive(name: str, v: Any, zero: bool = True) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise OptionError(f"{name} must be a number, got {v!r}") from None
    if not np.isfinite(f) or f < 0 or (f == 0 and not zero):
        raise OptionError(f"{name} must be {'>= 0' if zero else '> 0'}, got {v!r}")
    return f


class TaskSpaceID(Method):
    """Base of the task-space inverse-dynamics methods (module docstring): the tick data.

    Options (:data:`COMMON_DEFAULTS`): ``kp_tip`` [1/s²], ``kd_tip`` [1/s] (T1 PD),
    ``kp_rcm``, ``kd_rcm`` (T2 PD), ``kd_post`` [1/s], ``kp_post`` [1/s²] (T3), ``k_mu`` (T3
    velocity gain, default h0/h1), ``limit_horizon`` [s] (>= dt, default 10 dt: the time
    constant with which a state beyond a limit is brought back), ``torque_margin`` (fraction
    of the effort limits, default 1), ``friction`` (feed the viscous friction
    forward, default True), ``solver`` (``proxqp`` or ``daqp``), ``eps`` (solver tolerance),
    ``status_tol`` (KKT residual of an ``optimal`` tick), ``max_iter``, ``compile`` (compile
    the CasADi reference Function).
    """

    command = TORQUE
    has_kkt = True
    extra_defaults: ClassVar[dict[str, Any]] = {}

    def __init__(self, problem: Problem, **options: Any):
        from toolkit.methods.base import check_options

        o = check_options(self.name, options, {**COMMON_DEFAULTS, **self.extra_defaults})
        super().__init__(problem, **options)
        require_tangent(self.name, problem.rcm_form)
        import pinocchio as pin

        self._pin = pin
        self.o = o
        for key in ("kp_tip", "kd_tip", "kp_rcm", "kd_rcm", "kd_post", "kp_post"):
            o[key] = _positive(key, o[key])
        w = problem.qp_params
        self.k_mu = (float(w.h0) / float(w.h1) if w.h1 else 0.0) if o["k_mu"] is None \
            else _positive("k_mu", o["k_mu"])
        self.dt = float(problem.dt)
        self.T = 10.0 * self.dt if o["limit_horizon"] is None else _positive(
            "limit_horizon", o["limit_horizon"], zero=False)
        if self.T < self.dt:
            raise OptionError(f"limit_horizon must be >= dt ({self.dt:g} s), got {self.T:g}")
        margin = _positive("torque_margin", o["torque_margin"], zero=False)
        d = problem.dynamics
        dyn = build_dynamics_model(problem.robot, tool_mass=d.tool_mass, armature=tuple(d.armature))
        ms = d.disturbances.mass_scale
        self.dyn = dyn if ms == 1.0 else dyn.scaled(ms)
        self.model = pin.Model(self.dyn.model)
        self.model.gravity = pin.Motion(np.array(GRAVITY if d.gravity else (0.0, 0.0, 0.0)),
                                        np.zeros(3))
        self.data = self.model.createData()
        self._pdata = self.model.createData()
        self.frames = FrameTasks(self.model, problem.robot, problem.r_rcm)
        n = self.nq
        self.tau_lim = margin * np.asarray(self.dyn.tau_max, dtype=float)
        fv = np.asarray(d.friction_viscous, dtype=float)
        self.fv = fv if o["friction"] else np.zeros(n)
        # the tick model of the limit bounds: the problem's plant integration of a held torque
        pc = d.plant_config(problem.dt).validated(n)
        self._fv_plant = fv
        self._h, self._n_sub = float(pc.physics_dt), int(pc.substeps)
        self._rk4 = pc.integrator is Integrator.RK4
        self._kappa = 0.5 if self._rk4 else (self._n_sub + 1) / (2.0 * self._n_sub)
        self._tau_sat = np.asarray(self.dyn.tau_max, dtype=float)
        self._qdd_guess = np.zeros(n)
        self.dist_v = np.zeros(n)
        self._expect: tuple[float, np.ndarray] | None = None
        self.drift_v = np.zeros(n)
        self.drift_q = np.zeros(n)
        self._q = np.zeros(n)
        self._v = np.zeros(n)
        self._t = 0.0
        self.q_post = np.asarray(problem.q0, dtype=float).copy()
        self._tril = np.tril_indices(n, -1)
        self._refs: Any = None
        # per-tick data (filled in place by tick_data)
        self.M = np.zeros((n, n))
        self.hh = np.zeros(n)
        self.b1 = np.zeros(3)
        self.b2 = np.zeros(2)
        self.b3 = np.zeros(n)
        self.lb = np.zeros(n)
        self.ub = np.zeros(n)
        self.tl = np.zeros(n)
        self.tu = np.zeros(n)
        self.mu = 0.0

    # ------------------------------------------------------------------ set-up
    def _reference_function(self) -> Any:
        """Compiled (q, t) -> ∇log μ (n,), μ, X_d, Ẋ_d, Ẍ_d (3,) (CasADi AD of the toolkit's models)."""
        from toolkit.core.cache import FastFunction
        from toolkit.model.kinematics import Kinematics

        kin = Kinematics(self.problem.robot)
        t = ca.SX.sym("t")
        X = self.problem.trajectory.expr(t)
        Xd = ca.jacobian(X, t)
        Xdd = ca.jacobian(Xd, t)
        f = ca.Function("tsid_refs", [kin.q, t],
                        [ca.densify(kin.grad_logmu), ca.densify(kin.mu), ca.densify(X),
                         ca.densify(Xd), ca.densify(Xdd)],
                        ["q", "t"], ["grad_logmu", "mu", "X", "Xd", "Xdd"])
        return FastFunction(f, compile=bool(self.o["compile"]))

    def _prepare(self) -> None:
        if self._refs is None:
            self._refs = self._reference_function()

    def reset(self, q0: np.ndarray) -> None:
        """The posture target is the start configuration; the drift guess starts at q̈ = 0."""
        self.q_post = np.asarray(q0, dtype=float).copy()
        self._qdd_guess = np.zeros(self.nq)
        self._expect = None
        self.dist_v[:] = 0.0

    # ------------------------------------------------------------------ per tick
    def tick_data(self, t: float, q: np.ndarray, v: np.ndarray) -> None:
        """Fill M, h + F_v q̇ (``hh``), the task rows (``frames``, b1, b2, b3), the bounds."""
        if self._refs is None:
            self._refs = self._reference_function()
        span = self.problem.trajectory.span
        if t > span + 1e-9:
            raise OptionError(f"t = {t:.6g} s is past the end of the recorded path ({span:.6g} s)")
        pin, model, data, o = self._pin, self.model, self.data, self.o
        x = self.frames.configuration(q)
        M = pin.crba(model, data, x)
        self.M[:] = M
        self.M[self._tril] = self.M.T[self._tril]
        self.hh[:] = pin.nonLinearEffects(model, data, x, v)
        self.hh += self.fv * v
        fr = self.frames
        fr.update(q, v)
        r = self._refs(q, np.array([t]))
        self.mu = float(r["mu"])
        self.b1[:] = (r["Xdd"] + o["kd_tip"] * (r["Xd"] - fr.tip_velocity)
                      + o["kp_tip"] * (r["X"] - fr.tip) - fr.tip_drift)
        self.b2[:] = -o["kd_rcm"] * (fr.J_rcm @ v) - o["kp_rcm"] * fr.e_rcm - fr.rcm_drift
        self.b3[:] = o["kd_post"] * (self.k_mu * r["grad_logmu"] - v)
        if o["kp_post"]:
            self.b3 += o["kp_post"] * (self.q_post - q)
        self.tl[:] = -self.tau_lim - self.hh
        self.tu[:] = self.tau_lim - self.hh
        self._q[:] = q
        self._v[:] = v
        self._t = float(t)
        # what the last tick's model missed (the tick just before this one only)
        ex = self._expect
        self.dist_v[:] = 0.0
        if ex is not None and abs(t - ex[0]) <= 1e-9 * max(1.0, abs(t)):
            self.dist_v[:] = v - ex[1]
        self._expect = None
        self.limit_bounds(self._qdd_guess)

    # ------------------------------------------------------------------ limit bounds
    def predict(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's state after one tick of the held torque ``tau`` from this tick's (q, q̇).

        The plant's integration (module docstring): ``physics_dt`` sub-steps of the problem's
        integrator, the torque clipped to the effort limits, the viscous friction assumed.
        """
        pin, model, data = self._pin, self.model, self._pdata
        cfg, fv, h = self.dyn.configuration, self._fv_plant, self._h
        tau = np.clip(tau, -self._tau_sat, self._tau_sat)
        q, v = self._q.copy(), self._v.copy()

        def acc(q: np.ndarray, v: np.ndarray) -> np.ndarray:
            return pin.aba(model, data, cfg(q), v, tau - fv * v)
        for _ in range(self._n_sub):
            if not self._rk4:
                v = v + h * acc(q, v)
                q = q + h * v
                continue
            k1q, k1v = v, acc(q, v)
            k2q, k2v = v + 0.5 * h * k1v, acc(q + 0.5 * h * k1q, v + 0.5 * h * k1v)
            k3q, k3v = v + 0.5 * h * k2v, acc(q + 0.5 * h * k2q, v + 0.5 * h * k2v)
            k4q, k4v = v + h * k3v, acc(q + h * k3q, v + h * k3v)
            q = q + (h / 6.0) * (k1q + 2 * k2q + 2 * k3q + k4q)
            v = v + (h / 6.0) * (k1v + 2 * k2v + 2 * k3v + k4v)
        return q, v

    def drift(self, qdd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(d_v, d_q)`` at ``qdd``: the held torque's drift, plus the last tick's model error.

        What ``τ(q̈)`` held over the tick adds beyond a constant acceleration (module docstring).
        """
        dt, kdt = self.dt, self._kappa * self.dt
        qn, vn = self.predict(self.torque(qdd))
        dv = vn - self._v - dt * qdd + self.dist_v
        dq = qn - self._q - dt * self._v - kdt * dt * qdd + kdt * self.dist_v
        return dv, dq

    def limit_bounds(self, qdd0: np.ndarray,
                     drift: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """The joint-limit bounds on q̈ (``lb``, ``ub``) with the tick's drift taken at ``qdd0``.

        ``drift``: that drift (:meth:`drift`), when the caller has it already.
        """
        p, dt, q, v = self.problem, self.dt, self._q, self._v
        self.drift_v[:], self.drift_q[:] = self.drift(qdd0) if drift is None else drift
        keep = 1.0 - dt / self.T

        def lower(bound: np.ndarray, now: np.ndarray) -> np.ndarray:
            return bound - keep * np.maximum(0.0, bound - now)

        def upper(bound: np.ndarray, now: np.ndarray) -> np.ndarray:
            return bound + keep * np.maximum(0.0, now - bound)
        vmax, a = p.qd_max, float(p.alpha)
        lo_v, hi_v = lower(-vmax, v), upper(vmax, v)
        # the tick-mean velocity: the alpha barrier, and the position limit itself
        hi_p = np.minimum(upper(a * (p.q_max - q), v), (upper(p.q_max, q) - q) / dt)
        lo_p = np.maximum(lower(a * (p.q_min - q), v), (lower(p.q_min, q) - q) / dt)
        kdt = self._kappa * dt
        wq = v + self.drift_q / dt
        np.maximum((lo_v - v - self.drift_v) / dt, (lo_p - wq) / kdt, out=self.lb)
        np.minimum((hi_v - v - self.drift_v) / dt, (hi_p - wq) / kdt, out=self.ub)

    def refine(self, qdd: np.ndarray) -> bool:
        """Re-take the drift at the solution ``qdd`` if the bounds' one was off where it matters.

        The drift's change [rad/s] (the next velocity's, and the tick-mean velocity's) between
        the guess and ``qdd`` is the error of the bounds at ``qdd``; when it exceeds
        :data:`DRIFT_TOL` and ``qdd`` is within that error of a bound, the bounds are refilled
        with the drift at ``qdd`` and True returned (solve again); else False. A solution
        farther than :data:`FAR_FROM_BOUNDS` from every bound is not re-predicted.
        """
        dt = self.dt
        margin = float(np.min(np.minimum(qdd - self.lb, self.ub - qdd))) * self._kappa * dt
        if margin > FAR_FROM_BOUNDS:
            return False
        dv, dq = self.drift(qdd)
        change = float(max(np.max(np.abs(dv - self.drift_v)), np.max(np.abs(dq - self.drift_q)) / dt))
        if change <= DRIFT_TOL or margin > 2.0 * change:
            return False
        self.limit_bounds(qdd, (dv, dq))  # the drift just taken: no second prediction
        return True

    def remember(self, qdd: np.ndarray | None, tau: np.ndarray) -> None:
        """End of the tick: the next tick's drift guess and the velocity the model expects.

        The guess is this tick's q̈ (zero without one); the expected velocity is the model's
        next velocity under the command ``tau``, against which the next tick measures what
        the model missed (``dist_v``).
        """
        if qdd is None:
            self._qdd_guess[:] = 0.0
        else:
            self._qdd_guess[:] = qdd
        self._expect = (self._t + self.dt, self.predict(tau)[1])

    def torque(self, qdd: np.ndarray) -> np.ndarray:
        """``τ = M q̈ + h + F_v q̇`` of the current tick."""
        return self.M @ qdd + self.hh

    def hold_torque(self) -> np.ndarray:
        """The last-resort command: q̈ = 0 (``h + F_v q̇``), clipped to the effort limits."""
        return np.clip(self.hh, -self.tau_lim, self.tau_lim)

    def task_extras(self, qdd: np.ndarray) -> dict[str, float]:
        """How far ``q̈`` is from each task's acceleration (infinity norms)."""
        fr = self.frames
        return {"tip_acc_residual": float(np.max(np.abs(fr.J @ qdd - self.b1))),
                "rcm_acc_residual": float(np.max(np.abs(fr.J_rcm @ qdd - self.b2))),
                "mu": self.mu}

    def meta(self) -> dict[str, Any]:
        """Options, the model (masses, armature, friction fed forward), the laws."""
        m = super().meta()
        m.update({"command": "torque", "decision_variable": "qdd (n); tau = M qdd + h + F_v qdot",
                  "model": {"mass_scale": self.dyn.mass_scale, "tool_mass": self.dyn.tool.mass,
                            "armature": self.dyn.armature.tolist(),
                            "friction_fed_forward": self.fv.tolist(),
                            "tau_limit": self.tau_lim.tolist()},
                  "k_mu": self.k_mu, "limit_horizon_s": self.T, "solver": self.o["solver"],
                  "pinocchio_version": self._pin.__version__})
        return m
