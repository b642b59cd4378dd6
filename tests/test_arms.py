"""Any serial arm: real arms and synthetic URDFs, each against an independent Pinocchio model.

The independent recomputation never uses rcmkit's reduced model: it parses the URDF again
with Pinocchio, builds the *full* configuration from the joint angles (``[cos, sin]`` for a
continuous joint) and the lock values (neutral elsewhere), adds its own tool frame at
``flange * (tool_offset + L tool_axis)`` and takes ``pin.framesForwardKinematics`` and
``pin.computeFrameJacobian`` (world-aligned) on the chain's velocity columns.
"""

from __future__ import annotations

import copy
import json
import math
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from problems import set_joint
from toolkit.core.exceptions import ProblemError, RobotError
from toolkit.model.kinematics import Kinematics
from toolkit.model.robot import (
    MIN_JOINTS,
    TOOL_TIP_FRAME,
    example_robot_data_dir,
    load_robot,
    panda,
    robot_from_record,
    tangent_axes,
)
from toolkit.problem import PROBLEMS_DIR, problem_from_dict

ERD = example_robot_data_dir()
UR5 = ERD / "ur_description" / "urdf" / "ur5_robot.urdf"
KINOVA = ERD / "kinova_description" / "robots" / "kinova.urdf"
TIAGO = ERD / "tiago_description" / "robots" / "tiago_no_hand.urdf"
TALOS = ERD / "talos_data" / "robots" / "talos_reduced.urdf"


