"""Study `solvers`: every QP solver and the neural dynamics on identical tick QPs.

A reference closed loop (``proxqp-warm`` on each problem) fixes a sequence of states
(q_k, t_k). Every method is then *replayed* on that same sequence: ``step(k, t_k, q_k)`` in
order, so warm starts and network states evolve as in a closed loop, but every method sees
exactly the same tick QPs. For each method and tolerance profile (qpbenchmark's
``default``, ``low_accuracy`` 1e-3, ``mid_accuracy`` 1e-6, ``high_accuracy`` 1e-9):

* success rate: ticks whose status is ``optimal`` (all KKT residuals within 10 eps) or,
  for methods without a certificate, ``ok`` with residuals within 10 eps;
* the KKT residuals (primal, dual, duality gap as qpsolvers defines them) — median, p90, max;
* the distance |q_dot - q_dot*|_inf to the optimum (quadprog, a dense active-set solver,
  exact to round-off here);
* the solve time: the shifted geometric mean (shift 10 us, as qpbenchmark shifts its
  runtimes) and percentiles p50 / p90 / p99 of the whole tick (build + solve);
* cold vs warm start (``proxqp-warm`` with and without ``WARM_START_WITH_PREVIOUS_RESULT``);
* the paper's redundant 3-D RCM form: the same replay with ``rcm_form = paper``.

The same tick QPs are also exported (``rcmkit export-qps``) and run through ``qpbenchmark``
itself; its report is placed beside this one (``qpbenchmark/``).

Run: ``rcmkit study solvers`` (``--rerun`` recomputes, ``--quick`` for a smoke run).
"""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from toolkit.experiments.report import COLORS, new_figure, save_figure, style_axes
from toolkit.experiments.study import extra_methods, finish_study, study_dirs, study_parser
from toolkit.experiments.sweep import run_sweep

PROBLEMS = ["paper_sinusoid", "circle", "figure_eight", "butterfly"]
PROFILES = ["default", "low_accuracy", "mid_accuracy", "high_accuracy"]
EPS = {"default": 1.0, "low_accuracy": 1e-3, "mid_accuracy": 1e-6, "high_accuracy": 1e-9}
NEURAL = ["vprnn", "vprnn-bounded", "znn", "gnn", "rnn-jin-rcm", "nullspace"]
SHIFT_US = 10.0


def states_path(cache: Path, prob: str) -> Path:
    return cache / "states" / f"{prob}.npz"


def make_states(prob: str, duration: float, every: int, path: Path) -> None:
    """Reference closed loop; keep every ``every``-th state and its high-accuracy optimum."""
    import qpsolvers

    from toolkit.core.runfile import atomic_write_bytes
    from toolkit.problem import load_problem
    from toolkit.sim.loop import run
    from toolkit.tickqp import TickQPBuilder

    p = load_problem(prob).with_(duration=duration)
    res = run(p, "proxqp-warm", check_feasibility=False)
    idx = np.arange(0, p.n_ticks, every)
    q, t = res.series["q"][idx], res.series["t"][idx]
    B = TickQPBuilder(p)
    xs = []
    for qk, tk in zip(q, t):
        d = B.reduced(qk, tk)
        # quadprog: a dense active-set solver, exact to round-off on these small QPs.
        x = qpsolvers.solve_qp(d.P, d.c, A=d.A, b=d.b, lb=d.lb, ub=d.ub, solver="quadprog")
        xs.append(np.full(7, np.nan) if x is None else x)
    atomic_write_bytes(path, lambda f: np.savez(f, q=q, t=t, x_star=np.array(xs), ticks=idx))


def replay_task(params: dict) -> dict:
    """Replay one method on the stored states of every problem; statistics per tick."""
    from toolkit.methods.base import Status, kkt_residuals
    from toolkit.methods.registry import make_method
    from toolkit.model.kinematics import Kinematics  # noqa: F401 - warm the import in workers
    from toolkit.problem import load_problem
    from toolkit.tickqp import TickQPBuilder

    eps = EPS[params["profile"]]
    opts = dict(params.get("options") or {})
    per = {"primal": [], "dual": [], "gap": [], "dist": [], "tick_us": [], "success": [],
           "status": {}}
    for prob in params["problems"]:
        st = np.load(params["states"][prob])
        p = load_problem(prob)
        if params.get("rcm_form"):
            p = p.with_(rcm_form=params["rcm_form"])
        m = make_method(params["method"], p, **opts)
        m.reset(st["q"][0])
        B = TickQPBuilder(p.with_(rcm_form="tangent"))
        for k, (qk, tk) in enumerate(zip(st["q"], st["t"])):
            t0 = time.perf_counter()
            sol = m.step(k, float(tk), qk)
            per["tick_us"].append((time.perf_counter() - t0) * 1e6)
            name = str(sol.status)
            per["status"][name] = per["status"].get(name, 0) + 1
            pr, du, gap = sol.primal_residual, sol.dual_residual, sol.duality_gap
            if pr is None:  # no certificate: residuals of the command with zero duals
                d = B.reduced(qk, float(tk))
                pr, du, gap = kkt_residuals(*d, sol.x, None, None)
            per["primal"].append(pr)
            per["dual"].append(du)
            per["gap"].append(gap)
            xs = st["x_star"][k]
            per["dist"].append(float(np.max(np.abs(sol.x - xs))) if np.all(np.isfinite(xs)) else math.nan)
            ok = name in (Status.OPTIMAL.value, Status.OK.value) and max(pr, du, gap) <= 10 * eps
            per["success"].append(bool(ok))
    n = len(per["success"])
    out = {"ticks": n, "success_rate": float(np.mean(per["success"])) if n else 0.0,
           "status_counts": per["status"]}
    for key in ("primal", "dual", "gap", "dist"):
        a = np.asarray(per[key], dtype=float)
        a = a[np.isfinite(a)]
        out[f"{key}_p50"] = float(np.median(a)) if a.size else None
        out[f"{key}_p90"] = float(np.percentile(a, 90)) if a.size else None
        out[f"{key}_max"] = float(np.max(a)) if a.size else None
    tu = np.asarray(per["tick_us"])
    out["time_sgm_us"] = float(np.exp(np.mean(np.log(tu + SHIFT_US))) - SHIFT_US)
    for pc in (50, 90, 99):
        out[f"time_p{pc}_us"] = float(np.percentile(tu, pc))
    return out


