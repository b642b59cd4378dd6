"""A tiny run of every study: it writes REPORT.md with provenance, tables and figures."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from toolkit.study import STUDIES, StudyError, load_study


@pytest.mark.parametrize("name", [s for s in STUDIES if s != "solvers"] + ["solvers"])
def test_quick_study_writes_a_report(name, tmp_path):
    mod = load_study(name)
    out = tmp_path / name
    rc = mod.main(["--quick", "--out", str(out), "--jobs", "1"])
    assert rc == 0
    text = (out / "REPORT.md").read_text()
    assert text.startswith("# Study")
    assert "## Provenance" in text and "casadi" in text and "machine:" in text
    assert "do not edit by hand" in text
    pngs = list(out.glob("*.png"))
    assert pngs, "a study report has figures"
    for p in pngs:
        assert f"({p.name})" in text
    csvs = list(out.glob("*.csv"))
    assert csvs
    for c in csvs:
        with open(c) as f:
            rows = list(csv.DictReader(f))
        assert rows, f"{c.name} is empty"


def test_quick_study_resumes_from_its_cache(tmp_path):
    mod = load_study("robustness")
    out = tmp_path / "rob"
    assert mod.main(["--quick", "--out", str(out), "--jobs", "1"]) == 0
    cache = out / ".cache"
    stamps = {p.name: p.stat().st_mtime_ns for p in cache.glob("*.json")}
    assert stamps
    assert mod.main(["--quick", "--out", str(out), "--jobs", "1"]) == 0
    assert {p.name: p.stat().st_mtime_ns for p in cache.glob("*.json")} == stamps  # reused
    assert mod.main(["--quick", "--out", str(out), "--jobs", "1", "--rerun"]) == 0
    assert all(p.stat().st_mtime_ns != stamps[p.name] for p in cache.glob("*.json"))


def test_unknown_study_name():
    with pytest.raises(StudyError, match="did you mean 'paper'"):
        load_study("papr")


def test_study_runs_as_a_script(tmp_path):
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    r = subprocess.run([sys.executable, str(root / "studies" / "convergence.py"), "--help"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "--rerun" in r.stdout
