"""The rigid-body model of the dynamic regime: the robot chain plus the tool as a body.

The chain is :attr:`toolkit.robot.Robot.pin_model` (the URDF parsed by Pinocchio, off-chain
joints locked), reused as is. The instrument is appended to the last joint as a rigid body:
a solid rod of mass ``m_tool`` [kg] (default :data:`DEFAULT_TOOL_MASS` = 0.3 kg, the order of a
laparoscopic instrument with its adapter), length L = ``robot.tool_length`` along the flange z
axis, radius ``r`` (default 4 mm), centre of mass at mid-shaft ``p_flange + (L/2) z_flange``,
inertia about the CoM ``diag(m (3r^2 + L^2)/12, m (3r^2 + L^2)/12, m r^2/2)`` in flange axes.

Joint armature (reflected rotor inertia, added to the diagonal of M(q) by CRBA and used by ABA)
defaults to :data:`DEFAULT_ARMATURE`. It is an assumption, not an identified value: the real LWR
joint is elastic with a joint-torque loop, and some rotor inertia is needed for the Table I joint
damping (1 N m s/rad on joint 7, whose link inertia about its axis is 7e-5 kg m^2) to be a stable
discrete-time law at 1 kHz; it is recorded in every run's meta.

:meth:`DynamicsModel.write_urdf` writes the source URDF plus the tool link (and states the
armature in a comment), so a run records a file anyone can re-integrate.
"""

from __future__ import annotations

import hashlib
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.exceptions import DynamicsError
from toolkit.robot import Robot

DEFAULT_TOOL_MASS = 0.3  # kg
DEFAULT_TOOL_RADIUS = 0.004  # m
#: Assumed reflected rotor inertia per joint [kg m^2] (see the module docstring).
DEFAULT_ARMATURE = (0.1, 0.1, 0.05, 0.05, 0.02, 0.01, 0.01)
TOOL_LINK = "rcmkit_tool"


