"""Optimality gaps: how far a run's manipulability lies below the offline optimum, and when it counts.

The gap of a run against a reference is ``(mu* - mu) / mu*`` per reference grid time
(:func:`optimality_gap`). It means something only for a run that keeps the equality tasks:
a run that leaves them can beat mu* by leaving them. :func:`gap_feasibility` is the strict
rule: a run's gap counts only when its tracking and RCM errors after 1 s stay within
:data:`FEASIBLE_ERROR_FLOOR_MULTIPLE` times their error floors
(:mod:`toolkit.analysis.floors`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.analysis.floors import ZohErrorFloors
from toolkit.core.exceptions import NLPError
from toolkit.reference import ReferenceResult


def series_of(x: Any) -> Mapping[str, np.ndarray]:
    """The time series of a run or reference: a mapping, a result, or a run/reference file."""
    if isinstance(x, (str, Path)):
        from toolkit.core.runfile import load_series

        return load_series(x)[0]
    if isinstance(x, ReferenceResult):
        return x.series()
    if hasattr(x, "series") and isinstance(x.series, Mapping):  # RunResult
        return x.series
    if isinstance(x, Mapping):
        return x
    raise NLPError(f"expected a series mapping, a result or a file path, got {type(x).__name__}")


def optimality_gap(run_series: Any, reference_series: Any) -> dict[str, Any]:
    """Per-tick optimality gap ``(mu* - mu) / mu*`` of a run against a reference.

    The run's manipulability is linearly interpolated at the reference's grid times (exact
    picking when the grid is a multiple of the run's dt); reference times outside the run's
    time span are left out.

    Args:
        run_series: a run (series mapping with ``t`` and ``manipulability``, a RunResult, or
            a file path).
        reference_series: a reference (same kinds, or a :class:`ReferenceResult`).

    Returns:
        ``t`` (M,), ``mu_ref`` (M,), ``mu_run`` (M,), ``gap`` (M,), and the summary ``mean``,
        ``p95``, ``max``, ``min`` (floats), ``points`` (M).

    Raises:
        NLPError: missing keys, no overlap in time, or a non-positive / non-finite mu*.
    """
    run = series_of(run_series)
    ref = series_of(reference_series)
    for name, s in (("run", run), ("reference", ref)):
        if "t" not in s or "manipulability" not in s:
            raise NLPError(f"{name} series needs 't' and 'manipulability'")
    t_run = np.asarray(run["t"], dtype=float)
    mu_run_all = np.asarray(run["manipulability"], dtype=float)
    t_ref = np.asarray(ref["t"], dtype=float)
    mu_ref_all = np.asarray(ref["manipulability"], dtype=float)
    eps = 1e-9 * max(1.0, float(np.max(np.abs(t_ref))))
    keep = (t_ref >= t_run[0] - eps) & (t_ref <= t_run[-1] + eps)
    if not keep.any():
        raise NLPError("the run and the reference do not overlap in time")
    t = t_ref[keep]
    mu_ref = mu_ref_all[keep]
    if not (np.all(np.isfinite(mu_ref)) and np.all(mu_ref > 0)):
        raise NLPError("reference manipulability must be positive and finite")
    mu_run = np.interp(t, t_run, mu_run_all)
    gap = (mu_ref - mu_run) / mu_ref
    return {
        "t": t, "mu_ref": mu_ref, "mu_run": mu_run, "gap": gap,
        "mean": float(np.mean(gap)), "p95": float(np.percentile(gap, 95)),
        "max": float(np.max(gap)), "min": float(np.min(gap)), "points": int(len(t)),
    }


#: A run's gap counts only when its tracking and RCM errors after 1 s stay within this
#: multiple of their error floors (:func:`toolkit.analysis.floors.reference_error_floors`).
FEASIBLE_ERROR_FLOOR_MULTIPLE = 3.0


def gap_feasibility(tracking_after_1s: float | None, rcm_after_1s: float | None,
                    floor: float | ZohErrorFloors,
                    multiple: float = FEASIBLE_ERROR_FLOOR_MULTIPLE) -> dict[str, Any]:
    """The strict rule under which a run's optimality gap counts.

    A run counts (``feasible``) only if its tracking and RCM errors after 1 s are both at
    most ``multiple`` times their error floor (default 3): a run that leaves the equality
    tasks can beat mu* by leaving them, so its gap means nothing. ``floor`` is a
    :class:`~toolkit.analysis.floors.ZohErrorFloors` (one error floor per task,
    :func:`~toolkit.analysis.floors.reference_error_floors`) or one number for both tasks
    (:func:`~toolkit.analysis.floors.discretisation_error_floor`). ``violation_floors`` is
    the larger of ``error / floor`` over the two tasks (how many error floors the worse
    error is), reported beside every gap; None errors (no data after 1 s) are not feasible.
    """
    ft, fr = (floor.tracking, floor.rcm) if isinstance(floor, ZohErrorFloors) else (floor, floor)
    bound = {"feasible_bound_tracking_m": multiple * ft, "feasible_bound_rcm_m": multiple * fr}
    if tracking_after_1s is None or rcm_after_1s is None or not (ft > 0 and fr > 0):
        return {"feasible": False, "violation_floors": None, **bound}
    worst = max(float(tracking_after_1s) / ft, float(rcm_after_1s) / fr)
    return {"feasible": bool(worst <= multiple), "violation_floors": worst, **bound}

