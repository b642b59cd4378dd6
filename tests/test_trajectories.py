"""Trajectories: the recorded kind (file formats, B-spline fit, exact derivatives, validation).

Finite differences appear only here, as the independent check of the AD derivatives.
"""

from __future__ import annotations

import copy
import os
import tomllib
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from toolkit.core.exceptions import ProblemError
from toolkit.core.files import file_sha256
from toolkit.model.trajectories import Trajectory, fit_spline, knot_grid, read_samples
from toolkit.problem import PROBLEMS_DIR, load_problem, problem_from_dict

BASE = tomllib.loads((PROBLEMS_DIR / "paper_sinusoid.toml").read_text())
TIP0 = problem_from_dict(copy.deepcopy(BASE)).trajectory.center  # the sinusoid starts at the tip
CIRCLE = Trajectory("circle", TIP0, {"radius": 0.02, "period": 4.0})


def _write_csv(path: Path, t: np.ndarray, xyz: np.ndarray, header: str = "t,x,y,z") -> Path:
    rows = [header] + [",".join(repr(float(v)) for v in (ti, *x)) for ti, x in zip(t, xyz, strict=True)]
    path.write_text("# test data\n" + "\n".join(rows) + "\n")
    return path


def _circle_file(tmp_path: Path, rate: float = 100.0, duration: float = 4.0) -> Path:
    t = np.arange(int(round(duration * rate)) + 1) / rate
    return _write_csv(tmp_path / "circle.csv", t, CIRCLE.sample(t))


def _raw(file: str | Path, duration: float = 2.0, **traj) -> dict:
    raw = copy.deepcopy(BASE)
    raw["problem"]["duration"] = duration
    raw["trajectory"] = {"kind": "recorded", "file": str(file), **traj}
    return raw


