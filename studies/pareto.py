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
1 s in units of their discretisation floors: the zero-order-hold floors
1/2 dt |a_tip - X_dd| / k1 and 1/2 dt |a_rcm| / k2 along the trajectory optimum's motion
(``toolkit.analysis.floors.reference_error_floors``, one yardstick per problem for every method; the path-only
1/2 dt max|X_dd| / k1 beside them). A gap counts only when both errors stay within 3 of
their floors (``toolkit.analysis.gaps.gap_feasibility``). Methods are compared at **matched gain**
(the same r) and at **matched accuracy** (the smallest gap each method reaches while
within 3 floors). ``rnn-jin`` (no RCM task) and ``gnn``/``znn`` are left
out: the first is never feasible, ``znn`` is ``vprnn`` with a constant gain (identical
answers at the tick instants once delta has vanished).

**Regimes** (``REGIMES``). *Kinematic*: the closed loop integrates q_dot exactly, on both
problems. *Dynamic* (the paper's regime, DESIGN §9): on ``paper_sinusoid`` only
(``DYNAMIC_PROBLEMS``), with the incision spring of the ``paper`` study and of the shipped
``paper_sinusoid_dynamic`` (``INCISION_N_M`` = 1000 N/m) -- the surgical situation the paper's
bounds are about, and the set-up on which the ``paper`` study judges the claims. Each
method's integrated command q_ref is the reference of the Table I (halved) compliance
controller on the rigid-body LWR4+; the gap and the errors are those of the plant's true q.
Same horizon and trajectory optimum as the kinematic rows (the problem is the same; only the
execution differs).

**Feasibility rule in the dynamic regime.** The discretisation floors (micrometres) are a
property of the kinematic loop (a zero-order hold of q_dot); the plant's
errors are the compliance controller's (millimetres: K_X = 3000 N/m against the arm's
inertial and incision forces), so a floor multiple would exclude every dynamic run and say
nothing about the method. A dynamic run counts when (a) its **plan** q_ref -- the integral of
the method's commands, a kinematic loop of its own (the method sees q_ref: feedback
``reference``) -- keeps the strict kinematic rule (both errors after 1 s within 3 floors), so a
method cannot buy manipulability by leaving the tasks, and (b) the **executed** motion keeps
the paper's own bounds, tracking within 5 mm and RCM within 15 mm after 1 s
(``PAPER_BOUNDS_M``). The table gives both violations beside every gap: ``violation_floors``
(of the plan, in floors) and ``violation_paper_bounds`` (max(tracking/5 mm, RCM/15 mm) of the
plant; at most 1 passes).

Run: ``rcmkit study pareto`` (``--rerun`` recomputes, ``--quick`` for a smoke run, ``--regime
kinematic|dynamic`` for one regime only).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from toolkit.analysis.floors import ZohErrorFloors, discretisation_error_floor, reference_error_floors
from toolkit.analysis.gaps import gap_feasibility, optimality_gap
from toolkit.core.runfile import load_series
from toolkit.experiments.report import COLORS, new_figure, save_figure, style_axes
from toolkit.experiments.study import (
    RNN_RCM_WEIGHTS,
    drop_stale_rows,
    finish_study,
    start_manipulability,
    study_dirs,
    study_parser,
    sweep_task,
)
from toolkit.experiments.sweep import run_sweep

PROBLEMS = ["paper_sinusoid", "circle"]
METHODS = ["vprnn", "vprnn-bounded", "proxqp-warm", "qp-daqp", "nullspace", "rnn-jin-rcm"]
RATIOS = (0.0, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)
TABLE_I_RATIO = 1e-2  # Table I VPRNN row: h0 / h1 = 0.1 / 10
DURATION = 5.0
GRID_DT = 0.01
REGIMES = ("kinematic", "dynamic")
DYNAMIC_PROBLEMS = ["paper_sinusoid"]
INCISION_N_M = 1000.0  # [N/m] the paper study's / paper_sinusoid_dynamic's incision spring
PAPER_BOUNDS_M = (5e-3, 15e-3)  # the paper: tracking within 5 mm, RCM within 15 mm
DYN = "__dynamic"  # key suffix of the dynamic-regime rows
RNN_RCM = RNN_RCM_WEIGHTS  # rnn-jin-rcm's h3, k2: the best of the baselines study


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


