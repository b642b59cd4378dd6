"""Shared pieces of the neural dynamics on the paper form W z = l (eqs. 25-29).

Used by the VPRNN family (:mod:`toolkit.solvers.vprnn`), the baselines
(:mod:`toolkit.solvers.neural`) and the batched runs (:mod:`toolkit.batch`):

* :class:`Clock`: the network clock tau(t) of the gain ``beta exp(tau)`` and its exact
  integral (policies ``run``, ``cap``, ``reset``);
* :func:`delta_update`: the closed-form solution of the saturated error law
  ``d delta / dG = -phi(delta)`` over an integrated gain G, on numpy arrays (the clear path,
  the only numpy version) and on CasADi SX (compiled into the fast and batched ticks; a test
  holds the two equal); :func:`phi` is the saturation (28);
* :func:`solve_w`: ``W z = r`` for the tangent form (LU) or the singular paper form
  (minimum-norm least squares or Tikhonov);
* :func:`structured_solve` / :func:`structured_qdot`: ``W z = r`` in SX by the block
  structure of (25) (tangent form);
* :class:`FastVPRNNTick`: a whole exact-scheme VPRNN tick as one compiled call.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from toolkit.exceptions import OptionError
from toolkit.fastpath import FastFunction, dense_function
from toolkit.kkt import implied_residuals_sx
from toolkit.params import RcmForm, Weights
from toolkit.problem import Problem
from toolkit.qp import param_vector, tick_symbols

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
    SX/MX (``if_else``; compiled into :class:`FastVPRNNTick` and :mod:`toolkit.batch`).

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
    (``lstsq``) or Tikhonov ``(W^T W + eps I) z = W^T r`` (``tikhonov``).
    """
    if form is RcmForm.TANGENT:
        return np.linalg.solve(W, r)
    if singular == "lstsq":
        return np.linalg.lstsq(W, r, rcond=None)[0]
    return np.linalg.solve(W.T @ W + eps * np.eye(W.shape[0]), W.T @ r)



