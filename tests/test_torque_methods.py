"""Torque-level methods: tsid-qp and hqp held to independently built QPs and to closed-loop bounds.

The independent data: M and h from the toolkit's CasADi rigid-body algorithms
(:mod:`toolkit.model.rnea`, itself held to Pinocchio), the tip and RCM rows and their drifts
``J̇ q̇`` from CasADi AD of the toolkit's kinematics, the QP solved by quadprog through
qpsolvers: none of it shares code with the methods' Pinocchio frames and ProxSuite buffers.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import qpsolvers

from toolkit.core.params import RcmForm
from toolkit.methods.base import CommandKind, Status
from toolkit.methods.registry import available_methods, make_method
from toolkit.methods.torque.frames import FrameTasks
from toolkit.methods.torque.hqp import Hqp
from toolkit.methods.torque.tsid import TsidQP
from toolkit.model.kinematics import Kinematics
from toolkit.model.rigid_body import build_dynamics_model
from toolkit.model.rnea import RigidBodyTree
from toolkit.problem import load_problem
from toolkit.problem.dynamics import Disturbances
from toolkit.sim.dynamics.plant import RigidBodyPhysics
from toolkit.sim.loop import run

DYN = "paper_sinusoid_dynamic"


@pytest.fixture(scope="module")
def problem():
    return load_problem(DYN)


@pytest.fixture(scope="module")
def casadi_rows(problem):
    """(q, qd, t) -> M, h, tip, J, Jdot qd, e, J_rcm, J_rcm-dot qd, grad log mu (all CasADi)."""
    kin = Kinematics(problem.robot)
    dyn = TsidQP(problem).dyn
    tree = RigidBodyTree(dyn, gravity=True)
    qd = ca.SX.sym("qd", kin.nq)
    J, Jr = kin.J, kin.J_rcm[RcmForm.TANGENT]
    e = kin.e_rcm[RcmForm.TANGENT]
    f = ca.Function("rows", [kin.q, qd, kin.r_rcm],
                    [tree.crba(kin.q), tree.nonlinear_effects(kin.q, qd), kin.tip, J,
                     ca.jtimes(J @ qd, kin.q, qd), e, Jr, ca.jtimes(Jr @ qd, kin.q, qd),
                     kin.grad_logmu])

    def rows(q, v):
        out = f(q, v, problem.r_rcm)
        return [np.asarray(o).squeeze() if o.shape[1] == 1 else np.asarray(o) for o in out]
    return rows


def _state(problem, seed=0, dq=0.05, dv=0.2):
    rng = np.random.default_rng(seed)
    return problem.q0 + dq * rng.standard_normal(7), dv * rng.standard_normal(7)


def plant_bounds(m, q, v, qdd, M, hh):
    """The joint-limit bounds on q̈ of the module docstring of toolkit.methods.torque.base, with
    the tick's drift from the plant's own integration (toolkit.sim.dynamics.plant, no
    disturbances) of the torque ``M qdd + hh`` held over the tick from (q, v)."""
    p = m.problem
    d = p.dynamics
    dyn = build_dynamics_model(p.robot, tool_mass=d.tool_mass, armature=tuple(d.armature))
    phys = RigidBodyPhysics(dyn, d.plant_config(p.dt), Disturbances())
    phys.reset(q, v)
    phys.step(M @ qdd + hh)
    dt, n_sub = p.dt, phys.n_sub
    kappa = (n_sub + 1) / (2 * n_sub)  # semi-implicit Euler: q+ = q + dt v + kappa dt^2 qdd
    dv = phys.v - v - dt * qdd
    dq = phys.q - q - dt * v - kappa * dt * dt * qdd
    keep = 1 - dt / m.T
    lo_v = -p.qd_max - keep * np.maximum(0, -p.qd_max - v)
    hi_v = p.qd_max + keep * np.maximum(0, v - p.qd_max)
    lo_a = p.alpha * (p.q_min - q)
    hi_a = p.alpha * (p.q_max - q)
    # the tick-mean velocity: the alpha barrier (relaxed when v is beyond it) and the
    # position limit itself (q+ within it, or (1 - dt/T) of the excess when q is beyond it)
    lo_p = np.maximum(lo_a - keep * np.maximum(0, lo_a - v),
                      (p.q_min - keep * np.maximum(0, p.q_min - q) - q) / dt)
    hi_p = np.minimum(hi_a + keep * np.maximum(0, v - hi_a),
                      (p.q_max + keep * np.maximum(0, q - p.q_max) - q) / dt)
    w = v + dq / dt
    lb = np.maximum((lo_v - v - dv) / dt, (lo_p - w) / (kappa * dt))
    ub = np.minimum((hi_v - v - dv) / dt, (hi_p - w) / (kappa * dt))
    return lb, ub


def independent_qp(m, rows, q, v, t, equality=False, box=True, level=None, fix=(), qdd=None):
    """The method's QP rebuilt from independent data; returns (x, data dict).

    ``qdd``: the method's solution, where the bounds' drift is taken (zero if None).
    """
    M, h, tip, J, Jdq, e, Jr, Jrdq, glm = rows(q, v)
    o = m.o
    X, Xd, Xdd = m.problem.trajectory.evaluate(t)
    hh = h + m.fv * v
    b1 = Xdd + o["kd_tip"] * (Xd - J @ v) + o["kp_tip"] * (X - tip) - Jdq
    b2 = -o["kd_rcm"] * (Jr @ v) - o["kp_rcm"] * e - Jrdq
    b3 = o["kd_post"] * (m.k_mu * glm - v) + o["kp_post"] * (m.q_post - q)
    lb, ub = plant_bounds(m, q, v, np.zeros(7) if qdd is None else qdd, M, hh)
    n = 7
    if level is None:  # tsid-qp's weighted QP
        w1, w2, w3 = m.w
        P = w1 * J.T @ J + w3 * np.eye(n) + (0 if equality else w2 * Jr.T @ Jr)
        c = -(w1 * J.T @ b1 + w3 * b3 + (0 if equality else w2 * Jr.T @ b2))
        A, b = (Jr, b2) if equality else (None, None)
    else:  # one hqp level: (task rows, target), earlier levels' (rows, value) as equalities
        Ji, bi = [(J, b1), (Jr, b2), (np.eye(n), b3)][level]
        P = Ji.T @ Ji + (m.reg * np.eye(n) if level < 2 else 0)
        c = -Ji.T @ bi
        A = np.vstack([a for a, _ in fix]) if fix else None
        b = np.concatenate([v_ for _, v_ in fix]) if fix else None
    G = np.vstack([M, -M])
    hv = np.concatenate([m.tau_lim - hh, m.tau_lim + hh])
    x = qpsolvers.solve_qp(P, c, G, hv, A, b, lb if box else None, ub if box else None,
                           solver="quadprog")
    assert x is not None
    return x, {"M": M, "hh": hh, "J": J, "Jr": Jr, "b1": b1, "b2": b2, "b3": b3, "lb": lb, "ub": ub}


def test_frame_rows_match_casadi_ad(problem, casadi_rows):
    m = TsidQP(problem)
    fr = FrameTasks(m.model, problem.robot, problem.r_rcm)
    for seed in range(3):
        q, v = _state(problem, seed, 0.3, 1.0)
        fr.update(q, v)
        _, _, tip, J, Jdq, e, Jr, Jrdq, _ = casadi_rows(q, v)
        for a, b in ((fr.tip, tip), (fr.J, J), (fr.tip_drift, Jdq), (fr.e_rcm, e),
                     (fr.J_rcm, Jr), (fr.rcm_drift, Jrdq), (fr.tip_velocity, J @ v)):
            assert np.max(np.abs(a - b)) <= 1e-10 * max(1.0, np.max(np.abs(b)))


@pytest.mark.parametrize("opts", [{}, {"rcm": "equality"}, {"solver": "daqp"}])
def test_tsid_tick_is_its_qp_optimum(problem, casadi_rows, opts):
    m = TsidQP(problem, **opts)
    m.prepare()
    m.reset(problem.q0)
    eq = opts.get("rcm") == "equality"
    for seed in range(3):
        q, v = _state(problem, seed)
        t = 0.2 + 0.1 * seed
        sol = m.step(0, t, q, v)
        assert sol.status is Status.OPTIMAL, sol.extras
        assert max(sol.primal_residual, sol.dual_residual, sol.duality_gap) <= 1e-6
        qdd = sol.extras["qdd"]
        x_ref, d = independent_qp(m, casadi_rows, q, v, t, equality=eq, qdd=qdd)
        assert np.max(np.abs(qdd - x_ref)) <= 1e-6 * max(1.0, np.max(np.abs(x_ref)))
        # the command is the inverse-dynamics torque of that acceleration
        assert np.allclose(sol.x, d["M"] @ qdd + d["hh"], atol=1e-8)
        if eq:  # the RCM row as a hard equality
            assert np.max(np.abs(d["Jr"] @ qdd - d["b2"])) <= 1e-8


@pytest.mark.parametrize("rcm", ["task", "equality"])
def test_tsid_meets_compatible_tasks_as_the_posture_weight_vanishes(problem, casadi_rows, rcm):
    """Tip (3) and RCM (2) rows are compatible on 7 joints within the limits: with a vanishing
    posture weight the weighted optimum meets both accelerations (the default w_post = 1e-5
    trades a little of them, by the KKT conditions checked above)."""
    m = TsidQP(problem, rcm=rcm, w_post=1e-8)
    m.prepare()
    m.reset(problem.q0)
    for seed in range(3):
        q, v = _state(problem, seed)
        sol = m.step(0, 0.3, q, v)
        assert sol.status is Status.OPTIMAL, sol.extras
        _, d = independent_qp(m, casadi_rows, q, v, 0.3, equality=rcm == "equality")
        qdd = sol.extras["qdd"]
        for rows, b in ((d["J"], d["b1"]), (d["Jr"], d["b2"])):
            assert np.max(np.abs(rows @ qdd - b)) <= 1e-4 * max(1.0, np.max(np.abs(b)))


def test_tsid_joint_limit_bound_binds(problem, casadi_rows):
    """Near a position limit, moving towards it: the acceleration bound is active and held."""
    m = TsidQP(problem)
    m.prepare()
    m.reset(problem.q0)
    q = problem.q0.copy()
    q[3] = problem.q_max[3] - 0.01
    v = np.zeros(7)
    v[3] = 0.3  # alpha (q_max - q) = 0.1 rad/s: the velocity must drop below it
    sol = m.step(0, 0.1, q, v)
    assert sol.status is Status.OPTIMAL, sol.extras
    qdd = sol.extras["qdd"]
    assert sol.z_box[3] > 0
    x_ref, d = independent_qp(m, casadi_rows, q, v, 0.1, qdd=qdd)
    assert np.max(np.abs(qdd - x_ref)) <= 1e-6 * np.max(np.abs(x_ref))
    assert abs(qdd[3] - d["ub"][3]) <= 1e-6 * abs(d["ub"][3])  # on the bound
    # the plant, driven by the command for one tick: v[3] = 0.3 is above the barrier
    # alpha (q_max - q) = 0.1, so the tick-mean velocity keeps (1 - dt / T) of that excess
    dyn = build_dynamics_model(problem.robot, tool_mass=problem.dynamics.tool_mass,
                               armature=tuple(problem.dynamics.armature))
    phys = RigidBodyPhysics(dyn, problem.dynamics.plant_config(problem.dt), Disturbances())
    phys.reset(q, v)
    phys.step(sol.x)
    bound = problem.alpha * (problem.q_max[3] - q[3])
    mean_v = (phys.q[3] - q[3]) / problem.dt
    allowed = bound + (1 - problem.dt / m.T) * (v[3] - bound)
    assert abs(mean_v - allowed) <= 1e-8, (mean_v, allowed)
    assert phys.q[3] < problem.q_max[3]


def test_hqp_keeps_the_tip_optimum_when_lower_levels_conflict(problem, casadi_rows):
    """Torque limits that forbid the tip's acceleration: level 1 is infeasible, and the RCM and
    T3 levels may not trade any of its optimum away (tsid-qp, weighted, does)."""
    opts = {"torque_margin": 0.3}
    h = Hqp(problem, **opts)
    w = TsidQP(problem, **opts)
    for m in (h, w):
        m.prepare()
        m.reset(problem.q0)
    q, v = _state(problem, 3, dq=0.08, dv=0.5)
    t = 0.4
    sh = h.step(0, t, q, v)
    sw = w.step(0, t, q, v)
    assert sh.status is Status.OPTIMAL, sh.extras
    # level 1 alone, independently: min |J x - b1|^2 s.t. the torque rows and the box
    qdd = sh.extras["qdd"]
    x1, d = independent_qp(h, casadi_rows, q, v, t, level=0, qdd=qdd)
    r1 = np.linalg.norm(d["J"] @ x1 - d["b1"])
    assert r1 > 1.0  # the limits do forbid the tip's acceleration here (a conflict)
    assert abs(np.linalg.norm(d["J"] @ qdd - d["b1"]) - r1) <= 1e-6 * r1
    assert np.max(np.abs(d["J"] @ qdd - d["J"] @ x1)) <= 1e-6 * max(1.0, np.max(np.abs(d["J"] @ x1)))
    # the torque limits hold
    assert np.all(np.abs(sh.x) <= h.tau_lim + 1e-6)
    # the weighted QP gives up part of the tip's optimum for the RCM and posture terms
    rw = np.linalg.norm(d["J"] @ sw.extras["qdd"] - d["b1"])
    assert rw > r1 * (1 + 1e-6)
    # the bounds active at level 1 leave levels 2 and 3 no freedom here: the tip's point stands
    assert sh.extras["level_status"][1:] == ["no freedom left", "no freedom left"]


def test_hqp_cascade_matches_an_independent_cascade(problem, casadi_rows):
    """Where the limits do not bind, each level is the optimum of an independently built QP
    with the earlier levels' task values held as equalities."""
    m = Hqp(problem)
    m.prepare()
    m.reset(problem.q0)
    q, v = _state(problem, 1, dq=0.003, dv=0.05)
    t = 0.25
    sol = m.step(0, t, q, v)
    assert sol.status is Status.OPTIMAL, sol.extras
    assert sol.extras["level_status"][1:] != ["no freedom left"] * 2
    qdd = sol.extras["qdd"]
    x1, d = independent_qp(m, casadi_rows, q, v, t, level=0, qdd=qdd)
    x2, _ = independent_qp(m, casadi_rows, q, v, t, level=1, fix=[(d["J"], d["J"] @ x1)], qdd=qdd)
    x3, _ = independent_qp(m, casadi_rows, q, v, t, level=2,
                           fix=[(d["J"], d["J"] @ x1), (d["Jr"], d["Jr"] @ x2)], qdd=qdd)
    assert np.max(np.abs(qdd - x3)) <= 1e-6 * max(1.0, np.max(np.abs(x3)))
    # both tasks are met (compatible, limits inactive), up to the levels' reg = 1e-9 pull
    assert np.max(np.abs(d["J"] @ qdd - d["b1"])) <= 1e-5 * max(1.0, np.max(np.abs(d["b1"])))
    assert np.max(np.abs(d["Jr"] @ qdd - d["b2"])) <= 1e-5 * max(1.0, np.max(np.abs(d["b2"])))