def tasks(quick: bool, cache: Path, regimes: tuple[str, ...] = REGIMES) -> list[tuple[str, dict]]:
    """The sweep's tasks: one reference per problem, then problem x regime x method x ratio."""
    from toolkit.problem import load_problem

    probs = PROBLEMS[:1] if quick else PROBLEMS
    ratios = (0.0, 1e-2, 10.0) if quick else RATIOS
    methods = METHODS[:1] + ["nullspace"] if quick else METHODS
    dur = 0.5 if quick else DURATION
    out = []
    for prob in probs:
        if not any(g == "kinematic" or prob in DYNAMIC_PROBLEMS for g in regimes):
            continue  # no run of this problem in the chosen regimes
        pr = load_problem(prob)
        mu0 = start_manipulability(prob)
        key = f"{prob}__reference"
        out.append((key, {"task": "reference", "problem": prob, "duration": dur,
                          "grid_dt": GRID_DT, "series_path": str(cache / "series" / f"{key}.npz")}))
        for regime in regimes:
            if regime == "dynamic" and prob not in DYNAMIC_PROBLEMS:
                continue
            for m in methods:
                for r in ratios:
                    ov, opts, _ = gain_setting(m, r, mu0, pr.qp_params.h1, pr.rnn_params.h1)
                    key = f"{prob}__{m}__r={r:g}" + ("" if regime == "kinematic" else DYN)
                    p = {"task": "run", "problem": prob, "method": m, "duration": dur,
                         "ratio": r, "overrides": ov, "options": opts,
                         "series_path": str(cache / "series" / f"{key}.npz")}
                    if regime == "dynamic":
                        p.update({"regime": "dynamic",
                                  "dynamics": {"disturbances": {"incision_stiffness": INCISION_N_M}}})
                    out.append((key, p))
    return out


def _after_1s(t: np.ndarray, err: np.ndarray) -> float:
    """Max of ``err`` over t >= 1 s (the whole run when it is shorter than 1 s)."""
    sel = t >= 1.0 - 1e-9
    return float(np.max(err[sel] if np.any(sel) else err))


def regime_of(row) -> str:  # noqa: ANN001 - SweepRow
    """A run row's regime (kinematic unless its params say dynamic)."""
    return str(row.params.get("regime") or "kinematic")


def dynamic_feasibility(plan_trk: float, plan_rcm: float, trk: float, rcm: float,
                        floor: float | ZohErrorFloors,
                        multiple: float) -> dict:
    """The dynamic regime's rule (module docstring): plan within ``multiple`` floors after 1 s
    and the plant within the paper's 5 mm / 15 mm after 1 s."""
    plan = gap_feasibility(plan_trk, plan_rcm, floor, multiple)
    paper = max(trk / PAPER_BOUNDS_M[0], rcm / PAPER_BOUNDS_M[1])
    return {"feasible": bool(plan["feasible"] and paper <= 1.0),
            "violation_floors": plan["violation_floors"], "violation_paper_bounds": paper}


