"""Exact singularities: damped networks, a null-space law that leaves, no NaN mu.

From near_singular's start with the arm and tool straight (q4 = q6 = 0: sigma_min(J_T) ~ 1e-16,
mu ~ 1e-8, which is the rounding floor of det(J J^T)) every network method and ``nullspace``
returns finite commands inside the box, mu and log mu stay finite and mu leaves the
singularity within a stated time; away from singularities the damping is exactly inactive.

Numbers measured on this start over 0.3 s (the bounds below carry a margin of 1.5-3x):
vprnn / znn / vprnn-bounded / vprnn-euler mu > 1e-3 after 0.147 s, |q_dot| <= 1.2 rad/s,
tracking <= 0.55 mm (the 2 cm retraction starts at rest), RCM <= 2.5 um; gnn mu = 2.9e-4 at
0.3 s (1e-3 after 0.45 s); nullspace mu > 1e-3 after 0.019 s, tracking 0.85 mm, RCM 0.62 mm;
rnn-jin(-rcm) mu > 1e-3 after 5 ms with 7-8 mm tracking transients (rnn-jin has no RCM task:
1.5 cm RCM error).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from toolkit.methods.base import LIMIT_TOL, joint_box
from toolkit.methods.neural.network import (
    DAMPING_EPS,
    FastVPRNNTick,
    damp_w,
    damping_rho2,
    singular_value_sq,
)
from toolkit.methods.nullspace import damped_pinv, scale_into_box
from toolkit.methods.registry import make_method
from toolkit.model.kinematics import MU_EPS, Kinematics
from toolkit.problem import load_problem
from toolkit.sim.loop import run

SINGULAR_Q0 = [0.3, 1.3, 0.2, 0.0, -0.2, 0.0, 0.1]

#: method, options, time [s] by which mu > 1e-3 (None: mu_min at 0.3 s instead), mu_min at
#: 0.3 s, tracking bound [m], RCM bound [m], |q_dot| bound [rad/s]
CASES = [
    ("vprnn", {}, 0.25, 5e-3, 1.5e-3, 1e-5, 3.0),
    ("vprnn", {"fast": False}, 0.25, 5e-3, 1.5e-3, 1e-5, 3.0),
    ("znn", {}, 0.25, 5e-3, 1.5e-3, 1e-5, 3.0),
    ("vprnn-bounded", {}, 0.25, 5e-3, 1.5e-3, 1e-5, 3.0),
    ("vprnn-euler", {}, 0.25, 5e-3, 1.5e-3, 1e-5, 3.0),
    ("gnn", {}, None, 1e-4, 1.5e-3, 1e-5, 1.0),
    ("nullspace", {}, 0.05, 5e-3, 2e-3, 2e-3, 1.0),
    ("rnn-jin", {}, 0.02, 2e-2, 2e-2, 3e-2, 5.0),
    ("rnn-jin-rcm", {}, 0.02, 2e-2, 2e-2, 2e-2, 5.0),
]


def _singular_problem(duration: float = 0.3):
    return load_problem("near_singular", {"problem.duration": duration, "start.q0": SINGULAR_Q0})


@pytest.mark.parametrize("method,opts,t_leave,mu_min,track,rcm,qd", CASES,
                         ids=[c[0] + ("-clear" if c[1] else "") for c in CASES])
def test_exact_singular_start_is_left_with_finite_commands(method, opts, t_leave, mu_min, track,
                                                            rcm, qd):
    pr = _singular_problem()
    res = run(pr, method, check_feasibility=False, **opts)
    ser = res.series
    mu, t = ser["manipulability"], ser["t"]
    assert mu[0] < 1e-7  # it starts singular
    assert np.all(np.isfinite(mu)) and np.all(mu >= 0)
    kin = Kinematics(pr.robot)
    logmu = ca.Function("logmu", [kin.q], [kin.logmu])
    assert all(np.isfinite(float(logmu(q))) for q in ser["q"][::10])
    assert np.all(np.isfinite(ser["qdot"])) and np.max(np.abs(ser["qdot"])) <= qd
    counts = res.summary["status_counts"]
    assert counts.get("nan", 0) == 0 and counts.get("outside_limits", 0) == 0, counts
    for k, s in enumerate(ser["status"]):  # never ok and outside the box
        lb, ub = joint_box(pr, ser["q"][k])
        assert not (s == "ok" and (np.any(ser["qdot"][k] > ub + LIMIT_TOL)
                                   or np.any(ser["qdot"][k] < lb - LIMIT_TOL)))
    if t_leave is not None:
        assert np.any(mu > 1e-3) and t[int(np.argmax(mu > 1e-3))] <= t_leave
    assert mu[-1] > mu_min
    assert np.max(ser["tracking_error"]) <= track
    assert np.max(ser["rcm_error"]) <= rcm


def test_vprnn_tracks_again_after_leaving_the_singularity():
    res = run(_singular_problem(1.0), "vprnn", check_feasibility=False)
    # measured: 1.6e-5 m tracking and mu = 0.072 at 1 s
    assert res.series["tracking_error"][-1] < 1e-4
    assert res.series["manipulability"][-1] > 0.03
    assert res.summary["status_counts"] == {"ok": 1000}


def test_fast_and_clear_paths_agree_on_the_damped_law():
    pr = _singular_problem()
    q = np.array(SINGULAR_Q0)
    q[3] = 1e-4  # damped: sigma_min(J_T) ~ 2e-5 m
    m = make_method("vprnn", pr, fast=False)
    d = m.tick(q, 0.1)
    W, rho2 = m._damped(d["W"])
    assert rho2 > 0.9 * m.damping_max**2
    delta = 1e-3 * np.arange(m.N) / m.N
    z = np.linalg.solve(W, d["l"] + delta)
    fast = FastVPRNNTick(pr)
    o = fast(q, 0.1, delta, 0.0, -1.0, 1.0)
    zf = o["z"]
    np.testing.assert_allclose(zf[:7], z[:7], rtol=1e-7, atol=1e-9)
    lam = slice(m.sl["lambda1"].start, m.sl["lambda2"].stop)
    np.testing.assert_allclose(zf[lam], z[lam], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(zf[m.sl["psi"]], z[m.sl["psi"]], rtol=1e-7)


def test_damping_is_inactive_away_from_singularities():
    pr = load_problem("paper_sinusoid")
    rng = np.random.default_rng(0)
    undamped = FastVPRNNTick(pr, damping_max=0.0)
    damped = FastVPRNNTick(pr)
    m = make_method("vprnn", pr, fast=False)
    for _ in range(5):
        q = pr.q0 + rng.uniform(-0.2, 0.2, 7)
        d = rng.normal(0.0, 0.1, undamped.N)
        a = {k: v.copy() for k, v in undamped(q, 0.3, d, 0.7, -1.0, 1.0).items()}
        b = damped(q, 0.3, d, 0.7, -1.0, 1.0)
        for k in a:  # bit for bit the paper's law
            np.testing.assert_array_equal(a[k], b[k])
        W = m.tick(q, 0.3)["W"]
        Wd, rho2 = m._damped(W)
        assert rho2 == 0.0 and Wd is W


def _nullspace_undamped_law(m, q, t):
    """The null-space law before the singular-state changes: k0 mu grad log mu, exact projectors."""
    d = m.tick(q, t)
    J1, J2, v1, v2 = d["J"], d["J_rcm"], d["v_d"], d["v_rcm"]
    eps, rmax = m.opts["damping_eps"], m.opts["damping_max"]
    J1d = damped_pinv(J1, eps, rmax)[0]
    N1 = np.eye(7) - np.linalg.pinv(J1) @ J1
    J2N1 = J2 @ N1
    J2d = damped_pinv(J2N1, eps, rmax)[0]
    N12 = N1 - np.linalg.pinv(J2N1) @ J2N1
    x1 = J1d @ v1
    x = x1 + N1 @ (J2d @ (v2 - J2 @ x1)) + N12 @ (m.opts["k0"] * float(d["mu"]) * d["grad_logmu"])
    return scale_into_box(x, d["lb"], d["ub"])[0]


@pytest.mark.parametrize("name", ["paper_sinusoid", "near_singular"])
def test_nullspace_law_is_unchanged_away_from_singularities(name):
    """mu >= MU_EPS and sigma_min >= projector_eps: bit for bit the previous law (near_singular's
    sigma_min = 0.0136 m is inside nullspace's task damping but above projector_eps)."""
    pr = load_problem(name)
    m = make_method("nullspace", pr)
    rng = np.random.default_rng(2)
    for _ in range(5):
        q = pr.q0 + rng.uniform(-0.003, 0.003, 7)
        sol = m.step(0, 0.4, q)
        assert float(m.tick(q, 0.4)["mu"]) > 1e3 * MU_EPS
        assert sol.extras["s_min_1"] > m.opts["projector_eps"]
        np.testing.assert_array_equal(sol.x, _nullspace_undamped_law(m, q, 0.4))


def test_singular_value_estimate_brackets_the_smallest_eigenvalue():
    rng = np.random.default_rng(1)
    for _ in range(200):
        J = rng.normal(size=(3, 7)) * rng.uniform(1e-4, 1.0, (3, 1))
        M = J @ J.T
        lam = np.linalg.eigvalsh(M)[0]
        s2 = singular_value_sq(M)
        assert lam / 3 * (1 - 1e-9) <= s2 <= lam * (1 + 1e-9)
    M = np.diag([2.0, 1.0, 0.0])
    assert damping_rho2(M, DAMPING_EPS, 0.05) == pytest.approx(0.05**2)
    assert damping_rho2(np.diag([2.0, 1.0, (2 * DAMPING_EPS) ** 2]), DAMPING_EPS, 0.05) == 0.0
    W = np.eye(4)
    assert damp_w(W, 0.0, {}, 1.0) is W
    # the SX form equals the numpy form
    Ms = ca.SX.sym("M", 3, 3)
    f = ca.Function("r", [Ms], [damping_rho2(Ms, 0.02, 0.05)])
    for _ in range(20):
        J = rng.normal(size=(3, 7)) * np.array([[1.0], [1.0], [rng.uniform(0, 0.03)]])
        M = J @ J.T
        assert float(f(M)) == pytest.approx(damping_rho2(M, 0.02, 0.05), rel=1e-9, abs=1e-15)


@pytest.mark.slow
def test_vprnn_ode_integrates_from_the_exact_singularity():
    """CVODES on the damped (29) (damping_max 0.05 for this method): 300 ticks in ~5 s.

    Measured: all ok, mu 1e-8 -> 5.2e-5 in 0.3 s, |q_dot| <= 9.5e-4 rad/s, tracking 0.70 mm
    (the retraction not yet followed: the larger damping escapes more slowly)."""
    res = run(_singular_problem(), "vprnn-ode", check_feasibility=False)
    mu = res.series["manipulability"]
    assert res.summary["status_counts"] == {"ok": 300}
    assert np.all(np.isfinite(mu)) and mu[-1] > 1e-5
    assert np.all(np.isfinite(res.series["qdot"])) and np.max(np.abs(res.series["qdot"])) < 0.01
    assert np.max(res.series["tracking_error"]) < 1.5e-3
