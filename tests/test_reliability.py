"""Reliability: faulty and slow methods, infeasible ticks, near-singular states, finite outputs.

Property-based tests (hypothesis) draw random and near-singular configurations and check
that every method's tick gives a finite command with a status, and KKT residuals within
tolerance where the status claims success.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from toolkit.core.exceptions import ProblemError
from toolkit.methods.base import Method, Status, TickSolution
from toolkit.methods.qp.base import QPMethod
from toolkit.methods.registry import available_methods, make_method
from toolkit.problem import load_problem
from toolkit.sim.loop import run
from toolkit.tickqp import TickQPBuilder
from toolkit.tickqp.feasibility import is_feasible, relaxed_velocity


@pytest.fixture(scope="module")
def problem():
    return load_problem("paper_sinusoid").with_(duration=0.05)


class Faulty(Method):
    """Raises on even ticks, returns NaN on ticks divisible by 3, garbage shape on 5."""

    name = "faulty"

    def _step(self, k, t, q):
        if k % 2 == 0:
            raise RuntimeError("solver crashed")
        if k % 3 == 0:
            return TickSolution(x=np.full(7, np.nan), status=Status.OPTIMAL)
        if k % 5 == 0:
            return TickSolution(x=np.zeros(3), status=Status.OPTIMAL)
        return TickSolution(x=np.full(7, 1e-3), status=Status.OK)


class Slow(Method):
    name = "slow"

    def _step(self, k, t, q):
        time.sleep(0.002)
        return TickSolution(x=np.full(7, 1e-3), status=Status.OK)


def test_faulty_method_gets_statuses_and_the_run_finishes(problem):
    res = run(problem, Faulty(problem))
    st_ = res.series["status"]
    assert len(st_) == problem.n_ticks
    assert set(st_[::2]) == {"failed"}
    assert np.all(np.isfinite(res.series["q"])) and np.all(np.isfinite(res.series["qdot"]))
    counts = res.summary["status_counts"]
    assert counts["failed"] == (problem.n_ticks + 1) // 2
    assert counts.get("nan", 0) > 0
    assert "solver crashed" in next(iter(res.meta["tick_errors"]))
    # Without a fallback, failed ticks command zero velocity (hold still).
    assert np.all(res.series["qdot"][::2] == 0.0)


def test_fallback_method_supplies_the_command(problem):
    res = run(problem, Faulty(problem), fallback="proxqp-warm")
    assert res.summary["fallback_ticks"] > 0
    used = res.series["fallback_used"]
    assert np.all(res.series["status"][used] != "ok")
    assert np.all(np.abs(res.series["qdot"][used]).sum(axis=1) > 0)  # the QP's command, not 0
    assert res.meta["fallback"] == "proxqp-warm"


def test_time_budget_marks_timeouts(problem):
    res = run(problem, Slow(problem), time_budget_us=500.0)
    assert set(res.series["status"]) == {"timeout"}
    assert np.all(res.series["qdot"] == 0.0)  # a late command is discarded


def test_non_finite_start_is_rejected(problem):
    bad = problem.with_(q0=np.full(7, np.nan))
    with pytest.raises(ProblemError, match="finite"):
        run(bad, "proxqp-warm")


def test_infeasible_problem_runs_to_the_end_with_ticks_counted():
    p = load_problem("infeasible_limits").with_(duration=0.2)
    for m in ("vprnn", "proxqp-warm", "nullspace"):
        res = run(p, m)
        s = res.summary
        assert s["ticks"] == p.n_ticks
        assert s["infeasible_ticks"] == p.n_ticks  # every tick needs more speed than allowed
        assert np.all(np.isfinite(res.series["q"]))


def test_feasible_problem_has_no_infeasible_ticks():
    p = load_problem("paper_sinusoid").with_(duration=0.2)
    res = run(p, "proxqp-warm")
    assert res.summary["infeasible_ticks"] == 0


def test_relaxation_is_the_box_constrained_least_squares():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 7))
    b = rng.normal(size=5)
    lb, ub = -0.1 * np.ones(7), 0.1 * np.ones(7)
    x, res = relaxed_velocity(A, b, lb, ub)
    assert np.all(x >= lb - 1e-12) and np.all(x <= ub + 1e-12)
    # No box point does better (random search as an independent check).
    f = np.linalg.norm(A @ x - b)
    pts = rng.uniform(lb, ub, size=(20000, 7))
    assert np.min(np.linalg.norm(pts @ A.T - b, axis=1)) >= f - 1e-9
    assert not is_feasible(A, b, lb, ub)
    assert is_feasible(A, b, -10 * np.ones(7), 10 * np.ones(7))


def test_near_singular_states_are_flagged():
    p = load_problem("near_singular").with_(duration=0.05)
    res = run(p, "proxqp-warm")
    assert res.summary["near_singular_states"] == p.n_ticks + 1
    assert res.summary["jjt_cond_max"] > 1e4


# ---------------------------------------------------------------------------- properties
_PROBLEM = load_problem("paper_sinusoid")
_ROBOT = _PROBLEM.robot
_FAST = [m for m in available_methods() if m not in ("vprnn-ode",) and not m.startswith("cvxpy-")]
_STRETCH = np.array([0.3, 1.3, 0.2, -0.03, -0.2, 0.03, 0.1])  # near_singular's start


def _config(draw_u, near_singular: bool) -> np.ndarray:
    u = np.asarray(draw_u)
    if near_singular:
        return np.clip(_STRETCH + 0.02 * (2 * u - 1), _ROBOT.q_min, _ROBOT.q_max)
    return _ROBOT.q_min + 0.05 + u * (_ROBOT.q_max - _ROBOT.q_min - 0.1)


_unit7 = st.lists(st.floats(0.0, 1.0, allow_nan=False), min_size=7, max_size=7)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(u=_unit7, near=st.booleans(), t=st.floats(0.0, 20.0), method=st.sampled_from(_FAST))
def test_every_tick_is_finite_with_a_status(u, near, t, method):
    q = _config(u, near)
    m = make_method(method, _PROBLEM)
    m.reset(q)
    for k in range(2):
        sol = m.step(k, t + k * _PROBLEM.dt, q)
        assert isinstance(sol.status, Status)
        assert sol.x.shape == (7,) and np.all(np.isfinite(sol.x)), (method, sol.status)
        if sol.status is Status.OPTIMAL:
            # QP methods default to the high_accuracy profile (eps 1e-9) and call a tick
            # optimal when every residual is within 10 eps.
            assert sol.kkt_residual is not None and sol.kkt_residual <= 1e-8, (method, sol.kkt_residual)


@settings(max_examples=30, deadline=None)
@given(u=_unit7, near=st.booleans(), t=st.floats(0.0, 20.0))
def test_tick_qp_is_finite_and_convex(u, near, t):
    q = _config(u, near)
    qp = TickQPBuilder(_PROBLEM).build(q, t)
    for a in (qp.P, qp.c, qp.A, qp.b, qp.lb, qp.ub):
        assert np.all(np.isfinite(a))
    assert np.linalg.eigvalsh(qp.P)[0] >= _PROBLEM.qp_params.h1 * (1 - 1e-12)


class _RaisingBackend(QPMethod):
    """A QP family whose solver always raises (only the _solve hook is written)."""

    name = "qp-raising"

    def _tick_extras(self):
        return {"solver": "raising"}

    def _solve(self, data, extras):
        raise RuntimeError("backend exploded")


class _NonFinite(Method):
    name = "nonfinite"

    def _step(self, k, t, q):
        return TickSolution(x=np.full(7, np.inf), status=Status.OK, primal_residual=0.0,
                            dual_residual=0.0, duality_gap=0.0)


def test_method_step_is_the_one_guard(problem):
    """Method.step: a raise is `failed` with zeros and the traceback; a non-finite command
    is `nan` with zeros and no residuals; a subclass never overrides step."""
    s = Faulty(problem).step(0, 0.0, problem.q0)
    assert s.status is Status.FAILED and np.all(s.x == 0.0)
    assert "solver crashed" in s.extras["error"] and "traceback" in s.extras
    s = _NonFinite(problem).step(0, 0.0, problem.q0)
    assert s.status is Status.NAN and np.all(s.x == 0.0) and s.kkt_residual is None
    assert "step" not in Faulty.__dict__ and Faulty.step is Method.step


def test_qp_family_only_translates_and_the_base_classifies(problem):
    """A backend that raises: `failed`, the relaxation fallback, the error as evidence."""
    m = _RaisingBackend(problem)
    m.reset(problem.q0)
    s = m.step(0, 0.0, problem.q0)
    assert s.status is Status.FAILED
    assert s.extras["fallback"] == "relax" and s.extras["solver"] == "raising"
    assert "backend exploded" in s.extras["error"]
    data = TickQPBuilder(problem).reduced(problem.q0, 0.0)
    x_relax, _ = relaxed_velocity(data.A, data.b, data.lb, data.ub)
    assert np.allclose(s.x, x_relax)
    assert s.primal_residual is None and s.y is None
