"""The peer methods with their real libraries: pink (pin-pink 4.4) and ddp-mpc (Crocoddyl 3.2, mim-solvers).

Independent checks: pink's command meets the tasks as the toolkit's CasADi kinematics state
them; ddp-mpc's converged plan is the optimum that IPOPT finds for the same horizon written
in CasADi (the toolkit's CasADi ABA and kinematics, not Crocoddyl's or Pinocchio's code).
"""

from __future__ import annotations

import sys
import types

import casadi as ca
import numpy as np
import pytest

from toolkit.core.exceptions import SolverNotFound
from toolkit.core.params import RcmForm
from toolkit.methods.base import CommandKind, Status, joint_box
from toolkit.methods.registry import MethodRegistry, available_methods, make_method
from toolkit.model.kinematics import Kinematics
from toolkit.model.rnea import RigidBodyTree
from toolkit.problem import load_problem
from toolkit.sim.loop import run

pink = pytest.importorskip("pink")
crocoddyl = pytest.importorskip("crocoddyl")
mim_solvers = pytest.importorskip("mim_solvers")

from toolkit.methods.peers.ddp_mpc import DdpMpc  # noqa: E402
from toolkit.methods.peers.pink_ik import PinkIK  # noqa: E402


# ---------------------------------------------------------------------------- pink
def test_pink_command_meets_the_tasks_and_the_box():
    p = load_problem("paper_sinusoid")
    m = make_method("pink", p)
    assert isinstance(m, PinkIK) and m.command is CommandKind.VELOCITY
    assert any(isinstance(t, pink.tasks.ManipulabilityTask) for t in m.costs)
    assert any(isinstance(t, pink.tasks.PostureTask) for t in m.costs)
    kin = Kinematics(p.robot)
    k1, k2 = p.qp_params.k1, p.qp_params.k2
    m.reset(p.q0)
    rng = np.random.default_rng(0)
    for i in range(3):
        q = p.q0 + 0.02 * rng.standard_normal(7)
        t = 0.5 * i
        sol = m.step(i, t, q)
        assert sol.status is Status.OPTIMAL, sol.extras
        out = kin.evaluate(q, p.r_rcm)
        X, Xd, _ = p.trajectory.evaluate(t)
        v1 = Xd - k1 * (out["tip"] - X)
        v2 = -k2 * out["e_rcm"]
        assert np.max(np.abs(out["J"] @ sol.x - v1)) <= 1e-7
        assert np.max(np.abs(out["J_rcm"] @ sol.x - v2)) <= 1e-7
        lb, ub = joint_box(p, q)
        assert np.all(sol.x >= lb - 1e-6) and np.all(sol.x <= ub + 1e-6)


def test_pink_closed_loop_kinematic():
    p = load_problem("paper_sinusoid", {"problem.duration": 0.3})
    res = run(p, "pink")
    s = res.summary
    assert s["status_counts"] == {"optimal": 300}, s["status_counts"]
    assert s["tracking_error_max_m"] < 5e-4 and s["rcm_error_max_m"] < 2e-4, s
    assert res.meta["method"]["library"] == "pin-pink"


def test_pink_frame_task_variant_runs():
    p = load_problem("paper_sinusoid", {"problem.duration": 0.05})
    m = make_method("pink", p, tip_task="frame", rcm="cost", tip_cost=100.0, rcm_cost=100.0)
    assert any(isinstance(t, pink.tasks.FrameTask) for t in m.costs)
    s = run(p, m).summary
    assert s["status_counts"] == {"optimal": 50}, s
    assert s["tracking_error_max_m"] < 1e-3


# ---------------------------------------------------------------------------- ddp-mpc
def test_crocoddyl_dynamics_equal_pinocchio_with_the_armature_workaround():
    import pinocchio as pin

    p = load_problem("paper_sinusoid_dynamic")
    m = DdpMpc(p, N=2)
    full = pin.Model(m.dyn.model)  # armature in the Pinocchio model
    dam = m.running[0].differential
    d = dam.createData()
    rng = np.random.default_rng(1)
    q = p.q0 + 0.1 * rng.standard_normal(7)
    v, u = rng.standard_normal(7), 10 * rng.standard_normal(7)
    dam.calc(d, np.r_[q, v], u)
    dam.calcDiff(d, np.r_[q, v], u)
    data = full.createData()
    full.gravity = m.model.gravity
    pin.computeABADerivatives(full, data, q, v, u)
    assert np.max(np.abs(d.xout - data.ddq)) <= 1e-9
    assert np.max(np.abs(d.Fx[:, :7] - data.ddq_dq)) <= 1e-9
    assert np.max(np.abs(d.Fx[:, 7:] - data.ddq_dv)) <= 1e-9
    assert np.max(np.abs(d.Fu - data.Minv)) <= 1e-9


