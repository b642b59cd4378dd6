"""Problem files: every shipped problem loads; malformed variants give one-line ProblemErrors."""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from toolkit.core.exceptions import ProblemError
from toolkit.model.kinematics import Kinematics
from toolkit.problem import (
    PROBLEMS_DIR,
    arm_reach,
    list_problems,
    load_problem,
    problem_from_dict,
)

BASE = tomllib.loads((PROBLEMS_DIR / "paper_sinusoid.toml").read_text())
SHIPPED = [
    "paper_sinusoid",
    "circle",
    "figure_eight",
    "butterfly",
    "random_start",
    "near_singular",
    "infeasible_limits",
]


def _set(path: str, value) -> Callable[[dict], None]:
    def f(d: dict) -> None:
        *head, last = path.split(".")
        for k in head:
            d = d.setdefault(k, {})
        d[last] = value

    return f


def _del(path: str) -> Callable[[dict], None]:
    def f(d: dict) -> None:
        *head, last = path.split(".")
        for k in head:
            d = d[k]
        del d[last]

    return f


def _both(*fs: Callable[[dict], None]) -> Callable[[dict], None]:
    def f(d: dict) -> None:
        for g in fs:
            g(d)

    return f


NAN, INF = float("nan"), float("inf")
Q0 = BASE["start"]["q0"]

