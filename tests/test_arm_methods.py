"""n >= 6 joints everywhere: every method, the NLP, batched runs and animate on arms
other than the paper's, each recomputed independently with Pinocchio from the URDF.

Arms: the UR5 (6 revolute joints), the Kinova j2s6s200 (6 joints, 4 of them continuous) and
the Tiago arm with its torso lift joint locked (7 joints, tool along the flange's +x).

The independent check parses the URDF afresh (full model, no rcmkit reduction), puts the
joint angles (``[cos, sin]`` on a continuous joint) and the lock values into the full
configuration, adds its own tool frames at ``flange * tool_offset`` and
``flange * (tool_offset + L tool_axis)``, runs ``pin.framesForwardKinematics`` and takes
the tip and the trocar's distance to the shaft line from those two points only.

Bounds (0.1 s runs from z = 0 / rest, the desired tip at the start tip): the QP solvers and
the null-space controller track to <= 1e-5 m with the RCM at <= 1e-5 m (kinematic floor,
first-order integration over 1 ms ticks: measured 1.4-3.7 um); the VPRNN family and the
ZNN start from z = 0 with the transient of (27) (measured 4-6.5e-5 m tracking) -> <= 1e-4 m,
RCM <= 1e-5 m; the GNN and the RNNs of Jin et al. are mm-level (measured up to 4.7 mm
tracking and 7.9 mm RCM) -> <= 1e-2 m; the MPC family meets the tasks exactly only at its
stage points (every 10 ticks) and drifts between them (measured up to 0.12 mm tracking on
Tiago) -> <= 1e-3 m. No tick may leave the joint limits.
"""

from __future__ import annotations

import copy
import json
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from problems import problem_toml, set_joint
from toolkit.apps.animate import animate, load_run, robot_from_meta
from toolkit.core.exceptions import AnimateError, DynamicsError, OptionError, ProblemError
from toolkit.methods.registry import available_methods
from toolkit.model.robot import example_robot_data_dir
from toolkit.problem import PROBLEMS_DIR, arm_reach, limits_from_meta, problem_from_dict
from toolkit.sim.loop import run
from toolkit.tickqp import tick_qp_symbols

ERD = example_robot_data_dir()
UR5 = ERD / "ur_description" / "urdf" / "ur5_robot.urdf"
KINOVA = ERD / "kinova_description" / "robots" / "kinova.urdf"
TIAGO = ERD / "tiago_description" / "robots" / "tiago_no_hand.urdf"

ARMS = {
    "ur5": ({"urdf": str(UR5), "flange_frame": "tool0"}, [0.3, -1.2, 1.5, -1.9, -1.57, 0.2]),
    "kinova": ({"urdf": str(KINOVA), "flange_frame": "j2s6s200_end_effector"},
               [0.2, 2.5, 2.0, 0.1, 1.5, 0.3]),
    "tiago": ({"urdf": str(TIAGO), "flange_frame": "arm_tool_link",
               "lock": {"torso_lift_joint": 0.15}, "tool_axis": [1.0, 0.0, 0.0]},
              [0.5, 0.3, -1.0, 1.2, 0.0, 0.5, 0.0]),
}
BASE = tomllib.loads((PROBLEMS_DIR / "paper_sinusoid.toml").read_text())

QP_LIKE = 1e-5
VPRNN_TRACK = 1e-4
MM_LEVEL = 1e-2
MPC_STAGE = 1e-3
FAST = ["vprnn", "znn", "gnn", "rnn-jin", "rnn-jin-rcm", "nullspace", "proxqp-warm", "qp-daqp",
        "qp-quadprog"]


def arm_dict(arm: str, duration: float = 0.1, **robot) -> dict:
    d = copy.deepcopy(BASE)
    section, q0 = ARMS[arm]
    d["robot"] = {**section, "tool_length": 0.3, **robot}
    d["start"]["q0"] = list(q0)
    d["problem"]["duration"] = duration
    return d


_PROBLEMS: dict[str, object] = {}


def arm_problem(arm: str):
    if arm not in _PROBLEMS:
        _PROBLEMS[arm] = problem_from_dict(arm_dict(arm))
    return _PROBLEMS[arm]


