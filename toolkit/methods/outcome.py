"""The outcome of a whole run from its tick statuses: did the method do its job?

A tick **counts for the method** when the method produced its own command within the
limits: status ``optimal``, ``ok`` or ``inaccurate`` (a command that misses a tolerance is
still the method's answer), or ``infeasible`` on a tick the run's feasibility record also
finds infeasible (no method can do better there). Every other tick is a **failure of the
method**: ``failed`` (it raised or returned no point), ``nan``, ``timeout``,
``outside_limits``, ``not_installed``, and ``infeasible`` where the record finds the tick
feasible.

The **success rate** is the share of ticks that count for the method. A run **fails** (the
CLI's exit code 3, "ran, but the method failed"; ``compare`` and the studies show it as
``failed``) when its success rate is below :data:`RUN_SUCCESS_MIN` (0.9: more than one tick
in ten failed) or when every tick failed.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

#: A run whose success rate is below this has failed (exit code 3).
RUN_SUCCESS_MIN = 0.9
#: Statuses of a tick on which the method produced its own command within the limits.
COUNTING = frozenset({"optimal", "ok", "inaccurate"})


def run_outcome(status: Sequence[str] | np.ndarray,
                tick_feasible: Sequence[bool] | np.ndarray | None = None) -> dict[str, Any]:
    """``success_rate``, ``method_failed`` and ``failure`` (one line, or None) of a run.

    Args:
        status: the per-tick statuses.
        tick_feasible: the run's feasibility record (None: an ``infeasible`` tick counts as
            a failure only when the method says so and nothing contradicts it, i.e. it counts
            for the method).
    """
    st = np.asarray([str(s) for s in status], dtype=object)
    n = len(st)
    if n == 0:
        return {"success_rate": None, "method_failed": False, "failure": None}
    counts = np.isin(st, list(COUNTING))
    infeasible = st == "infeasible"
    if tick_feasible is None:
        counts |= infeasible
    else:
        counts |= infeasible & ~np.asarray(tick_feasible, dtype=bool)[:n]
    rate = float(counts.sum()) / n
    failed = rate < RUN_SUCCESS_MIN
    failure = None
    if failed:
        bad, k = np.unique(st[~counts], return_counts=True)
        worst = ", ".join(f"{b} {c}" for b, c in sorted(zip(bad, k), key=lambda x: -x[1]))
        failure = (f"the method failed on {n - int(counts.sum())} of {n} ticks ({worst}); "
                   f"success rate {rate:.3g} < {RUN_SUCCESS_MIN:g}")
    return {"success_rate": rate, "method_failed": failed, "failure": failure}
