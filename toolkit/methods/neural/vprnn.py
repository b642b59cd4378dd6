"""VPRNN of the paper (eqs. 26-29) in three integrations, and its bound-aware variant.

The network drives the error ``delta = W z - l`` of the paper-form system (25) with the
varying-parameter law (27) ``d delta / dt = -beta exp(tau(t)) phi(delta)``, ``phi`` the
per-component saturation (28) with bounds ``delta_lo < 0 < delta_hi``. ``tau`` is the
network clock (option ``clock``): ``run`` (tau = t, the run's time, as in the paper),
``cap`` (tau = min(t, t_cap)) or ``reset`` (tau = t mod reset_period).

Methods registered here:

* ``vprnn`` (:class:`VPRNN`), the **exact discrete scheme**. Because phi does not depend on
  time, the law (27) is a time-reparametrised autonomous ODE: with the integrated gain
  ``G(t1, t2) = beta * int_{t1}^{t2} exp(tau(s)) ds`` every component follows
  ``d delta / dG = -phi(delta)``, whose solution is closed form
  (:func:`~toolkit.methods.neural.network.delta_update`):
  linear region ``delta(G) = delta_1 exp(-G)``; above ``delta_hi`` a linear decrease
  ``delta_1 - delta_hi G`` until the bound is reached at ``G* = (delta_1 - delta_hi) /
  delta_hi``, then ``delta_hi exp(-(G - G*))`` (mirror image below ``delta_lo``). Each tick
  the scheme advances delta exactly and solves ``W_k z_k = l_k + delta_k``; q_dot = z[:7].
  This is exact for (27) at the tick instants whatever W(t) does in between: no step-size
  restriction, however large ``beta exp(t)`` grows.
* ``vprnn-ode`` (:class:`VPRNNOde`), the **continuous reference**: (29) coupled with
  ``dq/dt = z[:7]`` (state ``[q, z]``), integrated over each tick by CVODES (BDF, exact
  Jacobians by CasADi AD). The simulator integrates q by explicit Euler with the q_dot a
  method returns, so this method returns the **tick-average** velocity
  ``(q(t_{k+1}) - q(t_k)) / dt`` of the integrated trajectory: the simulator's q then
  reproduces the integrator's q at every tick (to rounding).
* ``vprnn-euler`` (:class:`VPRNNEuler`), **naive explicit Euler** of (29) at the tick dt:
  ``z_{k+1} = z_k + dt W^{-1} (-W_dot z_k + l_dot - beta exp(tau) phi(W z_k - l))``. The error
  then obeys ``delta_{k+1} ~ delta_k - g_k phi(delta_k)`` with ``g_k = beta exp(tau_k) dt``,
  unstable once g_k > 2, i.e. after ``t = ln(2 / (beta dt))`` (0.69 s for beta = 1e3,
  dt = 1 ms). Kept to show that failure; nothing is capped: ticks whose error ``|W z - l|``
  exceeds ``ok_tol`` get status ``inaccurate``, non-finite ones ``nan`` (q_dot = 0).
* ``vprnn-bounded`` (:class:`VPRNNBounded`): the exact VPRNN, then, when its q_dot leaves
  the joint-limit box Omega, the **saturation-in-the-null-space** correction of Flacco,
  De Luca & Khatib (2012): the most violating joint is clamped to its bound and the
  equality tasks (tracking, RCM) with the QP objective re-solved exactly (KKT system of the
  reduced QP restricted to the free joints), repeated until q_dot is inside Omega (at most
  7 clamps). The re-solve uses the network's *current* system: the reduced QP with the data
  ``c_eff = -(P x_v + A^T y_v)``, ``b_eff = A x_v`` for which the VPRNN's (x_v, y_v) is exact;
  these equal c, b once delta has decayed, and keep the start transient the network's.
  Inside Omega it returns exactly the VPRNN's q_dot. Clamps are never released,
  so the result can differ from the box-constrained QP optimum when a clamped joint's box
  multiplier has the wrong sign; the KKT residuals (with the implied box duals) show it.
  On a tick whose tasks no q_dot in Omega meets, the command is the least-squares
  relaxation anchored at the previous command, as the QP families' fallback (a joint the
  tasks barely see, a tool roll, would otherwise be clamped at +-qd_max by the sign of a
  rounding-level term, tick after tick: :mod:`toolkit.methods.neural.saturation`).

W_dot and l_dot are the exact total derivatives of :class:`toolkit.tickqp.TickQPSymbols`
(forward-mode AD; l_dot contains the path acceleration). With the ``paper`` RCM form W is
singular on the shaft (DESIGN §2.2): the linear solves are then done in the minimum-norm
least-squares sense (``singular="lstsq"``, numpy/LAPACK gelsd) or Tikhonov-regularised
(``singular="tikhonov"``, ``(W^T W + eps I) z = W^T r``); the metadata says which.

The shared pieces (:class:`~toolkit.methods.neural.network.Clock`,
:func:`~toolkit.methods.neural.network.delta_update`, :func:`~toolkit.methods.neural.network.solve_w`,
:class:`~toolkit.methods.neural.network.FastVPRNNTick`) live in :mod:`toolkit.methods.neural.network`, the
tick data in :class:`toolkit.tickqp.PaperFormEvaluator`, the KKT residuals in :mod:`toolkit.tickqp.reduced`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

from toolkit.core.exceptions import OptionError
from toolkit.core.params import WEIGHT_KEYS, RcmForm
from toolkit.methods.base import Method, Status, TickSolution, check_options
from toolkit.methods.neural.network import (
    DAMPING_EPS,
    DAMPING_MAX,
    Clock,
    FastVPRNNTick,
    damp_w,
    damp_w_dot,
    damped_w_sx,
    damping_rho2,
    delta_update,
    phi,
    solve_w,
)
from toolkit.methods.neural.saturation import EQ_TOL, saturate_in_null_space
from toolkit.problem import Problem
from toolkit.tickqp import PaperFormEvaluator, ReducedQP

SINGULAR_MODES = ("lstsq", "tikhonov")


# ---------------------------------------------------------------------------- methods
_COMMON = {
    "beta": None, "delta_lo": -1.0, "delta_hi": 1.0, "clock": "run",
    "t_cap": 5.0, "reset_period": 1.0, "z0": None, "singular": "lstsq", "tikhonov_eps": 1e-9,
    "kkt": True, "compile": True, "fast": True,
    "damping_eps": DAMPING_EPS, "damping_max": DAMPING_MAX,
}


class _PaperNetwork(Method):
    """Common set-up of the networks on the paper form W z = l."""

    dry_tick = True  # prepare() runs one tick before t = 0 (compiled code built or loaded)

    has_kkt = True
    extra_defaults: dict[str, Any] = {}
    derivatives = False

    def __init__(self, problem: Problem, **options: Any):
        opts = check_options(self.name, options, {**_COMMON, **self.extra_defaults})
        super().__init__(problem, **options)
        self.opts = opts
        self.rcm_form = problem.rcm_form
        if opts["singular"] not in SINGULAR_MODES:
            raise OptionError(f"singular must be one of {', '.join(SINGULAR_MODES)}")
        beta = problem.qp_params.beta if opts["beta"] is None else opts["beta"]
        self.beta = float(beta)
        self.lo = float(opts["delta_lo"])
        self.hi = float(opts["delta_hi"])
        if not (self.lo < 0.0 < self.hi):
            raise OptionError("saturation bounds need delta_lo < 0 < delta_hi")
        self.clock = Clock(opts["clock"], opts["t_cap"], opts["reset_period"])
        self.damping_eps = float(opts["damping_eps"])
        self.damping_max = float(opts["damping_max"])
        if not (self.damping_eps > 0 and self.damping_max >= 0):
            raise OptionError("damping_eps must be positive and damping_max non-negative [m]")
        self.tick = PaperFormEvaluator(problem, derivatives=self.derivatives,
                              compile=opts["compile"])
        self.N = self.tick.N
        self.sl = self.tick.sym.z_slices
        self._h4 = float(self.tick.p[self.tick.sym.layout.weights][4])
        self.dt = problem.dt
        self.reset(problem.q0)

    def _z0(self) -> np.ndarray:
        z0 = self.opts["z0"]
        if z0 is None:
            return np.zeros(self.N)
        z0 = np.asarray(z0, dtype=float).ravel()
        if z0.shape != (self.N,):
            raise OptionError(f"z0 must have {self.N} entries for the {self.rcm_form} form")
        return z0.copy()

    def reset(self, q0: np.ndarray) -> None:
        """Clear the network state (z = z0)."""
        self.z = self._z0()
        self.delta: np.ndarray | None = None
        self.t_prev: float | None = None

    def _solve(self, W: np.ndarray, r: np.ndarray) -> np.ndarray:
        return solve_w(W, r, self.rcm_form, self.opts["singular"], self.opts["tikhonov_eps"])

    def _damped(self, W: np.ndarray) -> tuple[np.ndarray, float]:
        """The damped W of the network's law (:func:`~toolkit.methods.neural.network.damp_w`) and rho^2.

        ``rho^2 = 0`` (W itself, not a copy) while J_T's singular-value estimate is above
        ``damping_eps``, i.e. everywhere but near a singularity.
        """
        if self.damping_max == 0.0 or not np.all(np.isfinite(W)):
            return W, 0.0
        l3, ps = self.sl["lambda3"], self.sl["psi"]
        rho2 = damping_rho2(W[l3, ps][:3, :3], self.damping_eps, self.damping_max)
        return damp_w(W, rho2, self.sl, self._h4), rho2

    def _paper_data(self, q: np.ndarray, t: float) -> tuple[dict, np.ndarray, np.ndarray, float, float]:
        """The tick's paper-form data at (q, t): ``(d, W damped, l, rho^2, build time [s])``."""
        t0 = time.perf_counter()
        d = self.tick(q, t)
        W, rho2 = self._damped(d["W"])
        return d, W, d["l"], rho2, time.perf_counter() - t0

    def _finish(self, d: dict[str, np.ndarray], z: np.ndarray, extras: dict[str, Any],
                t_build: float, t_solve: float, status: Status = Status.OK) -> TickSolution:
        x = z[:self.nq].copy()
        if not np.all(np.isfinite(z)):
            return TickSolution(x=np.zeros(self.nq), status=Status.NAN, build_time=t_build,
                                solve_time=t_solve, extras={**extras, "error": "non-finite z"})
        sol = TickSolution(x=x, status=status, build_time=t_build, solve_time=t_solve,
                           extras=extras)
        if self.opts["kkt"]:
            # The paper form's lambda1, lambda2 are the equality multipliers with
            # L = f - lambda^T (A x - b): qpsolvers' y = -[lambda1; lambda2].
            y = -np.concatenate([z[self.sl["lambda1"]], z[self.sl["lambda2"]]])
            pr, du, gap, zb = ReducedQP.from_outputs(d).implied_residuals(x, y)
            sol.y, sol.z_box = y, zb
            sol.primal_residual, sol.dual_residual, sol.duality_gap = pr, du, gap
        return sol

    def meta(self) -> dict[str, Any]:
        """Parameters, RCM form, singular-W handling and clock policy."""
        m = super().meta()
        sing = ("none: W is full rank (LU solve)" if self.rcm_form is RcmForm.TANGENT else
                ("W singular on the shaft: minimum-norm least squares (LAPACK gelsd)"
                 if self.opts["singular"] == "lstsq" else
                 f"W singular on the shaft: Tikhonov (W^T W + {self.opts['tikhonov_eps']:g} I)"))
        m.update({
            "rcm_form": self.rcm_form.value,
            "weights": {k: getattr(self.problem.qp_params, k) for k in WEIGHT_KEYS},
            "beta": self.beta, "delta_lo": self.lo, "delta_hi": self.hi,
            "singular_W": sing,
            "singular_J": {
                "damping_eps": self.damping_eps, "damping_max": self.damping_max,
                "law": "J J^T -> J J^T + rho^2 I in K and J q_dot + rho^2 lambda1 = v_d + "
                       "delta3 (tracking rows), rho^2 = (1 - s^2/eps^2) rho_max^2 if s < eps "
                       "else 0, s^2 = det(J J^T) / c2(J J^T) (estimate of sigma_min(J_T)^2)"
                       if self.damping_max > 0 else "none (damping_max = 0: the paper's law)"},
            "clock_policy": self.clock.meta(self.beta, self.dt, self.problem.duration),
            "z0": "zeros" if self.opts["z0"] is None else "given",
            "kkt": "reduced-QP residuals at q_dot, y = -[lambda1; lambda2], implied box duals"
            if self.opts["kkt"] else None,
            "enforces_limits": False,
        })
        return m


