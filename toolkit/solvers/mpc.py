"""Receding-horizon NMPC: the offline trajectory NLP cut to N stages and re-solved online.

At a solve tick with measured configuration ``q`` at time ``t``, with stage length
``h = stage_dt`` (default ``10 dt``, i.e. 0.01 s at 1 kHz: the grid of the offline
reference, so N = infinity *is* the trajectory reference)::

    max_{q_1..q_N, qd_0..qd_{N-1}}  sum_{i=1..N} phi(q_i),     phi = mu or log mu
    s.t.  q_0 = q                                          (measured state, a bound)
          q_{i+1} = q_i + h qd_i                           i = 0..N-1
          f1(q_i) = X_d(t + i h),  E_rcm^tangent(q_i) = 0  i = 1..N
          q_min <= q_i <= q_max                            i = 1..N
          -qd_max <= qd_i <= qd_max                        i = 0..N-1
          max(-qd_max, alpha (q_min - q)) <= qd_0 <= min(qd_max, alpha (q_max - q))

plus ``sum_i sum_j r_j qd_{i,j}^2 / N`` in the scaled objective, ``r = qd_reg`` (default
1e-3 on the last joint only, 0 elsewhere): for a straight tool the last joint (the roll about
the shaft) moves neither the tip, nor the shaft line, nor mu, so without it q_n of the plan is
not unique (a flat direction of the NLP -- the offline reference has it too, and there the
solver picks any roll); the term picks the slowest roll, leaves mu untouched, and lets the
RTI's Newton steps converge (with 1e-6 on all joints, 25 iterations were not enough).

This is :class:`toolkit.nlp.TrajectoryNLP` with the horizon as the only difference: the
same stage Functions (:class:`toolkit.nlp.StageFunctions`: tip, tangent RCM error,
phi), the same exact equalities from the first free state on, the same position limits
and the same velocity bound ``|q_{i+1} - q_i| <= qd_max h``, the same objective scaling
``1 / (N |phi(q0)|)`` and IPOPT settings (:data:`toolkit.nlp.IPOPT_DEFAULTS`). The last
constraint puts the command qd_0 inside the tick box Omega of the other methods (DESIGN
§2.4). The command is ``qd_0``. Because the tip must be on X_d(t + h) after one stage, the
plan acts as a dead-beat feedback with gain 1/h on the tracking and RCM errors.

**Variables** ``w = [q_0, qd_0, q_1, qd_1, ..., qd_{N-1}, q_N]`` (n + 2 n N) and constraints
``g = [dyn_0, dyn_1, eq_1, ..., dyn_{N-1}, eq_{N-1}, eq_N]`` are ordered stage by stage, so
fatrop and HPIPM detect the optimal-control structure automatically. The only NLP
parameter is the current time t; the measured q enters as the bounds of q_0. The NLP is an
MX graph calling one per-stage SX Function ``(q, t) -> (residual (5,), phi)`` mapped over
the horizon; that Function (and, through CasADi's derivative cache, its derivatives) is
JIT-compiled once per process and problem and shared by every horizon and both modes, so
the set-up cost is paid in ``__init__``, never in a tick.

**Two solve modes.**

* ``mpc``: converged, fatrop (default when this CasADi has it) or IPOPT, to tolerance
  (1e-8), warm-started from the shifted previous plan (primal and multipliers).
* ``mpc-rti``: real-time iteration: one full-step SQP iteration per solve tick
  (CasADi ``sqpmethod``, ``max_iter = 1``, no line search, exact Lagrangian Hessian
  convexified block-wise by eigenvalue clipping) with the structure-exploiting QP solver
  HPIPM (fallback qrqp), from the shifted previous plan. ``reset`` converges the first plan
  (IPOPT, before t = 0), as RTI schemes do.

**Warm start (shift).** The previous plan, made at t_p, is interpolated at
``t + i h`` (piecewise linear in the states, extrapolated past its end with its last
velocity, clipped to the limits), q_0 is replaced by the measured q and the controls are the
state differences; the multipliers are shifted the same way (clamped at the end).

**Replanning.** The NLP is solved every ``replan`` ticks (default 1: every tick). In
between, the command is the plan's velocity for the stage containing the elapsed time
(the slope of the piecewise-linear plan: in the kinematic regime the robot then follows
the plan exactly), clipped into the current tick box Omega; such a tick reports the
plan's status and no residuals (extras ``replanned = False``).

**Status and residuals.** The solver's unified status maps to the toolkit's: success ->
``optimal``, limited (max iterations, acceptable level) -> ``inaccurate``, infeasible ->
``infeasible``, anything else -> ``failed``. An RTI tick is ``optimal`` only when the
iterate after its one step already meets ``tol`` (``sqpmethod`` checks this), otherwise
``inaccurate``. The KKT residuals of the (scaled) NLP at the returned point are recomputed
with one mapped call of the compiled stage adjoint (:meth:`HorizonNLP.residuals`):
primal = max(|g|_inf, bound violation), dual = ``|grad f + J_g' lam_g + lam_x|_inf``
(stationarity), gap = complementarity ``max_i |lam_x,i| * slack_i`` (the constraints g are all equalities).

The offline helpers shared with :mod:`toolkit.nlp`: ``StageFunctions``, ``IPOPT_DEFAULTS``,
``project_to_constraints`` (the initial plan), and the objective scaling.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from toolkit.exceptions import OptionError
from toolkit.nlp import IPOPT_DEFAULTS, OBJECTIVES, StageFunctions, project_to_constraints
from toolkit.problem import Problem
from toolkit.solvers.base import Method, Status, TickSolution, check_options

_N_EQ = 5  # tip (3) + tangent RCM (2)

#: Stage length of the default horizon grid, as a multiple of the problem's tick dt.
STAGE_FACTOR = 10

_DEFAULTS: dict[str, Any] = {
    "N": 10,  # stages
    "stage_dt": None,  # [s]; None: STAGE_FACTOR * problem.dt
    "replan": 1,  # solve every `replan` ticks, follow the plan in between
    "objective": "mu",  # "mu" or "logmu", as the offline reference
    "solver": None,  # mpc: "fatrop" | "ipopt" (None: fatrop if available); mpc-rti: QP solver
    "solver_options": None,  # dict passed to the solver (its own option names)
    "tol": None,  # mpc: solver tolerance (1e-8); mpc-rti: sqpmethod tol_pr/tol_du (1e-6)
    "qd_reg": None,  # velocity regularisation weights (n,) or a float; None: 1e-3 on the last joint
    "compile": True,  # JIT-compile the stage Function and its derivatives (needs a C compiler)
}

_UNIFIED = {
    "SOLVER_RET_SUCCESS": Status.OPTIMAL,
    "SOLVER_RET_LIMITED": Status.INACCURATE,
    "SOLVER_RET_INFEASIBLE": Status.INFEASIBLE,
}
_INACCURATE_STATUSES = frozenset({"Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded",
                                  "Maximum_CpuTime_Exceeded", "Maximum_WallTime_Exceeded",
                                  "Search_Direction_Becomes_Too_Small"})
_INFEASIBLE_STATUSES = frozenset({"Infeasible_Problem_Detected"})


def map_status(stats: dict[str, Any]) -> Status:
    """The toolkit :class:`Status` of a CasADi nlpsol ``stats()`` dict.

    ``Solve_Succeeded`` / unified success -> OPTIMAL; max-iterations, acceptable level and
    other limits -> INACCURATE; infeasible -> INFEASIBLE; anything else -> FAILED.
    """
    rs = str(stats.get("return_status", ""))
    if rs in _INACCURATE_STATUSES:
        return Status.INACCURATE
    if rs in _INFEASIBLE_STATUSES:
        return Status.INFEASIBLE
    if rs == "Solve_Succeeded":
        return Status.OPTIMAL
    return _UNIFIED.get(str(stats.get("unified_return_status", "")), Status.FAILED)


# ---------------------------------------------------------------------------- stage Function
_STAGE_CACHE: dict[str, ca.Function] = {}


def stage_function(problem: Problem, objective: str = "mu",
                   compile: bool = True) -> tuple[ca.Function, bool]:
    """``(q (n,), t) -> (res (5,), phi)``: the offline stage residual and objective at time t.

    ``res = [f1(q) - X_d(t); E_rcm^tangent(q)]`` and ``phi`` are those of
    :class:`toolkit.nlp.StageFunctions` with the target ``X_d(t)`` of the problem's
    trajectory. Cached per process by the Function's content; with ``compile`` the Function
    is JIT-compiled (and so are the derivatives CasADi derives from it), when a C compiler
    exists and ``RCMKIT_COMPILE`` is not 0.

    Returns:
        The Function and whether it is compiled.
    """
    from toolkit.fastpath import compile_enabled, compiler

    st = StageFunctions(problem, objective)
    q = ca.SX.sym("q", problem.robot.nq)
    t = ca.SX.sym("t")
    res = st.eq(q, problem.trajectory.expr(t))
    f = ca.Function("mpc_stage", [q, t], [res, st.phi(q)], ["q", "t"], ["res", "phi"])
    do_compile = bool(compile) and compile_enabled()
    key = hashlib.sha256(f.serialize().encode()).hexdigest()[:24] + ("-jit" if do_compile else "")
    if key not in _STAGE_CACHE:
        if do_compile:
            opts = {"jit": True, "compiler": "shell",
                    "jit_options": {"flags": ["-O1"], "verbose": False, "compiler": compiler()}}
            f = ca.Function("mpc_stage", [q, t], [res, st.phi(q)], ["q", "t"], ["res", "phi"],
                            opts)
        _STAGE_CACHE[key] = f
    return _STAGE_CACHE[key], do_compile


# ---------------------------------------------------------------------------- the horizon NLP
@dataclass
class Plan:
    """A horizon plan made at time ``t0``.

    Attributes:
        t0: time of the measured state q[0] [s]; h: stage length [s].
        q: (N+1, n) planned states [rad]; qdot: (N, n) planned velocities [rad/s].
        w, lam_g, lam_x: the NLP's primal point and multipliers (for the warm start).
        status: the solve's :class:`Status`; return_status: the solver's own word.
    """

    t0: float
    h: float
    q: np.ndarray
    qdot: np.ndarray
    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    status: Status
    return_status: str


class HorizonNLP:
    """The N-stage NLP of the module docstring, built once; ``solve`` per tick.

    Args:
        problem: the scenario.
        N: number of stages (>= 1); h: stage length [s].
        objective: ``mu`` or ``logmu``.
        compile: JIT-compile the stage Function.

    Raises:
        OptionError: bad N, h or objective.
    """

    def __init__(self, problem: Problem, N: int, h: float, objective: str = "mu",
                 compile: bool = True, qd_reg: Any = None):
        if int(N) != N or int(N) < 1:
            raise OptionError(f"N must be a positive integer, got {N!r}")
        if not (isinstance(h, (int, float)) and math.isfinite(h) and h > 0):
            raise OptionError(f"stage_dt must be a positive number of seconds, got {h!r}")
        if objective not in OBJECTIVES:
            raise OptionError(f"objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
        nq = problem.robot.nq
        if qd_reg is None:  # the last joint (the tool's roll) only
            reg = np.zeros(nq)
            reg[-1] = 1e-3
        else:
            reg = qd_reg
        try:
            reg = np.broadcast_to(np.asarray(reg, dtype=float), (nq,)).copy()
        except (TypeError, ValueError) as e:
            raise OptionError(f"qd_reg must be a number or {nq} numbers, got {qd_reg!r}") from e
        if not (np.all(np.isfinite(reg)) and np.all(reg >= 0)):
            raise OptionError(f"qd_reg must be non-negative, got {qd_reg!r}")
        self.problem, self.N, self.h, self.objective = problem, int(N), float(h), objective
        self.qd_reg = reg
        N = self.N
        self.stage, self.compiled = stage_function(problem, objective, compile)
        phi0 = float(StageFunctions(problem, objective).phi(problem.q0))
        self.scale = abs(phi0) if np.isfinite(phi0) and abs(phi0) > 1e-6 else 1.0
        tp = ca.MX.sym("t")
        Qs = [ca.MX.sym(f"q{i}", nq) for i in range(N + 1)]
        Us = [ca.MX.sym(f"qd{i}", nq) for i in range(N)]
        Q = ca.horzcat(*Qs[1:])  # (n, N)
        times = tp + self.h * ca.DM(np.arange(1, N + 1)).T  # (1, N)
        res, phi = self.stage.map(N)(Q, times)  # (5, N), (1, N)
        w, g = [Qs[0]], []
        for i in range(N):
            w += [Us[i], Qs[i + 1]]
            g.append(Qs[i + 1] - Qs[i] - self.h * Us[i])
            if i > 0:
                g.append(res[:, i - 1])
        g.append(res[:, N - 1])
        self.w_sym = ca.vertcat(*w)
        self.p_sym = tp
        U = ca.horzcat(*Us)
        self.f_sym = (-ca.sum2(phi) / (N * self.scale)
                      + ca.sum2(ca.DM(reg).T @ (U * U)) / N)
        self.g_sym = ca.vertcat(*g)
        self.nlp = {"x": self.w_sym, "p": self.p_sym, "f": self.f_sym, "g": self.g_sym}
        n2 = 2 * nq
        self.nw, self.ng = nq + n2 * N, (nq + _N_EQ) * N
        # index maps
        self.iq = np.array([np.arange(n2 * i, n2 * i + nq) for i in range(N + 1)])  # (N+1, n)
        self.iu = np.array([np.arange(n2 * i + nq, n2 * i + n2) for i in range(N)])  # (N, n)
        idyn, ieq, pos = [], [], 0
        for i in range(N):
            idyn.append(np.arange(pos, pos + nq))
            pos += nq
            if i > 0:
                ieq.append(np.arange(pos, pos + _N_EQ))
                pos += _N_EQ
        ieq.append(np.arange(pos, pos + _N_EQ))
        self.idyn, self.ieq = np.array(idyn), np.array(ieq)  # (N, n), (N, 5)
        # KKT check: the stage values and the stage adjoint (the compiled derivative the
        # NLP uses), mapped; the linear dynamics terms are added in numpy.
        self._stage_map = self.stage.map(N)
        self._adj_map = self.stage.reverse(1).map(N)
        self._times_rel = self.h * np.arange(1, N + 1)
        self._wphi = np.full((1, N), -1.0 / (N * self.scale))
        # constant bounds; q_0 and qd_0 are set per tick
        pb = problem
        self.lbx = np.empty(self.nw)
        self.ubx = np.empty(self.nw)
        self.lbx[self.iq] = pb.q_min
        self.ubx[self.iq] = pb.q_max
        self.lbx[self.iu] = -pb.qd_max
        self.ubx[self.iu] = pb.qd_max

    def box(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The tick box Omega at q: ``max(-qd_max, alpha (q_min - q)) <= qd <= min(...)``."""
        pb = self.problem
        return (np.maximum(-pb.qd_max, pb.alpha * (pb.q_min - q)),
                np.minimum(pb.qd_max, pb.alpha * (pb.q_max - q)))

    def bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """lbx, ubx with q_0 = q and qd_0 in Omega(q)."""
        lbx, ubx = self.lbx.copy(), self.ubx.copy()
        lbx[self.iq[0]] = q
        ubx[self.iq[0]] = q
        lb, ub = self.box(q)
        lbx[self.iu[0]] = lb
        ubx[self.iu[0]] = ub
        return lbx, ubx

    def pack(self, Q: np.ndarray, U: np.ndarray) -> np.ndarray:
        """The NLP point from states (N+1, n) and controls (N, n)."""
        w = np.empty(self.nw)
        w[self.iq] = Q
        w[self.iu] = U
        return w

    def initial_guess(self, q: np.ndarray, t: float) -> np.ndarray:
        """A pointwise-feasible w: each q_i is the projection of q_{i-1} onto the tasks at t + i h."""
        pb = self.problem
        st = StageFunctions(pb, self.objective)
        Q = np.empty((self.N + 1, pb.robot.nq))
        Q[0] = q
        Xd = pb.trajectory.sample(t + self.h * np.arange(self.N + 1))
        for i in range(1, self.N + 1):
            Q[i] = project_to_constraints(st, Q[i - 1], Xd[i], pb.q_min, pb.q_max, 20)[0]
        return self.pack(Q, self.controls(Q))

    def controls(self, Q: np.ndarray) -> np.ndarray:
        """State differences / h, clipped to the velocity bounds, (N, n)."""
        qd = self.problem.qd_max
        return np.clip(np.diff(Q, axis=0) / self.h, -qd, qd)

    def shifted(self, plan: Plan, q: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Warm start (w, lam_g, lam_x) from ``plan`` shifted to time t with q_0 = q."""
        pb, N = self.problem, self.N
        s = (t - plan.t0) / self.h
        x = np.arange(N + 1) + s
        i0 = np.clip(np.floor(x).astype(int), 0, N - 1)
        fr = (x - i0)[:, None]
        Qp = plan.q
        Q = Qp[i0] * (1 - fr) + Qp[i0 + 1] * fr  # linear; past the end: last velocity
        Q = np.clip(Q, pb.q_min, pb.q_max)
        Q[0] = q
        U = self.controls(Q)
        lb, ub = self.box(q)
        U[0] = np.clip(U[0], lb, ub)
        w = self.pack(Q, U)
        lam_x = np.zeros(self.nw)
        lam_x[self.iq] = _shift_rows(plan.lam_x[self.iq], s)
        lam_x[self.iu] = _shift_rows(plan.lam_x[self.iu], s)
        lam_g = np.zeros(self.ng)
        lam_g[self.idyn] = _shift_rows(plan.lam_g[self.idyn], s)
        lam_g[self.ieq] = _shift_rows(plan.lam_g[self.ieq], s)
        return w, lam_g, lam_x

    def residuals(self, w: np.ndarray, t: float, lam_g: np.ndarray, lam_x: np.ndarray,
                  lbx: np.ndarray, ubx: np.ndarray) -> tuple[float, float, float]:
        """(primal, dual, complementarity) of the scaled NLP at (w, lam_g, lam_x).

        The Lagrangian gradient ``grad f + J_g' lam_g + lam_x`` (CasADi's sign convention)
        is assembled per stage: ``grad_{q_i} = -grad phi_i / (N s) + J_i' lam_eq,i +
        lam_dyn,i-1 - lam_dyn,i + lam_x``, ``grad_{qd_i} = -h lam_dyn,i + lam_x``.
        """
        Q, U = w[self.iq], w[self.iu]  # (N+1, n), (N, n)
        ld, le = lam_g[self.idyn], lam_g[self.ieq]  # (N, n), (N, 5)
        times = (t + self._times_rel).reshape(1, -1)
        res, phi = self._stage_map(Q[1:].T, times)
        adj_q = np.asarray(self._adj_map(Q[1:].T, times, res, phi, le.T, self._wphi)[0]).T
        res = np.asarray(res)
        dyn = Q[1:] - Q[:-1] - self.h * U
        gq = lam_x[self.iq].copy()
        gq[1:] += adj_q + ld
        gq[:-1] -= ld
        gu = lam_x[self.iu] - self.h * ld + (2.0 / self.N) * self.qd_reg * U
        primal = max(float(np.max(np.abs(dyn))), float(np.max(np.abs(res))),
                     float(np.max(np.maximum(w - ubx, 0.0))),
                     float(np.max(np.maximum(lbx - w, 0.0))))
        dual = max(float(np.max(np.abs(gq))), float(np.max(np.abs(gu))))
        slack = np.where(lam_x > 0, ubx - w, w - lbx)
        compl = float(np.max(np.abs(lam_x) * np.abs(slack)))
        return primal, dual, compl


def _shift_rows(A: np.ndarray, s: float) -> np.ndarray:
    """Rows of ``A`` (K, n) resampled at row index ``k + s`` (linear, clamped at the end)."""
    K = A.shape[0]
    x = np.clip(np.arange(K) + s, 0, K - 1)
    i0 = np.clip(np.floor(x).astype(int), 0, max(K - 2, 0))
    i1 = np.minimum(i0 + 1, K - 1)
    fr = (x - i0)[:, None]
    return A[i0] * (1 - fr) + A[i1] * fr


# ---------------------------------------------------------------------------- the method
class Mpc(Method):
    """Converged receding-horizon NMPC (see the module docstring).

    Options: ``N`` stages (10); ``stage_dt`` [s] (None: 10 dt); ``replan`` ticks between
    solves (1); ``objective`` ``mu``/``logmu``; ``solver`` ``fatrop``/``ipopt`` (None:
    fatrop if available); ``solver_options`` (the solver's own options); ``tol`` (1e-8);
    ``qd_reg`` (None: 1e-3 on the last joint); ``compile`` (True).
    Extras: ``replanned``, ``iterations``, ``return_status`` (the solver's own, as a string),
    ``unified_status`` (CasADi's), ``solver``, ``t_solve``,
    ``clipped`` (how far qd_0 was clipped into Omega, inf-norm).
    """

    dry_tick = True  # prepare() runs one tick before t = 0 (compiled code built or loaded)

    name = "mpc"
    has_kkt = True
    rti = False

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
        self.nlp = HorizonNLP(problem, opts["N"], h, opts["objective"], bool(opts["compile"]),
                              opts["qd_reg"])
        self.solver_name, self.solver = self._build_solver()
        self.t_build = time.perf_counter() - t0
        self.plan: Plan | None = None
        self._k_plan = -1

    # -- solver construction
    def _build_solver(self) -> tuple[str, ca.Function]:
        o = self.opts
        name = o["solver"] or ("fatrop" if ca.has_nlpsol("fatrop") else "ipopt")
        tol = 1e-8 if o["tol"] is None else float(o["tol"])
        user = dict(o["solver_options"] or {})
        base = {"print_time": False, "error_on_fail": False}
        if name == "ipopt":
            sopts = {**base, "ipopt": {**IPOPT_DEFAULTS, "tol": tol, **user}}
        elif name == "fatrop":
            if not ca.has_nlpsol("fatrop"):
                raise OptionError("this CasADi build has no fatrop; use solver='ipopt'")
            sopts = {**base, "structure_detection": "auto", "equality": [True] * self.nlp.ng,
                     "fatrop": {"print_level": 0, "tol": tol, "max_iter": 500, **user}}
        else:
            raise OptionError(f"solver of method '{self.name}' must be 'fatrop' or 'ipopt', got {name!r}")
        return name, _nlpsol(f"mpc_{name}", name, self.nlp.nlp, sopts)

    # -- run
    def reset(self, q0: np.ndarray) -> None:
        """Forget the plan; the next tick solves from the pointwise-feasible guess."""
        self.plan = None
        self._k_plan = -1

    def _solve(self, q: np.ndarray, t: float, x0: np.ndarray, lam_g0: np.ndarray | None,
               lam_x0: np.ndarray | None) -> tuple[Plan, dict[str, Any], tuple[float, float, float],
                                                   float]:
        nlp = self.nlp
        lbx, ubx = nlp.bounds(q)
        kw: dict[str, Any] = {}
        if lam_g0 is not None:
            kw = {"lam_g0": lam_g0, "lam_x0": lam_x0}
        t1 = time.perf_counter()
        sol = self.solver(x0=x0, p=t, lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0, **kw)
        t_solve = time.perf_counter() - t1
        stats = self.solver.stats()
        w = np.asarray(sol["x"]).ravel()
        lam_g = np.asarray(sol["lam_g"]).ravel()
        lam_x = np.asarray(sol["lam_x"]).ravel()
        status = map_status(stats)
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(lam_g)) and np.all(np.isfinite(lam_x))):
            status = Status.NAN
            w, lam_g, lam_x = x0, np.zeros(nlp.ng), np.zeros(nlp.nw)
        res = nlp.residuals(w, t, lam_g, lam_x, lbx, ubx)
        plan = Plan(t0=float(t), h=nlp.h, q=w[nlp.iq].copy(), qdot=w[nlp.iu].copy(), w=w,
                    lam_g=lam_g, lam_x=lam_x, status=status,
                    return_status=str(stats.get("return_status", "unknown")))
        return plan, stats, res, t_solve

    def _step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        q = np.asarray(q, dtype=float)
        if not np.all(np.isfinite(q)):
            return TickSolution(x=np.zeros(self.nq), status=Status.NAN, extras={"error": "non-finite q"})
        nlp = self.nlp
        t0 = time.perf_counter()
        due = self.plan is None or k - self._k_plan >= self.replan or k < self._k_plan
        if not due:
            assert self.plan is not None
            j = min(int(math.floor((t - self.plan.t0) / nlp.h + 1e-9)), nlp.N - 1)
            lb, ub = nlp.box(q)
            raw = self.plan.qdot[max(j, 0)]
            x = np.clip(raw, lb, ub)
            return TickSolution(x=x, status=self.plan.status, build_time=time.perf_counter() - t0,
                                extras={"replanned": False, "stage": j,
                                        "return_status": self.plan.return_status,
                                        "clipped": float(np.max(np.abs(x - raw)))})
        if self.plan is None:
            x0, lg, lx = self._first_guess(q, t), None, None
        else:
            x0, lg, lx = nlp.shifted(self.plan, q, t)
        t1 = time.perf_counter()
        plan, stats, (pr, du, gap), t_solve = self._solve(q, t, x0, lg, lx)
        self.plan, self._k_plan = plan, k
        lb, ub = nlp.box(q)
        raw = plan.qdot[0]
        x = np.clip(raw, lb, ub)
        extras = {"replanned": True, "iterations": int(stats.get("iter_count", -1)),
                  "return_status": plan.return_status,
                  "unified_status": str(stats.get("unified_return_status", "")),
                  "solver": self.solver_name,
                  "t_solve": t_solve, "clipped": float(np.max(np.abs(x - raw)))}
        if plan.status is Status.NAN:
            return TickSolution(x=np.zeros(self.nq), status=Status.NAN, extras=extras)
        return TickSolution(x=x, status=plan.status, build_time=t1 - t0,
                            solve_time=time.perf_counter() - t1, primal_residual=pr,
                            dual_residual=du, duality_gap=gap, extras=extras)

    def _first_guess(self, q: np.ndarray, t: float) -> np.ndarray:
        return self.nlp.initial_guess(q, t)

    def solve_at(self, q: np.ndarray, t: float, iterations: int = 1) -> list[Plan]:
        """Solve ``iterations`` times at a fixed (q, t), each from the previous plan (tests, studies).

        Returns:
            The plans, in order (the first from the current plan if any, else the initial guess).
        """
        out = []
        for _ in range(iterations):
            if self.plan is None:
                x0, lg, lx = self._first_guess(q, t), None, None
            else:
                x0, lg, lx = self.nlp.shifted(self.plan, q, t)
            self.plan = self._solve(np.asarray(q, float), float(t), x0, lg, lx)[0]
            out.append(self.plan)
        return out

    def meta(self) -> dict[str, Any]:
        """Horizon, stage length, replanning, solver and build time."""
        m = super().meta()
        m.update({"mode": "rti" if self.rti else "converged", "N": self.nlp.N,
                  "stage_dt": self.nlp.h, "horizon_s": self.nlp.N * self.nlp.h,
                  "replan": self.replan, "objective": self.nlp.objective,
                  "qd_reg": self.nlp.qd_reg.tolist(),
                  "solver": self.solver_name, "t_build": self.t_build,
                  "compiled": self.nlp.compiled,
                  "rcm_form": "tangent", "enforces_limits": True})
        return m


def _nlpsol(name: str, plugin: str, nlp: dict, opts: dict) -> ca.Function:
    try:
        return ca.nlpsol(name, plugin, nlp, opts)
    except RuntimeError as e:
        raise OptionError(f"cannot build the {plugin} solver: {str(e).splitlines()[-1]}") from e


class MpcRti(Mpc):
    """Real-time-iteration NMPC: one SQP iteration per solve tick (see the module docstring).

    Options as :class:`Mpc`, except ``solver``: the QP solver of ``sqpmethod`` (None: hpipm
    if available, else qrqp; also osqp, proxqp, qpoases), and ``tol`` (1e-6): the
    ``tol_pr``/``tol_du`` an iterate must meet to be ``optimal``.
    """

    name = "mpc-rti"
    rti = True

    def _build_solver(self) -> tuple[str, ca.Function]:
        o = self.opts
        qp = o["solver"] or ("hpipm" if ca.has_conic("hpipm") else "qrqp")
        if not ca.has_conic(qp):
            raise OptionError(f"this CasADi build has no QP solver {qp!r}")
        tol = 1e-6 if o["tol"] is None else float(o["tol"])
        qp_opts: dict[str, Any] = {"error_on_fail": False}
        if qp == "qrqp":
            qp_opts.update({"print_iter": False, "print_header": False})
        elif qp == "osqp":
            qp_opts["osqp"] = {"verbose": False}
        elif qp == "hpipm":
            qp_opts["hpipm"] = {"warm_start": 0}
        sopts = {"print_time": False, "error_on_fail": False, "qpsol": qp, "qpsol_options": qp_opts,
                 "max_iter": 1, "max_iter_ls": 0, "hessian_approximation": "exact",
                 "convexify_strategy": "eigen-clip", "tol_pr": tol, "tol_du": tol,
                 "print_header": False, "print_iteration": False, "print_status": False,
                 **(o["solver_options"] or {})}
        self._init_solver = _nlpsol("mpc_rti_init", "ipopt", self.nlp.nlp,
                                    {"print_time": False, "error_on_fail": False,
                                     "ipopt": dict(IPOPT_DEFAULTS)})
        return f"sqpmethod+{qp}", _nlpsol("mpc_rti", "sqpmethod", self.nlp.nlp, sopts)

    def reset(self, q0: np.ndarray) -> None:
        """Converge the first plan at t = 0 from q0 (IPOPT), before the run starts."""
        super().reset(q0)
        q0 = np.asarray(q0, dtype=float)
        lbx, ubx = self.nlp.bounds(q0)
        sol = self._init_solver(x0=self.nlp.initial_guess(q0, 0.0), p=0.0, lbx=lbx, ubx=ubx,
                                lbg=0.0, ubg=0.0)
        w = np.asarray(sol["x"]).ravel()
        if not np.all(np.isfinite(w)):
            return  # the first tick starts from the projection guess
        st = self._init_solver.stats()
        self.plan = Plan(t0=0.0, h=self.nlp.h, q=w[self.nlp.iq].copy(), qdot=w[self.nlp.iu].copy(),
                         w=w, lam_g=np.asarray(sol["lam_g"]).ravel(),
                         lam_x=np.asarray(sol["lam_x"]).ravel(), status=map_status(st),
                         return_status=str(st.get("return_status", "unknown")))
        self._k_plan = -self.replan  # the first tick re-solves (one iteration) from this plan


def methods() -> dict[str, Callable[..., Method]]:
    """The receding-horizon NMPC family: converged and real-time iteration."""
    return {"mpc": Mpc, "mpc-rti": MpcRti}


# ---------------------------------------------------------------------------- speed
def bench_mpc(problem: str | Problem = "paper_sinusoid", N: int = 10, duration: float = 2.0,
              converged_duration: float = 0.5, compile: bool = True) -> dict[str, Any]:
    """Closed-loop tick times of ``mpc-rti`` and ``mpc`` (replan = 1: a solve every tick).

    Args:
        problem: problem name, path or :class:`Problem`.
        N: stages.
        duration: run length of the RTI run [s].
        converged_duration: run length of the converged run [s].
        compile: JIT-compile the stage Function.

    Returns:
        Per mode: ``median_us``, ``p99_us``, ``max_us``, ``ticks``, ``statuses`` (counts),
        ``t_build_s``, ``solver``; and ``N``, ``stage_dt``, ``problem``.
    """
    from toolkit.problem import load_problem
    from toolkit.simulate import run

    prob = problem if isinstance(problem, Problem) else load_problem(problem)
    out: dict[str, Any] = {"problem": prob.name, "N": N, "stage_dt": STAGE_FACTOR * prob.dt}
    for name, cls, dur in (("mpc-rti", MpcRti, duration), ("mpc", Mpc, converged_duration)):
        p = prob.with_(duration=dur)
        m = cls(p, N=N, compile=compile)
        r = run(p, m, check_feasibility=False)
        us = np.asarray(r.series["tick_us"])
        vals, counts = np.unique(r.series["status"], return_counts=True)
        out[name] = {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
                     "max_us": float(np.max(us)), "ticks": int(len(us)),
                     "statuses": {str(v): int(c) for v, c in zip(vals, counts)},
                     "t_build_s": m.t_build, "solver": m.solver_name}
    return out
