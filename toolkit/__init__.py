"""rcmkit: RCM-constrained manipulability control of a surgical arm, on identical problems.

Import name ``toolkit``; console script ``rcmkit``. This module is the public API: plugins,
notebooks and the examples import from here only (deeper paths are the package's own
layout and may move)::

    from toolkit import Method, CommandKind, Status, TickSolution, check_options, register_method
    from toolkit import ReducedQPEvaluator, Kinematics, kkt_residuals  # the tick's data
    from toolkit import load_problem, make_method, run

Your own method: subclass :class:`Method` and :func:`register_method` it, or ship it as a
plugin in the entry-point group ``rcmkit.methods`` (``docs/METHODS.md``).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: public name -> the module that defines it (imported on first use: ``import toolkit`` and
#: ``rcmkit --help`` do not import CasADi, Pinocchio or the solvers)
_PUBLIC = {
    "Method": "toolkit.methods.base",
    "CommandKind": "toolkit.methods.base",
    "kkt_residuals": "toolkit.methods.base",
    "TickSolution": "toolkit.methods.base",
    "Status": "toolkit.methods.base",
    "check_options": "toolkit.methods.base",
    "joint_box": "toolkit.methods.base",
    "register_method": "toolkit.methods.registry",
    "make_method": "toolkit.methods.registry",
    "available_methods": "toolkit.methods.registry",
    "ReducedQPEvaluator": "toolkit.tickqp",
    "TickQPBuilder": "toolkit.tickqp",
    "Kinematics": "toolkit.model.kinematics",
    "Problem": "toolkit.problem",
    "load_problem": "toolkit.problem",
    "run": "toolkit.sim.loop",
    "RunResult": "toolkit.sim.loop",
    "load_run": "toolkit.core.runfile",
    "RcmkitError": "toolkit.core.exceptions",
}

__all__ = [
    "__version__",
    "CommandKind",
    "Kinematics",
    "Method",
    "Problem",
    "RcmkitError",
    "ReducedQPEvaluator",
    "RunResult",
    "Status",
    "TickQPBuilder",
    "TickSolution",
    "available_methods",
    "check_options",
    "joint_box",
    "kkt_residuals",
    "load_problem",
    "load_run",
    "make_method",
    "register_method",
    "run",
]

if TYPE_CHECKING:
    from toolkit.core.exceptions import RcmkitError
    from toolkit.core.runfile import load_run
    from toolkit.methods.base import (
        CommandKind,
        Method,
        Status,
        TickSolution,
        check_options,
        joint_box,
        kkt_residuals,
    )
    from toolkit.methods.registry import available_methods, make_method, register_method
    from toolkit.model.kinematics import Kinematics
    from toolkit.problem import Problem, load_problem
    from toolkit.sim.loop import RunResult, run
    from toolkit.tickqp import ReducedQPEvaluator, TickQPBuilder


def __getattr__(name: str) -> Any:
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'toolkit' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))
