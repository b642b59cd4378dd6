"""Study `paper`: the paper's Figs. 4-8 on rcmkit's problems, and its claims checked.

For VPRNN, the RNN of Jin et al. (with and without the RCM task), the null-space
controller (its manipulability gain matched to the QP's, ``k0 = (h0/h1) / mu(q0)``: the
paper gives none) and the best QP solver (``proxqp-warm``: the persistent warm-started ProxSuite
QP, which reaches the same optimum as every high-accuracy QP solver and is the fastest of
them), on the same problems: tip path vs desired (Fig. 4), tracking error |E_end|(t)
(Fig. 5), RCM error |E_rcm|(t) (Fig. 6), manipulability mu(t) (Fig. 7), VPRNN joint angles
(Fig. 8), an animation, and a table of the paper's claims with a verdict of
:mod:`toolkit.analysis.verdicts` (reproduced, not reproduced, refuted, tie, no evidence, or
conditional with its condition) and the evidence.

Both regimes run. The **kinematic** regime integrates each method's q̇ exactly (the ideal
reference: methods solving the same tick QP tie there by construction). The **dynamic**
regime is the paper's: the method's integrated command is the reference of the torque-level
hierarchical compliance controller (Table I's gains, gravity compensation,
dynamically consistent projectors) on the rigid-body LWR4+ (``toolkit.sim.dynamics``), with an
incision spring of 1000 N/m at the trocar (the abdominal wall's order of magnitude) so the
incision force is reported. The claims table is judged in the dynamic regime; the kinematic
verdicts are given beside it as the ideal reference. Dynamic runs: every method on
``paper_sinusoid`` (the full 20 s), ``circle`` and ``random_start`` (the first 10 s). VPRNN
also runs ``paper_sinusoid`` under the parts of the experiment the paper leaves open (with and
without the incision spring; with and without a feed-forward of the reference's dynamics in
the controller), to show on which of them its 5 mm / 15 mm bounds depend.

Run: ``rcmkit study paper`` (or ``python studies/paper.py``); ``--rerun`` recomputes.
"""

from __future__ import annotations

import sys
import time
from itertools import cycle
from pathlib import Path

import numpy as np

from toolkit.analysis.floors import ZohErrorFloors
from toolkit.core.runfile import load_series
from toolkit.experiments.report import COLORS, new_figure, save_figure, style_axes
from toolkit.experiments.study import (
    RNN_RCM_WEIGHTS,
    drop_stale_rows,
    extra_methods,
    finish_study,
    matched_nullspace_k0,
    run_task,
    settle_time,
    study_dirs,
    study_parser,
)
from toolkit.experiments.sweep import run_sweep

METHODS = ["vprnn", "rnn-jin", "rnn-jin-rcm", "nullspace", "proxqp-warm"]
LABELS = {
    "vprnn": "VPRNN (exact scheme)",
    "rnn-jin": "RNN, Jin et al. (no RCM task)",
    "rnn-jin-rcm": "RNN, Jin et al. + RCM",
    "nullspace": "null-space (task priority)",
    "proxqp-warm": "QP: ProxQP warm-started",
}
PROBLEMS = ["paper_sinusoid", "circle", "figure_eight", "butterfly", "recorded_suture", "random_start"]
MAIN = "paper_sinusoid"
TRACK_OK_M = 5e-3  # the paper: tracking errors within 5 mm
RCM_OK_M = 15e-3  # the paper: RCM errors within 15 mm
SETTLE_M = 1e-4  # the run summaries' settle figure: error stays below 0.1 mm
#: The convergence claim's threshold is relative to each regime's error floor: a method has
#: settled once its error stays within SETTLE_FLOOR_MULTIPLE times the smallest error any method
#: holds over the last half of its random-start run (the regime's steady error level: the
#: zero-order-hold floor in the kinematic loop, the compliance controller's in the dynamic one).
SETTLE_FLOOR_MULTIPLE = 3.0
DYN_PROBLEMS = ["paper_sinusoid", "circle", "random_start"]
DYN_DURATION = {"circle": 10.0, "random_start": 10.0}  # [s]; paper_sinusoid: its full 20 s
INCISION_N_M = 1000.0  # [N/m] incision spring of the dynamic runs
DYN = "__dynamic"  # key suffix of the dynamic-regime rows
#: The controller assumptions the paper does not state, varied for VPRNN on MAIN (full 20 s):
#: (incision spring [N/m], feed-forward of the reference's dynamics, see toolkit.sim.dynamics.controller)
CONTROLLER_VARIANTS = [(0.0, "none"), (0.0, "rigid-body"), (0.0, "rigid-body+friction"),
                       (INCISION_N_M, "none"), (INCISION_N_M, "rigid-body")]
VARIANT = "__controller_"  # key infix of the controller-assumption rows
#: Uncertainty bands (toolkit.experiments.uncertainty), on the paper's own experiment (with its
#: incision), seeded: BAND_SAMPLES samples per method with the controller's masses within
#: ±10 %; the ±5 % family is the subset of those samples within ±5 % (uniform on ±10 %
#: restricted to ±5 % is uniform on ±5 %). The methods with the RCM task (rnn-jin has none:
#: its RCM error is not bounded by design, as the single runs show).
BAND_PROBLEM = "paper_sinusoid_dynamic"
BAND_SAMPLES = 100
BAND_METHODS = ["vprnn", "rnn-jin-rcm", "nullspace", "proxqp-warm"]
BAND_SEED = 0
NO_FLOORS = ZohErrorFloors(tracking=0.0, rcm=0.0)


