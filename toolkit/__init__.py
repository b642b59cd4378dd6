"""rcmkit: RCM-constrained manipulability control of a 7-DoF surgical arm, on identical QPs.

Import name ``toolkit``; console script ``rcmkit``. Your own method: subclass
:class:`toolkit.methods.base.Method` and :func:`register_method` it, or ship it as a plugin
in the entry-point group ``rcmkit.methods`` (``docs/METHODS.md``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

__all__ = ["__version__", "register_method"]

if TYPE_CHECKING:
    from toolkit.methods.registry import register_method


def __getattr__(name: str) -> Any:
    # Lazy: ``import toolkit`` (and ``rcmkit --help``) does not import CasADi and the solvers.
    if name == "register_method":
        from toolkit.methods.registry import register_method

        return register_method
    raise AttributeError(f"module 'toolkit' has no attribute {name!r}")
