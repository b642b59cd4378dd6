"""The tick of every QP family, written once: build -> solve -> classify -> record.

:class:`QPMethod` implements :meth:`~toolkit.methods.base.Method._step` for the QP families
(``qp-<solver>``, ``proxqp-warm``, ``cvxpy-<SOLVER>``): it builds the reduced convex QP of
DESIGN §2.4 (explicit joint-limit box, :meth:`toolkit.tickqp.TickQPBuilder.reduced`), hands it to
the family's :meth:`QPMethod._solve` hook, classifies the returned point (:func:`classify`),
substitutes the fallback command when the point is unusable (:func:`finalize`) and records
the command. A family only translates (as qpsolvers' ``solvers/daqp_.py``): unpack the QP,
call its solver, return a :class:`BackendResult` (x, y, z_box, whether the solver certified
the point, its status text, the solve time). An exception inside ``_solve`` is a tick status
(``failed``, or ``infeasible`` when the message says so), never a crash.

Tolerance **profiles** are copied from qpbenchmark (``qpbenchmark.TestSet.
define_solver_settings``, qpbenchmark 2.7.1):

============== ======== =============================================================
profile        eps      solver settings
============== ======== =============================================================
default        1.0      the solver's own defaults (qpbenchmark validates at 1.0)
low_accuracy   1e-3     eps_abs = 1e-3, eps_rel = 0 (per-solver names in solver_settings)
mid_accuracy   1e-6     eps_abs = 1e-6, eps_rel = 0
high_accuracy  1e-9     eps_abs = 1e-9, eps_rel = 0 (the default profile of a run)
============== ======== =============================================================

Status of a tick (the same rule for every QP family, :func:`classify`):

* ``optimal``: the solver returned a finite point and the primal residual, dual residual and
  duality gap (qpsolvers definitions, :mod:`toolkit.tickqp.reduced`) are all at most
  ``OPTIMAL_FACTOR * eps`` (``OPTIMAL_FACTOR = 10``: solvers stop on their own, often
  scaled, criteria, so an unscaled residual a few times eps is still a converged solve; the
  factor is an option, ``optimal_factor=``);
* ``inaccurate``: a finite point whose residuals exceed that, or that the solver did not
  certify (it is still the commanded ``x``);
* ``infeasible``: the box is empty (lb > ub), or the solver reports primal infeasibility or
  failed (no point, a non-finite point, or an uncertified one) and
  :func:`toolkit.tickqp.feasibility.is_feasible` finds no q_dot in the box meeting ``A x = b``
  (the check the run's feasibility record makes): one name for one situation whatever the
  backend says, and never on a tick that check finds feasible;
* ``failed``: the solver raised, returned no point, or reported infeasibility, on a
  feasible tick; ``nan``: non-finite input or output;
* ``timeout``: the solver stopped at its iteration or time limit (:data:`SOLVER_LIMITS`,
  ProxSuite's ``max_iter``) on a feasible tick (``infeasible`` when the check says so).
* a command outside the box becomes ``outside_limits`` in :meth:`Method.step` (all methods).

On ``failed``/``infeasible``/``nan`` the commanded ``x`` is a finite fallback: the
least-squares relaxation of the equality tasks within the box (``fallback="relax"``,
default; :mod:`toolkit.tickqp.feasibility`), zeros (``"zeros"``) or the previous command clipped to
the current box (``"hold"``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from toolkit.core.exceptions import OptionError
from toolkit.methods.base import Method, Status, TickSolution
from toolkit.problem import Problem
from toolkit.tickqp import ReducedQP, ReducedQPEvaluator, TickQPBuilder
from toolkit.tickqp.reduced import BoundResiduals

#: Validation tolerance of each profile (qpbenchmark ``TestSet.define_tolerances``).
TOLERANCES: dict[str, float] = {
    "default": 1.0,
    "low_accuracy": 1e-3,
    "mid_accuracy": 1e-6,
    "high_accuracy": 1e-9,
}

#: A tick is ``optimal`` when every KKT residual is at most ``OPTIMAL_FACTOR * eps``.
OPTIMAL_FACTOR = 10.0

DEFAULT_PROFILE = "high_accuracy"

FALLBACKS = ("relax", "zeros", "hold")


def solver_settings(solver: str, profile: str) -> dict[str, Any]:
    """Qpsolvers keyword arguments of ``solver`` for a tolerance profile (as qpbenchmark).

    Mirrors ``qpbenchmark.SolverSettings.set_eps_abs / set_eps_rel`` and the per-profile
    extras of ``TestSet.define_solver_settings`` (``check_duality_gap`` for piqp and proxqp),
    without time limits. Solvers without tolerance settings (quadprog, an exact active-set
    method) get ``{}``.

    Raises:
        OptionError: unknown profile.
    """
    if profile not in TOLERANCES:
        raise OptionError(f"unknown tolerance profile '{profile}'; use one of {list(TOLERANCES)}")
    if profile == "default":
        return {}
    eps = TOLERANCES[profile]
    table: dict[str, dict[str, Any]] = {
        "clarabel": {"tol_feas": eps, "tol_gap_abs": eps, "tol_gap_rel": 0.0},
        "cvxopt": {"feastol": eps},
        "daqp": {"dual_tol": eps, "primal_tol": eps},
        "ecos": {"feastol": eps},
        "highs": {"dual_feasibility_tolerance": eps, "primal_feasibility_tolerance": eps},
        "hpipm": {"tol_dual_gap": eps, "tol_eq": eps, "tol_ineq": eps, "tol_stat": eps},
        "osqp": {"eps_abs": eps, "eps_rel": 0.0},
        "piqp": {"eps_abs": eps, "eps_duality_gap_abs": eps, "eps_rel": 0.0,
                 "eps_duality_gap_rel": 0.0, "check_duality_gap": True},
        "proxqp": {"eps_abs": eps, "eps_duality_gap_abs": eps, "eps_rel": 0.0,
                   "eps_duality_gap_rel": 0.0, "check_duality_gap": True},
        "qpalm": {"eps_abs": eps, "eps_rel": 0.0},
        "scs": {"eps_abs": eps, "eps_rel": 0.0},
        "sip": {"eps_abs": eps, "eps_rel": 0.0},
        "qpswift": {"RELTOL": eps * math.sqrt(3.0)},
    }
    return dict(table.get(solver, {}))


#: Bounds on every solver call (iterations, seconds), on top of the tolerance profile: each
#: caps one call far above what a tick needs (ProxSuite: <= 17 inner iterations on the
#: shipped problems) and well below a second, so a badly scaled QP (gains of 1e12 or more)
#: ends with the solver's limit status, which makes the tick ``timeout``. Solvers without
#: an entry stop on their own (quadprog's active set is finite; DAQP caps at 1000 iterations,
#: PIQP at 250).
SOLVER_LIMITS: dict[str, dict[str, Any]] = {
    "proxqp": {"max_iter": 64},  # outer iterations (19 on near_singular; x 1500 inner at most)
    "osqp": {"max_iter": 4000, "time_limit": 0.5},
    "scs": {"max_iters": 20000, "time_limit_secs": 0.5},
    "clarabel": {"max_iter": 200, "time_limit": 0.5},
    "highs": {"time_limit": 0.5},
    "piqp": {"max_iter": 250},
    "daqp": {"iter_limit": 1000},
}
#: Words of a solver status that say the call stopped at its iteration or time limit.
_LIMIT_WORDS = ("max_iter", "maxiter", "max iter", "maximum iter", "iteration limit",
                "iter_limit", "time limit", "time_limit", "maxtime", "max_time", "user_limit")


def solver_limits(solver: str) -> dict[str, Any]:
    """The bounds :data:`SOLVER_LIMITS` puts on each call of ``solver`` (qpsolvers names)."""
    return dict(SOLVER_LIMITS.get(solver, {}))


def hit_limit(message: str) -> bool:
    """Whether a solver's status text says it stopped at an iteration or time limit."""
    t = message.lower()
    return any(w in t for w in _LIMIT_WORDS)


