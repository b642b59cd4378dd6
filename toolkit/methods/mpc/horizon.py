"""The N-stage horizon NLP of the NMPC, its plan, and the shift of a plan to a later tick.

See :mod:`toolkit.methods.mpc` for the NLP; its stages, objective scaling and velocity
coupling are those of :mod:`toolkit.reference.transcription`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from toolkit.core.exceptions import OptionError
from toolkit.methods.base import Status
from toolkit.problem import Problem
from toolkit.reference.transcription import (
    N_EQ,
    OBJECTIVES,
    StageFunctions,
    objective_scale,
    project_to_constraints,
    stage_function,
)


@dataclass
class Plan:
    """A horizon plan made at time ``t0``.

    Attributes:
        t0: time of the measured state q[0] [s]; h: stage length [s].
        q: (N+1, n) planned states [rad]; qdot: (N, n) planned velocities [rad/s].
        w, lam_g, lam_x: the NLP's primal point and multipliers (for the warm start);
            ``lam = [lam_x; lam_g]`` (lam_x and lam_g are views of it).
        status: the solve's :class:`Status`; return_status: the solver's own word.
        p: the NLP parameters ``[t0; e_0]`` of the solve; primal: its primal residual;
            primal_plan: that of its dynamics and bounds only (0 for a motion of the robot).
        tau: (N+1,) knot times after t0 [s] (``q[i]`` is planned for ``t0 + tau[i]``).
        diverged: the step's QP returned multipliers beyond
            :data:`toolkit.methods.mpc.method.DIVERGED_MULTIPLIER` (no solution: its
            interior-point iterate); ``lam`` is then zero.
        violation, violation_max: the task contraction's residual at stage 1 (the command's
            own stage) and over the plan [m].
        relaxed: a soft plan whose stage-1 slack is above the plan tolerance (the tasks of
            the command's stage cannot hold within the limits over the horizon).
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
    p: np.ndarray | None = None
    primal: float = 0.0
    primal_plan: float = 0.0
    tau: np.ndarray | None = None
    diverged: bool = False
    violation: float = 0.0
    violation_max: float = 0.0
    relaxed: bool = False

    @property
    def tick_status(self) -> Status:
        """The status of a tick commanded from this plan: ``infeasible`` when relaxed."""
        return Status.INFEASIBLE if self.relaxed else self.status

    def stage_at(self, t: float) -> int:
        """The stage containing time t (clamped to the plan's stages)."""
        tau = self.tau if self.tau is not None else self.h * np.arange(self.qdot.shape[0] + 1)
        j = int(np.searchsorted(tau, t - self.t0 + 1e-9, side="right")) - 1
        return min(max(j, 0), self.qdot.shape[0] - 1)


class HorizonNLP:
    """The N-stage NLP of the module docstring, built once; ``solve`` per tick.

    Args:
        problem: the scenario.
        N: number of stages (>= 1); h: stage length [s].
        objective: ``mu``, ``logmu``, ``mu_rcm`` or ``logmu_rcm`` (``OBJECTIVES``).
        compile: compile the residual Function (and, in the methods, the solvers' oracles).
        qd_reg: velocity regularisation weights (None: 1e-3 on the last joint).
        gains: ``(k1, k2)`` [1/s] of the task contraction; None: the problem's tick gains
            (``qp_params.k1``, ``k2``; k2 = k1 when not given). ``k h = 1`` is dead-beat.
        first_stage: length of stage 0 [s], the time its command is held before the next
            solve (None: the tick dt); at most h.
        slack: weight ``rho`` of the exact L1 penalty on the task rows' slack (None or 0:
            hard task contractions). Each stage's task rows become ``e_i - c_i e_0 = s+_i -
            s-_i`` with ``s+, s- >= 0``, and ``(rho / N) sum(s+ + s-)`` enters the scaled
            objective.

    Raises:
        OptionError: bad N, h, objective, qd_reg, gains or slack.
    """

    def __init__(self, problem: Problem, N: int, h: float, objective: str = "mu",
                 compile: bool = True, qd_reg: Any = None,
                 gains: tuple[float, float] | None = None, first_stage: float | None = None,
                 slack: float | None = None):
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
        rho = 0.0 if slack is None or slack is False else slack
        if not (isinstance(rho, (int, float)) and not isinstance(rho, bool)
                and math.isfinite(rho) and rho >= 0):
            raise OptionError(f"slack must be a non-negative penalty weight or None, got {slack!r}")
        #: the L1 penalty's weight (0: hard task contractions, no slack variables)
        self.slack = float(rho)
        self.problem, self.N, self.h, self.objective = problem, int(N), float(h), objective
        self.qd_reg = reg
        #: (N,) stage lengths [s]: the time stage 0's command is held (default the tick dt), then h
        self.hs = np.full(self.N, self.h)
        h0 = float(problem.dt if first_stage is None else first_stage)
        if not (math.isfinite(h0) and h0 > 0):
            raise OptionError(f"the first stage must be a positive number of seconds, got {h0!r}")
        self.hs[0] = min(h0, self.h)
        #: (N+1,) knot times after the solve time [s]: 0, dt, dt + h, ...
        self.tau = np.concatenate([[0.0], np.cumsum(self.hs)])
        self.gains = task_gains(problem, gains, self.h)
        k1, k2 = self.gains
        #: (5, N) the contraction of stage i: prod_{m < i} (1 - k h_m), tip rows k1, RCM rows k2
        self.decay = np.vstack([np.tile(np.cumprod(1.0 - k1 * self.hs), (3, 1)),
                                np.tile(np.cumprod(1.0 - k2 * self.hs), (2, 1))])
        self.compiled = bool(compile) and compile_enabled()
        N = self.N
        self.stage = stage_function(problem, objective)
        self.scale = objective_scale(StageFunctions(problem, objective), problem.q0)[0]
        tp = ca.MX.sym("t")
        e0 = ca.MX.sym("e0", N_EQ)  # the task errors at the measured state
        Qs = [ca.MX.sym(f"q{i}", nq) for i in range(N + 1)]
        Us = [ca.MX.sym(f"qd{i}", nq) for i in range(N)]
        soft = self.slack > 0
        # the slack of stage i's task rows (i = 1..N): [s+; s-] (10,), beside q_i (a control of
        # that stage for the structure detection: each constraint still involves one stage)
        Ss = [ca.MX.sym(f"s{i}", 2 * N_EQ) for i in range(1, N + 1)] if soft else []
        Q = ca.horzcat(*Qs[1:])  # (n, N)
        times = tp + ca.DM(self.tau[1:]).T  # (1, N)
        res, phi = self.stage.map(N)(Q, times)  # (5, N), (1, N)
        res = res - ca.DM(self.decay) * ca.repmat(e0, 1, N)  # e_i - (1 - k h)^i e_0
        rows = res
        if soft:
            S = ca.horzcat(*Ss)  # (10, N)
            rows = res - S[:N_EQ, :] + S[N_EQ:, :]
        w, g = [], []
        iq, iu, isl, pos = [], [], [], 0
        for i in range(N + 1):
            w.append(Qs[i])
            iq.append(np.arange(pos, pos + nq))
            pos += nq
            if i < N:
                w.append(Us[i])
                iu.append(np.arange(pos, pos + nq))
                pos += nq
            if soft and i > 0:
                w.append(Ss[i - 1])
                isl.append(np.arange(pos, pos + 2 * N_EQ))
                pos += 2 * N_EQ
        for i in range(N):
            g.append(Qs[i + 1] - Qs[i] - float(self.hs[i]) * Us[i])
            if i > 0:
                g.append(rows[:, i - 1])
        g.append(rows[:, N - 1])
        self.w_sym = ca.vertcat(*w)
        self.p_sym = ca.vertcat(tp, e0)
        self.n_p = 1 + N_EQ
        #: (N,) each stage's task residual ``|e_i - c_i e_0|_inf`` (its slack's size when soft)
        self.task_sym = ca.vertcat(*[ca.mmax(ca.fabs(res[:, i])) for i in range(N)])
        U = ca.horzcat(*Us)
        self.f_sym = (-ca.sum2(phi) / (N * self.scale)
                      + ca.sum2(ca.DM(reg).T @ (U * U)) / N)
        if soft:
            self.f_sym += self.slack / N * ca.sum1(ca.sum2(S))
        self.g_sym = ca.vertcat(*g)
        self.nlp = {"x": self.w_sym, "p": self.p_sym, "f": self.f_sym, "g": self.g_sym}
        self.nw, self.ng = pos, (nq + N_EQ) * N
        # index maps
        self.iq, self.iu = np.array(iq), np.array(iu)  # (N+1, n), (N, n)
        #: (N, 10) the slack [s+; s-] of stages 1..N (no columns when hard)
        self.isl = np.array(isl, dtype=np.intp).reshape(N, 2 * N_EQ if soft else 0)
        idyn, ieq, pos = [], [], 0
        for i in range(N):
            idyn.append(np.arange(pos, pos + nq))
            pos += nq
            if i > 0:
                ieq.append(np.arange(pos, pos + N_EQ))
                pos += N_EQ
        ieq.append(np.arange(pos, pos + N_EQ))
        self.idyn, self.ieq = np.array(idyn), np.array(ieq)  # (N, n), (N, 5)
        # the multipliers lam = [lam_x; lam_g] by rows of the shift: the states' bound
        # multipliers (N+1 rows), and per stage [controls' bounds, dynamics, tasks, the slack's
        # bounds] (N rows; stage i's tasks and slack are those at its end, q_{i+1})
        self.lam_rows_q = self.iq  # (N+1, n)
        self.lam_rows_u = np.hstack([self.iu, self.nw + self.idyn, self.nw + self.ieq,
                                     self.isl])  # (N, 2n+5 [+10])
        self._neg_qd_max = -np.asarray(problem.qd_max, dtype=float)
        # constant bounds; q_0 and qd_0 are set per tick
        pb = problem
        self.lbx = np.empty(self.nw)
        self.ubx = np.empty(self.nw)
        self.lbx[self.iq] = pb.q_min
        self.ubx[self.iq] = pb.q_max
        self.lbx[self.iu] = -pb.qd_max
        self.ubx[self.iu] = pb.qd_max
        self.lbx[self.isl] = 0.0
        self.ubx[self.isl] = np.inf
        self.post_function = self._post_function()
        self._post: Any = None
        qs, ts = ca.SX.sym("q", nq), ca.SX.sym("t")
        self.error_function = ca.Function(
            "mpc_task_error", [qs, ts], [ca.densify(self.stage(qs, ts)[0])], ["q", "t"], ["e"])
        self._error: Any = None

    def _post_function(self) -> ca.Function:
        """``(w, p, lam_g, lam_x, lbx, ubx) -> (x, clipped, primal, dual, compl, plan, task1, task)``.

        ``x``: the command qd_0 clipped into [lbx, ubx] of qd_0 (the tick box Omega) and
        ``clipped`` how far (inf-norm); the KKT residuals of the scaled NLP with the
        Lagrangian gradient ``grad f + J_g' lam_g + lam_x`` by CasADi's AD of the NLP itself
        (CasADi's sign convention): primal = max(|g|_inf, bound violation), dual = its
        inf-norm, compl = ``max_i |lam_x,i| * slack_i`` (slack to the bound lam_x,i pushes on);
        ``plan`` = the primal residual of the dynamics rows and the bounds only (how far w is
        from being a motion of the robot at all, whatever its tasks); ``task1`` and ``task``:
        the task contraction's residual ``|e_i - c_i e_0|_inf`` at stage 1 (the command's own
        tick) and over all stages (with slack: how far the plan violates its tasks; hard:
        part of ``primal``).
        """
        nw, ng, nq = self.nw, self.ng, self.problem.robot.nq
        w, p = self.w_sym, self.p_sym
        lg, lx = ca.MX.sym("lam_g", ng), ca.MX.sym("lam_x", nw)
        lb, ub = ca.MX.sym("lbx", nw), ca.MX.sym("ubx", nw)
        g = self.g_sym
        grad = ca.gradient(self.f_sym + ca.dot(lg, g), w) + lx
        primal = ca.fmax(ca.mmax(ca.fabs(g)),
                         ca.fmax(ca.mmax(ca.fmax(w - ub, 0)), ca.mmax(ca.fmax(lb - w, 0))))
        # distance to the bound lam_x pushes on (finite: a slack variable has no upper bound)
        slack = ca.fmin(ca.if_else(lx > 0, ub - w, w - lb), 1e12)
        u0 = w[nq:2 * nq]
        x = ca.fmin(ca.fmax(u0, lb[nq:2 * nq]), ub[nq:2 * nq])
        bound = ca.fmax(ca.mmax(ca.fmax(w - ub, 0)), ca.mmax(ca.fmax(lb - w, 0)))
        dyn = ca.fmax(ca.mmax(ca.fabs(g[self.idyn.ravel().tolist()])), bound)
        outs = [x, ca.mmax(ca.fabs(x - u0)), primal, ca.mmax(ca.fabs(grad)),
                ca.mmax(ca.fabs(lx) * ca.fabs(slack)), dyn, self.task_sym[0],
                ca.mmax(self.task_sym)]
        return ca.Function("mpc_post", [w, p, lg, lx, lb, ub], [ca.densify(o) for o in outs],
                           ["w", "p", "lam_g", "lam_x", "lbx", "ubx"],
                           ["x", "clipped", "primal", "dual", "compl", "plan", "task1", "task"])

    def errors_into(self, q: np.ndarray, t: float, p: np.ndarray) -> None:
        """Write the NLP parameters ``p = [t; e_0]`` at the measured (q, t) into ``p`` (6,).

        ``e_0 = [f1(q) - X_d(t); E_rcm^tangent(q)]``: the task errors the plan contracts.
        """
        if self._error is None:
            from toolkit.core.cache import FastFunction

            self._error = FastFunction(self.error_function, compile=self.compiled)
        p[0] = t
        p[1:] = self._error(q, t)["e"]

    def parameters(self, q: np.ndarray, t: float) -> np.ndarray:
        """The NLP parameters ``[t; e_0]`` (6,) at the measured (q, t) (a new array)."""
        p = np.empty(self.n_p)
        self.errors_into(np.asarray(q, dtype=float), float(t), p)
        return p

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
        """The NLP point from states (N+1, n) and controls (N, n) (slack 0)."""
        w = np.zeros(self.nw)
        w[self.iq] = Q
        w[self.iu] = U
        return w

    def initial_guess(self, q: np.ndarray, t: float) -> np.ndarray:
        """A pointwise-feasible w: each q_i is the projection of q_{i-1} onto the path at its knot."""
        pb = self.problem
        st = StageFunctions(pb, self.objective)
        Q = np.empty((self.N + 1, pb.robot.nq))
        Q[0] = q
        Xd = pb.trajectory.sample(t + self.tau)
        for i in range(1, self.N + 1):
            Q[i] = project_to_constraints(st, Q[i - 1], Xd[i], pb.q_min, pb.q_max, 20)[0]
        return self.pack(Q, self.controls(Q))

    def controls(self, Q: np.ndarray) -> np.ndarray:
        """State differences / stage lengths, clipped to the velocity bounds, (N, n)."""
        qd = self.problem.qd_max
        return np.clip(np.diff(Q, axis=0) / self.hs[:, None], -qd, qd)

    def shift_into(self, plan: Plan, q: np.ndarray, t: float, w: np.ndarray, lam: np.ndarray,
                   lbx: np.ndarray, ubx: np.ndarray) -> None:
        """Write the warm start from ``plan`` shifted to time t with q_0 = q, and the bounds.

        ``w`` (nw,), ``lam = [lam_x; lam_g]`` (nw + ng,), ``lbx, ubx`` (nw,) are overwritten
        (lbx, ubx only at q_0 and qd_0: their other entries must hold :attr:`lbx`/:attr:`ubx`).
        """
        pb, n = self.problem, self.problem.robot.nq
        s = t - plan.t0
        knots = self.tau + s  # the new knots on the old plan's time axis (its knots: tau)
        i0, i1, fr = _interp_weights(self.tau, knots, extrapolate=True)
        Qp = plan.q
        Q = Qp[i0] * (1 - fr) + Qp[i1] * fr  # linear; past the end: last velocity
        # the plan translated to start at the measured q (its velocities kept), not bent there
        Q += q - Q[0]
        # np.clip's semantics (max, then min), without its per-call overhead
        np.maximum(Q, pb.q_min, out=Q)
        np.minimum(Q, pb.q_max, out=Q)
        Q[0] = q
        U = np.diff(Q, axis=0)
        U /= self.hs[:, None]
        np.maximum(U, self._neg_qd_max, out=U)
        np.minimum(U, pb.qd_max, out=U)
        self.set_bounds(q, lbx, ubx)
        np.maximum(U[0], lbx[n:2 * n], out=U[0])
        np.minimum(U[0], ubx[n:2 * n], out=U[0])
        w[self.iq] = Q
        w[self.iu] = U
        lp = plan.lam if plan.lam is not None else np.concatenate([plan.lam_x, plan.lam_g])
        stages = _interp_weights(self.tau[:-1], self.tau[:-1] + s)  # stages by their start
        for rows, (j0, j1, f) in ((self.lam_rows_q, _interp_weights(self.tau, knots)),
                                  (self.lam_rows_u, stages)):
            lam[rows] = lp[rows[j0]] * (1 - f) + lp[rows[j1]] * f
        if self.isl.size:  # the slack, shifted as its stage's multipliers are
            (j0, j1, f), sl = stages, self.isl
            w[sl] = plan.w[sl[j0]] * (1 - f) + plan.w[sl[j1]] * f

    def shifted(self, plan: Plan, q: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Warm start (w, lam_g, lam_x) from ``plan`` shifted to time t with q_0 = q."""
        w, lam = np.empty(self.nw), np.empty(self.nw + self.ng)
        lbx, ubx = self.lbx.copy(), self.ubx.copy()
        self.shift_into(plan, np.asarray(q, float), float(t), w, lam, lbx, ubx)
        return w, lam[self.nw:], lam[:self.nw]

    def residuals(self, w: np.ndarray, p: np.ndarray, lam_g: np.ndarray, lam_x: np.ndarray,
                  lbx: np.ndarray, ubx: np.ndarray) -> tuple[float, float, float]:
        """(primal, dual, complementarity) of the scaled NLP at (w, lam_g, lam_x), parameters p.

        One call of the compiled :meth:`_post_function` (the Lagrangian gradient
        ``grad f + J_g' lam_g + lam_x`` by CasADi's AD of this NLP).
        """
        if self._post is None:
            from toolkit.core.cache import FastFunction

            self._post = FastFunction(self.post_function, compile=self.compiled)
        o = self._post(w, p, lam_g, lam_x, lbx, ubx)
        return float(o["primal"]), float(o["dual"]), float(o["compl"])


def task_gains(problem: Problem, gains: Any, h: float) -> tuple[float, float]:
    """The contraction gains ``(k1, k2)`` [1/s]: ``gains`` or the problem's tick gains.

    Raises:
        OptionError: not two finite gains with ``0 < k h <= 1`` (a factor 1 - k h in [0, 1)).
    """
    if gains is None:
        w = problem.qp_params
        gains = (w.k1, w.k2 if w.k2 is not None else w.k1)
    try:
        k = np.broadcast_to(np.asarray(gains, dtype=float), (2,))
    except (TypeError, ValueError) as e:
        raise OptionError(f"task gains must be a number or two numbers [1/s], got {gains!r}") from e
    if not (np.all(np.isfinite(k)) and np.all(k > 0) and np.all(k * h <= 1.0 + 1e-12)):
        raise OptionError(f"task gains must satisfy 0 < k stage_dt <= 1 (stage_dt = {h:g} s), "
                          f"got {gains!r}")
    return float(k[0]), float(k[1])


def _interp_weights(x: np.ndarray, y: np.ndarray, extrapolate: bool = False
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices and weights of linear interpolation of rows at ``x`` (K,) to the times ``y``.

    Row ``k`` of the result is ``A[j0] * (1 - f) + A[j1] * f``; ``f`` is clamped to [0, 1]
    unless ``extrapolate`` (then past the last row: the last interval's slope).
    """
    K = x.shape[0]
    if K < 2:
        z = np.zeros(y.shape[0], dtype=np.intp)
        return z, z, np.zeros((y.shape[0], 1))
    j0 = np.searchsorted(x, y, side="right") - 1
    np.clip(j0, 0, K - 2, out=j0)
    j1 = j0 + 1
    f = (y - x[j0]) / (x[j1] - x[j0])
    np.maximum(f, 0.0, out=f)
    if not extrapolate:
        np.minimum(f, 1.0, out=f)
    return j0, j1, f[:, None]
