"""The per-tick QP (22) of rcmkit: its symbols, the reduced QP, the compiled evaluator, feasibility.

One concept per module:

* :mod:`toolkit.tickqp.symbols`: :class:`TickQPSymbols`, the QP (22) in CasADi SX (reduced
  convex form and the paper form W z = l (25)) for one robot, path shape and RCM form, as
  expressions of ``(q, t, qdot, p)``; :func:`tick_qp_symbols` caches them per problem;
  :func:`param_vector` is ``p``;
* :mod:`toolkit.tickqp.reduced`: :class:`ReducedQP`, the one numeric QP type, and its KKT
  residuals (qpsolvers' definitions, in SX, compiled and in numpy);
* :mod:`toolkit.tickqp.evaluator`: :class:`TickEvaluator`, the one compiled evaluator type,
  in its two forms :class:`ReducedQPEvaluator` and :class:`PaperFormEvaluator`;
* :mod:`toolkit.tickqp.at_state`: :class:`TickQPAtState`, the inspectable, savable QP at one
  state, made by :class:`TickQPBuilder`;
* :mod:`toolkit.tickqp.feasibility`: whether a tick's tasks fit in the joint-limit box, and
  the relaxed fallback.
"""

from toolkit.tickqp.at_state import TickQPAtState, TickQPBuilder, tick_qp_at_state
from toolkit.tickqp.evaluator import PaperFormEvaluator, ReducedQPEvaluator, TickEvaluator
from toolkit.tickqp.reduced import ReducedQP
from toolkit.tickqp.symbols import (
    LAYOUT,
    NQ,
    ParamLayout,
    TickQPSymbols,
    check_rcm_form,
    param_layout,
    param_vector,
    tick_qp_symbols,
)

__all__ = [
    "LAYOUT", "NQ", "PaperFormEvaluator", "ParamLayout", "ReducedQP", "ReducedQPEvaluator",
    "TickEvaluator", "TickQPAtState", "TickQPBuilder", "TickQPSymbols", "check_rcm_form",
    "param_layout", "param_vector", "tick_qp_at_state", "tick_qp_symbols",
]