def check_profile(profile: str) -> str:
    """Validate a tolerance profile name.

    Raises:
        OptionError: unknown profile.
    """
    if profile not in TOLERANCES:
        raise OptionError(f"unknown tolerance profile '{profile}'; use one of {list(TOLERANCES)}")
    return profile


def fallback_x(kind: str, prev: np.ndarray | None, lb: np.ndarray | None,
               ub: np.ndarray | None, data: ReducedQP | None = None,
               n: int | None = None) -> np.ndarray:
    """The finite command (``n`` joints) of a failed tick.

    ``relax`` (default): the least-squares relaxation of the equality tasks within the box
    (:func:`toolkit.tickqp.feasibility.relaxed_velocity`), the closest the arm can come to the task
    velocities without leaving its limits (where the tasks cannot be met, anchored at the
    previous command so it does not chatter:
    :func:`toolkit.tickqp.feasibility.proximal_relaxation`); ``zeros``: hold
    still; ``hold``: the previous command clipped to the box. ``relax`` falls back to
    ``zeros`` when the tick has no finite QP data, and ``hold`` to ``zeros`` before the
    first command. ``n`` (the arm's joints) defaults to the size of ``lb``, then of ``prev``.

    Raises:
        ValueError: ``n`` not given and neither ``lb`` nor ``prev`` tells it.
    """
    if n is None:
        n = lb.size if lb is not None else (prev.size if prev is not None else None)
        if n is None:
            raise ValueError("fallback_x needs the number of joints n")
    if kind == "relax" and data is not None and all(np.isfinite(v).all() for v in data):
        from toolkit.tickqp.feasibility import (
            FEASIBILITY_TOL,
            proximal_relaxation,
            relaxed_velocity,
        )

        x, r = relaxed_velocity(data.A, data.b, data.lb, data.ub)
        if r > FEASIBILITY_TOL:  # the tasks cannot be met: the anchored relaxation
            xp = proximal_relaxation(data.A, data.b, data.lb, data.ub, prev)
            x = x if xp is None else xp
        if np.all(np.isfinite(x)):
            return x
    if kind == "hold" and prev is not None and prev.shape == (n,) and np.all(np.isfinite(prev)):
        x = prev.copy()
        if lb is not None and ub is not None and np.all(np.isfinite(lb)) \
                and np.all(np.isfinite(ub)) and np.all(lb <= ub):
            x = np.clip(x, lb, ub)
        return x
    return np.zeros(n)