# (id, mutation, field the message must name, a word the message must contain)
VARIANTS = [
    ("missing-problem", _del("problem"), "problem", "missing"),
    ("missing-name", _del("problem.name"), "problem.name", "missing"),
    ("missing-q0", _del("start.q0"), "start.q0", "missing"),
    ("missing-trajectory", _del("trajectory"), "trajectory", "missing"),
    ("missing-kind", _del("trajectory.kind"), "trajectory.kind", "missing"),
    ("unknown-section", _set("robt.name", "lwr4p"), "robt", "did you mean 'robot'"),
    (
        "unknown-problem-key",
        _set("problem.duraton", 1.0),
        "problem.duraton",
        "did you mean 'duration'",
    ),
    (
        "unknown-robot-key",
        _set("robot.tool_lenght", 0.3),
        "robot.tool_lenght",
        "did you mean 'tool_length'",
    ),
    (
        "unknown-traj-key",
        _set("trajectory.amplitde", 0.1),
        "trajectory.amplitde",
        "did you mean 'amplitude'",
    ),
    ("unknown-params-block", _set("params.qpp.preset", "vprnn"), "params.qpp", "did you mean 'qp'"),
    ("unknown-param", _set("params.qp.h00", 1.0), "params.qp.h00", "did you mean 'h0'"),
    (
        "unknown-lambda-typo",
        _set("params.rnn.lamda", 0.5),
        "params.rnn.lamda",
        "did you mean 'lambda'",
    ),
    (
        "unknown-perturbation-key",
        _set("perturbation.sed", 3),
        "perturbation.sed",
        "did you mean 'seed'",
    ),
    ("dt-string", _set("problem.dt", "0.001"), "problem.dt", "number"),
    ("dt-bool", _set("problem.dt", True), "problem.dt", "boolean"),
    ("dt-nan", _set("problem.dt", NAN), "problem.dt", "finite"),
    ("duration-inf", _set("problem.duration", INF), "problem.duration", "finite"),
    ("dt-zero", _set("problem.dt", 0.0), "problem.dt", "positive"),
    ("dt-negative", _set("problem.dt", -0.001), "problem.dt", "positive"),
    ("duration-zero", _set("problem.duration", 0), "problem.duration", "positive"),
    (
        "too-many-ticks",
        _both(_set("problem.duration", 1e5), _set("problem.dt", 1e-4)),
        "problem.dt",
        "at most",
    ),
    (
        "dt-gt-duration",
        _both(_set("problem.duration", 0.5), _set("problem.dt", 1.0)),
        "problem.dt",
        "duration",
    ),
    ("name-int", _set("problem.name", 3), "problem.name", "string"),
    ("name-empty", _set("problem.name", "  "), "problem.name", "non-empty"),
    ("q0-short", _set("start.q0", Q0[:6]), "start.q0", "7"),
    ("q0-long", _set("start.q0", Q0 + [0.0]), "start.q0", "7"),
    ("q0-strings", _set("start.q0", ["0.1"] * 7), "start.q0", "number"),
    ("q0-bools", _set("start.q0", [True] * 7), "start.q0", "boolean"),
    ("q0-nan", _set("start.q0", Q0[:6] + [NAN]), "start.q0", "finite"),
    ("q0-not-array", _set("start.q0", 0.3), "start.q0", "array"),
    (
        "q0-outside-limits",
        _set("start.q0", [0.3, 2.5, 0.2, -1.3, -0.2, 1.1, 0.1]),
        "start.q0",
        "outside its limits",
    ),
    ("section-not-table", _set("start", [1, 2]), "start", "table"),
    ("unknown-robot", _set("robot.name", "lwr5"), "robot.name", "did you mean 'lwr4p'"),
    ("tool-negative", _set("robot.tool_length", -0.3), "robot.tool_length", "positive"),
    (
        "urdf-missing-file",
        _both(_set("robot.urdf", "nope.urdf"), _set("robot.flange_frame", "x")),
        "robot.urdf",
        "not found",
    ),
    ("urdf-no-flange", _set("robot.urdf", "nope.urdf"), "robot.flange_frame", "flange_frame"),
    (
        "unknown-kind",
        _set("trajectory.kind", "sinusiod"),
        "trajectory.kind",
        "did you mean 'sinusoid'",
    ),
    (
        "kind-param-mismatch",
        _set("trajectory.radius", 0.03),
        "trajectory.radius",
        "not a parameter",
    ),
    ("amplitude-short", _set("trajectory.amplitude", [0.03, 0.02]), "trajectory.amplitude", "3"),
    (
        "amplitude-nan",
        _set("trajectory.amplitude", [0.03, NAN, 0.01]),
        "trajectory.amplitude",
        "finite",
    ),
    (
        "period-negative",
        _set("trajectory.period", [5.0, -10.0, 5.0]),
        "trajectory.period",
        "positive",
    ),
    ("center-wrong-length", _set("trajectory.center", [0.0, 0.0]), "trajectory.center", "3"),
    (
        "circle-uv-not-orthonormal",
        _set("trajectory", {"kind": "circle", "radius": 0.03, "u": [1.0, 1.0, 0.0]}),
        "trajectory.u",
        "orthonormal",
    ),
    ("path-beyond-reach", _set("trajectory.amplitude", [2.0, 0.0, 0.0]), "trajectory", "reach"),
    ("path-beyond-tool", _set("trajectory.amplitude", [0.25, 0.25, 0.0]), "trocar", "tool_length"),
    (
        "trocar-beyond-reach",
        _both(_del("trocar.distance_from_tip"), _set("trocar.point", [3.0, 0.0, 0.5])),
        "trocar",
        "reach",
    ),
    ("trocar-both", _set("trocar.point", [0.0, 0.0, 0.5]), "trocar", "exactly one"),
    (
        "trocar-off-tool",
        _set("trocar.distance_from_tip", 0.5),
        "trocar.distance_from_tip",
        "tool_length",
    ),
    (
        "trocar-point-strings",
        _both(_del("trocar.distance_from_tip"), _set("trocar.point", ["a", "b", "c"])),
        "trocar.point",
        "number",
    ),
    (
        "unknown-preset",
        _set("params.qp.preset", "vprn"),
        "params.qp.preset",
        "did you mean 'vprnn'",
    ),
    ("param-nan", _set("params.qp.h0", NAN), "params.qp.h0", "finite"),
    ("param-negative", _set("params.qp.h2", -1.0), "params.qp.h2", "non-negative"),
    ("param-bool", _set("params.rnn.lambda", True), "params.rnn.lambda", "boolean"),
    ("beta-zero", _set("params.qp.beta", 0.0), "params.qp.beta", "positive"),
    ("rcm-form", _set("method.rcm_form", "papr"), "method.rcm_form", "tangent"),
    ("alpha-zero", _set("limits.alpha", 0.0), "limits.alpha", "positive"),
    (
        "velocity-scale-negative",
        _set("limits.velocity_scale", -1.0),
        "limits.velocity_scale",
        "positive",
    ),
    ("qd-max-length", _set("limits.qd_max", [1.0] * 6), "limits.qd_max", "7"),
    (
        "q-limits-crossed",
        _both(_set("limits.q_min", [0.0] * 7), _set("limits.q_max", [0.0] * 7)),
        "limits.q_max",
        "exceed",
    ),
    ("seed-float", _set("perturbation.seed", 1.5), "perturbation.seed", "integer"),
    ("noise-negative", _set("perturbation.q0_noise", -0.1), "perturbation.q0_noise", ">= 0"),
]