class VPRNN(_PaperNetwork):
    """VPRNN, exact discrete scheme (see the module docstring).

    Options: ``rcm_form`` (default the problem's), ``beta`` (default Table I 1e3),
    ``delta_lo``/``delta_hi`` saturation bounds of (28) (default -1, +1: the paper gives no
    values; +-1 makes the saturation act during the start transient), ``clock`` (``run``,
    ``cap``, ``reset``) with ``t_cap`` (5 s) and ``reset_period`` (1 s), ``z0`` initial
    network state (default zeros; defines delta_0 = W_0 z0 - l_0), ``singular``
    (``lstsq``/``tikhonov``) and ``tikhonov_eps`` for the paper form, ``kkt`` (fill the
    reduced QP's KKT residuals), ``compile``, ``fast`` (default True: tangent-form ticks
    after the first run as one compiled call, :class:`FastVPRNNTick`; False: the clear
    numpy path on the dense W, also used for the paper form and the first tick).

    Per-tick extras: ``delta`` (N,), ``delta_norm``, ``V`` = 1/2 delta^T delta, ``gain``
    (integrated gain G of the tick), ``solve_residual`` ``|W z - l - delta|``.
    """

    name = "vprnn"

    def __init__(self, problem: Problem, **options: Any):
        super().__init__(problem, **options)
        self._fast: FastVPRNNTick | None = None  # the compiled tick, built at first use
        self._lam = slice(self.sl["lambda1"].start, self.sl["lambda2"].stop)  # z's task duals

    def _gain(self, t1: float, t2: float) -> float:
        return self.beta * self.clock.integral(t1, t2)

    def _fast_tick(self) -> FastVPRNNTick | None:
        if not (self.opts["fast"] and self.rcm_form is RcmForm.TANGENT):
            return None
        if self._fast is None:
            self._fast = FastVPRNNTick(self.problem, compile=self.opts["compile"],
                                       damping_eps=self.damping_eps,
                                       damping_max=self.damping_max)
        return self._fast

    def _step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        fast = self._fast_tick()
        if fast is not None and self.delta is not None and self.t_prev is not None:
            return self._step_fast(fast, t, q)
        return self._step_clear(k, t, q)

    def floor_calls(self, q: np.ndarray, t: float) -> dict[str, Any]:
        """The bench floor: the one compiled call of the fast tick at (q, t)."""
        fast = self._fast_tick()
        if fast is None or self.delta is None or self.t_prev is None:
            return {}
        d, G = self.delta.copy(), self._gain(self.t_prev, t)
        return {"compiled_tick": lambda: fast(q, t, d, G, self.lo, self.hi)}

    def _step_fast(self, fast: FastVPRNNTick, t: float, q: np.ndarray) -> TickSolution:
        """Fast path: one compiled call (closed form, structured solve, KKT residuals, checks).

        The call also returns z in its block order, V, the finiteness check sum(z) + V, the
        joint-box violation and ``|A q_dot - b|``: the Python here only copies and reads
        scalars.
        """
        t0 = time.perf_counter()
        G = self._gain(self.t_prev, t)  # type: ignore[arg-type]
        o = fast(q, t, self.delta, G, self.lo, self.hi)  # type: ignore[arg-type]
        t1 = time.perf_counter()
        self.delta = delta = o["delta"].copy()
        self.t_prev = t
        z = self.z
        z[:] = o["z"]
        V = float(o["V"])
        extras = {"delta": delta, "delta_norm": math.sqrt(2.0 * V), "V": V, "gain": G,
                  "path": "fast"}
        # chk = sum(z) + V is finite iff every block of z and delta is
        if not math.isfinite(float(o["chk"])):
            extras["error"] = "non-finite z"
            return TickSolution(x=np.zeros(self.nq), status=Status.NAN, solve_time=t1 - t0,
                                extras=extras)
        sol = TickSolution(x=z[:self.nq].copy(), status=Status.OK, solve_time=t1 - t0,
                           extras=extras, box_violation=float(o["box_viol"]))
        if self.opts["kkt"]:
            sol.y = -z[self._lam]  # [lambda1; lambda2]: qpsolvers' y = -lambda
            sol.z_box = o["z_box"].copy()
            sol.primal_residual = float(o["primal"])
            sol.dual_residual = float(o["dual"])
            sol.duality_gap = float(o["gap"])
        extras["eq_residual"] = float(o["eq_res"])
        return sol

    def _step_clear(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        """Clear path: the paper form's dense W z = l + delta with numpy."""
        d, W, l, rho2, t_build = self._paper_data(q, t)  # noqa: E741 - the paper's l
        t1 = time.perf_counter()
        if self.delta is None or self.t_prev is None:
            delta = W @ self.z - l
            G = 0.0
        else:
            G = self._gain(self.t_prev, t)
            delta = delta_update(self.delta, G, self.lo, self.hi)
        z = self._solve(W, l + delta)
        t2 = time.perf_counter()
        self.delta, self.t_prev, self.z = delta, t, z
        V = 0.5 * float(delta @ delta)
        extras = {"delta": delta.copy(), "delta_norm": math.sqrt(2.0 * V), "V": V, "gain": G,
                  "solve_residual": float(np.linalg.norm(W @ z - l - delta)), "rho2": rho2}
        return self._finish(d, z, extras, t_build, t2 - t1)


class VPRNNEuler(_PaperNetwork):
    """VPRNN (29) by naive explicit Euler at the tick dt, kept to show its failure.

    Options as :class:`VPRNN` plus ``ok_tol``: ticks whose error ``|W z - l|_inf`` exceeds it
    get status ``inaccurate`` (default 1e-6). Extras: ``delta`` (actual ``W z - l``),
    ``delta_norm``, ``V``, ``stability_factor`` ``g = beta exp(tau) dt`` (unstable above 2).
    """

    name = "vprnn-euler"
    derivatives = True
    extra_defaults = {"ok_tol": 1e-6}

    def _step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        t0 = time.perf_counter()
        z = self.z
        if not np.all(np.isfinite(z)):
            return TickSolution(x=np.zeros(self.nq), status=Status.NAN,
                                extras={"error": "network state diverged to non-finite values"})
        d = self.tick(q, t, z[:self.nq])
        W, rho2 = self._damped(d["W"])
        l, ld = d["l"], d["l_dot"]  # noqa: E741
        Wd = damp_w_dot(d["W_dot"], rho2, self.sl, self._h4)
        t1 = time.perf_counter()
        delta = W @ z - l
        gain = self.beta * math.exp(self.clock.tau(t))
        with np.errstate(all="ignore"):
            zdot = self._solve(W, -Wd @ z + ld - gain * phi(delta, self.lo, self.hi))
            self.z = z + self.dt * zdot
        t2 = time.perf_counter()
        with np.errstate(all="ignore"):
            V = 0.5 * float(delta @ delta)
        extras = {"delta": delta.copy(),
                  "delta_norm": math.sqrt(2.0 * V) if math.isfinite(V) else V,
                  "V": V, "stability_factor": gain * self.dt, "rho2": rho2}
        err = float(np.max(np.abs(delta))) if np.all(np.isfinite(delta)) else float("inf")
        status = Status.OK if err <= self.opts["ok_tol"] else Status.INACCURATE
        return self._finish(d, z, extras, t1 - t0, t2 - t1, status)

    def meta(self) -> dict[str, Any]:
        """As VPRNN, plus the stability condition of explicit Euler."""
        m = super().meta()
        m["integration"] = ("explicit Euler of (29) at the tick dt; unstable when "
                            "beta exp(tau) dt > 2; "
                            "status inaccurate when |W z - l|_inf > ok_tol")
        return m


class VPRNNBounded(VPRNN):
    """Exact VPRNN followed by the saturation-in-the-null-space correction (see module doc).

    Extras as :class:`VPRNN` plus ``n_clamped``, ``eq_residual`` (``|A x - b_eff|_inf`` of
    the corrected q_dot) and ``relaxed`` (the tick was infeasible: the anchored relaxation was
    commanded). Status ``inaccurate`` when the clamped joints leave the equality tasks
    unsatisfiable (``eq_residual`` > :data:`~toolkit.methods.neural.saturation.EQ_TOL`).
    """

    name = "vprnn-bounded"
    extra_defaults = {"max_clamps": 7}
    _qpbuf: Any = None
    _last_x: np.ndarray | None = None

    def reset(self, q0: np.ndarray) -> None:
        """As VPRNN; forget the last command (the anchor of the relaxation)."""
        super().reset(q0)
        self._last_x = None

    def _step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        sol = self._bounded_step(k, t, q)
        self._last_x = sol.x.copy() if sol.x is not None else None
        return sol

    def _bounded_step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        sol = super()._step(k, t, q)
        if sol.status is not Status.OK:
            return sol
        if self._qpbuf is None:  # the reduced QP alone: one small compiled call into buffers
            from toolkit.tickqp import ReducedQPEvaluator

            self._qpbuf = ReducedQPEvaluator(self.problem, compile=bool(self.opts["compile"]))
            self._qpbuf.p[:] = self.tick.p  # the network's own weights
        x = sol.x
        tol = 1e-12
        v = sol.box_violation  # the compiled tick's check (fast path), else computed here
        if v is not None and v <= tol:
            sol.extras["n_clamped"] = 0  # eq_residual: the compiled tick's |A x - b|
            return sol
        P, c, A, b, lb, ub = self._qpbuf.reduced_qp(q, t)  # views, overwritten only by the next tick
        viol = np.maximum(x - ub, lb - x)
        if np.all(viol <= tol):
            sol.extras.update(n_clamped=0, eq_residual=float(np.max(np.abs(A @ x - b))))
            return sol
        sol.box_violation = None  # x changes below: Method.step checks the corrected one
        t0 = time.perf_counter()
        # The network's current linear system is the KKT system of the reduced QP with the
        # shifted data c_eff, b_eff for which (x_v, y_v) is exact (= c, b once delta = 0).
        y_v = -np.concatenate([self.z[self.sl["lambda1"]], self.z[self.sl["lambda2"]]])
        c_eff = -(P @ x + A.T @ y_v)
        b_eff = A @ x
        xc, y, n_clamped, eq_res, relaxed = saturate_in_null_space(
            P, c_eff, A, b_eff, lb, ub, x, y_v, int(self.opts["max_clamps"]), self._last_x)
        sol.x = xc
        sol.solve_time += time.perf_counter() - t0
        sol.extras.update(n_clamped=n_clamped, eq_residual=eq_res, relaxed=relaxed)
        if eq_res > EQ_TOL:
            sol.status = Status.INACCURATE
        if self.opts["kkt"] and relaxed:  # no multipliers belong to the relaxation
            sol.primal_residual = float(np.max(np.abs(A @ xc - b)))
            sol.y = sol.z_box = sol.dual_residual = sol.duality_gap = None
        elif self.opts["kkt"]:
            pr, du, gap, zb = ReducedQP(P, c, A, b, lb, ub).implied_residuals(xc, y)
            sol.y, sol.z_box = y, zb
            sol.primal_residual, sol.dual_residual, sol.duality_gap = pr, du, gap
        return sol

    def meta(self) -> dict[str, Any]:
        """As VPRNN, plus the limit policy."""
        m = super().meta()
        m["enforces_limits"] = True
        m["limits_policy"] = ("exact VPRNN q_dot; if outside Omega: clamp the most violating joint "
                              "to its bound and re-solve the equality tasks + QP objective "
                              "over the "
                              "free joints (saturation in the null space, Flacco et al. 2012), "
                              "repeated until inside Omega")
        return m


class VPRNNOde(_PaperNetwork):
    """VPRNN (29) with dq/dt = z[:7], integrated by CVODES (stiff BDF, exact AD Jacobians).

    The state ``[q, z]`` is integrated continuously over ``chunk`` ticks at a time (output at
    every tick instant, no solver restart at tick boundaries); the method then returns, tick
    by tick, the tick-average velocity ``(q(t_{k+1}) - q(t_k)) / dt`` of the integrated
    trajectory, so the simulator's Euler update reproduces the integrator's q. If the q the
    simulator passes differs from the integrated one (by more than 1e-9 rad), the chunk is
    recomputed from the given q. Consequently the tick time is amortised: one tick in every
    ``chunk`` carries the integration of the whole chunk (tick_us p99 >> median).

    Tangent RCM form only: with the paper form W is singular, l leaves range(W) off the shaft
    and (29) has no solution (tried with Tikhonov-regularised normal equations: CVODES
    stalls at mxstep), so construction raises :class:`OptionError`. Options as
    :class:`VPRNN` plus ``abstol`` (1e-10), ``reltol`` (1e-8), ``max_num_steps`` (100000), ``chunk`` (100);
    ``damping_max`` defaults to 0.05 here (see ``extra_defaults``).
    Extras: ``delta`` (W z - l at the tick), ``delta_norm``, ``V``, ``q_end`` (integrator's q
    at the tick end), ``integrated`` (whether this tick ran the integrator).
    """

    name = "vprnn-ode"
    #: damping_max 0.05 m (not the exact scheme's 0.001): with 0.001 the damped (29) is so
    #: stiff at an exact singularity that CVODES stops at mxstep 2 ms into the run and every
    #: later tick fails the same way; with 0.05 it integrates (the escape is slower).
    extra_defaults = {"abstol": 1e-10, "reltol": 1e-8, "max_num_steps": 100000, "chunk": 100,
                      "damping_max": 0.05}

    def __init__(self, problem: Problem, **options: Any):
        if problem.rcm_form is not RcmForm.TANGENT:
            raise OptionError(
                "vprnn-ode needs the tangent RCM form: with the paper form W is singular, "
                "l leaves range(W) off the shaft and (29) has no solution (CVODES stalls); "
                "use vprnn (exact scheme, least squares) for the paper form")
        super().__init__(problem, **options)
        sym = self.tick.sym
        s = ca.SX.sym("s")  # time since the chunk start [s]
        tk = ca.SX.sym("tk")
        tau_k = ca.SX.sym("tau_k")
        tau_cap = ca.SX.sym("tau_cap")
        qv = ca.SX.sym("qv", self.nq)
        zv = ca.SX.sym("zv", self.N)
        if self.damping_max > 0:  # the damped law; its W_dot by forward-mode AD (rho^2 included)
            rho2 = damping_rho2(sym.kin.JJt, self.damping_eps, self.damping_max)
            Wsym = damped_w_sx(sym, rho2)
            Wdsym = ca.reshape(ca.jtimes(ca.vec(Wsym), sym.q, sym.qdot), self.N, self.N)
        else:
            Wsym, Wdsym = sym.W, sym.W_dot
        W, l, Wd, ld = ca.substitute(  # noqa: E741 - the paper's l
            [Wsym, sym.l, Wdsym, sym.l_dot], [sym.q, sym.t, sym.qdot], [qv, tk + s, zv[:self.nq]])
        tau = ca.fmin(tau_k + s, tau_cap)
        ph = ca.fmin(ca.fmax(W @ zv - l, self.lo), self.hi)
        rhs = -Wd @ zv + ld - self.beta * ca.exp(tau) * ph
        zdot = ca.solve(W, rhs)  # tangent form: W is full rank
        x = ca.vertcat(qv, zv)
        par = ca.vertcat(tk, tau_k, tau_cap, sym.p)
        dae = {"x": x, "p": par, "t": s, "ode": ca.vertcat(zv[:self.nq], zdot)}
        iopts = {"abstol": float(self.opts["abstol"]), "reltol": float(self.opts["reltol"]),
                 "max_num_steps": int(self.opts["max_num_steps"])}
        self.chunk = int(self.opts["chunk"])
        if self.chunk < 1:
            raise OptionError("chunk must be a positive number of ticks")
        grid = self.dt * np.arange(1, self.chunk + 1)
        self.integrator = ca.integrator("vprnn_ode", "cvodes", dae, 0.0, grid, iopts)

    def reset(self, q0: np.ndarray) -> None:
        """Clear the network state and the integrated chunk."""
        super().reset(q0)
        self._cache: tuple[int, np.ndarray, np.ndarray] | None = None  # (k0, Q, Z)

    def _integrate(self, k: int, t: float, q: np.ndarray, z: np.ndarray) -> None:
        n = self.chunk
        if self.clock.policy == "cap":
            tau_k, tau_cap = min(t, self.clock.t_cap), self.clock.t_cap
        else:
            tau_k, tau_cap = self.clock.tau(t), 1e300
        if self.clock.policy == "reset":  # never integrate across a reset of the clock
            left = self.clock.period - tau_k
            n = max(1, min(n, int(round(left / self.dt))))
        par = np.concatenate([[t, tau_k, tau_cap], self.tick.p])
        res = self.integrator(x0=np.concatenate([q, z]), p=par)
        xf = np.asarray(res["xf"])[:, :n]
        Q = np.vstack([q, xf[:self.nq].T])
        Z = np.vstack([z, xf[self.nq:].T])
        self._cache = (k, Q, Z)

    def _step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        t0 = time.perf_counter()
        d = self.tick(q, t)
        c = self._cache
        i = -1
        if c is not None:
            i = k - c[0]
            if not (0 <= i < len(c[1]) - 1) or np.max(np.abs(c[1][i] - q)) > 1e-9:
                i = -1
        if i >= 0 and c is not None:
            z = c[2][i]
        else:
            z = self.z if c is None or not (0 <= k - c[0] < len(c[2])) else c[2][k - c[0]]
        delta = self._damped(d["W"])[0] @ z - d["l"]
        t1 = time.perf_counter()
        integrated = i < 0
        if integrated:
            self._integrate(k, t, q, z)
            i = 0
        assert self._cache is not None
        _, Q, Z = self._cache
        t2 = time.perf_counter()
        q_end, z_end = Q[i + 1], Z[i + 1]
        xavg = (q_end - q) / self.dt
        V = 0.5 * float(delta @ delta)
        extras = {"delta": delta.copy(), "delta_norm": math.sqrt(2.0 * V), "V": V,
                  "q_end": q_end.copy(), "qdot_start": z[:self.nq].copy(), "integrated": integrated}
        if not (np.all(np.isfinite(z_end)) and np.all(np.isfinite(q_end))):
            self._cache = None
            return TickSolution(x=np.zeros(self.nq), status=Status.NAN, extras=extras)
        self.z = z_end
        return self._finish(d, np.concatenate([xavg, z[self.nq:]]), extras, t1 - t0, t2 - t1)

    def meta(self) -> dict[str, Any]:
        """As VPRNN, plus the integrator settings and the returned-velocity convention."""
        m = super().meta()
        m["integration"] = {
            "integrator": "CVODES (BDF, Newton, exact AD Jacobian) on [q, z], continuous over "
                          f"chunks of {self.chunk} ticks with output at every tick",
            "abstol": self.opts["abstol"], "reltol": self.opts["reltol"],
            "returned_qdot": "tick average (q(t_k+1) - q(t_k)) / dt of the integrated q, so the "
                             "simulator's Euler update reproduces the integrator's q",
            "tick_time": "amortised: one tick per chunk carries the whole chunk's integration",
            "kkt": "at the tick-average q_dot with the multipliers z(t_k)",
        }
        return m


def methods() -> dict[str, Callable[..., Method]]:
    """The VPRNN family."""
    return {"vprnn": VPRNN, "vprnn-ode": VPRNNOde, "vprnn-euler": VPRNNEuler,
            "vprnn-bounded": VPRNNBounded}