def tasks(quick: bool, cache: Path, states: dict[str, str],
          extra: list[str] | None = None) -> list[tuple[str, dict]]:
    from toolkit.methods.registry import available_methods

    avail = available_methods()
    qp = [m for m in avail if m.startswith(("qp-", "cvxpy-")) or m == "proxqp-warm"]
    if quick:
        qp = [m for m in qp if m in ("proxqp-warm", "qp-daqp", "qp-quadprog", "cvxpy-clarabel")]
    probs = list(states)
    out = []
    for m in qp:
        for prof in (PROFILES[-2:] if quick else PROFILES):
            out.append((f"tangent__{m}__{prof}", {"method": m, "profile": prof, "problems": probs,
                                                  "states": states, "options": {"tolerance": prof}}))
        out.append((f"paper__{m}", {"method": m, "profile": "high_accuracy", "problems": probs,
                                    "states": states, "rcm_form": "paper",
                                    "options": {"tolerance": "high_accuracy"}}))
    for m in (NEURAL[:2] if quick else NEURAL) + list(extra or []):  # extra: --methods
        if m in avail:
            out.append((f"tangent__{m}__high_accuracy", {"method": m, "profile": "high_accuracy",
                                                         "problems": probs, "states": states}))
    for warm in (True, False):
        out.append((f"warmcold__proxqp-warm__{'warm' if warm else 'cold'}",
                    {"method": "proxqp-warm", "profile": "high_accuracy", "problems": probs,
                     "states": {k: v.replace(".npz", "_dense.npz") for k, v in states.items()},
                     "options": {"warm_start": warm}}))
    return out


def run_qpbenchmark(cache: Path, out: Path, quick: bool) -> str:
    """Export tick QPs and run qpbenchmark on them; copy its report beside ours."""
    from toolkit.apps.export import export_qps
    from toolkit.problem import load_problem

    qdir = cache / "export"
    if qdir.exists():
        shutil.rmtree(qdir)
    p = load_problem(PROBLEMS[0]).with_(duration=0.5 if quick else 5.0)
    export_qps(p, qdir, every=50 if quick else 100, method="proxqp-warm",
               solvers=["proxqp-warm", "qp-daqp"])
    results = qdir / "results" / "rcmkit_qps.csv"
    results.parent.mkdir(parents=True, exist_ok=True)  # qpbenchmark does not create it
    exe = shutil.which("qpbenchmark")
    cmd = ([exe] if exe else [sys.executable, "-m", "qpbenchmark"]) + [
        "--results-path", str(results), str(qdir / "rcmkit_qps.py"), "run", "--author", "rcmkit"]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, cwd=qdir)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"qpbenchmark could not run: {type(e).__name__}: {e}"
    dest = out / "qpbenchmark"
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    copied = []
    for f in sorted((qdir / "results").glob("*")):
        if f.suffix in (".md", ".csv"):
            shutil.copy2(f, dest / f.name)
            copied.append(f.name)
    tail = (r.stderr or r.stdout).strip().splitlines()[-1:] if r.returncode else []
    n_rows = 0
    if results.is_file():
        with open(results) as f:
            n_rows = max(0, sum(1 for _ in f) - 1)
    return ("`qpbenchmark --results-path results/rcmkit_qps.csv rcmkit_qps.py run --author rcmkit` "
            f"in the export folder exited {r.returncode}" + (f" ({tail[0]})" if tail else "")
            + f" after {n_rows} solver runs; its report and results: "
            + (", ".join(f"[{c}](qpbenchmark/{c})" for c in copied) or "none"))


