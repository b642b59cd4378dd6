"""Closed-loop simulator: accuracy on the default problem, joint-limit box of the QP methods,
summary recomputed from a saved run with independent kinematics (Pinocchio), every method
runs, non-finite q_dot is caught."""

from __future__ import annotations

import json

import numpy as np
import pytest

from problems import base_problem
from toolkit.core.runfile import load_series, save_series
from toolkit.methods.base import Method, TickSolution
from toolkit.methods.registry import available_methods
from toolkit.sim.loop import run
from toolkit.tickqp import TickQPBuilder

SUMMARY_KEYS = (
    "problem", "method", "ticks", "tracking_error_max_m", "tracking_error_rms_m",
    "rcm_error_max_m", "rcm_error_rms_m", "manipulability_mean", "manipulability_min",
    "joint_limit_violation_max_rad", "velocity_limit_violation_max_rad_s", "kkt_residual_max",
    "tick_us_median", "tick_us_p99", "status_counts",
)
SERIES_KEYS = ("t", "q", "qdot", "tip", "tip_des", "rcm_point", "tracking_error", "rcm_error",
               "manipulability", "status", "kkt_residual", "tick_us", "meta")


def discretisation_floor(problem) -> float:
    """The steady tracking error of the feedback (20) in a kinematic loop at tick dt:
    e_{k+1} = (1 - k1 dt) e_k + 1/2 dt^2 (tip'' - X_dd), so |e| ~ 1/2 dt |X_dd| / k1."""
    t = np.linspace(0.0, problem.duration, 2001)
    acc = max(np.linalg.norm(problem.trajectory.evaluate(float(s))[2]) for s in t)
    return 0.5 * problem.dt * acc / problem.qp_params.k1


def _accuracy(method: str, duration: float) -> None:
    pr = base_problem().with_(duration=duration)
    floor = discretisation_floor(pr)
    # sinusoid 3/2/1 cm, periods 5/10/5 s: |X_dd| <= 0.05 m/s^2, floor ~ 5 um << 2e-5 m
    assert 1e-6 < floor < 1e-5
    res = run(pr, method)
    s = res.summary
    assert s["tracking_error_max_after_1s_m"] <= 2e-5, (s, floor)
    assert s["rcm_error_max_after_1s_m"] <= 2e-5
    # the error really is at the floor, not far below it (the floor is not an artefact)
    assert s["tracking_error_max_after_1s_m"] > 0.3 * floor
    assert set(s["status_counts"]) <= {"ok", "optimal"}
    if method != "vprnn":  # QP methods never leave the joint-limit box
        assert s["joint_limit_violation_max_rad"] == 0.0
        assert s["velocity_limit_violation_max_rad_s"] == 0.0
        b = TickQPBuilder(pr)
        q, qd = res.series["q"], res.series["qdot"]
        for k in range(0, pr.n_ticks, max(1, pr.n_ticks // 40)):
            qp = b.build(q[k], float(res.series["t"][k]))
            assert np.all(qd[k] <= qp.ub + 1e-9) and np.all(qd[k] >= qp.lb - 1e-9)


@pytest.mark.parametrize("method", ["vprnn", "proxqp-warm"])
def test_default_problem_accuracy_3s(method):
    if method not in available_methods():
        pytest.skip(f"{method} not registered")
    _accuracy(method, 3.0)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["vprnn", "proxqp-warm"])
def test_default_problem_accuracy_full_20s(method):
    if method not in available_methods():
        pytest.skip(f"{method} not registered")
    _accuracy(method, 20.0)


def test_summary_recomputed_from_saved_run_with_pinocchio(tmp_path):
    pr = base_problem().with_(duration=0.4)
    res = run(pr, "vprnn")
    path = tmp_path / "run.npz"
    res.save(path)
    series, meta, summary = load_series(path)
    for key in SERIES_KEYS:
        assert key in series or key == "meta"
    assert meta["rcm_form"] == "tangent" and meta["tool_length"] == pytest.approx(0.30)
    assert meta["method"]["method"] == "vprnn"
    assert summary == json.loads(json.dumps(res.summary))
    robot = pr.robot
    q = series["q"]
    r = series["rcm_point"]
    err, dist = [], []
    for k in range(len(q)):
        tip, _ = robot.pin_tip(q[k])
        flange = robot.pin_flange(q[k])[:3, 3]
        err.append(np.linalg.norm(tip - series["tip_des"][k]))
        s = tip - flange
        dist.append(np.linalg.norm(np.cross(r - flange, s)) / np.linalg.norm(s))
        assert np.allclose(tip, series["tip"][k], atol=1e-12)
    err, dist = np.array(err), np.array(dist)
    # tip_des is X_d(t) of the problem at the stored times
    assert np.allclose(series["tip_des"][7], pr.trajectory.evaluate(float(series["t"][7]))[0])
    assert summary["tracking_error_max_m"] == pytest.approx(err.max(), rel=1e-9, abs=1e-15)
    assert summary["tracking_error_rms_m"] == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-9)
    assert summary["rcm_error_max_m"] == pytest.approx(dist.max(), rel=1e-7, abs=1e-13)
    rms = np.sqrt(np.mean(dist**2))
    assert summary["rcm_error_rms_m"] == pytest.approx(rms, rel=1e-7, abs=1e-13)
    for key in SUMMARY_KEYS:
        assert key in summary
    assert summary["ticks"] == pr.n_ticks
    # save/load round trip of a plain series
    p2 = tmp_path / "s.npz"
    save_series(p2, {"t": series["t"], "q": q}, {"x": 1})
    s2, m2, sm2 = load_series(p2)
    assert np.array_equal(s2["q"], q) and m2 == {"x": 1} and sm2 is None


