"""Reports: a tiny fake study through sweep -> tables, CSV, figure and provenance."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from toolkit.core.provenance import git_commit, provenance
from toolkit.experiments.report import (
    ReportError,
    format_value,
    markdown_table,
    new_figure,
    save_figure,
    style_axes,
    write_csv,
    write_report,
)
from toolkit.experiments.sweep import Task, demo_task, run_sweep, task_seed, to_records


def test_provenance_fields():
    p = provenance(problem="paper_sinusoid", seed=3)
    assert re.match(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d", p["date"])
    assert p["versions"]["rcmkit"] and p["versions"]["casadi"]
    assert p["machine"]["cores"] >= 1 and "cpu" in p["machine"]
    assert p["problem"] == "paper_sinusoid" and p["seed"] == 3
    commit = git_commit()
    if commit is not None:
        assert re.match(r"^[0-9a-f]{40}(\+dirty)?$", commit)


def test_markdown_table_from_records_and_dataframe():
    rows = [{"method": "a", "err_mm": 0.123456, "n": 3, "ok": True, "note": None},
            {"method": "b|c", "err_mm": float("nan"), "n": 4, "ok": False, "note": "x"}]
    md = markdown_table(rows)
    lines = md.splitlines()
    assert lines[0].split("|")[1].strip() == "method"
    assert "0.1235" in md and "NaN" in md and "–" in md and "b\\|c" in md
    assert markdown_table(pd.DataFrame(rows)) == md
    assert "more rows" in markdown_table(rows, max_rows=1)
    assert format_value(float("inf")) == "inf"


def test_csv_round_trip(tmp_path: Path):
    rows = [{"x": 0.1 + 0.2, "v": [1, 2]}, {"x": 1e-300, "v": []}]
    write_csv(rows, tmp_path / "t.csv")
    df = pd.read_csv(tmp_path / "t.csv")
    assert df["x"].tolist() == [0.1 + 0.2, 1e-300]  # exact floats
    assert df["v"].tolist() == ["[1, 2]", "[]"]


def _fake_study(out: Path) -> Path:
    tasks = [Task(f"seed={i}", {"seed": task_seed(f"seed={i}"), "n": 200}) for i in range(4)]
    rows = run_sweep(tasks, demo_task, cache_dir=out / "cache", jobs=1, progress=False)
    recs = to_records(rows)
    fig, ax = new_figure()
    means = [r["mean"] for r in recs]
    ax.plot(range(len(means)), means, marker="o", label="sample mean")
    ax.axhline(0.0, color="k", lw=0.8, label="true mean")
    style_axes(ax, "task index [-]", "mean [-]", title="Fake study")
    save_figure(fig, out / "means.png")
    return write_report(
        out, "Fake study",
        sections=[("What", "Means of seeded normal samples."), ("Claims", "None.")],
        tables={"results": recs},
        figures={"Sample means per task": "means.png"},
        params={"tasks": len(tasks), "n": 200},
        prov=provenance(study="fake", seed=0),
        table_columns={"results": ["key", "status", "mean", "std"]},
    )


def test_write_report_of_a_tiny_fake_study(tmp_path: Path):
    path = _fake_study(tmp_path)
    text = path.read_text()
    assert path.name == "REPORT.md" and text.startswith("# Fake study\n")
    for needle in ("## What", "## Claims", "### results", "[results.csv](results.csv)",
                   "![Sample means per task](means.png)", "## Provenance", "rcmkit ",
                   "machine:", "generated:", "casadi", "### Parameters", "| tasks "):
        assert needle in text, needle
    assert "| key " in text and "seed=3" in text
    df = pd.read_csv(tmp_path / "results.csv")
    assert list(df.columns) == ["key", "status", "mean", "std"] and len(df) == 4
    cached = [demo_task({"seed": task_seed(f"seed={i}"), "n": 200})["mean"] for i in range(4)]
    np.testing.assert_array_equal(df["mean"].to_numpy(), cached)
    with Image.open(tmp_path / "means.png") as im:
        assert im.format == "PNG" and im.size[0] > 300
    again = _fake_study(tmp_path)  # regenerates from the cache, same numbers
    assert pd.read_csv(tmp_path / "results.csv").equals(df)
    assert again == path


def test_report_errors(tmp_path: Path):
    with pytest.raises(ReportError, match="does not exist"):
        write_report(tmp_path, "x", figures={"missing": "nope.png"})
    fig, ax = new_figure()
    with pytest.raises(ReportError, match="PNG"):
        save_figure(fig, tmp_path / "f.jpg")
    with pytest.raises(ReportError, match="safe file name"):
        write_report(tmp_path, "x", tables={"../evil": [{"a": 1}]})
    with pytest.raises(ReportError, match="table"):
        markdown_table([1, 2, 3])
