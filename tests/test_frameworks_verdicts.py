"""The frameworks study's verdicts on runs whose method failed (synthetic records).

A failed run (its method failed the run, figures present) cannot be best, and one level
whose runs all failed loses the context; only a run that raised or ended early is missing.
"""

from __future__ import annotations

import math

import pytest

from toolkit.analysis.verdicts import Outcome
from toolkit.experiments.study import load_study


@pytest.fixture(scope="module")
def fw():
    return load_study("frameworks")


def rec(method: str, status: str, rcm: float | None, problem: str = "p", regime: str = "dynamic",
        **extra) -> dict:
    return {"problem": problem, "regime": regime, "method": method, "status": status,
            "rcm_after_1s_m": rcm, "tracking_after_1s_m": rcm, "saturated_ticks": 0,
            "tick_us_median": 100.0, **extra}


def test_a_failed_rival_cannot_be_best(fw):
    rows = [rec("tsid-qp", "ok", 2e-3), rec("vprnn", "failed", 1e-6), rec("proxqp-warm", "ok", 9e-3)]
    c = fw.level_comparison(rows, "rcm", fw.LEVEL, "torque level", "p/rcm")
    assert c.outcome is Outcome.WIN and c.runner_up == "proxqp-warm"  # vprnn's 1e-6 does not count


def test_one_level_all_failed(fw):
    win = fw.level_comparison([rec("hqp", "ok", 5e-3), rec("vprnn", "failed", 1e-3)], "rcm",
                              fw.LEVEL, "torque level", "p/rcm")
    assert win.outcome is Outcome.WIN and "every other run failed: vprnn" in win.context
    assert "vprnn" in win.describe()
    loss = fw.level_comparison([rec("hqp", "failed", 1e-6), rec("vprnn", "ok", 1e-2)], "rcm",
                               fw.LEVEL, "torque level", "p/rcm")
    assert loss.outcome is Outcome.LOSS and loss.best == "vprnn" and math.isnan(loss.subject_value)
    assert fw.level_comparison([rec("hqp", "failed", 1e-6), rec("vprnn", "failed", 1e-2)], "rcm",
                               fw.LEVEL, "torque level", "p/rcm") is None
    assert fw.level_comparison([rec("hqp", "ok", 1e-6)], "rcm", fw.LEVEL, "torque level",
                               "p/rcm") is None  # no rival ran: nothing to compare


def test_failed_runs_are_not_missing_but_raised_ones_are(fw):
    recs = [rec("tsid-qp", "ok", 1e-4), rec("hqp", "ok", 2e-4), rec("vprnn", "failed", 1e-2),
            rec("proxqp-warm", "ok", 1e-2), rec("nullspace", "error", None),
            rec("pink", "ok", 1e-2, ended_early=True)]
    v = fw.verdicts(recs)["torque level beats the velocity level on RCM error (dynamic)"]
    assert v.verdict == "not reproduced"  # a run is missing, so the win is not enough
    assert "p/dynamic/nullspace" in v.evidence and "p/dynamic/pink" in v.evidence
    assert "p/dynamic/vprnn" not in v.evidence.split("; 1 win")[0]  # failed, not missing
    v = fw.verdicts(recs[:4])["torque level beats the velocity level on RCM error (dynamic)"]
    assert v.verdict == "reproduced", v
    tick = fw.verdicts(recs[:4] + [rec("tsid-qp", "failed", 1e-2, problem="q",
                                       tick_us_median=1500.0)])
    t = tick["tsid-qp's median tick fits the 1 ms tick (this machine)"]
    assert t.verdict == "conditional" and "q" in t.condition  # a failed run's times count
