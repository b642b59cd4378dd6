"""Shared pieces of the neural dynamics on the paper form W z = l (eqs. 25-29).

Used by the VPRNN family (:mod:`toolkit.methods.neural.vprnn`), the baselines
(:mod:`toolkit.methods.neural.baselines`) and the batched runs (:mod:`toolkit.methods.neural.batch`):

* :class:`Clock`: the network clock tau(t) of the gain ``beta exp(tau)`` and its exact
  integral (policies ``run``, ``cap``, ``reset``);
* :func:`delta_update`: the closed-form solution of the saturated error law
  ``d delta / dG = -phi(delta)`` over an integrated gain G, on numpy arrays (the clear path,
  the only numpy version) and on CasADi SX (compiled into the fast and batched ticks; a test
  holds the two equal); :func:`phi` is the saturation (28);
* :func:`solve_w`: ``W z = r`` for the tangent form (LU) or the singular paper form
  (minimum-norm least squares or Tikhonov);
* the variable damping of the ``J J^T`` inversions at singularities of J_T
  (:func:`damping_rho2`, :func:`damp_w`, :func:`damped_w_sx`): exactly inactive away from
  them (see "Singular states" below);
* :func:`structured_solve` / :func:`structured_qdot`: ``W z = r`` in SX by the block
  structure of (25) (tangent form);
* :class:`FastVPRNNTick`: a whole exact-scheme VPRNN tick as one compiled call.

**Singular states.** (25) inverts ``J J^T`` twice: in ``K = I_3 kron J J^T`` (psi, whose
equilibrium ``vec((J J^T)^-1)`` gives ``(J <> h) psi = grad log mu``) and, through the
tracking rows ``J q_dot = v_d``, in the KKT block of q_dot. At a singularity of J_T (arm
and tool stretched, q4 = q6 = 0 on the LWR4+) both are singular: unregularised, the
commands stay finite but reach 1e3-1e9 rad/s (1.4 m tracking errors in 0.3 s). The networks
therefore use the variable damping of Maciejewski & Klein (as the null-space law's damped
inverses), switched by a singular-value estimate that the compiled tick computes in a few
products (:func:`singular_value_sq`, no SVD): ``J J^T -> J J^T + rho^2 I`` in K and soft
tracking rows ``J q_dot + rho^2 lambda_1 = v_d + delta_3`` (damped least squares; the RCM
rows stay hard), ``rho^2 = (1 - s^2 / eps^2) rho_max^2`` below ``s = eps`` (default
:data:`DAMPING_EPS` = 0.01 m, :data:`DAMPING_MAX` = 0.001 m; 0.05 m for ``vprnn-ode``)
and exactly 0 above, where the law is the paper's bit for bit. With damping psi's equilibrium is
``vec((J J^T + rho^2 I)^-1)``, i.e. ``(J <> h) psi`` is the gradient of the damped
``log det(J J^T + rho^2 I) / 2`` at fixed rho: bounded at the singularity.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from toolkit.core.cache import FastFunction, dense_function
from toolkit.core.exceptions import OptionError
from toolkit.core.params import RcmForm, Weights
from toolkit.problem import Problem
from toolkit.tickqp import param_vector, tick_qp_symbols
from toolkit.tickqp.reduced import implied_residuals_sx

CLOCKS = ("run", "cap", "reset")


# ---------------------------------------------------------------------------- clock
class Clock:
    """The network clock tau(t) of the gain ``beta exp(tau)`` and its exact integral.

    Args:
        policy: ``run`` (tau = t), ``cap`` (tau = min(t, t_cap)), ``reset``
            (tau = t mod period).
        t_cap: [s] cap of the ``cap`` policy.
        period: [s] period of the ``reset`` policy.

    Raises:
        OptionError: unknown policy or non-positive t_cap / period.
    """

    def __init__(self, policy: str = "run", t_cap: float = 5.0, period: float = 1.0):
        if policy not in CLOCKS:
            raise OptionError(f"unknown clock '{policy}'; allowed: {', '.join(CLOCKS)}")
        if not (t_cap > 0 and period > 0):
            raise OptionError("clock t_cap and reset_period must be positive [s]")
        self.policy = policy
        self.t_cap = float(t_cap)
        self.period = float(period)

    def tau(self, t: float) -> float:
        """Network clock at time t [s]."""
        if self.policy == "run":
            return t
        if self.policy == "cap":
            return min(t, self.t_cap)
        return t - self.period * math.floor(t / self.period + 1e-12)

    def integral(self, t1: float, t2: float) -> float:
        """``int_{t1}^{t2} exp(tau(s)) ds`` exactly (t2 >= t1)."""
        if t2 <= t1:
            return 0.0
        if self.policy == "run":
            return math.exp(t1) * math.expm1(t2 - t1)
        if self.policy == "cap":
            a = min(t1, self.t_cap)
            b = min(t2, self.t_cap)
            part = math.exp(a) * math.expm1(b - a) if b > a else 0.0
            return part + math.exp(self.t_cap) * max(0.0, t2 - max(t1, self.t_cap))
        # reset: split at the period boundaries
        total = 0.0
        s = t1
        while s < t2 - 1e-15:
            k = math.floor(s / self.period + 1e-12)
            end = min(t2, (k + 1) * self.period)
            ts = s - k * self.period
            total += math.exp(ts) * math.expm1(end - s)
            s = end
        return total

    def max_tau(self, duration: float) -> float:
        """Largest clock value over a run of ``duration`` [s]."""
        if self.policy == "run":
            return duration
        if self.policy == "cap":
            return min(duration, self.t_cap)
        return min(duration, self.period)

    def meta(self, beta: float, dt: float, duration: float) -> dict[str, Any]:
        """What the policy changes: the largest gain of the run and Euler's stability time."""
        tm = self.max_tau(duration)
        euler_t = math.log(2.0 / (beta * dt)) if beta * dt < 2.0 else 0.0
        return {
            "clock": self.policy,
            "t_cap": self.t_cap if self.policy == "cap" else None,
            "reset_period": self.period if self.policy == "reset" else None,
            "tau_max": tm,
            "gain_max": beta * math.exp(tm),
            "gain_max_per_tick": beta * math.exp(tm) * dt,
            "euler_unstable_after_tau": euler_t,
            "euler_ever_unstable": beta * math.exp(tm) * dt > 2.0,
            "note": "tau = t since the run start (paper)" if self.policy == "run" else
            ("tau = min(t, t_cap): the gain stops growing at beta exp(t_cap)"
             if self.policy == "cap"
             else "tau = t mod reset_period: the gain restarts at beta every period"),
        }


