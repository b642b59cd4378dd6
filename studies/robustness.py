"""Study `robustness`: random starts, trocar offsets, a near-singular start, infeasible limits.

Every method runs on the same seeded scenarios:

* ``random_start`` with N seeds (joint-space start perturbation and trocar offset drawn
  from the seed: tip and trocar off their targets);
* ``random_start`` with larger trocar offsets (``trocar_noise`` 2 cm);
* ``near_singular`` (a stretched arm, small manipulability) and ``infeasible_limits``
  (velocity limits too tight for the path: no joint velocity satisfies the tasks inside
  the box).

A run *succeeds* when every tick has a success status (``ok``/``optimal``), no joint
position or velocity limit is violated (by more than 1e-6), and the tracking and RCM errors
after the first second stay below 1 mm. Reported per method and
scenario: success rate, distributions (median, p90, max) of the errors after 1 s and of
the limit violations, the counts of tick statuses (failed, infeasible, nan, ...), of the
ticks whose tasks are infeasible within the joint-limit box (checked for every method from
the stored states, whatever the method reports) and of near-singular states
(cond(J J^T) > 1e4).

In the **dynamic regime** (the rigid-body LWR4+ under the Table I compliance controller,
``toolkit.sim.dynamics``) VPRNN runs ``paper_sinusoid`` for 5 s nominally and with one disturbance
at a time: joint-position sensor noise (std 1e-4 rad), a control delay of 2 ticks, model
mismatch (the controller's masses x 1.2) and the ``measured`` feedback policy (the method sees
the sensor's q instead of its own commanded state; without anything pulling the plan back
to the plant it drifts, which the run shows). The 1 mm success rule is the kinematic one; the
dynamic rows are read from their errors, torques and statuses.

Run: ``rcmkit study robustness`` (``--rerun`` recomputes, ``--quick`` for a smoke run).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from toolkit.experiments.report import grouped_bars, new_figure, save_figure, style_axes
from toolkit.experiments.study import (
    extra_methods,
    finish_study,
    run_task,
    study_dirs,
    study_parser,
)
from toolkit.experiments.sweep import run_sweep
from toolkit.model.metrics import HARD_LIMIT_TOL

METHODS = ["vprnn", "vprnn-bounded", "znn", "gnn", "rnn-jin-rcm", "nullspace", "proxqp-warm",
           "qp-daqp"]
SUCCESS_M = 1e-3
OK_STATUSES = {"ok", "optimal"}


def scenarios(quick: bool) -> list[dict]:
    n = 2 if quick else 10
    dur = 0.5 if quick else 3.0
    out = []
    for seed in range(n):
        out.append({"scenario": "random_start", "problem": "random_start", "seed": seed,
                    "duration": dur, "toml_changes": {"perturbation": {"seed": 100 + seed}}})
    for seed in range(n // 2 if not quick else 1):
        out.append({"scenario": "trocar_offset", "problem": "random_start", "seed": seed,
                    "duration": dur,
                    "toml_changes": {"perturbation": {"seed": 200 + seed, "trocar_noise": 0.02,
                                                      "q0_noise": 0.0}}})
    out.append({"scenario": "near_singular", "problem": "near_singular", "seed": 0,
                "duration": dur if quick else 5.0})
    out.append({"scenario": "infeasible_limits", "problem": "infeasible_limits", "seed": 0,
                "duration": dur if quick else 5.0})
    return out


#: Dynamic-regime scenarios: name -> run_task ``dynamics`` changes (see the module docstring).
DYNAMIC_SCENARIOS: dict[str, dict] = {
    "dynamic_nominal": {},
    "dynamic_sensor_noise": {"disturbances": {"sensor_noise": 1e-4, "noise_seed": 1}},
    "dynamic_delay": {"disturbances": {"delay_ticks": 2}},
    "dynamic_mass_mismatch": {"disturbances": {"mass_scale": 1.2}},
    "dynamic_measured_feedback": {"feedback": "measured"},
}
DYNAMIC_METHODS = ["vprnn"]


def dynamic_tasks(quick: bool) -> list[tuple[str, dict]]:
    out = []
    for sc, dyn in DYNAMIC_SCENARIOS.items():
        for m in DYNAMIC_METHODS:
            out.append((f"{sc}__{m}__seed0", {"scenario": sc, "problem": "paper_sinusoid",
                                               "seed": 0, "method": m, "regime": "dynamic",
                                               "dynamics": dyn, "duration": 0.3 if quick else 5.0}))
    return out


def tasks(quick: bool, extra: list[str] | None = None) -> list[tuple[str, dict]]:
    out = []
    for sc in scenarios(quick):
        for m in (METHODS[:3] + ["proxqp-warm"] if quick else METHODS) + list(extra or []):
            key = f"{sc['scenario']}__{m}__seed{sc['seed']}"
            out.append((key, {**sc, "method": m}))
    return out + dynamic_tasks(quick)


def _succeeded(res: dict) -> bool:
    trk = res["tracking_error_max_after_1s_m"]
    rcm = res["rcm_error_max_after_1s_m"]
    if trk is None:
        trk, rcm = res["tracking_error_max_m"], res["rcm_error_max_m"]
    statuses_ok = set(res["status_counts"]) <= OK_STATUSES
    limits_ok = (res["joint_limit_violation_max_rad"] <= HARD_LIMIT_TOL
                 and res["velocity_limit_violation_max_rad_s"] <= HARD_LIMIT_TOL)
    return bool(statuses_ok and limits_ok and trk <= SUCCESS_M and rcm <= SUCCESS_M)


def _dist(vals: list[float]) -> tuple[float, float, float]:
    a = np.asarray([v for v in vals if v is not None], dtype=float)
    if a.size == 0:
        return (float("nan"),) * 3  # type: ignore[return-value]
    return float(np.median(a)), float(np.percentile(a, 90)), float(np.max(a))


def main(argv: list[str] | None = None) -> int:
    ap = study_parser("robustness", __doc__.splitlines()[0])
    args = ap.parse_args(argv)
    out, cache = study_dirs("robustness", args)
    t0 = time.perf_counter()
    extra = extra_methods(args, METHODS)
    tl = tasks(args.quick, extra)
    rows = run_sweep(tl, run_task, cache_dir=cache, jobs=args.jobs, scheduler=args.scheduler,
                     rerun=args.rerun, desc="robustness study")
    runs = []
    for r in rows:
        rec = {"scenario": r.params["scenario"], "method": r.params["method"],
               "seed": r.params["seed"], "status": r.status}
        if r.ok:
            s = r.result
            rec.update({"succeeded": _succeeded(s),
                        "tracking_error_max_after_1s_m": s["tracking_error_max_after_1s_m"],
                        "rcm_error_max_after_1s_m": s["rcm_error_max_after_1s_m"],
                        "tracking_error_max_m": s["tracking_error_max_m"],
                        "rcm_error_max_m": s["rcm_error_max_m"],
                        "manipulability_min": s["manipulability_min"],
                        "joint_limit_violation_max_rad": s["joint_limit_violation_max_rad"],
                        "velocity_limit_violation_max_rad_s": s["velocity_limit_violation_max_rad_s"],
                        "infeasible_ticks": s.get("infeasible_ticks"),
                        "near_singular_states": s.get("near_singular_states"),
                        "fallback_ticks": s.get("fallback_ticks"),
                        "tau_abs_max_nm": s.get("tau_abs_max_nm"),
                        "saturated_ticks": s.get("saturated_ticks"),
                        "ended_early": s.get("ended_early"),
                        "statuses": ", ".join(f"{k}: {v}" for k, v in sorted(s["status_counts"].items())),
                        **{f"ticks_{k}": v for k, v in s["status_counts"].items()}})
        else:
            rec.update({"succeeded": False, "error": r.error})
        runs.append(rec)
    agg = []
    for sc in dict.fromkeys(x["scenario"] for x in runs):
        for m in dict.fromkeys(x["method"] for x in runs):
            sel = [x for x in runs if x["scenario"] == sc and x["method"] == m]
            if not sel:
                continue
            trk = _dist([x.get("tracking_error_max_after_1s_m") or x.get("tracking_error_max_m")
                         for x in sel])
            rcm = _dist([x.get("rcm_error_max_after_1s_m") or x.get("rcm_error_max_m") for x in sel])
            jv = _dist([x.get("joint_limit_violation_max_rad") for x in sel])
            vv = _dist([x.get("velocity_limit_violation_max_rad_s") for x in sel])
            counts: dict[str, int] = {}
            for x in sel:
                for k, v in x.items():
                    if k.startswith("ticks_"):
                        counts[k[6:]] = counts.get(k[6:], 0) + int(v)
            infeasible = sum(int(x.get("infeasible_ticks") or 0) for x in sel)
            singular = sum(int(x.get("near_singular_states") or 0) for x in sel)
            agg.append({"scenario": sc, "method": m, "runs": len(sel),
                        "infeasible_ticks": infeasible, "near_singular_states": singular,
                        "success_rate": sum(bool(x["succeeded"]) for x in sel) / len(sel),
                        "tracking_after_1s_p50_m": trk[0], "tracking_after_1s_p90_m": trk[1],
                        "tracking_after_1s_max_m": trk[2], "rcm_after_1s_p50_m": rcm[0],
                        "rcm_after_1s_p90_m": rcm[1], "rcm_after_1s_max_m": rcm[2],
                        "joint_violation_max_rad": jv[2], "velocity_violation_max_rad_s": vv[2],
                        "tick_statuses": ", ".join(f"{k}: {v}" for k, v in sorted(counts.items()))})
    figs = {}
    scen = list(dict.fromkeys(a["scenario"] for a in agg))
    meths = list(dict.fromkeys(a["method"] for a in agg))
    fig, ax = new_figure(width=11, height=4.5)
    grouped_bars(ax, meths, scen, lambda m, sc: next(
        (a["success_rate"] * 100 for a in agg if a["scenario"] == sc and a["method"] == m), np.nan))
    style_axes(ax, "method", "success rate [%]", "success rate per scenario")
    figs["success rate per method and scenario"] = save_figure(fig, out / "success_rates.png")
    fig, ax = new_figure(width=11, height=4.5)
    data = [[x.get("tracking_error_max_after_1s_m") or np.nan for x in runs
             if x["method"] == m and x["scenario"] == "random_start"] for m in meths]
    ax.boxplot([np.maximum(np.asarray(d, dtype=float), 1e-12) for d in data], tick_labels=meths)
    ax.set_yscale("log")
    ax.tick_params(axis="x", rotation=30)
    style_axes(ax, "method", "max tracking error after 1 s [m]", "random starts: error distribution",
               legend=False)
    cap = "random starts: distribution of the tracking error after 1 s"
    figs[cap] = save_figure(fig, out / "random_start_errors.png")
    elapsed = time.perf_counter() - t0
    dyn_rows = [x for x in runs if str(x["scenario"]).startswith("dynamic_")]
    dyn_text = "| scenario | method | tracking max [mm] | RCM max [mm] | max abs tau [N m] | " \
               "saturated ticks | statuses |\n|---|---|---|---|---|---|---|\n" + "\n".join(
                   f"| {x['scenario']} | {x['method']} | "
                   f"{(x.get('tracking_error_max_m') or float('nan')) * 1e3:.2f} | "
                   f"{(x.get('rcm_error_max_m') or float('nan')) * 1e3:.2f} | "
                   f"{x.get('tau_abs_max_nm') or float('nan'):.1f} | {x.get('saturated_ticks')} | "
                   f"{x.get('statuses', x.get('error'))} |" for x in dyn_rows)
    sections = [("What this study does", __doc__.split("\n\n", 1)[1].strip()),
                ("Dynamic regime: disturbances (VPRNN on paper_sinusoid)", dyn_text)]
    return finish_study(
        out,
        "robustness",
        "Study: robustness",
        sections,
        rows,
        elapsed,
        what="runs",
        tables={"summary": agg, "runs": runs},
        figures=figs,
        params={
            "methods": METHODS + extra,
            "success_threshold_m": SUCCESS_M,
            "quick": args.quick,
            "scenarios": [s["scenario"] for s in scenarios(args.quick)],
            "dynamic_scenarios": DYNAMIC_SCENARIOS,
        },
    )


if __name__ == "__main__":
    sys.exit(main())