# ---------------------------------------------------------------------------- independent model
def independent(urdf: Path, flange: str, joint_names, q, lock=None, tool_length=0.30,
                tool_axis=(0.0, 0.0, 1.0), tool_offset=(0.0, 0.0, 0.0)):
    """Tip (3,), tool Jacobian (3, n), flange pose (4, 4) and shaft start (3,) from the full model."""
    full = pin.buildModelFromUrdf(str(urdf))
    x = pin.neutral(full)

    for name, value in (lock or {}).items():
        set_joint(full, x, name, value)
    for name, value in zip(joint_names, q, strict=True):
        set_joint(full, x, name, value)
    fid = full.getFrameId(flange)
    f = full.frames[fid]
    a = np.asarray(tool_axis, dtype=float)
    a = a / np.linalg.norm(a)
    off = np.asarray(tool_offset, dtype=float)
    tid = full.addFrame(pin.Frame("indep_tip", f.parentJoint, fid,
                                  f.placement * pin.SE3(np.eye(3), off + tool_length * a),
                                  pin.FrameType.OP_FRAME))
    data = full.createData()
    pin.framesForwardKinematics(full, data, x)
    J6 = pin.computeFrameJacobian(full, data, x, tid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    cols = [full.idx_vs[full.getJointId(n)] for n in joint_names]
    T = data.oMf[fid].homogeneous.copy()
    return data.oMf[tid].translation.copy(), J6[:3, cols], T, T[:3, 3] + T[:3, :3] @ off


def check_against_independent(robot, urdf, flange, lock=None, n=30, seed=0, wide=False):
    kin = Kinematics(robot)
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q = robot.random_configuration(rng)
        if wide:  # continuous joints beyond +-pi
            q = np.where(robot.continuous, rng.uniform(-3 * np.pi, 3 * np.pi, robot.nq), q)
        out = kin.evaluate(q)
        tip, J, T, start = independent(urdf, flange, robot.joint_names, q, lock,
                                       robot.tool_length, robot.tool_axis, robot.tool_offset)
        assert np.max(np.abs(out["tip"] - tip)) <= 1e-12
        assert np.max(np.abs(out["J"] - J)) <= 1e-12
        assert np.max(np.abs(out["shaft_start"] - start)) <= 1e-12
        np.testing.assert_allclose(out["p_flange"], T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(robot.pin_flange(q), T, atol=1e-12)
        ptip, pJ = robot.pin_tip(q)  # rcmkit's reduced Pinocchio model agrees too
        assert np.max(np.abs(ptip - tip)) <= 1e-12 and np.max(np.abs(pJ - J)) <= 1e-12
    return kin


# ---------------------------------------------------------------------------- real arms
def test_panda_against_independent_pinocchio():
    robot = panda(0.25, tool_axis=[1.0, 0.0, 0.0], tool_offset=[0.0, 0.02, 0.05])
    urdf = ERD / "panda_description" / "urdf" / "panda.urdf"
    assert robot.nq == 7
    check_against_independent(robot, urdf, "panda_link8", n=20)


def test_ur5_six_joints():
    robot = load_robot(UR5, "tool0", 0.3)
    assert robot.joint_names == ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
                                 "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
    assert robot.nq == MIN_JOINTS == 6
    kin = check_against_independent(robot, UR5, "tool0")
    f = kin.fused("tangent")
    assert f.size_out(f.index_out("J")) == (3, 6) and f.size_out(f.index_out("J_rcm")) == (2, 6)
    assert f.size_out(f.index_out("diamond")) == (6, 9)
    # Tracking (3) + tangent RCM (2) leave one degree of redundancy: [J; J_rcm] is 5 x 6, rank 5.
    q = robot.random_configuration(np.random.default_rng(3), 0.3)
    out = kin.evaluate(q)
    axis = (out["tip"] - out["shaft_start"]) / robot.tool_length
    out = kin.evaluate(q, out["tip"] - 0.1 * axis)
    assert np.linalg.matrix_rank(np.vstack([out["J"], out["J_rcm"]]), tol=1e-9) == 5


def test_kinova_continuous_joints_are_six_angles():
    robot = load_robot(KINOVA, "j2s6s200_end_effector", 0.3)
    assert robot.nq == 6  # Pinocchio's nq is 9 (three cos/sin joints); six joints
    assert robot.pin_model.nq == 9 and robot.pin_model.nv == 6
    cont = ["j2s6s200_joint_1", "j2s6s200_joint_4", "j2s6s200_joint_6"]
    assert [n for n, c in zip(robot.joint_names, robot.continuous) if c] == cont
    assert robot.joint_kinds == ("continuous", "revolute", "revolute", "continuous",
                                 "revolute", "continuous")
    assert np.all(np.isneginf(robot.q_min[robot.continuous]))
    assert np.all(np.isposinf(robot.q_max[robot.continuous]))
    assert np.all(np.isfinite(robot.q_min[~robot.continuous]))
    np.testing.assert_allclose(robot.qd_max, [0.628318530718] * 3 + [0.837758040957] * 3)
    check_against_independent(robot, KINOVA, "j2s6s200_end_effector", wide=True)


def test_tiago_with_the_torso_lift_locked():
    lock = {"torso_lift_joint": 0.2}
    robot = load_robot(TIAGO, "arm_tool_link", 0.3, lock=lock)
    assert robot.joint_names == tuple(f"arm_{i}_joint" for i in range(1, 8))
    assert robot.lock == (("torso_lift_joint", 0.2),)
    check_against_independent(robot, TIAGO, "arm_tool_link", lock)
    # The lock value moves the arm: 0.2 m of torso lift raise the tip by 0.2 m.
    low = load_robot(TIAGO, "arm_tool_link", 0.3, lock={"torso_lift_joint": 0.0})
    q = np.zeros(7)
    np.testing.assert_allclose(Kinematics(robot).tip_position(q) - Kinematics(low).tip_position(q),
                               [0.0, 0.0, 0.2], atol=1e-12)


def test_tiago_without_lock_names_the_prismatic_torso():
    with pytest.raises(RobotError, match="'torso_lift_joint' on the chain is prismatic.*lock"):
        load_robot(TIAGO, "arm_tool_link", 0.3)


def test_talos_torso_revolute_locked_leaves_eight_joints():
    lock = {"torso_1_joint": 0.2}
    robot = load_robot(TALOS, "arm_left_7_link", 0.3, lock=lock)
    assert robot.nq == 8 and robot.joint_names[0] == "torso_2_joint"
    check_against_independent(robot, TALOS, "arm_left_7_link", lock, n=15)


# ---------------------------------------------------------------------------- synthetic URDFs
def synthetic_urdf(tmp_path: Path, joints, flange_rpy="0 0 0", name="synth") -> Path:
    """A serial chain: ``joints`` = [(name, type, axis, lower, upper)], links 0.2 m apart."""
    parts = [f'<robot name="{name}">', '<link name="base"/>']
    parent = "base"
    for i, (jn, jt, axis, lo, hi) in enumerate(joints):
        child = f"link{i + 1}"
        parts.append(f'<link name="{child}"/>')
        z = 0.1 if i == 0 else 0.2
        rpy = "0 0 0" if i % 2 == 0 else "1.5707963267948966 0 0"
        limit = ('<limit effort="10" velocity="2.0"/>' if jt == "continuous"
                 else f'<limit lower="{lo}" upper="{hi}" effort="10" velocity="2.0"/>')
        parts.append(f'<joint name="{jn}" type="{jt}"><parent link="{parent}"/>'
                     f'<child link="{child}"/><origin xyz="0.01 0 {z}" rpy="{rpy}"/>'
                     f'<axis xyz="{axis}"/>{limit}</joint>')
        parent = child
    parts.append('<link name="flange"/>')
    parts.append(f'<joint name="flange_joint" type="fixed"><parent link="{parent}"/>'
                 f'<child link="flange"/><origin xyz="0 0 0.08" rpy="{flange_rpy}"/></joint>')
    parts.append("</robot>")
    path = tmp_path / f"{name}.urdf"
    path.write_text("\n".join(parts))
    return path


def revolute(n, prefix="j"):
    return [(f"{prefix}{i + 1}", "revolute", "0 0 1" if i % 2 == 0 else "0 1 0", -2.5, 2.5)
            for i in range(n)]


def test_synthetic_continuous_joint(tmp_path):
    joints = revolute(7)
    joints[2] = ("j3", "continuous", "0 0 1", None, None)
    urdf = synthetic_urdf(tmp_path, joints)
    robot = load_robot(urdf, "flange", 0.2)
    assert robot.nq == 7 and robot.pin_model.nq == 8
    assert robot.joint_kinds[2] == "continuous"
    assert robot.q_min[2] == -np.inf and robot.q_max[2] == np.inf and robot.qd_max[2] == 2.0
    check_against_independent(robot, urdf, "flange", wide=True)
    q = np.array([0.1, 0.2, 5.0, -0.4, 0.5, 0.6, 0.7])
    x = robot.pin_configuration(q)
    assert x.shape == (8,) and x[2] == math.cos(5.0) and x[3] == math.sin(5.0)
    np.testing.assert_allclose(robot.angles_from_pin(x), np.where(np.arange(7) == 2, 5.0 - 2 * np.pi, q))
    # Angles a full turn apart give the same pose (one angle per joint, no cos/sin variables).
    kin = Kinematics(robot)
    np.testing.assert_allclose(kin.tip_position(q), kin.tip_position(q + 2 * np.pi * (np.arange(7) == 2)),
                               atol=1e-12)
    draws = np.array([robot.random_configuration(np.random.default_rng(s)) for s in range(50)])
    assert np.all(np.abs(draws[:, 2]) <= np.pi)


def test_synthetic_prismatic_rail_locked(tmp_path):
    joints = [("rail", "prismatic", "1 0 0", -0.5, 0.5)] + revolute(6)
    urdf = synthetic_urdf(tmp_path, joints)
    with pytest.raises(RobotError, match="'rail' on the chain is prismatic"):
        load_robot(urdf, "flange")
    lock = {"rail": 0.3}
    robot = load_robot(urdf, "flange", 0.25, lock=lock)
    assert robot.joint_names == tuple(f"j{i}" for i in range(1, 7))
    check_against_independent(robot, urdf, "flange", lock)
    with pytest.raises(RobotError, match="lock value 0.9 of 'rail' is outside its limits"):
        load_robot(urdf, "flange", lock={"rail": 0.9})


def test_synthetic_tool_along_flange_x(tmp_path):
    """A flange whose x axis points out of the arm: tool_axis = +x is the +z tool of the plain flange."""
    plain = load_robot(synthetic_urdf(tmp_path, revolute(7), name="plain"), "flange", 0.3)
    turned_urdf = synthetic_urdf(tmp_path, revolute(7), flange_rpy="0 -1.5707963267948966 0",
                                 name="turned")
    turned = load_robot(turned_urdf, "flange", 0.3, tool_axis=[1.0, 0.0, 0.0])
    sideways = load_robot(turned_urdf, "flange", 0.3)  # default +z: the tool leaves sideways
    u, v = turned.tangent_axes
    np.testing.assert_array_equal(u, [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(v, [0.0, 0.0, 1.0])
    check_against_independent(turned, turned_urdf, "flange")
    kp, kt, ks = Kinematics(plain), Kinematics(turned), Kinematics(sideways)
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = plain.random_configuration(rng, 0.2)
        r = rng.uniform(-0.5, 0.5, 3)
        op, ot = kp.evaluate(q, r), kt.evaluate(q, r)
        np.testing.assert_allclose(ot["tip"], op["tip"], atol=1e-12)
        assert float(ot["shaft_distance"]) == pytest.approx(float(op["shaft_distance"]), abs=1e-12)
        assert np.linalg.norm(ot["e_rcm"]) == pytest.approx(np.linalg.norm(op["e_rcm"]), abs=1e-12)
        for form in ("paper", "tangent"):
            assert np.linalg.norm(kt.evaluate(q, r, form)["e_rcm"]) == pytest.approx(
                float(ot["shaft_distance"]), rel=1e-10, abs=1e-13)
        assert np.linalg.norm(ks.evaluate(q)["tip"] - op["tip"]) > 0.1


def test_tool_offset_moves_the_shaft_start(tmp_path):
    urdf = synthetic_urdf(tmp_path, revolute(7))
    off = np.array([0.03, -0.01, 0.05])
    a = np.array([0.0, 1.0, 1.0]) / np.sqrt(2.0)
    robot = load_robot(urdf, "flange", 0.2, tool_axis=[0.0, 2.0, 2.0], tool_offset=off)
    np.testing.assert_allclose(robot.tool_axis, a, atol=1e-15)
    u, v = robot.tangent_axes
    np.testing.assert_allclose(np.cross(u, v), a, atol=1e-15)
    assert abs(u @ a) < 1e-15 and abs(v @ a) < 1e-15
    check_against_independent(robot, urdf, "flange")
    kin = Kinematics(robot)
    rng = np.random.default_rng(6)
    for _ in range(10):
        q = robot.random_configuration(rng, 0.2)
        T = robot.pin_flange(q)
        start, tip = robot.pin_shaft(q)
        np.testing.assert_allclose(start, T[:3, 3] + T[:3, :3] @ off, atol=1e-12)
        np.testing.assert_allclose(tip, start + 0.2 * T[:3, :3] @ a, atol=1e-12)
        # On the shaft, 0.05 m from its start: zero RCM error in both forms, abscissa 0.05 m.
        r = start + 0.05 * (tip - start) / 0.2
        for form in ("paper", "tangent"):
            out = kin.evaluate(q, r, form)
            assert np.max(np.abs(out["e_rcm"])) <= 1e-12
        f = kin.function("s", {"s": kin.shaft_abscissa})
        assert float(f(q, r)) == pytest.approx(0.05, abs=1e-12)


def test_default_tangent_axes_are_exactly_flange_x_and_y():
    u, v = tangent_axes([0.0, 0.0, 1.0])
    assert u.tolist() == [1.0, 0.0, 0.0] and v.tolist() == [0.0, 1.0, 0.0]


def test_too_few_joints(tmp_path):
    urdf = synthetic_urdf(tmp_path, revolute(5))
    with pytest.raises(RobotError, match="has 5 joints .*at least 6"):
        load_robot(urdf, "flange")
    urdf7 = synthetic_urdf(tmp_path, revolute(7), name="seven")
    with pytest.raises(RobotError, match="has 5 joints after locking j1, j2 .*at least 6"):
        load_robot(urdf7, "flange", lock={"j1": 0.0, "j2": 0.1})


def test_unknown_lock_name_lists_the_joints(tmp_path):
    urdf = synthetic_urdf(tmp_path, revolute(7))
    with pytest.raises(RobotError, match="cannot lock unknown joint 'torso'; joints are: j1, j2, .*j7"):
        load_robot(urdf, "flange", lock={"torso": 0.0})
    with pytest.raises(RobotError, match="unknown joint 'universe'"):
        load_robot(urdf, "flange", lock={"universe": 0.0})


def test_bad_tool_frame(tmp_path):
    urdf = synthetic_urdf(tmp_path, revolute(7))
    with pytest.raises(RobotError, match="tool_axis must be a non-zero vector"):
        load_robot(urdf, "flange", tool_axis=[0.0, 0.0, 0.0])
    with pytest.raises(RobotError, match="tool_offset element 1 must be finite"):
        load_robot(urdf, "flange", tool_offset=[0.0, np.nan, 0.0])


def test_malformed_urdf_output_is_captured(tmp_path, capfd):
    bad = tmp_path / "nolimits.urdf"
    bad.write_text('<robot name="x"><link name="a"/><link name="b"/><joint name="j" '
                   'type="revolute"><parent link="a"/><child link="b"/></joint></robot>')
    with pytest.raises(RobotError) as info:
        load_robot(bad, "b")
    msg = str(info.value)
    assert "\n" not in msg
    assert str(bad) in msg and "Joint [j]" in msg and "does not specify limits" in msg
    broken = tmp_path / "broken.urdf"
    broken.write_text("<robot name='x'><link name='a'></robot")
    with pytest.raises(RobotError, match="cannot parse URDF .*broken.urdf"):
        load_robot(broken, "a")
    cap = capfd.readouterr()
    assert cap.err == "" and cap.out == ""


# ---------------------------------------------------------------------------- records
def test_record_round_trip(tmp_path):
    src = synthetic_urdf(tmp_path, [("rail", "prismatic", "1 0 0", -0.5, 0.5)] + revolute(6))
    robot = load_robot(src, "flange", 0.2, name="railarm", lock={"rail": 0.1},
                       tool_axis=[1.0, 0.0, 0.0], tool_offset=[0.0, 0.0, 0.02])
    rec = json.loads(json.dumps(robot.record()))
    assert rec["urdf"] == str(src.resolve()) and Path(rec["urdf"]).is_absolute()
    assert rec["joint_names"] == [f"j{i}" for i in range(1, 7)]
    assert rec["lock"] == {"rail": 0.1} and rec["tool_axis"] == [1.0, 0.0, 0.0]
    assert rec["tool_offset"] == [0.0, 0.0, 0.02] and rec["tool_length"] == 0.2
    assert len(rec["urdf_sha256"]) == 64 and rec["flange_frame"] == "flange"
    again = robot_from_record(rec)
    assert again.cache_key == robot.cache_key and again.name == "railarm"
    q = robot.random_configuration(np.random.default_rng(0))
    np.testing.assert_array_equal(Kinematics(again).tip_position(q), Kinematics(robot).tip_position(q))
    src.write_text(src.read_text().replace('velocity="2.0"', 'velocity="2.5"', 1))
    with pytest.raises(RobotError, match="changed since the run was recorded"):
        robot_from_record(rec)
    with pytest.raises(RobotError, match="lacks urdf_sha256"):
        robot_from_record({k: v for k, v in rec.items() if k != "urdf_sha256"})


def test_record_of_a_shipped_robot_survives_a_moved_install(tmp_path):
    rec = panda().record()
    gone = dict(rec, urdf=str(tmp_path / "elsewhere" / "panda.urdf"))
    assert robot_from_record(gone).joint_names == panda().joint_names
    # A copy whose content changed is refused even though its joints still match.
    moved = tmp_path / "panda.urdf"
    shutil.copy(rec["urdf"], moved)
    moved.write_text(moved.read_text() + "\n")
    with pytest.raises(RobotError, match="changed since the run was recorded"):
        robot_from_record(dict(rec, urdf=str(moved)))
    with pytest.raises(RobotError, match="not found"):
        robot_from_record(dict(rec, urdf=str(tmp_path / "nope.urdf"), urdf_sha256="0" * 64))


# ---------------------------------------------------------------------------- problem files
BASE = tomllib.loads((PROBLEMS_DIR / "paper_sinusoid.toml").read_text())


def _problem(robot_section: dict, q0, **trocar) -> dict:
    d = copy.deepcopy(BASE)
    d["robot"] = robot_section
    d["start"]["q0"] = list(q0)
    d["trajectory"] = {"kind": "hold"}
    if trocar:
        d["trocar"] = trocar
    return d


def test_problem_with_a_continuous_arm_keeps_infinite_default_limits():
    section = {"urdf": str(KINOVA), "flange_frame": "j2s6s200_end_effector"}
    q0 = [0.2, 2.5, 2.0, 0.1, 1.5, 0.3]
    pr = problem_from_dict(_problem(section, q0))
    assert pr.robot.nq == 6 and np.all(np.isinf(pr.q_min[pr.robot.continuous]))
    # A user may give finite limits instead.
    d = _problem(section, q0)
    d["limits"] = {"q_min": [-3.0, 0.9, 0.4, -3.0, 0.6, -3.0], "q_max": [3.0, 5.4, 5.9, 3.0, 5.7, 3.0]}
    pr = problem_from_dict(d)
    assert np.all(np.isfinite(pr.q_min)) and pr.q_max[0] == 3.0


def test_problem_robot_keys_lock_and_tool_frame():
    section = {"urdf": str(TIAGO), "flange_frame": "arm_tool_link", "lock": {"torso_lift_joint": 0.15},
               "tool_axis": [1.0, 0.0, 0.0], "tool_offset": [0.0, 0.0, 0.0], "tool_length": 0.3}
    q0 = [0.5, 0.3, -1.0, 1.2, 0.0, 0.5, 0.0]
    pr = problem_from_dict(_problem(section, q0))
    assert pr.robot.lock == (("torso_lift_joint", 0.15),)
    np.testing.assert_array_equal(pr.robot.tool_axis, [1.0, 0.0, 0.0])


@pytest.mark.parametrize(
    ("change", "field", "text"),
    [
        ({"lock": {"torso": 0.0}}, "robot.lock", "unknown joint 'torso'; joints are: .*torso_lift_joint"),
        ({"lock": {"torso_lift_joint": "high"}}, "robot.lock.torso_lift_joint", "must be a number"),
        ({"lock": 3}, "robot.lock", "table"),
        ({"tool_axis": [0, 0, 0]}, "robot.tool_axis", "non-zero"),
        ({"tool_axis": [0, 1]}, "robot.tool_axis", "3 numbers"),
        ({"tool_offset": [0, 0, 2.0]}, "robot.tool_offset", "at most 1 m"),
        ({"lock": {}}, "robot.lock", "prismatic"),
    ],
)
def test_problem_robot_key_errors_name_the_field(change, field, text):
    section = {"urdf": str(TIAGO), "flange_frame": "arm_tool_link",
               "lock": {"torso_lift_joint": 0.15}, **change}
    with pytest.raises(ProblemError, match=text) as info:
        problem_from_dict(_problem(section, [0.0] * 7))
    assert info.value.field == field
    assert "\n" not in str(info.value)


def test_named_robot_takes_lock_and_tool_frame():
    d = copy.deepcopy(BASE)
    d["robot"]["tool_offset"] = [0.0, 0.0, 0.0]
    d["robot"]["tool_axis"] = [0.0, 0.0, 1.0]
    np.testing.assert_array_equal(problem_from_dict(d).r_rcm,
                                  problem_from_dict(copy.deepcopy(BASE)).r_rcm)
    # The LWR4+ with its last joint locked: a 6-joint arm, q0 of 6 angles.
    d["robot"]["lock"] = {"lwr_joint_7": 0.0}
    d["start"]["q0"] = d["start"]["q0"][:6]
    pr = problem_from_dict(d)
    assert pr.robot.nq == 6 and pr.q_min.shape == (6,)


def test_tool_tip_frame_follows_the_tool_frame():
    robot = panda(0.3, tool_axis=[0.0, 1.0, 0.0], tool_offset=[0.01, 0.0, 0.0])
    f = robot.pin_model.frames[robot.pin_model.getFrameId(TOOL_TIP_FRAME)]
    flange = robot.pin_model.frames[robot.pin_model.getFrameId("panda_link8")]
    np.testing.assert_allclose((flange.placement.inverse() * f.placement).translation, [0.01, 0.3, 0.0],
                               atol=1e-15)