def tasks(quick: bool, cache: Path, extra: list[str] | None = None) -> list[tuple[str, dict]]:
    out = []
    probs = PROBLEMS[:1] + ["random_start"] if quick else PROBLEMS
    for prob in probs:
        for m in METHODS + list(extra or []):  # extra: --methods, in tables and figures
            key = f"{prob}__{m}"
            params = {"problem": prob, "method": m, "settle_threshold": SETTLE_M,
                      "series_path": str(cache / "series" / f"{key}.npz")}
            if m == "rnn-jin-rcm":  # its RCM weights: the best of the baselines study
                params["overrides"] = dict(RNN_RCM_WEIGHTS)
            if m == "nullspace":  # the paper gives no k0: matched to the QP's T3 gain
                params["options"] = {"k0": matched_nullspace_k0(prob)}
            if quick:
                params["duration"] = 0.3
            out.append((key, params))
    for prob in (DYN_PROBLEMS[:1] + ["random_start"] if quick else DYN_PROBLEMS):
        for m in METHODS:
            key = f"{prob}__{m}{DYN}"
            params = {"problem": prob, "method": m, "settle_threshold": SETTLE_M,
                      "regime": "dynamic",
                      "dynamics": {"disturbances": {"incision_stiffness": INCISION_N_M}},
                      "series_path": str(cache / "series" / f"{key}.npz")}
            if m == "nullspace":
                params["options"] = {"k0": matched_nullspace_k0(prob)}
            if quick:
                params["duration"] = 0.3
            elif prob in DYN_DURATION:
                params["duration"] = DYN_DURATION[prob]
            out.append((key, params))
    for k_inc, ff in CONTROLLER_VARIANTS[:2] if quick else CONTROLLER_VARIANTS:
        key = f"{MAIN}__vprnn{VARIANT}{k_inc:g}_{ff}"
        params = {"problem": MAIN, "method": "vprnn", "regime": "dynamic",
                  "dynamics": {"feedforward": ff, "disturbances": {"incision_stiffness": k_inc}},
                  "variant": {"incision_stiffness_n_m": k_inc, "feedforward": ff}}
        if quick:
            params["duration"] = 0.3
        out.append((key, params))
    return out


def variant_rows(table: list[dict]) -> str:
    """Markdown rows of the controller-assumption runs (VPRNN on MAIN) against the paper's bounds."""
    lines = []
    for rec in table:
        if "feedforward" not in rec or "tracking_error_max_m" not in rec:
            continue
        tr, rc = rec["tracking_error_max_m"], rec["rcm_error_max_m"]
        within = "yes" if tr <= TRACK_OK_M and rc <= RCM_OK_M else "no"
        lines.append(f"| {rec['incision_stiffness_n_m']:g} | {rec['feedforward']} | {tr * 1e3:.2f} | "
                     f"{rc * 1e3:.2f} | {within} | {rec.get('tau_abs_max_nm', float('nan')):.1f} | "
                     f"{rec.get('saturated_ticks')} |")
    return "\n".join(lines)


def split_regimes(rows: dict) -> tuple[dict, dict]:
    """(kinematic rows, dynamic rows), both keyed ``problem__method``."""
    kin = {k: r for k, r in rows.items() if not k.endswith(DYN)}
    dyn = {k[: -len(DYN)]: r for k, r in rows.items() if k.endswith(DYN)}
    return kin, dyn


def regime_figures(kin: dict, dyn: dict, out: Path, prob: str) -> dict[str, Path]:
    """Tracking and RCM error per method in both regimes, and the incision force (dynamic)."""
    figs: dict[str, Path] = {}
    dk = {m: _series(kin, prob, m) for m in METHODS}
    dd = {m: _series(dyn, prob, m) for m in METHODS}
    if not any(v is not None for v in dd.values()):
        return figs
    for key, ylabel, fname, bound in [
            ("tracking_error", "tracking error |E_end| [m]", "regimes_tracking", TRACK_OK_M),
            ("rcm_error", "RCM error |E_rcm| [m]", "regimes_rcm", RCM_OK_M)]:
        fig, axes = new_figure(1, 2, width=12, height=4.2)
        for ax, (title, data) in zip(axes, [("kinematic (ideal)", dk), ("dynamic (paper's)", dd)]):
            for c, m in zip(COLORS, METHODS):
                s = data.get(m)
                if s is not None:
                    ax.plot(s["t"], np.maximum(s[key], 1e-12), color=c, label=LABELS[m])
            ax.axhline(bound, color="grey", ls=":", label=f"paper's {bound * 1e3:g} mm bound")
            style_axes(ax, "time t [s]", ylabel, title=f"{title} - {prob}", logy=True, legend=False)
        axes[0].legend(fontsize=7, loc="best")
        figs[f"{ylabel} per method, kinematic vs dynamic regime ({prob})"] = save_figure(
            fig, out / f"{fname}_{prob}.png")
    return figs


