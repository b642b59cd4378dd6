"""Receding-horizon NMPC (toolkit.methods.mpc): constraints, statuses, horizon vs optimum, RTI."""

from __future__ import annotations

import numpy as np
import pytest

from toolkit.analysis.gaps import optimality_gap
from toolkit.core.exceptions import OptionError
from toolkit.methods.mpc import Mpc, MpcRti, map_status
from toolkit.methods.mpc.method import DIVERGED_MULTIPLIER
from toolkit.methods.registry import Status, make_method
from toolkit.problem import list_problems, load_problem
from toolkit.reference import trajectory_reference
from toolkit.sim.loop import run

TOL_EQ = 1e-7  # [m] equality residual of a converged plan (solver tolerance 1e-8, scaled)


def _problem(name: str = "paper_sinusoid", duration: float = 0.05):
    return load_problem(name).with_(duration=duration)


def _task_errors(pr, q, t):
    """Tip error and tangent-form RCM error at q, time t, by Pinocchio (not the NLP's functions)."""
    tip, _ = pr.robot.pin_tip(q)
    T = pr.robot.pin_flange(q)
    a = pr.r_rcm - T[:3, 3]
    return tip - pr.trajectory.sample(np.array([t]))[0], np.array([T[:3, 0] @ a, T[:3, 1] @ a])


def _check_plan(pr, plan, q_meas, t, first_stage=None):
    """Re-check a plan's constraints with Pinocchio and numpy (not the NLP's own functions).

    Stage 0 lasts ``first_stage`` (default the tick dt), the others ``plan.h``; the task
    errors contract by (1 - k h_i) per stage from the measured state's, k = the tick's k1, k2.
    """
    Q, U, h = plan.q, plan.qdot, plan.h
    N = U.shape[0]
    hs = np.full(N, h)
    hs[0] = pr.dt if first_stage is None else first_stage
    knots = np.concatenate([[0.0], np.cumsum(hs)])
    assert Q.shape == (N + 1, 7)
    assert np.max(np.abs(Q[0] - q_meas)) <= 1e-12  # q_0 is the measured state
    assert np.max(np.abs(Q[1:] - Q[:-1] - hs[:, None] * U)) <= 1e-9  # q_{i+1} = q_i + h_i qd_i
    k1, k2 = pr.qp_params.k1, pr.qp_params.k2
    e_tip0, e_rcm0 = _task_errors(pr, q_meas, t)
    for i in range(1, N + 1):
        e_tip, e_rcm = _task_errors(pr, Q[i], t + knots[i])
        assert np.max(np.abs(e_tip - np.prod(1 - k1 * hs[:i]) * e_tip0)) <= TOL_EQ
        assert np.max(np.abs(e_rcm - np.prod(1 - k2 * hs[:i]) * e_rcm0)) <= TOL_EQ
    assert np.all(Q[1:] <= pr.q_max + 1e-9) and np.all(Q[1:] >= pr.q_min - 1e-9)
    assert np.all(np.abs(U) <= pr.qd_max + 1e-9)
    lb = np.maximum(-pr.qd_max, pr.alpha * (pr.q_min - q_meas))
    ub = np.minimum(pr.qd_max, pr.alpha * (pr.q_max - q_meas))
    assert np.all(U[0] <= ub + 1e-9) and np.all(U[0] >= lb - 1e-9)  # command inside Omega


@pytest.mark.parametrize(("solver", "slack"), [("ipopt", None), ("ipopt", 0), ("fatrop", 0)])
def test_converged_plans_satisfy_their_constraints_and_report_the_solver_status(solver, slack):
    # the default (soft tasks, IPOPT) and the hard contractions (IPOPT, fatrop)
    pr = _problem(duration=0.03)
    m = Mpc(pr, N=4, solver=solver, compile=False, slack=slack)
    m.reset(pr.q0)
    q = pr.q0.copy()
    for k in range(pr.n_ticks):
        t = k * pr.dt
        sol = m.step(k, t, q)
        assert sol.status is Status.OPTIMAL, sol.extras
        # the solver's own word, as the solver gave it
        stats = m.solver.stats()
        assert sol.extras["return_status"] == str(stats["return_status"])
        assert sol.extras["unified_status"] == stats["unified_return_status"]
        assert sol.extras["solver"] == solver and sol.extras["iterations"] >= 0
        assert sol.kkt_residual is not None and sol.kkt_residual <= 1e-6
        _check_plan(pr, m.plan, q, t)
        assert np.array_equal(sol.x, m.plan.qdot[0])
        q = q + pr.dt * sol.x


