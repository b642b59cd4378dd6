"""Study `optimality`: each method's gap to the true optimum, from the offline NLP.

For every problem, the trajectory-level reference (CasADi + IPOPT, exact Hessians, MUMPS)
maximises sum_k mu(q_k) over the whole horizon subject to exact tracking, the RCM
constraint, position limits and the velocity bound between grid points, from the same q0
as the online runs (DESIGN §2.7). Each online method runs on the identical problem; its
optimality gap (mu*(t) - mu(t)) / mu*(t) is computed on the reference grid (100 Hz). A gap
is only meaningful for runs that keep the equality tasks: a run counts only if its tracking
and RCM errors after the first second stay within 3 times their discretisation floors: the
zero-order-hold floors 1/2 dt |a_tip - X_dd| / k1 and 1/2 dt |a_rcm| / k2 of the trajectory
optimum's own motion (``toolkit.analysis.floors.reference_error_floors``, DESIGN §2.4; one yardstick per
problem for every method). Runs beyond it may beat mu* by leaving the constraints; every
gap is reported with that violation (in floors) beside it, and the path-only figure
1/2 dt max|X_dd| / k1 beside the floors.
A pointwise reference (each time alone, multi-start) on a coarser grid checks that the
trajectory optimum is not a poor local optimum: pointwise mu >= trajectory mu at every time.

Run: ``rcmkit study optimality`` (``--rerun`` recomputes, ``--quick`` for a smoke run).
"""

from __future__ import annotations

import sys
import time
from itertools import cycle
from pathlib import Path

import numpy as np

from toolkit.analysis.floors import discretisation_error_floor, reference_error_floors
from toolkit.analysis.gaps import FEASIBLE_ERROR_FLOOR_MULTIPLE, gap_feasibility, optimality_gap
from toolkit.core.runfile import load_series
from toolkit.experiments.report import COLORS, grouped_bars, new_figure, save_figure, style_axes
from toolkit.experiments.study import (
    RNN_RCM_WEIGHTS,
    drop_stale_rows,
    extra_methods,
    finish_study,
    study_dirs,
    study_parser,
    sweep_task,
)
from toolkit.experiments.sweep import run_sweep

PROBLEMS = ["paper_sinusoid", "circle", "figure_eight", "butterfly"]
METHODS = ["vprnn", "vprnn-bounded", "znn", "gnn", "rnn-jin", "rnn-jin-rcm", "nullspace",
           "proxqp-warm", "qp-daqp"]
POINTWISE_GRID = 0.5


