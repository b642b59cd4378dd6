"""Where the shipped problems and studies are: the package data, or the source checkout.

An install maps the repository's top-level ``problems/`` and ``studies/`` to the packages
``toolkit.problems`` and ``toolkit.studies`` (``package-dir`` in pyproject.toml) and they
are read through :mod:`importlib.resources`. When ``toolkit`` itself is imported from a
source checkout (a folder holding ``pyproject.toml``, ``problems/`` and ``studies/`` beside
``toolkit/``: an editable install, or a checkout on ``sys.path``), that checkout's folders
are used, so a checkout always runs its own problems and studies.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def checkout_root() -> Path | None:
    """The source checkout ``toolkit`` is imported from, or None for an installed package."""
    root = Path(__file__).resolve().parents[2]  # toolkit/core/resources.py -> the checkout
    if all((root / p).exists() for p in ("pyproject.toml", "problems", "studies")):
        return root
    return None


def _data_dir(package: str, folder: str) -> Path:
    root = checkout_root()
    if root is not None:
        return root / folder
    try:
        return Path(str(resources.files(package)))
    except ModuleNotFoundError:  # neither installed nor a checkout: nothing is shipped
        return Path(__file__).resolve().parents[1] / folder


def problems_dir() -> Path:
    """The folder of the shipped problem files ``<name>.toml``."""
    return _data_dir("toolkit.problems", "problems")


def studies_dir() -> Path:
    """The folder of the shipped study scripts ``<name>.py``."""
    return _data_dir("toolkit.studies", "studies")
