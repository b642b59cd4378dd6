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


# ---------------------------------------------------------------------------- statuses
FAST_SINE = ["trajectory.amplitude=[0.15,0.15,0.0]", "trajectory.period=[0.5,0.5,0.5]"]


@pytest.mark.parametrize("name", ["rnn-jin", "rnn-jin-rcm"])
def test_rnn_jin_ok_is_backed_by_its_task_residual(name):
    from toolkit.methods.neural.rnn_jin import RNN_OK_TOL
    from toolkit.problem import load_problem
    from toolkit.sim.loop import run

    p = load_problem("paper_sinusoid", overrides=[*FAST_SINE, "problem.duration=0.4"])
    eq: list[float] = []
    res = run(p, name, on_tick=lambda k, s: eq.append(s.extras.get("eq_residual", np.nan)))
    st = res.series["status"]
    eq_a = np.asarray(eq)
    assert np.median(eq_a) > 1e-2  # the attack: the network is far from its tasks
    ok = st == "ok"
    assert np.all(eq_a[ok] <= RNN_OK_TOL)
    assert ok.sum() < 0.5 * len(st), res.summary["status_counts"]  # was 400/400 ok
    # every "infeasible" agrees with the run's feasibility record (the RCM task's included)
    if name == "rnn-jin-rcm":
        assert not np.any(res.series["tick_feasible"][st == "infeasible"])


def test_rnn_jin_in_a_box_around_the_start_is_not_ok():
    from toolkit.problem import load_problem
    from toolkit.sim.loop import run

    q0 = np.asarray(BASE["start"]["q0"])
    p = load_problem("paper_sinusoid", overrides=[
        f"limits.q_min={(q0 - 1e-6).tolist()}", f"limits.q_max={(q0 + 1e-6).tolist()}",
        "problem.duration=0.1"])
    for name in ("rnn-jin", "rnn-jin-rcm"):
        counts = run(p, name).summary["status_counts"]
        assert "ok" not in counts, (name, counts)  # was {'ok': 100}


def test_rnn_jin_bounds_its_substeps_and_marks_the_tick_timeout():
    from toolkit.methods.registry import make_method
    from toolkit.problem import load_problem

    p = load_problem("paper_sinusoid", overrides=["problem.duration=0.01"])
    m = make_method("rnn-jin", p, beta=1e12)  # an integrated gain of 1e9 per tick
    m.reset(p.q0.copy())
    m.step(0, 0.0, p.q0)
    sol = m.step(1, p.dt, p.q0)  # would integrate ~1e9 RK4 sub-steps
    assert sol.status.value == "timeout" and "sub-steps" in sol.extras["error"]
    assert np.all(sol.x == 0)


def test_infeasible_label_agrees_with_the_feasibility_record():
    from toolkit.problem import load_problem
    from toolkit.sim.loop import run

    p = load_problem("paper_sinusoid", overrides=["problem.duration=0.005"])
    p = p.with_(qp_params=p.qp_params.replace(h0=1e12))  # past what a problem file may set
    # with ProxSuite's own iteration caps it reports PRIMAL_INFEASIBLE on these badly
    # scaled QPs (after ~10000 iterations); rcmkit's caps stop it earlier (timeout)
    for opts, allowed in (({"max_iter": 10000, "max_iter_in": 1500}, {"failed"}),
                          ({}, {"timeout"})):
        res = run(p, "proxqp-warm", **opts)
        st, feas = res.series["status"], res.series["tick_feasible"]
        assert feas.all()
        assert set(st) == allowed, res.summary["status_counts"]  # was 5/5 infeasible
    # a truly infeasible start keeps its label, and the record agrees
    q0 = np.asarray(BASE["start"]["q0"])
    tight = load_problem("paper_sinusoid", overrides=[
        f"limits.q_min={(q0 - 1e-6).tolist()}", f"limits.q_max={(q0 + 1e-6).tolist()}",
        "problem.duration=0.02"])
    res = run(tight, "proxqp-warm")
    st, feas = res.series["status"], res.series["tick_feasible"]
    assert np.any(st == "infeasible") and not np.any(feas[st == "infeasible"])


