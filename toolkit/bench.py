"""``rcmkit bench``: per-method tick times on the default problem, in one process and one run.

Reports, from a single run on this machine: per method the median and p99 tick time [us]
over ``--ticks`` ticks (>= 5000 by default) of ``problems/paper_sinusoid.toml``; the bare
floor (one fused kinematics call and one empty CasADi call, compiled and buffered, and the
same through the CasADi VM with numpy conversion); ratios between methods; the throughput of
batched VPRNN runs advanced together through CasADi ``map``; and each issue-7 target with
how far the measurement is from it. Timed assertions never appear in tests: this is where
speed is measured.
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from toolkit.fastpath import FastFunction, dense_function
from toolkit.kinematics import Kinematics
from toolkit.problem import load_problem
from toolkit.provenance import machine, versions
from toolkit.simulate import run

TARGETS: list[tuple[str, str, Any, float]] = [
    # (description, kind, key(s), bound)
    ("proxqp-warm full tick median <= 30 us", "median", "proxqp-warm", 30.0),
    ("proxqp-warm p99 <= 100 us", "p99", "proxqp-warm", 100.0),
    ("vprnn full tick median <= 30 us", "median", "vprnn", 30.0),
    ("vprnn p99 <= 100 us", "p99", "vprnn", 100.0),
    ("cvxpy-proxqp / proxqp-warm >= 40", "ratio_ge", ("cvxpy-proxqp", "proxqp-warm"), 40.0),
    ("qp-proxqp / proxqp-warm >= 3", "ratio_ge", ("qp-proxqp", "proxqp-warm"), 3.0),
    ("batched vprnn at N = 1000 <= 3 us per run-tick", "batched", 1000, 3.0),
    ("trajectory reference, 20 s at 100 Hz, <= 60 s", "reference", None, 60.0),
]


def _time_calls(fn: Any, n: int) -> np.ndarray:
    ts = np.empty(n)
    clock = time.perf_counter
    for i in range(n):
        t0 = clock()
        fn()
        ts[i] = clock() - t0
    return ts * 1e6


def floor(problem: Any, n: int = 5000) -> dict[str, float]:
    """Bare per-call costs [us]: fused kinematics and an empty Function, fast and VM paths."""
    kin = Kinematics(problem.robot)
    fused = kin.fused(problem.rcm_form)
    outs = {fused.name_out(i): fused.call([kin.q, kin.r_rcm])[i] for i in range(fused.n_out())}
    fk = FastFunction(dense_function("bench_fused", [kin.q, kin.r_rcm], outs, ["q", "r_rcm"]))
    x = ca.SX.sym("x")
    fe = FastFunction(dense_function("bench_empty", [x], {"y": x}, ["x"]))
    q = problem.q0.copy()
    r = problem.r_rcm.copy()
    res = {
        "fused_kinematics_fast_us": float(np.median(_time_calls(lambda: fk(q, r), n))),
        "empty_call_fast_us": float(np.median(_time_calls(lambda: fe(0.0), n))),
        "fused_kinematics_vm_us": float(np.median(_time_calls(lambda: fused(q, r), min(n, 2000)))),
        "empty_call_vm_us": float(np.median(_time_calls(lambda: fe.clear(0.0), n))),
        "fused_kinematics_compiled": bool(fk.is_compiled),
    }
    return res


def bench_methods(problem: Any, ticks: int, methods: list[str], progress: bool = True) -> dict[str, Any]:
    """Tick-time median/p99 [us] of each method over ``ticks`` closed-loop ticks."""
    from toolkit.solvers import make_method

    prob = problem.with_(duration=ticks * problem.dt)
    out: dict[str, Any] = {}
    it = methods
    if progress:
        from tqdm import tqdm

        it = tqdm(methods, desc="bench", unit="method")
    for name in it:
        try:
            m = make_method(name, prob)
            # Warm-up (compilation, first-call allocations) is outside the measurement.
            run(prob.with_(duration=20 * prob.dt), m, check_feasibility=False)
            res = run(prob, m, check_feasibility=False)
        except Exception as e:  # a method that cannot run is reported, not fatal
            out[name] = {"error": f"{type(e).__name__}: {e}"}
            continue
        tu = res.series["tick_us"]
        out[name] = {
            "median_us": float(np.median(tu)),
            "p99_us": float(np.percentile(tu, 99)),
            "ticks": int(len(tu)),
            "status_counts": res.summary["status_counts"],
            "tracking_error_max_m": res.summary["tracking_error_max_m"],
        }
    return out


def ratios(methods: dict[str, Any], base: str = "proxqp-warm") -> dict[str, float]:
    """Median tick time of every method divided by ``base``'s."""
    if base not in methods or "median_us" not in methods[base]:
        return {}
    b = methods[base]["median_us"]
    return {f"{k}/{base}": v["median_us"] / b for k, v in methods.items() if "median_us" in v}