def test_unsolvable_tick_is_not_optimal_and_keeps_the_solver_status():
    # the velocity limit is far too small to keep the tip on the path for one stage
    pr = _problem().with_(qd_max=np.full(7, 1e-4))
    m = Mpc(pr, N=3, solver="ipopt", compile=False, solver_options={"max_iter": 50}, slack=0)
    m.reset(pr.q0)
    sol = m.step(0, 0.0, pr.q0)
    assert sol.status in (Status.INFEASIBLE, Status.FAILED)
    assert sol.extras["return_status"] == str(m.solver.stats()["return_status"])
    assert sol.primal_residual is not None and sol.primal_residual > 1e-6
    assert sol.extras["fallback"] == "hold" and m.plan is None  # no usable plan yet
    assert np.all(np.abs(sol.x) <= 1e-4 + 1e-12)  # the command stays inside the box


def test_soft_tasks_make_an_unsolvable_tick_infeasible_with_the_least_violation_plan():
    # the same tick with the (default) L1 slack: the solve converges, the plan is followed,
    # and the tick says its tasks do not hold, by how much
    pr = _problem().with_(qd_max=np.full(7, 1e-4))
    m = Mpc(pr, N=3, compile=False)
    assert m.solver_name == "ipopt" and m.nlp.slack > 0
    m.reset(pr.q0)
    q, t = pr.q0, 0.0
    sol = m.step(0, t, q)
    assert sol.status is Status.INFEASIBLE and sol.extras["fallback"] == "slack"
    assert m.plan is not None and m.plan.relaxed and m.plan.status is Status.OPTIMAL
    assert np.all(np.abs(sol.x) <= 1e-4 + 1e-12)  # inside the box
    assert np.array_equal(sol.x, np.clip(m.plan.qdot[0], *m.nlp.box(q)))
    # the reported violation is the stage-1 task residual of the command, recomputed here
    e1 = m.nlp.error_function(q + m.nlp.hs[0] * sol.x, t + m.nlp.tau[1]).full().ravel()
    target = m.nlp.decay[:, 0] * m.nlp.parameters(q, t)[1:]
    viol = float(np.max(np.abs(e1 - target)))
    assert viol > 1e-6
    assert sol.extras["task_violation"] == pytest.approx(viol, rel=1e-6, abs=1e-12)
    assert sol.primal_residual == pytest.approx(viol, rel=1e-6, abs=1e-12)
    # the slack meets the residual it relaxes: s+ - s- = e_1 - c_1 e_0 on every row
    s = m.plan.w[m.nlp.isl[0]]
    assert np.max(np.abs(s[:5] - s[5:] - (e1 - target))) <= 1e-8
    # a following (non-replanning) tick carries the plan's word
    m.replan = 2
    tail = m.step(1, pr.dt, q + pr.dt * sol.x)
    assert tail.extras["replanned"] is False and tail.status is Status.INFEASIBLE


def test_task_errors_contract_at_the_tick_gains_from_an_off_target_start():
    # q0 off the path (joint 1 turned by 0.01 rad): tracking and RCM errors both start at
    # the mm level. The first stage is the tick, held exactly by the kinematic plant, so the
    # errors follow e_k = (1 - k dt)^k e_0 -- the tick law (20) with k1, k2 -- not dead-beat.
    pr = _problem(duration=0.05)
    q0 = pr.q0.copy()
    q0[0] += 0.01
    pr = pr.with_(q0=q0)
    r = run(pr, Mpc(pr, N=4, solver="ipopt", compile=False), check_feasibility=False)
    assert set(r.series["status"]) == {"optimal"}
    trk, rcm = r.series["tracking_error"], r.series["rcm_error"]
    assert trk[0] > 1e-3 and rcm[0] > 1e-4
    k = np.arange(len(trk))
    c1, c2 = 1 - pr.qp_params.k1 * pr.dt, 1 - pr.qp_params.k2 * pr.dt
    assert np.max(np.abs(trk - c1 ** k * trk[0])) <= 1e-8
    assert np.max(np.abs(rcm - c2 ** k * rcm[0])) <= 1e-8
    # dead-beat (k = 1/h, the former hard stage equalities) is the same NLP with other gains:
    # removing the mm error within one 1 ms stage needs more than qd_max, so it has no solution
    m = Mpc(pr, N=4, stage_dt=pr.dt, solver="ipopt", compile=False, gains=1.0 / pr.dt,
            solver_options={"max_iter": 50}, slack=0)
    m.reset(pr.q0)
    sol = m.step(0, 0.0, pr.q0)
    assert not sol.found and sol.extras["fallback"] == "hold"
    # with the task slack the same tick is solved, and says its tasks do not hold
    m = Mpc(pr, N=4, stage_dt=pr.dt, solver="ipopt", compile=False, gains=1.0 / pr.dt)
    m.reset(pr.q0)
    sol = m.step(0, 0.0, pr.q0)
    assert sol.status is Status.INFEASIBLE and sol.extras["task_violation"] > 1e-4


