"""Robot models: the shipped KUKA LWR4+ and any serial URDF arm, with a straight surgical tool.

A robot here is a serial chain of n >= 6 joints from the base to a *flange* frame, plus a
straight instrument of length ``tool_length`` [m] mounted on the flange (DESIGN §2.1, §9).
The tool frame is given in the flange frame by a unit ``tool_axis`` (default +z) and a
``tool_offset`` from the flange origin to the start of the shaft (default 0):

* shaft start ``r_{m-1} = p_flange + R_flange @ tool_offset``;
* tip ``r_m = r_{m-1} + L R_flange @ tool_axis``.

With the defaults this is the paper's tool: ``r_m = p_flange + L z_flange``.

Joints:

* ``revolute`` joints keep their URDF position box; ``continuous`` joints (Pinocchio's
  cos/sin joints, nq = 2, nv = 1) are one angle each with no position box
  (``q_min = -inf``, ``q_max = +inf``; a problem may give finite limits), velocity limits
  kept. Every count here is a count of joints (the length of ``q``), never of Pinocchio's
  configuration variables;
* joints off the chain from the base to the flange (the Panda's fingers, a mobile base's
  wheels, a head) are locked at their neutral position, or at the value ``lock`` gives;
* ``lock`` also fixes joints *on* the chain (an arm on a torso or a rail) at a value [rad or
  m]: Pinocchio's ``buildReducedModel`` folds them into the fixed placements. A prismatic
  joint left on the chain is refused (lock it).

Pinocchio parses the URDF (its parser's own output is captured, never printed); the
reduced Pinocchio model, with a ``tool_tip`` and a ``tool_shaft_start`` frame, is kept as an
independent numeric cross-check of the CasADi kinematics. Pinocchio configurations are
built from joint angles by :meth:`Robot.pin_configuration` (``[cos, sin]`` for a continuous
joint). A run records its robot with :meth:`Robot.record`; :func:`robot_from_record`
rebuilds it and refuses a URDF whose SHA-256 changed.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import sys
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from toolkit.core.exceptions import RobotError

#: The 7-joint arms of the paper (LWR4+, Panda). Kept for callers that assume 7 joints;
#: :func:`load_robot` accepts any chain of at least :data:`MIN_JOINTS` joints.
N_JOINTS = 7
#: Fewest chain joints rcmkit accepts: tip tracking (3) + tangent-form RCM (2) leave
#: n - 5 >= 1 degrees of redundancy for the manipulability objective.
MIN_JOINTS = 6
TOOL_TIP_FRAME = "tool_tip"
TOOL_BASE_FRAME = "tool_shaft_start"
#: Version of the :meth:`Robot.record` layout.
RECORD_FORMAT = 1

_E_Z = (0.0, 0.0, 1.0)

#: Pinocchio joint short names by rcmkit kind, and the fixed axis of the aligned ones.
_REVOLUTE = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0),
             "JointModelRZ": (0.0, 0.0, 1.0), "JointModelRevoluteUnaligned": None}
_CONTINUOUS = {"JointModelRUBX": (1.0, 0.0, 0.0), "JointModelRUBY": (0.0, 1.0, 0.0),
               "JointModelRUBZ": (0.0, 0.0, 1.0), "JointModelRevoluteUnboundedUnaligned": None}
_PRISMATIC = {"JointModelPX": (1.0, 0.0, 0.0), "JointModelPY": (0.0, 1.0, 0.0),
              "JointModelPZ": (0.0, 0.0, 1.0), "JointModelPrismaticUnaligned": None}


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
    tool_axis: np.ndarray = field(default_factory=lambda: np.array(_E_Z))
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


# ---------------------------------------------------------------------------- helpers
def _error(message: str, key: str) -> RobotError:
    """A :class:`RobotError` tagged with the ``[robot]`` key at fault (``err.key``)."""
    err = RobotError(message)
    err.key = key  # type: ignore[attr-defined]
    return err


def file_sha256(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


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


def _unit_axis(v: Any, what: str) -> np.ndarray:
    a = _vector3(v, what)
    n = float(np.linalg.norm(a))
    if not n > 1e-9:
        raise _error(f"{what} must be a non-zero vector in the flange frame, got {a.tolist()}",
                     what)
    if abs(n - 1.0) > 1e-9:
        a = a / n
    return a


def _vector3(v: Any, what: str) -> np.ndarray:
    try:
        a = np.array(v, dtype=float).ravel()
    except (TypeError, ValueError):
        raise _error(f"{what} must be 3 numbers [x, y, z], got {v!r}", what) from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise _error(f"{what} must be 3 finite numbers [x, y, z], got {v!r}", what)
    return a


@contextlib.contextmanager
def captured_stderr() -> Iterator[list[str]]:
    """Capture everything written to file descriptor 2 (also by C++ code) while active.

    Yields a list that holds the captured text (one string) once the block exits.
    """
    out: list[str] = []
    try:
        sys.stderr.flush()
    except (AttributeError, ValueError):
        pass
    try:
        saved = os.dup(2)
    except OSError:  # no fd 2 (embedded interpreter): nothing to capture
        yield out
        return
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield out
        finally:
            try:
                sys.stderr.flush()
            except (AttributeError, ValueError):
                pass
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            out.append(tmp.read().decode("utf-8", errors="replace"))


def _parser_cause(text: str) -> str | None:
    """The first ``Error:`` line of urdfdom's output, without the prefix (None if none)."""
    for line in text.splitlines():
        s = line.strip()
        if s.lower().startswith("error:"):
            s = s[len("error:"):].strip()
            if s:
                return " ".join(s.split())
    return None


