"""Study `scenarios`: the comparison posed where the methods can differ.

On the feasible set every online method rcmkit hosts is one law (q_dot = A+ b + r N grad
log mu); on paths where no limit couples the ticks the greedy tick is optimal by
construction and the methods tie. This study runs them where that no longer holds:

* four shipped problems, 5 s each (each file's header says how it was designed and
  measured): ``limit_position`` (joint 5's lower limit raised to -0.25 rad: the redundancy
  must hold it on its limit for a third of the run), ``limit_velocity`` (velocity limits
  x 0.22: saturated on about 7 % of the ticks, feasible on the rest), ``singular_passage``
  (2 cm outward to the stretched arm, sigma_min(J_T) 0.079 -> 0.014 m and back) and
  ``little_redundancy`` (joint 3 locked, tool at 30 deg: one free direction), beside the
  control ``paper_sinusoid`` (first 5 s) where nothing binds;
* seeded random families (``--quick``: 2 samples), FAMILY_SAMPLES paths x starts each
  (FAMILY_METHODS in the kinematic regime, FAMILY_DYN_METHODS in the dynamic one),
  FAMILY_DURATION long: sinusoid amplitudes (5-30 mm per axis, random sign), periods
  (4-10 s) and phases (0-2 pi) drawn from the seed, and a random start through
  ``[perturbation]`` (q0 + N(0, 0.01 rad), trocar + N(0, 2 mm)); every sample passes the
  problem's reach check (:func:`toolkit.problem.checks.check_reachable`; a rejected draw is
  redrawn and counted). ``random_paths`` varies paper_sinusoid, ``random_paths_limited``
  the same draws with limit_position's joint-5 limit. They run through
  :func:`toolkit.experiments.montecarlo.run_montecarlo` (joblib locally, Dask with
  ``--scheduler``).

**Methods.** vprnn (exact, box-unaware), vprnn-bounded, proxqp-warm (the tick QP (22)),
nullspace (k0 matched to the QP's T3 gain, k0 = (h0/h1) / mu_T3(q0)), rnn-jin-rcm (the
baselines study's RCM weights) and mpc-rti (N = 10, re-planned every 10 ticks), in the
kinematic regime and the dynamic one (rigid-body LWR4+ under the compliance controller,
incision spring 1000 N/m, feedback ``reference``, as the paper study).

**Figures per (method, scenario, regime).** For a shipped scenario: median, IQR and worst
over the ticks after 1 s of the tracking error, the RCM error, mu and mu_rcm (worst: the
largest error, the smallest mu), the largest joint position and velocity limit
violations, and success (0 or 1). For a family: the same over the samples, of each
sample's largest error after 1 s, its mean mu and mu_rcm, its violations; success rate.

**Success.** No tick failed, nan or timed out, no limit left by more than LIMIT_TOL, and
the tracking and RCM errors after 1 s each within a multiple of the scenario's error
floor. Kinematic regime: FLOOR_MULTIPLE x the zero-order-hold error floor along the scenario's trajectory
optimum (:func:`toolkit.analysis.floors.reference_error_floors`, over the horizon
window); a family sample starts off its path (the random start), so its errors after 1 s
still hold the start's decay at the rate k of the feedback (20): it succeeds when both
errors settle within FLOOR_MULTIPLE x its path's discretisation floor
(:func:`toolkit.analysis.floors.discretisation_error_floor`; no optimum per sample) and stay
there to the end of the run (the run summary's settle times at that threshold).
Dynamic regime (rcmkit has no closed-form floor for the compliance loop):
DYN_FLOOR_MULTIPLE x the smallest error any of the study's methods reaches on that
scenario (a family sample: on that sample) in that regime.

**Horizon comparison** (kinematic, scenarios only, over the first HORIZON_DURATION s):
the tick QP (proxqp-warm) against the NMPC (``mpc`` converged, ``mpc-rti`` one SQP
iteration) with N in HORIZONS stages of 0.01 s, re-planned every 10 ticks, and the
offline trajectory optimum (toolkit.reference, 10 ms grid): mean optimality gap
(mu* - mu) / mu* (:func:`toolkit.analysis.gaps.optimality_gap`), mean mu, the errors and
the limit violations over the same window.

**T3 objective.** proxqp-warm and nullspace run twice, ``[params.qp] t3 = "mu"`` and
``"mu_rcm"`` (the manipulability of J_T restricted to null(J_rcm)). The NMPC and the
offline optimum follow t3 too (their stage objective,
:func:`toolkit.reference.transcription.objective_for_t3`); the horizon comparison runs them
with t3 = "mu".

Run: ``rcmkit study scenarios`` (``--rerun`` recomputes, ``--quick`` for a smoke run,
``--regime kinematic|dynamic`` for one regime's runs only).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.analysis.floors import discretisation_error_floor, reference_error_floors
from toolkit.analysis.gaps import optimality_gap
from toolkit.analysis.verdicts import compare, verdict_best, verdict_bound
from toolkit.core.runfile import load_series
from toolkit.experiments.montecarlo import Variant, run_montecarlo
from toolkit.experiments.report import COLORS, grouped_bars, new_figure, save_figure, style_axes
from toolkit.experiments.study import (
    RNN_RCM_WEIGHTS,
    drop_stale_rows,
    finish_study,
    study_dirs,
    study_parser,
    sweep_task,
)
from toolkit.experiments.sweep import run_sweep

SCENARIOS = ["limit_position", "limit_velocity", "singular_passage", "little_redundancy"]
CONTROL = "paper_sinusoid"
METHODS = ["vprnn", "vprnn-bounded", "proxqp-warm", "nullspace", "rnn-jin-rcm", "mpc-rti"]
T3_METHODS = ["proxqp-warm", "nullspace"]
MPC_OPTIONS = {"N": 10, "replan": 10}  # mpc-rti in the method tables
DURATION = 5.0  # [s] every scenario run (the control: paper_sinusoid's first 5 s)
HORIZON_DURATION = 3.0  # [s] the horizon comparison's window (from t = 0)
HORIZONS = [1, 5, 10, 50]
MODES = ["mpc", "mpc-rti"]
GREEDY = "proxqp-warm"
#: horizon rows left out, with the reason (none: every horizon runs in every scenario)
HORIZON_SKIP: dict[tuple[str, str, int], str] = {}
REPLAN = 10
GRID_DT = 0.01  # [s] the offline optimum's grid = the NMPC's stage
INCISION_N_M = 1000.0  # [N/m]
REGIMES: dict[str, dict] = {
    "kinematic": {},
    "dynamic": {"regime": "dynamic", "dynamics": {
        "feedback": "reference", "disturbances": {"incision_stiffness": INCISION_N_M}}},
}
FAMILIES = {"random_paths": CONTROL, "random_paths_limited": "limit_position"}
FAMILY_SAMPLES = 50
FAMILY_DURATION = 3.0  # [s]
FAMILY_SEED = 2024
#: methods of the families: the per-tick laws (box-unaware, box-aware neural, tick QP,
#: task priority); rnn-jin-rcm and mpc-rti cost about 10x more per run (measured: 45-90 s
#: per 5 s run against 1-10 s on this machine under load) and run on the shipped scenarios
#: only, to keep the study's wall time at minutes
FAMILY_METHODS = ["vprnn", "vprnn-bounded", "proxqp-warm", "nullspace"]
FAMILY_DYN_METHODS = ["vprnn", "proxqp-warm"]
FLOOR_MULTIPLE = 10.0
DYN_FLOOR_MULTIPLE = 2.0
LIMIT_TOL = 1e-6  # [rad], [rad/s]
BAD_STATUSES = {"failed", "nan", "error", "timeout"}
MU_REL_RES = 1e-3  # resolution of mu comparisons (relative)


# ---------------------------------------------------------------------------- set-up
def _mu_t3(problem_name: str, t3: str) -> float:
    """mu or mu_rcm at the problem's q0."""
    from toolkit.model.kinematics import Kinematics
    from toolkit.problem import load_problem

    pr = load_problem(problem_name)
    kin = Kinematics(pr.robot)
    expr = kin.mu if t3 == "mu" else kin.mu_rcm
    return float(kin.function(f"mu_t3_{t3}", {"v": expr})(q=pr.q0, r_rcm=pr.r_rcm)["v"])


