"""Batched VPRNN: the closed-form delta update and the mapped run-tick."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from toolkit.methods.neural.batch import batched_step_function, initial_delta_function
from toolkit.methods.neural.network import delta_update
from toolkit.problem import load_problem
from toolkit.tickqp import TickQPBuilder, param_vector


@pytest.mark.parametrize("d1", [0.3, -0.3, 2.0, -2.0, 1.05, -1.05, 50.0])
@pytest.mark.parametrize("t1,t2", [(0.0, 0.001), (0.5, 0.502), (0.0, 0.01)])
def test_delta_closed_form_matches_ode_integration(d1, t1, t2):
    beta, lo, hi = 1e3, -1.0, 1.0
    E = beta * (np.exp(t2) - np.exp(t1))
    phi = lambda d: np.clip(d, lo, hi)  # noqa: E731
    sol = solve_ivp(lambda t, d: -beta * np.exp(t) * phi(d), (t1, t2), [d1],
                    rtol=1e-12, atol=1e-14, method="LSODA")
    ref = sol.y[0, -1]
    got = delta_update(np.array([d1]), E, lo, hi)[0]
    assert got == pytest.approx(ref, rel=1e-7, abs=1e-12)
    x = ca.SX.sym("x")
    f = ca.Function("f", [x], [delta_update(x, E, lo, hi)])
    assert float(f(d1)) == pytest.approx(got, rel=1e-14, abs=1e-300)


def test_lyapunov_never_increases_under_closed_form():
    rng = np.random.default_rng(0)
    d = rng.normal(scale=3.0, size=30)
    V = [0.5 * d @ d]
    t = 0.0
    for _ in range(50):
        d = delta_update(d, 1e3 * (np.exp(t + 1e-3) - np.exp(t)), -1.0, 1.0)
        t += 1e-3
        V.append(0.5 * d @ d)
    assert np.all(np.diff(V) <= 0.0)


@pytest.fixture(scope="module")
def problem():
    return load_problem("paper_sinusoid").with_(duration=0.05)


def test_batched_runs_match_a_per_tick_loop_with_dense_solves(problem):
    n, ticks = 3, 20
    step, init = batched_step_function(problem, n, bound=np.inf, compile=True)
    rng = np.random.default_rng(1)
    q_start = problem.q0 + rng.normal(scale=0.01, size=(n, 7))  # distinct runs
    state = init(q=q_start)
    q_ref = q_start.copy()
    B = TickQPBuilder(problem)
    p = param_vector(problem)
    d0 = initial_delta_function(problem)
    beta, dt = problem.qp_params.beta, problem.dt
    deltas = [np.asarray(d0(q_ref[i], 0.0, p, np.zeros(B.sym.N))).ravel() for i in range(n)]
    np.testing.assert_allclose(state["delta"], np.array(deltas), atol=1e-12)  # per-run delta_0
    for k in range(ticks):
        state = step(state)
        t = k * dt
        for i in range(n):
            qp = B.build(q_ref[i], t, paper=True)
            z = np.linalg.solve(qp.W, qp.l + deltas[i])
            q_ref[i] = q_ref[i] + dt * z[:7]
            deltas[i] = delta_update(deltas[i], beta * (np.exp(t + dt) - np.exp(t)), -np.inf, np.inf)
    np.testing.assert_allclose(state["q"], q_ref, atol=1e-9)
    np.testing.assert_allclose(state["delta"], np.array(deltas), atol=1e-9)


def test_batched_run_equals_the_vprnn_method(problem):
    from toolkit.sim.loop import run

    p = problem.with_(duration=0.05)
    step, init = batched_step_function(p, 2)
    state = init()
    qs = [state["q"][0].copy()]
    for _ in range(p.n_ticks):
        state = step(state)
        qs.append(state["q"][0].copy())
    res = run(p, "vprnn", check_feasibility=False)
    np.testing.assert_allclose(np.array(qs), res.series["q"], atol=1e-10)
    np.testing.assert_allclose(state["q"][1], state["q"][0], atol=0)  # identical runs


def test_batched_perturbed_starts_equal_vprnn_from_those_starts(problem):
    from toolkit.sim.loop import run

    p = problem.with_(duration=0.03)
    rng = np.random.default_rng(5)
    starts = p.q0 + rng.normal(scale=0.02, size=(2, 7))
    step, init = batched_step_function(p, 2)
    state = init(q=starts)
    traj = [state["q"].copy()]
    for _ in range(p.n_ticks):
        state = step(state)
        traj.append(state["q"].copy())
    traj = np.array(traj)
    for i in range(2):
        res = run(p.with_(q0=starts[i]), "vprnn", check_feasibility=False)
        np.testing.assert_allclose(traj[:, i], res.series["q"], atol=1e-10)
