"""The transcription shared by the offline NLPs and the NMPC: stages, objective, solver set-up.

Every optimisation over joint angles in rcmkit is written from the same pieces, so that the
offline optimum (:mod:`toolkit.reference.trajectory`, :mod:`toolkit.reference.pointwise`) and
the receding-horizon NMPC (:mod:`toolkit.methods.mpc`) solve the same problem on their grid:

* **the stage** (:class:`StageFunctions`, :func:`stage_function`): at a grid point with
  target ``X_d`` the equality residual ``[f1(q) - X_d; E_rcm^tangent(q)]`` (5,) and the
  objective ``phi = mu`` or ``log mu``, ``mu = sqrt(det(J_T J_T^T))`` (or, for the T3
  objective ``mu_rcm``, the manipulability left under the RCM constraint
  :attr:`toolkit.model.kinematics.Kinematics.mu_rcm` and its log: :func:`objective_for_t3`
  maps a problem's ``[params.qp] t3`` to the stage objective). The RCM constraint
  always uses the ``tangent`` form (2 components, full rank): the paper's 3-D form has the
  same zero set (the trocar on the shaft line) but a rank-2 Jacobian there (DESIGN §2.2),
  which breaks the constraint qualification the NLP solvers rely on;
* **the objective scaling** (:func:`objective_scale`): ``-sum_i phi(q_i) / (N scale)`` with
  ``scale = |phi(q_0)|`` (or 1), so the solvers' tolerances are per-stage relative;
* **the velocity coupling** of consecutive grid states ``|q_{i+1} - q_i| <= qd_max h``
  (a run at the tick dt that respects ``|q_dot| <= qd_max`` satisfies it on any grid that is
  a multiple of its dt) and the position limits ``q_min <= q_i <= q_max``;
* **the solver set-up** (:func:`compiled_nlpsol`): ``casadi.nlpsol`` with the derivative
  oracles CasADi's AD made for the NLP (gradient, constraint Jacobian, exact Lagrangian
  Hessian, with their block sparsity) generated as C, compiled and cached on disk by
  :mod:`toolkit.core.cache`, and handed back to the solver through CasADi's ``cache``
  option; IPOPT runs with its exact Hessian and MUMPS (:data:`IPOPT_DEFAULTS`);
* **the projection** (:func:`project_to_constraints`): the minimum-norm Gauss-Newton step
  onto the stage equalities, the pointwise-feasible initial guess of every NLP.
"""

from __future__ import annotations

import hashlib
from typing import Any

import casadi as ca
import numpy as np

from toolkit.core.exceptions import NLPError
from toolkit.core.params import RcmForm
from toolkit.model.kinematics import Kinematics
from toolkit.problem import Problem

OBJECTIVES: tuple[str, ...] = ("mu", "logmu", "mu_rcm", "logmu_rcm")
#: IPOPT return statuses that count as converged.
SUCCESS = frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level"})
NQ = 7  # the paper's arms; every size follows the problem's robot (robot.nq joints)
#: Rows of the stage residual: tip (3) + tangent RCM error (2).
N_EQ = 5
DEFAULT_GRID_DT = 0.01  # [s], 100 Hz: the offline references' grid and the NMPC's stage

# IPOPT settings of the trajectory NLP. constr_viol_tol is tightened from IPOPT's 1e-4 so
# that "converged" means feasible to 1e-9 in the original (unscaled) constraints.
IPOPT_DEFAULTS: dict[str, Any] = {
    "linear_solver": "mumps",
    "hessian_approximation": "exact",
    "tol": 1e-8,
    "constr_viol_tol": 1e-9,
    "acceptable_constr_viol_tol": 1e-8,
    "max_iter": 500,
    "print_level": 0,
    "sb": "yes",
}


def reference_grid(problem: Problem, grid_dt: float | None = DEFAULT_GRID_DT) -> np.ndarray:
    """Grid times ``k dt_g``, k = 0..N, N = floor(duration / dt_g) [s].

    Args:
        problem: the scenario (its duration).
        grid_dt: grid step [s]; ``None`` means the problem's tick ``dt``.

    Raises:
        NLPError: non-positive or non-finite step, or a step longer than the duration.
    """
    dt = problem.dt if grid_dt is None else float(grid_dt)
    if not (np.isfinite(dt) and dt > 0):
        raise NLPError(f"grid dt must be a positive number of seconds, got {grid_dt!r}")
    n = int(np.floor(problem.duration / dt + 1e-9))
    if n < 1:
        raise NLPError(f"grid dt {dt} s is longer than the duration {problem.duration} s")
    return np.arange(n + 1) * dt



