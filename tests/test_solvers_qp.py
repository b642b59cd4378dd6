"""QP solver families (qp-*, cvxpy-*, proxqp-warm): KKT residuals, agreement, box duals, pins.

The pinned dicts below are measurements on this project's CI image (qpsolvers 4.13,
proxsuite 0.8, cvxpy 1.9, highspy 1.16, ...): a change in either direction fails the test
and must be looked at, then re-pinned with a note.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import qpsolvers

from problems import (
    base_problem,
    is_feasible,
    problem_at,
    qpsolvers_residuals,
    random_configurations,
    trajectory_states,
)
from toolkit.methods.qp.base import TOLERANCES, classify, solver_settings
from toolkit.methods.registry import Status, available_methods, make_method
from toolkit.tickqp import TickQPBuilder
from toolkit.tickqp import reduced as kkt

FAST_METHODS = [m for m in ("daqp-direct", "quadprog-direct", "proxqp-warm")
                if m in available_methods()]
QP_METHODS = [m for m in available_methods()
              if m.startswith(("qp-", "cvxpy-")) or m in FAST_METHODS]

# Whether each solver, at high_accuracy, is `optimal` (all three KKT residuals <= 1e-8) on
# every one of the 60 trajectory ticks + 12 random configurations (tangent RCM form).
# Measured: HiGHS (both wrappers) stops with dual residual / gap ~1e-7..1e-5 whatever its
# 1e-9 settings (qpbenchmark notes HiGHS's QP tolerances act loosely); cvxpy's ProxQP
# interface forwards no duality-gap tolerance, so its gap stays ~1e-7.
PASS_HIGH_ACCURACY = {
    "proxqp-warm": True,
    "daqp-direct": True,
    "quadprog-direct": True,
    "qp-clarabel": True,
    "qp-daqp": True,
    "qp-highs": False,
    "qp-osqp": True,
    "qp-piqp": True,
    "qp-proxqp": True,
    "qp-quadprog": True,
    "qp-scs": True,
    "cvxpy-clarabel": True,
    "cvxpy-daqp": True,
    "cvxpy-highs": False,
    "cvxpy-osqp": True,
    "cvxpy-piqp": True,
    "cvxpy-proxqp": False,
    "cvxpy-scs": True,
}

# Paper 3-D RCM form at states with E_rcm = 0 exactly (A = [J; J_rcm] is 6 x 7 of rank 5,
# consistent): whether each solver is `optimal` on all 5 states and agrees with the tangent
# form's q_dot to 1e-6. Measured, not assumed: the active-set solvers (quadprog, daqp) cope
# with the redundant row here (it is consistent); HiGHS and cvxpy-ProxQP miss 1e-8 as in the
# tangent form. OSQP copes on these 5 draws but was seen to stop uncertified (max
# iterations) on 1 of 4 other draws (seed 1): it is the borderline one.
PAPER_FORM_COPES = {
    "proxqp-warm": True,
    "daqp-direct": True,
    "quadprog-direct": True,
    "qp-clarabel": True,
    "qp-daqp": True,
    "qp-highs": False,
    "qp-osqp": True,
    "qp-piqp": True,
    "qp-proxqp": True,
    "qp-quadprog": True,
    "qp-scs": True,
    "cvxpy-clarabel": True,
    "cvxpy-daqp": True,
    "cvxpy-highs": False,
    "cvxpy-osqp": True,
    "cvxpy-piqp": True,
    "cvxpy-proxqp": False,
    "cvxpy-scs": True,
}

KKT_TOL = 1e-8
AGREE_TOL = 1e-6


def _solve_groups(name, groups):
    sols = []
    for pr, states in groups:
        m = make_method(name, pr)
        m.reset(states[0][1])
        for k, (t, q) in enumerate(states):
            sols.append(m.step(k, t, q))
    return sols


@pytest.fixture(scope="module")
def tangent_groups():
    pr, states = trajectory_states(60)
    return [(pr, list(states))] + random_configurations(3, 4, seed=0)


@pytest.fixture(scope="module")
def high_accuracy_results(tangent_groups):
    return {name: _solve_groups(name, tangent_groups) for name in QP_METHODS}


def _consensus(results, names):
    xs = np.array([[s.x for s in results[n]] for n in names])  # (solvers, ticks, 7)
    return np.median(xs, axis=0)


def test_every_method_is_registered():
    for s in qpsolvers.available_solvers:
        assert f"qp-{s}" in QP_METHODS
    assert "proxqp-warm" in QP_METHODS


def test_high_accuracy_residuals_agreement_and_pins(high_accuracy_results):
    res = high_accuracy_results
    n_ticks = len(next(iter(res.values())))
    assert n_ticks >= 70
    optimal_everywhere = {n: all(s.status == Status.OPTIMAL for s in sols)
                          for n, sols in res.items()}
    trusted = [n for n, ok in optimal_everywhere.items() if ok]
    assert len(trusted) >= 3
    ref = _consensus(res, trusted)
    for name, sols in res.items():
        for k, s in enumerate(sols):
            assert s.x.shape == (7,) and np.all(np.isfinite(s.x))
            if s.status == Status.OPTIMAL:
                # "optimal" is a promise: residuals within 1e-8 and the consensus q_dot.
                assert s.kkt_residual is not None and s.kkt_residual <= KKT_TOL, (name, k)
                assert np.max(np.abs(s.x - ref[k])) <= AGREE_TOL, (name, k)
            else:
                # ...and a non-optimal tick says why, with its residuals.
                assert s.status == Status.INACCURATE, (name, k, s.status)
                assert "reason" in s.extras
                assert s.kkt_residual is not None and s.kkt_residual > KKT_TOL
    measured = {n: optimal_everywhere[n] for n in res}
    pinned = {n: v for n, v in PASS_HIGH_ACCURACY.items() if n in res}
    assert measured == pinned
    unpinned = set(res) - set(PASS_HIGH_ACCURACY)
    assert not unpinned, f"new solvers, pin them: {unpinned}"


def test_duals_follow_qpsolvers_signs(high_accuracy_results, tangent_groups):
    """The reported residuals are the qpsolvers ones recomputed from x, y, z_box."""
    pr, states = tangent_groups[0]
    B = TickQPBuilder(pr)
    for name, sols in high_accuracy_results.items():
        for k in (0, 30, 59):
            s = sols[k]
            if s.status != Status.OPTIMAL:
                continue
            d = B.reduced(states[k][1], states[k][0])
            r = qpsolvers_residuals(d, s.x, s.y, s.z_box)
            # The methods compute the same sums in compiled code, in another order: residuals
            # that are themselves at round-off level (~1e-14) may differ by round-off.
            atol = 64 * np.finfo(float).eps * max(1.0, float(np.abs(d.P).max()))
            assert np.allclose(r, (s.primal_residual, s.dual_residual, s.duality_gap),
                               rtol=1e-6, atol=atol), name
            assert s.y is not None and s.y.shape == (5,) and s.z_box is not None


def test_kkt_residuals_equal_qpsolvers_solution():
    """kkt.residuals (compiled SX), kkt.residuals_np and qpsolvers.Solution agree."""
    rng = np.random.default_rng(3)
    from toolkit.tickqp import ReducedQP

    for _ in range(20):
        M = rng.normal(size=(7, 7))
        d = ReducedQP(M @ M.T, rng.normal(size=7), rng.normal(size=(5, 7)), rng.normal(size=5),
                      -rng.uniform(0, 1, 7), rng.uniform(0, 1, 7))
        x, y, z = rng.normal(size=7), rng.normal(size=5), rng.normal(size=7)
        ref = qpsolvers_residuals(d, x, y, z)
        assert np.allclose(d.residuals(x, y, z), ref, rtol=1e-12, atol=1e-14)
        assert np.allclose(kkt.residuals_np(*d, x, y, z), ref, rtol=1e-12, atol=1e-14)
        ref0 = qpsolvers_residuals(d, x)
        assert np.allclose(d.residuals(x), ref0, rtol=1e-12, atol=1e-14)
        assert np.allclose(kkt.residuals_np(*d, x, None, None), ref0, rtol=1e-12, atol=1e-14)
    # no equality rows: the numpy path
    d0 = ReducedQP(np.eye(3), np.ones(3), np.zeros((0, 3)), np.zeros(0), -np.ones(3), np.ones(3))
    assert d0.residuals(np.full(3, 2.0)) == pytest.approx((1.0, 3.0, 18.0))


def _active_box_case():
    """A trajectory state with velocity limits tightened below the free optimum's speeds."""
    pr, states = trajectory_states(60)
    t, q = states[20]
    x0 = make_method("qp-quadprog", pr).step(0, t, q).x
    qd_max = pr.qd_max.copy()
    active = []
    for j in np.argsort(-np.abs(x0)):
        trial = qd_max.copy()
        trial[j] = 0.95 * abs(x0[j])
        if is_feasible(pr.with_(qd_max=trial), t, q):
            qd_max, active = trial, [*active, int(j)]
        if len(active) == 1:  # a second tightening may leave the first one inactive
            break
    assert active, "no feasible tightening found"
    return pr.with_(qd_max=qd_max), t, q, active, x0


