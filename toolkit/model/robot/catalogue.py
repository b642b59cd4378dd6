"""The catalogue of known arms (KUKA LWR4+, Franka Panda) and rebuilding a recorded robot.

:func:`robot_by_name` builds an arm of :data:`ROBOTS` by name; :func:`robot_from_record`
rebuilds the robot a run recorded (:meth:`~toolkit.model.robot.robot.Robot.record`), from
the recorded URDF or, when that file is gone, from a catalogue URDF with the same SHA-256,
and refuses a URDF whose SHA-256 changed.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from toolkit.core.exceptions import RobotError
from toolkit.model.robot.robot import DEFAULT_TOOL_AXIS, Robot
from toolkit.model.robot.urdf import load_robot, urdf_sha256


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
        alt = next((p for p in _shipped_urdfs() if urdf_sha256(p) == sha), None)
        if alt is None:
            raise RobotError(f"the recorded URDF {urdf} is not found (SHA-256 {sha[:12]}...)")
        urdf = alt
    have = urdf_sha256(urdf)
    if have != sha:
        raise RobotError(f"the URDF {urdf} changed since the run was recorded: SHA-256 "
                         f"{have[:12]}... != recorded {sha[:12]}...")
    lock = record.get("lock") or {}
    if not isinstance(lock, Mapping):
        raise RobotError("robot record: lock must be a table of joint name -> value")
    robot = load_robot(
        urdf, str(record["flange_frame"]), record["tool_length"], name=record.get("name"),
        lock=lock, tool_axis=record.get("tool_axis", DEFAULT_TOOL_AXIS),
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