class Independent:
    """Shaft start and tip from a freshly parsed full Pinocchio model with its own tool frames."""

    def __init__(self, robot):
        self.names = robot.joint_names
        self.model = pin.buildModelFromUrdf(robot.urdf_path)
        m = self.model
        fid = m.getFrameId(robot.flange_frame)
        f = m.frames[fid]
        a = np.asarray(robot.tool_axis, dtype=float)
        off = np.asarray(robot.tool_offset, dtype=float)
        self.start_id = m.addFrame(pin.Frame("indep_start", f.parentJoint, fid,
                                             f.placement * pin.SE3(np.eye(3), off),
                                             pin.FrameType.OP_FRAME))
        self.tip_id = m.addFrame(pin.Frame("indep_tip", f.parentJoint, fid,
                                           f.placement * pin.SE3(np.eye(3), off + robot.tool_length * a),
                                           pin.FrameType.OP_FRAME))
        self.data = m.createData()
        self.x0 = pin.neutral(m)
        for name, value in robot.lock:
            self._put(self.x0, name, value)

    def _put(self, x, name, value):
        set_joint(self.model, x, name, value)

    def shaft(self, q):
        x = self.x0.copy()
        for name, value in zip(self.names, q, strict=True):
            self._put(x, name, value)
        pin.framesForwardKinematics(self.model, self.data, x)
        return (self.data.oMf[self.start_id].translation.copy(),
                self.data.oMf[self.tip_id].translation.copy())


def recompute(robot, q, r_rcm, tip_des):
    """Independent tip (K, 3), tracking error (K,) and trocar-to-shaft-line distance (K,)."""
    ind = Independent(robot)
    tips, dist = [], []
    for qk in q:
        s, t = ind.shaft(qk)
        u = (t - s) / np.linalg.norm(t - s)
        a = r_rcm - s
        dist.append(np.linalg.norm(a - (a @ u) * u))
        tips.append(t)
    tips = np.array(tips)
    return tips, np.linalg.norm(tips - tip_des, axis=1), np.array(dist)


def bounds(method: str) -> tuple[float, float]:
    if method in ("gnn", "rnn-jin", "rnn-jin-rcm"):
        return MM_LEVEL, MM_LEVEL
    if method.startswith("vprnn") or method == "znn":
        return VPRNN_TRACK, QP_LIKE
    if method.startswith("mpc"):
        return MPC_STAGE, MPC_STAGE
    return QP_LIKE, QP_LIKE


