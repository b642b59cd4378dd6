"""Robots: the shipped KUKA LWR4+ and any serial URDF arm, with a straight surgical tool.

One concept per module:

* :mod:`~toolkit.model.robot.robot`: the :class:`Robot` model (chain, limits, tool frame,
  the Pinocchio cross-check, its JSON record);
* :mod:`~toolkit.model.robot.urdf`: :func:`load_robot`, reading a serial arm from a URDF
  (chain to the flange, locked joints, the tool frames);
* :mod:`~toolkit.model.robot.catalogue`: the known arms by name (:data:`ROBOTS`) and
  :func:`robot_from_record`, which rebuilds a recorded robot and refuses a changed URDF.

This package re-exports the public names, so ``from toolkit.model.robot import load_robot``
keeps working.
"""

from __future__ import annotations

from toolkit.model.robot.catalogue import (
    ROBOTS,
    example_robot_data_dir,
    lwr4p,
    lwr4p_urdf_path,
    panda,
    robot_by_name,
    robot_from_record,
)
from toolkit.model.robot.robot import (
    DEFAULT_TOOL_AXIS,
    MIN_JOINTS,
    N_JOINTS,
    RECORD_FORMAT,
    TOOL_BASE_FRAME,
    TOOL_TIP_FRAME,
    JointChainLink,
    Robot,
    tangent_axes,
)
from toolkit.model.robot.urdf import captured_stderr, load_robot

__all__ = [
    "DEFAULT_TOOL_AXIS", "MIN_JOINTS", "N_JOINTS", "RECORD_FORMAT", "ROBOTS", "TOOL_BASE_FRAME",
    "TOOL_TIP_FRAME", "JointChainLink", "Robot", "captured_stderr", "example_robot_data_dir",
    "load_robot", "lwr4p", "lwr4p_urdf_path", "panda", "robot_by_name", "robot_from_record",
    "tangent_axes",
]
