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