# ---------------------------------------------------------------------------- derivatives
@pytest.mark.parametrize("smoothing,knots", [("interpolate", None), ("least_squares", 0.25)])
def test_spline_derivatives_match_finite_differences(tmp_path, smoothing, knots):
    """Xd and Xdd (AD through the B-spline) against central differences of X and Xd."""
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.02, 0.06, 80))  # irregular sampling
    xyz = np.column_stack([np.sin(t), np.cos(2 * t), t**2 / 10]) * 0.01 + rng.normal(0, 1e-4, (80, 3))
    f = _write_csv(tmp_path / "irregular.csv", t, xyz)
    raw = _raw(f, duration=2.0, smoothing=smoothing, rotation=[[0, 0, 1], [1, 0, 0], [0, 1, 0]],
               scale=2.0)
    if knots:
        raw["trajectory"]["knots"] = knots
    tr = problem_from_dict(raw).trajectory
    h = 1e-6
    for tk in np.linspace(0.01, 1.99, 37):
        X, Xd, Xdd = tr.evaluate(tk)
        Xp, Xdp, _ = tr.evaluate(tk + h)
        Xm, Xdm, _ = tr.evaluate(tk - h)
        np.testing.assert_allclose(Xd, (Xp - Xm) / (2 * h), atol=1e-7, rtol=1e-6)
        np.testing.assert_allclose(Xdd, (Xdp - Xdm) / (2 * h), atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("sym", [ca.SX, ca.MX])
def test_spline_differentiates_with_sx_and_mx_time(sym):
    t = np.linspace(0.0, 1.0, 11)
    S = fit_spline(t, np.column_stack([t**3, t, 1 + 0 * t]))
    ts = sym.sym("t")
    x = S(ts)
    F = ca.Function("F", [ts], [x, ca.jacobian(x, ts), ca.jacobian(ca.jacobian(x, ts), ts)])
    X, Xd, Xdd = (np.asarray(v).ravel() for v in F(0.37))
    # a cubic is reproduced exactly by the not-a-knot cubic spline
    np.testing.assert_allclose(X, [0.37**3, 0.37, 1.0], atol=1e-12)
    np.testing.assert_allclose(Xd, [3 * 0.37**2, 1.0, 0.0], atol=1e-10)
    np.testing.assert_allclose(Xdd, [6 * 0.37, 0.0, 0.0], atol=1e-8)


def test_least_squares_removes_noise_and_is_least_squares():
    rng = np.random.default_rng(1)
    t = np.linspace(0.0, 4.0, 401)
    clean = np.column_stack([np.sin(t), np.cos(t), 0 * t])
    S = fit_spline(t, clean + rng.normal(0, 1e-3, clean.shape), "least_squares", 0.2)
    fit = np.asarray(S.map(t.size)(t.reshape(1, -1))).T
    assert np.max(np.abs(fit - clean)) < 1.5e-3 and np.sqrt(np.mean((fit - clean) ** 2)) < 5e-4
    assert knot_grid(t, 0.2).size == 21
    with pytest.raises(ValueError, match="too fine"):
        fit_spline(t[::100], clean[::100], "least_squares", 0.5)  # 5 samples, 9 knots


# ---------------------------------------------------------------------------- analytic reference
def test_recorded_circle_reproduces_the_analytic_circle(tmp_path):
    """A circle (r = 2 cm, T = 4 s) sampled at 100 Hz, re-fitted: X, Xd, Xdd agree.

    Stated tolerances (cubic interpolation at h = 10 ms, errors O(h^4), O(h^3), O(h^2),
    worst at the not-a-knot ends): 1e-8 m, 1e-6 m/s, 1e-3 m/s^2 (|Xdd| = 0.049 m/s^2).
    """
    f = _circle_file(tmp_path)
    tr = problem_from_dict(_raw(f, duration=4.0, placement="absolute")).trajectory
    np.testing.assert_allclose(tr.center, TIP0, atol=1e-15)
    for tk in np.linspace(0.0, 4.0, 401):
        for got, want, tol in zip(tr.evaluate(tk), CIRCLE.evaluate(tk), (1e-8, 1e-6, 1e-3),
                                  strict=True):
            assert np.max(np.abs(got - want)) < tol, (tk, got, want)
    # away from the ends the acceleration is much better
    mid = np.linspace(0.5, 3.5, 61)
    err = max(np.max(np.abs(tr.evaluate(tk)[2] - CIRCLE.evaluate(tk)[2])) for tk in mid)
    assert err < 1e-5
    assert tr.max_acceleration(4.0) == pytest.approx(CIRCLE.max_acceleration(4.0), rel=1e-2)


def test_transform_scale_rotation_offset_and_placement(tmp_path):
    t = np.linspace(0.0, 3.0, 31)
    mm = np.column_stack([10 * t, 5 * t**2, 1 + 0 * t])  # millimetres, not starting at 0
    f = _write_csv(tmp_path / "mm.csv", t, mm)
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    off = [0.001, -0.002, 0.003]
    want = 1e-3 * mm @ R.T  # (n, 3)
    start = problem_from_dict(_raw(f, scale=1e-3, rotation=R.tolist(), offset=off)).trajectory
    np.testing.assert_allclose(start.sample(t[:21]), TIP0 + off + want[:21] - want[0], atol=1e-12)
    off_abs = (TIP0 - want[0] + off).tolist()  # keep the absolute path reachable
    absolute = problem_from_dict(_raw(f, scale=1e-3, rotation=R.tolist(), offset=off_abs,
                                      placement="absolute")).trajectory
    np.testing.assert_allclose(absolute.sample(t[:21]), want[:21] + off_abs, atol=1e-12)


def test_npz_formats(tmp_path):
    t = np.linspace(0.0, 3.0, 31)
    xyz = np.column_stack([t, t**2, t**3]) * 1e-3
    np.savez(tmp_path / "a.npz", t=t, xyz=xyz)
    np.savez(tmp_path / "b.npz", t=t, x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2])
    for name in ("a.npz", "b.npz"):
        tt, xx = read_samples(tmp_path / name)
        np.testing.assert_array_equal(tt, t)
        np.testing.assert_array_equal(xx, xyz)
        tr = problem_from_dict(_raw(tmp_path / name)).trajectory
        np.testing.assert_allclose(tr.sample(t[:11]), TIP0 + xyz[:11], atol=1e-14)


# ---------------------------------------------------------------------------- provenance
def test_meta_records_absolute_file_and_sha256_and_detects_changes(tmp_path):
    f = _circle_file(tmp_path)
    p = problem_from_dict(_raw(f, duration=1.0), path=str(tmp_path / "p.toml"))
    meta = p.meta()["trajectory"]
    assert meta["kind"] == "recorded" and Path(meta["file"]).is_absolute()
    assert meta["file"] == str(f.resolve()) and meta["sha256"] == file_sha256(f)
    f.write_text(f.read_text().replace("# test data", "# changed"))
    with pytest.raises(ProblemError, match="changed since"):
        Trajectory("recorded", np.zeros(3), p.trajectory.params)


