"""``rcmkit bench``: per-method tick times on the default problem, in one process and one run.

Reports, from a single run on this machine (``problems/paper_sinusoid.toml``, ``--ticks``
ticks, 5000 by default):

* per method: median, p99, p99.9 and max tick time [us], the one-off set-up before t = 0
  (``setup_s``: ``Method.prepare`` and ``reset``, timed by the simulator: compilation,
  loading, solver set-up and first calls are there, never in a tick), deadline misses at
  the problem's dt, and its **floors** (``Method.floor_calls``): for every QP method the
  fused compiled call that writes the QP (kinematics included, ``qp_data_us``) and the
  family's solver call on the same data (``solve_us``); for VPRNN its one compiled tick
  call (``compiled_tick_us``); with the overhead ``median - floors`` and its ratio;
* the bare floor (fused kinematics and an empty CasADi call, compiled and VM);
* ratios between methods (every method over the fastest box-enforcing QP method, and each
  qpsolvers per-call method over the same solver on the fast path);
* the throughput of batched VPRNN runs advanced together through CasADi ``map``;
* the trajectory reference's time, and every target with how far the measurement is.

The JSON is a stable contract (README, "Benchmark"). Timed assertions never appear in
tests: this is where speed is measured.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import casadi as ca
import numpy as np

from toolkit.core.cache import FastFunction, dense_function
from toolkit.core.provenance import git_commit, machine, versions
from toolkit.model.kinematics import Kinematics
from toolkit.problem import Problem, load_problem
from toolkit.reference import DEFAULT_GRID_DT, trajectory_reference
from toolkit.sim.loop import run

#: qpsolvers per-call method -> the same solver on the fast path
SAME_SOLVER = {"qp-daqp": "daqp-direct", "qp-quadprog": "quadprog-direct",
               "qp-proxqp": "proxqp-warm"}

TARGETS: list[tuple[str, str, Any, float]] = [
    # (description, kind, key(s), bound); "fastest-qp" is the fastest box-enforcing QP method
    ("fastest box-enforcing QP method, median <= 20 us", "median", "fastest-qp", 20.0),
    ("fastest box-enforcing QP method, p99 <= 60 us", "p99", "fastest-qp", 60.0),
    ("vprnn full tick median <= 10 us", "median", "vprnn", 10.0),
    ("vprnn-bounded full tick median <= 15 us", "median", "vprnn-bounded", 15.0),
    ("fastest cvxpy (DPP) method / fastest QP >= 40", "ratio_ge", ("fastest-cvxpy", "fastest-qp"), 40.0),
    *[(f"{a} / {b} >= 3", "ratio_ge", (a, b), 3.0) for a, b in SAME_SOLVER.items()],
    ("batched vprnn at N = 1000, one core, <= 2 us per run-tick", "batched", 1000, 2.0),
    ("trajectory reference, 20 s at 100 Hz, <= 3 s", "reference", None, 3.0),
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


def _floor_us(fn: Any, n: int) -> float:
    fn()
    return float(np.median(_time_calls(fn, n)))


def _solve_times(acc: list[float]) -> Any:
    """``on_tick`` callback appending each tick's ``solve_time`` [s] to ``acc``."""

    def on_tick(k: int, sol: Any) -> None:
        acc.append(sol.solve_time)

    return on_tick