def test_active_bounds_sit_on_box_with_complementary_duals():
    pr, t, q, active, x_free = _active_box_case()
    d = TickQPBuilder(pr).reduced(q, t)
    checked = 0
    for name in QP_METHODS:
        if not PASS_HIGH_ACCURACY.get(name):
            continue
        s = make_method(name, pr).step(0, t, q)
        assert s.status == Status.OPTIMAL, (name, s.status, s.extras)
        assert s.z_box is not None
        for j in range(7):
            upper, lower = d.ub[j] - s.x[j], s.x[j] - d.lb[j]
            assert upper >= -1e-8 and lower >= -1e-8, name
            # complementarity: z_j (x_j - ub_j) = 0 at the upper side, z_j (x_j - lb_j) = 0 below
            assert abs(max(s.z_box[j], 0.0) * upper) <= 1e-7, (name, j)
            assert abs(min(s.z_box[j], 0.0) * lower) <= 1e-7, (name, j)
        for j in active:
            side = np.sign(x_free[j])  # the unconstrained optimum is beyond this bound
            bound = d.ub[j] if side > 0 else d.lb[j]
            assert abs(s.x[j] - bound) <= 1e-7, (name, j, s.x[j], bound)
            # qpsolvers convention: z_box > 0 at an active upper bound, < 0 at a lower one
            assert side * s.z_box[j] > 1e-6, (name, j, s.z_box[j])
        checked += 1
    assert checked >= 5