def test_times_past_the_recording_are_refused(tmp_path):
    p = problem_from_dict(_raw(_circle_file(tmp_path, duration=2.0), duration=2.0))
    tr = p.trajectory
    assert tr.span == pytest.approx(2.0)
    tr.sample(p.times())  # the whole horizon is fine
    with pytest.raises(ProblemError, match="past the end") as ei:
        tr.sample(np.array([0.0, 2.5]))
    assert ei.value.field == "problem.duration"
    with pytest.raises(ProblemError, match="past the end"):
        tr.max_acceleration(3.0)


def test_relative_path_is_relative_to_the_problem_file(tmp_path, monkeypatch):
    (tmp_path / "data").mkdir()
    _circle_file(tmp_path / "data")
    text = (PROBLEMS_DIR / "recorded_suture.toml").read_text()
    text = text.replace('file = "data/recorded_suture.csv"', 'file = "data/circle.csv"')
    text = text.replace('smoothing = "least_squares"\nknots = 0.1\n', "")
    text = text.replace("duration = 20.0", "duration = 4.0")
    (tmp_path / "p.toml").write_text(text)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    p = load_problem(str(tmp_path / "p.toml"))
    assert p.trajectory.params["file"] == str((tmp_path / "data" / "circle.csv").resolve())
    # the shipped problem too, from a foreign working directory
    q = load_problem(str(PROBLEMS_DIR / "recorded_suture.toml"))
    assert Path(q.trajectory.params["file"]) == PROBLEMS_DIR / "data" / "recorded_suture.csv"
    assert os.getcwd() == str(elsewhere)


