"""Warm starts of the offline NLPs: the pointwise-feasible projection guess, runs and references.

The default initial guess of the trajectory NLP is pointwise feasible: each q_k is the
minimum-norm Gauss-Newton projection of q_{k-1} onto {tip = X_d(t_k), RCM = 0}
(:func:`ik_warm_start`, :func:`toolkit.reference.transcription.project_to_constraints`);
a run file, a reference or any series with ``t`` and ``q`` can be given instead
(:func:`load_warm_start`, resampled per joint onto the grid by :func:`resample_q`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.core.exceptions import NLPError
from toolkit.problem import Problem
from toolkit.reference.result import ReferenceResult
from toolkit.reference.transcription import NQ, StageFunctions, project_to_constraints


def ik_warm_start(problem: Problem, times: np.ndarray, stages: StageFunctions | None = None,
                  q_start: np.ndarray | None = None, max_newton: int = 20,
                  tol: float = 1e-12) -> np.ndarray:
    """Pointwise-feasible initial guess: sequential minimum-norm projection onto the constraints.

    ``q_0 = q_start`` (default ``problem.q0``); for k >= 1, q_k is
    :func:`project_to_constraints` of q_{k-1} at X_d(t_k) (the smallest joint motion that
    keeps the tip on the path and the shaft through the trocar, to first order).

    Returns:
        (N+1, 7) joint angles [rad].
    """
    st = stages or StageFunctions(problem)
    Xd = problem.trajectory.sample(times)
    q = np.empty((len(times), problem.robot.nq))
    q[0] = problem.q0 if q_start is None else q_start
    for k in range(1, len(times)):
        q[k] = project_to_constraints(st, q[k - 1], Xd[k], problem.q_min, problem.q_max,
                                      max_newton, tol)[0]
    return q


def resample_q(t_src: np.ndarray, q_src: np.ndarray, times: np.ndarray,
               nq: int = NQ) -> np.ndarray:
    """Joint angles of a series at other times (per-joint linear interpolation; clamped ends).

    Raises:
        NLPError: shapes do not match, or non-finite values.
    """
    t_src = np.asarray(t_src, dtype=float).ravel()
    q_src = np.asarray(q_src, dtype=float)
    if q_src.ndim != 2 or q_src.shape != (len(t_src), nq):
        raise NLPError(f"warm start needs q of shape ({len(t_src)}, {nq}), got {q_src.shape}")
    if not (np.all(np.isfinite(q_src)) and np.all(np.isfinite(t_src))):
        raise NLPError("warm start contains NaN or inf")
    return np.column_stack([np.interp(times, t_src, q_src[:, j]) for j in range(nq)])


def load_warm_start(source: Any, times: np.ndarray, nq: int = NQ) -> tuple[np.ndarray, str]:
    """A warm start on the grid from a run/reference file, a series dict, a result or an array.

    Args:
        source: path of an ``.npz`` written by ``rcmkit run --out`` or ``rcmkit reference``;
            a mapping with ``t`` and ``q``; a :class:`ReferenceResult`; or an (N+1, 7) array
            already on the grid.
        times: the grid (N+1,).
        nq: the robot's number of joints (the columns of q).

    Returns:
        (N+1, nq) joint angles and a short description of the source.

    Raises:
        NLPError: unreadable file or wrong shapes.
    """
    if isinstance(source, (str, Path)):
        from toolkit.core.runfile import load_series

        try:
            series, _, _ = load_series(source)
        except (OSError, ValueError, KeyError) as e:
            raise NLPError(f"cannot read warm-start file {source}: {e}") from e
        if "t" not in series or "q" not in series:
            raise NLPError(f"warm-start file {source} has no 't' and 'q' arrays")
        return resample_q(series["t"], series["q"], times, nq), f"file:{source}"
    if isinstance(source, ReferenceResult):
        return resample_q(source.t, source.q, times, nq), f"reference:{source.kind}"
    if isinstance(source, Mapping):
        return resample_q(source["t"], source["q"], times, nq), "series"
    arr = np.asarray(source, dtype=float)
    if arr.shape != (len(times), nq):
        raise NLPError(f"warm-start array must be ({len(times)}, {nq}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise NLPError("warm start contains NaN or inf")
    return arr.copy(), "array"
