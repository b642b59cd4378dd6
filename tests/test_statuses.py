"""One status table for every method; limits, singular states and strict JSON.

* a tick whose command leaves the joint-limit box is never ``ok``/``optimal`` (one guard,
  :meth:`Method.step`), checked here as a property over every shipped problem and method;
* the QP backends name an infeasible tick alike; ``nullspace`` says ``inaccurate`` when its
  scaled command no longer meets the tasks;
* summaries report the first time the hard limits are left, and a run can stop there;
* an exactly singular start (q4 = q6 = 0) neither freezes the arm nor yields a NaN mu;
* every JSON rcmkit writes is strict (no NaN/Infinity).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from toolkit.core.runfile import NON_FINITE_KEY, dumps, load_series
from toolkit.methods.base import (
    LIMIT_TOL,
    TASK_TOL,
    TORQUE_TOL,
    CommandKind,
    Method,
    Status,
    TickSolution,
    joint_box,
)
from toolkit.methods.registry import available_methods
from toolkit.model.kinematics import Kinematics
from toolkit.model.rigid_body import effort_limits
from toolkit.problem import list_problems, load_problem
from toolkit.sim.loop import run

SUCCESS = {"ok", "optimal"}
#: the exactly singular start: near_singular's q0 with the arm and tool straight
SINGULAR_Q0 = [0.3, 1.3, 0.2, 0.0, -0.2, 0.0, 0.1]


def _strict_loads(text: str):
    def refuse(c):
        raise ValueError(f"not JSON: {c}")
    return json.loads(text, parse_constant=refuse)


def _success_outside_box(problem, res) -> list[int]:
    """Ticks called ok/optimal whose command leaves the box at the state the method saw.

    Kinematic regime: the stored q and q_dot. Dynamic regime: the command is ``qdot_ref`` and
    the method saw ``q_ref`` (feedback ``reference``) or ``q_measured`` (``measured``).
    """
    ser = res.series
    if "qdot_ref" in ser:
        seen = ser["q_measured"] if res.meta["dynamics"]["feedback"] == "measured" else ser["q_ref"]
        cmd = ser["qdot_ref"]
    else:
        seen, cmd = ser["q"], ser["qdot"]
    bad = []
    for k, s in enumerate(ser["status"]):
        lb, ub = joint_box(problem, seen[k])
        x = cmd[k]
        if s in SUCCESS and (np.any(x > ub + LIMIT_TOL) or np.any(x < lb - LIMIT_TOL)):
            bad.append(k)
    return bad


# ----------------------------------------------------------------------------- the guard
class Fixed(Method):
    name = "fixed"

    def __init__(self, problem, x, status):
        super().__init__(problem)
        self.x, self.status = x, status

    def _step(self, k, t, q):
        return TickSolution(x=self.x.copy(), status=self.status)


def test_step_flags_a_command_outside_the_box_whatever_the_method_said():
    pr = load_problem("paper_sinusoid", {"problem.duration": 0.01})
    lb, ub = joint_box(pr, pr.q0)
    inside = 0.5 * (lb + ub)
    outside = inside.copy()
    outside[2] = ub[2] + 1e-3
    for status in (Status.OK, Status.OPTIMAL, Status.INACCURATE):
        sol = Fixed(pr, outside, status).step(0, 0.0, pr.q0)
        assert sol.status is Status.OUTSIDE_LIMITS and not sol.found
        assert sol.extras["box_violation"] == pytest.approx(1e-3)
        assert sol.extras["method_status"] == str(status)
        np.testing.assert_array_equal(sol.x, outside)  # the command itself is unchanged
        assert Fixed(pr, inside, status).step(0, 0.0, pr.q0).status is status
    # a status that already says why is kept
    assert Fixed(pr, outside, Status.INFEASIBLE).step(0, 0.0, pr.q0).status is Status.INFEASIBLE
    # within the tolerance: unchanged
    edge = inside.copy()
    edge[2] = ub[2] + 0.5 * LIMIT_TOL
    assert Fixed(pr, edge, Status.OK).step(0, 0.0, pr.q0).status is Status.OK


class FixedTorque(Method):
    """A torque method that returns a fixed torque and records the velocity it was given."""

    name = "fixed-torque"
    command = CommandKind.TORQUE

    def __init__(self, problem, tau, status=Status.OK, fault=None):
        super().__init__(problem)
        self.tau, self.status, self.fault, self.seen = tau, status, fault, None

    def _step(self, k, t, q, qdot):
        self.seen = qdot.copy()
        if self.fault == "raise":
            raise RuntimeError("boom")
        return TickSolution(x=self.tau.copy(), status=self.status)


def test_torque_command_contract():
    pr = load_problem("paper_sinusoid", {"problem.duration": 0.01})
    tau_max = effort_limits(pr.robot)
    assert np.all(tau_max > 0)
    assert Method.command is CommandKind.VELOCITY and FixedTorque.command is CommandKind.TORQUE
    qdot = np.linspace(-0.1, 0.1, pr.robot.nq)
    # a torque far outside the joint-velocity box but within the effort limits: the box does
    # not apply, the torque stands and the method got the measured velocity
    inside = 0.5 * tau_max
    for status in (Status.OK, Status.OPTIMAL, Status.INACCURATE):
        m = FixedTorque(pr, inside, status)
        sol = m.step(0, 0.0, pr.q0, qdot)
        assert sol.status is status
        np.testing.assert_array_equal(m.seen, qdot)
        np.testing.assert_array_equal(sol.x, inside)
        # beyond an effort limit: outside_limits, the excess in extras, the torque unchanged
        over = inside.copy()
        over[1] = -(tau_max[1] + 0.25)
        sol = FixedTorque(pr, over, status).step(0, 0.0, pr.q0, qdot)
        assert sol.status is Status.OUTSIDE_LIMITS and not sol.found
        assert sol.extras["torque_violation"] == pytest.approx(0.25)
        assert sol.extras["method_status"] == str(status)
        np.testing.assert_array_equal(sol.x, over)
    edge = tau_max + 0.5 * TORQUE_TOL
    assert FixedTorque(pr, edge).step(0, 0.0, pr.q0, qdot).status is Status.OK
    # a status that already says why is kept
    assert FixedTorque(pr, 2 * tau_max, Status.INFEASIBLE).step(0, 0.0, pr.q0, qdot).status \
        is Status.INFEASIBLE
    # the guard: no velocity, a raise, a non-finite torque
    sol = FixedTorque(pr, inside).step(0, 0.0, pr.q0)
    assert sol.status is Status.FAILED and "qdot" in sol.extras["error"]
    sol = FixedTorque(pr, inside, fault="raise").step(0, 0.0, pr.q0, qdot)
    assert sol.status is Status.FAILED and "boom" in sol.extras["error"]
    np.testing.assert_array_equal(sol.x, np.zeros(pr.robot.nq))
    bad = inside.copy()
    bad[0] = np.nan
    sol = FixedTorque(pr, bad).step(0, 0.0, pr.q0, qdot)
    assert sol.status is Status.NAN and np.all(sol.x == 0)
    # a velocity method ignores qdot
    lb, ub = joint_box(pr, pr.q0)
    x = 0.5 * (lb + ub)
    a = Fixed(pr, x, Status.OK).step(0, 0.0, pr.q0)
    b = Fixed(pr, x, Status.OK).step(0, 0.0, pr.q0, qdot)
    assert a.status is b.status is Status.OK
    np.testing.assert_array_equal(a.x, b.x)


def test_vprnn_leaving_narrow_limits_is_not_ok():
    pr = load_problem("infeasible_limits", {"problem.duration": 0.05})
    res = run(pr, "vprnn", check_feasibility=False)
    counts = res.summary["status_counts"]
    assert counts.get("outside_limits", 0) > 0, counts
    assert _success_outside_box(pr, res) == []


# ----------------------------------------------------------------------------- the property
METHODS = available_methods("velocity")  # the joint-velocity box applies to velocity commands
PROBLEMS = list_problems()


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problem=st.sampled_from(PROBLEMS), method=st.sampled_from(METHODS))
def test_no_tick_is_called_ok_outside_the_box(problem, method):
    pr = load_problem(problem, {"problem.duration": 0.01})
    res = run(pr, method, check_feasibility=False)
    assert _success_outside_box(pr, res) == []


@pytest.mark.slow
@pytest.mark.parametrize("problem", PROBLEMS)
@pytest.mark.parametrize("method", METHODS)
def test_no_tick_is_called_ok_outside_the_box_exhaustive(problem, method):
    pr = load_problem(problem, {"problem.duration": 0.2})
    res = run(pr, method, check_feasibility=False)
    assert _success_outside_box(pr, res) == []


# ----------------------------------------------------------------------------- one name
def test_qp_backends_name_infeasible_ticks_alike():
    pr = load_problem("infeasible_limits", {"problem.duration": 0.05})
    for method in ("proxqp-warm", "qp-daqp", "qp-proxqp"):
        res = run(pr, method)
        st_ = res.series["status"]
        infeasible = ~res.series["tick_feasible"]
        assert infeasible.any()
        assert set(st_[infeasible]) == {"infeasible"}, (method, res.summary["status_counts"])
        assert "failed" not in set(st_)


def test_nullspace_is_inaccurate_when_the_scaled_command_misses_the_tasks():
    pr = load_problem("infeasible_limits", {"problem.duration": 0.05})
    seen = []
    res = run(pr, "nullspace", on_tick=lambda k, s: seen.append(s), check_feasibility=False)
    assert res.summary["status_counts"].get("ok", 0) == 0
    for s in seen:
        miss = max(s.extras["task1_residual"], s.extras["task2_residual"])
        assert (s.status is Status.OK) == (miss <= TASK_TOL)
        assert s.extras["scale"] < 1 or s.extras["clipped"]
    # a feasible problem meets its tasks: ok
    pr2 = load_problem("paper_sinusoid", {"problem.duration": 0.02})
    assert run(pr2, "nullspace").summary["status_counts"] == {"ok": 20}


# ----------------------------------------------------------------------------- hard limits
def test_first_limit_violation_and_stop_at_limit():
    pr = load_problem("infeasible_limits", {"problem.duration": 0.05})
    full = run(pr, "vprnn", check_feasibility=False)
    t0 = full.summary["first_limit_violation_s"]
    assert t0 is not None and full.summary["stopped_at_limit"] is False
    k0 = int(round(t0 / pr.dt))
    assert np.any(np.abs(full.series["qdot"][k0]) > pr.qd_max)
    stopped = run(pr, "vprnn", check_feasibility=False, stop_at_limit=True)
    s = stopped.summary
    assert s["stopped_at_limit"] is True and s["ticks"] == k0 + 1
    assert s["first_limit_violation_s"] == t0
    assert len(stopped.series["q"]) == k0 + 2 and len(stopped.series["t"]) == k0 + 2
    # nothing computed before the stop is lost: identical to the full run's first ticks
    np.testing.assert_array_equal(stopped.series["q"], full.series["q"][:k0 + 2])
    np.testing.assert_array_equal(stopped.series["qdot"], full.series["qdot"][:k0 + 1])
    ok = run(load_problem("paper_sinusoid", {"problem.duration": 0.02}), "qp-daqp",
             stop_at_limit=True)
    assert ok.summary["first_limit_violation_s"] is None and ok.summary["ticks"] == 20


# ----------------------------------------------------------------------------- singular states
def test_mu_and_its_gradient_are_finite_at_an_exact_singularity():
    pr = load_problem("near_singular", {"problem.duration": 0.01, "start.q0": SINGULAR_Q0})
    kin = Kinematics(pr.robot)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = np.array(SINGULAR_Q0) + np.r_[rng.uniform(-1, 1, 3), 0.0, rng.uniform(-1, 1), 0.0,
                                          rng.uniform(-1, 1)]
        out = kin.evaluate(q, pr.r_rcm)
        assert np.isfinite(float(out["mu"])) and float(out["mu"]) >= 0
        assert float(out["mu"]) < 1e-6  # it is singular
        assert np.all(np.isfinite(out["grad_logmu"]))


@pytest.mark.parametrize("method", ["qp-daqp", "proxqp-warm", "nullspace"])
def test_exact_singular_start_does_not_freeze(method):
    pr = load_problem("near_singular", {"problem.duration": 0.3, "start.q0": SINGULAR_Q0})
    res = run(pr, method, check_feasibility=False)
    mu = res.series["manipulability"]
    assert np.all(np.isfinite(mu)) and mu[0] < 1e-6
    assert res.summary["status_counts"].get("nan", 0) == 0, res.summary["status_counts"]
    assert np.all(np.isfinite(res.series["qdot"]))
    assert np.max(np.abs(res.series["q"][-1] - res.series["q"][0])) > 1e-5  # not frozen
    assert mu[-1] > 100 * mu[0]
    # All three leave the singularity (QPs mu 1e-8 -> 8e-3 in 0.3 s; nullspace 1.6e-2 with its
    # T3 term max(mu, MU_EPS) grad log mu and damped projectors, see tests/test_singular.py).
    assert mu[-1] > 1e-3


def test_singular_run_json_and_run_file_are_strict(tmp_path, capsys):
    from toolkit.apps.cli import main

    out = tmp_path / "run.npz"
    rc = main(["run", "near_singular", "--method", "vprnn", "--duration", "0.02", "--json",
               "--set", f"start.q0={SINGULAR_Q0}", "--out", str(out)])
    assert rc == 0
    summary = _strict_loads(capsys.readouterr().out)
    assert summary["ticks"] == 20
    with np.load(out) as d:
        _strict_loads(str(d["meta"]))
        _strict_loads(str(d["summary"]))
    load_series(out)


def test_dumps_replaces_non_finite_numbers_by_null_with_a_flag():
    text = dumps({"a": float("nan"), "b": [1.0, float("inf")], "c": np.float64(2.0),
                  "d": {"e": -np.inf}, "f": np.array([np.nan, 1.0])})
    data = _strict_loads(text)
    assert data["a"] is None and data["b"] == [1.0, None] and data["c"] == 2.0
    assert data["d"]["e"] is None and data["f"] == [None, 1.0]
    assert data[NON_FINITE_KEY] == ["a", "b.1", "d.e", "f.0"]
    assert NON_FINITE_KEY not in _strict_loads(dumps({"a": 1.0}))


def test_the_guards_box_check_equals_the_box_definition():
    """Method.step's precomputed per-joint check is box_violation(x, *joint_box(problem, q))."""
    from toolkit.methods.base import box_violation, joint_box
    from toolkit.methods.registry import make_method
    from toolkit.problem import load_problem

    p = load_problem("paper_sinusoid")
    m = make_method("vprnn", p)
    rng = np.random.default_rng(7)
    for _ in range(2000):
        q = rng.uniform(p.q_min - 0.1, p.q_max + 0.1)  # also beyond the limits (empty box)
        x = rng.normal(0.0, 2.0, p.robot.nq)
        ref = box_violation(x, *joint_box(p, q))
        assert m._box_violation(x, q) == pytest.approx(ref, rel=1e-12, abs=1e-12)