def bench_methods(problem: Any, ticks: int, methods: list[str], progress: bool = True) -> dict[str, Any]:
    """Tick-time statistics [us], set-up [s] and (QP methods) floors of each method.

    Each method runs once, ``ticks`` closed-loop ticks; its set-up (``prepare`` + ``reset``)
    is timed by the simulator before t = 0 and excluded from the tick times. Methods with
    floors also get ``solve_in_tick_us``, the median of the solver time (a network's: its
    compiled tick) they measured inside the run's own ticks (``TickSolution.solve_time``):
    beside the ``solve`` floor, which repeats one call at a fixed state (a warm-started
    solver is then at its converged point), it shows what the solver costs from the previous
    tick's solution. A torque method runs in the dynamic regime (its tick times then exclude
    the plant's, which the simulator does not count in ``tick_us``).
    """
    from toolkit.methods.qp.base import QPMethod
    from toolkit.methods.registry import make_method

    prob = problem.with_(duration=ticks * problem.dt)
    out: dict[str, Any] = {}
    it = methods
    if progress:
        from tqdm import tqdm

        it = tqdm(methods, desc="bench", unit="method")
    for name in it:
        try:
            m = make_method(name, prob)
            solve_s: list[float] = []
            # a torque method runs in the dynamic regime (the kinematic one refuses it)
            regime = "dynamic" if str(getattr(m, "command", "velocity")) == "torque" else None
            res = run(prob, m, check_feasibility=False, on_tick=_solve_times(solve_s), regime=regime)
        except Exception as e:  # a method that cannot run is reported, not fatal
            out[name] = {"error": f"{type(e).__name__}: {e}"}
            continue
        tu = res.series["tick_us"]
        sm = res.summary
        entry: dict[str, Any] = {
            "median_us": float(np.median(tu)),
            "p99_us": float(np.percentile(tu, 99)),
            "p999_us": sm["tick_us_p999"],
            "max_us": sm["tick_us_max"],
            "setup_s": sm["setup_s"],
            "deadline_misses": sm["deadline_misses"],
            "ticks": int(len(tu)),
            "box": isinstance(m, QPMethod),
            "family": getattr(m, "family", None),
            "status_counts": sm["status_counts"],
            "kkt_residual_max": sm["kkt_residual_max"],
            "tracking_error_max_m": sm["tracking_error_max_m"],
            "command": str(getattr(m, "command", "velocity")),
            "regime": sm.get("regime"),
        }
        k = len(tu) // 2
        calls = m.floor_calls(res.series["q"][k], float(res.series["t"][k]))
        if calls:
            n = min(2000, max(200, ticks))
            f = {f"{c}_us": _floor_us(fn, n) for c, fn in calls.items()}
            entry["floor"] = f
            base = sum(f.values())
            entry["overhead_us"] = entry["median_us"] - base
            entry["overhead_ratio"] = entry["median_us"] / base if base > 0 else None
            # The solver as timed inside the ticks of the run (warm from the previous tick's
            # solution, not the floor's converged state): median over the ticks that solved.
            st = np.asarray(solve_s) * 1e6
            entry["solve_in_tick_us"] = float(np.median(st[st > 0])) if np.any(st > 0) else None
        out[name] = entry
    return out


def fastest(methods: dict[str, Any], family_prefix: str | None = None,
            box: bool | None = None) -> str | None:
    """The method with the smallest median among those matching (box-enforcing / name prefix)."""
    cands = [(v["median_us"], k) for k, v in methods.items() if "median_us" in v
             and (box is None or v.get("box") == box)
             and (family_prefix is None or k.startswith(family_prefix))]
    return min(cands)[1] if cands else None


def ratios(methods: dict[str, Any], base: str | None = None) -> dict[str, float]:
    """Median ratios: every method over ``base`` and each qpsolvers method over its fast path.

    ``base`` defaults to the fastest box-enforcing QP method; the fast-path pairs are
    :data:`SAME_SOLVER`.
    """
    base = base or fastest(methods, box=True)
    out: dict[str, float] = {}
    if base is None or "median_us" not in methods.get(base, {}):
        return out
    b = methods[base]["median_us"]
    out.update({f"{k}/{base}": v["median_us"] / b for k, v in methods.items() if "median_us" in v})
    for a, f in SAME_SOLVER.items():
        if "median_us" in methods.get(a, {}) and "median_us" in methods.get(f, {}):
            out[f"{a}/{f}"] = methods[a]["median_us"] / methods[f]["median_us"]
    return out


def _resolve(meth: dict[str, Any], key: str) -> str | None:
    if key == "fastest-qp":
        return fastest(meth, box=True)
    if key == "fastest-cvxpy":
        return fastest(meth, family_prefix="cvxpy-")
    return key


