"""The install is real: dependencies declared, shipped files found through the package.

A non-editable ``pip install .`` once gave an ``rcmkit`` whose named problems and
studies were looked up in the source tree, and pandas, tabulate, scipy and cycler were imported
but not declared.
"""

from __future__ import annotations

import argparse
import ast
import importlib.metadata as md
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
import venv
from pathlib import Path

import pytest

from toolkit.core import provenance
from toolkit.experiments.study import STUDIES, StudyError, load_study, study_dirs
from toolkit.problem import PROBLEMS_DIR, list_problems, problem_path

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
FIRST_PARTY = {"toolkit"}
#: Imports that are optional: guarded by ``except ImportError`` and declared in this extra.
OPTIONAL = {"distributed": "dist", "pink": "peers", "crocoddyl": "peers", "mim_solvers": "peers"}
#: Import names that no installed distribution's metadata maps (none today: see _dists_of).
KNOWN_DISTS: dict[str, str] = {}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _req_name(req: str) -> str:
    m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", req)
    assert m, req
    return _norm(m.group(1))


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(top-level module, guarded) of every absolute import in a file.

    Guarded: inside the body of a ``try`` that catches ImportError or ModuleNotFoundError.
    """
    found: list[tuple[str, bool]] = []

    def catches_import_error(t: ast.Try) -> bool:
        for h in t.handlers:
            types = h.type.elts if isinstance(h.type, ast.Tuple) else [h.type]
            if any(isinstance(x, ast.Name) and x.id in ("ImportError", "ModuleNotFoundError")
                   for x in types):
                return True
        return False

    def visit(node: ast.AST, guarded: bool) -> None:
        if isinstance(node, ast.Import):
            found.extend((a.name.split(".")[0], guarded) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.module.split(".")[0], guarded))
        if isinstance(node, ast.Try):
            g = guarded or catches_import_error(node)
            for child in node.body:
                visit(child, g)
            for child in [*node.handlers, *node.orelse, *node.finalbody]:
                visit(child, guarded)
            return
        for child in ast.iter_child_nodes(node):
            visit(child, guarded)

    visit(ast.parse(path.read_text(), filename=str(path)), False)
    return found


def _third_party_imports() -> dict[str, dict[str, bool]]:
    """Module -> {file: guarded} for every non-stdlib, non-first-party import."""
    out: dict[str, dict[str, bool]] = {}
    for folder in ("toolkit", "studies"):
        for f in sorted((ROOT / folder).rglob("*.py")):
            for mod, guarded in _imports(f):
                if mod in sys.stdlib_module_names or mod in FIRST_PARTY:
                    continue
                files = out.setdefault(mod, {})
                rel = str(f.relative_to(ROOT))
                files[rel] = files.get(rel, True) and guarded
    return out


def _dists_of(module: str, table: dict[str, list[str]]) -> set[str]:
    """The distributions that provide an import name.

    ``packages_distributions()`` reads top-level names from the distributions' metadata; a
    wheel that installs below a prefix (pin's ``cmeel.prefix/.../pinocchio``) is found by
    the file the module would be imported from.
    """
    if module in table:
        return {_norm(d) for d in table[module]}
    if module in KNOWN_DISTS:
        return {_norm(KNOWN_DISTS[module])}
    spec = importlib.util.find_spec(module)
    origin = spec.origin if spec and spec.origin not in (None, "namespace") else None
    if origin is None and spec and spec.submodule_search_locations:
        origin = next(iter(spec.submodule_search_locations))
    if origin:
        target = Path(origin).resolve()
        for dist in md.distributions():
            for f in dist.files or ():
                if str(f).endswith(target.name) and Path(dist.locate_file(f)).resolve() == target:
                    return {_norm(dist.metadata["Name"])}
    return {_norm(module)}


def test_every_third_party_import_is_declared():
    project = PYPROJECT["project"]
    core = {_req_name(r) for r in project["dependencies"]}
    extras = {k: {_req_name(r) for r in v} for k, v in project["optional-dependencies"].items()}
    table = md.packages_distributions()
    imports = _third_party_imports()
    assert {"numpy", "casadi", "pandas", "scipy", "tabulate"} <= set(imports)  # the parser works
    missing = []
    for mod, files in sorted(imports.items()):
        dists = _dists_of(mod, table)
        if dists & core:
            continue
        where = ", ".join(f for f, g in files.items() if not g) or ", ".join(files)
        if all(files.values()) and mod in OPTIONAL:
            if not dists & extras[OPTIONAL[mod]]:
                missing.append(f"{mod} (guarded, in {where}): not in extra '{OPTIONAL[mod]}'")
            continue
        missing.append(f"{mod} (distribution {'/'.join(sorted(dists))}, imported in {where})")
    assert not missing, "imported but not declared in pyproject.toml dependencies: " + "; ".join(missing)


def test_optional_imports_are_guarded_and_their_extra_exists():
    imports = _third_party_imports()
    for mod, extra in OPTIONAL.items():
        assert extra in PYPROJECT["project"]["optional-dependencies"]
        assert mod in imports and all(imports[mod].values()), f"{mod} must only be imported guarded"


def test_pyproject_ships_problems_and_studies_inside_the_package():
    st = PYPROJECT["tool"]["setuptools"]
    assert {"toolkit.problems", "toolkit.studies"} <= set(st["packages"])
    assert st["package-dir"] == {"toolkit.problems": "problems", "toolkit.studies": "studies"}
    assert "*.toml" in st["package-data"]["toolkit.problems"]
    assert (ROOT / "problems" / "__init__.py").is_file() and (ROOT / "studies" / "__init__.py").is_file()
    assert sorted(STUDIES) == sorted(p.stem for p in (ROOT / "studies").glob("*.py") if p.stem != "__init__")


def test_shipped_problems_are_listed_and_found_by_name():
    assert sorted(p.stem for p in (ROOT / "problems").glob("*.toml")) == list_problems()
    assert PROBLEMS_DIR.samefile(ROOT / "problems")  # here: the checkout (editable or on sys.path)
    for name in list_problems():
        assert problem_path(name).is_file()


def test_problem_path_prefers_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    shipped = problem_path("problems/circle.toml")  # nothing here: the shipped file
    assert shipped.is_file() and shipped.samefile(PROBLEMS_DIR / "circle.toml")
    (tmp_path / "problems").mkdir()
    (tmp_path / "problems" / "circle.toml").write_text("# mine\n")
    assert problem_path("problems/circle.toml") == Path("problems/circle.toml")  # the user's copy
    assert not problem_path("problems/nope.toml").exists()


def test_every_study_loads_with_a_main():
    for name in STUDIES:
        mod = load_study(name)
        assert callable(mod.main)
    with pytest.raises(StudyError):
        load_study("nope")


def test_study_folders_default_to_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out, cache = study_dirs("paper", argparse.Namespace(out=None, quick=True))
    assert out == tmp_path / "reports" / "paper"
    assert cache == tmp_path / ".rcmkit_cache" / "studies" / "paper-quick"
    out, cache = study_dirs("paper", argparse.Namespace(out=str(tmp_path / "o"), quick=False))
    assert out == tmp_path / "o" and cache == tmp_path / "o" / ".cache"
    assert out.is_dir() and cache.is_dir()
    (tmp_path / "file").write_text("")
    with pytest.raises(StudyError, match="cannot create"):
        study_dirs("paper", argparse.Namespace(out=str(tmp_path / "file"), quick=False))


@pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")
def test_git_commit_only_for_a_checkout_that_tracks_the_package(tmp_path, monkeypatch):
    assert provenance.git_commit() is None or re.match(r"^[0-9a-f]{40}(\+dirty)?$", provenance.git_commit())
    # a copy of the package outside any checkout (like site-packages): no commit
    fake = tmp_path / "site" / "toolkit" / "provenance.py"
    fake.parent.mkdir(parents=True)
    fake.write_text("")
    monkeypatch.setattr(provenance, "__file__", str(fake))
    assert provenance.git_commit() is None
    # a package below an ignored folder of an unrelated checkout (a .venv inside it): no commit
    repo = tmp_path / "repo"
    venv_pkg = repo / ".venv" / "lib" / "toolkit" / "provenance.py"
    venv_pkg.parent.mkdir(parents=True)
    venv_pkg.write_text("")
    (repo / ".gitignore").write_text(".venv/\n")
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false"]
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    subprocess.run([*git, "-C", str(repo), "add", ".gitignore"], check=True)
    subprocess.run([*git, "-C", str(repo), "commit", "-qm", "x"], check=True)
    monkeypatch.setattr(provenance, "__file__", str(venv_pkg))
    assert provenance.git_commit() is None
    # no git at all: None, not a crash
    monkeypatch.setenv("PATH", str(tmp_path / "nothing"))
    assert provenance.git_commit() is None


# ---------------------------------------------------------------------------- the real install
def _run(cmd: list[str], cwd: Path, env: dict[str, str], timeout: float = 900) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{' '.join(cmd)} -> {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    return r


@pytest.mark.slow
def test_wheel_install_runs_list_named_problem_and_study(tmp_path):
    """Build the wheel, install it (not editable) in a venv, use it from an empty folder.

    The venv sees the host's packages (``--system-site-packages``) so that the dependencies
    need no download; rcmkit itself comes from the wheel, not from this checkout.
    """
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    # build from a clean copy: setuptools builds in the source folder, and a build/ left
    # there (stale files included) must neither leak into the wheel nor litter the checkout
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".git", "build", "dist", "*.egg-info", ".venv", "reports", ".rcmkit_cache", "__pycache__",
        ".*_cache"))
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-q", "-w", str(wheels)],
         cwd=tmp_path, env=env)
    (wheel,) = wheels.glob("rcmkit-*.whl")
    vdir = tmp_path / "venv"
    venv.EnvBuilder(system_site_packages=True, with_pip=True).create(vdir)
    py = vdir / "bin" / "python"
    _run([str(py), "-m", "pip", "install", "--no-deps", "--force-reinstall", "-q", str(wheel)],
         cwd=tmp_path, env=env)
    empty = tmp_path / "empty"
    empty.mkdir()
    where = _run([str(py), "-c", "import toolkit.problem as p; print(p.__file__); print(p.PROBLEMS_DIR)"],
                 cwd=empty, env=env).stdout.split()
    assert all(str(vdir) in w for w in where), where  # the wheel's package, not the checkout
    rcmkit = str(vdir / "bin" / "rcmkit")

    out = _run([rcmkit, "list"], cwd=empty, env=env).stdout
    assert "problems:" in out and "paper_sinusoid" in out and "vprnn" in out

    out = _run([rcmkit, "run", "paper_sinusoid", "--method", "vprnn", "--duration", "1", "--json"],
               cwd=empty, env=env).stdout
    summary = json.loads(out)
    assert summary["problem"] == "paper_sinusoid" and summary["method"] == "vprnn"
    assert summary["ticks"] >= 1000 and summary["tracking_error_max_m"] < 1e-2
    # a shipped problem with a data file beside it, and the dynamic regime's subpackage
    for args in (["recorded_suture", "--duration", "0.2"],
                 ["paper_sinusoid", "--regime", "dynamic", "--duration", "0.2"]):
        out = _run([rcmkit, "run", *args, "--method", "vprnn", "--json"], cwd=empty, env=env).stdout
        assert json.loads(out)["ticks"] == 200, args

    dest = tmp_path / "report"
    _run([rcmkit, "study", "paper", "--quick", "--out", str(dest)], cwd=empty, env=env, timeout=1800)
    text = (dest / "REPORT.md").read_text()
    pngs = list(dest.glob("*.png"))
    assert pngs and all(f"({p.name})" in text for p in pngs)
    assert sorted(p.name for p in empty.iterdir()) == []  # nothing written to the working directory
    site = Path(where[0]).parent
    assert not (site / "reports").exists() and not (site.parent / "reports").exists()


@pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")
def test_git_commit_dirty_ignores_the_generated_reports(tmp_path):
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false"]
    repo = tmp_path / "repo"
    (repo / "reports").mkdir(parents=True)
    (repo / "code.py").write_text("a = 1\n")
    (repo / "reports" / "r.md").write_text("old\n")
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    subprocess.run([*git, "-C", str(repo), "add", "."], check=True)
    subprocess.run([*git, "-C", str(repo), "commit", "-qm", "x"], check=True)
    assert not provenance.git_commit(repo).endswith("+dirty")
    (repo / "reports" / "r.md").write_text("regenerated\n")  # a study rewrote a report
    assert not provenance.git_commit(repo).endswith("+dirty")
    (repo / "code.py").write_text("a = 2\n")
    assert provenance.git_commit(repo).endswith("+dirty")


def test_every_subpackage_and_problem_data_file_is_packaged():
    """Regression: toolkit.sim.dynamics and problems/data/ were left out of the wheel."""
    import fnmatch

    root = Path(__file__).resolve().parent.parent
    tool = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    declared = set(tool["packages"])
    found = {".".join(p.relative_to(root).parent.parts) for p in (root / "toolkit").rglob("__init__.py")}
    assert found <= declared, f"subpackages not in [tool.setuptools] packages: {found - declared}"
    patterns = tool["package-data"]["toolkit.problems"]
    for f in (root / "problems").rglob("*"):
        if not f.is_file() or "__pycache__" in f.parts or f.name == "__init__.py":
            continue
        rel = f.relative_to(root / "problems").as_posix()
        shipped = any(fnmatch.fnmatch(rel, pat) for pat in patterns)
        assert shipped, f"problems/{rel} is not shipped (package-data of toolkit.problems: {patterns})"