def _ipopt_horizon(m: DdpMpc, q0, v0, t):
    """The same horizon as ddp-mpc's, in CasADi (toolkit ABA + kinematics), solved by IPOPT."""
    p, o, N, h = m.problem, m.o, m.N, m.h
    kin = Kinematics(p.robot)
    tree = RigidBodyTree(m.dyn, gravity=True)
    q, v, u = ca.SX.sym("q", 7), ca.SX.sym("v", 7), ca.SX.sym("u", 7)
    aba = ca.Function("aba", [q, v, u], [tree.aba(q, v, u)])
    f_tip = ca.Function("tip", [kin.q], [kin.tip])
    f_e = ca.Function("e", [kin.q], [ca.substitute(kin.e_rcm[RcmForm.TANGENT], kin.r_rcm,
                                                    ca.DM(p.r_rcm))])
    g0 = np.asarray(ca.Function("g", [q], [tree.gravity_torque(q)])(q0)).ravel()
    X = p.trajectory.sample(t + h * np.arange(N + 1))
    Q = [ca.MX.sym(f"q{i}", 7) for i in range(N + 1)]
    V = [ca.MX.sym(f"v{i}", 7) for i in range(N + 1)]
    U = [ca.MX.sym(f"u{i}", 7) for i in range(N)]

    def task(i, factor):
        r = f_tip(Q[i]) - X[i]
        return 0.5 * factor * (o["w_tip"] * ca.sumsqr(r) + o["w_rcm"] * ca.sumsqr(f_e(Q[i])))

    J = 0
    g = []
    for i in range(N):
        J += h * (task(i, 1.0) + 0.5 * o["w_v"] * ca.sumsqr(V[i]) + 0.5 * o["w_u"] * ca.sumsqr(U[i] - g0))
        vn = V[i] + h * aba(Q[i], V[i], U[i])
        g += [V[i + 1] - vn, Q[i + 1] - (Q[i] + h * vn)]
    J += task(N, o["w_terminal"]) + 0.5 * o["w_v"] * ca.sumsqr(V[N])
    w = ca.vertcat(*[ca.vertcat(Q[i], V[i]) for i in range(N + 1)], *U)
    nlp = {"x": w, "f": J, "g": ca.vertcat(*g)}
    S = ca.nlpsol("S", "ipopt", nlp, {"ipopt.tol": 1e-12, "ipopt.print_level": 0, "print_time": False})
    nx = 14 * (N + 1)
    lbx = np.full(nx + 7 * N, -np.inf)
    ubx = np.full(nx + 7 * N, np.inf)
    lbx[:7], ubx[:7], lbx[7:14], ubx[7:14] = q0, q0, v0, v0
    lbx[nx:], ubx[nx:] = np.tile(-m.tau_max, N), np.tile(m.tau_max, N)
    x0 = np.r_[np.tile(np.r_[q0, v0], N + 1), np.tile(g0, N)]
    r = S(x0=x0, lbx=lbx, ubx=ubx, lbg=0, ubg=0)
    assert S.stats()["success"], S.stats()["return_status"]
    sol = np.asarray(r["x"]).ravel()
    return sol[nx:].reshape(N, 7), float(r["f"]), (J, w, S)


