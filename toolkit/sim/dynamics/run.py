"""The dynamic regime of a problem: its plant for :func:`toolkit.sim.loop.run`, and its run-file arrays.

:func:`problem_plant` builds the :class:`toolkit.sim.dynamics.loop.RigidBodyPlant` from
``problem.dynamics`` (``[dynamics]``) and ``problem.compliance`` (Table I's gains);
:func:`toolkit.sim.loop.run` drives it with the same loop as the kinematic plant
(:func:`toolkit.sim.plant.drive`). :func:`run_dynamic` runs a bare command function on it
(the bench's use).

:func:`dynamic_series` puts the dynamic arrays into the run's series. The run-file contract:

* ``q`` (N+1, 7), ``qdot`` (N+1, 7): the plant's true state at the tick instants;
* ``q_measured`` (N, 7): what the (noisy) sensor reported;
* ``q_ref`` (N+1, 7), ``qdot_ref`` (N, 7): a velocity method's plan and its command (absent
  for a torque method, which has no joint plan);
* ``tau`` (N, 7): the actuator torque applied over each tick (zero-order hold, after
  saturation) [N m]; ``tau_cmd`` the controller's command; ``saturated`` (N, 7);
* ``incision_force`` (N+1, 3) [N]; ``tracking_error_plan``, ``rcm_error_plan``,
  ``manipulability_plan`` (N+1,): the errors and manipulability of the plan q_ref (what the
  kinematic regime would show; absent with ``q_ref``);
* ``meta["dynamics"]``: physics_dt, integrator, gravity, friction_viscous, urdf (absolute
  path of the integrated model with the tool link; armature in its header comment and in
  ``armature``), controller, disturbances, feedback (:meth:`DynamicSetup.meta`).

The integrated model is written into the user cache, ``dynamics/`` of
:func:`toolkit.core.cache.cache_dir` (``RCMKIT_CACHE``, default ``~/.cache/rcmkit``), never into
the working directory or site-packages, and copied beside the run file by
:meth:`toolkit.sim.loop.RunResult.save`.

A tick whose plant state (the joint angles it reached, or the joint velocity the plant has at
its end) leaves the position or velocity limits by more than
:data:`toolkit.model.metrics.HARD_LIMIT_TOL` (the one hard-limit tolerance,
:mod:`toolkit.sim.plant`) is never ``ok``, ``optimal`` or ``inaccurate``: its status becomes
``outside_limits`` (the name, and the statuses it replaces, of the command-box check of
``Method.step``, :data:`toolkit.methods.base.LIMIT_CHECKED`; a tick already ``failed``,
``infeasible`` or ``nan`` keeps that word). A velocity method's command may
sit inside the box while the arm under the compliance controller, or a torque method's arm,
moves faster than the limit: the plant's velocity is what the robot's limits see.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from toolkit.methods.base import LIMIT_CHECKED
from toolkit.model.kinematics import Kinematics
from toolkit.model.metrics import HARD_LIMIT_TOL, state_metrics
from toolkit.problem import Problem
from toolkit.sim.dynamics.loop import DynamicRun, RigidBodyPlant, build_setup, run_closed_loop
from toolkit.sim.plant import Command, limit_stop


def model_cache_dir() -> Path:
    """Where dynamic runs write their integrated model: ``dynamics/`` of the user cache."""
    from toolkit.core.cache import cache_dir

    return cache_dir() / "dynamics"


def problem_setup(problem: Problem, kin: Any = None) -> Any:
    """The problem's physics and controller (:func:`toolkit.sim.dynamics.loop.build_setup`).

    Raises:
        DynamicsError: settings the plant or controller refuses (before the first tick).
    """
    d = problem.dynamics
    return build_setup(
        problem.robot, problem.r_rcm, rcm_form=problem.rcm_form,
        config=d.plant_config(problem.dt), disturbances=d.disturbances, gains=problem.compliance,
        mode=d.mode, projector=d.projector, tool_mass=d.tool_mass, armature=tuple(d.armature),
        kin=kin, urdf_dir=str(model_cache_dir()), rcm_reference=d.rcm_reference,
        feedforward=d.feedforward)


def problem_plant(problem: Problem, torque: bool = False, kin: Any = None) -> RigidBodyPlant:
    """The problem's :class:`RigidBodyPlant` for ``problem.n_ticks`` ticks (its ``feedback``).

    ``torque``: the method commands joint torques (no controller in between).

    Raises:
        DynamicsError: settings the plant or controller refuses (before the first tick).
    """
    return RigidBodyPlant(problem_setup(problem, kin), problem.n_ticks,
                          feedback=problem.dynamics.feedback, torque=torque)


def finish_meta(run: DynamicRun, problem: Problem) -> DynamicRun:
    """Add the problem's feedback and the regime to a dynamic run's meta (in place)."""
    run.meta["feedback"] = problem.dynamics.feedback
    run.meta["regime"] = "dynamic"
    return run


def run_dynamic(problem: Problem, command: Command, kin: Any = None, stop_at_limit: bool = False,
                torque: bool = False) -> DynamicRun:
    """Run ``problem`` in the dynamic regime; ``command(k, t, q_seen)`` is the method's tick.

    With ``torque``, ``command(k, t, q_meas, v)`` returns the joint torque. ``stop_at_limit``:
    end the run after the first tick whose plant state leaves the position or velocity
    limits (:func:`toolkit.sim.plant.limit_stop`).

    Raises:
        DynamicsError: settings the plant or controller refuses (before the first tick).
    """
    d = problem.dynamics
    run = run_closed_loop(problem_setup(problem, kin), command, problem.q0, problem.n_ticks,
                          feedback=d.feedback, stop=limit_stop(problem) if stop_at_limit else None,
                          torque=torque)
    return finish_meta(run, problem)


def dynamic_series(series: dict[str, np.ndarray], run: DynamicRun, problem: Problem) -> None:
    """Add the dynamic arrays to ``series`` (in place; see the module docstring)."""
    s = run.series
    for key in ("q_ref", "qdot_ref", "q_measured", "tau", "tau_cmd", "saturated", "incision_force"):
        if key in s:  # a torque method's run has no plan (q_ref, qdot_ref)
            series[key] = s[key]
    series["qdot"] = s["qdot"]
    v = s["qdot"][1:]
    series["velocity_margin"] = (problem.qd_max - np.abs(v)).min(axis=1) if len(v) else np.zeros(0)
    if "q_ref" in s:
        plan = state_metrics(Kinematics(problem.robot), s["q_ref"], problem.r_rcm, series["tip_des"])
        series["tracking_error_plan"] = plan["tracking_error"]
        series["rcm_error_plan"] = plan["rcm_error"]
        series["manipulability_plan"] = plan["manipulability"]
    q = s["q"][1:]
    out = np.any((q < problem.q_min - HARD_LIMIT_TOL) | (q > problem.q_max + HARD_LIMIT_TOL)
                 | (np.abs(v) > problem.qd_max + HARD_LIMIT_TOL), axis=1)
    status = np.asarray(series["status"]).astype(object)
    checked = {str(s) for s in LIMIT_CHECKED}
    for k in np.nonzero(out)[0]:
        if status[k] in checked:
            status[k] = "outside_limits"  # Status.OUTSIDE_LIMITS: one name for every limit case
    series["status"] = status.astype(str)
