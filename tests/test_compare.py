"""rcmkit compare: one row per method, failures as rows, CSV and JSON output."""

from __future__ import annotations

import csv
import json

from problems import base_problem
from toolkit.apps.cli import main
from toolkit.apps.compare import compare, format_table


def test_compare_rows_and_failures():
    pr = base_problem().with_(duration=0.02)
    rows = compare(pr, ["vprnn", "nullspace", "no-such-method", "qp-notasolver"],
                   options={"vprnn": {"delta_hi": 2.0}})
    assert [r["method"] for r in rows] == ["vprnn", "nullspace", "no-such-method", "qp-notasolver"]
    assert rows[0]["run_status"] == "ok" and rows[0]["ticks"] == 20
    assert rows[1]["run_status"] == "ok" and rows[1]["kkt_residual_max"] is None
    assert rows[2]["run_status"] == "unknown" and "available" in rows[2]["error"]
    assert rows[3]["run_status"] == "not_installed"
    bad = compare(pr, ["vprnn"], options={"vprnn": {"nonsense": 1}})
    assert bad[0]["run_status"] == "failed" and "nonsense" in bad[0]["error"]
    text = format_table(rows)
    assert "vprnn" in text and "errors:" in text


def test_compare_command_writes_csv_and_json(tmp_path, capsys):
    out = tmp_path / "cmp.csv"
    # An unknown method name is bad input: exit 2 before anything runs, no CSV.
    rc = main(["compare", "paper_sinusoid", "--duration", "0.01", "--methods", "vprnn,znn,nope",
               "--csv", str(out)])
    assert rc == 2 and not out.exists()
    assert "nope" in capsys.readouterr().err
    rc = main(["compare", "paper_sinusoid", "--duration", "0.01", "--methods", "vprnn,znn",
               "--csv", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "znn" in text and str(out) in text
    with open(out) as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == ["vprnn", "znn"]
    assert float(rows[0]["tracking_error_max_m"]) >= 0
    assert json.loads(rows[0]["status_counts"]) == {"ok": 10}
    rc = main(["compare", "paper_sinusoid", "--duration", "0.01", "--methods", "nullspace",
               "--csv", str(out), "--json"])
    assert rc == 0
    data = json.loads(capsys.readouterr().out)
    assert data[0]["method"] == "nullspace" and data[0]["ticks"] == 10


def test_compare_bad_problem_is_input_error(capsys):
    assert main(["compare", "no_such_problem_file"]) == 2
    assert "error" in capsys.readouterr().err