def test_torque_methods_are_registered_and_refused_by_the_kinematic_regime(problem):
    assert {"tsid-qp", "hqp"} <= set(available_methods("torque"))
    m = make_method("tsid-qp", problem)
    assert m.command is CommandKind.TORQUE
    from toolkit.core.exceptions import RcmkitError

    with pytest.raises(RcmkitError, match="torque"):
        run(load_problem("paper_sinusoid", {"problem.duration": 0.01}), m)


def test_paper_form_is_refused_in_one_line(problem):
    from toolkit.core.exceptions import OptionError

    with pytest.raises(OptionError, match="tangent"):
        TsidQP(problem.with_(rcm_form="paper"))
    with pytest.raises(OptionError, match="no option"):
        TsidQP(problem, kp=1.0)


def _closed_loop(method, duration):
    pr = load_problem(DYN, {"problem.duration": duration})
    res = run(pr, method)
    s = res.summary
    assert s["regime"] == "dynamic" and not s["ended_early"]
    assert res.meta["method"]["command"] == "torque"
    assert set(s["status_counts"]) == {"optimal"}, s["status_counts"]
    assert s["saturated_ticks"] == 0
    return s


@pytest.mark.parametrize("method", ["tsid-qp", "hqp"])
def test_paper_sinusoid_dynamic_2s(method):
    s = _closed_loop(method, 2.0)
    assert s["tracking_error_max_m"] <= 5e-3 and s["rcm_error_max_m"] <= 15e-3, s


@pytest.mark.slow
@pytest.mark.parametrize("method", ["tsid-qp", "hqp"])
def test_paper_sinusoid_dynamic_20s(method):
    s = _closed_loop(method, 20.0)
    assert s["tracking_error_max_m"] <= 5e-3 and s["rcm_error_max_m"] <= 15e-3, s


def test_a_tsid_run_file_reintegrates(tmp_path):
    from test_dynamics_regime import reintegration_error

    pr = load_problem(DYN, {"problem.duration": 0.2})
    res = run(pr, "tsid-qp")
    path = tmp_path / "tsid.npz"
    res.save(path)
    assert res.meta["command_kind"] == "torque"
    assert reintegration_error(path) < 1e-9