def check_objective(objective: str) -> None:
    """Raise :class:`NLPError` unless ``objective`` is one of :data:`OBJECTIVES`."""
    if objective not in OBJECTIVES:
        raise NLPError(f"unknown objective '{objective}'; allowed: {', '.join(OBJECTIVES)}")


def objective_for_t3(problem: Problem, log: bool = False) -> str:
    """The stage objective that maximises what the problem's T3 task maximises.

    ``[params.qp] t3 = "mu"`` gives ``mu`` (``logmu`` with ``log``), ``"mu_rcm"`` gives
    ``mu_rcm`` (``logmu_rcm``): the offline optimum and the NMPC then score the same
    dexterity as the tick QP's T3 row.
    """
    base = "mu_rcm" if problem.qp_params.t3 == "mu_rcm" else "mu"
    return ("log" + base) if log else base


class StageFunctions:
    """Per-stage CasADi Functions of one problem (trocar fixed, target as an input).

    Attributes:
        eq: ``(q (n,), X_d (3,)) -> [tip - X_d; e_rcm_tangent]`` (5,).
        eq_jac: ``(q, X_d) -> (residual (5,), [J_T; J_rcm] (5, n))``.
        phi: ``q -> mu``, ``log mu``, ``mu_rcm`` or ``log mu_rcm`` (the objective of one stage).
        mu: ``q -> mu``.
    """

    def __init__(self, problem: Problem, objective: str = "mu", kin: Kinematics | None = None):
        check_objective(objective)
        self.objective = objective
        self.kin = kin or Kinematics(problem.robot)
        k = self.kin
        r = ca.DM(np.asarray(problem.r_rcm, dtype=float))
        xd = ca.SX.sym("X_d", 3)
        e_rcm = ca.substitute(k.e_rcm[RcmForm.TANGENT], k.r_rcm, r)
        res = ca.vertcat(k.tip - xd, e_rcm)
        self.eq = ca.Function("stage_eq", [k.q, xd], [res], ["q", "X_d"], ["res"])
        self.eq_jac = ca.Function("stage_eq_jac", [k.q, xd], [res, ca.jacobian(res, k.q)],
                                  ["q", "X_d"], ["res", "A"])
        self.mu = ca.Function("stage_mu", [k.q], [k.mu], ["q"], ["mu"])
        phi = {"mu": lambda: k.mu, "logmu": lambda: k.logmu,
               "mu_rcm": lambda: ca.substitute(k.mu_rcm, k.r_rcm, r),
               "logmu_rcm": lambda: ca.substitute(k.logmu_rcm, k.r_rcm, r)}[objective]()
        self.phi = ca.Function("stage_phi", [k.q], [phi], ["q"], ["phi"])
        self.grad_mu = ca.Function("stage_grad_mu", [k.q], [k.grad_mu], ["q"], ["grad_mu"])
        self._eq_jac_fast: Any = None

    @property
    def eq_jac_fast(self) -> Any:
        """``eq_jac`` compiled and buffered (:class:`toolkit.core.cache.FastFunction`), built once."""
        if self._eq_jac_fast is None:
            from toolkit.core.cache import FastFunction

            ins = self.eq_jac.sx_in()
            self._eq_jac_fast = FastFunction(ca.Function(
                "stage_eq_jac_dense", ins, [ca.densify(v) for v in self.eq_jac.call(ins)],
                ["q", "X_d"], ["res", "A"]))
        return self._eq_jac_fast


def stages_for(problem: Problem, objective: str, stages: StageFunctions | None
               ) -> StageFunctions:
    """``stages`` if it has this objective, else new ones (reusing its kinematics)."""
    if stages is not None and stages.objective == objective:
        return stages
    return StageFunctions(problem, objective, kin=stages.kin if stages is not None else None)


_STAGE_CACHE: dict[str, ca.Function] = {}


def stage_function(problem: Problem, objective: str = "mu") -> ca.Function:
    """``(q (n,), t) -> (res (5,), phi)``: the stage residual and objective at time t.

    ``res = [f1(q) - X_d(t); E_rcm^tangent(q)]`` and ``phi`` are those of
    :class:`StageFunctions` with the target ``X_d(t)`` of the problem's trajectory (an
    expression of t, for an NLP whose only time input is its start time). An SX Function,
    cached per process by its content.
    """
    st = StageFunctions(problem, objective)
    q = ca.SX.sym("q", problem.robot.nq)
    t = ca.SX.sym("t")
    res = st.eq(q, problem.trajectory.expr(t))
    f = ca.Function("mpc_stage", [q, t], [res, st.phi(q)], ["q", "t"], ["res", "phi"])
    key = hashlib.sha256(f.serialize().encode()).hexdigest()[:24]
    return _STAGE_CACHE.setdefault(key, f)