@pytest.mark.parametrize("cls", [Mpc, MpcRti])
def test_failed_solve_commands_the_last_feasible_plans_tail_and_says_so(cls):
    pr = _problem(duration=0.01)
    # (RTI without its elastic QP: the infeasible QP then fails, as any QP failure would)
    m = cls(pr, N=3, compile=False,
            solver_options={"max_iter": 30} if cls is Mpc else {"elastic_mode": False},
            **({"solver": "ipopt"} if cls is Mpc else {}))
    m.reset(pr.q0)
    q = pr.q0.copy()
    for k in range(3):
        sol = m.step(k, k * pr.dt, q)
        assert sol.found, sol.status
        q = q + pr.dt * sol.x
    good = m.plan
    # a state 0.05 rad beyond joint 1's upper limit: no velocity within qd_max brings q_1
    # back inside the position limits in one tick, so the NLP has no solution
    bad = q.copy()
    bad[0] = pr.q_max[0] + 0.05
    t = 3 * pr.dt
    sol = m.step(3, t, bad)
    assert not sol.found and sol.status in (Status.INFEASIBLE, Status.FAILED), sol.status
    assert sol.extras["fallback"] == "plan_tail"
    assert sol.extras["plan_age_s"] == pytest.approx(t - good.t0)
    assert m.plan is good  # the failed iterate is not the next warm start
    j = int(np.searchsorted(good.tau, t - good.t0 + 1e-9, side="right")) - 1
    lb = np.maximum(-pr.qd_max, pr.alpha * (pr.q_min - bad))
    ub = np.minimum(pr.qd_max, pr.alpha * (pr.q_max - bad))
    assert np.array_equal(sol.x, np.clip(good.qdot[min(j, 2)], lb, ub))
    # back on the path, the next solve starts from that plan (two ticks old) and solves
    # (RTI: one SQP step, optimal or inaccurate by its KKT residuals)
    sol = m.step(4, 4 * pr.dt, q + pr.dt * good.qdot[good.stage_at(4 * pr.dt)])
    assert sol.status in (Status.OPTIMAL, Status.INACCURATE) and "fallback" not in sol.extras
    assert sol.primal_residual < 1e-8 and m.plan.t0 == 4 * pr.dt


def test_rti_step_that_took_no_step_is_a_failed_solve():
    # sqpmethod aborts before its QP when the Hessian's convexification fails, and reports
    # its last status with iter_count 0: the point is the warm start, not a step, so the
    # tick is failed and commands the last feasible plan's tail
    pr = _problem(duration=0.01)
    m = MpcRti(pr, N=3, compile=False)
    m.reset(pr.q0)
    good = m.plan
    solve = m.solver.solve
    m.solver.solve = lambda: {**solve(), "iter_count": 0, "success": False,
                              "return_status": "Maximum_Iterations_Exceeded",
                              "unified_return_status": "SOLVER_RET_UNKNOWN"}
    q = pr.q0 + pr.dt * good.qdot[0]
    sol = m.step(1, pr.dt, q)
    assert sol.status is Status.FAILED and sol.extras["fallback"] == "plan_tail"
    assert "no step taken" in sol.extras["return_status"] and m.plan is good
    assert np.array_equal(sol.x, np.clip(good.qdot[good.stage_at(pr.dt)], *m.nlp.box(q)))


def test_rti_tick_with_an_empty_box_is_infeasible_and_commands_the_relaxation():
    # a measured state beyond a position limit by more than qd_max / alpha: Omega(q) is
    # empty (no NLP can be posed); the tick says infeasible and commands the tick QP's
    # relaxation within the repaired box, and the plan stays the next warm start
    from toolkit.tickqp import ReducedQPEvaluator

    pr = _problem(duration=0.01)
    m = MpcRti(pr, N=3, compile=False)
    m.reset(pr.q0)
    good = m.plan
    q = pr.q0.copy()
    q[1] = pr.q_max[1] + 2.0 * pr.qd_max[1] / pr.alpha
    lb, ub = m.nlp.box(q)
    assert lb[1] > ub[1]
    sol = m.step(1, pr.dt, q)
    assert sol.status is Status.INFEASIBLE and sol.extras["fallback"] == "relax"
    assert m.plan is good
    assert np.all(sol.x >= np.minimum(lb, ub) - 1e-12) and np.all(sol.x <= np.maximum(lb, ub) + 1e-12)
    _, _, A, b, _, _ = ReducedQPEvaluator(pr, compile=False).reduced_qp(q, pr.dt)
    assert sol.primal_residual == pytest.approx(np.max(np.abs(A @ sol.x - b)), rel=1e-9)