def tasks(quick: bool, cache: Path, extra: list[str] | None = None) -> list[tuple[str, dict]]:
    probs = PROBLEMS[:1] if quick else PROBLEMS
    dur = 0.5 if quick else None
    out = []
    for prob in probs:
        key = f"{prob}__reference"
        out.append((key, {"task": "reference", "problem": prob, "duration": dur, "grid_dt": 0.01,
                          "series_path": str(cache / "series" / f"{key}.npz")}))
        for m in (METHODS[:3] if quick else METHODS) + list(extra or []):  # extra: --methods
            key = f"{prob}__{m}"
            p = {"task": "run", "problem": prob, "method": m, "duration": dur,
                 "series_path": str(cache / "series" / f"{key}.npz")}
            if m == "rnn-jin-rcm":  # its RCM weights: the best of the baselines study
                p["overrides"] = dict(RNN_RCM_WEIGHTS)
            out.append((key, p))
    key = f"{PROBLEMS[0]}__pointwise"
    out.append((key, {"task": "reference", "kind": "pointwise", "problem": PROBLEMS[0],
                      "duration": dur, "grid_dt": 0.1 if quick else POINTWISE_GRID, "starts": 3,
                      "seed": 0, "series_path": str(cache / "series" / f"{key}.npz")}))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = study_parser("optimality", __doc__.splitlines()[0])
    args = ap.parse_args(argv)
    out, cache = study_dirs("optimality", args)
    t0 = time.perf_counter()
    extra = extra_methods(args, METHODS)
    tl = tasks(args.quick, cache, extra)
    drop_stale_rows(tl, cache)
    rows = run_sweep(tl, sweep_task, cache_dir=cache, jobs=args.jobs, scheduler=args.scheduler,
                     rerun=args.rerun, desc="optimality study")
    by = {r.key: r for r in rows}
    series = {r.key: load_series(r.params["series_path"])[0] for r in rows if r.ok}
    probs = sorted({r.params["problem"] for r in rows}, key=PROBLEMS.index)
    ref_rows, gap_rows = [], []
    for prob in probs:
        rr = by.get(f"{prob}__reference")
        if rr is None or not rr.ok:
            ref_rows.append({"problem": prob, "status": "error", "error": rr.error if rr else "missing"})
            continue
        s = rr.result
        ref_rows.append({"problem": prob, "ipopt_status": s["status"], "iterations": s["iterations"],
                         "points": s["points"], "manipulability_mean": s["manipulability_mean"],
                         "tracking_error_max_m": s["tracking_error_max_m"],
                         "rcm_error_max_m": s["rcm_error_max_m"],
                         "solve_wall_s": s["timings"].get("t_wall_total"), "task_wall_s": s["wall_s"]})
        ref = series[f"{prob}__reference"]
        from toolkit.problem import load_problem

        pr = load_problem(prob)
        path_floor = discretisation_error_floor(pr)
        # errors after 1 s against floors after 1 s; a quick run shorter than that compares
        # whole-run errors with whole-run floors
        floors = reference_error_floors(pr, ref, after=1.0 if ref["t"][-1] >= 1.0 else 0.0)
        for r in rows:
            if r.params.get("task") != "run" or r.params["problem"] != prob:
                continue
            rec = {"problem": prob, "method": r.params["method"], "status": r.status}
            if r.ok:
                g = optimality_gap(series[r.key], ref)
                res = r.result
                trk = res["tracking_error_max_after_1s_m"]
                rcm = res["rcm_error_max_after_1s_m"]
                if trk is None:  # horizon shorter than 1 s (quick runs)
                    trk, rcm = res["tracking_error_max_m"], res["rcm_error_max_m"]
                fz = gap_feasibility(trk, rcm, floors)
                rec.update({"gap_mean": g["mean"], "violation_floors": fz["violation_floors"],
                            "feasible": fz["feasible"], "gap_p95": g["p95"], "gap_max": g["max"],
                            "gap_min": g["min"], "tracking_floor_m": floors.tracking,
                            "rcm_floor_m": floors.rcm, "path_floor_m": path_floor,
                            "tracking_error_max_after_1s_m": trk, "rcm_error_max_after_1s_m": rcm,
                            "manipulability_mean": res["manipulability_mean"]})
            else:
                rec["error"] = r.error
            gap_rows.append(rec)
    figs = {}
    main_prob = probs[0]
    if f"{main_prob}__reference" in series:
        ref = series[f"{main_prob}__reference"]
        fig, axes = new_figure(1, 2, width=13, height=4.2)
        axes[0].plot(ref["t"], ref["manipulability"], "k", lw=2.4, label="trajectory optimum mu*")
        pw = series.get(f"{main_prob}__pointwise")
        if pw is not None:
            axes[0].plot(pw["t"], pw["manipulability"], "k^", ms=4, label="pointwise optimum")
        for c, m in zip(cycle(COLORS), METHODS + extra):
            s = series.get(f"{main_prob}__{m}")
            if s is None:
                continue
            axes[0].plot(s["t"], s["manipulability"], color=c, lw=1.0, label=m)
            g = optimality_gap(s, ref)
            axes[1].plot(g["t"], g["gap"] * 100, color=c, lw=1.0, label=m)
        style_axes(axes[0], "time t [s]", "manipulability mu [m^3]", f"mu(t) vs the optimum ({main_prob})")
        style_axes(axes[1], "time t [s]", "optimality gap (mu* - mu)/mu* [%]", "gap", legend=False)
        cap = f"manipulability and optimality gap ({main_prob})"
        figs[cap] = save_figure(fig, out / f"gap_{main_prob}.png")
    feas = [g for g in gap_rows if g.get("feasible")]
    if feas:
        fig, ax = new_figure(width=10, height=4.5)
        names = [m for m in METHODS + extra if any(g["method"] == m for g in feas)]
        grouped_bars(ax, names, probs, lambda m, prob: next(
            (g["gap_mean"] * 100 for g in feas if g["method"] == m and g["problem"] == prob), np.nan))
        style_axes(ax, "method", "mean optimality gap [%]", "mean gap, feasible runs only")
        figs["mean optimality gap per method and problem"] = save_figure(fig, out / "gap_bars.png")
    pw_line = "not computed"
    pr = by.get(f"{PROBLEMS[0]}__pointwise")
    if pr is not None and pr.ok and f"{PROBLEMS[0]}__reference" in series:
        pw = series[f"{PROBLEMS[0]}__pointwise"]
        ref = series[f"{PROBLEMS[0]}__reference"]
        mu_traj = np.interp(pw["t"], ref["t"], ref["manipulability"])
        diff = pw["manipulability"] - mu_traj
        pw_line = (f"{pr.result['status']}; pointwise - trajectory mu on {len(diff)} times: "
                   f"min {diff.min():.3g}, max {diff.max():.3g} m^3 "
                   f"({'never below' if diff.min() >= -1e-8 else 'BELOW at some times'} "
                   "the trajectory optimum)")
    elapsed = time.perf_counter() - t0
    sections = [
        ("What this study does", __doc__.split("\n\n", 1)[1].strip()),
        ("Pointwise check", pw_line),
    ]
    return finish_study(
        out,
        "optimality",
        "Study: optimality gap to the offline NLP optimum",
        sections,
        rows,
        elapsed,
        what="tasks",
        tables={"gaps": gap_rows, "references": ref_rows},
        figures=figs,
        params={
            "problems": probs,
            "methods": METHODS + extra,
            "grid_dt_s": 0.01,
            "feasible_floor_multiple": FEASIBLE_ERROR_FLOOR_MULTIPLE,
            "pointwise_grid_s": POINTWISE_GRID,
            "quick": args.quick,
        },
    )


if __name__ == "__main__":
    sys.exit(main())
