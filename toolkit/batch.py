"""Many independent VPRNN runs advanced together through one compiled CasADi ``map``.

For sweeps (random starts, trocar offsets) the per-tick Python overhead dominates a single
run; here N runs of the same robot, path shape and RCM form are stepped by one call of a
mapped, compiled Function. One run-tick is the VPRNN exact discrete scheme:

1. ``z_k`` solves ``W_k z = l_k + delta_k`` — by the structure of (25): the last block row
   gives ``psi = (I_3 kron (J J^T)^-1)(vec I + delta_5)``, then q_dot and the task
   multipliers solve the (7 + m_eq) KKT system of the first, third and fourth block rows
   (the second block row only fixes lambda_3, which q_dot does not need);
2. ``q_{k+1} = q_k + dt q_dot_k``;
3. ``delta_{k+1}`` is the closed-form solution of (27) over the tick
   (:func:`delta_propagate`), with the paper's clock (t since the run's start).

Only the ``tangent`` RCM form is batched (W is regular); the per-run results equal those
of the ``vprnn`` method with the same options (a test holds them together).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

from toolkit.exceptions import OptionError
from toolkit.fastpath import FastFunction, dense_function
from toolkit.params import RcmForm
from toolkit.problem import Problem
from toolkit.qp import param_vector, tick_symbols


def delta_propagate(delta: Any, E: Any, lo: Any, hi: Any) -> Any:
    """Closed form of ``d delta/dt = -beta e^t phi(delta)`` per component over one interval.

    With ``E = beta (e^{t2} - e^{t1})`` the integral of the gain over [t1, t2] and the
    saturation phi of (28) with bounds ``lo < 0 < hi``:

    * inside the bounds: ``delta_2 = delta_1 exp(-E)``;
    * above ``hi``: ``delta`` decreases linearly in s = int gain, ``delta_1 - hi s``, until it
      reaches ``hi`` at ``s_c = (delta_1 - hi) / hi``, then decays as ``hi exp(-(E - s_c))``;
    * below ``lo``: the mirror image.

    Works on numpy arrays and on CasADi SX (``if_else``).
    """
    if isinstance(delta, (ca.SX, ca.MX)):
        s_hi = (delta - hi) / hi
        s_lo = (delta - lo) / lo
        above = ca.if_else(E <= s_hi, delta - hi * E, hi * ca.exp(-(E - s_hi)))
        below = ca.if_else(E <= s_lo, delta - lo * E, lo * ca.exp(-(E - s_lo)))
        inside = delta * ca.exp(-E)
        return ca.if_else(delta > hi, above, ca.if_else(delta < lo, below, inside))
    delta = np.asarray(delta, dtype=float)
    lo = np.broadcast_to(lo, delta.shape)
    hi = np.broadcast_to(hi, delta.shape)
    out = delta * np.exp(-E)
    up = delta > hi
    if np.any(up):
        s = (delta[up] - hi[up]) / hi[up]
        out[up] = np.where(E <= s, delta[up] - hi[up] * E, hi[up] * np.exp(-(E - s)))
    dn = delta < lo
    if np.any(dn):
        s = (delta[dn] - lo[dn]) / lo[dn]
        out[dn] = np.where(E <= s, delta[dn] - lo[dn] * E, lo[dn] * np.exp(-(E - s)))
    return out


def structured_solve(S: Any, rhs: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """q_dot, the task multipliers, psi and lambda3 of ``W z = rhs`` by the structure of (25).

    Returns ``(q_dot (7,), [lambda1; lambda2] (m_eq,), psi (9,), lambda3 (9,))`` (tangent
    form; see :func:`structured_qdot`).

    lambda3 comes from the second block row
    ``-h0 (J <> h)^T q_dot + h4 K K psi - K lambda3 = rhs_2`` (rhs_2 = l_12 + delta_2) with
    ``(J <> h)^T q_dot = vec(J J_dot^T)``, ``J_dot = dJ/dq q_dot`` (forward-mode AD) and
    ``K^-1 = I_3 kron (J J^T)^-1``.
    """
    n_eq = S.A.shape[0]
    sl = S.z_slices
    h0 = S.p[6]
    Kinv = ca.kron(ca.SX.eye(3), ca.inv(S.kin.JJt))
    psi = Kinv @ rhs[sl["lambda3"]]
    Psi = ca.reshape(psi, 3, 3)
    diamond_psi = ca.jtimes(ca.vec(S.J), S.q, ca.vec(Psi.T @ S.J), True)
    r1 = rhs[0:7] + h0 * diamond_psi
    KKT = ca.vertcat(ca.horzcat(S.P, -S.A.T), ca.horzcat(S.A, ca.SX.zeros(n_eq, n_eq)))
    sol = ca.solve(KKT, ca.vertcat(r1, rhs[16:16 + n_eq]))
    qdot = sol[:7]
    h4 = S.p[10]
    Jdot = ca.jtimes(S.J, S.q, qdot)
    lam3 = -h0 * (Kinv @ ca.vec(S.J @ Jdot.T)) + h4 * (S.K @ psi) - Kinv @ rhs[sl["psi"]]
    return qdot, sol[7:7 + n_eq], psi, lam3


def structured_qdot(S: Any, rhs: ca.SX) -> ca.SX:
    """q_dot (7,) of ``W z = rhs`` by the block structure of (25) (tangent form, W regular).

    The product ``w12 psi = -h0 (J <> h) psi`` is formed without the (7, 9) matrix: row i of
    ``(J <> h) psi`` is ``<dJ/dq_i, Psi^T J>`` with ``Psi = mat(psi)``, i.e. the vector-Jacobian
    product ``(d vec J / dq)^T vec(Psi^T J)`` (reverse-mode AD, exact); see
    :func:`structured_solve`, whose first output this is.
    """
    return structured_solve(S, rhs)[0]


def step_function(problem: Problem) -> ca.Function:
    """One VPRNN exact-scheme run-tick: ``(q, delta, t, p, lo, hi) -> (q_next, delta_next, qdot)``."""
    S = tick_symbols(problem, RcmForm.TANGENT)
    if S.rcm_form is not RcmForm.TANGENT:
        raise OptionError("batched VPRNN supports the tangent RCM form only")
    delta = ca.SX.sym("delta", S.N)
    lo = ca.SX.sym("lo", S.N)
    hi = ca.SX.sym("hi", S.N)
    beta = float(problem.qp_params.beta)
    dt = problem.dt
    qdot = structured_qdot(S, S.l + delta)
    q_next = S.q + dt * qdot
    E = beta * ca.exp(S.t) * ca.expm1(dt)
    delta_next = delta_propagate(delta, E, lo, hi)
    return ca.Function("vprnn_run_tick", [S.q, delta, S.t, S.p, lo, hi],
                       [q_next, delta_next, qdot], ["q", "delta", "t", "p", "lo", "hi"],
                       ["q_next", "delta_next", "qdot"])


def initial_delta_function(problem: Problem) -> ca.Function:
    """``delta_0 = W_0 z_0 - l_0`` for a given z_0: ``(q, t, p, z0) -> delta0``."""
    S = tick_symbols(problem, RcmForm.TANGENT)
    z0 = ca.SX.sym("z0", S.N)
    return ca.Function("vprnn_delta0", [S.q, S.t, S.p, z0], [S.W @ z0 - S.l],
                       ["q", "t", "p", "z0"], ["delta0"])


def batched_step_function(problem: Problem, n: int, bound: float = 1.0, compile: bool = True,
                          parallel: str = "serial", flags: str = "-O2"
                          ) -> tuple[Callable[[dict], dict], Callable[[], dict]]:
    """Step and init callables for ``n`` runs of ``problem`` advanced together.

    Args:
        problem: the scenario (robot, path shape, dt, beta; per-run starts go to ``init``).
        n: number of runs.
        bound: symmetric saturation bound of (28) (default 1, as the ``vprnn`` method; inf: linear).
        compile: compile the mapped Function (cached).
        parallel: CasADi ``map`` parallelisation: ``serial`` (one core) or ``openmp``
            (compiled with ``-fopenmp``; all cores).
        flags: compiler optimisation flags.

    Returns:
        ``step(state) -> state`` advancing all runs one tick, and ``init(q=None, p=None) ->
        state`` with ``state = {'q': (n, 7), 'delta': (n, N), 'p': (n, 35), 'k': int}``
        (z_0 = 0; pass per-run starts ``q`` and parameter vectors ``p`` -- e.g. trocar
        offsets -- to ``init``, not by editing the state afterwards).
    """
    f = step_function(problem)
    if parallel not in ("serial", "openmp"):
        raise OptionError(f"parallel must be serial or openmp, got '{parallel}'")
    fm = f.map(n, parallel)
    sym = fm.mx_in()
    outs = fm(*sym)
    g = dense_function(f"vprnn_batched_{n}", sym, dict(zip(["q_next", "delta_next", "qdot"], outs)),
                       ["q", "delta", "t", "p", "lo", "hi"])
    ff = FastFunction(g, compile=compile,
                      flags=flags + (" -fopenmp" if parallel == "openmp" else ""))
    Nz = f.size1_in(1)
    lo = np.full(Nz * n, -bound)
    hi = np.full(Nz * n, bound)
    d0 = initial_delta_function(problem).map(n)
    dt = problem.dt
    p_default = param_vector(problem)

    def init(q: np.ndarray | None = None, p: np.ndarray | None = None) -> dict:
        """Start state of the n runs.

        Per-run q (n, 7) and parameter vectors p (n, 35) (default: the problem's);
        delta_0 = W_0 z_0 - l_0 per run with z_0 = 0 (as the ``vprnn`` method).
        """
        qs = np.tile(problem.q0, (n, 1)) if q is None else np.array(q, dtype=float).reshape(n, 7)
        ps = np.tile(p_default, (n, 1)) if p is None else np.array(p, dtype=float).reshape(n, -1)
        delta = np.asarray(d0(qs.T, 0.0, ps.T, np.zeros((Nz, n)))).T.copy()
        return {"q": qs, "delta": delta, "p": ps, "k": 0}

    def step(state: dict) -> dict:
        out = ff(state["q"].ravel(), state["delta"].ravel(), state["k"] * dt, state["p"].ravel(), lo, hi)
        state["q"] = out["q_next"].reshape((7, n), order="F").T.copy()
        state["delta"] = out["delta_next"].reshape((Nz, n), order="F").T.copy()
        state["k"] += 1
        return state

    return step, init
