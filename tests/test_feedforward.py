"""The dynamic regime's model feed-forward (``[dynamics] feedforward``): the law's extra terms
checked against Pinocchio's CRBA and Coriolis matrix, the loop's reference acceleration, the
default law unchanged, the controller's (scaled) model, validation and the run's meta."""

from __future__ import annotations

import copy

import numpy as np
import pinocchio as pin
import pytest

from toolkit.apps.cli import main
from toolkit.core.exceptions import DynamicsError, ProblemError
from toolkit.model.rigid_body import DEFAULT_FRICTION_VISCOUS
from toolkit.model.robot import lwr4p
from toolkit.problem import load_problem, problem_from_dict
from toolkit.sim.dynamics import Disturbances, PlantConfig, build_setup
from toolkit.sim.dynamics.loop import FEEDFORWARD_ACCEL_MAX
from toolkit.sim.loop import run

SETTINGS = ("none", "rigid-body", "rigid-body+friction")


def _short(feedforward: str | None, duration: float = 1.5):
    pr = load_problem("paper_sinusoid")
    d = pr.dynamics.with_(regime="dynamic")
    if feedforward is not None:
        d = d.with_(feedforward=feedforward)
    return pr.with_(duration=duration, dynamics=d)


@pytest.fixture(scope="module")
def runs():
    """vprnn on a 1.5 s paper_sinusoid in the dynamic regime, no disturbances, per setting
    (key None: the problem's defaults, feedforward not given)."""
    return {ff: run(_short(ff), "vprnn", check_feasibility=False) for ff in (None, *SETTINGS)}


def _M(model, q):
    data = model.createData()
    M = pin.crba(model, data, q).copy()
    return np.triu(M) + np.triu(M, 1).T


def _coriolis(model, q, v):
    return pin.computeCoriolisMatrix(model, model.createData(), q, v) @ v


@pytest.fixture(scope="module")
def robot():
    return lwr4p()


def _state(seed: int = 0):
    rng = np.random.default_rng(seed)
    q = np.array([0.3, 0.7, 0.2, -1.3, -0.2, 1.1, 0.1]) + 0.2 * rng.standard_normal(7)
    return (q, rng.standard_normal(7), q + 0.01 * rng.standard_normal(7), rng.standard_normal(7),
            5.0 * rng.standard_normal(7))


