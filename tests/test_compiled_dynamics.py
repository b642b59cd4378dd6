"""The symbolic rigid-body algorithms (toolkit.model.rnea) against Pinocchio, and the compiled
control tick of the dynamic regime (toolkit.sim.dynamics.compiled) against the Pinocchio loop."""

from __future__ import annotations

from functools import cache

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from toolkit.model.rigid_body import build_dynamics_model
from toolkit.model.rnea import RigidBodyTree, cholesky_solve
from toolkit.model.robot import example_robot_data_dir, load_robot, lwr4p, panda

ERD = example_robot_data_dir()
TOL = 1e-10


def _ur5():
    return load_robot(ERD / "ur_description" / "urdf" / "ur5_robot.urdf", "tool0", 0.3)


def _kinova():  # 4 continuous joints: Pinocchio's configuration is (cos, sin) for those
    return load_robot(ERD / "kinova_description" / "robots" / "kinova.urdf", "j2s6s200_end_effector", 0.3)


ARMS = {"lwr4p": lwr4p, "panda": panda, "ur5": _ur5, "kinova": _kinova}


@cache
def _terms(arm: str, gravity: bool = True):
    dyn = build_dynamics_model(ARMS[arm]())
    tree = RigidBodyTree(dyn, gravity=gravity)
    n = tree.n
    q, v, a, f = ca.SX.sym("q", n), ca.SX.sym("v", n), ca.SX.sym("a", n), ca.SX.sym("f", 6)
    fext = {n - 1: f}
    M = tree.crba(q)
    F = ca.Function("terms", [q, v, a, f],
                    [tree.rnea(q, v, a, fext), M, tree.aba(q, v, a, fext), tree.gravity_torque(q),
                     tree.nonlinear_effects(q, v), cholesky_solve(M, ca.SX.eye(n))])
    model = pin.Model(dyn.model)
    if not gravity:
        model.gravity = pin.Motion.Zero()
    return dyn, F, model


def _pin_fext(model, f):
    fext = pin.StdVec_Force()
    for _ in range(model.njoints):
        fext.append(pin.Force.Zero())
    fext[model.njoints - 1] = pin.Force(f[:3], f[3:])
    return fext


@pytest.mark.parametrize("arm", list(ARMS))
def test_rigid_body_terms_equal_pinocchio(arm):
    dyn, F, model = _terms(arm)
    data = model.createData()
    n = model.nv
    rng = np.random.default_rng(7)
    assert np.any(dyn.armature > 0) and dyn.tool.mass > 0  # armature and tool body are exercised
    for _ in range(5):
        q, v, a = rng.uniform(-3, 3, n), rng.normal(0, 2, n), rng.normal(0, 5, n)
        f = rng.normal(0, 10, 6)
        x = dyn.configuration(q)
        tau, M, qdd, g, h, Minv = (np.array(o) for o in F(q, v, a, f))
        fext = _pin_fext(model, f)
        M_ref = pin.crba(model, data, x)
        M_ref = np.triu(M_ref) + np.triu(M_ref, 1).T
        np.testing.assert_allclose(tau.ravel(), pin.rnea(model, data, x, v, a, fext), rtol=0, atol=TOL)
        np.testing.assert_allclose(M, M_ref, rtol=0, atol=TOL)
        np.testing.assert_allclose(qdd.ravel(), pin.aba(model, data, x, v, a, fext), rtol=0,
                                   atol=TOL * max(1.0, np.abs(qdd).max()))
        np.testing.assert_allclose(g.ravel(), pin.computeGeneralizedGravity(model, data, x), rtol=0, atol=TOL)
        np.testing.assert_allclose(h.ravel(), pin.nonLinearEffects(model, data, x, v), rtol=0, atol=TOL)
        Mi_ref = pin.computeMinverse(model, data, x)
        Mi_ref = np.triu(Mi_ref) + np.triu(Mi_ref, 1).T
        np.testing.assert_allclose(Minv, Mi_ref, rtol=0, atol=TOL * max(1.0, np.abs(Mi_ref).max()))