def test_near_joint_limit_position_bound_active():
    """alpha (q_max - q) becomes the active upper bound next to a position limit."""
    pr0, states = trajectory_states(60)
    t, q = states[0]
    x0 = make_method("qp-quadprog", pr0).step(0, t, q).x
    j = int(np.argmax(np.abs(x0)))
    q_lim = pr0.q_max.copy() if x0[j] > 0 else pr0.q_min.copy()
    # put the limit just beyond q so that alpha |q_lim - q| = 0.95 |x0_j|
    q_lim[j] = q[j] + np.sign(x0[j]) * 0.95 * abs(x0[j]) / pr0.alpha
    pr = pr0.with_(q_max=q_lim) if x0[j] > 0 else pr0.with_(q_min=q_lim)
    assert is_feasible(pr, t, q)
    s = make_method("qp-quadprog", pr).step(0, t, q)
    d = TickQPBuilder(pr).reduced(q, t)
    bound = d.ub[j] if x0[j] > 0 else d.lb[j]
    assert s.status == Status.OPTIMAL
    assert abs(s.x[j] - bound) <= 1e-9
    assert math.isclose(abs(bound), 0.95 * abs(x0[j]), rel_tol=1e-9)
    assert np.sign(x0[j]) * s.z_box[j] > 0


def test_paper_rcm_form_redundant_rows_measured():
    rng = np.random.default_rng(11)
    pr0 = base_problem("paper")
    cases = []
    while len(cases) < 5:
        q = rng.uniform(0.8 * pr0.q_min, 0.8 * pr0.q_max)
        t = float(rng.uniform(0.0, 10.0))
        off = rng.normal(0, 1e-3, 3)
        pp = problem_at(q, t, "paper", tip_offset=off)
        pt = problem_at(q, t, "tangent", tip_offset=off)
        if is_feasible(pt, t, q):
            cases.append((pp, pt, t, q))
    refs = []
    for pp, pt, t, q in cases:
        qp = TickQPBuilder(pp).build(q, t)
        assert np.linalg.norm(qp.info["e_rcm"]) < 1e-12
        sv = np.linalg.svd(qp.A, compute_uv=False)
        assert qp.A.shape == (6, 7) and sv[-1] < 1e-12 * sv[0]  # rank 5: redundant row
        refs.append(make_method("qp-quadprog", pt).step(0, t, q))
        assert refs[-1].status == Status.OPTIMAL
    copes = {}
    for name in QP_METHODS:
        ok = True
        for (pp, _pt, t, q), ref in zip(cases, refs, strict=True):
            s = make_method(name, pp).step(0, t, q)
            assert s.x.shape == (7,) and np.all(np.isfinite(s.x))
            if s.status == Status.OPTIMAL:
                assert s.kkt_residual <= KKT_TOL
            ok = ok and s.status == Status.OPTIMAL and np.max(np.abs(s.x - ref.x)) <= AGREE_TOL
        copes[name] = ok
    assert copes == {n: v for n, v in PAPER_FORM_COPES.items() if n in copes}


