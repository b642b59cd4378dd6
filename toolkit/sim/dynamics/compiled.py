r"""The dynamic regime's control tick as one compiled CasADi Function: controller + plant sub-steps.

The same law and the same plant as :class:`toolkit.sim.dynamics.controller.ComplianceController`
and :class:`toolkit.sim.dynamics.plant.Plant`, written symbolically and generated as C code
(compiled once per machine through :func:`toolkit.core.cache.compiled`), so that one control
tick is one call:

1. the controller's torque ``tau_cmd`` at the measured state (gravity or the model
   feed-forward by RNEA, tip / RCM / joint hierarchy with the dynamically consistent or plain
   projectors, or the joint-impedance law), with every rigid-body term from
   :class:`toolkit.model.rnea.RigidBodyTree` on the controller's model and the kinematics from
   :class:`toolkit.model.kinematics.Kinematics`; ``M^-1 J^T`` and the task-space inverses by
   Cholesky solves (the Pinocchio path forms ``M^-1`` and solves by LU: the same quantities,
   to round-off);
2. the applied torque: ``tau_cmd``, or the torque the loop passes in (the delayed command of
   ``delay_ticks``), saturated at the effort limits;
3. the plant's ``n = control_dt / physics_dt`` sub-steps (semi-implicit Euler or RK4) of ABA on
   the nominal model with viscous friction and the incision spring / tip force as spatial
   forces on the last body, re-evaluated every sub-step.

Sensor noise and the method's command stay in Python (they are inputs of the tick).

What is not compiled (:func:`unsupported` names it, and the loop keeps the Pinocchio path):
the ``paper`` RCM form under the hierarchy (its rank-2 RCM Jacobian is inverted by an
eigen-decomposition with a cut-off, a branch on the spectrum).

Function inputs: ``q``, ``v`` (plant state), ``q_meas``, ``q_ref``, ``qdot_ref``,
``qddot_ref``, ``tau_in`` (n,) and ``use_in`` () (1: apply ``tau_in``, 0: apply ``tau_cmd``).
Outputs: ``tau_cmd``, ``tau`` (applied, saturated), ``saturated`` (0/1), ``q_next``,
``v_next`` (n,), ``incision_force`` (3,) at ``q_next``.
"""

from __future__ import annotations

import itertools
import os
from typing import Any

import casadi as ca
import numpy as np

from toolkit.core.cache import FastFunction, dense_function
from toolkit.core.params import RcmForm
from toolkit.model.rnea import N_INERTIAL, RigidBodyTree, cholesky_solve, inertial_parameters
from toolkit.problem.dynamics import Integrator
from toolkit.sim.dynamics.controller import ComplianceController, ControlMode, Feedforward, Projector
from toolkit.sim.dynamics.plant import Plant, PlantStep

#: ``RCMKIT_DYNAMICS=pinocchio`` makes the loop use the Pinocchio path even where the compiled
#: tick is available (the default, ``compiled``, uses it wherever :func:`unsupported` is None).
BACKEND_ENV = "RCMKIT_DYNAMICS"
BACKENDS = ("compiled", "pinocchio")
_OPTS = {"cse": True}
#: Compiler flags of the tick (no ``-march=native``: a cache folder may be shared by machines).
FLAGS = "-O1"  # as fast as -O2 on this Function (measured), and compiles in about 2/3 the time


def backend_default() -> str:
    """The backend the loop uses by default (``RCMKIT_DYNAMICS``, else ``compiled``)."""
    b = os.environ.get(BACKEND_ENV, "compiled")
    return b if b in BACKENDS else "compiled"


def unsupported(controller: ComplianceController, plant: Plant) -> str | None:
    """Why this controller/plant pair has no compiled tick, or None when it has one."""
    if controller.mode is ControlMode.HIERARCHY and controller.rcm_form is RcmForm.PAPER:
        return "the paper RCM form's rank-2 projector (eigen-decomposition with a cut-off)"
    if controller.nv != plant.nv:
        return "controller and plant have different joint counts"
    return None


