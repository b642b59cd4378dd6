r"""rcmkit's reconstruction of the paper's experiment controller (torque level, per tick).

The paper runs the online method's joint motion on a KUKA LWR4+ under a hierarchical
Cartesian compliance controller with gravity compensation, with Table I's compliance gains
(DESIGN §9 states them; :class:`toolkit.core.params.Compliance` holds them). The paper does not give
the control law in full; this is rcmkit's reconstruction, after the task-hierarchy impedance
controllers of the DLR/KUKA light-weight arms (Ott et al., "Cartesian impedance control of
redundant robots", 2008; Khatib's operational-space projectors, 1987).

**What is tracked.** The online method returns a joint velocity ``qdot_ref(k)``; the
controller's joint reference ``q_ref`` integrates it by the problem's feedback policy
(:mod:`toolkit.problem.dynamics`: ``q_ref(k+1) = q_ref(k) + dt qdot_ref(k)`` with feedback
``reference``, ``q_ref(k+1) = q_meas(k) + dt qdot_ref(k)`` with ``measured``; ``q_ref(0) =
q(0)``). A torque method bypasses this controller: its torque goes to the plant. The tip
reference is the exact
forward kinematics of that reference: ``x_ref = f1(q_ref)``, ``xdot_ref = J_T(q_ref) qdot_ref``.
The RCM reference is zero error (the trocar does not move).

**Hierarchy mode** (default), all quantities at the measured (q, qdot):

.. math::

    F_1 &= K_X (x_{ref} - x) + D_X (\dot x_{ref} - J_T \dot q)                 && \text{(T1, tip)}\\
    F_2 &= -K_N e_{rcm} - D_N J_{rcm} \dot q                                     && \text{(T2, RCM)}\\
    \tau_3 &= K_{N2} (q_{ref} - q) + K_{D2} (\dot q_{ref} - \dot q)               && \text{(T3, joints)}\\
    \tau &= g(q) + J_T^T F_1 + P_1 J_{rcm}^T F_2 + P_{12} \tau_3

with ``e_rcm`` the RCM error of the problem's form (``tangent``: 2 components, ``paper``: 3,
rank 2 — its K_N, D_N use the first 2 or 3 diagonal entries), and the **dynamically consistent**
torque projectors

.. math::

    P_1 = I - J_T^T \Lambda_1 J_T M^{-1},\quad \Lambda_1 = (J_T M^{-1} J_T^T)^{-1},\qquad
    P_{12} = I - J_{12}^T \Lambda_{12} J_{12} M^{-1},\quad J_{12} = [J_T; J_{rcm}],

``Lambda_1`` by a linear solve; ``Lambda_12`` by a linear solve for the tangent form and by an
eigen-decomposition pseudo-inverse (relative cut-off 1e-9) for the rank-2 paper form.
Why dynamically consistent: ``J_T M^{-1} P_1 = 0`` and ``J_{12} M^{-1} P_{12} = 0``, so the lower
tasks' torques produce no acceleration of the higher tasks (the hierarchy is strict in the
dynamics, not only in velocities), and at rest the tip sees exactly ``F_1 = -f_ext``: the static
tip stiffness is ``K_X`` in every direction, whatever the RCM and joint terms do (they are free
to re-shape the arm in the 4-D null space of the tip). With the plain projector
``I - J^T (J J^T)^{-1} J`` (``projector="plain"``) the lower tasks leak into the tip and its
stiffness differs from ``K_X``; it is offered for comparison.

``g(q)`` is the gravity torque of the controller's model (the KUKA controller compensates
gravity with its model of robot + configured tool load), which differs from the plant's under
model mismatch. By default (``feedforward = "none"``) no J-dot, Coriolis, inertia or friction
feed-forward is used (none is in the law above).

**Joint-impedance mode** (as the FRI joint-impedance mode):
``tau = g(q) + K_N2 (q_ref - q) + K_D2 (qdot_ref - qdot)``.

**Model feed-forward** (``feedforward``, an option; default ``none``). KUKA's FRI controllers
add a model term ``f_dynamics(q, qdot, qddot)`` (Schreiber et al., "The Fast Research
Interface for the KUKA Lightweight Robot", 2010) whose content the paper does not state, and
the LWR's joint-torque loop also suppresses motor friction; whether the paper's robot fed the
reference's dynamics forward is unknown, so rcmkit offers it and reports the sensitivity
(docs/DYNAMICS.md). In both modes, ``g(q)`` in the law is replaced by

* ``rigid-body``: ``M(q) qdd_ref + C(q, qdot) qdot + g(q)``, one ``pin.rnea(q, qdot, qdd_ref)``
  call (armature included) on the controller's model, so under model mismatch the scaled
  masses enter it as they enter ``g``;
* ``rigid-body+friction``: that plus ``F_v qdot_ref``, the controller's assumed viscous friction
  (the plant's ``friction_viscous``: model mismatch scales masses only) times the reference
  velocity.

The term is added in joint space, unprojected (a joint-space feed-forward, as f_dynamics),
after the hierarchy, with ``qdd_ref(k)`` the discrete reference's own acceleration
``(qdot_ref(k) - qdot_ref(k-1)) / dt`` (``qdot_ref(-1) = qdot(0)``), a jump beyond
:data:`toolkit.sim.dynamics.loop.FEEDFORWARD_ACCEL_MAX` per joint fed at that rate over the
following ticks (so a start step does not become a torque spike), and the measured velocity
in the Coriolis term. What each term contributes, measured: docs/DYNAMICS.md.

**Any serial arm.** Nothing in the law is specific to the LWR4+ but Table I's gains. The
Cartesian gains (K_X, D_X, K_N, D_N) carry over to any arm as they are; the joint-level K_N2,
K_D2 are per joint, so an arm without 7 joints must give its own n values in
``[dynamics.gains]`` (the problem file refuses the dynamic regime otherwise).

Kinematic quantities (tip, J_T, e_rcm, J_rcm) come from the toolkit's exact CasADi kinematics
(:class:`toolkit.model.kinematics.Kinematics`), in one compiled Function called once per tick at q and
once at q_ref; M, g and the feed-forward from Pinocchio (CRBA / computeMinverse, generalized
gravity, RNEA) on the controller's model.
"""

