"""Closed loop of the dynamic regime: method -> controller -> plant, one call per control tick.

Tick k (time t_k = k dt), with the plant's true state (q_k, v_k):

1. the sensor reports ``q_meas = q_k + n_k`` (``n_k`` white Gaussian, off by default); the
   velocity given to the controller is the plant's ``v_k`` (position noise only);
2. the method returns ``qdot_ref(k) = method_step(k, t_k, q_seen)`` (any online method: its
   ``Method.step(k, t, q).x``), ``q_seen = q_ref(k)`` (feedback ``reference``, the default)
   or ``q_meas`` (feedback ``measured``);
3. the controller computes ``tau_cmd(k)`` from (q_meas, v_k, q_ref(k), qdot_ref(k)) and, when
   its feed-forward is on, ``qddot_ref(k) = (qdot_ref(k) - qdot_ref(k-1)) / dt``: the per-tick
   jump of the piecewise-constant command, the discrete reference's own acceleration, with
   ``qdot_ref(-1) = qdot(0)`` (the reference starts from the plant's state, as
   ``q_ref(0) = q(0)``; zero at k = 0 for a method whose first command is the plant's initial
   velocity, e.g. VPRNN from rest); not stored, it follows from ``qdot_ref`` and ``qdot``; then
   ``q_ref(k+1) = q_ref(k) + dt qdot_ref(k)``;
4. the plant applies ``tau_cmd(k - delay)`` (saturated) over the tick, by physics sub-steps.

The series follow the kinematic simulator's convention: states (``t``, ``q``, ``qdot``,
``q_ref``, ``incision_force``) have N + 1 rows, per-tick arrays (``q_measured``, ``qdot_ref``,
``tau``, ``tau_cmd``, ``saturated``) N rows.
"""

from __future__ import annotations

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
from toolkit.problem.dynamics import Disturbances, PlantConfig
from toolkit.sim.dynamics.compiled import BACKENDS, CompiledTick, backend_default, unsupported
from toolkit.sim.dynamics.controller import ComplianceController, ControlMode, Feedforward, Projector
from toolkit.sim.dynamics.plant import Plant

MethodStep = Callable[[int, float, np.ndarray], Any]
#: ``stop(q, v)`` after a tick, on the plant's true state: a reason to end the run there, or None.
StopRule = Callable[[np.ndarray, np.ndarray], str | None]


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

    plant: Plant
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
    plant = Plant(nominal, config, disturbances, r_rcm)
    ctrl_model = nominal if disturbances.mass_scale == 1.0 else nominal.scaled(disturbances.mass_scale)
    controller = ComplianceController(ctrl_model, r_rcm, rcm_form, gains, mode, projector,
                                      gravity=config.gravity, kin=kin,
                                      rcm_reference=rcm_reference, feedforward=feedforward,
                                      friction_viscous=config.friction_viscous)
    return DynamicSetup(plant, controller, nominal, urdf, disturbances)