def _finite_state(q: np.ndarray, t: float) -> bool:
    """Whether t and every entry of q are finite."""
    return math.isfinite(t) and bool(math.isfinite(q.sum()) or np.isfinite(q).all())


def _looks_infeasible(text: str) -> bool:
    t = text.lower()
    return ("infeas" in t and "dual infeas" not in t) or "inconsistent" in t


@dataclass
class BackendResult:
    """What a QP family's :meth:`QPMethod._solve` returns (the shape of qpsolvers' Solution).

    Attributes:
        x: primal point (7,), or None when the solver returned none.
        y: equality duals (qpsolvers signs), or None.
        z_box: box duals (> 0 at the upper bound), or None.
        certified: whether the solver itself reported success.
        message: the solver's status text (evidence; searched for "infeasible").
        solve_time: [s] in the solver proper.
        setup_time: [s] spent translating the QP for the solver (counted as build time).
    """

    x: np.ndarray | None
    y: np.ndarray | None
    z_box: np.ndarray | None
    certified: bool
    message: str
    solve_time: float
    setup_time: float = 0.0


def _tasks_infeasible(data: ReducedQP, ev: dict[str, Any]) -> bool:
    """Whether no q_dot in the tick's box meets ``A x = b`` (:mod:`toolkit.tickqp.feasibility`)."""
    from toolkit.tickqp.feasibility import is_feasible

    try:
        infeasible = not is_feasible(data.A, data.b, data.lb, data.ub)
    except Exception:  # noqa: BLE001 - no verdict: keep the solver's own status
        return False
    if infeasible:
        ev["reason"] = f"tasks infeasible within the box ({ev.get('reason', 'solver failed')})"
    return infeasible