def test_shifted_warm_start_is_the_plan_translated_to_the_measured_state():
    # a measured state off the plan: the warm start is the old plan moved by the offset
    # (its velocities kept), not the old plan with a kink back to it in the first stage
    pr = _problem(duration=0.01)
    m = MpcRti(pr, N=4, compile=False)
    m.reset(pr.q0)
    plan = m.plan
    t = pr.dt
    delta = 1e-3 * np.linspace(-1.0, 1.0, pr.robot.nq)
    q = plan.q[1] + delta
    w, _, _ = m.nlp.shifted(plan, q, t)
    Q, U = w[m.nlp.iq], w[m.nlp.iu]
    # the old plan at the new knots (piecewise linear in time), by numpy
    knots = m.nlp.tau + t
    old = np.array([[np.interp(s, plan.tau, plan.q[:, j]) for j in range(pr.robot.nq)]
                    for s in np.minimum(knots, plan.tau[-1])])
    last = plan.qdot[-1]
    old += np.maximum(knots - plan.tau[-1], 0.0)[:, None] * last  # past the end: last velocity
    np.testing.assert_allclose(Q, np.clip(old + delta, pr.q_min, pr.q_max), atol=1e-12)
    np.testing.assert_allclose(U, np.diff(Q, axis=0) / m.nlp.hs[:, None], atol=1e-9)
    assert np.array_equal(Q[0], q)


def test_status_map():
    assert map_status({"return_status": "Solve_Succeeded"}) is Status.OPTIMAL
    assert map_status({"return_status": "Maximum_Iterations_Exceeded"}) is Status.INACCURATE
    assert map_status({"return_status": "Solved_To_Acceptable_Level"}) is Status.INACCURATE
    assert map_status({"return_status": "Infeasible_Problem_Detected"}) is Status.INFEASIBLE
    assert map_status({"return_status": 0, "unified_return_status": "SOLVER_RET_SUCCESS"}) \
        is Status.OPTIMAL
    assert map_status({"return_status": "Restoration_Failed"}) is Status.FAILED
    assert map_status({}) is Status.FAILED


def test_gap_to_the_trajectory_optimum_shrinks_with_the_horizon():
    # 0.3 s: the longest horizon (0.4 s) sees the whole remaining task at every solve
    pr = _problem(duration=0.3)
    ref = trajectory_reference(pr, 0.01)
    assert ref.success
    gaps = []
    for N in (1, 3, 10, 40):
        r = run(pr, Mpc(pr, N=N, replan=10, solver="ipopt", compile=False), check_feasibility=False)
        assert r.summary["tracking_error_max_m"] < 5e-4 and r.summary["rcm_error_max_m"] < 5e-4
        gaps.append(optimality_gap(r.series, ref.series())["mean"])
    assert all(b <= a + 1e-4 for a, b in zip(gaps, gaps[1:])), gaps
    assert abs(gaps[-1]) <= 0.005, gaps


def test_rti_iterated_at_a_fixed_state_converges_to_the_converged_plan():
    pr = _problem(duration=0.06)
    conv = Mpc(pr, N=6, solver="ipopt", compile=False, slack=0)
    r = run(pr, conv, check_feasibility=False)
    q, t = r.series["q"][-1], float(r.series["t"][-1])  # a state on the path, 6 stages in
    ref = conv.solve_at(q, t)[-1]
    assert ref.status is Status.OPTIMAL
    # the exact penalty: where the tasks can hold, the soft plan is the hard one. Its weight
    # is far above the hard plan's task multipliers (per stage, times N, as the penalty is)
    from toolkit.methods.mpc.method import SLACK_PENALTY

    lam_task = conv.nlp.N * float(np.max(np.abs(ref.lam_g[conv.nlp.ieq])))
    assert 0.1 < lam_task < SLACK_PENALTY / 100, lam_task
    soft = Mpc(pr, N=6, solver="ipopt", compile=False)
    soft.reset(q)
    sp = soft.solve_at(q, t)[-1]
    assert sp.status is Status.OPTIMAL and not sp.relaxed
    assert np.max(sp.w[soft.nlp.isl]) <= 1e-8 and sp.violation_max <= 1e-8
    # the same plan, to the flatness of mu along the path (as below), at the same objective
    assert np.max(np.abs(sp.q - ref.q)) < 1e-4
    import casadi as ca

    f_hard = ca.Function("f", [conv.nlp.w_sym, conv.nlp.p_sym], [conv.nlp.nlp["f"]])
    p_hard = conv.nlp.parameters(q, t)
    assert abs(float(f_hard(conv.nlp.pack(sp.q, sp.qdot), p_hard))
               - float(f_hard(ref.w, p_hard))) < 1e-8
    rti = MpcRti(pr, N=6, compile=False, tol=1e-10)  # iterate past the default 1e-6
    rti.reset(pr.q0)  # its plan was made at t = 0 from q0: the warm start is 0.06 s old
    plans = rti.solve_at(q, t, iterations=25)
    first, last = plans[0], plans[-1]
    assert np.max(np.abs(first.q - ref.q)) > 1e-7  # one iteration is not the solution ...
    # ... iterating converges to it: a KKT point of the same NLP, the same plan (to the
    # flatness of mu along the path: the converged plan itself is accurate to ~1e-5 rad)
    lbx, ubx = rti.nlp.bounds(q)
    p = rti.nlp.parameters(q, t)
    assert max(rti.nlp.residuals(last.w, p, last.lam_g, last.lam_x, lbx, ubx)) < 1e-7
    assert np.max(np.abs(last.q - ref.q)) < 1e-4
    assert np.max(np.abs(last.qdot - ref.qdot)) < 1e-2
    f = rti.nlp.nlp["f"]
    import casadi as ca

    fun = ca.Function("f", [rti.nlp.w_sym, rti.nlp.p_sym], [f])
    assert abs(float(fun(last.w, p)) - float(fun(ref.w, p))) < 1e-7
    assert first.return_status == "Maximum_Iterations_Exceeded"