from __future__ import annotations

from enum import Enum
from typing import Any

import casadi as ca
import numpy as np

from toolkit.core.exceptions import DynamicsError
from toolkit.core.params import Compliance, RcmForm
from toolkit.model.kinematics import Kinematics
from toolkit.model.rigid_body import GRAVITY, DynamicsModel


class ControlMode(str, Enum):
    """Which torque law the controller applies."""

    HIERARCHY = "hierarchy"
    JOINT_IMPEDANCE = "joint-impedance"

    def __str__(self) -> str:
        return self.value


class Feedforward(str, Enum):
    """Model feed-forward added to the law (joint space, unprojected; module docstring)."""

    NONE = "none"
    RIGID_BODY = "rigid-body"
    RIGID_BODY_FRICTION = "rigid-body+friction"

    def __str__(self) -> str:
        return self.value


class Projector(str, Enum):
    """Null-space projector of the hierarchy."""

    DYNAMIC = "dynamic"
    PLAIN = "plain"

    def __str__(self) -> str:
        return self.value


def _parse(enum: type[Enum], value: Any, what: str) -> Any:
    try:
        return enum(str(value))
    except ValueError:
        raise DynamicsError(
            f"unknown {what} '{value}'; available: {', '.join(e.value for e in enum)}") from None


_QDD = ("qddot_ref(k) = clip((qdot_ref(k) - qdot_ff(k-1)) / dt, +-a_max), qdot_ff(k) = qdot_ff(k-1) "
        "+ dt qddot_ref(k) (= qdot_ref(k) when not clipped), qdot_ff(-1) = qdot(0): the per-tick "
        "jump of qdot_ref(k-1) -> qdot_ref(k), rate-limited at a start step")
_FEEDFORWARD_LAW = {
    Feedforward.NONE: "g(q)",
    Feedforward.RIGID_BODY: "rnea(q, qdot, qddot_ref) = M(q) qddot_ref + C(q, qdot) qdot + g(q); " + _QDD,
    Feedforward.RIGID_BODY_FRICTION: "rnea(q, qdot, qddot_ref) + F_v qdot_ref = M(q) qddot_ref + "
                                     "C(q, qdot) qdot + g(q) + F_v qdot_ref; " + _QDD,
}