def _same_solver_bound(per_call: dict[str, Any], fast: dict[str, Any]) -> str:
    """What bounds a per-call / fast-path ratio: the shared part of both ticks, measured.

    Both methods read the same compiled QP data and pay the same status, residual and
    guard work; only the solver call differs. With s_a, s_b the solver-call floors and o
    the fast path's overhead, the tick ratio is at most (s_a + data + o) / (s_b + data + o).
    """
    fa, fb = per_call.get("floor") or {}, fast.get("floor") or {}
    if "solve_us" not in fa or "solve_us" not in fb:
        return ""
    return (f"; bounded by the shared part of both ticks (QP data "
            f"{fb.get('qp_data_us', 0.0):.1f} us + overhead {fast.get('overhead_us', 0.0):.1f} us "
            f"on the fast path): the solver calls alone are {fa['solve_us']:.1f} vs "
            f"{fb['solve_us']:.1f} us, ratio {fa['solve_us'] / fb['solve_us']:.1f}"
            + _in_tick_ratio(per_call, fast))


def _in_tick_ratio(per_call: dict[str, Any], fast: dict[str, Any]) -> str:
    a, b = per_call.get("solve_in_tick_us"), fast.get("solve_in_tick_us")
    if not a or not b:
        return ""
    return f" (inside the run's ticks: {a:.1f} vs {b:.1f} us, ratio {a / b:.1f})"


def check_targets(report: dict[str, Any]) -> list[dict[str, Any]]:
    """Each target with the measured value, met or not, and by how much."""
    out = []
    meth = report["methods"]
    for desc, kind, key, bound in TARGETS:
        val = None
        who = None
        if kind in ("median", "p99"):
            who = _resolve(meth, key)
            if who in meth and f"{kind}_us" in meth[who]:
                val = meth[who][f"{kind}_us"]
                met = val <= bound
        elif kind == "ratio_ge":
            a, b = (_resolve(meth, k) for k in key)
            who = f"{a}/{b}"
            if a in meth and b in meth and "median_us" in meth[a] and "median_us" in meth[b]:
                val = meth[a]["median_us"] / meth[b]["median_us"]
                met = val >= bound
        elif kind == "reference":
            ref = report.get("reference", {})
            if "t_wall_total" in ref:
                val = ref["t_wall_total"]
                met = val <= bound and ref.get("status") == "Solve_Succeeded"
        elif kind == "batched":  # one core: the serial map
            bt = report.get("batched", {}).get("vprnn", {})
            if str(key) in bt and "us_per_run_tick" in bt[str(key)]:
                val = bt[str(key)]["us_per_run_tick"]
                met = val <= bound
        if val is None:
            out.append({"target": desc, "measured": None, "met": False, "note": "not measured"})
            continue
        unit = "s" if kind == "reference" else "us"
        note = "met" if met else (
            f"missed by {val - bound:.1f} {unit} ({val / bound:.2f}x)" if kind != "ratio_ge"
            else f"missed: ratio {val:.1f} < {bound:g}")
        if not met and kind == "ratio_ge" and key[0] in SAME_SOLVER:
            note += _same_solver_bound(meth[a], meth[b])
        fl = meth.get(who, {}).get("floor") if kind in ("median", "p99") else None
        if not met and fl:
            parts = " + ".join(f"{k[:-3].replace('_', ' ')} {v:.1f} us" for k, v in fl.items())
            note += (f"; bounded by: {parts} (compiled/solver calls), the rest "
                     f"({meth[who]['overhead_us']:.1f} us at the median) Python around them "
                     "and the simulator loop")
        row = {"target": desc, "measured": val, "met": bool(met), "note": note}
        if who is not None:
            row["method"] = who
        out.append(row)
    return out


def bench_batched(problem: Any, sizes: tuple[int, ...] = (1, 100, 1000), steps: int = 50) -> dict[str, Any]:
    """Throughput of N independent VPRNN runs advanced together by CasADi ``map``.

    ``serial``: the mapped Function on one core; ``openmp``: the same map compiled with
    OpenMP over this machine's cores (N >= 100 only).
    """
    try:
        from toolkit.methods.neural.batch import batched_step_function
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