def test_paper_rcm_form_inconsistent_off_the_shaft_is_reported():
    """Off the shaft (E_rcm != 0) the rank-5 paper rows are inconsistent: nobody is optimal."""
    rng = np.random.default_rng(5)
    pr0 = base_problem("paper")
    q = rng.uniform(0.8 * pr0.q_min, 0.8 * pr0.q_max)
    t = 1.0
    pp = problem_at(q, t, "paper", trocar_offset=np.array([1e-2, 0.0, 0.0]))
    qp = TickQPBuilder(pp).build(q, t)
    U, S, _ = np.linalg.svd(qp.A)
    assert S[-1] < 1e-12 * S[0] and abs(U[:, -1] @ qp.b) > 1e-6  # b not in range(A)
    for name in QP_METHODS:
        s = make_method(name, pp).step(0, t, q)
        assert s.status in (Status.INFEASIBLE, Status.FAILED, Status.INACCURATE, Status.NAN), name
        assert np.all(np.isfinite(s.x))
        assert s.status != Status.OPTIMAL


def test_proxqp_warm_equals_cold():
    pr, states = trajectory_states(60)
    warm = make_method("proxqp-warm", pr)
    cold = make_method("proxqp-warm", pr, warm_start=False)
    warm.reset(states[0][1])
    cold.reset(states[0][1])
    for k, (t, q) in enumerate(states):
        sw, sc = warm.step(k, t, q), cold.step(k, t, q)
        assert sw.status == Status.OPTIMAL and sc.status == Status.OPTIMAL
        assert np.max(np.abs(sw.x - sc.x)) <= AGREE_TOL
        assert sw.extras["warm"] == (k > 0)
    assert warm.meta()["initial_guess"] == "WARM_START_WITH_PREVIOUS_RESULT"
    assert cold.meta()["initial_guess"] == "NO_INITIAL_GUESS"


def test_proxqp_warm_inequality_rows_variant_agrees():
    pr, states = trajectory_states(60)
    a = make_method("proxqp-warm", pr)
    b = make_method("proxqp-warm", pr, box_api="rows")
    assert a.meta()["box_handling"] == "dense box API"  # proxsuite 0.8 has it
    assert b.meta()["box_handling"] == "7 inequality rows"
    for k, (t, q) in enumerate(states[:10]):
        sa, sb = a.step(k, t, q), b.step(k, t, q)
        assert sb.status == Status.OPTIMAL
        assert np.max(np.abs(sa.x - sb.x)) <= AGREE_TOL


@pytest.mark.parametrize("name", ["qp-quadprog", "qp-osqp", "cvxpy-clarabel", "proxqp-warm"])
def test_step_never_raises(name):
    if name not in QP_METHODS:
        pytest.skip(f"{name} not installed")
    pr, states = trajectory_states(60)
    m = make_method(name, pr, fallback="hold")
    m.reset(states[0][1])
    t, q = states[0]
    good = m.step(0, t, q)
    assert good.status == Status.OPTIMAL
    s = m.step(1, t, q * np.nan)
    assert s.status == Status.NAN and np.all(np.isfinite(s.x))
    assert np.allclose(s.x, good.x)  # hold: the previous command
    q_out = q.copy()
    q_out[0] = pr.q_max[0] + 1.0  # beyond the limit: ub < -qd_max = lb, empty box
    s = m.step(2, t, q_out)
    assert s.status == Status.INFEASIBLE and np.all(np.isfinite(s.x))
    assert "empty joint-limit box" in s.extras["reason"]
    m0 = make_method(name, pr)
    s = m0.step(0, float("inf"), q)
    assert s.status == Status.NAN and np.array_equal(s.x, np.zeros(7))


