"""Tests of the offline NLP references (toolkit.reference): IPOPT status, feasibility recomputed
independently (Pinocchio), optimality against online methods, pointwise upper bound and
first-order optimality checked without IPOPT, optimality gap, and the CLI."""

from __future__ import annotations

import functools
import json
from types import SimpleNamespace

import numpy as np
import pytest
import qpsolvers

from toolkit import reference as nlp
from toolkit.analysis.gaps import optimality_gap
from toolkit.apps import cli
from toolkit.core.exceptions import NLPError
from toolkit.core.runfile import load_series
from toolkit.methods.base import Method, Status, TickSolution
from toolkit.methods.registry import available_methods
from toolkit.problem import load_problem
from toolkit.sim.loop import run
from toolkit.tickqp import TickQPBuilder

FEASIBLE_RUN_TOL = 1e-3  # [m] runs whose tracking/RCM error exceed this are not comparable


# ---------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def problem():
    return load_problem("paper_sinusoid").with_(duration=1.0)


@pytest.fixture(scope="module")
def ref(problem):
    return nlp.trajectory_reference(problem)


@pytest.fixture(scope="module")
def pointwise(problem, ref):
    short = problem.with_(duration=0.5)
    return nlp.pointwise_reference(short, starts=3, seed=1, base=ref)


class ProxQPDouble(Method):
    """Minimal QP method (test double): reduced tick QP (22) solved by qpsolvers/proxqp."""

    name = "test-proxqp"
    has_kkt = False

    def __init__(self, problem, weights=None):
        super().__init__(problem)
        self.builder = TickQPBuilder(problem, weights=weights)

    def step(self, k, t, q):
        qp = self.builder.build(q, t)
        sol = qpsolvers.solve_problem(qp.problem(), solver="proxqp", eps_abs=1e-10)
        if not sol.found or sol.x is None:
            return TickSolution(x=np.zeros(7), status=Status.FAILED)
        return TickSolution(x=np.asarray(sol.x), status=Status.OPTIMAL)


# ---------------------------------------------------------------------------- independent checks
def pin_residuals(problem, q, t):
    """Tip error (3,) and tangent RCM error (2,) from Pinocchio alone (no CasADi)."""
    robot = problem.robot
    tip, _ = robot.pin_tip(q)
    T = robot.pin_flange(q)
    a = problem.r_rcm - T[:3, 3]
    e_rcm = np.array([T[:3, 0] @ a, T[:3, 1] @ a])
    return tip - problem.trajectory.evaluate(t)[0], e_rcm


def pin_mu(problem, q):
    J = problem.robot.pin_tip(q)[1]
    return float(np.sqrt(np.linalg.det(J @ J.T)))


def fd(f, q, h=1e-6):
    """Central finite-difference Jacobian of f: R^7 -> R^m (or gradient for scalar f)."""
    cols = []
    for i in range(len(q)):
        e = np.zeros_like(q)
        e[i] = h
        cols.append((np.atleast_1d(f(q + e)) - np.atleast_1d(f(q - e))) / (2 * h))
    return np.column_stack(cols)


def projected_gradient(problem, q, t):
    """|Z^T grad mu| / |grad mu| with Z a basis of the null space of [J_T; J_rcm] (Pinocchio+FD)."""
    J_T = problem.robot.pin_tip(q)[1]
    J_rcm = fd(lambda x: pin_residuals(problem, x, t)[1], q)
    A = np.vstack([J_T, J_rcm])  # (5, 7)
    _, s, Vt = np.linalg.svd(A)
    assert s[-1] > 1e-6 * s[0], "constraint Jacobian should have full row rank"
    Z = Vt[5:].T  # (7, 2)
    g = fd(lambda x: pin_mu(problem, x), q).ravel()
    return float(np.linalg.norm(Z.T @ g) / np.linalg.norm(g))


# ---------------------------------------------------------------------------- trajectory reference
def test_trajectory_reference_solve_succeeded(problem, ref):
    assert ref.status == "Solve_Succeeded"
    assert ref.success
    assert ref.q.shape == (101, 7)
    np.testing.assert_allclose(ref.t, np.arange(101) * 0.01, atol=1e-12)
    np.testing.assert_array_equal(ref.q[0], problem.q0)
    assert ref.iterations > 0
    assert all(np.isfinite(v) and v >= 0 for v in ref.timings.values())
    assert ref.timings["t_wall_total"] >= ref.timings["t_solve"]
    assert np.isclose(ref.objective_value, np.sum(ref.manipulability))


