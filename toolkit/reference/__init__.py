"""The true optimum: the offline nonlinear program (CasADi + IPOPT/MUMPS) and ``rcmkit reference``.

**Trajectory-level reference** (DESIGN §2.7). On a time grid ``t_k = k dt_g``,
``k = 0..N`` (default ``dt_g = 0.01 s``, i.e. 100 Hz; ``dt_g = problem.dt`` gives the
problem's own tick times), with ``q_0 = problem.q0`` fixed (the online runs' start)::

    max_{q_1..q_N}  sum_{k=0..N} phi(q_k),    phi = mu (default) or log mu
    s.t.  f1(q_k) = X_d(t_k),  E_rcm^tangent(q_k) = 0        k = 1..N
          q_min <= q_k <= q_max                              k = 1..N
          |q_{k+1} - q_k| <= qd_max dt_g  (per joint)        k = 0..N-1

``mu = sqrt(det(J_T J_T^T))``. Objective ``mu`` maximises the mean manipulability (what the
accuracy studies compare); ``logmu`` maximises the geometric mean, which pushes harder away
from near-singular ticks. The velocity bound is scaled to the grid step: a run at the
problem's tick dt that respects ``|q_dot| <= qd_max`` satisfies it when sampled on any grid
that is a multiple of its dt. At k = 0 the start is fixed; if q0 is off target (a
perturbed start) the equality constraints at k = 0 are simply not imposed (q_0 is no
decision variable), and the first state that must be on target is q_1 -- if it cannot be
reached within one grid step the NLP is infeasible and IPOPT says so.

The RCM constraint always uses the ``tangent`` form (2 components, full rank): the paper's
3-D form has the same zero set (the trocar on the shaft line) but a rank-2 Jacobian there
(DESIGN §2.2), which breaks the constraint qualification IPOPT relies on.

The NLP is built with MX decision variables calling per-stage SX Functions (tip, tangent
RCM error, mu) mapped over the horizon, so CasADi's AD gives the exact gradient, Jacobian
and Lagrangian Hessian with their block sparsity; IPOPT uses its exact Hessian and MUMPS.
The default warm start is a pointwise-feasible guess: each q_k is the minimum-norm
Gauss-Newton projection of q_{k-1} onto {tip = X_d(t_k), RCM = 0} (see :func:`ik_warm_start`);
a run file or a previous solution can be given instead.

**Pointwise reference.** Each grid time alone: ``max phi(q)`` under the same equalities and
position limits (no velocity coupling), multi-start (the base guess -- trajectory solution,
run or q0 --, the previous tick's best, and random perturbations within the limits from a
seeded RNG), keeping the best feasible IPOPT solution. Its mu(t) bounds from above, tick
by tick, what any method can reach without the velocity coupling -- as far as a local
solver with multi-start finds the global maximum (it is a heuristic upper bound).

**Exit policy of** ``rcmkit reference``: the file is always written (a failed solve keeps
IPOPT's last iterate); the command prints the status and returns 0 for
``Solve_Succeeded``/``Solved_To_Acceptable_Level`` (for the pointwise reference: at every
tick), 1 otherwise.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np

from toolkit.core.cache import compile_enabled, compiled, function_key, is_cached
from toolkit.core.exceptions import NLPError
from toolkit.core.params import RcmForm
from toolkit.model.kinematics import Kinematics
from toolkit.problem import Problem

Objective = Literal["mu", "logmu"]
OBJECTIVES: tuple[str, ...] = ("mu", "logmu")
SUCCESS = frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level"})
DEFAULT_GRID_DT = 0.01  # [s], 100 Hz
NQ = 7  # the paper's arms; every size below follows the problem's robot (robot.nq joints)

# IPOPT settings of the trajectory NLP. constr_viol_tol is tightened from IPOPT's 1e-4 so
# that "converged" means feasible to 1e-9 in the original (unscaled) constraints.
IPOPT_DEFAULTS: dict[str, Any] = {
    "linear_solver": "mumps",
    "hessian_approximation": "exact",
    "tol": 1e-8,
    "constr_viol_tol": 1e-9,
    "acceptable_constr_viol_tol": 1e-8,
    "max_iter": 500,
    "print_level": 0,
    "sb": "yes",
}


# ---------------------------------------------------------------------------- result
@dataclass
class ReferenceResult:
    """An offline reference on a time grid.

    Attributes:
        kind: ``trajectory`` or ``pointwise``.
        objective: ``mu`` or ``logmu``.
        t: (N+1,) grid times [s]; grid_dt: grid step [s].
        q: (N+1, 7) joint angles [rad] (q[0] = problem.q0 for the trajectory reference).
        tip, tip_des: (N+1, 3) achieved and desired tip positions [m].
        rcm_point: (3,) trocar point [m].
        manipulability: (N+1,) mu(q_k) [m^3].
        tracking_error, rcm_error: (N+1,) |tip - X_d| and trocar-to-shaft distance [m].
        status: IPOPT's return status (pointwise: ``Solve_Succeeded`` if every tick
            succeeded, else a summary such as ``failed at 3/101 ticks``).
        success: status in {Solve_Succeeded, Solved_To_Acceptable_Level} (every tick).
        iterations: IPOPT iterations (pointwise: total over all solves).
        timings: ``t_build``, ``t_warm_start``, ``t_solve`` (wall), ``t_wall_total``,
            ``t_proc`` (process CPU) [s], and ``t_eval_functions`` (CasADi
            function evaluations inside IPOPT; trajectory only).
        violation: constraint violation recomputed from q (see :func:`constraint_violation`).
        objective_value: sum of phi(q_k) over k = 0..N (not scaled).
        tick_status: (N+1,) per-tick IPOPT status (pointwise only).
        tick_feasible_starts: (N+1,) number of feasible solutions found per tick (pointwise).
        info: anything else (options, warm-start source, solver stats).
    """

    kind: str
    objective: str
    t: np.ndarray
    grid_dt: float
    q: np.ndarray
    tip: np.ndarray
    tip_des: np.ndarray
    rcm_point: np.ndarray
    manipulability: np.ndarray
    tracking_error: np.ndarray
    rcm_error: np.ndarray
    status: str
    success: bool
    iterations: int
    timings: dict[str, float]
    violation: dict[str, float]
    objective_value: float
    tick_status: np.ndarray | None = None
    tick_feasible_starts: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def mu_sum(self) -> float:
        """Sum of mu over the grid (k = 0..N)."""
        return float(np.sum(self.manipulability))

    def series(self) -> dict[str, np.ndarray]:
        """The time series in the layout of ``rcmkit run --out`` (qdot: finite differences)."""
        qdot = np.diff(self.q, axis=0) / self.grid_dt
        s: dict[str, np.ndarray] = {
            "t": self.t, "q": self.q, "qdot": qdot, "tip": self.tip, "tip_des": self.tip_des,
            "rcm_point": self.rcm_point, "tracking_error": self.tracking_error,
            "rcm_error": self.rcm_error, "manipulability": self.manipulability,
        }
        if self.tick_status is not None:
            s["ipopt_status"] = np.asarray(self.tick_status).astype(str)
        if self.tick_feasible_starts is not None:
            s["feasible_starts"] = np.asarray(self.tick_feasible_starts)
        return s

    def summary(self) -> dict[str, Any]:
        """JSON-serialisable summary (status, iterations, timings, mu figures, violation)."""
        return {
            "kind": self.kind,
            "objective": self.objective,
            "status": self.status,
            "success": self.success,
            "iterations": self.iterations,
            "grid_dt": self.grid_dt,
            "points": int(len(self.t)),
            "duration": float(self.t[-1]),
            "objective_value": self.objective_value,
            "manipulability_sum": self.mu_sum,
            "manipulability_mean": float(np.mean(self.manipulability)),
            "manipulability_min": float(np.min(self.manipulability)),
            "tracking_error_max_m": float(np.max(self.tracking_error)),
            "rcm_error_max_m": float(np.max(self.rcm_error)),
            "constraint_violation": self.violation,
            "timings": self.timings,
            **({"status_counts": self.info.get("status_counts", {})}
               if self.kind == "pointwise" else {}),
        }


# ---------------------------------------------------------------------------- helpers
def reference_grid(problem: Problem, grid_dt: float | None = DEFAULT_GRID_DT) -> np.ndarray:
    """Grid times ``k dt_g``, k = 0..N, N = floor(duration / dt_g) [s].

    Args:
        problem: the scenario (its duration).
        grid_dt: grid step [s]; ``None`` means the problem's tick ``dt``.

    Raises:
        NLPError: non-positive or non-finite step, or a step longer than the duration.
    """
    dt = problem.dt if grid_dt is None else float(grid_dt)
    if not (np.isfinite(dt) and dt > 0):
        raise NLPError(f"grid dt must be a positive number of seconds, got {grid_dt!r}")
    n = int(np.floor(problem.duration / dt + 1e-9))
    if n < 1:
        raise NLPError(f"grid dt {dt} s is longer than the duration {problem.duration} s")
    return np.arange(n + 1) * dt


def _check_objective(objective: str) -> None:
    if objective not in OBJECTIVES:
        raise NLPError(f"unknown objective '{objective}'; allowed: {', '.join(OBJECTIVES)}")


class StageFunctions:
    """Per-stage CasADi Functions of one problem (trocar fixed, target as an input).

    Attributes:
        eq: ``(q (7,), X_d (3,)) -> [tip - X_d; e_rcm_tangent]`` (5,).
        eq_jac: ``(q, X_d) -> (residual (5,), [J_T; J_rcm] (5, 7))``.
        phi: ``q -> mu`` or ``log mu`` (the objective of one stage).
        mu: ``q -> mu``.
    """

    def __init__(self, problem: Problem, objective: str = "mu", kin: Kinematics | None = None):
        _check_objective(objective)
        self.objective = objective
        self.kin = kin or Kinematics(problem.robot)
        k = self.kin
        r = ca.DM(np.asarray(problem.r_rcm, dtype=float))
        xd = ca.SX.sym("X_d", 3)
        e_rcm = ca.substitute(k.e_rcm[RcmForm.TANGENT], k.r_rcm, r)
        res = ca.vertcat(k.tip - xd, e_rcm)
        self.eq = ca.Function("stage_eq", [k.q, xd], [res], ["q", "X_d"], ["res"])
        self.eq_jac = ca.Function("stage_eq_jac", [k.q, xd], [res, ca.jacobian(res, k.q)],
                                  ["q", "X_d"], ["res", "A"])
        self.mu = ca.Function("stage_mu", [k.q], [k.mu], ["q"], ["mu"])
        phi = k.mu if objective == "mu" else k.logmu
        self.phi = ca.Function("stage_phi", [k.q], [phi], ["q"], ["phi"])
        self.grad_mu = ca.Function("stage_grad_mu", [k.q], [k.grad_mu], ["q"], ["grad_mu"])
        self._eq_jac_fast: Any = None

    @property
    def eq_jac_fast(self) -> Any:
        """``eq_jac`` compiled and buffered (:class:`toolkit.core.cache.FastFunction`), built once."""
        if self._eq_jac_fast is None:
            from toolkit.core.cache import FastFunction

            ins = self.eq_jac.sx_in()
            self._eq_jac_fast = FastFunction(ca.Function(
                "stage_eq_jac_dense", ins, [ca.densify(v) for v in self.eq_jac.call(ins)],
                ["q", "X_d"], ["res", "A"]))
        return self._eq_jac_fast


def project_to_constraints(st: StageFunctions, q: np.ndarray, X_d: np.ndarray,
                           q_min: np.ndarray, q_max: np.ndarray, max_newton: int = 20,
                           tol: float = 1e-12) -> tuple[np.ndarray, bool]:
    """Gauss-Newton projection of q onto {tip(q) = X_d, e_rcm(q) = 0} (minimum-norm steps).

    Steps ``dq = -A^+ r`` with ``r = [tip - X_d; e_rcm]``, ``A = [J_T; J_rcm]``, clipped to
    the position limits, until ``|r|_inf <= tol``.

    Returns:
        The projected q (7,) and whether the residual reached ``tol``.
    """
    cur = np.asarray(q, dtype=float).copy()
    f = st.eq_jac_fast
    for _ in range(max_newton):
        o = f(cur, X_d)  # views, read before the next call
        r, A = o["res"], o["A"]
        if not np.all(np.isfinite(r)):
            return cur, False
        if np.max(np.abs(r)) <= tol:
            return cur, True
        step = np.linalg.lstsq(np.asarray(A), -r, rcond=None)[0]
        cur = np.clip(cur + step, q_min, q_max)
    r = np.asarray(st.eq(cur, X_d)).ravel()
    return cur, bool(np.max(np.abs(r)) <= tol)


def ik_warm_start(problem: Problem, times: np.ndarray, stages: StageFunctions | None = None,
                  q_start: np.ndarray | None = None, max_newton: int = 20,
                  tol: float = 1e-12) -> np.ndarray:
    """Pointwise-feasible initial guess: sequential minimum-norm projection onto the constraints.

    ``q_0 = q_start`` (default ``problem.q0``); for k >= 1, q_k is
    :func:`project_to_constraints` of q_{k-1} at X_d(t_k) (the smallest joint motion that
    keeps the tip on the path and the shaft through the trocar, to first order).

    Returns:
        (N+1, 7) joint angles [rad].
    """
    st = stages or StageFunctions(problem)
    Xd = problem.trajectory.sample(times)
    q = np.empty((len(times), problem.robot.nq))
    q[0] = problem.q0 if q_start is None else q_start
    for k in range(1, len(times)):
        q[k] = project_to_constraints(st, q[k - 1], Xd[k], problem.q_min, problem.q_max,
                                      max_newton, tol)[0]
    return q


def resample_q(t_src: np.ndarray, q_src: np.ndarray, times: np.ndarray,
               nq: int = NQ) -> np.ndarray:
    """Joint angles of a series at other times (per-joint linear interpolation; clamped ends).

    Raises:
        NLPError: shapes do not match, or non-finite values.
    """
    t_src = np.asarray(t_src, dtype=float).ravel()
    q_src = np.asarray(q_src, dtype=float)
    if q_src.ndim != 2 or q_src.shape != (len(t_src), nq):
        raise NLPError(f"warm start needs q of shape ({len(t_src)}, {nq}), got {q_src.shape}")
    if not (np.all(np.isfinite(q_src)) and np.all(np.isfinite(t_src))):
        raise NLPError("warm start contains NaN or inf")
    return np.column_stack([np.interp(times, t_src, q_src[:, j]) for j in range(nq)])


def load_warm_start(source: Any, times: np.ndarray, nq: int = NQ) -> tuple[np.ndarray, str]:
    """A warm start on the grid from a run/reference file, a series dict, a result or an array.

    Args:
        source: path of an ``.npz`` written by ``rcmkit run --out`` or ``rcmkit reference``;
            a mapping with ``t`` and ``q``; a :class:`ReferenceResult`; or an (N+1, 7) array
            already on the grid.
        times: the grid (N+1,).
        nq: the robot's number of joints (the columns of q).

    Returns:
        (N+1, nq) joint angles and a short description of the source.

    Raises:
        NLPError: unreadable file or wrong shapes.
    """
    if isinstance(source, (str, Path)):
        from toolkit.core.runfile import load_series

        try:
            series, _, _ = load_series(source)
        except (OSError, ValueError, KeyError) as e:
            raise NLPError(f"cannot read warm-start file {source}: {e}") from e
        if "t" not in series or "q" not in series:
            raise NLPError(f"warm-start file {source} has no 't' and 'q' arrays")
        return resample_q(series["t"], series["q"], times, nq), f"file:{source}"
    if isinstance(source, ReferenceResult):
        return resample_q(source.t, source.q, times, nq), f"reference:{source.kind}"
    if isinstance(source, Mapping):
        return resample_q(source["t"], source["q"], times, nq), "series"
    arr = np.asarray(source, dtype=float)
    if arr.shape != (len(times), nq):
        raise NLPError(f"warm-start array must be ({len(times)}, {nq}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise NLPError("warm start contains NaN or inf")
    return arr.copy(), "array"


def constraint_violation(problem: Problem, q: np.ndarray, times: np.ndarray,
                         stages: StageFunctions | None = None, grid_dt: float | None = None,
                         first: int = 1) -> dict[str, float]:
    """Constraint violation of a reference recomputed from q with the CasADi kinematics.

    Args:
        problem: the scenario.
        q: (N+1, 7) joint angles [rad].
        times: (N+1,) grid times [s].
        stages: reuse these stage Functions.
        grid_dt: step of the velocity bound (None: skip the velocity check).
        first: first index where the equalities are imposed (1 for the trajectory
            reference, whose q_0 is fixed; 0 for the pointwise one).

    Returns:
        ``tip`` (max |tip - X_d|_inf), ``rcm`` (max |e_rcm|_inf) [m], ``position`` [rad],
        ``velocity`` [rad] (excess of |q_{k+1} - q_k| over qd_max dt_g), and ``max`` of all.
    """
    st = stages or StageFunctions(problem)
    n = len(times)
    Xd = problem.trajectory.sample(times)
    res = np.asarray(st.eq.map(n)(np.asarray(q).T, Xd.T))  # (5, n)
    res = res[:, first:]
    tip = float(np.max(np.abs(res[:3]))) if res.size else 0.0
    rcm = float(np.max(np.abs(res[3:]))) if res.size else 0.0
    pos = float(max(0.0, np.max(q - problem.q_max), np.max(problem.q_min - q)))
    vel = 0.0
    if grid_dt is not None and n > 1:
        vel = float(max(0.0, np.max(np.abs(np.diff(q, axis=0)) - problem.qd_max * grid_dt)))
    out = {"tip": tip, "rcm": rcm, "position": pos, "velocity": vel}
    out["max"] = max(out.values())
    return out


def _metrics(problem: Problem, stages: StageFunctions, q: np.ndarray, times: np.ndarray
             ) -> dict[str, np.ndarray]:
    from toolkit.model.metrics import state_metrics

    tip_des = problem.trajectory.sample(times)
    met = state_metrics(stages.kin, q, problem.r_rcm, tip_des)
    met["tip_des"] = tip_des
    return met


def _phi_sum(stages: StageFunctions, q: np.ndarray) -> float:
    return float(np.sum(np.asarray(stages.phi.map(q.shape[0])(q.T))))


# ---------------------------------------------------------------------------- trajectory NLP
class TrajectoryNLP:
    """The trajectory-level NLP of a problem on a grid, built once, solvable many times.

    Decision ``x = vec([q_1 .. q_N])`` (7N,), column-major (q_k contiguous). Constraints
    ``g = [vec(eq residuals) (5N,); vec(q_{k+1} - q_k, k = 1..N-1) (7(N-1),)]``; the step
    from the fixed q_0 is a bound on q_1. The objective is ``-sum phi(q_k) / (N scale)``
    with ``scale = |phi(q_0)|`` (or 1), so IPOPT's tolerances are per-stage relative.

    Args:
        problem: the scenario (q_0 = problem.q0).
        grid_dt: grid step [s] (None: the problem's dt).
        objective: ``mu`` or ``logmu``.
        ipopt_options: overrides of :data:`IPOPT_DEFAULTS` (IPOPT option names).
        stages: reuse these stage Functions.
        threads: evaluate the mapped stage Functions (and their derivatives) on this many
            threads (CasADi ``map(N, "thread", threads)``); 1 = serial.
        compile: compile IPOPT's derivative oracles (gradient, constraint Jacobian, exact
            Hessian of the Lagrangian) to C, cached on disk by :mod:`toolkit.core.cache`
            (``t_compile`` in the timings; ``compile_cached`` says whether they were loaded
            from the cache). False: the CasADi VM.

    Raises:
        NLPError: bad objective or grid, or CasADi/IPOPT could not build the solver.
    """

    def __init__(self, problem: Problem, grid_dt: float | None = DEFAULT_GRID_DT,
                 objective: str = "mu", ipopt_options: dict[str, Any] | None = None,
                 stages: StageFunctions | None = None, threads: int = 1, compile: bool = True):
        _check_objective(objective)
        if int(threads) < 1:
            raise NLPError(f"threads must be at least 1, got {threads}")
        map_args: tuple = ("thread", int(threads)) if int(threads) > 1 else ()
        t0 = time.perf_counter()
        self.problem = problem
        self.objective = objective
        self.times = reference_grid(problem, grid_dt)
        self.grid_dt = float(self.times[1] - self.times[0])
        self.stages = _stages_for(problem, objective, stages)
        st = self.stages
        N = len(self.times) - 1
        self.N = N
        q0 = np.asarray(problem.q0, dtype=float)
        phi0 = float(st.phi(q0))
        self.scale = abs(phi0) if np.isfinite(phi0) and abs(phi0) > 1e-6 else 1.0
        self.phi0 = phi0

        nq = self.nq = problem.robot.nq
        X = ca.MX.sym("x", nq, N)
        # The targets are a parameter of the NLP (not constants in it), so its compiled
        # derivative oracles serve every path with the same grid length and robot.
        Xd = ca.MX.sym("X_d", 3, N)
        self.p_targets = np.append(problem.trajectory.sample(self.times[1:]).T.ravel(order="F"),
                                   1.0 / (N * self.scale))  # [vec X_d (3, N); w]
        res = st.eq.map(N, *map_args)(X, Xd)  # (5, N)
        phi = st.phi.map(N, *map_args)(X)  # (1, N)
        w = ca.MX.sym("w")  # 1 / (N scale): a parameter too, for the same reason
        f = -ca.sum2(phi) * w
        g_parts = [ca.vec(res)]
        if N > 1:
            g_parts.append(ca.vec(X[:, 1:] - X[:, :-1]))
        g = ca.vertcat(*g_parts)
        dq = problem.qd_max * self.grid_dt
        lbx = np.tile(problem.q_min, N)
        ubx = np.tile(problem.q_max, N)
        lbx[:nq] = np.maximum(problem.q_min, q0 - dq)
        ubx[:nq] = np.minimum(problem.q_max, q0 + dq)
        if np.any(lbx[:nq] > ubx[:nq]):
            raise NLPError("q0 lies outside the position limits by more than one velocity step")
        self.lbx, self.ubx = lbx, ubx
        n_eq = 5 * N
        self.lbg = np.concatenate([np.zeros(n_eq), -np.tile(dq, N - 1)])
        self.ubg = np.concatenate([np.zeros(n_eq), np.tile(dq, N - 1)])
        self.ipopt_options = {**IPOPT_DEFAULTS, **(ipopt_options or {})}
        opts: dict[str, Any] = {"ipopt": self.ipopt_options, "print_time": False,
                                "error_on_fail": False}
        nlp = {"x": ca.vec(X), "f": f, "g": g, "p": ca.vertcat(ca.vec(Xd), w)}
        try:
            self.solver = ca.nlpsol("rcm_reference", "ipopt", nlp, opts)
        except RuntimeError as e:
            raise NLPError(f"cannot build the IPOPT solver: {str(e).splitlines()[0]}") from e
        # The derivative oracles (gradient, constraint Jacobian, exact Hessian of the
        # Lagrangian: CasADi's own AD Functions of this NLP) compiled to C and cached on disk
        # (toolkit.core.cache): IPOPT otherwise spends most of its time evaluating them in the
        # CasADi VM. Same Functions, same numbers; falls back to the VM without a compiler.
        self.compile = bool(compile) and compile_enabled()
        self.t_compile = 0.0
        self.compile_cached: bool | None = None
        if self.compile:
            t1 = time.perf_counter()
            oracles = {k: self.solver.get_function(f"nlp_{k}") for k in ("grad_f", "jac_g", "hess_l")}
            keys = {k: function_key(v, "-O1") for k, v in oracles.items()}
            self.compile_cached = all(is_cached(v, key=keys[k]) for k, v in oracles.items())
            fast = {k: compiled(v, key=keys[k]) for k, v in oracles.items()}
            if self.ipopt_options.get("hessian_approximation") != "exact":
                fast.pop("hess_l")
            self.solver = ca.nlpsol("rcm_reference", "ipopt", nlp, {
                **opts, "grad_f": fast["grad_f"], "jac_g": fast["jac_g"],
                **({"hess_lag": fast["hess_l"]} if "hess_l" in fast else {})})
            self.t_compile = time.perf_counter() - t1
        self.threads = int(threads)
        self.t_build = time.perf_counter() - t0

    def solve(self, warm_start: Any = None) -> ReferenceResult:
        """Solve from a warm start (None: :func:`ik_warm_start`; see :func:`load_warm_start`).

        Returns:
            The :class:`ReferenceResult` (IPOPT's last iterate when it did not converge).
        """
        problem, st, times = self.problem, self.stages, self.times
        w0 = time.perf_counter()
        if warm_start is None:
            guess = ik_warm_start(problem, times, st)
            source = "ik-projection"
        else:
            guess, source = load_warm_start(warm_start, times, self.nq)
        guess = np.clip(guess, problem.q_min, problem.q_max)
        t_warm = time.perf_counter() - w0
        x0 = guess[1:].ravel()  # row k = q_k; ravel of (N, 7) == vec of (7, N)
        w1, p1 = time.perf_counter(), time.process_time()
        sol = self.solver(x0=x0, p=self.p_targets, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg,
                          ubg=self.ubg)
        t_solve = time.perf_counter() - w1
        t_proc = time.process_time() - p1
        stats = self.solver.stats()
        x = np.asarray(sol["x"]).ravel()
        q = np.vstack([np.asarray(problem.q0, dtype=float), x.reshape(self.N, self.nq)])
        status = str(stats.get("return_status", "unknown"))
        if not np.all(np.isfinite(q)):
            status = f"{status} (non-finite iterate)"
            q = np.where(np.isfinite(q), q, guess)
        met = _metrics(problem, st, q, times)
        viol = constraint_violation(problem, q, times, st, self.grid_dt, first=1)
        timings = {
            "t_build": self.t_build, "t_compile": self.t_compile, "t_warm_start": t_warm,
            "t_solve": t_solve,
            "t_wall_total": self.t_build + t_warm + t_solve, "t_proc": t_proc,
            "t_eval_functions": float(sum(v for k, v in stats.items()
                                          if k.startswith("t_wall_nlp_"))),
        }
        return ReferenceResult(
            kind="trajectory", objective=self.objective, t=times, grid_dt=self.grid_dt, q=q,
            tip=met["tip"], tip_des=met["tip_des"], rcm_point=np.asarray(problem.r_rcm, float),
            manipulability=met["manipulability"], tracking_error=met["tracking_error"],
            rcm_error=met["rcm_error"], status=status, success=status in SUCCESS,
            iterations=int(stats.get("iter_count", -1)), timings=timings, violation=viol,
            objective_value=_phi_sum(st, q),
            info={"warm_start": source, "ipopt": _jsonable_opts(self.ipopt_options),
                  "compiled_oracles": self.compile, "compile_cached": self.compile_cached,
                  "n_variables": self.nq * self.N, "n_constraints": int(len(self.lbg)),
                  "objective_scale": self.scale, "threads": self.threads,
                  "q0_on_target": bool(_q0_residual(problem, st) <= 1e-9)},
        )


def _stages_for(problem: Problem, objective: str, stages: StageFunctions | None
                ) -> StageFunctions:
    if stages is not None and stages.objective == objective:
        return stages
    return StageFunctions(problem, objective, kin=stages.kin if stages is not None else None)


def _q0_residual(problem: Problem, st: StageFunctions) -> float:
    Xd0 = problem.trajectory.evaluate(0.0)[0]
    return float(np.max(np.abs(np.asarray(st.eq(problem.q0, Xd0)))))


def _jsonable_opts(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in d.items()}


def trajectory_reference(problem: Problem, grid_dt: float | None = DEFAULT_GRID_DT,
                         objective: str = "mu", warm_start: Any = None,
                         ipopt_options: dict[str, Any] | None = None,
                         threads: int = 1) -> ReferenceResult:
    """The trajectory-level reference (build + solve); see :class:`TrajectoryNLP`.

    Args:
        problem: the scenario; q_0 = problem.q0.
        grid_dt: grid step [s] (default 0.01 s; None: the problem's dt).
        objective: ``mu`` (default) or ``logmu``.
        warm_start: None (IK projection), a run/reference file path, a series mapping, a
            :class:`ReferenceResult` or an (N+1, 7) array.
        ipopt_options: IPOPT option overrides (e.g. ``{"max_iter": 50}``).
        threads: threads for the mapped stage evaluations (1 = serial).

    Returns:
        The :class:`ReferenceResult`; check ``success`` and ``status``.
    """
    return TrajectoryNLP(problem, grid_dt, objective, ipopt_options,
                         threads=threads).solve(warm_start)


# ---------------------------------------------------------------------------- pointwise NLP
class PointwiseNLP:
    """The single-time NLP ``max phi(q) s.t. tip(q) = X_d, RCM(q) = 0, q_min <= q <= q_max``.

    Built once with the target X_d (3,) as the IPOPT parameter.

    Args:
        problem: the scenario.
        objective: ``mu`` or ``logmu``.
        ipopt_options: overrides of the IPOPT options (default: IPOPT_DEFAULTS with
            ``max_iter`` 100).
        stages: reuse these stage Functions.
    """

    def __init__(self, problem: Problem, objective: str = "mu",
                 ipopt_options: dict[str, Any] | None = None,
                 stages: StageFunctions | None = None):
        _check_objective(objective)
        self.problem = problem
        self.objective = objective
        self.stages = _stages_for(problem, objective, stages)
        st = self.stages
        phi0 = float(st.phi(problem.q0))
        self.scale = abs(phi0) if np.isfinite(phi0) and abs(phi0) > 1e-6 else 1.0
        q = ca.SX.sym("q", problem.robot.nq)
        xd = ca.SX.sym("X_d", 3)
        nlp = {"x": q, "p": xd, "f": -st.phi(q) / self.scale, "g": st.eq(q, xd)}
        self.ipopt_options = {**IPOPT_DEFAULTS, "max_iter": 100, **(ipopt_options or {})}
        opts = {"ipopt": self.ipopt_options, "print_time": False, "error_on_fail": False}
        try:
            self.solver = ca.nlpsol("rcm_pointwise", "ipopt", nlp, opts)
        except RuntimeError as e:
            raise NLPError(f"cannot build the IPOPT solver: {str(e).splitlines()[0]}") from e

    def solve(self, X_d: np.ndarray, q_start: np.ndarray) -> tuple[np.ndarray, str, int, dict]:
        """One IPOPT solve from ``q_start``.

        Returns:
            q (7,), IPOPT return status, iterations, and ``{"lam_g": (5,), "lam_x": (7,)}``.
        """
        sol = self.solver(x0=np.clip(q_start, self.problem.q_min, self.problem.q_max),
                          p=np.asarray(X_d, dtype=float), lbx=self.problem.q_min,
                          ubx=self.problem.q_max, lbg=0.0, ubg=0.0)
        stats = self.solver.stats()
        duals = {"lam_g": np.asarray(sol["lam_g"]).ravel(),
                 "lam_x": np.asarray(sol["lam_x"]).ravel()}
        return (np.asarray(sol["x"]).ravel(), str(stats.get("return_status", "unknown")),
                int(stats.get("iter_count", -1)), duals)


def pointwise_reference(problem: Problem, grid_dt: float | None = DEFAULT_GRID_DT,
                        objective: str = "mu", starts: int = 8, seed: int = 0,
                        base: Any = None, sigma: float = 0.5, feas_tol: float = 1e-8,
                        ipopt_options: dict[str, Any] | None = None) -> ReferenceResult:
    """The pointwise reference: each grid time alone, multi-start, best feasible solution kept.

    Starts at tick k (``starts`` in total, at least 1): the base guess at t_k (a trajectory
    reference, a run, an array on the grid; default q0 at every tick), then the previous
    tick's best solution (continuation), then random perturbations ``base + N(0, sigma^2)``
    clipped to the position limits, from ``numpy.random.default_rng(seed)``. Every start is
    first projected onto the equality constraints (:func:`project_to_constraints`).

    A solution is feasible when its equality residual is at most ``feas_tol`` (inf-norm,
    [m]) and it lies inside the position limits. The best (largest phi) feasible solution
    that IPOPT reports as converged is kept, with its status; only if no start converged is
    the best feasible unconverged iterate kept (its status, e.g.
    ``Maximum_Iterations_Exceeded``, marks the tick as failed). Ticks where an unconverged
    feasible iterate was higher than the converged optimum are counted in
    ``info["unconverged_higher_ticks"]``. A tick with no feasible solution keeps the
    least-violating iterate with status ``infeasible:<IPOPT status>``.

    Args:
        problem: the scenario.
        grid_dt: grid step [s] (default 0.01 s; None: the problem's dt).
        objective: ``mu`` or ``logmu``.
        starts: starts per tick (>= 1).
        seed: RNG seed of the perturbations.
        base: base guess (see :func:`load_warm_start`); None: q0 repeated.
        sigma: standard deviation of the perturbations [rad].
        feas_tol: feasibility tolerance on the equality residual [m].
        ipopt_options: IPOPT option overrides.

    Returns:
        The :class:`ReferenceResult` (kind ``pointwise``) with per-tick status.

    Raises:
        NLPError: ``starts < 1`` or bad inputs.
    """
    if starts < 1:
        raise NLPError(f"starts must be at least 1, got {starts}")
    t0, p0 = time.perf_counter(), time.process_time()
    times = reference_grid(problem, grid_dt)
    gdt = float(times[1] - times[0])
    nlp = PointwiseNLP(problem, objective, ipopt_options)
    st = nlp.stages
    t_build = time.perf_counter() - t0
    if base is None:
        base_q = np.tile(np.asarray(problem.q0, dtype=float), (len(times), 1))
        source = "q0"
    else:
        base_q, source = load_warm_start(base, times, problem.robot.nq)
    rng = np.random.default_rng(seed)
    Xd = problem.trajectory.sample(times)
    n = len(times)
    q = np.empty((n, problem.robot.nq))
    tick_status = np.empty(n, dtype=object)
    n_feas = np.zeros(n, dtype=int)
    iters = 0
    prev: np.ndarray | None = None
    unconverged_higher = 0
    for k in range(n):
        cands = [base_q[k]]
        if prev is not None and starts > 1:
            cands.append(prev)
        while len(cands) < starts:
            pert = base_q[k] + rng.normal(0.0, sigma, problem.robot.nq)
            cands.append(np.clip(pert, problem.q_min, problem.q_max))
        best: tuple[float, np.ndarray, str] | None = None
        loose: tuple[float, np.ndarray, str] | None = None  # feasible, not converged
        least: tuple[float, np.ndarray, str] | None = None
        for qs in cands:
            # Gauss-Newton projection first: IPOPT then starts (nearly) feasible.
            qs = project_to_constraints(st, qs, Xd[k], problem.q_min, problem.q_max, 30)[0]
            try:
                qk, stat, it, _ = nlp.solve(Xd[k], qs)
            except RuntimeError as e:  # CasADi evaluation error: a failed start, not a crash
                qk, stat, it = np.asarray(qs, dtype=float), f"Error: {str(e).splitlines()[0]}", 0
            iters += max(it, 0)
            if not np.all(np.isfinite(qk)):
                continue
            r = float(np.max(np.abs(np.asarray(st.eq(qk, Xd[k])))))
            out = float(max(0.0, np.max(qk - problem.q_max), np.max(problem.q_min - qk)))
            v_k = max(r, out)
            val = float(st.phi(qk))
            if v_k <= feas_tol and np.isfinite(val):
                n_feas[k] += 1
                if stat in SUCCESS and (best is None or val > best[0]):
                    best = (val, qk, stat)
                if stat not in SUCCESS and (loose is None or val > loose[0]):
                    loose = (val, qk, stat)
            if least is None or v_k < least[0]:
                least = (v_k, qk, stat)
        if best is not None:
            q[k], tick_status[k] = best[1], best[2]
            if loose is not None and loose[0] > best[0]:
                unconverged_higher += 1
        elif loose is not None:
            q[k], tick_status[k] = loose[1], loose[2]
        elif least is not None:
            q[k], tick_status[k] = least[1], f"infeasible:{least[2]}"
        else:
            q[k], tick_status[k] = base_q[k], "failed:non-finite"
        prev = q[k].copy()
    t_total = time.perf_counter() - t0
    ok = np.array([s in SUCCESS for s in tick_status])
    status = "Solve_Succeeded" if ok.all() else f"failed at {int((~ok).sum())}/{n} ticks"
    met = _metrics(problem, st, q, times)
    viol = constraint_violation(problem, q, times, st, None, first=0)
    counts: dict[str, int] = {}
    for s in tick_status:
        counts[str(s)] = counts.get(str(s), 0) + 1
    return ReferenceResult(
        kind="pointwise", objective=objective, t=times, grid_dt=gdt, q=q, tip=met["tip"],
        tip_des=met["tip_des"], rcm_point=np.asarray(problem.r_rcm, float),
        manipulability=met["manipulability"], tracking_error=met["tracking_error"],
        rcm_error=met["rcm_error"], status=status, success=bool(ok.all()), iterations=iters,
        timings={"t_build": t_build, "t_solve": t_total - t_build, "t_wall_total": t_total,
                 "t_proc": time.process_time() - p0},
        violation=viol, objective_value=_phi_sum(st, q), tick_status=tick_status.astype(str),
        tick_feasible_starts=n_feas,
        info={"base": source, "starts": starts, "seed": seed, "sigma": sigma,
              "feas_tol": feas_tol, "status_counts": counts,
              "unconverged_higher_ticks": unconverged_higher,
              "ipopt": _jsonable_opts(nlp.ipopt_options)},
    )


# ---------------------------------------------------------------------------- optimality gap
def _series_of(x: Any) -> Mapping[str, np.ndarray]:
    if isinstance(x, (str, Path)):
        from toolkit.core.runfile import load_series

        return load_series(x)[0]
    if isinstance(x, ReferenceResult):
        return x.series()
    if hasattr(x, "series") and isinstance(x.series, Mapping):  # RunResult
        return x.series
    if isinstance(x, Mapping):
        return x
    raise NLPError(f"expected a series mapping, a result or a file path, got {type(x).__name__}")


def optimality_gap(run_series: Any, reference_series: Any) -> dict[str, Any]:
    """Per-tick optimality gap ``(mu* - mu) / mu*`` of a run against a reference.

    The run's manipulability is linearly interpolated at the reference's grid times (exact
    picking when the grid is a multiple of the run's dt); reference times outside the run's
    time span are left out.

    Args:
        run_series: a run (series mapping with ``t`` and ``manipulability``, a RunResult, or
            a file path).
        reference_series: a reference (same kinds, or a :class:`ReferenceResult`).

    Returns:
        ``t`` (M,), ``mu_ref`` (M,), ``mu_run`` (M,), ``gap`` (M,), and the summary ``mean``,
        ``p95``, ``max``, ``min`` (floats), ``points`` (M).

    Raises:
        NLPError: missing keys, no overlap in time, or a non-positive / non-finite mu*.
    """
    run = _series_of(run_series)
    ref = _series_of(reference_series)
    for name, s in (("run", run), ("reference", ref)):
        if "t" not in s or "manipulability" not in s:
            raise NLPError(f"{name} series needs 't' and 'manipulability'")
    t_run = np.asarray(run["t"], dtype=float)
    mu_run_all = np.asarray(run["manipulability"], dtype=float)
    t_ref = np.asarray(ref["t"], dtype=float)
    mu_ref_all = np.asarray(ref["manipulability"], dtype=float)
    eps = 1e-9 * max(1.0, float(np.max(np.abs(t_ref))))
    keep = (t_ref >= t_run[0] - eps) & (t_ref <= t_run[-1] + eps)
    if not keep.any():
        raise NLPError("the run and the reference do not overlap in time")
    t = t_ref[keep]
    mu_ref = mu_ref_all[keep]
    if not (np.all(np.isfinite(mu_ref)) and np.all(mu_ref > 0)):
        raise NLPError("reference manipulability must be positive and finite")
    mu_run = np.interp(t, t_run, mu_run_all)
    gap = (mu_ref - mu_run) / mu_ref
    return {
        "t": t, "mu_ref": mu_ref, "mu_run": mu_run, "gap": gap,
        "mean": float(np.mean(gap)), "p95": float(np.percentile(gap, 95)),
        "max": float(np.max(gap)), "min": float(np.min(gap)), "points": int(len(t)),
    }


# ---------------------------------------------------------------------------- reference files
#: A run's gap counts only when its tracking and RCM errors after 1 s stay within this
#: multiple of their discretisation floors (:func:`reference_floors`).
FEASIBLE_FLOOR_MULTIPLE = 3.0


def discretisation_floor(problem: Problem) -> float:
    """The closed loop's discretisation floor ``1/2 dt max|X_dd| / k1`` [m].

    A kinematic loop that holds q_dot over a tick of length dt (zero-order hold) while the
    target accelerates by X_dd lags the target by about ``1/2 dt |X_dd|`` per tick; the
    feedback (20) with gain k1 turns that into a steady error ``1/2 dt |X_dd| / k1``. It is
    the yardstick of :func:`gap_feasibility` for both equality tasks (Table I: k2 = k1).
    """
    acc = float(problem.trajectory.max_acceleration(problem.duration))
    return 0.5 * problem.dt * acc / float(problem.qp_params.k1)


@dataclass(frozen=True)
class ZohFloors:
    """The zero-order-hold floors of the two equality tasks [m] (:func:`zoh_floors`)."""

    tracking: float
    rcm: float


def zoh_floors(problem: Problem, t: np.ndarray, q: np.ndarray, qdot: np.ndarray,
               after: float = 1.0) -> ZohFloors:
    """The closed loop's discretisation floors of tracking and RCM along a motion [m].

    **Derivation.** A kinematic loop holds q_dot = u over a tick of length dt; the feedback
    (20) makes ``J u = dX_d/dt - k1 e``. Over the tick the tip moves with acceleration
    ``a_tip = d/dt (J u) = (dJ/dq u) u`` while the target accelerates by ``X_dd``, so
    ``e_{k+1} = (1 - k1 dt) e_k + 1/2 dt^2 (a_tip - X_dd) + O(dt^3)``: the steady error is
    ``1/2 dt |a_tip - X_dd| / k1``. The RCM error's target is 0 and its in-tick
    acceleration ``a_rcm = (dJ_rcm/dq u) u``, so its floor is ``1/2 dt |a_rcm| / k2``.
    ``a_tip - X_dd = -J q_ddot`` on a motion that follows the path: the floor comes from
    the joints' acceleration, not from the path's alone, and it can be several times
    :func:`discretisation_floor`'s ``1/2 dt |X_dd| / k1`` (an exact method's
    tracking error on ``circle`` is about 3.6 times the latter).
    Both accelerations are exact (forward-mode AD of the tangent-form tip and RCM error).

    Args:
        problem: the scenario (dt, k1, k2, path, trocar).
        t: (M,) times [s].
        q: (M, n) joint angles [rad].
        qdot: (M, n) joint velocities [rad/s] held at those states.
        after: only times >= ``after`` [s] count (the start transient is excluded), as for
            the errors the floors are compared with.

    Returns:
        the largest floor of each task over those times.

    Raises:
        NLPError: no time at or after ``after``.
    """
    from toolkit.core.cache import map_eval
    from toolkit.tickqp import param_vector, tick_symbols

    t = np.asarray(t, dtype=float).ravel()
    keep = t >= after - 1e-12
    if not keep.any():
        raise NLPError(f"no state at or after t = {after:g} s for the discretisation floors")
    S = tick_symbols(problem, RcmForm.TANGENT)
    u = S.qdot
    a_tip = ca.jtimes(ca.jtimes(S.tip, S.q, u), S.q, u)
    X_dd = ca.jacobian(S.Xd_dot, S.t)
    a_rcm = ca.jtimes(ca.jtimes(S.e_rcm, S.q, u), S.q, u)
    f = ca.Function("zoh_accelerations", [S.q, S.t, u, S.p],
                    [ca.norm_2(a_tip - X_dd), ca.norm_2(a_rcm)])
    M = int(keep.sum())
    pv = np.tile(param_vector(problem), (M, 1))
    a, b = map_eval(f, [np.asarray(q, dtype=float)[keep].T, t[keep][None, :],
                        np.asarray(qdot, dtype=float)[keep].T, pv.T])
    w = problem.qp_params
    half = 0.5 * float(problem.dt)
    return ZohFloors(tracking=half * float(np.max(a)) / float(w.k1),
                     rcm=half * float(np.max(b)) / float(w.k2 if w.k2 is not None else w.k1))


def reference_floors(problem: Problem, ref: Mapping[str, Any], after: float = 1.0) -> ZohFloors:
    """:func:`zoh_floors` along the trajectory optimum: the same yardstick for every method.

    The reference's q is piecewise linear on its grid (its velocity bound is written on
    ``(q_{k+1} - q_k) / dt_g``): each interval's velocity is held at the interval's midpoint
    state. A method's own motion gives a floor within a few tens of per cent of this one
    (it follows the same path); a yardstick computed from a method's own motion would
    grow with a diverging run and excuse it.
    """
    t = np.asarray(ref["t"], dtype=float)
    q = np.asarray(ref["q"], dtype=float)
    if len(t) < 2:
        raise NLPError("the reference needs at least two grid points for the floors")
    u = np.diff(q, axis=0) / np.diff(t)[:, None]
    return zoh_floors(problem, 0.5 * (t[1:] + t[:-1]), 0.5 * (q[1:] + q[:-1]), u, after)


def gap_feasibility(tracking_after_1s: float | None, rcm_after_1s: float | None,
                    floor: float | ZohFloors,
                    multiple: float = FEASIBLE_FLOOR_MULTIPLE) -> dict[str, Any]:
    """The strict rule under which a run's optimality gap counts.

    A run counts (``feasible``) only if its tracking and RCM errors after 1 s are both at
    most ``multiple`` times their floor (default 3): a run that leaves the equality tasks
    can beat mu* by leaving them, so its gap means nothing. ``floor`` is a
    :class:`ZohFloors` (one floor per task, :func:`reference_floors`) or one number for
    both tasks (:func:`discretisation_floor`). ``violation_floors`` is the larger of
    ``error / floor`` over the two tasks (how many floors the worse error is), reported
    beside every gap; None errors (no data after 1 s) are not feasible.
    """
    ft, fr = (floor.tracking, floor.rcm) if isinstance(floor, ZohFloors) else (floor, floor)
    bound = {"feasible_bound_tracking_m": multiple * ft, "feasible_bound_rcm_m": multiple * fr}
    if tracking_after_1s is None or rcm_after_1s is None or not (ft > 0 and fr > 0):
        return {"feasible": False, "violation_floors": None, **bound}
    worst = max(float(tracking_after_1s) / ft, float(rcm_after_1s) / fr)
    return {"feasible": bool(worst <= multiple), "violation_floors": worst, **bound}


def _meta(problem: Problem, res: ReferenceResult, extra: dict[str, Any]) -> dict[str, Any]:
    from toolkit.core.provenance import machine, versions

    return {
        "kind": "reference",
        "reference": res.kind,
        "problem": problem.meta(),
        "robot": problem.robot.record(),
        "tool_length": problem.robot.tool_length,
        "rcm_form": "tangent",
        "objective": res.objective,
        "grid": {"dt": res.grid_dt, "points": int(len(res.t)), "duration": float(res.t[-1])},
        "ipopt_status": res.status,
        "success": res.success,
        "iterations": res.iterations,
        "timings": res.timings,
        "constraint_violation": res.violation,
        "objective_value": res.objective_value,
        "info": res.info,
        "versions": {**versions(), "ipopt": f"bundled with casadi {ca.__version__}",
                     "linear_solver": "mumps"},
        "machine": machine(),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **extra,
    }


def save_reference(path: str | Path, problem: Problem, res: ReferenceResult,
                   extra_meta: dict[str, Any] | None = None) -> None:
    """Write a reference as a run-like time series (:func:`toolkit.core.runfile.save_series`)."""
    from toolkit.core.runfile import save_series

    save_series(path, res.series(), _meta(problem, res, extra_meta or {}), res.summary())
