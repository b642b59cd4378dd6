"""The rigid-body model of the dynamic regime: the robot chain plus the tool as a body.

The chain is :attr:`toolkit.model.robot.Robot.pin_model` (the URDF parsed by Pinocchio, off-chain
joints locked), reused as is: any serial arm whose URDF carries inertials and ``effort`` limits
(n joints, revolute or continuous) gets the same rigid-body model. The instrument is appended
to the last joint as a rigid body: a solid rod of mass ``m_tool`` [kg] (default
:data:`DEFAULT_TOOL_MASS` = 0.3 kg, the order of a laparoscopic instrument with its adapter),
length L = ``robot.tool_length`` along the robot's unit tool axis ``a`` (flange frame; +z by
default) from the shaft start ``o = robot.tool_offset``, radius ``r`` (default 4 mm), centre of
mass at mid-shaft ``o + (L/2) a``, inertia about the CoM
``m (3r^2 + L^2)/12 (I - a a^T) + m r^2/2 a a^T`` in flange axes (``diag`` for a = +z).

**Joint angles.** The dynamic regime's state is the chain's joint angles q (n,) and velocities
(n,), as in the kinematic regime. On an arm with continuous joints Pinocchio's configuration is
``[cos, sin]`` for those joints; :meth:`DynamicsModel.configuration` converts (the identity on
arms without continuous joints), and the angles are integrated (``q+ = q + h v``).

Joint armature (reflected rotor inertia, added to the diagonal of M(q) by CRBA and used by ABA)
defaults to :data:`DEFAULT_ARMATURE` on 7-joint arms. It is an assumption, not an identified
value: the real LWR joint is elastic with a joint-torque loop, and some rotor inertia is needed
for the Table I joint damping (1 N m s/rad on joint 7, whose link inertia about its axis is
7e-5 kg m^2) to be a stable discrete-time law at 1 kHz; it is recorded in every run's meta. On
arms with another number of joints the default is the same assumption scaled by each joint's
effort limit (:func:`default_armature`: ``0.1 kg m^2 * tau_max / 176 N m``, the LWR4+'s first
joint as the unit; on the LWR4+ this gives 0.1 ... 0.022 against the table's 0.1 ... 0.01).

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

from toolkit.core.exceptions import DynamicsError
from toolkit.core.files import safe_file_name
from toolkit.core.runfile import atomic_write_bytes
from toolkit.core.values import describe_value
from toolkit.model.robot import Robot

DEFAULT_TOOL_MASS = 0.3  # kg
DEFAULT_TOOL_RADIUS = 0.004  # m
#: Assumed reflected rotor inertia per joint [kg m^2] (see the module docstring).
DEFAULT_ARMATURE = (0.1, 0.1, 0.05, 0.05, 0.02, 0.01, 0.01)
#: The unit of the effort-scaled defaults on arms without 7 joints: the LWR4+'s joint 1.
_REF_EFFORT = 176.0  # N m
_REF_ARMATURE = DEFAULT_ARMATURE[0]  # kg m^2
TOOL_LINK = "rcmkit_tool"


def effort_limits(robot: Robot) -> np.ndarray:
    """The chain's URDF ``effort`` limits (n,) [N m] (Pinocchio's ``effortLimit``)."""
    return np.asarray(robot.pin_model.effortLimit, dtype=float).copy()


def check_dynamics_ready(robot: Robot) -> None:
    """Raise unless ``robot``'s URDF can be simulated: inertials (mass > 0) and torque limits.

    Raises:
        DynamicsError: one line naming the URDF and what is missing.
    """
    model = robot.pin_model
    masses = [model.inertias[j].mass for j in range(1, model.njoints)]
    if not sum(masses) > 0:
        raise DynamicsError(f"{robot.urdf_path}: the chain has no inertials (total mass 0); the "
                            "dynamic regime needs <inertial> elements")
    tau_max = effort_limits(robot)
    bad = [robot.joint_names[i] for i in range(len(tau_max))
           if not (np.isfinite(tau_max[i]) and tau_max[i] > 0)]
    if bad:
        raise DynamicsError(f"{robot.urdf_path}: joint torque (effort) limits missing or zero on "
                            f"{', '.join(bad)}")


def default_armature(robot: Robot) -> tuple[float, ...]:
    """Default armature (n,) [kg m^2] of ``robot``.

    :data:`DEFAULT_ARMATURE` on 7-joint arms, else ``0.1 kg m^2 * tau_max / 176 N m`` per joint
    (module docstring).
    """
    if robot.nq == len(DEFAULT_ARMATURE):
        return DEFAULT_ARMATURE
    return tuple(float(_REF_ARMATURE * t / _REF_EFFORT) for t in effort_limits(robot))


@dataclass(frozen=True)
class ToolBody:
    """The instrument as a rigid rod on the flange.

    Attributes:
        mass: [kg] (>= 0).
        length: [m] along the tool axis.
        radius: [m].
        axis: (3,) unit tool axis in the flange frame (default +z).
        offset: (3,) flange origin -> shaft start in the flange frame [m] (default 0).
    """

    mass: float
    length: float
    radius: float = DEFAULT_TOOL_RADIUS
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def com_flange(self) -> np.ndarray:
        """Centre of mass (3,) in the flange frame [m]: mid-shaft."""
        return np.asarray(self.offset, dtype=float) + 0.5 * self.length * np.asarray(self.axis, dtype=float)

    @property
    def inertia_com(self) -> np.ndarray:
        """Rotational inertia (3, 3) about the CoM, flange axes [kg m^2]."""
        m, r, L = self.mass, self.radius, self.length
        a = np.asarray(self.axis, dtype=float)
        aa = np.outer(a, a)
        return m * (3.0 * r * r + L * L) / 12.0 * (np.eye(3) - aa) + 0.5 * m * r * r * aa

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready description (mass, length, radius, axis, CoM and inertia in the flange frame)."""
        return {"mass": self.mass, "length": self.length, "radius": self.radius,
                "axis": list(self.axis), "offset": list(self.offset),
                "com_flange": self.com_flange.tolist(), "inertia_com": self.inertia_com.tolist(),
                "attached_to": "flange frame"}