@pytest.mark.parametrize("solver", ["box-fddp", "csqp"])
def test_ddp_mpc_converged_plan_matches_ipopt(solver):
    p = load_problem("paper_sinusoid_dynamic")
    # CSQP's KKT measure stalls near 1e-7 here (its inner QP's tolerance): a looser stop
    m = DdpMpc(p, N=5, stage_dt=0.01, solver=solver, tol=1e-12 if solver == "box-fddp" else 1e-6,
               max_iter=200)
    rng = np.random.default_rng(2)
    q0 = p.q0 + 0.01 * rng.standard_normal(7)
    v0 = 0.1 * rng.standard_normal(7)
    t = 0.3
    assert m.solve(t, q0, v0, 200)
    us = np.array([np.array(u) for u in m.solver.us])
    xs = [np.array(x) for x in m.solver.xs]
    U, f_ipopt, (J, w, _) = _ipopt_horizon(m, q0, v0, t)
    # the same problem: Crocoddyl's cost of its own plan = the CasADi cost of that plan
    wv = np.r_[np.concatenate(xs), us.ravel()]
    f_croc = float(ca.Function("J", [w], [J])(wv))
    assert abs(f_croc - m.solver.cost) <= 1e-9 * max(1.0, abs(f_croc))
    # and the same optimum
    assert abs(f_croc - f_ipopt) <= 1e-7 * max(1.0, abs(f_ipopt))
    assert np.max(np.abs(us - U)) <= 1e-4 * max(1.0, np.max(np.abs(U)))


def test_ddp_mpc_rcm_as_a_csqp_constraint():
    """mim-solvers' CSQP with the RCM as an equality at every node after the first: far
    smaller RCM errors along the plan than the same weights with the RCM as a cost (CSQP
    converges slowly here: its KKT measure is still ~1 after 100 iterations, so the check is
    on the plan, not on convergence)."""
    p = load_problem("paper_sinusoid_dynamic")
    kin = Kinematics(p.robot)
    rng = np.random.default_rng(3)
    q0 = p.q0 + 0.001 * rng.standard_normal(7)
    v0 = 0.05 * rng.standard_normal(7)
    worst = {}
    for rcm in ("constraint", "cost"):
        m = DdpMpc(p, N=5, solver="csqp", rcm=rcm, tol=1e-8, max_iter=100)
        m.solve(0.2, q0, v0, 100)
        worst[rcm] = max(np.max(np.abs(kin.evaluate(np.array(x)[:7], p.r_rcm)["e_rcm"]))
                         for x in list(m.solver.xs)[1:])
    assert worst["constraint"] <= 2e-5
    assert worst["constraint"] <= 0.2 * worst["cost"], worst


@pytest.mark.parametrize("method", ["ddp-mpc-rti", "ddp-mpc"])
def test_ddp_mpc_closed_loop_dynamic_short(method):
    p = load_problem("paper_sinusoid_dynamic", {"problem.duration": 0.15})
    res = run(p, method)
    s = res.summary
    assert res.meta["method"]["library"] == "crocoddyl"
    assert not s["ended_early"] and set(s["status_counts"]) <= {"optimal", "inaccurate"}
    assert s["tracking_error_max_m"] < 2e-3 and s["rcm_error_max_m"] < 1e-3, s


def test_ddp_mpc_options_are_checked():
    from toolkit.core.exceptions import OptionError

    p = load_problem("paper_sinusoid_dynamic")
    with pytest.raises(OptionError, match="stage_dt"):
        DdpMpc(p, stage_dt=0.0015)
    with pytest.raises(OptionError, match="csqp"):
        DdpMpc(p, rcm="constraint")


# ---------------------------------------------------------------------------- registry
def test_peers_registered():
    assert "pink" in available_methods("velocity")
    assert {"ddp-mpc", "ddp-mpc-rti"} <= set(available_methods("torque"))


def test_a_family_whose_library_is_missing_is_listed_unavailable(monkeypatch, capsys):
    fam = types.ModuleType("rcmkit_fake_family")
    fam.methods = lambda: {}
    fam.unavailable = lambda: {"fake-peer": "pip install 'rcmkit[peers]'"}
    monkeypatch.setitem(sys.modules, "rcmkit_fake_family", fam)
    reg = MethodRegistry(families=("rcmkit_fake_family",), group=None)
    assert reg.unavailable() == {"fake-peer": "pip install 'rcmkit[peers]'"}
    with pytest.raises(SolverNotFound, match=r"rcmkit\[peers\]"):
        reg.make("fake-peer", load_problem("paper_sinusoid"))
    from toolkit.apps import cli
    from toolkit.methods import registry as registry_mod

    monkeypatch.setattr(registry_mod, "REGISTRY", reg)
    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out
    assert "fake-peer" in out and "unavailable: pip install 'rcmkit[peers]'" in out
