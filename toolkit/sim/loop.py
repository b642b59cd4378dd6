"""The closed-loop simulator: one loop, either regime's plant, a method's command each tick.

:func:`run` drives a :class:`toolkit.sim.plant.Plant` with the method's command at the
problem's tick dt (default 1 ms = the 1 kHz FRI rate), by the one loop
:func:`toolkit.sim.plant.drive`:

* ``kinematic`` (:class:`toolkit.sim.plant.KinematicPlant`): ``q_{k+1} = q_k + dt * q_dot_k``;
* ``dynamic`` (:class:`toolkit.sim.dynamics.loop.RigidBodyPlant`): the rigid-body arm under the
  compliance controller, or driven by a torque method's torque.

Around the method's tick (:class:`Ticker`): the per-tick time budget, the fallback method, and
the record of status, KKT residual and tick time. A run stores the states q_0..q_N
(N = ticks), the commands, the desired tip, the trocar point, the per-state metrics
recomputed from q with the kinematics (tip, tracking error, RCM distance, manipulability,
limit margins) and the per-tick records. The time series is written as an ``.npz`` run file
(:mod:`toolkit.core.runfile`) with a ``meta`` JSON string.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.core.exceptions import ProblemError
from toolkit.core.params import RcmForm
from toolkit.core.provenance import machine, versions
from toolkit.core.runfile import check_derived_file, copy_file_atomic, derived_path, save_series
from toolkit.methods.base import CommandKind, Method, Status, TickSolution
from toolkit.methods.outcome import run_outcome
from toolkit.methods.registry import make_method
from toolkit.model.kinematics import Kinematics
from toolkit.model.metrics import limit_margins, state_metrics, summarize
from toolkit.problem import Problem
from toolkit.problem.dynamics import Regime
from toolkit.sim.dynamics.loop import DynamicRun
from toolkit.sim.dynamics.run import dynamic_series, finish_meta, problem_plant
from toolkit.sim.plant import KinematicPlant, Plant, drive, limit_stop

SERIES_KEYS = (
    "t", "q", "qdot", "tip", "tip_des", "rcm_point", "tracking_error", "rcm_error",
    "manipulability", "manipulability_rcm", "position_margin", "velocity_margin", "status",
    "kkt_residual", "tick_us",
    "fallback_used", "jjt_cond", "near_singular", "tick_feasible",
)


@dataclass
class RunResult:
    """A finished closed-loop run.

    Attributes:
        series: the time series (see :data:`SERIES_KEYS`); state arrays have N + 1 rows,
            per-tick arrays (qdot, status, kkt_residual, tick_us) have N.
        summary: the DESIGN §5 summary.
        meta: robot, tool length, RCM form, method parameters, versions.
    """

    series: dict[str, np.ndarray]
    summary: dict[str, Any]
    meta: dict[str, Any]

    def save(self, path: str | Path) -> None:
        """Write the time series and meta to ``path`` (.npz), atomically.

        A dynamic-regime run also writes the integrated model beside it
        (:func:`toolkit.core.runfile.derived_path` ``(path, ".urdf")``: ``<stem>.urdf``) and
        records that absolute path as ``meta["dynamics"]["urdf"]``. That file is replaced only
        when rcmkit wrote it (:data:`MODEL_SIGNATURE`), never through a link, atomically.

        Raises:
            UsageError: the model's place holds a file that is not rcmkit's, or a link.
        """
        dyn = self.meta.get("dynamics")
        if dyn and dyn.get("urdf"):
            src = Path(dyn["urdf"])
            dst = derived_path(path, ".urdf")
            if src.is_file() and src.absolute() != dst.absolute():
                check_derived_file(dst, str(path), MODEL_SIGNATURE)
                copy_file_atomic(src, dst)
                dyn["urdf"] = str(dst.absolute())
        save_series(path, self.series, self.meta, self.summary)


#: The first bytes of the dynamic-regime model rcmkit writes (its header comment): the mark
#: by which :meth:`RunResult.save` knows an existing ``<stem>.urdf`` is its own to replace.
MODEL_SIGNATURE = b"<!-- rcmkit dynamic-regime model:"


#: Statuses after which the simulator's fallback method (if any) supplies the command.
FALLBACK_STATUSES = frozenset({Status.FAILED, Status.NAN, Status.TIMEOUT})
#: cond(J J^T) above this flags a state as near-singular (cond(J) > 100).
NEAR_SINGULAR_COND = 1e4


def run(problem: Problem, method: Method | str, progress: bool = False,
        on_tick: Callable[[int, TickSolution], None] | None = None, *,
        fallback: Method | str | None = None, time_budget_us: float | None = None,
        check_feasibility: bool = True, regime: Regime | str | None = None,
        stop_at_limit: bool = False, deadline_us: float | None = None,
        **method_options: Any) -> RunResult:
    """Run ``method`` in closed loop on ``problem`` for ``problem.n_ticks`` ticks.

    Args:
        problem: the scenario.
        method: a :class:`Method` or a registered method name.
        progress: show a progress bar.
        on_tick: optional callback ``(k, solution)`` after each tick.
        fallback: a method (or name) that supplies the command on ticks whose status is
            ``failed``, ``nan`` or ``timeout`` (its time counts in the tick). It is stepped on
            those ticks only, so prefer a stateless one (a QP solver, not a neural network,
            whose state would integrate over the gap); it must command the same kind
            (velocity or torque) as the method. Without one, a failed tick commands the
            method's own finite fallback (QP methods: the least-squares relaxation within the
            box), and a tick that raised, returned a non-finite command or timed out commands
            zero (q_dot = 0: the arm holds still, the safe stop of a velocity-controlled
            robot; for a torque method zero torque, which the status flags).
        time_budget_us: per-tick budget [us]; a tick that takes longer gets status
            ``timeout`` and its late command is discarded (fallback or zero).
        check_feasibility: after the run, check every tick's tasks for feasibility within
            the box (series ``tick_feasible``, summary ``infeasible_ticks``).
        regime: a :class:`toolkit.problem.dynamics.Regime` or its name, ``kinematic`` (q_dot
            integrated exactly) or ``dynamic`` (the rigid-body plant,
            :mod:`toolkit.sim.dynamics.loop`); default the problem's ``[dynamics] regime``. In
            the dynamic one a velocity method is called as in the kinematic one, with ``q``
            its plan or the sensor's (``feedback``), and a torque method gets the sensor's
            ``q`` and ``qdot``; the series gain ``q_measured``, ``tau``, ``tau_cmd`` ... and,
            for a velocity method, ``q_ref``, ``qdot_ref`` (see ``dynamic_series``).
        stop_at_limit: end the run after the first tick whose resulting state leaves the
            robot's hard limits (:func:`toolkit.sim.plant.limit_stop`: q beyond q_min/q_max,
            or the joint velocity over the tick beyond qd_max, by more than
            :data:`toolkit.model.metrics.HARD_LIMIT_TOL`), as the real robot stops there. The
            velocity is the command in the kinematic regime, the plant's in the dynamic one.
            The series hold every tick up to and including that one; ``meta`` / the summary
            give ``stopped_at_limit``, ``stopped_at_tick`` (the last tick run) and
            ``stop_reason`` (``first_limit_violation_s`` is reported either way).
        deadline_us: a tick slower than this [us] counts in the summary's
            ``deadline_misses`` (default: the problem's dt; the command is still used, unlike
            ``time_budget_us``).
        **method_options: passed to the method factory when ``method`` is a name.

    Returns:
        The :class:`RunResult`. A method that raises inside a tick gets status ``failed`` for
        that tick and the run goes on; a non-finite command gets status ``nan``. No NaN or
        inf ever enters q or q_dot.

    Raises:
        ProblemError: a non-finite start q0 or trocar point (the run does not start), an
            unknown regime, a torque method in the kinematic regime, or a fallback that
            commands another kind than the method.
        DynamicsError: dynamic-regime settings the plant refuses (before the first tick). A
            controller failure or a diverging plant ends the run early and cleanly
            (``summary["ended_early"]``, the series cut at the last finite state).
    """
    if not (np.all(np.isfinite(problem.q0)) and np.all(np.isfinite(problem.r_rcm))):
        raise ProblemError("q0 and the trocar point must be finite", path=problem.path, field="start")
    regime = Regime.parse(regime or problem.dynamics.regime, problem.path)
    m = make_method(method, problem, **method_options) if isinstance(method, str) else method
    fb = make_method(fallback, problem) if isinstance(fallback, str) else fallback
    check_command(problem, regime, m, fb)
    torque = m.command is CommandKind.TORQUE
    plant: Plant = (KinematicPlant(problem.dt, problem.robot.nq, problem.n_ticks)
                    if regime is Regime.KINEMATIC else problem_plant(problem, torque=torque))
    ticker = Ticker(problem, m, fb, time_budget_us, on_tick)
    setup_s = prepare(problem, m, fb)
    plant.reset(problem.q0)
    ticks: Any = range(problem.n_ticks)
    if progress:
        from tqdm import tqdm

        ticks = tqdm(ticks, desc=f"{m.name} on {problem.name}", unit="tick", mininterval=0.5)
    n, end_reason, stop_reason = drive(plant, ticker, problem.times(), ticks,
                                       limit_stop(problem) if stop_at_limit else None)
    dyn_run = None if regime is Regime.KINEMATIC else finish_meta(plant.finish(n, end_reason, stop_reason),
                                                                 problem)
    q = plant.states(n) if dyn_run is None else dyn_run.series["q"]
    # the joint velocity over each tick: the command (velocity method), else the plant's
    qdot = dyn_run.series["qdot"][1:].copy() if torque and dyn_run is not None else ticker.qdot[:n]
    series = run_series(problem, q, qdot, ticker, n, check_feasibility, dyn_run)
    meta = run_meta(problem, m, fb, time_budget_us, ticker, regime, dyn_run)
    summary = summarize(series, problem.name, m.name, problem.dt, setup_s=setup_s,
                        deadline_us=problem.dt * 1e6 if deadline_us is None else deadline_us)
    summary["regime"] = str(regime)
    summary.update(run_outcome(series["status"], series.get("tick_feasible")))
    stopped = stop_reason is not None
    summary["stopped_at_limit"] = meta["stopped_at_limit"] = stopped
    summary["stopped_at_tick"] = meta["stopped_at_tick"] = n - 1 if stopped else None
    summary["stop_reason"] = meta["stop_reason"] = stop_reason
    if dyn_run is not None:
        summary.update(dyn_run.summary())
        summary["ended_early"] = dyn_run.meta["ended_early"]
        summary["end_reason"] = dyn_run.meta["end_reason"]
        summary["real_time_factor"] = dyn_run.meta["real_time_factor"]
    return RunResult(series=series, summary=summary, meta=meta)


def check_command(problem: Problem, regime: Regime, m: Method, fb: Method | None) -> None:
    """Refuse a torque method in the kinematic regime, and a fallback of another command kind.

    Raises:
        ProblemError: one line naming the method.
    """
    if m.command is CommandKind.TORQUE and regime is Regime.KINEMATIC:
        raise ProblemError(f"method '{m.name}' commands joint torques; the kinematic regime integrates "
                           "joint velocities only (run it with regime = \"dynamic\")",
                           path=problem.path, field="dynamics.regime")
    if fb is not None and fb.command is not m.command:
        raise ProblemError(f"fallback '{fb.name}' commands a joint {fb.command}, method '{m.name}' a "
                           f"joint {m.command}: they must command the same kind", path=problem.path,
                           field="fallback")


def prepare(problem: Problem, m: Method, fb: Method | None) -> float:
    """Every one-off piece of work before t = 0, then the resets; its time [s] (``setup_s``).

    Compilation, loading, solver set-up and first calls are done here, never hidden in the
    first tick.
    """
    t0 = time.perf_counter()
    m.prepare()
    if fb is not None:
        fb.prepare()
    m.reset(problem.q0.copy())
    if fb is not None:
        fb.reset(problem.q0.copy())
    return time.perf_counter() - t0


#: At most this many distinct messages in a run's ``tick_errors`` (the rest are counted).
MAX_TICK_ERRORS = 20
#: The ``tick_errors`` key counting the raising ticks whose message did not fit.
OTHER_ERRORS = "(other messages: count)"


def record_error(errors: dict[str, int], message: str, k: int) -> None:
    """Note tick ``k``'s error in ``errors`` (message -> first tick), bounded in size.

    Messages are one line of at most 200 characters with every number masked (``#``), so a
    message that quotes its tick number or a value is one entry, not one per tick; past
    :data:`MAX_TICK_ERRORS` messages, :data:`OTHER_ERRORS` counts the raising ticks instead.
    """
    key = re.sub(r"(?<![A-Za-z_\d])[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?", "#",
                 " ".join(message.split()))[:200]
    if key in errors:
        return
    if len(errors) - (OTHER_ERRORS in errors) < MAX_TICK_ERRORS:
        errors[key] = k
    else:
        errors[OTHER_ERRORS] = errors.get(OTHER_ERRORS, 0) + 1


class Ticker:
    """The method's tick as the loop calls it (``command(k, t, q, qdot) -> x``), and its record.

    Statuses, the time budget and the fallback (:func:`run`'s arguments); per tick it records
    the command sent (``qdot``: the joint velocity for a velocity method, the torque for a
    torque method), ``status``, ``kkt`` (the residual of the method's own point when that is
    the command sent), ``tick_us`` and ``used_fb``; ``errors`` maps each distinct error message
    of a tick that raised to the first tick it occurred at (:func:`record_error`: numbers
    masked, at most :data:`MAX_TICK_ERRORS` messages).
    """

    def __init__(self, problem: Problem, m: Method, fb: Method | None,
                 time_budget_us: float | None = None,
                 on_tick: Callable[[int, TickSolution], None] | None = None):
        N, nq = problem.n_ticks, problem.robot.nq
        self.m, self.fb, self.budget, self.on_tick = m, fb, time_budget_us, on_tick
        self.dt = problem.dt
        self.velocity = m.command is CommandKind.VELOCITY
        self.qdot = np.zeros((N, nq))
        self.status = np.empty(N, dtype=object)
        self.kkt = np.full(N, np.nan)
        self.tick_us = np.zeros(N)
        self.used_fb = np.zeros(N, dtype=bool)
        self.errors: dict[str, int] = {}
        self._zeros = np.zeros(nq)

    def __call__(self, k: int, tk: float, qk: np.ndarray, vk: np.ndarray | None) -> np.ndarray:
        """Tick k's command from the method (statuses, budget, fallback), recorded."""
        clock = time.perf_counter
        t0 = clock()
        sol = self.m.step(k, tk, qk, vk)  # never raises; x is finite (Method.step)
        t1 = clock()
        if "traceback" in sol.extras:  # the method raised inside the tick
            record_error(self.errors, sol.extras["error"], k)
        x = sol.x
        if self.budget is not None and (t1 - t0) * 1e6 > self.budget:
            sol.status = Status.TIMEOUT
        if sol.status is Status.TIMEOUT:
            x = self._zeros  # a late command is discarded
        if sol.status in FALLBACK_STATUSES and self.fb is not None:
            # Without a fallback method the method's own finite fallback command stands
            # (zeros for a raise or a non-finite command). Method.step never raises and
            # always returns a finite (n,) command.
            x = self.fb.step(k, tk, qk, vk).x
            t1 = clock()  # the fallback's time counts in the tick
            self.used_fb[k] = True
        if self.velocity and not np.all(np.isfinite(qk + self.dt * x)):  # overflow of an absurd command
            sol.status = Status.NAN
            x = self._zeros
        self.qdot[k] = x
        self.status[k] = str(sol.status)
        r = sol.kkt_residual
        # A residual describes the method's own point: recorded only when that point is the
        # command actually sent (not after a timeout, a NaN, an overflow or a fallback).
        if r is not None and math.isfinite(r) and x is sol.x:
            self.kkt[k] = r
        self.tick_us[k] = (t1 - t0) * 1e6
        if self.on_tick is not None:
            self.on_tick(k, sol)
        return x


def run_series(problem: Problem, q: np.ndarray, qdot: np.ndarray, ticker: Ticker, n: int,
               check_feasibility: bool, dyn_run: DynamicRun | None) -> dict[str, np.ndarray]:
    """The run's time series (:data:`SERIES_KEYS`, plus the dynamic arrays) after ``n`` ticks.

    ``q`` (n + 1, nq): the states; ``qdot`` (n, nq): the joint velocity over each tick.
    """
    times = problem.times()[:n + 1]
    tip_des = problem.trajectory.sample(times)
    met = state_metrics(Kinematics(problem.robot), q, problem.r_rcm, tip_des)
    marg = limit_margins(q, qdot, problem.q_min, problem.q_max, problem.qd_max)
    series = {
        "t": times, "q": q, "qdot": qdot, "tip": met["tip"], "tip_des": tip_des,
        "rcm_point": np.asarray(problem.r_rcm, dtype=float),
        "tracking_error": met["tracking_error"], "rcm_error": met["rcm_error"],
        "manipulability": met["manipulability"],
        "manipulability_rcm": met["manipulability_rcm"], **marg,
        "status": ticker.status[:n].astype(str), "kkt_residual": ticker.kkt[:n],
        "tick_us": ticker.tick_us[:n], "fallback_used": ticker.used_fb[:n],
    }
    series.update(tick_conditions(problem, q, qdot, times, check_feasibility))
    if dyn_run is not None:
        dynamic_series(series, dyn_run, problem)
    return series


def run_meta(problem: Problem, m: Method, fb: Method | None, time_budget_us: float | None,
             ticker: Ticker, regime: Regime, dyn_run: DynamicRun | None) -> dict[str, Any]:
    """The run's ``meta``: problem, method, robot, versions, machine, regime, command kind."""
    meta = {
        "problem": problem.meta(),
        "method": m.meta(),
        "rcm_form": problem.rcm_form.value,
        "robot": problem.robot.record(),
        "tool_length": problem.robot.tool_length,
        "fallback": None if fb is None else fb.name,
        "time_budget_us": time_budget_us,
        "versions": versions(),
        "machine": machine(),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "tick_errors": ticker.errors,
        "regime": str(regime),
        "command_kind": str(m.command),
    }
    if dyn_run is not None:
        meta["dynamics"] = dyn_run.meta
    return meta


def tick_conditions(problem: Problem, q: np.ndarray, qdot: np.ndarray, times: np.ndarray,
                    check_feasibility: bool = True) -> dict[str, np.ndarray]:
    """Per-state conditioning and per-tick feasibility, from the stored q (one batched call).

    * ``jjt_cond`` (N + 1,): condition number of J J^T; ``near_singular`` where it exceeds
      :data:`NEAR_SINGULAR_COND`.
    * ``tick_feasible`` (N,): whether some q_dot satisfies the tick's tracking and RCM tasks
      inside the joint-limit box (tangent RCM form). The commanded q_dot is tried first as a
      certificate; only ticks it does not certify get the least-squares check of
      :func:`toolkit.tickqp.feasibility.is_feasible`.
    """
    from toolkit.core.cache import map_eval
    from toolkit.tickqp import param_vector, tick_qp_symbols
    from toolkit.tickqp.feasibility import is_feasible

    S = tick_qp_symbols(problem, RcmForm.TANGENT)
    f = S.conditions_function()
    n = len(q)
    p = param_vector(problem)
    nq = S.nq
    out = map_eval(f, [q.T, times.reshape(1, -1), np.zeros((nq, n)), np.tile(p.reshape(-1, 1), (1, n))])
    m_eq = S.A.shape[0]
    A = np.asarray(out[0]).reshape(m_eq, nq, n, order="F").transpose(2, 0, 1)  # (n, m_eq, nq)
    b = np.asarray(out[1]).T
    lb = np.asarray(out[2]).T
    ub = np.asarray(out[3]).T
    J = np.asarray(out[4]).reshape(3, nq, n, order="F").transpose(2, 0, 1)  # (n, 3, nq)
    JJt = J @ J.transpose(0, 2, 1)
    with np.errstate(all="ignore"):
        cond = np.linalg.cond(JJt)
    cond = np.where(np.isfinite(cond), cond, 1e300)
    res: dict[str, np.ndarray] = {"jjt_cond": cond, "near_singular": cond > NEAR_SINGULAR_COND}
    if check_feasibility:
        N = len(qdot)
        feas = np.ones(N, dtype=bool)
        for k in range(N):
            feas[k] = is_feasible(A[k], b[k], lb[k], ub[k], x=qdot[k])
        res["tick_feasible"] = feas
    return res