def test_gravity_off_and_scaled_masses_follow_the_model():
    dyn, _, _ = _terms("lwr4p")
    scaled = dyn.scaled(1.3)
    tree = RigidBodyTree(scaled, gravity=False)
    q = ca.SX.sym("q", 7)
    G = ca.Function("g", [q], [tree.gravity_torque(q), tree.crba(q)])
    x = np.array([0.3, 0.7, 0.2, -1.3, -0.2, 1.1, 0.1])
    g, M = (np.array(o) for o in G(x))
    np.testing.assert_array_equal(g, 0.0)
    model = pin.Model(scaled.model)
    M_ref = pin.crba(model, model.createData(), x)
    M_ref = np.triu(M_ref) + np.triu(M_ref, 1).T
    np.testing.assert_allclose(M, M_ref, rtol=0, atol=TOL)
    M_nominal = np.array(_terms("lwr4p")[1](x, 0 * x, 0 * x, np.zeros(6))[1])
    assert np.abs(M - M_nominal).max() > 1e-3  # the scale changed something


# ---------------------------------------------------------------------- the compiled tick
from toolkit.core import cache  # noqa: E402
from toolkit.problem import load_problem  # noqa: E402
from toolkit.sim.dynamics import build_setup, run_closed_loop  # noqa: E402
from toolkit.sim.dynamics.compiled import CompiledTick, unsupported  # noqa: E402
from toolkit.sim.loop import run  # noqa: E402

STATE_KEYS = ("q", "qdot", "tau", "tau_cmd", "incision_force")


@pytest.fixture(scope="module")
def dyn_problem():
    return load_problem("paper_sinusoid_dynamic")


def _both(problem, method="vprnn"):
    out = {}
    for backend in ("pinocchio", "compiled"):
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("RCMKIT_DYNAMICS", backend)
            out[backend] = run(problem, method, check_feasibility=False)
    return out["pinocchio"], out["compiled"]


def _assert_same(a, b, tol=1e-9):
    for key in STATE_KEYS:
        np.testing.assert_allclose(b.series[key], a.series[key], rtol=0, atol=tol, err_msg=key)
    np.testing.assert_array_equal(b.series["saturated"], a.series["saturated"])
    np.testing.assert_array_equal(b.series["q_ref"], a.series["q_ref"])


def test_compiled_loop_equals_the_pinocchio_loop_on_paper_sinusoid_dynamic(dyn_problem):
    pr = dyn_problem.with_(duration=2.0)
    a, b = _both(pr)
    assert a.meta["dynamics"]["backend"] == "pinocchio" and b.meta["dynamics"]["backend"] == "compiled"
    assert len(a.series["tau"]) == len(b.series["tau"]) == 2000
    _assert_same(a, b)
    # the run moved: a difference would show
    assert np.abs(a.series["q"][-1] - a.series["q"][0]).max() > 1e-3
    assert np.linalg.norm(a.series["incision_force"], axis=1).max() > 0.01


VARIANTS = {
    "feedforward+delay+tip+mismatch+noise": (
        {"feedforward": "rigid-body+friction"},
        {"delay_ticks": 2, "tip_force": [1.0, -2.0, 0.5], "mass_scale": 1.2, "sensor_noise": 1e-4,
         "noise_seed": 5}),
    "rk4+plain+zero-rcm-reference": (
        {"integrator": "rk4", "projector": "plain", "rcm_reference": "zero"}, {}),
    "joint-impedance, gravity off, no incision": (
        {"mode": "joint-impedance", "gravity": False, "feedforward": "rigid-body"},
        {"incision_stiffness": 0.0}),
}


@pytest.mark.parametrize("variant", [pytest.param(v, marks=pytest.mark.slow) if i else v
                                     for i, v in enumerate(VARIANTS)])