def test_rti_closed_loop_tracks_and_reports_residuals():
    pr = _problem(duration=0.05)
    r = run(pr, MpcRti(pr, N=4, compile=False), check_feasibility=False)
    assert r.summary["tracking_error_max_m"] < 1e-4 and r.summary["rcm_error_max_m"] < 1e-4
    assert set(r.series["status"]) <= {"optimal", "inaccurate"}
    assert np.all(np.isfinite(r.series["kkt_residual"]))


def test_replan_follows_the_plan_between_solves():
    pr = _problem(duration=0.02)
    m = Mpc(pr, N=3, replan=10, solver="ipopt", compile=False)
    sols = []
    run(pr, m, on_tick=lambda k, s: sols.append(s), check_feasibility=False)
    replanned = [s.extras["replanned"] for s in sols]
    assert replanned == [k % 10 == 0 for k in range(20)]
    assert all(s.kkt_residual is None for s, rp in zip(sols, replanned) if not rp)
    assert np.allclose(sols[1].x, sols[0].x)  # within the first stage: its velocity


def test_unknown_and_bad_options_rejected():
    pr = _problem()
    with pytest.raises(OptionError, match="no option"):
        make_method("mpc", pr, horizon=5)
    with pytest.raises(OptionError, match="no option"):
        make_method("mpc-rti", pr, max_iter=3)
    for bad in ({"N": 0}, {"N": 2.5}, {"stage_dt": -1.0}, {"replan": 0}, {"objective": "mean"},
                {"solver": "snopt"}, {"solver_options": 3}, {"qd_reg": -1.0}, {"qd_reg": [1, 2]},
                {"gains": 0.0}, {"gains": 200.0}, {"gains": [1, 2, 3]}, {"gains": "k"},
                {"slack": -1.0}, {"slack": "soft"}, {"slack": float("inf")}, {"slack": True}):
        with pytest.raises(OptionError):
            Mpc(pr, compile=False, **bad)
    with pytest.raises(OptionError, match="fatrop does not converge with the task slack"):
        Mpc(pr, compile=False, solver="fatrop")
    assert Mpc(pr, compile=False, solver="fatrop", slack=0).solver_name == "fatrop"
    with pytest.raises(OptionError):
        MpcRti(pr, compile=False, solver="nosuchqp")


def test_registered():
    from toolkit.methods.registry import available_methods

    assert {"mpc", "mpc-rti"} <= set(available_methods())


@pytest.mark.slow
def test_bench_mpc_reports_both_modes():
    # speed is measured by `rcmkit bench`, never asserted here
    from toolkit.apps.bench import bench_mpc

    b = bench_mpc(N=10, duration=1.0, converged_duration=0.1)
    for mode in ("mpc-rti", "mpc"):
        assert np.isfinite(b[mode]["median_us"]) and b[mode]["ticks"] > 0
    assert set(b["mpc-rti"]["statuses"]) <= {"optimal", "inaccurate"}
    assert set(b["mpc"]["statuses"]) == {"optimal"}


@pytest.mark.slow
def test_second_construction_loads_the_compiled_oracles_from_the_disk_cache(tmp_path, monkeypatch):
    from toolkit.core import cache as fastpath

    if not fastpath.compile_enabled():
        pytest.skip("no C compiler")
    monkeypatch.setenv("RCMKIT_CACHE", str(tmp_path))
    monkeypatch.setattr(fastpath, "_COMPILED", {})
    pr = _problem(duration=0.02)
    first = Mpc(pr, N=1, solver="ipopt")
    first.prepare()
    assert first.compile_cached is False and first.meta()["compiled"]
    ra = run(pr, first, check_feasibility=False)  # (also compiles the run's metrics Function)
    files = sorted(p.name for p in tmp_path.glob("*.so"))
    oracles = first.solver.function.get_function()
    # every oracle of the solver and the residual Function have a library on disk
    assert len(files) >= len(oracles) + 1
    assert all(first.solver.function.get_function(n).class_name() == "External" for n in oracles)

    monkeypatch.setattr(fastpath, "_COMPILED", {})  # as a new process: nothing loaded

    def no_compiler(*args, **kwargs):
        raise AssertionError(f"compiled again: {args}")

    monkeypatch.setattr(fastpath, "_run_compiler", no_compiler)
    second = Mpc(pr, N=1, solver="ipopt")
    second.prepare()
    assert second.compile_cached is True
    assert sorted(p.name for p in tmp_path.glob("*.so")) == files
    assert all(second.solver.function.get_function(n).class_name() == "External" for n in oracles)
    rb = run(pr, second, check_feasibility=False)
    assert np.array_equal(ra.series["q"], rb.series["q"])
    assert list(ra.series["status"]) == list(rb.series["status"])


