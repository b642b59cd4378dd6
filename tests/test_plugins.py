"""Method plugins: entry points read from real package metadata, broken plugins, run-time
registration, ``rcmkit list`` origins, the studies' ``--methods``, and the example plugin
package installed into a virtual environment (slow)."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import toolkit
import toolkit.methods.registry as solvers
from problems import base_problem
from toolkit.apps.cli import main as cli_main
from toolkit.core.exceptions import OptionError, PluginError, StudyError, UnknownMethodError
from toolkit.experiments.study import extra_methods, study_parser
from toolkit.methods.base import Method, Status, TickSolution
from toolkit.methods.registry import MethodRegistry

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "rcmkit-dls"

PLUGIN_MODULE = '''
import numpy as np
from toolkit.methods.base import Method, Status, TickSolution, check_options


class Hold(Method):
    """Commands q_dot = gain * 0 (the arm holds still)."""

    name = "fake-hold"

    def __init__(self, problem, **options):
        super().__init__(problem, **options)
        self.opts = check_options(self.name, options, {"gain": 0.0})

    def _step(self, k, t, q):
        return TickSolution(x=np.zeros(7), status=Status.OK, extras={"k": k})


class Anon(Hold):
    name = "method"  # not its registered name: the registry names the instance


def raising_factory(problem, **options):
    raise RuntimeError("cannot build\\nsecond line")


def not_a_method(problem, **options):
    return 42


class BadFamily:
    @staticmethod
    def methods():
        raise ValueError("no methods today")


def methods():
    return {"fake-fam-a": Hold, "fake-fam-b": Anon}
'''


def _dist(site: Path, name: str, version: str, entry_points: str) -> None:
    """A ``NAME-VERSION.dist-info`` folder: what pip writes, what importlib.metadata reads."""
    info = site / f"{name.replace('-', '_')}-{version}.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    (info / "entry_points.txt").write_text(textwrap.dedent(entry_points))


@pytest.fixture
def plugin_site(tmp_path, monkeypatch):
    """Two fake installed distributions on sys.path: a good one and a broken one."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "fakeplug_mod.py").write_text(PLUGIN_MODULE)
    _dist(site, "fakeplug", "1.2.3", """
        [rcmkit.methods]
        fake-hold = fakeplug_mod:Hold
        fake-anon = fakeplug_mod:Anon
        fakefam = fakeplug_mod
        fake-raising = fakeplug_mod:raising_factory
        fake-notmethod = fakeplug_mod:not_a_method
        [console_scripts]
        unrelated = fakeplug_mod:methods
        """)
    _dist(site, "zbrokenplug", "0.0.1", """
        [rcmkit.methods]
        broken-import = fakeplug_no_such_module:Thing
        broken-family = fakeplug_mod:BadFamily
        vprnn = fakeplug_mod:Hold
        fake-hold = fakeplug_mod:Anon
        """)
    monkeypatch.syspath_prepend(str(site))
    sys.modules.pop("fakeplug_mod", None)
    reg = MethodRegistry()
    monkeypatch.setattr(solvers, "REGISTRY", reg)  # what make_method, the CLI and studies use
    yield reg
    sys.modules.pop("fakeplug_mod", None)


@pytest.fixture
def fresh_registry(monkeypatch):
    reg = MethodRegistry(group=None)  # built-ins only: no installed plugin interferes
    monkeypatch.setattr(solvers, "REGISTRY", reg)
    return reg


def test_entry_points_from_package_metadata(plugin_site):
    e = plugin_site.entries()
    assert e["fake-hold"].kind == "plugin"
    assert e["fake-hold"].origin == "fakeplug 1.2.3 (entry point fake-hold = fakeplug_mod:Hold)"
    assert {"fake-fam-a", "fake-fam-b", "fake-anon"} <= set(e)  # a family and a factory
    assert e["fake-fam-a"].origin.startswith("fakeplug 1.2.3 (entry point fakefam = fakeplug_mod")
    assert e["vprnn"].kind == "builtin"  # the clashing plugin did not replace the built-in
    assert "unrelated" not in e  # other groups are not methods
    pr = base_problem().with_(duration=0.005)
    m = solvers.make_method("fake-hold", pr, gain=1.0)
    assert isinstance(m, Method) and m.name == "fake-hold"
    assert solvers.make_method("fake-anon", pr).name == "fake-anon"  # named as asked for
    with pytest.raises(OptionError, match="no option"):  # the plugin's own error, unchanged
        solvers.make_method("fake-hold", pr, nope=1)
    from toolkit.sim.loop import run

    res = run(pr, "fake-fam-a")
    assert res.summary["method"] == "fake-fam-a"
    assert res.summary["status_counts"] == {"ok": pr.n_ticks}
    assert np.allclose(res.series["q"], pr.q0)  # it held still