def _kind_and_axis(joint: Any, name: str, path: Path) -> tuple[str, np.ndarray]:
    """Kind (``revolute`` / ``continuous``) and unit axis of a chain joint."""
    kind = joint.shortname()
    for table, label in ((_REVOLUTE, "revolute"), (_CONTINUOUS, "continuous")):
        if kind in table:
            fixed = table[kind]
            a = (np.array(fixed) if fixed is not None
                 else np.asarray(joint.extract().axis, dtype=float).ravel())
            return label, a / np.linalg.norm(a)
    if kind in _PRISMATIC:
        raise _error(f"{path.name}: joint '{name}' on the chain is prismatic; rcmkit "
                     f"drives revolute joints only: lock it at a length, e.g. "
                     f"lock = {{ {name} = 0.1 }} (m)", "lock")
    raise _error(f"{path.name}: joint '{name}' on the chain is of type {kind}; only "
                 "revolute and continuous joints are supported (lock it)", "lock")


def _parse_urdf(path: Path) -> Any:
    """Pinocchio model of a URDF file, the parser's own output captured into the error."""
    import pinocchio as pin

    with captured_stderr() as err:
        try:
            model = pin.buildModelFromUrdf(str(path))
            exc: Exception | None = None
        except Exception as e:  # pinocchio raises ValueError/RuntimeError on bad XML
            model, exc = None, e
    if exc is not None:
        cause = _parser_cause(err[0] if err else "")
        if cause is None:
            s = str(exc).strip()
            cause = s.splitlines()[0] if s else type(exc).__name__
        raise RobotError(f"cannot parse URDF {path}: {cause}") from exc
    return model