def test_buffered_tick_matches_the_plain_solver_call():
    # the buffered path (shift in place, solver buffers, compiled residual call) gives the
    # plan and residuals the plain CasADi call and HorizonNLP.residuals give
    pr = _problem(duration=0.02)
    m = MpcRti(pr, N=3, compile=False)
    r = run(pr, m, check_feasibility=False)
    q, t = r.series["q"][-1], float(r.series["t"][-1]) + pr.dt
    plan0 = m.plan
    x0, lg, lx = m.nlp.shifted(plan0, q, t)
    lbx, ubx = m.nlp.bounds(q)
    p = m.nlp.parameters(q, t)
    sol = m.solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0, lam_g0=lg, lam_x0=lx)
    w = np.asarray(sol["x"]).ravel()
    res = m.nlp.residuals(w, p, np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_x"]).ravel(),
                          lbx, ubx)
    tick = m.step(pr.n_ticks, t, q)
    assert np.max(np.abs(m.plan.w - w)) <= 1e-12
    assert np.max(np.abs(tick.x - np.clip(w[m.nlp.iu[0]], *m.nlp.box(q)))) <= 1e-12
    got = (tick.primal_residual, tick.dual_residual, tick.duality_gap)
    assert np.allclose(got, res, rtol=1e-9, atol=1e-14), (got, res)
    assert tick.extras["return_status"] == str(m.solver.stats()["return_status"])


# ---------------------------------------------------------------------------- well-posedness
RTI_TOL = 1e-6  # MpcRti's default tol_pr = tol_du


def _rti_run(name: str, regime: str, feedback: str, duration: float, compile: bool):
    pr = load_problem(name, {"problem.duration": duration, "dynamics.regime": regime,
                             "dynamics.feedback": feedback})
    sols = []
    r = run(pr, MpcRti(pr, compile=compile), on_tick=lambda k, s: sols.append(s),
            check_feasibility=False)
    return r, sols


def _assert_no_failed_tick_and_honest_statuses(r, sols, statuses=None):
    """No failed tick, no fallback, and every status told by the tick's own residuals.

    ``statuses``: the tick statuses of ``sols`` in the run (None: the run's whole count).
    (Not a bound on the errors: that the loop stays near the path is checked where it is
    claimed, per problem.)
    """
    counts = r.summary["status_counts"] if statuses is None else statuses
    assert set(counts) <= {"optimal", "inaccurate"}, counts
    assert not r.summary.get("ended_early")
    for k, s in enumerate(sols):
        if s.extras.get("qp_infeasible"):  # the step's QP had no solution: the relaxation
            assert s.status is Status.INACCURATE, (k, s.status)
            assert s.extras["fallback"] == "relax"
            assert s.dual_residual is None and s.duality_gap is None
            assert np.isfinite(s.primal_residual)
            continue
        assert "fallback" not in s.extras, k
        # sqpmethod's own convergence test, on the residuals the tick reports
        met = s.primal_residual <= RTI_TOL and s.dual_residual <= RTI_TOL
        assert (s.status is Status.OPTIMAL) == met, (k, s.status, s.primal_residual, s.dual_residual)
    for key in ("tracking_error", "rcm_error"):
        assert np.all(np.isfinite(r.series[key]))


def test_rti_on_a_path_faster_than_the_velocity_limits_relaxes_and_says_inaccurate():
    # infeasible_limits: no velocity within the (scaled) limits keeps the tip on the path, so
    # the contraction cannot hold either; the elastic QP takes the least-violation step, and
    # every tick reports inaccurate with that violation as its primal residual
    r, sols = _rti_run("infeasible_limits", "kinematic", "reference", 0.05, compile=False)
    _assert_no_failed_tick_and_honest_statuses(r, sols)
    assert set(r.summary["status_counts"]) == {"inaccurate"}
    assert min(s.primal_residual for s in sols) > 1e-4
    assert r.summary["velocity_limit_violation_max_rad_s"] == 0.0