def method_params(problem: str, method: str, t3: str = "mu") -> dict[str, Any]:
    """The run_task params that make ``method`` this study's variant of it on ``problem``."""
    from toolkit.problem import load_problem

    p: dict[str, Any] = {"overrides": {}, "options": {"check_feasibility": False}}
    if t3 != "mu":
        p["overrides"]["params.qp.t3"] = t3
    if method == "rnn-jin-rcm":
        p["overrides"].update(RNN_RCM_WEIGHTS)
    if method == "nullspace":  # the QP's T3 gain h0/h1 on log mu_T3, matched at q0
        w = load_problem(problem).qp_params
        p["options"]["k0"] = float(w.h0) / float(w.h1) / _mu_t3(problem, t3)
    if method == "mpc-rti":
        p["options"].update(MPC_OPTIONS)
    if not p["overrides"]:
        del p["overrides"]
    return p


def run_key(problem: str, method: str, t3: str, regime: str) -> str:
    return f"{problem}__{method}{'' if t3 == 'mu' else '__t3_' + t3}__{regime}"


def tasks(quick: bool, cache: Path, regime: str | None = None) -> list[tuple[str, dict]]:
    """Scenario runs (methods x t3 x regimes), horizon runs and the offline optima."""
    dur = 0.3 if quick else DURATION
    hdur = 0.3 if quick else HORIZON_DURATION
    scen = SCENARIOS if not quick else SCENARIOS[:2]
    methods = METHODS if not quick else ["vprnn", "proxqp-warm"]
    regimes = [r for r in REGIMES if regime in (None, r)]
    out: list[tuple[str, dict]] = []

    def series(key: str) -> str:
        return str(cache / "series" / f"{key}.npz")

    for prob in [*scen, CONTROL]:
        for reg in regimes:
            for m in methods:
                for t3 in (["mu", "mu_rcm"] if m in T3_METHODS else ["mu"]):
                    key = run_key(prob, m, t3, reg)
                    out.append((key, {"task": "run", "problem": prob, "method": m, "duration": dur,
                                      **method_params(prob, m, t3), **REGIMES[reg],
                                      "series_path": series(key)}))
    if regime == "dynamic":
        return out
    for prob in [*(scen[:1] if quick else scen), CONTROL]:
        key = f"{prob}__reference"
        out.append((key, {"task": "reference", "problem": prob, "duration": hdur,
                          "grid_dt": GRID_DT, "series_path": series(key)}))
    for prob in scen[:1] if quick else scen:
        for mode in MODES if not quick else ["mpc-rti"]:
            for N in HORIZONS if not quick else [1]:
                if (prob, mode, N) in HORIZON_SKIP:
                    continue
                key = f"{prob}__{mode}__N{N}__horizon"
                out.append((key, {"task": "run", "problem": prob, "method": mode, "duration": hdur,
                                  "options": {"check_feasibility": False, "N": N,
                                              "replan": REPLAN},
                                  "series_path": series(key)}))
    return out


