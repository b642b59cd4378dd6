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

This is :class:`toolkit.reference.TrajectoryNLP` with the horizon as the only difference: the
same stage Functions (:class:`toolkit.reference.StageFunctions`: tip, tangent RCM error,
phi), the same exact equalities from the first free state on, the same position limits
and the same velocity bound ``|q_{i+1} - q_i| <= qd_max h``, the same objective scaling
``1 / (N |phi(q0)|)`` and IPOPT settings (:data:`toolkit.reference.IPOPT_DEFAULTS`). The last
constraint puts the command qd_0 inside the tick box Omega of the other methods (DESIGN
§2.4). The command is ``qd_0``. Because the tip must be on X_d(t + h) after one stage, the
plan acts as a dead-beat feedback with gain 1/h on the tracking and RCM errors.

**Variables** ``w = [q_0, qd_0, q_1, qd_1, ..., qd_{N-1}, q_N]`` (n + 2 n N) and constraints
``g = [dyn_0, dyn_1, eq_1, ..., dyn_{N-1}, eq_{N-1}, eq_N]`` are ordered stage by stage, so
fatrop and HPIPM detect the optimal-control structure automatically. The only NLP
parameter is the current time t; the measured q enters as the bounds of q_0. The NLP is an
MX graph calling one per-stage SX Function ``(q, t) -> (residual (5,), phi)`` mapped over
the horizon.

**Compiled and cached** (:func:`compiled_nlpsol`). Each solver's oracle Functions (CasADi's
own AD of this NLP: ``nlp_jac_fg``, ``nlp_hess_l``, ``nlp_grad``, ... ) are generated as C,
compiled and cached on disk by :mod:`toolkit.core.cache` (keyed by a hash of the Function's
serialisation, i.e. by the problem, N, stage_dt, the robot record, the objective and
``qd_reg``, and by the CasADi version and compiler flags) and handed back to the solver
through CasADi's ``cache`` option: the first process on a machine compiles (about 20-30 s
per (problem, N) and mode), later ones load the libraries (well under a second). The solver
objects are rebuilt per process (milliseconds; HPIPM cannot be deserialised). All of it
happens in :meth:`Mpc.prepare` (``setup_s``), never in a tick.

**The tick's fast path.** The warm start is shifted in place into the solver's
preallocated input buffers (numpy), the solver is called through CasADi's buffer API
(:class:`BufferedSolver`: no conversion, no allocation), and one compiled call reads its
output buffers and returns the command (qd_0 clipped into Omega) and the KKT residuals.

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
by the compiled post-solve call (CasADi's AD of the NLP's Lagrangian; :meth:`HorizonNLP.residuals`):
primal = max(|g|_inf, bound violation), dual = ``|grad f + J_g' lam_g + lam_x|_inf``
(stationarity), gap = complementarity ``max_i |lam_x,i| * slack_i`` (the constraints g are all equalities).

The offline helpers shared with :mod:`toolkit.reference`: ``StageFunctions``, ``IPOPT_DEFAULTS``,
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

from toolkit.core.exceptions import OptionError
from toolkit.methods.base import Method, Status, TickSolution, check_options
from toolkit.problem import Problem
from toolkit.reference import IPOPT_DEFAULTS, OBJECTIVES, StageFunctions, project_to_constraints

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
    "compile": True,  # compile the solvers' oracles to C, cached on disk (needs a C compiler)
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


def stage_function(problem: Problem, objective: str = "mu") -> ca.Function:
    """``(q (n,), t) -> (res (5,), phi)``: the offline stage residual and objective at time t.

    ``res = [f1(q) - X_d(t); E_rcm^tangent(q)]`` and ``phi`` are those of
    :class:`toolkit.reference.StageFunctions` with the target ``X_d(t)`` of the problem's
    trajectory. An SX Function, cached per process by its content; what is compiled is the
    NLP's oracles built from it (:func:`compiled_nlpsol`).
    """
    st = StageFunctions(problem, objective)
    q = ca.SX.sym("q", problem.robot.nq)
    t = ca.SX.sym("t")
    res = st.eq(q, problem.trajectory.expr(t))
    f = ca.Function("mpc_stage", [q, t], [res, st.phi(q)], ["q", "t"], ["res", "phi"])
    key = hashlib.sha256(f.serialize().encode()).hexdigest()[:24]
    return _STAGE_CACHE.setdefault(key, f)