# ---------------------------------------------------------------------------- delta
def delta_update(d: Any, G: Any, lo: Any, hi: Any) -> Any:
    """Exact solution of ``d delta / dG = -phi(delta)`` after an integrated gain ``G`` >= 0.

    phi is the saturation (28) with bounds ``lo < 0 < hi`` (may be infinite). Per component:
    inside [lo, hi] ``delta exp(-G)``; above hi a linear decrease at unit rate times hi until
    hi is reached at ``G* = (delta - hi) / hi``, then ``hi exp(-(G - G*))``; below lo the mirror.
    With the VPRNN gain ``G = beta int_{t1}^{t2} exp(tau(s)) ds`` (:meth:`Clock.integral`);
    with a constant gain ``G = beta dt``.

    Works on numpy arrays (the clear path; ``lo``, ``hi`` scalars or (N,)) and on CasADi
    SX/MX (``if_else``; compiled into :class:`FastVPRNNTick` and :mod:`toolkit.methods.neural.batch`).

    Args:
        d: (N,) error at the start.
        G: integrated gain (scalar).
        lo: lower saturation bound (< 0; scalar or (N,)).
        hi: upper saturation bound (> 0; scalar or (N,)).
    """
    if isinstance(d, (ca.SX, ca.MX)):
        s_hi = (d - hi) / hi
        s_lo = (d - lo) / lo
        above = ca.if_else(G <= s_hi, d - hi * G, hi * ca.exp(-(G - s_hi)))
        below = ca.if_else(G <= s_lo, d - lo * G, lo * ca.exp(-(G - s_lo)))
        inside = d * ca.exp(-G)
        return ca.if_else(d > hi, above, ca.if_else(d < lo, below, inside))
    d = np.asarray(d, dtype=float)
    out = d * math.exp(-G)
    up = d > hi
    dn = d < lo
    if not (up.any() or dn.any()):
        return out
    lo = np.broadcast_to(np.asarray(lo, dtype=float), d.shape)
    hi = np.broadcast_to(np.asarray(hi, dtype=float), d.shape)
    if np.any(up):
        du, hu = d[up], hi[up]
        gs = (du - hu) / hu
        out[up] = np.where(G <= gs, du - hu * G, hu * np.exp(-(G - gs)))
    if np.any(dn):
        dd, ld = d[dn], lo[dn]
        gs = (dd - ld) / ld
        out[dn] = np.where(G <= gs, dd - ld * G, ld * np.exp(-(G - gs)))
    return out