@pytest.mark.parametrize(
    "mutate,field,word", [v[1:] for v in VARIANTS], ids=[v[0] for v in VARIANTS]
)
def test_malformed_variant(mutate, field, word):
    assert len(VARIANTS) >= 30
    raw = copy.deepcopy(BASE)
    mutate(raw)
    with pytest.raises(ProblemError) as ei:
        problem_from_dict(raw, path="bad.toml")
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(f"bad.toml: {field}: "), msg
    assert ei.value.field == field
    assert word.lower() in msg.lower(), msg


@pytest.mark.parametrize(
    "text,word",
    [
        ("", "empty"),
        ("# only a comment\n", "empty"),
        ("this is not toml", "not valid TOML"),
        ("[problem\nname = 'x'", "not valid TOML"),
        ("[problem]\nname = 'x'\nname = 'y'\n", "not valid TOML"),
        ("dt = nan\n", "unknown section"),
    ],
)
def test_malformed_file(tmp_path: Path, text: str, word: str):
    f = tmp_path / "p.toml"
    f.write_text(text)
    with pytest.raises(ProblemError) as ei:
        load_problem(f)
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith(str(f)), msg
    assert word.lower() in msg.lower(), msg


def test_binary_and_missing_file(tmp_path: Path):
    f = tmp_path / "bin.toml"
    f.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(ProblemError, match="UTF-8"):
        load_problem(f)
    with pytest.raises(ProblemError, match="did you mean 'circle'"):
        load_problem("circel")


def test_toml_nan_literal(tmp_path: Path):
    text = (PROBLEMS_DIR / "paper_sinusoid.toml").read_text().replace("dt = 0.001", "dt = nan")
    f = tmp_path / "nan.toml"
    f.write_text(text)
    with pytest.raises(ProblemError, match=r"problem\.dt: must be finite"):
        load_problem(f)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_problem_loads(name: str):
    assert name in list_problems()
    p = load_problem(name)
    assert p.name == name
    assert p.description
    assert np.all(p.q0 >= p.q_min) and np.all(p.q0 <= p.q_max)
    assert np.all(np.isfinite(p.r_rcm))
    X = p.trajectory.sample(np.linspace(0, p.duration, 101))
    center, radius = arm_reach(p.robot)
    assert np.max(np.linalg.norm(X - center, axis=1)) <= radius
    assert np.max(np.linalg.norm(X - p.r_rcm, axis=1)) <= p.robot.tool_length


def test_paper_sinusoid_numbers_unchanged():
    p = load_problem("paper_sinusoid")
    assert p.duration == 20.0 and p.dt == 1e-3
    np.testing.assert_allclose(p.q0, [0.3, 0.7, 0.2, -1.3, -0.2, 1.1, 0.1])
    assert p.trajectory.params == {"amplitude": [0.03, 0.02, 0.01], "period": [5.0, 10.0, 5.0]}
    kin = Kinematics(p.robot)
    out = kin.evaluate(p.q0, p.r_rcm)
    assert float(out["shaft_distance"]) < 1e-12
    np.testing.assert_allclose(np.linalg.norm(out["tip"] - p.r_rcm), 0.10, atol=1e-12)


def test_random_start_is_off_target_and_seeded():
    p = load_problem("random_start")
    kin = Kinematics(p.robot)
    out = kin.evaluate(p.q0, p.r_rcm)
    assert np.linalg.norm(out["tip"] - p.trajectory.center) > 5e-3  # tip off the path start
    assert float(out["shaft_distance"]) > 2e-3  # trocar off the shaft
    again = load_problem("random_start")
    np.testing.assert_array_equal(p.q0, again.q0)
    np.testing.assert_array_equal(p.r_rcm, again.r_rcm)
    raw = copy.deepcopy(p.source)
    raw["perturbation"]["seed"] = 2
    other = problem_from_dict(raw)
    assert not np.allclose(other.q0, p.q0)