@contextmanager
def _dynamics_backend(backend: str) -> Iterator[None]:
    """The dynamic loop's backend (``RCMKIT_DYNAMICS``) for the duration of the block."""
    import os

    from toolkit.sim.dynamics.compiled import BACKEND_ENV

    old = os.environ.get(BACKEND_ENV)
    os.environ[BACKEND_ENV] = backend
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(BACKEND_ENV, None)
        else:
            os.environ[BACKEND_ENV] = old


def dynamic_floors(problem: Problem, n: int = 5000) -> dict[str, Any]:
    """Per-call costs [us] under a dynamic tick, each the median of ``n`` calls.

    One Pinocchio ABA and CRBA (Python calls on the plant's model, ABA with the incision
    force), the compiled controller law alone and the compiled tick (law + saturation + every
    physics sub-step).
    """
    import pinocchio as pin

    from toolkit.core.cache import FastFunction
    from toolkit.sim.dynamics.compiled import (
        CompiledTick,
        controller_sizes,
        controller_torque,
        controller_values,
    )
    from toolkit.sim.dynamics.loop import build_setup
    from toolkit.sim.dynamics.run import model_cache_dir

    d = problem.dynamics
    setup = build_setup(  # as run_dynamic builds it
        problem.robot, problem.r_rcm, rcm_form=problem.rcm_form,
        config=d.plant_config(problem.dt), disturbances=d.disturbances, gains=problem.compliance,
        mode=d.mode, projector=d.projector, tool_mass=d.tool_mass, armature=tuple(d.armature),
        urdf_dir=str(model_cache_dir()), rcm_reference=d.rcm_reference, feedforward=d.feedforward)
    plant, ctrl = setup.plant, setup.controller
    q, v = problem.q0.copy(), np.zeros(plant.nv)
    plant.reset(q, v)
    tau = ctrl.gravity_torque(q)
    fext = plant._external(q)
    model, data = plant.model, plant.data
    out: dict[str, Any] = {
        "pinocchio_aba_us": _floor_us(lambda: pin.aba(model, data, q, v, tau, fext), n),
        "pinocchio_crba_us": _floor_us(lambda: pin.crba(model, data, q), n),
    }
    nc = sum(k for _, k in controller_sizes(ctrl))
    syms = [ca.SX.sym(name, plant.nv) for name in ("q", "v", "q_ref", "qdot_ref", "qddot_ref")]
    C = ca.SX.sym("controller", nc)
    par, i = {}, 0
    for name, k in controller_sizes(ctrl):
        par[name], i = C[i:i + k], i + k
    law = FastFunction(dense_function("bench_dynamic_law", [*syms, C],
                                      {"tau": controller_torque(ctrl, *syms, par)},
                                      ["q", "v", "q_ref", "qdot_ref", "qddot_ref", "controller"]))
    law(q, v, q, v, v, controller_values(ctrl))
    tick = CompiledTick(ctrl, plant)
    tick.step(q, q, v, v, None)
    out["compiled_controller_us"] = _floor_us(law.run, n)
    out["compiled_tick_us"] = _floor_us(tick.f.run, n)
    out["substeps"] = plant.n_sub
    out["compiled"] = bool(tick.f.is_compiled and law.is_compiled)
    return out