def test_shipped_data_is_generated_and_reproducible(tmp_path):
    """The CSV is labelled synthetic and the generator remakes it byte for byte."""
    import importlib.util

    csv = PROBLEMS_DIR / "data" / "recorded_suture.csv"
    assert "GENERATED, SYNTHETIC" in csv.read_text().splitlines()[0]
    assert "GENERATED" in load_problem("problems/recorded_suture.toml").description
    spec = importlib.util.spec_from_file_location(
        "make_recorded_suture", PROBLEMS_DIR / "data" / "make_recorded_suture.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.OUT = tmp_path / "again.csv"
    mod.main()
    assert mod.OUT.read_bytes() == csv.read_bytes()


# ---------------------------------------------------------------------------- validation
def _bad_files(tmp: Path) -> dict[str, Path]:
    t = np.linspace(0.0, 3.0, 31)
    xyz = np.zeros((31, 3))
    files = {
        "missing": tmp / "nope.csv",
        "format": _write_csv(tmp / "x.txt", t, xyz),
        "header": _write_csv(tmp / "h.csv", t, xyz, header="t,x,y,w"),
        "row": tmp / "row.csv",
        "empty": tmp / "empty.csv",
        "nonfinite": _write_csv(tmp / "nan.csv", t, np.where(t[:, None] == 1.0, np.nan, xyz)),
        "monotonic": _write_csv(tmp / "mono.csv", np.r_[t[:10], t[9], t[11:]], xyz),
        "few": _write_csv(tmp / "few.csv", t[:3], xyz[:3]),
        "npz-keys": tmp / "k.npz",
        "npz-shape": tmp / "s.npz",
        "npz-corrupt": tmp / "c.npz",
    }
    files["row"].write_text("t,x,y,z\n0,0,0,0\n1,0,zero,0\n")
    files["empty"].write_text("# nothing\n")
    np.savez(files["npz-keys"], time=t, xyz=xyz)
    np.savez(files["npz-shape"], t=t, xyz=xyz[:, :2])
    files["npz-corrupt"].write_bytes(b"PK\x03\x04 not really a zip")
    return files


FILE_ERRORS = [
    ("missing", "no such file"),
    ("format", "unknown format"),
    ("header", "lacks column(s) z"),
    ("row", "line 3"),
    ("empty", "empty"),
    ("nonfinite", "not finite"),
    ("monotonic", "strictly increasing"),
    ("few", "at least 4"),
    ("npz-keys", "no array 't'"),
    ("npz-shape", "xyz (n, 3)"),
    ("npz-corrupt", "readable .npz"),
]


@pytest.mark.parametrize("which,word", FILE_ERRORS, ids=[e[0] for e in FILE_ERRORS])
def test_bad_file_gives_one_line_problem_error(tmp_path, which, word):
    f = _bad_files(tmp_path)[which]
    with pytest.raises(ProblemError) as ei:
        problem_from_dict(_raw(f), path="bad.toml")
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith("bad.toml: trajectory.file: "), msg
    assert ei.value.field == "trajectory.file"
    assert f.name in msg and word in msg, msg


ROT_BAD = [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
ROT_MIRROR = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]
OPTION_ERRORS = [
    ("no-file", {"file": None}, "trajectory.file", "required"),
    ("duration", {"duration": 5.0}, "trajectory.file", "shorter than problem.duration"),
    ("smoothing", {"smoothing": "spline"}, "trajectory.smoothing", "allowed: interpolate"),
    ("knots-missing", {"smoothing": "least_squares"}, "trajectory.knots", "needs knots"),
    ("knots-unused", {"knots": 0.1}, "trajectory.knots", "only used with"),
    ("knots-negative", {"smoothing": "least_squares", "knots": -0.1}, "trajectory.knots",
     "positive"),
    ("knots-coarse", {"smoothing": "least_squares", "knots": 2.0}, "trajectory.knots",
     "at least 4"),
    ("scale", {"scale": 0.0}, "trajectory.scale", "positive"),
    ("scale-type", {"scale": "mm"}, "trajectory.scale", "number"),
    ("rotation-shape", {"rotation": [1.0, 0.0, 0.0]}, "trajectory.rotation", "3 rows"),
    ("rotation-row", {"rotation": [[1.0, 0.0], [0, 1, 0], [0, 0, 1]]}, "trajectory.rotation",
     "row 0"),
    ("rotation-skew", {"rotation": ROT_BAD}, "trajectory.rotation", "R R^T = I"),
    ("rotation-mirror", {"rotation": ROT_MIRROR}, "trajectory.rotation", "det = -1"),
    ("offset", {"offset": [0.0, 0.0]}, "trajectory.offset", "3 numbers"),
    ("offset-nan", {"offset": [0.0, float("nan"), 0.0]}, "trajectory.offset", "finite"),
    ("placement", {"placement": "world"}, "trajectory.placement", "allowed: start, absolute"),
    ("center-absolute", {"placement": "absolute", "center": [0.0, 0.0, 0.5]},
     "trajectory.center", "absolute"),
    ("radius-on-recorded", {"radius": 0.01}, "trajectory.radius", "not a parameter"),
]


@pytest.mark.parametrize("case,change,field,word", OPTION_ERRORS, ids=[e[0] for e in OPTION_ERRORS])
def test_bad_option_gives_one_line_problem_error(tmp_path, case, change, field, word):
    f = _circle_file(tmp_path, duration=3.0)
    change = dict(change)
    duration = change.pop("duration", 2.0)
    raw = _raw(f, duration=duration, **{k: v for k, v in change.items() if v is not None})
    for k, v in change.items():
        if v is None:
            del raw["trajectory"][k]
    with pytest.raises(ProblemError) as ei:
        problem_from_dict(raw, path="bad.toml")
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith(f"bad.toml: {field}: "), msg
    assert ei.value.field == field
    assert word in msg, msg


def test_recorded_keys_on_other_kinds_are_rejected():
    raw = copy.deepcopy(BASE)
    raw["trajectory"]["file"] = "x.csv"
    with pytest.raises(ProblemError, match="not a parameter of kind 'sinusoid'") as ei:
        problem_from_dict(raw)
    assert ei.value.field == "trajectory.file"


def test_unreachable_recording_is_refused_at_load(tmp_path):
    t = np.linspace(0.0, 3.0, 31)
    f = _write_csv(tmp_path / "far.csv", t, np.column_stack([t, 0 * t, 0 * t]))  # 1 m/s in x
    with pytest.raises(ProblemError, match="from the trocar|beyond its reach") as ei:
        problem_from_dict(_raw(f), path="bad.toml")
    assert ei.value.field in ("trocar", "trajectory")


# ---------------------------------------------------------------------------- closed loop
def test_short_recorded_run_stays_within_bounds():
    """vprnn on the shipped recorded problem for 0.5 s: tracking <= 5 mm, RCM <= 15 mm."""
    from toolkit.sim.loop import run

    p = load_problem("problems/recorded_suture.toml").with_(duration=0.5)
    s = run(p, "vprnn").summary
    assert s["tracking_error_max_m"] <= 5e-3 and s["rcm_error_max_m"] <= 15e-3, s
    assert s["tracking_error_max_m"] <= 1e-4, s  # in fact tens of micrometres
    assert set(s["status_counts"]) <= {"ok", "optimal"}


def test_recorded_trajectory_without_file_is_a_problem_error():
    with pytest.raises(ProblemError, match="needs params") as ei:
        Trajectory("recorded", np.zeros(3), {})
    assert ei.value.field == "trajectory.file"