def phi(d: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float) -> np.ndarray:
    """The saturation activation (28)."""
    return np.minimum(np.maximum(d, lo), hi)


def solve_w(W: np.ndarray, r: np.ndarray, form: RcmForm, singular: str, eps: float) -> np.ndarray:
    """Solve ``W z = r``.

    LU for the full-rank tangent form; for the paper form minimum-norm least squares
    (``lstsq``) or Tikhonov ``(W^T W + eps I) z = W^T r`` (``tikhonov``). ``W`` is the
    (damped, :func:`damp_w`) matrix of the network's law.
    """
    if form is RcmForm.TANGENT:
        return np.linalg.solve(W, r)
    if singular == "lstsq":
        return np.linalg.lstsq(W, r, rcond=None)[0]
    return np.linalg.solve(W.T @ W + eps * np.eye(W.shape[0]), W.T @ r)


# ---------------------------------------------------------------------------- damping
#: Defaults of the networks' variable damping (:func:`damping_rho2`): threshold [m] on the
#: singular-value estimate of J_T and largest damping [m]. Every shipped problem stays above
#: the threshold over its whole run (smallest estimate 0.0136 m, on near_singular), so the
#: damping is inactive there and the networks keep the paper's law to the bit.
DAMPING_EPS = 0.01
DAMPING_MAX = 0.001


def singular_value_sq(M: Any, det: Any = None) -> Any:
    """``det(M) / c2(M)``: an estimate of the smallest eigenvalue of the 3x3 ``M = J J^T``.

    ``c2`` is the sum of the principal 2x2 minors (``l1 l2 + l1 l3 + l2 l3`` of the
    eigenvalues), so ``det / c2 = l1 l2 l3 / c2`` lies in ``[l_min / 3, l_min]``: no SVD, a
    few products, smooth (numpy (3, 3) or CasADi SX). Guarded: ``max(det, 0) / max(c2,
    1e-300)``; ``det`` an already built ``det(M)`` (SX) to reuse.
    """
    c2 = (M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0] + M[0, 0] * M[2, 2] - M[0, 2] * M[2, 0]
          + M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1])
    if isinstance(M, (ca.SX, ca.MX)):
        return ca.fmax(ca.det(M) if det is None else det, 0.0) / ca.fmax(c2, 1e-300)
    return max(float(np.linalg.det(M)), 0.0) / max(float(c2), 1e-300)


def damping_rho2(M: Any, eps: float = DAMPING_EPS, rho_max: float = DAMPING_MAX,
                 det: Any = None) -> Any:
    """Variable damping (Maciejewski & Klein) of the networks' ``J J^T`` inversions.

    ``rho^2 = (1 - s^2 / eps^2) rho_max^2`` when the singular-value estimate
    ``s^2 = det(J J^T) / c2(J J^T)`` (:func:`singular_value_sq`) is below ``eps^2``, else
    exactly 0 (the law is then the paper's, bit for bit). Continuous at ``s = eps``.
    ``M = J J^T`` (numpy (3, 3) or SX; ``det`` its determinant to reuse); returns a float or SX.
    """
    s2 = singular_value_sq(M, det)
    e2, r2 = float(eps) ** 2, float(rho_max) ** 2
    if isinstance(s2, (ca.SX, ca.MX)):
        return ca.if_else(s2 < e2, r2 * (1.0 - s2 / e2), 0.0)
    return r2 * (1.0 - s2 / e2) if s2 < e2 else 0.0


