"""Shared test factories: problems, states along a closed loop, random feasible tick states.

Everything is cached per process so the test modules that share it pay once.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from toolkit.model.kinematics import Kinematics
from toolkit.model.trajectories import Trajectory
from toolkit.problem import Problem, load_problem


@cache
def base_problem(rcm_form: str = "tangent") -> Problem:
    """``paper_sinusoid`` with the given RCM form (full duration; shorten with ``with_``)."""
    return load_problem("paper_sinusoid").with_(rcm_form=rcm_form)


@cache
def trajectory_states(n: int = 60, rcm_form: str = "tangent", method: str = "proxqp-warm"
                      ) -> tuple[Problem, tuple[tuple[float, np.ndarray], ...]]:
    """The first ``n`` states (t_k, q_k) of a closed-loop run of ``method`` on paper_sinusoid."""
    from toolkit.sim.loop import run

    pr = base_problem(rcm_form)
    pr = pr.with_(duration=n * pr.dt)
    res = run(pr, method)
    t, q = res.series["t"], res.series["q"]
    return pr, tuple((float(t[k]), q[k].copy()) for k in range(n))


def _shaft(problem: Problem, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    kin = _kin(problem)
    out = kin.fused("tangent")(q=q, r_rcm=np.zeros(3))
    return np.asarray(out["tip"]).ravel(), np.asarray(out["p_flange"]).ravel()


_KIN: dict = {}


def _kin(problem: Problem) -> Kinematics:
    key = problem.robot.cache_key  # file, content, frame, lock and tool
    if key not in _KIN:
        _KIN[key] = Kinematics(problem.robot)
    return _KIN[key]


def problem_at(q: np.ndarray, t: float, rcm_form: str = "tangent",
               trocar_from_tip: float = 0.10, tip_offset: np.ndarray | None = None,
               trocar_offset: np.ndarray | None = None) -> Problem:
    """paper_sinusoid moved to configuration ``q`` at time ``t``.

    The trocar lies on the shaft ``trocar_from_tip`` above the tip at ``q`` (plus
    ``trocar_offset``) and the path centre is placed so that X_d(t) is the tip at ``q``
    (plus ``tip_offset``): small feedback errors, so the tick QP is feasible.
    """
    pr = base_problem(rcm_form)
    tip, flange = _shaft(pr, q)
    axis = (flange - tip) / np.linalg.norm(flange - tip)
    r_rcm = tip + trocar_from_tip * axis + (0 if trocar_offset is None else trocar_offset)
    tr = pr.trajectory
    shape = Trajectory(tr.kind, np.zeros(3), tr.params)
    X_rel, _, _ = shape.evaluate(t)
    center = tip - X_rel + (0 if tip_offset is None else tip_offset)
    return pr.with_(r_rcm=np.asarray(r_rcm, dtype=float),
                    trajectory=Trajectory(tr.kind, center, tr.params), q0=np.asarray(q, float))


def is_feasible(problem: Problem, t: float, q: np.ndarray, margin: float = 1e-6) -> bool:
    """Whether the tick QP at (q, t) has a point with A x = b strictly inside the box (LP)."""
    from scipy.optimize import linprog

    from toolkit.tickqp import TickQPBuilder

    d = TickQPBuilder(problem).reduced(q, t)
    if np.any(d.ub - d.lb < 2 * margin):
        return False
    res = linprog(np.zeros(7), A_eq=d.A, b_eq=d.b,
                  bounds=list(zip(d.lb + margin, d.ub - margin, strict=True)), method="highs")
    return bool(res.status == 0)


def random_configurations(n_problems: int = 3, per_problem: int = 4, seed: int = 0,
                          rcm_form: str = "tangent", spread: float = 0.8,
                          feasible_only: bool = True, max_draws: int = 200
                          ) -> list[tuple[Problem, list[tuple[float, np.ndarray]]]]:
    """Random tick states with feasible QPs, grouped by problem (a problem per random q).

    Each group: a uniform random configuration within ``spread`` of the joint limits, the
    problem moved there (:func:`problem_at`, with 1 mm tip and trocar offsets), and
    ``per_problem`` states: that q and nearby ones (N(0, 0.01 rad)) at random times.
    With ``feasible_only``, draws whose tick QP is infeasible (:func:`is_feasible`) are
    redrawn (at most ``max_draws`` draws). Note: in the ``paper`` RCM form the equalities are
    inconsistent as soon as E_rcm != 0 (rank-5 rows), so feasible paper-form draws need
    :func:`problem_at` without trocar offset and ``per_problem=1``.

    Raises:
        RuntimeError: not enough feasible draws.
    """
    rng = np.random.default_rng(seed)
    pr0 = base_problem(rcm_form)
    groups: list[tuple[Problem, list[tuple[float, np.ndarray]]]] = []
    draws = 0
    while len(groups) < n_problems:
        draws += 1
        if draws > max_draws:
            raise RuntimeError(f"only {len(groups)} feasible draws in {max_draws}")
        q = rng.uniform(spread * pr0.q_min, spread * pr0.q_max)
        t = float(rng.uniform(0.0, 10.0))
        pr = problem_at(q, t, rcm_form, tip_offset=rng.normal(0, 1e-3, 3),
                        trocar_offset=rng.normal(0, 1e-3, 3))
        states = [(t, q.copy())]
        for _ in range(per_problem - 1):
            states.append((float(t + rng.uniform(0, 0.5)), q + rng.normal(0, 0.01, 7)))
        if not feasible_only or all(is_feasible(pr, tt, qq) for tt, qq in states):
            groups.append((pr, states))
    return groups


def qpsolvers_residuals(qp, x, y=None, z_box=None):
    """(primal, dual, gap) of a ReducedQP at (x, y, z_box) by ``qpsolvers.Solution`` itself.

    The independent reference for :mod:`toolkit.tickqp.reduced` (missing duals are zero).
    """
    import qpsolvers

    sol = qpsolvers.Solution(qp.problem())
    sol.found = True
    sol.x = np.asarray(x, dtype=float)
    sol.y = np.zeros(qp.A.shape[0]) if y is None else np.asarray(y, dtype=float)
    sol.z_box = np.zeros(sol.x.shape) if z_box is None else np.asarray(z_box, dtype=float)
    return sol.primal_residual(), sol.dual_residual(), sol.duality_gap()


def set_joint(model, x: np.ndarray, name: str, value: float) -> None:
    """Put joint ``name``'s angle ``value`` into a Pinocchio configuration ``x`` in place.

    A continuous joint (nq = 2) takes ``[cos, sin]``; any other one the angle itself. For
    the independent models the tests build from a freshly parsed URDF.
    """
    import math

    j = model.getJointId(name)
    iq = model.idx_qs[j]
    if model.nqs[j] == 2:
        x[iq], x[iq + 1] = math.cos(value), math.sin(value)
    else:
        x[iq] = value


def problem_toml(d: dict) -> str:
    """A problem dict as TOML (sections of scalars, strings, arrays and one level of sub-tables).

    Strings, numbers and arrays of numbers written as JSON are valid TOML.
    """
    import json

    lines = []
    for sec, body in d.items():
        lines.append(f"[{sec}]")
        subs = {k: v for k, v in body.items() if isinstance(v, dict)}
        lines += [f"{k} = {json.dumps(v)}" for k, v in body.items() if k not in subs]
        for k, v in subs.items():
            lines.append(f"[{sec}.{k}]")
            lines += [f"{kk} = {json.dumps(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"
