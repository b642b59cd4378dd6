"""The NMPC methods: converged (``mpc``) and real-time iteration (``mpc-rti``).

See :mod:`toolkit.methods.mpc` for the formulation, the solve modes, the warm start and the
statuses.
"""

from __future__ import annotations

import math
import time
from typing import Any

import casadi as ca
import numpy as np

from toolkit.core.exceptions import OptionError
from toolkit.methods.base import Method, Status, TickSolution, check_options
from toolkit.methods.mpc.horizon import HorizonNLP, Plan
from toolkit.methods.mpc.solver import BufferedSolver, map_status
from toolkit.problem import Problem
from toolkit.reference.transcription import IPOPT_DEFAULTS, compiled_nlpsol, objective_for_t3

#: Stage length of the default horizon grid, as a multiple of the problem's tick dt.
STAGE_FACTOR = 10

_DEFAULTS: dict[str, Any] = {
    "N": 10,  # stages
    "stage_dt": None,  # [s]; None: STAGE_FACTOR * problem.dt
    "replan": 1,  # solve every `replan` ticks, follow the plan in between
    "objective": None,  # mu, logmu, mu_rcm, logmu_rcm; None: the problem's T3 (mu or mu_rcm)
    "solver": None,  # mpc: "fatrop" | "ipopt" (None: fatrop if available); mpc-rti: QP solver
    "solver_options": None,  # dict passed to the solver (its own option names)
    "tol": None,  # mpc: solver tolerance (1e-8); mpc-rti: sqpmethod tol_pr/tol_du (1e-6)
    "qd_reg": None,  # velocity regularisation weights (n,) or a float; None: 1e-3 on the last joint
    "gains": None,  # task contraction gains (k1, k2) [1/s] or one number; None: the tick's k1, k2
    "slack": None,  # L1 penalty weight on the task rows' slack; 0: hard; None: the mode's default
    "compile": True,  # compile the solvers' oracles to C, cached on disk (needs a C compiler)
}

#: The converged NMPC's default weight of the exact L1 penalty on its task slack (scaled
#: objective per metre of violation, per stage, times N): far above the task multipliers of
#: the paper path's plans (N |lambda| 1 to 2), so where the tasks can hold the plan is the hard one.
SLACK_PENALTY = 1e3


#: Solve outcomes whose iterate is commanded (RTI: ``inaccurate`` is one SQP step).
SOLVED = frozenset({Status.OPTIMAL, Status.INACCURATE})
#: [m, rad] A plan is feasible when its constraints (tasks, dynamics) hold to this.
PLAN_PRIMAL_TOL = 1e-6
#: Multipliers above this (inf-norm) are a QP step that had no solution. The NLP's objective
#: is scaled to O(1) (``1 / (N |phi(q0)|)``), so the multipliers of a solved step are O(1);
#: HPIPM does not report an infeasible QP as such (status "min step", so ``sqpmethod``'s
#: elastic mode never starts) and returns its interior-point iterate, whose multipliers
#: diverge (1e11 to 1e17 on ``infeasible_limits``).
DIVERGED_MULTIPLIER = 1e6
#: Iterations of the eigenvalue decomposition that convexifies each Hessian block of an RTI
#: step (``sqpmethod``'s ``max_iter_eig``; CasADi's default 50). A decomposition that runs out
#: of iterations aborts the step before its QP (no step is taken, the tick is ``failed``);
#: CasADi's default does on a few ticks of the shipped paths (``butterfly``).
RTI_MAX_ITER_EIG = 1000


def usable(plan: Plan, rti: bool) -> bool:
    """Whether a solve's plan is followed.

    The solver solved (optimal or inaccurate), finitely. RTI: its constraints need not hold
    yet (one SQP step; the next ones continue from it; where they cannot hold, the elastic
    QP's least-violation step, whose violation the tick reports). Converged mode: they must
    hold to :data:`PLAN_PRIMAL_TOL` (a solver stopped at its iteration limit far from
    feasibility has failed). Anything else is a failed solve: the tick commands the last
    feasible plan's tail.
    """
    ok = plan.status in SOLVED and math.isfinite(plan.primal)
    return ok and (rti or plan.primal <= PLAN_PRIMAL_TOL)


