"""ZNN, GNN and the projection RNN of Jin et al.: their laws, exact integration, convergence."""

from __future__ import annotations

import math

import numpy as np
import pytest
import qpsolvers
from scipy.integrate import solve_ivp

from problems import base_problem
from toolkit.core.exceptions import OptionError
from toolkit.methods.neural.network import delta_update
from toolkit.methods.registry import make_method
from toolkit.model.trajectories import Trajectory
from toolkit.sim.loop import run
from toolkit.tickqp import TickQPBuilder


def _collect(problem, method, **options):
    ticks = []
    res = run(problem, method, on_tick=lambda k, s: ticks.append(s), **options)
    return res, ticks


def _hold(problem):
    """The problem with a fixed target (the tick data then depend on q only)."""
    tr = problem.trajectory
    return problem.with_(trajectory=Trajectory("hold", tr.center, {}))


# ---------------------------------------------------------------------------- ZNN
def test_znn_constant_gain_closed_form_vs_vprnn():
    pr = base_problem().with_(duration=0.12)
    _, zt = _collect(pr, "znn")
    _, vt = _collect(pr, "vprnn")
    m = make_method("znn", pr)
    for k in range(1, len(zt)):
        expect = delta_update(zt[k - 1].extras["delta"], m.beta * pr.dt, m.lo, m.hi)
        assert np.allclose(zt[k].extras["delta"], expect, rtol=1e-12, atol=1e-300)
    # linear region: ZNN's V shrinks by exactly exp(-2 beta dt) per tick, VPRNN's by
    # exp(-2 beta (e^{t_k} - e^{t_{k-1}})), i.e. faster
    k = 100
    rz = zt[k].extras["V"] / zt[k - 1].extras["V"]
    assert rz == pytest.approx(math.exp(-2 * m.beta * pr.dt), rel=1e-9)
    tk, tk1 = k * pr.dt, (k - 1) * pr.dt
    rv = vt[k].extras["V"] / vt[k - 1].extras["V"]
    assert rv == pytest.approx(math.exp(-2 * m.beta * (math.exp(tk) - math.exp(tk1))), rel=1e-9)
    assert rv < rz


# ---------------------------------------------------------------------------- GNN
def test_gnn_tick_is_exact_solution_of_frozen_gradient_flow():
    pr = base_problem()
    m = make_method("gnn", pr, gamma=50.0)
    m.reset(pr.q0)
    rng = np.random.default_rng(1)
    m.step(0, 0.0, pr.q0)
    z0 = rng.normal(0, 0.1, m.N)
    m.z = z0.copy()
    h = 0.004
    sol = m.step(1, h, pr.q0)
    qp = TickQPBuilder(pr).build(pr.q0, h, paper=True)
    W, l = qp.W, qp.l  # noqa: E741 - the paper's l
    ref = solve_ivp(lambda t, z: -50.0 * W.T @ (W @ z - l), (0, h), z0, method="Radau",
                    rtol=1e-12, atol=1e-14).y[:, -1]
    assert np.max(np.abs(m.z - ref)) < 1e-9
    assert np.max(np.abs(sol.x - ref[:7])) < 1e-9


def test_gnn_lags_a_moving_solution_znn_does_not():
    """With Table I's beta as gamma (slowest rate gamma sigma_min(W)^2 ~ 1e-5 1/s) the GNN
    cannot follow; with the default gain scaled to sigma_min(W) it follows within a tick."""
    pr = base_problem().with_(duration=0.3)
    _, gt = _collect(pr, "gnn", gamma=1e3)
    _, at = _collect(pr, "gnn")
    _, zt = _collect(pr, "znn")
    assert gt[-1].extras["delta_norm"] > 1e-3
    assert at[-1].extras["delta_norm"] < 1e-2 * gt[-1].extras["delta_norm"]
    assert zt[-1].extras["delta_norm"] < 1e-10


# ---------------------------------------------------------------------------- RNN (Jin)
def _rnn_reference(pr, q, t, with_rcm):
    rp = pr.rnn_params
    w = rp.replace(h3=rp.h2, k2=rp.k1) if with_rcm else rp.replace(h3=0.0, k2=0.0)
    qp = TickQPBuilder(pr, weights=w).build(q, t)
    n = qp.A.shape[0] if with_rcm else 3
    prob = qpsolvers.Problem(qp.P, qp.c, None, None, qp.A[:n], qp.b[:n], qp.lb, qp.ub)
    s = qpsolvers.solve_problem(prob, solver="proxqp", eps_abs=1e-11, eps_rel=0.0)
    assert s.found
    return qp, s.x


@pytest.mark.parametrize("name,with_rcm", [("rnn-jin", False), ("rnn-jin-rcm", True)])
@pytest.mark.parametrize("tight", [False, True])
def test_projection_rnn_converges_to_its_qp_optimum(name, with_rcm, tight):
    """On a frozen tick the network's equilibrium is the box-constrained QP optimum (also
    with an active velocity bound: the projection works)."""
    pr = _hold(base_problem())
    q = pr.q0 + np.array([0.01, -0.02, 0.0, 0.015, 0.0, -0.01, 0.0])  # off target: v_d != 0
    if tight:
        _, x0 = _rnn_reference(pr, q, 0.0, with_rcm)
        qd = pr.qd_max.copy()
        j = int(np.argmax(np.abs(x0)))
        qd[j] = 0.5 * abs(x0[j])
        pr = pr.with_(qd_max=qd)
    qp, xref = _rnn_reference(pr, q, 0.0, with_rcm)
    active = (np.abs(xref - qp.ub) < 1e-9) | (np.abs(xref - qp.lb) < 1e-9)
    assert active.any() == tight
    m = make_method(name, pr)
    m.reset(q)
    t = 0.0
    for k in range(80):
        sol = m.step(k, t, q)
        t += 0.1  # a long tick: integrated gain 100 per call (RK4 sub-steps)
    assert np.max(np.abs(sol.x - xref)) < 1e-6
    assert sol.kkt_residual < 1e-6
    assert np.all(sol.x <= qp.ub + 1e-9) and np.all(sol.x >= qp.lb - 1e-9)


def test_rnn_jin_rcm_meta_states_h3_k2():
    pr = base_problem()
    meta = make_method("rnn-jin-rcm", pr).meta()
    assert meta["weights"]["h3"] == pr.rnn_params.h2
    assert meta["weights"]["k2"] == pr.rnn_params.k1
    assert "h3 = h2" in meta["weights_note"]
    assert meta["lambda"] == 0.5 and meta["beta"] == 1e3
    assert make_method("rnn-jin", pr).meta()["weights"]["h3"] == 0.0
    with pytest.raises(OptionError):
        make_method("rnn-jin", pr, lamda=0.3)


def test_rnn_jin_without_rcm_loses_the_trocar_with_rcm_keeps_it():
    pr = base_problem().with_(duration=0.5)
    a = run(pr, "rnn-jin").summary
    b = run(pr, "rnn-jin-rcm").summary
    assert a["rcm_error_max_m"] > 5 * b["rcm_error_max_m"]
    for s in (a, b):
        assert s["joint_limit_violation_max_rad"] == 0.0
        assert s["velocity_limit_violation_max_rad_s"] <= 1e-9
