"""The ``[dynamics]`` settings of a problem: which regime runs and how the dynamic one is set up.

Stored on :attr:`toolkit.problem.Problem.dynamics` (a frozen :class:`DynamicsSettings`) and
recorded in every run's meta. Defaults: the kinematic regime; for the dynamic regime Table I's
compliance gains (:class:`toolkit.core.params.Compliance`, on ``Problem.compliance``), the
hierarchy controller with dynamically consistent projectors, 0.2 ms semi-implicit Euler physics
sub-steps, gravity on (and compensated), the assumed viscous friction and armature of
:mod:`toolkit.sim.dynamics.plant` / :mod:`toolkit.model.rigid_body`, a 0.3 kg tool, and every
disturbance off.

**Feedback policy** (``feedback``): what a velocity method sees each tick, and where its plan
``q_ref`` (the compliance controller's joint reference) advances from.

* ``reference`` (default): the method sees its own plan ``q_ref(k)``, and
  ``q_ref(k+1) = q_ref(k) + dt q̇_ref(k)``, ``q_ref(0) = q(0)``. This is the paper's set-up as
  rcmkit reconstructs it: the online method plans on the commanded state, its output is
  integrated and streamed as the reference of the robot's compliance controller (over FRI),
  and the controller executes it. The plant's error with respect to the plan is then the
  controller's, and it does not feed back into the plan.
* ``measured``: the method sees the sensor's (noisy) ``q_meas(k)``, and the plan is anchored
  to it: ``q_ref(k+1) = q_meas(k) + dt q̇_ref(k)``. The command q̇_ref(k) was computed at
  q_meas(k), so the reference handed to the controller for the next tick is where that command
  takes the measured state in one tick: the plan and the plant cannot drift apart, and the
  method's own task feedback (k1, k2 on the measured tip and RCM errors) closes the loop on
  the plant. The controller then tracks the command's velocity more than a position (its
  position error is one tick's worth of velocity error). Integrating q_ref from itself while
  the method sees q_meas, as before, lets the two drift apart with nothing pulling q_ref back;
  that law is not offered.

A torque method always sees the sensor's ``q_meas`` and the plant's velocity, and has no plan.

**Model feed-forward** (``feedforward``): what the controller adds to its gravity compensation
(:mod:`toolkit.sim.dynamics.controller` states the law and the measured sensitivity).

* ``none`` (default): gravity compensation only, the law as DESIGN §9 specifies it
  (bit for bit the law before the option existed).
* ``rigid-body``: ``M(q) qdd_ref + C(q, qdot) qdot`` of the controller's model (scaled masses
  under model mismatch), the measured velocity in the Coriolis term, ``qdd_ref`` the per-tick
  jump of the method's command over dt (``qdot_ref(-1) = qdot(0)``), limited to
  :data:`toolkit.sim.dynamics.loop.FEEDFORWARD_ACCEL_MAX` per joint so that a start step is fed
  forward over a few ticks rather than as a one-tick torque spike
  (:mod:`toolkit.sim.dynamics.loop` states the law).
* ``rigid-body+friction``: also ``F_v qdot_ref``, the assumed viscous friction
  (``friction_viscous``) times the reference velocity.

Whether the paper's robot fed the reference's dynamics forward is not known (KUKA's FRI adds
a model term f_dynamics whose content the paper does not give), so the default stays the
stated law and the option measures the sensitivity (the figures are in docs/DYNAMICS.md).
Applies to both modes, unprojected; recorded in the run's meta
(``dynamics.feedforward`` and the controller's ``feedforward``, ``feedforward_law``,
``friction_viscous_assumed``); the run's ``tau`` stays the applied torque.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from enum import Enum
from typing import Any

import numpy as np

from toolkit.core.exceptions import DynamicsError, ProblemError
from toolkit.core.values import describe_value
from toolkit.model.rigid_body import DEFAULT_ARMATURE, DEFAULT_FRICTION_VISCOUS, DEFAULT_TOOL_MASS, GRAVITY


class Integrator(str, Enum):
    """Integration scheme of the physics sub-steps."""

    SEMI_IMPLICIT_EULER = "semi-implicit-euler"
    RK4 = "rk4"

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class PlantConfig:
    """Physics settings.

    Attributes:
        control_dt: control tick [s] (torque held over it).
        physics_dt: physics sub-step [s]; ``control_dt / physics_dt`` must be an integer.
        integrator: :class:`Integrator` value.
        gravity: gravity on (world -z, 9.81 m/s^2).
        friction_viscous: (n,) viscous friction coefficients [N m s/rad] (n joints of the arm).
        saturate: clip torques at the URDF effort limits.
    """

    control_dt: float = 1.0e-3
    physics_dt: float = 2.0e-4
    integrator: Integrator | str = Integrator.SEMI_IMPLICIT_EULER
    gravity: bool = True
    friction_viscous: tuple[float, ...] = DEFAULT_FRICTION_VISCOUS
    saturate: bool = True

    @property
    def substeps(self) -> int:
        """Physics sub-steps per control tick."""
        return int(round(self.control_dt / self.physics_dt))

    def validated(self, n: int | None = None) -> PlantConfig:
        """This config with the integrator parsed (``n``: the arm's joint count, checked when given).

        Raises:
            DynamicsError: non-positive steps, a tick that is not a whole number of sub-steps,
                an unknown integrator or bad friction values.
        """
        if not (self.control_dt > 0 and self.physics_dt > 0):
            raise DynamicsError("control_dt and physics_dt must be > 0 s")
        ratio = self.control_dt / self.physics_dt
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
            raise DynamicsError(
                f"control_dt ({self.control_dt} s) must be a whole multiple of physics_dt "
                f"({self.physics_dt} s)")
        try:
            integ = Integrator(str(self.integrator))
        except ValueError:
            raise DynamicsError(
                f"unknown integrator '{self.integrator}'; available: "
                f"{', '.join(i.value for i in Integrator)}") from None
        fv = tuple(float(f) for f in self.friction_viscous)
        nj = len(fv) if n is None else n
        if len(fv) != nj or not all(np.isfinite(f) and f >= 0 for f in fv):
            raise DynamicsError(f"friction_viscous must be {nj} values >= 0, got "
                                f"{describe_value(self.friction_viscous)}")
        return PlantConfig(self.control_dt, self.physics_dt, integ, bool(self.gravity), fv,
                           bool(self.saturate))

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready values."""
        d = asdict(self)
        d["integrator"] = str(self.integrator)
        d["friction_viscous"] = list(self.friction_viscous)
        d["gravity_vector"] = list(GRAVITY) if self.gravity else [0.0, 0.0, 0.0]
        d["substeps"] = self.substeps
        return d


@dataclass(frozen=True)
class Disturbances:
    """Optional disturbances, each off by default.

    Attributes:
        incision_stiffness: lateral spring at the trocar on the shaft [N/m] (0 = off).
        tip_force: constant external force at the tool tip, world frame [N] ((0,0,0) = off).
        sensor_noise: standard deviation of white Gaussian noise on measured joint positions
            [rad] (0 = off); the controller and the method see the noisy value.
        noise_seed: seed of the noise generator.
        delay_ticks: the torque computed at tick k is applied over tick k + delay_ticks
            (before the first one arrives, the gravity torque at q0 is held).
        mass_scale: the controller's model has every mass and inertia times this (1 = exact).
    """

    incision_stiffness: float = 0.0
    tip_force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sensor_noise: float = 0.0
    noise_seed: int = 0
    delay_ticks: int = 0
    mass_scale: float = 1.0

    def validated(self) -> Disturbances:
        """Checked copy.

        Raises:
            DynamicsError: a negative stiffness, noise or delay, a non-positive mass scale or a
                tip force that is not 3 finite numbers.
        """
        tf = tuple(float(f) for f in self.tip_force)
        if len(tf) != 3 or not all(np.isfinite(tf)):
            raise DynamicsError(f"tip_force must be 3 finite numbers [N], got "
                                f"{describe_value(self.tip_force)}")
        if not (np.isfinite(self.incision_stiffness) and self.incision_stiffness >= 0):
            raise DynamicsError("incision_stiffness must be >= 0 N/m")
        if not (np.isfinite(self.sensor_noise) and self.sensor_noise >= 0):
            raise DynamicsError("sensor_noise must be >= 0 rad")
        if int(self.delay_ticks) != self.delay_ticks or self.delay_ticks < 0:
            raise DynamicsError("delay_ticks must be an integer >= 0")
        if not (np.isfinite(self.mass_scale) and self.mass_scale > 0):
            raise DynamicsError("mass_scale must be > 0")
        return Disturbances(float(self.incision_stiffness), tf, float(self.sensor_noise),
                            int(self.noise_seed), int(self.delay_ticks), float(self.mass_scale))

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready values (with an ``active`` list naming the disturbances that are on)."""
        d = asdict(self)
        d["tip_force"] = list(self.tip_force)
        d["active"] = [name for name, on in (
            ("incision", self.incision_stiffness > 0), ("tip_force", any(self.tip_force)),
            ("sensor_noise", self.sensor_noise > 0), ("delay", self.delay_ticks > 0),
            ("model_mismatch", self.mass_scale != 1.0)) if on]
        return d


class Regime(str, Enum):
    """Which closed loop runs: the plant the method's command drives.

    * ``kinematic``: q̇ integrated exactly, ``q(k+1) = q(k) + dt q̇(k)`` (velocity commands only);
    * ``dynamic``: the rigid-body plant, under the compliance controller for a velocity command
      or driven directly by a torque command.

    The one place a regime name is checked (:meth:`parse`): the problem file's
    ``[dynamics] regime`` and the ``regime`` argument of :func:`toolkit.sim.loop.run` both go
    through it.
    """

    KINEMATIC = "kinematic"
    DYNAMIC = "dynamic"

    def __str__(self) -> str:
        return self.value

    @classmethod
    def parse(cls, value: Any, path: str | None = None) -> Regime:
        """The regime named ``value`` (a :class:`Regime` or its name).

        Raises:
            ProblemError: an unknown name (one line, field ``dynamics.regime``).
        """
        try:
            return cls(str(value))
        except ValueError:
            raise ProblemError(f"unknown regime '{value}'; allowed: "
                               f"{', '.join(r.value for r in cls)}", path=path,
                               field="dynamics.regime") from None


REGIMES = tuple(r.value for r in Regime)
FEEDBACKS = ("reference", "measured")
MODES = ("hierarchy", "joint-impedance")
PROJECTORS = ("dynamic", "plain")
INTEGRATORS = ("semi-implicit-euler", "rk4")
RCM_REFERENCES = ("reference", "zero")
FEEDFORWARDS = ("none", "rigid-body", "rigid-body+friction")


@dataclass(frozen=True)
class DynamicsSettings:
    """Regime and dynamic-regime settings (see the module docstring).

    Attributes:
        regime: :class:`Regime` (a name is parsed): ``kinematic`` (q̇ integrated exactly) or
            ``dynamic`` (the rigid-body plant).
        feedback: ``reference`` or ``measured`` (what a velocity method sees, and what its plan
            advances from: module docstring).
        mode: controller law, ``hierarchy`` or ``joint-impedance``.
        projector: null-space projectors of the hierarchy, ``dynamic`` or ``plain``.
        physics_dt: physics sub-step [s]; integrator: ``semi-implicit-euler`` or ``rk4``.
        gravity: gravity on (and compensated by the controller).
        friction_viscous: (n,) viscous joint friction [N m s/rad] (the defaults here are the
            7-joint ones; a problem file on another arm gets
            :func:`toolkit.sim.dynamics.plant.default_friction_viscous`).
        saturate: clip torques at the URDF effort limits.
        tool_mass: [kg]; armature: (n,) reflected rotor inertia [kg m^2] (7-joint default here;
            other arms: :func:`toolkit.model.rigid_body.default_armature`).
        rcm_reference: the RCM task's reference, ``reference`` (the RCM error of q_ref) or
            ``zero``.
        disturbances: :class:`toolkit.sim.dynamics.plant.Disturbances` (all off by default).
        feedforward: the controller's model feed-forward, ``none`` (default: gravity
            compensation only), ``rigid-body`` or ``rigid-body+friction`` (module docstring).
    """

    regime: Regime = Regime.KINEMATIC
    feedback: str = "reference"
    mode: str = "hierarchy"
    projector: str = "dynamic"
    physics_dt: float = 2.0e-4
    integrator: str = "semi-implicit-euler"
    gravity: bool = True
    friction_viscous: tuple[float, ...] = DEFAULT_FRICTION_VISCOUS
    saturate: bool = True
    tool_mass: float = DEFAULT_TOOL_MASS
    armature: tuple[float, ...] = DEFAULT_ARMATURE
    rcm_reference: str = "reference"
    disturbances: Disturbances = field(default_factory=Disturbances)
    feedforward: str = "none"

    def __post_init__(self) -> None:
        object.__setattr__(self, "regime", Regime.parse(self.regime))

    @property
    def dynamic(self) -> bool:
        """Whether the dynamic regime runs."""
        return self.regime is Regime.DYNAMIC

    def plant_config(self, control_dt: float) -> PlantConfig:
        """The plant's physics settings at the control tick ``control_dt`` [s]."""
        return PlantConfig(control_dt, self.physics_dt, self.integrator, self.gravity,
                           tuple(self.friction_viscous), self.saturate)

    def with_(self, **changes: Any) -> DynamicsSettings:
        """A copy with some fields replaced (``disturbances`` may be a dict of its fields)."""
        d = changes.get("disturbances")
        if isinstance(d, dict):
            changes["disturbances"] = replace(self.disturbances, **d)
        return replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready values."""
        d = asdict(self)
        d["regime"] = str(self.regime)
        d["friction_viscous"] = list(self.friction_viscous)
        d["armature"] = list(self.armature)
        d["disturbances"] = self.disturbances.as_dict()
        return d
