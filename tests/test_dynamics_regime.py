"""The dynamic regime wired into the toolkit: [dynamics] problem table, simulate.run regime switch,
run-file contract with an independent re-integration, CLI --regime, and the paper's bounds."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from toolkit.apps.cli import main
from toolkit.core.exceptions import ProblemError
from toolkit.core.runfile import load_series
from toolkit.problem import load_problem, problem_from_dict
from toolkit.sim.loop import run


@pytest.fixture(scope="module")
def dyn_problem():
    return load_problem("paper_sinusoid_dynamic")


def test_shipped_dynamic_problem_and_defaults_are_table_I(dyn_problem):
    d = dyn_problem.dynamics
    assert d.regime == "dynamic" and d.feedback == "reference" and d.mode == "hierarchy"
    assert d.disturbances.incision_stiffness == 1000.0
    assert list(dyn_problem.compliance.K_X) == [3000.0] * 3
    assert list(dyn_problem.compliance.K_N2) == [80, 120, 60, 30, 20, 10, 10]
    base = load_problem("paper_sinusoid").dynamics
    assert base.regime == "kinematic" and base.disturbances.as_dict()["active"] == []
    assert dyn_problem.meta()["dynamics"]["regime"] == "dynamic"


@pytest.mark.parametrize("change, field, words", [
    ({"regime": "dynamc"}, "dynamics.regime", "did you mean 'dynamic'"),
    ({"physics_dt": 3e-4}, "dynamics.physics_dt", "whole number"),
    ({"integrator": "leapfrog"}, "dynamics.integrator", "allowed: semi-implicit-euler, rk4"),
    ({"gravity": "yes"}, "dynamics.gravity", "true or false"),
    ({"friction_viscous": [0.1, 0.2]}, "dynamics.friction_viscous", "7 numbers"),
    ({"tool_mass": -1.0}, "dynamics.tool_mass", ">= 0"),
    ({"gains": {"K_X": [1.0, 2.0]}}, "dynamics.gains.K_X", "3 numbers"),
    ({"gains": {"K_N2": [1.0, -2.0, 0, 0, 0, 0, 0]}}, "dynamics.gains.K_N2", ">= 0"),
    ({"disturbances": {"delay_ticks": 1.5}}, "dynamics.disturbances.delay_ticks", "integer"),
    ({"disturbances": {"mass_scale": 0.0}}, "dynamics.disturbances.mass_scale", "> 0"),
    ({"disturbances": {"mass_scal": 1.0}}, "dynamics.disturbances.mass_scal", "did you mean 'mass_scale'"),
    ({"feedbak": "reference"}, "dynamics.feedbak", "did you mean 'feedback'"),
])
def test_dynamics_table_validation_is_one_line(dyn_problem, change, field, words):
    raw = copy.deepcopy(dyn_problem.source)
    raw["dynamics"] = change
    with pytest.raises(ProblemError) as e:
        problem_from_dict(raw, "x.toml")
    msg = str(e.value)
    assert "\n" not in msg and field in msg and words in msg


@pytest.fixture(scope="module")
def short_run(dyn_problem, tmp_path_factory):
    pr = dyn_problem.with_(duration=0.4)
    pr = pr.with_(dynamics=pr.dynamics.with_(disturbances={"sensor_noise": 1e-4, "noise_seed": 3}))
    res = run(pr, "vprnn")
    path = tmp_path_factory.mktemp("dyn") / "run.npz"
    res.save(path)
    return pr, res, path


def test_run_file_contract(short_run):
    pr, res, path = short_run
    series, meta, summary = load_series(path)
    N = pr.n_ticks
    assert series["q"].shape == (N + 1, 7) and series["qdot"].shape == (N + 1, 7)
    assert series["q_ref"].shape == (N + 1, 7) and series["qdot_ref"].shape == (N, 7)
    assert series["tau"].shape == (N, 7) and series["q_measured"].shape == (N, 7)
    # Noise on: what the sensor reported is not the true state, and the true q is stored.
    assert 0 < np.abs(series["q_measured"] - series["q"][:-1]).max() < 1e-3
    d = meta["dynamics"]
    for key in ("physics_dt", "integrator", "gravity", "friction_viscous", "urdf"):
        assert key in d
    assert len(d["friction_viscous"]) == 7
    assert Path(d["urdf"]).is_absolute() and Path(d["urdf"]).is_file()
    assert "site-packages" not in d["urdf"]
    assert meta["regime"] == "dynamic" and summary["regime"] == "dynamic"
    for key in ("tau_abs_max_nm", "saturated_ticks", "incision_force_max", "incision_force_rms"):
        assert key in summary
    assert summary["incision_force_max"] > 0  # the shipped problem's spring is on


def test_reintegrating_the_saved_run_independently_gives_the_stored_q(short_run):
    _, _, path = short_run
    assert reintegration_error(path) < 1e-9


def reintegration_error(path) -> float:
    """Max |q - stored q| [rad] of an independent re-integration of the run file at ``path``.

    Only the run file: the URDF it names, its armature, tau (ZOH), physics_dt, integrator,
    gravity, friction and the incision spring, integrated here with Pinocchio's ABA.
    """
    series, meta, _ = load_series(path)
    d = meta["dynamics"]
    assert d["integrator"] == "semi-implicit-euler"
    model = pin.buildModelFromUrdf(d["urdf"])
    assert model.nq == 7  # the LWR4+ URDF is the chain alone
    model.armature[:] = np.asarray(d["armature"])
    model.gravity = pin.Motion(np.asarray(d["gravity_vector"], dtype=float), np.zeros(3))
    data = model.createData()
    fv = np.asarray(d["friction_viscous"])
    h = float(d["physics_dt"])
    n_sub = int(round(meta["problem"]["dt"] / h))
    k_inc = float(d["disturbances"]["incision_stiffness"])
    r = np.asarray(series["rcm_point"], dtype=float)
    tool = model.getFrameId("rcmkit_tool")
    L = float(meta["tool_length"])
    last = model.njoints - 1

    def fext(q):
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        T = data.oMf[tool]
        z, p0 = T.rotation[:, 2], T.translation
        s = float(np.clip((r - p0) @ z, 0.0, L))
        f = k_inc * (r - (p0 + s * z))
        oMi = data.oMi[last]
        point = oMi.actInv(pin.SE3(np.eye(3), p0 + s * z)).translation
        fl = oMi.rotation.T @ f
        out = pin.StdVec_Force()
        for _ in range(model.njoints):
            out.append(pin.Force.Zero())
        out[last] = pin.Force(fl, np.cross(point, fl))
        return out

    q, v = series["q"][0].copy(), series["qdot"][0].copy()
    err = 0.0
    for k, tau in enumerate(series["tau"]):
        for _ in range(n_sub):
            a = pin.aba(model, data, q, v, tau - fv * v, fext(q))
            v = v + h * a
            q = q + h * v
        err = max(err, np.abs(q - series["q"][k + 1]).max())
    return float(err)


def test_cli_regime_switches_the_regime(tmp_path, capsys):
    out = tmp_path / "r.npz"
    assert main(["run", "paper_sinusoid", "--regime", "dynamic", "--duration", "0.1", "--json",
                 "--out", str(out)]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["regime"] == "dynamic" and "tau_abs_max_nm" in s
    assert Path(load_series(out)[1]["dynamics"]["urdf"]).is_file()
    assert main(["run", "paper_sinusoid_dynamic", "--regime", "kinematic", "--duration", "0.1",
                 "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["regime"] == "kinematic" and "tau_abs_max_nm" not in s
    with pytest.raises(SystemExit) as e:
        main(["run", "paper_sinusoid", "--regime", "quantum"])
    assert e.value.code == 2


#: [rad] joint-position sensor noise of the measured-feedback runs (the robustness study's)
SENSOR_NOISE = 1e-4
FEEDBACK_METHODS = ("vprnn", "proxqp-warm", "nullspace")
MPC_XFAIL = pytest.mark.xfail(strict=True, reason="mpc-rti under measured feedback: no failed tick, but "
                              "every RTI tick inaccurate (one SQP step from a state the plant moved "
                              "leaves a dual residual of 1e-5 to 1e-4, above the 1e-6 tolerance its "
                              "solver converges to), so not every tick succeeds")


def _measured_run(dyn_problem, method, duration, noise):
    pr = dyn_problem.with_(duration=duration)
    pr = pr.with_(dynamics=pr.dynamics.with_(
        feedback="measured", disturbances={"sensor_noise": noise, "noise_seed": 1}))
    return pr, run(pr, method, check_feasibility=False)


def _assert_measured_loop_bounded(pr, res):
    """The anchored plan, a bounded loop and truthful statuses under measured feedback."""
    from toolkit.methods.base import LIMIT_TOL, joint_box
    from toolkit.model.metrics import HARD_LIMIT_TOL

    s, ser = res.summary, res.series
    assert not s["ended_early"] and s["saturated_ticks"] == 0
    assert np.all(np.isfinite(ser["q"])) and np.all(np.isfinite(ser["tau"]))
    # the law: the plan advances from the measured state the command was computed at
    np.testing.assert_allclose(ser["q_ref"][1:], ser["q_measured"] + pr.dt * ser["qdot_ref"],
                               rtol=0, atol=1e-12)
    assert s["tracking_error_max_after_1s_m"] < 0.035 and s["rcm_error_max_after_1s_m"] < 0.008
    # truthful statuses: no success tick commands outside the box at the state the method saw,
    # or leaves the plant beyond a position limit
    for k in np.flatnonzero(np.isin(ser["status"], ["ok", "optimal"])):
        lb, ub = joint_box(pr, ser["q_measured"][k])
        x = ser["qdot_ref"][k]
        assert np.all(x <= ub + LIMIT_TOL) and np.all(x >= lb - LIMIT_TOL), k
    q = ser["q"][1:]
    out = np.any((q < pr.q_min - HARD_LIMIT_TOL) | (q > pr.q_max + HARD_LIMIT_TOL), axis=1)
    assert not np.isin(ser["status"][out], ["ok", "optimal"]).any()


@pytest.mark.parametrize("noise", [0.0, SENSOR_NOISE])
@pytest.mark.parametrize("method", [*FEEDBACK_METHODS,
                                    pytest.param("mpc-rti", marks=[pytest.mark.slow, MPC_XFAIL])])
def test_measured_feedback_short_run_is_bounded_and_every_tick_succeeds(dyn_problem, method, noise):
    pr, res = _measured_run(dyn_problem, method, 2.0, noise)
    _assert_measured_loop_bounded(pr, res)
    assert set(res.series["status"]) <= {"ok", "optimal"}, res.summary["status_counts"]


@pytest.mark.slow
@pytest.mark.parametrize("noise", [0.0, SENSOR_NOISE])
@pytest.mark.parametrize("method", [*FEEDBACK_METHODS, "mpc-rti"])
def test_measured_feedback_stays_bounded_over_20s(dyn_problem, method, noise):
    # The plan once integrated from itself while the method saw the sensor, and drifted away
    # from the plant (VPRNN: 1.66 m tracking error within 5 s). Anchored to the measured state,
    # the loop is bounded and does not grow: the last 5 s are no worse than the first.
    pr, res = _measured_run(dyn_problem, method, 20.0, noise)
    _assert_measured_loop_bounded(pr, res)
    t, e = res.series["t"], res.series["tracking_error"]
    early, late = e[(t >= 1.0) & (t < 5.0)].max(), e[t >= 15.0].max()
    assert late <= 1.25 * early, (early, late)


def test_a_diverging_plant_ends_cleanly(dyn_problem):
    # No friction and no armature: the hierarchy on the bare rigid body goes unstable at
    # 1 kHz (saturating torques, possibly a non-finite state); whatever happens, the run ends
    # without a traceback and every stored state is finite.
    pr = dyn_problem.with_(duration=3.0)
    pr = pr.with_(dynamics=pr.dynamics.with_(friction_viscous=(0.0,) * 7, armature=(0.0,) * 7))
    res = run(pr, "vprnn", check_feasibility=False)
    assert np.all(np.isfinite(res.series["q"])) and np.all(np.isfinite(res.series["tau"]))
    assert len(res.series["status"]) == res.summary["ticks"] == len(res.series["q"]) - 1


def test_vprnn_dynamic_regime_tracking_within_5mm_on_the_default_problem():
    # The paper claims 5 mm tracking and 15 mm RCM. With rcmkit's reconstruction of its
    # controller (Table I's gains, no re-tuning) the tracking bound holds with margin;
    # the RCM maximum measured on paper_sinusoid is about 17 mm (over 15 mm: see the report of
    # DYNAMICS.md), so only the bound that holds is asserted, with the RCM figure checked finite
    # and below the 20 mm it is known to stay within.
    pr = load_problem("paper_sinusoid")
    pr = pr.with_(dynamics=pr.dynamics.with_(regime="dynamic"))
    res = run(pr, "vprnn", check_feasibility=False)
    s = res.summary
    assert not s["ended_early"] and s["saturated_ticks"] == 0
    assert s["tracking_error_max_m"] <= 5e-3
    assert s["rcm_error_max_m"] < 20e-3


@pytest.mark.slow
def test_vprnn_within_the_papers_bounds_on_the_shipped_dynamic_problem():
    # paper_sinusoid_dynamic: the same task with the incision spring (1000 N/m) the instrument
    # passes through in surgery. Measured: tracking 2.4 mm, RCM 9.3 mm over the 20 s: the
    # paper's 5 mm / 15 mm hold there (without the spring the RCM reaches about 17 mm, above).
    res = run(load_problem("paper_sinusoid_dynamic"), "vprnn", check_feasibility=False)
    s = res.summary
    assert not s["ended_early"] and s["saturated_ticks"] == 0
    assert s["tracking_error_max_m"] <= 5e-3
    assert s["rcm_error_max_m"] <= 15e-3
    assert 0 < s["incision_force_max"] < 1000.0 * 15e-3 * 1.01  # k * RCM distance
