"""The compiled evaluator of the tick QP: one fused, buffered CasADi call per tick.

:class:`TickEvaluator` is the one evaluator type. It is one CasADi Function of
``(q, t, qdot, p)`` whose outputs are named expressions of the tick's symbols
(:class:`toolkit.tickqp.symbols.TickQPSymbols`), compiled and cached on disk when a C compiler
exists (:class:`toolkit.core.cache.FastFunction`; ``RCMKIT_COMPILE=0`` keeps CasADi's VM) and
called through preallocated buffers. The parameter vector ``p``
(:func:`toolkit.tickqp.symbols.param_vector`) is written once, into the input buffer
:attr:`TickEvaluator.p` itself. Nothing is allocated per call. The returned arrays are views
that the next call overwrites, so copy what you keep.

Two forms, one per form of the QP:

* :class:`ReducedQPEvaluator`: the reduced QP ``P, c, A, b, lb, ub``. It adds a check vector
  ``[sum of every entry, min(ub - lb)]``, so finiteness and an empty box cost two scalar
  tests. With ``task=True`` it also returns the task quantities ``J, J_rcm, v_d, v_rcm, mu,
  grad_logmu, mu_t3, grad_logmu_t3`` (for the null-space controller and the RNN of Jin et al.). ``extra`` adds
  solver-specific layouts (DAQP's stacked bounds, quadprog's constraint matrix), so a solver
  reads these arrays as they are. ``mu_t3, grad_logmu_t3`` are the T3 objective the weight
  set selects (``Weights.t3``: mu itself, or mu_rcm) and its log-gradient.
  :meth:`ReducedQPEvaluator.reduced_qp` returns the :class:`toolkit.tickqp.reduced.ReducedQP`
  of views.
* :class:`PaperFormEvaluator`: the paper form ``W, l``, with its exact time derivatives
  ``W_dot, l_dot`` when ``derivatives=True``, next to the reduced QP. The neural networks
  on the paper form use it.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import casadi as ca
import numpy as np

from toolkit.core.cache import FastFunction, dense_function
from toolkit.core.params import Weights
from toolkit.problem import Problem
from toolkit.tickqp.reduced import ReducedQP
from toolkit.tickqp.symbols import TickQPSymbols, param_vector, tick_qp_symbols

#: The reduced QP's outputs, in :class:`ReducedQP` order.
REDUCED = ("P", "c", "A", "b", "lb", "ub")
#: The task quantities of ``ReducedQPEvaluator(..., task=True)``.
TASK = ("J", "J_rcm", "v_d", "v_rcm", "mu", "grad_logmu", "mu_t3", "grad_logmu_t3")

#: A further output: a name and a function of the tick's symbols giving its SX expression.
Extra = dict[str, Callable[[TickQPSymbols], ca.SX]]


class TickEvaluator:
    """Named SX quantities of the tick as one compiled, buffered call of ``(q, t, qdot, p)``.

    Args:
        problem: the scenario (robot, path shape and RCM form select the symbols).
        outputs: name -> SX expression (of ``sym.inputs``).
        name: the Function's name (the disk cache keys on its serialisation too).
        weights: weight set of ``p`` (default ``problem.qp_params``).
        uses_qdot: whether an output depends on ``qdot`` (else ``qdot`` is never written).
        compile: compile the Function (cached) when a C compiler exists.

    Attributes:
        sym: the :class:`TickQPSymbols`; fast: the :class:`FastFunction`; out: the output
        views by name; p: the parameter vector (the input buffer itself: writing into it
        changes the next call).
    """

    def __init__(self, problem: Problem, outputs: dict[str, ca.SX], name: str,
                 weights: Weights | None = None, uses_qdot: bool = False,
                 compile: bool = True, sym: TickQPSymbols | None = None):
        self.sym = sym if sym is not None else symbols_for(problem, weights)
        f = dense_function(name, self.sym.inputs, outputs, ["q", "t", "qdot", "p"])
        self.fast = FastFunction(f, compile=compile)
        self._q, self._t, self._qdot, self.p = self.fast.inputs
        self.p[:] = param_vector(problem, weights)
        self._uses_qdot = uses_qdot
        self._eval = self.fast._eval
        self.out = self.fast.out

    def __call__(self, q: np.ndarray, t: float,
                 qdot: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Evaluate at (q, t, qdot) (qdot: zero when None; only read if an output uses it)."""
        self._q[:] = q
        self._t[0] = t
        if self._uses_qdot:
            self._qdot[:] = 0.0 if qdot is None else qdot
        self._eval()
        return self.out