@dataclass(frozen=True)
class ToolBody:
    """The instrument as a rigid rod on the flange.

    Attributes:
        mass: [kg] (>= 0).
        length: [m] along the flange z axis.
        radius: [m].
    """

    mass: float
    length: float
    radius: float = DEFAULT_TOOL_RADIUS

    @property
    def com_flange(self) -> np.ndarray:
        """Centre of mass (3,) in the flange frame [m]."""
        return np.array([0.0, 0.0, 0.5 * self.length])

    @property
    def inertia_com(self) -> np.ndarray:
        """Rotational inertia (3, 3) about the CoM, flange axes [kg m^2]."""
        m, r, L = self.mass, self.radius, self.length
        ixx = m * (3.0 * r * r + L * L) / 12.0
        return np.diag([ixx, ixx, 0.5 * m * r * r])

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready description (mass, length, radius, CoM and inertia in the flange frame)."""
        return {"mass": self.mass, "length": self.length, "radius": self.radius,
                "com_flange": self.com_flange.tolist(), "inertia_com": self.inertia_com.tolist(),
                "attached_to": "flange frame"}


@dataclass(frozen=True)
class DynamicsModel:
    """Pinocchio model of chain + tool body.

    Attributes:
        robot: the kinematic robot (its ``pin_model`` is the chain this model extends).
        model: Pinocchio model (nq = 7) with the tool body merged into the last joint's body.
        tool: the tool body.
        armature: (7,) reflected rotor inertia [kg m^2] (also in ``model.armature``).
        tau_max: (7,) symmetric torque limits [N m] (the URDF ``effort``).
        mass_scale: factor applied to every body's mass and inertia (1 = nominal; see
            :meth:`scaled`, used for the controller's model under model mismatch).
    """

    robot: Robot
    model: Any = field(repr=False)
    tool: ToolBody
    armature: np.ndarray
    tau_max: np.ndarray
    mass_scale: float = 1.0

    @property
    def body_masses(self) -> np.ndarray:
        """Mass of each moving body (7,) [kg], the tool included in the last one."""
        return np.array([self.model.inertias[j].mass for j in range(1, self.model.njoints)])

    def scaled(self, mass_scale: float) -> DynamicsModel:
        """The same model with every mass and inertia (tool included) times ``mass_scale``.

        Raises:
            DynamicsError: ``mass_scale`` not positive and finite.
        """
        import pinocchio as pin

        if not (np.isfinite(mass_scale) and mass_scale > 0):
            raise DynamicsError(f"mass_scale must be positive, got {mass_scale!r}")
        m = pin.Model(self.model)
        for j in range(1, m.njoints):
            Y = m.inertias[j]
            m.inertias[j] = pin.Inertia(Y.mass * mass_scale, Y.lever.copy(), Y.inertia * mass_scale)
        return DynamicsModel(self.robot, m, self.tool, self.armature.copy(), self.tau_max.copy(),
                             self.mass_scale * mass_scale)

    def write_urdf(self, directory: str | Path | None = None) -> Path:
        """Write the robot's URDF with the tool as a fixed link on the flange; return its path.

        The file name carries a hash of its content, so the same model is written once. The
        armature (no URDF element exists for it) is stated in a comment at the top.

        Raises:
            DynamicsError: the flange frame is not a link of the URDF.
        """
        if self.mass_scale != 1.0:
            raise DynamicsError("write_urdf writes the nominal model only (mass_scale = 1)")
        tree = ET.parse(self.robot.urdf_path)
        root = tree.getroot()
        flange = self.robot.flange_frame
        if not any(el.get("name") == flange for el in root.findall("link")):
            raise DynamicsError(f"flange frame '{flange}' is not a link of {self.robot.urdf_path}")
        # A fixed link under the flange adds a frame only: the chain found by load_robot is unchanged.
        t = self.tool
        link = ET.SubElement(root, "link", name=TOOL_LINK)
        inertial = ET.SubElement(link, "inertial")
        c = [float(v) for v in t.com_flange]
        ET.SubElement(inertial, "origin", xyz=f"{c[0]!r} {c[1]!r} {c[2]!r}", rpy="0 0 0")
        ET.SubElement(inertial, "mass", value=repr(float(t.mass)))
        I = t.inertia_com
        ET.SubElement(inertial, "inertia", ixx=repr(float(I[0, 0])), ixy="0", ixz="0",
                      iyy=repr(float(I[1, 1])), iyz="0", izz=repr(float(I[2, 2])))
        joint = ET.SubElement(root, "joint", name=f"{TOOL_LINK}_joint", type="fixed")
        ET.SubElement(joint, "parent", link=flange)
        ET.SubElement(joint, "child", link=TOOL_LINK)
        ET.SubElement(joint, "origin", xyz="0 0 0", rpy="0 0 0")
        body = ET.tostring(root, encoding="unicode")
        note = (f"<!-- rcmkit dynamic-regime model: {Path(self.robot.urdf_path).resolve()} plus the "
                f"tool link '{TOOL_LINK}' (rod, mass {t.mass} kg, length {t.length} m, radius "
                f"{t.radius} m, CoM at mid-shaft). Joint armature [kg m^2] (added to M(q)): "
                f"{[float(a) for a in self.armature]}. Masses scaled by {self.mass_scale}. -->\n")
        text = '<?xml version="1.0"?>\n' + note + body + "\n"
        digest = hashlib.sha1(text.encode()).hexdigest()[:12]
        default = Path(tempfile.gettempdir()) / "rcmkit-dynamics"
        out_dir = Path(directory) if directory is not None else default
        out_dir.mkdir(parents=True, exist_ok=True)
        path = (out_dir / f"{self.robot.name}_tool_{digest}.urdf").resolve()
        if not path.exists():
            tmp = path.with_suffix(".tmp")
            tmp.write_text(text)
            tmp.replace(path)
        return path


def build_dynamics_model(
    robot: Robot,
    tool_mass: float = DEFAULT_TOOL_MASS,
    tool_radius: float = DEFAULT_TOOL_RADIUS,
    armature: tuple[float, ...] | np.ndarray | None = DEFAULT_ARMATURE,
) -> DynamicsModel:
    """Chain of ``robot`` + tool body of ``tool_mass`` [kg] on the flange.

    Args:
        robot: a loaded robot (its URDF must carry inertials and ``effort`` limits).
        tool_mass: tool mass [kg], >= 0.
        tool_radius: tool shaft radius [m], >= 0.
        armature: (7,) reflected rotor inertia [kg m^2]; ``None`` keeps the URDF's (usually 0).

    Raises:
        DynamicsError: the URDF has no inertials or no torque limits, or a bad argument.
    """
    import pinocchio as pin

    if not (np.isfinite(tool_mass) and tool_mass >= 0):
        raise DynamicsError(f"tool_mass must be >= 0 kg, got {tool_mass!r}")
    if not (np.isfinite(tool_radius) and tool_radius >= 0):
        raise DynamicsError(f"tool_radius must be >= 0 m, got {tool_radius!r}")
    model = pin.Model(robot.pin_model)
    chain_mass = sum(model.inertias[j].mass for j in range(1, model.njoints))
    if chain_mass <= 0:
        raise DynamicsError(f"{robot.urdf_path}: the chain has no inertials (total mass 0)")
    tau_max = np.asarray(model.effortLimit, dtype=float).copy()
    if not (np.all(np.isfinite(tau_max)) and np.all(tau_max > 0)):
        raise DynamicsError(f"{robot.urdf_path}: joint torque (effort) limits missing")
    tool = ToolBody(float(tool_mass), robot.tool_length, float(tool_radius))
    if tool.mass > 0:
        flange = pin.SE3(robot.flange_placement[:3, :3], robot.flange_placement[:3, 3])
        Y_flange = pin.Inertia(tool.mass, tool.com_flange, tool.inertia_com)
        model.appendBodyToJoint(model.njoints - 1, flange.act(Y_flange), pin.SE3.Identity())
    if armature is not None:
        arm = np.asarray(armature, dtype=float)
        if arm.shape != (model.nv,) or not np.all(np.isfinite(arm)) or np.any(arm < 0):
            raise DynamicsError(f"armature must be {model.nv} values >= 0 kg m^2, got {armature!r}")
        model.armature[:] = arm
    return DynamicsModel(robot, model, tool, np.asarray(model.armature, dtype=float).copy(), tau_max)