def task_floors(problem, vprnn: dict | None) -> ZohErrorFloors:  # noqa: ANN001 - Problem
    """The kinematic loop's tracking and RCM floors on ``problem`` [m] (DESIGN §2.4).

    The zero-order-hold floors along VPRNN's kinematic run (``toolkit.analysis.floors.zoh_error_floors``,
    after 1 s); without that run (or for a run shorter than 1 s), the path-only figure
    1/2 dt max|X_dd| / k1 for both tasks.
    """
    from toolkit.analysis.floors import discretisation_error_floor, zoh_error_floors

    if vprnn is not None and len(vprnn["t"]) > 1 and vprnn["t"][-1] >= 1.0:
        n = len(vprnn["qdot"])
        return zoh_error_floors(problem, vprnn["t"][:n], vprnn["q"][:n], vprnn["qdot"])
    f = discretisation_error_floor(problem)
    return ZohErrorFloors(tracking=f, rcm=f)


def _series(rows: dict, prob: str, m: str) -> dict | None:
    r = rows.get(f"{prob}__{m}")
    if r is None or not r.ok:
        return None
    return load_series(r.params["series_path"])[0]


def figures(rows: dict, out: Path, prob: str, only: tuple[int, ...] = (4, 5, 6, 7, 8)) -> dict[str, Path]:
    figs: dict[str, Path] = {}
    methods = dict.fromkeys(r.params["method"] for r in rows.values())  # ours, then --methods
    data = {m: _series(rows, prob, m) for m in methods}
    data = {m: s for m, s in data.items() if s is not None}
    if not data:
        return figs
    any_s = next(iter(data.values()))
    # Fig. 4: tip path vs desired (x-y and x-z projections).
    if 4 in only:
        _fig4(data, any_s, out, prob, figs)
    _figs567(data, out, prob, only, figs)
    if 8 in only and "vprnn" in data:
        _fig8(data["vprnn"], out, prob, figs)
    return figs


def _fig4(data: dict, any_s: dict, out: Path, prob: str, figs: dict) -> None:
    fig, axes = new_figure(1, 2, width=10, height=4.2)
    des = any_s["tip_des"] * 1e3
    for ax, (i, j, lab) in zip(axes, [(0, 1, ("x [mm]", "y [mm]")), (0, 2, ("x [mm]", "z [mm]"))]):
        ax.plot(des[:, i], des[:, j], "k--", lw=2.2, label="desired X_d")
        for c, (m, s) in zip(cycle(COLORS), data.items()):
            ax.plot(s["tip"][:, i] * 1e3, s["tip"][:, j] * 1e3, color=c, lw=1.0, label=LABELS.get(m, m))
        style_axes(ax, lab[0], lab[1], legend=False)
        ax.set_aspect("equal", adjustable="datalim")
    axes[0].legend(fontsize=7, loc="best")
    fig.suptitle(f"Fig. 4 - tool-tip path vs desired ({prob})")
    figs["Fig. 4: tool-tip path vs desired"] = save_figure(fig, out / f"fig4_path_{prob}.png")


def _figs567(data: dict, out: Path, prob: str, only: tuple[int, ...], figs: dict) -> None:
    for num, key, ylabel, fname, logy in [
        (5, "tracking_error", "tracking error |E_end| [m]", "fig5_tracking", True),
        (6, "rcm_error", "RCM error |E_rcm| [m]", "fig6_rcm", True),
        (7, "manipulability", "manipulability mu [m^3]", "fig7_manipulability", False),
    ]:
        if num not in only:
            continue
        fig, ax = new_figure(width=8, height=4.2)
        for c, (m, s) in zip(cycle(COLORS), data.items()):
            y = np.maximum(s[key], 1e-12) if logy else s[key]
            ax.plot(s["t"], y, color=c, label=LABELS.get(m, m))
        if key == "tracking_error":
            ax.axhline(TRACK_OK_M, color="grey", ls=":", label="paper's 5 mm bound")
        if key == "rcm_error":
            ax.axhline(RCM_OK_M, color="grey", ls=":", label="paper's 15 mm bound")
        style_axes(ax, "time t [s]", ylabel, title=f"Fig. {num} - {prob}", logy=logy)
        figs[f"Fig. {num}: {ylabel}"] = save_figure(fig, out / f"{fname}_{prob}.png")


def _fig8(s: dict, out: Path, prob: str, figs: dict) -> None:
    fig, ax = new_figure(width=8, height=4.2)
    for j in range(s["q"].shape[1]):
        ax.plot(s["t"], s["q"][:, j], color=COLORS[j % len(COLORS)], label=f"q{j + 1}")
    style_axes(ax, "time t [s]", "joint angle [rad]", title=f"Fig. 8 - VPRNN joint angles ({prob})")
    figs["Fig. 8: VPRNN joint angles"] = save_figure(fig, out / f"fig8_joints_{prob}.png")


def _first(*vals: float | None) -> float | None:
    """The first value that is not None (0.0 is a value)."""
    return next((v for v in vals if v is not None), None)