def test_rti_step_without_a_qp_solution_reports_no_stationarity_at_diverged_multipliers():
    # HPIPM stops on an infeasible QP with "min step" and multipliers of 1e11-1e17; their
    # stationarity residual reached 1e8-1e12 per tick and was reported as the tick's KKT
    # residual, and the multipliers were the next step's warm start (its exact Hessian)
    pr = load_problem("infeasible_limits", {"problem.duration": 0.02})
    m = MpcRti(pr, compile=False)
    warm = []
    sols = []

    def tick(k, s):
        sols.append(s)
        warm.append(float(np.max(np.abs(m.plan.lam))) if m.plan is not None else 0.0)

    r = run(pr, m, on_tick=tick, check_feasibility=False)
    assert all(s.extras.get("qp_infeasible") for s in sols)
    assert all(s.extras["multiplier_max"] > DIVERGED_MULTIPLIER for s in sols)  # the attack
    assert max(warm) <= DIVERGED_MULTIPLIER  # never the next warm start
    assert all(s.dual_residual is None and s.kkt_residual is None for s in sols)
    # the command is the tick's anchored relaxation; its task residual is the primal one
    from toolkit.tickqp import ReducedQPEvaluator
    from toolkit.tickqp.feasibility import FEASIBILITY_TOL

    ev, q = ReducedQPEvaluator(pr, compile=False), r.series["q"]
    for k, s in enumerate(sols):
        _, _, A, b, lb, ub = ev.reduced_qp(q[k], r.series["t"][k])
        assert np.all(s.x >= lb - 1e-12) and np.all(s.x <= ub + 1e-12)
        assert s.primal_residual == pytest.approx(np.max(np.abs(A @ s.x - b)), rel=1e-9)
        assert s.primal_residual > FEASIBILITY_TOL
    assert r.summary["kkt_residual_max"] is None
    assert set(r.summary["status_counts"]) == {"inaccurate"}


@pytest.mark.parametrize("feedback", ["reference", "measured"])
def test_rti_has_no_failed_tick_and_honest_statuses_on_the_dynamic_paper_problem(feedback):
    # the short default version of the check over every shipped problem below
    r, sols = _rti_run("paper_sinusoid_dynamic", "dynamic", feedback, 0.2, compile=False)
    out = _assert_honest_with_the_plant("paper_sinusoid_dynamic", "dynamic", feedback, 0.2, r, sols)
    # under reference feedback the plant passes qd_max in the start transient, as measured
    assert out.any() == (("paper_sinusoid_dynamic", "dynamic", feedback) in RTI_PLANT_PASSES)
    assert r.summary["rcm_error_max_m"] < 0.01


#: [m] after the first second, the tip and RCM errors of a loop that holds: the kinematic
#: plant follows the plan (a path within the limits: micrometres; infeasible_limits, whose
#: path the limits cannot follow: about a centimetre), the rigid-body plant under reference
#: feedback lags it by the compliance controller's error, and under measured feedback the
#: anchored plan leaves the plant the error of a few millimetres of reference offset
#: (centimetres without an incision spring, for the tick QP as well)
RTI_ERROR_BOUND = {("kinematic", "reference"): 1e-3, ("dynamic", "reference"): 0.035,
                   ("dynamic", "measured"): 0.1}
RTI_ERROR_BOUND_INFEASIBLE = 0.02

#: Shipped cases where the plant under mpc-rti leaves its limits (3 s runs, measured), with
#: how. Under reference feedback the plan's first moves toward the mu optimum run at the
#: velocity limit and the plant, lagging behind the compliance controller, overshoots it.
_START = ("the plant passes qd_max in the start transient: {n} ticks from t = {t} s, by up to "
          "{v} rad/s (the plan's first moves run at the limit; the plant, lagging behind the "
          "compliance controller, overshoots it)")
RTI_PLANT_PASSES = {
    ("butterfly", "dynamic", "reference"): _START.format(n=36, t=0.051, v=0.19),
    ("circle", "dynamic", "reference"): _START.format(n=36, t=0.050, v=0.20),
    ("figure_eight", "dynamic", "reference"): _START.format(n=35, t=0.052, v=0.18),
    ("near_singular", "dynamic", "reference"): _START.format(n=20, t=0.033, v=0.13),
    ("paper_sinusoid", "dynamic", "reference"): _START.format(n=35, t=0.053, v=0.17),
    ("paper_sinusoid_dynamic", "dynamic", "reference"): _START.format(n=35, t=0.053, v=0.17),
    ("random_start", "dynamic", "reference"): _START.format(n=37, t=0.056, v=0.17),
    ("recorded_suture", "dynamic", "reference"): _START.format(n=36, t=0.051, v=0.19),
    ("singular_passage", "dynamic", "reference"): _START.format(n=34, t=0.043, v=0.16),
    ("infeasible_limits", "dynamic", "reference"):
        "the plant's velocity passes the limits the plan holds on 2036 of 3000 ticks, by up to "
        "0.076 rad/s (the path is faster than the limits allow)",
    ("limit_position", "dynamic", "reference"):
        "the plant passes the position limit the plan stops at, by 0.041 rad (392 ticks; the "
        "tick QP passes it by 0.09 rad)",
    ("limit_velocity", "dynamic", "reference"):
        "the plant's velocity passes the limit the plan holds on 1398 ticks, by up to 0.34 rad/s "
        "(the tick QP's by 0.43 rad/s)",
    ("limit_position", "dynamic", "measured"):
        "the plant passes the position limit by 0.42 rad (1592 ticks), and the box at the "
        "measured state is empty on 607 (infeasible, relaxed)",
    ("little_redundancy", "dynamic", "measured"):
        "the plant passes a position limit by 1.2e-3 rad on 22 ticks from t = 1.19 s",
    ("near_singular", "dynamic", "measured"):
        "the plant's velocity passes the limits on 348 ticks from t = 0.51 s, by up to 2.4 rad/s",
}