def test_broken_plugins_are_one_line_each_and_break_nothing_else(plugin_site):
    probs = {p.names: p for p in plugin_site.failures()}
    assert set(probs) == {("broken-import",), ("broken-family",), ("vprnn",), ("fake-hold",)}
    imp = probs[("broken-import",)]
    assert imp.blocks and "cannot load: ModuleNotFoundError" in imp.line()
    assert imp.line().startswith("plugin zbrokenplug 0.0.1 (entry point broken-import")
    assert "no methods today" in probs[("broken-family",)].line()
    clash = probs[("vprnn",)]
    assert not clash.blocks
    assert "clashes with the builtin method from toolkit.methods.neural.vprnn" in clash.line()
    assert "clashes with the plugin method from fakeplug 1.2.3" in probs[("fake-hold",)].line()
    for p in probs.values():
        assert "\n" not in p.line()
    pr = base_problem().with_(duration=0.005)
    with pytest.raises(PluginError, match="^plugin zbrokenplug 0.0.1 .*cannot load"):
        solvers.make_method("broken-import", pr)
    with pytest.raises(PluginError, match="fake-raising.*failed to build: RuntimeError: cannot build$"):
        solvers.make_method("fake-raising", pr)
    with pytest.raises(PluginError, match="returned int, not a toolkit.methods.base.Method"):
        solvers.make_method("fake-notmethod", pr)
    with pytest.raises(UnknownMethodError):
        solvers.make_method("no-such-method-anywhere", pr)
    assert type(solvers.make_method("vprnn", pr)).__module__ == "toolkit.methods.neural.vprnn"