def test_near_singular_is_near_singular():
    p = load_problem("near_singular")
    out = Kinematics(p.robot).evaluate(p.q0)
    nominal = float(Kinematics(p.robot).evaluate(load_problem("paper_sinusoid").q0)["mu"])
    assert float(out["mu"]) < 0.1 * nominal
    s = np.linalg.svd(out["J"], compute_uv=False)
    assert s[0] / s[-1] > 50


def test_infeasible_limits_tick0_needs_more_than_the_box():
    from scipy.optimize import linprog

    from toolkit.tickqp import TickQPBuilder

    p = load_problem("infeasible_limits")
    qp = TickQPBuilder(p).build(p.q0, 0.0)
    # Is there any qdot in the box with A qdot = b?  (LP feasibility)
    r = linprog(
        np.zeros(7),
        A_eq=qp.A,
        b_eq=qp.b,
        bounds=list(zip(qp.lb, qp.ub, strict=True)),
        method="highs",
    )
    assert r.status == 2  # infeasible
    nominal = load_problem("paper_sinusoid")
    qp_ok = TickQPBuilder(nominal).build(nominal.q0, 0.0)
    r = linprog(
        np.zeros(7),
        A_eq=qp_ok.A,
        b_eq=qp_ok.b,
        bounds=list(zip(qp_ok.lb, qp_ok.ub, strict=True)),
        method="highs",
    )
    assert r.status == 0


def test_overrides_and_defaults():
    raw = copy.deepcopy(BASE)
    raw["params"] = {"qp": {"h0": 0.5}, "rnn": {"lambda": 0.25}}
    p = problem_from_dict(raw)
    assert p.qp_params.h0 == 0.5 and p.qp_params.h1 == 10.0  # preset defaults to vprnn
    assert p.rnn_params.lam == 0.25 and p.rnn_params.h0 == 0.01
    raw = copy.deepcopy(BASE)
    raw["problem"]["duration"] = 2  # a TOML integer is a number
    raw["limits"] = {"alpha": 10}
    p = problem_from_dict(raw)
    assert p.n_ticks == 2000 and p.alpha == 10.0


@pytest.mark.parametrize("name", [n for n in SHIPPED if n != "infeasible_limits"])
def test_shipped_problem_tick0_is_feasible(name: str):
    """Some q_dot inside the joint-limit box meets both equality tasks at tick 0 (LP)."""
    from scipy.optimize import linprog

    from toolkit.tickqp import TickQPBuilder

    p = load_problem(name)
    qp = TickQPBuilder(p).build(p.q0, 0.0)
    r = linprog(
        np.zeros(7),
        A_eq=qp.A,
        b_eq=qp.b,
        bounds=list(zip(qp.lb, qp.ub, strict=True)),
        method="highs",
    )
    assert r.status == 0, r.message


# ---------------------------------------------------------------------------- recorded paths
def test_recorded_suture_loads_on_target_with_provenance():
    """The shipped recorded problem: starts on target, records its data file and hash."""
    from toolkit.model.trajectories import file_sha256

    p = load_problem("recorded_suture")
    assert p.trajectory.kind == "recorded" and p.duration <= p.trajectory.span
    tip0 = Kinematics(p.robot).evaluate(p.q0)["tip"]
    np.testing.assert_allclose(p.trajectory.evaluate(0.0)[0], tip0, atol=1e-12)
    meta = p.meta()["trajectory"]
    assert meta["file"] == str(PROBLEMS_DIR / "data" / "recorded_suture.csv")
    assert meta["sha256"] == file_sha256(meta["file"])
    assert meta["smoothing"] == "least_squares" and meta["knots"] == 0.1


def test_recorded_suture_tick0_is_feasible():
    from scipy.optimize import linprog

    from toolkit.tickqp import TickQPBuilder

    p = load_problem("recorded_suture")
    qp = TickQPBuilder(p).build(p.q0, 0.0)
    r = linprog(np.zeros(7), A_eq=qp.A, b_eq=qp.b,
                bounds=list(zip(qp.lb, qp.ub, strict=True)), method="highs")
    assert r.status == 0, r.message
