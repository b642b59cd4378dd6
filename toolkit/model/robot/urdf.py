"""Reading a serial arm from a URDF: the chain to the flange, locked joints, limits, the tool.

:func:`load_robot` parses the file with Pinocchio (the parser's own output is captured,
never printed, and its first ``Error:`` line becomes the message), finds the chain of joints
from the base to the flange frame, and folds every other joint into fixed placements with
Pinocchio's ``buildReducedModel``:

* ``revolute`` joints keep their URDF position box; ``continuous`` joints get none
  (``q_min = -inf``, ``q_max = +inf``; a problem may give finite limits); velocity limits
  are kept and must be positive;
* joints off the chain (the Panda's fingers, a mobile base's wheels, a head) are locked at
  their neutral position, or at the value ``lock`` gives;
* ``lock`` also fixes joints *on* the chain (an arm on a torso or a rail) at a value [rad or
  m]; a prismatic joint left on the chain is refused (lock it, inside its limits).

The tool frames ``tool_tip`` and ``tool_shaft_start`` are added to the reduced model.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.core.exceptions import RobotError
from toolkit.core.files import file_sha256
from toolkit.core.values import finite_number, finite_xyz, format_number
from toolkit.model.robot.robot import (
    DEFAULT_TOOL_AXIS,
    MIN_JOINTS,
    TOOL_BASE_FRAME,
    TOOL_TIP_FRAME,
    JointChainLink,
    Robot,
)

#: Largest URDF file read [bytes]: the robots of example-robot-data are under 1 MB, so
#: 32 MiB refuses only what is not a robot description (a 20 GB sparse file at once).
MAX_URDF_BYTES = 32 * 2**20

#: Pinocchio joint short names by rcmkit kind, and the fixed axis of the aligned ones.
_REVOLUTE = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0),
             "JointModelRZ": (0.0, 0.0, 1.0), "JointModelRevoluteUnaligned": None}
_CONTINUOUS = {"JointModelRUBX": (1.0, 0.0, 0.0), "JointModelRUBY": (0.0, 1.0, 0.0),
               "JointModelRUBZ": (0.0, 0.0, 1.0), "JointModelRevoluteUnboundedUnaligned": None}
_PRISMATIC = {"JointModelPX": (1.0, 0.0, 0.0), "JointModelPY": (0.0, 1.0, 0.0),
              "JointModelPZ": (0.0, 0.0, 1.0), "JointModelPrismaticUnaligned": None}


def _xyz(v: Any, what: str) -> np.ndarray:
    """``v`` as a (3,) array of finite numbers; a :class:`RobotError` on ``what`` otherwise."""
    try:
        return np.array(finite_xyz(v))
    except ValueError as e:
        raise RobotError(f"{what} {e}", key=what) from None


def _unit_axis(v: Any, what: str) -> np.ndarray:
    """``v`` (3 finite numbers, not zero) normalised to unit length."""
    a = _xyz(v, what)
    big = float(np.max(np.abs(a)))
    if big > 1.0:  # normalise from the largest component first: no overflow at 1e308
        a = a / big
    n = float(np.linalg.norm(a))
    if not n > 1e-9:
        raise RobotError(f"{what} must be a non-zero vector in the flange frame, got "
                             f"{a.tolist()}", key=what)
    if abs(n - 1.0) > 1e-9:
        a = a / n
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


def _kind_and_axis(model: Any, j: int, path: Path) -> tuple[str, np.ndarray]:
    """Kind (``revolute`` / ``continuous``) and unit axis of the chain joint ``j`` of ``model``.

    A prismatic joint is refused with a lock value to try: the middle of its limits (0 when
    the URDF gives none), so the hint itself is a valid lock.
    """
    joint, name = model.joints[j], model.names[j]
    kind = joint.shortname()
    for table, label in ((_REVOLUTE, "revolute"), (_CONTINUOUS, "continuous")):
        if kind in table:
            fixed = table[kind]
            a = (np.array(fixed) if fixed is not None
                 else np.asarray(joint.extract().axis, dtype=float).ravel())
            return label, a / np.linalg.norm(a)
    if kind in _PRISMATIC:
        iq = model.idx_qs[j]
        lo, hi = float(model.lowerPositionLimit[iq]), float(model.upperPositionLimit[iq])
        bounded = math.isfinite(lo) and math.isfinite(hi) and lo <= hi
        value = 0.5 * (lo + hi) if bounded else 0.0
        within = f", within its limits [{lo:g}, {hi:g}] m" if bounded else ""
        raise RobotError(f"{path.name}: joint '{name}' on the chain is prismatic; rcmkit "
                             f"drives revolute joints only: lock it at a length{within}, e.g. "
                             f"lock = {{ {name} = {value:g} }} (m)", key="lock")
    raise RobotError(f"{path.name}: joint '{name}' on the chain is of type {kind}; only "
                     "revolute and continuous joints are supported (lock it)", key="lock")


def urdf_sha256(path: Path) -> str:
    """SHA-256 (hex) of a URDF file of at most :data:`MAX_URDF_BYTES`, hashed in chunks.

    Raises:
        RobotError: the file is larger, or cannot be read.
    """
    try:
        return file_sha256(path, max_bytes=MAX_URDF_BYTES)
    except ValueError as e:
        raise RobotError(f"{path}: {e} for a URDF") from None
    except OSError as e:
        raise RobotError(f"cannot read URDF {path} ({e.strerror or e})") from None


def check_plain_xml(path: Path) -> None:
    """Refuse a URDF that declares XML entities (a ``<!DOCTYPE>`` with ``<!ENTITY>``).

    Pinocchio's parser (urdfdom, TinyXML) leaves entities unexpanded while Python's XML
    parser, which writes the dynamic regime's model (:meth:`DynamicsModel.write_urdf`),
    expands internal ones and fails on external ones: the two regimes would read different
    robots from one file. So both refuse it, and neither expands a billion laughs nor reads
    an external file. Syntax errors are left to Pinocchio's parser (its message is kept).

    Raises:
        RobotError: the file declares an entity (or refers to an external one).
    """
    import xml.parsers.expat

    class _Declared(Exception):
        pass

    def refuse(*_: Any) -> None:
        raise _Declared

    parser = xml.parsers.expat.ParserCreate()
    parser.EntityDeclHandler = refuse
    parser.ExternalEntityRefHandler = refuse  # type: ignore[assignment]
    parser.SetParamEntityParsing(xml.parsers.expat.XML_PARAM_ENTITY_PARSING_NEVER)
    try:
        with open(path, "rb") as f:
            parser.ParseFile(f)
    except _Declared:
        raise RobotError(f"{path.name} declares XML entities (<!DOCTYPE ... <!ENTITY ...>); "
                         "rcmkit reads plain URDF only: write the values out") from None
    except xml.parsers.expat.ExpatError:
        return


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
            raise RobotError(f"{path.name}: cannot lock unknown joint '{name}'; joints are: "
                             f"{', '.join(valid)}", key="lock")
        try:
            val = finite_number(value, "a number (rad or m)")
        except ValueError as e:
            raise RobotError(f"lock value of '{name}' {e}", key="lock") from None
        j = full.getJointId(name)
        nq, nv, iq = full.nqs[j], full.nvs[j], full.idx_qs[j]
        if nv != 1:
            raise RobotError(f"{path.name}: joint '{name}' has {nv} degrees of freedom; only "
                             "1-DoF joints can be locked at a value", key="lock")
        if nq == 2:  # continuous: cos/sin
            x[iq], x[iq + 1] = math.cos(val), math.sin(val)
            continue
        lo, hi = float(full.lowerPositionLimit[iq]), float(full.upperPositionLimit[iq])
        if lo < hi and not lo <= val <= hi:
            raise RobotError(f"{path.name}: lock value {val:g} of '{name}' is outside its limits "
                             f"[{lo:g}, {hi:g}]", key="lock")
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
    tool_axis: Sequence[float] | np.ndarray = DEFAULT_TOOL_AXIS,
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
            line with the parser's cause), a file over :data:`MAX_URDF_BYTES` or declaring
            XML entities (:func:`check_plain_xml`), unknown
            frame, unknown lock joint (the message lists the valid names), a lock value
            outside the joint's limits, fewer than 6 joints left on the chain, a prismatic
            or multi-DoF joint left on the chain, missing velocity limits, a bad tool frame
            or a non-positive / non-finite tool length.
    """
    import pinocchio as pin

    path = Path(os.path.abspath(urdf_path))
    if not path.is_file():
        raise RobotError(f"URDF file not found: {path}")
    sha = urdf_sha256(path)
    check_plain_xml(path)
    try:
        L = finite_number(tool_length, "a positive number of metres")
    except ValueError as e:
        raise RobotError(f"tool_length {e}", key="tool_length") from None
    if not L > 0:
        raise RobotError(f"tool_length must be a positive number of metres, got "
                             f"{format_number(L)}", key="tool_length")
    axis = _unit_axis(tool_axis, "tool_axis")
    offset = _xyz(tool_offset, "tool_offset")
    lock = dict(lock or {})
    full = _parse_urdf(path)
    if not full.existFrame(flange_frame):
        names = [f.name for f in full.frames if f.name != "universe"]
        raise RobotError(
            f"unknown frame '{flange_frame}' in {path.name}; frames are: {', '.join(names)}",
            key="flange_frame",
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
        raise RobotError(
            f"{path.name}: the chain to '{flange_frame}' has {n} joints{after} "
            f"({', '.join(names) or 'none'}); rcmkit needs at least {MIN_JOINTS} "
            "(tracking 3 + RCM 2 + 1 for manipulability)",
            key="lock" if locked_on_chain else "flange_frame",
        )
    fid = model.getFrameId(flange_frame)
    frame = model.frames[fid]
    if frame.parentJoint != model.njoints - 1:
        raise RobotError(f"'{flange_frame}' is not attached to the last joint of the chain")
    chain = []
    for j in range(1, model.njoints):
        if model.parents[j] != j - 1:
            raise RobotError(f"{path.name}: joints do not form a serial chain")
        kind, ax = _kind_and_axis(model, j, path)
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
