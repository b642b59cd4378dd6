"""``rcmkit animate``: a GIF with the requested frames from a tiny run file; bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from toolkit.apps.animate import AnimateError, animate, arm_points, load_run, robot_from_meta
from toolkit.apps.cli import main
from toolkit.core.runfile import save_series
from toolkit.model.kinematics import Kinematics
from toolkit.problem import load_problem


def _tiny_run(path: Path, n: int = 40) -> Path:
    """A synthetic run: q moves along a small joint-space sinusoid from the paper q0."""
    p = load_problem("paper_sinusoid").with_(duration=n * 1e-3)
    kin = Kinematics(p.robot)
    t = p.times()
    q = p.q0 + 0.05 * np.sin(2 * np.pi * t[:, None] / (t[-1] or 1.0)) * np.linspace(1, 0.3, 7)
    tip = np.array([kin.evaluate(qk)["tip"] for qk in q])
    series = {"t": t, "q": q, "qdot": np.diff(q, axis=0) / p.dt, "tip": tip,
              "tip_des": p.trajectory.sample(t), "rcm_point": p.r_rcm}
    meta = {"problem": p.meta(), "method": {"name": "synthetic"}, "robot": p.robot.record(),
            "tool_length": p.robot.tool_length}
    save_series(path, series, meta)
    return path


def test_arm_points_match_kinematics():
    p = load_problem("paper_sinusoid")
    kin = Kinematics(p.robot)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = p.robot.random_configuration(rng)
        pts, shaft = arm_points(p.robot, q)
        out = kin.evaluate(q)
        np.testing.assert_allclose(shaft[1], out["tip"], atol=1e-12)
        np.testing.assert_allclose(shaft[0], out["shaft_start"], atol=1e-12)
        np.testing.assert_allclose(pts[-1], out["p_flange"], atol=1e-12)
        assert pts.shape == (9, 3)  # world origin, 7 joint origins, flange (n + 2)


def test_animate_writes_gif_with_requested_frames(tmp_path: Path):
    run = _tiny_run(tmp_path / "run.npz")
    series, meta = load_run(run)
    assert robot_from_meta(meta).name == "lwr4p"
    out = animate(series, meta, tmp_path / "sub" / "a.gif", fps=10, frames=4)
    with Image.open(out) as im:
        assert im.format == "GIF"
        assert im.n_frames == 4
    assert not list((tmp_path / "sub").glob(".*"))  # no temporary file left


def test_cli_animate(tmp_path: Path, capsys: pytest.CaptureFixture):
    run = _tiny_run(tmp_path / "run.npz", n=3)
    assert main(["animate", str(run), "--frames", "3", "--fps", "5"]) == 0
    gif = tmp_path / "run.gif"  # default: RUN_FILE with .gif
    with Image.open(gif) as im:
        assert im.n_frames == 3
    assert "wrote" in capsys.readouterr().out
    # More frames than states: one frame per state.
    assert main(["animate", str(run), "--out", str(tmp_path / "b.gif"), "--frames", "50"]) == 0
    with Image.open(tmp_path / "b.gif") as im:
        assert im.n_frames == 4


def test_bad_inputs(tmp_path: Path):
    with pytest.raises(AnimateError, match="no such run file"):
        load_run(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_text("hello")
    with pytest.raises(AnimateError, match="not a run file"):
        load_run(junk)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(AnimateError, match="lacks t, q, tip"):
        load_run(other)
    run = _tiny_run(tmp_path / "run.npz", n=5)
    series, meta = load_run(run)
    with pytest.raises(AnimateError, match=r"\.gif"):
        animate(series, meta, tmp_path / "a.png")
    bad = dict(series, q=series["q"].copy())
    bad["q"][2, 3] = np.nan
    with pytest.raises(AnimateError, match="NaN"):
        animate(bad, meta, tmp_path / "a.gif")
    with pytest.raises(AnimateError, match="no robot record"):
        robot_from_meta({**meta, "robot": "nosuch", "problem": {}})
    with pytest.raises(AnimateError, match="robot 'nosuch'.*lacks urdf_sha256"):
        robot_from_meta({**meta, "robot": {"name": "nosuch", "urdf": "x.urdf"}})
    assert not (tmp_path / "a.gif").exists()
