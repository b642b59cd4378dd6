"""The dynamic regime's plant for the one closed loop: the rigid-body arm, its controller, its sensor.

:class:`RigidBodyPlant` is the :class:`toolkit.sim.plant.Plant` of ``Regime.DYNAMIC``;
:func:`toolkit.sim.plant.drive` runs it. Tick k (time t_k = k dt), with the plant's true
state (q_k, v_k):

1. the sensor reports ``q_meas = q_k + n_k`` (``n_k`` white Gaussian, off by default) and the
   plant's velocity ``v_k`` (position noise only);
2. a **velocity** method returns ``qdot_ref(k)`` from ``q_seen = q_ref(k)`` (feedback
   ``reference``, the default) or ``q_meas`` (feedback ``measured``); a **torque** method
   returns ``tau_cmd(k)`` from ``(q_meas, v_k)`` and step 3 is skipped;
3. the controller computes ``tau_cmd(k)`` from (q_meas, v_k, q_ref(k), qdot_ref(k)) and, when
   its feed-forward is on, ``qddot_ref(k)``: the per-tick jump of the piecewise-constant
   command, the discrete reference's own acceleration, ``(qdot_ref(k) - qdot_ff(k-1)) / dt``
   with ``qdot_ff(-1) = qdot(0)`` (the reference starts from the plant's state, as
   ``q_ref(0) = q(0)``), limited per joint to :data:`FEEDFORWARD_ACCEL_MAX`: a larger jump (the
   start step of a method whose first commands are far from the plant's rest) is fed forward at
   that rate over as many ticks as it takes (``qdot_ff`` catches up with ``qdot_ref``), so
   that the first ticks' inertia torque does not spike; a smooth command's jump is below the
   limit and fed as it is (``qdot_ff = qdot_ref``). Not stored: it follows from ``qdot_ref`` and
   ``qdot(0)``; then
   the plan advances from the state the method saw: ``q_ref(k+1) = q_ref(k) + dt qdot_ref(k)``
   (feedback ``reference``) or ``q_meas(k) + dt qdot_ref(k)`` (feedback ``measured``,
   :mod:`toolkit.problem.dynamics`);
4. the plant applies ``tau_cmd(k - delay)`` (saturated) over the tick, by physics sub-steps
   (:class:`toolkit.sim.dynamics.plant.RigidBodyPhysics`, or the same tick compiled,
   :mod:`toolkit.sim.dynamics.compiled`).

The series follow the kinematic simulator's convention: states (``t``, ``q``, ``qdot``,
``q_ref``, ``incision_force``) have N + 1 rows, per-tick arrays (``q_measured``, ``qdot_ref``,
``tau``, ``tau_cmd``, ``saturated``) N rows. A torque method's run has no ``q_ref`` /
``qdot_ref`` (it has no joint plan; they are absent, not filled with the measured state).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from toolkit.core.exceptions import DynamicsError
from toolkit.core.params import Compliance, RcmForm
from toolkit.model.kinematics import Kinematics
from toolkit.model.rigid_body import (
    DEFAULT_TOOL_MASS,
    DynamicsModel,
    build_dynamics_model,
    default_friction_viscous,
)
from toolkit.model.robot import Robot
from toolkit.problem.dynamics import Disturbances, PlantConfig, Regime
from toolkit.sim.dynamics.compiled import BACKENDS, CompiledTick, backend_default, unsupported
from toolkit.sim.dynamics.controller import ComplianceController, ControlMode, Feedforward, Projector
from toolkit.sim.dynamics.plant import RigidBodyPhysics
from toolkit.sim.plant import StopRule, as_command, drive

#: ``method_step(k, t, q_seen)`` (velocity) or ``(k, t, q_meas, v)`` (torque): a command or a
#: ``TickSolution``-like object with it in ``x``.
MethodStep = Callable[..., Any]


@dataclass
class DynamicRun:
    """Arrays of a dynamic-regime run (see the module docstring for the row conventions).

    Attributes:
        series: ``t`` (N+1,), ``q``, ``qdot`` (N+1, n) true plant state (joint angles),
            ``q_ref`` (N+1, n), ``q_measured`` (N, n), ``qdot_ref`` (N, n), ``tau`` (N, n)
            applied [N m], ``tau_cmd`` (N, n) commanded, ``saturated`` (N, n) bool,
            ``incision_force`` (N+1, 3) [N].
        meta: the ``dynamics`` meta object (physics, model, tool, disturbances, controller).
        wall_time: [s] spent in the loop.
    """

    series: dict[str, np.ndarray]
    meta: dict[str, Any]
    wall_time: float = 0.0

    def summary(self) -> dict[str, Any]:
        """Torque and incision figures: max |tau| per joint, saturated ticks, incision max/RMS."""
        s = self.series
        f = np.linalg.norm(s["incision_force"], axis=1)
        tau = np.abs(s["tau"])
        return {"tau_abs_max": tau.max(axis=0).tolist() if len(tau) else [],
                "tau_abs_max_nm": float(tau.max()) if len(tau) else 0.0,
                "saturated_ticks": int(np.any(s["saturated"], axis=1).sum()),
                "saturated_joint_ticks": int(s["saturated"].sum()),
                "incision_force_max": float(f.max()), "incision_force_rms": float(np.sqrt(np.mean(f ** 2)))}


@dataclass
class DynamicSetup:
    """A plant and its controller, built consistently (see :func:`build_setup`)."""

    plant: RigidBodyPhysics
    controller: ComplianceController
    nominal: DynamicsModel
    urdf: str
    disturbances: Disturbances = field(default_factory=Disturbances)

    def meta(self) -> dict[str, Any]:
        """The run's ``dynamics`` meta object."""
        cfg = self.plant.config
        d = cfg.as_dict()
        d.update({
            "urdf": self.urdf,
            "robot_urdf": self.nominal.robot.urdf_path,
            "armature": self.nominal.armature.tolist(),
            "tau_max": self.nominal.tau_max.tolist(),
            "body_masses": self.nominal.body_masses.tolist(),
            "tool": self.nominal.tool.as_dict(),
            "tool_mass": self.nominal.tool.mass,
            "disturbances": self.disturbances.as_dict(),
            "feedforward": str(self.controller.feedforward),
            "controller": self.controller.meta(),
        })
        return d


