"""rcmkit: RCM-constrained manipulability control of a 7-DoF surgical arm, on identical QPs.

Import name ``toolkit``; console script ``rcmkit``.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
