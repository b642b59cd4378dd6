"""The fast path (compiled, buffered CasADi calls) gives the clear path's numbers."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from toolkit.core.cache import FastFunction, compile_enabled, dense_function
from toolkit.problem import load_problem
from toolkit.tickqp import param_vector, tick_qp_symbols


@pytest.fixture(scope="module")
def problem():
    return load_problem("paper_sinusoid")


def test_compiled_tick_function_matches_clear_path(problem):
    S = tick_qp_symbols(problem)
    outs = {**S.outputs_qp(), "W": S.W, "l": S.l}
    f = dense_function("tick_test", S.inputs, outs, ["q", "t", "qdot", "p"])
    ff = FastFunction(f, compile=True)
    if compile_enabled():
        assert ff.is_compiled
    p = param_vector(problem)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = problem.robot.random_configuration(rng, 0.2)
        t = float(rng.uniform(0, 20))
        qd = rng.normal(size=7)
        fast = {k: v.copy() for k, v in ff(q, t, qd, p).items()}
        clear = ff.call_clear(q, t, qd, p)
        for k in clear:
            scale = max(1.0, float(np.max(np.abs(clear[k]))))
            assert np.max(np.abs(fast[k] - clear[k])) <= 1e-12 * scale, k


def test_outputs_are_views_overwritten_by_next_call(problem):
    x = ca.SX.sym("x", 2)
    f = dense_function("sq", [x], {"y": x * x, "M": x @ x.T}, ["x"])
    ff = FastFunction(f, compile=False)
    out = ff(np.array([1.0, 2.0]))
    np.testing.assert_allclose(out["M"], [[1, 2], [2, 4]])
    ff(np.array([3.0, 4.0]))
    np.testing.assert_allclose(out["y"], [9, 16])  # same buffer, new values


def test_sparse_outputs_are_rejected():
    x = ca.SX.sym("x", 2)
    f = ca.Function("sp", [x], [ca.diag(x)])
    with pytest.raises(ValueError, match="sparse"):
        FastFunction(f)


def test_vm_fallback_when_compilation_disabled(monkeypatch, problem):
    monkeypatch.setenv("RCMKIT_COMPILE", "0")
    x = ca.SX.sym("x", 3)
    ff = FastFunction(dense_function("lin", [x], {"y": 2 * x}, ["x"]))
    assert not ff.is_compiled
    np.testing.assert_allclose(ff(np.ones(3))["y"], 2 * np.ones(3))


def test_vprnn_fast_tick_compiled_equals_vm(problem):
    from toolkit.methods.neural.network import FastVPRNNTick

    ft = FastVPRNNTick(problem, compile=True)
    if not ft.fast.is_compiled:
        pytest.skip("no C compiler here: the compiled path does not exist")
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = problem.robot.random_configuration(rng, 0.3)
        d = rng.normal(scale=0.5, size=ft.N)
        args = (q, float(rng.uniform(0, 5)), ft.p, d, float(rng.uniform(0, 50)), -1.0, 1.0)
        fast = {k: np.array(v) for k, v in ft.fast(*args).items()}
        clear = ft.fast.call_clear(*args)
        for k in clear:
            scale = max(1.0, float(np.max(np.abs(clear[k]))))
            assert np.max(np.abs(fast[k] - clear[k])) <= 1e-12 * scale, k


def test_vprnn_fast_path_matches_the_clear_numpy_path(problem):
    """The structured compiled solve and numpy's dense LU of W agree to W's conditioning."""
    from toolkit.sim.loop import run

    p = problem.with_(duration=1.0)
    fast = run(p, "vprnn", check_feasibility=False)
    clear = run(p, "vprnn", check_feasibility=False, fast=False)
    assert np.max(np.abs(fast.series["q"] - clear.series["q"])) <= 1e-11
    assert np.max(np.abs(fast.series["qdot"] - clear.series["qdot"])) <= 1e-9
    k = np.isfinite(clear.series["kkt_residual"])
    np.testing.assert_allclose(fast.series["kkt_residual"][k], clear.series["kkt_residual"][k],
                               atol=1e-8)
    for key in ("tracking_error_max_m", "rcm_error_max_m", "manipulability_mean"):
        assert fast.summary[key] == pytest.approx(clear.summary[key], rel=1e-9, abs=1e-12)


def test_qp_buffers_write_the_clear_qp_in_place(problem):
    """ReducedQPEvaluator: one compiled call writes the clear builder's QP into the same arrays."""
    from toolkit.tickqp import ReducedQPEvaluator, TickQPBuilder

    buf = ReducedQPEvaluator(problem)
    B = TickQPBuilder(problem)
    rng = np.random.default_rng(3)
    ids = [id(a) for a in buf.qp]
    for _ in range(5):
        q = problem.robot.random_configuration(rng, 0.2)
        t = float(rng.uniform(0, 20))
        d = buf.reduced_qp(q, t)
        assert d is buf.qp and [id(a) for a in d] == ids  # persistent, not rebuilt
        clear = B.build(q, t).qp
        for a, b in zip(d, clear):
            assert np.allclose(a, b, rtol=1e-12, atol=1e-12)
        assert buf.usable() == ""
        assert np.isclose(buf.check[0], sum(float(np.sum(a)) for a in clear), rtol=1e-12)


