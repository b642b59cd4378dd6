"""``rcmkit`` on bad input: exit code 2, one line on stderr, no traceback, no output file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from toolkit.cli import main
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
    from toolkit.solvers import available_methods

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
    from toolkit.solvers import available_methods

    if "qp-proxqp" not in available_methods():
        pytest.skip("qp-proxqp not available")
    rc = main(["run", str(GOOD), "--method", "qp-proxqpp", "--duration", "0.01"])
    _check_one_line_error(rc, capsys.readouterr().err, "did you mean 'qp-proxqp'")