def _reference_configuration(full: Any, lock: Mapping[str, float], path: Path) -> np.ndarray:
    """Neutral configuration of the full model with the lock values set; values checked."""
    import pinocchio as pin

    x = np.array(pin.neutral(full), dtype=float)
    valid = [full.names[j] for j in range(1, full.njoints)]
    for name, value in lock.items():
        if name == "universe" or not full.existJointName(name):
            raise _error(f"{path.name}: cannot lock unknown joint '{name}'; joints are: "
                         f"{', '.join(valid)}", "lock")
        try:
            val = float(value)
        except (TypeError, ValueError):
            raise _error(f"lock value of '{name}' must be a number (rad or m), "
                         f"got {value!r}", "lock") from None
        if not math.isfinite(val):
            raise _error(f"lock value of '{name}' must be finite, got {value!r}", "lock")
        j = full.getJointId(name)
        nq, nv, iq = full.nqs[j], full.nvs[j], full.idx_qs[j]
        if nv != 1:
            raise _error(f"{path.name}: joint '{name}' has {nv} degrees of freedom; only "
                         "1-DoF joints can be locked at a value", "lock")
        if nq == 2:  # continuous: cos/sin
            x[iq], x[iq + 1] = math.cos(val), math.sin(val)
            continue
        lo, hi = float(full.lowerPositionLimit[iq]), float(full.upperPositionLimit[iq])
        if lo < hi and not lo <= val <= hi:
            raise _error(f"{path.name}: lock value {val:g} of '{name}' is outside its limits "
                         f"[{lo:g}, {hi:g}]", "lock")
        x[iq] = val
    return x