def test_trajectory_constraints_hold_by_independent_kinematics(problem, ref):
    tip_err, rcm_err = [], []
    for k in range(1, len(ref.t)):
        et, er = pin_residuals(problem, ref.q[k], ref.t[k])
        tip_err.append(np.max(np.abs(et)))
        rcm_err.append(np.max(np.abs(er)))
    assert max(tip_err) <= 1e-8
    assert max(rcm_err) <= 1e-8
    # CasADi kinematics agree with the stored metrics and with the reported violation.
    assert np.max(ref.tracking_error[1:]) <= 1e-8
    assert np.max(ref.rcm_error[1:]) <= 1e-8
    assert ref.violation["max"] <= 1e-8
    # Position limits and the velocity bound scaled to the grid step.
    assert np.all(ref.q >= problem.q_min) and np.all(ref.q <= problem.q_max)
    steps = np.abs(np.diff(ref.q, axis=0))
    assert np.all(steps <= problem.qd_max * ref.grid_dt + 1e-9)
    # mu recomputed by Pinocchio.
    mu_pin = np.array([pin_mu(problem, q) for q in ref.q])
    np.testing.assert_allclose(ref.manipulability, mu_pin, rtol=1e-9)


def _mu_on_grid(run_result, times):
    s = run_result.series
    return np.interp(times, s["t"], s["manipulability"])


def _feasible(run_result):
    s = run_result.summary
    return s["tracking_error_max_m"] < FEASIBLE_RUN_TOL and s["rcm_error_max_m"] < FEASIBLE_RUN_TOL


@pytest.mark.parametrize("h0", [None, 5.0])
def test_trajectory_reference_beats_inline_qp_method(problem, ref, h0):
    weights = None if h0 is None else problem.qp_params.replace(h0=h0)
    res = run(problem, ProxQPDouble(problem, weights))
    assert _feasible(res), res.summary
    mu_run = _mu_on_grid(res, ref.t)
    assert ref.mu_sum >= mu_run.sum() * (1 - 1e-9)
    # The online method starts at the same q0, so mu agrees at t = 0.
    assert np.isclose(mu_run[0], ref.manipulability[0])


@functools.lru_cache(maxsize=2)
def _reference_for(duration):
    prob = load_problem("paper_sinusoid").with_(duration=duration)
    return prob, nlp.trajectory_reference(prob)


def _check_registered(method, duration):
    prob, r = _reference_for(duration)
    assert r.success
    res = run(prob, method)
    if not _feasible(res):
        pytest.skip(f"{method} leaves the constraints on this horizon: {res.summary}")
    mu_run = _mu_on_grid(res, r.t)
    assert r.mu_sum >= mu_run.sum() * (1 - 1e-9), (method, r.mu_sum, mu_run.sum())


_PINK_SLACK = pytest.mark.xfail(
    strict=False, reason="pink meets the tasks only to its first-order feedback's error, which its "
    "faster null-space motion makes larger (tracking up to 1.3e-4 m against vprnn's 6e-5 m on "
    "paper_sinusoid); measured: its sum of mu exceeds the trajectory optimum by 6.5e-6 relative "
    "on 0.1 s (a constraint-slack effect, not a better optimum)")
_MPC_SLACK = pytest.mark.xfail(
    strict=False, reason="the NMPC's task errors contract at the tick gain instead of vanishing, "
    "so a run that is off the path by its solver's inexactness keeps that slack for a while; "
    "measured: mpc-rti (one SQP step per tick, tracking errors about 1.4e-6 m) exceeds the "
    "trajectory optimum's sum of mu by 6e-8 relative on 0.1 s (a constraint-slack effect, not a "
    "better optimum); the dead-beat form exceeded it by 8e-6 relative on 2 s")


def _velocity_methods() -> list:
    """The velocity methods (the kinematic optimum bounds them; a torque method runs in the
    dynamic regime), pink and mpc-rti marked with their slack."""
    marks = {"pink": _PINK_SLACK, "mpc-rti": _MPC_SLACK}
    return [pytest.param(m, marks=marks[m]) if m in marks else m
            for m in available_methods("velocity")]


