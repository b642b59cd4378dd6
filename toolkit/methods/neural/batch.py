"""Many independent VPRNN runs advanced together through one compiled CasADi ``map``.

For sweeps (random starts, trocar offsets) the per-tick Python overhead dominates a single
run; here N runs of the same robot, path shape and RCM form are stepped by one call of a
mapped, compiled Function. One run-tick is the VPRNN exact discrete scheme:

1. ``z_k`` solves ``W_k z = l_k + delta_k`` — by the structure of (25): the last block row
   gives ``psi = (I_3 kron (J J^T)^-1)(vec I + delta_5)``, then q_dot and the task
   multipliers solve the (n + m_eq) KKT system (n joints) of the first, third and fourth block rows
   (the second block row only fixes lambda_3, which q_dot does not need);
2. ``q_{k+1} = q_k + dt q_dot_k``;
3. ``delta_{k+1}`` is the closed-form solution of (27) over the tick
   (:func:`toolkit.methods.neural.network.delta_update`), with the paper's clock (t since the
   run's start).

The closed-form update and the structured solve are those of the ``vprnn`` method's fast
tick (:mod:`toolkit.methods.neural.network`), with its default variable damping at singularities
of J_T (inactive unless J_T's singular-value estimate is below 0.01 m).

Only the ``tangent`` RCM form is batched (W is regular); the per-run results equal those
of the ``vprnn`` method with the same options (a test holds them together).
"""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np

from toolkit.core.cache import FastFunction, dense_function
from toolkit.core.exceptions import OptionError
from toolkit.core.params import RcmForm
from toolkit.methods.neural.network import damping_rho2, delta_update, structured_qdot
from toolkit.problem import Problem
from toolkit.tickqp import param_vector, tick_qp_symbols


def step_function(problem: Problem) -> ca.Function:
    """One VPRNN exact-scheme run-tick: ``(q, delta, t, p, lo, hi) -> (q_next, delta_next, qdot)``."""
    S = tick_qp_symbols(problem, RcmForm.TANGENT)
    if S.rcm_form is not RcmForm.TANGENT:
        raise OptionError("batched VPRNN supports the tangent RCM form only")
    delta = ca.SX.sym("delta", S.N)
    lo = ca.SX.sym("lo", S.N)
    hi = ca.SX.sym("hi", S.N)
    beta = float(problem.qp_params.beta)
    dt = problem.dt
    rho2 = damping_rho2(S.kin.JJt, det=S.kin.det_JJt)  # the vprnn method's default damping
    qdot = structured_qdot(S, S.l + delta, rho2)
    q_next = S.q + dt * qdot
    E = beta * ca.exp(S.t) * ca.expm1(dt)
    delta_next = delta_update(delta, E, lo, hi)
    return ca.Function("vprnn_run_tick", [S.q, delta, S.t, S.p, lo, hi],
                       [q_next, delta_next, qdot], ["q", "delta", "t", "p", "lo", "hi"],
                       ["q_next", "delta_next", "qdot"])


def initial_delta_function(problem: Problem) -> ca.Function:
    """``delta_0 = W_0 z_0 - l_0`` for a given z_0: ``(q, t, p, z0) -> delta0``."""
    S = tick_qp_symbols(problem, RcmForm.TANGENT)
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
        state`` with ``state = {'q': (n, nq), 'delta': (n, N), 'p': (n, 14 + 3 nq), 'k': int}``
        (nq the robot's joints; z_0 = 0; pass per-run starts ``q`` and parameter vectors ``p`` -- e.g. trocar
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
    nq = problem.robot.nq

    def init(q: np.ndarray | None = None, p: np.ndarray | None = None) -> dict:
        """Start state of the n runs.

        Per-run q (n, nq) and parameter vectors p (n, 14 + 3 nq) (default: the problem's);
        delta_0 = W_0 z_0 - l_0 per run with z_0 = 0 (as the ``vprnn`` method).
        """
        qs = np.tile(problem.q0, (n, 1)) if q is None else np.array(q, dtype=float).reshape(n, nq)
        ps = np.tile(p_default, (n, 1)) if p is None else np.array(p, dtype=float).reshape(n, -1)
        delta = np.asarray(d0(qs.T, 0.0, ps.T, np.zeros((Nz, n)))).T.copy()
        return {"q": qs, "delta": delta, "p": ps, "k": 0}

    def step(state: dict) -> dict:
        out = ff(state["q"].ravel(), state["delta"].ravel(), state["k"] * dt, state["p"].ravel(), lo, hi)
        state["q"] = out["q_next"].reshape((nq, n), order="F").T.copy()
        state["delta"] = out["delta_next"].reshape((Nz, n), order="F").T.copy()
        state["k"] += 1
        return state

    return step, init