# ---------------------------------------------------------------------------- loading
def load_robot(
    urdf_path: str | Path,
    flange_frame: str,
    tool_length: float = 0.30,
    name: str | None = None,
    *,
    lock: Mapping[str, float] | None = None,
    tool_axis: Sequence[float] | np.ndarray = _E_Z,
    tool_offset: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
) -> Robot:
    """Load a serial robot (n >= 6 joints) from a URDF and mount a straight tool on ``flange_frame``.

    Args:
        urdf_path: path of the URDF file.
        flange_frame: frame (link or joint name) the tool is mounted on.
        tool_length: tool length L in [m] along the tool axis (L > 0).
        name: model name; defaults to the URDF's robot name.
        lock: joint name -> fixed value [rad, or m for a prismatic joint], on or off the
            chain; other off-chain joints are locked at their neutral position.
        tool_axis: (3,) tool axis in the flange frame (normalised; default +z).
        tool_offset: (3,) flange origin -> shaft start in the flange frame [m] (default 0).

    Returns:
        The robot, with the Pinocchio model reduced to the chain and ``tool_tip`` /
        ``tool_shaft_start`` frames.

    Raises:
        RobotError: (its ``key`` attribute names the argument at fault where one is, e.g.
            ``"lock"``, ``"tool_axis"``, ``"flange_frame"``) missing or malformed file (one
            line with the parser's cause), unknown
            frame, unknown lock joint (the message lists the valid names), a lock value
            outside the joint's limits, fewer than 6 joints left on the chain, a prismatic
            or multi-DoF joint left on the chain, missing velocity limits, a bad tool frame
            or a non-positive / non-finite tool length.
    """
    import pinocchio as pin

    path = Path(os.path.abspath(urdf_path))
    if not path.is_file():
        raise RobotError(f"URDF file not found: {path}")
    try:
        L = float(tool_length)
    except (TypeError, ValueError):
        raise _error(f"tool_length must be a positive number of metres, got {tool_length!r}",
                     "tool_length") from None
    if not (np.isfinite(L) and L > 0):
        raise _error(f"tool_length must be a positive number of metres, got {tool_length!r}",
                     "tool_length")
    axis = _unit_axis(tool_axis, "tool_axis")
    offset = _vector3(tool_offset, "tool_offset")
    lock = dict(lock or {})
    sha = file_sha256(path)
    full = _parse_urdf(path)
    if not full.existFrame(flange_frame):
        names = [f.name for f in full.frames if f.name != "universe"]
        raise _error(
            f"unknown frame '{flange_frame}' in {path.name}; frames are: {', '.join(names)}",
            "flange_frame",
        )
    for reserved in (TOOL_TIP_FRAME, TOOL_BASE_FRAME):
        if full.existFrame(reserved):
            raise RobotError(f"{path.name} already has a frame named '{reserved}', which rcmkit "
                             "adds for the tool")
    x_ref = _reference_configuration(full, lock, path)
    fid = full.getFrameId(flange_frame)
    # Joints that are ancestors of the flange frame form the chain; all others are locked,
    # and so are the chain joints the lock names.
    chain_ids = []
    jid = full.frames[fid].parentJoint
    while jid > 0:
        chain_ids.append(jid)
        jid = full.parents[jid]
    chain_ids.reverse()
    locked_on_chain = [full.names[j] for j in chain_ids if full.names[j] in lock]
    locked = [j for j in range(1, full.njoints)
              if j not in chain_ids or full.names[j] in lock]
    model = pin.buildReducedModel(full, locked, x_ref) if locked else full
    n = model.njoints - 1
    if n < MIN_JOINTS:
        names = [model.names[j] for j in range(1, model.njoints)]
        after = f" after locking {', '.join(locked_on_chain)}" if locked_on_chain else ""
        raise _error(
            f"{path.name}: the chain to '{flange_frame}' has {n} joints{after} "
            f"({', '.join(names) or 'none'}); rcmkit needs at least {MIN_JOINTS} "
            "(tracking 3 + RCM 2 + 1 for manipulability)",
            "lock" if locked_on_chain else "flange_frame",
        )
    fid = model.getFrameId(flange_frame)
    frame = model.frames[fid]
    if frame.parentJoint != model.njoints - 1:
        raise RobotError(f"'{flange_frame}' is not attached to the last joint of the chain")
    chain = []
    for j in range(1, model.njoints):
        if model.parents[j] != j - 1:
            raise RobotError(f"{path.name}: joints do not form a serial chain")
        kind, ax = _kind_and_axis(model.joints[j], model.names[j], path)
        chain.append(
            JointChainLink(
                name=model.names[j],
                placement=model.jointPlacements[j].homogeneous.copy(),
                axis=ax,
                kind=kind,
            )
        )
    flange_placement = frame.placement.homogeneous.copy()
    base = pin.SE3(np.eye(3), offset.copy())
    tool = pin.SE3(np.eye(3), offset + L * axis)
    model.addFrame(
        pin.Frame(TOOL_BASE_FRAME, frame.parentJoint, fid, frame.placement * base, pin.FrameType.OP_FRAME)
    )
    model.addFrame(
        pin.Frame(TOOL_TIP_FRAME, frame.parentJoint, fid, frame.placement * tool, pin.FrameType.OP_FRAME)
    )
    q_min = np.empty(n)
    q_max = np.empty(n)
    for i, link in enumerate(chain):
        iq = model.idx_qs[i + 1]
        if link.kind == "continuous":
            q_min[i], q_max[i] = -np.inf, np.inf
        else:
            q_min[i], q_max[i] = model.lowerPositionLimit[iq], model.upperPositionLimit[iq]
    qd_max = np.asarray(model.velocityLimit, dtype=float).copy()
    box = ~np.isinf(q_min) | ~np.isinf(q_max)
    if not (np.all(np.isfinite(q_min[box])) and np.all(np.isfinite(q_max[box]))
            and np.all(q_max[box] > q_min[box])):
        raise RobotError(f"{path.name}: joint position limits missing or empty")
    if not (np.all(np.isfinite(qd_max)) and np.all(qd_max > 0)):
        bad = [c.name for c, v in zip(chain, qd_max) if not (np.isfinite(v) and v > 0)]
        raise RobotError(f"{path.name}: joint velocity limits missing or non-positive on "
                         f"{', '.join(bad)}")
    return Robot(
        name=name or model.name,
        urdf_path=str(path),
        flange_frame=flange_frame,
        tool_length=L,
        joint_names=tuple(c.name for c in chain),
        chain=tuple(chain),
        flange_placement=flange_placement,
        q_min=q_min,
        q_max=q_max,
        qd_max=qd_max,
        pin_model=model,
        urdf_sha256=sha,
        lock=tuple(sorted((k, float(v)) for k, v in lock.items())),
        tool_axis=axis,
        tool_offset=offset,
    )