def _reported_infeasible(data: ReducedQP, ev: dict[str, Any], note: str = "") -> Status:
    """The status of a tick whose solver reports infeasibility: believed only when checked.

    ``infeasible`` when :func:`toolkit.tickqp.feasibility.is_feasible` finds no q_dot in the
    box meeting ``A x = b`` (the run's feasibility record applies the same check); otherwise
    the report is the solver's failure on a feasible tick (badly scaled data, an iteration
    limit): ``failed``.
    """
    ev["reason"] = "solver reports infeasibility" + note
    if _tasks_infeasible(data, ev):
        return Status.INFEASIBLE
    ev["reason"] = f"solver reports infeasibility{note}, but the tick is feasible"
    return Status.FAILED


def _limit_reached(data: ReducedQP, ev: dict[str, Any]) -> Status:
    """A solver call that stopped at its bound: ``timeout``, or ``infeasible`` if checked so."""
    ev["reason"] = "solver stopped at its iteration or time limit"
    return Status.INFEASIBLE if _tasks_infeasible(data, ev) else Status.TIMEOUT


def classify(data: ReducedQP, x: np.ndarray | None, y: np.ndarray | None,
             z_box: np.ndarray | None, eps: float, factor: float = OPTIMAL_FACTOR,
             certified: bool = True, message: str = "",
             residuals: Callable[..., tuple[float, float, float]] | None = None,
             ) -> tuple[Status, dict[str, Any]]:
    """Status and residual evidence of a returned point (the rule in the module docstring).

    Args:
        data: the tick's reduced QP.
        x: the solver's primal point (7,), or None.
        y: equality duals, or None.
        z_box: box duals (qpsolvers signs: > 0 at the upper bound), or None.
        eps: the profile's tolerance.
        factor: ``optimal`` needs every residual <= ``factor * eps``.
        certified: whether the solver itself reported success.
        message: the solver's status text (searched for "infeasible").
        residuals: ``(x, y, z_box) -> (primal, dual, gap)`` of ``data`` (the buffered path's
            compiled :class:`toolkit.tickqp.reduced.BoundResiduals`); default ``data.residuals``.

    Returns:
        (status, evidence) with ``primal``, ``dual``, ``gap`` (None when no point).
    """
    tol = factor * eps
    if isinstance(residuals, BoundResiduals) and y is not None and z_box is not None \
            and x is not None and np.shape(x) == data.lb.shape:
        # Buffered path: the box was checked when the data were written (ReducedQPEvaluator.usable)
        # and one compiled call gives the residuals and whether x, y, z_box are finite.
        r = residuals.checked(x, y, z_box)
        if r is not None:
            pr, du, gap = r
            ev: dict[str, Any] = {"primal": pr, "dual": du, "gap": gap, "tol": tol}
            if not certified and hit_limit(message):
                return _limit_reached(data, ev), ev
            if not certified and _looks_infeasible(message):
                return _reported_infeasible(data, ev), ev
            if certified and max(pr, du, gap) <= tol:
                return Status.OPTIMAL, ev
            ev["reason"] = ("solver did not certify the point" if not certified
                            else "KKT residuals above tolerance")
            return Status.INACCURATE, ev
    ev = {"primal": None, "dual": None, "gap": None, "tol": tol}
    if (data.lb > data.ub).any():
        ev["reason"] = "empty joint-limit box (lb > ub)"
        ev["box_overlap_min"] = float(np.min(data.ub - data.lb))
        return Status.INFEASIBLE, ev
    if not certified and hit_limit(message):
        return _limit_reached(data, ev), ev
    if x is None or np.shape(x) != data.lb.shape:
        ev["reason"] = "no point returned"
        if _looks_infeasible(message):
            return _reported_infeasible(data, ev), ev
        return (Status.INFEASIBLE if _tasks_infeasible(data, ev) else Status.FAILED), ev
    if not np.isfinite(x).all():
        if not certified and _looks_infeasible(message):  # e.g. SCS: NaN point + infeasible
            return _reported_infeasible(data, ev, " (non-finite point)"), ev
        ev["reason"] = "non-finite point"
        return (Status.INFEASIBLE if _tasks_infeasible(data, ev) else Status.NAN), ev
    yy = None if y is None or not np.isfinite(y).all() else np.asarray(y, dtype=float)
    zz = None if z_box is None or not np.isfinite(z_box).all() else np.asarray(z_box, dtype=float)
    pr, du, gap = (data.residuals if residuals is None else residuals)(x, yy, zz)
    ev.update(primal=pr, dual=du, gap=gap)
    if yy is None or zz is None:
        ev["duals_missing"] = True
    if not certified and _looks_infeasible(message):
        return _reported_infeasible(data, ev), ev
    if certified and max(pr, du, gap) <= tol:
        return Status.OPTIMAL, ev
    if not certified and _tasks_infeasible(data, ev):
        return Status.INFEASIBLE, ev
    ev["reason"] = ("solver did not certify the point" if not certified
                    else "KKT residuals above tolerance")
    return Status.INACCURATE, ev


