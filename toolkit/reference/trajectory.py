"""The trajectory-level reference: the offline NLP over the whole path (DESIGN §2.7).

On a time grid ``t_k = k dt_g``, ``k = 0..N`` (default ``dt_g = 0.01 s``, i.e. 100 Hz;
``dt_g = problem.dt`` gives the problem's own tick times), with ``q_0 = problem.q0`` fixed
(the online runs' start)::

    max_{q_1..q_N}  sum_{k=0..N} phi(q_k),    phi = mu (default) or log mu
    s.t.  f1(q_k) = X_d(t_k),  E_rcm^tangent(q_k) = 0        k = 1..N
          q_min <= q_k <= q_max                              k = 1..N
          |q_{k+1} - q_k| <= qd_max dt_g  (per joint)        k = 0..N-1

written with the stages, scaling and velocity coupling of
:mod:`toolkit.reference.transcription`. Objective ``mu`` maximises the mean manipulability
(what the accuracy studies compare); ``logmu`` maximises the geometric mean, which pushes
harder away from near-singular ticks. At k = 0 the start is fixed; if q0 is off target (a
perturbed start) the equality constraints at k = 0 are simply not imposed (q_0 is no
decision variable), and the first state that must be on target is q_1 -- if it cannot be
reached within one grid step the NLP is infeasible and IPOPT says so.

The NLP is built with MX decision variables calling the per-stage SX Functions mapped over
the horizon, so CasADi's AD gives the exact gradient, Jacobian and Lagrangian Hessian with
their block sparsity; IPOPT uses its exact Hessian and MUMPS. The default warm start is
:func:`toolkit.reference.warmstart.ik_warm_start`; a run file or a previous solution can be
given instead.
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from toolkit.core.exceptions import NLPError
from toolkit.problem import Problem
from toolkit.reference.result import (
    ReferenceResult,
    constraint_violation,
    phi_sum,
    reference_metrics,
)
from toolkit.reference.transcription import (
    DEFAULT_GRID_DT,
    IPOPT_DEFAULTS,
    N_EQ,
    SUCCESS,
    StageFunctions,
    check_objective,
    compiled_nlpsol,
    jsonable_options,
    objective_scale,
    reference_grid,
    stages_for,
)
from toolkit.reference.warmstart import ik_warm_start, load_warm_start


class TrajectoryNLP:
    """The trajectory-level NLP of a problem on a grid, built once, solvable many times.

    Decision ``x = vec([q_1 .. q_N])`` (7N,), column-major (q_k contiguous). Constraints
    ``g = [vec(eq residuals) (5N,); vec(q_{k+1} - q_k, k = 1..N-1) (7(N-1),)]``; the step
    from the fixed q_0 is a bound on q_1. The objective is ``-sum phi(q_k) / (N scale)``
    with ``scale = |phi(q_0)|`` (or 1), so IPOPT's tolerances are per-stage relative.

    Args:
        problem: the scenario (q_0 = problem.q0).
        grid_dt: grid step [s] (None: the problem's dt).
        objective: ``mu``, ``logmu``, ``mu_rcm`` or ``logmu_rcm`` (``OBJECTIVES``).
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
        check_objective(objective)
        if int(threads) < 1:
            raise NLPError(f"threads must be at least 1, got {threads}")
        map_args: tuple = ("thread", int(threads)) if int(threads) > 1 else ()
        t0 = time.perf_counter()
        self.problem = problem
        self.objective = objective
        self.times = reference_grid(problem, grid_dt)
        self.grid_dt = float(self.times[1] - self.times[0])
        self.stages = stages_for(problem, objective, stages)
        st = self.stages
        N = len(self.times) - 1
        self.N = N
        q0 = np.asarray(problem.q0, dtype=float)
        self.scale, self.phi0 = objective_scale(st, q0)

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
        n_eq = N_EQ * N
        self.lbg = np.concatenate([np.zeros(n_eq), -np.tile(dq, N - 1)])
        self.ubg = np.concatenate([np.zeros(n_eq), np.tile(dq, N - 1)])
        self.ipopt_options = {**IPOPT_DEFAULTS, **(ipopt_options or {})}
        opts: dict[str, Any] = {"ipopt": self.ipopt_options, "print_time": False,
                                "error_on_fail": False}
        nlp = {"x": ca.vec(X), "f": f, "g": g, "p": ca.vertcat(ca.vec(Xd), w)}
        # The derivative oracles (gradient, constraint Jacobian, exact Hessian of the
        # Lagrangian) compiled to C and cached on disk: IPOPT otherwise spends most of its
        # time evaluating them in the CasADi VM. Same Functions, same numbers.
        t1 = time.perf_counter()
        self.solver, self.compile_cached = compiled_nlpsol(
            "rcm_reference", "ipopt", nlp, opts, bool(compile),
            oracles=("nlp_grad_f", "nlp_jac_g", "nlp_hess_l"))
        self.compile = self.compile_cached is not None
        self.t_compile = time.perf_counter() - t1 if self.compile else 0.0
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
        met = reference_metrics(problem, st, q, times)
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
            objective_value=phi_sum(st, q),
            info={"warm_start": source, "ipopt": jsonable_options(self.ipopt_options),
                  "compiled_oracles": self.compile, "compile_cached": self.compile_cached,
                  "n_variables": self.nq * self.N, "n_constraints": int(len(self.lbg)),
                  "objective_scale": self.scale, "threads": self.threads,
                  "q0_on_target": bool(_q0_residual(problem, st) <= 1e-9)},
        )



def _q0_residual(problem: Problem, st: StageFunctions) -> float:
    Xd0 = problem.trajectory.evaluate(0.0)[0]
    return float(np.max(np.abs(np.asarray(st.eq(problem.q0, Xd0)))))




def trajectory_reference(problem: Problem, grid_dt: float | None = DEFAULT_GRID_DT,
                         objective: str = "mu", warm_start: Any = None,
                         ipopt_options: dict[str, Any] | None = None,
                         threads: int = 1) -> ReferenceResult:
    """The trajectory-level reference (build + solve); see :class:`TrajectoryNLP`.

    Args:
        problem: the scenario; q_0 = problem.q0.
        grid_dt: grid step [s] (default 0.01 s; None: the problem's dt).
        objective: ``mu`` (default), ``logmu``, ``mu_rcm`` or ``logmu_rcm``.
        warm_start: None (IK projection), a run/reference file path, a series mapping, a
            :class:`ReferenceResult` or an (N+1, 7) array.
        ipopt_options: IPOPT option overrides (e.g. ``{"max_iter": 50}``).
        threads: threads for the mapped stage evaluations (1 = serial).

    Returns:
        The :class:`ReferenceResult`; check ``success`` and ``status``.
    """
    return TrajectoryNLP(problem, grid_dt, objective, ipopt_options,
                         threads=threads).solve(warm_start)