def analyse(rows: list, probs: list[str]) -> list[dict]:
    """One record per run: regime, gain, gap, errors after 1 s, floors, feasibility."""
    from toolkit.analysis.gaps import FEASIBLE_ERROR_FLOOR_MULTIPLE
    from toolkit.problem import load_problem

    by = {r.key: r for r in rows}
    recs = []
    for prob in probs:
        rr = by.get(f"{prob}__reference")
        if rr is None or not rr.ok:
            continue
        ref = load_series(rr.params["series_path"])[0]
        pr = load_problem(prob)
        path_floor = discretisation_error_floor(pr)
        # errors after 1 s against floors after 1 s; a quick run shorter than that compares
        # whole-run errors with whole-run floors
        floors = reference_error_floors(pr, ref, after=1.0 if ref["t"][-1] >= 1.0 else 0.0)
        mu0 = start_manipulability(prob)
        for r in rows:
            if r.params.get("task") != "run" or r.params["problem"] != prob:
                continue
            m, ratio, regime = r.params["method"], float(r.params["ratio"]), regime_of(r)
            _, _, own = gain_setting(m, ratio, mu0, pr.qp_params.h1, pr.rnn_params.h1)
            rec = {"problem": prob, "regime": regime, "method": m, "ratio_r": ratio,
                   "gain": ", ".join(f"{k}={v:.4g}" for k, v in own.items()), "status": r.status}
            if not r.ok:
                rec["error"] = r.error
                recs.append(rec)
                continue
            res = r.result
            series = load_series(r.params["series_path"])[0]
            trk = res["tracking_error_max_after_1s_m"]
            rcm = res["rcm_error_max_after_1s_m"]
            if trk is None:  # horizon shorter than 1 s (quick runs)
                trk, rcm = res["tracking_error_max_m"], res["rcm_error_max_m"]
            g = optimality_gap(series, ref)
            pg = g
            if regime == "dynamic":
                pg = optimality_gap({"t": series["t"], "manipulability": series["manipulability_plan"]}, ref)
                ptrk = _after_1s(series["t"], series["tracking_error_plan"])
                prcm = _after_1s(series["t"], series["rcm_error_plan"])
                fz = dynamic_feasibility(ptrk, prcm, trk, rcm, floors, FEASIBLE_ERROR_FLOOR_MULTIPLE)
                rule = (f"plan within {FEASIBLE_ERROR_FLOOR_MULTIPLE:g} floors and plant within "
                        f"{PAPER_BOUNDS_M[0] * 1e3:g} mm / {PAPER_BOUNDS_M[1] * 1e3:g} mm after 1 s")
            else:
                ptrk, prcm = trk, rcm  # the kinematic run is its own plan
                fz = gap_feasibility(trk, rcm, floors)
                fz["violation_paper_bounds"] = max(trk / PAPER_BOUNDS_M[0], rcm / PAPER_BOUNDS_M[1])
                rule = f"within {FEASIBLE_ERROR_FLOOR_MULTIPLE:g} floors after 1 s"
            rec.update({"gap_mean_pct": 100 * g["mean"], "gap_max_pct": 100 * g["max"],
                        "plan_gap_mean_pct": 100 * pg["mean"],
                        "tracking_after_1s_m": trk, "rcm_after_1s_m": rcm,
                        "plan_tracking_after_1s_m": ptrk, "plan_rcm_after_1s_m": prcm,
                        "tracking_floor_m": floors.tracking, "rcm_floor_m": floors.rcm,
                        "path_floor_m": path_floor, "violation_floors": fz["violation_floors"],
                        "violation_paper_bounds": fz["violation_paper_bounds"],
                        "feasible": fz["feasible"], "rule": rule,
                        "mu_mean": res["manipulability_mean"],
                        "mu_star_mean": rr.result["manipulability_mean"],
                        "joint_limit_violation_max_rad": res["joint_limit_violation_max_rad"],
                        "tau_abs_max_nm": res.get("tau_abs_max_nm"),
                        "saturated_ticks": res.get("saturated_ticks"),
                        "incision_force_max_n": res.get("incision_force_max"),
                        "statuses": ", ".join(f"{k}: {v}" for k, v in res["status_counts"].items())})
            recs.append(rec)
    return recs


def _groups(recs: list[dict]) -> list[tuple[str, str]]:
    """(problem, regime) pairs present in ``recs``, kinematic first."""
    keys = {(r["problem"], r["regime"]) for r in recs}
    return sorted(keys, key=lambda k: (PROBLEMS.index(k[0]) if k[0] in PROBLEMS else 99,
                                       REGIMES.index(k[1])))


def matched_tables(recs: list[dict]) -> tuple[list[dict], list[dict]]:
    """(matched gain at Table I's r, matched accuracy: best feasible gap per method), per regime."""
    ok = [r for r in recs if r.get("status") == "ok"]
    gain = [r for r in ok if r["ratio_r"] == TABLE_I_RATIO]
    acc = []
    for prob, regime in _groups(ok):
        for m in METHODS:
            cand = [r for r in ok
                    if r["problem"] == prob and r["regime"] == regime and r["method"] == m]
            if not cand:
                continue
            feas = [r for r in cand if r["feasible"]]
            row = {"problem": prob, "regime": regime, "method": m}
            if feas:
                b = min(feas, key=lambda r: r["gap_mean_pct"])
                row.update({"best_feasible_gap_mean_pct": b["gap_mean_pct"], "at_ratio_r": b["ratio_r"],
                            "gain": b["gain"]})
            else:
                b = min(cand, key=lambda r: r["violation_floors"] or np.inf)
                row.update({"best_feasible_gap_mean_pct": None, "at_ratio_r": None,
                            "gain": "no feasible run"})
            row.update({"violation_floors": b["violation_floors"],
                        "violation_paper_bounds": b["violation_paper_bounds"],
                        "tracking_after_1s_m": b["tracking_after_1s_m"],
                        "rcm_after_1s_m": b["rcm_after_1s_m"],
                        "feasible_runs": f"{len(feas)} of {len(cand)}", "rule": b["rule"]})
            acc.append(row)
    return gain, acc