def compiled_nlpsol(name: str, plugin: str, nlp: dict, opts: dict,
                    compile: bool) -> tuple[ca.Function, bool | None]:
    """``casadi.nlpsol`` with its oracle Functions compiled to C and cached on disk.

    The solver is built once as CasADi would build it; each oracle it made (``nlp_jac_fg``,
    ``nlp_hess_l``, ... : CasADi's own AD Functions of this NLP) is compiled by
    :func:`toolkit.core.cache.compiled` (a shared library keyed by a hash of the Function's
    serialisation, the CasADi version and the compiler flags: the problem, N, the stage
    length, the robot, the objective and the regularisation are all in it), and the solver is
    rebuilt with those in its Function cache (CasADi's ``cache`` option), so it evaluates
    the compiled code. The solver object itself is not cached (HPIPM cannot be
    deserialised); building it takes milliseconds. Without a compiler, or with
    ``compile=False``, the solver evaluates its oracles in the CasADi VM.

    Returns:
        The solver and whether every oracle was already on disk (None: not compiled).

    Raises:
        OptionError: CasADi could not build the solver.
    """
    from toolkit.core.cache import compile_enabled, compiled, function_key, is_cached

    solver = _nlpsol(name, plugin, nlp, opts)
    if not (compile and compile_enabled()):
        return solver, None
    oracles = {n: solver.get_function(n) for n in solver.get_function()}
    keys = {n: function_key(f, "-O1") for n, f in oracles.items()}
    cached = all(is_cached(f, key=keys[n]) for n, f in oracles.items())
    fast = {n: compiled(f, key=keys[n]) for n, f in oracles.items()}
    if all(fast[n] is oracles[n] for n in oracles):  # compilation failed: the VM
        return solver, None
    return _nlpsol(name, plugin, nlp, {**opts, "cache": fast}), cached


class BufferedSolver:
    """An nlpsol called through preallocated numpy buffers (no conversion, no allocation).

    Inputs ``x0, p, lbx, ubx, lbg, ubg`` and the multipliers' warm start ``lam0 = [lam_x0;
    lam_g0]`` are arrays the caller fills in place; :meth:`solve` evaluates and leaves the
    solution in ``x, f, g`` and ``lam = [lam_x; lam_g]`` (overwritten by the next solve).
    :meth:`stats` is the solver's ``stats()`` of the last evaluation; calling the object
    with keywords is the plain (clear) CasADi call.
    """

    def __init__(self, function: ca.Function):
        self.function = function
        nw, ng = function.nnz_in("x0"), function.nnz_in("lbg")
        self.nw, self.ng = nw, ng
        self._buf, self._eval = function.buffer()
        self.x0, self.p = np.zeros(nw), np.zeros(function.nnz_in("p"))
        self.lbx, self.ubx = np.zeros(nw), np.zeros(nw)
        self.lbg, self.ubg = np.zeros(ng), np.zeros(ng)
        self.lam0 = np.zeros(nw + ng)
        self.x, self.f, self.g = np.zeros(nw), np.zeros(1), np.zeros(ng)
        self.lam = np.zeros(nw + ng)
        self.lam_p = np.zeros(function.nnz_out("lam_p"))
        ins = {"x0": self.x0, "p": self.p, "lbx": self.lbx, "ubx": self.ubx, "lbg": self.lbg,
               "ubg": self.ubg, "lam_x0": self.lam0[:nw], "lam_g0": self.lam0[nw:]}
        outs = {"x": self.x, "f": self.f, "g": self.g, "lam_x": self.lam[:nw],
                "lam_g": self.lam[nw:], "lam_p": self.lam_p}
        for i in range(function.n_in()):
            self._buf.set_arg(i, memoryview(ins[function.name_in(i)]))  # type: ignore[arg-type]
        for i in range(function.n_out()):
            self._buf.set_res(i, memoryview(outs[function.name_out(i)]))  # type: ignore[arg-type]

    def solve(self) -> dict[str, Any]:
        """Solve at the current input buffers; returns the solver's stats."""
        self._eval()
        return self._buf.stats()

    def stats(self) -> dict[str, Any]:
        """The solver's ``stats()`` of the last buffered evaluation."""
        return self._buf.stats()

    def __call__(self, **kwargs: Any) -> dict[str, Any]:
        """The plain CasADi call (keywords as ``casadi.nlpsol``'s)."""
        return self.function(**kwargs)


