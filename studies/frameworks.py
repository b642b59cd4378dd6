"""Study `frameworks`: velocity-level methods, torque-level methods and the peers on the same problems.

Three families, one table:

* **velocity level**: the online methods rcmkit hosts (``vprnn``, ``proxqp-warm``, ``nullspace``)
  and the peer ``pink`` (pin-pink's differential IK). In the kinematic regime their command
  is integrated exactly; in the dynamic regime it is the reference of the paper's compliance
  controller (gravity compensation, Table I's hierarchy), which sets the error there;
* **torque level**: ``tsid-qp`` (weighted task-space inverse dynamics, one QP), ``hqp`` (its
  strict-priority cascade) and the peer ``ddp-mpc-rti`` (Crocoddyl's DDP, one iteration per
  tick): their torque goes to the plant without the compliance controller, so they run in the
  dynamic regime only.

Every shipped problem (``rcmkit list``: the scenarios where limits bind, a singular passage
and little redundancy included) runs in the dynamic regime (the problem's own
``[dynamics]`` block, or the defaults, with the incision spring of ``paper_sinusoid_dynamic``,
``INCISION`` N/m, so every dynamic run reports an incision force; on ``little_redundancy``,
whose LWR4+ has joint 3 locked, Table I's joint-level gains of the six joints it keeps) and,
for the velocity
family, in the kinematic regime. Per run: tracking and RCM error (max, and max after 1 s),
μ (mean) and the manipulability of the tip restricted to the RCM's null space
(``manipulability_rcm_mean``), incision force (max), torque peak and saturated ticks
(dynamic), success ticks, tick time (median, p99).

Verdicts (:mod:`toolkit.analysis.verdicts`), each over the problems as contexts:

1. *"a torque-level method (best of tsid-qp, hqp) has a lower RCM error after 1 s than every
   velocity-level method through the compliance controller"* (dynamic regime; resolution
   ``RES_M`` or 5 %);
2. the same for the tracking error;
3. *"pink ties rcmkit's QP (proxqp-warm) on tracking and RCM error in the kinematic regime"*
   (``tie`` / ``refuted`` ... by :func:`~toolkit.analysis.verdicts.compare`, resolution
   ``RES_M`` or 5 %);
4. *"the torque-level methods stay within the torque limits"* (no saturated tick; a bound);
5. *"tsid-qp's median tick fits the 1 ms control tick"* (a bound on the measured times, on
   this machine, under its load).

**Uncertainty bands** (:mod:`toolkit.experiments.uncertainty`): ``BAND_N`` seeded samples of the
paper's open parameters on ``paper_sinusoid_dynamic`` (armature and friction ±50 %, controller
masses ±10 %, incision 300-3000 N/m, sensor noise up to 1e-4 rad, 0-2 ticks of delay), for
``BAND_METHODS``; each figure's median and 5-95 % band. The torque methods' model takes the
sample's armature and friction (they feed the friction forward, as the compliance controller's
``rigid-body+friction`` option assumes the plant's) and its mass scale (as the compliance
controller's model does): so of the model errors only the masses are mismatched for them.
``ddp-mpc-rti`` is left out of the bands for its cost per tick. Verdict 6: *"the torque level
(best of tsid-qp, hqp) has a lower RCM error after 1 s than the velocity level (best of the
others) in every sample"*: per sample a comparison (win, tie or loss at the resolution
``RES_M`` or 5 %, :func:`~toolkit.analysis.verdicts.compare`), judged as verdicts 1 and 2
(:func:`~toolkit.analysis.verdicts.verdict_best`: a tie is not a loss).

**A seeded family** (the ``scenarios`` study's ``random_paths``: random sinusoid amplitudes,
periods, phases and a perturbed start and trocar, reachable draws only): ``FAMILY_N``
samples of its duration, dynamic regime with the incision, for ``FAMILY_METHODS``. Verdict 7:
the same claim as 6 over the family's samples.

**Failed runs.** A run whose method failed (``failed``: fewer than 90 % of its ticks count
for the method, :mod:`toolkit.methods.outcome`) still has its figures, but its method did
not do the job: in a "best" comparison it cannot be best. A context where one level's runs
all failed and the other's did not is a loss for the level that failed; where both failed,
no comparison is made and the evidence says so. The bounds on measured figures (saturated
ticks, tick time) use every run that produced figures. Only a run that raised, or ended
early, is *missing*, and each verdict lists as missing only the runs it would have used.

Run: ``rcmkit study frameworks`` (``--rerun`` recomputes, ``--quick`` for a smoke run).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from toolkit.analysis.verdicts import Comparison, Outcome, compare, verdict_best, verdict_bound
from toolkit.experiments.report import COLORS, new_figure, save_figure, style_axes
from toolkit.experiments.study import finish_study, run_task, study_dirs, study_parser
from toolkit.experiments.sweep import run_sweep


def shipped_problems() -> tuple[str, ...]:
    """Every shipped problem (the scenarios where limits bind included)."""
    from toolkit.problem import list_problems

    return tuple(list_problems())
VELOCITY = ("vprnn", "proxqp-warm", "nullspace", "pink")
TORQUE = ("tsid-qp", "hqp", "ddp-mpc-rti")
INCISION = 1000.0  # N/m, as paper_sinusoid_dynamic
RES_M = 1e-5  # [m] resolution of the error comparisons (10 um), or 5 %
QUICK = {"problems": ("paper_sinusoid_dynamic",), "duration": 0.15,
         "velocity": ("proxqp-warm", "pink"), "band_n": 2, "band_methods": ("proxqp-warm", "tsid-qp")}
FAMILY = "random_paths"  # the scenarios study's seeded family (paths x starts)
FAMILY_N = 10
FAMILY_METHODS = ("vprnn", "proxqp-warm", "tsid-qp", "hqp")
BAND_PROBLEM = "paper_sinusoid_dynamic"
BAND_N = 10
BAND_SEED = 25
BAND_TOL = 0.10  # controller masses 1 +- 10 %
BAND_METHODS = ("vprnn", "pink", "tsid-qp", "hqp")
#: figures of the band table: the errors after 1 s (the whole run's when shorter), the others
BAND_FIGURES = ("tracking_m", "rcm_m", "mu_mean", "incision_force_max_n", "tau_peak_nm",
                "saturated_ticks")


def gains_overrides(problem: str) -> dict:
    """Table I's per-joint gains of the joints an arm with locked LWR4+ joints keeps.

    The dynamic regime needs one K_N2, K_D2 per joint (Table I's are for 7 joints): for the
    LWR4+ with a joint locked (``little_redundancy``), the entries of the joints it keeps;
    {} for a 7-joint arm.
    """
    from toolkit.core.params import Compliance
    from toolkit.problem import load_problem

    pr = load_problem(problem)
    if pr.robot.nq == 7:
        return {}
    full = load_problem("paper_sinusoid").robot.joint_names
    keep = [full.index(j) for j in pr.robot.joint_names]
    g = Compliance()
    return {"dynamics.gains.K_N2": [g.K_N2[i] for i in keep],
            "dynamics.gains.K_D2": [g.K_D2[i] for i in keep]}


def tasks(quick: bool, extra: list[str]) -> list[tuple[str, dict]]:
    problems = QUICK["problems"] if quick else shipped_problems()
    dur = QUICK["duration"] if quick else None
    out = []
    for prob in problems:
        for regime in ("dynamic", "kinematic"):
            vel = QUICK["velocity"] if quick else VELOCITY
            methods = [*vel, *extra] + (list(TORQUE) if regime == "dynamic" else [])
            for m in methods:
                params = {"problem": prob, "method": m, "regime": regime, "settle_threshold": 1e-4}
                if dur:
                    params["duration"] = dur
                if regime == "dynamic":
                    params["dynamics"] = {"disturbances": {"incision_stiffness": INCISION}}
                    if gains_overrides(prob):
                        params["overrides"] = gains_overrides(prob)
                out.append((f"{prob}__{regime}__{m}", params))
    return out


def band_samples(quick: bool) -> list:
    from toolkit.experiments.uncertainty import uncertainty_variants

    return uncertainty_variants(QUICK["band_n"] if quick else BAND_N, BAND_TOL, seed=BAND_SEED,
                                problem=BAND_PROBLEM, duration=QUICK["duration"] if quick else None,
                                family="band")


def band_tasks(quick: bool) -> list[tuple[str, dict]]:
    methods = QUICK["band_methods"] if quick else BAND_METHODS
    out = []
    for smp in band_samples(quick):
        v = smp.variant
        for m in methods:
            params = {"problem": v.problem, "method": m, "regime": "dynamic", "band": v.key,
                      "settle_threshold": 1e-4, **v.changes}
            out.append((f"band__{v.key}__{m}", params))
    return out


def _f(v):
    return None if v is None else float(v)


def table(rows: list) -> list[dict]:
    recs = []
    for r in rows:
        p = r.params
        fam = "torque" if p["method"] in TORQUE else "velocity"
        rec: dict = {"problem": p["problem"], "regime": p["regime"], "method": p["method"],
                     "family": fam, "status": r.status}
        if p.get("band"):
            rec["sample"] = p["band"]
        if r.ok:
            s = r.result
            counts = s.get("status_counts") or {}
            ticks = max(1, int(s.get("ticks") or 0))
            ok = counts.get("optimal", 0) + counts.get("ok", 0)
            rec.update({
                "tracking_max_m": _f(s["tracking_error_max_m"]),
                "tracking_after_1s_m": _f(s.get("tracking_error_max_after_1s_m")),
                "rcm_max_m": _f(s["rcm_error_max_m"]),
                "rcm_after_1s_m": _f(s.get("rcm_error_max_after_1s_m")),
                "mu_mean": _f(s["manipulability_mean"]),
                "mu_rcm_mean": _f(s.get("manipulability_rcm_mean")),
                "incision_force_max_n": _f(s.get("incision_force_max")),
                "tau_peak_nm": _f(s.get("tau_abs_max_nm")),
                "saturated_ticks": s.get("saturated_ticks"),
                "success_fraction": ok / ticks,
                "tick_us_median": _f(s.get("tick_us_median")),
                "tick_us_p99": _f(s.get("tick_us_p99")),
                "ended_early": s.get("ended_early"),
            })
        else:
            rec["error"] = r.error
        recs.append(rec)
    return recs


def _err(rec: dict, key: str) -> float | None:
    """The error after 1 s (the whole run's max when it is shorter than 1 s)."""
    v = rec.get(f"{key}_after_1s_m")
    return v if v is not None else rec.get(f"{key}_max_m")


#: The torque-level methods the level comparisons take the best of.
LEVEL = ("tsid-qp", "hqp")


def level_comparison(rows: list[dict], key: str, subject_methods: tuple[str, ...],
                     label: str, context: str) -> Comparison | None:
    """One context of "the subject level beats the others": the best successful run of
    ``subject_methods`` (named ``label (method)``) against every other successful run, on the
    error ``key`` after 1 s (module docstring, *Failed runs*). None when no comparison can be
    made (no run of one side, or every run of both sides failed)."""
    good = {r["method"]: _err(r, key) for r in rows if r["status"] == "ok"}
    good = {m: v for m, v in good.items() if v is not None and np.isfinite(v)}
    failed = sorted({r["method"] for r in rows if r["status"] == "failed"} - set(good))
    subj = {m: v for m, v in good.items() if m in subject_methods}
    rivals = {m: v for m, v in good.items() if m not in subject_methods}
    has_subj = any(r["method"] in subject_methods for r in rows)
    has_rival = any(r["method"] not in subject_methods for r in rows)
    if not (has_subj and has_rival):
        return None
    def named(m: str) -> str:
        return label if len(subject_methods) == 1 else f"{label} ({m})"

    if subj and rivals:
        best = min(subj, key=lambda m: subj[m])
        name = named(best)
        return compare({**rivals, name: subj[best]}, name, higher_better=False, abs_tol=RES_M,
                       rel_tol=0.05, context=context)
    if subj:  # every rival run failed: the subject level is the only one that did the job
        best = min(subj, key=lambda m: subj[m])
        return Comparison(f"{context} (every other run failed: {', '.join(failed)})",
                          named(best), subj[best], named(best), subj[best],
                          None, None, 0.0, Outcome.WIN)
    if rivals:  # every subject run failed
        best = min(rivals, key=lambda m: rivals[m])
        return Comparison(context, f"{label} (every run failed)", float("nan"), best, rivals[best],
                          None, None, 0.0, Outcome.LOSS)
    return None


def _measured(r: dict) -> bool:
    """Whether a run produced its figures (ok, or its method failed) and ran to the end."""
    return r["status"] in ("ok", "failed") and not r.get("ended_early")


def verdicts(recs: list[dict]) -> dict[str, object]:
    ran = [r for r in recs if _measured(r)]
    problems = sorted({r["problem"] for r in recs})
    out: dict[str, object] = {}

    def missing(regime: str, methods: tuple[str, ...]) -> list[str]:
        return [f"{r['problem']}/{r['regime']}/{r['method']}" for r in recs
                if not _measured(r) and r["regime"] == regime and r["method"] in methods]

    def rows(prob: str, regime: str, methods: tuple[str, ...]) -> list[dict]:
        return [r for r in ran if r["problem"] == prob and r["regime"] == regime
                and r["method"] in methods]

    for key, label in (("rcm", "RCM error"), ("tracking", "tracking error")):
        comps = [c for prob in problems
                 if (c := level_comparison(rows(prob, "dynamic", (*VELOCITY, "tsid-qp", "hqp")),
                                           key, ("tsid-qp", "hqp"), "torque level",
                                           f"{prob}/{key}")) is not None]
        out[f"torque level beats the velocity level on {label} (dynamic)"] = verdict_best(
            comps, missing("dynamic", (*VELOCITY, "tsid-qp", "hqp")))
    for key, label in (("tracking", "tracking error"), ("rcm", "RCM error")):
        comps = [c for prob in problems
                 if (c := level_comparison(rows(prob, "kinematic", ("pink", "proxqp-warm")), key,
                                           ("pink",), "pink", f"{prob}/{key}")) is not None]
        out[f"pink against proxqp-warm on {label} (kinematic)"] = verdict_best(
            comps, missing("kinematic", ("pink", "proxqp-warm")))
    checks, detail = [], {}
    for r in ran:
        if r["method"] in TORQUE:
            ctx = f"{r['problem']}/{r['method']}"
            checks.append((ctx, (r["saturated_ticks"] or 0) == 0))
            detail[ctx] = f"{r['saturated_ticks']} saturated ticks"
    out["torque-level methods stay within the torque limits"] = verdict_bound(
        checks, missing("dynamic", TORQUE), detail=detail)
    checks, detail = [], {}
    for r in ran:
        if r["method"] == "tsid-qp" and r["tick_us_median"] is not None:
            ctx = r["problem"]
            checks.append((ctx, r["tick_us_median"] <= 1000.0))
            detail[ctx] = f"median {r['tick_us_median']:.0f} us"
    out["tsid-qp's median tick fits the 1 ms tick (this machine)"] = verdict_bound(
        checks, missing("dynamic", ("tsid-qp",)), detail=detail)
    return out


def family_tasks(quick: bool) -> list[tuple[str, dict]]:
    """The seeded family's samples (from the scenarios study) x FAMILY_METHODS, dynamic regime."""
    from toolkit.experiments.study import load_study

    sc = load_study("scenarios")
    n, dur = (1, QUICK["duration"]) if quick else (FAMILY_N, sc.FAMILY_DURATION)
    samples, _ = sc.family_samples(FAMILY, n, dur)
    methods = QUICK["band_methods"] if quick else FAMILY_METHODS
    out = []
    for i, smp in enumerate(samples):
        for m in methods:
            out.append((f"family__{FAMILY}-{i:03d}__{m}",
                        {"problem": sc.FAMILIES[FAMILY], "method": m, "regime": "dynamic",
                         "band": f"{FAMILY}-{i:03d}", "toml_changes": smp["toml_changes"],
                         "dynamics": {"disturbances": {"incision_stiffness": INCISION}},
                         "settle_threshold": 1e-4}))
    return out


def band_table(recs: list[dict]) -> list[dict]:
    from toolkit.experiments.uncertainty import band

    out = []
    for m in dict.fromkeys(r["method"] for r in recs):
        rs = [r for r in recs if r["method"] == m and r["status"] == "ok"]
        row: dict = {"method": m, "samples": len(rs)}
        for f in BAND_FIGURES:
            vals = ([_err(r, f[:-2]) for r in rs] if f in ("tracking_m", "rcm_m")
                    else [r.get(f) for r in rs])
            b = band([None if v is None else float(v) for v in vals])
            row.update({f"{f}_median": b["median"], f"{f}_p5": b["p5"], f"{f}_p95": b["p95"]})
        out.append(row)
    return out


def band_verdict(recs: list[dict]):
    """Per sample: the best torque-level RCM error against the best velocity-level one."""
    missing = [f"{r['sample']}/{r['method']}" for r in recs if not _measured(r)]
    ran = [r for r in recs if _measured(r)]
    comps = [c for smp in dict.fromkeys(r["sample"] for r in recs)
             if (c := level_comparison([r for r in ran if r["sample"] == smp
                                        and (r["method"] not in TORQUE or r["method"] in LEVEL)],
                                       "rcm", LEVEL, "torque level", smp)) is not None]
    return verdict_best(comps, missing)


def _figure(recs: list[dict], out) -> dict[str, str]:
    dyn = [r for r in recs if r["status"] == "ok" and r["regime"] == "dynamic"
           and r.get("rcm_max_m") is not None]
    if not dyn:
        return {}
    methods = [m for m in (*VELOCITY, *TORQUE) if any(r["method"] == m for r in dyn)]
    fig, ax = new_figure(width=8, height=4.5)
    for c, m in zip(COLORS * 3, methods):
        pts = [r for r in dyn if r["method"] == m]
        ax.scatter([max(r["tracking_max_m"], 1e-9) for r in pts], [max(r["rcm_max_m"], 1e-9) for r in pts],
                   color=c, marker="s" if m in TORQUE else "o", label=m)
    ax.set_xscale("log")
    style_axes(ax, "tracking error max [m]", "RCM error max [m]",
               "dynamic regime: one point per (problem, method); squares: torque level", logy=True)
    return {"dynamic regime: tracking against RCM error": save_figure(fig, out / "errors_dynamic.png")}


def _timing_lines(recs: list[dict]) -> str:
    lines = []
    for m in (*VELOCITY, *TORQUE):
        t = [r["tick_us_median"] for r in recs if r["method"] == m and r.get("tick_us_median")]
        if t:
            lines.append(f"- {m}: median tick {np.median(t):.0f} us (median over its runs; "
                         f"range {min(t):.0f}-{max(t):.0f} us)")
    return "\n".join(lines) or "no run finished"


def main(argv: list[str] | None = None) -> int:
    from toolkit.experiments.study import extra_methods

    ap = study_parser("frameworks", __doc__.splitlines()[0])
    args = ap.parse_args(argv)
    out, cache = study_dirs("frameworks", args)
    extra = extra_methods(args, [*VELOCITY, *TORQUE])
    t0 = time.perf_counter()
    main_tasks = tasks(args.quick, extra)
    rows = run_sweep(main_tasks + band_tasks(args.quick) + family_tasks(args.quick), run_task,
                     cache_dir=cache, jobs=args.jobs, scheduler=args.scheduler, rerun=args.rerun,
                     desc="frameworks study")
    all_recs = table(rows)
    recs = [r for r in all_recs if "sample" not in r]
    brecs = [r for r in all_recs if "sample" in r and not r["sample"].startswith(FAMILY)]
    frecs = [r for r in all_recs if "sample" in r and r["sample"].startswith(FAMILY)]
    vs = verdicts(recs)
    vs["torque level beats the velocity level on RCM error in every uncertainty sample"] = \
        band_verdict(brecs)
    vs[f"torque level beats the velocity level on RCM error in every {FAMILY} sample"] = \
        band_verdict(frecs)
    vtable = [{"claim": k, "verdict": v.verdict, "condition": v.condition, "evidence": v.evidence}
              for k, v in vs.items()]
    result = "\n".join(f"- **{k}**: {v.verdict}" + (f" ({v.condition})" if v.condition else "")
                       for k, v in vs.items())
    elapsed = time.perf_counter() - t0
    sections = [("What this study does", __doc__.split("\n\n", 1)[1].strip()),
                ("Verdicts", result),
                ("Tick times", _timing_lines(recs))]
    return finish_study(
        out, "frameworks", "Study: frameworks (velocity level, torque level, peers)", sections,
        rows, elapsed, what="runs",
        tables={"frameworks": recs, "verdicts": vtable, "bands": band_table(brecs),
                "band_runs": brecs, "family": band_table(frecs), "family_runs": frecs},
        figures=_figure(recs, out),
        params={"problems": list(QUICK["problems"] if args.quick else shipped_problems()),
                "velocity": list(VELOCITY), "torque": list(TORQUE), "extra": extra,
                "incision_stiffness": INCISION, "resolution_m": RES_M, "quick": args.quick,
                "band": {"problem": BAND_PROBLEM, "n": QUICK["band_n"] if args.quick else BAND_N,
                         "seed": BAND_SEED, "mass_tol": BAND_TOL,
                         "methods": list(QUICK["band_methods"] if args.quick else BAND_METHODS)},
                "family": {"name": FAMILY, "n": 1 if args.quick else FAMILY_N,
                           "methods": list(QUICK["band_methods"] if args.quick else FAMILY_METHODS)},
                "duration_s": QUICK["duration"] if args.quick else "the problems' own"},
    )


if __name__ == "__main__":
    sys.exit(main())