def symbols_for(problem: Problem, weights: Weights | None) -> TickQPSymbols:
    """The tick symbols of ``problem`` with the T3 objective of ``weights`` (default qp_params)."""
    return tick_qp_symbols(problem, t3=(problem.qp_params if weights is None else weights).t3)


def _reduced_outputs(sym: TickQPSymbols) -> dict[str, ca.SX]:
    return {k: getattr(sym, k) for k in REDUCED}


def _with_extra(sym: TickQPSymbols, outs: dict[str, ca.SX], extra: Extra | None) -> str:
    for k, fn in (extra or {}).items():
        outs[k] = fn(sym)
    return "".join(f"_{k}" for k in sorted(extra or {}))


class ReducedQPEvaluator(TickEvaluator):
    """The reduced tick QP (and optionally the task quantities) as one compiled call.

    Args:
        problem: the scenario (its RCM form is the form of the rows of A).
        weights: weight set (default ``problem.qp_params``).
        task: also output the task quantities :data:`TASK`.
        extra: name -> function of the :class:`TickQPSymbols` giving a further SX output.
        compile: compile the Function (cached) when a C compiler exists.

    Attributes:
        qp: the :class:`ReducedQP` of views into the output buffers (every call overwrites
        it); check: ``[sum of every QP entry, min(ub - lb)]``; n, m_eq: variables, equalities.
    """

    def __init__(self, problem: Problem, weights: Weights | None = None, task: bool = False,
                 extra: Extra | None = None, compile: bool = True):
        sym = symbols_for(problem, weights)
        outs = _reduced_outputs(sym)
        allv = ca.vertcat(ca.vec(sym.P), sym.c, ca.vec(sym.A), sym.b, sym.lb, sym.ub)
        outs["check"] = ca.vertcat(ca.sum1(allv), ca.mmin(sym.ub - sym.lb))
        if task:
            outs.update({k: getattr(sym, k) for k in TASK})
        tail = _with_extra(sym, outs, extra)
        name = f"tick_reduced_{sym.rcm_form}_{sym.t3}{'_task' if task else ''}{tail}"
        super().__init__(problem, outs, name, weights, compile=compile, sym=sym)
        self.n = problem.robot.nq
        self.m_eq = int(sym.A.shape[0])
        o = self.out
        self.qp = ReducedQP(o["P"], o["c"], o["A"], o["b"], o["lb"], o["ub"])
        self.check = o["check"]

    def reduced_qp(self, q: np.ndarray, t: float) -> ReducedQP:
        """Write the QP at (q, t) into the buffers; returns :attr:`qp` (views)."""
        self._q[:] = q
        self._t[0] = t
        self._eval()
        return self.qp

    def usable(self) -> str:
        """'' when the last call's data are finite with a non-empty box, else the reason."""
        s, gap = self.check[0], self.check[1]
        if math.isfinite(s) and gap >= 0.0:
            return ""
        d = self.qp
        if (d.lb > d.ub).any():
            return "empty joint-limit box (lb > ub)"
        bad = [k for k, v in d._asdict().items() if not np.isfinite(v).all()]
        return f"non-finite QP data ({', '.join(bad)})" if bad else ""


class PaperFormEvaluator(TickEvaluator):
    """The paper form W z = l (25) and the reduced QP of a tick as one compiled call.

    Raises:
        OptionError: the weight set's ``t3`` is ``mu_rcm`` (the paper form's T3 rows are mu's).

    Args:
        problem: the scenario (its RCM form is the form of W).
        weights: weight set (default ``problem.qp_params``).
        derivatives: also output ``W_dot`` and ``l_dot`` (they read ``qdot``).
        extra: further named SX outputs of the tick symbols.
        compile: compile the Function.

    Attributes:
        N: the size of z; n_eq: the equality rows of the reduced QP.
    """

    def __init__(self, problem: Problem, weights: Weights | None = None,
                 derivatives: bool = False, extra: Extra | None = None,
                 compile: bool = True):
        sym = symbols_for(problem, weights)
        outs: dict[str, ca.SX] = {"W": sym.W, "l": sym.l, **_reduced_outputs(sym)}
        if derivatives:
            outs["W_dot"] = sym.W_dot
            outs["l_dot"] = sym.l_dot
        tail = _with_extra(sym, outs, extra)
        name = f"tick_paper_{sym.rcm_form}{'_d' if derivatives else ''}{tail}"
        super().__init__(problem, outs, name, weights, uses_qdot=derivatives, compile=compile,
                         sym=sym)
        self.N = sym.N
        self.n_eq = 3 + sym.n_rcm
