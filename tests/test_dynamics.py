"""Dynamic regime: the LWR4+ inertials, M(q), energy, gravity compensation, tip stiffness, saturation."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from toolkit.core.exceptions import DynamicsError
from toolkit.model.robot import load_robot, lwr4p, panda
from toolkit.sim.dynamics import (
    Disturbances,
    Plant,
    PlantConfig,
    build_dynamics_model,
    build_setup,
    run_closed_loop,
)

Q_TEST = np.array([0.3, 0.7, 0.2, -1.3, -0.2, 1.1, 0.1])
# Masses of the ISIR lwr_description (kuka-isir/rtt_lwr, lwr.urdf.xacro @ de7c1f5f): base, links 1..7.
ISIR_MASSES = [1.21032454350876, 2.30339938771869, 2.30343543179071, 2.30342143971329,
               2.30343586527606, 1.60059828363332, 1.49302436988808, 0.108688241139613]


def _generator():
    path = Path(__file__).resolve().parents[1] / "scripts" / "make_lwr4p_urdf.py"
    spec = importlib.util.spec_from_file_location("make_lwr4p_urdf", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_urdf_masses_are_the_cited_source():
    full = pin.buildModelFromUrdf(str(lwr4p().urdf_path))
    chain = lwr4p().pin_model
    np.testing.assert_allclose([chain.inertias[j].mass for j in range(1, 8)], ISIR_MASSES[1:], rtol=1e-12)
    np.testing.assert_allclose(sum(ISIR_MASSES[1:]), 12.4160, atol=1e-4)
    assert full.nq == 7


def test_urdf_gravity_and_inertia_equal_the_source_model_in_its_own_frames():
    # The source description (its own link frames, parallel to the base at q = 0) vs the shipped
    # file (DH frames): same gravity torques and mass matrix at random configurations.
    src = pin.buildModelFromXML(_generator().source_urdf())
    dst = lwr4p().pin_model
    sd, dd = src.createData(), dst.createData()
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = rng.uniform(-2, 2, 7)
        np.testing.assert_allclose(pin.computeGeneralizedGravity(dst, dd, q),
                                   pin.computeGeneralizedGravity(src, sd, q), atol=1e-10)
        np.testing.assert_allclose(pin.crba(dst, dd, q), pin.crba(src, sd, q), atol=1e-10)


def test_torque_limits_in_urdf():
    dyn = build_dynamics_model(lwr4p())
    np.testing.assert_array_equal(dyn.tau_max, [176, 176, 100, 100, 100, 38, 38])


def _sym(M):
    return np.triu(M) + np.triu(M, 1).T


@pytest.mark.parametrize("factory", [lwr4p, panda])
def test_mass_matrix_spd_crba_and_rnea_columns(factory):
    dyn = build_dynamics_model(factory(), armature=np.zeros(7))
    m = dyn.model
    d = m.createData()
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(m.lowerPositionLimit, m.upperPositionLimit)
        M = _sym(pin.crba(m, d, q).copy())
        np.testing.assert_allclose(M, M.T, atol=0)
        assert np.linalg.eigvalsh(M).min() > 0
        # Independent: column i of M is RNEA(q, 0, e_i) - RNEA(q, 0, 0).
        b = pin.rnea(m, d, q, np.zeros(7), np.zeros(7)).copy()
        cols = [pin.rnea(m, d, q, np.zeros(7), e).copy() - b for e in np.eye(7)]
        np.testing.assert_allclose(np.array(cols).T, M, atol=1e-10)


def test_armature_adds_to_the_diagonal_and_tool_mass_adds_to_last_body():
    r = lwr4p()
    a = np.array([0.1, 0.1, 0.05, 0.05, 0.02, 0.01, 0.01])
    d0 = build_dynamics_model(r, tool_mass=0.0, armature=np.zeros(7))
    d1 = build_dynamics_model(r, tool_mass=0.3, armature=a)
    M0 = _sym(pin.crba(d0.model, d0.model.createData(), Q_TEST).copy())
    d2 = build_dynamics_model(r, tool_mass=0.0, armature=a)
    M2 = _sym(pin.crba(d2.model, d2.model.createData(), Q_TEST).copy())
    np.testing.assert_allclose(M2 - M0, np.diag(a), atol=1e-12)
    np.testing.assert_allclose(d1.body_masses[-1] - d0.body_masses[-1], 0.3, atol=1e-12)
    # The tool's weight: at q = 0 (arm upright, tool vertical) it loads no joint; tilt joint 2.
    q = np.zeros(7)
    q[1] = 0.5
    g0 = pin.computeGeneralizedGravity(d0.model, d0.model.createData(), q)
    g1 = pin.computeGeneralizedGravity(d1.model, d1.model.createData(), q)
    # Joint 2 torque of a 0.3 kg point at height 0.40 + 0.39 + 0.078 + 0.15 m along the arm.
    np.testing.assert_allclose(abs(g1[1] - g0[1]), 0.3 * 9.81 * np.sin(0.5) * (0.40 + 0.39 + 0.078 + 0.15),
                               rtol=1e-9)


@pytest.mark.parametrize("factory", [lwr4p, panda])
def test_written_urdf_with_tool_reintegrates_to_the_same_model(factory, tmp_path):
    dyn = build_dynamics_model(factory())
    path = dyn.write_urdf(tmp_path)
    assert path.is_absolute() and path.exists()
    r2 = load_robot(path, dyn.robot.flange_frame, dyn.robot.tool_length)
    m2 = r2.pin_model
    m2.armature[:] = dyn.armature
    for q in (Q_TEST, np.zeros(7)):
        np.testing.assert_allclose(pin.crba(m2, m2.createData(), q),
                                   pin.crba(dyn.model, dyn.model.createData(), q), atol=1e-12)
        np.testing.assert_allclose(pin.computeGeneralizedGravity(m2, m2.createData(), q),
                                   pin.computeGeneralizedGravity(dyn.model, dyn.model.createData(), q),
                                   atol=1e-12)


def _max_energy_error(integrator: str, h: float, steps_per_tick: int, ticks: int) -> float:
    dyn = build_dynamics_model(lwr4p())
    plant = Plant(dyn, PlantConfig(control_dt=h * steps_per_tick, physics_dt=h, integrator=integrator,
                                   gravity=False, friction_viscous=(0.0,) * 7))
    plant.reset(Q_TEST, np.array([1.0, -1.0, 1.5, 1.0, -2.0, 2.0, 3.0]))
    e0 = plant.energy()
    err = 0.0
    for _ in range(ticks):
        plant.step(np.zeros(7))
        err = max(err, abs(plant.energy() - e0))
    return err


def test_energy_semi_implicit_euler_first_order():
    e1 = _max_energy_error("semi-implicit-euler", 4e-4, 5, 250)
    e2 = _max_energy_error("semi-implicit-euler", 2e-4, 10, 250)
    assert e1 < 1e-2
    assert 1.7 < e1 / e2 < 2.3


def test_energy_rk4_fourth_order():
    e1 = _max_energy_error("rk4", 8e-3, 1, 60)
    e2 = _max_energy_error("rk4", 4e-3, 2, 60)
    assert e1 < 1e-2
    assert 10.0 < e1 / e2 < 24.0


@pytest.fixture(scope="module")
def lwr_problem():
    from toolkit.problem import load_problem

    return load_problem("paper_sinusoid")


def test_gravity_compensation_holds_a_pose(lwr_problem):
    pr = lwr_problem
    setup = build_setup(pr.robot, pr.r_rcm, rcm_form=pr.rcm_form)
    run = run_closed_loop(setup, lambda k, t, q: np.zeros(7), pr.q0, 1000)
    assert np.abs(run.series["q"] - pr.q0).max() < 1e-6
    assert not run.series["saturated"].any()
    meta = run.meta
    for key in ("physics_dt", "integrator", "gravity", "friction_viscous", "urdf", "tool_mass"):
        assert key in meta
    assert Path(meta["urdf"]).is_absolute() and Path(meta["urdf"]).exists()


def test_joint_impedance_mode_holds_a_pose(lwr_problem):
    pr = lwr_problem
    setup = build_setup(pr.robot, pr.r_rcm, rcm_form=pr.rcm_form, mode="joint-impedance")
    run = run_closed_loop(setup, lambda k, t, q: np.zeros(7), pr.q0, 500)
    assert np.abs(run.series["q"] - pr.q0).max() < 1e-6


@pytest.mark.parametrize("rcm_form", ["tangent", "paper"])
def test_static_tip_stiffness_is_K_X(lwr_problem, rcm_form):
    # Dynamically consistent projectors: J M^-1 P = 0, so at rest F1 = K_X (x_ref - x) balances
    # the external tip force exactly, in all three directions (the RCM and joint terms re-shape
    # the arm in the tip's null space and exert no tip force). Incision spring off.
    pr = lwr_problem
    f = np.array([6.0, -4.0, 5.0])
    kin_tip = build_setup(pr.robot, pr.r_rcm, rcm_form=rcm_form)
    x0 = kin_tip.controller.kinematics(pr.q0)[0]
    setup = build_setup(pr.robot, pr.r_rcm, rcm_form=rcm_form, disturbances=Disturbances(tip_force=tuple(f)),
                        kin=kin_tip.controller.kin)
    run = run_closed_loop(setup, lambda k, t, q: np.zeros(7), pr.q0, 4000)
    assert np.abs(run.series["qdot"][-1]).max() < 1e-2  # settled (the null space settles slowly)
    dx = setup.controller.kinematics(run.series["q"][-1])[0] - x0
    np.testing.assert_allclose(3000.0 * dx, f, rtol=0.03, atol=0.05)


def test_torque_saturation_is_clipped_and_counted():
    dyn = build_dynamics_model(lwr4p())
    plant = Plant(dyn)
    plant.reset(Q_TEST)
    tau = np.array([300.0, -10.0, 150.0, 0.0, -120.0, 50.0, 1.0])
    step = plant.step(tau)
    np.testing.assert_array_equal(step.saturated, [True, False, True, False, True, True, False])
    np.testing.assert_allclose(step.tau, [176.0, -10.0, 100.0, 0.0, -100.0, 38.0, 1.0])


def test_incision_force_is_the_lateral_spring(lwr_problem):
    pr = lwr_problem
    k = 500.0
    setup = build_setup(pr.robot, pr.r_rcm, disturbances=Disturbances(incision_stiffness=k))
    plant = setup.plant
    q = pr.q0 + np.array([0.0, 0.02, 0.0, 0.0, 0.0, 0.0, 0.0])
    f, s = plant.incision_force(q)
    out = setup.controller.kin.evaluate(q, pr.r_rcm)
    np.testing.assert_allclose(np.linalg.norm(f), k * float(out["shaft_distance"]), rtol=1e-9)
    z = out["R_flange"][:, 2]
    assert abs(f @ z) < 1e-9  # lateral: orthogonal to the shaft


def test_bad_settings_raise():
    with pytest.raises(DynamicsError, match="whole multiple"):
        PlantConfig(control_dt=1e-3, physics_dt=3e-4).validated()
    with pytest.raises(DynamicsError, match="unknown integrator"):
        PlantConfig(integrator="leapfrog").validated()
    with pytest.raises(DynamicsError, match="mass_scale"):
        Disturbances(mass_scale=0.0).validated()