@dataclass(frozen=True)
class DynamicsModel:
    """Pinocchio model of chain + tool body.

    Attributes:
        robot: the kinematic robot (its ``pin_model`` is the chain this model extends).
        model: Pinocchio model (nv = n joints) with the tool body merged into the last joint's body.
        tool: the tool body.
        armature: (n,) reflected rotor inertia [kg m^2] (also in ``model.armature``).
        tau_max: (n,) symmetric torque limits [N m] (the URDF ``effort``).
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
    def has_continuous(self) -> bool:
        """Whether some chain joint is continuous (Pinocchio configuration [cos, sin])."""
        return bool(self.model.nq != self.model.nv)

    def configuration(self, q: np.ndarray) -> np.ndarray:
        """Pinocchio configuration of joint angles ``q`` (n,) (``q`` itself without continuous joints)."""
        return self.robot.pin_configuration(q) if self.has_continuous else q

    @property
    def body_masses(self) -> np.ndarray:
        """Mass of each moving body (n,) [kg], the tool included in the last one."""
        return np.array([self.model.inertias[j].mass for j in range(1, self.model.njoints)])

    def scaled(self, mass_scale: float) -> DynamicsModel:
        """The same model with every mass and inertia (tool included) times ``mass_scale``.

        Raises:
            DynamicsError: ``mass_scale`` not positive and finite.
        """
        import pinocchio as pin

        if not (np.isfinite(mass_scale) and mass_scale > 0):
            raise DynamicsError(f"mass_scale must be positive, got {describe_value(mass_scale)}")
        m = pin.Model(self.model)
        for j in range(1, m.njoints):
            Y = m.inertias[j]
            m.inertias[j] = pin.Inertia(Y.mass * mass_scale, Y.lever.copy(), Y.inertia * mass_scale)
        return DynamicsModel(self.robot, m, self.tool, self.armature.copy(), self.tau_max.copy(),
                             self.mass_scale * mass_scale)

    def write_urdf(self, directory: str | Path | None = None) -> Path:
        """Write the robot's URDF with the tool as a fixed link on the flange; return its path.

        The file is ``<name>_tool_<hash>.urdf`` in ``directory``: ``<name>`` is the robot's
        name reduced to letters, digits, ``-`` and ``_`` (:func:`toolkit.core.files.safe_file_name`,
        so a name such as ``../../x/evil`` or ``/etc/x`` cannot leave ``directory``), and the
        hash is of the content, so the same model is written once. An existing file of that
        name is kept only if it holds exactly this content; otherwise (truncated, edited) it
        is replaced. The write is atomic (a temporary file renamed onto the name); a
        symlink of that name is removed, never followed. The armature (no URDF element exists
        for it) is stated in a comment at the top.

        Raises:
            DynamicsError: the source URDF changed since the robot was loaded, cannot be
                parsed, or its flange frame is not a link of it.
        """
        if self.mass_scale != 1.0:
            raise DynamicsError("write_urdf writes the nominal model only (mass_scale = 1)")
        src = Path(self.robot.urdf_path)
        try:
            data = src.read_bytes()
        except OSError as e:
            raise DynamicsError(f"cannot read the URDF {src} ({e.strerror or e})") from None
        if self.robot.urdf_sha256 and hashlib.sha256(data).hexdigest() != self.robot.urdf_sha256:
            raise DynamicsError(f"the URDF {src} changed since the robot was loaded")
        try:
            root = ET.fromstring(data)
        except ET.ParseError as e:
            raise DynamicsError(f"cannot parse the URDF {src} as XML ({e})") from None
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
        ET.SubElement(inertial, "inertia", ixx=repr(float(I[0, 0])), ixy=repr(float(I[0, 1])),
                      ixz=repr(float(I[0, 2])), iyy=repr(float(I[1, 1])), iyz=repr(float(I[1, 2])),
                      izz=repr(float(I[2, 2])))
        joint = ET.SubElement(root, "joint", name=f"{TOOL_LINK}_joint", type="fixed")
        ET.SubElement(joint, "parent", link=flange)
        ET.SubElement(joint, "child", link=TOOL_LINK)
        ET.SubElement(joint, "origin", xyz="0 0 0", rpy="0 0 0")
        body = ET.tostring(root, encoding="unicode")
        note = (f"rcmkit dynamic-regime model: {src.resolve()} plus the "
                f"tool link '{TOOL_LINK}' (rod, mass {t.mass} kg, length {t.length} m, radius "
                f"{t.radius} m, axis {list(t.axis)} from {list(t.offset)} in the flange frame, CoM "
                f"at mid-shaft). Joint armature [kg m^2] (added to M(q)): "
                f"{[float(a) for a in self.armature]}. Masses scaled by {self.mass_scale}.")
        note = note.replace("--", "- -")  # "--" may not appear inside an XML comment
        text = f'<?xml version="1.0"?>\n<!-- {note} -->\n{body}\n'.encode()
        digest = hashlib.sha1(text).hexdigest()[:12]
        default = Path(tempfile.gettempdir()) / "rcmkit-dynamics"
        out_dir = (Path(directory) if directory is not None else default).resolve()
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / f"{safe_file_name(self.robot.name, 'robot')}_tool_{digest}.urdf"
        if path.parent != out_dir:  # safe_file_name guarantees it; a second check costs nothing
            raise DynamicsError(f"model file {path} would leave {out_dir}")
        try:
            same = path.is_file() and not path.is_symlink() and path.read_bytes() == text
        except OSError:
            same = False
        if not same:
            if path.is_symlink():  # a link planted in the model folder: drop it, never follow it
                path.unlink()
            atomic_write_bytes(path, lambda f: f.write(text))
        return path


def build_dynamics_model(
    robot: Robot,
    tool_mass: float = DEFAULT_TOOL_MASS,
    tool_radius: float = DEFAULT_TOOL_RADIUS,
    armature: tuple[float, ...] | np.ndarray | str | None = "default",
) -> DynamicsModel:
    """Chain of ``robot`` + tool body of ``tool_mass`` [kg] on the flange.

    Args:
        robot: a loaded robot (its URDF must carry inertials and ``effort`` limits).
        tool_mass: tool mass [kg], >= 0.
        tool_radius: tool shaft radius [m], >= 0.
        armature: (n,) reflected rotor inertia [kg m^2]; ``"default"``:
            :func:`default_armature`; ``None`` keeps the URDF's (usually 0).

    Raises:
        DynamicsError: the URDF has no inertials or no torque limits, or a bad argument.
    """
    import pinocchio as pin

    if not (np.isfinite(tool_mass) and tool_mass >= 0):
        raise DynamicsError(f"tool_mass must be >= 0 kg, got {describe_value(tool_mass)}")
    if not (np.isfinite(tool_radius) and tool_radius >= 0):
        raise DynamicsError(f"tool_radius must be >= 0 m, got {describe_value(tool_radius)}")
    check_dynamics_ready(robot)
    model = pin.Model(robot.pin_model)
    tau_max = effort_limits(robot)
    tool = ToolBody(float(tool_mass), robot.tool_length, float(tool_radius),
                    tuple(float(x) for x in robot.tool_axis),  # type: ignore[arg-type]
                    tuple(float(x) for x in robot.tool_offset))  # type: ignore[arg-type]
    if isinstance(armature, str):
        if armature != "default":
            raise DynamicsError(f"armature must be values, 'default' or None, got {describe_value(armature)}")
        armature = default_armature(robot)
    if tool.mass > 0:
        flange = pin.SE3(robot.flange_placement[:3, :3], robot.flange_placement[:3, 3])
        Y_flange = pin.Inertia(tool.mass, tool.com_flange, tool.inertia_com)
        model.appendBodyToJoint(model.njoints - 1, flange.act(Y_flange), pin.SE3.Identity())
    if armature is not None:
        arm = np.asarray(armature, dtype=float)
        if arm.shape != (model.nv,) or not np.all(np.isfinite(arm)) or np.any(arm < 0):
            raise DynamicsError(f"armature must be {model.nv} values >= 0 kg m^2, got "
                                f"{describe_value(armature)}")
        model.armature[:] = arm
    return DynamicsModel(robot, model, tool, np.asarray(model.armature, dtype=float).copy(), tau_max)


GRAVITY = (0.0, 0.0, -9.81)  # m/s^2, world frame
#: Assumed viscous joint friction [N m s/rad] (order of magnitude of LWR identifications).
DEFAULT_FRICTION_VISCOUS = (0.5, 0.5, 0.3, 0.3, 0.2, 0.1, 0.1)


def default_friction_viscous(robot: Robot) -> tuple[float, ...]:
    """Default viscous friction (n,) [N m s/rad] of ``robot``.

    :data:`DEFAULT_FRICTION_VISCOUS` on 7-joint arms, else ``0.5 N m s/rad * tau_max / 176 N m``
    per joint (the LWR4+'s joint 1 as the unit).
    """
    if robot.nq == len(DEFAULT_FRICTION_VISCOUS):
        return DEFAULT_FRICTION_VISCOUS
    return tuple(float(DEFAULT_FRICTION_VISCOUS[0] * t / _REF_EFFORT) for t in effort_limits(robot))
