"""``rcmkit`` on bad input: exit code 2, one line on stderr, no traceback, no output file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from toolkit.apps.cli import main
from toolkit.problem import PROBLEMS_DIR

GOOD = PROBLEMS_DIR / "paper_sinusoid.toml"


def _bad_files(tmp: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file, text the error line must contain)."""
    good = GOOD.read_text()
    cases = {
        "empty": ("", "empty"),
        "not-toml": ("this is = = not toml", "not valid TOML"),
        "typo": (good.replace("duration = 20.0", "duraton = 20.0"), "did you mean 'duration'"),
        "nan": (good.replace("dt = 0.001", "dt = nan"), "problem.dt"),
        "bool": (good.replace("dt = 0.001", "dt = true"), "problem.dt"),
        "short-q0": (
            good.replace("q0 = [0.3, 0.7, 0.2, -1.3, -0.2, 1.1, 0.1]", "q0 = [0.3, 0.7]"),
            "start.q0",
        ),
        "q0-limits": (good.replace("q0 = [0.3, 0.7,", "q0 = [0.3, 7.0,"), "outside its limits"),
        "dt-negative": (good.replace("dt = 0.001", "dt = -0.001"), "problem.dt"),
        "robot": (good.replace('name = "lwr4p"', 'name = "kuka"'), "robot.name"),
        "kind": (good.replace('kind = "sinusoid"', 'kind = "spiral"'), "trajectory.kind"),
        "unreachable": (
            good.replace("amplitude = [0.03, 0.02, 0.01]", "amplitude = [3.0, 0.0, 0.0]"),
            "reach",
        ),
    }
    out = {}
    for name, (text, word) in cases.items():
        f = tmp / f"{name}.toml"
        f.write_text(text)
        out[name] = (f, word)
    return out


def _check_one_line_error(rc: int, err: str, word: str) -> None:
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("rcmkit: error: ")
    assert "Traceback" not in err
    assert word.lower() in lines[0].lower(), lines[0]


@pytest.mark.parametrize(
    "case",
    [
        "empty",
        "not-toml",
        "typo",
        "nan",
        "bool",
        "short-q0",
        "q0-limits",
        "dt-negative",
        "robot",
        "kind",
        "unreachable",
    ],
)
def test_run_bad_problem_file(tmp_path: Path, capsys: pytest.CaptureFixture, case: str):
    f, word = _bad_files(tmp_path)[case]
    out = tmp_path / "run.npz"
    # --duration is validated with the file: the 3 m path is reachable for 10 ms, so that
    # case keeps the file's own duration (it fails at loading, before any tick).
    dur = [] if case == "unreachable" else ["--duration", "0.01"]
    rc = main(["run", str(f), "--method", "qp-proxqp", "--out", str(out), *dur])
    cap = capsys.readouterr()
    _check_one_line_error(rc, cap.err, word)
    assert str(f) in cap.err
    assert not out.exists()
    assert list(tmp_path.glob("*.npz")) == [] and list(tmp_path.glob(".*tmp")) == []


def test_run_missing_problem_suggests(capsys: pytest.CaptureFixture):
    rc = main(["run", "circel", "--duration", "0.01"])
    _check_one_line_error(rc, capsys.readouterr().err, "did you mean 'circle'")


