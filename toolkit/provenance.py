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
from pathlib import Path
from typing import Any

_REPO = Path(__file__).resolve().parent.parent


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


def git_commit(repo: str | Path | None = None) -> str | None:
    """``git rev-parse HEAD`` of the rcmkit checkout (``+dirty`` if modified), or None."""
    where = Path(repo) if repo else _REPO
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True,
                              text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=where, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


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
