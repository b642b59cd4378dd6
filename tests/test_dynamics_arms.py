"""The dynamic regime on arms other than the LWR4+ ("URDF robots with inertials get
dynamics the same way"): the UR5 (6 revolute joints) and the Kinova j2s6s200 (6 joints, 4 of them
continuous), both from example-robot-data, checked against freshly parsed Pinocchio models."""

from __future__ import annotations

import copy
import re
import tomllib

import numpy as np
import pinocchio as pin
import pytest

from problems import problem_toml, set_joint
from toolkit.apps.cli import main
from toolkit.core.exceptions import DynamicsError
from toolkit.model.rigid_body import default_armature
from toolkit.model.robot import example_robot_data_dir, load_robot
from toolkit.problem import PROBLEMS_DIR, problem_from_dict
from toolkit.sim.dynamics import Plant, build_dynamics_model, build_setup, run_closed_loop
from toolkit.sim.loop import run

ERD = example_robot_data_dir()
UR5 = ERD / "ur_description" / "urdf" / "ur5_robot.urdf"
KINOVA = ERD / "kinova_description" / "robots" / "kinova.urdf"
ARMS = {
    "ur5": (UR5, "tool0", [0.3, -1.2, 1.5, -1.9, -1.57, 0.2]),
    "kinova": (KINOVA, "j2s6s200_end_effector", [0.2, 2.5, 2.0, 0.1, 1.5, 0.3]),
}
GAINS6 = {"K_N2": [80.0, 120.0, 60.0, 30.0, 20.0, 10.0], "K_D2": [6.0, 10.0, 5.0, 3.0, 2.0, 1.0]}
BASE = tomllib.loads((PROBLEMS_DIR / "paper_sinusoid.toml").read_text())


def _fresh(urdf, names, q):
    """A freshly parsed full model, its configuration for angles q, and the chain's v columns."""
    full = pin.buildModelFromUrdf(str(urdf))
    x = pin.neutral(full)
    for name, value in zip(names, q, strict=True):
        set_joint(full, x, name, value)
    cols = [full.idx_vs[full.getJointId(n)] for n in names]
    return full, x, cols


def _problem_dict(arm: str, duration: float = 0.3, **dynamics) -> dict:
    urdf, flange, q0 = ARMS[arm]
    d = copy.deepcopy(BASE)
    d["robot"] = {"urdf": str(urdf), "flange_frame": flange, "tool_length": 0.3}
    d["start"]["q0"] = list(q0)
    d["problem"]["duration"] = duration
    d["dynamics"] = {"regime": "dynamic", **dynamics}
    return d


@pytest.mark.parametrize("arm", list(ARMS))
def test_mass_matrix_equals_a_fresh_pinocchio_model_plus_the_tool_rod(arm):
    urdf, flange, q0 = ARMS[arm]
    robot = load_robot(urdf, flange, 0.3)
    rng = np.random.default_rng(1)
    bare = build_dynamics_model(robot, tool_mass=0.0, armature=None)
    m_tool, r = 0.3, 0.004
    full_dyn = build_dynamics_model(robot, tool_mass=m_tool, tool_radius=r)
    arm_diag = np.asarray(default_armature(robot))
    assert full_dyn.tau_max.shape == (6,) and np.all(full_dyn.tau_max > 0)
    for _ in range(3):
        q = np.asarray(q0) + rng.uniform(-0.5, 0.5, 6)
        full, x, cols = _fresh(urdf, robot.joint_names, q)
        data = full.createData()
        M_ref = pin.crba(full, data, x)
        M_ref = np.triu(M_ref) + np.triu(M_ref, 1).T
        M_ref = M_ref[np.ix_(cols, cols)]
        xd = bare.configuration(q)
        M0 = pin.crba(bare.model, bare.model.createData(), xd)
        M0 = np.triu(M0) + np.triu(M0, 1).T
        np.testing.assert_allclose(M0, M_ref, rtol=1e-10, atol=1e-12)
        # The tool rod on the flange, from the fresh model's flange frame: m Jc^T Jc + Jw^T I Jw.
        fid = full.getFrameId(flange)
        pin.framesForwardKinematics(full, data, x)
        J = pin.computeFrameJacobian(full, data, x, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:, cols]
        R = data.oMf[fid].rotation
        c_off = R @ np.array([0.0, 0.0, 0.15])  # mid-shaft of the 0.3 m rod along flange z
        skew = np.array([[0, -c_off[2], c_off[1]], [c_off[2], 0, -c_off[0]], [-c_off[1], c_off[0], 0]])
        Jc = J[:3] - skew @ J[3:]
        ixx = m_tool * (3 * r * r + 0.09) / 12
        I_w = R @ np.diag([ixx, ixx, 0.5 * m_tool * r * r]) @ R.T
        M_tool = m_tool * Jc.T @ Jc + J[3:].T @ I_w @ J[3:]
        M1 = pin.crba(full_dyn.model, full_dyn.model.createData(), full_dyn.configuration(q))
        M1 = np.triu(M1) + np.triu(M1, 1).T
        np.testing.assert_allclose(M1, M_ref + M_tool + np.diag(arm_diag), rtol=1e-9, atol=1e-12)
        assert np.all(np.linalg.eigvalsh(M1) > 0)