def test_run_bad_file_subprocess(tmp_path: Path):
    f, word = _bad_files(tmp_path)["typo"]
    out = tmp_path / "run.npz"
    r = subprocess.run(
        [sys.executable, "-m", "toolkit", "run", str(f), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    _check_one_line_error(r.returncode, r.stderr, word)
    assert r.stdout == ""
    assert not out.exists()


def test_unknown_method(tmp_path: Path, capsys: pytest.CaptureFixture):
    out = tmp_path / "run.npz"
    rc = main(
        [
            "run",
            str(GOOD),
            "--method",
            "no-such-method-zzz",
            "--out",
            str(out),
            "--duration",
            "0.01",
        ]
    )
    err = capsys.readouterr().err
    _check_one_line_error(rc, err, "unknown method 'no-such-method-zzz'")
    assert "available:" in err
    assert not out.exists()


def test_unknown_method_suggests_nearest(tmp_path: Path, capsys: pytest.CaptureFixture):
    from toolkit.methods.registry import available_methods

    names = [n for n in available_methods() if not n.startswith(("qp-", "cvxpy-"))]
    if not names:
        pytest.skip("no method registered yet")
    target = max(names, key=len)
    wrong = target[:-1] + ("z" if target[-1] != "z" else "y") + "q"
    out = tmp_path / "run.npz"
    rc = main(["run", str(GOOD), "--method", wrong, "--out", str(out), "--duration", "0.01"])
    err = capsys.readouterr().err
    _check_one_line_error(rc, err, f"did you mean '{target}'")
    assert not out.exists()


def test_animate_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture):
    out = tmp_path / "a.gif"
    rc = main(["animate", str(tmp_path / "nope.npz"), "--out", str(out)])
    _check_one_line_error(rc, capsys.readouterr().err, "nope.npz")
    assert not out.exists()


def test_animate_not_a_run_file(tmp_path: Path, capsys: pytest.CaptureFixture):
    f = tmp_path / "junk.npz"
    f.write_bytes(b"not a zip")
    out = tmp_path / "a.gif"
    rc = main(["animate", str(f), "--out", str(out)])
    _check_one_line_error(rc, capsys.readouterr().err, "run file")
    assert not out.exists()


def test_unknown_qp_method_typo_suggests_nearest(tmp_path: Path, capsys: pytest.CaptureFixture):
    from toolkit.methods.registry import available_methods

    if "qp-proxqp" not in available_methods():
        pytest.skip("qp-proxqp not available")
    rc = main(["run", str(GOOD), "--method", "qp-proxqpp", "--duration", "0.01"])
    _check_one_line_error(rc, capsys.readouterr().err, "did you mean 'qp-proxqp'")


# ----------------------------------------------------------------------------- hostile inputs
def _no_compute(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make any computation fail loudly: output checks must refuse before it starts."""
    import toolkit.apps.bench
    import toolkit.reference
    import toolkit.sim.loop

    def boom(*a, **k):
        raise AssertionError("computation started before the output path was validated")

    monkeypatch.setattr(toolkit.sim.loop, "run", boom)
    monkeypatch.setattr(toolkit.reference, "trajectory_reference", boom)
    monkeypatch.setattr(toolkit.apps.bench, "bench", boom)


@pytest.mark.parametrize("bad", ["", "DIR", "FILE/x.npz", "/proc/rcmkit_x.npz"])
@pytest.mark.parametrize("cmd", ["run", "reference", "compare", "bench", "animate"])
def test_bad_output_paths_refused_before_computing(tmp_path: Path, capsys, monkeypatch,
                                                   cmd: str, bad: str):
    _no_compute(monkeypatch)
    (tmp_path / "FILE").write_text("x")
    path = {"DIR": str(tmp_path), "FILE/x.npz": str(tmp_path / "FILE" / "x.npz")}.get(bad, bad)
    if cmd == "animate":
        path = path[:-4] + ".gif" if path.endswith(".npz") else path
        argv = ["animate", str(tmp_path / "r.npz"), "--out", path]
    elif cmd == "compare":
        argv = ["compare", "paper_sinusoid", "--duration", "0.01", "--csv", path]
    elif cmd == "bench":
        argv = ["bench", "--ticks", "10", "--out", path]
    else:
        argv = [cmd, "paper_sinusoid", "--duration", "0.01", "--out", path]
    rc = main(argv)
    err = capsys.readouterr().err
    if cmd == "animate" and bad == "DIR":
        _check_one_line_error(rc, err, ".gif")
    else:
        _check_one_line_error(rc, err, "--csv" if cmd == "compare" else "--out")


@pytest.mark.parametrize("argv, word", [
    (["run", "paper_sinusoid", "--duration", "0.0001"], "problem.dt"),
    (["run", "paper_sinusoid", "--duration", "1e9"], "ticks"),
    (["run", "paper_sinusoid", "--set", "problem.dt=1e-9"], "problem.dt"),
    (["run", "paper_sinusoid", "--set", "limits.qd_max=[inf,1,1,1,1,1,1]"], "limits.qd_max"),
    (["run", "paper_sinusoid", "--set", "robot.tool_length=1e6"], "robot.tool_length"),
    (["run", "paper_sinusoid", "--set", "params.qp.h1=0", "--set", "params.qp.h0=0",
      "--set", "params.qp.h2=0", "--set", "params.qp.h3=0", "--set", "params.qp.h4=0"],
     "params.qp"),
    (["run", "paper_sinusoid", "--set", "nokey"], "KEY=VALUE"),
    (["run", "paper_sinusoid", "--set", "problem.nope=1"], "problem.nope"),
    (["compare", "paper_sinusoid", "--set", "problem.duration=-1"], "problem.duration"),
    (["reference", "paper_sinusoid", "--out", "x.npz", "--set", "problem.duration=0"],
     "problem.duration"),
    (["export-qps", "paper_sinusoid", "--out", "qps", "--set", "trajectory.period=1e-9"],
     "trajectory.period"),
    (["compare", "paper_sinusoid", "--methods", "nope", "--duration", "0.01"], "nope"),
    (["compare", "paper_sinusoid", "--methods", ",", "--duration", "0.01"], "--methods"),
    (["study", "paper", "--jobs", "0"], "--jobs"),
    (["study", "paper", "--jobs", "-2"], "--jobs"),
])
def test_bad_cli_input_exits_2(tmp_path: Path, capsys, monkeypatch, argv: list[str], word: str):
    _no_compute(monkeypatch)
    monkeypatch.chdir(tmp_path)
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own one-line error (toolkit.apps.cli._Parser)
        rc = int(e.code or 0)
    _check_one_line_error(rc, capsys.readouterr().err, word)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("text, word", [
    ("alpha = 1" + "0" * 400, "limits.alpha"),
    ("seed_deep = " + "[" * 2000 + "]" * 2000, "nested too deeply"),
])
def test_hostile_numbers_and_nesting_exit_2(tmp_path: Path, capsys, text: str, word: str):
    good = GOOD.read_text()
    if text.startswith("alpha"):
        bad = good.replace("alpha = 10.0", text)
    else:
        bad = text + "\n" + good
    f = tmp_path / "p.toml"
    f.write_text(bad)
    rc = main(["run", str(f), "--duration", "0.01"])
    _check_one_line_error(rc, capsys.readouterr().err, word)


def test_negative_seed_exits_2(tmp_path: Path, capsys):
    f = tmp_path / "p.toml"
    f.write_text(GOOD.read_text() + "\n[perturbation]\nq0_noise = 0.01\nseed = -1\n")
    rc = main(["run", str(f), "--duration", "0.01"])
    _check_one_line_error(rc, capsys.readouterr().err, "seed")


def test_compare_default_csv_name_is_sanitised(tmp_path: Path, capsys, monkeypatch):
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    f = work / "p.toml"
    f.write_text(GOOD.read_text().replace('name = "paper_sinusoid"',
                                          'name = "x/../../../pwned"'))
    rc = main(["compare", str(f), "--duration", "0.01", "--methods", "vprnn"])
    assert rc == 0, capsys.readouterr().err
    assert sorted(p.name for p in work.iterdir()) == ["compare_x_pwned.csv", "p.toml"]
    assert not list(tmp_path.rglob("pwned*"))
    from toolkit.apps.cli import safe_name

    for name in ("/etc/passwd", "..", "a\\b", "../x", "", "é ü"):
        s = safe_name(name)
        assert s and "/" not in s and "\\" not in s and ".." not in s and not s.startswith(".")


def _run_file(tmp_path: Path, meta: object) -> Path:
    import json as _json

    import numpy as np

    f = tmp_path / "r.npz"
    n = 3
    np.savez(f, t=np.arange(n) * 1e-3, q=np.zeros((n, 7)), tip=np.zeros((n, 3)),
             tip_des=np.zeros((n, 3)), rcm_point=np.zeros(3),
             meta=np.asarray(meta if isinstance(meta, str) else _json.dumps(meta)))
    return f


@pytest.mark.parametrize("meta, word", [
    ("{not json", "r.npz"),
    ([1, 2], "r.npz"),
    ({"robot": "lwr4p"}, "r.npz"),
    ({"robot": "no-such-robot", "tool_length": 0.3}, "no-such-robot"),
    ({"robot": "lwr4p", "tool_length": "long"}, "r.npz"),
    ({"robot": "lwr4p", "tool_length": -1.0}, "tool_length"),
    ({"robot": "lwr4p", "tool_length": float("nan")}, "tool_length"),
    ({"robot": ["lwr4p"], "tool_length": 0.3}, "r.npz"),
    ({"robot": "lwr4p", "tool_length": 0.3, "problem": [1]}, "r.npz"),
])
def test_animate_malformed_meta_exits_2(tmp_path: Path, capsys, meta, word):
    f = _run_file(tmp_path, meta)
    out = tmp_path / "a.gif"
    rc = main(["animate", str(f), "--out", str(out), "--frames", "2"])
    err = capsys.readouterr().err
    assert rc == 2, err
    _check_one_line_error(rc, err, word)
    assert not out.exists()


def test_broken_pipe_is_not_an_internal_error():
    cmd = (f"{sys.executable} -m toolkit run paper_sinusoid --duration 0.05 --json | head -c 10; "
           "echo \" ${PIPESTATUS[0]}\"")
    r = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=300,
                       env={**__import__("os").environ})
    assert r.stdout.startswith('{"problem"')
    assert r.stdout.split()[-1] in ("0", "141"), r.stdout
    assert "Traceback" not in r.stderr and "internal error" not in r.stderr


def test_export_qps_refuses_non_empty_folder_and_replaces_atomically(tmp_path: Path, capsys,
                                                                     monkeypatch):
    out = tmp_path / "qps"
    out.mkdir()
    (out / "tick_99999.npz").write_text("stale")
    argv = ["export-qps", "paper_sinusoid", "--out", str(out), "--duration", "0.02",
            "--every", "10", "--method", "qp-daqp"]
    rc = main(argv)
    _check_one_line_error(rc, capsys.readouterr().err, "--replace")
    assert sorted(p.name for p in out.iterdir()) == ["tick_99999.npz"]
    # an interrupted export leaves the folder as it was and no temporary behind
    import toolkit.apps.export

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(toolkit.apps.export, "_export_into", boom)
    with pytest.raises(KeyboardInterrupt):
        toolkit.apps.export.export_qps(__import__("toolkit.problem").problem.load_problem(
            "paper_sinusoid", {"problem.duration": 0.02}), out, every=10, method="qp-daqp",
            replace=True)
    monkeypatch.undo()
    assert sorted(p.name for p in out.iterdir()) == ["tick_99999.npz"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["qps"]
    rc = main([*argv, "--replace"])
    assert rc == 0, capsys.readouterr().err
    names = sorted(p.name for p in out.iterdir())
    assert "tick_99999.npz" not in names and "tick_00010.npz" in names and "manifest.json" in names
    assert sorted(p.name for p in tmp_path.iterdir()) == ["qps"]
    import json as _json

    _json.loads((out / "manifest.json").read_text(),
                parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    # a file where the folder should be
    f = tmp_path / "file"
    f.write_text("x")
    rc = main(["export-qps", "paper_sinusoid", "--out", str(f), "--duration", "0.02"])
    _check_one_line_error(rc, capsys.readouterr().err, "not a directory")
    rc = main(["export-qps", "paper_sinusoid", "--out", "", "--duration", "0.02"])
    _check_one_line_error(rc, capsys.readouterr().err, "empty")
