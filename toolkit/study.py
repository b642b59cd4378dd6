"""``rcmkit study NAME``: run one of the study programs in ``studies/``.

Each study is a thin, resumable program ``studies/<name>.py`` with ``main(argv) -> int``,
also runnable as a script (``python studies/paper.py``). It writes
``reports/<name>/REPORT.md``, its figures and its results table.
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

from toolkit.exceptions import RcmkitError

STUDIES_DIR = Path(__file__).resolve().parent.parent / "studies"
REPORTS_DIR = Path(__file__).resolve().parent.parent / "reports"
STUDIES = ("paper", "solvers", "optimality", "convergence", "robustness")


class StudyError(RcmkitError):
    """Unknown study or a study that cannot start."""


def load_study(name: str):  # noqa: ANN201 - returns a module
    """Import ``studies/<name>.py`` as a module.

    Raises:
        StudyError: unknown study name.
    """
    path = STUDIES_DIR / f"{name}.py"
    if name not in STUDIES or not path.is_file():
        import difflib

        close = difflib.get_close_matches(name, STUDIES, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise StudyError(f"unknown study '{name}'{hint}; available: {', '.join(STUDIES)}")
    spec = importlib.util.spec_from_file_location(f"rcmkit_study_{name}", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def study_argv(args: argparse.Namespace) -> list[str]:
    """The argument list a study's ``main`` takes, from ``rcmkit study``'s arguments."""
    argv: list[str] = []
    if args.rerun:
        argv.append("--rerun")
    if args.quick:
        argv.append("--quick")
    if args.out:
        argv += ["--out", args.out]
    if args.jobs is not None:
        argv += ["--jobs", str(args.jobs)]
    if args.scheduler:
        argv += ["--scheduler", args.scheduler]
    return argv


def study_command(args: argparse.Namespace) -> int:
    """``rcmkit study NAME [--rerun] [--quick] [--out DIR] [--jobs N] [--scheduler ADDR]``."""
    mod = load_study(args.name)
    return int(mod.main(study_argv(args)) or 0)