def test_bound_input_reads_the_other_buffer_without_copy():
    from toolkit.core.exceptions import OptionError

    x = ca.SX.sym("x", 3)
    f1 = FastFunction(dense_function("bind_src", [x], {"y": 2 * x}, ["x"]), compile=False)
    f2 = FastFunction(dense_function("bind_dst", [x], {"s": ca.sum1(x)}, ["x"]), compile=False)
    f2.bind_input(0, f1.raw_out("y"))
    f1(np.array([1.0, 2.0, 3.0]))
    assert float(f2.run()["s"]) == 12.0
    f1(np.array([0.0, 0.0, 1.0]))
    assert float(f2.run()["s"]) == 2.0
    with pytest.raises(OptionError):
        f2.bind_input(0, np.zeros(4))


def test_bound_residuals_equal_numpy_residuals(problem):
    from toolkit.tickqp import ReducedQPEvaluator
    from toolkit.tickqp.reduced import BoundResiduals, residuals_np

    buf = ReducedQPEvaluator(problem)
    n, m = buf.n, buf.m_eq
    kk = BoundResiduals(buf.fast, n, m)
    rng = np.random.default_rng(4)
    for _ in range(5):
        d = buf.reduced_qp(problem.robot.random_configuration(rng, 0.2), float(rng.uniform(0, 20)))
        x, y, z = rng.normal(size=n), rng.normal(size=m), rng.normal(size=n)
        r = kk.checked(x, y, z)
        assert r is not None
        assert np.allclose(r, residuals_np(*d, x, y, z), rtol=1e-12, atol=1e-14)
        x[1] = np.nan
        assert kk.checked(x, y, z) is None  # a non-finite point is never given residuals


@pytest.mark.parametrize("name", ["vprnn", "vprnn-bounded", "nullspace"])
def test_prepare_leaves_nothing_to_build_in_the_ticks(problem, name):
    """After prepare() and reset(), no tick creates or compiles a CasADi Function."""
    from toolkit.core import cache as fastpath
    from toolkit.methods.registry import make_method

    pr = problem.with_(duration=0.03)
    m = make_method(name, pr)
    m.prepare()
    m.reset(pr.q0.copy())
    stats = dict(fastpath.STATS)
    q = pr.q0.copy()
    for k, t in enumerate(pr.times()[:20]):
        q = q + pr.dt * m.step(k, float(t), q).x
    assert fastpath.STATS == stats


