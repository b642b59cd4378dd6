"""A tiny run of every study: it writes REPORT.md with provenance, tables and figures."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from toolkit.experiments.study import STUDIES, StudyError, load_study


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
    if name == "pareto":  # one quick run serves both tests
        _check_pareto_dynamic_rows(mod, out)


def _check_pareto_dynamic_rows(mod, out: Path) -> None:
    """The pareto study's dynamic rows exist, obey the dynamic rule recomputed from their own
    series, and their plan is the kinematic run of the same method and gain."""
    from toolkit.analysis.floors import reference_error_floors
    from toolkit.core.runfile import load_series
    from toolkit.problem import load_problem

    with open(out / "pareto.csv") as f:
        rows = list(csv.DictReader(f))
    dyn = [r for r in rows if r["regime"] == "dynamic"]
    kin = {(r["method"], r["ratio_r"]): r for r in rows
           if r["regime"] == "kinematic" and r["problem"] == "paper_sinusoid"}
    assert dyn and {r["problem"] for r in dyn} == set(mod.DYNAMIC_PROBLEMS)
    assert {(r["method"], r["ratio_r"]) for r in dyn} == set(kin)  # the same sweep
    assert (out / "pareto_paper_sinusoid_dynamic.png").is_file()
    ref, _, _ = load_series(out / ".cache" / "series" / "paper_sinusoid__reference.npz")
    floors = reference_error_floors(load_problem("paper_sinusoid"), ref,
                              after=1.0 if ref["t"][-1] >= 1.0 else 0.0)
    assert float(dyn[0]["tracking_floor_m"]) == pytest.approx(floors.tracking, rel=1e-9)
    t_bound, r_bound = mod.PAPER_BOUNDS_M
    for r in dyn:
        assert r["status"] == "ok"
        key = f"paper_sinusoid__{r['method']}__r={float(r['ratio_r']):g}{mod.DYN}"
        s, meta, _ = load_series(out / ".cache" / "series" / f"{key}.npz")
        assert meta["regime"] == "dynamic" and "tau" in s
        assert meta["dynamics"]["disturbances"]["incision_stiffness"] == mod.INCISION_N_M
        sel = s["t"] >= 1.0 if s["t"][-1] >= 1.0 else np.ones(len(s["t"]), dtype=bool)
        plan = max(s["tracking_error_plan"][sel].max() / floors.tracking,
                   s["rcm_error_plan"][sel].max() / floors.rcm)
        trk, rcm = s["tracking_error"][sel].max(), s["rcm_error"][sel].max()
        paper = max(trk / t_bound, rcm / r_bound)
        assert float(r["violation_floors"]) == pytest.approx(plan, rel=1e-9)
        assert float(r["violation_paper_bounds"]) == pytest.approx(paper, rel=1e-9)
        assert (r["feasible"] == "True") == (plan <= 3.0 and paper <= 1.0)
        # feedback "reference": the plan is the kinematic loop of the same method and gain
        kr = kin[(r["method"], r["ratio_r"])]
        ks, _, _ = load_series(out / ".cache" / "series" / f"{key[: -len(mod.DYN)]}.npz")
        np.testing.assert_allclose(s["q_ref"], ks["q"], rtol=0, atol=1e-12)
        assert float(r["plan_gap_mean_pct"]) == pytest.approx(float(kr["gap_mean_pct"]), abs=1e-9)
        # the executed motion is not the plan: mm-level controller errors
        assert trk > 1e-4 and trk > 10 * float(kr["tracking_after_1s_m"])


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


def _row(result: dict):
    from toolkit.experiments.sweep import SweepRow

    return SweepRow(key="k", params={}, result=result)


def _res(trk: float, rcm: float, mu: float, settle: float = 1.0) -> dict:
    return {"tracking_error_rms_m": trk, "tracking_error_max_m": trk,
            "tracking_error_max_after_1s_m": trk, "rcm_error_rms_m": rcm, "rcm_error_max_m": rcm,
            "rcm_error_max_after_1s_m": rcm, "manipulability_mean": mu,
            "settle_time_tracking_s": settle, "settle_time_rcm_s": settle}


def test_paper_claims_verdicts_and_conditions_on_a_synthetic_table():
    """VPRNN tied on tracking, beaten on RCM, tied on mu -> not reproduced (no win); settle
    times within one tick -> tie; a bound failing for one method -> conditional."""
    mod = load_study("paper")
    floor = 5e-6
    base = {"vprnn": _res(6e-6, 1e-6, 0.340, 1.0000), "rnn-jin": _res(8e-6, 2e-2, 0.341, 2.0),
            "rnn-jin-rcm": _res(5e-4, 5e-4, 0.345, 3.0), "nullspace": _res(7e-5, 5e-7, 0.3401, 1.0005),
            "proxqp-warm": _res(6.01e-6, 1.2e-6, 0.3399, 1.0)}
    rows = {f"{p}__{m}": _row(r) for p in ("paper_sinusoid", "random_start") for m, r in base.items()}
    from toolkit.analysis.floors import ZohErrorFloors

    # per-task floors: tracking 5 um; RCM 0.4 um (RCM figures below differ by 0.2-0.5 um)
    fl = ZohErrorFloors(tracking=floor, rcm=4e-7)
    settle = {"thresholds": (1e-4, 1e-4), "start": (1e-2, 1e-2),
              "times": {m: r["settle_time_tracking_s"] for m, r in base.items()}}
    cl = {c["claim"]: c for c in mod.claims(rows, ["paper_sinusoid", "random_start"],
                                            {"paper_sinusoid": fl, "random_start": fl},
                                            settle=settle)}
    assert all(set(c) >= {"claim", "verdict", "condition", "resolution", "evidence"} for c in cl.values())
    best = cl["VPRNN is best on tracking, RCM and manipulability (all three tasks)"]
    # tracking: vprnn 6e-6 vs proxqp 6.01e-6 (within the floor) -> tie; RCM: nullspace 5e-7
    # beats 1e-6 -> loss; mu among feasible runs (rnn-jin-rcm excluded): within 1 % -> tie.
    assert best["verdict"] == "not reproduced" and best["condition"] == ""
    assert "0 wins, 2 ties, 1 loss of 3" in best["evidence"]
    assert "rnn-jin-rcm on paper_sinusoid" in best["evidence"]  # excluded from the mu pool
    fast = cl["VPRNN has the fastest convergence (random initial position)"]
    assert fast["verdict"] == "tie" and fast["condition"] == ""  # 0.5 ms apart < one tick
    trk = cl["All methods keep tracking errors within 5 mm"]
    assert trk["verdict"] == "reproduced" and trk["condition"] == ""
    rcm = cl["All methods keep RCM errors within 15 mm"]
    assert rcm["verdict"] == "conditional" and "fails on rnn-jin on paper_sinusoid" in rcm["condition"]
    # Every conditional verdict names its condition, and only those do.
    assert all(bool(c["condition"]) == (c["verdict"] == "conditional") for c in cl.values())
    from toolkit.analysis.verdicts import VERDICTS

    assert all(c["verdict"] in VERDICTS for c in cl.values())
    # A settle threshold that the start already meets cannot judge convergence: no evidence.
    settle_met = dict(settle, start=(5e-5, 5e-5))
    cl2 = {c["claim"]: c for c in mod.claims(rows, ["paper_sinusoid", "random_start"],
                                             {"paper_sinusoid": fl, "random_start": fl},
                                             settle=settle_met, regime="dynamic")}
    fast2 = cl2["VPRNN has the fastest convergence (random initial position)"]
    assert fast2["verdict"] == "no evidence" and "dynamic regime" in fast2["evidence"]
    never = dict(settle, times={m: float("inf") for m in base})
    cl3 = {c["claim"]: c for c in mod.claims(rows, ["paper_sinusoid", "random_start"],
                                             {"paper_sinusoid": fl, "random_start": fl},
                                             settle=never)}
    assert cl3["VPRNN has the fastest convergence (random initial position)"]["verdict"] == "no evidence"


def test_settle_evidence_uses_the_regimes_own_floor(tmp_path):
    from toolkit.core.runfile import save_series
    from toolkit.experiments.sweep import SweepRow

    mod = load_study("paper")
    t = np.arange(0, 2.0, 1e-3)
    rows = {}
    for m, tau in (("vprnn", 0.1), ("nullspace", 0.3)):
        err = 1e-2 * np.exp(-t / tau) + 2e-3  # settles onto a 2 mm level, not below 0.1 mm
        path = tmp_path / f"{m}.npz"
        save_series(path, {"t": t, "tracking_error": err, "rcm_error": err}, {})
        rows[f"random_start__{m}"] = SweepRow(key=m, params={"method": m, "series_path": str(path)},
                                              result={"ok": True})
    ev = mod.settle_evidence(rows)
    assert ev["thresholds"][0] == pytest.approx(3 * 2e-3, rel=1e-3)  # vprnn holds the lower level
    assert ev["times"]["vprnn"] < ev["times"]["nullspace"] < 2.0

def test_convergence_measured_onset_uses_the_errors_only():
    mod = load_study("convergence")
    t = np.arange(0, 1.0, 1e-3)
    trk = np.full_like(t, 5e-6)
    trk[t >= 0.84] = 1e-3
    assert mod.measured_onset(t, trk, np.zeros_like(t), 5e-6) == pytest.approx(0.84)
    assert mod.measured_onset(t, np.full_like(t, 4e-5), np.zeros_like(t), 5e-6) is None
    trk[:5] = 1e-3  # an initial transient above the bound is not the onset
    assert mod.measured_onset(t, trk, np.zeros_like(t), 5e-6) == pytest.approx(0.84)