def main(argv: list[str] | None = None) -> int:
    ap = study_parser("solvers", __doc__.splitlines()[0])
    args = ap.parse_args(argv)
    out, cache = study_dirs("solvers", args)
    extra = extra_methods(args, NEURAL)  # replayed as the neural methods are
    t0 = time.perf_counter()
    probs = PROBLEMS[:1] if args.quick else PROBLEMS
    dur, every = (0.2, 20) if args.quick else (10.0, 100)
    states = {}
    for prob in probs:
        sp = states_path(cache, prob)
        dense = sp.with_name(sp.stem + "_dense.npz")
        if args.rerun or not sp.is_file():
            make_states(prob, dur, every, sp)
        if args.rerun or not dense.is_file():  # consecutive ticks for warm vs cold
            make_states(prob, 0.1 if args.quick else 1.0, 1, dense)
        states[prob] = str(sp)
    tl = tasks(args.quick, cache, states, extra)
    rows = run_sweep(tl, replay_task, cache_dir=cache / "rows", jobs=args.jobs,
                     scheduler=args.scheduler, rerun=args.rerun, desc="solvers study")
    table, paper, warmcold = [], [], []
    for r in rows:
        kind = r.key.split("__")[0]
        rec = {"method": r.params["method"], "profile": r.params["profile"], "status": r.status}
        if r.ok:
            res = r.result
            rec.update({k: res[k] for k in (
                "ticks", "success_rate", "primal_p50", "primal_max", "dual_p50", "dual_max",
                "gap_p50", "gap_max", "dist_p50", "dist_max", "time_sgm_us", "time_p50_us",
                "time_p90_us", "time_p99_us")})
            rec["statuses"] = ", ".join(f"{k}: {v}" for k, v in sorted(res["status_counts"].items()))
        else:
            rec["error"] = r.error
        if kind == "tangent":
            table.append(rec)
        elif kind == "paper":
            paper.append(rec)
        else:
            rec["start"] = r.key.split("__")[-1]
            warmcold.append(rec)
    high = sorted([t for t in table if t["profile"] == "high_accuracy" and "time_sgm_us" in t],
                  key=lambda t: t["time_sgm_us"])
    figs = {}
    if high:
        fig, ax = new_figure(width=11, height=4.8)
        names = [h["method"] for h in high]
        xs = np.arange(len(names))
        ax.bar(xs, [h["time_sgm_us"] for h in high], color=[COLORS[0] if h["success_rate"] >= 0.999
                                                           else COLORS[1] for h in high])
        ax.errorbar(xs, [h["time_p50_us"] for h in high],
                    yerr=[[0] * len(high), [h["time_p99_us"] - h["time_p50_us"] for h in high]],
                    fmt="k.", capsize=3, label="p50 with bar to p99")
        ax.set_xticks(xs)
        ax.set_xticklabels(names, rotation=40, ha="right")
        ax.set_yscale("log")
        style_axes(ax, "method", "tick time [us] (bar: shifted geometric mean)",
                   "high_accuracy: tick time (blue: all ticks succeed, orange: not)")
        figs["tick time per method at high accuracy"] = save_figure(fig, out / "times_high_accuracy.png")
        fig, ax = new_figure(width=11, height=4.8)
        for c, prof in zip(COLORS, PROFILES):
            sel = {t["method"]: t["success_rate"] for t in table
                   if t["profile"] == prof and "success_rate" in t}
            ax.plot([sel.get(n, np.nan) * 100 for n in names], "o", color=c, label=prof)
        ax.set_xticks(xs)
        ax.set_xticklabels(names, rotation=40, ha="right")
        style_axes(ax, "method", "success rate [%]", "success rate per tolerance profile")
        figs["success rate per tolerance profile"] = save_figure(fig, out / "success_rates.png")
    qpb = run_qpbenchmark(cache, out, args.quick)
    elapsed = time.perf_counter() - t0
    n_states = sum(len(np.load(s)["t"]) for s in states.values())
    sections = [
        ("What this study does", __doc__.split("\n\n", 1)[1].strip()),
        ("Tick QPs", f"{n_states} states from {', '.join(probs)} (every {every}th tick of a "
                     f"{dur:g} s proxqp-warm closed loop), the same for every method; warm vs cold "
                     f"on consecutive ticks."),
        ("qpbenchmark on the exported QPs", qpb),
        ("Reading the results",
         "Success needs every residual within 10 eps of the profile (qpsolvers' definitions, "
         "recomputed from the returned x and duals). The neural dynamics and the null-space "
         "controller carry no certificate; their residuals are those of the command (with "
         "the network's multipliers where it has them), so a low success rate at 1e-9 means "
         "they do not solve the box-constrained QP to that accuracy, not that they fail in "
         "closed loop. With the paper's 3-D RCM form the stacked equality matrix is rank "
         "deficient and, off the shaft, inconsistent: conventional solvers report it."),
    ]
    return finish_study(
        out,
        "solvers",
        "Study: QP solvers and neural dynamics on identical tick QPs",
        sections,
        rows,
        elapsed,
        what="replays",
        tables={"solvers_by_profile": table, "paper_rcm_form": paper, "warm_vs_cold": warmcold},
        figures=figs,
        params={
            "problems": probs,
            "profiles": PROFILES,
            "shift_us": SHIFT_US,
            "state_every": every,
            "duration_s": dur,
            "quick": args.quick,
        },
    )


if __name__ == "__main__":
    sys.exit(main())
