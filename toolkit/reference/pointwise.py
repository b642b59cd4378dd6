"""The pointwise reference: each grid time alone, multi-start IPOPT.

``max phi(q)`` under the stage equalities and the position limits of
:mod:`toolkit.reference.transcription` (no velocity coupling), multi-start (the base guess
-- trajectory solution, run or q0 --, the previous tick's best, and random perturbations
within the limits from a seeded RNG), keeping the best feasible IPOPT solution. Its mu(t)
bounds from above, tick by tick, what any method can reach without the velocity coupling --
as far as a local solver with multi-start finds the global maximum (it is a heuristic upper
bound).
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
    SUCCESS,
    StageFunctions,
    check_objective,
    jsonable_options,
    nlpsol,
    objective_scale,
    project_to_constraints,
    reference_grid,
    stages_for,
)
from toolkit.reference.warmstart import load_warm_start


class PointwiseNLP:
    """The single-time NLP ``max phi(q) s.t. tip(q) = X_d, RCM(q) = 0, q_min <= q <= q_max``.

    Built once with the target X_d (3,) as the IPOPT parameter.

    Args:
        problem: the scenario.
        objective: ``mu``, ``logmu``, ``mu_rcm`` or ``logmu_rcm`` (``OBJECTIVES``).
        ipopt_options: overrides of the IPOPT options (default: IPOPT_DEFAULTS with
            ``max_iter`` 100).
        stages: reuse these stage Functions.
    """

    def __init__(self, problem: Problem, objective: str = "mu",
                 ipopt_options: dict[str, Any] | None = None,
                 stages: StageFunctions | None = None):
        check_objective(objective)
        self.problem = problem
        self.objective = objective
        self.stages = stages_for(problem, objective, stages)
        st = self.stages
        self.scale = objective_scale(st, problem.q0)[0]
        q = ca.SX.sym("q", problem.robot.nq)
        xd = ca.SX.sym("X_d", 3)
        nlp = {"x": q, "p": xd, "f": -st.phi(q) / self.scale, "g": st.eq(q, xd)}
        self.ipopt_options = {**IPOPT_DEFAULTS, "max_iter": 100, **(ipopt_options or {})}
        opts = {"ipopt": self.ipopt_options, "print_time": False, "error_on_fail": False}
        self.solver = nlpsol("rcm_pointwise", "ipopt", nlp, opts)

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
        objective: ``mu``, ``logmu``, ``mu_rcm`` or ``logmu_rcm`` (``OBJECTIVES``).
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
    met = reference_metrics(problem, st, q, times)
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
        violation=viol, objective_value=phi_sum(st, q), tick_status=tick_status.astype(str),
        tick_feasible_starts=n_feas,
        info={"base": source, "starts": starts, "seed": seed, "sigma": sigma,
              "feas_tol": feas_tol, "status_counts": counts,
              "unconverged_higher_ticks": unconverged_higher,
              "ipopt": jsonable_options(nlp.ipopt_options)},
    )