def run_closed_loop(setup: DynamicSetup, method_step: MethodStep, q0: np.ndarray, ticks: int,
                    qdot0: np.ndarray | None = None, feedback: str = "reference",
                    stop: StopRule | None = None, backend: str | None = None,
                    torque: bool = False) -> DynamicRun:
    """Run ``ticks`` control ticks from (q0, qdot0) and return the arrays.

    ``method_step(k, t, q_seen)`` returns the commanded joint velocity (n,) or an object with
    an ``x`` attribute (a :class:`toolkit.methods.base.TickSolution`). ``feedback`` says what the
    method sees (:mod:`toolkit.problem.dynamics`): ``reference`` (default, its own integrated
    command q_ref, streamed as the compliance controller's reference; the plant follows) or
    ``measured`` (the sensor's q; unstable with Table I's gains, see the settings module).
    ``torque``: ``method_step(k, t, q_meas, v)`` returns the joint torque itself (a torque
    method), sent to the plant without the controller; ``q_ref`` and ``qdot_ref`` are then
    not recorded (the method has no joint plan), ``feedback`` does not apply.

    A run that cannot go on (the controller raises, or the plant state is not finite) ends
    cleanly at the last finite state: the series are cut there, and ``meta`` gets
    ``ended_early = True``, ``end_tick`` (the tick that failed) and ``end_reason``.

    ``stop(q, v)``, if given, is asked after every tick with the plant's new true state; a
    reason (a string) ends the run there: that tick and the state it reached are the last
    rows (N = k + 1 ticks, N + 1 states), and ``meta`` gets ``stopped = True``,
    ``stop_tick`` (k, the last tick run), ``stop_time_s`` (t of the state that left the
    limits, (k + 1) dt) and ``stop_reason``. The run is then not ``ended_early`` (it did
    not fail; it was stopped).

    ``backend``: ``compiled`` (default, or ``RCMKIT_DYNAMICS``) runs each tick (controller and
    sub-steps) as one compiled Function (:mod:`toolkit.sim.dynamics.compiled`, the same law and
    plant to round-off) wherever it exists, else the Pinocchio path; ``pinocchio`` always the
    latter. ``meta["backend"]`` says which ran.

    Raises:
        DynamicsError: ``ticks`` < 0, an unknown ``feedback`` or ``backend``.
    """
    import time

    if ticks < 0:
        raise DynamicsError("ticks must be >= 0")
    if feedback not in ("measured", "reference"):
        raise DynamicsError(f"feedback must be 'measured' or 'reference', got {feedback!r}")
    backend = backend or backend_default()
    if backend not in BACKENDS:
        raise DynamicsError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    plant, ctrl, dist = setup.plant, setup.controller, setup.disturbances
    fast = CompiledTick(ctrl, plant) if backend == "compiled" and unsupported(ctrl, plant) is None else None
    forces = plant if fast is None else fast
    dt = plant.config.control_dt
    nq = plant.nv
    q0 = np.asarray(q0, dtype=float)
    plant.reset(q0, qdot0)
    rng = np.random.default_rng(dist.noise_seed)
    t = np.arange(ticks + 1) * dt
    Q = np.empty((ticks + 1, nq))
    V = np.empty((ticks + 1, nq))
    QR = np.empty((ticks + 1, nq))
    QM = np.empty((ticks, nq))
    QDR = np.empty((ticks, nq))
    TAU = np.empty((ticks, nq))
    TAUC = np.empty((ticks, nq))
    SAT = np.zeros((ticks, nq), dtype=bool)
    FINC = np.zeros((ticks + 1, 3))
    q_ref = q0.copy()
    pending: deque[np.ndarray] = deque([ctrl.gravity_torque(q0)] * dist.delay_ticks)
    noise = dist.sensor_noise
    feedforward = ctrl.feedforward is not Feedforward.NONE
    qdd_ref: np.ndarray | None = None
    qd_prev = plant.v.copy()  # qdot_ref(-1) = qdot(0)
    incision = plant.k_inc > 0
    end_reason: str | None = None
    stop_reason: str | None = None
    n = ticks
    start, cpu_start = time.perf_counter(), time.process_time()
    for k in range(ticks):
        q, v = plant.q, plant.v
        Q[k], V[k], QR[k] = q, v, q_ref
        if incision:
            FINC[k] = forces.incision_force(q)[0]
        q_meas = q + rng.normal(0.0, noise, nq) if noise > 0 else q.copy()
        QM[k] = q_meas
        if torque:
            tau_cmd = np.asarray(getattr(out := method_step(k, float(t[k]), q_meas, v.copy()), "x", out),
                                 dtype=float)
            TAUC[k] = tau_cmd
            QDR[k] = 0.0
            if dist.delay_ticks:
                pending.append(tau_cmd)
                tau_cmd = pending.popleft()
            q_prev, v_prev = plant.q, plant.v
            if fast is None:
                res = plant.step(tau_cmd)
            else:  # the compiled tick applies tau_in (its controller output is unused)
                fast.step(q_meas, q_meas, np.zeros(nq), None, tau_cmd)
                res = fast.advance()
            if not (np.all(np.isfinite(plant.q)) and np.all(np.isfinite(plant.v))):
                plant.q, plant.v = q_prev, v_prev
                end_reason, n = f"the plant state is not finite after tick {k} (diverged)", k
                break
            TAU[k], SAT[k] = res.tau, res.saturated
            if stop is not None:
                stop_reason = stop(plant.q, plant.v)
                if stop_reason is not None:
                    n = k + 1
                    break
            continue
        out = method_step(k, float(t[k]), q_meas if feedback == "measured" else q_ref.copy())
        qd_ref = np.asarray(getattr(out, "x", out), dtype=float)
        QDR[k] = qd_ref
        if feedforward:
            qdd_ref = (qd_ref - qd_prev) / dt
            qd_prev = QDR[k]
        try:
            if fast is None:
                tau_cmd = ctrl.torque(q_meas, v, q_ref, qd_ref, qdd_ref)
            else:  # the whole tick, sub-steps included; advance() below applies it
                tau_cmd = fast.command(q_meas, q_ref, qd_ref, qdd_ref, pending[0] if pending else None)
            if not np.isfinite(tau_cmd).all():
                raise DynamicsError("the controller's torque is not finite")
        except (DynamicsError, np.linalg.LinAlgError, ValueError) as e:
            end_reason, n = f"controller failed at tick {k}: {e}", k
            break
        TAUC[k] = tau_cmd
        q_ref = q_ref + dt * qd_ref
        if dist.delay_ticks:
            pending.append(tau_cmd)
            tau_cmd = pending.popleft()
        q_prev, v_prev = plant.q, plant.v
        res = plant.step(tau_cmd) if fast is None else fast.advance()
        if not (np.isfinite(plant.q).all() and np.isfinite(plant.v).all()):
            plant.q, plant.v = q_prev, v_prev
            end_reason, n = f"the plant state is not finite after tick {k} (diverged)", k
            break
        TAU[k], SAT[k] = res.tau, res.saturated
        if stop is not None:
            stop_reason = stop(plant.q, plant.v)
            if stop_reason is not None:
                n = k + 1
                break
    Q[n], V[n], QR[n] = plant.q, plant.v, q_ref
    if incision:
        FINC[n] = forces.incision_force(plant.q)[0]
    wall = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    series = {"t": t[:n + 1], "q": Q[:n + 1], "qdot": V[:n + 1], "q_ref": QR[:n + 1],
              "q_measured": QM[:n], "qdot_ref": QDR[:n], "tau": TAU[:n], "tau_cmd": TAUC[:n],
              "saturated": SAT[:n], "incision_force": FINC[:n + 1]}
    if torque:
        del series["q_ref"], series["qdot_ref"]
    meta = setup.meta()
    meta["ticks"] = int(n)
    meta["ticks_requested"] = int(ticks)
    meta["ended_early"] = end_reason is not None
    meta["end_tick"] = None if end_reason is None else int(n)
    meta["end_reason"] = end_reason
    meta["stopped"] = stop_reason is not None
    meta["stop_tick"] = None if stop_reason is None else int(n - 1)
    meta["stop_time_s"] = None if stop_reason is None else float(n * dt)
    meta["stop_reason"] = stop_reason
    meta["method_feedback"] = feedback
    meta["backend"] = "pinocchio" if fast is None else "compiled"
    meta["wall_time_s"] = wall
    meta["cpu_time_s"] = cpu  # this process's CPU time in the loop (what other load does not add)
    meta["real_time_factor"] = (n * dt / wall) if wall > 0 else None
    run = DynamicRun(series, meta, wall)
    meta["summary"] = run.summary()
    return run