def damp_w(W: np.ndarray, rho2: float, sl: dict[str, slice], h4: float) -> np.ndarray:
    """The damped paper form (numpy): ``J J^T -> J J^T + rho^2 I`` and soft tracking rows.

    In (25) every ``K = I_3 kron J J^T`` becomes ``K_rho = K + rho^2 I_9`` (block rows 2 and 5:
    ``h4 K K``, ``-K``, ``K``) and the tracking rows ``J q_dot = v_d + delta_3`` become
    ``J q_dot + rho^2 lambda_1 = v_d + delta_3`` (damped least squares: the tracking task
    is traded against ``|lambda_1|``; the RCM rows stay hard). ``rho2 = 0`` returns W itself.
    The compiled tick applies the same law by the block structure (:func:`structured_solve`).
    """
    if rho2 == 0.0:
        return W
    W = W.copy()
    ps, l1, l3 = sl["psi"], sl["lambda1"], sl["lambda3"]
    K = W[l3, ps].copy()
    I9 = np.eye(K.shape[0])
    W[ps, ps] += h4 * (2.0 * rho2 * K + rho2 * rho2 * I9)
    W[ps, l3] -= rho2 * I9
    W[l3, ps] += rho2 * I9
    W[l1, l1] += rho2 * np.eye(l1.stop - l1.start)
    return W


def damp_w_dot(W_dot: np.ndarray, rho2: float, sl: dict[str, slice], h4: float) -> np.ndarray:
    """``d/dt`` of :func:`damp_w`'s matrix with ``rho^2`` held constant over the tick."""
    if rho2 == 0.0:
        return W_dot
    W_dot = W_dot.copy()
    ps, l3 = sl["psi"], sl["lambda3"]
    W_dot[ps, ps] += 2.0 * h4 * rho2 * W_dot[l3, ps]
    return W_dot


def damped_w_sx(S: Any, rho2: ca.SX) -> ca.SX:
    """:func:`damp_w` in SX on the tick symbols (its time derivative then by AD)."""
    sl = S.z_slices
    W = ca.SX(S.W)
    ps, l1, l3 = sl["psi"], sl["lambda1"], sl["lambda3"]
    h4 = S.p[S.layout.weights][4]
    I9 = ca.SX.eye(9)
    W[ps, ps] = W[ps, ps] + h4 * (2.0 * rho2 * S.K + rho2 * rho2 * I9)
    W[ps, l3] = W[ps, l3] - rho2 * I9
    W[l3, ps] = W[l3, ps] + rho2 * I9
    W[l1, l1] = W[l1, l1] + rho2 * ca.SX.eye(l1.stop - l1.start)
    return W