def robot_from_record(record: Mapping[str, Any]) -> Robot:
    """Rebuild the robot a :meth:`Robot.record` describes, from its URDF (never from a name).

    The URDF is read at the recorded absolute path; if that file is gone, a URDF shipped
    with rcmkit or example-robot-data whose SHA-256 matches the record is used instead.

    Raises:
        RobotError: a malformed record, a missing URDF, a URDF whose SHA-256 differs from
            the recorded one, or joint names that differ from the recorded columns of q.
    """
    if not isinstance(record, Mapping):
        raise RobotError(f"a robot record must be a table, got {type(record).__name__}")
    missing = [k for k in ("urdf", "urdf_sha256", "flange_frame", "joint_names", "tool_length")
               if k not in record]
    if missing:
        raise RobotError(f"robot record lacks {', '.join(missing)}")
    urdf = Path(str(record["urdf"]))
    sha = str(record["urdf_sha256"])
    if not urdf.is_file():
        alt = next((p for p in _shipped_urdfs() if file_sha256(p) == sha), None)
        if alt is None:
            raise RobotError(f"the recorded URDF {urdf} is not found (SHA-256 {sha[:12]}...)")
        urdf = alt
    have = file_sha256(urdf)
    if have != sha:
        raise RobotError(f"the URDF {urdf} changed since the run was recorded: SHA-256 "
                         f"{have[:12]}... != recorded {sha[:12]}...")
    lock = record.get("lock") or {}
    if not isinstance(lock, Mapping):
        raise RobotError("robot record: lock must be a table of joint name -> value")
    robot = load_robot(
        urdf, str(record["flange_frame"]), record["tool_length"], name=record.get("name"),
        lock=lock, tool_axis=record.get("tool_axis", _E_Z),
        tool_offset=record.get("tool_offset", (0.0, 0.0, 0.0)),
    )
    if list(robot.joint_names) != list(record["joint_names"]):
        raise RobotError(f"robot record: joints {list(record['joint_names'])} differ from "
                         f"the URDF's chain {list(robot.joint_names)}")
    return robot


def _shipped_urdfs() -> list[Path]:
    paths = [lwr4p_urdf_path()]
    try:
        paths.append(_panda_urdf_path())
    except RobotError:
        pass
    return [p for p in paths if p.is_file()]


def lwr4p_urdf_path() -> Path:
    """Path of the KUKA LWR4+ URDF shipped in the package."""
    return Path(str(resources.files("toolkit") / "data" / "lwr4p.urdf"))


def lwr4p(tool_length: float = 0.30, **tool: Any) -> Robot:
    """The KUKA LWR4+ of DESIGN §2.1 with a straight tool of ``tool_length`` [m].

    ``tool`` takes :func:`load_robot`'s keyword options (``lock``, ``tool_axis``,
    ``tool_offset``).
    """
    return load_robot(lwr4p_urdf_path(), "lwr_flange", tool_length, name="lwr4p", **tool)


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


def _panda_urdf_path() -> Path:
    return example_robot_data_dir() / "panda_description" / "urdf" / "panda.urdf"


def panda(tool_length: float = 0.30, **tool: Any) -> Robot:
    """The Franka Panda of ``example-robot-data`` (fingers locked), tool on ``panda_link8``.

    ``tool`` takes :func:`load_robot`'s keyword options (``lock``, ``tool_axis``,
    ``tool_offset``).
    """
    return load_robot(_panda_urdf_path(), "panda_link8", tool_length, name="panda", **tool)


ROBOTS = {"lwr4p": lwr4p, "panda": panda}


def robot_by_name(name: str, tool_length: float = 0.30, **tool: Any) -> Robot:
    """Build a named robot (``lwr4p`` or ``panda``); ``tool`` as for :func:`load_robot`.

    Raises:
        RobotError: unknown name (or any error of :func:`load_robot`).
    """
    try:
        factory = ROBOTS[name]
    except KeyError:
        raise RobotError(f"unknown robot '{name}'; available: {', '.join(ROBOTS)}") from None
    return factory(tool_length, **tool)
