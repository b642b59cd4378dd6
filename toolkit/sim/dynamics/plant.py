"""Rigid-body physics of the dynamic regime: Pinocchio forward dynamics with physics sub-steps.

Each control tick of length ``dt`` holds the applied torque constant (zero-order hold) and
advances the state by ``n = dt / physics_dt`` sub-steps (``physics_dt`` default 0.2 ms) of

    M(q) q'' + C(q, q') q' + g(q) = tau_sat - F_v q' + J_p(q)^T f_ext,

solved for q'' by ABA (``pin.aba``, the armature included) with

* ``tau_sat = clip(tau, -tau_max, tau_max)`` (URDF ``effort``); joints with |tau| > tau_max are
  reported as saturated for that tick;
* ``F_v`` the viscous joint friction [N m s/rad] (:data:`DEFAULT_FRICTION_VISCOUS` on 7-joint
  arms, an assumed order of magnitude, not an identified set; on other arms the same scaled by
  each joint's effort limit, :func:`default_friction_viscous`);
* gravity ``(0, 0, -9.81) m/s^2`` in the world frame unless ``gravity=False``;
* external forces (each off by default, :class:`Disturbances`), re-evaluated every sub-step and
  passed to ABA as spatial forces on the last body: the **incision** spring, a lateral spring of
  stiffness ``k`` [N/m] at the trocar ``r_rcm`` acting on the shaft point nearest the trocar,
  ``f = k (r_rcm - foot)``, ``foot = o + s a``, ``s = clip((r_rcm - o).a, 0, L)`` with ``o`` the
  shaft start and ``a`` the tool axis in the world (the flange's z axis and origin with the
  default tool frame; the material point at abscissa s takes the force); and a constant world
  force at the tool tip.

The state is the chain's joint angles (continuous joints included, :mod:`toolkit.model.rigid_body`);
Pinocchio is called on :meth:`toolkit.model.rigid_body.DynamicsModel.configuration`.

Integrators (``integrator``):

* ``semi-implicit-euler`` (default, symplectic, first order): ``v+ = v + h a(q, v)``, ``q+ = q + h v+``;
  the energy error of a free motion stays bounded and is O(h).
* ``rk4`` (classical Runge-Kutta on (q, v), fourth order, four ABA calls per sub-step).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from toolkit.core.exceptions import DynamicsError
from toolkit.model.rigid_body import GRAVITY, DynamicsModel
from toolkit.problem.dynamics import Disturbances, Integrator, PlantConfig


@dataclass(frozen=True)
class PlantStep:
    """What one control tick did.

    Attributes:
        tau: (n,) torque applied over the tick (after saturation) [N m].
        saturated: (n,) bool, joints whose command exceeded the limit.
    """

    tau: np.ndarray
    saturated: np.ndarray


@dataclass
class RigidBodyPhysics:
    """The simulated robot's physics: state (q, v), one :meth:`step` per control tick.

    (The closed loop's plant, with the controller and the sensor around this, is
    :class:`toolkit.sim.dynamics.loop.RigidBodyPlant`.)

    Attributes:
        dyn: the nominal model (chain + tool) that is integrated.
        config: physics settings.
        disturbances: external forces used here (incision, tip force); the others act in the loop.
        r_rcm: (3,) trocar point [m] (world), anchor of the incision spring.
    """

    dyn: DynamicsModel
    config: PlantConfig = field(default_factory=PlantConfig)
    disturbances: Disturbances = field(default_factory=Disturbances)
    r_rcm: np.ndarray | None = None

    def __post_init__(self) -> None:
        import pinocchio as pin

        self.disturbances = self.disturbances.validated()
        self._pin = pin
        self.model = pin.Model(self.dyn.model)
        self.config = self.config.validated(self.model.nv)
        self._cfg = self.dyn.configuration
        self.model.gravity = pin.Motion(np.array(GRAVITY if self.config.gravity else (0, 0, 0.0)),
                                        np.zeros(3))
        self.data = self.model.createData()
        self._kdata = self.model.createData()
        self.nv = self.model.nv
        self.fv = np.asarray(self.config.friction_viscous, dtype=float)
        self.tau_max = self.dyn.tau_max.copy()
        self.h = self.config.physics_dt
        self.n_sub = self.config.substeps
        self.k_inc = self.disturbances.incision_stiffness
        self.f_tip = np.asarray(self.disturbances.tip_force, dtype=float)
        self.has_fext = self.k_inc > 0 or bool(np.any(self.f_tip))
        if self.k_inc > 0:
            if self.r_rcm is None:
                raise DynamicsError("the incision spring needs the trocar point r_rcm")
            self.r_rcm = np.asarray(self.r_rcm, dtype=float).reshape(3)
        self._r: np.ndarray = (np.zeros(3) if self.r_rcm is None
                               else np.asarray(self.r_rcm, dtype=float).reshape(3))
        self.last = self.model.njoints - 1
        fp = self.dyn.robot.flange_placement
        self._R_fl = fp[:3, :3].copy()  # flange axes in the last joint frame
        self._p_fl = fp[:3, 3].copy()
        # shaft start and unit tool axis in the last joint frame
        self._o = self._p_fl + self._R_fl @ np.asarray(self.dyn.robot.tool_offset, dtype=float)
        self._a = self._R_fl @ np.asarray(self.dyn.robot.tool_axis, dtype=float)
        self.L = self.dyn.robot.tool_length
        self._fext = pin.StdVec_Force()
        for _ in range(self.model.njoints):
            self._fext.append(pin.Force.Zero())
        self.q = np.zeros(self.nv)
        self.v = np.zeros(self.nv)
        self.t = 0.0

    # ------------------------------------------------------------------ state
    def reset(self, q: np.ndarray, v: np.ndarray | None = None) -> None:
        """Set the state (q, v) and the clock to 0."""
        self.q = np.asarray(q, dtype=float).copy()
        self.v = np.zeros(self.nv) if v is None else np.asarray(v, dtype=float).copy()
        self.t = 0.0

    def energy(self, q: np.ndarray | None = None, v: np.ndarray | None = None) -> float:
        """Kinetic + potential energy [J] of the plant (armature included in M)."""
        pin = self._pin
        q = self.q if q is None else q
        v = self.v if v is None else v
        x = self._cfg(q)
        M = pin.crba(self.model, self._kdata, x)
        M = np.triu(M) + np.triu(M, 1).T
        return float(0.5 * v @ M @ v + pin.computePotentialEnergy(self.model, self._kdata, x))

    # ------------------------------------------------------------------ external forces
    def shaft_geometry(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Last-joint pose (R (3,3), p (3,)), tool axis (3,) and shaft start (3,) in the world."""
        pin = self._pin
        pin.forwardKinematics(self.model, self._kdata, self._cfg(q))
        oMi = self._kdata.oMi[self.last]
        R, p = oMi.rotation, oMi.translation
        return R, p, R @ self._a, p + R @ self._o

    def incision_force(self, q: np.ndarray) -> tuple[np.ndarray, float]:
        """Incision spring force on the shaft (3,) [N, world] and the foot abscissa s [m].

        Zero when the incision is off.
        """
        if self.k_inc <= 0:
            return np.zeros(3), 0.0
        _, _, z, pf = self.shaft_geometry(q)
        s = float(np.clip((self._r - pf) @ z, 0.0, self.L))
        foot = pf + s * z
        return self.k_inc * (self._r - foot), s

    def _external(self, q: np.ndarray) -> Any:
        """Spatial force on the last body (local frame) for ABA, from the active disturbances."""
        pin = self._pin
        R, p, z, pf = self.shaft_geometry(q)
        f_lin = np.zeros(3)
        torque = np.zeros(3)
        if self.k_inc > 0:
            s = float(np.clip((self._r - pf) @ z, 0.0, self.L))
            f = self.k_inc * (self._r - (pf + s * z))
            fl = R.T @ f
            point = self._o + self._a * s
            f_lin += fl
            torque += np.cross(point, fl)
        if np.any(self.f_tip):
            fl = R.T @ self.f_tip
            point = self._o + self._a * self.L
            f_lin += fl
            torque += np.cross(point, fl)
        self._fext[self.last] = pin.Force(f_lin, torque)
        return self._fext

    # ------------------------------------------------------------------ integration
    def _accel(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        tau_net = tau - self.fv * v
        if self.has_fext:
            return self._pin.aba(self.model, self.data, self._cfg(q), v, tau_net, self._external(q))
        return self._pin.aba(self.model, self.data, self._cfg(q), v, tau_net)

    def saturate(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clipped torque and the (n,) bool mask of saturated joints."""
        tau = np.asarray(tau, dtype=float)
        if not self.config.saturate:
            return tau.copy(), np.zeros(self.nv, dtype=bool)
        sat = np.abs(tau) > self.tau_max
        return np.clip(tau, -self.tau_max, self.tau_max), sat

    def step(self, tau: np.ndarray) -> PlantStep:
        """Advance one control tick with ``tau`` (n,) [N m] held constant (after saturation)."""
        tau_a, sat = self.saturate(tau)
        q, v, h = self.q, self.v, self.h
        pin, model, data = self._pin, self.model, self.data
        if self.config.integrator is Integrator.SEMI_IMPLICIT_EULER:
            if not self.has_fext and not self.dyn.has_continuous:
                fv = self.fv
                for _ in range(self.n_sub):
                    a = pin.aba(model, data, q, v, tau_a - fv * v)
                    v = v + h * a
                    q = q + h * v
            else:
                for _ in range(self.n_sub):
                    v = v + h * self._accel(q, v, tau_a)
                    q = q + h * v
        else:
            for _ in range(self.n_sub):
                k1q, k1v = v, self._accel(q, v, tau_a)
                q2, v2 = q + 0.5 * h * k1q, v + 0.5 * h * k1v
                k2q, k2v = v2, self._accel(q2, v2, tau_a)
                q3, v3 = q + 0.5 * h * k2q, v + 0.5 * h * k2v
                k3q, k3v = v3, self._accel(q3, v3, tau_a)
                q4, v4 = q + h * k3q, v + h * k3v
                k4q, k4v = v4, self._accel(q4, v4, tau_a)
                q = q + (h / 6.0) * (k1q + 2 * k2q + 2 * k3q + k4q)
                v = v + (h / 6.0) * (k1v + 2 * k2v + 2 * k3v + k4v)
        self.q, self.v = q, v
        self.t += self.config.control_dt
        return PlantStep(tau_a, sat)


#: The former name of :class:`RigidBodyPhysics` (kept for :mod:`toolkit.sim.dynamics.compiled`).
Plant = RigidBodyPhysics
