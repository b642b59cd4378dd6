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

from collections.abc import Callable

from toolkit.methods.base import Method
from toolkit.methods.mpc.horizon import HorizonNLP, Plan
from toolkit.methods.mpc.method import STAGE_FACTOR, Mpc, MpcRti
from toolkit.methods.mpc.solver import BufferedSolver, map_status
from toolkit.reference.transcription import compiled_nlpsol, stage_function

__all__ = ["STAGE_FACTOR", "BufferedSolver", "HorizonNLP", "Mpc", "MpcRti", "Plan",
           "compiled_nlpsol", "map_status", "methods", "stage_function"]


def methods() -> dict[str, Callable[..., Method]]:
    """The receding-horizon NMPC family: converged and real-time iteration."""
    return {"mpc": Mpc, "mpc-rti": MpcRti}