def settle_evidence(rows: dict, prob: str = "random_start") -> dict:
    """Settle times of every method on ``prob`` against the regime's own error floor.

    The floor of a task is the smallest, over methods, median error over the last half of
    the run; the threshold is :data:`SETTLE_FLOOR_MULTIPLE` times it. Returns ``thresholds``
    (tracking, RCM) [m], ``start`` (the largest initial error per task [m]) and ``times``
    (method -> the time after which both errors stay within their thresholds, inf if never).
    """
    data = {r.params["method"]: s for k, r in rows.items() if k.startswith(f"{prob}__")
            and (s := _series(rows, prob, r.params["method"])) is not None}
    if not data:
        return {"thresholds": None, "start": None, "times": {}}
    floors, start = [], []
    for key in ("tracking_error", "rcm_error"):
        late = [float(np.median(np.asarray(s[key])[len(s[key]) // 2:])) for s in data.values()]
        floors.append(SETTLE_FLOOR_MULTIPLE * min(late))
        start.append(max(float(np.asarray(s[key])[0]) for s in data.values()))
    times = {}
    for m, s in data.items():
        ts = [settle_time(s["t"], s[key], thr)
              for key, thr in zip(("tracking_error", "rcm_error"), floors)]
        times[m] = max(np.inf if x is None else x for x in ts)
    return {"thresholds": tuple(floors), "start": tuple(start), "times": times}


def claims(rows: dict, probs: list[str], floors: dict[str, ZohErrorFloors], dt: float = 1e-3,
           keep_bounds: tuple[float, float] | None = None, settle: dict | None = None,
           regime: str = "kinematic") -> list[dict]:
    """The paper's claims, each with a verdict of :mod:`toolkit.analysis.verdicts` and its condition.

    ``floors``: problem -> the kinematic loop's tracking and RCM floors [m]
    (:func:`task_floors`; 0 for a missing problem); ``dt``: the tick [s], the resolution of
    settle times. Every claim row has
    ``claim``, ``verdict`` (:data:`toolkit.analysis.verdicts.VERDICTS`), ``condition`` (empty
    unless conditional), ``resolution`` (how two figures are told apart) and ``evidence``.
    ``keep_bounds``: (tracking, RCM) bounds [m] under which a run "keeps the tasks" for the
    manipulability comparison; None: the strict kinematic rule, 3 discretisation floors after
    1 s. The dynamic regime, whose errors are the compliance controller's (mm), passes the
    paper's own 5 mm / 15 mm. ``settle``: :func:`settle_evidence` of the regime's rows (the
    convergence claim's settle times against the regime's own error floor).
    """
    from toolkit.analysis.gaps import FEASIBLE_ERROR_FLOOR_MULTIPLE
    from toolkit.analysis.verdicts import compare, verdict_best, verdict_bound, verdict_unmeasurable

    def res(prob: str, m: str) -> dict | None:
        r = rows.get(f"{prob}__{m}")
        return r.result if r is not None and r.ok else None

    out = []
    tracked = [p for p in probs if p != "random_start"]
    missing = [f"{p}/{m}" for p in probs for m in METHODS if res(p, m) is None]
    missing_tracked = [x for x in missing if not x.startswith("random_start/")]

    def keeps_tasks(r: dict, p: str) -> bool:
        """The strict feasibility rule: errors after 1 s within 3 discretisation floors."""
        trk = _first(r.get("tracking_error_max_after_1s_m"), r["tracking_error_max_m"])
        rcm = _first(r.get("rcm_error_max_after_1s_m"), r["rcm_error_max_m"])
        if keep_bounds is not None:
            bt, br = keep_bounds
        else:
            f = floors.get(p, NO_FLOORS)
            bt, br = FEASIBLE_ERROR_FLOOR_MULTIPLE * f.tracking, FEASIBLE_ERROR_FLOOR_MULTIPLE * f.rcm
        return trk is not None and rcm is not None and trk <= bt and rcm <= br

    def row(claim: str, v, resolution: str, extra: str = "") -> dict:  # noqa: ANN001 - Verdict
        return {"claim": claim, "verdict": v.verdict, "condition": v.condition,
                "resolution": resolution, "evidence": (extra + " " if extra else "") + v.evidence}

    tasks3 = [("tracking", "tracking_error_rms_m", False), ("RCM", "rcm_error_rms_m", False),
              ("manipulability", "manipulability_mean", True)]

    def tol(task: str, p: str) -> dict:
        f = floors.get(p, NO_FLOORS)
        if task == "tracking":
            return {"abs_tol": f.tracking, "rel_tol": 0.01}
        if task == "RCM":
            return {"abs_tol": f.rcm, "rel_tol": 0.01}
        return {"rel_tol": 0.01}

    res_text = ("tracking and RCM: the larger of 1 % and the task's discretisation floor "
                "(1/2 dt |a_tip - X_dd| / k1, 1/2 dt |a_rcm| / k2 along VPRNN's kinematic run); "
                "manipulability: 1 % relative")
    # 1. VPRNN best on all three tasks. Manipulability only among runs that keep both
    # equality tasks within 3 floors after 1 s (a method that leaves them can beat mu*).
    comps, excluded = [], set()
    for p in tracked:
        rs = {m: r for m in METHODS if (r := res(p, m)) is not None}
        if "vprnn" not in rs:
            continue
        for task, key, hb in tasks3:
            pool = rs
            if task == "manipulability":
                pool = {m: r for m, r in rs.items() if keeps_tasks(r, p)}
                excluded |= {f"{m} on {p}" for m in set(rs) - set(pool)}
            c = compare({m: r.get(key) for m, r in pool.items()}, "vprnn", higher_better=hb,
                        context=f"{p}/{task}", **tol(task, p))
            if c is not None:
                comps.append(c)
    within = (f"{keep_bounds[0] * 1e3:g} mm / {keep_bounds[1] * 1e3:g} mm" if keep_bounds
              else f"{FEASIBLE_ERROR_FLOOR_MULTIPLE:g} discretisation floors")
    note = (f"Manipulability compared among runs keeping tracking and RCM within {within} "
            f"after 1 s (excluded: {', '.join(sorted(excluded))})." if excluded else "")
    out.append(row("VPRNN is best on tracking, RCM and manipulability (all three tasks)",
                   verdict_best(comps, missing_tracked), res_text, note))
    # 2. Fastest convergence (random start): settle times against the regime's error floor,
    # told apart by one tick.
    settle = settle if settle is not None else settle_evidence(rows)
    st, thr, start = settle["times"], settle["thresholds"], settle["start"]
    miss_rs = [x for x in missing if x.startswith("random_start/")]
    claim2 = "VPRNN has the fastest convergence (random initial position)"
    if thr is None:
        v = verdict_best([], miss_rs)
        thr_text = ""
    elif all(s <= h for s, h in zip(start, thr)):
        v = verdict_unmeasurable(
            f"in the {regime} regime the initial errors ({start[0] * 1e3:.3g} / {start[1] * 1e3:.3g} mm) "
            f"already lie within {SETTLE_FLOOR_MULTIPLE:g}x the regime's error floor "
            f"({thr[0] * 1e3:.3g} / {thr[1] * 1e3:.3g} mm): there is no convergence to time")
        thr_text = ""
    elif not any(np.isfinite(x) for x in st.values()):
        v = verdict_unmeasurable(
            f"in the {regime} regime no method's errors stay within {SETTLE_FLOOR_MULTIPLE:g}x the "
            f"regime's error floor ({thr[0] * 1e3:.3g} / {thr[1] * 1e3:.3g} mm)")
        thr_text = ""
    else:
        # settle times are tick multiples computed in floating point: one tick plus round-off
        c = compare(st, "vprnn", higher_better=False, abs_tol=dt * (1 + 1e-6),
                    context="random_start/settle time")
        v = verdict_best([c] if c is not None else [], miss_rs)
        thr_text = (f"Time until tracking and RCM errors stay within {SETTLE_FLOOR_MULTIPLE:g}x the "
                    f"{regime} regime's error floor ({thr[0] * 1e3:.3g} mm / {thr[1] * 1e3:.3g} mm): "
                    + ", ".join(f"{m} {x:.3f} s" if np.isfinite(x) else f"{m} never"
                                for m, x in sorted(st.items(), key=lambda kv: kv[1])) + ".")
    out.append(row(claim2, v, f"one tick ({dt * 1e3:g} ms)", thr_text))
    # 3. Errors within 5 mm / 15 mm (a bound: no resolution needed).
    for label, key, bound in [("tracking errors within 5 mm", "tracking_error_max_m", TRACK_OK_M),
                              ("RCM errors within 15 mm", "rcm_error_max_m", RCM_OK_M)]:
        checks, detail = [], {}
        for p in tracked:
            for m in METHODS:
                r = res(p, m)
                if r is None:
                    continue
                checks.append((f"{m} on {p}", r[key] <= bound))
                detail[f"{m} on {p}"] = f"{r[key] * 1e3:.2f} mm"
        worst = max((r[key] for p in tracked for m in METHODS if (r := res(p, m)) is not None),
                    default=float("nan"))
        out.append(row(f"All methods keep {label}", verdict_bound(checks, missing_tracked, detail),
                       "a bound (max over the run)", f"Worst {worst * 1e3:.3g} mm."))
    # 4. RNN (Jin) better than null-space on all three, for both RNN variants.
    for rnn in ("rnn-jin", "rnn-jin-rcm"):
        comps = []
        for p in tracked:
            a, b = res(p, rnn), res(p, "nullspace")
            if a is None or b is None:
                continue
            for task, key, hb in tasks3:
                c = compare({rnn: a[key], "nullspace": b[key]}, rnn, higher_better=hb,
                            context=f"{p}/{task}", **tol(task, p))
                if c is not None:
                    comps.append(c)
        miss = [x for x in missing_tracked if x.endswith(f"/{rnn}") or x.endswith("/nullspace")]
        out.append(row(f"The RNN of [11] ({rnn}) beats the null-space method on all three tasks",
                       verdict_best(comps, miss), res_text))
    return out


def band_text(table: list[dict]) -> str:
    """The band table as Markdown, with what was sampled."""
    from toolkit.experiments.uncertainty import PAPER_RANGES

    if not table:
        return "not run (kinematic regime only)"
    head = ("| masses | method | samples | tracking max [mm]: median (5-95 %) | within 5 mm | "
            "verdict | RCM max [mm]: median (5-95 %) | within 15 mm | verdict | failed runs |\n"
            "|---|---|---|---|---|---|---|---|---|---|\n")
    def cells(r: dict, task: str, bound_mm: str) -> str:
        return (f"{r[f'{task}_median_mm']:.2f} ({r[f'{task}_p5_mm']:.2f}-{r[f'{task}_p95_mm']:.2f}) | "
                f"{100 * r[f'{task}_within_{bound_mm}mm']:.0f} % | {r[f'{task}_verdict']}")

    lines = [f"| {r['family']} | {r['method']} | {r['samples']} | {cells(r, 'tracking', '5')} | "
             f"{cells(r, 'RCM', '15')} | {r['failed_runs']} |" for r in table]
    ranges = "; ".join(f"{k} {lo:g}-{hi:g}" for k, (lo, hi) in PAPER_RANGES.items())
    return (head + "\n".join(lines) + "\n\nEach sample draws, uniformly and independently, what the "
            f"paper leaves open ({ranges}; toolkit.experiments.uncertainty) with the controller "
            "model's masses within ±10 % (the ±5 % rows are the subset of the same samples within "
            "±5 %), and runs every method with the RCM task on the same samples "
            "(seeded, so the report regenerates bit for bit). A verdict is the fraction of samples "
            "that keep the bound: `reproduced` when all do, `refuted` when none do, `conditional` "
            "only when one sampled parameter separates holding from failing exactly (the "
            "condition names it), `not reproduced` otherwise.")


def bands(args, cache: Path, out: Path) -> tuple[list[dict], list[dict], dict[str, Path], int]:  # noqa: ANN001
    """The paper's 5 mm / 15 mm under seeded uncertainty: per family, per method, per bound.

    Returns the band table (family, method, samples, median and 5-95 % of the tracking and
    RCM maxima, the fraction within each bound and its verdict), the claim rows (a sample
    holds when every method keeps the bound), the figures, and the number of runs.
    """
    from toolkit.analysis.verdicts import verdict_fraction
    from toolkit.experiments.montecarlo import run_montecarlo
    from toolkit.experiments.uncertainty import MASS_FAMILIES, band, uncertainty_variants

    n = 6 if args.quick else BAND_SAMPLES
    duration = 0.3 if args.quick else None
    table, claim_rows, figs, runs = [], [], {}, 0
    widest = max(MASS_FAMILIES.values())
    drawn = uncertainty_variants(n, widest, seed=BAND_SEED, problem=BAND_PROBLEM, duration=duration,
                                 family=f"masses {widest:g}")
    res = run_montecarlo([s.variant for s in drawn], BAND_METHODS, jobs=args.jobs,
                         scheduler=args.scheduler, cache_dir=str(cache / "bands"),
                         rerun=args.rerun, progress=True)
    runs = len(res.rows)
    for family, tol in MASS_FAMILIES.items():
        samples = [s for s in drawn if abs(s.values["mass_scale"] - 1.0) <= tol]
        by = {(r.variant, r.method): r for r in res.rows}
        values = {k: [s.values[k] for s in samples] for k in samples[0].values} if samples else {}
        per_bound: dict[str, list[bool]] = {}
        fig, axes = new_figure(1, 2, width=12, height=4.5)
        for j, (label, key, bound) in enumerate((("tracking", "tracking_error_max_m", TRACK_OK_M),
                                                 ("RCM", "rcm_error_max_m", RCM_OK_M))):
            data = []
            for m in BAND_METHODS:
                rows_m = [by.get((s.variant.key, m)) for s in samples]
                vals = [r.result[key] if r is not None and r.status == "ok" else None for r in rows_m]
                data.append([v * 1e3 for v in vals if v is not None])
                holds = [v is not None and v <= bound for v in vals]
                per_bound.setdefault(label, [True] * len(samples))
                per_bound[label] = [a and b for a, b in zip(per_bound[label], holds)]
                v = verdict_fraction(holds, values)
                b = band(vals)
                rec = next((x for x in table if x["family"] == family and x["method"] == m), None)
                if rec is None:
                    rec = {"family": family, "method": m, "samples": len(samples),
                           "failed_runs": sum(r is None or r.status != "ok" for r in rows_m)}
                    table.append(rec)
                rec.update({f"{label}_median_mm": b["median"] * 1e3, f"{label}_p5_mm": b["p5"] * 1e3,
                            f"{label}_p95_mm": b["p95"] * 1e3,
                            f"{label}_within_{bound * 1e3:g}mm": sum(holds) / max(len(holds), 1),
                            f"{label}_verdict": v.verdict + (f" ({v.condition})" if v.condition else "")})
            ax = axes[j]
            ax.boxplot([d if d else [np.nan] for d in data], tick_labels=BAND_METHODS, whis=(5, 95))
            ax.axhline(bound * 1e3, color=COLORS[1], linestyle="--", label=f"paper: {bound * 1e3:g} mm")
            ax.tick_params(axis="x", rotation=30)
            style_axes(ax, "method", f"{label} error max [mm]", f"{label} ({family}, {len(samples)} samples)")
        name = "".join(c if c.isalnum() else "_" for c in family).strip("_")
        figs[f"the paper's bounds under uncertainty ({family})"] = save_figure(fig, out / f"bands_{name}.png")
        for label, bound in (("tracking", TRACK_OK_M), ("RCM", RCM_OK_M)):
            v = verdict_fraction(per_bound.get(label, []), values)
            claim_rows.append({
                "claim": f"All methods with the RCM task keep {label} errors within {bound * 1e3:g} mm "
                         f"(uncertainty band, {family})",
                "verdict": v.verdict, "condition": v.condition,
                "resolution": "a bound, per sample (max over the run)",
                "evidence": f"{len(samples)} seeded samples of {BAND_PROBLEM}: {v.evidence}"})
    return table, claim_rows, figs, runs


def main(argv: list[str] | None = None) -> int:
    ap = study_parser("paper", __doc__.splitlines()[0])
    args = ap.parse_args(argv)
    out, cache = study_dirs("paper", args)
    t0 = time.perf_counter()
    extra = extra_methods(args, METHODS)
    tl = tasks(args.quick, cache, extra)
    if args.regime:  # one regime only
        tl = [(k, p) for k, p in tl if (p.get("regime") or "kinematic") == args.regime]
    drop_stale_rows(tl, cache)  # a row whose series file is gone is recomputed
    rows_list = run_sweep(tl, run_task, cache_dir=cache, jobs=args.jobs, scheduler=args.scheduler,
                          rerun=args.rerun, desc="paper study")
    all_rows = {r.key: r for r in rows_list if VARIANT not in r.key}
    rows, dyn_rows = split_regimes(all_rows)
    from toolkit.problem import load_problem

    floors = {prob: task_floors(load_problem(prob), _series(rows, prob, "vprnn"))
              for prob in {p["problem"] for _, p in tl}}
    probs = sorted({p["problem"] for _, p in tl if not p.get("regime")}, key=PROBLEMS.index)
    dyn_probs = sorted({p["problem"] for _, p in tl if p.get("regime") == "dynamic"},
                       key=PROBLEMS.index)
    table = []
    for r in rows_list:
        rec = {"problem": r.params["problem"], "method": r.params["method"],
               "regime": r.params.get("regime") or "kinematic", "status": r.status}
        rec.update(r.params.get("variant") or {})  # feedforward, incision_stiffness_n_m
        if r.ok:
            s = r.result
            rec.update({k: s[k] for k in (
                "tracking_error_max_m", "tracking_error_rms_m", "tracking_error_max_after_1s_m",
                "rcm_error_max_m", "rcm_error_rms_m", "rcm_error_max_after_1s_m",
                "manipulability_mean", "manipulability_min", "joint_limit_violation_max_rad",
                "velocity_limit_violation_max_rad_s", "settle_time_tracking_s", "settle_time_rcm_s",
                "tick_us_median", "tick_us_p99")})
            rec["statuses"] = ", ".join(f"{k}: {v}" for k, v in s["status_counts"].items())
            if rec["regime"] == "dynamic":
                rec.update({k: s.get(k) for k in (
                    "tau_abs_max_nm", "saturated_ticks", "incision_force_max", "incision_force_rms",
                    "ended_early", "real_time_factor")})
        else:
            rec["error"] = r.error
        table.append(rec)
    figs: dict[str, Path] = {}
    for prob in probs:
        if prob == "random_start" and not args.quick:
            continue
        for cap, path in figures(rows, out, prob).items():
            figs[f"{cap} ({prob})"] = path
        if args.quick:
            break
    # Convergence from the random start (Fig. 5/6 analogue).
    for cap, path in figures(rows, out, "random_start", only=(5, 6)).items():
        figs[f"{cap} (random_start)"] = path
    anim = None
    vs = rows.get(f"{MAIN}__vprnn")
    if vs is not None and vs.ok:
        from toolkit.apps.animate import animate

        series, meta, _ = load_series(vs.params["series_path"])
        anim = animate(series, meta, out / f"animation_{MAIN}_vprnn.gif", fps=15,
                       frames=4 if args.quick else 60)
    # The main comparison as one interactive 3-D page (every method on MAIN, VPRNN's dynamic
    # run with its planned arm as a ghost), beside the GIF; 10 display frames per second.
    main_runs = [r for r in [*(rows.get(f"{MAIN}__{m}") for m in METHODS), dyn_rows.get(f"{MAIN}__vprnn")]
                 if r is not None and r.ok]
    page = None
    if main_runs:
        from toolkit.apps.view import write_page

        page = write_page([r.params["series_path"] for r in main_runs], out / f"view_{MAIN}.html",
                          fps=10.0)
    for cap, path in regime_figures(rows, dyn_rows, out, MAIN).items():
        figs[cap] = path
    dt_main = load_problem(MAIN).dt
    cl_kin = claims(rows, probs, floors, dt=dt_main) if rows else []
    cl = (claims(dyn_rows, dyn_probs, floors, dt=dt_main, keep_bounds=(TRACK_OK_M, RCM_OK_M),
                 regime="dynamic") if dyn_rows else cl_kin)
    for c in cl:
        ideal = next((k for k in cl_kin if k["claim"] == c["claim"]), None)
        c["kinematic_verdict"] = ideal["verdict"] if ideal else "-"
    band_table, band_claims, band_figs, band_runs = ([], [], {}, 0) if args.regime == "kinematic" \
        else bands(args, cache, out)
    for c in band_claims:
        c["kinematic_verdict"] = "-"
    cl += band_claims
    figs.update(band_figs)
    dyn_main = [rec for rec in table if rec["problem"] == MAIN and rec["regime"] == "dynamic"
                and "feedforward" not in rec]
    dyn_text = "\n".join(
        f"| {rec['method']} | {rec.get('tracking_error_max_m', float('nan')) * 1e3:.2f} | "
        f"{rec.get('rcm_error_max_m', float('nan')) * 1e3:.2f} | "
        f"{rec.get('tau_abs_max_nm', float('nan')):.1f} | {rec.get('saturated_ticks')} |"
        for rec in dyn_main if "tracking_error_max_m" in rec)
    elapsed = time.perf_counter() - t0
    tab_claims = "\n".join(f"| {c['claim']} | **{c['verdict']}** | {c['condition'] or '-'} | "
                           f"{c['kinematic_verdict']} | {c['resolution']} | {c['evidence']} |"
                           for c in cl)
    short = [rec for rec in table if rec["problem"] == MAIN and "feedforward" not in rec]
    sections = [
        ("What this study does", __doc__.split("\n\n", 1)[1].strip()),
        ("The paper's claims (judged in the dynamic regime)",
         "| claim | verdict (dynamic) | condition | kinematic (ideal) | resolution | "
         "evidence (dynamic) |\n|---|---|---|---|---|---|\n" + tab_claims),
        (f"Dynamic regime on {MAIN}",
         "| method | tracking max [mm] | RCM max [mm] | max abs tau [N m] | saturated ticks |"
         "\n|---|---|---|---|---|\n" + dyn_text
         + f"\n\nThe incision force is the spring's: K times the RCM distance, K = {INCISION_N_M:g} N/m "
           f"here, so 1 mm of RCM error is {INCISION_N_M * 1e-3:g} N at the incision (the run files "
           "record both). The dynamic regime's controller is rcmkit's reconstruction "
           "(toolkit/sim/dynamics/controller.py, docs/DYNAMICS.md); the joint armature and viscous "
           "friction are documented assumptions, varied in the uncertainty bands below. "
           "Each method plans on its own commanded state (feedback `reference`); the plant's "
           "errors are the compliance controller's execution of that plan."),
        (f"The paper's bounds under the controller's unstated parts (VPRNN, {MAIN})",
         "| incision spring [N/m] | feed-forward | tracking max [mm] | RCM max [mm] | "
         f"within {TRACK_OK_M * 1e3:g} mm / {RCM_OK_M * 1e3:g} mm | max abs tau [N m] | "
         "saturated ticks |\n|---|---|---|---|---|---|---|\n" + variant_rows(table)
         + "\n\nThe paper states neither whether the instrument was held by an incision (here a "
           "lateral spring at the trocar) nor what the robot's own controller added to the "
           "hierarchy besides gravity (KUKA's FRI control laws include a model term "
           "f_dynamics(q, q_dot, q_ddot)). `none` is the default law (gravity compensation "
           "only), the one every other dynamic row of this report uses; `rigid-body` adds the "
           "controller model's M(q) q_ddot_ref + C(q, q_dot) q_dot (measured velocity), and "
           "`rigid-body+friction` also its assumed viscous friction times q_dot_ref (see "
           "docs/DYNAMICS.md). The feed-forward default stays `none`, the law as stated; the "
           "paper's bounds are judged on its own experiment, which has an incision, with the "
           "uncertainty bands below. Whether the paper's 5 mm / 15 mm hold for VPRNN depends on "
           "these assumptions, as the rows show."),
        (f"The paper's bounds under uncertainty ({BAND_PROBLEM})",
         band_text(band_table) + (f" {band_runs} runs in all (cached under the study's cache, "
                                  "resumable; `--scheduler` sends them to a Dask cluster)."
                                  if band_runs else "")),
        ("How to read it",
         "Errors are recomputed from the stored q(t) with the kinematics (tracking: |f1(q) - X_d|; "
         "RCM: distance from the trocar point to the shaft line). The simulator holds each tick's "
         "q_dot constant over the tick (zero-order hold, dt = 1 ms) while X_d accelerates; with "
         "the feedback (20), k = 5, that leaves floors of 1/2 dt |a_tip - X_dd| / k1 (tracking) "
         "and 1/2 dt |a_rcm| / k2 (RCM), a the in-tick accelerations of the tip and of the RCM "
         "error (micrometres; DESIGN §2.4). The floor comes from the zero-order hold, not from "
         "the control law: "
         "`vprnn-ode`, which integrates the same law continuously, stays at 2.8e-7 m where the "
         "per-tick `vprnn` stays at 6.1e-6 m (paper_sinusoid, 5 s, max after 1 s; the "
         "convergence study measures it). Differences below the floor are not differences "
         "between methods; every comparison's resolution is in the claims table. "
         "`rnn-jin` has no RCM task (as in [11]), so its RCM error "
         "grows; `rnn-jin-rcm` adds the task, with h3 and k2 from the baselines study "
         f"({', '.join(f'{k} = {v:g}' for k, v in RNN_RCM_WEIGHTS.items())}). "
         "The paper gives no gain for the null-space method's manipulability term: `nullspace` "
         "runs at the QP's T3 gain, k0 = (h0/h1) / mu(q0) (DESIGN §2.9; its default k0 = 1 "
         "moves about 34 times more in the null space). "
         "`random_start` starts off the path and off the "
         "trocar, which is where convergence rates differ."),
        ("Animation", (f"![VPRNN on {MAIN}]({anim.name})" if anim else "not generated")
         + (f"\n\nInteractive 3-D view of every method on {MAIN} (a self-contained page: open it "
            f"in a browser, offline): [{page.name}]({page.name})" if page else "")),
    ]
    return finish_study(
        out,
        "paper",
        "Study: the paper's figures and claims",
        sections,
        rows_list,
        elapsed,
        what="runs",
        tables={"results": table, "claims": cl, "claims_kinematic": cl_kin, "results_main": short,
                "bands": band_table},
        figures={cap: p for cap, p in figs.items()},
        params={
            "methods": METHODS + extra,
            "problems": probs,
            "dynamic_problems": dyn_probs,
            "dynamic_durations_s": DYN_DURATION,
            "incision_stiffness_n_m": INCISION_N_M,
            "controller_variants": [list(v) for v in CONTROLLER_VARIANTS],
            "settle_threshold_m": SETTLE_M,
            "settle_floor_multiple": SETTLE_FLOOR_MULTIPLE,
            "band_problem": BAND_PROBLEM,
            "band_samples_per_method": 6 if args.quick else BAND_SAMPLES,
            "band_methods": BAND_METHODS,
            "band_seed": BAND_SEED,
            "quick": args.quick,
        },
    )


if __name__ == "__main__":
    sys.exit(main())