def _sx(n: int, name: str) -> ca.SX:
    return ca.SX.sym(name, n)


def _split(p: ca.SX, sizes: list[tuple[str, int]]) -> dict[str, ca.SX]:
    out, i = {}, 0
    for name, n in sizes:
        out[name] = p[i:i + n]
        i += n
    return out


def controller_sizes(ctrl: ComplianceController) -> list[tuple[str, int]]:
    """Names and lengths of the controller's numeric parameters (inputs of the tick)."""
    n, m = ctrl.nv, ctrl.n_rcm
    return [("pi", N_INERTIAL * n), ("armature", n), ("friction", n), ("K_X", 3), ("D_X", 3),
            ("K_N", m), ("D_N", m), ("K_N2", n), ("K_D2", n), ("r_rcm", 3)]


def controller_values(ctrl: ComplianceController) -> np.ndarray:
    """The controller's parameters, packed as :func:`controller_sizes` says."""
    return np.concatenate([inertial_parameters(ctrl.dyn), np.asarray(ctrl.dyn.model.armature, dtype=float),
                           ctrl.friction_viscous, np.diag(ctrl.K_X), np.diag(ctrl.D_X), np.diag(ctrl.K_N),
                           np.diag(ctrl.D_N), ctrl.K_N2, ctrl.K_D2, ctrl.r_rcm])


def plant_sizes(plant: Plant) -> list[tuple[str, int]]:
    """Names and lengths of the plant's numeric parameters (inputs of the tick)."""
    n = plant.nv
    return [("pi", N_INERTIAL * n), ("armature", n), ("friction", n), ("tau_max", n),
            ("k_incision", 1), ("tip_force", 3), ("r_rcm", 3)]


def plant_values(plant: Plant) -> np.ndarray:
    """The plant's parameters, packed as :func:`plant_sizes` says."""
    return np.concatenate([inertial_parameters(plant.dyn), np.asarray(plant.model.armature, dtype=float),
                           plant.fv, plant.tau_max, [plant.k_inc], plant.f_tip, plant._r])


def controller_torque(ctrl: ComplianceController, q: ca.SX, v: ca.SX, q_ref: ca.SX, qd_ref: ca.SX,
                      qdd_ref: ca.SX, par: dict[str, ca.SX]) -> ca.SX:
    """The controller's law (:meth:`ComplianceController.torque`) as an SX expression (n,).

    ``par``: the symbolic parameters of :func:`controller_sizes`; the structure (mode,
    projector, feed-forward, RCM form and reference, gravity, the arm's geometry) is fixed.
    """
    tree = RigidBodyTree(ctrl.dyn, gravity=ctrl.gravity, params=par["pi"], armature=par["armature"])
    if ctrl.feedforward is Feedforward.NONE:
        g = tree.gravity_torque(q)
    else:
        g = tree.rnea(q, v, qdd_ref)
        if ctrl.feedforward is Feedforward.RIGID_BODY_FRICTION:
            g = g + par["friction"] * qd_ref
    tau3 = par["K_N2"] * (q_ref - q) + par["K_D2"] * (qd_ref - v)
    if ctrl.mode is ControlMode.JOINT_IMPEDANCE:
        return g + tau3
    k = ctrl.kin
    form = ctrl.rcm_form
    kf = ca.Function("kin", [k.q, k.r_rcm], [k.tip, k.J, k.e_rcm[form], k.J_rcm[form]])
    r = par["r_rcm"]
    tip, J, e, Jr = kf(q, r)
    x_ref, J_ref, e_ref, Jr_ref = kf(q_ref, r)
    F1 = par["K_X"] * (x_ref - tip) + par["D_X"] * (J_ref @ qd_ref - J @ v)
    if ctrl.rcm_reference == "zero":
        F2 = -par["K_N"] * e - par["D_N"] * (Jr @ v)
    else:
        F2 = par["K_N"] * (e_ref - e) + par["D_N"] * (Jr_ref @ qd_ref - Jr @ v)
    J12 = ca.vertcat(J, Jr)
    m = J.shape[0]
    if ctrl.projector is Projector.DYNAMIC:
        Y = cholesky_solve(tree.crba(q), J12.T)  # M^-1 J12^T (n, 5)
    else:
        Y = J12.T
    Y1 = Y[:, :m]

    def project(Jx: ca.SX, Yx: ca.SX, w: ca.SX) -> ca.SX:
        # (I - Jx^T (Jx W Jx^T)^-1 Jx W) w with W Jx^T = Yx, W symmetric.
        return w - Jx.T @ cholesky_solve(Jx @ Yx, Yx.T @ w)

    return g + J.T @ F1 + project(J, Y1, Jr.T @ F2) + project(J12, Y, tau3)


