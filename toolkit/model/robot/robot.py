"""The robot model: a serial chain of n >= 6 joints from the base to a flange, plus a tool.

A straight instrument of length ``tool_length`` [m] is mounted on the flange (DESIGN §2.1,
§9). The tool frame is given in the flange frame by a unit ``tool_axis`` (default +z) and a
``tool_offset`` from the flange origin to the start of the shaft (default 0):

* shaft start ``r_{m-1} = p_flange + R_flange @ tool_offset``;
* tip ``r_m = r_{m-1} + L R_flange @ tool_axis``.

With the defaults this is the paper's tool: ``r_m = p_flange + L z_flange``.

Every count here is a count of joints (the length of ``q``), never of Pinocchio's
configuration variables: a ``continuous`` joint (Pinocchio's cos/sin joint, nq = 2, nv = 1)
is one angle with no position box. The reduced Pinocchio model, with a ``tool_tip`` and a
``tool_shaft_start`` frame, is kept as an independent numeric cross-check of the CasADi
kinematics; :meth:`Robot.pin_configuration` builds its configurations from joint angles
(``[cos, sin]`` for a continuous joint). :meth:`Robot.record` is the JSON record a run keeps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from toolkit.core.exceptions import RobotError

#: :func:`load_robot` accepts any chain of at least :data:`MIN_JOINTS` joints.
N_JOINTS = 7
#: Fewest chain joints rcmkit accepts: tip tracking (3) + tangent-form RCM (2) leave
#: n - 5 >= 1 degrees of redundancy for the manipulability objective.
MIN_JOINTS = 6
TOOL_TIP_FRAME = "tool_tip"
TOOL_BASE_FRAME = "tool_shaft_start"
#: Version of the :meth:`Robot.record` layout.
RECORD_FORMAT = 1

#: The default tool axis in the flange frame (+z, the paper's tool).
DEFAULT_TOOL_AXIS = (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class JointChainLink:
    """One revolute (bounded or continuous) joint of the chain, as the symbolic kinematics compose it.

    Attributes:
        name: joint name from the URDF.
        placement: (4, 4) homogeneous transform from the previous joint frame (or the
            world for the first joint) to this joint's frame at angle 0.
        axis: (3,) unit rotation axis in this joint's frame.
        kind: ``"revolute"`` (URDF position box) or ``"continuous"`` (no position box).
    """

    name: str
    placement: np.ndarray  # (4, 4)
    axis: np.ndarray  # (3,)
    kind: str = "revolute"


@dataclass(frozen=True)
class Robot:
    """A serial robot of n >= 6 joints with a straight tool.

    Attributes:
        name: model name.
        urdf_path: absolute path of the URDF file it was loaded from.
        flange_frame: name of the frame the tool is mounted on.
        tool_length: tool length L [m] along the tool axis.
        joint_names: the n chain joint names, base to flange (the columns of q).
        chain: the n chain links (fixed placements, axes and kinds).
        flange_placement: (4, 4) transform from the last joint frame to the flange.
        q_min, q_max: (n,) position limits [rad] (``-inf`` / ``+inf`` on continuous joints).
        qd_max: (n,) symmetric velocity limits [rad/s].
        pin_model: the reduced Pinocchio model (chain only), with ``tool_tip`` and
            ``tool_shaft_start`` frames.
        urdf_sha256: SHA-256 (hex) of the URDF file's bytes at load.
        lock: ``(joint name, value)`` pairs given to :func:`load_robot` (rad or m), sorted.
        tool_axis: (3,) unit tool axis in the flange frame.
        tool_offset: (3,) flange origin -> shaft start, in the flange frame [m].
    """

    name: str
    urdf_path: str
    flange_frame: str
    tool_length: float
    joint_names: tuple[str, ...]
    chain: tuple[JointChainLink, ...]
    flange_placement: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    pin_model: Any = field(repr=False, compare=False)
    urdf_sha256: str = ""
    lock: tuple[tuple[str, float], ...] = ()
    tool_axis: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_TOOL_AXIS))
    tool_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def nq(self) -> int:
        """Number of joints n (the length of q; not Pinocchio's configuration size)."""
        return len(self.joint_names)

    @property
    def n_joints(self) -> int:
        """Number of joints n (same as :attr:`nq`)."""
        return len(self.joint_names)

    @property
    def joint_kinds(self) -> tuple[str, ...]:
        """``"revolute"`` or ``"continuous"`` per chain joint."""
        return tuple(c.kind for c in self.chain)

    @property
    def continuous(self) -> np.ndarray:
        """(n,) bool: which joints are continuous (no position box)."""
        return np.array([c.kind == "continuous" for c in self.chain], dtype=bool)

    @property
    def tangent_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """Two unit axes (u, v) in the flange frame with (u, v, tool_axis) right-handed.

        For the default tool axis +z they are exactly the flange x and y axes.
        """
        return tangent_axes(self.tool_axis)

    @property
    def cache_key(self) -> tuple:
        """A hashable identity of the kinematic model (file, content, frame, lock, tool)."""
        return (self.urdf_path, self.urdf_sha256, self.flange_frame, self.lock,
                self.tool_length, tuple(self.tool_axis.tolist()), tuple(self.tool_offset.tolist()))

    def random_configuration(self, rng: np.random.Generator, margin: float = 0.0) -> np.ndarray:
        """Draw joint angles uniformly inside the position limits shrunk by ``margin`` [rad].

        A joint without a finite box (continuous) is drawn in [-pi + margin, pi - margin].
        """
        lo = np.where(np.isfinite(self.q_min), self.q_min, -np.pi)
        hi = np.where(np.isfinite(self.q_max), self.q_max, np.pi)
        return rng.uniform(lo + margin, hi - margin)

    # ------------------------------------------------------------------ Pinocchio
    def pin_configuration(self, q: npt.ArrayLike) -> np.ndarray:
        """Pinocchio configuration (pin nq,) of joint angles ``q`` (n,).

        A continuous joint's angle theta becomes ``[cos theta, sin theta]``.

        Raises:
            RobotError: ``q`` is not of length n.
        """
        import pinocchio as pin

        q = np.asarray(q, dtype=float).ravel()
        if q.shape != (self.nq,):
            raise RobotError(f"{self.name}: expected {self.nq} joint angles, got {q.size}")
        model = self.pin_model
        x = np.array(pin.neutral(model), dtype=float)
        for i in range(self.nq):
            j = i + 1
            iq = model.idx_qs[j]
            if model.nqs[j] == 2:
                x[iq], x[iq + 1] = math.cos(q[i]), math.sin(q[i])
            else:
                x[iq] = q[i]
        return x

    def angles_from_pin(self, x: npt.ArrayLike) -> np.ndarray:
        """Joint angles (n,) of a Pinocchio configuration (inverse of :meth:`pin_configuration`)."""
        x = np.asarray(x, dtype=float).ravel()
        model = self.pin_model
        q = np.empty(self.nq)
        for i in range(self.nq):
            j = i + 1
            iq = model.idx_qs[j]
            q[i] = math.atan2(x[iq + 1], x[iq]) if model.nqs[j] == 2 else x[iq]
        return q

    def pin_tip(self, q: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Tool-tip position (3,) and its (3, n) world-aligned Jacobian d tip / dq, by Pinocchio."""
        import pinocchio as pin

        model = self.pin_model
        data = model.createData()
        fid = model.getFrameId(TOOL_TIP_FRAME)
        pin.computeJointJacobians(model, data, self.pin_configuration(q))
        pin.updateFramePlacements(model, data)
        J = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        return data.oMf[fid].translation.copy(), J[:3, :].copy()

    def pin_flange(self, q: npt.ArrayLike) -> np.ndarray:
        """Flange pose (4, 4) computed by Pinocchio."""
        import pinocchio as pin

        model = self.pin_model
        data = model.createData()
        pin.framesForwardKinematics(model, data, self.pin_configuration(q))
        return data.oMf[model.getFrameId(self.flange_frame)].homogeneous.copy()

    def pin_shaft(self, q: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Shaft start ``r_{m-1}`` (3,) and tip ``r_m`` (3,) [m], computed by Pinocchio."""
        import pinocchio as pin

        model = self.pin_model
        data = model.createData()
        pin.framesForwardKinematics(model, data, self.pin_configuration(q))
        start = data.oMf[model.getFrameId(TOOL_BASE_FRAME)].translation.copy()
        tip = data.oMf[model.getFrameId(TOOL_TIP_FRAME)].translation.copy()
        return start, tip

    # ------------------------------------------------------------------ record
    def record(self) -> dict:
        """A JSON-able description from which :func:`robot_from_record` rebuilds this robot.

        Keys: ``format``, ``name``, ``urdf`` (absolute path), ``urdf_sha256``,
        ``flange_frame``, ``joint_names`` (the columns of q), ``joint_kinds``, ``lock``
        (joint name -> value [rad or m]), ``tool_length`` [m], ``tool_axis``,
        ``tool_offset`` [m] (flange frame).
        """
        return {
            "format": RECORD_FORMAT,
            "name": self.name,
            "urdf": self.urdf_path,
            "urdf_sha256": self.urdf_sha256,
            "flange_frame": self.flange_frame,
            "joint_names": list(self.joint_names),
            "joint_kinds": list(self.joint_kinds),
            "lock": {k: float(v) for k, v in self.lock},
            "tool_length": float(self.tool_length),
            "tool_axis": [float(x) for x in self.tool_axis],
            "tool_offset": [float(x) for x in self.tool_offset],
        }

    describe = record



def tangent_axes(tool_axis: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Two unit axes (u, v) orthogonal to a unit ``tool_axis`` with ``u x v = tool_axis``.

    For a ±basis axis they are basis axes (+z: x and y, exactly; +x: y and z; +y: z and x);
    otherwise u is the basis axis least aligned with the tool, made orthogonal to it.
    """
    a = np.asarray(tool_axis, dtype=float)
    e = np.eye(3)
    for k in range(3):
        for sign in (1.0, -1.0):
            if np.array_equal(a, sign * e[k]):
                u, v = e[(k + 1) % 3], e[(k + 2) % 3]
                return (u.copy(), v.copy()) if sign > 0 else (v.copy(), u.copy())
    k = int(np.argmin(np.abs(a)))
    u = e[k] - a[k] * a
    u = u / np.linalg.norm(u)
    v = np.cross(a, u)
    return u, v
