"""``rcmkit bench``: the JSON contract (keys and types), on a tiny tick count; no timings asserted."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from toolkit.apps.bench import SAME_SOLVER, TARGETS, check_targets, fastest, ratios

ROOT = Path(__file__).resolve().parents[1]
METHODS = ["daqp-direct", "qp-daqp", "vprnn"]
METHOD_KEYS = {"median_us", "p99_us", "p999_us", "max_us", "setup_s", "deadline_misses",
               "ticks", "box", "status_counts"}


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "toolkit", "bench", "--json", "--ticks", "30", "--methods",
           ",".join(METHODS), "--no-batched", "--no-reference", "--no-dynamic", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads(r.stdout)
    assert json.loads(out.read_text()) == rep
    return rep


def test_bench_json_schema(report):
    assert {"machine", "problem", "ticks", "floor", "methods", "ratios", "targets",
            "fastest_qp"} <= set(report)
    assert report["ticks"] == 30
    # provenance: the commit measured (the test runs in this checkout)
    assert {"cpu", "cores", "versions", "date", "git_commit"} <= set(report["machine"])
    assert report["machine"]["git_commit"]
    assert {"fused_kinematics_fast_us", "empty_call_fast_us"} <= set(report["floor"])
    assert set(report["methods"]) == set(METHODS)
    for name, v in report["methods"].items():
        assert METHOD_KEYS <= set(v), name
        assert v["ticks"] == 30
        assert v["max_us"] >= v["p999_us"] >= v["p99_us"] >= v["median_us"] > 0
        assert v["setup_s"] >= 0
    for name in ("daqp-direct", "qp-daqp"):  # QP methods carry their floors
        v = report["methods"][name]
        assert v["box"] is True
        assert {"qp_data_us", "solve_us"} == set(v["floor"])
        assert v["overhead_us"] == pytest.approx(
            v["median_us"] - v["floor"]["qp_data_us"] - v["floor"]["solve_us"])
        assert 0 < v["solve_in_tick_us"] < v["median_us"]  # a part of the tick it was timed in
    v = report["methods"]["vprnn"]
    assert v["box"] is False and set(v["floor"]) == {"compiled_tick_us"}
    assert report["fastest_qp"] in ("daqp-direct", "qp-daqp")
    assert "qp-daqp/daqp-direct" in report["ratios"]
    assert [t["target"] for t in report["targets"]] == [t[0] for t in TARGETS]
    assert "batched" not in report and "reference" not in report and "dynamic" not in report
    for t in report["targets"]:
        assert {"target", "measured", "met", "note"} <= set(t)
        if t["measured"] is None:
            assert t["met"] is False and t["note"] == "not measured"


def test_targets_are_judged_from_the_numbers():
    """check_targets compares measured values with the bounds (synthetic report)."""
    meth = {"daqp-direct": {"median_us": 10.0, "p99_us": 80.0, "box": True,
                            "floor": {"qp_data_us": 1.0, "solve_us": 5.0}, "overhead_us": 4.0},
            "qp-daqp": {"median_us": 25.0, "p99_us": 90.0, "box": True},
            "cvxpy-daqp": {"median_us": 1000.0, "p99_us": 1200.0, "box": True},
            "vprnn": {"median_us": 12.0, "p99_us": 30.0, "box": False}}
    assert fastest(meth, box=True) == "daqp-direct"
    r = ratios(meth)
    assert r["qp-daqp/daqp-direct"] == pytest.approx(2.5)
    rows = {t["target"]: t for t in check_targets({"methods": meth})}
    med = rows["fastest box-enforcing QP method, median <= 20 us"]
    assert med["met"] and med["method"] == "daqp-direct"
    p99 = rows["fastest box-enforcing QP method, p99 <= 60 us"]
    assert not p99["met"] and "missed by 20.0 us" in p99["note"] and "bounded by" in p99["note"]
    assert not rows["vprnn full tick median <= 10 us"]["met"]
    assert rows["fastest cvxpy (DPP) method / fastest QP >= 40"]["met"]
    assert not rows["qp-daqp / daqp-direct >= 3"]["met"]
    assert set(SAME_SOLVER) <= {k.split(" / ")[0] for k in rows if " / " in k}