@pytest.mark.parametrize("name", ["paper_sinusoid", "infeasible_limits"])
def test_vprnn_compiled_checks_equal_the_guards_own(name):
    """The fast tick's box violation and |A x - b| equal Method.step's and numpy's, per tick.

    ``infeasible_limits`` makes vprnn (which ignores the box) leave it, so the compared
    violations are not all zero; the status the guard gives follows from the same figure.
    """
    from toolkit.methods.base import LIMIT_TOL, Status, box_violation, joint_box
    from toolkit.methods.registry import make_method
    from toolkit.tickqp import ReducedQPEvaluator

    prob = load_problem(name).with_(duration=1.0)
    m = make_method("vprnn", prob)
    m.prepare()
    m.reset(np.array(prob.q0, dtype=float))
    qpb = ReducedQPEvaluator(prob)
    qpb.p[:] = m.tick.p
    q = np.array(prob.q0, dtype=float)
    seen_outside = 0
    for k, t in enumerate(prob.times()[:-1]):
        sol = m.step(k, float(t), q)
        if k > 0:
            assert sol.extras["path"] == "fast"
            v = box_violation(sol.x, *joint_box(prob, q))
            assert sol.box_violation == pytest.approx(v, rel=1e-12, abs=1e-14)
            assert (sol.status is Status.OUTSIDE_LIMITS) == (v > LIMIT_TOL)
            seen_outside += v > LIMIT_TOL
            P, c, A, b, lb, ub = qpb.reduced_qp(q, float(t))
            assert sol.extras["eq_residual"] == pytest.approx(
                float(np.max(np.abs(A @ sol.x - b))), rel=1e-9, abs=1e-13)
        q = q + prob.dt * sol.x
    if name == "infeasible_limits":
        assert seen_outside > 0


def test_vprnn_fast_tick_non_finite_state_is_a_nan_tick(problem):
    """A NaN in the network state makes the compiled check sum non-finite: a nan tick, x = 0."""
    from toolkit.methods.base import Status
    from toolkit.methods.registry import make_method

    m = make_method("vprnn", problem)
    m.prepare()
    q = np.array(problem.q0, dtype=float)
    m.reset(q)
    m.step(0, 0.0, q)
    ok = m.step(1, problem.dt, q)
    assert ok.status is Status.OK and ok.extras["path"] == "fast"
    m.delta = m.delta.copy()
    m.delta[3] = np.nan
    bad = m.step(2, 2 * problem.dt, q)
    assert bad.status is Status.NAN
    assert np.all(bad.x == 0) and bad.box_violation is None
    assert bad.kkt_residual is None


def test_a_precomputed_nan_box_violation_is_a_nan_tick(problem):
    """Method.step trusts a method's own box figure only when it is finite."""
    from toolkit.methods.base import Method, Status, TickSolution

    class Lying(Method):
        name = "lying"

        def _step(self, k, t, q):
            return TickSolution(x=np.ones(self.nq), box_violation=float("nan"))

    sol = Lying(problem).step(0, 0.0, np.array(problem.q0, dtype=float))
    assert sol.status is Status.NAN and np.all(sol.x == 0)


def test_bound_residuals_box_violation_is_the_guards(problem):
    """The buffered KKT call's box violation equals box_violation on the tick's box."""
    from toolkit.methods.base import box_violation, joint_box
    from toolkit.tickqp import ReducedQPEvaluator
    from toolkit.tickqp.reduced import BoundResiduals

    qpb = ReducedQPEvaluator(problem)
    kkt = BoundResiduals(qpb.fast, qpb.n, qpb.m_eq)
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = problem.robot.random_configuration(rng, 0.3)
        qpb.reduced_qp(q, float(rng.uniform(0, 5)))
        x = rng.normal(scale=1.5, size=qpb.n)
        assert kkt.checked(x, np.zeros(qpb.m_eq), np.zeros(qpb.n)) is not None
        assert kkt.box_violation == pytest.approx(box_violation(x, *joint_box(problem, q)),
                                                  rel=1e-12, abs=1e-14)
    x[2] = np.nan
    assert kkt.checked(x, np.zeros(qpb.m_eq), np.zeros(qpb.n)) is None
    assert kkt.box_violation is None