def structured_solve(S: Any, rhs: ca.SX, rho2: ca.SX | None = None
                     ) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """q_dot, the task multipliers, psi and lambda3 of ``W z = rhs`` by the structure of (25).

    Returns ``(q_dot (n,), [lambda1; lambda2] (m_eq,), psi (9,), lambda3 (9,))`` (tangent
    form; see :func:`structured_qdot`).

    lambda3 comes from the second block row
    ``-h0 (J <> h)^T q_dot + h4 K K psi - K lambda3 = rhs_2`` (rhs_2 = l_12 + delta_2) with
    ``(J <> h)^T q_dot = vec(J J_dot^T)``, ``J_dot = dJ/dq q_dot`` (forward-mode AD) and
    ``K^-1 = I_3 kron (J J^T)^-1``. q_dot and the task multipliers come from the KKT system
    of the first, third and fourth block rows, solved through its Schur complement
    ``A A^T`` (see the comment in the body).

    With ``rho2`` (SX, :func:`damping_rho2`) the damped law of :func:`damp_w`: ``J J^T + rho^2
    I`` in K and ``rho^2 I`` in the tracking rows of the KKT block (the same Schur
    complement with a diagonal added: at ``rho2 = 0`` every operation gives the undamped
    value exactly); ``None`` builds the undamped expression (the paper's law).
    """
    n_eq = S.A.shape[0]
    sl = S.z_slices
    h0 = S.p[6]
    I3 = ca.SX.eye(3)
    if rho2 is None:
        JJt, K = S.kin.JJt, S.K
    else:
        JJt = S.kin.JJt + rho2 * I3
        K = ca.kron(I3, JJt)
    Kinv = ca.kron(I3, ca.inv(JJt))
    psi = Kinv @ rhs[sl["lambda3"]]
    Psi = ca.reshape(psi, 3, 3)
    diamond_psi = ca.jtimes(ca.vec(S.J), S.q, ca.vec(Psi.T @ S.J), True)
    r1 = rhs[sl["qdot"]] + h0 * diamond_psi
    i1 = sl["lambda1"].start
    rb = rhs[i1:i1 + n_eq]
    # The (n + m_eq) KKT system [[P, -A^T], [A, 0]] [q_dot; lambda] = [r1; rb] by its Schur
    # complement: P = h1 I + A^T D A with D = diag(h2 I_3, h3 I_nr) (the reduced QP's Hessian,
    # tickqp.symbols), so with A q_dot = rb the first row reads h1 q_dot - A^T (lambda - D rb) = r1:
    # m = (A A^T)^-1 (h1 rb - A r1), q_dot = (r1 + A^T m) / h1, lambda = m + D rb.
    # Exact (h1 > 0 is validated); an (m_eq, m_eq) solve instead of an (n + m_eq) one: fewer
    # operations, and more accurate than the symbolic solve of the whole KKT matrix, whose
    # condition number is about that of A A^T times (|P| / h1).
    h1, h2, h3 = S.p[7], S.p[8], S.p[9]
    A = S.A
    if rho2 is None:
        m = ca.solve(A @ A.T, h1 * rb - A @ r1)
        qdot = (r1 + A.T @ m) / h1
        lam = m + ca.vertcat(h2 * rb[:3], h3 * rb[3:])
    else:
        # Damped tracking rows A q_dot + E lambda = rb, E = diag(rho2 I_3, 0): with
        # m = (I + D E) lambda - D rb the first row is again h1 q_dot - A^T m = r1, and the
        # second gives (A A^T + h1 F) m = h1 G rb - A r1 with F = diag(f I_3, 0),
        # G = diag(g I_3, I), g = 1 / (1 + h2 rho2), f = rho2 g; lambda_1 = g (m_1 + h2 rb_1).
        # At rho2 = 0: f = 0, g = 1 exactly, so every value equals the undamped one.
        g = 1.0 / (1.0 + h2 * rho2)
        f = rho2 * g
        F = ca.diag(ca.vertcat(f * ca.SX.ones(3), ca.SX(n_eq - 3, 1)))
        m = ca.solve(A @ A.T + h1 * F, ca.vertcat(h1 * g * rb[:3], h1 * rb[3:]) - A @ r1)
        qdot = (r1 + A.T @ m) / h1
        lam = ca.vertcat(g * (m[:3] + h2 * rb[:3]), m[3:] + h3 * rb[3:])
    h4 = S.p[10]
    Jdot = ca.jtimes(S.J, S.q, qdot)
    lam3 = -h0 * (Kinv @ ca.vec(S.J @ Jdot.T)) + h4 * (K @ psi) - Kinv @ rhs[sl["psi"]]
    return qdot, lam, psi, lam3


def structured_qdot(S: Any, rhs: ca.SX, rho2: ca.SX | None = None) -> ca.SX:
    """q_dot (n,) of ``W z = rhs`` by the block structure of (25) (tangent form, W regular).

    The product ``w12 psi = -h0 (J <> h) psi`` is formed without the (n, 9) matrix: row i of
    ``(J <> h) psi`` is ``<dJ/dq_i, Psi^T J>`` with ``Psi = mat(psi)``, i.e. the vector-Jacobian
    product ``(d vec J / dq)^T vec(Psi^T J)`` (reverse-mode AD, exact); see
    :func:`structured_solve`, whose first output this is (``rho2``: the damped law).
    """
    return structured_solve(S, rhs, rho2)[0]


