"""The dynamic regime inside :func:`toolkit.sim.loop.run`: a problem's plant, controller and loop.

:func:`run_dynamic` builds the set-up from ``problem.dynamics`` (``[dynamics]``) and
``problem.compliance`` (Table I's halved gains) and runs :func:`toolkit.sim.dynamics.loop.run_closed_loop`
with the simulator's per-tick command function (the same method interface as the kinematic
loop: each tick the method sees the state of the feedback policy and returns q̇).

:func:`dynamic_series` puts the dynamic arrays into the run's series. The run-file contract:

* ``q`` (N+1, 7), ``qdot`` (N+1, 7): the plant's true state at the tick instants;
* ``q_measured`` (N, 7): what the (noisy) sensor reported;
* ``q_ref`` (N+1, 7), ``qdot_ref`` (N, 7): the method's plan (integrated command) and its
  command;
* ``tau`` (N, 7): the actuator torque applied over each tick (zero-order hold, after
  saturation) [N m]; ``tau_cmd`` the controller's command; ``saturated`` (N, 7);
* ``incision_force`` (N+1, 3) [N]; ``tracking_error_plan``, ``rcm_error_plan``,
  ``manipulability_plan`` (N+1,): the errors and manipulability of the plan q_ref (what the
  kinematic regime would show);
* ``meta["dynamics"]``: physics_dt, integrator, gravity, friction_viscous, urdf (absolute
  path of the integrated model with the tool link; armature in its header comment and in
  ``armature``), controller, disturbances, feedback (:meth:`DynamicSetup.meta`).

The integrated model is written into the user cache, ``dynamics/`` of
:func:`toolkit.core.cache.cache_dir` (``RCMKIT_CACHE``, default ``~/.cache/rcmkit``), never into
the working directory or site-packages, and copied beside the run file by
:meth:`toolkit.sim.loop.RunResult.save`.

A tick whose plant state leaves the position limits is never ``ok``/``optimal``: its status
becomes ``outside_limits`` (the name the command-box check of ``Method.step`` uses).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from toolkit.sim.dynamics.loop import DynamicRun, build_setup, run_closed_loop

if TYPE_CHECKING:
    from toolkit.problem import Problem

#: Tolerance [rad] of the position-limit check of the plant state.
LIMIT_TOL = 1e-9


def model_cache_dir() -> Path:
    """Where dynamic runs write their integrated model: ``dynamics/`` of the user cache."""
    from toolkit.core.cache import cache_dir

    return cache_dir() / "dynamics"


def limit_stop(problem: Problem, tol: float | None = None) -> Callable[[np.ndarray, np.ndarray], str | None]:
    """The dynamic regime's hard-limit stop rule (``--stop-at-limit``) on the plant's true state.

    The real robot stops when its measured joints leave their limits, so here the rule looks
    at the plant's true q and q̇ after each tick (not the method's command, which in this
    regime is a reference): a reason when some ``q`` is beyond ``q_min``/``q_max`` or some
    ``|q̇|`` beyond ``qd_max`` by more than ``tol`` (default
    :data:`toolkit.model.metrics.HARD_LIMIT_TOL`, the kinematic rule's tolerance), else None.
    """
    from toolkit.model.metrics import HARD_LIMIT_TOL

    tol = HARD_LIMIT_TOL if tol is None else float(tol)
    lo, hi, vmax = problem.q_min - tol, problem.q_max + tol, problem.qd_max + tol

    def stop(q: np.ndarray, v: np.ndarray) -> str | None:
        if np.any(q < lo) or np.any(q > hi):
            j = int(np.argmax(np.maximum(lo - q, q - hi)))
            return f"joint {j + 1} position {q[j]:.6g} rad left its limits"
        if np.any(np.abs(v) > vmax):
            j = int(np.argmax(np.abs(v) - vmax))
            return f"joint {j + 1} velocity {v[j]:.6g} rad/s left its limit"
        return None

    return stop


def run_dynamic(problem: Problem, command: Callable[[int, float, np.ndarray], np.ndarray],
                kin: Any = None, stop_at_limit: bool = False, torque: bool = False) -> DynamicRun:
    """Run ``problem`` in the dynamic regime; ``command(k, t, q_seen)`` is the method's tick.

    ``stop_at_limit``: end the run after the first tick whose plant state leaves the
    position or velocity limits (:func:`limit_stop`).

    Raises:
        DynamicsError: settings the plant or controller refuses (before the first tick).
    """
    d = problem.dynamics
    setup = build_setup(
        problem.robot, problem.r_rcm, rcm_form=problem.rcm_form,
        config=d.plant_config(problem.dt), disturbances=d.disturbances, gains=problem.compliance,
        mode=d.mode, projector=d.projector, tool_mass=d.tool_mass, armature=tuple(d.armature),
        kin=kin, urdf_dir=str(model_cache_dir()), rcm_reference=d.rcm_reference,
        feedforward=d.feedforward)
    run = run_closed_loop(setup, command, problem.q0, problem.n_ticks, feedback=d.feedback,
                          stop=limit_stop(problem) if stop_at_limit else None, torque=torque)
    run.meta["feedback"] = d.feedback
    run.meta["regime"] = "dynamic"
    return run


def dynamic_series(series: dict[str, np.ndarray], run: DynamicRun, problem: Problem) -> None:
    """Add the dynamic arrays to ``series`` (in place; see the module docstring)."""
    from toolkit.model.kinematics import Kinematics
    from toolkit.model.metrics import state_metrics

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
    out = np.any((q < problem.q_min - LIMIT_TOL) | (q > problem.q_max + LIMIT_TOL), axis=1)
    status = np.asarray(series["status"]).astype(object)
    for k in np.nonzero(out)[0]:
        if status[k] in ("ok", "optimal"):
            status[k] = "outside_limits"  # Status.OUTSIDE_LIMITS: one name for every limit case
    series["status"] = status.astype(str)
