"""Study `horizon`: what a finite look-ahead buys between the greedy tick QP and the optimum.

The receding-horizon NMPC family (``mpc`` converged with IPOPT and the exact L1 penalty on
its task slack, ``mpc-rti`` one SQP iteration with HPIPM; toolkit/methods/mpc/) is run for
N in {1, 2, 5, 10, 20, 50} stages of 0.01 s (the offline reference's grid, so N = infinity is the trajectory
reference of toolkit/reference/), on paper_sinusoid and circle, over the first DURATION
seconds (2 s by default, to keep the study at a few minutes; `--quick`: 0.3 s and
N in {1, 5}). The NLP is re-solved every 10 ticks (100 Hz, one solve per stage: the robot
follows the plan exactly in between, in the kinematic regime) so that the converged
N = 50 runs stay affordable. The per-tick QP (22) (``proxqp-warm``) is the greedy
reference point. Reported per run: the mean optimality gap (mu* - mu)/mu* on the 100 Hz
grid against the trajectory optimum over the same duration, and the solve-tick time
(median, p99 over the ticks that solve the NLP; every tick for the tick QP).

**Dynamic regime.** paper_sinusoid is also run in the dynamic regime (the rigid-body LWR4+
under the compliance controller, incision spring 1000 N/m, as in the paper study) for N in
{1, 5, 10, 50} in both modes and the tick QP, with the problem's feedback setting
``reference``: each method plans on its own commanded state, which the compliance
controller tracks; the gap is that of the plant's true configuration against the same
(kinematic) trajectory optimum. Three more rows (``mpc``, ``mpc-rti`` at N = 10 and the tick
QP) use ``feedback = "measured"`` over DYN_MEASURED_DURATION (5 s): the methods see the
plant's measured state (the plan re-anchored to it each tick), and the NMPC re-plans from it
every 10 ticks; their gaps cover the reference's first DURATION seconds, their errors the
whole run. ``bad_ticks``
counts the ticks whose status is neither optimal, ok nor inaccurate (failed, infeasible,
nan, outside_limits); the figure prints it beside such points.

Run: ``rcmkit study horizon`` (``--rerun`` recomputes, ``--quick`` for a smoke run,
``--regime kinematic|dynamic`` for one regime's rows only).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from toolkit.analysis.gaps import optimality_gap
from toolkit.core.runfile import load_series
from toolkit.experiments.report import COLORS, new_figure, save_figure, style_axes
from toolkit.experiments.study import (
    drop_stale_rows,
    finish_study,
    study_dirs,
    study_parser,
    sweep_task,
)
from toolkit.experiments.sweep import run_sweep

PROBLEMS = ["paper_sinusoid", "circle"]
HORIZONS = [1, 2, 5, 10, 20, 50]
MODES = ["mpc", "mpc-rti"]
GREEDY = "proxqp-warm"
DURATION = 2.0  # [s]
REPLAN = 10  # ticks between solves (= stage_dt / dt)
DYN_PROBLEMS = ["paper_sinusoid"]
DYN_HORIZONS = [1, 5, 10, 50]
DYN_MEASURED_N = 10  # horizon of the measured-feedback rows
#: [s] the measured-feedback rows run longer than the others: whether the loop stays bounded
#: shows over seconds (their gaps cover the reference's DURATION, their errors the whole run)
DYN_MEASURED_DURATION = 5.0
INCISION_N_M = 1000.0  # [N/m] incision spring of the dynamic runs (as the paper study)
#: regime label -> (key suffix, run_task params)
REGIMES: dict[str, tuple[str, dict]] = {
    "kinematic": ("", {}),
    "dynamic": ("__dynamic", {"regime": "dynamic", "dynamics": {
        "feedback": "reference", "disturbances": {"incision_stiffness": INCISION_N_M}}}),
    "dynamic, measured feedback": ("__dynamic_measured", {"regime": "dynamic", "dynamics": {
        "feedback": "measured", "disturbances": {"incision_stiffness": INCISION_N_M}}}),
}


def _regime_of(key: str) -> str:
    for name, (suffix, _) in sorted(REGIMES.items(), key=lambda kv: -len(kv[1][0])):
        if suffix and key.endswith(suffix):
            return name
    return "kinematic"


def tasks(quick: bool, cache: Path, regime: str | None = None) -> list[tuple[str, dict]]:
    """The study's rows: references, tick QP and NMPC runs per regime (``regime``: one only)."""
    dur = 0.3 if quick else DURATION
    out = []

    def add_runs(prob: str, reg: str, horizons: list[int], greedy: bool = True,
                 dur: float = dur) -> None:
        suffix, extra = REGIMES[reg]
        if greedy:
            key = f"{prob}__{GREEDY}{suffix}"
            out.append((key, {"task": "run", "problem": prob, "method": GREEDY, "duration": dur,
                              **extra, "series_path": str(cache / "series" / f"{key}.npz")}))
        for mode in MODES:
            for N in horizons:
                key = f"{prob}__{mode}__N{N}{suffix}"
                out.append((key, {"task": "run", "problem": prob, "method": mode, "duration": dur,
                                  "options": {"N": N, "replan": REPLAN}, "record": ["t_solve"],
                                  **extra, "series_path": str(cache / "series" / f"{key}.npz")}))

    kin_probs = PROBLEMS[:1] if quick else PROBLEMS
    dyn_probs = DYN_PROBLEMS if regime != "kinematic" else []
    for prob in dict.fromkeys(kin_probs + dyn_probs):
        key = f"{prob}__reference"
        out.append((key, {"task": "reference", "problem": prob, "duration": dur, "grid_dt": 0.01,
                          "series_path": str(cache / "series" / f"{key}.npz")}))
    if regime != "dynamic":
        for prob in kin_probs:
            add_runs(prob, "kinematic", [1, 5] if quick else HORIZONS)
    for prob in dyn_probs:
        add_runs(prob, "dynamic", [1, 5] if quick else DYN_HORIZONS)
        if not quick:
            add_runs(prob, "dynamic, measured feedback", [DYN_MEASURED_N], dur=DYN_MEASURED_DURATION)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = study_parser("horizon", __doc__.splitlines()[0])
    args = ap.parse_args(argv)
    out, cache = study_dirs("horizon", args)
    t0 = time.perf_counter()
    tl = tasks(args.quick, cache, args.regime)
    drop_stale_rows(tl, cache)
    rows = run_sweep(tl, sweep_task, cache_dir=cache, jobs=args.jobs, scheduler=args.scheduler,
                     rerun=args.rerun, desc="horizon study")
    series = {r.key: load_series(r.params["series_path"])[0] for r in rows if r.ok}
    table = []
    for r in rows:
        p = r.params
        if p.get("task") != "run":
            continue
        ref = series.get(f"{p['problem']}__reference")
        rec = {"problem": p["problem"], "regime": _regime_of(r.key), "method": p["method"],
               "N": (p.get("options") or {}).get("N"), "status": r.status}
        if r.ok and ref is not None and r.key in series:
            s, res = series[r.key], r.result
            g = optimality_gap(s, ref)
            us = np.asarray(s["tick_us"], float)
            if "extra_t_solve" in s:  # NaN on the ticks that follow the plan
                us = us[np.isfinite(np.asarray(s["extra_t_solve"], float))]
            st, cnt = np.unique(s["status"], return_counts=True)
            rec.update({"gap_mean_pct": 100 * g["mean"], "gap_max_pct": 100 * g["max"],
                        "solve_us_median": float(np.median(us)),
                        "solve_us_p99": float(np.percentile(us, 99)), "solves": int(len(us)),
                        "tracking_error_max_m": res["tracking_error_max_m"],
                        "rcm_error_max_m": res["rcm_error_max_m"],
                        "plan_tracking_error_max_m": (float(np.max(s["tracking_error_plan"]))
                                                      if "tracking_error_plan" in s else None),
                        "bad_ticks": int(sum(c for a, c in zip(st, cnt)
                                             if a not in ("optimal", "ok", "inaccurate"))),
                        "statuses": ", ".join(f"{a}:{b}" for a, b in zip(st, cnt))})
        else:
            rec["error"] = r.error
        table.append(rec)
    refs = [{"problem": r.params["problem"], "status": r.result.get("status"),
             "manipulability_mean": r.result.get("manipulability_mean"),
             "solve_wall_s": r.result.get("timings", {}).get("t_wall_total")}
            for r in rows if r.ok and r.params.get("task") == "reference"]
    figs = {}
    ok = [t for t in table if "gap_mean_pct" in t]
    # one panel per (problem, regime); the measured-feedback points join the dynamic panel
    panels = list(dict.fromkeys((t["problem"], t["regime"].split(",")[0]) for t in ok))
    panels.sort(key=lambda pr: (pr[1] != "kinematic", PROBLEMS.index(pr[0])))
    if ok:
        fig, axes = new_figure(1, len(panels), width=6.0 * len(panels), height=4.6)
        axes = np.atleast_1d(axes)
        for ax, (prob, reg) in zip(axes, panels):
            for regime, marker, ls in ((reg, "o", "-"), (f"{reg}, measured feedback", "s", ":")):
                for c, mode in zip(COLORS, MODES):
                    pts = sorted((t for t in ok if t["problem"] == prob and t["regime"] == regime
                                  and t["method"] == mode), key=lambda t: t["N"])
                    if not pts:
                        continue
                    x = [t["solve_us_median"] / 1e3 for t in pts]
                    y = [t["gap_mean_pct"] for t in pts]
                    label = f"{mode} (solve-tick median)" if regime == reg else \
                        f"{mode}, measured feedback"
                    ax.plot(x, y, marker=marker, ls=ls, color=c, label=label,
                            mfc=c if regime == reg else "none")
                    for t, xi, yi in zip(pts, x, y):
                        bad = f", {t['bad_ticks']} bad ticks" if t["bad_ticks"] else ""
                        ax.annotate(f"N={t['N']}{bad}", (xi, yi), textcoords="offset points",
                                    xytext=(4, 4), fontsize=8, color=c)
                for t in (t for t in ok if t["problem"] == prob and t["regime"] == regime
                          and t["method"] == GREEDY):
                    ax.plot([t["solve_us_median"] / 1e3], [t["gap_mean_pct"]], "k*" if
                            regime == reg else "kx", ms=12, label=f"tick QP (22), {GREEDY}" +
                            ("" if regime == reg else ", measured feedback"))
            ax.axhline(0.0, color="k", lw=0.8, ls="--", label="N = inf (trajectory optimum)")
            ax.set_xscale("log")
            style_axes(ax, "tick time [ms] (log)", "mean optimality gap [%]",
                       f"gap vs tick time ({prob}, {reg})")
        figs["optimality gap vs tick time, labelled by horizon N, per problem and regime"] = \
            save_figure(fig, out / "horizon_tradeoff.png")
    elapsed = time.perf_counter() - t0
    sections = [
        ("What this study does", __doc__.split("\n\n", 1)[1].strip()),
    ]
    return finish_study(
        out,
        "horizon",
        "Study: horizon -- NMPC between the tick QP and the trajectory optimum",
        sections,
        rows,
        elapsed,
        what="tasks",
        tables={"horizon": table, "references": refs},
        figures=figs,
        params={
            "problems": sorted({t["problem"] for t in ok}, key=PROBLEMS.index),
            "horizons": HORIZONS,
            "modes": MODES,
            "dynamic_problems": DYN_PROBLEMS,
            "dynamic_horizons": DYN_HORIZONS,
            "dynamic_measured_N": DYN_MEASURED_N,
            "dynamic_measured_duration_s": DYN_MEASURED_DURATION,
            "incision_stiffness_N_m": INCISION_N_M,
            "regime": args.regime,
            "greedy": GREEDY,
            "duration_s": 0.3 if args.quick else DURATION,
            "stage_dt_s": 0.01,
            "replan_ticks": REPLAN,
            "quick": args.quick,
        },
    )


if __name__ == "__main__":
    sys.exit(main())
