"""VPRNN: closed form of the error dynamics, convergence to the tick QP optimum, the
instability of naive Euler, the CVODES reference, exact W_dot / l_dot, bounded variant."""

from __future__ import annotations

import math

import numpy as np
import pytest
import qpsolvers
from scipy.integrate import solve_ivp

from problems import base_problem, qpsolvers_residuals
from toolkit.core.exceptions import OptionError
from toolkit.methods.neural.network import Clock, delta_update, phi
from toolkit.methods.registry import available_methods, make_method
from toolkit.sim.loop import run
from toolkit.tickqp import PaperFormEvaluator, ReducedQP, TickQPBuilder, tick_qp_symbols
from toolkit.tickqp import reduced as kkt


def _collect(problem, method):
    """Run and keep (t, solution) of every tick."""
    ticks = []
    t = problem.times()
    res = run(problem, method, on_tick=lambda k, sol: ticks.append((float(t[k]), sol)))
    return res, ticks


def _qp_reference(builder, q, t):
    """The reduced tick QP's optimum: proxqp-warm when registered, else qpsolvers proxqp."""
    qp = builder.build(q, t)
    if "proxqp-warm" in available_methods():
        m = make_method("proxqp-warm", builder.problem)
        m.reset(q)
        sol = m.step(0, t, q)
        assert sol.found, sol.status
        return qp, sol.x
    s = qpsolvers.solve_problem(qp.problem(), solver="proxqp", eps_abs=1e-10, eps_rel=0.0)
    assert s.found
    return qp, s.x


# ---------------------------------------------------------------------------- closed form
@pytest.mark.parametrize("d0", [0.3, -0.7, 4.0, -6.0, 1.2])
@pytest.mark.parametrize("clock", ["run", "cap", "reset"])
def test_closed_form_matches_integration_of_27(d0, clock):
    """delta(t2) from the closed form equals a tight numerical integration of
    d delta/dt = -beta exp(tau(t)) phi(delta), through a saturation crossing."""
    beta, lo, hi = 30.0, -0.5, 1.0
    c = Clock(clock, t_cap=0.05, period=0.04)
    t1, t2 = 0.02, 0.11  # crosses the cap and a reset boundary

    def rhs(t, y):
        return -beta * math.exp(c.tau(t)) * phi(y, lo, hi)

    # integrate piecewise so that the reset discontinuity is a grid point
    edges = sorted({t1, t2, *(x for x in (0.04, 0.05, 0.08) if t1 < x < t2)})
    y = np.array([d0])
    for a, b in zip(edges[:-1], edges[1:], strict=False):
        y = solve_ivp(rhs, (a, b), y, method="LSODA", rtol=1e-11,
                      atol=1e-14).y[:, -1]
    G = beta * c.integral(t1, t2)
    got = delta_update(np.array([d0]), G, lo, hi)
    assert got[0] == pytest.approx(y[0], rel=1e-7, abs=1e-12)


def test_closed_form_saturated_then_exponential():
    """Above the bound the decrease is linear at rate hi per unit gain, then exponential."""
    d = np.array([5.0, -3.0, 0.2])
    lo, hi = -1.0, 1.0
    # G = 2: first still linear (5 - 2 = 3), second reaches lo at G = 2 exactly (-1),
    # third exponential
    out = delta_update(d, 2.0, lo, hi)
    assert out == pytest.approx([3.0, -1.0, 0.2 * math.exp(-2.0)], rel=1e-14)
    out = delta_update(d, 5.0, lo, hi)
    assert out == pytest.approx([math.exp(-1.0), -math.exp(-3.0), 0.2 * math.exp(-5.0)], rel=1e-14)


def test_clock_integral_exact():
    c = Clock("run")
    assert c.integral(1.0, 1.5) == pytest.approx(math.exp(1.5) - math.exp(1.0), rel=1e-14)
    c = Clock("cap", t_cap=1.2)
    expect = math.exp(1.2) - math.exp(1.0) + 0.3 * math.exp(1.2)
    assert c.integral(1.0, 1.5) == pytest.approx(expect)
    c = Clock("reset", period=1.0)
    expect = (math.exp(1.0) - math.exp(0.5)) + (math.exp(0.5) - 1.0)
    assert c.integral(0.5, 1.5) == pytest.approx(expect)


def test_unknown_option_rejected():
    with pytest.raises(OptionError, match="no option"):
        make_method("vprnn", base_problem(), betta=3.0)
    with pytest.raises(OptionError):
        make_method("vprnn", base_problem(), clock="sometimes")