def test_compiled_loop_equals_the_pinocchio_loop_on_every_setting(dyn_problem, variant):
    settings, disturbances = VARIANTS[variant]
    pr = dyn_problem.with_(duration=0.3)
    d = pr.dynamics.with_(**settings)
    if disturbances:
        d = d.with_(disturbances=disturbances)
    a, b = _both(pr.with_(dynamics=d))
    assert b.meta["dynamics"]["backend"] == "compiled"
    _assert_same(a, b)


def test_saturation_is_the_same_on_both_paths(dyn_problem):
    pr = dyn_problem.with_(duration=0.05)
    runs = []
    for backend in ("pinocchio", "compiled"):
        s = build_setup(pr.robot, pr.r_rcm, rcm_form="tangent")
        s.plant.tau_max[:] = 5.0  # low limits: gravity alone saturates some joints
        runs.append(run_closed_loop(s, lambda k, t, q: np.zeros(7), pr.q0, 50, backend=backend))
    a, b = runs
    assert a.series["saturated"].any()
    np.testing.assert_array_equal(a.series["saturated"], b.series["saturated"])
    for key in ("q", "qdot", "tau"):
        np.testing.assert_allclose(b.series[key], a.series[key], rtol=0, atol=1e-9)


def test_a_study_varying_numbers_reuses_one_compiled_function(dyn_problem):
    pr = dyn_problem.with_(duration=0.05)
    base = dict(rcm_form="tangent")
    CompiledTick(build_setup(pr.robot, pr.r_rcm, **base).controller,
                 build_setup(pr.robot, pr.r_rcm, **base).plant)
    before = dict(cache.STATS)
    from toolkit.problem.dynamics import Disturbances
    for scale, k in ((0.8, 500.0), (1.3, 2000.0)):
        dist = Disturbances(incision_stiffness=k, mass_scale=scale)
        s = build_setup(pr.robot, pr.r_rcm, disturbances=dist, **base)
        b = run_closed_loop(s, lambda k_, t, q: np.zeros(7), pr.q0, 50, backend="compiled")
        s2 = build_setup(pr.robot, pr.r_rcm, disturbances=dist, **base)
        a = run_closed_loop(s2, lambda k_, t, q: np.zeros(7), pr.q0, 50, backend="pinocchio")
        for key in ("q", "qdot", "tau", "incision_force"):
            np.testing.assert_allclose(b.series[key], a.series[key], rtol=0, atol=1e-9)
    assert cache.STATS["fast_functions"] == before["fast_functions"]  # nothing new was built
    assert cache.STATS["compiled_loads"] == before["compiled_loads"]


def test_the_paper_rcm_form_keeps_the_pinocchio_path(dyn_problem):
    pr = dyn_problem.with_(duration=0.02, rcm_form="paper")
    s = build_setup(pr.robot, pr.r_rcm, rcm_form="paper")
    assert "paper" in unsupported(s.controller, s.plant)
    r = run_closed_loop(s, lambda k, t, q: np.zeros(7), pr.q0, 20)
    assert r.meta["backend"] == "pinocchio"
    with pytest.raises(Exception, match="backend"):
        run_closed_loop(s, lambda k, t, q: np.zeros(7), pr.q0, 2, backend="fast")


def test_bench_dynamic_reports_both_paths_and_the_floors():
    from toolkit.apps.bench import bench_dynamic

    rep = bench_dynamic(duration=0.05)
    assert "error" not in rep, rep.get("error")
    assert rep["loop"]["backend"] == "compiled" and rep["loop_pinocchio"]["backend"] == "pinocchio"
    assert rep["vprnn"]["backend"] == "compiled"
    f = rep["floors"]
    for key in ("pinocchio_aba_us", "pinocchio_crba_us", "compiled_controller_us", "compiled_tick_us"):
        assert f[key] > 0
    assert f["substeps"] == 5 and f["compiled"] is True
    for name in ("loop", "loop_pinocchio", "vprnn"):
        assert rep[name]["us_per_tick"] > 0 and rep[name]["cpu_us_per_tick"] > 0
        assert rep[name]["ended_early"] is False
    assert rep["loop_overhead_us"] == pytest.approx(rep["loop"]["us_per_tick"] - f["compiled_tick_us"])