def test_backend_error_is_failed_with_evidence():
    pr, states = trajectory_states(60)
    for name, opts in (("qp-quadprog", {"no_such_option": 1}), ("cvxpy-osqp", {"bogus": 1})):
        s = make_method(name, pr, solver_options=opts, fallback="zeros").step(0, *states[0])
        assert s.status == Status.FAILED, name
        assert "error" in s.extras and np.array_equal(s.x, np.zeros(7))
        # Default fallback: the least-squares relaxation of the tasks within the box, which
        # on this feasible tick meets the tasks exactly.
        m = make_method(name, pr, solver_options=opts)
        s = m.step(0, *states[0])
        assert s.status == Status.FAILED and s.extras["fallback"] == "relax"
        d = m.builder.reduced(states[0][1], states[0][0])
        assert np.all(s.x >= d.lb - 1e-12) and np.all(s.x <= d.ub + 1e-12)
        assert np.max(np.abs(d.A @ s.x - d.b)) <= 1e-7
    for name in ("qp-clarabel", "cvxpy-clarabel"):  # stopped at its iteration limit
        s = make_method(name, pr, solver_options={"max_iter": 0}).step(0, *states[0])
        assert s.status == Status.TIMEOUT, name
        assert s.extras["reason"] == "solver stopped at its iteration or time limit"
        assert "MaxIterations" in s.extras["solver_status"] or "user_limit" in s.extras[
            "solver_status"]


def test_bad_options_rejected():
    pr = base_problem()
    with pytest.raises(ValueError, match="tolerance profile"):
        make_method("qp-quadprog", pr, tolerance="ultra")
    with pytest.raises(ValueError, match="fallback"):
        make_method("proxqp-warm", pr, fallback="nan")
    with pytest.raises(TypeError):
        make_method("qp-daqp", pr, no_such_option=3)


def test_tolerance_profiles_and_low_accuracy():
    pr, states = trajectory_states(60)
    assert TOLERANCES == {"default": 1.0, "low_accuracy": 1e-3, "mid_accuracy": 1e-6,
                          "high_accuracy": 1e-9}
    m = make_method("qp-osqp", pr, tolerance="low_accuracy")
    assert m.meta()["settings"]["eps_abs"] == 1e-3 and m.meta()["eps"] == 1e-3
    s = m.step(0, *states[0])
    assert s.status == Status.OPTIMAL and s.kkt_residual <= 1e-2
    # the same point is not optimal for the high_accuracy promise if its residuals exceed 1e-8
    d = TickQPBuilder(pr).reduced(states[0][1], states[0][0])
    st, ev = classify(d, s.x, s.y, s.z_box, TOLERANCES["high_accuracy"])
    assert (st == Status.OPTIMAL) == (max(ev["primal"], ev["dual"], ev["gap"]) <= 1e-8)
    st, ev = classify(d, s.x + 1e-3, s.y, s.z_box, TOLERANCES["mid_accuracy"])
    assert st == Status.INACCURATE and ev["primal"] > 1e-5


def test_settings_match_qpbenchmark():
    qpb = pytest.importorskip("qpbenchmark")
    from qpbenchmark.solver_settings import SolverSettings

    eps_for = {"high_accuracy": 1e-9, "mid_accuracy": 1e-6, "low_accuracy": 1e-3}
    for profile, eps in eps_for.items():
        ref = SolverSettings()
        ref.set_eps_abs(eps)
        ref.set_eps_rel(0.0)
        for s in ("piqp", "proxqp"):
            ref.set_param(s, "check_duality_gap", True)
        for solver in qpsolvers.available_solvers:
            if not SolverSettings.is_implemented(solver):
                continue
            expected = dict(ref[solver])
            assert solver_settings(solver, profile) == expected, (solver, profile)
    assert qpb is not None


def test_meta_says_solver_version_settings_form():
    pr = base_problem()
    for name in QP_METHODS:
        m = make_method(name, pr.with_(rcm_form="paper"))
        meta = m.meta()
        assert meta["rcm_form"] == "paper" and m.rcm_form == "paper"
        assert meta["solver"] and "settings" in meta and meta["tolerance"] == "high_accuracy"
        assert meta.get("solver_version") or meta.get("cvxpy_version")


def test_cvxpy_problem_is_dpp_and_compiled_once():
    if "cvxpy-clarabel" not in QP_METHODS:
        pytest.skip("cvxpy clarabel missing")
    pr, states = trajectory_states(60)
    m = make_method("cvxpy-clarabel", pr)
    assert m.prob.is_dpp()
    m.step(0, *states[0])
    cache = m.prob._cache.param_prog
    assert cache is not None
    for k in (1, 2, 3):
        m.step(k, *states[k])
    assert m.prob._cache.param_prog is cache  # canonicalised once, parameters only
    assert m.n_solves == 4


