"""Receding-horizon NMPC: the offline trajectory NLP cut to N stages, re-solved online.

At a solve tick with measured configuration ``q`` at time ``t``, on stages of length
``h_0 = replan dt`` (the time the first command is held: one tick by default) and then
``h = stage_dt`` (default ``10 dt``, 0.01 s at 1 kHz: the offline reference's grid), with
knots ``tau_0 = 0``, ``tau_{i+1} = tau_i + h_i``::

    max_{q_1..q_N, qd_0..qd_{N-1}}  sum_{i=1..N} phi(q_i),     phi = mu or log mu
    s.t.  q_0 = q                                          (measured state, a bound)
          q_{i+1} = q_i + h_i qd_i                         i = 0..N-1
          e_i = c_i e_0 + s+_i - s-_i,  s+_i, s-_i >= 0    i = 1..N    (task contraction)
          q_min <= q_i <= q_max                            i = 1..N
          -qd_max <= qd_i <= qd_max                        i = 0..N-1
          max(-qd_max, alpha (q_min - q)) <= qd_0 <= min(qd_max, alpha (q_max - q))

with the task errors ``e_i = [f1(q_i) - X_d(t + tau_i); E_rcm^tangent(q_i)]`` (5,), ``e_0``
those of the measured state, ``c_i = prod_{m<i} (1 - k h_m)`` with ``k = k1`` on the tip rows,
``k2`` on the RCM rows: the tick's own feedback gains (``qp_params``; option ``gains``), and
the slack ``s+, s-`` (5,) of each stage's task rows, penalised by ``(rho / N) sum(s+ + s-)``
in the scaled objective (option ``slack`` = rho; 0: no slack, hard contractions). Plus
``sum_i sum_j r_j qd_{i,j}^2 / N`` in the scaled objective, ``r = qd_reg`` (default 1e-3 on
the last joint only, 0 elsewhere): for a straight tool the last joint (the roll about the
shaft) moves neither the tip, nor the shaft line, nor mu, so without it q_n of the plan is not
unique (a flat direction of the NLP -- the offline reference has it too); the term picks the
slowest roll, leaves mu untouched, and lets the RTI's Newton steps converge.

**Why a contraction.** The equalities ``e_i = 0`` from the first free state on
(the offline reference's) make the plan a dead-beat feedback with gain ``1/h_0`` on the
errors -- 1000 s^-1 on a one-tick first stage, 100 s^-1 on a 10 ms one, against the tick
QP's k1 = 5 s^-1 --, which a measured (noisy, lagging) state turns into velocity spikes and
infeasible stages. An exact L1 penalty on slack variables would keep those equalities as
the target (it only makes them violable), so the plan would stay dead-beat wherever it is
feasible. The contraction instead is the discrete form of the tick law (20),
``de/dt = -k e``, sampled on the horizon's grid: stage 0 asks for ``e(t + h_0) =
(1 - k h_0) e(t)``, which the kinematic plant, holding qd_0 for exactly h_0, realises
exactly; an NMPC and a tick QP with the same k then answer the same feedback and differ
only where look-ahead matters. With ``e_0 = 0`` (a start on the path) the constraints are
the reference's equalities, so a long horizon still approaches the trajectory optimum.
``gains = 1/h`` with ``stage_dt = dt`` is the dead-beat form.

**Why slack on it (converged ``mpc``).** Where even the contraction cannot hold within the
limits somewhere in the horizon (a stretch faster than the scaled velocity box allows:
``limit_velocity`` from 0.17 s, ``infeasible_limits``), hard contractions make the whole NLP
infeasible as soon as the horizon reaches the stretch -- long before the robot does, and the
longer the horizon the earlier. The exact L1 penalty keeps the contraction as the target and
makes it violable: for ``rho`` above the task multipliers (``N |lambda|`` is 1 to 2 on the
paper path's plans, as a test measures; the default ``rho = 1e3``,
:data:`~toolkit.methods.mpc.method.SLACK_PENALTY`) the soft NLP's solution is the hard one
wherever the hard one exists (a test holds this), and elsewhere it is the plan of least
weighted violation over the horizon, within the limits. A solve whose stage-1 slack (the
command's own stage) exceeds ``PLAN_PRIMAL_TOL`` is followed, and its ticks are
``infeasible`` (extras ``fallback = "slack"``, ``task_violation`` = the stage-1 contraction
residual, reported as the primal residual, and ``plan_violation`` over the plan), as the
tick QP's relaxed ticks are; slack further ahead only is reported (``plan_violation``) and
does not change the status: the command meets its own tick's tasks. The converged default
uses IPOPT (fatrop stalls at its iteration limit with the slack, so ``solver = "fatrop"``
needs ``slack = 0``). ``mpc-rti`` keeps hard contractions by default (``slack = 0``; the
option turns the slack on there too): the paragraph below is its handling of an infeasible
step.

Where the contraction cannot hold (a path faster than the velocity limits allow:
``infeasible_limits``) and the tasks are hard (``mpc-rti``), the RTI step's QP has no
solution. ``sqpmethod``'s elastic mode (an L1 penalty on the linearised
constraints' violation) is on, but it starts only when the QP solver reports infeasibility,
and HPIPM does not: it stops with "min step" and returns its last interior-point iterate,
whose multipliers diverge (1e11 to 1e17). Detected by the multipliers' size
(:data:`~toolkit.methods.mpc.method.DIVERGED_MULTIPLIER`: the scaled NLP's are O(1)), such
a tick is ``inaccurate`` with extras ``qp_infeasible`` and ``fallback = "relax"``: it
commands the tick QP's least-squares relaxation within Omega, anchored at the previous
command (:func:`toolkit.tickqp.feasibility.proximal_relaxation`, the QP families' command
on an infeasible tick), and reports that command's task residual as its primal residual,
with no dual residual or gap (stationarity at such multipliers measures nothing: it
reached 1e21). The iterate stays the next warm start, without its multipliers (they would
enter the next step's exact Hessian). The iterate itself is not commanded: its component
along a direction the tasks barely see (a tool roll) is determined by nothing and swung
between the velocity bounds; the last feasible plan's tail (a failed solve's fallback)
drifts from the path over a long infeasible stretch.

This is :class:`toolkit.reference.TrajectoryNLP`'s transcription
(:mod:`toolkit.reference.transcription`): the same stage Functions (tip, tangent RCM error,
phi), position limits, velocity bound ``|q_{i+1} - q_i| <= qd_max h_i``, objective scaling
``1 / (N |phi(q0)|)`` and IPOPT settings. The last constraint puts the command qd_0
inside the tick box Omega of the other methods (DESIGN §2.4). The command is ``qd_0``.

**Variables** ``w = [q_0, qd_0, q_1, qd_1, ..., qd_{N-1}, q_N]`` (n + 2 n N; with slack,
``[s+_i; s-_i]`` follows each ``q_i``, i >= 1, as a control of that stage) and constraints
``g = [dyn_0, dyn_1, eq_1, ..., dyn_{N-1}, eq_{N-1}, eq_N]`` are ordered stage by stage, so
fatrop and HPIPM detect the optimal-control structure automatically. The NLP parameters are
``p = [t; e_0]`` (the measured state's errors enter as data, so each constraint involves
one stage only); the measured q enters as the bounds of q_0. The NLP is an MX graph calling
one per-stage SX Function ``(q, t) -> (residual (5,), phi)`` mapped over the horizon.

**Compiled and cached** (:func:`compiled_nlpsol`). Each solver's oracle Functions (CasADi's
own AD of this NLP: ``nlp_jac_fg``, ``nlp_hess_l``, ``nlp_grad``, ... ) are generated as C,
compiled and cached on disk by :mod:`toolkit.core.cache` (keyed by a hash of the Function's
serialisation, i.e. by the problem, N, the stage lengths, the gains, the robot record, the
objective and ``qd_reg``, and by the CasADi version and compiler flags) and handed back to
the solver through CasADi's ``cache`` option: the first process on a machine compiles,
later ones load the libraries. The solver objects are rebuilt per process (milliseconds;
HPIPM cannot be deserialised). All of it happens in :meth:`Mpc.prepare` (``setup_s``),
never in a tick.

**The tick's fast path.** The warm start is shifted in place into the solver's
preallocated input buffers (numpy), the solver is called through CasADi's buffer API
(:class:`BufferedSolver`: no conversion, no allocation), and one compiled call reads its
output buffers and returns the command (qd_0 clipped into Omega) and the KKT residuals.

**Two solve modes.**

* ``mpc``: converged, IPOPT (with the task slack, the default) or fatrop (hard tasks,
  ``slack = 0``: then the default when this CasADi has it), to tolerance (1e-8),
  warm-started from the shifted previous plan (primal, slack and multipliers).
* ``mpc-rti``: real-time iteration: one full-step SQP iteration per solve tick
  (CasADi ``sqpmethod``, ``max_iter = 1``, no line search, exact Lagrangian Hessian
  convexified block-wise by eigenvalue clipping) with the structure-exploiting QP solver
  HPIPM (fallback qrqp), from the shifted previous plan, elastic mode on (see above; option
  ``solver_options={"elastic_mode": False}`` turns it off, and a QP failure then raises and is
  a failed solve). ``reset`` converges the first plan (IPOPT, before t = 0), as RTI schemes do.

**Warm start (shift).** The previous plan, made at t_p, is interpolated at the new knots
``t + tau_i`` (piecewise linear in time, extrapolated past its end with its last velocity),
translated by ``q - q_0`` so that it starts at the measured q (its velocities kept), clipped
to the limits, and the controls are the state differences over the stage lengths; the
multipliers are interpolated the same way (clamped). Where the state is the plan's own (the
kinematic plant, reference feedback) the translation is the clipping of qd_0 into Omega, about
zero; under measured feedback it is the plant's offset from the plan, which a warm start that
only replaced q_0 would have put into qd_0 as a jump of offset / h_0 (a one-tick first stage:
1000 times the offset per second).

**Replanning.** The NLP is solved every ``replan`` ticks (default 1: every tick). In
between, the command is the plan's velocity for the stage containing the elapsed time
(the slope of the piecewise-linear plan: in the kinematic regime the robot then follows
the plan exactly), clipped into the current tick box Omega; such a tick reports the
plan's status and no residuals (extras ``replanned = False``).

**A failed solve** -- the solver reports infeasibility or failure, an SQP step's QP fails,
the iterate is not finite, the solver stopped before its first step (``iter_count`` 0
without success: an RTI step whose Hessian convexification failed), or a converged-mode
solve stops with its constraints violated by more than ``PLAN_PRIMAL_TOL`` (1e-6) -- is
never followed. The tick commands the
**last feasible plan's** velocity for the stage containing the elapsed time (its shifted
tail, clipped into Omega; ``q_dot = 0`` clipped into Omega when no plan has been feasible
yet), keeps the solver's status (``infeasible``, ``failed`` or ``nan``: never a success) and
says so in its extras (``fallback = "plan_tail"`` with ``plan_age_s``, or ``"hold"``); that
plan stays the warm start of the next solve.

**An empty box.** Where the measured q lies beyond a position limit by more than
``qd_max / alpha`` (the rigid-body plant overshooting a limit), Omega(q) is empty and no NLP
is posed: the tick is ``infeasible`` and commands the tick QP's anchored relaxation within
the repaired box ``[min(lb, ub), max(lb, ub)]``, as the QP families do, with its task
residual; the plan stays the next warm start.

**Status and residuals.** The solver's unified status maps to the toolkit's: success ->
``optimal``, limited (max iterations, acceptable level) -> ``inaccurate``, infeasible ->
``infeasible``, anything else -> ``failed``. An RTI tick is ``optimal`` only when the
iterate after its one step already meets ``tol`` (default 1e-6), otherwise ``inaccurate``:
``sqpmethod``'s own test, ``primal <= tol_pr`` and ``dual <= tol_du`` on the primal and dual
residuals below -- the very numbers the tick reports, so a tick's status and its residuals
always agree (a test holds this on every tick). The tolerance is not loosened to make one
SQP step look converged: where full-step SQP with the clipped Hessian converges slowly
(near a singularity) further iterations still move the command, and ``inaccurate`` says
so. The KKT residuals of the (scaled) NLP at the returned point are recomputed
by the compiled post-solve call (CasADi's AD of the NLP's Lagrangian; :meth:`HorizonNLP.residuals`):
primal = max(|g|_inf, bound violation), dual = ``|grad f + J_g' lam_g + lam_x|_inf``
(stationarity), gap = complementarity ``max_i |lam_x,i| * slack_i`` (the constraints g are all
equalities); on an RTI tick whose step's QP had no solution, the relaxation's task residual
only.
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
