"""Study `pareto`: every method's T3 gain swept, gap to the optimum vs tracking and RCM error.

On the feasible set every method with a manipulability task answers with the same law
(DESIGN §2.9 "Matched T3 gains"): q_dot = A+ b + r N grad log mu, with a T3 gain r that
each method spells differently. The study sweeps r over a log grid including 0,
``RATIOS`` = 0, 1e-3, 1e-2 (Table I's QP weights: h0/h1 = 0.1/10), 1e-1, 1, 10, 100, and
maps it onto each method's own parameter:

* ``vprnn``, ``vprnn-bounded``, ``proxqp-warm``, ``qp-daqp``: ``params.qp.h0 = r h1``
  (h1 = 10), everything else Table I;
* ``nullspace``: ``k0 = r / mu(q0)`` (its term N12 k0 grad mu = k0 mu N grad log mu is the
  same law with the state-dependent gain k0 mu; matched at the start configuration,
  mu varies by about 3 % along these paths);
* ``rnn-jin-rcm``: ``params.rnn.h0 = r h1_rnn`` (the RNN row's h1 = 0.01; Table I's RNN
  row has r = 1), with the RCM weights chosen by the ``baselines`` study.

Each run (``DURATION`` = 5 s, the problems' dt = 1 ms) is compared with the trajectory
optimum of the same problem and horizon (offline NLP, computed once per problem and cached):
the mean optimality gap (mu* - mu)/mu* and, beside it, the tracking and RCM errors after
1 s in units of the discretisation floor 1/2 dt max|X_dd| / k1. A gap counts only when
both errors stay within 3 floors (``toolkit.nlp.gap_feasibility``). Methods are compared
at **matched gain** (the same r) and at **matched accuracy** (the smallest gap each method
reaches while within 3 floors). ``rnn-jin`` (no RCM task) and ``gnn``/``znn`` are left
out: the first is never feasible, ``znn`` is ``vprnn`` with a constant gain (identical
answers at the tick instants once delta has vanished).

Regime: kinematic (the closed loop integrates q_dot). ``REGIMES`` is where the dynamic
regime is added once it is wired (one more key component and run option).

Run: ``rcmkit study pareto`` (``--rerun`` recomputes, ``--quick`` for a smoke run).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from toolkit.nlp import discretisation_floor, gap_feasibility, optimality_gap
from toolkit.provenance import provenance
from toolkit.report import COLORS, new_figure, save_figure, style_axes, write_report
from toolkit.runfile import load_series
from toolkit.study import RNN_RCM_WEIGHTS, drop_stale_rows, study_dirs, study_parser, sweep_task, timing_text
from toolkit.sweep import run_sweep

PROBLEMS = ["paper_sinusoid", "circle"]
METHODS = ["vprnn", "vprnn-bounded", "proxqp-warm", "qp-daqp", "nullspace", "rnn-jin-rcm"]
RATIOS = (0.0, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)
TABLE_I_RATIO = 1e-2  # Table I VPRNN row: h0 / h1 = 0.1 / 10
DURATION = 5.0
GRID_DT = 0.01
REGIMES = ("kinematic",)
RNN_RCM = RNN_RCM_WEIGHTS  # rnn-jin-rcm's h3, k2: the best of the baselines study


def _mu0(problem_name: str) -> float:
    """Manipulability at the problem's start configuration."""
    from toolkit.kinematics import Kinematics
    from toolkit.problem import load_problem

    pr = load_problem(problem_name)
    out = Kinematics(pr.robot).fused("tangent")(q=pr.q0, r_rcm=np.zeros(3))
    return float(out["mu"])


def gain_setting(method: str, ratio: float, mu0: float, h1_qp: float, h1_rnn: float
                 ) -> tuple[dict, dict, dict]:
    """(overrides, options, the method's own gain values) that realise T3 gain ``ratio``."""
    if method == "nullspace":
        k0 = ratio / mu0
        return {}, {"k0": k0}, {"k0": k0}
    if method == "rnn-jin-rcm":
        h0 = ratio * h1_rnn
        return {**RNN_RCM, "params.rnn.h0": h0}, {}, {"h0": h0, "h1": h1_rnn}
    h0 = ratio * h1_qp
    return {"params.qp.h0": h0}, {}, {"h0": h0, "h1": h1_qp}