# ------------------------------------------------------------------ fast path (buffered)
HIGH_ACCURACY = TOLERANCES["high_accuracy"]  # qpbenchmark's high-accuracy tolerance, 1e-9


@pytest.mark.parametrize("name", FAST_METHODS)
def test_fast_methods_meet_high_accuracy_and_agree(name, tangent_groups):
    """Over a short closed-loop run and random tick states, each fast-path method meets
    qpbenchmark's high-accuracy residuals (1e-9, recomputed independently by
    qpsolvers.Solution from its x, y, z_box) on every tick and gives qp-proxqp's and
    qp-daqp's q_dot."""
    from toolkit.sim.loop import run

    pr, _ = tangent_groups[0]
    res = run(pr.with_(duration=40 * pr.dt), name, check_feasibility=False)
    assert set(res.summary["status_counts"]) == {"optimal"}
    assert np.nanmax(res.series["kkt_residual"]) <= HIGH_ACCURACY
    for g, (prob, states) in enumerate(tangent_groups):
        B = TickQPBuilder(prob)
        fast = make_method(name, prob)
        refs = [make_method(r, prob) for r in ("qp-proxqp", "qp-daqp")]
        fast.prepare()
        for m in [fast, *refs]:
            m.reset(states[0][1])
        for k, (t, q) in enumerate(states):
            s = fast.step(k, t, q)
            assert s.status == Status.OPTIMAL, (name, g, k, s.extras)
            d = B.reduced(q, t)
            r = qpsolvers_residuals(d, s.x, s.y, s.z_box)
            assert max(r) <= HIGH_ACCURACY, (name, g, k, r)
            assert np.allclose(r, (s.primal_residual, s.dual_residual, s.duality_gap),
                               rtol=1e-6, atol=1e-13)
            for ref in refs:
                sr = ref.step(k, t, q)
                assert sr.status == Status.OPTIMAL
                assert np.max(np.abs(s.x - sr.x)) <= AGREE_TOL, (name, ref.name, g, k)


@pytest.mark.parametrize("name", FAST_METHODS)
def test_prepare_does_every_one_off_build(name):
    """After prepare() and reset(), a run's ticks build nothing: no buffer or solver set-up
    (the method's own counter) and no new compiled or buffered CasADi Function."""
    from toolkit.core import cache as fastpath

    pr = base_problem().with_(duration=0.05)
    m = make_method(name, pr)
    assert m.builds == 0 and not m.prepared
    m.prepare()
    assert m.prepared and m.qpbuf is not None and m._kkt is not None
    m.reset(pr.q0.copy())
    builds = m.builds
    stats = dict(fastpath.STATS)
    q = pr.q0.copy()
    for k, t in enumerate(pr.times()[:30]):
        s = m.step(k, float(t), q)
        assert s.status == Status.OPTIMAL
        q = q + pr.dt * s.x
    assert m.builds == builds
    assert fastpath.STATS == stats


def test_buffered_path_matches_clear_path():
    """The QP the buffered path hands to the solver is the clear builder's QP."""
    pr, states = trajectory_states(60)
    m = make_method("daqp-direct", pr)
    m.prepare()
    B = TickQPBuilder(pr)
    for t, q in states[::10]:
        data, _, reason = m._build(t, q)
        assert reason == "" and data is m.qpbuf.qp
        clear = B.build(q, t).qp
        for a, b in zip(data, clear):
            assert np.allclose(a, b, rtol=1e-12, atol=1e-12)


def test_buffered_path_reports_nonfinite_and_empty_box():
    pr = base_problem()
    m = make_method("daqp-direct", pr)
    m.prepare()
    bad = pr.q0.copy()
    bad[2] = np.inf
    assert m.step(0, 0.0, bad).status == Status.NAN
    far = pr.q_max + 0.5  # beyond every upper limit: alpha (q_max - q) < -qd_max
    s = m.step(0, 0.0, far)
    assert s.status == Status.INFEASIBLE and np.all(np.isfinite(s.x))
    assert "empty joint-limit box" in s.extras["reason"]
    assert m.step(1, 0.0, pr.q0).status == Status.OPTIMAL  # the next usable tick recovers