def test_a_run_whose_ticks_all_fail_exits_3(tmp_path):
    out = tmp_path / "run.npz"
    # vprnn ignores the joint-limit box: on this problem every command leaves it
    r = cli("run", "infeasible_limits", "-m", "vprnn", "--duration", "0.02", "--out", str(out))
    assert r.returncode == 3, r.stderr  # was 0 with {'ok': 1, 'outside_limits': 19}
    assert "failed on 19 of 20 ticks" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert out.is_file()  # the evidence is still written
    r = cli("run", "infeasible_limits", "-m", "proxqp-warm", "--duration", "0.02")
    assert r.returncode == 0, r.stderr  # infeasible ticks the record agrees with: no failure


def test_compare_and_sweep_rows_show_a_failing_method_as_failed(tmp_path):
    from toolkit.apps.compare import compare
    from toolkit.experiments.sweep import run_sweep
    from toolkit.methods.base import Method
    from toolkit.methods.registry import REGISTRY, register_method
    from toolkit.problem import load_problem

    class Raises(Method):
        name = "raises-every-tick"

        def _step(self, k, t, q):
            raise RuntimeError(f"boom at tick {k}")

    register_method("raises-every-tick", Raises)
    try:
        p = load_problem("paper_sinusoid", overrides=["problem.duration=0.02"])
        rows = {r["method"]: r for r in compare(p, ["raises-every-tick", "proxqp-warm"])}
        bad = rows["raises-every-tick"]
        assert bad["status_counts"] == {"failed": 20} and bad["success_rate"] == 0.0
        assert bad["run_status"] == "failed" and "failed on 20 of 20 ticks" in bad["error"]
        assert rows["proxqp-warm"]["run_status"] == "ok"
    finally:
        REGISTRY.unregister("raises-every-tick")
    rows = run_sweep([("a", {"f": True}), ("b", {"f": False})], _failing_task,
                     cache_dir=tmp_path, jobs=1, progress=False)
    assert [r.status for r in rows] == ["failed", "ok"] and all(r.ok for r in rows)
    again = run_sweep([("a", {"f": True})], _failing_task, cache_dir=tmp_path, jobs=1,
                      progress=False)
    assert again[0].cached and again[0].status == "failed"


def _failing_task(params: dict) -> dict:
    return {"method_failed": bool(params["f"]), "success_rate": 0.0 if params["f"] else 1.0}


# ---------------------------------------------------------------------------- compiled cache
CACHE_PROBE = r"""
import logging, sys
import casadi as ca, numpy as np
from toolkit.core import cache
x = ca.SX.sym("x", 3)
name = sys.argv[1]
scale = float(sys.argv[2])
f = ca.Function(name, [x], [ca.sin(x) * scale])
g = cache.compiled(f)
print(g is not f, float(np.asarray(g(np.array([1.0, 2.0, 3.0])))[0, 0]))
"""


def _probe(tmp_path: Path, name: str, scale: float) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RCMKIT_CACHE": str(tmp_path / "cc"),
           "RCMKIT_COMPILE": "1"}
    return subprocess.run([sys.executable, "-c", CACHE_PROBE, name, str(scale)],
                          capture_output=True, text=True, env=env, timeout=120)