def bench_dynamic(duration: float = 20.0) -> dict[str, Any]:
    """Real-time factor of the dynamic regime: ``duration`` s of paper_sinusoid_dynamic at 1 kHz.

    ``loop``: plant + controller alone (the method replaced by the stored VPRNN commands of a
    kinematic run) on the default backend (the compiled tick, :mod:`toolkit.sim.dynamics.compiled`);
    ``loop_pinocchio``: the same on the Pinocchio path; ``vprnn``: the whole closed loop with
    VPRNN (``toolkit.sim.loop.run``). Factor = simulated time / wall time of the loop (> 1: faster than
    real time); ``us_per_tick`` its wall time per control tick, ``cpu_us_per_tick`` and
    ``cpu_real_time_factor`` the same from the process's CPU time in the loop (what a loaded
    machine inflates least; the targets use wall time); ``run_wall_s`` the whole call
    (set-up, compiled code loaded from the cache: a warm-up run compiles it first). ``floors``:
    :func:`dynamic_floors`; ``loop_overhead_us`` = the loop's tick - the compiled tick call (the
    Python of the loop: recording, the method's callback, copies, checks).
    """
    from toolkit.sim.dynamics.run import run_dynamic

    try:
        problem = load_problem("paper_sinusoid_dynamic").with_(duration=duration)
        kin = run(problem, "vprnn", regime="kinematic", check_feasibility=False)
        qd = kin.series["qdot"]
        t0 = time.perf_counter()
        run_dynamic(problem.with_(duration=0.01), lambda k, t, q: qd[k])  # compile / load
        warm = time.perf_counter() - t0
        runs: dict[str, Any] = {}
        for name, backend in (("loop", "compiled"), ("loop_pinocchio", "pinocchio")):
            with _dynamics_backend(backend):
                t0 = time.perf_counter()
                dr = run_dynamic(problem, lambda k, t, q: qd[k])
                runs[name] = (dr.meta, time.perf_counter() - t0)
        t0 = time.perf_counter()
        full = run(problem, "vprnn", check_feasibility=False)
        runs["vprnn"] = (full.meta["dynamics"], time.perf_counter() - t0)
        floors = dynamic_floors(problem)
    except Exception as e:  # reported, not fatal
        return {"error": f"{type(e).__name__}: {e}"}
    sim = problem.n_ticks * problem.dt
    out: dict[str, Any] = {
        "problem": problem.name, "simulated_s": sim, "control_dt": problem.dt,
        "physics_dt": problem.dynamics.physics_dt, "integrator": problem.dynamics.integrator,
        "feedforward": problem.dynamics.feedforward, "warm_up_s": warm, "floors": floors}
    for name, (meta, wall) in runs.items():
        loop_wall = float(meta["wall_time_s"])
        cpu = float(meta.get("cpu_time_s", float("nan")))
        out[name] = {"wall_s": loop_wall, "run_wall_s": wall, "real_time_factor": sim / loop_wall,
                     "us_per_tick": loop_wall / problem.n_ticks * 1e6,
                     "cpu_us_per_tick": cpu / problem.n_ticks * 1e6, "cpu_real_time_factor": sim / cpu,
                     "backend": meta.get("backend"), "ended_early": meta["ended_early"]}
    out["loop_overhead_us"] = out["loop"]["us_per_tick"] - floors["compiled_tick_us"]
    out["speed_up_over_pinocchio"] = (out["loop"]["real_time_factor"]
                                      / out["loop_pinocchio"]["real_time_factor"])
    return out