class ComplianceController:
    """Per-tick torque of the hierarchical compliance law (see the module docstring).

    Args:
        dyn: the controller's model (chain + tool; scaled masses under model mismatch).
        r_rcm: (3,) trocar point [m].
        rcm_form: RCM error form used by T2.
        gains: Table I compliance gains (default: Table I's values).
        mode: ``hierarchy`` or ``joint-impedance``.
        projector: ``dynamic`` (default) or ``plain``.
        gravity: compensate gravity (match the plant's gravity setting).
        kin: prebuilt kinematics of ``dyn.robot`` (built if None).
        rcm_reference: the RCM task's reference, ``reference`` or ``zero``.
        feedforward: ``none`` (default: gravity compensation only), ``rigid-body`` or
            ``rigid-body+friction`` (module docstring).
        friction_viscous: (n,) the controller's assumed viscous joint friction [N m s/rad],
            fed forward as ``F_v qdot_ref`` by ``rigid-body+friction`` (default: zeros).

    Raises:
        DynamicsError: unknown mode / projector / feed-forward, gains or friction of the
            wrong length.
    """

    def __init__(self, dyn: DynamicsModel, r_rcm: np.ndarray, rcm_form: RcmForm | str = RcmForm.TANGENT,
                 gains: Compliance | None = None, mode: ControlMode | str = ControlMode.HIERARCHY,
                 projector: Projector | str = Projector.DYNAMIC, gravity: bool = True,
                 kin: Kinematics | None = None, rcm_reference: str = "reference",
                 feedforward: Feedforward | str = Feedforward.NONE,
                 friction_viscous: tuple[float, ...] | np.ndarray | None = None):
        import pinocchio as pin

        if rcm_reference not in ("reference", "zero"):
            raise DynamicsError(f"rcm_reference must be 'reference' or 'zero', got {rcm_reference!r}")
        self.rcm_reference = rcm_reference
        self._pin = pin
        self.dyn = dyn
        self.mode = _parse(ControlMode, mode, "control mode")
        self.projector = _parse(Projector, projector, "projector")
        self.feedforward = _parse(Feedforward, feedforward, "feed-forward")
        self.rcm_form = RcmForm.parse(rcm_form)
        self.gains = gains or Compliance()
        g = self.gains
        if len(g.K_X) != 3 or len(g.D_X) != 3 or len(g.K_N) != 3 or len(g.D_N) != 3:
            raise DynamicsError("K_X, D_X, K_N, D_N must have 3 entries")
        nj = dyn.robot.nq
        if len(g.K_N2) != nj or len(g.K_D2) != nj:
            # Table I's per-joint gains are for the 7-joint arms of the paper.
            raise DynamicsError(f"compliance K_N2, K_D2 have {len(g.K_N2)}, {len(g.K_D2)} entries; the "
                                f"{nj}-joint {dyn.robot.name} needs its own {nj} per-joint gains "
                                "([dynamics.gains] K_N2, K_D2; Table I's are for 7-joint arms)")
        fv = np.zeros(nj) if friction_viscous is None else np.asarray(friction_viscous, dtype=float)
        if fv.shape != (nj,) or not np.all(np.isfinite(fv)) or np.any(fv < 0):
            raise DynamicsError(f"friction_viscous must be {nj} values >= 0, got {friction_viscous!r}")
        self.friction_viscous = fv
        self.r_rcm = np.asarray(r_rcm, dtype=float).reshape(3)
        self.model = pin.Model(dyn.model)
        self.model.gravity = pin.Motion(np.array(GRAVITY if gravity else (0, 0, 0.0)), np.zeros(3))
        self.gravity = bool(gravity)
        self.data = self.model.createData()
        self.kin = kin if kin is not None else Kinematics(dyn.robot)
        k = self.kin
        self.n_rcm = 2 if self.rcm_form is RcmForm.TANGENT else 3
        e, Jr = k.e_rcm[self.rcm_form], k.J_rcm[self.rcm_form]
        # One packed output: tip (3), vec(J) (3 nj), e (n), vec(J_rcm) (nj n) - column-major vec.
        self._f = ca.Function("dyn_ctrl", [k.q, k.r_rcm],
                              [ca.densify(ca.vertcat(k.tip, ca.vec(k.J), e, ca.vec(Jr)))])
        self._f_ref = ca.Function("dyn_ref", [k.q, k.r_rcm],
                                  [ca.densify(ca.vertcat(k.tip, ca.vec(k.J), e, ca.vec(Jr)))])
        # Zero-copy evaluation through CasADi buffers (one compiled call, no DM conversion).
        self.nj = nj
        self._q_in = np.zeros(nj)
        self._r_in = self.r_rcm.copy()
        self._out = np.zeros(3 + 3 * nj + (1 + nj) * self.n_rcm)
        self._buf, self._eval = self._f.buffer()
        self._buf.set_arg(0, memoryview(self._q_in))  # type: ignore[arg-type]
        self._buf.set_arg(1, memoryview(self._r_in))  # type: ignore[arg-type]
        self._buf.set_res(0, memoryview(self._out))  # type: ignore[arg-type]
        self._qr_in = np.zeros(nj)
        self._out_ref = np.zeros(3 + 3 * nj + (1 + nj) * self.n_rcm)
        self._buf_ref, self._eval_ref = self._f_ref.buffer()
        self._buf_ref.set_arg(0, memoryview(self._qr_in))  # type: ignore[arg-type]
        self._buf_ref.set_arg(1, memoryview(self._r_in))  # type: ignore[arg-type]
        self._buf_ref.set_res(0, memoryview(self._out_ref))  # type: ignore[arg-type]
        self._tril = np.tril_indices(nj, -1)
        self.K_X = np.diag(g.K_X)
        self.D_X = np.diag(g.D_X)
        self.K_N = np.diag(g.K_N[: self.n_rcm])
        self.D_N = np.diag(g.D_N[: self.n_rcm])
        self.K_N2 = np.asarray(g.K_N2, dtype=float)
        self.K_D2 = np.asarray(g.K_D2, dtype=float)
        self.nv = self.model.nv
        self.last: dict[str, np.ndarray] = {}

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Tip (3,), J_T (3, nj), e_rcm (n,), J_rcm (n, nj) at ``q`` (exact CasADi kinematics)."""
        self._q_in[:] = q
        self._eval()
        out = self._out.copy()
        n, nj = self.n_rcm, self.nj
        i = 3 + 3 * nj
        tip = out[:3]
        J = out[3:i].reshape(nj, 3).T
        e = out[i:i + n]
        Jr = out[i + n:].reshape(nj, n).T
        return tip, J, e, Jr

    def reference(self, q_ref: np.ndarray, qdot_ref: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """x_ref (3,), xdot_ref (3,), e_ref (n,), edot_ref (n,) of the joint reference."""
        self._qr_in[:] = q_ref
        self._eval_ref()
        out = self._out_ref
        n, nj = self.n_rcm, self.nj
        i = 3 + 3 * nj
        J = out[3:i].reshape(nj, 3).T
        Jr = out[i + n:].reshape(nj, n).T
        return out[:3].copy(), J @ qdot_ref, out[i:i + n].copy(), Jr @ qdot_ref

    def gravity_torque(self, q: np.ndarray) -> np.ndarray:
        """g(q) (n,) of the controller's model [N m] (q: joint angles)."""
        return self._pin.computeGeneralizedGravity(self.model, self.data, self.dyn.configuration(q)).copy()

    def model_torque(self, q: np.ndarray, qdot: np.ndarray, qdot_ref: np.ndarray,
                     qddot_ref: np.ndarray | None) -> np.ndarray:
        """The law's model term (n,) [N m]: ``g(q)``, plus the feed-forward when it is on.

        ``none``: ``g(q)`` (Pinocchio's generalized gravity). ``rigid-body``:
        ``M(q) qddot_ref + C(q, qdot) qdot + g(q)`` in one RNEA call
        (``pin.rnea(q, qdot, qddot_ref)``, armature included) on the controller's model;
        ``rigid-body+friction``: that plus ``F_v qdot_ref``. ``qddot_ref`` None is zero.
        """
        if self.feedforward is Feedforward.NONE:
            return self.gravity_torque(q)
        a = np.zeros(self.nv) if qddot_ref is None else np.asarray(qddot_ref, dtype=float)
        tau = self._pin.rnea(self.model, self.data, self.dyn.configuration(q), qdot, a).copy()
        if self.feedforward is Feedforward.RIGID_BODY_FRICTION:
            tau += self.friction_viscous * qdot_ref
        return tau

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q) (n, n) of the controller's model (CRBA, symmetrised)."""
        M = self._pin.crba(self.model, self.data, self.dyn.configuration(q)).copy()
        M[self._tril] = M.T[self._tril]
        return M

    def inverse_mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q)^-1 (n, n) of the controller's model (Pinocchio's computeMinverse, symmetrised)."""
        Mi = self._pin.computeMinverse(self.model, self.data, self.dyn.configuration(q)).copy()
        Mi[self._tril] = Mi.T[self._tril]
        return Mi

    def _proj(self, J: np.ndarray, Minv: np.ndarray | None, rank_deficient: bool) -> np.ndarray:
        """Torque projector onto the null space of ``J`` (dynamically consistent or plain)."""
        W = Minv if (self.projector is Projector.DYNAMIC and Minv is not None) else np.eye(self.nv)
        JW = J @ W
        A = JW @ J.T
        if rank_deficient:  # paper form: rank 2 RCM Jacobian, pseudo-inverse by eigh
            w, U = np.linalg.eigh(A)
            keep = w > 1e-9 * w.max()
            X = (U[:, keep] / w[keep]) @ (U[:, keep].T @ JW)
        else:
            X = np.linalg.solve(A, JW)
        return np.eye(self.nv) - J.T @ X

    def torque(self, q: np.ndarray, qdot: np.ndarray, q_ref: np.ndarray,
               qdot_ref: np.ndarray, qddot_ref: np.ndarray | None = None) -> np.ndarray:
        """Commanded joint torque (n,) [N m] (before saturation) for the measured (q, qdot).

        ``qddot_ref`` (n,): the reference's acceleration, used by the feed-forward only
        (None: zero; the loop passes the per-tick jump of ``qdot_ref`` over dt).
        """
        g = self.model_torque(q, qdot, qdot_ref, qddot_ref)
        if self.mode is ControlMode.JOINT_IMPEDANCE:
            tau3 = self.K_N2 * (q_ref - q) + self.K_D2 * (qdot_ref - qdot)
            self.last = {"tau3": tau3, "tau_model": g}
            return g + tau3
        tip, J, e, Jr = self.kinematics(q)
        x_ref, xd_ref, e_ref, ed_ref = self.reference(q_ref, qdot_ref)
        F1 = self.K_X @ (x_ref - tip) + self.D_X @ (xd_ref - J @ qdot)
        if self.rcm_reference == "zero":
            F2 = -self.K_N @ e - self.D_N @ (Jr @ qdot)
        else:
            F2 = self.K_N @ (e_ref - e) + self.D_N @ (ed_ref - Jr @ qdot)
        tau3 = self.K_N2 * (q_ref - q) + self.K_D2 * (qdot_ref - qdot)
        Minv = self.inverse_mass_matrix(q) if self.projector is Projector.DYNAMIC else None
        P1 = self._proj(J, Minv, False)
        P12 = self._proj(np.vstack([J, Jr]), Minv, self.rcm_form is RcmForm.PAPER)
        self.last = {"F1": F1, "F2": F2, "tau3": tau3, "e_rcm": e, "tip": tip, "x_ref": x_ref,
                     "tau_model": g}
        return g + J.T @ F1 + P1 @ (Jr.T @ F2) + P12 @ tau3

    def meta(self) -> dict[str, Any]:
        """JSON-ready description of the law."""
        return {"mode": str(self.mode), "projector": str(self.projector),
                "rcm_form": str(self.rcm_form), "gains": self.gains.as_dict(),
                "gravity_compensation": self.gravity, "rcm_reference": self.rcm_reference,
                "mass_scale": self.dyn.mass_scale,
                "feedforward": str(self.feedforward),
                "feedforward_law": _FEEDFORWARD_LAW[self.feedforward],
                "friction_viscous_assumed": self.friction_viscous.tolist(),
                "tracked": "q_ref = integral of the method's qdot; x_ref = f1(q_ref), "
                           "xdot_ref = J_T(q_ref) qdot_ref; e_rcm -> 0"}
