"""Provenance: with what, where and from which code a result was computed.

Run files, references, benchmarks and study reports record :func:`versions` (rcmkit and
the numerical libraries), :func:`machine` (CPU, cores, platform) and, for reports,
:func:`provenance` (plus the date, the git commit and the command line).
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def versions() -> dict[str, str]:
    """Versions of rcmkit and the numerical libraries it uses."""
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("rcmkit", "casadi", "numpy", "pin", "qpsolvers", "proxsuite", "clarabel", "osqp",
                "daqp", "piqp", "quadprog", "highspy", "cvxpy", "scipy"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def machine() -> dict[str, Any]:
    """CPU and platform of this machine."""
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform()}


def _git(args: Sequence[str], cwd: Path) -> str | None:
    """Stdout of ``git ARGS`` run in ``cwd`` (stripped), or None if git fails or is missing."""
    try:
        r = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def git_commit(repo: str | Path | None = None) -> str | None:
    """The git commit the rcmkit code comes from (``+dirty`` if modified), or None.

    ``+dirty`` marks uncommitted changes to tracked files outside ``reports/`` (the
    generated reports, which the studies themselves rewrite, do not count).

    Without ``repo``: the checkout that holds this very module, i.e. an editable install or
    a source tree on ``sys.path``. A regular install (site-packages) is no checkout, and
    neither is a package that merely sits below an unrelated or ignored folder of one (a
    ``.venv`` inside a checkout): this file must be tracked there. Then the answer is None,
    and the installed version is in :func:`versions` (``rcmkit``). Never raises.

    Args:
        repo: a folder of the checkout to ask instead (no tracking check).
    """
    if repo is not None:
        where = Path(repo)
    else:
        here = Path(__file__).resolve()
        where = here.parent
        if not where.is_dir() or _git(["ls-files", "--error-unmatch", "--", here.name], where) is None:
            return None
    head = _git(["rev-parse", "HEAD"], where)
    if not head:
        return None
    # Dirty means changed code or data, not the generated reports: a run of several studies
    # rewrites the committed reports/ one after the other, and the later ones are still
    # computed by the clean commit.
    top = _git(["rev-parse", "--show-toplevel"], where)
    dirty = _git(["status", "--porcelain", "--untracked-files=no", "--", ".",
                  ":(exclude)reports"], Path(top) if top else where)
    return head + ("+dirty" if dirty else "")


def provenance(**extra: Any) -> dict[str, Any]:
    """Where and with what a result was computed.

    Returns:
        ``date`` (ISO 8601), ``versions`` (rcmkit, python, casadi, solvers, ...),
        ``machine`` (cpu, cores, platform), ``git_commit``, ``command`` (argv), plus ``extra``
        (e.g. ``problem=``, ``seed=``, ``elapsed_s=``).
    """
    out: dict[str, Any] = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "versions": versions(),
        "machine": machine(),
        "git_commit": git_commit(),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else "",
    }
    out.update(extra)
    return out