# ---------------------------------------------------------------------------- exact scheme
@pytest.fixture(scope="module")
def vprnn_run():
    pr = base_problem().with_(duration=0.4)
    return (pr, *_collect(pr, "vprnn"))


def test_exact_scheme_delta_follows_closed_form_and_V_decreases(vprnn_run):
    pr, res, ticks = vprnn_run
    m = make_method("vprnn", pr)
    beta = m.beta
    deltas = [s.extras["delta"] for _, s in ticks]
    for k in range(1, len(ticks)):
        G = beta * Clock("run").integral(ticks[k - 1][0], ticks[k][0])
        expect = delta_update(deltas[k - 1], G, m.lo, m.hi)
        assert np.allclose(deltas[k], expect, rtol=1e-12, atol=1e-300)
    V = np.array([s.extras["V"] for _, s in ticks])
    assert V[0] > 1.0  # the start transient is real
    assert np.all(np.diff(V) <= 1e-15 * V[:-1])
    # delta really is W z - l of the states the simulator produced (independent build)
    b = TickQPBuilder(pr)
    # replay the scheme and hold delta against W z - l built independently at the run's q
    m.reset(pr.q0)
    for k in range(0, 60):
        sol = m.step(k, ticks[k][0], res.series["q"][k])
        if k in (1, 5, 20, 59):
            qp = b.build(res.series["q"][k], ticks[k][0], paper=True)
            r = qp.W @ m.z - qp.l
            assert np.allclose(r, sol.extras["delta"], rtol=1e-9, atol=1e-11)
            assert np.array_equal(sol.x, ticks[k][1].x)
    m.reset(pr.q0)
    s0 = m.step(0, 0.0, pr.q0)
    qp0 = b.build(pr.q0, 0.0, paper=True)
    assert np.allclose(s0.extras["delta"], qp0.W @ m.z - qp0.l, atol=1e-12)
    assert np.allclose(s0.extras["delta"], -qp0.l, atol=1e-12)  # z0 = 0


def test_vprnn_converges_to_tick_qp_optimum(vprnn_run):
    """With no bound active, q_dot equals the reduced QP's optimum of the same tick to 1e-6
    once the start transient (delta from |l| ~ 10 down, saturated first) has decayed."""
    pr, res, ticks = vprnn_run
    b = TickQPBuilder(pr)
    q = res.series["q"]
    checked = 0
    for k in (100, 200, 300, 399):
        t, sol = ticks[k]
        qp, xref = _qp_reference(b, q[k], t)
        margin = min(np.min(qp.ub - xref), np.min(xref - qp.lb))
        assert margin > 1e-3  # no bound active
        assert np.max(np.abs(sol.x - xref)) <= 1e-6
        checked += 1
        # the filled KKT residuals are qpsolvers' at that point
        pr_, du_, gap_ = qpsolvers_residuals(qp.qp, sol.x, sol.y, sol.z_box)
        assert sol.primal_residual == pytest.approx(pr_, abs=1e-12)
        assert sol.dual_residual == pytest.approx(du_, abs=1e-9)
        assert sol.kkt_residual < 1e-8
    assert checked == 4
    # and during the transient it is *not* there yet (the test can fail)
    t, sol = ticks[2]
    _, xref = _qp_reference(b, q[2], t)
    assert np.max(np.abs(sol.x - xref)) > 1e-6


def test_implied_residuals_numpy_equal_sx_and_qpsolvers():
    """kkt.implied_residuals (numpy) equals its SX definition and qpsolvers' residuals."""
    import casadi as ca

    pr = base_problem()
    tick = PaperFormEvaluator(pr)
    rng = np.random.default_rng(3)
    d = ReducedQP.from_outputs({k: np.array(v) for k, v in tick(pr.q0, 0.3).items()})
    n, m = 7, d.A.shape[0]
    syms = [ca.SX.sym(k, *np.shape(v)) if np.ndim(v) == 2 else ca.SX.sym(k, np.size(v))
            for k, v in zip(d._fields, d)]
    xs, ys = ca.SX.sym("x", n), ca.SX.sym("y", m)
    f = ca.Function("f", [*syms, xs, ys], list(kkt.implied_residuals_sx(*syms, xs, ys)))
    for i in range(6):
        x = rng.normal(0, 0.5, 7)
        if i % 2:  # put some joints on their bounds
            x[:3] = d.ub[:3]
            x[3:5] = d.lb[3:5]
        y = rng.normal(0, 1, m)
        p, du, g, z = d.implied_residuals(x, y)
        ref_sx = [np.array(v).ravel() for v in f(*d, x, y)]
        assert np.allclose([p, du, g], np.concatenate(ref_sx[:3]), rtol=1e-12, atol=1e-14)
        assert np.allclose(z, ref_sx[3], rtol=1e-12, atol=1e-14)
        assert (p, du, g) == pytest.approx(qpsolvers_residuals(d, x, y, z), rel=1e-12, abs=1e-14)