def figures(recs: list[dict], out: Path, multiple: float) -> dict[str, Path]:
    """One figure per (problem, regime): gap vs tracking and vs RCM error, one curve per method.

    Kinematic: errors in floors, the bound at ``multiple`` floors. Dynamic: the plant's errors
    in mm with the paper's bounds; hollow markers are runs whose plan leaves the floor rule.
    """
    figs = {}
    for prob, regime in _groups(recs):
        dyn = regime == "dynamic"
        fig, axes = new_figure(1, 2, width=13, height=4.6)
        for c, m in zip(COLORS, METHODS):
            pts = sorted((r for r in recs if r["problem"] == prob and r["regime"] == regime
                          and r["method"] == m and r.get("status") == "ok"), key=lambda r: r["ratio_r"])
            if not pts:
                continue
            for ax, key in zip(axes, ("tracking_after_1s_m", "rcm_after_1s_m")):
                fkey = "tracking_floor_m" if key.startswith("tracking") else "rcm_floor_m"
                x = np.array([r[key] * 1e3 if dyn else r[key] / r[fkey] for r in pts])
                y = np.array([r["gap_mean_pct"] for r in pts])
                ax.plot(x, y, "-", color=c, lw=1.0, label=m)
                plan_ok = np.array([(r["violation_floors"] or np.inf) <= multiple for r in pts])
                ax.plot(x[plan_ok], y[plan_ok], "o", color=c, ms=4)
                ax.plot(x[~plan_ok], y[~plan_ok], "o", color=c, ms=4, mfc="none")
                for r, xi, yi in zip(pts, x, y):
                    if r["ratio_r"] in (0.0, TABLE_I_RATIO, 100.0):
                        ax.annotate(f"r={r['ratio_r']:g}", (xi, yi), fontsize=6, color=c,
                                    xytext=(3, 3), textcoords="offset points")
        for ax, what, bound in zip(axes, ("tracking", "RCM"), PAPER_BOUNDS_M):
            if dyn:
                ax.axvline(bound * 1e3, color="grey", ls=":", label=f"paper's bound ({bound * 1e3:g} mm)")
                xl = f"plant's {what} error max after 1 s [mm] (hollow: plan beyond {multiple:g} floors)"
            else:
                ax.axvline(multiple, color="grey", ls=":", label=f"feasibility bound ({multiple:g} floors)")
                xl = f"{what} error max after 1 s [its zero-order-hold floors]"
            if not dyn:  # floors span decades; the plant's mm do not
                ax.set_xscale("log")
            style_axes(ax, xl, "mean optimality gap (mu* - mu)/mu* [%]",
                       f"gap vs {what} error ({prob}, {regime})", legend=True)
        name = f"pareto_{prob}" + ("" if regime == "kinematic" else f"_{regime}")
        figs[f"Pareto fronts: gap vs tracking and RCM error ({prob}, {regime} regime)"] = save_figure(
            fig, out / f"{name}.png")
    return figs