def test_list_shows_origins_and_broken_plugins_on_stderr(plugin_site, capsys):
    assert cli_main(["list"]) == 0
    out, err = capsys.readouterr()
    lines = {ln.split()[0]: ln for ln in out.splitlines() if ln.startswith("  ")}
    assert "built-in: toolkit.methods.neural.vprnn" in lines["vprnn"]
    assert "plugin: fakeplug 1.2.3 (entry point fake-hold = fakeplug_mod:Hold)" in lines["fake-hold"]
    assert "broken-import" not in lines
    err_lines = err.strip().splitlines()
    assert len(err_lines) == 4 and all(ln.startswith("rcmkit: warning: plugin ") for ln in err_lines)
    # run: a broken plugin's method is a one-line error (exit 2); others run, and the clash
    # is reported when (and only when) its name is asked for.
    assert cli_main(["run", "paper_sinusoid", "--method", "broken-import", "--duration", "0.005"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot load" in err
    assert cli_main(["run", "paper_sinusoid", "--method", "fake-hold", "--duration", "0.005",
                     "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["method"] == "fake-hold"
    assert "clashes" in err and "brokenplug" in err  # fake-hold was also claimed by brokenplug
    assert cli_main(["run", "paper_sinusoid", "--method", "fake-fam-a", "--duration", "0.005"]) == 0
    assert capsys.readouterr().err == ""


def test_register_method(fresh_registry, capsys):
    pr = base_problem().with_(duration=0.005)
    calls = []

    class Still(Method):
        name = "still"

        def _step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
            calls.append(k)
            return TickSolution(x=np.zeros(7), status=Status.OK)

    e = toolkit.register_method("still", Still)
    assert e.kind == "runtime" and "still" in solvers.available_methods()
    assert solvers.make_method("still", pr).name == "still"
    toolkit.register_method("still", lambda problem, **o: Still(problem, **o))  # cell re-run
    from toolkit.sim.loop import run

    assert run(pr, "still").summary["status_counts"] == {"ok": pr.n_ticks}
    assert len(calls) == pr.n_ticks
    assert cli_main(["list"]) == 0
    assert any(ln.split() == ["still", "registered", "at", "run", "time"]
               for ln in capsys.readouterr().out.splitlines())
    with pytest.raises(PluginError, match="already exists .*builtin.*replace=True"):
        toolkit.register_method("vprnn", Still)
    with pytest.raises(PluginError, match="not callable"):
        toolkit.register_method("x", 3)  # type: ignore[arg-type]
    with pytest.raises(PluginError, match="method name"):
        toolkit.register_method("a,b", Still)
    toolkit.register_method("nullspace", Still, replace=True)
    assert isinstance(solvers.make_method("nullspace", pr), Still)
    fresh_registry.unregister("nullspace")
    assert not isinstance(solvers.make_method("nullspace", pr), Still)
    with pytest.raises(PluginError, match="not registered at run time"):
        fresh_registry.unregister("vprnn")


def test_example_plugin_runs_through_register_method(fresh_registry, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE))
    import rcmkit_dls

    assert len((EXAMPLE / "rcmkit_dls.py").read_text().splitlines()) < 80
    toolkit.register_method("dls", rcmkit_dls.DLS)
    from toolkit.sim.loop import run

    pr = base_problem().with_(duration=0.2)
    s = run(pr, "dls").summary
    assert s["status_counts"] == {"ok": pr.n_ticks}
    assert s["tracking_error_max_m"] < 1e-4 and s["rcm_error_max_m"] < 1e-4
    assert s["joint_limit_violation_max_rad"] == 0.0 and s["velocity_limit_violation_max_rad_s"] == 0.0


def test_studies_take_extra_methods(fresh_registry, tmp_path):
    ap = study_parser("paper", "x")
    args = ap.parse_args(["--methods", "nullspace, qp-quadprog,,qp-quadprog"])
    assert args.methods == ["nullspace", "qp-quadprog"]
    assert extra_methods(args, ["vprnn", "nullspace"]) == ["qp-quadprog"]
    assert ap.parse_args([]).methods == []
    with pytest.raises(StudyError, match="unknown method 'nope'"):
        extra_methods(ap.parse_args(["--methods", "nope"]), [])
    from toolkit.apps.cli import build_parser
    from toolkit.experiments.study import load_study, study_argv

    ns = build_parser().parse_args(["study", "paper", "--quick", "--methods", "dls,vprnn"])
    assert study_argv(ns)[-2:] == ["--methods", "dls,vprnn"]
    paper = load_study("paper")
    keys = [k for k, _ in paper.tasks(True, tmp_path, ["qp-quadprog"])]
    assert "paper_sinusoid__qp-quadprog" in keys and "random_start__qp-quadprog" in keys
    assert "recorded_suture" in paper.PROBLEMS
    rob = load_study("robustness")
    assert any(p["method"] == "qp-quadprog" for _, p in rob.tasks(True, ["qp-quadprog"]))
    with pytest.raises(StudyError, match="convergence study"):
        load_study("convergence").main(["--quick", "--methods", "vprnn", "--out", str(tmp_path)])


def test_paper_study_shows_a_registered_method(fresh_registry, tmp_path, monkeypatch):
    """A run-time method in the quick paper study (--jobs 1): results table and figures."""
    monkeypatch.syspath_prepend(str(EXAMPLE))
    import rcmkit_dls

    toolkit.register_method("dls", rcmkit_dls.DLS)
    from toolkit.experiments.study import load_study

    out = tmp_path / "paper"
    assert load_study("paper").main(["--quick", "--out", str(out), "--jobs", "1",
                                      "--methods", "dls"]) == 0
    with open(out / "results.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["method"] == "dls"]
    assert {r["problem"] for r in rows} == {"paper_sinusoid", "random_start"}
    assert all(r["status"] == "ok" for r in rows)
    assert "dls" in (out / "REPORT.md").read_text()


# ---------------------------------------------------------------------------- installed example
def _venv_with_example(tmp: Path) -> Path:
    """A venv on top of this Python with the example plugin pip-installed into it."""
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip",
                    str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    # setuptools < 70.1 builds wheels only with the `wheel` package; without it pip builds
    # in an isolated environment (it fetches setuptools and wheel).
    probe = ("import importlib.util, setuptools; v = tuple(int(x) for x in "
             "setuptools.__version__.split('.')[:2]); "
             "print(int(v >= (70, 1) or importlib.util.find_spec('wheel') is not None))")
    local = subprocess.run([str(py), "-c", probe], capture_output=True, text=True).stdout.strip() == "1"
    cmd = [str(py), "-m", "pip", "install", "--no-deps", "--quiet", "--disable-pip-version-check"]
    cmd += (["--no-build-isolation"] if local else []) + [str(EXAMPLE)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp)
    if r.returncode != 0:
        raise AssertionError(f"pip install of the example failed: {r.stderr[-2000:]}")
    return py


@pytest.mark.slow
def test_example_plugin_installed_in_a_venv(tmp_path):
    py = _venv_with_example(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}  # this checkout's toolkit

    def rcmkit(*a: str) -> subprocess.CompletedProcess:
        return subprocess.run([str(py), "-m", "toolkit", *a], capture_output=True, text=True,
                              env=env, cwd=tmp_path, timeout=600)

    r = rcmkit("list")
    assert r.returncode == 0, r.stderr
    assert "plugin: rcmkit-dls 0.1.0 (entry point dls = rcmkit_dls:DLS)" in r.stdout
    r = rcmkit("run", "paper_sinusoid", "--method", "dls", "--duration", "0.3", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["method"] == "dls" and s["status_counts"] == {"ok": 300}
    assert s["tracking_error_max_m"] < 1e-4 and s["rcm_error_max_m"] < 1e-4
    assert s["joint_limit_violation_max_rad"] == 0.0
    r = rcmkit("compare", "paper_sinusoid", "--methods", "dls,vprnn", "--duration", "0.3",
               "--csv", str(tmp_path / "cmp.csv"), "--json")
    assert r.returncode == 0, r.stderr
    rows = {row["method"]: row for row in json.loads(r.stdout)}
    assert set(rows) == {"dls", "vprnn"}
    for row in rows.values():
        assert row["run_status"] == "ok" and row["error"] is None
        assert row["tracking_error_max_m"] < 1e-3 and row["rcm_error_max_m"] < 1e-3
