"""The true optimum: the offline nonlinear programs (CasADi + IPOPT/MUMPS) and ``rcmkit reference``.

One concept per module:

* :mod:`~toolkit.reference.transcription`: the stages, objective scaling, velocity coupling
  and compiled solver set-up that the offline NLPs and the NMPC (:mod:`toolkit.methods.mpc`)
  are all written from;
* :mod:`~toolkit.reference.trajectory`: the trajectory-level reference (DESIGN §2.7), the
  whole path in one NLP;
* :mod:`~toolkit.reference.pointwise`: the pointwise reference, each grid time alone,
  multi-start;
* :mod:`~toolkit.reference.warmstart`: initial guesses (the projection guess, runs,
  references);
* :mod:`~toolkit.reference.result`: :class:`ReferenceResult`, the constraint check recomputed
  from q, and the reference file.

What a reference means for a run -- optimality gaps and error floors -- is analysis, one
layer up (:mod:`toolkit.analysis.gaps`, :mod:`toolkit.analysis.floors`).

**Exit policy of** ``rcmkit reference``: the file is always written (a failed solve keeps
IPOPT's last iterate); the command prints the status and returns 0 for
``Solve_Succeeded``/``Solved_To_Acceptable_Level`` (for the pointwise reference: at every
tick), 1 otherwise.
"""

from __future__ import annotations

from typing import Literal

from toolkit.reference.pointwise import PointwiseNLP, pointwise_reference
from toolkit.reference.result import ReferenceResult, constraint_violation, save_reference
from toolkit.reference.trajectory import TrajectoryNLP, trajectory_reference
from toolkit.reference.transcription import (
    DEFAULT_GRID_DT,
    IPOPT_DEFAULTS,
    N_EQ,
    NQ,
    OBJECTIVES,
    SUCCESS,
    StageFunctions,
    compiled_nlpsol,
    objective_scale,
    project_to_constraints,
    reference_grid,
    stage_function,
)
from toolkit.reference.warmstart import ik_warm_start, load_warm_start, resample_q

Objective = Literal["mu", "logmu", "mu_rcm", "logmu_rcm"]

__all__ = [
    "DEFAULT_GRID_DT", "IPOPT_DEFAULTS", "N_EQ", "NQ", "OBJECTIVES", "SUCCESS", "Objective",
    "PointwiseNLP", "ReferenceResult", "StageFunctions", "TrajectoryNLP", "compiled_nlpsol",
    "constraint_violation", "ik_warm_start", "load_warm_start", "objective_scale",
    "pointwise_reference", "project_to_constraints", "reference_grid", "resample_q",
    "save_reference", "stage_function", "trajectory_reference",
]