def objective_scale(stages: StageFunctions, q0: np.ndarray) -> tuple[float, float]:
    """``(scale, phi(q0))``: the objective's scale ``|phi(q0)|`` (1 when that is ~0 or not finite)."""
    phi0 = float(stages.phi(np.asarray(q0, dtype=float)))
    scale = abs(phi0) if np.isfinite(phi0) and abs(phi0) > 1e-6 else 1.0
    return scale, phi0


def project_to_constraints(st: StageFunctions, q: np.ndarray, X_d: np.ndarray,
                           q_min: np.ndarray, q_max: np.ndarray, max_newton: int = 20,
                           tol: float = 1e-12) -> tuple[np.ndarray, bool]:
    """Gauss-Newton projection of q onto {tip(q) = X_d, e_rcm(q) = 0} (minimum-norm steps).

    Steps ``dq = -A^+ r`` with ``r = [tip - X_d; e_rcm]``, ``A = [J_T; J_rcm]``, clipped to
    the position limits, until ``|r|_inf <= tol``.

    Returns:
        The projected q (n,) and whether the residual reached ``tol``.
    """
    cur = np.asarray(q, dtype=float).copy()
    f = st.eq_jac_fast
    for _ in range(max_newton):
        o = f(cur, X_d)  # views, read before the next call
        r, A = o["res"], o["A"]
        if not np.all(np.isfinite(r)):
            return cur, False
        if np.max(np.abs(r)) <= tol:
            return cur, True
        step = np.linalg.lstsq(np.asarray(A), -r, rcond=None)[0]
        cur = np.clip(cur + step, q_min, q_max)
    r = np.asarray(st.eq(cur, X_d)).ravel()
    return cur, bool(np.max(np.abs(r)) <= tol)


# ---------------------------------------------------------------------------- solver set-up
def nlpsol(name: str, plugin: str, nlp: dict, opts: dict,
           error: type[Exception] = NLPError) -> ca.Function:
    """``casadi.nlpsol``; a build failure raises ``error`` with CasADi's last line."""
    try:
        return ca.nlpsol(name, plugin, nlp, opts)
    except RuntimeError as e:
        raise error(f"cannot build the {plugin} solver: {str(e).splitlines()[-1]}") from e


def compiled_nlpsol(name: str, plugin: str, nlp: dict, opts: dict, compile: bool,
                    oracles: tuple[str, ...] | None = None,
                    error: type[Exception] = NLPError) -> tuple[ca.Function, bool | None]:
    """``casadi.nlpsol`` with its oracle Functions compiled to C and cached on disk.

    The solver is built once as CasADi would build it; each oracle it made (``nlp_jac_g``,
    ``nlp_hess_l``, ... : CasADi's own AD Functions of this NLP; all of them, or those named
    in ``oracles``) is compiled by :func:`toolkit.core.cache.compiled` (a shared library
    keyed by a hash of the Function's serialisation, the CasADi version and the compiler
    flags: everything the NLP depends on is in it), and the solver is rebuilt with those in
    its Function cache (CasADi's ``cache`` option), so it evaluates the compiled code. The
    solver object itself is not cached (HPIPM cannot be deserialised); building it takes
    milliseconds. Without a compiler, or with ``compile=False``, the solver evaluates its
    oracles in the CasADi VM.

    Returns:
        The solver and whether every compiled oracle was already on disk (None: not compiled).

    Raises:
        ``error``: CasADi could not build the solver.
    """
    from toolkit.core.cache import compile_enabled, compiled, function_key, is_cached

    solver = nlpsol(name, plugin, nlp, opts, error)
    if not (compile and compile_enabled()):
        return solver, None
    names = [n for n in solver.get_function() if oracles is None or n in oracles]
    funcs = {n: solver.get_function(n) for n in names}
    keys = {n: function_key(f, "-O1") for n, f in funcs.items()}
    cached = all(is_cached(f, key=keys[n]) for n, f in funcs.items())
    fast = {n: compiled(f, key=keys[n]) for n, f in funcs.items()}
    if all(fast[n] is funcs[n] for n in funcs):  # compilation failed: the VM
        return solver, None
    return nlpsol(name, plugin, nlp, {**opts, "cache": fast}, error), cached


def jsonable_options(d: dict[str, Any]) -> dict[str, Any]:
    """Solver options with non-scalar values as strings (for run-file meta)."""
    return {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in d.items()}
