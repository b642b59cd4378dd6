"""Hostile inputs on the problem side: each attack reproduced, then refused with one line.

Huge gains, file names built from a robot's name, oversized or binary samples files, zip
bombs, sparse giant files, XML entities, and the wording of the messages (plain numbers,
lines as the file shows them, the column at fault, a lock hint inside the limits, one line
whatever the value).
"""

from __future__ import annotations

import copy
import hashlib
import math
import os
import subprocess
import sys
import tracemalloc
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

from toolkit.apps.cli import main
from toolkit.core.exceptions import DynamicsError, ProblemError, RobotError
from toolkit.core.files import HASH_CHUNK, file_sha256, safe_file_name
from toolkit.model import samples
from toolkit.model.rigid_body import build_dynamics_model
from toolkit.model.robot import load_robot, lwr4p_urdf_path
from toolkit.problem import PROBLEMS_DIR, apply_overrides, bounds, load_problem, problem_from_dict
from toolkit.problem.schema import ProblemFile

GOOD = PROBLEMS_DIR / "paper_sinusoid.toml"
BASE = load_problem("paper_sinusoid").source


def _one_line(rc: int, err: str, *words: str) -> str:
    """The single stderr line of a refused command (exit 2), holding every word."""
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("rcmkit: error: ") and "Traceback" not in err
    for w in words:
        assert w in lines[0], lines[0]
    assert "np." not in lines[0], lines[0]
    return lines[0]


def _refused(raw: dict, fld: str, *words: str) -> str:
    with pytest.raises(ProblemError) as ei:
        problem_from_dict(raw, path="p.toml")
    msg = str(ei.value)
    assert "\n" not in msg and ei.value.field == fld, msg
    assert msg.startswith(f"p.toml: {fld}: "), msg
    for w in words:
        assert w in msg, msg
    assert "np." not in msg, msg
    return msg


def _sparse(path: Path, size: int) -> Path:
    with open(path, "wb") as f:
        f.truncate(size)
    return path


# ---------------------------------------------------------------------------- gains
GAINS = ["params.qp.h0", "params.qp.h1", "params.qp.h2", "params.qp.h3", "params.qp.k1",
         "params.qp.k2", "params.qp.beta", "params.rnn.h0", "params.rnn.k1", "params.rnn.lambda"]


@pytest.mark.parametrize("key", GAINS)
def test_huge_gain_refused_at_load(key):
    # h0 = 1e308 made proxqp-warm loop without end; now no solver ever sees it
    msg = _refused(apply_overrides(BASE, {key: 1e308}), key)
    assert "at most 1e+06" in msg or "dt <" in msg


def test_gain_bound_is_inclusive_and_documented():
    assert bounds.MAX_GAIN == 1e6
    for key in ("params.qp.h0", "params.qp.h1", "params.qp.beta", "params.rnn.lambda"):
        w = problem_from_dict(apply_overrides(BASE, {key: bounds.MAX_GAIN}))
        section, name = key.split(".")[1:]
        got = getattr(w.qp_params if section == "qp" else w.rnn_params,
                      "lam" if name == "lambda" else name)
        assert got == bounds.MAX_GAIN
    _refused(apply_overrides(BASE, {"params.qp.h0": 1.0000001e6}), "params.qp.h0", "at most")


def test_feedback_gain_bound_follows_dt():
    # dt = 1e-3: k dt < 2 means k < 2000 1/s
    problem_from_dict(apply_overrides(BASE, {"params.qp.k1": 1999.0}))
    _refused(apply_overrides(BASE, {"params.qp.k1": 2000.0}), "params.qp.k1", "k1 dt < 2")
    _refused(apply_overrides(BASE, {"params.qp.k2": 5000.0}), "params.qp.k2", "2000 1/s")


def test_alpha_bound_follows_dt():
    problem_from_dict(apply_overrides(BASE, {"limits.alpha": 1000.0}))  # alpha dt = 1
    _refused(apply_overrides(BASE, {"limits.alpha": 1000.5}), "limits.alpha", "alpha dt <= 1")
    _refused(apply_overrides(BASE, {"limits.alpha": 1e308}), "limits.alpha")


def test_huge_compliance_gain_refused():
    _refused(apply_overrides(BASE, {"dynamics.gains.K_X": [1e308, 0.0, 0.0]}),
             "dynamics.gains.K_X", "at most 1e+06")