def structured_solve(S: Any, rhs: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """q_dot, the task multipliers, psi and lambda3 of ``W z = rhs`` by the structure of (25).

    Returns ``(q_dot (n,), [lambda1; lambda2] (m_eq,), psi (9,), lambda3 (9,))`` (tangent
    form; see :func:`structured_qdot`).

    lambda3 comes from the second block row
    ``-h0 (J <> h)^T q_dot + h4 K K psi - K lambda3 = rhs_2`` (rhs_2 = l_12 + delta_2) with
    ``(J <> h)^T q_dot = vec(J J_dot^T)``, ``J_dot = dJ/dq q_dot`` (forward-mode AD) and
    ``K^-1 = I_3 kron (J J^T)^-1``. q_dot and the task multipliers come from the KKT system
    of the first, third and fourth block rows, solved through its Schur complement
    ``A A^T`` (see the comment in the body).
    """
    n_eq = S.A.shape[0]
    sl = S.z_slices
    h0 = S.p[6]
    Kinv = ca.kron(ca.SX.eye(3), ca.inv(S.kin.JJt))
    psi = Kinv @ rhs[sl["lambda3"]]
    Psi = ca.reshape(psi, 3, 3)
    diamond_psi = ca.jtimes(ca.vec(S.J), S.q, ca.vec(Psi.T @ S.J), True)
    r1 = rhs[sl["qdot"]] + h0 * diamond_psi
    i1 = sl["lambda1"].start
    rb = rhs[i1:i1 + n_eq]
    # The (n + m_eq) KKT system [[P, -A^T], [A, 0]] [q_dot; lambda] = [r1; rb] by its Schur
    # complement: P = h1 I + A^T D A with D = diag(h2 I_3, h3 I_nr) (the reduced QP's Hessian,
    # qp.py), so with A q_dot = rb the first row reads h1 q_dot - A^T (lambda - D rb) = r1:
    # m = (A A^T)^-1 (h1 rb - A r1), q_dot = (r1 + A^T m) / h1, lambda = m + D rb.
    # Exact (h1 > 0 is validated); an (m_eq, m_eq) solve instead of an (n + m_eq) one: fewer
    # operations, and more accurate than the symbolic solve of the whole KKT matrix, whose
    # condition number is about that of A A^T times (|P| / h1).
    h1, h2, h3 = S.p[7], S.p[8], S.p[9]
    A = S.A
    m = ca.solve(A @ A.T, h1 * rb - A @ r1)
    qdot = (r1 + A.T @ m) / h1
    lam = m + ca.vertcat(h2 * rb[:3], h3 * rb[3:])
    h4 = S.p[10]
    Jdot = ca.jtimes(S.J, S.q, qdot)
    lam3 = -h0 * (Kinv @ ca.vec(S.J @ Jdot.T)) + h4 * (S.K @ psi) - Kinv @ rhs[sl["psi"]]
    return qdot, lam, psi, lam3


def structured_qdot(S: Any, rhs: ca.SX) -> ca.SX:
    """q_dot (n,) of ``W z = rhs`` by the block structure of (25) (tangent form, W regular).

    The product ``w12 psi = -h0 (J <> h) psi`` is formed without the (n, 9) matrix: row i of
    ``(J <> h) psi`` is ``<dJ/dq_i, Psi^T J>`` with ``Psi = mat(psi)``, i.e. the vector-Jacobian
    product ``(d vec J / dq)^T vec(Psi^T J)`` (reverse-mode AD, exact); see
    :func:`structured_solve`, whose first output this is.
    """
    return structured_solve(S, rhs)[0]


class FastVPRNNTick:
    """The whole exact-scheme VPRNN tick (tangent form) as one compiled CasADi call.

    Inputs ``(q, t, p, delta_prev, G, lo, hi)``: the closed-form update of delta over the
    integrated gain G (:func:`delta_update`), then ``W z = l + delta`` by
    the block structure of (25) (:func:`structured_solve`: psi from the last
    block row, q_dot and the task multipliers from the (n + m_eq) KKT system, lambda_3 from
    the second block row), then the reduced QP's KKT residuals at q_dot with
    y = -[lambda1; lambda2] and the implied box duals
    (:func:`toolkit.kkt.implied_residuals_sx`). Outputs: ``delta``, ``qdot``, ``lam``,
    ``psi``, ``lam3``, ``primal``, ``dual``, ``gap``, ``z_box``; ``z`` (the blocks in the
    order of ``z_slices``), ``V`` = 1/2 delta^T delta, ``chk`` = sum(z) + V (finite iff every
    entry of z and delta is: NaN and inf propagate through the sum), ``box_viol`` (how far
    q_dot lies outside the tick's joint-limit box, :func:`toolkit.solvers.base.box_violation`'s
    formula on the same lb, ub) and ``eq_res`` = ``|A q_dot - b|_inf``: the per-tick checks
    computed in the same call, so the Python around it only reads scalars.

    The clear path (:class:`toolkit.qp.PaperTick` + ``numpy.linalg.solve`` of the dense W)
    computes the same quantities; a test holds them together to the conditioning of W.
    """

    def __init__(self, problem: Problem, weights: Weights | None = None, compile: bool = True):
        S = tick_symbols(problem, RcmForm.TANGENT)
        self.N = S.N
        self.p = param_vector(problem, weights)
        dprev = ca.SX.sym("delta_prev", S.N)
        G = ca.SX.sym("G")
        lo = ca.SX.sym("lo")
        hi = ca.SX.sym("hi")
        delta = delta_update(dprev, G, lo, hi)
        qdot, lam, psi, lam3 = structured_solve(S, S.l + delta)
        pr, du, gap, zb = implied_residuals_sx(S.P, S.c, S.A, S.b, S.lb, S.ub, qdot, -lam)
        z = ca.vertcat(qdot, psi, lam, lam3)  # the order of S.z_slices
        V = 0.5 * ca.dot(delta, delta)
        f = dense_function("vprnn_fast_tick", [S.q, S.t, S.p, dprev, G, lo, hi],
                           {"delta": delta, "qdot": qdot, "lam": lam, "psi": psi, "lam3": lam3,
                            "primal": pr, "dual": du, "gap": gap, "z_box": zb,
                            "z": z, "V": V,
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