def _merge(base: dict, changes: dict) -> dict:
    out = dict(base)
    for k, v in changes.items():
        out[k] = _merge(out.get(k, {}), v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def family_samples(family: str, n: int, duration: float, seed: int = FAMILY_SEED
                   ) -> tuple[list[dict], int]:
    """``n`` reachable random (path, start) samples of a family, and the rejected draws.

    The draws depend on ``seed`` only (the same for every family: ``random_paths_limited``
    runs the same paths and starts as ``random_paths``). Each sample is the ``toml_changes``
    of run_task plus its path's discretisation floor.
    """
    from toolkit.core.exceptions import ProblemError
    from toolkit.problem import load_problem, problem_from_dict

    base = load_problem(FAMILIES[family])
    rng = np.random.default_rng(seed)
    out, rejected = [], 0
    while len(out) < n:
        amp = rng.uniform(0.005, 0.03, 3) * rng.choice([-1.0, 1.0], 3)
        changes = {"problem": {"duration": float(duration)},
                   "trajectory": {"amplitude": amp.round(5).tolist(),
                                  "period": rng.uniform(4.0, 10.0, 3).round(3).tolist(),
                                  "phase": rng.uniform(0.0, 2 * np.pi, 3).round(4).tolist()},
                   "perturbation": {"seed": int(rng.integers(0, 2**31 - 1)), "q0_noise": 0.01,
                                    "trocar_noise": 0.002}}
        try:
            pr = problem_from_dict(_merge(base.source, changes), path=base.path)
        except ProblemError:  # unreachable or out of the limits: redraw
            rejected += 1
            continue
        out.append({"toml_changes": changes, "floor": discretisation_error_floor(pr)})
    return out, rejected


def run_families(quick: bool, cache: Path, jobs: int, scheduler: str | None, rerun: bool,
                 regime: str | None) -> tuple[list[dict], dict[str, int], float]:
    """Every family sample x method x regime through run_montecarlo; one record per run."""
    n = 2 if quick else FAMILY_SAMPLES
    dur = 0.3 if quick else FAMILY_DURATION
    families = list(FAMILIES)[:1] if quick else list(FAMILIES)
    methods = ["vprnn", "proxqp-warm"] if quick else FAMILY_METHODS
    recs: list[dict] = []
    rejected: dict[str, int] = {}
    wall = 0.0
    for fam in families:
        samples, rejected[fam] = family_samples(fam, n, dur)
        for reg in [r for r in REGIMES if regime in (None, r)]:
            for m in methods if reg == "kinematic" or quick else FAMILY_DYN_METHODS:
                mp = method_params(FAMILIES[fam], m)
                vs = [Variant(f"{fam}-{i:03d}-{reg}", FAMILIES[fam],
                              {"duration": dur, "toml_changes": s["toml_changes"],
                               "settle_threshold": FLOOR_MULTIPLE * s["floor"],
                               **{k: v for k, v in mp.items() if k != "options"},
                               "options": {k: v for k, v in mp["options"].items()
                                           if k != "check_feasibility"},
                               **REGIMES[reg]}) for i, s in enumerate(samples)]
                res = run_montecarlo(vs, [m], jobs=jobs, scheduler=scheduler,
                                     cache_dir=str(cache / "families"), rerun=rerun)
                wall += res.wall_s
                for i, row in enumerate(res.rows):
                    rec = dict(row.result or {})
                    if "success_rate" in rec:  # the run's share of counting ticks
                        rec["tick_success_rate"] = rec.pop("success_rate")
                    recs.append({"family": fam, "sample": i, "method": m, "regime": reg,
                                 "floor_m": samples[i]["floor"], "status": row.status,
                                 "error": row.error, **rec})
    return recs, rejected, wall


# ---------------------------------------------------------------------------- figures of merit
def _q(a: np.ndarray, p: float) -> float:
    return float(np.percentile(a, p)) if a.size else float("nan")


def _stats(name: str, a: np.ndarray, higher_better: bool) -> dict[str, float]:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    worst = (float(np.min(a)) if higher_better else float(np.max(a))) if a.size else float("nan")
    return {f"{name}_median": _q(a, 50), f"{name}_iqr": _q(a, 75) - _q(a, 25), f"{name}_worst": worst}


def _bad_ticks(counts: dict) -> int:
    return int(sum(v for k, v in (counts or {}).items() if k in BAD_STATUSES))


def _limits_ok(res: dict) -> bool:
    return (float(res.get("joint_limit_violation_max_rad") or 0.0) <= LIMIT_TOL
            and float(res.get("velocity_limit_violation_max_rad_s") or 0.0) <= LIMIT_TOL)


def scenario_records(rows: list, series: dict, quick: bool) -> tuple[list[dict], dict]:
    """One record per scenario run (tick statistics after 1 s) and the floors per scenario."""
    from toolkit.problem import load_problem

    after = 0.1 if quick else 1.0
    floors: dict[str, tuple[float, float]] = {}
    for r in rows:
        if r.params.get("task") == "reference" and r.key in series:
            pr = load_problem(r.params["problem"])
            f = reference_error_floors(pr, series[r.key], after=min(after, r.params["duration"] / 2))
            floors[r.params["problem"]] = (f.tracking, f.rcm)
    recs = []
    for r in rows:
        p = r.params
        if p.get("task") != "run" or r.key.endswith("__horizon"):
            continue
        reg = "dynamic" if p.get("regime") == "dynamic" else "kinematic"
        t3 = (p.get("overrides") or {}).get("params.qp.t3", "mu")
        rec: dict[str, Any] = {"scenario": p["problem"], "method": p["method"], "t3": t3,
                               "regime": reg, "status": r.status}
        if r.ok and r.key in series:
            s, res = series[r.key], r.result
            t = np.asarray(s["t"], float)

            def after_1s(name: str, s=s, t=t) -> np.ndarray:
                a = np.asarray(s[name], dtype=float)
                n = min(len(a), len(t))
                return a[:n][t[:n] >= after]

            rec.update(_stats("tracking_m", after_1s("tracking_error"), False))
            rec.update(_stats("rcm_m", after_1s("rcm_error"), False))
            rec.update(_stats("mu", after_1s("manipulability"), True))
            rec.update(_stats("mu_rcm", after_1s("manipulability_rcm"), True))
            rec.update({"joint_violation_rad": res["joint_limit_violation_max_rad"],
                        "velocity_violation_rad_s": res["velocity_limit_violation_max_rad_s"],
                        "bad_ticks": _bad_ticks(res.get("status_counts")),
                        "limits_ok": _limits_ok(res),
                        "statuses": ", ".join(f"{a}:{b}" for a, b in
                                              sorted((res.get("status_counts") or {}).items()))})
        else:
            rec["error"] = r.error
        recs.append(rec)
    return recs, floors


def _success(recs: list[dict], floor_of, err_keys: tuple[str, str], group: tuple[str, ...]) -> None:
    """Set ``success`` and ``bound_*`` on each record (module docstring's rule)."""
    for rec in recs:
        if "error" in rec and rec.get(err_keys[0]) is None:
            rec["success"] = False
            continue
        if rec["regime"] == "kinematic":
            ft, fr = floor_of(rec)
            bt, br = FLOOR_MULTIPLE * ft, FLOOR_MULTIPLE * fr
        else:  # the best error of any method in the same group (scenario or sample), t3 = mu
            same = [x for x in recs if x["regime"] == "dynamic" and x.get("t3", "mu") == "mu"
                    and all(x[g] == rec[g] for g in group) and x.get(err_keys[0]) is not None]
            bt = DYN_FLOOR_MULTIPLE * min(x[err_keys[0]] for x in same)
            br = DYN_FLOOR_MULTIPLE * min(x[err_keys[1]] for x in same)
        rec["bound_tracking_m"], rec["bound_rcm_m"] = bt, br
        rec["success"] = bool(rec.get("bad_ticks", 1) == 0 and rec.get("limits_ok", False)
                              and rec[err_keys[0]] <= bt and rec[err_keys[1]] <= br)


def family_summary(recs: list[dict]) -> list[dict]:
    out = []
    for fam in dict.fromkeys(r["family"] for r in recs):
        for reg in dict.fromkeys(r["regime"] for r in recs):
            for m in dict.fromkeys(r["method"] for r in recs):
                sel = [r for r in recs if (r["family"], r["regime"], r["method"]) == (fam, reg, m)]
                ok = [r for r in sel if r["status"] == "ok"]
                if not sel:
                    continue
                row: dict[str, Any] = {"family": fam, "regime": reg, "method": m,
                                       "samples": len(sel), "errors": len(sel) - len(ok)}
                for key, name, hb in (("tracking_error_max_after_1s_m", "tracking_m", False),
                                      ("rcm_error_max_after_1s_m", "rcm_m", False),
                                      ("manipulability_mean", "mu_mean", True),
                                      ("manipulability_rcm_mean", "mu_rcm_mean", True),
                                      ("joint_limit_violation_max_rad", "joint_violation_rad", False),
                                      ("velocity_limit_violation_max_rad_s", "velocity_violation_rad_s",
                                       False)):
                    row.update(_stats(name, np.array([float(r[key]) for r in ok
                                                      if r.get(key) is not None]), hb))
                row["success_rate"] = sum(bool(r.get("success")) for r in sel) / len(sel)
                out.append(row)
    return out


def horizon_table(rows: list, series: dict, quick: bool) -> list[dict]:
    """Tick QP vs NMPC vs the offline optimum per scenario, over the horizon window."""
    hdur = 0.3 if quick else HORIZON_DURATION
    after = 0.1 if quick else 1.0
    out = []
    for r in rows:
        p = r.params
        if p.get("task") != "run" or p.get("regime") == "dynamic":
            continue
        greedy = p["method"] == GREEDY and "overrides" not in p and not r.key.endswith("__horizon")
        if not (r.key.endswith("__horizon") or greedy):
            continue
        ref = series.get(f"{p['problem']}__reference")
        if ref is None:
            continue
        rec: dict[str, Any] = {"scenario": p["problem"], "method": p["method"],
                               "N": p["options"].get("N") if r.key.endswith("__horizon") else None,
                               "status": r.status}
        if r.ok and r.key in series:
            s = series[r.key]
            t = np.asarray(s["t"], float)
            n = len(s["tracking_error"])
            win = (t[:n] <= hdur + 1e-9)
            aft = win & (t[:n] >= after)
            g = optimality_gap({"t": t[:n][win], "manipulability": np.asarray(s["manipulability"])[:n][win]},
                               ref)
            qd = np.asarray(s["qdot"], float)
            rec.update({"gap_mean_pct": 100 * g["mean"], "gap_max_pct": 100 * g["max"],
                        "mu_mean": float(np.mean(g["mu_run"])), "mu_ref_mean": float(np.mean(g["mu_ref"])),
                        "tracking_after_1s_max_m": float(np.max(np.asarray(s["tracking_error"])[:n][aft])),
                        "rcm_after_1s_max_m": float(np.max(np.asarray(s["rcm_error"])[:n][aft])),
                        "qdot_abs_max": float(np.max(np.abs(qd))),
                        "bad_ticks": _bad_ticks(r.result.get("status_counts")),
                        "statuses": ", ".join(f"{a}:{b}" for a, b in
                                              sorted((r.result.get("status_counts") or {}).items()))})
        else:
            rec["error"] = r.error
        out.append(rec)
    return out


def lookahead_text(horizon: list[dict]) -> str:
    """Per scenario: what the best NMPC buys over the tick QP in mu and accuracy."""
    lines = []
    for sc in dict.fromkeys(h["scenario"] for h in horizon):
        sel = [h for h in horizon if h["scenario"] == sc and "gap_mean_pct" in h]
        qp = next((h for h in sel if h["N"] is None), None)
        if qp is None:
            continue
        line = (f"- **{sc}**: tick QP gap {qp['gap_mean_pct']:.3f} % (mean mu {qp['mu_mean']:.4f}, "
                f"optimum {qp['mu_ref_mean']:.4f}), tracking / RCM after 1 s "
                f"{qp['tracking_after_1s_max_m'] * 1e6:.1f} / {qp['rcm_after_1s_max_m'] * 1e6:.1f} um")
        for mode in MODES:
            pts = [h for h in sel if h["method"] == mode]
            if not pts:
                continue
            b = min(pts, key=lambda h: h["gap_mean_pct"])
            dmu = 100 * (b["mu_mean"] - qp["mu_mean"]) / qp["mu_mean"]
            line += (f"; {mode} best at N = {b['N']}: gap {b['gap_mean_pct']:.3f} % "
                     f"(mu {dmu:+.3f} % vs the tick QP), tracking / RCM "
                     f"{b['tracking_after_1s_max_m'] * 1e6:.1f} / {b['rcm_after_1s_max_m'] * 1e6:.1f} um, "
                     f"{b['bad_ticks']} bad ticks")
        lines.append(line)
    return "\n".join(lines) or "no horizon rows"


def t3_text(scen: list[dict]) -> str:
    """Per (scenario, regime, method): median mu and mu_rcm under t3 = mu and t3 = mu_rcm."""
    lines = ["| scenario | regime | method | mu (t3=mu) | mu (t3=mu_rcm) | mu_rcm (t3=mu) | "
             "mu_rcm (t3=mu_rcm) | mu_rcm change |", "|---|---|---|---|---|---|---|---|"]
    for r in scen:
        if r["t3"] != "mu" or r["method"] not in T3_METHODS or "mu_median" not in r:
            continue
        o = next((x for x in scen if x["t3"] == "mu_rcm" and "mu_median" in x and all(
            x[k] == r[k] for k in ("scenario", "regime", "method"))), None)
        if o is None:
            continue
        ch = 100 * (o["mu_rcm_median"] - r["mu_rcm_median"]) / r["mu_rcm_median"]
        lines.append(f"| {r['scenario']} | {r['regime']} | {r['method']} | {r['mu_median']:.4f} | "
                     f"{o['mu_median']:.4f} | {r['mu_rcm_median']:.5f} | {o['mu_rcm_median']:.5f} | "
                     f"{ch:+.2f} % |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- verdicts
def claims(scen: list[dict], horizon: list[dict], refs: list[dict], fam: list[dict],
           floors: dict) -> list[dict]:
    out = []

    def add(claim: str, v) -> None:  # noqa: ANN001 - Verdict
        out.append({"claim": claim, "verdict": v.verdict, "condition": v.condition,
                    "evidence": v.evidence})

    # 1. the paper's method best on tracking, RCM and mu in every scenario and regime
    comps = []
    base = [r for r in scen if r["t3"] == "mu" and "tracking_m_worst" in r]
    for sc in dict.fromkeys(r["scenario"] for r in base):
        for reg in dict.fromkeys(r["regime"] for r in base):
            sel = {r["method"]: r for r in base if (r["scenario"], r["regime"]) == (sc, reg)}
            if "vprnn" not in sel:
                continue
            ft, fr = floors.get(sc, (0.0, 0.0)) if reg == "kinematic" else (0.0, 0.0)
            for fig, key, hb, tol in (("tracking", "tracking_m_worst", False, ft),
                                      ("RCM", "rcm_m_worst", False, fr),
                                      ("mu", "mu_median", True, 0.0)):
                c = compare({m: x[key] for m, x in sel.items()}, "vprnn", higher_better=hb,
                            abs_tol=tol, rel_tol=MU_REL_RES if hb else 0.1,
                            context=f"{sc}/{reg}/{fig}")
                if c is not None:
                    comps.append(c)
    add("VPRNN is best on tracking, RCM error and mu in every scenario and regime "
        "(resolution: the kinematic error floor or 10 % for errors, 0.1 % for mu)", verdict_best(comps))
    # 2. the box-aware methods keep the limits
    checks, detail = [], {}
    for r in base:
        if r["method"] == "vprnn" or "limits_ok" not in r:
            continue
        ctx = f"{r['scenario']}/{r['regime']}/{r['method']}"
        checks.append((ctx, bool(r["limits_ok"])))
        detail[ctx] = f"{r['joint_violation_rad']:.3g} rad, {r['velocity_violation_rad_s']:.3g} rad/s"
    add("Every box-aware method keeps the joint position and velocity limits (within 1e-6)",
        verdict_bound(checks, detail=detail))
    # 3. look-ahead buys mu: the longest converged horizon beats the tick QP on mean mu
    comps = []
    for sc in dict.fromkeys(h["scenario"] for h in horizon):
        sel = [h for h in horizon if h["scenario"] == sc and "mu_mean" in h]
        qp = [h for h in sel if h["method"] == GREEDY and h["N"] is None]
        nm = [h for h in sel if h["method"] == "mpc" and h["N"] == max(HORIZONS)]
        if qp and nm:
            c = compare({"mpc N=50": nm[0]["mu_mean"], "tick QP": qp[0]["mu_mean"]}, "mpc N=50",
                        higher_better=True, rel_tol=MU_REL_RES, context=f"{sc}/mean mu")
            comps.append(c)
    add("The NMPC (mpc, N = 50) gives a higher mean mu than the tick QP in every scenario "
        "(resolution 0.1 % of mu; the NMPC maximises mu with no velocity penalty, the QP "
        "weighs it by h0/h1 = 0.01)", verdict_best([c for c in comps if c is not None]))
    # 3b. and the horizon itself: N = 50 against N = 1 (same objective, no look-ahead)
    comps = []
    for sc in dict.fromkeys(h["scenario"] for h in horizon):
        v = {f"N={h['N']}": h["mu_mean"] for h in horizon
             if h["scenario"] == sc and h["method"] == "mpc" and h["N"] in (1, max(HORIZONS))
             and "mu_mean" in h}
        if len(v) == 2:
            comps.append(compare(v, f"N={max(HORIZONS)}", higher_better=True, rel_tol=MU_REL_RES,
                                 context=f"{sc}/mean mu"))
    add("Look-ahead buys mu: mpc with N = 50 gives a higher mean mu than mpc with N = 1 in "
        "every scenario (resolution 0.1 %)", verdict_best([c for c in comps if c is not None]))
    # 4. t3 = mu_rcm raises mu_rcm over t3 = mu
    comps = []
    for m in T3_METHODS:
        for sc in dict.fromkeys(r["scenario"] for r in scen):
            for reg in REGIMES:
                v = {r["t3"]: r["mu_rcm_median"] for r in scen
                     if (r["method"], r["scenario"], r["regime"]) == (m, sc, reg) and "mu_rcm_median" in r}
                if len(v) == 2:
                    comps.append(compare(v, "mu_rcm", higher_better=True, rel_tol=MU_REL_RES,
                                         context=f"{sc}/{reg}/{m}"))
    add('t3 = "mu_rcm" gives a higher median mu_rcm than t3 = "mu" (proxqp-warm, nullspace; '
        "resolution 0.1 %)", verdict_best([c for c in comps if c is not None]))
    # 5. families: the box-aware tick QP succeeds on every sample
    checks = [(f"{f['family']}/{f['regime']}", f["success_rate"] == 1.0) for f in fam
              if f["method"] == GREEDY]
    add("The tick QP (proxqp-warm) succeeds on every sample of every family",
        verdict_bound(checks, detail={f"{f['family']}/{f['regime']}": f"{100 * f['success_rate']:.0f} %"
                                      for f in fam if f["method"] == GREEDY}))
    return out


# ---------------------------------------------------------------------------- main
def _figures(out: Path, scen: list[dict], horizon: list[dict], fam_recs: list[dict]) -> dict:
    figs = {}
    base = [r for r in scen if r["t3"] == "mu" and "tracking_m_worst" in r]
    regs = list(dict.fromkeys(r["regime"] for r in base))
    if base:
        fig, axes = new_figure(1, len(regs), width=7.0 * len(regs), height=4.6)
        for ax, reg in zip(np.atleast_1d(axes), regs):
            sel = [r for r in base if r["regime"] == reg]
            meths = list(dict.fromkeys(r["method"] for r in sel))
            scs = list(dict.fromkeys(r["scenario"] for r in sel))
            grouped_bars(ax, scs, meths, lambda sc, m, sel=sel: next(
                (max(r["tracking_m_worst"], 1e-9) for r in sel
                 if r["scenario"] == sc and r["method"] == m), np.nan))
            ax.set_yscale("log")
            ax.tick_params(axis="x", rotation=20)
            style_axes(ax, "scenario", "worst tracking error after 1 s [m] (log)", reg)
        figs["worst tracking error after 1 s per scenario and method, per regime"] = \
            save_figure(fig, out / "scenario_tracking.png")
    hz = [h for h in horizon if "gap_mean_pct" in h]
    if hz:
        scs = list(dict.fromkeys(h["scenario"] for h in hz))
        fig, axes = new_figure(1, len(scs), width=4.5 * len(scs), height=4.2)
        for ax, sc in zip(np.atleast_1d(axes), scs):
            for c, mode in zip(COLORS, MODES):
                pts = sorted((h for h in hz if h["scenario"] == sc and h["method"] == mode),
                             key=lambda h: h["N"])
                if pts:
                    ax.plot([h["N"] for h in pts], [h["gap_mean_pct"] for h in pts], "o-", color=c,
                            label=mode)
            for h in (h for h in hz if h["scenario"] == sc and h["N"] is None):
                ax.axhline(h["gap_mean_pct"], color="k", ls=":", label=f"tick QP ({GREEDY})")
            ax.axhline(0.0, color="k", lw=0.8, ls="--", label="offline optimum")
            ax.set_xscale("log")
            style_axes(ax, "horizon N (log)", "mean optimality gap [%]", sc)
        figs["mean optimality gap against the horizon N, per scenario (kinematic)"] = \
            save_figure(fig, out / "scenario_horizon.png")
    ok = [r for r in fam_recs if r["status"] == "ok" and r.get("tracking_error_max_after_1s_m")]
    groups = list(dict.fromkeys((r["family"], r["regime"]) for r in ok))
    if groups:
        fig, axes = new_figure(1, len(groups), width=5.0 * len(groups), height=4.6)
        for ax, (f, reg) in zip(np.atleast_1d(axes), groups):
            meths = list(dict.fromkeys(r["method"] for r in ok))
            data = [np.maximum([r["tracking_error_max_after_1s_m"] for r in ok
                                if (r["family"], r["regime"], r["method"]) == (f, reg, m)], 1e-9)
                    for m in meths]
            ax.boxplot(data, tick_labels=meths)
            ax.set_yscale("log")
            ax.tick_params(axis="x", rotation=30)
            style_axes(ax, "method", "max tracking error after 1 s [m]", f"{f}, {reg}", legend=False)
        figs["random families: per-sample tracking error after 1 s"] = \
            save_figure(fig, out / "family_tracking.png")
    return figs


def main(argv: list[str] | None = None) -> int:
    ap = study_parser("scenarios", __doc__.splitlines()[0])
    args = ap.parse_args(argv)
    out, cache = study_dirs("scenarios", args)
    t0 = time.perf_counter()
    tl = tasks(args.quick, cache, args.regime)
    drop_stale_rows(tl, cache)
    rows = run_sweep(tl, sweep_task, cache_dir=cache, jobs=args.jobs, scheduler=args.scheduler,
                     rerun=args.rerun, desc="scenarios study")
    series = {r.key: load_series(r.params["series_path"])[0] for r in rows
              if r.ok and Path(r.params["series_path"]).is_file()}
    scen, floors = scenario_records(rows, series, args.quick)
    from toolkit.problem import load_problem

    def scen_floor(rec: dict) -> tuple[float, float]:
        if rec["scenario"] in floors:
            return floors[rec["scenario"]]
        f = discretisation_error_floor(load_problem(rec["scenario"]))
        return f, f

    _success(scen, scen_floor, ("tracking_m_worst", "rcm_m_worst"), ("scenario",))
    horizon = horizon_table(rows, series, args.quick)
    refs = [{"scenario": r.params["problem"], "status": r.result.get("status"),
             "manipulability_mean": r.result.get("manipulability_mean"),
             "constraint_violation_max": (r.result.get("constraint_violation") or {}).get("max"),
             "floor_tracking_m": floors.get(r.params["problem"], (None, None))[0],
             "floor_rcm_m": floors.get(r.params["problem"], (None, None))[1]}
            for r in rows if r.ok and r.params.get("task") == "reference"]
    fam_recs, rejected, fam_wall = run_families(args.quick, cache, args.jobs, args.scheduler,
                                                args.rerun, args.regime)
    for r in fam_recs:
        for k in ("tracking", "rcm"):  # runs shorter than 1 s (--quick): the whole run
            if r["status"] == "ok" and r.get(f"{k}_error_max_after_1s_m") is None:
                r[f"{k}_error_max_after_1s_m"] = r.get(f"{k}_error_max_m")
        if r["status"] == "ok":
            r["bad_ticks"] = _bad_ticks(r.get("status_counts"))
            r["limits_ok"] = _limits_ok(r)
    _success(fam_recs, lambda r: (r["floor_m"], r["floor_m"]),
             ("tracking_error_max_after_1s_m", "rcm_error_max_after_1s_m"), ("family", "sample"))
    for r in fam_recs:  # kinematic samples: settled within the floor multiple (docstring)
        if r["regime"] == "kinematic" and r["status"] == "ok":
            r["success"] = bool(r.get("bad_ticks", 1) == 0 and r.get("limits_ok", False)
                                and r.get("settle_time_tracking_s") is not None
                                and r.get("settle_time_rcm_s") is not None)
    fam = family_summary(fam_recs)
    verdicts = claims(scen, horizon, refs, fam, floors)
    figs = _figures(out, scen, horizon, fam_recs)
    elapsed = time.perf_counter() - t0
    fam_rows = [{k: v for k, v in r.items() if not isinstance(v, (dict, list))} for r in fam_recs]
    sections = [
        ("What this study does", __doc__.split("\n\n", 1)[1].strip()),
        ("Horizon rows left out", "; ".join(f"{p} {m} N = {n}: {why}" for (p, m, n), why
                                            in HORIZON_SKIP.items()) or "none"),
        ("Random families", f"Samples per family: {2 if args.quick else FAMILY_SAMPLES} "
                            f"(seed {FAMILY_SEED}); draws rejected by the reach check: "
                            + ", ".join(f"{k} {v}" for k, v in rejected.items())
                            + f". Monte Carlo wall time: {fam_wall:.1f} s."),
        ("Where look-ahead buys accuracy or mu (kinematic, first "
         f"{0.3 if args.quick else HORIZON_DURATION:g} s)", lookahead_text(horizon)),
        ("T3 objective", t3_text(scen) + "\n\nThe NMPC (mpc, mpc-rti) and the offline optimum "
                         "(toolkit.reference) maximise what [params.qp] t3 names too; the horizon "
                         "comparison above runs them with t3 = mu, the paper's objective."),
    ]
    return finish_study(
        out, "scenarios", "Study: scenarios -- where the methods can differ", sections,
        rows, elapsed, what="tasks",
        tables={"claims": verdicts, "scenarios": scen, "horizon": horizon, "references": refs,
                "families": fam, "family_runs": fam_rows},
        figures=figs,
        params={"scenarios": SCENARIOS, "control": CONTROL, "methods": METHODS,
                "t3_methods": T3_METHODS, "mpc_options": MPC_OPTIONS, "duration_s": DURATION,
                "horizon_duration_s": HORIZON_DURATION, "horizons": HORIZONS,
                "replan_ticks": REPLAN, "incision_stiffness_N_m": INCISION_N_M,
                "families": FAMILIES, "family_samples": FAMILY_SAMPLES,
                "family_duration_s": FAMILY_DURATION, "family_seed": FAMILY_SEED,
                "floor_multiple": FLOOR_MULTIPLE, "dynamic_floor_multiple": DYN_FLOOR_MULTIPLE,
                "limit_tol": LIMIT_TOL, "regime": args.regime, "quick": args.quick},
    )


if __name__ == "__main__":
    sys.exit(main())