def feasible(plan: Plan) -> bool:
    """Whether a usable plan meets its constraints to :data:`PLAN_PRIMAL_TOL` (a fallback's source)."""
    return plan.status in SOLVED and math.isfinite(plan.primal) and plan.primal <= PLAN_PRIMAL_TOL


class Mpc(Method):
    """Converged receding-horizon NMPC (see the module docstring).

    Options: ``N`` stages (10); ``stage_dt`` [s] (None: 10 dt); ``replan`` ticks between
    solves (1); ``objective`` ``mu``/``logmu``/``mu_rcm``/``logmu_rcm`` (None: the
    problem's T3 objective, ``[params.qp] t3``); ``solver`` ``fatrop``/``ipopt`` (None:
    IPOPT with the task slack, else fatrop if available); ``solver_options`` (the solver's
    own options); ``tol`` (1e-8); ``qd_reg`` (None: 1e-3 on the last joint); ``slack``, the
    weight of the exact L1 penalty on the task rows' slack (None: :data:`SLACK_PENALTY`;
    0: hard task contractions); ``compile`` (True: the solvers' oracles and the residual
    Function compiled to C, cached on disk).
    Extras: ``replanned``, ``iterations``, ``return_status`` (the solver's own, as a string),
    ``unified_status`` (CasADi's), ``solver``, ``t_solve``,
    ``clipped`` (how far qd_0 was clipped into Omega, inf-norm); with slack,
    ``task_violation`` and ``plan_violation`` (the task contraction's residual at stage 1
    and over the plan [m]) and, on a tick whose stage-1 slack is used, ``fallback =
    "slack"`` (the tick is ``infeasible``); RTI, on a tick whose
    step's QP had no solution (multipliers above :data:`DIVERGED_MULTIPLIER`):
    ``qp_infeasible`` and ``multiplier_max``.

    The solvers are built (oracles compiled or loaded from the disk cache) by
    :meth:`prepare`, or at the first :meth:`reset` / tick without it; ``t_build`` and the
    bench's ``setup_s`` include it.
    """

    dry_tick = True  # prepare() runs one tick before t = 0 (compiled code built or loaded)

    name = "mpc"
    has_kkt = True
    rti = False
    _qpbuf: Any = None  # the tick QP's data (the relaxation of a step without a QP solution)
    _last_x: np.ndarray | None = None

    def __init__(self, problem: Problem, **options: Any):
        opts = check_options(self.name, options, _DEFAULTS)
        super().__init__(problem, **options)
        self.opts = opts
        h = float(opts["stage_dt"]) if opts["stage_dt"] is not None else STAGE_FACTOR * problem.dt
        if int(opts["replan"]) != opts["replan"] or int(opts["replan"]) < 1:
            raise OptionError(f"replan must be a positive integer, got {opts['replan']!r}")
        self.replan = int(opts["replan"])
        if opts["solver_options"] is not None and not isinstance(opts["solver_options"], dict):
            raise OptionError("solver_options must be a dict")
        t0 = time.perf_counter()
        objective = opts["objective"] if opts["objective"] is not None else objective_for_t3(problem)
        slack = opts["slack"]
        if slack is None:
            slack = 0.0 if self.rti else SLACK_PENALTY
        self.nlp = HorizonNLP(problem, opts["N"], h, objective, bool(opts["compile"]),
                              opts["qd_reg"], opts["gains"], first_stage=self.replan * problem.dt,
                              slack=slack)
        self.solver_name = self._check_solver()
        self.t_build = time.perf_counter() - t0
        self.compile_cached: bool | None = None
        self.tol: float | None = None  # the solver's tolerance, set when it is built
        self.solver: BufferedSolver | None = None
        self.plan: Plan | None = None  # the warm start of the next solve
        self._feasible: Plan | None = None  # the last feasible plan (the fallback's tail)
        self._k_plan = -1

    # -- solver construction
    def _check_solver(self) -> str:
        """The solver's name; raises OptionError if this CasADi build lacks it."""
        # fatrop does not converge with the L1 slack (its iteration limit on the paper path)
        default = "fatrop" if ca.has_nlpsol("fatrop") and not self.nlp.slack else "ipopt"
        name = self.opts["solver"] or default
        if name not in ("fatrop", "ipopt"):
            raise OptionError(f"solver of method '{self.name}' must be 'fatrop' or 'ipopt', got {name!r}")
        if name == "fatrop" and not ca.has_nlpsol("fatrop"):
            raise OptionError("this CasADi build has no fatrop; use solver='ipopt'")
        if name == "fatrop" and self.nlp.slack:
            raise OptionError("fatrop does not converge with the task slack (it stalls at its "
                              "iteration limit); use solver='ipopt', or slack=0 for hard tasks")
        return name

    def _build_solver(self) -> tuple[ca.Function, bool | None]:
        o, name = self.opts, self.solver_name
        tol = self.tol = 1e-8 if o["tol"] is None else float(o["tol"])
        user = dict(o["solver_options"] or {})
        base = {"print_time": False, "error_on_fail": False}
        if name == "ipopt":
            sopts = {**base, "ipopt": {**IPOPT_DEFAULTS, "tol": tol, **user}}
        else:
            sopts = {**base, "structure_detection": "auto", "equality": [True] * self.nlp.ng,
                     "fatrop": {"print_level": 0, "tol": tol, "max_iter": 500, **user}}
        return compiled_nlpsol(f"mpc_{name}", name, self.nlp.nlp, sopts, self.nlp.compiled,
                               error=OptionError)

    def build(self) -> None:
        """Build the solver (its oracles compiled or loaded from the disk cache) and buffers.

        Idempotent; :meth:`prepare` calls it, and so does the first reset or tick without it.

        Raises:
            OptionError: CasADi could not build the solver.
        """
        if self.solver is not None:
            return
        from toolkit.core.cache import FastFunction

        t0 = time.perf_counter()
        fn, self.compile_cached = self._build_solver()
        s = BufferedSolver(fn)
        nlp, nw = self.nlp, self.nlp.nw
        s.lbx[:], s.ubx[:] = nlp.lbx, nlp.ubx
        post = FastFunction(nlp.post_function, compile=nlp.compiled)
        for i, a in enumerate((s.x, s.p, s.lam[nw:], s.lam[:nw], s.lbx, s.ubx)):
            post.bind_input(i, a)
        self._post = post
        self._post_out = post.out
        self.solver = s
        self.t_build += time.perf_counter() - t0

    def _prepare(self) -> None:
        self.build()
        super()._prepare()

    # -- run
    def reset(self, q0: np.ndarray) -> None:
        """Forget the plan; the next tick solves from the pointwise-feasible guess."""
        self.build()
        self.plan = self._feasible = None
        self._last_x = None
        self._k_plan = -1

    def _warm(self, q: np.ndarray, t: float) -> None:
        """Fill the solver's input buffers at (q, t): the shifted plan, or the initial guess."""
        s = self.solver
        assert s is not None
        self.nlp.errors_into(q, t, s.p)
        if self.plan is None:
            s.x0[:] = self.nlp.initial_guess(q, t)
            s.lam0[:] = 0.0
            self.nlp.set_bounds(q, s.lbx, s.ubx)
        else:
            self.nlp.shift_into(self.plan, q, t, s.x0, s.lam0, s.lbx, s.ubx)

    def _solve(self, t: float) -> tuple[Plan, dict[str, Any], float]:
        """Solve at the filled input buffers; the plan, the stats and the solve time [s]."""
        s, nlp = self.solver, self.nlp
        assert s is not None
        t1 = time.perf_counter()
        try:
            stats = s.solve()
            status = map_status(stats)
            if status is Status.INACCURATE and int(stats.get("iter_count", -1)) == 0:
                # the solver stopped before its first step (an SQP step whose Hessian or QP
                # could not be formed): its point is the warm start, not a solve
                status = Status.FAILED
                stats = {**stats, "return_status": f"no step taken ({stats.get('return_status')}, "
                                                   f"{stats.get('unified_return_status')})"}
        except RuntimeError as e:  # the QP subproblem of an SQP step failed (error_on_fail)
            stats = {"return_status": f"QP failed: {str(e).splitlines()[0][:120]}"}
            status = Status.FAILED
            s.x[:] = np.nan
        t_solve = time.perf_counter() - t1
        valid = math.isfinite(float(np.sum(s.x)) + float(np.sum(s.lam)))
        if not valid:  # no point: the residuals below are the warm start's, not reported
            status = Status.FAILED if status is Status.FAILED else Status.NAN
            s.x[:] = s.x0
            s.lam[:] = 0.0
        lam_max = float(np.max(np.abs(s.lam))) if s.lam.size else 0.0
        diverged = self.rti and valid and lam_max > DIVERGED_MULTIPLIER
        if diverged and status is Status.OPTIMAL:
            status = Status.INACCURATE
        self._post.run()  # the command and the residuals, from the solver's output buffers
        if diverged:  # not multipliers of anything: neither reported nor a warm start
            s.lam[:] = 0.0
        w, lam = s.x.copy(), s.lam.copy()
        o = self._post_out
        sl1 = w[nlp.isl[0]] if nlp.isl.size else w[:0]
        relaxed = valid and sl1.size > 0 and float(np.max(sl1)) > PLAN_PRIMAL_TOL
        plan = Plan(t0=float(t), h=nlp.h, tau=nlp.tau, q=w[nlp.iq], qdot=w[nlp.iu], w=w,
                    lam_g=lam[nlp.nw:], lam_x=lam[:nlp.nw], status=status,
                    return_status=str(stats.get("return_status", "unknown")), lam=lam,
                    p=s.p.copy(), primal=float(o["primal"]) if valid else math.nan,
                    primal_plan=float(o["plan"]) if valid else math.nan,
                    diverged=diverged, violation=float(o["task1"]) if valid else math.nan,
                    violation_max=float(o["task"]) if valid else math.nan, relaxed=relaxed)
        stats = {**stats, "multiplier_max": lam_max}
        return plan, stats, t_solve

    def _tail(self, t: float, q: np.ndarray) -> tuple[np.ndarray, int, float]:
        """The current plan's velocity at time t (the stage containing it), clipped into Omega(q).

        Returns the command, the stage index and how far it was clipped (inf-norm).
        """
        assert self.plan is not None
        j = self.plan.stage_at(t)
        raw = self.plan.qdot[j]
        x = np.clip(raw, *self.nlp.box(q))
        return x, j, float(np.max(np.abs(x - raw)))

    def _step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        sol = self._plan_step(k, t, q)
        self._last_x = sol.x.copy()
        return sol

    def _relaxed(self, q: np.ndarray, t: float) -> tuple[np.ndarray, float] | None:
        """The tick QP's anchored relaxation at (q, t) and its task residual, or None.

        :func:`toolkit.tickqp.feasibility.proximal_relaxation` of the tick's equality tasks
        (the problem's gains) within Omega, anchored at the previous command: the QP
        families' command on an infeasible tick.
        """
        from toolkit.tickqp import ReducedQPEvaluator
        from toolkit.tickqp.feasibility import proximal_relaxation

        if self._qpbuf is None:
            self._qpbuf = ReducedQPEvaluator(self.problem, compile=bool(self.opts["compile"]))
        _, _, A, b, lb, ub = self._qpbuf.reduced_qp(q, t)
        if not all(np.all(np.isfinite(v)) for v in (A, b, lb, ub)):
            return None
        x = proximal_relaxation(A, b, lb, ub, self._last_x)
        return None if x is None else (x, float(np.max(np.abs(A @ x - b))))

    def _empty_box(self, q: np.ndarray, t: float, lb: np.ndarray, ub: np.ndarray,
                   build_time: float) -> TickSolution:
        """A tick whose box Omega(q) is empty: ``infeasible``, the tick QP's relaxation.

        No NLP is posed (its bounds on qd_0 would cross); the command is the anchored
        least-squares relaxation within the repaired box ``[min(lb, ub), max(lb, ub)]`` (the QP
        families' command on such a tick) with its task residual, and the plan stays the
        warm start of the next solve.
        """
        extras: dict[str, Any] = {"replanned": False, "reason": "empty joint-limit box (lb > ub)"}
        relaxed = self._relaxed(q, t)
        if relaxed is None:
            x, residuals = np.clip(np.zeros(self.nq), np.minimum(lb, ub), np.maximum(lb, ub)), {}
            extras["fallback"] = "hold"
        else:
            x, residuals = relaxed[0], {"primal_residual": relaxed[1]}
            extras["fallback"] = "relax"
        return TickSolution(x=x, status=Status.INFEASIBLE, build_time=build_time, extras=extras,
                            **residuals)

    def _plan_step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        q = np.asarray(q, dtype=float)
        if not np.all(np.isfinite(q)):
            return TickSolution(x=np.zeros(self.nq), status=Status.NAN, extras={"error": "non-finite q"})
        nlp = self.nlp
        t0 = time.perf_counter()
        due = self.plan is None or k - self._k_plan >= self.replan or k < self._k_plan
        if not due:
            assert self.plan is not None
            x, j, clipped = self._tail(t, q)
            return TickSolution(x=x, status=self.plan.tick_status,
                                build_time=time.perf_counter() - t0,
                                extras={"replanned": False, "stage": j,
                                        "return_status": self.plan.return_status,
                                        "clipped": clipped})
        self.build()
        lb, ub = nlp.box(q)
        if np.any(lb > ub):  # q beyond a position limit by more than qd_max / alpha
            return self._empty_box(q, t, lb, ub, time.perf_counter() - t0)
        self._warm(q, t)
        t1 = time.perf_counter()
        plan, stats, t_solve = self._solve(t)
        o = self._post_out
        extras: dict[str, Any] = {
            "replanned": True, "iterations": int(stats.get("iter_count", -1)),
            "return_status": plan.return_status,
            "unified_status": str(stats.get("unified_return_status", "")),
            "solver": self.solver_name, "t_solve": t_solve, "clipped": float(o["clipped"]),
            "plan_residual": plan.primal_plan}
        residuals = {"primal_residual": float(o["primal"]), "dual_residual": float(o["dual"]),
                     "duality_gap": float(o["compl"])}
        x = o["x"].copy()
        if plan.diverged:  # the step's QP had no solution: its iterate is not a command
            extras.update(qp_infeasible=True, multiplier_max=stats["multiplier_max"])
            relaxed = self._relaxed(q, t)
            if relaxed is None:  # no tick data: the iterate, and the NLP's violation
                residuals = {"primal_residual": float(o["primal"])}
            else:
                x, task = relaxed
                residuals = {"primal_residual": task}
                extras["fallback"] = "relax"
        if nlp.slack:
            extras.update(task_violation=plan.violation, plan_violation=plan.violation_max)
        if usable(plan, self.rti):
            self.plan, self._k_plan = plan, k
            if feasible(plan):
                self._feasible = plan
            if plan.relaxed:  # the least-violation plan: its stage-1 tasks do not hold
                residuals["primal_residual"] = max(residuals["primal_residual"], plan.violation)
                extras["fallback"] = "slack"
            return TickSolution(x=x, status=plan.tick_status, build_time=t1 - t0,
                                solve_time=time.perf_counter() - t1, extras=extras, **residuals)
        # A failed solve: the last feasible plan's shifted tail is commanded, the solver's word
        # is kept (never a success), and that plan is the warm start of the next solve.
        status = plan.status if plan.status not in SOLVED else (
            Status.NAN if not math.isfinite(plan.primal) else Status.FAILED)
        if not math.isfinite(plan.primal):
            residuals = {}
        self.plan = self._feasible
        if self.plan is None:
            x, extras["fallback"] = np.clip(np.zeros(self.nq), *nlp.box(q)), "hold"
        else:
            x, j, clipped = self._tail(t, q)
            extras.update({"fallback": "plan_tail", "stage": j, "clipped": clipped,
                           "plan_age_s": float(t - self.plan.t0)})
        return TickSolution(x=x, status=status, build_time=t1 - t0,
                            solve_time=time.perf_counter() - t1, extras=extras, **residuals)

    def solve_at(self, q: np.ndarray, t: float, iterations: int = 1) -> list[Plan]:
        """Solve ``iterations`` times at a fixed (q, t), each from the previous plan (tests, studies).

        Returns:
            The plans, in order (the first from the current plan if any, else the initial guess).
        """
        self.build()
        out = []
        for _ in range(iterations):
            self._warm(np.asarray(q, float), float(t))
            plan = self._solve(float(t))[0]
            if usable(plan, self.rti) or self.plan is None:
                self.plan = plan
                if feasible(plan):
                    self._feasible = plan
            out.append(plan)
        return out

    def floor_calls(self, q: np.ndarray, t: float) -> dict[str, Any]:
        """The bench floors of a typical solve tick at (q, t): the solver call and the post call.

        A plan is made at (q, t) (converged: one solve; RTI: iterated to convergence), then
        the inputs of the next tick are prepared (the plan shifted by one tick dt, q advanced
        by its command); the ``solver`` floor re-solves from that same warm start each call.
        """
        if self.solver is None:
            return {}
        q, t, dt = np.asarray(q, float), float(t), self.problem.dt
        plan = self.solve_at(q, t, iterations=10 if self.rti else 1)[-1]
        self._warm(q + dt * plan.qdot[0], t + dt)
        s, post, x0, lam0 = self.solver, self._post, self.solver.x0.copy(), self.solver.lam0.copy()

        def solver_call() -> None:  # always from the same warm start
            s.x0[:] = x0
            s.lam0[:] = lam0
            s.solve()

        return {"solver": solver_call, "residuals": post.run}

    def meta(self) -> dict[str, Any]:
        """Horizon, stage length, replanning, solver and build time."""
        m = super().meta()
        m.update({"mode": "rti" if self.rti else "converged", "N": self.nlp.N,
                  "stage_dt": self.nlp.h, "first_stage_dt": float(self.nlp.hs[0]),
                  "horizon_s": float(self.nlp.tau[-1]), "gains": list(self.nlp.gains),
                  "replan": self.replan, "objective": self.nlp.objective,
                  "qd_reg": self.nlp.qd_reg.tolist(), "slack": self.nlp.slack,
                  "solver": self.solver_name, "t_build": self.t_build,
                  "compiled": self.nlp.compiled, "compile_cached": self.compile_cached,
                  "rcm_form": "tangent", "enforces_limits": True, "tol": self.tol,
                  "plan_primal_tol": PLAN_PRIMAL_TOL})
        return m



