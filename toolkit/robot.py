"""Robot models: the shipped KUKA LWR4+ and any 7-DoF URDF, with a straight surgical tool.

A robot here is a serial chain of 7 revolute joints from the base to a *flange* frame,
plus a straight instrument of length ``tool_length`` [m] leaving the flange along its z
axis: the tool tip is ``r_m = p_flange + L * z_flange`` and the shaft is the segment from
the flange origin ``r_{m-1}`` to the tip.

Pinocchio parses the URDF; joints not on the chain from the base to the flange (e.g. the
Panda's fingers) are locked at their neutral position. The Pinocchio model (with an extra
``tool_tip`` frame) is kept as an independent numeric cross-check of the CasADi kinematics.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.exceptions import RobotError

N_JOINTS = 7
TOOL_TIP_FRAME = "tool_tip"


@dataclass(frozen=True)
class JointChainLink:
    """One revolute joint of the chain, in the form the symbolic kinematics compose.

    Attributes:
        name: joint name from the URDF.
        placement: (4, 4) homogeneous transform from the previous joint frame (or the
            world for the first joint) to this joint's frame at q_i = 0.
        axis: (3,) unit rotation axis in this joint's frame.
    """

    name: str
    placement: np.ndarray  # (4, 4)
    axis: np.ndarray  # (3,)


@dataclass(frozen=True)
class Robot:
    """A 7-DoF serial robot with a straight tool.

    Attributes:
        name: model name.
        urdf_path: the URDF file it was loaded from.
        flange_frame: name of the frame the tool is mounted on.
        tool_length: tool length L [m] along the flange z axis.
        joint_names: the 7 chain joint names, base to flange.
        chain: the 7 chain links (fixed placements and axes).
        flange_placement: (4, 4) transform from the last joint frame to the flange.
        q_min, q_max: (7,) position limits [rad].
        qd_max: (7,) symmetric velocity limits [rad/s].
        pin_model: the Pinocchio model (chain only), with a ``tool_tip`` frame.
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

    @property
    def nq(self) -> int:
        """Number of joints (always 7)."""
        return len(self.joint_names)

    def random_configuration(self, rng: np.random.Generator, margin: float = 0.0) -> np.ndarray:
        """Draw a configuration uniformly inside the position limits shrunk by ``margin`` [rad]."""
        return rng.uniform(self.q_min + margin, self.q_max - margin)

    def pin_tip(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool-tip position (3,) and its (3, 7) world-aligned Jacobian, computed by Pinocchio."""
        import pinocchio as pin

        model = self.pin_model
        data = model.createData()
        fid = model.getFrameId(TOOL_TIP_FRAME)
        pin.computeJointJacobians(model, data, np.asarray(q, dtype=float))
        pin.updateFramePlacements(model, data)
        J = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        return data.oMf[fid].translation.copy(), J[:3, :].copy()

    def pin_flange(self, q: np.ndarray) -> np.ndarray:
        """Flange pose (4, 4) computed by Pinocchio."""
        import pinocchio as pin

        model = self.pin_model
        data = model.createData()
        pin.framesForwardKinematics(model, data, np.asarray(q, dtype=float))
        return data.oMf[model.getFrameId(self.flange_frame)].homogeneous.copy()


def _axis_of(joint) -> np.ndarray:  # noqa: ANN001 - pinocchio JointModel
    kind = joint.shortname()
    if kind == "JointModelRX":
        return np.array([1.0, 0.0, 0.0])
    if kind == "JointModelRY":
        return np.array([0.0, 1.0, 0.0])
    if kind == "JointModelRZ":
        return np.array([0.0, 0.0, 1.0])
    if kind == "JointModelRevoluteUnaligned":
        a = np.asarray(joint.extract().axis, dtype=float).ravel()
        return a / np.linalg.norm(a)
    raise RobotError(f"joint type {kind} is not a revolute joint; only revolute chains are supported")


def load_robot(
    urdf_path: str | Path,
    flange_frame: str,
    tool_length: float = 0.30,
    name: str | None = None,
) -> Robot:
    """Load a 7-DoF robot from a URDF and mount a straight tool on ``flange_frame``.

    Args:
        urdf_path: path of the URDF file.
        flange_frame: frame (link or joint name) the tool is mounted on.
        tool_length: tool length L in [m] along the flange z axis (L > 0).
        name: model name; defaults to the URDF's robot name.

    Returns:
        The robot, with the Pinocchio model reduced to the chain and a ``tool_tip`` frame.

    Raises:
        RobotError: missing or malformed file, unknown frame, not exactly 7 revolute joints
            on the chain to the flange, or a non-positive / non-finite tool length.
    """
    import pinocchio as pin

    path = Path(urdf_path)
    if not path.is_file():
        raise RobotError(f"URDF file not found: {path}")
    if not (np.isfinite(tool_length) and tool_length > 0):
        raise RobotError(f"tool_length must be a positive number of metres, got {tool_length!r}")
    try:
        full = pin.buildModelFromUrdf(str(path))
    except Exception as e:  # pinocchio raises ValueError/RuntimeError on bad XML
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise RobotError(f"cannot parse URDF {path}: {first}") from e
    if not full.existFrame(flange_frame):
        names = [f.name for f in full.frames if f.name != "universe"]
        raise RobotError(
            f"unknown frame '{flange_frame}' in {path.name}; frames are: {', '.join(names)}"
        )
    fid = full.getFrameId(flange_frame)
    # Joints that are ancestors of the flange frame form the chain; all others are locked.
    chain_ids = []
    jid = full.frames[fid].parentJoint
    while jid > 0:
        chain_ids.append(jid)
        jid = full.parents[jid]
    chain_ids.reverse()
    locked = [j for j in range(1, full.njoints) if j not in chain_ids]
    model = (
        pin.buildReducedModel(full, locked, pin.neutral(full)) if locked else full
    )
    if model.nq != N_JOINTS or model.nv != N_JOINTS:
        raise RobotError(
            f"{path.name}: the chain to '{flange_frame}' has {model.nq} degrees of freedom, "
            f"rcmkit needs exactly {N_JOINTS} revolute joints"
        )
    fid = model.getFrameId(flange_frame)
    frame = model.frames[fid]
    if frame.parentJoint != model.njoints - 1:
        raise RobotError(f"'{flange_frame}' is not attached to the last joint of the chain")
    chain = []
    for j in range(1, model.njoints):
        if model.parents[j] != j - 1:
            raise RobotError(f"{path.name}: joints do not form a serial chain")
        chain.append(
            JointChainLink(
                name=model.names[j],
                placement=model.jointPlacements[j].homogeneous.copy(),
                axis=_axis_of(model.joints[j]),
            )
        )
    flange_placement = frame.placement.homogeneous.copy()
    tool = pin.SE3(np.eye(3), np.array([0.0, 0.0, float(tool_length)]))
    model.addFrame(
        pin.Frame(TOOL_TIP_FRAME, frame.parentJoint, fid, frame.placement * tool, pin.FrameType.OP_FRAME)
    )
    q_min = np.asarray(model.lowerPositionLimit, dtype=float).copy()
    q_max = np.asarray(model.upperPositionLimit, dtype=float).copy()
    qd_max = np.asarray(model.velocityLimit, dtype=float).copy()
    if not (np.all(np.isfinite(q_min)) and np.all(np.isfinite(q_max)) and np.all(q_max > q_min)):
        raise RobotError(f"{path.name}: joint position limits missing or empty")
    if not (np.all(np.isfinite(qd_max)) and np.all(qd_max > 0)):
        raise RobotError(f"{path.name}: joint velocity limits missing or non-positive")
    return Robot(
        name=name or model.name,
        urdf_path=str(path),
        flange_frame=flange_frame,
        tool_length=float(tool_length),
        joint_names=tuple(c.name for c in chain),
        chain=tuple(chain),
        flange_placement=flange_placement,
        q_min=q_min,
        q_max=q_max,
        qd_max=qd_max,
        pin_model=model,
    )


def lwr4p_urdf_path() -> Path:
    """Path of the KUKA LWR4+ URDF shipped in the package."""
    return Path(str(resources.files("toolkit") / "data" / "lwr4p.urdf"))


def lwr4p(tool_length: float = 0.30) -> Robot:
    """The KUKA LWR4+ of DESIGN §2.1 with a straight tool of ``tool_length`` [m]."""
    return load_robot(lwr4p_urdf_path(), "lwr_flange", tool_length, name="lwr4p")


def example_robot_data_dir() -> Path:
    """Folder of the robots shipped by the ``example-robot-data`` wheel.

    Raises:
        RobotError: the wheel is not installed.
    """
    for entry in sys.path:
        cand = Path(entry)
        for _ in range(5):
            p = cand / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
            if p.is_dir():
                return p
            cand = cand.parent
    raise RobotError("example-robot-data is not installed (pip install example-robot-data)")


def panda(tool_length: float = 0.30) -> Robot:
    """The Franka Panda of ``example-robot-data`` (fingers locked), tool on ``panda_link8``."""
    urdf = example_robot_data_dir() / "panda_description" / "urdf" / "panda.urdf"
    return load_robot(urdf, "panda_link8", tool_length, name="panda")


ROBOTS = {"lwr4p": lwr4p, "panda": panda}


def robot_by_name(name: str, tool_length: float = 0.30) -> Robot:
    """Build a named robot (``lwr4p`` or ``panda``).

    Raises:
        RobotError: unknown name.
    """
    try:
        factory = ROBOTS[name]
    except KeyError:
        raise RobotError(f"unknown robot '{name}'; available: {', '.join(ROBOTS)}") from None
    return factory(tool_length)