_RESIDUAL_KEYS = frozenset(("primal", "dual", "gap"))


def finalize(data: ReducedQP | None, status: Status, ev: dict[str, Any], x: np.ndarray | None,
             y: np.ndarray | None, z_box: np.ndarray | None, fallback: str,
             prev: np.ndarray | None, build_time: float, solve_time: float,
             extras: dict[str, Any], n: int | None = None) -> TickSolution:
    """Assemble the :class:`TickSolution` of a QP tick (an ``n``-joint fallback x if unusable)."""
    usable = status in (Status.OPTIMAL, Status.INACCURATE)
    if not usable:
        lb = None if data is None else data.lb
        ub = None if data is None else data.ub
        x_cmd = fallback_x(fallback, prev, lb, ub, data, n=n)
        extras["fallback"] = fallback
    else:
        x_cmd = np.array(x, dtype=float)
    for k, v in ev.items():
        if k not in _RESIDUAL_KEYS:
            extras[k] = v
    if not usable and ev.get("primal") is not None:
        # The residuals describe the discarded point, not the command: kept as evidence only.
        extras["discarded_point_residuals"] = {k: ev.get(k) for k in ("primal", "dual", "gap")}
        ev = {**ev, "primal": None, "dual": None, "gap": None}
    return TickSolution(
        x=x_cmd, status=status,
        # copies: backends (cvxpy's dual_value) may reuse their arrays at the next solve
        y=None if (y is None or not usable) else np.array(y, dtype=float),
        z_box=None if (z_box is None or not usable) else np.array(z_box, dtype=float),
        build_time=build_time, solve_time=solve_time,
        primal_residual=ev.get("primal"), dual_residual=ev.get("dual"),
        duality_gap=ev.get("gap"), extras=extras,
    )