def test_paper_form_min_norm_and_meta():
    pr = base_problem("paper").with_(duration=0.15)
    res, ticks = _collect(pr, "vprnn")
    meta = res.meta["method"]
    assert "least squares" in meta["singular_W"]
    b = TickQPBuilder(pr)
    k = 140
    qp = b.build(res.series["q"][k], ticks[k][0], paper=True)
    z, rep = qp.solve_paper_equations()
    assert rep["method"] == "lstsq-min-norm"
    assert np.max(np.abs(ticks[k][1].x - z[:7])) < 1e-6
    # tangent and paper agree on the geometry: small RCM distance in both
    assert res.summary["rcm_error_max_m"] < 2e-5
    resT = make_method("vprnn", pr, singular="tikhonov").meta()
    assert "Tikhonov" in resT["singular_W"]


# ---------------------------------------------------------------------------- Euler
def test_euler_leaves_stability_region_after_ln2_over_beta_dt():
    """g = beta e^t dt > 2 after t* = ln(2/(beta dt)) = 0.693 s: before, the Euler network
    tracks its equilibrium (|delta| tiny); after, |delta| grows by orders of magnitude while
    the exact scheme stays converged."""
    pr = base_problem().with_(duration=0.95)
    m = make_method("vprnn-euler", pr)
    t_star = math.log(2.0 / (m.beta * pr.dt))
    assert t_star == pytest.approx(0.6931, abs=1e-3)
    res, ticks = _collect(pr, m)
    t = np.array([tk for tk, _ in ticks])
    dn = np.array([s.extras["delta_norm"] for _, s in ticks])
    g = np.array([s.extras["stability_factor"] for _, s in ticks])
    assert np.all((g > 2) == (t > t_star))
    before = dn[(t > 0.3) & (t < t_star - 0.02)]
    after = dn[t > 0.88]
    # before t*: Euler's truncation floor (~1e-5), bounded and not growing
    assert np.max(before) < 1e-4
    assert np.max(after) > 1e3 * np.max(before) and np.max(after) > 1.0
    # monotone growth of the envelope after t*: later windows are worse
    w1 = np.max(dn[(t > 0.75) & (t < 0.80)])
    w2 = np.max(dn[t > 0.90])
    assert w2 > w1
    # visible in statuses and in q_dot
    st = res.series["status"]
    assert np.all(st[t > 0.88] != "ok")
    qd = np.max(np.abs(res.series["qdot"]), axis=1)
    assert np.max(qd[t > 0.88]) > 5 * np.max(qd[(t > 0.3) & (t < 0.65)])
    ex = run(pr, "vprnn")
    assert np.max(ex.series["tracking_error"][-100:]) < 2e-5
    assert res.summary["tracking_error_max_m"] > 10 * ex.summary["tracking_error_max_m"] or \
        np.max(np.abs(res.series["qdot"])) > 10 * np.max(np.abs(ex.series["qdot"]))


# ---------------------------------------------------------------------------- ODE reference
def test_ode_reference_consistent_with_simulator_and_exact_scheme():
    pr = base_problem().with_(duration=0.25)
    res, ticks = _collect(pr, "vprnn-ode")
    q = res.series["q"]
    for k in (0, 50, 120, 249):
        # the simulator's Euler update reproduces the integrator's q
        assert np.max(np.abs(q[k + 1] - ticks[k][1].extras["q_end"])) < 1e-12
    dn = np.array([s.extras["delta_norm"] for _, s in ticks])
    assert dn[0] > 1.0 and dn[-1] < 1e-6
    # after the transient the network state z(t_k) is the tick QP's optimum at the state
    b = TickQPBuilder(pr)
    for k in (150, 249):
        _, xref = _qp_reference(b, q[k], ticks[k][0])
        assert np.max(np.abs(ticks[k][1].extras["qdot_start"] - xref)) < 1e-6
    # while the start transient differs from the exact scheme's sampled one (the ODE moves q
    # during the first ticks, the exact scheme holds q_dot over each tick): q differ by
    # ~1e-4 rad in the uncorrected null space, but both track
    ex = run(pr, "vprnn")
    assert np.max(np.abs(res.series["q"][-1] - ex.series["q"][-1])) < 1e-3
    assert res.summary["tracking_error_max_after_1s_m"] is None
    err = res.series["tracking_error"]
    assert err[-1] < 1.5e-5 and err[-1] < err[100]  # decays at the feedback rate k1 = 5