def check_run(arm: str, method: str) -> None:
    p = arm_problem(arm)
    res = run(p, method, check_feasibility=False)
    s, q = res.series, res.series["q"]
    assert q.shape == (p.n_ticks + 1, p.robot.nq)
    tips, track, dist = recompute(p.robot, q, p.r_rcm, s["tip_des"])
    assert np.max(np.abs(tips - s["tip"])) <= 1e-12
    np.testing.assert_allclose(track, s["tracking_error"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(dist, s["rcm_error"], rtol=0, atol=1e-12)
    bt, br = bounds(method)
    assert np.max(track) <= bt, f"{arm} {method}: tracking {np.max(track):.3g} m"
    assert np.max(dist) <= br, f"{arm} {method}: RCM {np.max(dist):.3g} m"
    assert res.summary["joint_limit_violation_max_rad"] == 0.0
    assert set(res.summary["status_counts"]) <= {"ok", "optimal", "inaccurate"}
    assert list(res.meta["robot"]["joint_names"]) == list(p.robot.joint_names)
    json.dumps(res.meta, allow_nan=False, default=str)  # strict JSON (no Infinity)


@pytest.mark.parametrize("arm", list(ARMS))
@pytest.mark.parametrize("method", FAST)
def test_methods_on_other_arms(arm, method, monkeypatch):
    monkeypatch.setenv("RCMKIT_COMPILE", "0")  # the CasADi VM: no per-arm C compilation
    check_run(arm, method)


@pytest.mark.slow
@pytest.mark.parametrize("arm", list(ARMS))
@pytest.mark.parametrize("method", [m for m in available_methods("velocity") if m not in FAST])
def test_every_method_on_other_arms(arm, method, monkeypatch):
    monkeypatch.setenv("RCMKIT_COMPILE", "0")
    if (arm, method) in KNOWN_DEVIATIONS:
        with pytest.raises(AssertionError, match=KNOWN_DEVIATIONS[arm, method][0]):
            check_run(arm, method)  # still fails as measured (strict): a fix shows up here
        pytest.xfail(KNOWN_DEVIATIONS[arm, method][1])
    check_run(arm, method)


#: (arm, method) -> (the check that fails, why), measured: each still fails, or the test fails.
KNOWN_DEVIATIONS = {
    ("tiago", "pink"): (
        "tracking", "pink's ManipulabilityTask at its default cost drives Tiago's null space to "
        "joint 5's velocity limit (1.95 rad/s; the tick QP stays below 0.22 rad/s), and a "
        "first-order IK step at that speed misses the path by 1.5 um per tick, settling at "
        "9.1e-5 m against the 1e-5 m bound; with manipulability_cost = 0 pink tracks to 1.1e-6 m, "
        "as the QP does"),
}


def test_tick_qp_sizes_follow_the_arm():
    p = arm_problem("ur5")
    S = tick_qp_symbols(p)
    assert S.nq == 6 and S.p.shape[0] == 14 + 18 and S.layout.qd_max == slice(26, 32)
    assert S.N == 6 + 9 + 3 + 2 + 9 and S.z_slices["lambda3"] == slice(20, 29)
    assert S.W.shape == (29, 29) and S.P.shape == (6, 6) and S.A.shape == (5, 6)


# ---------------------------------------------------------------------------- paper form
def test_paper_form_refused_on_six_joints():
    d = arm_dict("ur5")
    d["method"] = {"rcm_form": "paper"}
    with pytest.raises(ProblemError, match="at least 7 joints") as info:
        problem_from_dict(d)
    assert info.value.field == "method.rcm_form" and "\n" not in str(info.value)
    with pytest.raises(ProblemError, match="no redundancy on the 6-joint"):
        arm_problem("ur5").with_(rcm_form="paper")
    # The toolkit's own symbol builder refuses it too (a Problem built around the check).
    from toolkit.model.kinematics import Kinematics
    from toolkit.tickqp import TickQPSymbols

    with pytest.raises(OptionError, match="at least 7 joints"):
        TickQPSymbols(Kinematics(arm_problem("ur5").robot), arm_problem("ur5").trajectory, "paper")
    # Seven joints (Tiago): the paper form builds.
    p7 = arm_problem("tiago").with_(rcm_form="paper")
    assert tick_qp_symbols(p7).n_rcm == 3


def test_cli_paper_form_on_six_joints_exits_2(tmp_path, capsys):
    from toolkit.apps.cli import main

    f = tmp_path / "ur5.toml"
    d = arm_dict("ur5")
    f.write_text(problem_toml(d))
    assert main(["run", str(f), "--method", "qp-daqp", "--rcm-form", "paper", "--duration", "0.01"]) == 2
    err = capsys.readouterr().err.strip()
    assert "at least 7 joints" in err and len(err.splitlines()) == 1


# ---------------------------------------------------------------------------- NLP, batch
def test_trajectory_nlp_on_ur5():
    from toolkit.reference import trajectory_reference

    p = arm_problem("ur5").with_(duration=0.05)
    res = trajectory_reference(p, grid_dt=0.01)
    assert res.success, res.status
    assert res.q.shape == (6, 6)
    _, track, dist = recompute(p.robot, res.q, p.r_rcm, p.trajectory.sample(res.t))
    assert np.max(track) <= 1e-8 and np.max(dist) <= 1e-8
    assert np.all(res.q >= p.q_min - 1e-9) and np.all(res.q <= p.q_max + 1e-9)
    step = np.abs(np.diff(res.q, axis=0))
    assert np.all(step <= p.qd_max * 0.01 + 1e-9)


def test_batched_vprnn_on_ur5_equals_the_method(monkeypatch):
    from toolkit.methods.neural.batch import batched_step_function

    monkeypatch.setenv("RCMKIT_COMPILE", "0")
    p = arm_problem("ur5").with_(duration=0.03)
    step, init = batched_step_function(p, 2, compile=False)
    state = init()
    assert state["q"].shape == (2, 6) and state["p"].shape == (2, 32)
    qs = [state["q"][0].copy()]
    for _ in range(p.n_ticks):
        state = step(state)
        qs.append(state["q"][0].copy())
    res = run(p, "vprnn", check_feasibility=False)
    np.testing.assert_allclose(np.array(qs), res.series["q"], atol=1e-10)


# ---------------------------------------------------------------------------- run files, animate
def _ur5_run_file(tmp_path: Path, urdf: Path, name: str | None = None) -> Path:
    d = arm_dict("ur5", duration=0.02)
    d["robot"]["urdf"] = str(urdf)
    if name is not None:
        d["robot"]["name"] = name
    p = problem_from_dict(d)
    res = run(p, "qp-daqp", check_feasibility=False)
    out = tmp_path / "ur5.npz"
    res.save(out)
    return out


def test_animate_ur5_run_and_sha_refusal(tmp_path, monkeypatch):
    from PIL import Image

    monkeypatch.setenv("RCMKIT_COMPILE", "0")
    urdf = tmp_path / "ur5.urdf"
    shutil.copy(UR5, urdf)
    path = _ur5_run_file(tmp_path, urdf)
    series, meta = load_run(path)
    rec = meta["robot"]
    assert rec["urdf"] == str(urdf.resolve()) and len(rec["urdf_sha256"]) == 64
    assert rec["joint_names"][0] == "shoulder_pan_joint" and len(rec["joint_names"]) == 6
    assert meta["problem"]["robot"] == rec
    gif = animate(series, meta, tmp_path / "ur5.gif", frames=3)
    with Image.open(gif) as im:
        assert im.n_frames == 3
    # The arm polyline has n + 2 points; the shaft runs from the shaft start to the tip.
    from toolkit.apps.animate import arm_points

    robot = robot_from_meta(meta)
    pts, shaft = arm_points(robot, series["q"][-1])
    assert pts.shape == (8, 3)
    start, tip = Independent(robot).shaft(series["q"][-1])
    np.testing.assert_allclose(shaft, [start, tip], atol=1e-12)
    np.testing.assert_allclose(shaft[1], series["tip"][-1], atol=1e-12)
    urdf.write_text(urdf.read_text() + "\n<!-- edited -->\n")
    with pytest.raises(AnimateError, match="changed since the run was recorded"):
        animate(series, meta, tmp_path / "again.gif", frames=2)


def test_old_run_file_without_record_is_refused():
    with pytest.raises(AnimateError, match="no robot record"):
        robot_from_meta({"robot": "lwr4p", "tool_length": 0.3, "problem": {}})


def test_urdf_robot_named_like_a_builtin_is_drawn_as_the_urdf(tmp_path, monkeypatch):
    monkeypatch.setenv("RCMKIT_COMPILE", "0")
    path = _ur5_run_file(tmp_path, UR5, name="lwr4p")
    series, meta = load_run(path)
    robot = robot_from_meta(meta)
    assert robot.name == "lwr4p" and robot.nq == 6 and Path(robot.urdf_path) == UR5.resolve()
    assert robot.joint_names[0] == "shoulder_pan_joint"
    animate(series, meta, tmp_path / "named.gif", frames=2)


def test_continuous_limits_are_strict_json():
    p = arm_problem("kinova")
    m = p.meta()
    text = json.dumps(m, allow_nan=False)
    back = json.loads(text)
    assert back["q_unbounded"] == list(p.robot.continuous)
    assert all((v is None) == c for v, c in zip(back["q_min"], p.robot.continuous))
    q_min, q_max = limits_from_meta(back)
    np.testing.assert_array_equal(q_min, p.q_min)
    np.testing.assert_array_equal(q_max, p.q_max)


# ---------------------------------------------------------------------------- phase-1 findings
def test_trocar_from_distance_lies_on_the_offset_shaft():
    d = arm_dict("ur5", tool_offset=[0.03, 0.0, 0.05], tool_axis=[0.0, 1.0, 1.0])
    p = problem_from_dict(d)
    start, tip = Independent(p.robot).shaft(p.q0)
    u = (tip - start) / np.linalg.norm(tip - start)
    a = p.r_rcm - start
    assert np.linalg.norm(a - (a @ u) * u) <= 1e-12  # on the shaft line
    assert float(np.linalg.norm(tip - p.r_rcm)) == pytest.approx(0.1, abs=1e-12)


def test_arm_reach_bounds_the_tool_offset():
    plain = problem_from_dict(arm_dict("ur5")).robot
    off = problem_from_dict(arm_dict("ur5", tool_offset=[0.0, 0.3, 0.4])).robot
    c0, r0 = arm_reach(plain)
    c1, r1 = arm_reach(off)
    np.testing.assert_array_equal(c0, c1)
    assert r1 == pytest.approx(r0 + 0.5, abs=1e-12)
    rng = np.random.default_rng(0)
    ind = Independent(off)
    for _ in range(200):
        q = off.random_configuration(rng)
        assert np.linalg.norm(ind.shaft(q)[1] - c1) <= r1


def test_tick_symbols_key_separates_lock_and_tool():
    a = problem_from_dict(arm_dict("tiago"))
    b = problem_from_dict(arm_dict("tiago", lock={"torso_lift_joint": 0.3}))
    c = problem_from_dict(arm_dict("tiago", tool_axis=[0.0, 0.0, 1.0]))
    sa, sb, sc = tick_qp_symbols(a), tick_qp_symbols(b), tick_qp_symbols(c)
    assert sa is not sb and sa is not sc
    ta = Independent(a.robot).shaft(a.q0)[1]
    tb = Independent(b.robot).shaft(a.q0)[1]
    fa = sa.function("tip", {"tip": sa.tip})
    fb = sb.function("tip", {"tip": sb.tip})
    z = np.zeros(7)
    np.testing.assert_allclose(np.asarray(fa(a.q0, 0, z, np.zeros(35))).ravel(), ta, atol=1e-12)
    np.testing.assert_allclose(np.asarray(fb(a.q0, 0, z, np.zeros(35))).ravel(), tb, atol=1e-12)


def test_compliance_gains_must_match_the_joints():
    from toolkit.model.rigid_body import build_dynamics_model
    from toolkit.sim.dynamics.controller import ComplianceController

    p = arm_problem("ur5")
    dyn = build_dynamics_model(p.robot, armature=None)
    with pytest.raises(DynamicsError, match="6-joint .* needs its own 6 per-joint gains") as info:
        ComplianceController(dyn, p.r_rcm)
    assert "\n" not in str(info.value)