def tasks(quick: bool, cache: Path) -> list[tuple[str, dict]]:
    from toolkit.problem import load_problem

    probs = PROBLEMS[:1] if quick else PROBLEMS
    ratios = (0.0, 1e-2, 10.0) if quick else RATIOS
    methods = METHODS[:1] + ["nullspace"] if quick else METHODS
    dur = 0.5 if quick else DURATION
    out = []
    for prob in probs:
        pr = load_problem(prob)
        mu0 = _mu0(prob)
        key = f"{prob}__reference"
        out.append((key, {"task": "reference", "problem": prob, "duration": dur,
                          "grid_dt": GRID_DT, "series_path": str(cache / "series" / f"{key}.npz")}))
        for regime in REGIMES:
            for m in methods:
                for r in ratios:
                    ov, opts, _ = gain_setting(m, r, mu0, pr.qp_params.h1, pr.rnn_params.h1)
                    key = f"{prob}__{m}__r={r:g}" + ("" if regime == "kinematic" else f"__{regime}")
                    p = {"task": "run", "problem": prob, "method": m, "duration": dur,
                         "ratio": r, "overrides": ov, "options": opts,
                         "series_path": str(cache / "series" / f"{key}.npz")}
                    out.append((key, p))
    return out


def analyse(rows: list, probs: list[str]) -> list[dict]:
    """One record per run: gain, gap, errors after 1 s, floors, feasibility."""
    from toolkit.problem import load_problem

    by = {r.key: r for r in rows}
    recs = []
    for prob in probs:
        rr = by.get(f"{prob}__reference")
        if rr is None or not rr.ok:
            continue
        ref = load_series(rr.params["series_path"])[0]
        pr = load_problem(prob)
        floor = discretisation_floor(pr)
        mu0 = _mu0(prob)
        for r in rows:
            if r.params.get("task") != "run" or r.params["problem"] != prob:
                continue
            m, ratio = r.params["method"], float(r.params["ratio"])
            _, _, own = gain_setting(m, ratio, mu0, pr.qp_params.h1, pr.rnn_params.h1)
            rec = {"problem": prob, "regime": "kinematic", "method": m, "ratio_r": ratio,
                   "gain": ", ".join(f"{k}={v:.4g}" for k, v in own.items()), "status": r.status}
            if not r.ok:
                rec["error"] = r.error
                recs.append(rec)
                continue
            res = r.result
            trk = res["tracking_error_max_after_1s_m"]
            rcm = res["rcm_error_max_after_1s_m"]
            if trk is None:  # horizon shorter than 1 s (quick runs)
                trk, rcm = res["tracking_error_max_m"], res["rcm_error_max_m"]
            g = optimality_gap(load_series(r.params["series_path"])[0], ref)
            fz = gap_feasibility(trk, rcm, floor)
            rec.update({"gap_mean_pct": 100 * g["mean"], "gap_max_pct": 100 * g["max"],
                        "tracking_after_1s_m": trk, "rcm_after_1s_m": rcm,
                        "floor_m": floor, "violation_floors": fz["violation_floors"],
                        "feasible": fz["feasible"], "mu_mean": res["manipulability_mean"],
                        "mu_star_mean": rr.result["manipulability_mean"],
                        "joint_limit_violation_max_rad": res["joint_limit_violation_max_rad"],
                        "statuses": ", ".join(f"{k}: {v}" for k, v in res["status_counts"].items())})
            recs.append(rec)
    return recs


def matched_tables(recs: list[dict]) -> tuple[list[dict], list[dict]]:
    """(matched gain at Table I's r, matched accuracy: best feasible gap per method)."""
    ok = [r for r in recs if r.get("status") == "ok"]
    gain = [r for r in ok if r["ratio_r"] == TABLE_I_RATIO]
    acc = []
    for prob in sorted({r["problem"] for r in ok}):
        for m in METHODS:
            cand = [r for r in ok if r["problem"] == prob and r["method"] == m]
            if not cand:
                continue
            feas = [r for r in cand if r["feasible"]]
            if feas:
                b = min(feas, key=lambda r: r["gap_mean_pct"])
                acc.append({"problem": prob, "method": m, "best_feasible_gap_mean_pct": b["gap_mean_pct"],
                            "at_ratio_r": b["ratio_r"], "gain": b["gain"],
                            "violation_floors": b["violation_floors"],
                            "feasible_runs": f"{len(feas)} of {len(cand)}"})
            else:
                b = min(cand, key=lambda r: r["violation_floors"] or np.inf)
                acc.append({"problem": prob, "method": m, "best_feasible_gap_mean_pct": None,
                            "at_ratio_r": None, "gain": "no feasible run",
                            "violation_floors": b["violation_floors"],
                            "feasible_runs": f"0 of {len(cand)}"})
    return gain, acc