def _rti_cases():
    for name in list_problems():
        for regime, feedback in RTI_ERROR_BOUND:
            yield pytest.param(name, regime, feedback, id=f"{name}-{regime}-{feedback}")


def _assert_honest_with_the_plant(name, regime, feedback, duration, r, sols) -> np.ndarray:
    """Honest statuses: no failed or nan tick; ``outside_limits`` exactly where the plant left
    its limits; ``infeasible`` only where the box at the state seen is empty; every other
    tick as :func:`_assert_no_failed_tick_and_honest_statuses`. Returns the plant's (K,) mask.
    """
    pr = load_problem(name, {"problem.duration": duration, "dynamics.regime": regime,
                             "dynamics.feedback": feedback})
    status, out = np.asarray(r.series["status"]).astype(str), _plant_outside(pr, r)
    assert not np.any(np.isin(status, ["failed", "nan"])), r.summary["status_counts"]
    infeasible = status == "infeasible"
    assert np.array_equal(status == "outside_limits", out & ~infeasible)
    for k in np.flatnonzero(infeasible):
        assert sols[k].status is Status.INFEASIBLE and sols[k].extras["fallback"] == "relax"
        assert sols[k].extras["reason"].startswith("empty joint-limit box")
    kept = ~(out | infeasible)
    _assert_no_failed_tick_and_honest_statuses(r, [s for s, ok in zip(sols, kept) if ok],
                                               statuses=set(status[kept]))
    return out


def _plant_outside(pr, r) -> np.ndarray:
    """(K,) whether tick k's plant state (q[k+1], its velocity) leaves the limits (recomputed)."""
    from toolkit.model.metrics import HARD_LIMIT_TOL

    q = r.series["q"][1:]
    out = np.any((q < pr.q_min - HARD_LIMIT_TOL) | (q > pr.q_max + HARD_LIMIT_TOL), axis=1)
    v = r.series["qdot"]
    if len(v) == len(r.series["q"]):  # the plant's own velocity (dynamic regime)
        out |= np.any(np.abs(v[1:]) > pr.qd_max + HARD_LIMIT_TOL, axis=1)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name, regime, feedback", list(_rti_cases()))
def test_rti_has_no_failed_tick_honest_statuses_and_bounded_errors_on_every_shipped_problem(
        name, regime, feedback):
    # the first 3 s of every shipped problem: the kinematic regime, and the dynamic one under
    # both feedback modes (the kinematic plant has one: it is the plan)
    r, sols = _rti_run(name, regime, feedback, 3.0, compile=True)
    out = _assert_honest_with_the_plant(name, regime, feedback, 3.0, r, sols)
    # the plant keeps its limits: not on the known cases, where it still passes them as
    # measured (strict: a fix shows up here)
    assert out.any() == ((name, regime, feedback) in RTI_PLANT_PASSES), int(out.sum())
    # the loop stays near the path, everywhere
    bound = RTI_ERROR_BOUND[regime, feedback]
    if name == "infeasible_limits":
        bound = max(bound, RTI_ERROR_BOUND_INFEASIBLE)
    s = r.summary
    assert s["tracking_error_max_after_1s_m"] < bound, s["tracking_error_max_after_1s_m"]
    assert s["rcm_error_max_after_1s_m"] < bound, s["rcm_error_max_after_1s_m"]


def test_rti_with_task_slack_relaxes_in_its_qp_and_says_infeasible():
    # mpc-rti with the option: the step's QP always has a solution (its slack), so HPIPM
    # never diverges; ticks whose own stage needs the slack are `infeasible`, the others
    # keep sqpmethod's word (limit_velocity, whose path the box cannot follow on stretches)
    pr = load_problem("limit_velocity", {"problem.duration": 0.5})
    sols = []
    r = run(pr, MpcRti(pr, slack=1e3, compile=False), check_feasibility=False,
            on_tick=lambda k, s: sols.append(s))
    counts = r.summary["status_counts"]
    assert set(counts) == {"optimal", "inaccurate", "infeasible"}, counts
    assert not any(s.extras.get("qp_infeasible") for s in sols)
    for s in sols:
        relaxed = s.status is Status.INFEASIBLE
        assert relaxed == (s.extras.get("fallback") == "slack")
        if relaxed:
            assert s.extras["task_violation"] > 1e-7 and s.primal_residual >= s.extras["task_violation"]
    assert all(s.status is not Status.INFEASIBLE for s in sols[:150])  # the path is feasible there
