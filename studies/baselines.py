"""Study `baselines`: the baselines' free settings swept, so the claims use each at its best.

* ``rnn-jin-rcm``: Table I's RNN row has no RCM task, so no h3 (RCM weight) and no k2
  (RCM feedback gain). The study sweeps ``params.rnn.h3`` over ``H3`` and
  ``params.rnn.k2`` over ``K2`` (everything else the RNN row: h0 = h1 = 0.01, h2 = 1,
  k1 = 5, beta = 1e3, lambda = 0.5). The cost of a run grows with h3 (the RK4 sub-step is
  bounded by 2 / |P|_F, so h3 = 100 takes ~50 s of compute per 5 s run and h3 = 1000 ~10x
  that): the grid stops at 100. The best setting is the one with the smallest worse
  error (max of tracking and RCM error after 1 s); ties within 1 % go to the smaller
  settle time. It is :data:`toolkit.experiments.study.RNN_RCM_WEIGHTS`, used by the ``paper`` and
  ``pareto`` studies; this report is its evidence.
* ``gnn``: ``dz/dt = -gamma W^T (W z - l)``: its slowest mode decays at
  gamma sigma_min(W)^2, and sigma_min(W) ~ 1e-4 here. The study sweeps gamma over ``GAMMAS``
  (Table I's beta = 1e3 up to 1e11) and the default ``gamma = "auto"`` (gnn_rate / (sigma_min^2
  dt), the slowest mode decaying e^-5 per tick), which the other studies use.

Problem ``paper_sinusoid`` over ``DURATION`` = 5 s; errors are also given in units of the
discretisation floor 1/2 dt max|X_dd| / k1 (:func:`toolkit.analysis.floors.discretisation_error_floor`).

Run: ``rcmkit study baselines`` (``--rerun`` recomputes, ``--quick`` for a smoke run).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from toolkit.analysis.floors import discretisation_error_floor
from toolkit.experiments.report import COLORS, new_figure, save_figure, style_axes
from toolkit.experiments.study import (
    RNN_RCM_WEIGHTS,
    finish_study,
    run_task,
    study_dirs,
    study_parser,
)
from toolkit.experiments.sweep import run_sweep

PROBLEM = "paper_sinusoid"
DURATION = 5.0
H3 = (0.1, 1.0, 10.0, 100.0)
K2 = (5.0, 20.0, 50.0)
GAMMAS: tuple[float | str, ...] = (1e3, 1e5, 1e7, 1e9, 1e11, "auto")
SETTLE_M = 1e-4


def tasks(quick: bool) -> list[tuple[str, dict]]:
    dur = 0.5 if quick else DURATION
    h3s, k2s = ((1.0, 100.0), (5.0,)) if quick else (H3, K2)
    gammas = (1e3, "auto") if quick else GAMMAS
    out = []
    for h3 in h3s:
        for k2 in k2s:
            out.append((f"rnn-jin-rcm__h3={h3:g}__k2={k2:g}",
                        {"problem": PROBLEM, "method": "rnn-jin-rcm", "duration": dur,
                         "settle_threshold": SETTLE_M,
                         "overrides": {"params.rnn.h3": h3, "params.rnn.k2": k2}}))
    for g in gammas:
        out.append((f"gnn__gamma={g if isinstance(g, str) else f'{g:g}'}",
                    {"problem": PROBLEM, "method": "gnn", "duration": dur,
                     "settle_threshold": SETTLE_M, "options": {"gamma": g}}))
    return out


def _errs(res: dict) -> tuple[float, float]:
    trk = res["tracking_error_max_after_1s_m"]
    rcm = res["rcm_error_max_after_1s_m"]
    if trk is None:
        trk, rcm = res["tracking_error_max_m"], res["rcm_error_max_m"]
    return float(trk), float(rcm)


def table(rows: list, floor: float) -> list[dict]:
    recs = []
    for r in rows:
        p = r.params
        rec: dict = {"method": p["method"], "status": r.status}
        if p["method"] == "rnn-jin-rcm":
            rec.update({"h3": p["overrides"]["params.rnn.h3"], "k2": p["overrides"]["params.rnn.k2"]})
        else:
            rec["gamma"] = str(p["options"]["gamma"])
        if r.ok:
            trk, rcm = _errs(r.result)
            st = [r.result["settle_time_tracking_s"], r.result["settle_time_rcm_s"]]
            rec.update({"tracking_after_1s_m": trk, "rcm_after_1s_m": rcm,
                        "worse_error_floors": max(trk, rcm) / floor,
                        "settle_s": None if None in st else max(st),
                        "mu_mean": r.result["manipulability_mean"]})
        else:
            rec["error"] = r.error
        recs.append(rec)
    return recs


def best_rnn(recs: list[dict]) -> dict | None:
    """The rnn-jin-rcm setting with the smallest worse error (1 % ties: faster settling)."""
    cand = [r for r in recs if r["method"] == "rnn-jin-rcm" and r["status"] == "ok"]
    if not cand:
        return None
    e_best = min(r["worse_error_floors"] for r in cand)
    near = [r for r in cand if r["worse_error_floors"] <= 1.01 * e_best]
    return min(near, key=lambda r: (np.inf if r["settle_s"] is None else r["settle_s"],
                                    r["worse_error_floors"]))


def main(argv: list[str] | None = None) -> int:
    from toolkit.problem import load_problem

    ap = study_parser("baselines", __doc__.splitlines()[0])
    args = ap.parse_args(argv)
    out, cache = study_dirs("baselines", args)
    t0 = time.perf_counter()
    rows = run_sweep(tasks(args.quick), run_task, cache_dir=cache, jobs=args.jobs,
                     scheduler=args.scheduler, rerun=args.rerun, desc="baselines study")
    floor = discretisation_error_floor(load_problem(PROBLEM))
    recs = table(rows, floor)
    best = best_rnn(recs)
    used = {"h3": RNN_RCM_WEIGHTS["params.rnn.h3"], "k2": RNN_RCM_WEIGHTS["params.rnn.k2"]}
    if best is None:
        best_line = "no rnn-jin-rcm run succeeded"
    else:
        agree = best["h3"] == used["h3"] and best["k2"] == used["k2"]
        best_line = (f"best rnn-jin-rcm setting: h3 = {best['h3']:g}, k2 = {best['k2']:g} (worse error "
                     f"{best['worse_error_floors']:.3g} floors, settles in {best['settle_s']} s). "
                     f"Used by the other studies (toolkit.experiments.study.RNN_RCM_WEIGHTS): "
                     f"h3 = {used['h3']:g}, "
                     f"k2 = {used['k2']:g} - " + ("the same." if agree else
                                                   "DIFFERENT: update RNN_RCM_WEIGHTS."))
    gnn = [r for r in recs if r["method"] == "gnn" and r["status"] == "ok"]
    gnn_line = "; ".join(f"gamma {r['gamma']}: worse error {r['worse_error_floors']:.3g} floors"
                         for r in gnn)
    figs = {}
    rnn = [r for r in recs if r["method"] == "rnn-jin-rcm" and r["status"] == "ok"]
    if rnn:
        fig, ax = new_figure(width=8, height=4.2)
        for c, k2 in zip(COLORS, sorted({r["k2"] for r in rnn})):
            pts = sorted((r for r in rnn if r["k2"] == k2), key=lambda r: r["h3"])
            ax.plot([r["h3"] for r in pts], [r["worse_error_floors"] for r in pts], "-o",
                    color=c, label=f"k2 = {k2:g}")
        ax.set_xscale("log")
        style_axes(ax, "h3 (RCM weight)", "max(tracking, RCM) error after 1 s [floors]",
                   "rnn-jin-rcm sensitivity (paper_sinusoid)", logy=True)
        figs["rnn-jin-rcm: worse error vs h3 and k2"] = save_figure(fig, out / "rnn_jin_rcm.png")
    elapsed = time.perf_counter() - t0
    sections = [("What this study does", __doc__.split("\n\n", 1)[1].strip()),
                ("Result", f"- {best_line}\n- gnn: {gnn_line}\n- 1 floor = {floor:.3g} m")]
    return finish_study(
        out,
        "baselines",
        "Study: baseline settings (rnn-jin-rcm h3/k2, gnn gamma)",
        sections,
        rows,
        elapsed,
        what="runs",
        tables={"baselines": recs},
        figures=figs,
        params={
            "problem": PROBLEM,
            "duration_s": 0.5 if args.quick else DURATION,
            "h3": list(H3),
            "k2": list(K2),
            "gammas": [str(g) for g in GAMMAS],
            "quick": args.quick,
        },
    )


if __name__ == "__main__":
    sys.exit(main())