@pytest.mark.parametrize("method", available_methods())
def test_every_method_runs_short_default_problem(method):
    pr = base_problem().with_(duration=0.03)
    # a torque method runs in the dynamic regime (the kinematic one refuses it)
    res = run(pr, method, regime="dynamic" if method in available_methods("torque") else None)
    s = res.summary
    assert s["ticks"] == 30
    assert np.all(np.isfinite(res.series["qdot"]))
    assert np.all(np.isfinite(res.series["q"]))
    counts = s["status_counts"]
    assert "failed" not in counts and "nan" not in counts, counts
    assert res.meta["tick_errors"] == {}
    json.dumps(res.meta)  # metadata is JSON-serialisable


class _Bad(Method):
    name = "bad"

    def step(self, k, t, q):
        if k == 1:
            raise RuntimeError("boom")
        if k == 2:
            return TickSolution(x=np.full(7, np.nan))
        return TickSolution(x=np.zeros(7))


def test_simulator_catches_exceptions_and_nan():
    pr = base_problem().with_(duration=0.005)
    res = run(pr, _Bad(pr))
    st = list(res.series["status"])
    assert st[1] == "failed" and st[2] == "nan"
    assert np.all(np.isfinite(res.series["q"]))
    assert "RuntimeError: boom" in next(iter(res.meta["tick_errors"]))


def test_summary_reports_setup_tail_and_deadline_misses():
    """Set-up is timed before t = 0 (prepare), the tail is in the summary, and deadline
    misses are counted from the tick times against the given deadline."""
    from toolkit.methods.registry import make_method

    pr = base_problem().with_(duration=0.03)
    m = make_method("daqp-direct", pr)
    res = run(pr, m, check_feasibility=False)
    s = res.summary
    assert m.prepared
    for k in ("setup_s", "tick_us_max", "tick_us_p999", "deadline_us", "deadline_misses"):
        assert k in s, k
    assert s["setup_s"] > 0 and s["deadline_us"] == pytest.approx(pr.dt * 1e6)
    tu = res.series["tick_us"]
    assert s["tick_us_max"] == pytest.approx(tu.max())
    assert s["deadline_misses"] == int(np.sum(tu > pr.dt * 1e6))
    r0 = run(pr, make_method("daqp-direct", pr), check_feasibility=False, deadline_us=0.0)
    assert r0.summary["deadline_misses"] == r0.summary["ticks"]  # every tick takes > 0 us


def test_one_loop_drives_either_plant_and_stops_by_one_rule():
    from toolkit.core.exceptions import ProblemError
    from toolkit.problem.dynamics import Regime
    from toolkit.sim.plant import KinematicPlant, drive, limit_stop

    pr = base_problem().with_(duration=0.05)
    # the kinematic plant integrates q_dot exactly, q(k+1) = q(k) + dt x(k)
    x = np.linspace(-0.2, 0.3, pr.robot.nq)
    plant = KinematicPlant(pr.dt, pr.robot.nq, pr.n_ticks)
    plant.reset(pr.q0)
    n, end, stop = drive(plant, lambda k, t, q, v: x, pr.times(), range(pr.n_ticks), limit_stop(pr))
    assert (n, end, stop) == (pr.n_ticks, None, None)
    want = pr.q0.copy()
    for k in range(pr.n_ticks):
        want = want + pr.dt * x
        np.testing.assert_array_equal(plant.Q[k + 1], want)
    # one stop rule on (q, v): a velocity over qd_max ends the run after that tick
    fast = x.copy()
    fast[3] = pr.qd_max[3] * 1.01
    plant.reset(pr.q0)
    n, end, stop = drive(plant, lambda k, t, q, v: fast if k == 7 else x, pr.times(),
                         range(pr.n_ticks), limit_stop(pr))
    assert n == 8 and end is None and stop.startswith("joint 4 velocity")
    res = run(pr, "qp-daqp", stop_at_limit=True, check_feasibility=False)
    assert res.meta["regime"] == "kinematic" and res.meta["command_kind"] == "velocity"
    # the regime is an enum, parsed in one place, with a one-line error
    assert pr.dynamics.regime is Regime.KINEMATIC and Regime.parse("dynamic") is Regime.DYNAMIC
    with pytest.raises(ProblemError, match="unknown regime 'dynamc'; allowed: kinematic, dynamic"):
        run(pr, "qp-daqp", regime="dynamc")