# ---------------------------------------------------------------------------- W_dot, l_dot
def test_W_dot_l_dot_against_central_differences():
    pr = base_problem()
    sym = tick_qp_symbols(pr)
    tick = PaperFormEvaluator(pr, derivatives=True)
    res = run(pr.with_(duration=0.05), "vprnn")
    rng = np.random.default_rng(0)
    for k in (10, 30, 49):
        q, t = res.series["q"][k], float(res.series["t"][k])
        qd = rng.normal(0.0, 0.3, 7)
        d = {key: np.array(v) for key, v in tick(q, t, qd).items()}
        h = 1e-6
        dp = {key: np.array(v) for key, v in tick(q + h * qd, t + h).items()}
        dm = {key: np.array(v) for key, v in tick(q - h * qd, t - h).items()}
        Wfd = (dp["W"] - dm["W"]) / (2 * h)
        lfd = (dp["l"] - dm["l"]) / (2 * h)
        assert np.max(np.abs(d["W_dot"] - Wfd)) < 1e-6 * max(1.0, np.max(np.abs(Wfd)))
        assert np.max(np.abs(d["l_dot"] - lfd)) < 1e-6 * max(1.0, np.max(np.abs(lfd)))
    assert sym.N == 30


# ---------------------------------------------------------------------------- bounded
def test_bounded_variant_keeps_qdot_in_box_and_tasks():
    """With one velocity limit tightened so that the plain VPRNN violates it (but the tick
    QPs stay feasible: proxqp-warm all optimal), vprnn-bounded stays inside Omega and still
    meets the equality tasks; where no bound is active it equals vprnn exactly. With a limit
    so tight that the tasks are infeasible it stays inside Omega and says so (inaccurate)."""
    pr = base_problem().with_(duration=0.3)
    plain = run(pr, "vprnn")
    vmax = np.max(np.abs(plain.series["qdot"][50:]), axis=0)
    j = int(np.argmax(vmax))
    qd_max = pr.qd_max.copy()
    qd_max[j] = 0.95 * vmax[j]
    tight = pr.with_(qd_max=qd_max)
    p2 = run(tight, "vprnn")
    assert p2.summary["velocity_limit_violation_max_rad_s"] > 1e-3
    if "proxqp-warm" in available_methods():  # the tightened problem is feasible
        ref = run(tight, "proxqp-warm")
        assert set(ref.summary["status_counts"]) == {"optimal"}
    res, ticks = _collect(tight, "vprnn-bounded")
    assert res.summary["velocity_limit_violation_max_rad_s"] <= 1e-12
    assert set(res.summary["status_counts"]) == {"ok"}
    b = TickQPBuilder(tight)
    clamped = [k for k, (_, s) in enumerate(ticks) if s.extras["n_clamped"] > 0 and k > 50]
    assert len(clamped) > 10
    for k in clamped[:: max(1, len(clamped) // 5)]:
        qp = b.build(res.series["q"][k], ticks[k][0])
        x = ticks[k][1].x
        assert np.all(x <= qp.ub + 1e-12) and np.all(x >= qp.lb - 1e-12)
        assert np.max(np.abs(qp.A @ x - qp.b)) < 1e-8
        if "proxqp-warm" in available_methods():  # one clamp: SNS finds the QP optimum
            _, xref = _qp_reference(b, res.series["q"][k], ticks[k][0])
            assert np.max(np.abs(x - xref)) < 1e-6
    assert res.summary["tracking_error_max_after_1s_m"] is None
    # tracking as good as the plain network's (the start transient decays at k1 = 5)
    plain_err = np.max(p2.series["tracking_error"][100:])
    assert np.max(res.series["tracking_error"][100:]) < 1.5 * plain_err
    free = run(pr, "vprnn-bounded")
    assert np.array_equal(free.series["qdot"], plain.series["qdot"])
    qd_max[j] = 0.8 * vmax[j]
    inf = run(pr.with_(qd_max=qd_max), "vprnn-bounded")
    assert inf.summary["velocity_limit_violation_max_rad_s"] <= 1e-12
    assert inf.summary["status_counts"].get("inaccurate", 0) > 0


def test_ode_reference_refuses_the_paper_form():
    with pytest.raises(OptionError, match="tangent"):
        make_method("vprnn-ode", base_problem("paper"))