def figures(recs: list[dict], out: Path, multiple: float) -> dict[str, Path]:
    figs = {}
    for prob in sorted({r["problem"] for r in recs}):
        fig, axes = new_figure(1, 2, width=13, height=4.6)
        for c, m in zip(COLORS, METHODS):
            pts = sorted((r for r in recs if r["problem"] == prob and r["method"] == m
                          and r.get("status") == "ok"), key=lambda r: r["ratio_r"])
            if not pts:
                continue
            for ax, key in zip(axes, ("tracking_after_1s_m", "rcm_after_1s_m")):
                x = np.array([r[key] / r["floor_m"] for r in pts])
                y = np.array([r["gap_mean_pct"] for r in pts])
                ax.plot(x, y, "-o", color=c, ms=4, lw=1.0, label=m)
                for r, xi, yi in zip(pts, x, y):
                    if r["ratio_r"] in (0.0, TABLE_I_RATIO, 100.0):
                        ax.annotate(f"r={r['ratio_r']:g}", (xi, yi), fontsize=6, color=c,
                                    xytext=(3, 3), textcoords="offset points")
        for ax, what in zip(axes, ("tracking", "RCM")):
            ax.axvline(multiple, color="grey", ls=":", label=f"feasibility bound ({multiple:g} floors)")
            ax.set_xscale("log")
            style_axes(ax, f"{what} error max after 1 s [floors 1/2 dt |X_dd| / k1]",
                       "mean optimality gap (mu* - mu)/mu* [%]",
                       f"gap vs {what} error ({prob})", legend=what == "tracking")
        figs[f"Pareto fronts: gap vs tracking and RCM error ({prob})"] = save_figure(
            fig, out / f"pareto_{prob}.png")
    return figs


def summary_text(gain: list[dict], acc: list[dict]) -> str:
    lines = []
    for prob in sorted({r["problem"] for r in gain}):
        g = sorted((r for r in gain if r["problem"] == prob), key=lambda r: r["gap_mean_pct"])
        lines.append(f"- {prob}, matched gain r = {TABLE_I_RATIO:g}: " + "; ".join(
            f"{r['method']} {r['gap_mean_pct']:.3f} % ({r['violation_floors']:.2g} floors"
            f"{'' if r['feasible'] else ', infeasible'})" for r in g))
        a = [r for r in acc if r["problem"] == prob]
        lines.append(f"- {prob}, matched accuracy (within 3 floors), best gap: " + "; ".join(
            f"{r['method']} " + (f"{r['best_feasible_gap_mean_pct']:.3g} % at r = {r['at_ratio_r']:g}"
                                 if r["best_feasible_gap_mean_pct"] is not None
                                 else f"never feasible (best {r['violation_floors']:.3g} floors)")
            for r in a))
    return "\n".join(lines) if lines else "no results"


def main(argv: list[str] | None = None) -> int:
    from toolkit.nlp import FEASIBLE_FLOOR_MULTIPLE

    ap = study_parser("pareto", __doc__.splitlines()[0])
    args = ap.parse_args(argv)
    out, cache = study_dirs("pareto", args)
    t0 = time.perf_counter()
    tl = tasks(args.quick, cache)
    drop_stale_rows(tl, cache)
    rows = run_sweep(tl, sweep_task, cache_dir=cache, jobs=args.jobs, scheduler=args.scheduler,
                     rerun=args.rerun, desc="pareto study")
    probs = [p for p in PROBLEMS if any(r.params["problem"] == p for r in rows)]
    recs = analyse(rows, probs)
    gain, acc = matched_tables(recs)
    figs = figures(recs, out, FEASIBLE_FLOOR_MULTIPLE)
    elapsed = time.perf_counter() - t0
    sections = [
        ("What this study does", __doc__.split("\n\n", 1)[1].strip()),
        ("Matched gain and matched accuracy", summary_text(gain, acc)),
        ("How to read it",
         "Each curve is one method, its points the T3 gains r of the grid (0 at the left end of "
         "the gap axis' top). Errors are in floors (1 floor = 1/2 dt max|X_dd| / k1, about "
         "5 um here); points right of the dotted line leave the equality tasks by more than "
         f"{FEASIBLE_FLOOR_MULTIPLE:g} floors and their gaps do not count. A larger r moves "
         "further along the null space towards the optimum until the joint-limit box or the "
         "tick's discretisation stops it."),
        ("Timing", timing_text(rows, elapsed)),
    ]
    write_report(out, "Study: Pareto fronts of the T3 gain (gap to the optimum vs accuracy)",
                 sections, tables={"pareto": recs, "matched_gain": gain, "matched_accuracy": acc},
                 figures=figs,
                 params={"problems": probs, "methods": METHODS, "ratios": list(RATIOS),
                         "duration_s": 0.5 if args.quick else DURATION, "grid_dt_s": GRID_DT,
                         "feasible_floor_multiple": FEASIBLE_FLOOR_MULTIPLE,
                         "rnn_rcm_weights": RNN_RCM, "regimes": list(REGIMES),
                         "quick": args.quick},
                 prov=provenance(elapsed_s=round(elapsed, 1)))
    print(f"pareto study: {len(rows)} tasks, report {out / 'REPORT.md'} ({elapsed:.1f} s)")
    return 0 if all(r.ok for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