def bench(ticks: int = 5000, methods: list[str] | None = None, progress: bool = True,
          batched: bool = True, reference: bool = True, dynamic: bool = True) -> dict[str, Any]:
    """The whole benchmark as one JSON-serialisable dict."""
    from toolkit.methods.registry import available_methods

    problem = load_problem("paper_sinusoid")
    names = methods or available_methods()
    report: dict[str, Any] = {
        "machine": {**machine(), "versions": versions(),
                    "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "git_commit": git_commit()},
        "problem": problem.name,
        "ticks": ticks,
        "floor": floor(problem),
        "methods": bench_methods(problem, ticks, names, progress),
    }
    report["fastest_qp"] = fastest(report["methods"], box=True)
    report["ratios"] = ratios(report["methods"])
    if batched:
        report["batched"] = bench_batched(problem)
    if reference:
        try:

            report["reference"] = benchmark_reference("paper_sinusoid")
        except Exception as e:  # reported, not fatal
            report["reference"] = {"error": f"{type(e).__name__}: {e}"}
    if dynamic:
        report["dynamic"] = bench_dynamic()
    report["targets"] = check_targets(report)
    rti = report["methods"].get("mpc-rti", {})
    if "median_us" in rti:  # N = 10 stages, one SQP iteration per tick
        med = rti["median_us"]
        report["targets"].append({"target": "mpc-rti (N = 10) tick <= 1000 us median",
                                  "measured": med, "met": bool(med <= 1000.0),
                                  "note": "met" if med <= 1000.0 else
                                  f"missed by {med - 1000.0:.0f} us ({med / 1000.0:.2f}x)"})
    dyn = report.get("dynamic", {})
    for key, what, bound in (("loop", "plant + controller", 30.0), ("vprnn", "closed loop with VPRNN", 20.0)):
        if key in dyn:
            f = dyn[key]["real_time_factor"]
            report["targets"].append({"target": f"20 s dynamic run, {what} (1 kHz, 5 sub-steps) "
                                                f">= {bound:g}x real time",
                                      "measured": f, "met": bool(f >= bound),
                                      "note": "met" if f >= bound else f"missed: {f:.2f}x < {bound:g}x"})
    return report


def bench_mpc(problem: str | Problem = "paper_sinusoid", N: int = 10, duration: float = 2.0,
              converged_duration: float = 0.5, compile: bool = True) -> dict[str, Any]:
    """Closed-loop tick times of ``mpc-rti`` and ``mpc`` (replan = 1: a solve every tick).

    Args:
        problem: problem name, path or :class:`Problem`.
        N: stages.
        duration: run length of the RTI run [s].
        converged_duration: run length of the converged run [s].
        compile: compile the solvers' oracles (cached on disk).

    Returns:
        Per mode: ``median_us``, ``p99_us``, ``max_us``, ``ticks``, ``statuses`` (counts),
        ``t_build_s``, ``solver``; and ``N``, ``stage_dt``, ``problem``.
    """
    from toolkit.methods.mpc import STAGE_FACTOR, Mpc, MpcRti

    prob = problem if isinstance(problem, Problem) else load_problem(problem)
    out: dict[str, Any] = {"problem": prob.name, "N": N, "stage_dt": STAGE_FACTOR * prob.dt}
    for name, cls, dur in (("mpc-rti", MpcRti, duration), ("mpc", Mpc, converged_duration)):
        p = prob.with_(duration=dur)
        m = cls(p, N=N, compile=compile)
        r = run(p, m, check_feasibility=False)
        us = np.asarray(r.series["tick_us"])
        vals, counts = np.unique(r.series["status"], return_counts=True)
        out[name] = {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
                     "max_us": float(np.max(us)), "ticks": int(len(us)),
                     "statuses": {str(v): int(c) for v, c in zip(vals, counts)},
                     "t_build_s": m.t_build, "solver": m.solver_name}
    return out


def benchmark_reference(problem: str | Problem = "paper_sinusoid",
                        grid_dt: float = DEFAULT_GRID_DT, objective: str = "mu",
                        duration: float | None = None, threads: int = 1) -> dict[str, Any]:
    """Time the trajectory reference of a problem (default: paper_sinusoid, 20 s, 100 Hz).

    Args:
        problem: problem name, path or :class:`Problem`.
        grid_dt: grid step [s].
        objective: ``mu``, ``logmu``, ``mu_rcm`` or ``logmu_rcm`` (``OBJECTIVES``).
        duration: override the problem's duration [s].
        threads: threads for the mapped stage evaluations.


    Returns:
        ``problem``, ``grid_dt``, ``points``, ``status``, ``iterations``, the timings
        (``t_build``, ``t_warm_start``, ``t_solve``, ``t_wall_total``, ``t_proc``,
        ``t_eval_functions``) [s], ``constraint_violation``, ``manipulability_mean``.
    """
    prob = problem if isinstance(problem, Problem) else load_problem(problem)
    if duration is not None:
        prob = prob.with_(duration=duration)
    res = trajectory_reference(prob, grid_dt, objective, threads=threads)
    return {
        "problem": prob.name, "duration": prob.duration, "grid_dt": res.grid_dt,
        "points": int(len(res.t)), "objective": objective, "threads": threads,
        "status": res.status,
        "iterations": res.iterations, **res.timings,
        "compile_cached": res.info.get("compile_cached"),
        "constraint_violation": res.violation["max"],
        "manipulability_mean": float(np.mean(res.manipulability)),
    }