def summary_text(gain: list[dict], acc: list[dict]) -> str:
    """Matched gain and matched accuracy, one pair of lines per (problem, regime)."""
    lines = []
    for prob, regime in _groups(gain):
        dyn = regime == "dynamic"
        g = sorted((r for r in gain if r["problem"] == prob and r["regime"] == regime),
                   key=lambda r: r["gap_mean_pct"])

        def viol(r: dict, dyn: bool = dyn) -> str:
            v = f"{r['violation_floors']:.2g} floors" if r["violation_floors"] is not None else "no data"
            if dyn:
                v = (f"plant {r['tracking_after_1s_m'] * 1e3:.2f} / {r['rcm_after_1s_m'] * 1e3:.2f} mm, "
                     f"plan {v}")
            return v

        lines.append(f"- {prob}, {regime} regime, matched gain r = {TABLE_I_RATIO:g}: " + "; ".join(
            f"{r['method']} {r['gap_mean_pct']:.3f} % ({viol(r)}"
            f"{'' if r['feasible'] else ', infeasible'})" for r in g))
        a = [r for r in acc if r["problem"] == prob and r["regime"] == regime]
        rule = "plan within 3 floors, plant within 5 / 15 mm" if dyn else "within 3 floors"
        lines.append(f"- {prob}, {regime} regime, matched accuracy ({rule}), best gap: " + "; ".join(
            f"{r['method']} " + (f"{r['best_feasible_gap_mean_pct']:.3g} % at r = {r['at_ratio_r']:g}"
                                 if r["best_feasible_gap_mean_pct"] is not None
                                 else f"never feasible (closest: {viol(r)})")
            for r in a))
    return "\n".join(lines) if lines else "no results"


def main(argv: list[str] | None = None) -> int:
    from toolkit.analysis.gaps import FEASIBLE_ERROR_FLOOR_MULTIPLE

    ap = study_parser("pareto", __doc__.splitlines()[0])
    args = ap.parse_args(argv)
    out, cache = study_dirs("pareto", args)
    t0 = time.perf_counter()
    regimes = (args.regime,) if args.regime else REGIMES
    tl = tasks(args.quick, cache, regimes)
    drop_stale_rows(tl, cache)
    rows = run_sweep(tl, sweep_task, cache_dir=cache, jobs=args.jobs, scheduler=args.scheduler,
                     rerun=args.rerun, desc="pareto study")
    probs = [p for p in PROBLEMS if any(r.params["problem"] == p for r in rows)]
    recs = analyse(rows, probs)
    gain, acc = matched_tables(recs)
    figs = figures(recs, out, FEASIBLE_ERROR_FLOOR_MULTIPLE)
    elapsed = time.perf_counter() - t0
    sections = [
        ("What this study does", __doc__.split("\n\n", 1)[1].strip()),
        ("Matched gain and matched accuracy", summary_text(gain, acc)),
        ("How to read it",
         "Each curve is one method, its points the T3 gains r of the grid. Kinematic figures: "
         "errors in floors (each task's zero-order-hold floor along the trajectory optimum, "
         "micrometres; ``tracking_floor_m``, ``rcm_floor_m`` in the table); points right of "
         f"the dotted line leave the equality tasks by more than {FEASIBLE_ERROR_FLOOR_MULTIPLE:g} floors "
         "and their gaps do not count. Dynamic figures: the plant's errors in mm with the "
         "paper's 5 mm / 15 mm as dotted lines; a hollow marker is a run whose plan (the "
         f"integrated command) leaves the {FEASIBLE_ERROR_FLOOR_MULTIPLE:g}-floor rule, and its gap does "
         "not count either. A larger r moves further along the null space towards the optimum "
         "until the joint-limit box or the tick's discretisation stops it; in the dynamic regime "
         "the faster null-space motion is also what the compliance controller has to execute."),
    ]
    return finish_study(
        out,
        "pareto",
        "Study: Pareto fronts of the T3 gain (gap to the optimum vs accuracy)",
        sections,
        rows,
        elapsed,
        what="tasks",
        tables={"pareto": recs, "matched_gain": gain, "matched_accuracy": acc},
        figures=figs,
        params={
            "problems": probs,
            "methods": METHODS,
            "ratios": list(RATIOS),
            "duration_s": 0.5 if args.quick else DURATION,
            "grid_dt_s": GRID_DT,
            "feasible_floor_multiple": FEASIBLE_ERROR_FLOOR_MULTIPLE,
            "rnn_rcm_weights": RNN_RCM,
            "regimes": list(regimes),
            "dynamic_problems": DYNAMIC_PROBLEMS,
            "incision_stiffness_n_m": INCISION_N_M,
            "paper_bounds_m": list(PAPER_BOUNDS_M),
            "quick": args.quick,
        },
    )


if __name__ == "__main__":
    sys.exit(main())