def test_huge_gain_cli_exits_2_before_running(capsys):
    rc = main(["run", "paper_sinusoid", "-m", "proxqp-warm", "--duration", "0.005",
               "--set", "params.qp.h0=1e308"])
    _one_line(rc, capsys.readouterr().err, "params.qp.h0", "at most 1e+06")


# ---------------------------------------------------------------------------- file names
def _robot_named(tmp_path: Path, robot_name: str, name: str | None = None):
    """The LWR4+ from a copy of its URDF whose ``<robot name>`` is ``robot_name``."""
    text = lwr4p_urdf_path().read_text().replace('<robot name="kuka_lwr4p">',
                                                  f'<robot name="{robot_name}">')
    assert robot_name in text
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(text)
    return load_robot(urdf, "lwr_flange", 0.3, name=name)


@pytest.mark.parametrize("name", ["../../escape/evil", "/tmp/rcmkit-abs/evil", "..", "a/../../b",
                                  "x\ny", ""])
def test_safe_file_name_stays_one_plain_name(name):
    s = safe_file_name(name, "robot")
    assert s and "/" not in s and ".." not in s and "\n" not in s
    assert all(c.isalnum() or c in "-_" for c in s)
    assert Path("out", s).parent == Path("out")


def test_robot_name_cannot_walk_out_of_the_model_folder(tmp_path):
    robot = _robot_named(tmp_path, "kuka", name="../../escape/evil")
    assert robot.name == "../../escape/evil"
    out = tmp_path / "deep" / "er" / "out"
    path = build_dynamics_model(robot).write_urdf(out)
    assert path.parent == out.resolve()
    assert path.name.startswith("escape_evil_tool_")
    assert not (tmp_path / "deep" / "escape").exists() and not (tmp_path / "escape").exists()


def test_absolute_urdf_robot_name_stays_in_the_model_folder(tmp_path):
    target = tmp_path / "abs" / "evil"
    robot = _robot_named(tmp_path, str(target))
    assert robot.name == str(target)  # the name from <robot name="...">
    out = tmp_path / "out"
    path = build_dynamics_model(robot).write_urdf(out)
    assert path.parent == out.resolve()
    assert not (tmp_path / "abs").exists()
    assert list(tmp_path.rglob("*_tool_*.urdf")) == [path]


def test_model_file_write_replaces_a_symlink_and_a_stale_file(tmp_path):
    model = build_dynamics_model(_robot_named(tmp_path, "kuka"))
    out = tmp_path / "out"
    path = model.write_urdf(out)
    good = path.read_bytes()
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    path.unlink()
    path.symlink_to(victim)
    assert model.write_urdf(out) == path
    assert victim.read_text() == "precious"  # the link was replaced, not followed
    assert not path.is_symlink() and path.read_bytes() == good
    path.write_bytes(good[:100])  # truncated
    model.write_urdf(out)
    assert path.read_bytes() == good
    assert [p.name for p in out.iterdir()] == [path.name]  # no temporary left


def test_model_file_refuses_a_changed_source(tmp_path):
    robot = _robot_named(tmp_path, "kuka")
    model = build_dynamics_model(robot)
    Path(robot.urdf_path).write_text(Path(robot.urdf_path).read_text() + "<!-- edited -->\n")
    with pytest.raises(DynamicsError, match="changed since the robot was loaded"):
        model.write_urdf(tmp_path / "out")


