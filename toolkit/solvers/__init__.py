"""Registry of online methods: every solver family registers its methods here.

Each family module defines ``methods() -> dict[str, factory]`` where
``factory(problem, **options) -> Method``. A family whose backend is missing is skipped
(import guarded), and asking for one of its names raises :class:`SolverNotFound` with the
``pip install`` hint.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from toolkit.exceptions import SolverNotFound, UnknownMethodError
from toolkit.problem import Problem
from toolkit.solvers.base import Method, Status, TickSolution

__all__ = ["Method", "Status", "TickSolution", "available_methods", "make_method", "registry"]

# Family modules, in the order `rcmkit list` shows them.
FAMILIES = (
    "toolkit.solvers.vprnn",
    "toolkit.solvers.neural",
    "toolkit.solvers.rnn_jin",
    "toolkit.solvers.nullspace",
    "toolkit.solvers.proxqp_warm",
    "toolkit.solvers.direct",
    "toolkit.solvers.qpsolvers_backend",
    "toolkit.solvers.cvxpy_backend",
)

_REGISTRY: dict[str, Callable[..., Method]] | None = None
_MISSING: dict[str, str] = {}


def registry() -> dict[str, Callable[..., Method]]:
    """Name -> factory for every available method (built once)."""
    global _REGISTRY
    if _REGISTRY is None:
        reg: dict[str, Callable[..., Method]] = {}
        for mod_name in FAMILIES:
            try:
                mod = importlib.import_module(mod_name)
            except ModuleNotFoundError as e:
                if e.name == mod_name:
                    continue  # family not written yet
                _MISSING[mod_name] = str(e)
                continue
            reg.update(mod.methods())
        _REGISTRY = reg
    return _REGISTRY


def available_methods() -> list[str]:
    """Names of the methods that can run here."""
    return list(registry())


def make_method(name: str, problem: Problem, **options: Any) -> Method:
    """Instantiate method ``name`` for ``problem``.

    Raises:
        UnknownMethodError: no such method (message lists the available ones).
        SolverNotFound: the method's backend is not installed.
    """
    reg = registry()
    if name not in reg:
        import difflib

        if difflib.get_close_matches(name, list(reg), n=1, cutoff=0.8):
            raise UnknownMethodError(name, list(reg))
        if name.startswith(("qp-", "cvxpy-")):
            raise SolverNotFound(
                f"method '{name}' needs a solver that is not installed here "
                f"(pip install 'qpsolvers[open_source_solvers]' cvxpy); available: {', '.join(reg)}"
            )
        raise UnknownMethodError(name, list(reg))
    return reg[name](problem, **options)