@pytest.mark.parametrize("arm", list(ARMS))
def test_gravity_compensation_holds_a_pose_on_another_arm(arm):
    pr = problem_from_dict(_problem_dict(arm, gains=GAINS6))
    setup = build_setup(pr.robot, pr.r_rcm, config=pr.dynamics.plant_config(pr.dt),
                        gains=pr.compliance, armature=pr.dynamics.armature)
    assert setup.controller.K_N2.shape == (6,)
    res = run_closed_loop(setup, lambda k, t, q: np.zeros(6), pr.q0, 500)
    assert np.abs(res.series["q"] - pr.q0).max() < 1e-6
    assert not res.series["saturated"].any()
    # Gravity matters on this arm: the same plant with zero torque falls.
    plant = Plant(setup.nominal, setup.plant.config)
    plant.reset(pr.q0)
    for _ in range(100):
        plant.step(np.zeros(6))
    assert np.abs(plant.q - pr.q0).max() > 1e-3


@pytest.mark.parametrize("arm", list(ARMS))
def test_a_short_dynamic_vprnn_run_on_another_arm(arm):
    pr = problem_from_dict(_problem_dict(arm, gains=GAINS6))
    assert len(pr.dynamics.armature) == 6 and len(pr.dynamics.friction_viscous) == 6
    res = run(pr, "vprnn")
    s = res.summary
    assert s["regime"] == "dynamic" and s["ticks"] == pr.n_ticks and not s["ended_early"]
    assert np.all(np.isfinite(res.series["tracking_error"])) and np.all(np.isfinite(res.series["rcm_error"]))
    assert np.all(np.isfinite(res.series["tau"])) and res.series["tau"].shape == (pr.n_ticks, 6)
    assert s["tracking_error_max_m"] < 5e-3  # within the paper's tracking bound
    assert res.meta["dynamics"]["friction_viscous"] == list(pr.dynamics.friction_viscous)


def _cli_error(tmp_path, capsys, d: dict) -> str:
    f = tmp_path / "arm.toml"
    f.write_text(problem_toml(d))
    assert main(["run", str(f), "--duration", "0.01"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    return err


def test_table_I_joint_gains_are_refused_on_a_six_joint_arm(tmp_path, capsys):
    err = _cli_error(tmp_path, capsys, _problem_dict("ur5"))
    assert "dynamics.gains.K_N2" in err and "6-joint" in err
    err = _cli_error(tmp_path, capsys, _problem_dict("ur5", gains={"K_N2": [1.0] * 7, "K_D2": [1.0] * 6}))
    assert "dynamics.gains.K_N2" in err and "6 numbers" in err
    err = _cli_error(tmp_path, capsys, _problem_dict("ur5", gains=GAINS6, armature=[0.1] * 7))
    assert "dynamics.armature" in err


def test_a_urdf_without_inertials_is_refused(tmp_path, capsys):
    text = re.sub(r"<inertial>.*?</inertial>", "", UR5.read_text(), flags=re.S)
    urdf = tmp_path / "ur5_no_inertials.urdf"
    urdf.write_text(text)
    d = _problem_dict("ur5", gains=GAINS6)
    d["robot"]["urdf"] = str(urdf)
    err = _cli_error(tmp_path, capsys, d)
    assert "no inertials" in err and "dynamics.regime" in err
    robot = load_robot(urdf, "tool0", 0.3)
    with pytest.raises(DynamicsError, match="no inertials"):
        build_dynamics_model(robot)
    # The kinematic regime does not need inertials.
    d["dynamics"]["regime"] = "kinematic"
    assert problem_from_dict(d).robot.nq == 6
