"""The dynamic regime (DESIGN §9): rigid-body LWR4+ under the paper's compliance controller.

* :mod:`toolkit.model.rigid_body` — chain + tool body (Pinocchio), URDF with the tool link;
* :mod:`toolkit.sim.dynamics.plant` — forward dynamics with physics sub-steps, friction, saturation,
  disturbances;
* :mod:`toolkit.sim.dynamics.controller` — gravity compensation + tip / RCM / joint task hierarchy;
* :mod:`toolkit.sim.dynamics.loop` — :class:`RigidBodyPlant`, the closed loop's plant of the
  dynamic regime (sensor -> method -> controller or torque -> physics).
"""

from __future__ import annotations

from toolkit.model.rigid_body import (
    DEFAULT_ARMATURE,
    DEFAULT_FRICTION_VISCOUS,
    DEFAULT_TOOL_MASS,
    DynamicsModel,
    ToolBody,
    build_dynamics_model,
)
from toolkit.problem.dynamics import Disturbances, Integrator, PlantConfig
from toolkit.sim.dynamics.controller import ComplianceController, ControlMode, Feedforward, Projector
from toolkit.sim.dynamics.loop import DynamicRun, DynamicSetup, RigidBodyPlant, build_setup, run_closed_loop
from toolkit.sim.dynamics.plant import Plant, PlantStep, RigidBodyPhysics

__all__ = [
    "ComplianceController", "ControlMode", "Feedforward", "Projector", "DynamicRun", "DynamicSetup",
    "build_setup", "run_closed_loop", "DEFAULT_ARMATURE", "DEFAULT_TOOL_MASS", "DynamicsModel",
    "ToolBody", "build_dynamics_model", "DEFAULT_FRICTION_VISCOUS", "Disturbances", "Integrator",
    "Plant", "PlantConfig", "PlantStep", "RigidBodyPhysics", "RigidBodyPlant",
]