@pytest.mark.parametrize("method", _velocity_methods())
def test_trajectory_reference_beats_registered_methods_short(method):
    _check_registered(method, 0.1)


@pytest.mark.slow
@pytest.mark.parametrize("method", [pytest.param(m, marks=_MPC_SLACK)
                                    if isinstance(m, str) and m.startswith("mpc")
                                    else m for m in _velocity_methods()])
def test_trajectory_reference_beats_registered_methods_2s(method):
    _check_registered(method, 2.0)


def test_warm_start_from_run_file_and_previous_solution(problem, ref, tmp_path):
    res = run(problem.with_(duration=0.5), ProxQPDouble(problem))
    path = tmp_path / "run.npz"
    res.save(path)
    short = problem.with_(duration=0.5)
    r_file = nlp.trajectory_reference(short, warm_start=str(path))
    r_prev = nlp.trajectory_reference(short, warm_start=ref)
    assert r_file.success and r_prev.success
    assert r_file.info["warm_start"].startswith("file:")
    base = ref.manipulability[:51].sum()
    # Same optimum from both warm starts (and the 1 s solution restricted to 0.5 s is close).
    assert abs(r_file.mu_sum - r_prev.mu_sum) <= 1e-7 * r_prev.mu_sum
    assert abs(r_prev.mu_sum - base) <= 1e-3 * base


def test_logmu_objective_and_bad_inputs(problem):
    short = problem.with_(duration=0.2)
    r = nlp.trajectory_reference(short, objective="logmu")
    assert r.success and r.objective == "logmu"
    assert np.isclose(r.objective_value, np.sum(np.log(r.manipulability)))
    with pytest.raises(NLPError, match="unknown objective"):
        nlp.trajectory_reference(short, objective="det")
    with pytest.raises(NLPError, match="grid dt"):
        nlp.trajectory_reference(short, grid_dt=-0.01)
    with pytest.raises(NLPError, match="starts"):
        nlp.pointwise_reference(short, starts=0)
    with pytest.raises(NLPError, match="must be"):
        nlp.trajectory_reference(short, warm_start=np.zeros((3, 7)))


def test_off_target_start_drops_k0_constraints(problem):
    q0 = problem.q0 + 2e-3
    r = nlp.trajectory_reference(problem.with_(duration=0.2, q0=q0))
    assert r.success, r.status
    np.testing.assert_array_equal(r.q[0], q0)
    assert r.tracking_error[0] > 1e-4  # the start is off target and stays fixed
    assert r.violation["max"] <= 1e-8  # k >= 1 on target
    assert not r.info["q0_on_target"]


def test_failed_solve_keeps_last_iterate(problem):
    r = nlp.trajectory_reference(problem.with_(duration=0.2), ipopt_options={"max_iter": 2})
    assert r.status == "Maximum_Iterations_Exceeded"
    assert not r.success
    assert np.all(np.isfinite(r.q)) and r.q.shape == (21, 7)


# ---------------------------------------------------------------------------- pointwise reference
def test_pointwise_bounds_trajectory_at_every_tick(ref, pointwise):
    assert pointwise.success, pointwise.info["status_counts"]
    assert set(pointwise.tick_status) <= nlp.SUCCESS
    n = len(pointwise.t)
    np.testing.assert_allclose(pointwise.t, ref.t[:n])
    assert np.all(pointwise.manipulability >= ref.manipulability[:n] - 1e-9)
    # At t = 0 the pointwise problem is free of the fixed q0: strictly better here.
    assert pointwise.manipulability[0] > ref.manipulability[0] + 1e-4
    assert pointwise.violation["max"] <= 1e-8
    assert np.all(pointwise.tick_feasible_starts >= 1)


def test_pointwise_first_order_optimality_independent_of_ipopt(problem, pointwise):
    for k in (0, 10, 25, 50):
        q = pointwise.q[k]
        margin = np.min(np.minimum(q - problem.q_min, problem.q_max - q))
        assert margin > 1e-3  # no bound active: the stationarity condition is Z^T grad mu = 0
        et, er = pin_residuals(problem, q, pointwise.t[k])
        assert np.max(np.abs(et)) <= 1e-8 and np.max(np.abs(er)) <= 1e-8
        assert projected_gradient(problem, q, pointwise.t[k]) <= 1e-5
    # The check discriminates: at q0 (feasible at t = 0, not optimal) it is far from zero.
    assert projected_gradient(problem, problem.q0, 0.0) > 1e-2


