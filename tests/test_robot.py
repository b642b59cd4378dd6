"""Robot models: the shipped LWR4+ URDF against its DH table, the URDF loader, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from toolkit.core.exceptions import RobotError
from toolkit.model.robot import load_robot, lwr4p, lwr4p_urdf_path, panda, robot_by_name

ALPHA = [np.pi / 2, -np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, 0.0]
D = [0.3105, 0.0, 0.40, 0.0, 0.39, 0.0, 0.078]


def dh_flange(q: np.ndarray) -> np.ndarray:
    """Standard DH product Rz(q_i) Tz(d_i) Rx(alpha_i), a_i = 0 (independent of the URDF)."""
    T = np.eye(4)
    for qi, di, ai in zip(q, D, ALPHA):
        c, s = np.cos(qi), np.sin(qi)
        ca, sa = np.cos(ai), np.sin(ai)
        T = T @ np.array([[c, -s * ca, s * sa, 0.0], [s, c * ca, -c * sa, 0.0],
                          [0.0, sa, ca, di], [0.0, 0.0, 0.0, 1.0]])
    return T


def test_lwr4p_urdf_matches_dh_table():
    robot = lwr4p()
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = robot.random_configuration(rng)
        np.testing.assert_allclose(robot.pin_flange(q), dh_flange(q), atol=1e-12)


def test_lwr4p_limits_are_the_design_numbers():
    robot = lwr4p()
    deg = np.array([170, 120, 170, 120, 170, 120, 170.0])
    np.testing.assert_allclose(robot.q_max, np.radians(deg))
    np.testing.assert_allclose(robot.q_min, -np.radians(deg))
    np.testing.assert_allclose(robot.qd_max, np.radians([110, 110, 128, 128, 204, 184, 184.0]))


def test_tool_tip_is_flange_plus_length_along_z():
    robot = lwr4p(tool_length=0.25)
    q = np.array([0.1, 0.5, -0.3, -1.2, 0.4, 0.9, 0.2])
    T = robot.pin_flange(q)
    tip, _ = robot.pin_tip(q)
    np.testing.assert_allclose(tip, T[:3, 3] + 0.25 * T[:3, 2], atol=1e-14)


def test_panda_loads_with_fingers_locked():
    robot = panda()
    assert robot.nq == 7
    assert robot.joint_names[0] == "panda_joint1" and robot.joint_names[-1] == "panda_joint7"


def test_missing_file():
    with pytest.raises(RobotError, match="not found"):
        load_robot("/nonexistent/robot.urdf", "flange")


def test_malformed_urdf(tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'></robot")
    with pytest.raises(RobotError, match="cannot parse URDF"):
        load_robot(bad, "a")


def test_unknown_frame_lists_valid_frames():
    with pytest.raises(RobotError, match="unknown frame 'nope'.*lwr_flange"):
        load_robot(lwr4p_urdf_path(), "nope")


def test_wrong_joint_count():
    # The chain to link 5 has only 5 joints (n >= 6 joints are accepted).
    with pytest.raises(RobotError, match="has 5 joints .*at least 6"):
        load_robot(lwr4p_urdf_path(), "lwr_link_5")


def test_bad_tool_length():
    with pytest.raises(RobotError, match="tool_length"):
        lwr4p(tool_length=-0.1)


def test_unknown_robot_name():
    with pytest.raises(RobotError, match="unknown robot 'kuka'.*lwr4p"):
        robot_by_name("kuka")