@pytest.mark.parametrize("mode", ["hierarchy", "joint-impedance"])
def test_the_feedforward_adds_M_qdd_plus_C_qd_and_the_assumed_friction_unprojected(robot, mode):
    # The difference of the laws at one state is exactly M(q) qdd_ref + C(q, qdot) qdot (and
    # + F_v qdot_ref): joint-space terms added after the hierarchy, not projected.
    r_rcm = np.array([0.4, 0.1, 0.5])
    q, v, q_ref, qd_ref, qdd_ref = _state()
    fv = np.array([0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.15])
    tau = {}
    for ff in SETTINGS:
        s = build_setup(robot, r_rcm, mode=mode, config=PlantConfig(friction_viscous=tuple(fv)),
                        feedforward=ff)
        tau[ff] = s.controller.torque(q, v, q_ref, qd_ref, qdd_ref)
    model = s.controller.model
    expected = _M(model, q) @ qdd_ref + _coriolis(model, q, v)
    assert np.abs(expected).max() > 1.0  # the check is not trivially small
    np.testing.assert_allclose(tau["rigid-body"] - tau["none"], expected, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(tau["rigid-body+friction"] - tau["rigid-body"], fv * qd_ref,
                               rtol=1e-9, atol=1e-12)


def test_under_model_mismatch_the_feedforward_uses_the_controllers_scaled_model(robot):
    r_rcm = np.array([0.4, 0.1, 0.5])
    q, v, q_ref, qd_ref, qdd_ref = _state(1)
    scale = 1.4
    diff = {}
    for ms in (1.0, scale):
        none = build_setup(robot, r_rcm, disturbances=Disturbances(mass_scale=ms))
        rb = build_setup(robot, r_rcm, disturbances=Disturbances(mass_scale=ms), feedforward="rigid-body")
        diff[ms] = (rb.controller.torque(q, v, q_ref, qd_ref, qdd_ref)
                    - none.controller.torque(q, v, q_ref, qd_ref, qdd_ref))
    # The scaled model built here by hand: every link inertia times `scale`, armature kept.
    nominal = pin.Model(rb.nominal.model)
    scaled = pin.Model(nominal)
    for j in range(1, scaled.njoints):
        Y = scaled.inertias[j]
        scaled.inertias[j] = pin.Inertia(Y.mass * scale, Y.lever.copy(), Y.inertia * scale)
    want = _M(scaled, q) @ qdd_ref + _coriolis(scaled, q, v)
    nominal_ff = _M(nominal, q) @ qdd_ref + _coriolis(nominal, q, v)
    np.testing.assert_allclose(diff[scale], want, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(diff[1.0], nominal_ff, rtol=1e-9, atol=1e-9)
    assert np.abs(want - nominal_ff).max() > 0.1  # the two models differ measurably here
    assert rb.plant.dyn.mass_scale == 1.0 and rb.controller.dyn.mass_scale == scale


def test_default_law_is_the_gravity_law_unchanged(runs):
    # No feedforward key and feedforward = "none" give the same torques bit for bit, and in
    # joint-impedance mode the torque is the explicit old law g(q) + K (q_ref - q) + D (qd_ref - qd).
    a, b = runs[None], runs["none"]
    assert np.array_equal(a.series["tau_cmd"], b.series["tau_cmd"])
    assert np.array_equal(a.series["q"], b.series["q"])
    robot = lwr4p()
    s = build_setup(robot, np.array([0.4, 0.1, 0.5]), mode="joint-impedance")
    c = s.controller
    q, v, q_ref, qd_ref, qdd_ref = _state(2)
    data = c.model.createData()
    old = pin.computeGeneralizedGravity(c.model, data, q) + (c.K_N2 * (q_ref - q)
                                                             + c.K_D2 * (qd_ref - v))
    assert np.array_equal(c.torque(q, v, q_ref, qd_ref), old)
    assert np.array_equal(c.torque(q, v, q_ref, qd_ref, qdd_ref), old)  # qdd ignored under "none"


def _fed_acceleration(qdot0, qd_ref, dt, a_max):
    """The feed-forward's reference acceleration, written out from the law's statement:
    qddot(k) = clip((qdot_ref(k) - qdot_ff(k-1)) / dt, +-a_max), qdot_ff(k) = qdot_ref(k)
    where the jump was not clipped, qdot_ff(k-1) + dt qddot(k) where it was; qdot_ff(-1) = qdot(0)."""
    out, prev = np.empty_like(qd_ref), np.array(qdot0, dtype=float)
    for k, x in enumerate(qd_ref):
        a = (x - prev) / dt
        clipped = np.abs(x - prev) > a_max * dt
        a = np.where(clipped, np.sign(a) * a_max, a)
        prev = np.where(clipped, prev + a * dt, x)
        out[k] = a
    return out


def test_the_loop_feeds_the_per_tick_jump_of_the_command(runs):
    # Recompute every tick's command of the rigid-body+friction run from its own stored series:
    # the "none" law at the stored state, plus M qdd_ref + C(q, qdot) qdot + F_v qdot_ref with
    # qdd_ref the per-tick jump of the command, rate-limited at FEEDFORWARD_ACCEL_MAX.
    res = runs["rigid-body+friction"]
    s = res.series
    pr = _short("none")
    setup = build_setup(pr.robot, pr.r_rcm, rcm_form=pr.rcm_form, gains=pr.compliance)
    c = setup.controller
    dt = pr.dt
    qd_ref = s["qdot_ref"]
    assert res.meta["dynamics"]["feedforward_accel_max"] == FEEDFORWARD_ACCEL_MAX
    qdd = _fed_acceleration(s["qdot"][0], qd_ref, dt, FEEDFORWARD_ACCEL_MAX)
    plain = np.diff(np.vstack([s["qdot"][:1], qd_ref]), axis=0) / dt
    # VPRNN's start from rest is a step (its network converges within a few ticks): limited
    # there, the plain per-tick jump once the command is smooth
    assert np.abs(plain[1]).max() > 5 * FEEDFORWARD_ACCEL_MAX
    np.testing.assert_allclose(np.abs(qdd[1]).max(), FEEDFORWARD_ACCEL_MAX)
    np.testing.assert_array_equal(qdd[200:], plain[200:])
    fv = np.asarray(DEFAULT_FRICTION_VISCOUS)
    err = 0.0
    for k in list(range(12)) + list(range(200, len(qd_ref), 97)):
        q, v = s["q"][k], s["qdot"][k]
        want = (c.torque(q, v, s["q_ref"][k], qd_ref[k]) + _M(c.model, q) @ qdd[k]
                + _coriolis(c.model, q, v) + fv * qd_ref[k])
        err = max(err, np.abs(want - s["tau_cmd"][k]).max())
    assert err < 1e-8


def test_rigid_body_and_friction_feedforward_makes_the_plant_follow_the_plan(runs):
    # After the start (whose step is fed forward at a bounded rate, so the plant lags its plan
    # for a few tens of ms) the plant follows the plan.
    s = runs["rigid-body+friction"].summary
    ser = runs["rigid-body+friction"].series
    assert not s["ended_early"] and s["saturated_ticks"] == 0
    assert s["tracking_error_max_after_1s_m"] < 0.05e-3 and s["rcm_error_max_after_1s_m"] < 0.1e-3
    assert s["tracking_error_max_m"] < 1e-3 and s["rcm_error_max_m"] < 0.3e-3
    after = ser["t"] > 1.0
    assert np.abs(ser["q"] - ser["q_ref"])[after].max() < 2e-3
    base = runs["none"].series
    # Without the feed-forward the plant leaves the plan by far more (0.32 rad over 20 s).
    assert np.abs(base["q"] - base["q_ref"]).max() > 10 * np.abs(ser["q"] - ser["q_ref"]).max()
    assert runs["none"].summary["rcm_error_max_m"] > 2e-3


def test_a_first_command_away_from_rest_is_fed_forward_too():
    # nullspace's first command is far from the plant's initial rest (|qdot_ref(0)| ~ 0.6
    # rad/s): with qdot_ref(-1) = qdot(0) that step is fed forward (at the bounded rate), and
    # the plant follows this plan as closely as VPRNN's once the start is over.
    pr = _short("rigid-body+friction")
    res = run(pr, "nullspace", check_feasibility=False)
    ser, s = res.series, res.summary
    assert np.abs(ser["qdot_ref"][0] - ser["qdot"][0]).max() > 0.3
    assert not s["ended_early"] and s["saturated_ticks"] == 0
    after = ser["t"] > 1.0
    assert np.abs(ser["q"] - ser["q_ref"])[after].max() < 2e-3
    assert s["tracking_error_max_after_1s_m"] < 0.05e-3 and s["rcm_error_max_after_1s_m"] < 0.1e-3
    # without the feed-forward of that step the plan is left far behind (0.12 rad over 20 s)
    none = run(_short("none"), "nullspace", check_feasibility=False).series
    assert np.abs(none["q"] - none["q_ref"])[none["t"] > 1.0].max() > 20 * np.abs(
        ser["q"] - ser["q_ref"])[after].max()


@pytest.mark.parametrize("feedforward", SETTINGS)
def test_torques_stay_within_limits_from_the_first_tick(feedforward):
    # The start of the shipped incision problem: a one-tick feed-forward of the start step
    # commanded up to 0.97 of an effort limit in the first ticks (against 0.22 later).
    from toolkit.model.rigid_body import effort_limits

    pr = load_problem("paper_sinusoid_dynamic", {"problem.duration": 0.5,
                                                 "dynamics.feedforward": feedforward})
    tau_max = effort_limits(pr.robot)
    for method in ("vprnn", "nullspace"):
        res = run(pr, method, check_feasibility=False)
        ser = res.series
        ratio = np.abs(ser["tau_cmd"]) / tau_max
        assert ratio.max() <= 1.0 and not ser["saturated"].any(), (method, ratio.max())
        t = ser["t"][:-1]
        start, later = ratio[t < 0.05].max(), ratio[t >= 0.05].max()
        assert start <= 2.0 * later, (method, start, later)


def test_rigid_body_feedforward_lowers_the_rcm_maximum(runs):
    rb, none = runs["rigid-body"].summary, runs["none"].summary
    assert not rb["ended_early"]
    assert rb["rcm_error_max_m"] < 0.8 * none["rcm_error_max_m"]
    assert rb["tracking_error_max_m"] < none["tracking_error_max_m"]


def test_meta_records_the_feedforward(runs, tmp_path):
    from toolkit.core.runfile import load_series

    for ff in SETTINGS:
        meta = runs[ff].meta
        assert meta["dynamics"]["feedforward"] == ff
        assert meta["dynamics"]["controller"]["feedforward"] == ff
        assert meta["problem"]["dynamics"]["feedforward"] == ff
    c = runs["rigid-body+friction"].meta["dynamics"]["controller"]
    assert c["friction_viscous_assumed"] == list(DEFAULT_FRICTION_VISCOUS)
    assert "qdot_ref(k-1)" in c["feedforward_law"]
    path = tmp_path / "r.npz"
    runs["rigid-body"].save(path)
    series, meta, _ = load_series(path)
    assert meta["dynamics"]["feedforward"] == "rigid-body"
    assert np.array_equal(series["tau"], runs["rigid-body"].series["tau"])  # tau: the applied torque


def test_bad_feedforward_is_refused_in_one_line():
    raw = copy.deepcopy(load_problem("paper_sinusoid_dynamic").source)
    raw["dynamics"]["feedforward"] = "rigid_body"
    with pytest.raises(ProblemError) as e:
        problem_from_dict(raw, "x.toml")
    msg = str(e.value)
    assert "\n" not in msg and "dynamics.feedforward" in msg
    assert "did you mean 'rigid-body'" in msg and "allowed: none, rigid-body, rigid-body+friction" in msg
    with pytest.raises(DynamicsError, match="unknown feed-forward 'inertia'"):
        build_setup(lwr4p(), np.array([0.4, 0.1, 0.5]), feedforward="inertia")


@pytest.mark.parametrize("command", ["run", "compare"])
def test_cli_bad_feedforward_exits_2_with_one_line(command, capsys):
    rc = main([command, "paper_sinusoid", "--regime", "dynamic", "--duration", "0.05",
               "--set", "dynamics.feedforward=rigid"])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err
    assert lines[0].startswith("rcmkit: error: ") and "dynamics.feedforward" in lines[0]


def test_cli_set_feedforward_runs(tmp_path, capsys):
    from toolkit.core.runfile import load_series

    out = tmp_path / "r.npz"
    assert main(["run", "paper_sinusoid", "--regime", "dynamic", "--duration", "0.05", "--json",
                 "--set", "dynamics.feedforward=rigid-body+friction", "--out", str(out)]) == 0
    capsys.readouterr()
    assert load_series(out)[1]["dynamics"]["feedforward"] == "rigid-body+friction"
    assert main(["compare", "paper_sinusoid", "--regime", "dynamic", "--duration", "0.05",
                 "--methods", "vprnn,nullspace", "--set", "dynamics.feedforward=rigid-body",
                 "--csv", str(tmp_path / "c.csv")]) == 0
    capsys.readouterr()