# ---------------------------------------------------------------------------- the horizon NLP
@dataclass
class Plan:
    """A horizon plan made at time ``t0``.

    Attributes:
        t0: time of the measured state q[0] [s]; h: stage length [s].
        q: (N+1, n) planned states [rad]; qdot: (N, n) planned velocities [rad/s].
        w, lam_g, lam_x: the NLP's primal point and multipliers (for the warm start);
            ``lam = [lam_x; lam_g]`` (lam_x and lam_g are views of it).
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
    lam: np.ndarray | None = None


class HorizonNLP:
    """The N-stage NLP of the module docstring, built once; ``solve`` per tick.

    Args:
        problem: the scenario.
        N: number of stages (>= 1); h: stage length [s].
        objective: ``mu`` or ``logmu``.
        compile: compile the residual Function (and, in the methods, the solvers' oracles).

    Raises:
        OptionError: bad N, h or objective.
    """

    def __init__(self, problem: Problem, N: int, h: float, objective: str = "mu",
                 compile: bool = True, qd_reg: Any = None):
        from toolkit.core.cache import compile_enabled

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
        self.compiled = bool(compile) and compile_enabled()
        N = self.N
        self.stage = stage_function(problem, objective)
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
        # the multipliers lam = [lam_x; lam_g] by rows of the shift: the states' bound
        # multipliers (N+1 rows), and per stage [controls' bounds, dynamics, tasks] (N rows)
        self.lam_rows_q = self.iq  # (N+1, n)
        self.lam_rows_u = np.hstack([self.iu, self.nw + self.idyn, self.nw + self.ieq])  # (N, 2n+5)
        self._ar = np.arange(N + 1, dtype=float)
        self._neg_qd_max = -np.asarray(problem.qd_max, dtype=float)
        # constant bounds; q_0 and qd_0 are set per tick
        pb = problem
        self.lbx = np.empty(self.nw)
        self.ubx = np.empty(self.nw)
        self.lbx[self.iq] = pb.q_min
        self.ubx[self.iq] = pb.q_max
        self.lbx[self.iu] = -pb.qd_max
        self.ubx[self.iu] = pb.qd_max
        self.post_function = self._post_function()
        self._post: Any = None

    def _post_function(self) -> ca.Function:
        """``(w, t, lam_g, lam_x, lbx, ubx) -> (x, clipped, primal, dual, compl)`` of one solve.

        ``x``: the command qd_0 clipped into [lbx, ubx] of qd_0 (the tick box Omega) and
        ``clipped`` how far (inf-norm); the KKT residuals of the scaled NLP with the
        Lagrangian gradient ``grad f + J_g' lam_g + lam_x`` by CasADi's AD of the NLP itself
        (CasADi's sign convention): primal = max(|g|_inf, bound violation), dual = its
        inf-norm, compl = ``max_i |lam_x,i| * slack_i`` (slack to the bound lam_x,i pushes on).
        """
        nw, ng, nq = self.nw, self.ng, self.problem.robot.nq
        w, t = self.w_sym, self.p_sym
        lg, lx = ca.MX.sym("lam_g", ng), ca.MX.sym("lam_x", nw)
        lb, ub = ca.MX.sym("lbx", nw), ca.MX.sym("ubx", nw)
        g = self.g_sym
        grad = ca.gradient(self.f_sym + ca.dot(lg, g), w) + lx
        primal = ca.fmax(ca.mmax(ca.fabs(g)),
                         ca.fmax(ca.mmax(ca.fmax(w - ub, 0)), ca.mmax(ca.fmax(lb - w, 0))))
        slack = ca.if_else(lx > 0, ub - w, w - lb)
        u0 = w[nq:2 * nq]
        x = ca.fmin(ca.fmax(u0, lb[nq:2 * nq]), ub[nq:2 * nq])
        outs = [x, ca.mmax(ca.fabs(x - u0)), primal, ca.mmax(ca.fabs(grad)),
                ca.mmax(ca.fabs(lx) * ca.fabs(slack))]
        return ca.Function("mpc_post", [w, t, lg, lx, lb, ub], [ca.densify(o) for o in outs],
                           ["w", "t", "lam_g", "lam_x", "lbx", "ubx"],
                           ["x", "clipped", "primal", "dual", "compl"])

    def box(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The tick box Omega at q: ``max(-qd_max, alpha (q_min - q)) <= qd <= min(...)``."""
        pb = self.problem
        return (np.maximum(-pb.qd_max, pb.alpha * (pb.q_min - q)),
                np.minimum(pb.qd_max, pb.alpha * (pb.q_max - q)))

    def bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """lbx, ubx with q_0 = q and qd_0 in Omega(q)."""
        lbx, ubx = self.lbx.copy(), self.ubx.copy()
        self.set_bounds(q, lbx, ubx)
        return lbx, ubx

    def set_bounds(self, q: np.ndarray, lbx: np.ndarray, ubx: np.ndarray) -> None:
        """Write q_0 = q and qd_0 in Omega(q) into lbx, ubx (whose other entries are constant)."""
        n, pb = self.problem.robot.nq, self.problem
        lbx[:n] = q
        ubx[:n] = q
        lu, uu = lbx[n:2 * n], ubx[n:2 * n]
        np.multiply(pb.alpha, pb.q_min - q, out=lu)
        np.maximum(lu, -pb.qd_max, out=lu)
        np.multiply(pb.alpha, pb.q_max - q, out=uu)
        np.minimum(uu, pb.qd_max, out=uu)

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

    def shift_into(self, plan: Plan, q: np.ndarray, t: float, w: np.ndarray, lam: np.ndarray,
                   lbx: np.ndarray, ubx: np.ndarray) -> None:
        """Write the warm start from ``plan`` shifted to time t with q_0 = q, and the bounds.

        ``w`` (nw,), ``lam = [lam_x; lam_g]`` (nw + ng,), ``lbx, ubx`` (nw,) are overwritten
        (lbx, ubx only at q_0 and qd_0: their other entries must hold :attr:`lbx`/:attr:`ubx`).
        """
        pb, N, n = self.problem, self.N, self.problem.robot.nq
        s = (t - plan.t0) / self.h
        x = self._ar + s
        i0 = np.floor(x).astype(np.intp)
        np.minimum(i0, N - 1, out=i0)
        np.maximum(i0, 0, out=i0)
        fr = (x - i0)[:, None]
        Qp = plan.q
        Q = Qp[i0] * (1 - fr) + Qp[i0 + 1] * fr  # linear; past the end: last velocity
        # np.clip's semantics (max, then min), without its per-call overhead
        np.maximum(Q, pb.q_min, out=Q)
        np.minimum(Q, pb.q_max, out=Q)
        Q[0] = q
        U = np.diff(Q, axis=0)
        U /= self.h
        np.maximum(U, self._neg_qd_max, out=U)
        np.minimum(U, pb.qd_max, out=U)
        self.set_bounds(q, lbx, ubx)
        np.maximum(U[0], lbx[n:2 * n], out=U[0])
        np.minimum(U[0], ubx[n:2 * n], out=U[0])
        w[self.iq] = Q
        w[self.iu] = U
        lp = plan.lam if plan.lam is not None else np.concatenate([plan.lam_x, plan.lam_g])
        for rows in (self.lam_rows_q, self.lam_rows_u):  # N+1 and N rows
            j0, j1, f = _shift_weights(self._ar[:rows.shape[0]], s)
            lam[rows] = lp[rows[j0]] * (1 - f) + lp[rows[j1]] * f

    def shifted(self, plan: Plan, q: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Warm start (w, lam_g, lam_x) from ``plan`` shifted to time t with q_0 = q."""
        w, lam = np.empty(self.nw), np.empty(self.nw + self.ng)
        lbx, ubx = self.lbx.copy(), self.ubx.copy()
        self.shift_into(plan, np.asarray(q, float), float(t), w, lam, lbx, ubx)
        return w, lam[self.nw:], lam[:self.nw]

    def residuals(self, w: np.ndarray, t: float, lam_g: np.ndarray, lam_x: np.ndarray,
                  lbx: np.ndarray, ubx: np.ndarray) -> tuple[float, float, float]:
        """(primal, dual, complementarity) of the scaled NLP at (w, lam_g, lam_x).

        One call of the compiled :meth:`_post_function` (the Lagrangian gradient
        ``grad f + J_g' lam_g + lam_x`` by CasADi's AD of this NLP).
        """
        if self._post is None:
            from toolkit.core.cache import FastFunction

            self._post = FastFunction(self.post_function, compile=self.compiled)
        o = self._post(w, t, lam_g, lam_x, lbx, ubx)
        return float(o["primal"]), float(o["dual"]), float(o["compl"])


def _shift_weights(rows: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row indices and weight of row ``k + s`` of ``K = len(rows)`` rows (linear, clamped).

    ``rows`` is ``arange(K)`` as floats. Row k of the resampled ``A`` is
    ``A[j0] * (1 - f) + A[j1] * f``.
    """
    K = rows.shape[0]
    x = rows + s
    np.maximum(x, 0, out=x)
    np.minimum(x, K - 1, out=x)
    j0 = x.astype(np.intp)  # x >= 0: truncation is the floor
    np.minimum(j0, max(K - 2, 0), out=j0)
    j1 = j0 + 1
    np.minimum(j1, K - 1, out=j1)
    return j0, j1, (x - j0)[:, None]


def _shift_rows(A: np.ndarray, s: float) -> np.ndarray:
    """Rows of ``A`` (K, n) resampled at row index ``k + s`` (linear, clamped at the end)."""
    j0, j1, f = _shift_weights(np.arange(A.shape[0], dtype=float), s)
    return A[j0] * (1 - f) + A[j1] * f


# ---------------------------------------------------------------------------- the method
class Mpc(Method):
    """Converged receding-horizon NMPC (see the module docstring).

    Options: ``N`` stages (10); ``stage_dt`` [s] (None: 10 dt); ``replan`` ticks between
    solves (1); ``objective`` ``mu``/``logmu``; ``solver`` ``fatrop``/``ipopt`` (None:
    fatrop if available); ``solver_options`` (the solver's own options); ``tol`` (1e-8);
    ``qd_reg`` (None: 1e-3 on the last joint); ``compile`` (True: the solvers' oracles and
    the residual Function compiled to C, cached on disk).
    Extras: ``replanned``, ``iterations``, ``return_status`` (the solver's own, as a string),
    ``unified_status`` (CasADi's), ``solver``, ``t_solve``,
    ``clipped`` (how far qd_0 was clipped into Omega, inf-norm).

    The solvers are built (oracles compiled or loaded from the disk cache) by
    :meth:`prepare`, or at the first :meth:`reset` / tick without it; ``t_build`` and the
    bench's ``setup_s`` include it.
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
        self.solver_name = self._check_solver()
        self.t_build = time.perf_counter() - t0
        self.compile_cached: bool | None = None
        self.solver: BufferedSolver | None = None
        self.plan: Plan | None = None
        self._k_plan = -1

    # -- solver construction
    def _check_solver(self) -> str:
        """The solver's name; raises OptionError if this CasADi build lacks it."""
        name = self.opts["solver"] or ("fatrop" if ca.has_nlpsol("fatrop") else "ipopt")
        if name not in ("fatrop", "ipopt"):
            raise OptionError(f"solver of method '{self.name}' must be 'fatrop' or 'ipopt', got {name!r}")
        if name == "fatrop" and not ca.has_nlpsol("fatrop"):
            raise OptionError("this CasADi build has no fatrop; use solver='ipopt'")
        return name

    def _build_solver(self) -> tuple[ca.Function, bool | None]:
        o, name = self.opts, self.solver_name
        tol = 1e-8 if o["tol"] is None else float(o["tol"])
        user = dict(o["solver_options"] or {})
        base = {"print_time": False, "error_on_fail": False}
        if name == "ipopt":
            sopts = {**base, "ipopt": {**IPOPT_DEFAULTS, "tol": tol, **user}}
        else:
            sopts = {**base, "structure_detection": "auto", "equality": [True] * self.nlp.ng,
                     "fatrop": {"print_level": 0, "tol": tol, "max_iter": 500, **user}}
        return compiled_nlpsol(f"mpc_{name}", name, self.nlp.nlp, sopts, self.nlp.compiled)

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
        self.plan = None
        self._k_plan = -1

    def _warm(self, q: np.ndarray, t: float) -> None:
        """Fill the solver's input buffers at (q, t): the shifted plan, or the initial guess."""
        s = self.solver
        assert s is not None
        s.p[0] = t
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
        stats = s.solve()
        t_solve = time.perf_counter() - t1
        status = map_status(stats)
        if not math.isfinite(float(np.sum(s.x)) + float(np.sum(s.lam))):
            status = Status.NAN
            s.x[:] = s.x0
            s.lam[:] = 0.0
        self._post.run()  # the command and the residuals, from the solver's output buffers
        w, lam = s.x.copy(), s.lam.copy()
        plan = Plan(t0=float(t), h=nlp.h, q=w[nlp.iq], qdot=w[nlp.iu], w=w,
                    lam_g=lam[nlp.nw:], lam_x=lam[:nlp.nw], status=status,
                    return_status=str(stats.get("return_status", "unknown")), lam=lam)
        return plan, stats, t_solve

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
        self.build()
        self._warm(q, t)
        t1 = time.perf_counter()
        plan, stats, t_solve = self._solve(t)
        self.plan, self._k_plan = plan, k
        o = self._post_out
        extras = {"replanned": True, "iterations": int(stats.get("iter_count", -1)),
                  "return_status": plan.return_status,
                  "unified_status": str(stats.get("unified_return_status", "")),
                  "solver": self.solver_name,
                  "t_solve": t_solve, "clipped": float(o["clipped"])}
        if plan.status is Status.NAN:
            return TickSolution(x=np.zeros(self.nq), status=Status.NAN, extras=extras)
        return TickSolution(x=o["x"].copy(), status=plan.status, build_time=t1 - t0,
                            solve_time=time.perf_counter() - t1, primal_residual=float(o["primal"]),
                            dual_residual=float(o["dual"]), duality_gap=float(o["compl"]),
                            extras=extras)

    def solve_at(self, q: np.ndarray, t: float, iterations: int = 1) -> list[Plan]:
        """Solve ``iterations`` times at a fixed (q, t), each from the previous plan (tests, studies).

        Returns:
            The plans, in order (the first from the current plan if any, else the initial guess).
        """
        self.build()
        out = []
        for _ in range(iterations):
            self._warm(np.asarray(q, float), float(t))
            self.plan = self._solve(float(t))[0]
            out.append(self.plan)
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
                  "stage_dt": self.nlp.h, "horizon_s": self.nlp.N * self.nlp.h,
                  "replan": self.replan, "objective": self.nlp.objective,
                  "qd_reg": self.nlp.qd_reg.tolist(),
                  "solver": self.solver_name, "t_build": self.t_build,
                  "compiled": self.nlp.compiled, "compile_cached": self.compile_cached,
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

    def _check_solver(self) -> str:
        qp = self.opts["solver"] or ("hpipm" if ca.has_conic("hpipm") else "qrqp")
        if not ca.has_conic(qp):
            raise OptionError(f"this CasADi build has no QP solver {qp!r}")
        self.qp_solver = qp
        return f"sqpmethod+{qp}"

    def _build_solver(self) -> tuple[ca.Function, bool | None]:
        o, qp = self.opts, self.qp_solver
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
        self._init_solver, init_cached = compiled_nlpsol(
            "mpc_rti_init", "ipopt", self.nlp.nlp,
            {"print_time": False, "error_on_fail": False, "ipopt": dict(IPOPT_DEFAULTS)},
            self.nlp.compiled)
        fn, cached = compiled_nlpsol("mpc_rti", "sqpmethod", self.nlp.nlp, sopts,
                                     self.nlp.compiled)
        return fn, (None if cached is None or init_cached is None else cached and init_cached)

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
        lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        lam = np.concatenate([lam_x, lam_g])
        self.plan = Plan(t0=0.0, h=self.nlp.h, q=w[self.nlp.iq].copy(), qdot=w[self.nlp.iu].copy(),
                         w=w, lam_g=lam[self.nlp.nw:], lam_x=lam[:self.nlp.nw],
                         status=map_status(st),
                         return_status=str(st.get("return_status", "unknown")), lam=lam)
        self._k_plan = -self.replan  # the first tick re-solves (one iteration) from this plan


def methods() -> dict[str, Callable[..., Method]]:
    """The receding-horizon NMPC family: converged and real-time iteration."""
    return {"mpc": Mpc, "mpc-rti": MpcRti}