def build_setup(
    robot: Robot, r_rcm: np.ndarray, *, rcm_form: RcmForm | str = RcmForm.TANGENT,
    config: PlantConfig | None = None, disturbances: Disturbances | None = None,
    gains: Compliance | None = None, mode: ControlMode | str = ControlMode.HIERARCHY,
    projector: Projector | str = Projector.DYNAMIC, tool_mass: float = DEFAULT_TOOL_MASS,
    armature: tuple[float, ...] | str | None = "default", kin: Kinematics | None = None,
    urdf_dir: str | None = None, rcm_reference: str = "reference",
    feedforward: Feedforward | str = Feedforward.NONE,
) -> DynamicSetup:
    """Plant (nominal model) + controller (model with ``disturbances.mass_scale``), and the URDF.

    ``config`` None: :class:`PlantConfig` defaults with the arm's default friction
    (:func:`toolkit.sim.dynamics.plant.default_friction_viscous`); ``armature`` ``"default"``:
    :func:`toolkit.model.rigid_body.default_armature`. ``feedforward``: the controller's model
    feed-forward (:class:`toolkit.sim.dynamics.controller.Feedforward`); its friction term uses
    ``config.friction_viscous`` (the controller assumes the plant's friction; model mismatch
    scales masses only).

    Raises:
        DynamicsError: bad settings (see :class:`PlantConfig`, :class:`Disturbances`), or a
            URDF without inertials or torque limits.
    """
    if config is None:
        config = PlantConfig(friction_viscous=default_friction_viscous(robot))
    config = config.validated(robot.nq)
    disturbances = (disturbances or Disturbances()).validated()
    nominal = build_dynamics_model(robot, tool_mass=tool_mass, armature=armature)
    urdf = str(nominal.write_urdf(urdf_dir))
    plant = RigidBodyPhysics(nominal, config, disturbances, r_rcm)
    ctrl_model = nominal if disturbances.mass_scale == 1.0 else nominal.scaled(disturbances.mass_scale)
    controller = ComplianceController(ctrl_model, r_rcm, rcm_form, gains, mode, projector,
                                      gravity=config.gravity, kin=kin,
                                      rcm_reference=rcm_reference, feedforward=feedforward,
                                      friction_viscous=config.friction_viscous)
    return DynamicSetup(plant, controller, nominal, urdf, disturbances)