@pytest.mark.slow
def test_dynamic_run_with_a_traversing_robot_name_writes_only_in_its_folder(tmp_path):
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    (work / "arm.urdf").write_text(lwr4p_urdf_path().read_text())
    text = GOOD.read_text().replace(
        'name = "lwr4p"', 'name = "../../../escaped/evil"\nurdf = "arm.urdf"\nflange_frame = "lwr_flange"')
    (work / "p.toml").write_text(text)
    (tmp_path / "escaped").mkdir()  # the folder the name points to exists: nothing may land there
    env = {**os.environ, "RCMKIT_CACHE": str(work / "cache"), "RCMKIT_COMPILE": "0"}
    r = subprocess.run([sys.executable, "-m", "toolkit", "run", "p.toml", "--regime", "dynamic",
                        "--duration", "0.002"], cwd=work, env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    written = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*_tool_*.urdf"))
    assert len(written) == 1 and written[0].parts[:4] == ("a", "b", "cache", "dynamics"), written
    assert list((tmp_path / "escaped").iterdir()) == []


# ---------------------------------------------------------------------------- sizes
def _raw_recorded(file: Path, duration: float = 1.0, **traj) -> dict:
    raw = copy.deepcopy(BASE)
    raw["problem"]["duration"] = duration
    raw["trajectory"] = {"kind": "recorded", "file": str(file), **traj}
    return raw


def _csv(path: Path, n: int, rate: float = 1000.0) -> Path:
    t = np.arange(n) / rate
    lines = ["t,x,y,z"] + [f"{ti!r},{1e-3 * math.sin(ti)!r},0,0" for ti in t.tolist()]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_csv_with_too_many_rows_refused_at_the_first_extra_row(tmp_path):
    f = _csv(tmp_path / "long.csv", samples.MAX_SAMPLES + 1)
    _refused(_raw_recorded(f), "trajectory.file", f"more than {samples.MAX_SAMPLES} samples")
    ok = _csv(tmp_path / "ok.csv", 2001)
    problem_from_dict(_raw_recorded(ok))


def test_huge_sparse_csv_refused_by_its_size(tmp_path):
    # a 20 GB file (sparse: no disk used) is refused by its size, never read or hashed
    f = _sparse(tmp_path / "huge.csv", 20 * 2**30)
    _refused(_raw_recorded(f), "trajectory.file", "20480.0 MiB", "64 MiB")


def test_least_squares_basis_size_is_bounded(tmp_path):
    f = _csv(tmp_path / "many.csv", 20_000, rate=1000.0)  # 20 s
    _refused(_raw_recorded(f, smoothing="least_squares", knots=0.0005), "trajectory.knots",
             "least-squares basis")


def _npz_member(zf: zipfile.ZipFile, name: str, shape: tuple[int, ...], nbytes: int) -> None:
    """A ``.npy`` member of ``shape`` float64 whose data is ``nbytes`` zeros, streamed."""
    with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
        np.lib.format.write_array_header_1_0(
            fh, {"descr": "<f8", "fortran_order": False, "shape": shape})
        chunk = bytes(1 << 20)
        left = nbytes
        while left > 0:
            fh.write(chunk[:min(left, len(chunk))])
            left -= len(chunk)


def test_npz_zip_bomb_refused_before_inflating(tmp_path):
    bomb = tmp_path / "bomb.npz"
    n = 3 * samples.MAX_FILE_BYTES // 8  # 192 MiB of float64 zeros, a few hundred kB zipped
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zf:
        _npz_member(zf, "t", (n,), 8 * n)
        _npz_member(zf, "xyz", (n, 3), 0)
    assert bomb.stat().st_size < 2**20
    tracemalloc.start()
    try:
        _refused(_raw_recorded(bomb), "trajectory.file", "inflates to 192 MiB")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20, peak


def test_npz_header_claiming_too_many_samples_refused(tmp_path):
    liar = tmp_path / "liar.npz"
    with zipfile.ZipFile(liar, "w", zipfile.ZIP_DEFLATED) as zf:
        _npz_member(zf, "t", (10**12,), 800)  # the header claims 10^12 samples
        _npz_member(zf, "xyz", (10**12, 3), 800)
    _refused(_raw_recorded(liar), "trajectory.file", f"more than {samples.MAX_SAMPLES} samples")


def test_hash_streams_in_chunks(tmp_path):
    f = _sparse(tmp_path / "zeros.bin", 64 * 2**20)
    h = hashlib.sha256()
    for _ in range(64 * 2**20 // HASH_CHUNK):
        h.update(bytes(HASH_CHUNK))
    tracemalloc.start()
    try:
        got = file_sha256(f)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert got == h.hexdigest()
    assert peak < 4 * HASH_CHUNK, peak  # never the whole file
    with pytest.raises(ValueError, match="64.0 MiB, more than the 1 MiB allowed"):
        file_sha256(f, max_bytes=2**20)


def test_huge_sparse_urdf_and_problem_file_refused(tmp_path, capsys):
    urdf = _sparse(tmp_path / "huge.urdf", 20 * 2**30)
    with pytest.raises(RobotError, match="20480.0 MiB"):
        load_robot(urdf, "lwr_flange")
    big = _sparse(tmp_path / "huge.toml", 20 * 2**30)
    rc = main(["run", str(big), "--duration", "0.01"])
    _one_line(rc, capsys.readouterr().err, "20480.0 MiB", "problem file")


# ---------------------------------------------------------------------------- exit 2, not 1
def _run_recorded(tmp_path: Path, data: bytes, capsys) -> str:
    f = tmp_path / "data.csv"
    f.write_bytes(data)
    text = GOOD.read_text().replace(
        'kind = "sinusoid"\namplitude = [0.03, 0.02, 0.01]\nperiod = [5.0, 10.0, 5.0]\n',
        f'kind = "recorded"\nfile = "{f.name}"\n').replace("duration = 20.0", "duration = 1.0")
    assert 'kind = "recorded"' in text
    p = tmp_path / "p.toml"
    p.write_text(text)
    rc = main(["run", str(p), "--duration", "0.01"])
    return _one_line(rc, capsys.readouterr().err, "trajectory.file", "data.csv")


GOOD_ROWS = "".join(f"{k / 100!r},0,0,0\n" for k in range(200))


def test_binary_csv_exits_2(tmp_path, capsys):
    line = _run_recorded(tmp_path, b"t,x,y,z\n\x00\x01\x02\xff\xfe\n", capsys)
    assert "line 2 is not UTF-8" in line
    line = _run_recorded(tmp_path, b"t,x,y,z\n0,0,0,0\n\x00\x00\x00\n" + GOOD_ROWS.encode(), capsys)
    assert "line 3 holds a NUL byte" in line


def test_non_utf8_csv_exits_2(tmp_path, capsys):
    line = _run_recorded(tmp_path, ("# caf\xe9 notes\nt,x,y,z\n" + GOOD_ROWS).encode("latin-1"),
                         capsys)
    assert "line 1 is not UTF-8" in line


def test_csv_field_over_the_csv_limit_exits_2(tmp_path, capsys):
    line = _run_recorded(tmp_path, ("t,x,y,z\n" + "1" * 200_000 + ",0,0,0\n" + GOOD_ROWS).encode(),
                         capsys)
    assert f"line 2 is longer than {samples.MAX_LINE_CHARS} characters" in line


def _entity_urdf(tmp_path: Path, declaration: str, use: str) -> Path:
    text = lwr4p_urdf_path().read_text()
    text = text.replace('<robot name="kuka_lwr4p">',
                        f'<!DOCTYPE robot [\n{declaration}\n]>\n<robot name="kuka{use}">')
    f = tmp_path / "entities.urdf"
    f.write_text(text)
    return f


ENTITIES = {
    "internal": ('<!ENTITY a "ha"><!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">', "&b;"),
    "external": ('<!ENTITY x SYSTEM "file:///etc/hostname">', "&x;"),
}


@pytest.mark.parametrize("kind", sorted(ENTITIES))
@pytest.mark.parametrize("regime", ["kinematic", "dynamic"])
def test_urdf_with_entities_exits_2_in_both_regimes(tmp_path, capsys, kind, regime):
    urdf = _entity_urdf(tmp_path, *ENTITIES[kind])
    text = GOOD.read_text().replace(
        'name = "lwr4p"', f'urdf = "{urdf.name}"\nflange_frame = "lwr_flange"')
    p = tmp_path / "p.toml"
    p.write_text(text)
    rc = main(["run", str(p), "--regime", regime, "--duration", "0.002"])
    _one_line(rc, capsys.readouterr().err, "robot.urdf", "declares XML entities")


def test_memory_error_while_loading_exits_2(monkeypatch, capsys):
    import toolkit.problem.load as load

    def exhausted(*a, **k):
        raise MemoryError  # as Python raises it: no message

    monkeypatch.setattr(load, "problem_from_dict", exhausted)
    with pytest.raises(ProblemError, match="not enough memory"):
        load_problem("paper_sinusoid")
    rc = main(["run", "paper_sinusoid", "--duration", "0.01"])
    _one_line(rc, capsys.readouterr().err, "not enough memory")


# ---------------------------------------------------------------------------- messages
def test_time_order_message_plain_numbers_and_file_lines(tmp_path):
    f = tmp_path / "order.csv"
    f.write_text("# a comment\nt,x,y,z\n0.0,0,0,0\n0.04,0,0,0\n0.01,0,0,0\n" + GOOD_ROWS)
    msg = _refused(_raw_recorded(f), "trajectory.file")
    # line 5 of the file (comment and header counted, from 1), numbers as written
    assert "line 5 has t = 0.01 after t = 0.04 at line 4" in msg


@pytest.mark.parametrize("col", ["t", "x", "y", "z"])
def test_non_finite_message_names_the_column_and_line(tmp_path, col):
    vals = {"t": "0.03", "x": "0", "y": "0", "z": "0"}
    vals[col] = "inf" if col == "z" else "nan"
    bad = ",".join(vals[c] for c in "txyz")
    f = tmp_path / "nan.csv"
    f.write_text(f"t,x,y,z\n0.0,0,0,0\n0.01,0,0,0\n\n0.02,0,0,0\n{bad}\n0.04,0,0,0\n0.05,0,0,0\n")
    msg = _refused(_raw_recorded(f, duration=0.04), "trajectory.file")
    assert f"column {col} is not finite ({vals[col]}) at line 6" in msg


def test_non_finite_npz_message_names_the_index(tmp_path):
    t = np.arange(10) / 100
    xyz = np.zeros((10, 3))
    xyz[5, 2] = np.inf
    f = tmp_path / "inf.npz"
    np.savez(f, t=t, xyz=xyz)
    msg = _refused(_raw_recorded(f, duration=0.05), "trajectory.file")
    assert "column z is not finite (inf) at index 5 (xyz[5, 2])" in msg


def _prismatic_urdf(tmp_path: Path, lo: float, hi: float) -> Path:
    """A rail (prismatic, limits [lo, hi] m) carrying 6 revolute joints, then a flange."""
    joints = [("rail", "prismatic", "1 0 0", lo, hi)] + [
        (f"j{i}", "revolute", "0 0 1" if i % 2 else "0 1 0", -2.0, 2.0) for i in range(1, 7)]
    parts = ['<robot name="rail_arm">', '<link name="base"/>']
    parent = "base"
    for name, kind, axis, a, b in joints:
        parts += [f'<link name="{name}_link"/>',
                  f'<joint name="{name}" type="{kind}"><parent link="{parent}"/>'
                  f'<child link="{name}_link"/><origin xyz="0 0 0.1" rpy="0 0 0"/>'
                  f'<axis xyz="{axis}"/><limit lower="{a}" upper="{b}" effort="10" velocity="1"/>'
                  "</joint>"]
        parent = f"{name}_link"
    parts += ['<link name="flange"/>',
              f'<joint name="fl" type="fixed"><parent link="{parent}"/><child link="flange"/></joint>',
              "</robot>"]
    f = tmp_path / "rail.urdf"
    f.write_text("\n".join(parts))
    return f


def test_prismatic_hint_suggests_a_lock_inside_the_limits(tmp_path):
    urdf = _prismatic_urdf(tmp_path, 0.2, 0.6)
    with pytest.raises(RobotError) as ei:
        load_robot(urdf, "flange")
    msg = str(ei.value)
    assert ei.value.key == "lock"
    assert "within its limits [0.2, 0.6] m" in msg and "lock = { rail = 0.4 }" in msg, msg
    robot = load_robot(urdf, "flange", lock={"rail": 0.4})  # the hint itself is a valid lock
    assert robot.nq == 6


def test_huge_velocity_scale_is_one_line_without_warnings(capsys):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an overflow RuntimeWarning would raise here
        _refused(apply_overrides(BASE, {"limits.velocity_scale": 1e308}),
                 "limits.velocity_scale", "exceeds 50 rad/s")
        tiny = apply_overrides(BASE, {"limits.velocity_scale": 5e-324, "limits.qd_max": [0.4] * 7})
        _refused(tiny, "limits.velocity_scale", "positive")  # 0.4 * 5e-324 underflows to 0
    rc = main(["run", "paper_sinusoid", "--duration", "0.01", "--set", "limits.velocity_scale=1e308"])
    _one_line(rc, capsys.readouterr().err, "limits.velocity_scale")


def test_huge_velocity_scale_subprocess_prints_one_line():
    r = subprocess.run([sys.executable, "-m", "toolkit", "run", "paper_sinusoid", "--duration",
                        "0.01", "--set", "limits.velocity_scale=1e308"],
                       capture_output=True, text=True, timeout=300)
    _one_line(r.returncode, r.stderr, "limits.velocity_scale")
    assert r.stdout == ""


@pytest.mark.parametrize("name", ["a\nb", "tab\there", "bell\x07", "sep\u2028x"])
def test_problem_name_must_be_one_line(capsys, name):
    _refused(apply_overrides(BASE, {"problem.name": name}), "problem.name", "one line")
    toml = '"' + "".join(c if c.isprintable() else f"\\u{ord(c):04X}" for c in name) + '"'
    rc = main(["run", "paper_sinusoid", "--duration", "0.01", "--set", f"problem.name={toml}"])
    _one_line(rc, capsys.readouterr().err, "problem.name")


def test_problem_name_length_is_bounded():
    problem_from_dict(apply_overrides(BASE, {"problem.name": "n" * bounds.MAX_NAME_CHARS}))
    _refused(apply_overrides(BASE, {"problem.name": "n" * (bounds.MAX_NAME_CHARS + 1)}),
             "problem.name", "at most")


def _number_keys(model, prefix: str = "") -> list[tuple[str, object]]:
    """Every numeric key of the schema (dotted) with its default, recursively."""
    out = []
    for name, f in model.model_fields.items():
        key = prefix + (f.alias or name)
        sub = f.annotation
        if isinstance(sub, type) and hasattr(sub, "model_fields"):
            out += _number_keys(sub, key + ".")
            continue
        text = str(f.metadata) + str(sub)
        if "finite_number" in text or "finite_numbers" in text or "finite_xyz" in text \
                or "number_or_xyz" in text:
            out.append((key, f.default))
    return out


NUMBER_KEYS = _number_keys(ProblemFile)


def test_every_numeric_key_is_covered():
    keys = {k for k, _ in NUMBER_KEYS}
    assert {"problem.dt", "limits.velocity_scale", "params.qp.h0", "params.rnn.lambda",
            "dynamics.gains.K_X", "trajectory.center", "start.q0"} <= keys, keys


@pytest.mark.parametrize("value", [1e308, -1e308])
def test_extreme_value_in_any_numeric_key_is_one_line(value):
    """Each numeric key at +-1e308: loads, or one plain line naming a key; never a warning."""
    seen = 0
    for key, default in NUMBER_KEYS:
        if key.startswith("trajectory.") and key != "trajectory.center":
            continue  # the sinusoid takes only its own keys (covered by the trajectory tests)
        if key == "trocar.distance_from_tip":
            continue  # exclusive with trocar.point, which the file gives
        if isinstance(default, list):
            v: object = [value] * len(default)
        elif key in ("start.q0", "limits.q_min", "limits.q_max", "limits.qd_max",
                     "dynamics.friction_viscous", "dynamics.armature", "dynamics.gains.K_N2",
                     "dynamics.gains.K_D2"):
            v = [value] * 7
        else:
            v = value
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            try:
                problem_from_dict(apply_overrides(BASE, {key: v}), path="p.toml")
            except ProblemError as e:
                msg = str(e)
                assert "\n" not in msg and msg.startswith("p.toml: ") and "np." not in msg, msg
                seen += 1
    assert seen >= len(NUMBER_KEYS) // 2


def test_memory_error_while_running_exits_2(monkeypatch, capsys):
    import toolkit.sim.loop

    def exhausted(*a, **k):
        raise MemoryError

    monkeypatch.setattr(toolkit.sim.loop, "run", exhausted)
    rc = main(["run", "paper_sinusoid", "--duration", "0.01"])
    _one_line(rc, capsys.readouterr().err, "out of memory")


def test_recorded_robot_pointing_at_a_huge_file_is_refused_by_its_size(tmp_path):
    from toolkit.model.robot import lwr4p, robot_from_record

    record = lwr4p().record()
    record["urdf"] = str(_sparse(tmp_path / "swapped.urdf", 20 * 2**30))
    with pytest.raises(RobotError, match="20480.0 MiB"):
        robot_from_record(record)
