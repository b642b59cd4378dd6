"""Verdict rules on small synthetic tables: each outcome, ties, missing runs, conditions."""

from __future__ import annotations

import math

import pytest

from toolkit.analysis.verdicts import (
    VERDICTS,
    Outcome,
    compare,
    verdict_best,
    verdict_bound,
    verdict_unmeasurable,
)


def test_compare_win_tie_loss_lower_better():
    c = compare({"a": 1.0, "b": 2.0}, "a", higher_better=False, rel_tol=0.01)
    assert c.outcome is Outcome.WIN and c.best == "a" and c.runner_up == "b"
    c = compare({"a": 1.005, "b": 1.0}, "a", higher_better=False, rel_tol=0.01)
    assert c.outcome is Outcome.TIE and c.best == "b"
    c = compare({"a": 1.0, "b": 1.005}, "a", higher_better=False, rel_tol=0.01)
    assert c.outcome is Outcome.TIE and c.best == "a"  # best, but not beyond the resolution
    c = compare({"a": 1.2, "b": 1.0}, "a", higher_better=False, rel_tol=0.01)
    assert c.outcome is Outcome.LOSS


def test_compare_higher_better_and_absolute_resolution():
    assert compare({"a": 0.34, "b": 0.33}, "a", higher_better=True).outcome is Outcome.WIN
    assert compare({"a": 0.33, "b": 0.34}, "a", higher_better=True).outcome is Outcome.LOSS
    # errors below an absolute floor are indistinguishable
    c = compare({"a": 6e-6, "b": 5e-6}, "a", higher_better=False, abs_tol=2e-6, rel_tol=0.01)
    assert c.outcome is Outcome.TIE and c.resolution == 2e-6


def test_compare_exact_tie_and_missing_values():
    c = compare({"a": 1.0, "b": 1.0}, "a", higher_better=False)
    assert c.best == "a" and c.outcome is Outcome.TIE
    assert compare({"a": None, "b": 1.0}, "a", higher_better=False) is None
    assert compare({"a": math.nan, "b": 1.0}, "a", higher_better=False) is None
    c = compare({"a": 1.0, "b": math.inf, "c": None}, "a", higher_better=False)
    assert c.outcome is Outcome.WIN and c.runner_up is None  # nobody finite to beat


def _comps(*outcomes):
    table = {"win": {"a": 1.0, "b": 2.0}, "tie": {"a": 1.0, "b": 1.0}, "loss": {"a": 2.0, "b": 1.0}}
    return [compare(table[o], "a", higher_better=False, rel_tol=0.01, context=f"p{i}/{o}")
            for i, o in enumerate(outcomes)]


@pytest.mark.parametrize(("outcomes", "verdict"), [
    (("win", "win"), "reproduced"),
    (("tie", "tie"), "tie"),
    (("loss", "loss"), "refuted"),
    (("win", "tie"), "conditional"),
    (("win", "loss"), "conditional"),
    (("tie", "loss", "win"), "conditional"),
    (("tie", "loss"), "not reproduced"),
    (("tie", "tie", "tie", "tie", "tie", "loss"), "not reproduced"),
])
def test_verdict_best_rules(outcomes, verdict):
    v = verdict_best(_comps(*outcomes))
    assert v.verdict == verdict and v.verdict in VERDICTS
    assert (v.condition != "") == (verdict == "conditional")


def test_conditional_names_its_condition():
    v = verdict_best(_comps("win", "tie", "loss"))
    assert "strictly best on p0/win" in v.condition
    assert "tied on p1/tie" in v.condition and "beaten on p2/loss" in v.condition
    assert "1 win, 1 tie, 1 loss of 3" in v.evidence


def test_missing_runs_never_reproduce():
    v = verdict_best(_comps("win", "win"), missing=["circle/vprnn"])
    assert v.verdict == "not reproduced" and v.condition == "" and "circle/vprnn" in v.evidence
    v = verdict_best(_comps("tie"), missing=["x"])
    assert v.verdict == "not reproduced" and v.evidence.startswith("tie on the runs present")
    assert verdict_best(_comps("loss"), missing=["x"]).verdict == "refuted"
    v = verdict_best([], missing=["x"])
    assert v.verdict == "no evidence" and v.condition == "" and "x" in v.evidence


def test_verdict_bound_rules():
    assert verdict_bound([("a", True), ("b", True)]).verdict == "reproduced"
    assert verdict_bound([("a", False)]).verdict == "refuted"
    v = verdict_bound([("a", True), ("b", False)], detail={"b": "36 mm"})
    assert v.verdict == "conditional"
    assert v.condition == "holds on a; fails on b" and "b 36 mm" in v.evidence
    v = verdict_bound([("a", True)], missing=["m"])
    assert v.verdict == "not reproduced" and "runs missing: m" in v.evidence
    assert verdict_bound([]).verdict == "no evidence"


def test_unmeasurable_is_no_evidence_with_its_reason():
    v = verdict_unmeasurable("settle threshold 0.1 mm below the regime's 2 mm error floor")
    assert v.verdict == "no evidence" and v.condition == "" and "error floor" in v.evidence


def test_the_vocabulary_is_closed():
    assert set(VERDICTS) == {"reproduced", "not reproduced", "refuted", "tie", "no evidence",
                             "conditional"}


def test_fraction_verdicts():
    from toolkit.analysis.verdicts import verdict_fraction

    assert verdict_fraction([True] * 5).verdict == "reproduced"
    assert verdict_fraction([False] * 5).verdict == "refuted"
    assert verdict_fraction([]).verdict == "no evidence"
    # the mass scale separates exactly: conditional, naming it and its threshold
    mass = [0.92, 0.95, 0.99, 1.02, 1.08]
    v = verdict_fraction([False, False, True, True, True], {"delay": [0, 1, 0, 1, 2], "mass_scale": mass})
    assert v.verdict == "conditional" and v.condition == "holds iff mass_scale >= 0.97"
    assert "3 of 5" in v.evidence
    # nothing separates: not reproduced, with the fraction
    v = verdict_fraction([True, False, True, False], {"k": [1, 2, 3, 4]})
    assert v.verdict == "not reproduced" and v.condition == "" and "2 of 4" in v.evidence


def test_uncertainty_samples_are_seeded_and_in_range():
    from toolkit.experiments.uncertainty import PAPER_RANGES, band, uncertainty_variants

    a = uncertainty_variants(20, 0.05, seed=3, duration=0.1)
    b = uncertainty_variants(20, 0.05, seed=3, duration=0.1)
    assert [s.values for s in a] == [s.values for s in b]
    assert [s.variant.changes for s in a] == [s.variant.changes for s in b]
    assert a[0].values != uncertainty_variants(1, 0.05, seed=4)[0].values
    for s in a:
        assert 0.95 <= s.values["mass_scale"] <= 1.05
        for k, (lo, hi) in PAPER_RANGES.items():
            assert lo <= s.values[k] <= hi, k
        d = s.variant.changes["dynamics"]["disturbances"]
        assert d["delay_ticks"] in (0, 1, 2) and d["incision_stiffness"] == s.values["incision_stiffness"]
    assert len({s.variant.key for s in a}) == 20
    bd = band([1.0, 2.0, 3.0, None, float("nan")])
    assert bd["n"] == 3 and bd["median"] == 2.0 and bd["p5"] < bd["median"] < bd["p95"]