def test_pointwise_is_reproducible(problem):
    short = problem.with_(duration=0.05)
    a = nlp.pointwise_reference(short, starts=3, seed=7)
    b = nlp.pointwise_reference(short, starts=3, seed=7)
    np.testing.assert_array_equal(a.q, b.q)


# ---------------------------------------------------------------------------- optimality gap
def test_optimality_gap(problem, ref):
    g0 = optimality_gap(ref.series(), ref)
    assert g0["points"] == len(ref.t)
    assert g0["max"] == 0.0 and g0["mean"] == 0.0
    half = {"t": ref.t, "manipulability": 0.5 * ref.manipulability}
    g = optimality_gap(half, ref)
    np.testing.assert_allclose(g["gap"], 0.5)
    res = run(problem, ProxQPDouble(problem))
    g = optimality_gap(res, ref)
    assert g["points"] == len(ref.t)
    np.testing.assert_allclose(g["mu_run"], res.series["manipulability"][::10])
    assert g["min"] >= -1e-6  # the reference is above the run (up to the run's um-scale error)
    assert g["mean"] > 0 and g["max"] >= g["p95"] >= g["mean"] - 1e-15
    # Only the overlap counts; no overlap is an error.
    late = {"t": ref.t + 100.0, "manipulability": ref.manipulability}
    with pytest.raises(NLPError, match="overlap"):
        optimality_gap(late, ref)


# ---------------------------------------------------------------------------- CLI
def _args(**kw):
    base = dict(problem="paper_sinusoid", pointwise=False, out=None, grid_dt=None,
                duration=0.3, objective="mu", starts=2, seed=0, warm_start=None, json=True)
    base.update(kw)
    return SimpleNamespace(**base)


def test_reference_command_writes_run_like_series(tmp_path, capsys, problem):
    out = tmp_path / "ref.npz"
    assert cli.reference_command(_args(out=str(out))) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["status"] == "Solve_Succeeded"
    series, meta, summary = load_series(out)
    for key in ("t", "q", "qdot", "tip", "tip_des", "rcm_point", "manipulability",
                "tracking_error", "rcm_error"):
        assert key in series, key
    assert series["q"].shape == (31, 7) and series["qdot"].shape == (30, 7)
    np.testing.assert_allclose(series["qdot"], np.diff(series["q"], axis=0) / 0.01)
    assert meta["ipopt_status"] == "Solve_Succeeded" and meta["iterations"] > 0
    assert meta["objective"] == "mu" and meta["grid"]["dt"] == 0.01
    assert "casadi" in meta["versions"] and "cpu" in meta["machine"]
    assert "t_wall_total" in meta["timings"] and "t_proc" in meta["timings"]
    assert summary["success"]
    # Feasible when recomputed from the stored q by independent kinematics.
    for k in range(1, 31):
        et, er = pin_residuals(problem, series["q"][k], series["t"][k])
        assert np.max(np.abs(et)) <= 1e-8 and np.max(np.abs(er)) <= 1e-8


def test_reference_command_pointwise(tmp_path, capsys):
    out = tmp_path / "pw.npz"
    assert cli.reference_command(_args(out=str(out), pointwise=True, duration=0.05)) == 0
    series, meta, _ = load_series(out)
    assert meta["reference"] == "pointwise"
    assert series["ipopt_status"].shape == (6,)


def test_reference_command_infeasible_returns_1_and_writes(tmp_path, capsys):
    src = (load_problem("paper_sinusoid").path)
    text = open(src).read().replace("alpha = 10.0", "alpha = 10.0\nvelocity_scale = 0.001")
    toml = tmp_path / "tight.toml"
    toml.write_text(text)
    out = tmp_path / "bad.npz"
    rc = cli.reference_command(_args(problem=str(toml), out=str(out), duration=0.2, json=False))
    captured = capsys.readouterr()
    assert rc == 1
    assert "not solved" in captured.err
    series, meta, _ = load_series(out)
    assert meta["ipopt_status"] not in nlp.SUCCESS
    assert np.all(np.isfinite(series["q"]))


def test_reference_command_missing_warm_start_is_bad_input(tmp_path):
    with pytest.raises(NLPError, match="not found"):
        cli.reference_command(_args(out=str(tmp_path / "x.npz"), warm_start="/no/such.npz"))
