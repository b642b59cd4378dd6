"""``rcmkit export-qps``: files qpsolvers reads, outside solvers reach the stored optimum,
qpbenchmark runs the generated test set unchanged."""

from __future__ import annotations

import json

import numpy as np
import pytest
import qpsolvers

from toolkit.apps.cli import main
from toolkit.problem import load_problem
from toolkit.tickqp import TickQPAtState


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("qps")
    rc = main(["export-qps", "paper_sinusoid", "--out", str(out), "--duration", "0.05",
               "--every", "10", "--solvers", "qp-quadprog,cvxpy-clarabel"])
    assert rc == 0
    return out


def test_files_and_manifest(exported):
    ticks = sorted(p.name for p in exported.glob("tick_?????.npz"))
    assert ticks == [f"tick_{k:05d}.npz" for k in (0, 10, 20, 30, 40)]
    man = json.loads((exported / "manifest.json").read_text())
    assert man["method"] == "proxqp-warm" and man["every"] == 10 and man["rcm_form"] == "tangent"
    assert [e["tick"] for e in man["ticks"]] == [0, 10, 20, 30, 40]
    for e in man["ticks"]:
        assert set(e["solutions"]) == {"proxqp-warm", "qp-quadprog", "cvxpy-clarabel"}
        assert all(s["status"] == "optimal" for s in e["solutions"].values())
    assert (exported / "README.md").is_file() and (exported / "rcmkit_qps.py").is_file()


@pytest.mark.parametrize("outside", ["quadprog", "clarabel"])
def test_outside_solver_reaches_stored_optimum(exported, outside):
    if outside not in qpsolvers.available_solvers:
        pytest.skip(f"{outside} not installed")
    for path in sorted(exported.glob("tick_?????.npz")):
        prob = qpsolvers.Problem.load(str(path))
        assert prob.P.shape == (7, 7) and prob.A.shape == (5, 7) and prob.G is None
        sol = qpsolvers.solve_problem(prob, solver=outside)
        assert sol.found
        assert max(sol.primal_residual(), sol.dual_residual()) < 1e-7
        qp = TickQPAtState.load(path)
        for method in ("proxqp-warm", "qp-quadprog", "cvxpy-clarabel"):
            with np.load(path.with_name(f"{path.stem}.{method}.npz")) as d:
                x = d["x"]
                assert str(d["status"]) == "optimal"
                assert "y" in d.files and "z_box" in d.files
            assert np.max(np.abs(x - sol.x)) <= 1e-6, (path.name, method)
            assert abs(qp.objective(x) - qp.objective(sol.x)) <= 1e-9 * max(
                1.0, abs(qp.objective(sol.x)))


def test_qpbenchmark_runs_the_test_set_unchanged(exported, tmp_path):
    pytest.importorskip("qpbenchmark")
    from qpbenchmark import Results
    from qpbenchmark import run as qpb_run
    from qpbenchmark.benchmark import load_test_set

    ts = load_test_set(str(exported / "rcmkit_qps.py"))  # what `qpbenchmark FILE run` calls
    names = [p.name for p in ts]
    assert names == [f"tick_{k:05d}" for k in (0, 10, 20, 30, 40)]
    results = Results(tmp_path / "results.csv", ts)
    qpb_run(ts, results, only_settings="high_accuracy", only_solver="quadprog")
    df = results.df
    assert len(df) == 5 and bool(df["found"].all())
    assert float(df["primal_residual"].max()) < 1e-9


def test_bad_inputs_exit_2(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["export-qps", "paper_sinusoid", "--out", str(f), "--duration", "0.01"]) == 2
    assert "not a directory" in capsys.readouterr().err
    assert main(["export-qps", "paper_sinusoid", "--out", str(tmp_path / "o"), "--duration",
                 "0.01", "--solvers", "qp-nosuch"]) == 2
    assert main(["export-qps", "paper_sinusoid", "--out", str(tmp_path / "o"), "--duration",
                 "0.01", "--method", "nosuch"]) == 2


def test_stale_temporaries_of_a_killed_export_are_removed(tmp_path):
    """Regression: an export killed mid-way left .<name>.export-* / .<name>.old-* folders."""
    from toolkit.apps.export import export_qps

    out = tmp_path / "qps"
    for stale in (tmp_path / ".qps.export-abc", tmp_path / ".qps.old-def"):
        stale.mkdir()
        (stale / "tick_00000.npz").write_text("half")
    export_qps(load_problem("paper_sinusoid").with_(duration=0.02), out, every=10)
    assert (out / "manifest.json").is_file()
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".qps.")]


def test_second_export_to_the_same_target_is_refused(tmp_path):
    import fcntl

    from toolkit.apps.export import export_qps
    from toolkit.core.exceptions import ExportError

    with open(tmp_path / ".qps.lock", "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(ExportError, match="another export"):
            export_qps(load_problem("paper_sinusoid").with_(duration=0.02), tmp_path / "qps", every=10)
    assert not (tmp_path / "qps").exists()