#: [rad/s^2] The largest per-joint reference acceleration the model feed-forward is given
#: (:meth:`RigidBodyPlant._reference_acceleration`): a command step (a method starting away
#: from the plant's rest velocity, in one tick or over a few as VPRNN's network converges) is
#: fed forward at this rate instead of within one tick, where its inertia torque would spike.
#: Chosen well above the acceleration of a smooth command (there the law is the plain
#: per-tick jump, unchanged) and well below a one-tick start step (0.1-1 rad/s in 1 ms, i.e.
#: 100-1000 rad/s^2); docs/DYNAMICS.md gives the measured trade-off.
FEEDFORWARD_ACCEL_MAX = 50.0


class RigidBodyPlant:
    """The rigid-body arm as the closed loop's plant (:class:`toolkit.sim.plant.Plant`; module docstring).

    Args:
        setup: the physics and the controller (:func:`build_setup`).
        ticks: the most ticks the run may take (the arrays' length).
        feedback: ``reference`` or ``measured``: what a velocity method sees
            (:mod:`toolkit.problem.dynamics`); a torque method always sees the sensor.
        torque: the method commands joint torques (sent to the physics, no controller).
        backend: ``compiled`` (default, or ``RCMKIT_DYNAMICS``) runs each tick as one compiled
            Function (:mod:`toolkit.sim.dynamics.compiled`, the same law and plant to
            round-off) wherever it exists, else the Pinocchio path; ``pinocchio`` always the
            latter.

    Raises:
        DynamicsError: ``ticks`` < 0, an unknown ``feedback`` or ``backend``.
    """

    regime = Regime.DYNAMIC

    def __init__(self, setup: DynamicSetup, ticks: int, *, feedback: str = "reference",
                 torque: bool = False, backend: str | None = None):
        if ticks < 0:
            raise DynamicsError("ticks must be >= 0")
        if feedback not in ("measured", "reference"):
            raise DynamicsError(f"feedback must be 'measured' or 'reference', got {feedback!r}")
        backend = backend or backend_default()
        if backend not in BACKENDS:
            raise DynamicsError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        self.setup, self.ticks, self.feedback, self.torque = setup, int(ticks), feedback, bool(torque)
        self.physics, self.ctrl, self.dist = setup.plant, setup.controller, setup.disturbances
        ph, ctrl = self.physics, self.ctrl
        compiled = backend == "compiled" and unsupported(ctrl, ph) is None
        self.fast = CompiledTick(ctrl, ph) if compiled else None
        self._forces = ph if self.fast is None else self.fast
        self.dt = ph.config.control_dt
        nq = self.nq = ph.nv
        self.t = np.arange(ticks + 1) * self.dt
        self.Q = np.empty((ticks + 1, nq))
        self.V = np.empty((ticks + 1, nq))
        self.QR = np.empty((ticks + 1, nq))
        self.QM = np.empty((ticks, nq))
        self.QDR = np.empty((ticks, nq))
        self.TAU = np.empty((ticks, nq))
        self.TAUC = np.empty((ticks, nq))
        self.SAT = np.zeros((ticks, nq), dtype=bool)
        self.FINC = np.zeros((ticks + 1, 3))
        self._feedforward = ctrl.feedforward is not Feedforward.NONE
        self._incision = ph.k_inc > 0
        self._zeros = np.zeros(nq)

    @property
    def q(self) -> np.ndarray:
        """The plant's true joint angles (n,) [rad]."""
        return self.physics.q

    @property
    def v(self) -> np.ndarray:
        """The plant's true joint velocity (n,) [rad/s]."""
        return self.physics.v

    def reset(self, q0: np.ndarray, qdot0: np.ndarray | None = None) -> None:
        """Start at (q0, qdot0) (at rest by default); the plan at ``q_ref(0) = q0``."""
        q0 = np.asarray(q0, dtype=float)
        self.physics.reset(q0, qdot0)
        self._rng = np.random.default_rng(self.dist.noise_seed)
        self.q_ref = q0.copy()
        self._pending: deque[np.ndarray] = deque([self.ctrl.gravity_torque(q0)] * self.dist.delay_ticks)
        self._qd_prev = self.physics.v.copy()  # qdot_ref(-1) = qdot(0)
        self._qdd_ref: np.ndarray | None = None
        self._start, self._cpu_start = time.perf_counter(), time.process_time()

    def sense(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Record the state of tick ``k`` and return what the method sees: (q_seen, v)."""
        q, v = self.physics.q, self.physics.v
        self.Q[k], self.V[k], self.QR[k] = q, v, self.q_ref
        if self._incision:
            self.FINC[k] = self._forces.incision_force(q)[0]
        noise = self.dist.sensor_noise
        q_meas = q + self._rng.normal(0.0, noise, self.nq) if noise > 0 else q.copy()
        self.QM[k] = self._q_meas = q_meas
        if self.torque or self.feedback == "measured":
            return q_meas, v.copy()
        return self.q_ref.copy(), v.copy()

    def apply(self, k: int, x: np.ndarray) -> str | None:
        """Tick ``k``'s command through the controller (velocity) or straight in (torque), then physics."""
        x = np.asarray(x, dtype=float)
        if self.torque:
            tau_cmd, q_ref_next = x, self.q_ref
            self.QDR[k] = 0.0
        else:
            self.QDR[k] = x
            if self._feedforward:
                self._qdd_ref = self._reference_acceleration(x)
            try:
                tau_cmd = self._controller_torque(x)
            except (DynamicsError, np.linalg.LinAlgError, ValueError) as e:
                return f"controller failed at tick {k}: {e}"
            # the plan advances from the state the command was computed at (problem.dynamics)
            base = self._q_meas if self.feedback == "measured" else self.q_ref
            q_ref_next = base + self.dt * x
        self.TAUC[k] = tau_cmd
        if self.dist.delay_ticks:
            self._pending.append(tau_cmd)
            tau_cmd = self._pending.popleft()
        ph = self.physics
        q_prev, v_prev = ph.q, ph.v
        if self.fast is None:
            res = ph.step(tau_cmd)
        else:
            if self.torque:  # the compiled tick applies tau_in (its controller output is unused)
                self.fast.step(self._q_meas, self._q_meas, self._zeros, None, tau_cmd)
            res = self.fast.advance()
        if not (np.isfinite(ph.q).all() and np.isfinite(ph.v).all()):
            ph.q, ph.v = q_prev, v_prev
            return f"the plant state is not finite after tick {k} (diverged)"
        self.q_ref = q_ref_next
        self.TAU[k], self.SAT[k] = res.tau, res.saturated
        return None

    def _reference_acceleration(self, qd_ref: np.ndarray) -> np.ndarray:
        """The feed-forward's ``qddot_ref(k)``: the per-tick jump of the command, rate-limited.

        ``d = qdot_ref(k) - qdot_ff(k-1)``; where ``|d| <= a_max dt`` (every tick of a smooth
        command) ``qddot_ref = d / dt`` and ``qdot_ff(k) = qdot_ref(k)``, the plain per-tick
        jump; where it is larger (a command step: the start from rest) the jump is fed forward
        at ``a_max`` over as many ticks as it takes, ``qdot_ff(k) = qdot_ff(k-1) + clip(d)``.
        ``qdot_ff(-1) = qdot(0)``; ``a_max`` is :data:`FEEDFORWARD_ACCEL_MAX`.
        """
        lim = FEEDFORWARD_ACCEL_MAX * self.dt
        d = qd_ref - self._qd_prev
        big = np.abs(d) > lim
        if big.any():
            d = np.clip(d, -lim, lim)
            self._qd_prev = np.where(big, self._qd_prev + d, qd_ref)
        else:
            self._qd_prev = qd_ref.copy()
        return d / self.dt

    def _controller_torque(self, qd_ref: np.ndarray) -> np.ndarray:
        """The compliance controller's torque for the velocity command ``qd_ref`` (finite, or raises)."""
        q_meas, v = self._q_meas, self.physics.v
        if self.fast is None:
            tau = self.ctrl.torque(q_meas, v, self.q_ref, qd_ref, self._qdd_ref)
        else:  # the whole tick, sub-steps included; apply() advances to it
            tau = self.fast.command(q_meas, self.q_ref, qd_ref, self._qdd_ref,
                                    self._pending[0] if self._pending else None)
        if not np.isfinite(tau).all():
            raise DynamicsError("the controller's torque is not finite")
        return tau

    def finish(self, n: int, end_reason: str | None = None, stop_reason: str | None = None) -> DynamicRun:
        """The run's arrays and ``dynamics`` meta after ``n`` ticks (:func:`toolkit.sim.plant.drive`)."""
        ph = self.physics
        self.Q[n], self.V[n], self.QR[n] = ph.q, ph.v, self.q_ref
        if self._incision:
            self.FINC[n] = self._forces.incision_force(ph.q)[0]
        wall = time.perf_counter() - self._start
        cpu = time.process_time() - self._cpu_start
        series = {"t": self.t[:n + 1], "q": self.Q[:n + 1], "qdot": self.V[:n + 1],
                  "q_ref": self.QR[:n + 1], "q_measured": self.QM[:n], "qdot_ref": self.QDR[:n],
                  "tau": self.TAU[:n], "tau_cmd": self.TAUC[:n], "saturated": self.SAT[:n],
                  "incision_force": self.FINC[:n + 1]}
        if self.torque:
            del series["q_ref"], series["qdot_ref"]
        meta = self.setup.meta()
        meta["ticks"] = int(n)
        meta["ticks_requested"] = self.ticks
        meta["ended_early"] = end_reason is not None
        meta["end_tick"] = None if end_reason is None else int(n)
        meta["end_reason"] = end_reason
        meta["stopped"] = stop_reason is not None
        meta["stop_tick"] = None if stop_reason is None else int(n - 1)
        meta["stop_time_s"] = None if stop_reason is None else float(n * self.dt)
        meta["stop_reason"] = stop_reason
        meta["method_feedback"] = "measured" if self.torque else self.feedback
        meta["backend"] = "pinocchio" if self.fast is None else "compiled"
        if self._feedforward:
            meta["feedforward_accel_max"] = FEEDFORWARD_ACCEL_MAX
        meta["wall_time_s"] = wall
        meta["cpu_time_s"] = cpu  # this process's CPU time in the loop (what other load does not add)
        meta["real_time_factor"] = (n * self.dt / wall) if wall > 0 else None
        run = DynamicRun(series, meta, wall)
        meta["summary"] = run.summary()
        return run


def run_closed_loop(setup: DynamicSetup, method_step: MethodStep, q0: np.ndarray, ticks: int,
                    qdot0: np.ndarray | None = None, feedback: str = "reference",
                    stop: StopRule | None = None, backend: str | None = None,
                    torque: bool = False) -> DynamicRun:
    """Run ``ticks`` control ticks from (q0, qdot0) and return the arrays.

    The one loop (:func:`toolkit.sim.plant.drive`) on a :class:`RigidBodyPlant`.
    ``method_step(k, t, q_seen)`` returns the commanded joint velocity (n,) or an object with
    an ``x`` attribute (a :class:`toolkit.methods.base.TickSolution`); with ``torque``,
    ``method_step(k, t, q_meas, v)`` returns the joint torque. ``feedback``, ``backend``:
    :class:`RigidBodyPlant`.

    A run that cannot go on (the controller raises, or the plant state is not finite) ends
    cleanly at the last finite state: the series are cut there, and ``meta`` gets
    ``ended_early = True``, ``end_tick`` (the tick that failed) and ``end_reason``.

    ``stop(q, v)``, if given, is asked after every tick with the plant's new true state; a
    reason (a string) ends the run there: that tick and the state it reached are the last
    rows (N = k + 1 ticks, N + 1 states), and ``meta`` gets ``stopped = True``,
    ``stop_tick`` (k, the last tick run), ``stop_time_s`` (t of the state that left the
    limits, (k + 1) dt) and ``stop_reason``. The run is then not ``ended_early`` (it did
    not fail; it was stopped).

    Raises:
        DynamicsError: ``ticks`` < 0, an unknown ``feedback`` or ``backend``.
    """
    plant = RigidBodyPlant(setup, ticks, feedback=feedback, torque=torque, backend=backend)
    plant.reset(q0, qdot0)
    if torque:
        def command(k: int, t: float, q: np.ndarray, v: np.ndarray | None) -> np.ndarray:
            return as_command(method_step(k, t, q, v))
    else:
        def command(k: int, t: float, q: np.ndarray, v: np.ndarray | None) -> np.ndarray:
            return as_command(method_step(k, t, q))
    n, end, stop_reason = drive(plant, command, plant.t, range(ticks), stop)
    return plant.finish(n, end, stop_reason)