class QPMethod(Method):
    """Base of the QP families: the whole tick, with the :meth:`_solve` hook per family.

    Options:
        tolerance: tolerance profile (default ``high_accuracy``).
        optimal_factor: residual factor of the ``optimal`` status (default 10).
        fallback: ``relax`` (default: least-squares relaxation of the tasks within the box),
            ``zeros`` or ``hold``.

    Subclasses set ``extra_options`` (option names they add; anything else is rejected with
    :class:`OptionError`) and implement :meth:`_solve`; :meth:`_tick_extras` and
    :meth:`_forget` are optional hooks.

    **Buffered path** (``buffered = True``, the default): one compiled call writes the tick's
    QP into persistent arrays (:class:`toolkit.tickqp.ReducedQPEvaluator`, plus the family's
    ``layouts``: solver-specific arrays such as stacked bounds), ``_solve`` gets the
    :class:`ReducedQP` of views into them, and the residuals are the compiled KKT Function
    reading the same buffers (:class:`toolkit.tickqp.reduced.BoundResiduals`). Nothing is rebuilt in
    Python per tick. :meth:`prepare` builds the buffers and runs one dry tick;
    ``builds`` counts buffer and solver set-ups (structural evidence for tests).
    """

    dry_tick = True  # prepare() runs one tick before t = 0 (compiled code built or loaded)

    has_kkt = True
    family = "qp"
    #: option names a subclass adds (anything else is rejected with OptionError)
    extra_options: tuple[str, ...] = ()
    #: use the buffered path (False: a fresh ReducedQP per tick, for backends that keep arrays)
    buffered = True
    #: solver-specific outputs of the buffered QP call: name -> f(TickQPSymbols) -> SX
    layouts: dict[str, Callable[..., Any]] = {}

    def __init__(self, problem: Problem,
                 tolerance: str = DEFAULT_PROFILE, optimal_factor: float = OPTIMAL_FACTOR,
                 fallback: str = "relax", **options: Any):
        unknown = sorted(set(options) - set(self.extra_options))
        if unknown:
            allowed = ["tolerance", "optimal_factor", "fallback",
                       *self.extra_options]
            raise OptionError(f"{type(self).__name__}: unknown option(s) {unknown}; "
                              f"allowed: {', '.join(allowed)}")
        super().__init__(problem, tolerance=tolerance,
                         optimal_factor=optimal_factor, fallback=fallback, **options)
        if fallback not in FALLBACKS:
            raise OptionError(f"fallback must be one of {FALLBACKS}, got '{fallback}'")
        self.tolerance = check_profile(tolerance)
        self.eps = TOLERANCES[tolerance]
        self.optimal_factor = float(optimal_factor)
        self.fallback = fallback
        self.builder = TickQPBuilder(problem)
        self.rcm_form = self.builder.rcm_form
        self.n = problem.robot.nq
        self.m_eq = self.builder.m_eq
        self._prev: np.ndarray | None = None
        self.qpbuf: ReducedQPEvaluator | None = None
        self._kkt: BoundResiduals | None = None
        #: buffer and solver set-ups so far (each one-off piece of work counts one)
        self.builds = 0

    def _setup_buffers(self) -> ReducedQPEvaluator:
        """Build the persistent QP buffers and the bound KKT Function (once)."""
        if self.qpbuf is None:
            self.qpbuf = ReducedQPEvaluator(self.problem, extra=self.layouts,
                                            compile=self.builder.compile)
            self._kkt = BoundResiduals(self.qpbuf.fast, self.n, self.m_eq)
            self.builds += 1
        return self.qpbuf

    def _prepare(self) -> None:
        """Build the buffers (buffered path), then the dry tick of :meth:`Method._prepare`."""
        if self.buffered:
            self._setup_buffers()
        super()._prepare()

    def reset(self, q0: np.ndarray) -> None:
        """Forget the previous command."""
        self._prev = None

    # ------------------------------------------------------------------ hooks
    def _solve(self, data: ReducedQP, extras: dict[str, Any]) -> BackendResult:
        """Solve the tick's QP with the family's solver (may raise; may add ``extras``)."""
        raise NotImplementedError

    def _tick_extras(self) -> dict[str, Any]:
        """The evidence every tick starts with (e.g. the solver name)."""
        return {}

    def _forget(self) -> None:
        """Called after a tick without a usable point (e.g. drop a poisoned warm start)."""

    # ------------------------------------------------------------------ the tick
    def _step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        """Build, solve (:meth:`_solve`), classify and record the tick."""
        extras = self._tick_extras()
        data, bt, reason = self._build(t, q)
        if reason:
            sol = self._unusable(data, reason, bt, extras)
        else:
            assert data is not None
            t0 = time.perf_counter()
            try:
                res = self._solve(data, extras)
            except Exception as e:  # noqa: BLE001 - a backend error is a tick status
                message = f"{type(e).__name__}: {e}"
                extras["error"] = message[:300]
                res = BackendResult(None, None, None, certified=False, message=message,
                                    solve_time=time.perf_counter() - t0)
            kkt = self._kkt if data is self._buf_qp() else None
            if kkt is not None:
                kkt.box_violation = None
            status, ev = classify(data, res.x, res.y, res.z_box, self.eps, self.optimal_factor,
                                  certified=res.certified, message=res.message,
                                  residuals=kkt)
            sol = finalize(data, status, ev, res.x, res.y, res.z_box, self.fallback,
                           self._prev, bt + res.setup_time, res.solve_time, extras, n=self.nq)
            if kkt is not None and status in (Status.OPTIMAL, Status.INACCURATE):
                # the command is the solver's point, whose box violation the compiled
                # residual call has just computed on the tick's box (Method.step uses it)
                sol.box_violation = kkt.box_violation
        if sol.status not in (Status.OPTIMAL, Status.INACCURATE):
            self._forget()
        self._prev = sol.x.copy()
        return sol

    def _build(self, t: float, q: np.ndarray) -> tuple[ReducedQP | None, float, str]:
        """Reduced QP at (q, t), its build time, and a non-empty reason if it is unusable."""
        t0 = time.perf_counter()
        if self.buffered:
            # A non-finite q or t makes the box or the task data non-finite, which the
            # buffered call's own check sees: the state is looked at only when that fails.
            buf = self.qpbuf if self.qpbuf is not None else self._setup_buffers()
            try:
                data = buf.reduced_qp(q, t)
            except Exception as e:  # CasADi evaluation error
                if not _finite_state(q, t):
                    return None, time.perf_counter() - t0, "non-finite state"
                return None, time.perf_counter() - t0, f"build failed: {type(e).__name__}: {e}"
            reason = buf.usable()
            if reason and not _finite_state(q, t):
                return None, time.perf_counter() - t0, "non-finite state"
            return data, time.perf_counter() - t0, reason
        if not _finite_state(q, t):
            return None, time.perf_counter() - t0, "non-finite state"
        try:
            data = self.builder.reduced(q, t)
        except Exception as e:  # CasADi evaluation error
            return None, time.perf_counter() - t0, f"build failed: {type(e).__name__}: {e}"
        bt = time.perf_counter() - t0
        if (data.lb > data.ub).any():  # never hand an empty box to a C library
            return data, bt, "empty joint-limit box (lb > ub)"
        if not math.isfinite(float(data.P.sum() + data.c.sum() + data.A.sum() + data.b.sum()
                                   + data.lb.sum() + data.ub.sum())):
            bad = [k for k, v in data._asdict().items() if not np.isfinite(v).all()]
            if bad:
                return data, bt, f"non-finite QP data ({', '.join(bad)})"
        return data, bt, ""

    def _buf_qp(self) -> ReducedQP | None:
        return None if self.qpbuf is None else self.qpbuf.qp

    def floor_calls(self, q: np.ndarray, t: float) -> dict[str, Callable[[], Any]]:
        """Zero-argument calls of the tick's parts on the data at (q, t), for the bench floors.

        ``qp_data``: the fused compiled call writing the QP (kinematics included);
        ``solve``: the family's :meth:`_solve` on those same data (translation + solver).
        """
        data, _, reason = self._build(t, q)
        if reason or data is None:
            return {}
        buf = self.qpbuf
        return {"qp_data": (lambda: buf.reduced_qp(q, t)) if buf is not None
                else (lambda: self.builder.reduced(q, t)),
                "solve": lambda: self._solve(data, {})}

    def _unusable(self, data: ReducedQP | None, reason: str, bt: float,
                  extras: dict[str, Any]) -> TickSolution:
        if reason.startswith("empty joint-limit box"):
            assert data is not None
            status, ev = classify(data, None, None, None, self.eps, self.optimal_factor)
            return finalize(data, status, ev, None, None, None, self.fallback, self._prev, bt,
                            0.0, extras, n=self.nq)
        status = Status.NAN if "non-finite" in reason else Status.FAILED
        extras["reason"] = reason
        return finalize(None, status, {}, None, None, None, self.fallback, self._prev, bt, 0.0,
                        extras, n=self.nq)

    def _base_meta(self) -> dict[str, Any]:
        m = super().meta()
        m.update({"family": self.family, "rcm_form": self.rcm_form.value, "tolerance": self.tolerance,
                  "eps": self.eps, "optimal_factor": self.optimal_factor,
                  "fallback": self.fallback, "box": "explicit lb <= q_dot <= ub",
                  "m_eq": self.m_eq})
        return m
