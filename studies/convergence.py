"""Study `convergence`: how fast the neural dynamics drive delta = W z - l to zero, and when Euler fails.

Three parts, all on identical problems:

1. From random initial positions (``random_start`` with several seeds: tip and trocar off
   their targets), the error delta of the network and the task errors over time for
   ``vprnn`` (exact discrete scheme), ``vprnn-ode`` (stiff CVODES reference), ``vprnn-euler``
   (naive explicit Euler), ``znn`` (constant gain) and ``gnn`` (gradient network).
2. A beta sweep of ``vprnn`` and ``znn``: time until tracking and RCM errors settle.
3. The naive Euler integration of (29) on ``paper_sinusoid``: the **measured onset**, the
   first tick whose tracking or RCM error leaves 10x the discretisation floor
   1/2 dt max|X_dd| / k1 (``measured_onset``), beside the prediction t* = ln(2 / (beta dt))
   of DESIGN §2.5. Kept as a separate line, because it uses the predicted growth law and
   so only checks consistency: the growth-rate estimate of t* from |delta| (see
   ``failure_time``) and the time its growth becomes visible above the forced part of delta.
4. The floor's cause: ``vprnn`` (the per-tick exact scheme; the simulator holds q_dot over
   each tick, a zero-order hold) against ``vprnn-ode`` (the same law integrated
   continuously by CVODES) on ``paper_sinusoid``: their tracking and RCM errors after 1 s
   against the predicted floor. The micrometre floor is the zero-order hold's, not the
   control law's.

Run: ``rcmkit study convergence`` (``--rerun`` recomputes, ``--quick`` for a smoke run).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from toolkit.core.runfile import load_series
from toolkit.experiments.report import COLORS, new_figure, save_figure, style_axes
from toolkit.experiments.study import (
    drop_stale_rows,
    finish_study,
    run_task,
    study_dirs,
    study_parser,
)
from toolkit.experiments.sweep import run_sweep

NETWORKS = ["vprnn", "vprnn-ode", "vprnn-euler", "znn", "gnn"]
BETAS = [10.0, 100.0, 1e3, 1e4]
EULER_BETAS = [100.0, 300.0, 1e3, 3e3]
SETTLE_M = 1e-4
FLOOR_METHODS = ["vprnn", "vprnn-ode"]
ONSET_FACTOR = 10.0  # the Euler onset: the error leaves 10x the discretisation floor


def tasks(quick: bool, cache: Path) -> list[tuple[str, dict]]:
    seeds = [0, 1] if quick else [0, 1, 2, 3, 4]
    dur = 0.3 if quick else 2.0
    out = []
    for seed in seeds:
        for m in NETWORKS:
            key = f"random__{m}__seed{seed}"
            out.append((key, {"part": "random", "problem": "random_start", "method": m,
                              "duration": dur, "seed": seed,
                              "toml_changes": {"perturbation": {"seed": seed}},
                              "record": ["delta_norm"], "settle_threshold": SETTLE_M,
                              "series_path": str(cache / "series" / f"{key}.npz")}))
    for beta in (BETAS[:2] if quick else BETAS):
        for m in ("vprnn", "znn"):
            key = f"beta__{m}__{beta:g}"
            out.append((key, {"part": "beta", "problem": "random_start", "method": m,
                              "duration": dur, "beta": beta, "options": {"beta": beta},
                              "record": ["delta_norm"], "settle_threshold": SETTLE_M,
                              "series_path": str(cache / "series" / f"{key}.npz")}))
    for beta in (EULER_BETAS[2:] if quick else EULER_BETAS):
        key = f"euler__{beta:g}"
        out.append((key, {"part": "euler", "problem": "paper_sinusoid", "method": "vprnn-euler",
                          "duration": 1.0 if quick else 4.0, "beta": beta,
                          "options": {"beta": beta}, "record": ["delta_norm"],
                          "settle_threshold": SETTLE_M,
                          "series_path": str(cache / "series" / f"{key}.npz")}))
    for m in FLOOR_METHODS:
        key = f"floor__{m}"
        out.append((key, {"part": "floor", "problem": "paper_sinusoid", "method": m,
                          "duration": 1.5 if quick else 5.0, "settle_threshold": SETTLE_M,
                          "series_path": str(cache / "series" / f"{key}.npz")}))
    return out


def measured_onset(t: np.ndarray, tracking: np.ndarray, rcm: np.ndarray, floor: float,
                   factor: float = 10.0) -> float | None:
    """First time the tracking or RCM error leaves ``factor`` x ``floor`` (None: never).

    "Leaves": the first tick above the bound after the error has been within it (an
    initial transient, e.g. a slow network still converging, is not a departure).
    Non-finite errors count as above. Measured on the errors alone, with no growth model.
    """
    e = np.maximum(np.nan_to_num(tracking, nan=np.inf), np.nan_to_num(rcm, nan=np.inf))
    inside = np.nonzero(e <= factor * floor)[0]
    if not inside.size:
        return None
    k0 = int(inside[0])
    above = np.nonzero(e[k0:] > factor * floor)[0]
    return float(t[k0 + above[0]]) if above.size else None


def failure_time(t: np.ndarray, dn: np.ndarray, status: np.ndarray, linear_limit: float = 0.1) -> dict:
    """When naive Euler's |delta| grows, and the onset of instability it implies.

    ``visible_s``: first time |delta| exceeds 100x its running minimum (or is non-finite).
    The unstable mode starts from round-off at t*, so it becomes visible only once it has
    outgrown the forced part of delta (the O(dt^2) Euler defect): later than t*.
    ``onset_s``: t* measured from the growth itself. In the growth phase the per-tick ratio
    is rho_k = |delta_{k+1}| / |delta_k| = |1 - g_k| with g_k = beta exp(t_k) dt, so
    ``t_k - ln((rho_k + 1) / 2)`` estimates the time at which g = 2; the median over the
    growth phase is reported, the phase running from visibility until |delta| reaches
    ``linear_limit`` (below the saturation bounds of (28), so phi is linear there).
    """
    dn = np.where(np.isfinite(dn), dn, np.inf)
    runmin = np.minimum.accumulate(dn)
    grow = np.nonzero(dn > 100.0 * np.maximum(runmin, 1e-300))[0]
    bad = np.nonzero(status == "nan")[0]
    cands = [int(grow[0])] if grow.size else []
    if bad.size:
        cands.append(int(bad[0]))
    if not cands:
        return {"visible_s": None, "onset_s": None, "growth_ticks": 0}
    k0 = min(cands)
    ests = []
    k = k0
    while k + 1 < len(dn) and np.isfinite(dn[k + 1]) and dn[k + 1] < linear_limit:
        rho = dn[k + 1] / dn[k]
        if rho > 1.0:
            ests.append(t[k] - np.log((rho + 1.0) / 2.0))
        k += 1
    return {"visible_s": float(t[k0]), "onset_s": float(np.median(ests)) if ests else None,
            "growth_ticks": len(ests)}


def main(argv: list[str] | None = None) -> int:
    ap = study_parser("convergence", __doc__.splitlines()[0])
    args = ap.parse_args(argv)
    if args.methods:  # this study is about the networks' own error delta
        from toolkit.core.exceptions import StudyError

        raise StudyError("the convergence study measures the neural networks' delta = W z - l; "
                         "--methods applies to paper, optimality, robustness and solvers")
    out, cache = study_dirs("convergence", args)
    t0 = time.perf_counter()
    tl = tasks(args.quick, cache)
    drop_stale_rows(tl, cache)
    rows = run_sweep(tl, run_task, cache_dir=cache, jobs=args.jobs, scheduler=args.scheduler,
                     rerun=args.rerun, desc="convergence study")
    series = {r.key: load_series(r.params["series_path"])[0] for r in rows if r.ok}

    # Part 1 table and figures.
    random_rows = []
    for r in rows:
        if r.params["part"] != "random":
            continue
        rec = {"method": r.params["method"], "seed": r.params["seed"], "status": r.status}
        if r.ok:
            s, ser = r.result, series[r.key]
            dn = ser["extra_delta_norm"]
            rec.update({
                "delta_norm_start": float(dn[0]) if dn.size else None,
                "delta_norm_final": float(dn[-1]) if np.isfinite(dn[-1]) else None,
                "settle_time_tracking_s": s["settle_time_tracking_s"],
                "settle_time_rcm_s": s["settle_time_rcm_s"],
                "tracking_error_final_m": float(ser["tracking_error"][-1]),
                "rcm_error_final_m": float(ser["rcm_error"][-1]),
                "tracking_error_max_m": s["tracking_error_max_m"],
                "statuses": ", ".join(f"{k}: {v}" for k, v in s["status_counts"].items()),
                "tick_us_median": s["tick_us_median"],
            })
        else:
            rec["error"] = r.error
        random_rows.append(rec)
    figs = {}
    fig, axes = new_figure(1, 3, width=14, height=4.2)
    for c, m in zip(COLORS, NETWORKS):
        ser = series.get(f"random__{m}__seed0")
        if ser is None:
            continue
        tt = ser["t"][:-1]
        axes[0].semilogy(tt, np.maximum(ser["extra_delta_norm"], 1e-16), color=c, label=m)
        axes[1].semilogy(ser["t"], np.maximum(ser["tracking_error"], 1e-12), color=c, label=m)
        axes[2].semilogy(ser["t"], np.maximum(ser["rcm_error"], 1e-12), color=c, label=m)
    style_axes(axes[0], "time t [s]", "|delta| = |W z - l| [-]", "network error (seed 0)")
    style_axes(axes[1], "time t [s]", "tracking error [m]", "tracking (seed 0)", legend=False)
    style_axes(axes[2], "time t [s]", "RCM error [m]", "RCM (seed 0)", legend=False)
    cap = "delta and task errors from a random start (seed 0)"
    figs[cap] = save_figure(fig, out / "random_start_errors.png")

    # Part 2: beta sweep.
    beta_rows = []
    for r in rows:
        if r.params["part"] != "beta":
            continue
        rec = {"method": r.params["method"], "beta": r.params["beta"], "status": r.status}
        if r.ok:
            s = r.result
            rec.update({"settle_time_tracking_s": s["settle_time_tracking_s"],
                        "settle_time_rcm_s": s["settle_time_rcm_s"],
                        "tracking_error_max_after_1s_m": s["tracking_error_max_after_1s_m"],
                        "delta_norm_final": float(series[r.key]["extra_delta_norm"][-1])})
        beta_rows.append(rec)
    fig, ax = new_figure(width=7, height=4.2)
    for c, m in zip(COLORS, ("vprnn", "znn")):
        pts = [(b["beta"], b.get("settle_time_tracking_s")) for b in beta_rows if b["method"] == m]
        pts = [(b, s) for b, s in pts if s is not None]
        if pts:
            ax.semilogx(*zip(*pts), "o-", color=c, label=m)
    style_axes(ax, "beta [-]", "tracking settle time (< 0.1 mm) [s]", "beta sweep, random start")
    figs["beta sweep: tracking settle time"] = save_figure(fig, out / "beta_sweep.png")

    # Part 3: Euler failure time.
    from toolkit.analysis.floors import discretisation_error_floor
    from toolkit.problem import load_problem

    floor = discretisation_error_floor(load_problem("paper_sinusoid"))
    euler_rows = []
    fig, ax = new_figure(width=8, height=4.2)
    for c, r in zip(COLORS, [r for r in rows if r.params["part"] == "euler"]):
        beta = r.params["beta"]
        pr_dt = 1e-3
        predicted = math.log(2.0 / (beta * pr_dt))
        rec = {"beta": beta, "predicted_t_star_s": predicted, "status": r.status}
        if r.ok:
            ser = series[r.key]
            tt = ser["t"][:-1]
            ft = failure_time(tt, ser["extra_delta_norm"], ser["status"])
            tf = ft["onset_s"]
            mo = measured_onset(ser["t"], ser["tracking_error"], ser["rcm_error"], floor,
                                ONSET_FACTOR)
            rec.update({"measured_onset_s": mo,
                        "difference_s": None if mo is None else mo - predicted,
                        "growth_rate_onset_s": tf, "visible_growth_s": ft["visible_s"],
                        "growth_ticks": ft["growth_ticks"],
                        "statuses": ", ".join(f"{k}: {v}" for k, v in r.result["status_counts"].items()),
                        "tracking_error_max_m": r.result["tracking_error_max_m"]})
            dn = np.where(np.isfinite(ser["extra_delta_norm"]), ser["extra_delta_norm"], np.nan)
            ax.semilogy(tt, np.maximum(dn, 1e-16), color=c, label=f"beta = {beta:g}")
            if predicted > 0:
                ax.axvline(predicted, color=c, ls=":")
        euler_rows.append(rec)
    style_axes(ax, "time t [s]", "|delta| [-]",
               "vprnn-euler: |delta| (dotted: predicted t* = ln(2/(beta dt)))")
    cap = "naive Euler: delta growth vs the predicted instability time"
    figs[cap] = save_figure(fig, out / "euler_failure.png")

    summary_lines = []
    for e in euler_rows:
        if e["status"] != "ok":
            summary_lines.append(f"- beta = {e['beta']:g}: run failed ({e.get('error', '')})")
            continue
        mo = e["measured_onset_s"]
        line = (f"- beta = {e['beta']:g}: predicted t* = {e['predicted_t_star_s']:.3f} s; measured "
                + (f"onset {mo:.3f} s (first tick with an error above {ONSET_FACTOR:g}x the floor "
                   f"{floor:.3g} m)" if mo is not None else
                   f"no error above {ONSET_FACTOR:g}x the floor within the horizon"))
        summary_lines.append(line)
        gr = e.get("growth_rate_onset_s")
        summary_lines.append(
            "  - growth-rate check (uses the predicted law |1 - beta e^t dt|, so a consistency "
            "check, not a measurement): " + (f"t* from the growth of |delta| {gr:.3f} s" if gr is not None
                                                else "no growth phase in the linear region")
            + (f"; |delta| growth visible from {e['visible_growth_s']:.3f} s"
               if e.get("visible_growth_s") is not None else ""))
    floor_rows = []
    for r in rows:
        if r.params["part"] != "floor":
            continue
        rec = {"method": r.params["method"], "status": r.status, "predicted_floor_m": floor}
        if r.ok:
            rec.update({"tracking_error_max_after_1s_m": r.result["tracking_error_max_after_1s_m"],
                        "rcm_error_max_after_1s_m": r.result["rcm_error_max_after_1s_m"]})
        floor_rows.append(rec)
    fl = {f["method"]: f for f in floor_rows if f.get("tracking_error_max_after_1s_m") is not None}
    if {"vprnn", "vprnn-ode"} <= set(fl):
        a, b = fl["vprnn"], fl["vprnn-ode"]
        floor_line = (f"Tracking error max after 1 s on paper_sinusoid: vprnn (q_dot held over each "
                      f"tick) {a['tracking_error_max_after_1s_m']:.3g} m, vprnn-ode (the same "
                      f"law integrated continuously) {b['tracking_error_max_after_1s_m']:.3g} m; "
                      f"RCM {a['rcm_error_max_after_1s_m']:.3g} m vs "
                      f"{b['rcm_error_max_after_1s_m']:.3g} m; predicted floor "
                      f"1/2 dt max|X_dd| / k1 = {floor:.3g} m. The floor is the simulator's zero-order "
                      "hold of q_dot over a tick, not a property of the control law.")
    else:
        floor_line = "not computed"
    elapsed = time.perf_counter() - t0
    sections = [
        ("What this study does", __doc__.split("\n\n", 1)[1].strip()),
        ("Euler's failure time, predicted vs measured", "\n".join(summary_lines) or "no data"),
        ("The discretisation floor and its cause", floor_line),
        ("Reading the results",
         "The exact discrete scheme advances delta by its closed form, so it has no step-size "
         "limit and matches the CVODES reference; explicit Euler at the control tick follows it "
         "only while beta exp(t) dt < 2. The paper's Table I gains (beta = 1e3) cannot be run by "
         "naive Euler at 1 kHz beyond about t* = 0.69 s; the errors leave their floor later, "
         "once the unstable mode has grown out of round-off (the measured onset above). Task "
         "errors settle at the rate of the feedback (20) (k = 5), not of the network, once delta "
         "is negligible, down to the floor set by the zero-order hold of q_dot over a tick."),
    ]
    return finish_study(
        out,
        "convergence",
        "Study: convergence of the neural dynamics",
        sections,
        rows,
        elapsed,
        what="runs",
        tables={
            "random_start": random_rows,
            "beta_sweep": beta_rows,
            "euler_failure": euler_rows,
            "floor": floor_rows,
        },
        figures=figs,
        params={
            "networks": NETWORKS,
            "betas": BETAS,
            "euler_betas": EULER_BETAS,
            "settle_threshold_m": SETTLE_M,
            "onset_factor": ONSET_FACTOR,
            "discretisation_floor_m": floor,
            "quick": args.quick,
        },
    )


if __name__ == "__main__":
    sys.exit(main())