class FastVPRNNTick:
    """The whole exact-scheme VPRNN tick (tangent form) as one compiled CasADi call.

    Inputs ``(q, t, p, delta_prev, G, lo, hi)``: the closed-form update of delta over the
    integrated gain G (:func:`delta_update`), then ``W z = l + delta`` by
    the block structure of (25) (:func:`structured_solve`: psi from the last
    block row, q_dot and the task multipliers from the (n + m_eq) KKT system, lambda_3 from
    the second block row), then the reduced QP's KKT residuals at q_dot with
    y = -[lambda1; lambda2] and the implied box duals
    (:func:`toolkit.tickqp.reduced.implied_residuals_sx`). Outputs: ``delta``, ``z`` (q_dot, psi,
    lambda1, lambda2, lambda3 in the order of ``z_slices``: read the blocks as views of
    it), ``primal``, ``dual``, ``gap``, ``z_box``, ``V`` = 1/2 delta^T delta,
    ``chk`` = sum(z) + V (finite iff every entry of z and delta is: NaN and inf propagate
    through the sum), ``box_viol`` (how far q_dot lies outside the tick's joint-limit box:
    :func:`toolkit.methods.base.box_violation`'s formula on the same lb, ub) and
    ``eq_res`` = ``|A q_dot - b|_inf``: the per-tick checks computed in the same call, so
    the Python around it only reads scalars.

    The clear path (:class:`toolkit.tickqp.PaperFormEvaluator` + ``numpy.linalg.solve`` of the dense W)
    computes the same quantities; a test holds them together to the conditioning of W.

    The law is the damped one of :func:`damp_w` with ``rho^2 = damping_rho2(J J^T,
    damping_eps, damping_max)`` computed inside the call (a few products, no SVD): exactly
    the paper's law while the singular-value estimate of J_T is above ``damping_eps``;
    ``damping_max = 0`` builds the undamped expression.
    """

    def __init__(self, problem: Problem, weights: Weights | None = None, compile: bool = True,
                 damping_eps: float = DAMPING_EPS, damping_max: float = DAMPING_MAX):
        S = tick_qp_symbols(problem, RcmForm.TANGENT)
        self.N = S.N
        self.p = param_vector(problem, weights)
        dprev = ca.SX.sym("delta_prev", S.N)
        G = ca.SX.sym("G")
        lo = ca.SX.sym("lo")
        hi = ca.SX.sym("hi")
        delta = delta_update(dprev, G, lo, hi)
        rho2 = (damping_rho2(S.kin.JJt, damping_eps, damping_max, S.kin.det_JJt)
                if damping_max > 0 else None)
        qdot, lam, psi, lam3 = structured_solve(S, S.l + delta, rho2)
        pr, du, gap, zb = implied_residuals_sx(S.P, S.c, S.A, S.b, S.lb, S.ub, qdot, -lam)
        z = ca.vertcat(qdot, psi, lam, lam3)  # the order of S.z_slices
        V = 0.5 * ca.dot(delta, delta)
        f = dense_function("vprnn_fast_tick", [S.q, S.t, S.p, dprev, G, lo, hi],
                           {"delta": delta, "z": z, "V": V,
                            "primal": pr, "dual": du, "gap": gap, "z_box": zb,
                            # NaN and inf propagate through a sum (fmax would drop a NaN)
                            "chk": ca.sum1(z) + V,
                            "box_viol": ca.fmax(0, ca.fmax(ca.mmax(qdot - S.ub),
                                                           ca.mmax(S.lb - qdot))),
                            "eq_res": ca.norm_inf(S.A @ qdot - S.b)},
                           ["q", "t", "p", "delta_prev", "G", "lo", "hi"])
        self.fast = FastFunction(f, compile=compile)
        ins = self.fast.inputs
        ins[2][:] = self.p  # the weights are fixed for the tick's lifetime: written once
        self._q, self._t, self._d, self._G, self._lo, self._hi = (ins[0], ins[1], ins[3], ins[4],
                                                                  ins[5], ins[6])

    def __call__(self, q: np.ndarray, t: float, delta_prev: np.ndarray, G: float, lo: float,
                 hi: float) -> dict[str, np.ndarray]:
        """One tick; the returned arrays are views overwritten by the next call."""
        self._q[:] = q
        self._t[0] = t
        self._d[:] = delta_prev
        self._G[0] = G
        self._lo[0] = lo
        self._hi[0] = hi
        return self.fast.run()
