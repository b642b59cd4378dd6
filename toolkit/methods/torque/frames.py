r"""Tip and RCM task rows from Pinocchio frames: what the torque-level methods and the peers share.

Any Pinocchio model of the arm built by rcmkit (the kinematic :attr:`toolkit.model.robot.Robot.pin_model`
or the dynamic regime's chain + tool model of :mod:`toolkit.model.rigid_body`, which copies it)
carries the frames ``tool_tip`` (the tool tip ``r_m``) and ``tool_shaft_start`` (``r_{m-1}``,
with the flange's axes). After ``pin.forwardKinematics(model, data, x, v, 0)``,
``pin.computeJointJacobians(model, data)`` and ``pin.updateFramePlacements(model, data)``
(:meth:`FrameTasks.update`):

* **tip**: ``x = oMf[tip].translation``, ``J_T`` the linear rows of the frame Jacobian in
  ``LOCAL_WORLD_ALIGNED`` axes, and the drift ``J̇_T q̇`` = the frame's classical linear
  acceleration at ``q̈ = 0`` (``pin.getFrameClassicalAcceleration``), so that
  ``ẍ = J_T q̈ + J̇_T q̇``;
* **RCM**, tangent form (DESIGN §2.2): with ``R``, ``p`` the shaft start's rotation and origin,
  ``w ∈ {R u, R v}`` the two tangent axes in the world (:attr:`toolkit.model.robot.Robot.tangent_axes`)
  and ``a = r_rcm − p``, each row is ``e_w = w·a``. With the frame's angular and linear
  velocity ``ω``, ``ṗ`` (``ẇ = ω × w``, ``ȧ = −ṗ``):

  .. math::

      \dot e_w &= (w \times a)^T J_\omega \dot q - w^T J_v \dot q, \\
      \ddot e_w &= \underbrace{(w \times a)^T J_\omega - w^T J_v}_{J_{rcm}} \ddot q
          + \alpha_0 \cdot (w \times a) + (\omega \times (\omega \times w)) \cdot a
          - 2 (\omega \times w) \cdot \dot p - w \cdot \ddot p_0,

  ``α₀``, ``p̈₀`` the frame's angular and classical linear acceleration at ``q̈ = 0``
  (Pinocchio's). ``e`` and ``J_rcm`` equal the toolkit's CasADi tangent form
  (:mod:`toolkit.model.kinematics`, AD); the tests hold the drift to CasADi's AD of
  ``J_rcm q̇`` as well.

Pinocchio is called on :meth:`toolkit.model.robot.Robot.pin_configuration` of the joint angles
(the identity on arms without continuous joints).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from toolkit.core.exceptions import OptionError
from toolkit.core.params import RcmForm
from toolkit.model.robot import TOOL_BASE_FRAME, TOOL_TIP_FRAME, Robot


def require_tangent(name: str, rcm_form: RcmForm) -> None:
    """Refuse the ``paper`` RCM form in one line (these methods take the tangent form).

    Raises:
        OptionError: the problem's RCM form is not ``tangent``.
    """
    if RcmForm.parse(rcm_form) is not RcmForm.TANGENT:
        raise OptionError(f"method '{name}' supports the tangent RCM form only (the problem "
                          f"asks for '{rcm_form}'); set [method] rcm_form = \"tangent\"")


def skew(a: np.ndarray) -> np.ndarray:
    """The cross-product matrix S of a (3,): S b = a x b, and B S has rows b_i x a."""
    x, y, z = float(a[0]), float(a[1]), float(a[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rcm_rows(model: Any, data: Any, frame_id: int, r_rcm: np.ndarray, axes_local: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Tangent RCM error (2,) and its Jacobian (2, nv) at the state held by ``data``.

    ``data`` must hold the joint Jacobians and frame placements (``computeJointJacobians``,
    ``updateFramePlacements``); ``axes_local`` (2, 3) the tangent axes u, v in the frame.
    """
    import pinocchio as pin

    M = data.oMf[frame_id]
    W = axes_local @ M.rotation.T  # (2, 3): rows u_w, v_w
    a = r_rcm - M.translation
    J6 = pin.getFrameJacobian(model, data, frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    e = W @ a
    Jr = (W @ skew(a)) @ J6[3:] - W @ J6[:3]  # rows (w x a)^T J_w - w^T J_v
    return e, Jr


def tip_rows(model: Any, data: Any, frame_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Tip position (3,) and its world-aligned Jacobian (3, nv) at the state held by ``data``."""
    import pinocchio as pin

    J6 = pin.getFrameJacobian(model, data, frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    return data.oMf[frame_id].translation.copy(), J6[:3].copy()


class FrameTasks:
    """Per-state tip and RCM rows of one arm (see the module docstring).

    Args:
        model: a Pinocchio model of the arm with rcmkit's tool frames.
        robot: the robot (joint-angle conversion, tangent axes).
        r_rcm: (3,) trocar point [m].

    Attributes (after :meth:`update`): ``tip`` (3,), ``J`` (3, n), ``tip_drift`` (3,),
    ``tip_velocity`` (3,), ``e_rcm`` (2,), ``J_rcm`` (2, n), ``rcm_drift`` (2,).
    """

    def __init__(self, model: Any, robot: Robot, r_rcm: np.ndarray):
        import pinocchio as pin

        self._pin = pin
        self.model = model
        self.data = model.createData()
        self.robot = robot
        self.continuous = bool(model.nq != model.nv)
        self.r_rcm = np.asarray(r_rcm, dtype=float).reshape(3).copy()
        self.fid_tip = model.getFrameId(TOOL_TIP_FRAME)
        self.fid_shaft = model.getFrameId(TOOL_BASE_FRAME)
        self.axes = np.vstack(robot.tangent_axes)  # (2, 3) in the flange (= shaft-start) frame
        self.nv = model.nv
        self._zero = np.zeros(model.nv)
        self._lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

    def configuration(self, q: np.ndarray) -> np.ndarray:
        """Pinocchio configuration of the joint angles ``q``."""
        return self.robot.pin_configuration(q) if self.continuous else np.asarray(q, dtype=float)

    def update(self, q: np.ndarray, v: np.ndarray | None = None, drift: bool = True) -> None:
        """Evaluate every row at joint angles ``q`` and velocity ``v`` (zero if None).

        ``drift=False`` skips the velocity-product terms (a velocity-level method needs none).
        """
        pin, model, data = self._pin, self.model, self.data
        x = self.configuration(q)
        if drift:
            vv = self._zero if v is None else np.asarray(v, dtype=float)
            pin.forwardKinematics(model, data, x, vv, self._zero)
        else:
            pin.forwardKinematics(model, data, x)
        pin.computeJointJacobians(model, data)
        pin.updateFramePlacements(model, data)
        self.tip, self.J = tip_rows(model, data, self.fid_tip)
        self.e_rcm, self.J_rcm = rcm_rows(model, data, self.fid_shaft, self.r_rcm, self.axes)
        if not drift:
            return
        lwa = self._lwa
        self.tip_drift = pin.getFrameClassicalAcceleration(model, data, self.fid_tip, lwa).linear.copy()
        self.tip_velocity = pin.getFrameVelocity(model, data, self.fid_tip, lwa).linear.copy()
        fs = self.fid_shaft
        vel = pin.getFrameVelocity(model, data, fs, lwa)
        acc = pin.getFrameClassicalAcceleration(model, data, fs, lwa)
        w_ang, p_dot = vel.angular, vel.linear
        alpha0, p_dd0 = acc.angular, acc.linear
        M = data.oMf[fs]
        W = self.axes @ M.rotation.T
        a = self.r_rcm - M.translation
        Sw = skew(w_ang)
        wxW = -W @ Sw  # rows omega x w
        self.rcm_drift = ((W @ skew(a)) @ alpha0 - (wxW @ Sw) @ a
                          - 2.0 * wxW @ p_dot - W @ p_dd0)