class MpcRti(Mpc):
    """Real-time-iteration NMPC: one SQP iteration per solve tick (see the module docstring).

    Options as :class:`Mpc`, except ``solver``: the QP solver of ``sqpmethod`` (None: hpipm
    if available, else qrqp; also osqp, proxqp, qpoases), ``tol`` (1e-6): the
    ``tol_pr``/``tol_du`` an iterate must meet to be ``optimal``, and ``slack`` (None: 0,
    hard task contractions).
    """

    name = "mpc-rti"
    rti = True

    def _check_solver(self) -> str:
        qp = self.opts["solver"] or ("hpipm" if ca.has_conic("hpipm") else "qrqp")
        if not ca.has_conic(qp):
            raise OptionError(f"this CasADi build has no QP solver {qp!r}")
        self.qp_solver = qp
        return f"sqpmethod+{qp}"

    def _build_solver(self) -> tuple[ca.Function, bool | None]:
        o, qp = self.opts, self.qp_solver
        tol = self.tol = 1e-6 if o["tol"] is None else float(o["tol"])
        elastic = bool((o["solver_options"] or {}).get("elastic_mode", True))
        # elastic mode relaxes an infeasible QP (it needs error_on_fail off); without it, a QP
        # failure raises and is a failed solve
        qp_opts: dict[str, Any] = {"error_on_fail": not elastic}
        if qp == "qrqp":
            qp_opts.update({"print_iter": False, "print_header": False})
        elif qp == "osqp":
            qp_opts["osqp"] = {"verbose": False}
        elif qp == "hpipm":
            qp_opts["hpipm"] = {"warm_start": 0}
        sopts = {"print_time": False, "error_on_fail": False, "qpsol": qp, "qpsol_options": qp_opts,
                 "max_iter": 1, "max_iter_ls": 0, "hessian_approximation": "exact",
                 "elastic_mode": elastic,
                 "convexify_strategy": "eigen-clip", "max_iter_eig": RTI_MAX_ITER_EIG,
                 "tol_pr": tol, "tol_du": tol,
                 "print_header": False, "print_iteration": False, "print_status": False,
                 **(o["solver_options"] or {})}
        self._init_solver, init_cached = compiled_nlpsol(
            "mpc_rti_init", "ipopt", self.nlp.nlp,
            {"print_time": False, "error_on_fail": False, "ipopt": dict(IPOPT_DEFAULTS)},
            self.nlp.compiled, error=OptionError)
        fn, cached = compiled_nlpsol("mpc_rti", "sqpmethod", self.nlp.nlp, sopts,
                                     self.nlp.compiled, error=OptionError)
        return fn, (None if cached is None or init_cached is None else cached and init_cached)

    def reset(self, q0: np.ndarray) -> None:
        """Converge the first plan at t = 0 from q0 (IPOPT), before the run starts."""
        super().reset(q0)
        q0 = np.asarray(q0, dtype=float)
        lbx, ubx = self.nlp.bounds(q0)
        p = self.nlp.parameters(q0, 0.0)
        sol = self._init_solver(x0=self.nlp.initial_guess(q0, 0.0), p=p, lbx=lbx, ubx=ubx,
                                lbg=0.0, ubg=0.0)
        w = np.asarray(sol["x"]).ravel()
        if not np.all(np.isfinite(w)):
            return  # the first tick starts from the projection guess
        st = self._init_solver.stats()
        lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        lam = np.concatenate([lam_x, lam_g])
        nw = self.nlp.nw
        plan = Plan(t0=0.0, h=self.nlp.h, tau=self.nlp.tau, q=w[self.nlp.iq].copy(),
                    qdot=w[self.nlp.iu].copy(), w=w, lam_g=lam[nw:], lam_x=lam[:nw], status=map_status(st),
                    return_status=str(st.get("return_status", "unknown")), lam=lam, p=p,
                    primal=self.nlp.residuals(w, p, lam[nw:], lam[:nw], lbx, ubx)[0])
        plan.primal_plan = plan.primal  # an upper bound of its dynamics' and bounds' residual
        if usable(plan, rti=False):  # else the first tick starts from the projection guess
            self.plan = plan
            self._feasible = plan if feasible(plan) else None
            self._k_plan = -self.replan  # the first tick re-solves (one iteration) from it

