"""The tick QP: paper form vs reduced form, Hessian convexity report, fast path, save/load."""

from __future__ import annotations

import numpy as np
import pytest
import qpsolvers

from problems import base_problem, problem_at, random_configurations, trajectory_states
from toolkit.methods.registry import Status, make_method
from toolkit.tickqp import TickQPAtState, TickQPBuilder


def _reduced_optimum(pr, t, q):
    s = make_method("qp-quadprog", pr).step(0, t, q)
    assert s.status == Status.OPTIMAL
    return s


def test_paper_form_equals_reduced_form_without_active_bounds():
    """Tangent RCM form: W (31 x 31) is regular and z[:7] of W z = l is the reduced optimum."""
    pr, states = trajectory_states(60)
    B = TickQPBuilder(pr)
    n_checked = 0
    for t, q in states[::6]:
        qp = B.build(q, t, paper=True)
        s = _reduced_optimum(pr, t, q)
        margin = np.minimum(qp.ub - s.x, s.x - qp.lb)
        assert margin.min() > 1e-3  # no bound active
        z, rep = qp.solve_paper_equations()
        assert rep["method"] == "solve" and rep["rank"] == qp.W.shape[0] == 30
        assert np.max(np.abs(z[:7] - s.x)) <= 1e-8
        # the multipliers of the equalities are the reduced QP's duals (sign convention:
        # W carries -A^T lambda, qpsolvers' stationarity carries +A^T y)
        assert np.allclose(z[16:21], -s.y, atol=1e-6 * max(1.0, np.abs(s.y).max()))
        n_checked += 1
    assert n_checked == 10


def test_paper_rcm_form_equations_min_norm_on_the_shaft():
    """Paper RCM form at E_rcm = 0: W is singular, min-norm z still gives the reduced q_dot."""
    rng = np.random.default_rng(2)
    pr0 = base_problem("paper")
    q = rng.uniform(0.5 * pr0.q_min, 0.5 * pr0.q_max)
    t = 2.0
    pp = problem_at(q, t, "paper")
    pt = problem_at(q, t, "tangent")
    qp = TickQPBuilder(pp).build(q, t, paper=True)
    z, rep = qp.solve_paper_equations()
    assert rep["method"] == "lstsq-min-norm" and rep["rank"] < qp.W.shape[0]
    assert rep["residual"] < 1e-9
    s = _reduced_optimum(pt, t, q)
    assert np.max(np.abs(z[:7] - s.x)) <= 1e-8


def test_paper_hessian_convexity_report():
    pr, states = trajectory_states(60)
    t, q = states[0]
    qp = TickQPBuilder(pr).build(q, t, paper=True)
    lam = qp.paper_hessian_min_eig()
    H = qp.W[:16, :16]  # the (q_dot, psi) block of W is the paper Hessian
    assert lam == pytest.approx(np.linalg.eigvalsh(0.5 * (H + H.T))[0], rel=1e-12)
    assert lam > 0 and qp.is_paper_hessian_convex()
    # the bilinear h0 term makes it indefinite for a large manipulability weight
    w = pr.qp_params.replace(h0=100.0)
    qpw = TickQPBuilder(pr, weights=w).build(q, t, paper=True)
    assert qpw.paper_hessian_min_eig() < 0 and not qpw.is_paper_hessian_convex()
    with pytest.raises(ValueError, match="paper form not built"):
        TickQPBuilder(pr).build(q, t).paper_hessian_min_eig()


def test_reduced_fast_path_equals_build():
    for form in ("tangent", "paper"):
        for pr, states in random_configurations(2, 2, seed=4, rcm_form=form,
                                                  feasible_only=False):
            B = TickQPBuilder(pr)
            for t, q in states:
                d = B.reduced(q, t)
                qp = B.build(q, t)
                for k in ("P", "c", "A", "b", "lb", "ub"):
                    assert np.allclose(getattr(d, k), getattr(qp, k), rtol=1e-12, atol=1e-14), k
                assert d.A.shape == (3 + (2 if form == "tangent" else 3), 7)


def test_save_load_round_trip(tmp_path):
    pr, states = trajectory_states(60)
    t, q = states[7]
    qp = TickQPBuilder(pr).build(q, t, paper=True)
    path = tmp_path / "tick.npz"
    qp.save(path)
    back = TickQPAtState.load(path)
    for k in ("P", "c", "A", "b", "lb", "ub", "q", "W", "l"):
        assert np.array_equal(getattr(back, k), getattr(qp, k)), k
    assert back.t == qp.t and back.rcm_form == qp.rcm_form
    assert np.array_equal(back.info["H_paper"], qp.info["H_paper"])
    assert back.paper_hessian_min_eig() == qp.paper_hessian_min_eig()
    # qpsolvers reads the same file, G and h absent as in its own files
    prob = qpsolvers.Problem.load(str(path))
    assert prob.G is None and prob.h is None
    assert np.array_equal(prob.P, qp.P) and np.array_equal(prob.q, qp.c)
    assert np.array_equal(prob.lb, qp.lb) and np.array_equal(prob.ub, qp.ub)
    sol = qpsolvers.solve_problem(prob, solver="quadprog")
    assert sol.found and sol.primal_residual() < 1e-12 and sol.dual_residual() < 1e-10
    ref = _reduced_optimum(pr, t, q)
    assert np.max(np.abs(sol.x - ref.x)) <= 1e-9


def test_t3_mu_rcm_changes_only_the_manipulability_term_of_c():
    """With t3 = "mu_rcm" the reduced QP differs from t3 = "mu" only in c, by -h0 (g_rcm - g_mu).

    g_rcm and g_mu from the kinematics directly (the gradients of log mu_rcm and log mu at
    the problem's trocar); P, A, b and the box are the same arrays bit for bit.
    """
    from toolkit.model.kinematics import Kinematics

    pr, states = trajectory_states(30)
    pm = pr.with_(qp_params=pr.qp_params.replace(t3="mu_rcm"))
    kin = Kinematics(pr.robot)
    g = kin.function("t3_grads", {"mu": kin.grad_logmu, "mu_rcm": kin.grad_logmu_rcm})
    Bm, Br = TickQPBuilder(pr), TickQPBuilder(pm)
    h0 = pr.qp_params.h0
    for t, q in states[::10]:
        a, b = Bm.reduced(q, t), Br.reduced(q, t)
        for k in ("P", "A", "b", "lb", "ub"):
            assert np.array_equal(getattr(a, k), getattr(b, k)), k
        d = g(q=q, r_rcm=pr.r_rcm)
        expect = -h0 * (np.ravel(d["mu_rcm"]) - np.ravel(d["mu"]))
        assert np.max(np.abs((b.c - a.c) - expect)) <= 1e-12 * max(1.0, np.abs(expect).max())
        assert np.max(np.abs(b.c - a.c)) > 1e-3  # the two objectives do differ here


def test_paper_form_refuses_t3_mu_rcm():
    """The paper form's T3 rows are mu's <> construction: t3 = "mu_rcm" is refused, in one line."""
    from toolkit.core.exceptions import OptionError

    pr = base_problem()
    pm = pr.with_(qp_params=pr.qp_params.replace(t3="mu_rcm"))
    with pytest.raises(OptionError, match="t3 = 'mu_rcm' is not available on the paper form"):
        TickQPBuilder(pm).build(pm.q0, 0.0, paper=True)
    for method in ("vprnn", "znn"):
        with pytest.raises(OptionError) as e:
            make_method(method, pm)
        assert "\n" not in str(e.value)
    assert TickQPBuilder(pm).build(pm.q0, 0.0).info["mu_rcm"] > 0  # the reduced form is built