def _shaft(plant: Plant, tree: RigidBodyTree, q: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    R, p = tree.world_poses(q)[-1]
    a, o = ca.DM(plant._a), ca.DM(plant._o)
    return R, R @ a, p + R @ o, a


def _external_force(plant: Plant, tree: RigidBodyTree, q: ca.SX, par: dict[str, ca.SX]) -> ca.SX:
    """The spatial force (6,) on the last body (local frame): incision spring + tip force."""
    R, z, pf, a = _shaft(plant, tree, q)
    o, rr = ca.DM(plant._o), par["r_rcm"]
    s = ca.fmin(ca.fmax(ca.dot(rr - pf, z), 0.0), plant.L)
    fl = R.T @ (par["k_incision"] * (rr - (pf + s * z)))
    ft = R.T @ par["tip_force"]
    return ca.vertcat(fl + ft, ca.cross(o + a * s, fl) + ca.cross(o + a * plant.L, ft))


def substep_function(plant: Plant) -> ca.Function:
    """One physics sub-step ``(q, v, tau, params) -> (q+, v+)`` of the plant (SX Function)."""
    n, h = plant.nv, plant.h
    P = _sx(sum(k for _, k in plant_sizes(plant)), "plant")
    par = _split(P, plant_sizes(plant))
    tree = RigidBodyTree(plant.dyn, gravity=plant.config.gravity, params=par["pi"], armature=par["armature"])
    q, v, tau = _sx(n, "q"), _sx(n, "v"), _sx(n, "tau")

    def accel(qq: ca.SX, vv: ca.SX) -> ca.SX:
        tau_net = tau - par["friction"] * vv
        if not plant.has_fext:
            return tree.aba(qq, vv, tau_net)
        return tree.aba(qq, vv, tau_net, {n - 1: _external_force(plant, tree, qq, par)})

    if plant.config.integrator is Integrator.SEMI_IMPLICIT_EULER:
        v1 = v + h * accel(q, v)
        q1 = q + h * v1
    else:
        k1q, k1v = v, accel(q, v)
        q2, v2 = q + 0.5 * h * k1q, v + 0.5 * h * k1v
        k2q, k2v = v2, accel(q2, v2)
        q3, v3 = q + 0.5 * h * k2q, v + 0.5 * h * k2v
        k3q, k3v = v3, accel(q3, v3)
        q4, v4 = q + h * k3q, v + h * k3v
        k4q, k4v = v4, accel(q4, v4)
        q1 = q + (h / 6.0) * (k1q + 2 * k2q + 2 * k3q + k4q)
        v1 = v + (h / 6.0) * (k1v + 2 * k2v + 2 * k3v + k4v)
    return ca.Function("rcm_substep", [q, v, tau, P], [q1, v1], ["q", "v", "tau", "plant"], ["q1", "v1"],
                       _OPTS)


def incision_function(plant: Plant) -> ca.Function:
    """``(q, params) -> f`` (3,) the incision spring's force on the shaft [N, world]."""
    n = plant.nv
    q = _sx(n, "q")
    P = _sx(sum(k for _, k in plant_sizes(plant)), "plant")
    par = _split(P, plant_sizes(plant))
    tree = RigidBodyTree(plant.dyn, gravity=plant.config.gravity)
    _, z, pf, _ = _shaft(plant, tree, q)
    rr = par["r_rcm"]
    s = ca.fmin(ca.fmax(ca.dot(rr - pf, z), 0.0), plant.L)
    return ca.Function("rcm_incision", [q, P], [par["k_incision"] * (rr - (pf + s * z))], _OPTS)


def tick_function(ctrl: ComplianceController, plant: Plant) -> ca.Function:
    """The whole control tick (module docstring) as one CasADi Function."""
    n = plant.nv
    names = ("q", "v", "q_meas", "q_ref", "qdot_ref", "qddot_ref", "tau_in")
    qm, v, qr, qdr, qddr = (_sx(n, s) for s in ("q_meas", "v", "q_ref", "qdot_ref", "qddot_ref"))
    nc, npl = sum(k for _, k in controller_sizes(ctrl)), sum(k for _, k in plant_sizes(plant))
    C = _sx(nc, "controller")
    law = ca.Function("rcm_law", [qm, v, qr, qdr, qddr, C],
                      [controller_torque(ctrl, qm, v, qr, qdr, qddr, _split(C, controller_sizes(ctrl)))],
                      _OPTS)
    sub = substep_function(plant)
    inc = incision_function(plant)
    # MX graph: each SX Function is generated once and called (the sub-step n times).
    Q, V, QM, QR, QDR, QDDR, TIN = (ca.MX.sym(s, n) for s in names)
    USE, CP, PP = ca.MX.sym("use_in"), ca.MX.sym("controller", nc), ca.MX.sym("plant", npl)
    tau_cmd = law(QM, V, QR, QDR, QDDR, CP)
    tau_app = ca.if_else(USE, TIN, tau_cmd)
    tmax = PP[sum(k for name, k in plant_sizes(plant)[:3]):][:n]
    if plant.config.saturate:
        tau_a = ca.fmin(ca.fmax(tau_app, -tmax), tmax)
        sat = ca.fabs(tau_app) > tmax
    else:
        tau_a, sat = tau_app, ca.MX.zeros(n)
    qk, vk = Q, V
    for _ in range(plant.n_sub):
        qk, vk = sub(qk, vk, tau_a, PP)
    return dense_function("rcm_dynamic_tick", [Q, V, QM, QR, QDR, QDDR, TIN, USE, CP, PP],
                          {"tau_cmd": tau_cmd, "tau": tau_a, "saturated": sat, "q_next": qk,
                           "v_next": vk, "incision_force": inc(qk, PP)},
                          [*names, "use_in", "controller", "plant"])


_TICKS: dict[str, FastFunction] = {}


class CompiledTick:
    """The compiled tick bound to a plant (the loop's fast path: :meth:`command`, :meth:`advance`).

    The Function depends on the set-up's structure only (arm geometry, law, integrator, sub-steps,
    which disturbances act); every number a study varies (masses and inertias, armature,
    friction, gains, trocar, incision stiffness, tip force, torque limits) is an input. It is
    built and compiled once per process and structure, and shared by later instances: runs
    in one process use it in turn (not from several threads at once).

    Args:
        controller, plant: the pair the Pinocchio loop would use (see :func:`unsupported`).
        compile: generate and compile C code (cached); False evaluates in CasADi's VM.
    """

    _serial = itertools.count()
    #: Which instance's parameters each shared Function's input buffers hold.
    _owner: dict[int, int] = {}

    def __init__(self, controller: ComplianceController, plant: Plant, compile: bool = True):
        key = _fingerprint(controller, plant) + str(compile)
        if key not in _TICKS:
            reason = unsupported(controller, plant)
            if reason is not None:
                raise ValueError(f"no compiled tick: {reason}")
            _TICKS[key] = FastFunction(tick_function(controller, plant), compile=compile, flags=FLAGS)
        self.plant = plant
        self.f = _TICKS[key]
        self._in = self.f.inputs
        self.out = self.f.out
        self._params = (controller_values(controller), plant_values(plant))
        self._token = next(CompiledTick._serial)
        self._qdd_zero, self._use = False, None
        self._q_last: np.ndarray | None = None
        self._f_last = np.zeros(3)

    def step(self, q_meas: np.ndarray, q_ref: np.ndarray, qdot_ref: np.ndarray,
             qddot_ref: np.ndarray | None, tau_in: np.ndarray | None) -> dict[str, Any]:
        """One tick from the plant's state; returns the output views (overwritten next call).

        ``tau_in``: the torque to apply instead of the new command (a delayed one), or None.
        The plant's ``q``, ``v``, ``t`` are *not* changed (the loop does that once it has
        checked the new state is finite).
        """
        i = self._in
        if CompiledTick._owner.get(id(self.f)) != self._token:  # another instance wrote the buffers
            i[8][:], i[9][:] = self._params
            CompiledTick._owner[id(self.f)] = self._token
            self._qdd_zero, self._use = False, None
        i[0][:] = self.plant.q
        i[1][:] = self.plant.v
        i[2][:] = q_meas
        i[3][:] = q_ref
        i[4][:] = qdot_ref
        if qddot_ref is not None:
            i[5][:] = qddot_ref
            self._qdd_zero = False
        elif not self._qdd_zero:
            i[5][:] = 0.0
            self._qdd_zero = True
        use = tau_in is not None
        if use:
            i[6][:] = tau_in
        if use != self._use:
            i[7][...] = 1.0 if use else 0.0
            self._use = use
        return self.f.run()

    # ------------------------------------------------------------------ the loop's hook
    def command(self, q_meas: np.ndarray, q_ref: np.ndarray, qdot_ref: np.ndarray,
                qddot_ref: np.ndarray | None, tau_in: np.ndarray | None) -> np.ndarray:
        """Run the tick (:meth:`step`) and return a copy of the controller's ``tau_cmd``."""
        return self.step(q_meas, q_ref, qdot_ref, qddot_ref, tau_in)["tau_cmd"].copy()

    def advance(self) -> PlantStep:
        """Move the plant to the state the last :meth:`command` computed (as ``Plant.step``)."""
        o, p = self.out, self.plant
        p.q, p.v = o["q_next"].copy(), o["v_next"].copy()
        p.t += p.config.control_dt
        self._q_last = p.q
        self._f_last = o["incision_force"].copy()
        return PlantStep(o["tau"].copy(), o["saturated"] > 0.5)

    def incision_force(self, q: np.ndarray) -> tuple[np.ndarray, float]:
        """The incision force at ``q``, as ``Plant.incision_force``.

        When ``q`` is the state the last :meth:`advance` reached, the compiled value (and no
        abscissa: NaN); otherwise the plant's own.
        """
        if q is self._q_last:
            return self._f_last, float("nan")
        return self.plant.incision_force(q)


def _fingerprint(ctrl: ComplianceController, plant: Plant) -> str:
    """Hash of the structure :func:`tick_function` fixes (the in-process memo key)."""
    import hashlib

    h = hashlib.sha256()

    def add(*xs: Any) -> None:
        for x in xs:
            h.update(np.ascontiguousarray(np.asarray(x, dtype=float)).tobytes()
                     if isinstance(x, (np.ndarray, list, float, int)) else str(x).encode())
            h.update(b"|")

    for dyn in (ctrl.dyn, plant.dyn):
        model = dyn.model
        add(np.asarray(model.parents, dtype=float), model.nv)
        for j in range(1, model.njoints):
            add(model.jointPlacements[j].homogeneous)
        add(*[link.axis for link in dyn.robot.chain])
    add(str(ctrl.kin.robot.cache_key))
    add(str(ctrl.mode), str(ctrl.projector), str(ctrl.feedforward), str(ctrl.rcm_form),
        ctrl.rcm_reference, float(ctrl.gravity))
    c = plant.config
    add(str(c.integrator), float(c.gravity), float(c.saturate), plant.h, plant.n_sub,
        float(plant.has_fext), plant._a, plant._o, plant.L)
    return h.hexdigest()