def check_targets(report: dict[str, Any]) -> list[dict[str, Any]]:
    """Each target with the measured value, met or not, and by how much."""
    out = []
    meth = report["methods"]
    for desc, kind, key, bound in TARGETS:
        val = None
        if kind in ("median", "p99") and key in meth and f"{kind}_us" in meth[key]:
            val = meth[key][f"{kind}_us"]
            met = val <= bound
        elif kind == "ratio_ge":
            a, b = key
            if a in meth and b in meth and "median_us" in meth[a] and "median_us" in meth[b]:
                val = meth[a]["median_us"] / meth[b]["median_us"]
                met = val >= bound
        elif kind == "reference":
            ref = report.get("reference", {})
            if "t_wall_total" in ref:
                val = ref["t_wall_total"]
                met = val <= bound and ref.get("status") == "Solve_Succeeded"
        elif kind == "batched":
            bt = report.get("batched", {}).get("vprnn", {})
            cands = [bt[k]["us_per_run_tick"] for k in (str(key), f"openmp_{key}")
                     if k in bt and "us_per_run_tick" in bt[k]]
            if cands:
                val = min(cands)
                met = val <= bound
        if val is None:
            out.append({"target": desc, "measured": None, "met": False, "note": "not measured"})
            continue
        unit = "s" if kind == "reference" else "us"
        note = "met" if met else (
            f"missed by {val - bound:.1f} {unit} ({val / bound:.2f}x)" if kind != "ratio_ge"
            else f"missed: ratio {val:.1f} < {bound:g}")
        out.append({"target": desc, "measured": val, "met": bool(met), "note": note})
    return out


def bench_batched(problem: Any, sizes: tuple[int, ...] = (1, 100, 1000), steps: int = 50) -> dict[str, Any]:
    """Throughput of N independent VPRNN runs advanced together by CasADi ``map``.

    ``serial``: the mapped Function on one core; ``openmp``: the same map compiled with
    OpenMP over this machine's cores (N >= 100 only).
    """
    try:
        from toolkit.batch import batched_step_function
    except ImportError as e:
        return {"error": f"batched VPRNN not available: {e}"}
    res: dict[str, Any] = {}
    for mode in ("serial", "openmp"):
        for n in sizes:
            if mode == "openmp" and n < 100:
                continue
            try:
                step, init = batched_step_function(problem, n, parallel=mode)
            except Exception as e:  # e.g. no OpenMP runtime: reported, not fatal
                res[f"{mode}_{n}"] = {"error": f"{type(e).__name__}: {e}"}
                continue
            state = init()
            for _ in range(3):
                state = step(state)
            t0 = time.perf_counter()
            for _ in range(steps):
                state = step(state)
            dt = time.perf_counter() - t0
            key = str(n) if mode == "serial" else f"openmp_{n}"
            res[key] = {"us_per_run_tick": dt / (steps * n) * 1e6, "runs": n, "steps": steps,
                        "parallel": mode}
    return {"vprnn": res}


def bench_dynamic(duration: float = 20.0) -> dict[str, Any]:
    """Real-time factor of the dynamic regime: ``duration`` s of paper_sinusoid_dynamic at 1 kHz.

    ``loop``: plant + controller alone (the method replaced by the stored VPRNN commands of a
    kinematic run); ``vprnn``: the whole closed loop with VPRNN (``simulate.run``). Factor =
    simulated time / wall time (> 1: faster than real time; the issue's target is >= 2).
    """
    from toolkit.dynamics.run import run_dynamic
    from toolkit.simulate import run

    try:
        problem = load_problem("paper_sinusoid_dynamic").with_(duration=duration)
        kin = run(problem, "vprnn", regime="kinematic", check_feasibility=False)
        qd = kin.series["qdot"]
        t0 = time.perf_counter()
        dr = run_dynamic(problem, lambda k, t, q: qd[k])
        loop_wall = time.perf_counter() - t0
        t0 = time.perf_counter()
        full = run(problem, "vprnn", check_feasibility=False)
        full_wall = time.perf_counter() - t0
    except Exception as e:  # reported, not fatal
        return {"error": f"{type(e).__name__}: {e}"}
    sim = problem.n_ticks * problem.dt
    return {"problem": problem.name, "simulated_s": sim, "control_dt": problem.dt,
            "physics_dt": problem.dynamics.physics_dt, "integrator": problem.dynamics.integrator,
            "loop": {"wall_s": loop_wall, "real_time_factor": sim / loop_wall,
                     "ended_early": dr.meta["ended_early"]},
            "vprnn": {"wall_s": full_wall, "real_time_factor": sim / full_wall,
                      "ended_early": full.summary.get("ended_early")}}


def bench(ticks: int = 5000, methods: list[str] | None = None, progress: bool = True,
          batched: bool = True, reference: bool = True, dynamic: bool = True) -> dict[str, Any]:
    """The whole benchmark as one JSON-serialisable dict."""
    from toolkit.solvers import available_methods

    problem = load_problem("paper_sinusoid")
    names = methods or available_methods()
    report: dict[str, Any] = {
        "machine": {**machine(), "versions": versions(),
                    "date": time.strftime("%Y-%m-%dT%H:%M:%S%z")},
        "problem": problem.name,
        "ticks": ticks,
        "floor": floor(problem),
        "methods": bench_methods(problem, ticks, names, progress),
    }
    report["ratios"] = ratios(report["methods"])
    if batched:
        report["batched"] = bench_batched(problem)
    if reference:
        try:
            from toolkit.nlp import benchmark_reference

            report["reference"] = benchmark_reference("paper_sinusoid")
        except Exception as e:  # reported, not fatal
            report["reference"] = {"error": f"{type(e).__name__}: {e}"}
    if dynamic:
        report["dynamic"] = bench_dynamic()
    report["targets"] = check_targets(report)
    dyn = report.get("dynamic", {})
    if "vprnn" in dyn:
        f = dyn["vprnn"]["real_time_factor"]
        report["targets"].append({"target": "20 s dynamic run (VPRNN, 1 kHz) >= 2x real time",
                                  "measured": f, "met": bool(f >= 2.0),
                                  "note": "met" if f >= 2.0 else f"missed: {f:.2f}x < 2x"})
    return report
