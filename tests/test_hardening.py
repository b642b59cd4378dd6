"""Attacks on files, caches, statuses, time and plugins, each reproduced, then refused or handled.

Every test here first builds the situation an outside tester found harmful (a link where
rcmkit writes, a foreign compiled artefact, a method that never succeeds, a solver that
never stops, a plugin that misbehaves at import ...) and then holds rcmkit to the rule of
the design: write only the given or a documented derived path, never through a link and
always atomically; trust no cached artefact without its checksum; an ``ok`` backed by the
method's own residuals; a bound on every solver call; no import of a plugin a command does
not use.
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from toolkit.core.exceptions import SweepError, UsageError
from toolkit.core.runfile import (
    atomic_write_bytes,
    check_derived_file,
    check_output_file,
    derived_path,
    remove_stale_temporaries,
)
from toolkit.model.robot import example_robot_data_dir
from toolkit.problem import PROBLEMS_DIR, problem_from_dict

ROOT = Path(__file__).resolve().parents[1]
BASE = tomllib.loads((PROBLEMS_DIR / "paper_sinusoid.toml").read_text())
UR5 = example_robot_data_dir() / "ur_description" / "urdf" / "ur5_robot.urdf"
UR5_Q0 = [0.3, -1.2, 1.5, -1.9, -1.57, 0.2]


def cli(*args: str, cwd: Path | None = None, env: dict | None = None,
        timeout: float = 240) -> subprocess.CompletedProcess:
    e = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    return subprocess.run([sys.executable, "-m", "toolkit", *args], capture_output=True,
                          text=True, cwd=cwd, env=e, timeout=timeout)


def ur5_problem(duration: float = 0.02, **start):
    d = copy.deepcopy(BASE)
    d["robot"] = {"urdf": str(UR5), "flange_frame": "tool0", "tool_length": 0.3}
    d["start"]["q0"] = list(UR5_Q0)
    d["start"].update(start)
    d["problem"]["duration"] = duration
    return problem_from_dict(d)


# ---------------------------------------------------------------------------- files
def test_atomic_write_refuses_a_link_and_leaves_its_target(tmp_path):
    target = tmp_path / "precious.txt"
    target.write_text("keep me")
    link = tmp_path / "out.npz"
    link.symlink_to(target)
    with pytest.raises(UsageError, match="symbolic link"):
        atomic_write_bytes(link, lambda f: f.write(b"x"))
    with pytest.raises(UsageError, match="symbolic link"):
        check_output_file(link)
    assert target.read_text() == "keep me" and link.is_symlink()


def test_a_killed_writers_temporary_is_removed_by_the_next_write(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    stale = tmp_path / f".run.npz.rcmkit-{dead}.abcd.tmp"
    stale.write_bytes(b"\0" * 1000)
    mine = tmp_path / f".run.npz.rcmkit-{os.getpid()}.live.tmp"  # a live writer's: kept
    mine.write_bytes(b"1")
    atomic_write_bytes(tmp_path / "run.npz", lambda f: f.write(b"data"))
    assert not stale.exists() and mine.exists()
    assert (tmp_path / "run.npz").read_bytes() == b"data"
    assert remove_stale_temporaries(tmp_path) == 0


def test_derived_model_file_is_replaced_only_when_rcmkit_wrote_it(tmp_path):
    sig = b"<!-- rcmkit dynamic-regime model:"
    out = tmp_path / "d" / "mine.npz"
    urdf = derived_path(out, ".urdf")
    assert urdf == tmp_path / "d" / "mine.urdf"
    assert derived_path(tmp_path / "a.b.npz", ".urdf").name == "a.b.urdf"
    check_derived_file(urdf, "--out", sig)  # absent: fine
    urdf.parent.mkdir()
    urdf.write_text("<robot name='the user's own'/>")
    with pytest.raises(UsageError, match="not written by rcmkit"):
        check_derived_file(urdf, "--out", sig)
    urdf.write_bytes(b'<?xml version="1.0"?>\n' + sig + b" ... -->\n<robot/>")
    check_derived_file(urdf, "--out", sig)
    urdf.unlink()
    other = tmp_path / "other.urdf"
    other.write_bytes(sig)
    urdf.symlink_to(other)
    with pytest.raises(UsageError, match="symbolic link"):
        check_derived_file(urdf, "--out", sig)


def test_dynamic_run_refuses_to_overwrite_a_foreign_urdf_before_computing(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    (d / "mine.urdf").write_text("<robot name='mine'/>")
    target = tmp_path / "target.txt"
    target.write_text("keep")
    (d / "link.urdf").symlink_to(target)
    for stem in ("mine", "link"):
        r = cli("run", "paper_sinusoid", "--regime", "dynamic", "--duration", "0.003",
                "--out", str(d / f"{stem}.npz"))
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and f"{stem}.urdf" in r.stderr
        assert not (d / f"{stem}.npz").exists()
    assert (d / "mine.urdf").read_text() == "<robot name='mine'/>"
    assert target.read_text() == "keep" and (d / "link.urdf").is_symlink()
    # its own model from an earlier run is replaced (and the run file names it)
    r = cli("run", "paper_sinusoid", "--regime", "dynamic", "--duration", "0.003",
            "--out", str(d / "ok.npz"))
    assert r.returncode == 0, r.stderr
    first = (d / "ok.urdf").read_bytes()
    r = cli("run", "paper_sinusoid", "--regime", "dynamic", "--duration", "0.003",
            "--out", str(d / "ok.npz"))
    assert r.returncode == 0, r.stderr
    assert (d / "ok.urdf").read_bytes() == first
    assert not [p for p in d.iterdir() if p.name.endswith(".tmp")]


def test_symlinked_sweep_lock_is_refused_and_its_target_untouched(tmp_path):
    from toolkit.experiments.sweep import cache_lock

    cache = tmp_path / ".cache"
    cache.mkdir()
    victim = tmp_path / "SOMEFILE"
    victim.write_text("precious contents\n")
    (cache / ".lock").symlink_to(victim)
    with pytest.raises(SweepError, match="symbolic link"), cache_lock(cache):
        pass
    assert victim.read_text() == "precious contents\n"
    (cache / ".lock").unlink()
    (cache / "series").mkdir()
    stale = cache / "series" / ".k.npz.rcmkit-1.x.tmp"
    stale.write_bytes(b"partial")
    with cache_lock(cache):
        assert (cache / ".lock").read_text() == str(os.getpid())
    assert not stale.exists()


def test_study_with_a_symlinked_lock_exits_2_and_keeps_the_target(tmp_path):
    out = tmp_path / "D"
    (out / ".cache").mkdir(parents=True)
    victim = tmp_path / "SOMEFILE"
    victim.write_text("precious\n")
    (out / ".cache" / ".lock").symlink_to(victim)
    r = cli("study", "convergence", "--quick", "--out", str(out), "--jobs", "1")
    assert r.returncode == 2, r.stderr[-2000:]
    assert "symbolic link" in r.stderr
    assert victim.read_text() == "precious\n"


# ---------------------------------------------------------------------------- QP fallback
@pytest.mark.parametrize("fallback", ["zeros", "hold", "relax"])
def test_qp_fallback_on_a_six_joint_arm_has_six_entries(fallback):
    from toolkit.methods.registry import make_method

    p = ur5_problem()
    m = make_method("proxqp-warm", p, fallback=fallback)
    m.prepare()
    m.reset(p.q0.copy())
    q_bad = p.q0.copy()
    q_bad[0] = p.q_max[0] + 1.0  # beyond a position limit: the box is empty on the first tick
    sol = m.step(0, 0.0, q_bad)
    assert sol.status.value == "infeasible", sol.extras
    assert sol.x.shape == (6,) and np.all(np.isfinite(sol.x))


def test_daqp_direct_on_a_singular_start_runs_with_tick_statuses():
    from toolkit.problem import load_problem
    from toolkit.sim.loop import run

    p = load_problem("paper_sinusoid", overrides=["start.q0=[0.3,0.7,0.2,0.0,-0.2,0.0,0.1]",
                                                  "problem.duration=0.01"])
    res = run(p, "daqp-direct")  # raised "daqp setup failed (exitflag -6)" at reset
    ref = run(p, "qp-daqp")
    assert res.summary["status_counts"] == ref.summary["status_counts"]
    assert np.all(np.isfinite(res.series["q"]))