def test_compiled_cache_rebuilds_truncated_foreign_and_garbage_artefacts(tmp_path):
    from toolkit.core.cache import compiler

    if compiler() is None:
        pytest.skip("no C compiler")
    want = float(2.0 * np.sin(1.0))
    r = _probe(tmp_path, "probe_fn", 2.0)
    assert r.returncode == 0 and r.stdout.split() == ["True", repr(want)], r.stderr
    assert r.stderr == ""
    (so,) = (tmp_path / "cc").glob("probe_fn_*.so")
    good = so.read_bytes()
    r = _probe(tmp_path, "probe_fn", 5.0)  # another Function of the same name: its own key
    (other,) = [p for p in (tmp_path / "cc").glob("probe_fn_*.so") if p != so]
    attacks = {
        "truncated": good[: len(good) // 3],  # a bus error when loaded blindly
        "foreign": other.read_bytes(),  # another Function's library: silently wrong numbers
        "garbage": b"\x7fELF" + os.urandom(4000),
        "empty": b"",
    }
    for what, data in attacks.items():
        so.write_bytes(data)
        r = _probe(tmp_path, "probe_fn", 2.0)
        assert r.returncode == 0, (what, r.returncode, r.stderr)
        assert r.stdout.split() == ["True", repr(want)], (what, r.stdout)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "rebuilding" in lines[0], (what, r.stderr)
        assert so.read_bytes() == good or len(so.read_bytes()) > 1000
        r = _probe(tmp_path, "probe_fn", 2.0)  # rebuilt once: quiet from then on
        assert r.stderr == "" and r.stdout.split()[0] == "True", (what, r.stderr)
    man = so.with_suffix(".json")
    man.unlink()  # an artefact without its manifest cannot be verified: rebuilt
    r = _probe(tmp_path, "probe_fn", 2.0)
    assert "no manifest" in r.stderr and r.stdout.split() == ["True", repr(want)]
    assert man.is_file()
    (tmp_path / "cc" / ".build-999999999-x").mkdir()  # a killed build's folder
    so.write_bytes(b"")
    _probe(tmp_path, "probe_fn", 2.0)
    assert not (tmp_path / "cc" / ".build-999999999-x").exists()


# ---------------------------------------------------------------------------- time
def _descendants(pid: int) -> set[int]:
    out: set[int] = set()
    todo = [pid]
    while todo:
        q = todo.pop()
        try:
            for t in os.listdir(f"/proc/{q}/task"):
                for c in Path(f"/proc/{q}/task/{t}/children").read_text().split():
                    out.add(int(c))
                    todo.append(int(c))
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs /proc")
@pytest.mark.parametrize("sig,code", [("SIGTERM", 143), ("SIGINT", 130)])
def test_signals_end_a_study_with_its_code_no_temporaries_no_children(tmp_path, sig, code):
    import signal
    import time

    out = tmp_path / "D"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    # SIGINT's default disposition in the child: a shell's background job (pytest under
    # `cmd &`) inherits SIGINT ignored, and Python then leaves it ignored, as it should
    p = subprocess.Popen([sys.executable, "-m", "toolkit", "study", "convergence", "--quick",
                          "--out", str(out), "--jobs", "2"], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(_descendants(p.pid)) < 2 and p.poll() is None:
        time.sleep(0.2)  # until the workers run (or the study is over)
    kids = _descendants(p.pid)
    p.send_signal(getattr(signal, sig))
    _, err = p.communicate(timeout=60)
    assert p.returncode == code, err[-2000:]
    assert err.strip().splitlines()[-1] in ("rcmkit: terminated", "rcmkit: interrupted")
    time.sleep(1.5)  # workers notice their parent is gone within WATCH_PERIOD_S
    assert not [k for k in kids if _alive(k)]
    left = [q for q in out.rglob("*") if q.name.endswith(".tmp") or ".build-" in q.name]
    assert not left


def test_tick_errors_stay_small_when_messages_quote_the_tick():
    import json
    import string

    from toolkit.methods.base import Method
    from toolkit.problem import load_problem
    from toolkit.sim.loop import MAX_TICK_ERRORS, OTHER_ERRORS, run

    class Numbered(Method):
        name = "numbered-errors"

        def _step(self, k, t, q):
            raise RuntimeError(f"boom at tick {k}, t = {t:.6f} s, q0 = {q[0]:.3e}")

    class Lettered(Method):
        name = "lettered-errors"

        def _step(self, k, t, q):
            letters = string.ascii_letters
            raise RuntimeError(f"boom {letters[k % 52]}{letters[(k // 52) % 52]}")

    p = load_problem("paper_sinusoid", overrides=["problem.duration=1.5"])
    res = run(p, Numbered(p), check_feasibility=False)
    assert res.meta["tick_errors"] == {"RuntimeError: boom at tick #, t = # s, q0 = #": 0}
    res = run(p, Lettered(p), check_feasibility=False)  # 1500 distinct texts
    errs = res.meta["tick_errors"]
    assert len(errs) == MAX_TICK_ERRORS + 1 and errs[OTHER_ERRORS] == 1500 - MAX_TICK_ERRORS
    assert len(json.dumps(errs)) < 2000  # was 1500 entries, 100 kB of meta


# ---------------------------------------------------------------------------- study cache
def _series_task(params: dict) -> dict:
    from toolkit.core.runfile import save_series

    save_series(params["series_path"], {"t": np.arange(50000.0)}, {"n": 1})
    return {"n": 1}


def test_a_truncated_series_file_makes_its_row_recompute(tmp_path):
    import json

    from toolkit.experiments.sweep import run_sweep

    series = tmp_path / "series" / "a.npz"
    tasks = [("a", {"series_path": str(series)})]
    (row,) = run_sweep(tasks, _series_task, cache_dir=tmp_path, jobs=1, progress=False)
    rec = json.loads((tmp_path / "a.json").read_text())
    assert rec["artefacts"]["series_path"]["size"] == series.stat().st_size
    data = series.read_bytes()
    series.write_bytes(data[: len(data) // 2])  # a truncated .npz: BadZipFile, exit 1 before
    with pytest.warns(UserWarning, match="a.npz does not match its checksum"):
        (row,) = run_sweep(tasks, _series_task, cache_dir=tmp_path, jobs=1, progress=False)
    assert not row.cached and series.read_bytes() == data
    (row,) = run_sweep(tasks, _series_task, cache_dir=tmp_path, jobs=1, progress=False)
    assert row.cached
    # a row written before checksums were stored: the archive's own CRC check
    del rec["artefacts"]
    (tmp_path / "a.json").write_text(json.dumps(rec))
    series.write_bytes(data[:-5000] + b"\0" * 5000)
    with pytest.warns(UserWarning, match="a.npz is"):
        (row,) = run_sweep(tasks, _series_task, cache_dir=tmp_path, jobs=1, progress=False)
    assert not row.cached


# ---------------------------------------------------------------------------- plugins
def _misbehaving_site(tmp_path: Path) -> Path:
    site = tmp_path / "site"
    site.mkdir()
    (site / "exitplug.py").write_text("import sys\nprint('EXITPLUG SAYS HELLO')\nsys.exit(3)\n")
    (site / "printplug.py").write_text(
        "import os\nprint('PRINTPLUG ON STDOUT')\nos.write(1, b'PRINTPLUG ON FD 1\\n')\n"
        "def methods():\n    print('PRINTPLUG METHODS')\n    return {}\n")
    (site / "raiseplug.py").write_text("raise RuntimeError('raiseplug is broken')\n")
    for name, ep in (("exitplug", "exit-method = exitplug:Thing"),
                     ("printplug", "printfam = printplug"),
                     ("raiseplug", "raise-method = raiseplug:Thing")):
        info = site / f"{name}-0.1.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
        (info / "entry_points.txt").write_text(f"[rcmkit.methods]\n{ep}\n")
    return site


def test_plugins_that_exit_print_or_raise_at_import_change_no_other_command(tmp_path):
    import json

    site = _misbehaving_site(tmp_path)
    env = {"PYTHONPATH": f"{ROOT}{os.pathsep}{site}"}
    r = cli("run", "paper_sinusoid", "--duration", "0.005", "--json", env=env)
    assert r.returncode == 0, r.stderr  # was exit 3, silently
    assert json.loads(r.stdout)["ticks"] == 5 and "PLUG" not in r.stdout + r.stderr  # not imported
    r = cli("list", env=env)
    assert r.returncode == 0, r.stderr
    assert "PLUG" not in r.stdout and "vprnn" in r.stdout
    assert "EXITPLUG SAYS HELLO" in r.stderr and "PRINTPLUG ON FD 1" in r.stderr
    warn = [ln for ln in r.stderr.splitlines() if ln.startswith("rcmkit: warning: plugin")]
    assert any("exitplug" in ln and "SystemExit(3)" in ln for ln in warn), r.stderr
    assert any("raiseplug" in ln and "raiseplug is broken" in ln for ln in warn), r.stderr
    r = cli("run", "paper_sinusoid", "-m", "exit-method", "--duration", "0.005", env=env)
    assert r.returncode == 2 and r.stdout == ""  # the plugin's own output went to stderr
    assert r.stderr.splitlines()[-1].startswith("rcmkit: error: plugin exitplug 0.1")


# ---------------------------------------------------------------------------- messages
@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_stdout_on_a_full_device_is_one_line_not_an_internal_error():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for args in (["list"], ["run", "paper_sinusoid", "--duration", "0.003", "--json"]):
        with open("/dev/full", "w") as full:
            r = subprocess.run([sys.executable, "-m", "toolkit", *args], stdout=full,
                               stderr=subprocess.PIPE, text=True, env=env, timeout=240)
        assert r.returncode == 2, r.stderr  # was 1, "internal error: OSError ..."
        assert r.stderr.strip() == "rcmkit: error: cannot write the output: No space left on device"


def test_relaxed_fallback_does_not_chatter_in_a_direction_the_tasks_do_not_see():
    from toolkit.methods.qp.base import fallback_x
    from toolkit.tickqp import ReducedQP
    from toolkit.tickqp.feasibility import relaxed_velocity

    rng = np.random.default_rng(0)
    A0 = rng.normal(size=(5, 6))
    lb, ub = -np.full(6, 3.14), np.full(6, 3.14)
    b0 = 30 * rng.normal(size=5)  # far beyond the box: every tick is infeasible
    plain, anchored, prev = [], [], None
    for _ in range(200):
        A = A0 + 1e-3 * rng.normal(size=A0.shape)
        A[:, 5] = 1e-12 * rng.normal(size=5)  # joint 6 rolls the tool about its shaft
        b = b0 + rng.normal(size=5)
        plain.append(relaxed_velocity(A, b, lb, ub)[0])
        x = fallback_x("relax", prev, lb, ub, ReducedQP(np.eye(6), np.zeros(6), A, b, lb, ub), n=6)
        anchored.append(x)
        prev = x
    plain_a, anch = np.array(plain), np.array(anchored)
    flips = lambda v: int(np.sum(np.diff(np.sign(v)) != 0))  # noqa: E731
    assert flips(plain_a[:, 5]) > 50 and np.abs(plain_a[:, 5]).max() > 0.1  # the chattering
    assert np.abs(anch[:, 5]).max() < 1e-4  # DAQP-tolerance drift, against +-3.14 before
    # the joints the tasks do see get the same least-squares answer
    res = [np.abs(A0 @ x - b0).max() for x in plain_a], [np.abs(A0 @ x - b0).max() for x in anch]
    assert np.mean(res[1]) <= np.mean(res[0]) * (1 + 1e-3)


# ---------------------------------------------------------------------------- bounds, children
@pytest.mark.parametrize("name", ["proxqp-warm", "qp-proxqp"])
def test_solver_calls_on_absurd_gains_end_as_timeout_ticks(name):
    from toolkit.problem import load_problem
    from toolkit.sim.loop import run

    p = load_problem("paper_sinusoid", overrides=["problem.duration=0.003"])
    p = p.with_(qp_params=p.qp_params.replace(h0=1e308))  # past the file's limit on purpose
    res = run(p, name, check_feasibility=False)  # ran for more than 300 s before
    assert set(res.series["status"]) == {"timeout"}, res.summary["status_counts"]
    assert np.all(res.series["qdot"] == 0)  # a timed-out command is discarded
    assert res.summary["method_failed"]


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_a_killed_compiling_process_leaves_no_compiler_behind(tmp_path):
    import signal
    import time

    marker = tmp_path / "pid"
    code = (f"import os, sys\nsys.path.insert(0, {str(ROOT)!r})\n"
            "from toolkit.core.cache import _run_compiler\n"
            f"_run_compiler(['sh', '-c', 'echo $$ > {marker}; exec sleep 60'])\n")
    p = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.monotonic() + 60
    while not (marker.exists() and marker.read_text().strip()) and time.monotonic() < deadline:
        time.sleep(0.1)
    child = int(marker.read_text())
    assert _alive(child)
    p.send_signal(signal.SIGKILL)  # rcmkit killed mid-build: its compiler must not linger
    p.wait(timeout=30)
    time.sleep(0.5)
    assert not _alive(child)
